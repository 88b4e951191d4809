"""Settings of the NFPF model and its training: one default and one help text per field.

The estimator's parameters (`latentbench compare --methods 'nfpf[...]'`) and the flags of
`latentbench train nfpf` are derived from this dataclass (`latentbench.config`).
"""

from __future__ import annotations

from dataclasses import dataclass

from latentbench.config import check_choices, option
from latentbench.errors import UsageError

__all__ = [
    "NFPFConfig",
    "FROM_SCRATCH",
    "FOURIER",
    "GRAD_CLIP",
    "LAPLACE_STEPS",
    "Q_MIN",
    "Validation",
]

#: Max gradient norm of NFPF's particle-filter training and its flow fit (and of CNFPF's
#: proposal training); no run has needed another value.
GRAD_CLIP = 10.0
#: Lower bound of the process noise variances the staged recipe copies from the codes' model
#: (EM's are 1e-6 to 1e-4 per step, too confident for a particle filter to recover from a wrong
#: start; docs/nfpf.md).
Q_MIN = 1e-4
#: Gauss-Newton steps from the autoencoder's code to the mode of log p(y | p) (code_noise
#: laplace and modes).
LAPLACE_STEPS = 3
#: Sine/cosine frequencies of mu_phi's position input (the staged recipe; none from scratch).
FOURIER = 6


@dataclass(frozen=True)
class Validation:
    """What a particle-filter training run validates on after every epoch: the first `segments`
    val segments of `length` frames, NFPF's bootstrap filter with `particles` particles (CNFPF
    filters them with its training particle count). A constant of the trainers, not a setting."""

    length: int = 50
    segments: int = 16
    particles: int = 128


#: The staged recipe is the default; this is the recipe before it, trained end to end on the
#: particle-filter bound from scratch (docs/nfpf.md; the tests' small models use it).
FROM_SCRATCH: dict[str, object] = {"recipe": "scratch", "epochs": 20, "flow_warmup": 10}


@dataclass
class NFPFConfig:
    """Settings of the NFPF model and its training (`latentbench train nfpf`).

    Two recipes (`recipe`). **staged** (the default, docs/nfpf.md "A Rao-Blackwellized
    filter"): an ae-kf autoencoder's Kalman-smoothed codes place the latent and give the linear
    dynamics (process noise at least `Q_MIN`); mu_phi (Fourier features of the position p) and
    its errors-in-variables base are fitted on them, then the Glow blocks by maximum likelihood
    given them (`flow_steps`); the particle filter's proposal is the transition conditioned on
    the autoencoder's code ("codes"); no particle-filter training (`epochs` 0). **scratch**:
    everything trained end to end on the particle-filter bound (`epochs` >= 1), mu_phi of the
    whole state, an amortized encoder proposal. The properties below say what each recipe
    implies.
    """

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
    flow_warmup: int = option(
        1,
        "epochs with the Glow blocks held at identity (0: none; recipe=staged needs >= 1)",
        stage="particle-filter training",
    )
    levels: int = option(2, "multiscale levels of the flow", stage="model")
    blocks: int = option(2, "Glow blocks per level", stage="model")
    hidden_channels: int = option(32, "width of the coupling networks", stage="model")
    width: int = option(
        256,
        "width of the MLPs: mu_phi (hidden layers width/2, width) and, recipe=scratch, the "
        "encoder proposal",
        stage="model",
    )
    dynamics: str = option(
        "global", "(A, B) global or state-dependent", ("global", "state"), stage="model"
    )
    code_noise: str = option(
        "modes",
        "recipe=staged: the codes proposal's noise: learned (a learned diagonal), laplace "
        "(Gauss-Newton from the code to the mode of log p(y | p), its curvature), or modes "
        "(laplace, and mu_phi's position error as an errors-in-variables base whose covariance "
        "is the scatter of the modes; docs/nfpf.md)",
        ("learned", "laplace", "modes"),
        stage="model",
    )
    recipe: str = option(
        "staged",
        "staged (an autoencoder's Kalman-smoothed codes start the dynamics, mu_phi and the "
        "flow; docs/nfpf.md) or scratch (end to end on the PF bound; needs epochs >= 1)",
        ("staged", "scratch"),
        stage="staged pre-training",
    )
    ae_epochs: int = option(
        7, "recipe=staged: epochs of the autoencoder", stage="staged pre-training"
    )
    ae_finetune_epochs: int = option(
        0,
        "recipe=staged: last autoencoder epochs trained jointly with its codes' Kalman "
        "likelihood (ae-kf's finetune_epochs; the standard preset sets 2, as for ae-kf)",
        stage="staged pre-training",
    )
    ae_whiten: int = option(
        0,
        "recipe=staged: the autoencoder's whitened reconstruction term (ae-kf's whiten; 0: off)",
        stage="staged pre-training",
        backfill=(0,),
    )
    ae_checkpoint: str = option(
        "",
        "recipe=staged: start from this trained ae-kf checkpoint instead of training one",
        stage="staged pre-training",
    )
    base_steps: int = option(
        2000, "recipe=staged: Adam steps of the mu_phi regression", stage="staged pre-training"
    )
    pretrain_lr: float = option(
        1e-3,
        "recipe=staged: Adam learning rate of the mu_phi regression and the flow fit",
        stage="staged pre-training",
    )
    base_batch: int = option(
        256, "recipe=staged: frames per step of the mu_phi regression", stage="staged pre-training"
    )
    flow_batch: int = option(
        64, "recipe=staged: frames per step of the flow fit", stage="staged pre-training"
    )
    dynamics_steps: int = option(
        2000,
        "recipe=staged, dynamics=state: Adam steps fitting the state network of A_psi(x), "
        "B_psi(x) to the smoothed codes' steps (x_t -> x_{t+1}, weighted by 1/Q), after the "
        "linear start and before any PF training (0: the network stays at zero)",
        stage="staged pre-training",
        backfill=(0,),  # checkpoints from before it had no such fit
    )
    flow_steps: int = option(
        2000,
        "recipe=staged: Adam steps of maximum likelihood of the Glow blocks and "
        "the base given the smoothed codes, before any PF training (0: Glow stays at identity)",
        stage="staged pre-training",
    )

    @property
    def staged(self) -> bool:
        """Whether the model starts from an autoencoder's codes (`recipe="staged"`)."""
        return self.recipe == "staged"

    @property
    def proposal(self) -> str:
        """The training proposal: "codes" (the transition conditioned on the autoencoder's
        code, staged) or "encoder" (an amortized encoder of the frame, scratch)."""
        return "codes" if self.staged else "encoder"

    @property
    def base_input(self) -> str:
        """mu_phi's input: "position" (a linear map of the state to d/2 numbers, staged) or the
        whole "state" (scratch)."""
        return "position" if self.staged else "state"

    @property
    def fourier(self) -> int:
        """Sine/cosine frequencies of mu_phi's input (0: none)."""
        return FOURIER if self.staged else 0

    @property
    def laplace_steps(self) -> int:
        """Gauss-Newton steps to the likelihood's mode (0: the code noise is learned)."""
        return LAPLACE_STEPS if self.staged and self.code_noise != "learned" else 0

    @property
    def position_noise(self) -> bool:
        """Whether mu_phi's base carries the position error (errors in variables)."""
        return self.staged and self.code_noise == "modes"

    def allows_rao_blackwell(self) -> bool:
        """Whether this model can be filtered Rao-Blackwellized: mu_phi reads the position only
        (``base_input="position"``) and the dynamics are linear (``dynamics="global"``)."""
        return self.base_input == "position" and self.dynamics == "global"

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        check_choices(self, "nfpf")
        for name in ("epochs", "window", "batch", "train_particles", "latent_dim"):
            least = 0 if name == "epochs" and self.staged else 1
            if getattr(self, name) < least:
                raise UsageError(
                    f"nfpf: {name} must be at least {least}, got {getattr(self, name)}"
                )
        if self.ae_whiten < 0:
            raise UsageError(f"nfpf: ae_whiten must be >= 0, got {self.ae_whiten}")
        if not 0 <= self.ae_finetune_epochs < max(self.ae_epochs, 1):
            raise UsageError(
                f"nfpf: ae_finetune_epochs must be in [0, ae_epochs), got {self.ae_finetune_epochs}"
            )
        if self.staged and (self.latent_dim % 2 or self.ae_epochs < 1 or self.flow_warmup < 1):
            raise UsageError(
                "nfpf: recipe=staged needs an even latent_dim (codes and their velocities), "
                "ae_epochs >= 1 and flow_warmup >= 1 (Glow blocks at identity until the flow fit)"
            )
        if self.base_steps < 0 or self.flow_steps < 0 or self.dynamics_steps < 0:
            raise UsageError("nfpf: base_steps, dynamics_steps and flow_steps must be >= 0")
        if self.lr <= 0 or self.pretrain_lr <= 0 or self.base_batch < 1 or self.flow_batch < 1:
            raise UsageError("nfpf: need lr, pretrain_lr > 0 and base_batch, flow_batch >= 1")
