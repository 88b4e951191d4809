"""The CNFPF model: NFPF's model plus a conditional-flow proposal (and optionally a
conditional-flow transition over NFPF's linear one), both starting at the identity.

    x~_t ~ p(x_t | x_{t-1}, u_{t-1}),  x_t = G(x~_t; e(y_t), x_{t-1}, u_{t-1})
    w_t ∝ p(y_t | x_t) p(x_t | x_{t-1}, u_{t-1}) / q(x_t | x_{t-1}, u_{t-1}, y_t)

G and e are in `latentbench.methods.cnfpf.proposal`; the image flow and the encoder run once per
frame.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from latentbench.datatypes import Observations
from latentbench.errors import UsageError
from latentbench.filtering import PFResult
from latentbench.methods.cnfpf.config import CNFPFConfig
from latentbench.methods.cnfpf.proposal import FlowDynamics, FlowProposal
from latentbench.methods.cnfpf.rao_blackwell import RBFlowInitialProposal, RBFlowProposal
from latentbench.methods.nfpf.config import NFPFConfig
from latentbench.methods.nfpf.model import FlowProposals, NFPFModel
from latentbench.methods.nfpf.rao_blackwell import PositionKalman, RBInitial, RBTransition
from latentbench.torch_settings import seeded

#: the bound on each coupling layer's log-scale and shift of the proposal's flows
SCALE_BOUND = 3.0

__all__ = ["CNFPFModel", "uses_rao_blackwell"]


def uses_rao_blackwell(cfg: CNFPFConfig, nfpf: NFPFConfig) -> bool:
    """Whether CNFPF filters with NFPF's Rao-Blackwellized filter (`cfg.rao_blackwell`; auto:
    where the NFPF model allows it, a position base and global linear dynamics, and the CNFPF
    transition is NFPF's linear one)."""
    allowed = nfpf.allows_rao_blackwell()
    if cfg.rao_blackwell == "on" and not (allowed and cfg.transition == "linear"):
        raise UsageError(
            "cnfpf: rao_blackwell=on needs an NFPF model with recipe=staged and "
            "dynamics=global, and transition=linear"
        )
    return cfg.rao_blackwell == "on" or (
        cfg.rao_blackwell == "auto" and allowed and cfg.transition == "linear"
    )


class CNFPFModel(nn.Module):
    """`nfpf` (image flow likelihood, linear dynamics), `proposal`, optional `flow_dynamics`."""

    def __init__(self, cfg: CNFPFConfig, nfpf: NFPFModel) -> None:
        super().__init__()
        self.cfg, self.nfpf = cfg, nfpf
        # NFPF's parameters stay fixed unless trained jointly; set here, so that a loaded model
        # has the trained one's flags: CPU convolutions pick their kernel by requires_grad, and
        # the particle filter's resampling turns those rounding differences into other paths
        nfpf.requires_grad_(not cfg.freeze_model)
        d = nfpf.cfg.latent_dim
        self.rao_blackwell = uses_rao_blackwell(cfg, nfpf.cfg)
        k = nfpf.position_kalman().W.shape[0] if self.rao_blackwell else None
        self.code_dim = 0  # the position dimensions of NFPF's codes in the proposal's context
        has_codes = nfpf.cfg.proposal == "codes" and nfpf.cfg.laplace_steps > 0
        if has_codes:  # the proposal sees the frames and, where NFPF has them, its codes
            self.code_dim = int(nfpf.position_kalman().W.shape[0])
        kw: dict[str, Any] = {
            "layers": cfg.flow_layers,
            "hidden": cfg.flow_hidden,
            "scale_bound": SCALE_BOUND,
        }
        with seeded(cfg.seed + 1):
            self.proposal = FlowProposal(
                nfpf.image_shape, d, 1, embed_dim=cfg.embed_dim, defensive=cfg.defensive,
                flow_dim=k, extra_context=2 * self.code_dim, **kw,
            )  # fmt: skip
            self.flow_dynamics = FlowDynamics(d, 1, **kw) if cfg.transition == "flow" else None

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
        proposal: bool | str = True,
        differentiable: bool = False,
        keep: bool = False,
        dequant_generator: torch.Generator | None = None,
        detach: bool = False,
    ) -> PFResult:
        """Particle filter over obs (images (N, T, C, H, W) uint8, controls (N, T, 1)).

        The image flow and the encoder run once per frame. ``proposal=False`` is the bootstrap
        filter on the same model, ``"codes"`` NFPF's codes proposal (`filter_parts`). Returns
        the `PFResult` (log_evidence (N,) in nats on [0, 1]^D).
        ``dequant_generator``: the dequantization noise's own stream (None: ``generator``).
        ``detach``: the proposal's draws carry no gradient, log q does (`FlowProposal.filtering`).
        """
        transition, initial, parts = self.filter_parts(generator, proposal=proposal, detach=detach)
        return self.nfpf.flow_filter(
            obs,
            particles=particles,
            generator=generator,
            transition=transition,
            initial=initial,
            proposals=parts,
            differentiable=differentiable,
            keep=keep,
            dequant_generator=dequant_generator,
        )

    def filter_parts(
        self, generator: torch.Generator, *, proposal: bool | str = True, detach: bool = False
    ) -> tuple[Any, Any, FlowProposals | None]:
        """(transition, initial or None, the proposal's parts or None for the bootstrap) of one
        filter run, on one generator: with `rao_blackwell` NFPF's Rao-Blackwellized transition
        and the learned proposal over the position (`methods/cnfpf/rao_blackwell.py`), sharing
        one `PositionKalman`. ``proposal="codes"``: NFPF's own codes proposal on the same
        model (a reference; needs an NFPF model of the staged recipe)."""
        if proposal == "codes":
            if self.nfpf.cfg.proposal != "codes" or self.flow_dynamics is not None:
                raise UsageError(
                    "cnfpf: filter_proposal=codes needs an NFPF model of recipe=staged "
                    "and transition=linear"
                )
            return self.nfpf.filter_parts(
                generator, proposal=True, rao_blackwell=self.rao_blackwell
            )
        if not self.rao_blackwell:
            parts = self.proposal_parts(generator, detach) if proposal else None
            return self.transition(generator), None, parts
        kf = self.nfpf.position_kalman()
        parts = self.proposal_parts(generator, detach, kf) if proposal else None
        return RBTransition(kf, generator), RBInitial(kf, generator), parts

    def proposal_parts(
        self,
        generator: torch.Generator | None,
        detach: bool = False,
        kf: PositionKalman | None = None,
    ) -> FlowProposals:
        """The learned proposal: frame embeddings (`FlowProposal.embed`), then its objects
        (over the position p of the Rao-Blackwellized filter when `kf` is given)."""

        def embed(y: Tensor, observed: Tensor | None) -> Tensor:
            v, _ = self.nfpf.flow.prescale.inverse(y.flatten(0, 1))
            feats = self.proposal.embed(v.reshape(y.shape), observed)
            if not self.code_dim:
                return feats
            k = self.code_dim  # NFPF's codes: the mode a_t (k) and its covariance R_t (k, k)
            codes = self.nfpf.code_features(y)
            var = codes[..., k:].unflatten(-1, (k, k)).diagonal(dim1=-2, dim2=-1)
            return torch.cat([feats, codes[..., :k], var.clamp_min(1e-12).log()], -1)

        def make(feats: Tensor, transition: Any, initial: Any) -> tuple[Any, Any]:
            if kf is not None:
                return (
                    RBFlowProposal(self.proposal, feats, kf, generator, detach),
                    RBFlowInitialProposal(self.proposal, feats, kf, generator, detach),
                )
            return self.proposal.filtering(
                feats, transition, initial, centre=self.step_mean,
                initial_centre=self.nfpf.dynamics.mu0, generator=generator, detach=detach,
            )  # fmt: skip

        return FlowProposals(embed, make)

    def new_modules(self) -> list[nn.Module]:
        """The modules CNFPF adds to NFPF."""
        return [self.proposal] + ([self.flow_dynamics] if self.flow_dynamics is not None else [])
