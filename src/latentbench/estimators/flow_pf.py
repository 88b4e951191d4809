"""The base of the particle-filter estimators on NFPF's flow likelihood (`nfpf`, `cnfpf`).

A subclass says how its test-time filter is built (`flow_model`, `evidence`, `filter_parts`,
`use_rao_blackwell`) and how it trains (`fit`, `trainer_class`); this class filters with it
(`latentbench.filtering.chunked_filter`), steps it online, loads checkpoints and reports the
dynamics and the last epoch's numbers, the same way for both.

The flow runs once per frame; only mu_phi runs per particle. The log-evidence is in nats of the
dequantized image density on [0, 1]^D (uniform dequantization drawn from the filter's seed).
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from latentbench.config import ParamSpec
from latentbench.datatypes import FilterOutput, Observations
from latentbench.errors import UsageError
from latentbench.estimators.base import Estimator
from latentbench.filtering import PFResult, chunked_filter
from latentbench.methods.nfpf.model import DEQUANT_SEED_OFFSET, FlowOnline, NFPFModel
from latentbench.methods.nfpf.rao_blackwell import mixture_covariance
from latentbench.online import OnlineFilter
from latentbench.torch_settings import flush_denormal
from latentbench.training import load_with

__all__ = ["FlowPFEstimator", "PARTICLES"]

#: the test-time particle count, a parameter of every particle-filter estimator
PARTICLES = ParamSpec(1000, "particles of the filter at test time")


class FlowPFEstimator(Estimator):
    """A particle filter weighted by NFPF's flow likelihood; `params` must hold `particles`."""

    flush_denormal: ClassVar[bool] = True
    #: (CSV column, history key) of the last epoch's numbers reported in extra_columns
    extra_keys: ClassVar[tuple[tuple[str, str], ...]] = ()

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.model: Any = None  # the trainer's model (NFPFModel, or CNFPF's around one)
        self.history: list[dict[str, float]] = []

    @abc.abstractmethod
    def flow_model(self) -> NFPFModel:
        """The NFPF model whose flow and linear dynamics the filter uses."""

    @abc.abstractmethod
    def use_rao_blackwell(self) -> bool:
        """Whether the test filter is the Rao-Blackwellized one (particles over the position)."""

    @abc.abstractmethod
    def evidence(
        self,
        sub: Observations,
        gen: torch.Generator,
        particles: int,
        dequant: torch.Generator | None = None,
    ) -> PFResult:
        """The test-time particle filter on one chunk of trajectories, particles kept."""

    @abc.abstractmethod
    def filter_parts(self, generator: torch.Generator) -> tuple[Any, Any, Any]:
        """The test filter's (transition, initial or None, proposal parts or None), built on
        one generator: what `online` steps with."""

    def load_checkpoint(self, path: Path, *, device: str) -> None:
        """Load a model written by `latentbench train NAME` onto `device` instead of fitting."""
        assert self.trainer_class is not None
        self.device = torch.device(device)
        self.model, ckpt = load_with(self.trainer_class, Path(path), device)
        self.history = list(ckpt.state.get("history", []))

    def require_model(self) -> Any:
        """The trained model (UsageError before `fit` or `load_checkpoint`)."""
        if self.model is None:
            raise UsageError(f"{self.name}: fit or load_checkpoint before filter")
        return self.model

    def online(self, seed: int) -> OnlineFilter:
        """The test-time particle filter one frame at a time: `filter`'s means on CPU."""
        self.require_model().eval()
        # FlowOnline asks for the three with one generator per reset: build them once
        parts = functools.lru_cache(maxsize=1)(self.filter_parts)
        model = self.flow_model()

        def initial(gen: torch.Generator) -> Any:
            got = parts(gen)[1]
            return model.dynamics.initial(gen) if got is None else got

        return FlowOnline(
            model,
            particles=int(self.hparams["particles"]),
            seed=seed,
            device=self.device,
            transition=lambda g: parts(g)[0],
            proposals=lambda g: parts(g)[2],
            initial=initial,
        )

    @torch.no_grad()
    def filter(
        self, obs: Observations, *, seed: int, dequant_seed: int | None = None
    ) -> FilterOutput:
        """Particle filter over (N, T) trajectories with the learned flow likelihood.

        ``dequant_seed`` fixes the dequantization noise (None: drawn from `seed`'s own stream),
        so that filters with different seeds see the same dequantized images (the particle
        sweep's log-evidence variance is then the filter's alone)."""
        model = self.require_model().eval()
        m = int(self.hparams["particles"])
        with flush_denormal():
            out = chunked_filter(
                lambda sub, gen, dequant: self.evidence(sub, gen, m, dequant),
                obs,
                particles=m,
                n_dims=self.flow_model().flow.n_dims,
                device=self.device,
                seed=seed,
                rollout=model.rollout,
                dequant_offset=DEQUANT_SEED_OFFSET,
                dequant_seed=dequant_seed,
            )
        if not self.use_rao_blackwell():
            return out
        # the particles are conditional means m_i; the posterior is sum_i W_i N(m_i, P_t)
        assert out.particles is not None and out.log_weights is not None
        cov = mixture_covariance(
            out.particles, out.log_weights, self.flow_model().position_kalman()
        )
        return dataclasses.replace(out, particles=None, log_weights=None, covariances=cov)

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(A (d, d), B (d, 1)) of the linear dynamics; state-dependent ones at x = mu_0."""
        return self.flow_model().dynamics.numpy_matrices()

    def extra_columns(self) -> dict[str, Any]:
        """The last epoch's numbers (`extra_keys`) from the training history."""
        if not self.history:
            return {}
        last = self.history[-1]
        return {col: float(last.get(key, float("nan"))) for col, key in self.extra_keys}
