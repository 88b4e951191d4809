"""The SINDy autoencoder model: ae-kf's autoencoder (conv encoder, spatial broadcast decoder) and
the sparse second-order model of its codes (`methods/sindy_ae/ssm.py`)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from latentbench.methods.ae_kf.model import AEKF
from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.methods.sindy_ae.ssm import format_equations

__all__ = ["SindyAE"]


class SindyAE(AEKF):
    """`AEKF` whose state-space model is the sparse one; Xi and its mask are buffers too.

    Arguments:
        cfg: the config.
        image_shape: (C, H, W) of one frame (H, W at least 8).
    """

    xi: Tensor
    mask: Tensor

    def __init__(self, cfg: SindyAEConfig, image_shape: tuple[int, int, int]) -> None:
        super().__init__(cfg, image_shape)
        p = cfg.code_dim
        self.register_buffer("xi", torch.zeros(2 * p + 2, p, dtype=torch.float64))
        self.register_buffer("mask", torch.ones(2 * p + 2, p, dtype=torch.bool))

    @torch.no_grad()
    def set_sparse(self, xi: np.ndarray, mask: np.ndarray) -> None:
        """Store the coefficients (L, p) and the active terms (L, p)."""
        self.xi.copy_(torch.from_numpy(np.asarray(xi, dtype=np.float64) * mask))
        self.mask.copy_(torch.from_numpy(np.asarray(mask, dtype=bool)))

    @property
    def n_active(self) -> int:
        """The number of active terms of Xi."""
        return int(self.mask.sum())

    def equations(self, precision: int = 3) -> list[str]:
        """The discovered equations, one per code: "(z0)'' = ..."."""
        return format_equations(self.xi.cpu().numpy(), precision)
