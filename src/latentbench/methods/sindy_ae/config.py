"""Settings of the SINDy autoencoder and its training: one default and one help per field."""

from __future__ import annotations

from dataclasses import dataclass, fields

from latentbench.config import check_choices, option
from latentbench.errors import UsageError

__all__ = ["SindyAEConfig"]


@dataclass
class SindyAEConfig:
    """Settings of the SINDy autoencoder and its training (`latentbench train sindy-ae`)."""

    latent_dim: int = option(4, "latent dimension d")
    frames: int = option(2, "encoder input: 1 frame, or 2 (frame t and its difference)", (1, 2))
    poly_order: int = option(1, "highest polynomial degree of z in the SINDy library")
    include_sine: bool = option(False, "add sin(z_i), cos(z_i) to the library")
    width: int = option(16, "channels of the first convolution (then x2, x4)")
    window: int = option(8, "frames per training window (open-loop horizon window - 1)")
    batch_size: int = option(32, "windows per step")
    epochs: int = option(24, "passes over the train windows")
    lr: float = option(1e-3, "Adam learning rate of the autoencoder")
    lr_xi: float = option(1e-2, "Adam learning rate of the SINDy coefficients")
    w_recon: float = option(1.0, "weight of the reconstruction loss")
    w_dz: float = option(1.0, "weight of the latent dynamics consistency loss")
    w_dx: float = option(0.5, "weight of the dynamics consistency loss through the decoder")
    w_l1: float = option(1e-3, "weight of the L1 penalty on Xi")
    w_norm: float = option(1.0, "weight of the latent mean/variance penalty")
    threshold: float = option(0.5, "sequential thresholding: mask |Xi| below this (units/s)")
    threshold_start: int = option(10, "first epoch after which thresholding happens")
    threshold_every: int = option(4, "threshold every this many epochs")
    refine_epochs: int = option(4, "final epochs with the mask fixed and no L1 penalty")
    refit_threshold: float = option(0.5, "STLSQ threshold of the pysindy refit")
    refit_alpha: float = option(0.05, "STLSQ ridge strength of the pysindy refit")
    dt: float = option(0.02, "seconds between frames")
    pixel_weighting: bool = option(True, "weight pixel errors by 1 / (pixel var + mean var)")
    grad_clip: float = option(0.0, "max gradient norm (0: no clipping)")
    max_bad_steps: int = option(20, "consecutive non-finite steps before the run stops")
    seed: int = option(0, "seed of the initialization and window sampling")

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        check_choices(self, "sindy-ae")
        for name in (
            "latent_dim",
            "poly_order",
            "width",
            "batch_size",
            "epochs",
            "threshold_every",
            "max_bad_steps",
        ):
            if getattr(self, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} must be positive")
        if self.window < 2:
            raise UsageError(f"--window must be at least 2, got {self.window}")
        if not 0 <= self.refine_epochs < self.epochs:
            raise UsageError("--refine-epochs must be in [0, epochs)")
        for name in ("lr", "lr_xi", "dt"):
            if not getattr(self, name) > 0:
                raise UsageError(f"--{name.replace('_', '-')} must be positive")
        for f in fields(self):
            if f.name.startswith(("w_", "refit")) or f.name in ("threshold", "grad_clip"):
                if getattr(self, f.name) < 0:
                    raise UsageError(f"--{f.name.replace('_', '-')} must be >= 0")
