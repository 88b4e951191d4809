"""CNFPF as an estimator: a particle filter on NFPF's flow likelihood
(`latentbench.estimators.flow_pf`) with CNFPF's learned proposal (or, with
``filter_proposal=bootstrap``, the bootstrap PF on the same model, or ``codes``, NFPF's own)."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch

from latentbench.config import ParamSpec, config_params
from latentbench.datatypes import Observations, SplitData
from latentbench.estimators.flow_pf import PARTICLES, FlowPFEstimator
from latentbench.filtering import PFResult
from latentbench.methods.cnfpf.config import CNFPFConfig
from latentbench.methods.cnfpf.train import CNFPFTrainer
from latentbench.methods.nfpf.model import NFPFModel
from latentbench.model_cache import train_shared
from latentbench.training import train_with

__all__ = ["CNFPFEstimator"]


class CNFPFEstimator(FlowPFEstimator):
    """Particle filter with a conditional normalizing-flow proposal (Chen, Wen & Li 2021)."""

    #: published standard fit_s less the NFPF model it reuses (1696 - 926 s)
    standard_cost_s: ClassVar[float | None] = 770.0

    name: ClassVar[str] = "cnfpf"
    description: ClassVar[str] = "NFPF's model, a learned flow proposal in its PF"
    params: ClassVar[dict[str, ParamSpec]] = {
        "particles": PARTICLES,
        "filter_proposal": ParamSpec(
            "flow",
            "test-time proposal: flow (the learned one), bootstrap (the bootstrap PF, same "
            "model) or codes (NFPF's codes proposal, same model)",
            ("flow", "bootstrap", "codes"),
        ),
        **config_params(CNFPFConfig),
    }
    config_class: ClassVar[type] = CNFPFConfig
    trainer_class = CNFPFTrainer
    #: the run seed of the replicate's nfpf row: CNFPF's pre-training is that row's model
    seed_as: ClassVar[str | None] = "nfpf"
    extra_keys: ClassVar[tuple[tuple[str, str], ...]] = tuple(
        (f"cnfpf_{k}", k) for k in ("val_bpd", "val_ess", "val_bpd_bootstrap", "val_ess_bootstrap")
    )

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.nfpf_fit_s = math.nan  # seconds of the NFPF pre-training (here or reused)

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Pre-train (or, in a compare, reuse) NFPF's model, then learn the proposal. In a
        compare the training goes through the compare's model folder, checkpointed after every
        epoch, so that `--resume` after a killed compare continues it."""
        self.device = torch.device(device)
        train, cfg = train.without_states(), self.config(seed)
        if self.cache_dir is None:
            trainer = train_with(CNFPFTrainer, train, val, cfg, device=device)
            assert isinstance(trainer, CNFPFTrainer)
            self.model, self.history = trainer.model, trainer.history
            self.nfpf_fit_s, self.reused_fit_s = trainer.nfpf_fit_s, trainer.nfpf_reused_s
            return
        self.model, ckpt, _, self.reused_fit_s = train_shared(
            CNFPFTrainer, train, val, cfg, self.cache_dir, device=device
        )
        self.history = list(ckpt.state.get("history", []))
        self.nfpf_fit_s = float(ckpt.state.get("nfpf_fit_s", math.nan))

    def extra_columns(self) -> dict[str, Any]:
        """The last epoch's validation numbers and the NFPF pre-training's seconds."""
        return {**super().extra_columns(), "cnfpf_nfpf_fit_s": self.nfpf_fit_s}

    def flow_model(self) -> NFPFModel:
        """NFPF's model inside CNFPF (the flow likelihood and the linear dynamics)."""
        return self.require_model().nfpf

    def evidence(
        self,
        sub: Observations,
        gen: torch.Generator,
        particles: int,
        dequant: torch.Generator | None = None,
    ) -> PFResult:
        """The PF with the learned proposal (or the prior) on one chunk, particles kept."""
        return self.require_model().evidence(
            sub, particles=particles, generator=gen, proposal=self._proposal(), keep=True,
            dequant_generator=dequant,
        )  # fmt: skip

    def _proposal(self) -> bool | str:
        """`CNFPFModel.filter_parts`'s proposal argument for `filter_proposal`."""
        choice = self.hparams["filter_proposal"]
        return "codes" if choice == "codes" else choice == "flow"

    def use_rao_blackwell(self) -> bool:
        """Whether the model filters Rao-Blackwellized (CNFPF's `rao_blackwell` setting)."""
        return bool(self.require_model().rao_blackwell)

    def filter_parts(self, generator: torch.Generator) -> tuple[Any, Any, Any]:
        """CNFPF's transition, initial and, unless ``filter_proposal=bootstrap``, its proposal."""
        return self.require_model().filter_parts(generator, proposal=self._proposal())
