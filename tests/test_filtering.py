"""Tests of latentbench.filtering against the exact Kalman filter (filterpy, float64).

Linear-Gaussian systems x_t = A x_{t-1} + B u_{t-1} + q, y_t = H x_t + r with +-1 controls. The
reference is filterpy's KalmanFilter: update with y_0, then predict(u_{t-1}) and update(y_t) for
t >= 1; the exact log evidence is the sum of its per-step log likelihoods.

Tolerances (bootstrap, M = 20000, N = 8 trajectories, T = 25, float64):
- filtered means: the error divided by the Kalman posterior std, pooled over (n, t, dim), has RMS
  below MEAN_RMS_TOL and maximum below MEAN_MAX_TOL; at M = 200 the RMS error is at least
  MEAN_SHRINK times larger (Monte Carlo error falls like 1/sqrt(M); measured 6.7 to 9 fold).
Measured over six filter seeds (data fixed): RMS at most 0.025, max at most 0.24, log evidence
error at most 0.24 nats.
- log evidence: |log Z_pf - log Z_kf| below EVIDENCE_TOL (nats, per trajectory).
The mutation tests show that three plausible bugs push the same checks far past these limits.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from latentbench import filtering
from latentbench.errors import UsageError, WorkError
from latentbench.filtering import (
    GaussianInitial,
    LinearGaussianTransition,
    effective_sample_size,
    particle_filter,
    systematic_resample,
)

torch.set_num_threads(1)

N_TRAJ, N_STEPS, M_SMALL, M_LARGE = 8, 25, 200, 20000
MEAN_RMS_TOL = 0.05
MEAN_MAX_TOL = 0.3
MEAN_SHRINK = 4.0
EVIDENCE_TOL = 0.4
# Seeds of the simulated data; with d1's seed 0 one step leaves 20000 bootstrap particles an ESS
# of 50 to 100 (a surprising observation), which would need looser tolerances everywhere.
DATA_SEEDS = {"d1": 1, "d2": 0, "d2weak": 0, "d4": 0}


@dataclass
class System:
    """A linear-Gaussian system, its simulated data and the exact Kalman answers (numpy)."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    R: np.ndarray
    mu0: np.ndarray
    S0: np.ndarray
    controls: np.ndarray  # (N, T, 1)
    ys: np.ndarray  # (N, T, k)
    kf_means: np.ndarray  # (N, T, d)
    kf_stds: np.ndarray  # (N, T, d)
    kf_log_z: np.ndarray  # (N,)

    @property
    def d(self) -> int:
        return self.A.shape[0]


def _rotation(angle: float) -> np.ndarray:
    return np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])


def _matrices(name: str) -> dict[str, np.ndarray]:
    if name == "d1":
        return dict(
            A=np.array([[0.95]]),
            B=np.array([[0.5]]),
            Q=np.array([[0.2]]),
            H=np.array([[1.0]]),
            R=np.array([[0.5]]),
            mu0=np.array([0.3]),
            S0=np.array([[1.0]]),
        )
    if name in ("d2", "d2weak"):
        r = 3.0 if name == "d2weak" else 0.2
        return dict(
            A=np.array([[1.0, 0.1], [-0.2, 0.9]]),
            B=np.array([[0.0], [0.5]]),
            Q=np.diag([0.05, 0.1]),
            H=np.array([[1.0, 0.0]]),
            R=np.array([[r]]),
            mu0=np.array([0.0, 0.5]),
            S0=np.eye(2),
        )
    if name == "d4":
        rng = np.random.default_rng(4)
        A = np.zeros((4, 4))
        A[:2, :2] = 0.97 * _rotation(0.3)
        A[2:, 2:] = 0.9 * _rotation(-0.5)
        L = 0.2 * rng.standard_normal((4, 4))
        return dict(
            A=A,
            B=np.array([[0.5], [0.0], [-0.3], [0.4]]),
            Q=0.05 * np.eye(4) + L @ L.T * 0.5,
            H=rng.standard_normal((2, 4)),
            R=np.diag([1.0, 0.8]),
            mu0=np.zeros(4),
            S0=np.eye(4),
        )
    raise KeyError(name)


def _simulate(mats: dict[str, np.ndarray], n: int, t_len: int, seed: int) -> tuple:
    rng = np.random.default_rng(seed)
    A, B, Q, H, R = mats["A"], mats["B"], mats["Q"], mats["H"], mats["R"]
    d, k = A.shape[0], H.shape[0]
    controls = rng.choice([-1.0, 1.0], size=(n, t_len, 1))
    xs = np.zeros((n, t_len, d))
    xs[:, 0] = rng.multivariate_normal(mats["mu0"], mats["S0"], size=n)
    for t in range(1, t_len):
        noise = rng.multivariate_normal(np.zeros(d), Q, size=n)
        xs[:, t] = xs[:, t - 1] @ A.T + controls[:, t - 1] @ B.T + noise
    ys = xs @ H.T + rng.multivariate_normal(np.zeros(k), R, size=(n, t_len))
    return controls, ys


def _kalman(
    mats: dict[str, np.ndarray],
    controls: np.ndarray,
    ys: np.ndarray,
    observed: np.ndarray | None = None,
) -> tuple:
    """filterpy's exact filter: means (N, T, d), stds (N, T, d), log evidence (N,); no update
    where `observed` (N, T) is False."""
    n, t_len, k = ys.shape
    d = mats["A"].shape[0]
    means, stds, log_z = np.zeros((n, t_len, d)), np.zeros((n, t_len, d)), np.zeros(n)
    for i in range(n):
        kf = KalmanFilter(dim_x=d, dim_z=k, dim_u=1)
        kf.x, kf.P = mats["mu0"].reshape(d, 1).copy(), mats["S0"].copy()
        kf.F, kf.B, kf.Q, kf.H, kf.R = mats["A"], mats["B"], mats["Q"], mats["H"], mats["R"]
        for t in range(t_len):
            if t > 0:
                kf.predict(u=controls[i, t - 1].reshape(1, 1))
            if observed is None or observed[i, t]:
                kf.update(ys[i, t].reshape(k, 1))
                log_z[i] += kf.log_likelihood
            means[i, t], stds[i, t] = kf.x[:, 0], np.sqrt(np.diag(kf.P))
    return means, stds, log_z


def make_system(
    name: str, n: int = N_TRAJ, t_len: int = N_STEPS, seed: int | None = None
) -> System:
    mats = _matrices(name)
    controls, ys = _simulate(mats, n, t_len, DATA_SEEDS[name] if seed is None else seed)
    means, stds, log_z = _kalman(mats, controls, ys)
    return System(**mats, controls=controls, ys=ys, kf_means=means, kf_stds=stds, kf_log_z=log_z)


_SYSTEMS: dict[tuple, System] = {}


def system(name: str, **kwargs: int) -> System:
    key = (name, tuple(sorted(kwargs.items())))
    if key not in _SYSTEMS:
        _SYSTEMS[key] = make_system(name, **kwargs)
    return _SYSTEMS[key]


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float64)


class GaussianObservation:
    """log N(y_t; H x_t, R) for the observations ys (N, T, k), batched over particles."""

    def __init__(self, sys: System, shift: int = 0) -> None:
        self.ys, self.H, self.shift = _t(sys.ys), _t(sys.H), shift
        self.chol = torch.linalg.cholesky(_t(sys.R))

    def __call__(self, x: torch.Tensor, t: int) -> torch.Tensor:
        y = self.ys[:, max(t - self.shift, 0)]
        return _log_normal(y[:, None, :] - x @ self.H.T, self.chol)


def _log_normal(diff: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    z = torch.linalg.solve_triangular(chol, diff.unsqueeze(-1), upper=False).squeeze(-1)
    k = diff.shape[-1]
    return -0.5 * (
        z.pow(2).sum(-1) + 2 * torch.log(torch.diagonal(chol)).sum() + k * math.log(2 * math.pi)
    )


class TransitionProposal:
    """A proposal equal to the transition: log q is the transition's own log density."""

    def __init__(self, transition: LinearGaussianTransition) -> None:
        self.transition = transition

    def sample(self, x_prev: torch.Tensor, u_prev: torch.Tensor, t: int) -> tuple:
        x = self.transition.sample(x_prev, u_prev, t)
        return x, self.transition.log_prob(x, x_prev, u_prev, t)


class OptimalProposal:
    """p(x_t | x_{t-1}, u_{t-1}, y_t) for a linear-Gaussian system (and p(x_0 | y_0))."""

    def __init__(self, sys: System, generator: torch.Generator) -> None:
        self.ys, self.A, self.B, self.generator = _t(sys.ys), _t(sys.A), _t(sys.B), generator
        H, r_inv = _t(sys.H), torch.linalg.inv(_t(sys.R))
        self.q_inv, self.s0_inv = torch.linalg.inv(_t(sys.Q)), torch.linalg.inv(_t(sys.S0))
        self.mu0 = _t(sys.mu0)
        self.ht_rinv = H.T @ r_inv
        self.cov = torch.linalg.inv(self.q_inv + self.ht_rinv @ H)
        self.cov0 = torch.linalg.inv(self.s0_inv + self.ht_rinv @ H)

    def _draw(self, mean: torch.Tensor, cov: torch.Tensor) -> tuple:
        chol = torch.linalg.cholesky(cov)
        eps = torch.randn(mean.shape, generator=self.generator, dtype=mean.dtype)
        x = mean + eps @ chol.T
        return x, _log_normal(x - mean, chol)

    def sample(self, x_prev: torch.Tensor, u_prev: torch.Tensor, t: int) -> tuple:
        prior = x_prev @ self.A.T + (u_prev @ self.B.T)[:, None, :]
        info = prior @ self.q_inv.T + (self.ys[:, t] @ self.ht_rinv.T)[:, None, :]
        return self._draw(info @ self.cov.T, self.cov)

    def initial(self, n: int, m: int) -> tuple:
        info = self.s0_inv @ self.mu0 + self.ys[:, 0] @ self.ht_rinv.T  # (N, d)
        mean = (info @ self.cov0.T)[:, None, :].expand(n, m, -1)
        return self._draw(mean, self.cov0)


class _InitialProposal:
    def __init__(self, optimal: OptimalProposal) -> None:
        self.optimal = optimal

    def sample(self, n: int, m: int) -> tuple:
        return self.optimal.initial(n, m)


def run_pf(sys: System, m: int, seed: int = 0, **kwargs: object) -> filtering.PFResult:
    """The bootstrap (or given-proposal) PF on ``sys``, every random draw from one generator."""
    gen = torch.Generator().manual_seed(seed)
    transition = LinearGaussianTransition(_t(sys.A), _t(sys.B), _t(sys.Q), generator=gen)
    initial = GaussianInitial(_t(sys.mu0), _t(sys.S0), generator=gen)
    make_proposal = kwargs.pop("make_proposal", None)
    if make_proposal is not None:
        kwargs["proposal"] = make_proposal(transition, gen)
    controls = kwargs.pop("controls", _t(sys.controls))
    args = dict(
        log_likelihood=GaussianObservation(sys),
        transition=transition,
        initial=initial,
        controls=controls,
        n_steps=sys.ys.shape[1],
        n_particles=m,
        generator=gen,
    )
    args.update(kwargs)
    return particle_filter(**args)


def mean_errors(sys: System, result: filtering.PFResult) -> tuple[float, float]:
    """RMS and max of |PF mean - Kalman mean| / Kalman posterior std over (n, t, dim)."""
    z = (result.means.numpy() - sys.kf_means) / sys.kf_stds
    return float(np.sqrt(np.mean(z**2))), float(np.max(np.abs(z)))


def evidence_error(sys: System, result: filtering.PFResult) -> float:
    """max over trajectories of |log Z_pf - log Z_kf| (nats)."""
    return float(np.max(np.abs(result.log_evidence.numpy() - sys.kf_log_z)))


def check_matches_kalman(sys: System, result: filtering.PFResult) -> None:
    """The module docstring's tolerances for M = M_LARGE."""
    rms, mx = mean_errors(sys, result)
    assert rms < MEAN_RMS_TOL, f"RMS normalized mean error {rms:.4f} >= {MEAN_RMS_TOL}"
    assert mx < MEAN_MAX_TOL, f"max normalized mean error {mx:.4f} >= {MEAN_MAX_TOL}"
    err = evidence_error(sys, result)
    assert err < EVIDENCE_TOL, f"log evidence error {err:.4f} >= {EVIDENCE_TOL}"


# ---------------------------------------------------------------- agreement with Kalman


@pytest.mark.parametrize("name", ["d1", "d2", "d4"])
def test_bootstrap_converges_to_kalman(name: str) -> None:
    sys = system(name)
    small, large = run_pf(sys, M_SMALL, seed=1), run_pf(sys, M_LARGE, seed=2)
    check_matches_kalman(sys, large)
    rms_small, _ = mean_errors(sys, small)
    rms_large, _ = mean_errors(sys, large)
    assert rms_small > MEAN_SHRINK * rms_large, (rms_small, rms_large)
    assert large.means.shape == (N_TRAJ, N_STEPS, sys.d)
    assert large.particles is not None and large.log_weights is not None
    assert large.particles.shape == (N_TRAJ, N_STEPS, M_LARGE, sys.d)
    torch.testing.assert_close(
        torch.logsumexp(large.log_weights, -1),
        torch.zeros(N_TRAJ, N_STEPS, dtype=torch.float64),
        atol=1e-9,
        rtol=0,
    )
    # The means are the weighted particles' means, and the ESS is theirs.
    w = torch.exp(large.log_weights)
    torch.testing.assert_close(large.means, (w[..., None] * large.particles).sum(2))
    torch.testing.assert_close(large.ess, 1.0 / (w**2).sum(-1))


@pytest.mark.parametrize("threshold", [0.0, 1.0])
def test_never_and_always_resampling_match_kalman(threshold: float) -> None:
    # Without resampling the weights degenerate over 25 steps unless the observations are weak.
    sys = system("d2weak" if threshold == 0.0 else "d2")
    result = run_pf(sys, M_LARGE, seed=3, ess_threshold=threshold)
    check_matches_kalman(sys, result)
    expected = torch.zeros(N_TRAJ, N_STEPS, dtype=torch.bool)
    if threshold == 1.0:
        expected[:, :-1] = True
    assert torch.equal(result.resampled, expected)


def test_optimal_proposal_filter_matches_kalman() -> None:
    sys = system("d2")
    gen = torch.Generator().manual_seed(20)
    opt = OptimalProposal(sys, gen)
    kwargs = dict(proposal=opt, initial_proposal=_InitialProposal(opt), generator=gen)
    check_matches_kalman(sys, run_pf(sys, M_LARGE, **kwargs))


def test_adaptive_resampling_happens_sometimes() -> None:
    result = run_pf(system("d2"), M_SMALL, seed=4, ess_threshold=0.5)
    frac = result.resampled[:, :-1].double().mean().item()
    assert 0.0 < frac < 1.0
    # A trajectory resamples exactly when its ESS fell below M / 2.
    assert torch.equal(result.resampled[:, :-1], result.ess[:, :-1] < 0.5 * M_SMALL)


def test_optimal_proposal_matches_kalman_and_reduces_evidence_variance() -> None:
    sys = system("d2", n=1, seed=5)
    reps, m = 300, 64
    rep = _replicated(sys, reps)
    gen = torch.Generator().manual_seed(6)
    opt = OptimalProposal(rep, gen)
    kwargs = dict(proposal=opt, initial_proposal=_InitialProposal(opt), generator=gen)
    result_opt = run_pf(rep, m, **kwargs)
    result_boot = run_pf(rep, m, seed=7)
    var_opt = result_opt.log_evidence.var().item()
    var_boot = result_boot.log_evidence.var().item()
    assert var_opt < 0.6 * var_boot, (var_opt, var_boot)  # measured 0.35 to 0.46
    # Averaged over replicates the optimal-proposal filter's means are the Kalman means.
    z = (result_opt.means.mean(0).numpy() - sys.kf_means[0]) / sys.kf_stds[0]
    assert np.abs(z).max() < 0.1, np.abs(z).max()
    ratio = torch.exp(result_opt.log_evidence - sys.kf_log_z[0]).numpy()
    assert abs(ratio.mean() - 1.0) < 4 * ratio.std() / math.sqrt(reps), ratio.mean()


def _replicated(sys: System, reps: int) -> System:
    """``sys``'s first trajectory repeated ``reps`` times (independent particle clouds)."""
    return System(
        **{
            **sys.__dict__,
            "controls": np.repeat(sys.controls[:1], reps, 0),
            "ys": np.repeat(sys.ys[:1], reps, 0),
        }
    )


def _evidence_ratio_z(sys: System, rep: System, m: int, seed: int) -> tuple[float, float]:
    """(mean of Z_pf / Z_exact - 1) / its standard error, and the std of log Z_pf."""
    result = run_pf(rep, m, seed=seed, ess_threshold=0.5)
    ratio = torch.exp(result.log_evidence - sys.kf_log_z[0]).numpy()
    return (ratio.mean() - 1.0) / (ratio.std() / math.sqrt(len(ratio))), result.log_evidence.std()


def test_evidence_is_unbiased(monkeypatch: pytest.MonkeyPatch) -> None:
    # M = 32 keeps std(log Z_pf) near 0.5 (ratio std near 0.55, standard error 0.008): a larger
    # spread makes the ratio heavy-tailed and its sample mean unreliable.
    sys = system("d1", n=1, t_len=10, seed=8)
    rep = _replicated(sys, 4000)
    z, log_std = _evidence_ratio_z(sys, rep, 32, seed=9)
    assert 0.3 < log_std < 0.8  # far enough from exact for a bias to show, adaptive resampling
    assert abs(z) < 4.0, z

    # Mutation: an evidence increment that ignores the previous weights (log mean of w_t only)
    # is wrong after a step without resampling; the same check catches it (z near +34).
    def evidence_ignoring_weights(log_w_prev: torch.Tensor, log_incr: torch.Tensor) -> tuple:
        new = log_w_prev + log_incr
        log_z = torch.logsumexp(log_incr, 1) - math.log(log_incr.shape[1])
        return new - torch.logsumexp(new, 1, keepdim=True), log_z

    monkeypatch.setattr(filtering, "_combine_weights", evidence_ignoring_weights)
    z_bad, _ = _evidence_ratio_z(sys, rep, 32, seed=9)
    assert abs(z_bad) > 4.0, z_bad


# ---------------------------------------------------------------- mutation tests


def test_mutation_forgetting_previous_weights_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    sys = system("d2")

    def forgetful(log_w_prev: torch.Tensor, log_incr: torch.Tensor) -> tuple:
        log_z = torch.logsumexp(log_incr, 1) - math.log(log_incr.shape[1])
        return log_incr - torch.logsumexp(log_incr, 1, keepdim=True), log_z

    monkeypatch.setattr(filtering, "_combine_weights", forgetful)
    with pytest.raises(AssertionError):
        check_matches_kalman(sys, run_pf(sys, M_LARGE, seed=2))
    weak = system("d2weak")
    with pytest.raises(AssertionError):
        check_matches_kalman(weak, run_pf(weak, M_LARGE, seed=3, ess_threshold=0.0))
    # With resampling at every step the previous weights are uniform and the bug is harmless.
    check_matches_kalman(sys, run_pf(sys, M_LARGE, seed=3, ess_threshold=1.0))


def test_mutation_missing_normalization_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    sys = system("d2")

    def unnormalized(log_w_prev: torch.Tensor, log_incr: torch.Tensor) -> tuple:
        new = log_w_prev + log_incr
        return new, torch.logsumexp(new, 1)

    monkeypatch.setattr(filtering, "_combine_weights", unnormalized)
    with pytest.raises(AssertionError):
        check_matches_kalman(sys, run_pf(sys, M_LARGE, seed=3))


@pytest.mark.parametrize("name", ["d1", "d2", "d4"])
def test_mutation_control_off_by_one_fails(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    sys = system(name)
    monkeypatch.setattr(filtering, "_control_before", lambda controls, t: controls[:, t])
    with pytest.raises(AssertionError, match="mean error"):
        check_matches_kalman(sys, run_pf(sys, M_LARGE, seed=2))


def test_mutation_likelihood_off_by_one_fails() -> None:
    sys = system("d2")
    with pytest.raises(AssertionError):
        check_matches_kalman(
            sys, run_pf(sys, M_LARGE, seed=2, log_likelihood=GaussianObservation(sys, shift=1))
        )


# ---------------------------------------------------------------- proposals, determinism


@pytest.mark.parametrize("threshold", [0.0, 0.5, 1.0])
def test_transition_as_proposal_equals_bootstrap(threshold: float) -> None:
    sys = system("d4")
    boot = run_pf(sys, 500, seed=10, ess_threshold=threshold)
    prop = run_pf(
        sys,
        500,
        seed=10,
        ess_threshold=threshold,
        make_proposal=lambda tr, gen: TransitionProposal(tr),
    )
    assert torch.equal(boot.means, prop.means)
    assert torch.equal(boot.log_evidence, prop.log_evidence)
    assert torch.equal(boot.log_weights, prop.log_weights)
    assert torch.equal(boot.resampled, prop.resampled)


def test_same_seed_same_result_other_seed_differs() -> None:
    sys = system("d2")
    a, b, c = run_pf(sys, 300, seed=11), run_pf(sys, 300, seed=11), run_pf(sys, 300, seed=12)
    assert torch.equal(a.means, b.means) and torch.equal(a.log_evidence, b.log_evidence)
    assert not torch.equal(a.means, c.means)


def test_keep_particles_false_and_float32() -> None:
    sys = system("d2")
    full = run_pf(sys, 300, seed=13)
    slim = run_pf(sys, 300, seed=13, keep_particles=False)
    assert slim.particles is None and slim.log_weights is None
    assert torch.equal(full.means, slim.means)
    gen = torch.Generator().manual_seed(14)
    f32 = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in _matrices("d2").items()}
    obs = GaussianObservation(sys)
    obs.ys, obs.H, obs.chol = obs.ys.float(), obs.H.float(), obs.chol.float()
    result = particle_filter(
        log_likelihood=obs,
        transition=LinearGaussianTransition(f32["A"], f32["B"], f32["Q"], generator=gen),
        initial=GaussianInitial(f32["mu0"], f32["S0"], generator=gen),
        controls=torch.as_tensor(sys.controls, dtype=torch.float32),
        n_steps=N_STEPS,
        n_particles=M_LARGE,
        generator=gen,
    )
    assert result.means.dtype == torch.float32
    z = (result.means.double().numpy() - sys.kf_means) / sys.kf_stds
    assert np.sqrt(np.mean(z**2)) < MEAN_RMS_TOL
    assert np.max(np.abs(result.log_evidence.double().numpy() - sys.kf_log_z)) < EVIDENCE_TOL


# ---------------------------------------------------------------- gradients


def _pf_with_a(sys: System, a: torch.Tensor, seed: int, threshold: float, differentiable: bool):
    gen = torch.Generator().manual_seed(seed)
    return particle_filter(
        log_likelihood=GaussianObservation(sys),
        transition=LinearGaussianTransition(a, _t(sys.B), _t(sys.Q), generator=gen),
        initial=GaussianInitial(_t(sys.mu0), _t(sys.S0), generator=gen),
        controls=_t(sys.controls),
        n_steps=sys.ys.shape[1],
        n_particles=M_LARGE,
        generator=gen,
        ess_threshold=threshold,
        differentiable=differentiable,
    )


def test_differentiable_gives_finite_gradients_close_to_exact() -> None:
    sys = system("d1", n=4, t_len=10, seed=15)
    a = torch.tensor([[0.95]], dtype=torch.float64, requires_grad=True)
    result = _pf_with_a(sys, a, seed=16, threshold=0.0, differentiable=True)
    result.log_evidence.sum().backward()
    assert a.grad is not None and torch.isfinite(a.grad).all()
    grad = a.grad.item()
    # Without resampling log Z_pf is smooth in A for fixed noise: autograd equals the central
    # difference of the same-seed estimate.
    h = 1e-6
    up = _pf_with_a(sys, a.detach() + h, 16, 0.0, False).log_evidence.sum().item()
    down = _pf_with_a(sys, a.detach() - h, 16, 0.0, False).log_evidence.sum().item()
    assert abs(grad - (up - down) / (2 * h)) < 1e-6 * abs(grad)
    # ... and a consistent estimate of the exact d log Z / dA (Kalman, central difference):
    # measured within 11% over three seeds at this M.
    mats = _matrices("d1")
    up = _kalman({**mats, "A": mats["A"] + h}, sys.controls, sys.ys)[2].sum()
    down = _kalman({**mats, "A": mats["A"] - h}, sys.controls, sys.ys)[2].sum()
    exact = (up - down) / (2 * h)
    assert abs(grad - exact) < 0.2 * abs(exact), (grad, exact)
    # With resampling the graph is cut at the indices (a biased gradient), but it is finite.
    a.grad = None
    _pf_with_a(sys, a, seed=17, threshold=1.0, differentiable=True).log_evidence.sum().backward()
    assert a.grad is not None and torch.isfinite(a.grad).all() and a.grad.abs().item() > 0


def test_not_differentiable_by_default() -> None:
    sys = system("d1", n=2, t_len=5, seed=18)
    a = torch.tensor([[0.95]], dtype=torch.float64, requires_grad=True)
    gen = torch.Generator().manual_seed(0)
    result = run_pf(
        sys, 50, transition=LinearGaussianTransition(a, _t(sys.B), _t(sys.Q), generator=gen)
    )
    assert not result.log_evidence.requires_grad and not result.means.requires_grad


# ---------------------------------------------------------------- resampling and ESS


def test_systematic_resample_counts_within_floor_and_ceil() -> None:
    gen = torch.Generator().manual_seed(19)
    n, m = 500, 13
    w = torch.distributions.Dirichlet(torch.full((m,), 0.7)).sample((n,)).double()
    w[:, 3] = 0.0  # an impossible particle is never drawn
    w = w / w.sum(1, keepdim=True)
    idx = systematic_resample(torch.log(w), gen)
    assert idx.shape == (n, m) and idx.dtype == torch.long
    counts = torch.zeros(n, m, dtype=torch.float64).scatter_add_(1, idx, torch.ones(n, m).double())
    assert torch.all(counts >= torch.floor(m * w - 1e-9))
    assert torch.all(counts <= torch.ceil(m * w + 1e-9))
    assert torch.all(counts[:, 3] == 0)
    # Known weights: counts exactly M w where M w is an integer.
    known = torch.log(torch.tensor([[0.5, 0.25, 0.125, 0.125, 0.0, 0.0, 0.0, 0.0]]))
    for _ in range(20):
        counts = torch.bincount(systematic_resample(known, gen)[0], minlength=8)
        assert counts.tolist() == [4, 2, 1, 1, 0, 0, 0, 0]
    # Unbiased: averaged over draws, the counts are M w.
    row = torch.log(w[:1]).expand(20000, m)
    idx = systematic_resample(row, gen)
    mean_counts = torch.zeros(20000, m).double().scatter_add_(1, idx, torch.ones(20000, m).double())
    torch.testing.assert_close(mean_counts.mean(0), m * w[0], atol=0.02, rtol=0)


def test_effective_sample_size() -> None:
    m = 10
    uniform = torch.full((1, m), 3.7)  # unnormalized is fine
    torch.testing.assert_close(effective_sample_size(uniform), torch.tensor([float(m)]))
    one_hot = torch.full((1, m), -torch.inf)
    one_hot[0, 4] = 0.0
    torch.testing.assert_close(effective_sample_size(one_hot), torch.tensor([1.0]))
    two = torch.log(torch.tensor([[0.5, 0.5, 0.0, 0.0]]))
    torch.testing.assert_close(effective_sample_size(two), torch.tensor([2.0]))


# ---------------------------------------------------------------- validation


def test_bad_shapes_raise_usage_error() -> None:
    sys = system("d2")
    with pytest.raises(UsageError, match="controls"):
        run_pf(sys, 10, controls=_t(sys.controls)[..., 0])
    with pytest.raises(UsageError, match="controls have"):
        run_pf(sys, 10, controls=_t(sys.controls)[:, :3])
    with pytest.raises(UsageError, match="n_particles"):
        run_pf(sys, 0)
    with pytest.raises(UsageError, match="ess_threshold"):
        run_pf(sys, 10, ess_threshold=1.5)
    with pytest.raises(UsageError, match="log_likelihood at step 0"):
        run_pf(sys, 10, log_likelihood=lambda x, t: x.sum(-1)[:, :-1])
    with pytest.raises(UsageError, match="proposal log_q at step 1"):
        run_pf(sys, 10, make_proposal=lambda tr, gen: _BadProposal(tr))
    with pytest.raises(UsageError, match="log_weights"):
        systematic_resample(torch.zeros(5))


class _BadProposal(TransitionProposal):
    def sample(self, x_prev: torch.Tensor, u_prev: torch.Tensor, t: int) -> tuple:
        x, log_q = super().sample(x_prev, u_prev, t)
        return x, log_q[:, :1]


def test_impossible_observation_raises_work_error() -> None:
    sys = system("d2")

    def impossible_at_3(x: torch.Tensor, t: int) -> torch.Tensor:
        log_lik = GaussianObservation(sys)(x, t)
        if t == 3:
            log_lik[2] = -torch.inf
        return log_lik

    with pytest.raises(WorkError, match=r"trajectories \[2\]"):
        run_pf(sys, 50, log_likelihood=impossible_at_3)


# ---------------------------------------------------------------- missing frames


def _missing_mask(n: int, t_len: int, seed: int) -> np.ndarray:
    """Half the steps missing at random, step 0 of trajectory 0 and a gap of 8 missing."""
    obs = np.random.default_rng(seed).random((n, t_len)) >= 0.5
    obs[0, 0] = False
    obs[1, 5:13] = False
    return obs


@pytest.mark.parametrize("proposal", ["bootstrap", "optimal"])
def test_missing_frames_are_predicted_through_as_the_exact_filter_does(proposal: str) -> None:
    """A missing step is propagated, not weighted: the PF matches filterpy's filter that skips
    those updates (means and the evidence of the observed frames), with either proposal."""
    sys = system("d2")
    observed = _missing_mask(N_TRAJ, N_STEPS, 3)
    means, stds, log_z = _kalman(
        {k: getattr(sys, k) for k in ("A", "B", "Q", "H", "R", "mu0", "S0")},
        sys.controls,
        sys.ys,
        observed,
    )
    ref = dataclasses.replace(sys, kf_means=means, kf_stds=stds, kf_log_z=log_z)
    kwargs: dict = {"observed": torch.from_numpy(observed)}
    if proposal == "optimal":
        kwargs["make_proposal"] = lambda tr, gen: OptimalProposal(sys, gen)
    check_matches_kalman(ref, run_pf(sys, M_LARGE, seed=5, **kwargs))
    # one trajectory's mask changes no other trajectory's draws
    flipped = observed.copy()
    flipped[0, 3:] = ~flipped[0, 3:]
    kwargs["observed"] = torch.from_numpy(observed)
    one = run_pf(sys, 64, seed=6, **dict(kwargs))
    kwargs["observed"] = torch.from_numpy(flipped)
    two = run_pf(sys, 64, seed=6, **dict(kwargs))
    assert torch.equal(one.means[1:], two.means[1:]) and not torch.equal(one.means, two.means)
    # bootstrap: all observed is the filter without a mask, draw for draw
    every = torch.ones(N_TRAJ, N_STEPS, dtype=torch.bool)
    a, b = run_pf(sys, 64, seed=6), run_pf(sys, 64, seed=6, observed=every)
    assert torch.equal(a.means, b.means) and torch.equal(a.log_evidence, b.log_evidence)
