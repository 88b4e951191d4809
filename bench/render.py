"""Frames per second: the torch rasterizer against gymnasium's render() plus the same resize.

Run: `.venv/bin/python bench/render.py [--n-gym 300] [--n-raster 20000] [--threads 2]`.
Both renderers get the same random states (fixed seed, plausible ranges) in the same process;
the script prints frames/s for each, the ratio (target >= 50x at 64x64), and how far the two
pictures differ on the frames both rendered. Then the distractors task's frames (the same
states with its discs, `tasks.nuisance.distractor_discs` at the default severity) against the
clean frames, best of five each in turn (target: at most 2x the clean frames' time).
"""

from __future__ import annotations

import os

# Before torch loads OpenMP. On the shared 2-core machine this was written on, spinning OpenMP
# threads fought other processes for the cores and 2 threads ran 5x slower than 1; passive
# waiting removed that. Export OMP_WAIT_POLICY=ACTIVE to measure the default behaviour.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from latentbench import render as R  # noqa: E402
from latentbench.envs.cartpole import make_env  # noqa: E402
from latentbench.heap import keep_freed_memory  # noqa: E402


def plausible_states(n: int, seed: int) -> np.ndarray:
    """(n, 4) states over what CartPole-v1 visits before terminating, x kept in the crop."""
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            rng.uniform(-1.0, 1.0, n),
            rng.normal(0.0, 1.0, n),
            rng.uniform(-0.21, 0.21, n),
            rng.normal(0.0, 1.5, n),
        ],
        axis=1,
    )


def gym_render_only(states: np.ndarray) -> float:
    """Frames/s of gymnasium's render() alone (no crop, no resize)."""
    env = make_env(render_mode="rgb_array")
    env.reset(seed=0)
    t0 = time.perf_counter()
    for s in states:
        env.unwrapped.state = s.copy()
        env.render()
    dt = time.perf_counter() - t0
    env.close()
    return len(states) / dt


@contextlib.contextmanager
def torch_threads(k: int) -> Iterator[None]:
    """Run the block with k torch threads, then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(k)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def timed(fn, states: np.ndarray) -> tuple[float, np.ndarray]:
    t0 = time.perf_counter()
    out = fn(states)
    return len(states) / (time.perf_counter() - t0), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-gym", type=int, default=300)
    ap.add_argument("--n-raster", type=int, default=20_000)
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the rasterizer")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 32])
    ap.add_argument("--view", default=R.DEFAULT_VIEW, choices=list(R.VIEWS))
    args = ap.parse_args()
    keep_freed_memory()  # as `latentbench collect` runs (bench/heap.py measures it)
    torch.set_num_threads(args.threads)
    states = plausible_states(max(args.n_gym, args.n_raster), args.seed)
    gym_only = gym_render_only(states[: args.n_gym])
    print(
        f"torch {torch.__version__}, {args.threads} threads (raster), view {args.view!r}, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs, "
        f"OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}"
    )
    print(f"gymnasium render() alone, no resize: {gym_only:,.0f} frames/s")
    print("gymnasium = render() + crop + exact area resize (resize on 1 thread: pygame is")
    print("single-threaded and the small per-frame matmuls only lose from more threads)")
    head = ("size", "gymnasium f/s", "raster f/s", "ratio", "vs render()", "raster 1 thr", "MAD %")
    print("{:>7} {:>13} {:>11} {:>6} {:>11} {:>12} {:>6}".format(*head))
    for n in args.sizes:
        kw = {"image_size": n, "channels": 1, "view": args.view}
        R.render(states[:4096], **kw)  # warm-up
        with torch_threads(1):
            gym_fps, ref = timed(
                lambda s, kw=kw: R.render(s, renderer="gymnasium", **kw), states[: args.n_gym]
            )
            fps1, _ = timed(lambda s, kw=kw: R.render(s, **kw), states[: args.n_raster])
        fps, img = timed(lambda s, kw=kw: R.render(s, **kw), states[: args.n_raster])
        diff = np.abs(img[: args.n_gym].astype(np.float64) - ref).mean() / 255 * 100
        print(
            f"{n:>3}x{n:<3} {gym_fps:>13,.0f} {fps:>11,.0f} {fps / gym_fps:>5.0f}x "
            f"{fps / gym_only:>10.0f}x {fps1:>12,.0f} {diff:>6.3f}"
        )
    distractors(states[: args.n_raster], args.sizes, args.view, args.seed)


def distractors(states: np.ndarray, sizes: list[int], view: str, seed: int) -> None:
    """The distractor discs' cost: best of five renders with and without them, alternated."""
    from latentbench.tasks import get_task
    from latentbench.tasks.nuisance import distractor_discs, nuisance_rng

    severity = get_task("distractors").severity
    lengths = np.full(len(states) // 100, 100)
    st = states[: int(lengths.sum())]
    print(f"distractors (severity {severity}): clean f/s, with discs f/s, time ratio (<= 2)")
    for n in sizes:
        discs = distractor_discs(lengths, n, severity, nuisance_rng(seed, "distractors"))
        kw = {"image_size": n, "channels": 1, "view": view}
        best = {"clean": 0.0, "discs": 0.0}
        for _ in range(5):
            best["clean"] = max(best["clean"], timed(lambda s, kw=kw: R.render(s, **kw), st)[0])
            fps = timed(lambda s, kw=kw, d=discs: R.render(s, discs=d, **kw), st)[0]
            best["discs"] = max(best["discs"], fps)
        ratio = best["clean"] / best["discs"]
        print(f"{n:>3}x{n:<3} {best['clean']:>11,.0f} {best['discs']:>11,.0f} {ratio:>8.2f}x")


if __name__ == "__main__":
    main()
