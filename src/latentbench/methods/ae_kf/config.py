"""Settings of the autoencoder + Kalman filter (`ae-kf`): one default and one help per field."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar

from latentbench.config import check_choices, option
from latentbench.errors import UsageError

__all__ = ["AEKFConfig"]


@dataclass
class AEKFConfig:
    """Settings of the autoencoder, its training and the state-space model on its codes
    (`latentbench train ae-kf`)."""

    method: ClassVar[str] = "ae-kf"  #: the name in error messages (subclasses: their own)

    code_dim: int = option(
        2, "size of the code a_t (the latent state is 2 * code_dim)", stage="autoencoder"
    )
    frames: int = option(
        1, "encoder input: 1 frame, or 2 (frame t and its difference)", (1, 2), stage="autoencoder"
    )
    mirror: bool = option(
        False,
        "mirror-equivariant codes: the encoder reads each frame and its left-right mirror "
        "image; the first min(2, code_dim) coordinates change sign under the mirror (the "
        "cart's x and the pole's side), the others do not (docs/ae_kf.md)",
        stage="autoencoder",
        backfill=(False,),
    )
    enc_width: int = option(
        32, "channels of the encoder's stride-2 convolutions (x1, x1, x2)", stage="autoencoder"
    )
    dec_channels: int = option(
        32, "channels of the broadcast decoder's convolutions", stage="autoencoder"
    )
    dec_layers: int = option(4, "3x3 convolutions of the broadcast decoder", stage="autoencoder")
    batch: int = option(64, "frames per step", stage="autoencoder training")
    epochs: int = option(
        8,
        "passes over the train frames (the last finetune_epochs joint)",
        stage="autoencoder training",
    )
    lr: float = option(1e-3, "Adam learning rate", stage="autoencoder training")
    em_iters: int = option(
        400,
        "EM iterations of the state-space model on the codes (at 100, EM on the epsilon-0.2 "
        "codes was still on a plateau: docs/ae_kf.md, EM's plateau)",
        stage="model of the codes",
    )
    r_floor: float = option(
        1e-2,
        "floor of the code noise variances (the codes have unit variance; see docs)",
        stage="model of the codes",
    )
    q_floor: float = option(
        1e-4,
        "floor of the final model's process noise eigenvalues, after training (0: none; "
        "docs/ae_kf.md)",
        stage="model of the codes",
        backfill=(0.0,),
    )
    finetune_epochs: int = option(
        0,
        "last epochs trained jointly on reconstruction + the codes' Kalman likelihood (0: none)",
        stage="autoencoder training",
    )
    window: int = option(16, "frames per window in joint fine-tuning", stage="autoencoder training")
    whiten: int = option(
        0,
        "add to the pixel MSE the mean square of the residual along the top WHITEN "
        "principal directions of the standardized train frames, each weighed by 1 / its std "
        "(half whitening; docs/ae_kf.md, 'The full view'; 0: off)",
        stage="autoencoder training",
        backfill=(0,),
    )
    nested_dropout: bool = option(
        True,
        "truncate each training frame's code after a uniform random number of its first "
        "entries in the reconstruction loss (Rippel et al. 2014's nested dropout: the first "
        "number alone must draw the frame as well as it can; docs/ae_kf.md, 'The full view')",
        stage="autoencoder training",
        backfill=(False,),
    )
    relative_recon: bool = option(
        True,
        "in the joint epochs, divide the reconstruction error by the val frames' when they "
        "begin, so that the Kalman term's weight means the same whatever share of the frame "
        "the system fills (docs/ae_kf.md, 'The full view')",
        stage="autoencoder training",
        backfill=(False,),
    )
    seed: int = option(0, "seed of the initialization and batch order")

    def unfloored(self) -> AEKFConfig:
        """These settings without the final floor on Q: the model they train before `finish`
        floors it, which is the model a compare shares (NFPF's staged start uses it unfloored;
        the floor changes only Q, `CodeKalmanEstimator.fit`)."""
        return replace(self, q_floor=0.0)

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        check_choices(self, self.method)
        for name in (
            "code_dim",
            "enc_width",
            "dec_channels",
            "dec_layers",
            "batch",
            "epochs",
        ):
            if getattr(self, name) < 1:
                flag = name.replace("_", "-")
                raise UsageError(
                    f"{self.method}: --{flag} must be positive, got {getattr(self, name)}"
                )
        if self.whiten < 0:
            raise UsageError(f"{self.method}: --whiten must be >= 0, got {self.whiten}")
        if self.em_iters < 0:
            raise UsageError(f"{self.method}: --em-iters must be >= 0, got {self.em_iters}")
        if not self.q_floor >= 0:
            raise UsageError(f"{self.method}: --q-floor must be >= 0, got {self.q_floor}")
        for name in ("lr", "r_floor"):
            if not getattr(self, name) > 0:
                flag = name.replace("_", "-")
                raise UsageError(
                    f"{self.method}: --{flag} must be positive, got {getattr(self, name)}"
                )
        if not 0 <= self.finetune_epochs < self.epochs:
            raise UsageError(
                f"{self.method}: --finetune-epochs must be in [0, epochs), "
                f"got {self.finetune_epochs}"
            )
        if self.window < 3:
            raise UsageError(f"{self.method}: --window must be at least 3, got {self.window}")
