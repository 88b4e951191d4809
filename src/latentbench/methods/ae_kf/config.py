"""Settings of the autoencoder + Kalman filter (`ae-kf`): one default and one help per field."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from latentbench.config import check_choices, option
from latentbench.errors import UsageError

__all__ = ["AEKFConfig"]


@dataclass
class AEKFConfig:
    """Settings of the autoencoder, its training and the state-space model on its codes
    (`latentbench train ae-kf`)."""

    method: ClassVar[str] = "ae-kf"  #: the name in error messages (subclasses: their own)

    code_dim: int = option(2, "size of the code a_t (the latent state is 2 * code_dim)")
    frames: int = option(1, "encoder input: 1 frame, or 2 (frame t and its difference)", (1, 2))
    enc_width: int = option(32, "channels of the encoder's stride-2 convolutions (x1, x1, x2)")
    dec_channels: int = option(32, "channels of the broadcast decoder's convolutions")
    dec_layers: int = option(4, "3x3 convolutions of the broadcast decoder")
    pixel_eps: float = option(0.05, "pixels are standardized by (x - mean) / (std + this)")
    batch: int = option(64, "frames per step")
    epochs: int = option(8, "passes over the train frames (the last finetune_epochs joint)")
    lr: float = option(1e-3, "Adam learning rate")
    lr_decay: str = option(
        "cosine", "learning-rate schedule: cosine (to 2% of lr at the end) or none",
        ("cosine", "none"),
    )  # fmt: skip
    em_iters: int = option(100, "EM iterations of the state-space model on the codes")
    r_floor: float = option(
        1e-2, "floor of the code noise variances (the codes have unit variance; see docs)"
    )
    finetune_epochs: int = option(
        0, "last epochs trained jointly on reconstruction + the codes' Kalman likelihood (0: none)"
    )
    window: int = option(16, "frames per window in joint fine-tuning")
    w_kf: float = option(0.3, "weight of the codes' Kalman NLL (per code value) in fine-tuning")
    w_norm: float = option(0.1, "weight of the code mean/variance penalty in fine-tuning")
    grad_clip: float = option(0.0, "max gradient norm (0: no clipping)")
    max_bad_steps: int = option(20, "consecutive non-finite steps before the run stops")
    seed: int = option(0, "seed of the initialization and batch order")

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
            "max_bad_steps",
        ):
            if getattr(self, name) < 1:
                flag = name.replace("_", "-")
                raise UsageError(
                    f"{self.method}: --{flag} must be positive, got {getattr(self, name)}"
                )
        if self.em_iters < 0:
            raise UsageError(f"{self.method}: --em-iters must be >= 0, got {self.em_iters}")
        for name in ("lr", "pixel_eps", "r_floor"):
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
        for name in ("w_kf", "w_norm"):
            if getattr(self, name) < 0:
                raise UsageError(f"{self.method}: --{name.replace('_', '-')} must be >= 0")
        if self.grad_clip < 0:
            raise UsageError(f"{self.method}: --grad-clip must be >= 0, got {self.grad_clip}")
