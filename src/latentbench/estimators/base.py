"""The estimator plug-in interface (DESIGN.md section 4).

An estimator owns only `fit` and `filter`. It sees images and controls; true states are given
only to an estimator whose class sets `needs_states = True` (the oracle), and the train split's
states (never val, probe or test states) to one that sets `needs_train_states = True` (a
supervised readout); the harness enforces that by stripping them from everything else.
Scoring, timing and seeding belong to the harness (`latentbench.runner`).

Shapes: N trajectories, T steps, C x H x W images, d the method's own latent dimension,
M particles, S = 4 true-state dimensions.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from latentbench.errors import UsageError

if TYPE_CHECKING:
    from latentbench.data import SplitData

__all__ = ["Observations", "FilterOutput", "Estimator", "ParamSpec", "ParamValue"]

ParamValue = int | float | str | bool


@dataclass
class Observations:
    """Test-time inputs: fixed-length trajectories of images and controls.

    Attributes:
        images: (N, T, C, H, W) uint8 frames.
        controls: (N, T, 1) float32; controls[:, t] is the control u_t applied after frame t
            (the push direction, -1 or +1; 0 after an episode's last frame).
        states: (N, T, 4) float64 true states, or None. Only an estimator with
            `needs_states = True` ever receives them.
    """

    images: Tensor
    controls: Tensor
    states: Tensor | None = None

    def __post_init__(self) -> None:
        if self.images.ndim != 5:
            raise UsageError(
                f"images must be (N, T, C, H, W), got shape {tuple(self.images.shape)}"
            )
        n, t = self.images.shape[:2]
        if tuple(self.controls.shape) != (n, t, 1):
            raise UsageError(
                f"controls must be (N, T, 1) = ({n}, {t}, 1), got {tuple(self.controls.shape)}"
            )
        if self.states is not None and tuple(self.states.shape) != (n, t, 4):
            raise UsageError(f"states must be ({n}, {t}, 4), got {tuple(self.states.shape)}")

    @property
    def n_traj(self) -> int:
        return int(self.images.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.images.shape[1])

    def without_states(self) -> Observations:
        """The same observations with the true states removed."""
        return Observations(images=self.images, controls=self.controls, states=None)

    def float_images(self, device: torch.device | str | None = None) -> Tensor:
        """Images as float32 in [0, 1] on `device`: (N, T, C, H, W)."""
        return self.images.to(device).float().div_(255.0)


@dataclass
class FilterOutput:
    """What `Estimator.filter` returns: the per-step posterior in the method's latent space.

    Optional fields are None where the method has no such quantity, never a fake value.

    Attributes:
        means: (N, T, d) filtered posterior means E[z_t | y_0:t, u].
        particles: (N, T, M, d) weighted particles, or None.
        log_weights: (N, T, M) normalized log weights of `particles`, or None.
        covariances: (N, T, d, d) posterior covariances (Gaussian methods), or None.
        log_evidence: (N,) log p(y_0:T-1 | u) in nats of the dequantized image density on
            [0, 1]^D, where the method has a real density; else None.
        ess: (N, T) effective sample size, for particle methods; else None.
        predict: optional open-loop prediction hook: `predict(k)` returns (N, T - k, d), the mean
            prediction of z_{t+k} from the posterior at t, rolling the learned dynamics with the
            recorded controls u_t .. u_{t+k-1}, for every t in [0, T - k).
    """

    means: Tensor
    particles: Tensor | None = None
    log_weights: Tensor | None = None
    covariances: Tensor | None = None
    log_evidence: Tensor | None = None
    ess: Tensor | None = None
    predict: Callable[[int], Tensor] | None = None

    def validate(self, n: int, t: int) -> None:
        """Check shapes and finiteness against N = n trajectories of T = t steps."""
        if self.means.ndim != 3 or tuple(self.means.shape[:2]) != (n, t):
            raise ValueError(f"means must be ({n}, {t}, d), got {tuple(self.means.shape)}")
        d = self.means.shape[2]
        if not torch.isfinite(self.means).all():
            raise ValueError("filter returned non-finite posterior means")
        if (self.particles is None) != (self.log_weights is None):
            raise ValueError("particles and log_weights must be given together")
        if self.particles is not None and self.log_weights is not None:
            if self.particles.ndim != 4 or tuple(self.particles.shape[:2]) != (n, t):
                raise ValueError(f"particles must be ({n}, {t}, M, {d})")
            m = self.particles.shape[2]
            if tuple(self.log_weights.shape) != (n, t, m):
                raise ValueError(f"log_weights must be ({n}, {t}, {m})")
        if self.covariances is not None and tuple(self.covariances.shape) != (n, t, d, d):
            raise ValueError(f"covariances must be ({n}, {t}, {d}, {d})")
        if self.log_evidence is not None:
            if tuple(self.log_evidence.shape) != (n,):
                raise ValueError(f"log_evidence must be ({n},)")
            if not torch.isfinite(self.log_evidence).all():
                raise ValueError("filter returned a non-finite log-evidence")


@dataclass
class ParamSpec:
    """A declared estimator parameter: its default and a one-line help text."""

    default: ParamValue
    help: str = ""
    choices: tuple[ParamValue, ...] | None = None


class Estimator(abc.ABC):
    """Base class of every estimator.

    Subclasses set `name`, `description` and `params` (name -> ParamSpec) and implement `fit` and
    `filter`. Parameters arrive in `__init__` already parsed and validated (see
    `latentbench.registry`) as `self.params`.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    params: ClassVar[dict[str, ParamSpec]] = {}
    needs_states: ClassVar[bool] = False
    #: a supervised oracle: the harness gives it the TRAIN split with states, but val, the
    #: probe segments and the test segments without (ignored when needs_states is True)
    needs_train_states: ClassVar[bool] = False

    def __init__(self, **params: ParamValue) -> None:
        unknown = sorted(set(params) - set(self.params))
        if unknown:
            known = ", ".join(sorted(self.params)) or "none"
            raise UsageError(
                f"unknown parameter {', '.join(unknown)} for method {self.name!r}; "
                f"known parameters: {known}"
            )
        self.hparams: dict[str, ParamValue] = {k: s.default for k, s in self.params.items()}
        self.hparams.update(params)
        for key, spec in self.params.items():
            if spec.choices is not None and self.hparams[key] not in spec.choices:
                raise UsageError(
                    f"parameter {key}={self.hparams[key]!r} of method {self.name!r} must be one "
                    f"of {', '.join(map(str, spec.choices))}"
                )
        self.device: torch.device = torch.device("cpu")

    @abc.abstractmethod
    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Learn from the train split (val for early stopping / diagnostics only)."""

    @abc.abstractmethod
    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """Filter test trajectories: (N, T, ...) observations to a FilterOutput."""

    def skip(self, data_attrs: dict[str, Any]) -> str | None:
        """Return a reason to decline this dataset (becomes a 'skipped' row), or None."""
        return None

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(A (d, d), B (d, 1)) of the learned linear dynamics, where the method has them."""
        return None

    def extra_columns(self) -> dict[str, ParamValue]:
        """Method-specific CSV columns (e.g. discovered equations), added after the schema."""
        return {}

    def load_checkpoint(self, path: Path) -> None:
        """Load trained parameters instead of fitting (`compare --checkpoint NAME=PATH`)."""
        raise UsageError(f"method {self.name!r} does not load checkpoints")
