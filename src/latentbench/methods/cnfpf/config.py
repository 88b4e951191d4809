"""Settings of the CNFPF model and its training: one default and one help text per field."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from latentbench.config import check_choices, nested, option
from latentbench.errors import UsageError
from latentbench.methods.nfpf.config import NFPFConfig

__all__ = ["CNFPFConfig"]


@dataclass
class CNFPFConfig:
    """Settings of the CNFPF model and its training (`latentbench train cnfpf`)."""

    epochs: int = option(
        6, "passes over the train windows with the learned proposal", stage="proposal training"
    )
    init_checkpoint: str = option(
        "", "trained NFPF checkpoint to start from ('' pre-trains one)", stage="proposal training"
    )
    nfpf: NFPFConfig = nested(
        NFPFConfig, "the NFPF model pre-trained without init_checkpoint (its seed: this run's)"
    )
    window: int = option(16, "frames per training window (K)", stage="proposal training")
    batch: int = option(16, "windows per training step", stage="proposal training")
    train_particles: int = option(
        64, "particles of the training (and validation) filter", stage="proposal training"
    )
    lr: float = option(
        2e-3, "Adam learning rate of the proposal and flow dynamics", stage="proposal training"
    )
    objective: str = option(
        "inclusive",
        "what learns on what: inclusive (the proposal, on NASMC's inclusive KL: the weighted "
        "particles' log q at detached draws; needs transition=linear), bound (the proposal and "
        "the flow transition, on the PF bound with reparameterized draws), or joint (bound, "
        "with NFPF's model trained too, the paper's end-to-end setting)",
        ("inclusive", "bound", "joint"),
        stage="proposal training",
    )
    transition: str = option(
        "linear",
        "linear (NFPF's A, B, Q) or flow (conditional-flow transition)",
        ("linear", "flow"),
        stage="proposal",
    )
    rao_blackwell: str = option(
        "auto",
        "filter (training and test) with NFPF's Rao-Blackwellized filter, the learned proposal "
        "over the position p: on, off, or auto (where the NFPF model allows it)",
        ("auto", "on", "off"),
        stage="proposal",
    )
    embed_dim: int = option(32, "E, size of the frame embedding of the proposal", stage="proposal")
    flow_layers: int = option(4, "coupling layers of each vector flow", stage="proposal")
    flow_hidden: int = option(64, "hidden width of the coupling conditioners", stage="proposal")
    defensive: float = option(
        0.1, "probability of drawing a particle from the prior (mixture q)", stage="proposal"
    )
    seed: int = option(0, "seed of initialization, window order, dequantization and PF noise")

    def validate(self) -> None:
        """Raise UsageError naming the first impossible setting."""
        check_choices(self, "cnfpf")
        self.nfpf.validate()
        for name in ("epochs", "window", "batch", "train_particles"):
            if getattr(self, name) < 1:
                raise UsageError(f"cnfpf: {name} must be at least 1, got {getattr(self, name)}")
        if self.embed_dim < 1 or self.flow_layers < 0 or self.flow_hidden < 1:
            raise UsageError("cnfpf: need embed_dim >= 1, flow_layers >= 0, flow_hidden >= 1")
        if self.lr <= 0:
            raise UsageError(f"cnfpf: lr must be positive, got {self.lr}")
        if not 0.0 <= self.defensive < 1.0:
            raise UsageError(f"cnfpf: defensive must be in [0, 1), got {self.defensive}")
        if self.objective == "inclusive" and self.transition != "linear":
            raise UsageError(
                "cnfpf: objective=inclusive trains the proposal only: it needs transition=linear"
            )
        if self.init_checkpoint and not Path(self.init_checkpoint).is_file():
            raise UsageError(f"init_checkpoint {self.init_checkpoint}: no such checkpoint file")

    @property
    def freeze_model(self) -> bool:
        """Whether NFPF's model stays fixed (every objective but joint)."""
        return self.objective != "joint"

    def nfpf_config(self) -> NFPFConfig:
        """The NFPF pre-training config: `nfpf` with this run's seed."""
        return dataclasses.replace(self.nfpf, seed=self.seed)
