"""NFPF: a normalizing-flow observation model with linear latent dynamics, filtered by a PF.

    x_t = A x_{t-1} + B u_{t-1} + q,  q ~ N(0, Q);   x_0 ~ N(mu_0, Sigma_0)
    log p(y_t | x_t) = log N(g^-1(y_t); mu_phi(x_t), diag sigma^2) + log |det J_{g^-1}(y_t)|

trained jointly from images and controls (`latentbench.train_nfpf`) and filtered with the
harness's bootstrap particle filter (`latentbench.filtering.particle_filter`). The flow runs
once per frame; only mu_phi runs per particle. The log-evidence is in nats of the dequantized
image density on [0, 1]^D (uniform dequantization drawn from the filter's seed).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from latentbench.data import SplitData
from latentbench.errors import UsageError
from latentbench.estimators.base import Estimator, FilterOutput, Observations, ParamSpec
from latentbench.filtering import open_loop_predict
from latentbench.train_nfpf import NFPFConfig, NFPFModel, load_nfpf, train_nfpf

__all__ = ["NFPFEstimator", "chunked_filter", "linear_matrices"]

# estimator parameter -> NFPFConfig field, where the names differ
_RENAMED = {"train_particles": "particles"}
_CHUNK_FLOATS = 2**25  # at most this many decoder outputs (N_chunk * M * D) per filter chunk


def chunked_filter(
    run: Callable[[Observations, torch.Generator], Any],
    obs: Observations,
    *,
    particles: int,
    n_dims: int,
    device: torch.device,
    seed: int,
    rollout: Callable[[Tensor, Tensor], Tensor],
) -> FilterOutput:
    """Filter (N, T) trajectories in chunks that bound memory; shared by NFPF and CNFPF.

    Arguments:
        run: `(sub-batch Observations on device, generator) -> PFResult` kept with particles.
        particles, n_dims: M and D = C*H*W, to size chunks (at most _CHUNK_FLOATS outputs).
        rollout: noise-free dynamics for the `predict(k)` hook.

    Returns:
        FilterOutput with means, particles, log_weights, log_evidence (nats), ess, predict.
    """
    gen = torch.Generator(device=device).manual_seed(seed)
    chunk = max(1, _CHUNK_FLOATS // (particles * n_dims))
    parts = []
    for a in range(0, obs.n_traj, chunk):
        sub = Observations(
            images=obs.images[a : a + chunk].to(device),
            controls=obs.controls[a : a + chunk].to(device),
        )
        parts.append(run(sub, gen))
    cat = {
        f: torch.cat([getattr(p, f) for p in parts]).cpu()
        for f in ("means", "particles", "log_weights", "log_evidence", "ess")
    }
    return FilterOutput(
        means=cat["means"],
        particles=cat["particles"],
        log_weights=cat["log_weights"],
        log_evidence=cat["log_evidence"].double(),
        ess=cat["ess"],
        predict=open_loop_predict(
            rollout, cat["particles"], cat["log_weights"], obs.controls.cpu(), device=device
        ),
    )


def linear_matrices(dyn: Any) -> tuple[np.ndarray, np.ndarray]:
    """(A (d, d), B (d, 1)) of LinearDynamics as float64 numpy; state-dependent ones at mu_0."""
    with torch.no_grad():
        A, B = dyn.matrices(dyn.mu0 if dyn.net is not None else None)
    return A.detach().double().cpu().numpy(), B.detach().double().cpu().numpy()


class NFPFEstimator(Estimator):
    """Normalizing-flow particle filter (the NFPF report's method)."""

    name: ClassVar[str] = "nfpf"
    description: ClassVar[str] = (
        "Glow image flow with a state-conditioned Gaussian base and linear latent dynamics, "
        "trained with a differentiable PF bound, filtered by a bootstrap PF"
    )
    params: ClassVar[dict[str, ParamSpec]] = {
        "particles": ParamSpec(1000, "particles of the bootstrap filter at test time"),
        "epochs": ParamSpec(20, "training epochs (raise on bigger presets)"),
        "window": ParamSpec(16, "frames per training window"),
        "batch": ParamSpec(16, "windows per training step"),
        "train_particles": ParamSpec(16, "particles of the training particle filter"),
        "latent_dim": ParamSpec(4, "latent dimension d"),
        "lr": ParamSpec(2e-3, "Adam learning rate"),
        "proposal": ParamSpec("encoder", "training PF proposal", ("encoder", "bootstrap")),
        "flow_warmup": ParamSpec(10, "epochs with the Glow blocks held at identity"),
        "beta_start": ParamSpec(0.3, "initial likelihood temperature (annealed to 1)"),
        "beta_epochs": ParamSpec(8, "epochs to anneal the temperature to 1"),
        "dynamics": ParamSpec("global", "(A, B) global or state-dependent", ("global", "state")),
        "constraint": ParamSpec("none", "constraint on A", ("none", "frobenius", "spectral")),
        "ctrb_weight": ParamSpec(0.0, "weight of the controllability penalty"),
        "filter_proposal": ParamSpec(
            "bootstrap", "test-time proposal (encoder: diagnostic only)", ("bootstrap", "encoder")
        ),
    }

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.model: NFPFModel | None = None
        self.history: list[dict[str, float]] = []

    def config(self, seed: int) -> NFPFConfig:
        """The training config these parameters describe."""
        names = {f.name for f in dataclasses.fields(NFPFConfig)}
        kw: dict[str, Any] = {_RENAMED.get(k, k): v for k, v in self.hparams.items()}
        return NFPFConfig(**{k: v for k, v in kw.items() if k in names}, seed=seed)

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Train from train windows (images and controls only); val for diagnostics."""
        self.device = torch.device(device)
        self.model = train_nfpf(train.without_states(), val, self.config(seed), device=device)
        self.history = list(getattr(self.model, "history", []))

    def load_checkpoint(self, path: Path) -> None:
        """Load a model written by `latentbench train nfpf` instead of fitting."""
        self.model, state = load_nfpf(Path(path), str(self.device))
        self.history = list(state.get("history", []))

    def _require(self) -> NFPFModel:
        if self.model is None:
            raise UsageError("nfpf: fit or load_checkpoint before filter")
        return self.model

    @torch.no_grad()
    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """Bootstrap PF over (N, T) trajectories with the learned flow likelihood."""
        model = self._require().eval()
        torch.set_flush_denormal(True)
        m = int(self.hparams["particles"])
        return chunked_filter(
            lambda sub, gen: model.evidence(
                sub,
                particles=m,
                generator=gen,
                keep=True,
                proposal=self.hparams["filter_proposal"] == "encoder",
            ),
            obs,
            particles=m,
            n_dims=model.flow.n_dims,
            device=self.device,
            seed=seed,
            rollout=model.dynamics.rollout,
        )

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(A (d, d), B (d, 1)); for state-dependent dynamics, evaluated at x = mu_0."""
        return linear_matrices(self._require().dynamics)

    def extra_columns(self) -> dict[str, Any]:
        """Final validation bits/dim and training throughput, from the training history."""
        if not self.history:
            return {}
        last = self.history[-1]
        return {
            "nfpf_val_bpd": float(last.get("val_bpd", float("nan"))),
            "nfpf_train_frames_per_s": float(last.get("frames_per_s", float("nan"))),
        }
