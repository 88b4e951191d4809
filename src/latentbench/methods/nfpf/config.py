"""Settings of the NFPF model and its training: one default and one help text per field.

The estimator's parameters (`latentbench compare --methods 'nfpf[...]'`) and the flags of
`latentbench train nfpf` are derived from this dataclass (`latentbench.config`).
"""

from __future__ import annotations

from dataclasses import dataclass

from latentbench.config import check_choices, option
from latentbench.errors import UsageError

__all__ = ["NFPFConfig", "FROM_SCRATCH"]

#: The defaults are the staged recipe (docs/nfpf.md, "A Rao-Blackwellized filter"): an ae-kf
#: autoencoder's Kalman-smoothed codes place the latent and give the linear dynamics (process
#: noise at least `q_min`); mu_phi (Fourier features of the position p) and the
#: errors-in-variables base are fitted on them, then the Glow blocks by maximum likelihood given
#: them (`flow_steps`); no particle-filter training (`epochs` 0). This is the recipe before it,
#: trained end to end on the particle-filter bound from scratch (CNFPF pre-trains with it).
FROM_SCRATCH: dict[str, object] = {
    "pretrain": "none",
    "proposal": "encoder",
    "base_input": "state",
    "fourier": 0,
    "laplace_steps": 0,
    "position_noise": "none",
    "q_min": 0.0,
    "epochs": 20,
    "flow_warmup": 10,
    "flow_steps": 0,
}


@dataclass
class NFPFConfig:
    """Settings of the NFPF model and its training (`latentbench train nfpf`)."""

    epochs: int = option(
        0, "passes over the train windows on the PF bound (0: none, the staged recipe's choice)"
    )
    window: int = option(16, "frames per training window (K)")
    batch: int = option(16, "windows per training step")
    train_particles: int = option(16, "particles of the training particle filter")
    latent_dim: int = option(4, "latent dimension d")
    lr: float = option(2e-3, "Adam learning rate")
    flow_lr: float = option(0.3, "learning-rate factor of the Glow blocks")
    scale_lr: float = option(10.0, "learning-rate factor of the noise scales (sigma, Q, P0)")
    seed: int = option(0, "seed of initialization, window order, dequantization and PF noise")
    proposal: str = option(
        "codes",
        "training PF proposal: encoder (learned), bootstrap, or codes (the transition "
        "conditioned on an autoencoder's code; needs pretrain=ae-kf)",
        ("encoder", "bootstrap", "codes"),
    )
    flow_warmup: int = option(
        1, "epochs with the Glow blocks held at identity (0: none; pretrain=ae-kf needs >= 1)"
    )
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
    pretrain: str = option(
        "ae-kf",
        "stage 1: none, or ae-kf (an autoencoder's Kalman-smoothed codes start the dynamics and "
        "mu_phi; docs/nfpf.md)",
        ("none", "ae-kf"),
    )
    ae_epochs: int = option(7, "pretrain=ae-kf: epochs of the autoencoder")
    ae_finetune_epochs: int = option(
        0,
        "pretrain=ae-kf: last autoencoder epochs trained jointly with its codes' Kalman "
        "likelihood (ae-kf's finetune_epochs; the standard preset sets 2, as for ae-kf)",
    )
    ae_checkpoint: str = option(
        "", "pretrain=ae-kf: start from this trained ae-kf checkpoint instead of training one"
    )
    base_steps: int = option(
        2000, "pretrain=ae-kf: Adam steps (256 frames) of the mu_phi regression"
    )
    q_min: float = option(
        1e-4,
        "pretrain=ae-kf: lower bound of the process noise variances copied from the codes' model "
        "(EM's are 1e-6 to 1e-4 per step, too confident for a particle filter to recover from "
        "a wrong start; docs/nfpf.md)",
    )
    flow_steps: int = option(
        2000,
        "pretrain=ae-kf: Adam steps (64 frames) of maximum likelihood of the Glow blocks and "
        "the base given the smoothed codes, before any PF training (0: Glow stays at identity)",
    )
    base_input: str = option(
        "position",
        "mu_phi input: the whole state, or position (a learned linear map to d/2 numbers)",
        ("state", "position"),
    )
    fourier: int = option(6, "sine/cosine frequencies of mu_phi's input (0: none)")
    laplace_steps: int = option(
        3,
        "proposal=codes: Gauss-Newton steps from the autoencoder's code to the mode of "
        "log p(y | p), whose curvature sets the proposal's code noise (0: learned noise)",
    )
    position_noise: str = option(
        "modes",
        "mu_phi's position error: none, or modes (an errors-in-variables base whose position "
        "covariance is the scatter of the Laplace modes around the smoothed codes; needs "
        "laplace_steps; docs/nfpf.md)",
        ("none", "modes"),
    )
    grad_clip: float = option(10.0, "max gradient norm")
    max_bad_steps: int = option(20, "consecutive non-finite steps before the run stops")
    val_length: int = option(50, "frames per validation segment")
    val_segments: int = option(16, "validation segments used each epoch (at most)")
    val_particles: int = option(128, "bootstrap particles of the validation filter")

    def allows_rao_blackwell(self) -> bool:
        """Whether this model can be filtered Rao-Blackwellized: mu_phi reads the position only
        (``base_input="position"``) and the dynamics are linear (``dynamics="global"``)."""
        return self.base_input == "position" and self.dynamics == "global"

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        check_choices(self, "nfpf")
        for name in ("epochs", "window", "batch", "train_particles", "latent_dim"):
            least = 0 if name == "epochs" and self.pretrain != "none" else 1
            if getattr(self, name) < least:
                raise UsageError(
                    f"nfpf: {name} must be at least {least}, got {getattr(self, name)}"
                )
        if not 0 <= self.ae_finetune_epochs < max(self.ae_epochs, 1):
            raise UsageError(
                f"nfpf: ae_finetune_epochs must be in [0, ae_epochs), got {self.ae_finetune_epochs}"
            )
        if self.pretrain != "none" and (self.latent_dim % 2 or self.ae_epochs < 1):
            raise UsageError(
                "nfpf: pretrain=ae-kf needs an even latent_dim (codes and their velocities) "
                "and ae_epochs >= 1"
            )
        if self.proposal == "codes" and self.pretrain == "none":
            raise UsageError("nfpf: proposal=codes needs pretrain=ae-kf (the codes' encoder)")
        if self.laplace_steps < 0 or (self.laplace_steps and self.base_input != "position"):
            raise UsageError("nfpf: laplace_steps must be >= 0 and needs base_input=position")
        if self.position_noise != "none" and not (self.laplace_steps and self.proposal == "codes"):
            raise UsageError(
                "nfpf: position_noise=modes needs proposal=codes and laplace_steps >= 1"
            )
        if self.fourier < 0:
            raise UsageError(f"nfpf: fourier must be >= 0, got {self.fourier}")
        if self.base_steps < 0 or self.flow_steps < 0 or self.q_min < 0:
            raise UsageError("nfpf: base_steps, flow_steps and q_min must be >= 0")
        if self.val_particles < 1 or self.max_bad_steps < 1:
            raise UsageError("nfpf: val_particles and max_bad_steps must be at least 1")
        if self.lr <= 0 or not 0 < self.beta_start <= 1 or self.sigma_init <= self.sigma_floor:
            raise UsageError("nfpf: need lr > 0, 0 < beta_start <= 1, sigma_init > sigma_floor")
