"""Named presets: the dataset a preset collects and the settings `compare` uses on it.

`quick` collects in seconds and trains every method in a few minutes (tests, `make demo`);
`standard` is what the published results use. Command-line flags override preset values.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from typing import Any

from latentbench.errors import UsageError

__all__ = [
    "CollectConfig",
    "CompareConfig",
    "Preset",
    "PRESETS",
    "get_preset",
    "preset_of_dataset",
    "with_eval_length",
]


@dataclass(frozen=True)
class CollectConfig:
    """Settings of `latentbench collect`."""

    #: the task (`latentbench.tasks`): initial state, termination, policy, view, probe targets
    task: str = "standard"
    seed: int = 0  #: base seed of the environment resets, exploration and split
    episodes: int = 40  #: number of episodes
    max_steps: int = 200  #: truncate episodes after this many steps
    #: dqn, lqr, random or swingup; lqr at epsilon 0.5 covers theta best (std ~3.5 degrees, episodes
    #: ~140 steps); the DQN's episodes collapse above epsilon 0.2 (see docs in policies.py)
    policy: str = "lqr"
    epsilon: float = 0.5  #: probability of a uniformly random action at each step
    init_scale: float = 1.0  #: widen gymnasium's initial-state range (+-0.05) by this factor
    image_size: int = 32  #: frames are image_size x image_size
    channels: int = 1  #: 1 grayscale or 3 RGB
    renderer: str = "raster"  #: raster (vectorized, anti-aliased) or gymnasium (env.render)
    view: str = "crop"  #: which part of the scene the frame shows (see latentbench.render.VIEWS)
    train_frac: float = 0.7  #: fraction of episodes in the train split
    val_frac: float = 0.15  #: fraction of episodes in the validation split
    test_frac: float = 0.15  #: fraction of episodes in the test split
    dqn_timesteps: int = 50_000  #: training budget of the dqn policy (cached per seed)
    #: a nuisance task's strength (its `Task.severity_means`; the task sets its default); 0 on
    #: the clean tasks
    severity: float = 0.0
    #: the dropout task's test segment length, one gap in each (its preset's eval_length; 0
    #: elsewhere)
    test_segment: int = 0

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        for name in ("episodes", "max_steps", "image_size", "dqn_timesteps"):
            if getattr(self, name) <= 0:
                raise UsageError(
                    f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}"
                )
        if not 0.0 <= self.epsilon <= 1.0:
            raise UsageError(f"--epsilon must be in [0, 1], got {self.epsilon}")
        if self.init_scale <= 0:
            raise UsageError(f"--init-scale must be positive, got {self.init_scale}")
        if self.channels not in (1, 3):
            raise UsageError(f"--channels must be 1 or 3, got {self.channels}")
        fr = (self.train_frac, self.val_frac, self.test_frac)
        if min(fr) <= 0 or abs(sum(fr) - 1.0) > 1e-6:
            raise UsageError(f"split fractions must be positive and sum to 1, got {fr}")
        if self.episodes < 3:
            raise UsageError("--episodes must be at least 3 (one per split)")


@dataclass(frozen=True)
class CompareConfig:
    """Settings of `latentbench compare` that a preset fixes."""

    eval_length: int = 50  #: test trajectories are non-overlapping segments of this many frames
    burn_in: int = 5  #: first steps of each trajectory left out of probe fitting and scoring
    probe_segments: int = 40  #: at most this many train segments are filtered to fit the probe
    #: closed-loop control episodes per run (`latentbench.control`; `compare --control` overrides)
    control_episodes: int = 5
    #: per-method parameter defaults on this preset (flags and --methods override them)
    method_params: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass(frozen=True)
class Preset:
    """A named preset."""

    name: str
    description: str
    collect: CollectConfig
    compare: CompareConfig


PRESETS: dict[str, Preset] = {
    "quick": Preset(
        name="quick",
        description="seconds to collect, minutes to compare: tests and `make demo`",
        collect=CollectConfig(episodes=40, max_steps=150),
        compare=CompareConfig(
            eval_length=50,
            probe_segments=40,
            # half of NFPF's flow fit (docs/nfpf.md)
            method_params={
                "nfpf": {"flow_steps": 1000},
                "cnfpf": {"nfpf.flow_steps": 1000, "epochs": 4},
            },
        ),
    ),
    "standard": Preset(
        name="standard",
        description="the published benchmark: hundreds of episodes",
        collect=CollectConfig(episodes=300, max_steps=300),
        compare=CompareConfig(
            eval_length=100,
            probe_segments=60,
            control_episodes=20,
            # training budgets sized for the 2-hour standard run (about 15-20 min per seed)
            method_params={
                # NFPF's staged start trains its autoencoder as ae-kf's is trained here
                "nfpf": {"ae_finetune_epochs": 2},
                "cnfpf": {"nfpf.ae_finetune_epochs": 2},
                # ae-kf's budget; the joint epochs use the sparse model (docs/sindy_ae.md)
                "sindy-ae": {"epochs": 7, "finetune_epochs": 2},
                # 7 passes of 558 steps (batch 64, cosine learning rate), the last 2 jointly
                # with the codes' Kalman likelihood (docs/ae_kf.md: it is what makes the code
                # linear in the pole angle); the angle enters the code only after ~3k steps
                "ae-kf": {"epochs": 7, "finetune_epochs": 2},
            },
        ),
    ),
}


def get_preset(name: str) -> Preset:
    """Look up a preset by name (UsageError listing the known ones)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise UsageError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None


def with_eval_length(preset: Preset, eval_length: int | None) -> Preset:
    """`preset` scoring test (and probe) segments of `eval_length` frames (None: its own).

    UsageError unless a segment keeps frames after the burn-in to score."""
    if eval_length is None:
        return preset
    burn_in = preset.compare.burn_in
    if eval_length <= burn_in + 1:
        raise UsageError(
            f"--eval-length must exceed the burn-in of {burn_in} frames by at least 2, "
            f"got {eval_length}"
        )
    return replace(preset, compare=replace(preset.compare, eval_length=eval_length))


def with_overrides(cfg: CollectConfig, **overrides: Any) -> CollectConfig:
    """`cfg` with the non-None overrides applied."""
    return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def preset_of_dataset(collect_config: Any) -> str | None:
    """The preset whose collect size a dataset has, from its `collect_config` attribute.

    Arguments:
        collect_config: the dataset's `collect_config` attribute (a JSON string or a dict).

    Returns:
        the name of the one preset with the same episodes and max_steps, or None (custom sizes,
        or an attribute that does not parse).
    """
    try:
        cfg = json.loads(collect_config) if isinstance(collect_config, str) else collect_config
        size = (int(cfg["episodes"]), int(cfg["max_steps"]))
    except (TypeError, ValueError, KeyError):
        return None
    names = [n for n, p in PRESETS.items() if (p.collect.episodes, p.collect.max_steps) == size]
    return names[0] if len(names) == 1 else None
