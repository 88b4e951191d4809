"""The CNFPF model: NFPF's model plus a conditional-flow proposal (and optionally a
conditional-flow transition over NFPF's linear one), both starting at the identity.

    x~_t ~ p(x_t | x_{t-1}, u_{t-1}),  x_t = G(x~_t; e(y_t), x_{t-1}, u_{t-1})
    w_t ∝ p(y_t | x_t) p(x_t | x_{t-1}, u_{t-1}) / q(x_t | x_{t-1}, u_{t-1}, y_t)

G and e are in `latentbench.models.proposal`; the image flow and the encoder run once per frame.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from latentbench.datatypes import Observations
from latentbench.filtering import PFResult
from latentbench.methods.cnfpf.config import CNFPFConfig
from latentbench.methods.nfpf.model import FlowProposals, NFPFModel
from latentbench.models.proposal import FlowDynamics, FlowProposal
from latentbench.torch_settings import seeded

__all__ = ["CNFPFModel"]


class CNFPFModel(nn.Module):
    """`nfpf` (image flow likelihood, linear dynamics), `proposal`, optional `flow_dynamics`."""

    def __init__(self, cfg: CNFPFConfig, nfpf: NFPFModel) -> None:
        super().__init__()
        self.cfg, self.nfpf = cfg, nfpf
        d = nfpf.cfg.latent_dim
        kw: dict[str, Any] = {
            "layers": cfg.flow_layers,
            "hidden": cfg.flow_hidden,
            "scale_bound": cfg.scale_bound,
        }
        with seeded(cfg.seed + 1):
            self.proposal = FlowProposal(
                nfpf.image_shape, d, 1, embed_dim=cfg.embed_dim, defensive=cfg.defensive, **kw
            )
            self.flow_dynamics = FlowDynamics(d, 1, **kw) if cfg.dynamics == "flow" else None

    def transition(self, generator: torch.Generator | None) -> Any:
        """The filtering `Transition`: NFPF's linear-Gaussian one, or the flow over it."""
        if self.flow_dynamics is None:
            return self.nfpf.dynamics.transition(generator)
        return self.flow_dynamics.transition(self.nfpf.dynamics, generator)

    def step_mean(self, x_prev: Tensor, u_prev: Tensor) -> Tensor:
        """The prior's noise-free step (the proposal's centre): (N, M, d), (N, c) -> (N, M, d)."""
        if self.flow_dynamics is None:
            return self.nfpf.dynamics.mean(x_prev, u_prev)
        return self.flow_dynamics.step_mean(self.nfpf.dynamics, x_prev, u_prev)

    def rollout(self, x: Tensor, controls: Tensor) -> Tensor:
        """Noise-free open loop: x (N, M, d), controls (N, k, c) -> (N, M, d)."""
        if self.flow_dynamics is None:
            return self.nfpf.dynamics.rollout(x, controls)
        return self.flow_dynamics.rollout(self.nfpf.dynamics, x, controls)

    def evidence(
        self,
        obs: Observations,
        *,
        particles: int,
        generator: torch.Generator,
        proposal: bool = True,
        differentiable: bool = False,
        keep: bool = False,
        dequant_generator: torch.Generator | None = None,
    ) -> PFResult:
        """Particle filter over obs (images (N, T, C, H, W) uint8, controls (N, T, 1)).

        The image flow and the encoder run once per frame. ``proposal=False`` is the bootstrap
        filter on the same model. Returns the `PFResult` (log_evidence (N,) in nats on [0, 1]^D).
        ``dequant_generator``: the dequantization noise's own stream (None: ``generator``).
        """
        return self.nfpf.flow_filter(
            obs,
            particles=particles,
            generator=generator,
            transition=self.transition(generator),
            proposals=self.proposal_parts(generator) if proposal else None,
            differentiable=differentiable,
            keep=keep,
            dequant_generator=dequant_generator,
        )

    def proposal_parts(self, generator: torch.Generator | None) -> FlowProposals:
        """The learned proposal: frame embeddings (`FlowProposal.embed`), then its objects."""

        def embed(y: Tensor) -> Tensor:
            v, _ = self.nfpf.flow.prescale.inverse(y.flatten(0, 1))
            return self.proposal.embed(v.reshape(y.shape))

        def make(feats: Tensor, transition: Any, initial: Any) -> tuple[Any, Any]:
            return self.proposal.filtering(
                feats, transition, initial, centre=self.step_mean,
                initial_centre=self.nfpf.dynamics.mu0, generator=generator,
            )  # fmt: skip

        return FlowProposals(embed, make)

    def new_modules(self) -> list[nn.Module]:
        """The modules CNFPF adds to NFPF."""
        return [self.proposal] + ([self.flow_dynamics] if self.flow_dynamics is not None else [])
