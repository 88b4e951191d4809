"""A minimal latentbench estimator living in its own package.

Its latent is the intensity-weighted centroid of each frame's dark pixels (2 numbers): no
learning, no dynamics, no density. `pip install -e examples/plugin` registers it as `centroid`.
"""

from __future__ import annotations

from typing import ClassVar

import torch

from latentbench.data import SplitData
from latentbench.estimators.base import Estimator, FilterOutput, Observations, ParamSpec


class CentroidEstimator(Estimator):
    """Latent z_t = (row, column) centroid of the frame's darkness."""

    name = "centroid"
    description = "darkness centroid of each frame (example plug-in)"
    params: ClassVar[dict[str, ParamSpec]] = {
        "power": ParamSpec(1.0, "exponent applied to darkness before weighting"),
    }

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Nothing to learn."""

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        """(N, T, C, H, W) frames -> means (N, T, 2)."""
        dark = (1.0 - obs.float_images().mean(dim=2)) ** float(self.hparams["power"])
        h, w = dark.shape[-2:]
        mass = dark.sum(dim=(-2, -1)).clamp_min(1e-6)
        rows = (dark.sum(-1) * torch.arange(h)).sum(-1) / mass
        cols = (dark.sum(-2) * torch.arange(w)).sum(-1) / mass
        return FilterOutput(means=torch.stack((rows, cols), dim=-1))
