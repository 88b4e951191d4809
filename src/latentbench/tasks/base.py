"""What a task is: a small declarative record that `collect` runs and the harness scores.

A task fixes, beside the preset's size, how an episode starts, whether gymnasium's termination
ends it, the behaviour policy and the view, and what the harness probes for (the task's probe
targets, computed from the stored 4-d state). It never changes the physics (gymnasium's own
CartPole-v1 step) nor what an estimator sees (images and controls).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any

import numpy as np

from latentbench.circular import CIRCULAR_NAMES, circular_targets
from latentbench.envs.cartpole import STATE_NAMES
from latentbench.errors import UsageError
from latentbench.presets import CollectConfig, get_preset

__all__ = ["Task", "NUISANCES"]

NUISANCES = ("", "dropout", "noise", "distractors")


def _frozen(d: Mapping[str, Any] | None = None) -> Mapping[str, Any]:
    return MappingProxyType(dict(d or {}))


@dataclass(frozen=True)
class Task:
    """One task: the data it collects and the targets it is scored on.

    Attributes:
        name: the `collect --task` name.
        description: one line for `info` and the docs.
        start: "gymnasium" (gymnasium's reset, +-0.05 * init_scale on every dimension) or
            "hanging" (the same draw, then theta + pi: the pole hangs down).
        terminate: end an episode when gymnasium says terminated (False: ignore it; the episode
            then ends only at max_steps or when the scene leaves the view).
        circular: the pole rotates: probe targets (x, x_dot, cos theta, sin theta, theta_dot)
            instead of the state itself.
        collect: CollectConfig fields the task sets on every preset (policy, epsilon, view).
        sizes: per preset, the episodes and max_steps of the task (default: the preset's own).
        control_reason: why the upright LQR control experiment does not apply ("" where it
            does); its columns are then NaN with this reason.
        physics_reason: why the physics columns (the upright linearization) do not apply.
        nuisance: "" (clean frames, every one observed) or the nuisance the frames carry
            (`NUISANCES`: dropout, noise, distractors; `tasks.nuisance`).
        severity: the default `--severity` of a nuisance task (0 for a clean task, which takes
            none).
        severity_range: (low, high) the values a nuisance task's severity may take (closed).
        severity_means: what the severity is, for `--help`, `info` and the docs.
    """

    name: str
    description: str
    start: str = "gymnasium"
    terminate: bool = True
    circular: bool = False
    collect: Mapping[str, Any] = field(default_factory=_frozen)
    sizes: Mapping[str, Mapping[str, int]] = field(default_factory=_frozen)
    control_reason: str = ""
    physics_reason: str = ""
    nuisance: str = ""
    severity: float = 0.0
    severity_range: tuple[float, float] = (0.0, 0.0)
    severity_means: str = ""

    def __post_init__(self) -> None:
        if self.start not in ("gymnasium", "hanging"):
            raise ValueError(f"task {self.name}: unknown start {self.start!r}")
        if self.nuisance not in NUISANCES:
            raise ValueError(f"task {self.name}: unknown nuisance {self.nuisance!r}")
        object.__setattr__(self, "collect", _frozen(self.collect))
        object.__setattr__(self, "sizes", _frozen({k: _frozen(v) for k, v in self.sizes.items()}))

    def collect_config(self, preset: str) -> CollectConfig:
        """The CollectConfig of this task at `preset` (quick or standard), before any flag."""
        base = get_preset(preset).collect
        changes: dict[str, Any] = {**self.collect, **self.sizes.get(preset, {})}
        if self.nuisance:
            changes["severity"] = self.severity
        if self.nuisance == "dropout":  # one gap in each segment `compare` scores
            changes["test_segment"] = get_preset(preset).compare.eval_length
        return replace(base, task=self.name, **changes)

    def check_severity(self, severity: float) -> None:
        """UsageError unless `severity` is one this task takes."""
        if not self.nuisance:
            if severity != 0.0:
                raise UsageError(f"the {self.name} task takes no --severity (its frames are clean)")
            return
        lo, hi = self.severity_range
        if not (math.isfinite(severity) and lo <= severity <= hi):
            raise UsageError(
                f"--severity of the {self.name} task ({self.severity_means}) must be in "
                f"[{lo:g}, {hi:g}], got {severity:g}"
            )

    def initial_state(self, state: np.ndarray) -> np.ndarray:
        """The episode's first state from gymnasium's reset draw (4,): theta + pi if hanging."""
        s = np.array(state, dtype=np.float64)
        if self.start == "hanging":
            s[2] += np.pi
        return s

    @property
    def target_names(self) -> tuple[str, ...]:
        """Names of the probe targets, in column order (the `r2_<name>` columns)."""
        return CIRCULAR_NAMES if self.circular else STATE_NAMES

    def targets(self, states: np.ndarray) -> np.ndarray:
        """The probe targets of stored states: (..., 4) to (..., len(target_names)).

        The standard task's targets are the states themselves (the same array values).
        """
        s = np.asarray(states, dtype=np.float64)
        if s.shape[-1] != 4:
            raise UsageError(f"states must have 4 columns, got shape {s.shape}")
        return circular_targets(s) if self.circular else s

    def describe(self) -> dict[str, Any]:
        """The task's name and parameters (the dataset's `task` attribute, `info`)."""
        out: dict[str, Any] = {
            "name": self.name,
            "start": self.start,
            "terminate": self.terminate,
            "probe_targets": ",".join(self.target_names),
        }
        if self.nuisance:
            out["nuisance"] = self.nuisance
        return out
