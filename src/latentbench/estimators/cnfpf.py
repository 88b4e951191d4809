"""CNFPF: the NFPF model filtered with a learned conditional-normalizing-flow proposal.

    x~_t ~ p(x_t | x_{t-1}, u_{t-1}),  x_t = G(x~_t; e(y_t), x_{t-1}, u_{t-1})
    w_t ∝ p(y_t | x_t) p(x_t | x_{t-1}, u_{t-1}) / q(x_t | x_{t-1}, u_{t-1}, y_t)

p(y | x) and the linear dynamics are NFPF's (`latentbench.train_nfpf`), optionally with a
conditional-flow transition on top (``dynamics=flow``); G and e are in
`latentbench.models.proposal`; training in `latentbench.train_cnfpf`. The filter is the harness's
`latentbench.filtering.particle_filter` with ``proposal=``; the image flow and the encoder run
once per frame. ``filter_proposal=prior`` filters the same model with the bootstrap PF.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from latentbench.data import SplitData
from latentbench.errors import UsageError
from latentbench.estimators.base import Estimator, FilterOutput, Observations, ParamSpec
from latentbench.estimators.nfpf import chunked_filter, linear_matrices
from latentbench.train_cnfpf import CNFPFConfig, CNFPFModel, load_cnfpf, train_cnfpf

__all__ = ["CNFPFEstimator"]

_RENAMED = {"train_particles": "particles"}  # estimator parameter -> CNFPFConfig field


class CNFPFEstimator(Estimator):
    """Particle filter with a conditional normalizing-flow proposal (Chen, Wen & Li 2021)."""

    name: ClassVar[str] = "cnfpf"
    description: ClassVar[str] = (
        "NFPF's flow likelihood and dynamics, filtered with a learned conditional-flow proposal "
        "q(x_t | x_t-1, u, y_t), trained end to end by the differentiable PF bound"
    )
    params: ClassVar[dict[str, ParamSpec]] = {
        "particles": ParamSpec(1000, "particles of the filter at test time"),
        "epochs": ParamSpec(6, "training epochs with the proposal"),
        "nfpf_epochs": ParamSpec(10, "epochs of NFPF pre-training (without init_checkpoint)"),
        "nfpf_flow_warmup": ParamSpec(5, "NFPF pre-training epochs with the Glow at identity"),
        "window": ParamSpec(16, "frames per training window"),
        "batch": ParamSpec(16, "windows per training step"),
        "train_particles": ParamSpec(16, "particles of the training particle filter"),
        "latent_dim": ParamSpec(4, "latent dimension d"),
        "lr": ParamSpec(2e-3, "Adam learning rate of the proposal"),
        "model_lr": ParamSpec(0.5, "learning-rate factor of the NFPF parameters"),
        "freeze_model": ParamSpec(False, "learn only the proposal (NFPF model fixed)"),
        "dynamics": ParamSpec("linear", "NFPF's linear dynamics or a flow", ("linear", "flow")),
        "flow_layers": ParamSpec(4, "coupling layers of each vector flow"),
        "init_checkpoint": ParamSpec("", "NFPF checkpoint to start from ('' pre-trains one)"),
        "filter_proposal": ParamSpec(
            "flow", "test-time proposal (prior: bootstrap PF, same model)", ("flow", "prior")
        ),
    }

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.model: CNFPFModel | None = None

    def config(self, seed: int) -> CNFPFConfig:
        """The training config these parameters describe."""
        names = {f.name for f in dataclasses.fields(CNFPFConfig)}
        kw: dict[str, Any] = {_RENAMED.get(k, k): v for k, v in self.hparams.items()}
        return CNFPFConfig(**{k: v for k, v in kw.items() if k in names}, seed=seed)

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Train from train windows (images and controls only); val for diagnostics."""
        self.device = torch.device(device)
        init = str(self.hparams["init_checkpoint"])
        self.model = train_cnfpf(
            train.without_states(),
            val,
            self.config(seed),
            dataset_checksum="",
            out=None,
            resume=False,
            device=device,
            progress=False,
            init_checkpoint=Path(init) if init else None,
        )

    def load_checkpoint(self, path: Path) -> None:
        """Load a model written by `latentbench train cnfpf` instead of fitting."""
        self.model, _ = load_cnfpf(Path(path), str(self.device))

    def _require(self) -> CNFPFModel:
        if self.model is None:
            raise UsageError("cnfpf: fit or load_checkpoint before filter")
        return self.model

    @torch.no_grad()
    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """PF over (N, T) trajectories with the learned proposal (or the prior)."""
        model = self._require().eval()
        torch.set_flush_denormal(True)
        m = int(self.hparams["particles"])
        use = self.hparams["filter_proposal"] == "flow"
        return chunked_filter(
            lambda sub, gen: model.evidence(
                sub, particles=m, generator=gen, proposal=use, keep=True
            ),
            obs,
            particles=m,
            n_dims=model.nfpf.flow.n_dims,
            device=self.device,
            seed=seed,
            rollout=model.rollout,
        )

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(A (d, d), B (d, 1)) of the linear part (the flow dynamics start from it)."""
        return linear_matrices(self._require().nfpf.dynamics)

    def extra_columns(self) -> dict[str, Any]:
        """Final validation bits/dim and ESS (proposal and bootstrap) of the training history."""
        hist = self._require().history
        if not hist:
            return {}
        keys = ("val_bpd", "val_ess", "val_bpd_bootstrap", "val_ess_bootstrap")
        return {f"cnfpf_{k}": float(hist[-1].get(k, float("nan"))) for k in keys}
