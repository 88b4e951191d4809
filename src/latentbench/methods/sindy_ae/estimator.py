"""The SINDy autoencoder as an estimator (Champion, Lusch, Kutz & Brunton 2019).

`fit` trains with `latentbench.methods.sindy_ae.train`; `filter` encodes every frame to z_t
(optionally blended with the SINDy model's one-step prediction, param `smooth`), and
`predict(k)` rolls the sparse model open loop with the recorded controls. The method has no
density: log_evidence, covariances and particles are None (so bits/dim and state NLL are NaN).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from latentbench.config import ParamSpec, config_from_params, config_params
from latentbench.datatypes import FilterOutput, Observations, SplitData
from latentbench.errors import UsageError, WorkError
from latentbench.estimators.base import Estimator
from latentbench.filtering import roll_each_start
from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.methods.sindy_ae.model import SindyAE
from latentbench.methods.sindy_ae.train import load_sindy_ae, train_sindy_ae
from latentbench.models.sindy import SindyModel

__all__ = ["SindyAEEstimator", "PREDICT_CLAMP"]

PREDICT_CLAMP = 100.0  #: open-loop latents are clipped to +-this (latents are standardized)
_FILTER_CHUNK = 64


class SindyAEEstimator(Estimator):
    """Conv autoencoder with a sparse (SINDy) latent dynamics model; no density."""

    name: ClassVar[str] = "sindy-ae"
    description: ClassVar[str] = "SINDy autoencoder: conv AE latent with sparse learned dynamics"
    params: ClassVar[dict[str, ParamSpec]] = {
        **config_params(SindyAEConfig),
        "dynamics": ParamSpec(
            "refit",
            "model used by smooth/predict: the pysindy refit or the jointly trained Xi",
            ("refit", "joint"),
        ),
        "smooth": ParamSpec(0.0, "z_t = (1 - s) enc(y_t) + s f(z_{t-1}, u_{t-1}); 0 = encoder"),
    }

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        if not 0.0 <= float(self.hparams["smooth"]) < 1.0:
            raise UsageError("parameter smooth of method 'sindy-ae' must be in [0, 1)")
        self.model: SindyAE | None = None
        self.config: SindyAEConfig | None = None

    def config_for(self, seed: int) -> SindyAEConfig:
        """The training config these parameters describe."""
        return config_from_params(SindyAEConfig, self.hparams, seed=int(seed))

    def skip(self, data_attrs: dict[str, Any]) -> str | None:
        """Decline frames whose size is not a multiple of 8 (the conv stack halves it 3 times)."""
        size = int(data_attrs.get("image_size", 8))
        return None if size % 8 == 0 else f"image_size {size} is not a multiple of 8"

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Train the autoencoder and SINDy model on the train split (val: diagnostics only)."""
        self.device = torch.device(device)
        cfg = self.config_for(seed)
        self.model = train_sindy_ae(
            train.without_states(), val.without_states(), cfg, device=device
        ).model
        self.config = cfg

    def load_checkpoint(self, path: Path, *, device: str) -> None:
        """Load a model written by `latentbench train sindy-ae` onto `device` instead of fitting."""
        self.device = torch.device(device)
        self.model, _ = load_sindy_ae(path, device)
        self.config = self.model.cfg

    def _dynamics(self) -> SindyModel:
        if self.model is None:
            raise WorkError("method 'sindy-ae' used before fit")
        return self.model.refit if self.hparams["dynamics"] == "refit" else self.model.sindy

    @torch.no_grad()
    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """Encode every frame: means (N, T, d); predict(k) -> (N, T - k, d). No density."""
        dyn = self._dynamics()
        ae = self.model.ae  # type: ignore[union-attr]
        z = torch.cat(
            [
                ae.encode(obs.images[i : i + _FILTER_CHUNK].to(self.device).float() / 255)
                for i in range(0, obs.n_traj, _FILTER_CHUNK)
            ]
        )
        u = obs.controls.float()
        s = float(self.hparams["smooth"])
        if s > 0:
            ud = u.to(self.device)
            for t in range(1, z.shape[1]):
                z[:, t] = (1 - s) * z[:, t] + s * dyn.step(z[:, t - 1], ud[:, t - 1])
        means = z.cpu()

        def predict(k: int) -> Tensor:
            """Open loop from every z_t with u_t .. u_{t+k-1}: (N, T - k, d), clipped."""

            def step(s: Tensor, uj: Tensor) -> Tensor:
                return dyn.step(s, uj.to(self.device)).clamp(-PREDICT_CLAMP, PREDICT_CLAMP)

            return roll_each_start(means.to(self.device), u, k, step).cpu()

        return FilterOutput(means=means, predict=predict)

    def online(self, seed: int) -> _SindyOnline:
        """Encode each frame as it comes (blended with the one-step prediction if smooth > 0)."""
        if self.model is None:
            raise WorkError("method 'sindy-ae' used before fit")
        return _SindyOnline(self)

    def dynamics_matrices(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(A, B) = (I + dt dF/dz, dt dF/du) of the sparse model at z = 0 (the train latents'
        mean, by the standardization) and u = 0; None before fit."""
        if self.model is None:
            return None
        dyn = self._dynamics()
        coef = dyn.coefficients.detach().cpu().double()
        z0 = torch.zeros(dyn.library.latent_dim, dtype=torch.float64)
        u0 = torch.zeros(1, dtype=torch.float64)

        def step(z: Tensor, u: Tensor) -> Tensor:
            return z + dyn.dt * dyn.library(z, u) @ coef

        jz, ju = torch.autograd.functional.jacobian(step, (z0, u0))
        return jz.numpy(), ju.numpy()

    def extra_columns(self) -> dict[str, Any]:
        """{"sindy_equations": text, "sindy_active_terms": n} of the model used to predict."""
        if self.model is None:
            return {}
        dyn = self._dynamics()
        return {"sindy_equations": "; ".join(dyn.equations()), "sindy_active_terms": dyn.n_active}


class _SindyOnline:
    """`SindyAEEstimator.online`: z_t = enc(y_t), or the smoothed blend of `filter`."""

    def __init__(self, est: SindyAEEstimator) -> None:
        self.est = est
        self.smooth = float(est.hparams["smooth"])
        self.reset()

    def reset(self) -> None:
        self.z: Tensor | None = None

    @torch.no_grad()
    def step(self, image: Tensor, u_prev: float | None, *, state: object = None) -> Tensor:
        est = self.est
        assert est.model is not None
        z = est.model.ae.encode(image.to(est.device)[None, None].float() / 255)[:, 0]  # (1, d)
        if self.smooth > 0 and self.z is not None:
            if u_prev is None:
                raise UsageError("sindy-ae with smooth > 0 needs the previous control")
            u = torch.tensor([[float(u_prev)]], dtype=torch.float32, device=est.device)
            z = (1 - self.smooth) * z + self.smooth * est._dynamics().step(self.z, u)
        self.z = z
        return z[0].cpu()
