"""NFPF as an estimator: `fit` trains `latentbench.methods.nfpf.train.NFPFTrainer`, `filter`
runs a particle filter with the learned flow likelihood (`latentbench.estimators.flow_pf`): the
bootstrap PF or the model's own proposal (`filter_proposal`: codes for the staged recipe,
encoder from scratch), and the Rao-Blackwellized filter over the position or not
(`rao_blackwell`, `rao_blackwell.py`); with the defaults, the staged recipe, both are `auto`:
the codes proposal, Rao-Blackwellized.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch

from latentbench.config import ParamSpec, config_params
from latentbench.datatypes import Observations, SplitData
from latentbench.errors import UsageError
from latentbench.estimators.flow_pf import PARTICLES, FlowPFEstimator
from latentbench.filtering import PFResult
from latentbench.methods.nfpf.config import NFPFConfig
from latentbench.methods.nfpf.model import NFPFModel
from latentbench.methods.nfpf.train import NFPFTrainer
from latentbench.model_cache import train_shared
from latentbench.training import train_with

__all__ = ["NFPFEstimator"]


class NFPFEstimator(FlowPFEstimator):
    """Normalizing-flow particle filter (the NFPF report's method)."""

    # the published standard fit_s (926 s) less ae-kf's autoencoder (660 s), which is shared
    standard_cost_s: ClassVar[float | None] = 266.0
    #: the staged start is ae-kf's autoencoder: under the ae-kf row's seed it is that row's model
    seed_as: ClassVar[str | None] = "ae-kf"

    name: ClassVar[str] = "nfpf"
    description: ClassVar[str] = "flow likelihood, linear dynamics, particle filter"
    params: ClassVar[dict[str, ParamSpec]] = {
        "particles": PARTICLES,
        "filter_proposal": ParamSpec(
            "auto",
            "test-time proposal: bootstrap, the model's own (codes with recipe=staged, encoder "
            "with recipe=scratch), or auto (codes for recipe=staged, else bootstrap)",
            ("auto", "bootstrap", "codes", "encoder"),
        ),
        "rao_blackwell": ParamSpec(
            "auto",
            "test-time filter with particles over the position p only and an exact Kalman "
            "filter for the rest: on (needs recipe=staged, dynamics=global), off, or auto "
            "(on where the model allows it)",
            ("auto", "on", "off"),
        ),
        **config_params(NFPFConfig),
    }

    config_class: ClassVar[type] = NFPFConfig
    trainer_class = NFPFTrainer
    extra_keys: ClassVar[tuple[tuple[str, str], ...]] = (
        ("nfpf_val_bpd", "val_bpd"),
        ("nfpf_train_frames_per_s", "frames_per_s"),
    )

    def fit(self, train: SplitData, val: SplitData, *, seed: int, device: str) -> None:
        """Train from train windows (images and controls only); val for diagnostics. In a
        compare (`cache_dir` set) the model is shared with the runs that train the same one
        (CNFPF's pre-training of this replicate), and its staged start's autoencoder with the
        ae-kf row's."""
        self.device = torch.device(device)
        train, cfg = train.without_states(), self.config(seed)
        if self.cache_dir is None:
            trainer = train_with(NFPFTrainer, train, val, cfg, device=device)
            self.model, self.history = trainer.model, trainer.history
            return
        self.model, ckpt, _, self.reused_fit_s = train_shared(
            NFPFTrainer, train, val, cfg, self.cache_dir, device=device
        )
        self.history = list(ckpt.state.get("history", []))

    def use_proposal(self) -> bool:
        """Whether the test filter uses the training proposal (`filter_proposal`)."""
        choice, own = self.hparams["filter_proposal"], self.flow_model().cfg.proposal
        if choice == "auto":
            return bool(own == "codes")
        if choice != "bootstrap" and choice != own:
            raise UsageError(
                f"nfpf: filter_proposal={choice}: this model's proposal is {own} "
                f"(recipe={self.flow_model().cfg.recipe})"
            )
        return bool(choice == own)

    def use_rao_blackwell(self) -> bool:
        """Whether the test filter is the Rao-Blackwellized one (`rao_blackwell`)."""
        choice = self.hparams.get("rao_blackwell", "off")
        if choice == "auto":
            cfg = self.flow_model().cfg
            return bool(cfg.allows_rao_blackwell())
        return bool(choice == "on")

    def flow_model(self) -> NFPFModel:
        """The trained NFPF model itself."""
        model = self.require_model()
        assert isinstance(model, NFPFModel)
        return model

    def evidence(
        self,
        sub: Observations,
        gen: torch.Generator,
        particles: int,
        dequant: torch.Generator | None = None,
    ) -> PFResult:
        """The test-time particle filter on one chunk, particles kept."""
        return self.require_model().evidence(
            sub,
            particles=particles,
            generator=gen,
            keep=True,
            proposal=self.use_proposal(),
            dequant_generator=dequant,
            rao_blackwell=self.use_rao_blackwell(),
        )

    def filter_parts(self, generator: torch.Generator) -> tuple[Any, Any, Any]:
        """The test filter's (transition, initial or None, proposal parts or None), built on
        one generator: what `online` steps with."""
        return self.flow_model().filter_parts(
            generator, proposal=self.use_proposal(), rao_blackwell=self.use_rao_blackwell()
        )
