"""CNFPF's learned proposal inside NFPF's Rao-Blackwellized filter (`methods/nfpf/rao_blackwell`).

With ``base_input="position"`` the particles need only cover the position p = W x + b (k
numbers); the rest of the state is the exact Kalman posterior given each particle's path, and a
particle is its conditional mean m_t. The bootstrap proposal there draws p_t from its predictive
N(W m^-_t + b, S_t). The learned proposal pushes that draw through CNFPF's conditional flow G,
which now acts on the k position coordinates and scales about the predicted position:

    p~_t ~ N(c_t, S_t),  c_t = W m^-_t + b,   p_t = G(p~_t; [e(y_t), m_{t-1}, u_{t-1}, c_t])
    log q(p_t) = log N(p~_t; c_t, S_t) - log |det dG/dp~|,   m_t = m^-_t + K_t (p_t - c_t)

log q is a density on the same k coordinates as `RBTransition.log_prob`, so the weights
p(y|p) N(p; c, S) / q(p) are exact and the evidence estimate unbiased. The defensive mixture
and the detached (inclusive-KL) draws work as in `latentbench.methods.cnfpf.proposal`.

Shapes: N trajectories, M particles, d latent, k position, E embedding.
"""

from __future__ import annotations

import torch
from torch import Tensor

from latentbench.methods.cnfpf.proposal import (
    ConditionalVectorFlow,
    FlowProposal,
    push_through,
    pushed_log_prob,
)
from latentbench.methods.nfpf.rao_blackwell import PositionKalman, chol_log_prob

__all__ = ["RBFlowProposal", "RBFlowInitialProposal"]


class _RBFlow:
    """What the step and initial proposals share: a draw of p and its density under q."""

    def __init__(
        self,
        owner: FlowProposal,
        feats: Tensor,
        kf: PositionKalman,
        generator: torch.Generator | None,
        detach: bool = False,
    ) -> None:
        self.owner, self.feats, self.kf = owner, feats, kf
        self.generator, self.detach = generator, detach

    def _density(
        self, flow: ConditionalVectorFlow, p: Tensor, centre: Tensor, chol: Tensor, ctx: Tensor
    ) -> Tensor:
        """log q(p): p, centre (N, M, k), chol S_t (k, k), ctx (N, M, K) -> (N, M)."""
        log_pred = lambda x: chol_log_prob(x - centre, chol)  # noqa: E731
        return pushed_log_prob(self.owner, flow, p, log_pred, ctx, centre)

    def _draw(
        self,
        flow: ConditionalVectorFlow,
        prior: Tensor,
        centre: Tensor,
        chol: Tensor,
        ctx: Tensor,
        t: int,
    ) -> tuple[Tensor, Tensor]:
        """m_t (N, M, d) and log q(p_t) (N, M) from m^- (N, M, d) and the flow's inputs."""
        if self.detach:
            with torch.no_grad():
                p = self._draw_p(flow, centre, chol, ctx)[0]
            return self.kf.condition(prior, p, t), self._density(flow, p, centre, chol, ctx)
        p, log_q = self._draw_p(flow, centre, chol, ctx)
        return self.kf.condition(prior, p, t), log_q

    def _draw_p(
        self, flow: ConditionalVectorFlow, centre: Tensor, chol: Tensor, ctx: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Reparameterized p (N, M, k) and log q (N, M): the predictive's draw pushed through."""
        eps = torch.randn(
            centre.shape, generator=self.generator, dtype=centre.dtype, device=centre.device
        )
        p0 = centre + eps @ chol.T
        log_pred = lambda x: chol_log_prob(x - centre, chol)  # noqa: E731
        return push_through(
            self.owner, flow, p0, log_pred(p0), log_pred, ctx, centre, self.generator
        )


class RBFlowProposal(_RBFlow):
    """q(p_t | m_{t-1}, u_{t-1}, y_t) (filtering `Proposal` protocol over the means m_t).

    Arguments:
        owner: the `FlowProposal` (built with ``flow_dim=k``). feats: (N, T, E) embeddings.
        kf: the shared `PositionKalman`. generator: noise and mixture choices.
        detach: draws without gradient, log q recomputed at them (the inclusive-KL objective).
    """

    def _inputs(self, m_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, ...]:
        """(m^- (N, M, d), centre (N, M, k), chol S_t (k, k), context (N, M, K))."""
        n, m, _ = m_prev.shape
        prior = self.kf.predicted_mean(m_prev, u_prev, n, m)
        centre = self.kf.position(prior)
        _, chol = self.kf.gain(t, prior)
        u = u_prev[:, None].expand(n, m, -1).to(m_prev.dtype)
        ctx = torch.cat([self.feats[:, t, None].expand(n, m, -1), m_prev, u, centre], -1)
        return prior, centre, chol, ctx

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """m_{t-1} (N, M, d), u_prev (N, c) -> m_t (N, M, d), log q(p_t) (N, M)."""
        if self.detach:
            x_prev = x_prev.detach()
        prior, centre, chol, ctx = self._inputs(x_prev, u_prev, t)
        return self._draw(self.owner.step_flow, prior, centre, chol, ctx, t)

    def log_prob(self, x: Tensor, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """log q(p_t) at given means: x, x_prev (N, M, d), u_prev (N, c) -> (N, M)."""
        _, centre, chol, ctx = self._inputs(x_prev, u_prev, t)
        return self._density(self.owner.step_flow, self.kf.position(x), centre, chol, ctx)


class RBFlowInitialProposal(_RBFlow):
    """q(p_0 | y_0) (filtering `InitialProposal` protocol over the means m_0)."""

    def _inputs(self, n: int, m: int) -> tuple[Tensor, ...]:
        prior = self.kf.predicted_mean(None, None, n, m)
        centre = self.kf.position(prior)
        _, chol = self.kf.gain(0, prior)
        return prior, centre, chol, self.feats[:, 0, None].expand(n, m, -1)

    def sample(self, n: int, m: int) -> tuple[Tensor, Tensor]:
        """-> m_0 (n, m, d), log q(p_0) (n, m)."""
        prior, centre, chol, ctx = self._inputs(n, m)
        return self._draw(self.owner.init_flow, prior, centre, chol, ctx, 0)

    def log_prob(self, x: Tensor) -> Tensor:
        """log q(p_0) at given means: x (n, m, d) -> (n, m)."""
        _, centre, chol, ctx = self._inputs(*x.shape[:2])
        return self._density(self.owner.init_flow, self.kf.position(x), centre, chol, ctx)
