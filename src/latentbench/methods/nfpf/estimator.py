"""NFPF as an estimator: `fit` trains with `latentbench.methods.nfpf.train`, `filter` runs a
particle filter (`latentbench.filtering`) with the learned flow likelihood: the bootstrap PF, the
training proposal's (`filter_proposal=encoder`), or the Rao-Blackwellized filter over the
position (`rao_blackwell`, `rao_blackwell.py`; with the defaults, the staged recipe, all three are
`auto`matic).

The flow runs once per frame; only mu_phi runs per particle. The log-evidence is in nats of the
dequantized image density on [0, 1]^D (uniform dequantization drawn from the filter's seed).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from latentbench.config import ParamSpec, config_from_params, config_params
from latentbench.datatypes import FilterOutput, Observations, SplitData
from latentbench.errors import UsageError
from latentbench.estimators.base import Estimator
from latentbench.filtering import PFResult, chunked_filter
from latentbench.methods.nfpf.config import NFPFConfig
from latentbench.methods.nfpf.model import DEQUANT_SEED_OFFSET, FlowOnline, NFPFModel
from latentbench.methods.nfpf.rao_blackwell import mixture_covariance
from latentbench.methods.nfpf.train import load_nfpf, shared_nfpf, train_nfpf
from latentbench.online import OnlineFilter
from latentbench.torch_settings import flush_denormal

__all__ = ["NFPFEstimator"]


class NFPFEstimator(Estimator):
    """Normalizing-flow particle filter (the NFPF report's method)."""

    name: ClassVar[str] = "nfpf"
    description: ClassVar[str] = (
        "Glow image flow with a state-conditioned Gaussian base and linear latent dynamics, "
        "trained with a differentiable PF bound or staged from ae-kf's codes, filtered by a PF"
    )
    flush_denormal: ClassVar[bool] = True
    params: ClassVar[dict[str, ParamSpec]] = {
        "particles": ParamSpec(1000, "particles of the bootstrap filter at test time"),
        "filter_proposal": ParamSpec(
            "auto",
            "test-time proposal: bootstrap, encoder (the training proposal: the codes proposal "
            "with proposal=codes), or auto (encoder for proposal=codes, else bootstrap)",
            ("auto", "bootstrap", "encoder"),
        ),
        "rao_blackwell": ParamSpec(
            "auto",
            "test-time filter with particles over the position p only and an exact Kalman "
            "filter for the rest: on (needs base_input=position, dynamics=global), off, or auto "
            "(on where the model allows it)",
            ("auto", "on", "off"),
        ),
        **config_params(NFPFConfig),
    }

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.model: Any = None  # NFPFModel here, CNFPFModel in the subclass
        self.history: list[dict[str, float]] = []

    #: the config dataclass and its load function (CNFPF sets its own)
    config_class: ClassVar[type] = NFPFConfig
    load_fn: ClassVar[Callable[..., Any]] = staticmethod(load_nfpf)
    #: (CSV column, history key) of the last epoch's numbers reported in extra_columns
    extra_keys: ClassVar[tuple[tuple[str, str], ...]] = (
        ("nfpf_val_bpd", "val_bpd"),
        ("nfpf_train_frames_per_s", "frames_per_s"),
    )

    def config(self, seed: int) -> Any:
        """The training config these parameters describe."""
        return config_from_params(self.config_class, self.hparams, seed=seed)

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Train from train windows (images and controls only); val for diagnostics. In a
        compare (`cache_dir` set) the model is shared with the runs that train the same one
        (CNFPF's pre-training of this replicate)."""
        self.device = torch.device(device)
        train, cfg = train.without_states(), self.config(seed)
        if self.cache_dir is None:
            trainer = train_nfpf(train, val, cfg, device=device)
            self.model, self.history = trainer.model, trainer.history
            return
        self.model, ckpt, fit_s, reused = shared_nfpf(
            train, val, cfg, self.cache_dir, device=device
        )
        self.history = list(ckpt.state.get("history", []))
        self.reused_fit_s = fit_s if reused else 0.0

    def load_checkpoint(self, path: Path, *, device: str) -> None:
        """Load a model written by `latentbench train` onto `device` instead of fitting."""
        self.device = torch.device(device)
        self.model, ckpt = self.load_fn(Path(path), device)
        self.history = list(ckpt.state.get("history", []))

    def use_proposal(self) -> bool:
        """Whether the test filter uses the training proposal (`filter_proposal`)."""
        choice = self.hparams["filter_proposal"]
        if choice == "auto":
            return bool(self.flow_model().cfg.proposal == "codes")
        return bool(choice == "encoder")

    def use_rao_blackwell(self) -> bool:
        """Whether the test filter is the Rao-Blackwellized one (`rao_blackwell`)."""
        choice = self.hparams.get("rao_blackwell", "off")
        if choice == "auto":
            cfg = self.flow_model().cfg
            return bool(cfg.allows_rao_blackwell())
        return bool(choice == "on")

    def _require(self) -> Any:
        if self.model is None:
            raise UsageError(f"{self.name}: fit or load_checkpoint before filter")
        return self.model

    def flow_model(self) -> NFPFModel:
        """The NFPF model whose flow and linear dynamics the filter uses."""
        return self._require()

    def evidence(
        self,
        sub: Observations,
        gen: torch.Generator,
        particles: int,
        dequant: torch.Generator | None = None,
    ) -> PFResult:
        """The test-time particle filter on one chunk, particles kept."""
        return self._require().evidence(
            sub,
            particles=particles,
            generator=gen,
            keep=True,
            proposal=self.use_proposal(),
            dequant_generator=dequant,
            rao_blackwell=self.use_rao_blackwell(),
        )

    def filter_parts(self, generator: torch.Generator) -> tuple[Any, Any, Any]:
        """The test filter's (transition, initial or None, proposal parts or None), built on
        one generator: what `online` steps with."""
        return self.flow_model().filter_parts(
            generator, proposal=self.use_proposal(), rao_blackwell=self.use_rao_blackwell()
        )

    def online(self, seed: int) -> OnlineFilter:
        """The test-time particle filter one frame at a time: `filter`'s means on CPU."""
        self._require().eval()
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
        model = self._require().eval()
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
        """The last epoch's validation numbers (`extra_keys`) from the training history."""
        if not self.history:
            return {}
        last = self.history[-1]
        return {col: float(last.get(key, float("nan"))) for col, key in self.extra_keys}
