"""The Rao-Blackwellized filter of NFPF (`methods/nfpf/rao_blackwell.py`) against the exact
Kalman filter of a linear-Gaussian model whose observation depends on the position only.

The model: the NFPF dynamics (d = 4, global A), observations o_t = W x_t + b + r, r ~ N(0, R)
with k = 2. Its exact posterior and evidence come from `latentbench.kalman`. The Rao-Blackwellized
filter with log p(o_t | p_t) as the likelihood must reproduce them: means within a few percent of
the posterior std (Monte Carlo error of M particles over p only), the mixture covariance, and the
log evidence. The codes proposal with the observation itself as the code is the fully adapted
filter, whose incremental weights do not depend on the sampled p.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from latentbench import kalman
from latentbench.errors import UsageError
from latentbench.filtering import particle_filter
from latentbench.methods.nfpf.rao_blackwell import (
    PositionKalman,
    RBCodeInitialProposal,
    RBCodeProposal,
    RBInitial,
    RBTransition,
    mixture_covariance,
)
from latentbench.models.dynamics import LinearDynamics

N_TRAJ, N_STEPS, M = 6, 30, 3000


def _softplus_inv(v: torch.Tensor) -> torch.Tensor:
    return torch.log(torch.expm1(v))


@pytest.fixture(scope="module")
def system() -> dict:
    """The test system (`make_system`)."""
    return make_system()


def make_system(r_scale: float = 1.0) -> dict:
    """A second-order system (p, v) with a rotated observation map, data and its exact KF."""
    torch.manual_seed(0)
    dt = 0.1
    dyn = LinearDynamics(4, 1, drift=True, q_floor=0.0).double()
    A = torch.eye(4, dtype=torch.float64)
    A[0, 2] = A[1, 3] = dt
    A[2, 1], A[3, 1] = -0.2, 0.3  # the velocities feel the second position
    q = torch.tensor([1e-4, 2e-4, 4e-3, 6e-3], dtype=torch.float64)
    s0 = torch.tensor([0.3, 0.2, 0.05, 0.04], dtype=torch.float64)
    with torch.no_grad():
        dyn.A_raw.copy_(A)
        dyn.B_raw.copy_(torch.tensor([[0.0], [0.0], [0.1], [-0.15]]))
        dyn.drift.copy_(torch.tensor([0.0, 0.01, 0.0, -0.02]))
        dyn.q_raw.copy_(_softplus_inv(q))
        dyn.s0_raw.copy_(_softplus_inv(s0.sqrt()))
        dyn.mu0.copy_(torch.tensor([0.1, -0.2, 0.0, 0.3]))
    W = torch.tensor([[1.0, 0.2, 0.0, 0.0], [-0.3, 1.0, 0.0, 0.0]], dtype=torch.float64)
    b = torch.tensor([0.5, -0.1], dtype=torch.float64)
    R = r_scale * torch.tensor([0.02, 0.01], dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    u = torch.randn(N_TRAJ, N_STEPS, 1, generator=gen, dtype=torch.float64)
    x = dyn.mu0 + torch.randn(N_TRAJ, 4, generator=gen, dtype=torch.float64) * s0.sqrt()
    obs = []
    x = x.detach()
    for t in range(N_STEPS):
        if t > 0:
            x = (
                dyn.mean(x[:, None], u[:, t - 1])[:, 0].detach()
                + torch.randn(N_TRAJ, 4, generator=gen, dtype=torch.float64) * q.sqrt()
            )
        obs.append(
            x @ W.T + b + torch.randn(N_TRAJ, 2, generator=gen, dtype=torch.float64) * R.sqrt()
        )
    o = torch.stack(obs, 1)
    params = kalman.LGSSMParams(
        A=A.numpy(), B=dyn.B_raw.detach().numpy(), Q=np.diag(q.numpy()), C=W.numpy(),
        c=b.numpy(), R_diag=R.numpy(), mu0=dyn.mu0.detach().numpy(), P0=np.diag(s0.numpy()),
        drift=dyn.drift.detach().numpy(),
    )  # fmt: skip
    kf = kalman.kalman_filter(params, o.numpy(), u.numpy())
    return {"dyn": dyn, "W": W, "b": b, "R": R, "u": u, "o": o, "kf": kf}


def _log_lik(sys: dict, kf: PositionKalman):
    R = sys["R"]

    def log_lik(m: torch.Tensor, t: int) -> torch.Tensor:
        r = sys["o"][:, t, None, :] - kf.position(m)
        return -0.5 * (r.square() / R + R.log() + math.log(2 * math.pi)).sum(-1)

    return log_lik


def _run(sys: dict, proposal: bool, seed: int, particles: int = M):
    kf = PositionKalman(sys["dyn"], sys["W"], sys["b"])
    gen = torch.Generator().manual_seed(seed)
    prop = init = None
    if proposal:
        cov = torch.diag(sys["R"]).expand(N_TRAJ, N_STEPS, 2, 2)
        prop = RBCodeProposal(kf, sys["o"], cov, gen)
        init = RBCodeInitialProposal(kf, sys["o"], cov, gen)
    with torch.no_grad():
        res = particle_filter(
            log_likelihood=_log_lik(sys, kf),
            transition=RBTransition(kf, gen),
            initial=RBInitial(kf, gen),
            controls=sys["u"],
            n_steps=N_STEPS,
            n_particles=particles,
            proposal=prop,
            initial_proposal=init,
            generator=gen,
        )
    return kf, res


def _errors(sys: dict, kf: PositionKalman, res) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean error / posterior std, |mixture std / KF std - 1|, |log Z - log Z_kf|)."""
    truth = sys["kf"]
    std = np.sqrt(np.diagonal(truth.covs, axis1=2, axis2=3))
    z = (res.means.numpy() - truth.means) / std
    cov = mixture_covariance(res.particles, res.log_weights, kf).numpy()
    rel = np.abs(np.sqrt(np.diagonal(cov, axis1=2, axis2=3)) / std - 1)
    return z, rel, np.abs(res.log_evidence.numpy() - truth.log_lik)


def test_bootstrap_matches_the_exact_kalman_filter(system: dict) -> None:
    """Monte Carlo agreement at M = 3000 (measured: RMS 0.09-0.10, max 0.46-0.49, std 2%,
    evidence 0.3-1.3 nats over two seeds); the full-state bootstrap PF at the same M is 6x off."""
    kf, res = _run(system, proposal=False, seed=2)
    z, rel, ev = _errors(system, kf, res)
    assert np.sqrt(np.mean(z**2)) < 0.2 and np.abs(z).max() < 1.0, np.abs(z).max()
    assert rel.mean() < 0.05, rel.mean()
    assert ev.max() < 2.5, ev


def test_codes_proposal_matches_the_kalman_filter_of_precise_codes() -> None:
    """Codes 100x more precise: the fully adapted filter keeps ESS near M and its error is the
    1/sqrt(M) of the draws within the posterior (measured at M = 1000: RMS 0.028, max 0.11, std
    1%, evidence 0.09 nats)."""
    sys = make_system(r_scale=1e-4)
    kf, res = _run(sys, proposal=True, seed=2, particles=1000)
    z, rel, ev = _errors(sys, kf, res)
    assert np.sqrt(np.mean(z**2)) < 0.06 and np.abs(z).max() < 0.3, np.abs(z).max()
    assert rel.mean() < 0.025, rel.mean()
    assert ev.max() < 0.2, ev
    assert res.ess.mean() > 0.7 * 1000


def test_shared_covariance_is_the_kalman_covariance_of_an_exact_observation(system: dict) -> None:
    kf = PositionKalman(system["dyn"], system["W"], system["b"])
    A = system["dyn"].matrices()[0].detach()
    Q = torch.diag(system["dyn"].q_var().detach())
    P = torch.diag(system["dyn"].s0_var().detach())
    W = system["W"]
    for t in range(5):
        if t > 0:
            P = A @ P @ A.T + Q
        # an observation of p with noise 1e-10: the limit the recursion computes
        S = W @ P @ W.T + 1e-10 * torch.eye(2, dtype=torch.float64)
        P = P - P @ W.T @ torch.linalg.solve(S, W @ P)
        torch.testing.assert_close(kf.covariance(t), P, atol=1e-8, rtol=1e-6)
        K, _ = kf.gain(t, P)
        torch.testing.assert_close(W @ K, torch.eye(2, dtype=torch.float64), atol=1e-10, rtol=0)


def test_fully_adapted_weights_do_not_depend_on_the_sample(system: dict) -> None:
    """Same m_{t-1} for every particle: with the code as the observation, each incremental
    weight is N(o_t; W m^- + b, S_t + R), whatever p the proposal drew."""
    kf = PositionKalman(system["dyn"], system["W"], system["b"])
    gen = torch.Generator().manual_seed(3)
    cov = torch.diag(system["R"]).expand(N_TRAJ, N_STEPS, 2, 2)
    prop = RBCodeProposal(kf, system["o"], cov, gen)
    trans = RBTransition(kf, gen)
    m_prev = torch.randn(N_TRAJ, 1, 4, dtype=torch.float64).expand(N_TRAJ, 50, 4)
    u = system["u"][:, 2]
    with torch.no_grad():
        m, log_q = prop.sample(m_prev, u, 3)
        w = _log_lik(system, kf)(m, 3) + trans.log_prob(m, m_prev, u, 3) - log_q
    assert w.std(1).max() < 1e-9
    torch.testing.assert_close(kf.position(m), m @ system["W"].T + system["b"])


def test_state_dependent_dynamics_are_refused() -> None:
    dyn = LinearDynamics(4, 1, mode="state")
    with pytest.raises(UsageError, match="dynamics=global"):
        PositionKalman(dyn, torch.eye(2, 4), torch.zeros(2))
