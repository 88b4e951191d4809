"""The Kalman filter on an autoencoder's codes, as an estimator: the base of ae-kf and SINDy-AE.

`fit` trains the method's trainer (the autoencoder, then the model of its codes); `filter`
encodes every frame and returns the exact Kalman filter's means and covariances of the latent
state x_t = [a_t, velocity] (so state NLL and coverage are scored; a missing frame's code gets
no update: the filter predicts through it), and `predict(k)` rolls the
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
from latentbench.datatypes import FilterOutput, Observations, SplitData
from latentbench.errors import WorkError
from latentbench.estimators.base import Estimator
from latentbench.filtering import roll_each_start
from latentbench.methods.ae_kf.model import AEKF
from latentbench.model_cache import train_shared
from latentbench.online import KalmanOnline
from latentbench.training import load_with, train_with

__all__ = ["CodeKalmanEstimator"]

_FILTER_CHUNK = 64  # trajectories encoded at a time


class CodeKalmanEstimator(Estimator):
    """An autoencoder's codes with the exact Kalman filter of a linear-Gaussian model of them;
    a subclass sets `name`, `description`, `params`, `config_class` and `trainer_class` (whose
    model is an `AEKF` or a subclass of it)."""

    flush_denormal: ClassVar[bool] = True  # ELU activations underflow (see AutoencoderTrainer)

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.config(0).validate()  # a bad setting is a usage error before any run starts
        self.model: AEKF | None = None

    def skip(self, data_attrs: dict[str, Any]) -> str | None:
        """Decline frames smaller than 8 px (three stride-2 convolutions)."""
        size = int(data_attrs.get("image_size", 8))
        return None if size >= 8 else f"image_size {size} is smaller than 8"

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Train the autoencoder and fit the state-space model on the train split. In a
        compare the training goes through the compare's model folder (`latentbench.model_cache`):
        once for every row that trains the same model (ae-kf's is NFPF's staged start), and
        checkpointed there after every epoch, so that `--resume` after a killed compare
        continues it from its last finished epoch."""
        self.device = torch.device(device)
        assert self.trainer_class is not None
        # val keeps its states: the per-epoch diagnostic probe
        cfg = self.config(seed)
        if self.cache_dir is not None:
            # the shared model is the unfloored one (NFPF's start); the floor is `finish`'s
            # last step and changes Q only, so flooring here gives training alone's model
            model, _, _, self.reused_fit_s = train_shared(
                self.trainer_class, train.without_states(), val, cfg.unfloored(),
                self.cache_dir, device=device,
            )  # fmt: skip
            if cfg.q_floor > 0:
                model.set_lgssm(kalman.with_q_floor(model.lgssm(), cfg.q_floor))
            # the filter's start under the final model, as `finish` sets it in training alone
            # (a model cached before the start existed gets it here too)
            model.set_segment_start(train.without_states(), device)
            self.model = model
            return
        trainer = train_with(self.trainer_class, train.without_states(), val, cfg, device=device)
        self.model = trainer.model  # type: ignore[assignment]

    def load_checkpoint(self, path: Path, *, device: str) -> None:
        """Load a model written by `latentbench train NAME` onto `device` instead of fitting."""
        assert self.trainer_class is not None
        self.device = torch.device(device)
        self.model, _ = load_with(self.trainer_class, path, device)  # type: ignore[assignment]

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
        params = self._model().filter_lgssm()
        u = obs.controls.double().numpy()
        seen = None if obs.observed is None else obs.observed.numpy()
        res = kalman.kalman_filter(params, self.encode(obs), u, observed=seen)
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

    def online(self, seed: int) -> KalmanOnline:
        """The exact Kalman filter on the codes, one frame at a time at a constant cost."""
        zero = torch.zeros(1, 1, 1)

        def observe(image: Tensor) -> np.ndarray:
            return self.encode(Observations(image[None, None], zero))[0, 0]

        return KalmanOnline(self._model().filter_lgssm(), observe)

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(A (d, d), B (d, 1)) of the state-space model of the codes; None before fit."""
        if self.model is None:
            return None
        params = self.model.lgssm()
        return params.A, params.B
