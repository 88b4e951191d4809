"""A generic, batched particle filter in log space (docs/design.md sections 4 and 5).

Conventions: N trajectories, T steps, M particles, latent dimension d, control dimension c.
Observations y_t exist at steps t = 0..T-1; the control u_t is applied after step t, so x_t
depends on x_{t-1} and u_{t-1} (the control of step t-1, ``controls[:, t - 1]``). x_0 comes from the
initial distribution (or an initial proposal). The model is given as three small objects
(`Initial`, `Transition`, optional `Proposal`) and a log-likelihood callable; the filter owns the
loop over time, the weights, the resampling and the evidence.

Randomness: the filter draws its resampling noise from ``generator``; the model objects draw their
own noise from the generator they hold (the reference classes take ``generator=``). Pass one
generator to all of them and the same seed gives the same result.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import torch
from torch import Tensor

from latentbench.datatypes import FilterOutput, Observations
from latentbench.errors import UsageError, WorkError

A = TypeVar("A")  # a Tensor or an ndarray

__all__ = [
    "Transition",
    "Proposal",
    "Initial",
    "InitialProposal",
    "LogLikelihood",
    "PFResult",
    "PFStep",
    "ParticleFilterStep",
    "particle_filter",
    "systematic_resample",
    "effective_sample_size",
    "LinearGaussianTransition",
    "GaussianInitial",
    "open_loop_predict",
    "roll_each_start",
    "chunked_filter",
    "CHUNK_FLOATS",
]

LogLikelihood = Callable[[Tensor, int], Tensor]
"""``(x_t (N, M, d), t) -> log p(y_t | x_t) (N, M)``."""


class Transition(Protocol):
    """The dynamics p(x_t | x_{t-1}, u_{t-1})."""

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """Draw x_t, reparameterized (differentiable w.r.t. the model's parameters).

        Arguments:
            x_prev: particles at step t-1, (N, M, d).
            u_prev: the control applied after step t-1, (N, c).
            t: the index of the step being produced (1..T-1).

        Returns:
            x_t, (N, M, d).
        """
        ...

    def log_prob(self, x: Tensor, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """log p(x_t | x_{t-1}, u_{t-1}): x, x_prev (N, M, d), u_prev (N, c) -> (N, M)."""
        ...


class Proposal(Protocol):
    """A proposal q(x_t | x_{t-1}, u_{t-1}, ...) that may look at y_t (through its own state)."""

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> tuple[Tensor, Tensor]:
        """Draw x_t and its log density.

        Arguments:
            x_prev: particles at step t-1, (N, M, d).
            u_prev: the control applied after step t-1, (N, c).
            t: the index of the step being produced (1..T-1).

        Returns:
            x_t (N, M, d) and log q(x_t | ...) (N, M).
        """
        ...


class Initial(Protocol):
    """The initial distribution p(x_0)."""

    def sample(self, n: int, m: int) -> Tensor:
        """Draw x_0 for n trajectories and m particles: returns (n, m, d)."""
        ...

    def log_prob(self, x: Tensor) -> Tensor:
        """log p(x_0): x (N, M, d) -> (N, M)."""
        ...


class InitialProposal(Protocol):
    """A proposal for x_0 (it may look at y_0 through its own state)."""

    def sample(self, n: int, m: int) -> tuple[Tensor, Tensor]:
        """Draw x_0 (n, m, d) and its log density log q(x_0) (n, m)."""
        ...


@dataclass
class PFResult:
    """What `particle_filter` returns; optional fields are None, never fake values.

    Fields:
        means: filtered posterior means E[x_t | y_0:t], (N, T, d).
        particles: particles at each t after the weight update and before resampling,
            (N, T, M, d); None when ``keep_particles=False``.
        log_weights: their normalized log weights (logsumexp over M is 0), (N, T, M); None when
            ``keep_particles=False``.
        log_evidence: the estimate of log p(y_0:T-1 | u), (N,).
        ess: effective sample size after the weight update at each t, (N, T).
        resampled: whether resampling happened after step t, (N, T) bool (never after the last).
    """

    means: Tensor
    particles: Tensor | None
    log_weights: Tensor | None
    log_evidence: Tensor
    ess: Tensor
    resampled: Tensor


def effective_sample_size(log_weights: Tensor) -> Tensor:
    """Effective sample size (sum w)^2 / sum w^2 of (possibly unnormalized) log weights.

    Arguments:
        log_weights: (N, M).

    Returns:
        ESS in [1, M], (N,).
    """
    return torch.exp(2.0 * torch.logsumexp(log_weights, 1) - torch.logsumexp(2.0 * log_weights, 1))


def systematic_resample(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Systematic resampling: one uniform per row, M evenly spaced points through the CDF.

    Each index i is drawn floor(M w_i) or ceil(M w_i) times, and M w_i times on average.

    Arguments:
        log_weights: (possibly unnormalized) log weights, (N, M).
        generator: the source of the N uniforms.

    Returns:
        ancestor indices in 0..M-1, sorted within each row, (N, M) long.
    """
    if log_weights.ndim != 2:
        raise UsageError(f"log_weights must be (N, M), got shape {tuple(log_weights.shape)}")
    n, m = log_weights.shape
    lw = log_weights.detach().to(torch.float64)
    cdf = torch.cumsum(torch.softmax(lw, dim=1), dim=1)
    offsets = torch.rand((n, 1), generator=generator, device=lw.device, dtype=torch.float64)
    points = (offsets + torch.arange(m, device=lw.device, dtype=torch.float64)) / m
    idx = torch.searchsorted(cdf, points, right=True)
    return idx.clamp_(max=m - 1)


def _control_before(controls: Tensor, t: int) -> Tensor:
    """The control applied after step t-1, which drives x_t: (N, T, c) -> (N, c)."""
    return controls[:, t - 1]


def _combine_weights(log_w_prev: Tensor, log_incr: Tensor) -> tuple[Tensor, Tensor]:
    """Add the incremental weights to the previous normalized ones and renormalize.

    Arguments:
        log_w_prev: normalized log weights after step t-1 (after any resampling), (N, M).
        log_incr: incremental log weights of step t, (N, M).

    Returns:
        normalized log weights (N, M) and log sum_m W_{t-1} w_t, the evidence increment (N,).
    """
    unnormalized = log_w_prev + log_incr
    log_z = torch.logsumexp(unnormalized, dim=1)
    return unnormalized - log_z[:, None], log_z


def _weighted_mean(x: Tensor, log_w: Tensor) -> Tensor:
    """Posterior mean: x (N, M, d), normalized log_w (N, M) -> (N, d)."""
    return torch.einsum("nm,nmd->nd", torch.exp(log_w), x)


def _check(tensor: Tensor, shape: tuple[int, ...], what: str, t: int) -> None:
    """Raise UsageError when ``tensor`` is not of ``shape`` (what produced it, at step t)."""
    if not isinstance(tensor, Tensor) or tuple(tensor.shape) != shape:
        got = tuple(tensor.shape) if isinstance(tensor, Tensor) else type(tensor).__name__
        raise UsageError(f"{what} at step {t} must have shape {shape}, got {got}")


def _validate_inputs(
    controls: Tensor, n_steps: int, n_particles: int, ess_threshold: float
) -> None:
    """Check the arguments of `particle_filter` that are known before it starts."""
    if not isinstance(controls, Tensor) or controls.ndim != 3:
        shape = tuple(controls.shape) if isinstance(controls, Tensor) else type(controls).__name__
        raise UsageError(f"controls must be a tensor of shape (N, T, c), got {shape}")
    if n_steps < 1:
        raise UsageError(f"n_steps must be at least 1, got {n_steps}")
    if controls.shape[1] < n_steps - 1:
        raise UsageError(
            f"controls have {controls.shape[1]} steps, need at least n_steps - 1 = {n_steps - 1}"
        )
    if n_particles < 1:
        raise UsageError(f"n_particles must be at least 1, got {n_particles}")
    if not 0.0 <= ess_threshold <= 1.0:
        raise UsageError(f"ess_threshold must be in [0, 1], got {ess_threshold}")


def _resample(
    x: Tensor, log_w: Tensor, ess: Tensor, threshold: float, generator: torch.Generator | None
) -> tuple[Tensor, Tensor, Tensor]:
    """Resample the rows whose ESS is below ``threshold * M``; the others are left alone.

    The uniforms are drawn for every row whether or not it resamples, so the generator's stream
    does not depend on the data. Gradients flow through the resampled particle values but not
    through the ancestor indices, and the resampled rows' weights restart at the constant 1/M.

    Arguments:
        x: particles (N, M, d); log_w: normalized log weights (N, M); ess: (N,).

    Returns:
        particles (N, M, d), log weights (N, M), and which rows resampled (N,) bool.
    """
    n, m, d = x.shape
    if threshold >= 1.0:
        mask = torch.ones(n, dtype=torch.bool, device=x.device)
    else:
        mask = ess < threshold * m
    idx = systematic_resample(log_w, generator)
    keep = torch.arange(m, device=x.device).expand(n, m)
    idx = torch.where(mask[:, None], idx, keep)
    x = torch.gather(x, 1, idx[:, :, None].expand(n, m, d))
    uniform = torch.full_like(log_w, -math.log(m))
    return x, torch.where(mask[:, None], uniform, log_w), mask


def _first_step(
    log_likelihood: LogLikelihood,
    initial: Initial,
    initial_proposal: InitialProposal | None,
    n: int,
    m: int,
    device: torch.device,
    observed: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Draw x_0 and its incremental log weight: returns (N, M, d) and (N, M).

    A trajectory whose frame is missing (`observed` (N,) False) draws from `initial` and
    gets no weight (0): there is no frame to propose from or to weigh with.
    """
    # with a mask, both draws are made whatever its pattern (so one trajectory's mask never
    # changes another's random numbers)
    some_missing = observed is not None
    if initial_proposal is None or some_missing:
        x = initial.sample(n, m)
        log_q = None
    if initial_proposal is not None:
        x_prop, log_q = initial_proposal.sample(n, m)
        if some_missing:
            assert observed is not None
            x = torch.where(observed[:, None, None], x_prop, x)
        else:
            x = x_prop
    if not isinstance(x, Tensor) or x.ndim != 3 or x.shape[:2] != (n, m):
        got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise UsageError(f"the initial sample must have shape ({n}, {m}, d), got {got}")
    if x.device != device:
        raise UsageError(f"the initial sample is on {x.device}, controls on {device}")
    log_incr = log_likelihood(x, 0)
    _check(log_incr, (n, m), "log_likelihood", 0)
    if log_q is not None:
        _check(log_q, (n, m), "initial_proposal log_q", 0)
        log_p = initial.log_prob(x)
        _check(log_p, (n, m), "initial.log_prob", 0)
        log_incr = log_incr + (log_p - log_q)
    return x, _unobserved_zero(log_incr, observed)


def _unobserved_zero(log_incr: Tensor, observed: Tensor | None) -> Tensor:
    """The incremental log weights (N, M) with 0 where the step's frame is missing."""
    if observed is None or bool(observed.all()):
        return log_incr
    return torch.where(observed[:, None], log_incr, torch.zeros_like(log_incr))


def _next_step(
    log_likelihood: LogLikelihood,
    transition: Transition,
    proposal: Proposal | None,
    x_prev: Tensor,
    u_prev: Tensor,
    t: int,
    observed: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Propagate the particles to step t and weight them: returns (N, M, d) and (N, M).

    Bootstrap: log w_t = log p(y_t | x_t). With a proposal:
    log w_t = log p(y_t | x_t) + (log p(x_t | x_{t-1}, u_{t-1}) - log q), the bracket computed
    first, so a proposal whose log q equals the transition's log density adds exactly zero.
    A trajectory whose frame is missing (`observed` (N,) False) is propagated by the
    transition and gets no weight (0): the filter predicts through the gap.
    """
    shape = tuple(x_prev.shape)
    # with a mask, the transition and the proposal both draw whatever its pattern (so one
    # trajectory's mask never changes another's random numbers)
    some_missing = observed is not None
    if proposal is None or some_missing:
        x_prior = transition.sample(x_prev, u_prev, t)
        _check(x_prior, shape, "transition.sample", t)
        if proposal is None:
            log_incr = log_likelihood(x_prior, t)
            _check(log_incr, shape[:2], "log_likelihood", t)
            return x_prior, _unobserved_zero(log_incr, observed)
    x, log_q = proposal.sample(x_prev, u_prev, t)
    _check(x, shape, "proposal.sample", t)
    _check(log_q, shape[:2], "proposal log_q", t)
    log_incr = log_likelihood(x, t)
    _check(log_incr, shape[:2], "log_likelihood", t)
    log_p = transition.log_prob(x, x_prev, u_prev, t)
    _check(log_p, shape[:2], "transition.log_prob", t)
    log_incr = log_incr + (log_p - log_q)
    if not some_missing:
        return x, log_incr
    assert observed is not None
    x = torch.where(observed[:, None, None], x, x_prior)
    return x, _unobserved_zero(log_incr, observed)


def particle_filter(
    *,
    log_likelihood: LogLikelihood,
    transition: Transition,
    initial: Initial,
    controls: Tensor,
    n_steps: int,
    n_particles: int,
    proposal: Proposal | None = None,
    initial_proposal: InitialProposal | None = None,
    ess_threshold: float = 0.5,
    generator: torch.Generator | None = None,
    differentiable: bool = False,
    keep_particles: bool = True,
    observed: Tensor | None = None,
) -> PFResult:
    """Run a batched sequential importance resampling filter over N trajectories.

    At each step t the weights are updated in log space, W_t ∝ W_{t-1} w_t, with the incremental
    weight w_t = p(y_t | x_t) (bootstrap, ``proposal=None``: the transition density and the
    proposal density cancel and are not computed) or
    w_t = p(y_t | x_t) p(x_t | x_{t-1}, u_{t-1}) / q(x_t | ...) with a proposal (at t = 0 the
    initial density and ``initial_proposal``). The evidence estimate is
    sum_t log sum_m W_{t-1,m} w_{t,m}, which stays correct with adaptive resampling. After the
    update at step t < T-1, a trajectory is resampled (systematic) when its ESS is below
    ``ess_threshold * M``: 1.0 resamples every step, 0.0 never.

    With ``differentiable=True`` the autograd graph is kept through the samples (the model
    objects must sample by reparameterization) and the weights. Resampling is not differentiable:
    the ancestor indices are computed from detached weights, gradients flow through the values
    of the resampled particles only, and a resampled trajectory's weights restart at the constant
    1/M (the usual biased "stop gradient at the indices" estimator). With ``False`` everything
    runs under ``torch.no_grad()``.

    Arguments:
        log_likelihood: ``(x_t (N, M, d), t) -> log p(y_t | x_t) (N, M)``.
        transition: the dynamics, see `Transition`.
        initial: the distribution of x_0, see `Initial`.
        controls: (N, T', c) with T' >= n_steps - 1; ``controls[:, t - 1]`` drives x_t. The
            filter works on this tensor's device.
        n_steps: T, the number of observed steps.
        n_particles: M.
        proposal: None for the bootstrap filter, else see `Proposal`.
        initial_proposal: None to draw x_0 from ``initial``, else see `InitialProposal`.
        ess_threshold: resample when ESS < ess_threshold * M; in [0, 1].
        generator: source of the resampling uniforms (the model objects hold their own).
        differentiable: keep the autograd graph (see above).
        keep_particles: store particles and log weights of every step.
        observed: (N, T) bool, False where a frame is missing: that step is predicted by the
            transition (and `initial` at t = 0), not proposed from the frame, and not weighted;
            the evidence is then that of the observed frames. None: every frame observed.

    Returns:
        a `PFResult` with means (N, T, d), particles (N, T, M, d) or None, log_weights
        (N, T, M) or None, log_evidence (N,), ess (N, T) and resampled (N, T).

    Raises:
        UsageError: bad arguments or a model object returning the wrong shape.
        WorkError: a non-finite evidence estimate (all weights zero, or NaN, somewhere).
    """
    _validate_inputs(controls, n_steps, n_particles, ess_threshold)
    with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
        return _run(
            log_likelihood,
            transition,
            initial,
            controls,
            n_steps,
            n_particles,
            proposal,
            initial_proposal,
            ess_threshold,
            generator,
            keep_particles,
            observed,
        )


def _run(
    log_likelihood: LogLikelihood,
    transition: Transition,
    initial: Initial,
    controls: Tensor,
    n_steps: int,
    m: int,
    proposal: Proposal | None,
    initial_proposal: InitialProposal | None,
    ess_threshold: float,
    generator: torch.Generator | None,
    keep_particles: bool,
    observed: Tensor | None = None,
) -> PFResult:
    """The loop over time of `particle_filter` (arguments as there; N from ``controls``)."""
    n = controls.shape[0]
    pf = ParticleFilterStep(
        log_likelihood=log_likelihood,
        transition=transition,
        initial=initial,
        n_traj=n,
        n_particles=m,
        device=controls.device,
        proposal=proposal,
        initial_proposal=initial_proposal,
        ess_threshold=ess_threshold,
        generator=generator,
    )
    means, parts, weights, esss, flags = [], [], [], [], []
    for t in range(n_steps):
        seen = None if observed is None else observed[:, t]
        step = pf.step(_control_before(controls, t) if t > 0 else None, seen)
        if t > 0:
            flags.append(step.resampled_before)
        means.append(step.mean)
        esss.append(step.ess)
        if keep_particles:
            parts.append(step.particles)
            weights.append(step.log_weights)
    flags.append(torch.zeros(n, dtype=torch.bool, device=controls.device))  # never after the last
    log_evidence = pf.log_evidence
    if not torch.isfinite(log_evidence).all():
        bad = torch.nonzero(~torch.isfinite(log_evidence)).flatten().tolist()
        raise WorkError(f"particle filter: non-finite log evidence for trajectories {bad[:10]}")
    return PFResult(
        means=torch.stack(means, 1),
        particles=torch.stack(parts, 1) if keep_particles else None,
        log_weights=torch.stack(weights, 1) if keep_particles else None,
        log_evidence=log_evidence,
        ess=torch.stack(esss, 1),
        resampled=torch.stack(flags, 1),
    )


@dataclass
class PFStep:
    """One step of `ParticleFilterStep`: the posterior at step t.

    Fields: particles (N, M, d) after the weight update, log_weights (N, M) normalized,
    mean (N, d), ess (N,), resampled_before (N,) bool: whether the particles of step t-1 were
    resampled before this step's propagation (all False at t = 0).
    """

    particles: Tensor
    log_weights: Tensor
    mean: Tensor
    ess: Tensor
    resampled_before: Tensor


class ParticleFilterStep:
    """The particle filter one observation at a time: the body of `particle_filter`'s loop.

    `particle_filter` runs exactly this (so both give bit-identical numbers for the same model
    objects and generator), and an online filter (`latentbench.online`) calls `step` once per
    frame, not knowing how many frames will come. To allow that, the resampling decided by the
    weights of step t-1 happens at the start of step t, just before the propagation: the same
    draws from the generator in the same order as resampling at the end of step t-1, and none
    after the last step. The log-likelihood callable is called as ``log_likelihood(x, t)`` for
    the step being produced; an online caller points it at the newest frame before `step`.

    Arguments: as `particle_filter`; n_traj N and the device of the particles given directly.
    """

    def __init__(
        self,
        *,
        log_likelihood: LogLikelihood,
        transition: Transition,
        initial: Initial,
        n_traj: int,
        n_particles: int,
        device: torch.device,
        proposal: Proposal | None = None,
        initial_proposal: InitialProposal | None = None,
        ess_threshold: float = 0.5,
        generator: torch.Generator | None = None,
    ) -> None:
        if n_particles < 1:
            raise UsageError(f"n_particles must be at least 1, got {n_particles}")
        if not 0.0 <= ess_threshold <= 1.0:
            raise UsageError(f"ess_threshold must be in [0, 1], got {ess_threshold}")
        self.log_likelihood, self.transition, self.initial = log_likelihood, transition, initial
        self.proposal, self.initial_proposal = proposal, initial_proposal
        self.n, self.m, self.device = n_traj, n_particles, device
        self.ess_threshold, self.generator = ess_threshold, generator
        self.t = 0
        self._x: Tensor | None = None
        self._log_w: Tensor | None = None
        self._ess: Tensor | None = None
        self.log_evidence: Tensor = torch.zeros(0)

    def step(self, u_prev: Tensor | None, observed: Tensor | None = None) -> PFStep:
        """Produce the posterior at the next step t (0 on the first call).

        Arguments:
            u_prev: the control applied after step t-1, (N, c); ignored (may be None) at t = 0.
            observed: (N,) bool, False for a trajectory whose frame t is missing (predicted
                through, not weighted), or None for every frame seen.
        """
        t, n = self.t, self.n
        resampled = torch.zeros(n, dtype=torch.bool, device=self.device)
        if t == 0:
            x, log_incr = _first_step(
                self.log_likelihood,
                self.initial,
                self.initial_proposal,
                n,
                self.m,
                self.device,
                observed,
            )
            log_w = torch.full(
                (n, self.m), -math.log(self.m), dtype=log_incr.dtype, device=x.device
            )
            self.log_evidence = torch.zeros(n, dtype=log_incr.dtype, device=x.device)
        else:
            if u_prev is None:
                raise UsageError(f"particle filter step {t} needs the previous control")
            assert self._x is not None and self._log_w is not None and self._ess is not None
            x, log_w = self._x, self._log_w
            if self.ess_threshold > 0.0:  # the resampling after step t-1, deferred to here
                x, log_w, resampled = _resample(
                    x, log_w, self._ess, self.ess_threshold, self.generator
                )
            x, log_incr = _next_step(
                self.log_likelihood, self.transition, self.proposal, x, u_prev, t, observed
            )
        log_w, log_z = _combine_weights(log_w, log_incr)
        self.log_evidence = self.log_evidence + log_z
        ess = effective_sample_size(log_w.detach())
        self._x, self._log_w, self._ess = x, log_w, ess
        self.t = t + 1
        return PFStep(x, log_w, _weighted_mean(x, log_w), ess, resampled)


def _gaussian_log_prob(diff: Tensor, chol: Tensor) -> Tensor:
    """log N(diff; 0, L L^T): diff (..., d), lower Cholesky factor chol (d, d) -> (...)."""
    d = diff.shape[-1]
    flat = diff.reshape(-1, d).T
    z = torch.linalg.solve_triangular(chol, flat, upper=False)
    maha = (z * z).sum(0).reshape(diff.shape[:-1])
    log_det = 2.0 * torch.log(torch.diagonal(chol)).sum()
    return -0.5 * (maha + log_det + d * math.log(2.0 * math.pi))


class LinearGaussianTransition:
    """x_t = A x_{t-1} + B u_{t-1} + q, q ~ N(0, Q); batched over N and M.

    The tensors are used as given (not copied), so gradients w.r.t. A, B or Q flow.

    Arguments:
        A: (d, d). B: (d, c). Q: (d, d), symmetric positive definite.
        generator: source of the process noise (an attribute; may be replaced).
    """

    def __init__(
        self, A: Tensor, B: Tensor, Q: Tensor, *, generator: torch.Generator | None = None
    ) -> None:
        d = A.shape[0]
        if A.shape != (d, d) or B.ndim != 2 or B.shape[0] != d or Q.shape != (d, d):
            raise UsageError(
                f"need A (d, d), B (d, c), Q (d, d); got {tuple(A.shape)}, "
                f"{tuple(B.shape)}, {tuple(Q.shape)}"
            )
        self.A, self.B, self.Q = A, B, Q
        self.generator = generator

    def mean(self, x_prev: Tensor, u_prev: Tensor) -> Tensor:
        """A x_{t-1} + B u_{t-1}: x_prev (N, M, d), u_prev (N, c) -> (N, M, d)."""
        u = u_prev.to(self.B.dtype)
        return x_prev @ self.A.T + (u @ self.B.T)[:, None, :]

    def sample(self, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """Draw x_t: x_prev (N, M, d), u_prev (N, c) -> (N, M, d); t unused."""
        mean = self.mean(x_prev, u_prev)
        noise = torch.randn(
            mean.shape, generator=self.generator, device=mean.device, dtype=mean.dtype
        )
        return mean + noise @ torch.linalg.cholesky(self.Q).T

    def log_prob(self, x: Tensor, x_prev: Tensor, u_prev: Tensor, t: int) -> Tensor:
        """log p(x_t | x_{t-1}, u_{t-1}): x, x_prev (N, M, d), u_prev (N, c) -> (N, M)."""
        return _gaussian_log_prob(x - self.mean(x_prev, u_prev), torch.linalg.cholesky(self.Q))


class GaussianInitial:
    """x_0 ~ N(mean, cov).

    Arguments:
        mean: (d,). cov: (d, d), symmetric positive definite.
        generator: source of the noise (an attribute; may be replaced).
    """

    def __init__(
        self, mean: Tensor, cov: Tensor, *, generator: torch.Generator | None = None
    ) -> None:
        d = mean.shape[0]
        if mean.ndim != 1 or cov.shape != (d, d):
            raise UsageError(
                f"need mean (d,) and cov (d, d); got {tuple(mean.shape)}, {tuple(cov.shape)}"
            )
        self.mean, self.cov = mean, cov
        self.generator = generator

    def sample(self, n: int, m: int) -> Tensor:
        """Draw x_0: returns (n, m, d)."""
        d = self.mean.shape[0]
        noise = torch.randn(
            (n, m, d), generator=self.generator, device=self.mean.device, dtype=self.mean.dtype
        )
        return self.mean + noise @ torch.linalg.cholesky(self.cov).T

    def log_prob(self, x: Tensor) -> Tensor:
        """log p(x_0): x (N, M, d) -> (N, M)."""
        return _gaussian_log_prob(x - self.mean, torch.linalg.cholesky(self.cov))


def open_loop_predict(
    rollout: Callable[[Tensor, Tensor], Tensor],
    particles: Tensor,
    log_weights: Tensor,
    controls: Tensor,
    *,
    device: torch.device | str | None = None,
) -> Callable[[int], Tensor]:
    """Build a `FilterOutput.predict` hook from a filter's weighted particles.

    Arguments:
        rollout: noise-free dynamics, `(x (B, M, d), u (B, k, c)) -> x after k steps (B, M, d)`.
        particles: (N, T, M, d) filtered particles; log_weights: (N, T, M) normalized.
        controls: (N, T, c); controls[:, t] drives x_{t+1}.
        device: where to run the rollout (default: the particles' device).

    Returns:
        predict(k) -> (N, T - k, d) for 1 <= k < T: the weighted mean, at each t, of the
        particles at t rolled k steps open loop with the recorded controls u_t .. u_{t+k-1}.
    """
    n, t_len, m, d = particles.shape

    @torch.no_grad()
    def predict(k: int) -> Tensor:
        if not 1 <= k < t_len:
            raise UsageError(f"predict: k must be in [1, {t_len - 1}], got {k}")
        x = particles[:, : t_len - k].reshape(-1, m, d).to(device)
        u = controls.float().unfold(1, k, 1)[:, : t_len - k]  # (N, T-k, c, k)
        u = u.permute(0, 1, 3, 2).reshape(n * (t_len - k), k, -1).to(x.device)
        x = rollout(x, u)
        w = log_weights[:, : t_len - k].reshape(-1, m).exp().to(x.device)
        return torch.einsum("bm,bmd->bd", w, x).reshape(n, t_len - k, d).cpu()

    return predict


CHUNK_FLOATS = 2**25  #: at most this many decoder outputs (N_chunk * M * D) per filter chunk


def chunked_filter(
    run: Callable[[Observations, torch.Generator, torch.Generator], Any],
    obs: Observations,
    *,
    particles: int,
    n_dims: int,
    device: torch.device,
    seed: int,
    rollout: Callable[[Tensor, Tensor], Tensor],
    dequant_offset: int = 1_000_003,
    dequant_seed: int | None = None,
) -> FilterOutput:
    """Filter (N, T) trajectories in chunks that bound memory; shared by NFPF and CNFPF.

    Arguments:
        run: `(sub-batch Observations on device, generator, dequantization generator) ->
            PFResult` kept with particles. The generator is seeded `seed`, the dequantization
            one `seed + dequant_offset`, so the dequantization noise has a stream of its own
            (an online filter, which cannot draw it for all frames first, draws the same).
        particles, n_dims: M and D = C*H*W, to size chunks (at most CHUNK_FLOATS outputs).
        rollout: noise-free dynamics for the `predict(k)` hook.
        dequant_seed: the dequantization generator's seed instead of `seed + dequant_offset`
            (fixed across filter seeds, the filters then differ only in their own noise).

    Returns:
        FilterOutput with means, particles, log_weights, log_evidence (nats), ess, predict.
    """
    gen = torch.Generator(device=device).manual_seed(seed)
    dequant = torch.Generator(device=device).manual_seed(
        seed + dequant_offset if dequant_seed is None else dequant_seed
    )
    chunk = max(1, CHUNK_FLOATS // (particles * n_dims))
    parts = []
    for a in range(0, obs.n_traj, chunk):
        sub = Observations(
            images=obs.images[a : a + chunk].to(device),
            controls=obs.controls[a : a + chunk].to(device),
            observed=None if obs.observed is None else obs.observed[a : a + chunk].to(device),
        )
        parts.append(run(sub, gen, dequant))
    cat = {
        f: torch.cat([getattr(p, f) for p in parts]).cpu()
        for f in ("means", "particles", "log_weights", "log_evidence", "ess")
    }
    return FilterOutput(
        means=cat["means"],
        particles=cat["particles"],
        log_weights=cat["log_weights"],
        log_evidence=cat["log_evidence"].double(),
        ess=cat["ess"],
        predict=open_loop_predict(
            rollout, cat["particles"], cat["log_weights"], obs.controls.cpu(), device=device
        ),
    )


def roll_each_start(z: A, u: Any, k: int, step: Callable[[A, Any], A]) -> A:
    """Open-loop k-step prediction from every start t with the recorded controls.

    The one k-step roll of the harness's `predict(k)` hooks (PCA, EKF, SINDy-AE, lgssm).

    Arguments:
        z: (N, T, d) start latents (a Tensor or an ndarray).
        u: (N, T, ...) controls; u[:, t] is applied after step t.
        k: steps, 0 <= k <= T.
        step: one step of the dynamics, `(s (N, n, d), u (N, n, ...)) -> s (N, n, d)`.

    Returns:
        (N, T - k, d): entry t is z_t rolled with u_t .. u_{t+k-1}.
    """
    t_total = z.shape[1]  # type: ignore[attr-defined]
    if not 0 <= k <= t_total:
        raise UsageError(f"prediction horizon k={k} must be in [0, {t_total}]")
    n_start = t_total - k
    s = z[:, :n_start]  # type: ignore[index]
    for j in range(k):
        s = step(s, u[:, j : j + n_start])
    return s
