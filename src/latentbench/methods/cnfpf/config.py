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
    init_checkpoint: str = option("", "trained NFPF checkpoint to start from ('' pre-trains one)")
    nfpf_recipe: str = option(
        "staged",
        "NFPF pre-training without init_checkpoint: staged (NFPF's default recipe) or "
        "from-scratch (NFPF's FROM_SCRATCH, on the PF bound, nfpf_epochs)",
        ("staged", "from-scratch"),
    )
    nfpf_ae_finetune_epochs: int = option(
        0, "staged NFPF pre-training: its ae_finetune_epochs (the standard preset sets 2)"
    )
    nfpf_flow_steps: int = option(
        2000, "staged NFPF pre-training: its flow_steps (the quick preset sets 1000)"
    )
    nfpf_epochs: int = option(10, "from-scratch NFPF pre-training: its epochs")
    nfpf_flow_warmup: int = option(
        5, "from-scratch NFPF pre-training: epochs with Glow at identity"
    )
    window: int = option(16, "frames per training window (K)")
    batch: int = option(16, "windows per training step")
    train_particles: int = option(64, "particles of the training (and validation) filter")
    latent_dim: int = option(4, "latent dimension d (taken from init_checkpoint if given)")
    lr: float = option(2e-3, "Adam learning rate of the proposal and flow dynamics")
    model_lr: float = option(0.5, "learning-rate factor of the NFPF parameters (end to end)")
    freeze_model: bool = option(True, "learn only the proposal (and flow dynamics), NFPF fixed")
    objective: str = option(
        "inclusive",
        "proposal objective: bound (maximize the PF bound, reparameterized draws) or inclusive "
        "(NASMC's inclusive KL: maximize the weighted particles' log q at detached draws; "
        "needs freeze_model and dynamics=linear)",
        ("bound", "inclusive"),
    )
    dynamics: str = option(
        "linear",
        "linear (NFPF's A, B, Q) or flow (conditional-flow transition)",
        ("linear", "flow"),
    )
    rao_blackwell: str = option(
        "auto",
        "filter (training and test) with NFPF's Rao-Blackwellized filter, the learned proposal "
        "over the position p: on, off, or auto (where the NFPF model allows it)",
        ("auto", "on", "off"),
    )
    proposal_context: str = option(
        "auto",
        "what the proposal sees of y_t: frames (its own conv embedding of the frame and its "
        "difference), frames+codes (also NFPF's codes: the Laplace mode of the position and "
        "the log of its variances; needs an NFPF model with proposal=codes), or auto "
        "(frames+codes where the NFPF model has codes)",
        ("auto", "frames", "frames+codes"),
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
        if self.objective == "inclusive" and not (self.freeze_model and self.dynamics == "linear"):
            raise UsageError(
                "cnfpf: objective=inclusive trains the proposal only: it needs freeze_model "
                "and dynamics=linear"
            )
        if self.init_checkpoint and not Path(self.init_checkpoint).is_file():
            raise UsageError(f"init_checkpoint {self.init_checkpoint}: no such checkpoint file")

    def nfpf_config(self) -> NFPFConfig:
        """The NFPF pre-training config: NFPF's defaults (the staged recipe) with these budgets,
        or its from-scratch recipe (`FROM_SCRATCH`, trained on the PF bound) for
        ``nfpf_recipe="from-scratch"``."""
        if self.nfpf_recipe == "staged":
            return NFPFConfig(
                ae_finetune_epochs=self.nfpf_ae_finetune_epochs,
                flow_steps=self.nfpf_flow_steps,
                latent_dim=self.latent_dim,
                seed=self.seed,
            )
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
