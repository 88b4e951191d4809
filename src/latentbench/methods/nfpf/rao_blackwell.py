"""A Rao-Blackwellized particle filter for NFPF with ``base_input="position"``.

With the base mean a function of the position p = W x + b alone (k < d numbers), the model is
linear-Gaussian in everything but mu_phi(p): given a path p_0:t, the state is Gaussian,

    x_t | p_0:t ~ N(m_t, P_t),

and a Kalman filter that observes p exactly gives (m_t, P_t). The particles then only need to
cover p, and the velocities, which no single frame shows, are inferred exactly from each
particle's path instead of being sampled and left uncorrected (docs/nfpf.md, "A
Rao-Blackwellized filter"). Per step, from the previous conditional mean m_{t-1}:

    m^-_t = A m_{t-1} + B u_{t-1} (+ drift),    P^-_t = A P_{t-1} A^T + Q   (P^-_0 = Sigma_0)
    p_t ~ p(p_t | p_0:t-1) = N(W m^-_t + b, S_t),  S_t = W P^-_t W^T
    m_t = m^-_t + K_t (p_t - W m^-_t - b),          K_t = P^-_t W^T S_t^-1
    P_t = P^-_t - K_t S_t K_t^T

P_t does not depend on the path (an exact observation of p leaves a covariance that only the
Riccati recursion sets), so it is one (d, d) matrix per step shared by all particles and
trajectories, and a particle is just its conditional mean m_t (d numbers): W m_t + b = p_t
exactly (W K_t = I), which is what the flow likelihood reads. So the filter is the harness's
`particle_filter` over m with a rank-k transition: the objects below implement its
`Transition`, `Initial` and `Proposal` protocols. The weights are the marginal filter's,

    w_t = p(y_t | p_t) N(p_t; W m^-_t + b, S_t) / q(p_t),

so the evidence estimate is an unbiased estimate of p(y_0:T-1 | u) under the same model, and
the posterior of x_t is the mixture sum_i W_i N(m_i, P_t) (`mixture_covariance`).

The codes proposal conditions the predictive N(W m^- + b, S_t) on the frame's code a_t ~ N(p_t,
R_t) (the Laplace mode and its covariance of ``proposal="codes"``): the locally optimal proposal
of the code model, now over p only.

Shapes: N trajectories, M particles, d latent, k position dimensions.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from latentbench.errors import UsageError
from latentbench.models.dynamics import LinearDynamics

__all__ = [
    "PositionKalman",
    "chol_log_prob",
    "RBTransition",
    "RBInitial",
    "RBCodeProposal",
    "RBCodeInitialProposal",
    "mixture_covariance",
]

_LOG2PI = math.log(2.0 * math.pi)


def chol_log_prob(e: Tensor, chol: Tensor) -> Tensor:
    """log N(e; 0, L L^T): e (..., k), chol L (k, k) or broadcastable (N, 1, k, k) -> (...)."""
    z = torch.linalg.solve_triangular(chol, e[..., None], upper=False)[..., 0]
    log_det = torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (z.square().sum(-1) + e.shape[-1] * _LOG2PI) - log_det


class PositionKalman:
    """The Kalman half: the shared Riccati recursion of P_t given an exactly observed p = W x + b.

    Computed in float64 step by step as the filter asks for it (differentiable in the dynamics'
    and W's parameters), then cast to the particles' dtype.

    Arguments:
        dyn: the linear dynamics (global mode: a state-dependent A has no exact Kalman step).
        W: (k, d) and b: (k,), the base's input map (`StateGaussianBase.decoder[0]`).
    """

    def __init__(self, dyn: LinearDynamics, W: Tensor, b: Tensor) -> None:
        if dyn.net is not None:
            raise UsageError("nfpf: rao_blackwell needs dynamics=global (a linear transition)")
        self.dyn, self.W, self.b = dyn, W, b
        self._steps: list[tuple[Tensor, Tensor, Tensor]] = []  # (K, chol S, P) per step

    def step(self, t: int) -> tuple[Tensor, Tensor, Tensor]:
        """(K_t (d, k), chol S_t (k, k), P_t (d, d)) in float64, computing steps up to t."""
        W = self.W.double()
        while len(self._steps) <= t:
            if not self._steps:
                prior = torch.diag(self.dyn.s0_var().double())
            else:
                A = self.dyn.matrices()[0].double()
                prior = A @ self._steps[-1][2] @ A.T + torch.diag(self.dyn.q_var().double())
            S = W @ prior @ W.T
            S = 0.5 * (S + S.T)
            K = torch.linalg.solve(S, W @ prior).T  # P^- W^T S^-1 (S symmetric)
            P = prior - K @ S @ K.T
            self._steps.append((K, torch.linalg.cholesky(S), 0.5 * (P + P.T)))
        return self._steps[t]

    def gain(self, t: int, like: Tensor) -> tuple[Tensor, Tensor]:
        """(K_t (d, k), chol S_t (k, k)) in `like`'s dtype and device."""
        K, L, _ = self.step(t)
        return K.to(like), L.to(like)

    def covariance(self, t: int) -> Tensor:
        """P_t (d, d), float64: the covariance of x_t given the particle's path p_0:t."""
        return self.step(t)[2]

    def position(self, m: Tensor) -> Tensor:
        """p = W m + b: m (..., d) -> (..., k)."""
        return m @ self.W.T.to(m) + self.b.to(m)

    def predicted_mean(
        self, m_prev: Tensor | None, u_prev: Tensor | None, n: int, m: int
    ) -> Tensor:
        """m^-_t: the dynamics' mean from m_prev (N, M, d), or mu_0 expanded to (n, m, d)."""
        if m_prev is None:
            return self.dyn.mu0.expand(n, m, -1)
        assert u_prev is not None
        return self.dyn.mean(m_prev, u_prev)

    def condition(self, prior_mean: Tensor, p: Tensor, t: int) -> Tensor:
        """m_t = m^- + K_t (p - W m^- - b): prior_mean (N, M, d), p (N, M, k) -> (N, M, d)."""
        K, _ = self.gain(t, prior_mean)
        return prior_mean + (p - self.position(prior_mean)) @ K.T


class RBTransition:
    """p(m_t | m_{t-1}): p_t drawn from its predictive N(W m^- + b, S_t), then conditioned on.

    Arguments:
        kf: the shared `PositionKalman`. generator: the noise stream.
    """

    def __init__(self, kf: PositionKalman, generator: torch.Generator | None) -> None:
        self.kf, self.generator = kf, generator

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """x_prev (N, M, d), u_prev (N, c) -> m_t (N, M, d), reparameterized."""
        prior = self.kf.predicted_mean(x_prev, u_prev, *x_prev.shape[:2])
        return _draw_predictive(self.kf, prior, t, self.generator)

    def log_prob(self, x: Tensor, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """log N(p_t; W m^- + b, S_t) with p_t = W m_t + b: x, x_prev (N, M, d) -> (N, M)."""
        prior = self.kf.predicted_mean(x_prev, u_prev, *x_prev.shape[:2])
        _, L = self.kf.gain(t, x)
        return chol_log_prob(self.kf.position(x) - self.kf.position(prior), L)


class RBInitial:
    """p(m_0): p_0 ~ N(W mu_0 + b, W Sigma_0 W^T), conditioned on (the `Initial` protocol)."""

    def __init__(self, kf: PositionKalman, generator: torch.Generator | None) -> None:
        self.kf, self.generator = kf, generator

    def sample(self, n: int, m: int) -> Tensor:
        """Draw m_0: (n, m, d)."""
        return _draw_predictive(
            self.kf, self.kf.predicted_mean(None, None, n, m), 0, self.generator
        )

    def log_prob(self, x: Tensor) -> Tensor:
        """log N(p_0; W mu_0 + b, S_0): x (N, M, d) -> (N, M)."""
        prior = self.kf.predicted_mean(None, None, *x.shape[:2])
        _, L = self.kf.gain(0, x)
        return chol_log_prob(self.kf.position(x) - self.kf.position(prior), L)


def _draw_predictive(
    kf: PositionKalman, prior: Tensor, t: int, generator: torch.Generator | None
) -> Tensor:
    """m_t from m^- (N, M, d) with p_t ~ N(W m^- + b, S_t): returns (N, M, d)."""
    K, L = kf.gain(t, prior)
    eps = torch.randn(
        (*prior.shape[:-1], L.shape[0]), generator=generator, dtype=prior.dtype, device=prior.device
    )
    return prior + eps @ L.T @ K.T


class RBCodeProposal:
    """q(p_t | m^-, a_t): the predictive N(W m^- + b, S_t) conditioned on the code a_t ~ N(p_t,
    R_t); then m_t = m^- + K_t (p_t - W m^- - b). Returns log q(p_t), the density on the same k
    coordinates as `RBTransition.log_prob`, so the weights are exact.

    Arguments:
        kf: the shared `PositionKalman`. codes: (N, T, k). cov: R_t (N, T, k, k).
        generator: the noise stream.
    """

    def __init__(
        self, kf: PositionKalman, codes: Tensor, cov: Tensor, generator: torch.Generator | None
    ) -> None:
        self.kf, self.codes, self.cov, self.generator = kf, codes, cov, generator

    def _draw(self, prior: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """prior m^- (N, M, d) -> m_t (N, M, d), log q (N, M)."""
        _, L = self.kf.gain(t, prior)
        S = L @ L.T  # (k, k)
        R = self.cov[:, t].to(prior)  # (N, k, k)
        gain = torch.linalg.solve(S + R, S.expand_as(R)).transpose(1, 2)  # S (S + R)^-1
        cov = S - gain @ S
        chol = torch.linalg.cholesky(0.5 * (cov + cov.transpose(1, 2)))[:, None]  # (N, 1, k, k)
        pred = self.kf.position(prior)  # (N, M, k)
        mean = pred + (self.codes[:, t, None, :].to(prior) - pred) @ gain.transpose(1, 2)
        eps = torch.randn(
            pred.shape, generator=self.generator, dtype=pred.dtype, device=pred.device
        )
        p = mean + (chol @ eps[..., None])[..., 0]
        log_q = chol_log_prob(p - mean, chol)
        return self.kf.condition(prior, p, t), log_q

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """x_prev (N, M, d), u_prev (N, c) -> m_t (N, M, d), log q (N, M)."""
        return self._draw(self.kf.predicted_mean(x_prev, u_prev, *x_prev.shape[:2]), t)


class RBCodeInitialProposal(RBCodeProposal):
    """q(p_0 | a_0) from the prior's p_0 predictive and the first code."""

    def sample(self, n: int, m: int) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        """-> m_0 (n, m, d), log q (n, m)."""
        return self._draw(self.kf.predicted_mean(None, None, n, m), 0)


def mixture_covariance(particles: Tensor, log_weights: Tensor, kf: PositionKalman) -> Tensor:
    """Covariance of the posterior mixture sum_i W_i N(m_i, P_t) at every step.

    Arguments:
        particles: conditional means m (N, T, M, d). log_weights: normalized (N, T, M).
        kf: the `PositionKalman` the filter ran with (P_t for t < T).

    Returns:
        (N, T, d, d) float64: P_t + the weighted scatter of the m_i about their mean.
    """
    m = particles.double()
    w = log_weights.double().exp()
    mean = torch.einsum("ntm,ntmd->ntd", w, m)
    dev = m - mean[:, :, None]
    scatter = torch.einsum("ntm,ntmd,ntme->ntde", w, dev, dev)
    P = torch.stack([kf.covariance(t).detach().cpu() for t in range(m.shape[1])])
    return scatter + P.to(scatter)[None]
