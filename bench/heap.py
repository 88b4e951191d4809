"""The C heap setting's speed-up: autoencoder training steps and distractor frames, both heaps.

Run: `.venv/bin/python bench/heap.py [--data data/quick.h5] [--rounds 2] [--steps 30]`.
`heap.keep_freed_memory()` changes a process-wide malloc setting that cannot be put
back within a process (glibc adapts its own thresholds as blocks are freed, so the second half
of a process is not the first's baseline). So each measurement runs in a child process of its
own, with glibc's default heap or the kept one, alternated over `--rounds` rounds in one run of
this script on the same machine; the best of each is compared. Measured per setting: frames/s
of ae-kf's autoencoder steps and of its joint epochs (standard settings, 1 thread, as
`bench/train_throughput.py`), and of rendering 20,000 frames of 32x32 and 64x64 with the
distractors task's discs (2 threads, as `bench/render.py`).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

HEAPS = ("default", "kept")


def child(heap: str, data: Path, steps: int) -> dict[str, float]:
    """Frames/s of each measured step in this process, with `heap` set first."""
    import numpy as np
    import torch

    from latentbench.heap import keep_freed_memory

    if heap == "kept":
        keep_freed_memory()
    sys.path.insert(0, str(Path(__file__).parent))
    import render as render_bench
    import train_throughput as tt

    from latentbench import render as R
    from latentbench.data import load_dataset
    from latentbench.tasks import get_task
    from latentbench.tasks.nuisance import distractor_discs, nuisance_rng

    out: dict[str, float] = {}
    torch.set_num_threads(2)
    states = render_bench.plausible_states(20_000, 0)
    for n in (32, 64):
        discs = distractor_discs(
            np.full(200, 100), n, get_task("distractors").severity, nuisance_rng(0, "distractors")
        )
        kw = {"image_size": n, "channels": 1}
        for label, d in (("clean", None), ("distractors", discs)):
            fps = max(
                render_bench.timed(lambda s, d=d, kw=kw: R.render(s, discs=d, **kw), states)[0]
                for _ in range(3)
            )
            out[f"render {n}x{n} {label}"] = fps
    torch.set_num_threads(1)
    ds = load_dataset(data)
    train, val = ds.split("train").without_states(), ds.split("val")
    ae, gens, joint = tt.autoencoder(train, val)
    out["autoencoder"] = tt.measure("autoencoder", ae, gens, 0, steps, 3, math.inf)
    out["autoencoder joint"] = tt.measure("autoencoder joint", ae, gens, joint, steps, 3, math.inf)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/quick.h5"))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--child", choices=HEAPS, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print("RESULT " + json.dumps(child(args.child, args.data, args.steps)))
        return
    if not args.data.exists():
        raise SystemExit(f"{args.data}: no such dataset (run `latentbench collect` first)")
    best: dict[str, dict[str, float]] = {h: {} for h in HEAPS}
    for r in range(args.rounds):
        for heap in HEAPS:
            cmd = [sys.executable, __file__, "--child", heap, "--data", str(args.data)]
            cmd += ["--steps", str(args.steps)]
            res = subprocess.run(cmd, capture_output=True, text=True, check=True)
            line = next(x for x in res.stdout.splitlines() if x.startswith("RESULT "))
            for k, v in json.loads(line[len("RESULT ") :]).items():
                best[heap][k] = max(best[heap].get(k, 0.0), v)
            print(f"round {r + 1}, heap {heap}: done", flush=True)
    print(f"{'step':<28} {'default f/s':>12} {'kept f/s':>10} {'speed-up':>9}")
    for k, kept in best["kept"].items():
        base = best["default"][k]
        print(f"{k:<28} {base:>12,.0f} {kept:>10,.0f} {kept / base:>8.2f}x")
    for heap in HEAPS:
        b = best[heap]
        for n in (32, 64):
            ratio = b[f"render {n}x{n} clean"] / b[f"render {n}x{n} distractors"]
            print(f"heap {heap}: distractors cost {ratio:.2f}x clean at {n}x{n}")


if __name__ == "__main__":
    main()
