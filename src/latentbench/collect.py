"""`latentbench collect`: roll out CartPole-v1 under a policy, render the frames, write a dataset.

This is the one loop that runs every task (`latentbench.tasks`). Physics is gymnasium's own
`step`; the recorded states are its internal float64 state, so replaying an episode's actions
from its first state reproduces every later state exactly. An episode ends when gymnasium
terminates it (tasks that keep gymnasium's termination), after `max_steps` steps, or when the
next state would take the cart or pole out of the rendered view (so every frame shows the whole
scene). A task that ignores termination steps the unwrapped CartPoleEnv (no TimeLimit, no
termination bookkeeping) and sets its initial state through `env.unwrapped.state`.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from latentbench import __version__
from latentbench.data import SPLITS, checksum, write_dataset
from latentbench.envs.cartpole import ENV_ID, PARAMS, make_env
from latentbench.presets import CollectConfig
from latentbench.tasks import get_task
from latentbench.tasks.nuisance import shake_and_noise

__all__ = ["CollectResult", "rollout", "assign_splits", "build", "collect", "collect_or_reuse"]

ProgressFn = Callable[[str, int, int], None]


@dataclass
class CollectResult:
    """What `collect` wrote."""

    path: Path
    checksum: str
    n_frames: int
    n_episodes: int
    split_episodes: dict[str, int]
    policy: dict[str, str | int | float]
    reused: bool = False  #: an existing file already held this dataset and was kept


def rollout(
    cfg: CollectConfig, *, cache_dir: Path | None = None, progress: ProgressFn | None = None
) -> tuple[dict[str, np.ndarray], dict[str, str | int | float]]:
    """Run the episodes of `cfg` through gymnasium.

    Returns:
        arrays states (F, 4) float64, actions (F,) int64 (-1 on each episode's last frame),
        episode (F,) int64, step (F,) int64; and the policy's description.
    """
    import gymnasium as gym

    from latentbench.policies import make_policy
    from latentbench.render import in_view

    policy = make_policy(
        cfg.policy,
        epsilon=cfg.epsilon,
        seed=cfg.seed,
        cache_dir=cache_dir,
        dqn_timesteps=cfg.dqn_timesteps,
        progress=False,
    )
    seeds = np.random.SeedSequence(cfg.seed)
    env_seq, act_seq = seeds.spawn(2)
    act_rng = np.random.default_rng(act_seq)
    reset_seeds = env_seq.generate_state(cfg.episodes, dtype=np.uint32)
    task = get_task(cfg.task)
    env = make_env()
    bound = 0.05 * cfg.init_scale
    states, actions, episode, step = [], [], [], []
    try:
        for ep in range(cfg.episodes):
            env.reset(seed=int(reset_seeds[ep]), options={"low": -bound, "high": bound})
            s = np.array(env.unwrapped.state, dtype=np.float64)
            if task.start != "gymnasium":
                s = task.initial_state(s)
                env.unwrapped.state = s.copy()
            ep_states, ep_actions = [s], []
            for _ in range(cfg.max_steps):
                a = int(policy.act(s, act_rng))
                if task.terminate:
                    _, _, terminated, truncated, _ = env.step(a)
                else:
                    terminated = truncated = False
                    env.unwrapped.steps_beyond_terminated = None  # no "step after done" warning
                    env.unwrapped.step(a)
                nxt = np.array(env.unwrapped.state, dtype=np.float64)
                if not in_view(nxt[None], cfg.view)[0]:
                    break
                ep_actions.append(a)
                ep_states.append(nxt)
                s = nxt
                if terminated or truncated:
                    break
            ep_actions.append(-1)
            n = len(ep_states)
            states.append(np.stack(ep_states))
            actions.append(np.asarray(ep_actions, dtype=np.int64))
            episode.append(np.full(n, ep, dtype=np.int64))
            step.append(np.arange(n, dtype=np.int64))
            if progress is not None:
                progress("episodes", ep + 1, cfg.episodes)
    finally:
        env.close()
    del gym
    arrays = {
        "states": np.concatenate(states),
        "actions": np.concatenate(actions),
        "episode": np.concatenate(episode),
        "step": np.concatenate(step),
    }
    return arrays, policy.describe()


def assign_splits(n_episodes: int, cfg: CollectConfig) -> np.ndarray:
    """Seeded split of episodes into train/val/test: (E,) int8 codes into SPLITS.

    Each split gets at least one episode; the sizes follow the fractions otherwise.
    """
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 7]))
    n_val = max(1, round(cfg.val_frac * n_episodes))
    n_test = max(1, round(cfg.test_frac * n_episodes))
    n_train = n_episodes - n_val - n_test
    if n_train < 1:
        from latentbench.errors import UsageError

        raise UsageError(f"{n_episodes} episodes are too few for three splits")
    codes = np.array([0] * n_train + [1] * n_val + [2] * n_test, dtype=np.int8)
    return codes[rng.permutation(n_episodes)]


def build(
    cfg: CollectConfig,
    out: Path,
    *,
    progress: ProgressFn | None = None,
    device: str = "cpu",
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Collect and render the dataset of `cfg` in memory: its arrays and attributes.

    `out` is where it will be written; the dqn policy's agent is cached beside it. `device`
    is where the raster renderer draws (the CPU's frames are the reference: another device's
    float rounding may move a pixel by one grey level, and so the checksum).
    """
    import gymnasium

    from latentbench.errors import UsageError
    from latentbench.render import VIEWS, render

    cfg.validate()
    task = get_task(cfg.task)
    if cfg.view not in VIEWS:
        raise UsageError(f"unknown view {cfg.view!r}; known views: {', '.join(VIEWS)}")
    if cfg.renderer == "gymnasium" and not VIEWS[cfg.view].clip:
        raise UsageError(
            f"the {cfg.view} view leaves gymnasium's screen, which cuts the hanging pole off; "
            "use --renderer raster"
        )
    task.check_severity(cfg.severity)
    if task.nuisance == "distractors" and cfg.renderer != "raster":
        raise UsageError("distractors are drawn by the raster renderer; use --renderer raster")
    cache_dir = out.parent / ".latentbench-agents"
    arrays, policy = rollout(cfg, cache_dir=cache_dir, progress=progress)
    n = len(arrays["states"])
    arrays["episode_split"] = assign_splits(int(arrays["episode"][-1]) + 1, cfg)
    nuisance, rng = _nuisance(task.nuisance, cfg, arrays)
    arrays.update(nuisance)
    done = 0

    def _tick(k: int) -> None:
        nonlocal done
        done += k
        if progress is not None:
            progress("frames", done, n)

    arrays["images"] = render(
        arrays["states"],
        image_size=cfg.image_size,
        channels=cfg.channels,
        view=cfg.view,
        renderer=cfg.renderer,
        progress=_tick,
        device=device,
        discs=nuisance.get("distractors"),
    )
    if task.nuisance == "noise":
        arrays["images"] = shake_and_noise(
            arrays["images"], nuisance["jitter"], nuisance["noise_level"], rng
        )
    attrs = {
        "env_id": ENV_ID,
        "gymnasium_version": gymnasium.__version__,
        "latentbench_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "seed": cfg.seed,
        "policy": policy,
        "collect_config": asdict(cfg),
        "image_size": cfg.image_size,
        "channels": cfg.channels,
        "renderer": cfg.renderer,
        "view": asdict(VIEWS[cfg.view]) | {"name": cfg.view},
        "dt": PARAMS.tau,
        "state_names": "x,x_dot,theta,theta_dot",
        "task": task.describe(),
    }
    return arrays, attrs


def _nuisance(
    kind: str, cfg: CollectConfig, arrays: dict[str, np.ndarray]
) -> tuple[dict[str, np.ndarray], np.random.Generator]:
    """The nuisance arrays of a task (`tasks.nuisance`; none for a clean task) and the stream
    they were drawn from, which then draws the pixel noise."""
    from latentbench.tasks import nuisance as nz

    rng = nz.nuisance_rng(cfg.seed, cfg.task)
    lengths = np.bincount(arrays["episode"])
    if kind == "dropout":
        test = arrays["episode_split"] == SPLITS.index("test")
        mask = nz.dropout_mask(lengths, test, cfg.severity, rng, cfg.test_segment)
        return {"observed": mask}, rng
    if kind == "noise":
        levels = nz.noise_levels(lengths, cfg.severity, rng)
        return {"noise_level": levels, "jitter": nz.jitter_offsets(len(levels), rng)}, rng
    if kind == "distractors":
        return {"distractors": nz.distractor_discs(lengths, cfg.image_size, cfg.severity, rng)}, rng
    return {}, rng


def _result(
    out: Path, digest: str, arrays: dict[str, np.ndarray], policy: Any, *, reused: bool
) -> CollectResult:
    codes = np.asarray(arrays["episode_split"])
    return CollectResult(
        path=out,
        checksum=digest,
        n_frames=len(arrays["states"]),
        n_episodes=len(codes),
        split_episodes={s: int((codes == i).sum()) for i, s in enumerate(SPLITS)},
        policy=policy if isinstance(policy, dict) else {},
        reused=reused,
    )


def collect(
    cfg: CollectConfig, out: Path, *, progress: ProgressFn | None = None, device: str = "cpu"
) -> CollectResult:
    """Collect, render (on `device`) and write the dataset of `cfg` to `out` (atomically)."""
    arrays, attrs = build(cfg, out, progress=progress, device=device)
    digest = write_dataset(out, arrays, attrs)
    return _result(out, digest, arrays, attrs["policy"], reused=False)


def collect_or_reuse(
    cfg: CollectConfig,
    out: Path,
    *,
    force: bool = False,
    progress: ProgressFn | None = None,
    device: str = "cpu",
) -> CollectResult:
    """`collect`, except that an existing `out` holding this very dataset is kept as it is.

    Collecting is deterministic, so "this very dataset" is decided by content: an existing file
    is loaded (its stored checksum verified against its content); if its `collect_config`
    attribute differs from `cfg` it is refused at once (naming the first differing setting),
    otherwise the dataset is collected again in memory and its content checksum compared with
    the file's. Equal: the file is left untouched and the result has `reused=True`. Any other
    existing file (unreadable, another dataset, another checksum) raises UsageError unless
    `force`, which rewrites it.
    """
    from latentbench.data import load_dataset
    from latentbench.errors import DatasetError, UsageError

    if force or not out.exists():
        return collect(cfg, out, progress=progress, device=device)
    hint = "pass --force to replace it"
    if not out.is_file():
        raise UsageError(f"{out} exists and is not a file; choose another --out")
    try:
        old = load_dataset(out)
    except DatasetError as exc:
        raise UsageError(f"{out} exists and is not a usable dataset ({exc}); {hint}") from None
    stored = old.attrs.get("collect_config")
    if isinstance(stored, dict):  # a file written before tasks (standard) or their settings
        stored = {"task": "standard", "severity": 0.0, "test_segment": 0, **stored}
    if not isinstance(stored, dict) or stored != asdict(cfg):
        diff = _first_difference(stored, asdict(cfg))
        raise UsageError(f"{out} exists and holds another dataset ({diff}); {hint}")
    policy, old_digest = old.attrs.get("policy"), old.checksum
    del old
    arrays, _ = build(cfg, out, progress=progress, device=device)
    digest = checksum(arrays)
    if digest != old_digest:
        raise UsageError(
            f"{out} exists with the same settings but content checksum {old_digest[:12]}, and "
            f"this collect gives {digest[:12]} (another latentbench or gymnasium version, or "
            f"another --device?); "
            f"{hint}"
        )
    return _result(out, digest, arrays, policy, reused=True)


def _first_difference(stored: Any, wanted: dict[str, Any]) -> str:
    """`episodes 300 in the file, 40 asked` for the first setting that differs."""
    if not isinstance(stored, dict):
        return "it has no collect_config attribute"
    for key, value in wanted.items():
        if stored.get(key) != value:
            return f"{key} {stored.get(key)!r} in the file, {value!r} asked"
    extra = sorted(set(stored) - set(wanted))
    return f"the file has settings this latentbench does not know: {', '.join(extra)}"
