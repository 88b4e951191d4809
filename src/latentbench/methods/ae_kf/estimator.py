"""ae-kf as an estimator: encode every frame to a code, then the exact Kalman filter of the
state-space model of the codes.

`fit` trains with `latentbench.methods.ae_kf.train` (autoencoder, then least squares and EM on
the train codes); `filter` returns the filtered means and covariances of the latent state
x_t = [a_t, velocity] (so state NLL and coverage are scored), and `predict(k)` rolls the
learned (A, B, drift) open loop from the filtered means with the recorded controls. The
density is over codes, not pixels: log_evidence is None (bits/dim NaN).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from latentbench import kalman
from latentbench.config import ParamSpec, config_from_params, config_params
from latentbench.datatypes import FilterOutput, Observations, SplitData
from latentbench.errors import WorkError
from latentbench.estimators.base import Estimator
from latentbench.filtering import roll_each_start
from latentbench.methods.ae_kf.config import AEKFConfig
from latentbench.methods.ae_kf.model import AEKF
from latentbench.methods.ae_kf.train import load_ae_kf, train_ae_kf
from latentbench.online import PrefixOnline

__all__ = ["AEKFEstimator"]

_FILTER_CHUNK = 64  # trajectories encoded at a time


class AEKFEstimator(Estimator):
    """Autoencoder (broadcast decoder) codes with an exact Kalman filter on them."""

    name: ClassVar[str] = "ae-kf"
    description: ClassVar[str] = (
        "autoencoder (spatial broadcast decoder) + linear-Gaussian model and Kalman filter on "
        "its codes"
    )
    params: ClassVar[dict[str, ParamSpec]] = config_params(AEKFConfig)
    flush_denormal: ClassVar[bool] = True  # ELU activations underflow (see AEKFTrainer)
    config_class: ClassVar[type[AEKFConfig]] = AEKFConfig

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.config_for(0).validate()  # a bad setting is a usage error before any run starts
        self.model: AEKF | None = None

    def config_for(self, seed: int) -> AEKFConfig:
        """The training config these parameters describe."""
        return config_from_params(self.config_class, self.hparams, seed=int(seed))

    def skip(self, data_attrs: dict[str, Any]) -> str | None:
        """Decline frames smaller than 8 px (three stride-2 convolutions)."""
        size = int(data_attrs.get("image_size", 8))
        return None if size >= 8 else f"image_size {size} is smaller than 8"

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Train the autoencoder and fit the state-space model on the train split."""
        self.device = torch.device(device)
        cfg = self.config_for(seed)
        self.model = self._train(train.without_states(), val, cfg, device=device).model

    @staticmethod
    def _train(train: SplitData, val: SplitData, cfg: AEKFConfig, *, device: str) -> Any:
        """The trainer after training (val keeps its states: the per-epoch diagnostic probe)."""
        return train_ae_kf(train, val, cfg, device=device)

    @staticmethod
    def _load(path: Path, device: str) -> tuple[AEKF, Any]:
        return load_ae_kf(path, device)

    def load_checkpoint(self, path: Path, *, device: str) -> None:
        """Load a model written by `latentbench train ae-kf` onto `device` instead of fitting."""
        self.device = torch.device(device)
        self.model, _ = self._load(path, device)

    def _model(self) -> AEKF:
        if self.model is None:
            raise WorkError(f"method '{self.name}' used before fit")
        return self.model

    @torch.no_grad()
    def encode(self, obs: Observations) -> np.ndarray:
        """(N, T, code_dim) float64 codes of every frame."""
        model = self._model()
        parts = [
            model.encode(obs.images[i : i + _FILTER_CHUNK].to(self.device).float() / 255)
            for i in range(0, obs.n_traj, _FILTER_CHUNK)
        ]
        return torch.cat(parts).double().cpu().numpy()

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """Exact Kalman filter on the codes: means (N, T, d), covariances (N, T, d, d), float64;
        predict(k) -> (N, T - k, d). No pixel density."""
        params = self._model().lgssm()
        u = obs.controls.double().numpy()
        res = kalman.kalman_filter(params, self.encode(obs), u)
        means = torch.from_numpy(res.means)
        a, b = torch.from_numpy(params.A), torch.from_numpy(params.B)
        drift = torch.from_numpy(params.drift_or_zero())
        uu = torch.from_numpy(u)

        def predict(k: int) -> Tensor:
            """Open loop from every filtered mean with u_t .. u_{t+k-1}: (N, T - k, d)."""

            def step(s: Tensor, uj: Tensor) -> Tensor:
                return s @ a.T + uj @ b.T + drift

            return roll_each_start(means, uu, k, step)

        return FilterOutput(
            means=means,
            covariances=torch.from_numpy(np.array(res.covs)),  # writable copy of a broadcast
            predict=predict,
        )

    def online(self, seed: int) -> PrefixOnline:
        """The exact Kalman filter on the codes, one frame at a time."""
        return PrefixOnline(self, seed)

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(A (d, d), B (d, 1)) of the state-space model of the codes; None before fit."""
        if self.model is None:
            return None
        params = self.model.lgssm()
        return params.A, params.B
