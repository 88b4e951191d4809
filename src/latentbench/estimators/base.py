"""The estimator plug-in interface (docs/design.md section 4).

An estimator owns only `fit` and `filter`. It sees images and controls; true states are given
only to an estimator whose class sets `needs_states = True` (the oracle), and the train split's
states (never val, probe or test states) to one that sets `needs_train_states = True` (a
supervised readout); the harness enforces that by stripping them from everything else.
Scoring, timing and seeding belong to the harness (`latentbench.runner`). The data types it
takes and returns (`Observations`, `FilterOutput`, `SplitData`) live in `latentbench.datatypes`
and are re-exported here for plug-in authors.

Shapes: N trajectories, T steps, C x H x W images, d the method's own latent dimension,
M particles, S = 4 true-state dimensions.
"""

from __future__ import annotations

import abc
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch

from latentbench.config import ParamSpec, ParamValue, config_from_params
from latentbench.datatypes import FilterOutput, Observations, SplitData
from latentbench.errors import UsageError

if TYPE_CHECKING:
    from latentbench.online import OnlineFilter
    from latentbench.training import Trainer

__all__ = [
    "Observations",
    "FilterOutput",
    "SplitData",
    "Estimator",
    "ParamSpec",
    "ParamValue",
]


class Estimator(abc.ABC):
    """Base class of every estimator.

    Subclasses set `name`, `description` and `params` (name -> ParamSpec) and implement `fit` and
    `filter`. Parameters arrive in `__init__` already parsed and validated (see
    `latentbench.registry`) as `self.hparams` (every parameter, defaults filled in).

    A learned method also sets `config_class` (its settings dataclass, fields made with
    `latentbench.config.option`) and `trainer_class` (its `latentbench.training.Trainer`): with
    both, `latentbench train NAME` trains it and `config(seed)` gives its training settings;
    that holds for entry-point plug-ins as for the built-ins.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""  #: one line (at most ~60 characters: `latentbench list`)
    params: ClassVar[dict[str, ParamSpec]] = {}
    needs_states: ClassVar[bool] = False
    #: the harness runs fit, filter and scoring with denormal floats flushed to zero
    flush_denormal: ClassVar[bool] = False
    #: a supervised oracle: the harness gives it the TRAIN split with states, but val, the
    #: probe segments and the test segments without (ignored when needs_states is True)
    needs_train_states: ClassVar[bool] = False
    #: draw the run seed as the run of this method would (a method that trains another's model
    #: as its first stage then trains the very model that method's row trains, and may reuse it)
    seed_as: ClassVar[str | None] = None
    #: seconds of fit and scoring one run of this method takes on the standard preset, on one
    #: core, beyond any model it reuses from `seed_as`'s run (the published standard results):
    #: `compare` starts the longest runs first; None (unknown, a plug-in) starts first of all
    standard_cost_s: ClassVar[float | None] = None
    #: a learned method's settings dataclass and trainer (None: nothing to train)
    config_class: ClassVar[type | None] = None
    trainer_class: ClassVar[type[Trainer] | None] = None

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
        #: a folder for models shared by the runs of one compare (`latentbench.model_cache`),
        #: set by the harness before `fit`; None outside a local compare
        self.cache_dir: Path | None = None
        #: seconds of training that `fit` reused from `cache_dir` instead of running; the
        #: harness adds them to fit_s, so that the cost column is the method's full cost
        self.reused_fit_s: float = 0.0

    def config(self, seed: int) -> Any:
        """The training settings (`config_class`) these parameters describe, with `seed`."""
        if self.config_class is None:
            raise UsageError(f"method {self.name!r} has no training settings")
        return config_from_params(self.config_class, self.hparams, seed=int(seed))

    @classmethod
    def training_report(cls, trainer: Any, split: SplitData) -> str:
        """Lines `latentbench train` prints after training, for a train split with true states
        (a diagnostic, never a training signal); "" (the default) for none."""
        return ""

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

    def online(self, seed: int) -> OnlineFilter | None:
        """The test-time filter one frame at a time (`latentbench.online.OnlineFilter`), for
        the closed-loop control experiment; None (the default) where the method has none.

        Stepping it through a recorded trajectory must give the means `filter(obs, seed=seed)`
        gives for that trajectory. It receives true states only if `needs_states` is set.
        """
        return None

    def extra_columns(self) -> dict[str, ParamValue]:
        """Method-specific CSV columns (e.g. discovered equations), added after the schema."""
        return {}

    def load_checkpoint(self, path: Path, *, device: str) -> None:
        """Load trained parameters onto `device` instead of fitting (`compare --checkpoint`)."""
        raise UsageError(f"method {self.name!r} does not load checkpoints")
