"""Estimators used only by the tests, registered through a real entry-point record.

`probe`: latent = darkness centroid (like the example plug-in), optionally sleeping so a test
can interrupt a compare mid-way; `failing`: raises, returns NaN, or kills its own process.
"""

from __future__ import annotations

import os
import signal
import time
from typing import ClassVar

import torch

from latentbench.estimators.base import Estimator, FilterOutput, Observations, ParamSpec


def centroid(obs: Observations) -> torch.Tensor:
    dark = 1.0 - obs.float_images().mean(dim=2)
    h, w = dark.shape[-2:]
    mass = dark.sum(dim=(-2, -1)).clamp_min(1e-6)
    rows = (dark.sum(-1) * torch.arange(h)).sum(-1) / mass
    cols = (dark.sum(-2) * torch.arange(w)).sum(-1) / mass
    return torch.stack((rows, cols), dim=-1)


class SlowCentroid(Estimator):
    name = "slowcentroid"
    params: ClassVar[dict[str, ParamSpec]] = {
        "sleep": ParamSpec(0.0, "seconds to sleep in fit"),
        "noise": ParamSpec(0.0, "std of seeded noise added to the latent"),
    }

    def fit(self, train, val, *, seed, device) -> None:
        time.sleep(float(self.hparams["sleep"]))

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        z = centroid(obs)
        g = torch.Generator().manual_seed(seed)
        z = z + float(self.hparams["noise"]) * torch.randn(z.shape, generator=g)
        return FilterOutput(means=z)


class Failing(Estimator):
    name = "failing"
    params: ClassVar[dict[str, ParamSpec]] = {
        "mode": ParamSpec("raise", "how to fail", choices=("raise", "nan", "die")),
    }

    def fit(self, train, val, *, seed, device) -> None:
        if self.hparams["mode"] == "raise":
            raise RuntimeError("deliberate failure in fit")
        if self.hparams["mode"] == "die":
            os.kill(os.getpid(), signal.SIGKILL)

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        z = centroid(obs)
        z[0, 3] = float("nan")
        return FilterOutput(means=z)
