"""The SINDy autoencoder model: a frame autoencoder, the jointly trained sparse (SINDy) model of
its latent dynamics, and the pysindy refit of that model."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from latentbench.methods.sindy_ae.config import SindyAEConfig
from latentbench.models.autoencoder import FrameAutoencoder
from latentbench.models.sindy import SindyLibrary, SindyModel

__all__ = ["SindyAE"]


class SindyAE(nn.Module):
    """The autoencoder, the jointly trained SINDy model and the pysindy refit.

    Arguments:
        cfg: the config.
        image_shape: (C, H, W) of one frame.
    """

    pixel_weight: Tensor

    def __init__(self, cfg: SindyAEConfig, image_shape: tuple[int, int, int]) -> None:
        super().__init__()
        self.cfg = cfg
        c, h, w = image_shape
        self.ae = FrameAutoencoder(c, h, w, cfg.latent_dim, cfg.frames, cfg.width)
        self.library = SindyLibrary(cfg.latent_dim, cfg.poly_order, cfg.include_sine)
        self.sindy = SindyModel(self.library, cfg.dt)
        self.refit = SindyModel(self.library, cfg.dt)
        self.register_buffer("pixel_weight", torch.ones(image_shape))
