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
        0,
        "passes over the train windows on the PF bound (0: none, the staged recipe's choice)",
        stage="particle-filter training",
    )
    window: int = option(16, "frames per training window (K)", stage="particle-filter training")
    batch: int = option(16, "windows per training step", stage="particle-filter training")
    train_particles: int = option(
        16, "particles of the training particle filter", stage="particle-filter training"
    )
    latent_dim: int = option(4, "latent dimension d", stage="model")
    lr: float = option(2e-3, "Adam learning rate", stage="particle-filter training")
    seed: int = option(0, "seed of initialization, window order, dequantization and PF noise")
    proposal: str = option(
        "codes",
        "training PF proposal: encoder (learned), bootstrap, or codes (the transition "
        "conditioned on an autoencoder's code; needs pretrain=ae-kf)",
        ("encoder", "bootstrap", "codes"),
        stage="model",
    )
    flow_warmup: int = option(
        1,
        "epochs with the Glow blocks held at identity (0: none; pretrain=ae-kf needs >= 1)",
        stage="particle-filter training",
    )
    beta_epochs: int = option(
        8, "epochs to anneal the temperature linearly to 1", stage="particle-filter training"
    )
    levels: int = option(2, "multiscale levels of the flow", stage="model")
    blocks: int = option(2, "Glow blocks per level", stage="model")
    hidden_channels: int = option(32, "width of the coupling networks", stage="model")
    decoder_width: int = option(
        256, "width of the mu_phi MLP (hidden layers width/2, width)", stage="model"
    )
    dynamics: str = option(
        "global", "(A, B) global or state-dependent", ("global", "state"), stage="model"
    )
    constraint: str = option(
        "none",
        "constraint on A: none, frobenius or spectral",
        ("none", "frobenius", "spectral"),
        stage="model",
    )
    encoder_width: int = option(256, "width of the training proposal's encoder", stage="model")
    proposal_frames: int = option(
        1, "proposal input: frame t (1), or frame t and y_t - y_{t-1} (2)", (1, 2), stage="model"
    )
    pretrain: str = option(
        "ae-kf",
        "stage 1: none, or ae-kf (an autoencoder's Kalman-smoothed codes start the dynamics and "
        "mu_phi; docs/nfpf.md)",
        ("none", "ae-kf"),
        stage="staged pre-training",
    )
    ae_epochs: int = option(
        7, "pretrain=ae-kf: epochs of the autoencoder", stage="staged pre-training"
    )
    ae_finetune_epochs: int = option(
        0,
        "pretrain=ae-kf: last autoencoder epochs trained jointly with its codes' Kalman "
        "likelihood (ae-kf's finetune_epochs; the standard preset sets 2, as for ae-kf)",
        stage="staged pre-training",
    )
    ae_checkpoint: str = option(
        "",
        "pretrain=ae-kf: start from this trained ae-kf checkpoint instead of training one",
        stage="staged pre-training",
    )
    base_steps: int = option(
        2000, "pretrain=ae-kf: Adam steps of the mu_phi regression", stage="staged pre-training"
    )
    pretrain_lr: float = option(
        1e-3,
        "pretrain=ae-kf: Adam learning rate of the mu_phi regression and the flow fit",
        stage="staged pre-training",
    )
    base_batch: int = option(
        256, "pretrain=ae-kf: frames per step of the mu_phi regression", stage="staged pre-training"
    )
    flow_batch: int = option(
        64, "pretrain=ae-kf: frames per step of the flow fit", stage="staged pre-training"
    )
    q_min: float = option(
        1e-4,
        "pretrain=ae-kf: lower bound of the process noise variances copied from the codes' model "
        "(EM's are 1e-6 to 1e-4 per step, too confident for a particle filter to recover from "
        "a wrong start; docs/nfpf.md)",
        stage="staged pre-training",
    )
    flow_steps: int = option(
        2000,
        "pretrain=ae-kf: Adam steps of maximum likelihood of the Glow blocks and "
        "the base given the smoothed codes, before any PF training (0: Glow stays at identity)",
        stage="staged pre-training",
    )
    base_input: str = option(
        "position",
        "mu_phi input: the whole state, or position (a learned linear map to d/2 numbers)",
        ("state", "position"),
        stage="model",
    )
    fourier: int = option(6, "sine/cosine frequencies of mu_phi's input (0: none)", stage="model")
    laplace_steps: int = option(
        3,
        "proposal=codes: Gauss-Newton steps from the autoencoder's code to the mode of "
        "log p(y | p), whose curvature sets the proposal's code noise (0: learned noise)",
        stage="model",
    )
    position_noise: str = option(
        "modes",
        "mu_phi's position error: none, or modes (an errors-in-variables base whose position "
        "covariance is the scatter of the Laplace modes around the smoothed codes; needs "
        "laplace_steps; docs/nfpf.md)",
        ("none", "modes"),
        stage="model",
    )
    grad_clip: float = option(10.0, "max gradient norm", stage="training (every stage)")
    max_bad_steps: int = option(
        20, "consecutive non-finite steps before the run stops", stage="training (every stage)"
    )
    val_length: int = option(50, "frames per validation segment", stage="particle-filter training")
    val_segments: int = option(
        16, "validation segments used each epoch (at most)", stage="particle-filter training"
    )
    val_particles: int = option(
        128, "bootstrap particles of the validation filter", stage="particle-filter training"
    )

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
        if self.lr <= 0 or self.pretrain_lr <= 0 or self.base_batch < 1 or self.flow_batch < 1:
            raise UsageError("nfpf: need lr, pretrain_lr > 0 and base_batch, flow_batch >= 1")
