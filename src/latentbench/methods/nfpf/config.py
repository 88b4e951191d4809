"""Settings of the NFPF model and its training: one default and one help text per field.

The estimator's parameters (`latentbench compare --methods 'nfpf[...]'`) and the flags of
`latentbench train nfpf` are derived from this dataclass (`latentbench.config`).
"""

from __future__ import annotations

from dataclasses import dataclass

from latentbench.config import check_choices, option
from latentbench.errors import UsageError

__all__ = ["NFPFConfig"]


@dataclass
class NFPFConfig:
    """Settings of the NFPF model and its training (`latentbench train nfpf`)."""

    epochs: int = option(20, "passes over the train windows (raise on bigger presets)")
    window: int = option(16, "frames per training window (K)")
    batch: int = option(16, "windows per training step")
    train_particles: int = option(16, "particles of the training particle filter")
    latent_dim: int = option(4, "latent dimension d")
    lr: float = option(2e-3, "Adam learning rate")
    flow_lr: float = option(0.3, "learning-rate factor of the Glow blocks")
    scale_lr: float = option(10.0, "learning-rate factor of the noise scales (sigma, Q, P0)")
    seed: int = option(0, "seed of initialization, window order, dequantization and PF noise")
    proposal: str = option(
        "encoder", "training PF proposal: encoder (learned) or bootstrap", ("encoder", "bootstrap")
    )
    flow_warmup: int = option(10, "epochs with the Glow blocks held at identity (0: none)")
    beta_start: float = option(0.3, "initial likelihood temperature (1 disables tempering)")
    beta_epochs: int = option(8, "epochs to anneal the temperature linearly to 1")
    levels: int = option(2, "multiscale levels of the flow")
    blocks: int = option(2, "Glow blocks per level")
    hidden_channels: int = option(32, "width of the coupling networks")
    prescale: str = option(
        "affine", "pre-scaling: per-channel affine or logit", ("affine", "logit")
    )
    decoder_width: int = option(256, "width of the mu_phi MLP (hidden layers width/2, width)")
    sigma: str = option(
        "diag", "base covariance: diag or scalar (learned), or fixed", ("diag", "scalar", "fixed")
    )
    sigma_init: float = option(0.5, "initial base sigma (standardized units)")
    sigma_floor: float = option(0.02, "lower bound of the base sigma")
    dynamics: str = option("global", "(A, B) global or state-dependent", ("global", "state"))
    constraint: str = option(
        "none", "constraint on A: none, frobenius or spectral", ("none", "frobenius", "spectral")
    )
    spectral_margin: float = option(0.0, "spectral constraint bounds ||A||_2 by 1 - margin")
    ctrb_weight: float = option(0.0, "weight of the controllability penalty")
    q_init: float = option(0.01, "initial diagonal of the process noise Q")
    a_init: str = option(
        "identity", "initial A: identity, or integrator (second-order)", ("identity", "integrator")
    )
    encoder_width: int = option(256, "width of the training proposal's encoder")
    proposal_std: float = option(0.7, "initial standard deviation of the learned proposal")
    proposal_frames: int = option(
        1, "proposal input: frame t (1), or frame t and y_t - y_{t-1} (2)", (1, 2)
    )
    grad_clip: float = option(10.0, "max gradient norm")
    max_bad_steps: int = option(20, "consecutive non-finite steps before the run stops")
    val_length: int = option(50, "frames per validation segment")
    val_segments: int = option(16, "validation segments used each epoch (at most)")
    val_particles: int = option(128, "bootstrap particles of the validation filter")

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        check_choices(self, "nfpf")
        for name in ("epochs", "window", "batch", "train_particles", "latent_dim"):
            if getattr(self, name) < 1:
                raise UsageError(f"nfpf: {name} must be at least 1, got {getattr(self, name)}")
        if self.val_particles < 1 or self.max_bad_steps < 1:
            raise UsageError("nfpf: val_particles and max_bad_steps must be at least 1")
        if self.lr <= 0 or not 0 < self.beta_start <= 1 or self.sigma_init <= self.sigma_floor:
            raise UsageError("nfpf: need lr > 0, 0 < beta_start <= 1, sigma_init > sigma_floor")
