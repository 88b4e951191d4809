"""Conditional vector flows for the CNFPF: a learned proposal and an optional flow transition.

Following Chen, Wen & Li (2021, "Differentiable particle filters with conditional normalizing
flows"), the proposal pushes a draw from the transition prior through an invertible map that
looks at the current image:

    x~_t ~ p(x_t | x_{t-1}, u_{t-1}),   x_t = G(x~_t; c_t),   c_t = [e(y_t), x_{t-1}, u_{t-1}]
    log q(x_t | x_{t-1}, u_{t-1}, y_t) = log p(x~_t | x_{t-1}, u_{t-1}) - log |det dG/dx~|

with e a small conv encoder of the (pre-scaled) frame, run once per frame. G is a stack of
conditional affine coupling layers (`ConditionalAffineCoupling`, normflows' `Flow` interface:
``forward`` is the sampling direction). Every layer's last linear map starts at zero, so G
starts as the exact identity and the proposal as the transition prior (the bootstrap filter,
bit for bit); `FlowProposal.reset_to_prior` restores that.

`FlowDynamics` is the paper's conditional-flow transition: the NFPF linear-Gaussian transition
pushed through a flow F(.; [x_{t-1}, u_{t-1}]), p(x_t | x_{t-1}, u) = N(F^-1(x_t); A x + B u, Q)
|det dF^-1/dx_t|, again starting at the identity (i.e. at the linear model).

Shapes: N trajectories, M particles, d latent, c control, E embedding, K context features.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import normflows as nf  # type: ignore[import-untyped]
import torch
from torch import Tensor, nn

from latentbench.filtering import Initial, Transition
from latentbench.models.dynamics import LatentTransition, LinearDynamics
from latentbench.models.encoders import FrameEncoder

__all__ = [
    "ConditionalAffineCoupling",
    "ConditionalVectorFlow",
    "mix_log_prob",
    "push_through",
    "pushed_log_prob",
    "FlowProposal",
    "FlowDynamics",
    "FlowTransition",
    "prior_sample",
    "Centre",
]


class ConditionalAffineCoupling(nf.flows.Flow):
    """x = z + (exp(s) - 1) (z - c) + t where ``mask`` is 0; (s, t) = net([z * mask, ctx]).

    That is x = c + exp(s) (z - c) + t: a scaling about a centre c (0 unless given), written so
    that s = t = 0 is the identity bit for bit. A mask of all zeros gives an elementwise affine
    map whose parameters depend on the context only. s = b tanh(raw_s / b) and
    t = b tanh(raw_t / b), b = ``scale_bound``. The last layer of ``net`` starts at zero: identity.

    Arguments:
        dim: d. context_dim: K. mask: (d,) 0/1, the coordinates that condition (kept as they are).
        hidden: width of the two hidden layers. scale_bound: the bound on |s|.
    """

    def __init__(
        self,
        dim: int,
        context_dim: int,
        mask: Tensor,
        *,
        hidden: int = 64,
        scale_bound: float = 5.0,
    ) -> None:
        super().__init__()
        self.register_buffer("mask", mask.float().reshape(dim))
        self.bound = float(scale_bound)
        last = nn.Linear(hidden, 2 * dim)
        self.net = nn.Sequential(
            nn.Linear(dim + context_dim, hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            last,
        )
        self.reset_to_identity()

    @torch.no_grad()
    def reset_to_identity(self) -> None:
        """Zero the last linear layer of the conditioner (s = t = 0)."""
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        last.weight.zero_()
        last.bias.zero_()

    def _params(self, z: Tensor, context: Tensor) -> tuple[Tensor, Tensor]:
        """(s, t), each (B, d), zero on the conditioning coordinates."""
        out = self.net(torch.cat([z * self.mask, context], -1))
        raw, shift = out.chunk(2, -1)
        free = 1.0 - self.mask
        b = self.bound
        return b * torch.tanh(raw / b) * free, b * torch.tanh(shift / b) * free

    def forward(  # type: ignore[override]
        self, z: Tensor, context: Tensor, centre: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Sampling direction: z, centre (B, d), context (B, K) -> x (B, d), log-det (B,)."""
        s, t = self._params(z, context)
        c = 0.0 if centre is None else centre
        return z + torch.expm1(s) * (z - c) + t, s.sum(-1)

    def inverse(  # type: ignore[override]
        self, x: Tensor, context: Tensor, centre: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Density direction: x, centre (B, d), context (B, K) -> z (B, d), log-det (B,)."""
        s, t = self._params(x, context)  # the conditioning coordinates of x and z agree
        c = 0.0 if centre is None else centre
        return c + (x - t - c) * torch.exp(-s), -s.sum(-1)


class ConditionalVectorFlow(nn.Module):
    """One context-only elementwise affine layer (scaling about an optional centre), then
    `layers` couplings with alternating masks.

    Arguments:
        dim: d. context_dim: K. layers: number of coupling layers. hidden, scale_bound: see
        `ConditionalAffineCoupling`.
    """

    def __init__(
        self,
        dim: int,
        context_dim: int,
        *,
        layers: int = 4,
        hidden: int = 64,
        scale_bound: float = 5.0,
    ) -> None:
        super().__init__()
        half = (torch.arange(dim) % 2).float()
        masks = [torch.zeros(dim)] + [half if i % 2 else 1.0 - half for i in range(layers)]
        self.layers = nn.ModuleList(
            ConditionalAffineCoupling(dim, context_dim, m, hidden=hidden, scale_bound=scale_bound)
            for m in masks
        )

    def reset_to_identity(self) -> None:
        """Make every layer the exact identity."""
        for layer in self.layers:
            layer.reset_to_identity()  # type: ignore[operator]

    def forward(
        self, z: Tensor, context: Tensor, centre: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Sampling direction: z, centre (..., d), context (..., K) -> x (..., d), log-det (...)."""
        d, lead = z.shape[-1], z.shape[:-1]
        x, c = z.reshape(-1, d), context.reshape(-1, context.shape[-1])
        cen = None if centre is None else centre.reshape(-1, d)
        log_det = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        for i, layer in enumerate(self.layers):
            x, ld = layer(x, c, cen if i == 0 else None)
            log_det = log_det + ld
        return x.reshape(z.shape), log_det.reshape(lead)

    def inverse(
        self, x: Tensor, context: Tensor, centre: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Density direction: x, centre (..., d), context (..., K) -> z (..., d), log-det (...)."""
        d, lead = x.shape[-1], x.shape[:-1]
        z, c = x.reshape(-1, d), context.reshape(-1, context.shape[-1])
        cen = None if centre is None else centre.reshape(-1, d)
        log_det = torch.zeros(z.shape[0], dtype=z.dtype, device=z.device)
        for i in range(len(self.layers) - 1, -1, -1):
            z, ld = self.layers[i].inverse(z, c, cen if i == 0 else None)  # type: ignore[operator]
            log_det = log_det + ld
        return z.reshape(x.shape), log_det.reshape(lead)


def prior_sample(transition: Any, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
    """Draw x~ from a filtering `Transition` and its log density: (N, M, d), (N, M).

    Uses ``transition.sample_and_log_prob`` where it exists (a flow transition gets its density
    from the sampling pass), else ``sample`` followed by ``log_prob``.
    """
    if hasattr(transition, "sample_and_log_prob"):
        return transition.sample_and_log_prob(x_prev, u_prev, t)  # type: ignore[no-any-return]
    x = transition.sample(x_prev, u_prev, t)
    return x, transition.log_prob(x, x_prev, u_prev, t)


Centre = Callable[[Tensor, Tensor], Tensor]
"""``(x_prev (N, M, d), u_prev (N, c)) -> (N, M, d)``: the prior mean, the proposal's centre."""


def mix_log_prob(log_flow: Tensor, log_prior: Tensor, alpha: float) -> Tensor:
    """log((1 - alpha) q_flow + alpha p): (N, M), (N, M) -> (N, M)."""
    return torch.logaddexp(log_flow + math.log1p(-alpha), log_prior + math.log(alpha))


LogPrior = Callable[[Tensor], Tensor]
"""``x (N, M, k) -> log p(x) (N, M)``: the density the flow pushes forward."""


def push_through(
    owner: FlowProposal,
    flow: ConditionalVectorFlow,
    x0: Tensor,
    log_p0: Tensor,
    log_prior: LogPrior,
    ctx: Tensor,
    centre: Tensor | None,
    generator: torch.Generator | None,
) -> tuple[Tensor, Tensor]:
    """Prior draws x0 (N, M, k) with log p(x0) (N, M) pushed through `flow`: (x, log q).

    With the owner's defensive mixture each particle keeps its prior draw with probability
    alpha, and log q is the mixture density (q_flow at a prior draw through the inverse).
    The one draw of the step, initial and Rao-Blackwellized proposals.
    """
    x1, log_det = flow(x0, ctx, centre)
    alpha = owner.defensive
    if alpha <= 0.0:
        return x1, log_p0 - log_det
    pick = owner.pick_prior(x0, generator)
    z, log_det_inv = flow.inverse(x0, ctx, centre)  # q_flow at the prior draws
    log_q0 = mix_log_prob(log_prior(z) + log_det_inv, log_p0, alpha)
    log_q1 = mix_log_prob(log_p0 - log_det, log_prior(x1), alpha)
    return torch.where(pick[..., None], x0, x1), torch.where(pick, log_q0, log_q1)


def pushed_log_prob(
    owner: FlowProposal,
    flow: ConditionalVectorFlow,
    x: Tensor,
    log_prior: LogPrior,
    ctx: Tensor,
    centre: Tensor | None,
) -> Tensor:
    """log q at given points x (N, M, k) -> (N, M): `push_through`'s density, by the inverse."""
    z, log_det_inv = flow.inverse(x, ctx, centre)
    log_flow = log_prior(z) + log_det_inv
    if owner.defensive <= 0.0:
        return log_flow
    return mix_log_prob(log_flow, log_prior(x), owner.defensive)


class _StepProposal:
    """q(x_t | x_{t-1}, u_{t-1}, y_t) of a `FlowProposal` (filtering `Proposal` protocol).

    With ``detach`` the draws carry no gradient and log q is recomputed at them through the
    flow's inverse: the score of q at fixed particles, which the inclusive-KL objective needs.
    """

    def __init__(
        self,
        owner: FlowProposal,
        feats: Tensor,
        transition: Transition,
        centre: Centre | None,
        generator: torch.Generator | None,
        detach: bool = False,
    ) -> None:
        self.owner, self.feats, self.transition = owner, feats, transition
        self.centre, self.generator, self.detach = centre, generator, detach

    def _context(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor | None]:
        """The flow's context (N, M, K) and centre (N, M, d) or None."""
        n, m, _ = x_prev.shape
        u = u_prev[:, None].expand(n, m, -1).to(x_prev.dtype)
        c = None if self.centre is None else self.centre(x_prev, u_prev)
        slot = torch.zeros_like(x_prev) if c is None else c
        return torch.cat([self.feats[:, t, None].expand(n, m, -1), x_prev, u, slot], -1), c

    def _log_prior(self, x_prev: Tensor, u_prev: Tensor, t: int) -> LogPrior:
        return lambda x: self.transition.log_prob(x, x_prev, u_prev, t)

    def log_prob(self, x: Tensor, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """log q at given particles: x, x_prev (N, M, d), u_prev (N, c) -> (N, M)."""
        ctx, c = self._context(x_prev, u_prev, t)
        return pushed_log_prob(
            self.owner, self.owner.step_flow, x, self._log_prior(x_prev, u_prev, t), ctx, c
        )

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """x_prev (N, M, d), u_prev (N, c) -> x_t (N, M, d), log q (N, M)."""
        if self.detach:
            with torch.no_grad():
                x = self._draw(x_prev, u_prev, t)[0]
            return x, self.log_prob(x, x_prev.detach(), u_prev, t)
        return self._draw(x_prev, u_prev, t)

    def _draw(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """Reparameterized draws and their log q: (N, M, d), (N, M)."""
        x0, log_p0 = prior_sample(self.transition, x_prev, u_prev, t)
        ctx, c = self._context(x_prev, u_prev, t)
        log_prior = self._log_prior(x_prev, u_prev, t)
        return push_through(
            self.owner, self.owner.step_flow, x0, log_p0, log_prior, ctx, c, self.generator
        )


class _InitialProposal:
    """q(x_0 | y_0) of a `FlowProposal` (filtering `InitialProposal` protocol); ``detach`` as
    for `_StepProposal`."""

    def __init__(
        self,
        owner: FlowProposal,
        feats: Tensor,
        initial: Initial,
        centre: Tensor | None,
        generator: torch.Generator | None,
        detach: bool = False,
    ) -> None:
        self.owner, self.feats, self.initial = owner, feats, initial
        self.centre, self.generator, self.detach = centre, generator, detach

    def log_prob(self, x: Tensor) -> Tensor:
        """log q at given particles: x (n, m, d) -> (n, m)."""
        c = None if self.centre is None else self.centre.expand_as(x)
        ctx = self.feats[:, 0, None].expand(*x.shape[:2], -1)
        return pushed_log_prob(self.owner, self.owner.init_flow, x, self.initial.log_prob, ctx, c)

    def sample(self, n: int, m: int) -> tuple[Tensor, Tensor]:
        """-> x_0 (n, m, d), log q (n, m)."""
        if self.detach:
            with torch.no_grad():
                x = self._draw(n, m)[0]
            return x, self.log_prob(x)
        return self._draw(n, m)

    def _draw(self, n: int, m: int) -> tuple[Tensor, Tensor]:
        """Reparameterized draws and their log q: (n, m, d), (n, m)."""
        x0 = self.initial.sample(n, m)
        log_p0 = self.initial.log_prob(x0)
        c = None if self.centre is None else self.centre.expand_as(x0)
        ctx = self.feats[:, 0, None].expand(n, m, -1)
        return push_through(
            self.owner, self.owner.init_flow, x0, log_p0, self.initial.log_prob, ctx, c,
            self.generator,
        )  # fmt: skip


class FlowProposal(nn.Module):
    """The learned proposal: `encoder` e (of frame t and y_t - y_{t-1}), `step_flow` G (context
    [e(y_t), x_{t-1}, u_{t-1}, c] with c the prior mean, also the centre of its first layer's
    scaling) and `init_flow` G_0 (context e(y_0), centre the mean of x_0).

    Arguments:
        image_shape: (C, H, W). latent_dim: d. control_dim: c. embed_dim: E.
        layers, hidden, scale_bound: see `ConditionalVectorFlow`.
        defensive: alpha of the defensive mixture q = (1 - alpha) q_flow + alpha p (0: q_flow
            alone). Each particle comes from the prior with probability alpha; its weight
            carries the mixture density, so w <= p(y | x) / alpha and the filter is never far
            worse than a bootstrap filter with alpha M particles.
        flow_dim: the dimension the flows act on (None: d, the state; the Rao-Blackwellized
            proposal, `latentbench.methods.cnfpf.rao_blackwell`, gives k, the position). The
            step flow's context is [e(y_t), x_{t-1} (d), u_{t-1}, its centre (flow_dim)].
        extra_context: frame features appended to e(y_t) by the caller (`filtering`'s feats are
            then (N, T, E + extra_context)).
    """

    def __init__(
        self,
        image_shape: tuple[int, int, int],
        latent_dim: int,
        control_dim: int = 1,
        *,
        embed_dim: int = 32,
        layers: int = 4,
        hidden: int = 64,
        scale_bound: float = 5.0,
        defensive: float = 0.0,
        flow_dim: int | None = None,
        extra_context: int = 0,
    ) -> None:
        super().__init__()
        if not 0.0 <= defensive < 1.0:
            raise ValueError(f"defensive must be in [0, 1), got {defensive}")
        self.defensive = float(defensive)
        kw: dict[str, Any] = {"layers": layers, "hidden": hidden, "scale_bound": scale_bound}
        c, h, w = image_shape
        self.encoder = FrameEncoder(
            (2 * c, h, w), embed_dim, conv=(16, 32, 32), kernel=3, activation="silu",
            out_activation=True,
        )  # fmt: skip
        k = latent_dim if flow_dim is None else flow_dim
        feats = embed_dim + extra_context
        self.step_flow = ConditionalVectorFlow(k, feats + latent_dim + control_dim + k, **kw)
        self.init_flow = ConditionalVectorFlow(k, feats, **kw)

    def reset_to_prior(self) -> None:
        """Make both flows the identity: the proposal becomes the transition prior."""
        self.step_flow.reset_to_identity()
        self.init_flow.reset_to_identity()

    def pick_prior(self, x: Tensor, generator: torch.Generator | None) -> Tensor:
        """Which particles come from the prior: x (N, M, d) -> (N, M) bool, P = `defensive`."""
        u = torch.rand(x.shape[:2], generator=generator, device=x.device)
        return u < self.defensive

    def embed(self, v: Tensor, observed: Tensor | None = None) -> Tensor:
        """Frame embeddings, once per frame: v (N, T, C, H, W) pre-scaled -> (N, T, E).

        The encoder sees frame t and its difference to frame t - 1: zero at t = 0, and where
        frame t or t - 1 is missing (`observed` (N, T) bool False), since a missing frame's
        image is a blank and its difference would be the whole scene.
        """
        diff = v - torch.cat([v[:, :1], v[:, :-1]], 1)
        if observed is not None:
            both = observed & torch.cat([observed[:, :1], observed[:, :-1]], 1)
            diff = torch.where(both[:, :, None, None, None], diff, torch.zeros_like(diff))
        return self.encoder(torch.cat([v, diff], 2).flatten(0, 1)).reshape(*v.shape[:2], -1)

    def filtering(
        self,
        feats: Tensor,
        transition: Transition,
        initial: Initial,
        *,
        centre: Centre | None = None,
        initial_centre: Tensor | None = None,
        generator: torch.Generator | None = None,
        detach: bool = False,
    ) -> tuple[_StepProposal, _InitialProposal]:
        """The filtering proposal objects for one batch.

        Arguments:
            feats: (N, T, E) frame embeddings (`embed`). transition, initial: the prior.
            centre: the prior mean function (None: centre 0 and a zero context slot).
            initial_centre: (d,) the mean of x_0, or None.
            generator: source of the defensive-mixture choices.
            detach: draws without gradient, log q recomputed at them with gradient (the
                inclusive-KL objective's score; the samples are then not reparameterized).
        """
        return (
            _StepProposal(self, feats, transition, centre, generator, detach),
            _InitialProposal(self, feats, initial, initial_centre, generator, detach),
        )


class FlowTransition:
    """p(x_t | x_{t-1}, u_{t-1}) of a `FlowDynamics` over `LinearDynamics` (filtering protocol)."""

    def __init__(
        self, flow: FlowDynamics, linear: LinearDynamics, generator: torch.Generator | None
    ) -> None:
        self.flow, self.base = flow, LatentTransition(linear, generator)

    def sample_and_log_prob(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """x_prev (N, M, d), u_prev (N, c) -> x_t (N, M, d), log p(x_t | ...) (N, M)."""
        x0 = self.base.sample(x_prev, u_prev, t)
        log_p = self.base.log_prob(x0, x_prev, u_prev, t)
        mean = self.base.dyn.mean(x_prev, u_prev)
        x, log_det = self.flow.flow(x0, self.flow.context(x_prev, u_prev), mean)
        return x, log_p - log_det

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """x_prev (N, M, d), u_prev (N, c) -> x_t (N, M, d), reparameterized."""
        return self.sample_and_log_prob(x_prev, u_prev, t)[0]

    def log_prob(self, x: Tensor, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """x, x_prev (N, M, d), u_prev (N, c) -> (N, M)."""
        mean = self.base.dyn.mean(x_prev, u_prev)
        x0, log_det = self.flow.flow.inverse(x, self.flow.context(x_prev, u_prev), mean)
        return self.base.log_prob(x0, x_prev, u_prev, t) + log_det


class FlowDynamics(nn.Module):
    """A conditional flow F(.; [x_{t-1}, u_{t-1}]) on top of linear-Gaussian dynamics (its first
    layer scales about the linear mean A x_{t-1} + B u_{t-1}).

    Arguments:
        latent_dim: d. control_dim: c. layers, hidden, scale_bound: see `ConditionalVectorFlow`.
    """

    def __init__(
        self,
        latent_dim: int,
        control_dim: int = 1,
        *,
        layers: int = 4,
        hidden: int = 64,
        scale_bound: float = 5.0,
    ) -> None:
        super().__init__()
        self.flow = ConditionalVectorFlow(
            latent_dim,
            latent_dim + control_dim,
            layers=layers,
            hidden=hidden,
            scale_bound=scale_bound,
        )

    @staticmethod
    def context(x_prev: Tensor, u_prev: Tensor) -> Tensor:
        """[x_{t-1}, u_{t-1}]: x_prev (N, M, d), u_prev (N, c) -> (N, M, d + c)."""
        u = u_prev[:, None].expand(*x_prev.shape[:2], -1).to(x_prev.dtype)
        return torch.cat([x_prev, u], -1)

    def transition(
        self, linear: LinearDynamics, generator: torch.Generator | None = None
    ) -> FlowTransition:
        """This flow over ``linear``'s Gaussian transition, as a filtering `Transition`."""
        return FlowTransition(self, linear, generator)

    def step_mean(self, linear: LinearDynamics, x_prev: Tensor, u_prev: Tensor) -> Tensor:
        """F(A x + B u; [x, u]), the flow image of the base mean: (N, M, d), (N, c) -> (N, M, d)."""
        mean = linear.mean(x_prev, u_prev)
        return self.flow(mean, self.context(x_prev, u_prev), mean)[0]

    def rollout(self, linear: LinearDynamics, x: Tensor, controls: Tensor) -> Tensor:
        """Noise-free open loop: x <- `step_mean`(x, u) for each control.

        Arguments:
            x: (N, M, d). controls: (N, k, c), controls[:, j] drives step j + 1.

        Returns:
            (N, M, d) after k steps (the flow image of the base mean, not the exact mean).
        """
        for j in range(controls.shape[1]):
            x = self.step_mean(linear, x, controls[:, j])
        return x
