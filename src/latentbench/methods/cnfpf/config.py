"""Settings of the CNFPF model and its training: one default and one help text per field."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from latentbench.config import check_choices, option
from latentbench.errors import UsageError
from latentbench.methods.nfpf.config import FROM_SCRATCH, NFPFConfig

__all__ = ["CNFPFConfig"]


@dataclass
class CNFPFConfig:
    """Settings of the CNFPF model and its training (`latentbench train cnfpf`)."""

    epochs: int = option(6, "passes over the train windows with the learned proposal")
    nfpf_epochs: int = option(10, "epochs of NFPF pre-training (without init_checkpoint)")
    nfpf_flow_warmup: int = option(5, "NFPF pre-training: epochs with the Glow at identity")
    init_checkpoint: str = option("", "trained NFPF checkpoint to start from ('' pre-trains one)")
    window: int = option(16, "frames per training window (K)")
    batch: int = option(16, "windows per training step")
    train_particles: int = option(16, "particles of the training (and validation) filter")
    latent_dim: int = option(4, "latent dimension d (taken from init_checkpoint if given)")
    lr: float = option(2e-3, "Adam learning rate of the proposal and flow dynamics")
    model_lr: float = option(0.5, "learning-rate factor of the NFPF parameters (end to end)")
    freeze_model: bool = option(False, "learn only the proposal (and flow dynamics), NFPF fixed")
    dynamics: str = option(
        "linear",
        "linear (NFPF's A, B, Q) or flow (conditional-flow transition)",
        ("linear", "flow"),
    )
    embed_dim: int = option(32, "E, size of the frame embedding of the proposal")
    flow_layers: int = option(4, "coupling layers of each vector flow")
    flow_hidden: int = option(64, "hidden width of the coupling conditioners")
    scale_bound: float = option(3.0, "bound on each layer's log-scale and shift")
    defensive: float = option(0.1, "probability of drawing a particle from the prior (mixture q)")
    grad_clip: float = option(10.0, "max gradient norm")
    max_bad_steps: int = option(20, "consecutive non-finite steps before the run stops")
    seed: int = option(0, "seed of initialization, window order, dequantization and PF noise")
    val_length: int = option(50, "frames per validation segment")
    val_segments: int = option(16, "validation segments used each epoch (at most)")

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        check_choices(self, "cnfpf")
        for name in ("epochs", "nfpf_epochs", "window", "batch", "train_particles", "latent_dim"):
            if getattr(self, name) < 1:
                raise UsageError(f"cnfpf: {name} must be at least 1, got {getattr(self, name)}")
        if self.embed_dim < 1 or self.flow_layers < 0 or self.flow_hidden < 1:
            raise UsageError("cnfpf: need embed_dim >= 1, flow_layers >= 0, flow_hidden >= 1")
        if self.lr <= 0 or self.model_lr < 0 or self.scale_bound <= 0:
            raise UsageError("cnfpf: need lr > 0, model_lr >= 0, scale_bound > 0")
        if not 0.0 <= self.defensive < 1.0:
            raise UsageError(f"cnfpf: defensive must be in [0, 1), got {self.defensive}")
        if self.init_checkpoint and not Path(self.init_checkpoint).is_file():
            raise UsageError(f"init_checkpoint {self.init_checkpoint}: no such checkpoint file")

    def nfpf_config(self) -> NFPFConfig:
        """The NFPF pre-training config: NFPF's from-scratch recipe (`FROM_SCRATCH`, trained on
        the PF bound, which CNFPF continues), these budgets, NFPF's defaults otherwise."""
        recipe = {k: v for k, v in FROM_SCRATCH.items() if k not in ("epochs", "flow_warmup")}
        return NFPFConfig(
            **recipe,  # type: ignore[arg-type]
            epochs=self.nfpf_epochs,
            flow_warmup=self.nfpf_flow_warmup,
            beta_epochs=min(8, self.nfpf_epochs),
            window=self.window,
            batch=self.batch,
            train_particles=self.train_particles,
            latent_dim=self.latent_dim,
            seed=self.seed,
        )
