"""CNFPF's learned proposal in the Rao-Blackwellized filter (`methods/cnfpf/rao_blackwell.py`):
at the identity it is the RB bootstrap filter bit for bit; moved away from it (a random flow, a
valid but arbitrary proposal over p) the filter still reproduces the exact Kalman filter of the
linear-Gaussian system of `test_nfpf_rao_blackwell`; detached draws keep the same density."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from latentbench.filtering import particle_filter
from latentbench.methods.cnfpf.proposal import FlowProposal
from latentbench.methods.cnfpf.rao_blackwell import RBFlowInitialProposal, RBFlowProposal
from latentbench.methods.nfpf.rao_blackwell import PositionKalman, RBInitial, RBTransition
from test_nfpf_rao_blackwell import N_STEPS, N_TRAJ, _errors, _log_lik, make_system

SCALE = 0.05  # size of the random flow parameters
E = 3  # embedding size: a fixed random feature per frame stands in for e(y_t)


@pytest.fixture(scope="module")
def system() -> dict:
    return make_system()


def _proposal(seed: int | None, defensive: float = 0.0) -> FlowProposal:
    """A FlowProposal over k = 2 positions of a d = 4 state; random (not the identity) unless
    seed is None."""
    torch.manual_seed(0)
    prop = FlowProposal((1, 8, 8), 4, 1, embed_dim=E, layers=2, hidden=8, flow_dim=2,
                        defensive=defensive).double()  # fmt: skip
    if seed is not None:
        gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for p in prop.parameters():
                p.copy_(SCALE * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return prop


def _filter(sys: dict, prop: FlowProposal | None, seed: int, particles: int) -> tuple:
    kf = PositionKalman(sys["dyn"], sys["W"], sys["b"])
    gen = torch.Generator().manual_seed(seed)
    feats = torch.randn(N_TRAJ, N_STEPS, E, generator=torch.Generator().manual_seed(9),
                        dtype=torch.float64)  # fmt: skip
    step = first = None
    if prop is not None:
        step = RBFlowProposal(prop, feats, kf, gen)
        first = RBFlowInitialProposal(prop, feats, kf, gen)
    with torch.no_grad():
        res = particle_filter(
            log_likelihood=_log_lik(sys, kf), transition=RBTransition(kf, gen),
            initial=RBInitial(kf, gen), controls=sys["u"], n_steps=N_STEPS,
            n_particles=particles, proposal=step, initial_proposal=first, generator=gen,
        )  # fmt: skip
    return kf, res


def test_identity_flow_is_the_rb_bootstrap_filter(system: dict) -> None:
    _, boot = _filter(system, None, seed=4, particles=64)
    _, same = _filter(system, _proposal(None), seed=4, particles=64)
    # equal up to rounding: the RB bootstrap draws m directly, the proposal p then m
    for field in ("means", "particles", "log_weights", "log_evidence", "ess"):
        torch.testing.assert_close(getattr(same, field), getattr(boot, field), msg=field)
    assert torch.equal(same.resampled, boot.resampled)


def _widened(factor: float) -> FlowProposal:
    """The identity proposal whose first (context-only) layers scale the predictive about its
    mean by `factor`: a wider, valid proposal with well-behaved weights."""
    prop = _proposal(None)
    for flow in (prop.step_flow, prop.init_flow):
        layer = flow.layers[0]
        with torch.no_grad():  # s = b tanh(raw / b) = log(factor)
            layer.net[-1].bias[:2] = layer.bound * math.atanh(math.log(factor) / layer.bound)
    return prop


@pytest.mark.parametrize("kind", ["widened", "random, defensive 0.3"])
def test_flow_proposal_matches_the_exact_kalman_filter(system: dict, kind: str) -> None:
    """A valid proposal over p leaves the posterior and the evidence exact up to Monte Carlo
    error (M = 3000; measured over seeds 2 and 3: RMS 0.08-0.15, max 0.35-0.85, evidence within
    0.6-1.6 nats). A random flow without the defensive mixture is valid too, but on this
    prior-dominated system (predictive std ~0.015, observation std ~0.14) its shifts put q
    several predictive stds off and the weights degenerate: it is left out."""
    prop = _widened(1.5) if kind == "widened" else _proposal(5, 0.3)
    kf, res = _filter(system, prop, seed=2, particles=3000)
    z, rel, ev = _errors(system, kf, res)
    assert np.sqrt(np.mean(z**2)) < 0.2 and np.abs(z).max() < 1.0, np.abs(z).max()
    assert rel.mean() < 0.06, rel.mean()
    assert ev.max() < 2.5, ev


def test_dropping_the_log_det_biases_the_evidence(
    system: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The check above can fail: with log q missing the flow's log-det the evidence is off."""
    from latentbench.methods.cnfpf.proposal import ConditionalVectorFlow

    forward = ConditionalVectorFlow.forward

    def no_log_det(self, z, context, centre=None):  # type: ignore[no-untyped-def]
        x, log_det = forward(self, z, context, centre)
        return x, torch.zeros_like(log_det)

    monkeypatch.setattr(ConditionalVectorFlow, "forward", no_log_det)
    kf, res = _filter(system, _widened(1.5), seed=2, particles=3000)
    assert _errors(system, kf, res)[2].max() > 5.0


def test_detached_draws_keep_the_same_particles_and_density(system: dict) -> None:
    prop = _proposal(5, 0.3)
    kf = PositionKalman(system["dyn"], system["W"], system["b"])
    feats = torch.randn(N_TRAJ, N_STEPS, E, dtype=torch.float64)
    u = system["u"][:, 2]
    got = []
    for detach in (False, True):
        gen = torch.Generator().manual_seed(3)
        first = RBFlowInitialProposal(prop, feats, kf, gen, detach)
        step = RBFlowProposal(prop, feats, kf, gen, detach)
        m0, lq0 = first.sample(N_TRAJ, 40)
        m1, lq1 = step.sample(m0, u, 1)
        got.append((m0, lq0, m1, lq1))
        assert lq1.requires_grad
    for a, b in zip(*got, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    # the particles' positions are the drawn p: W m + b = p exactly (they sit on the subspace)
    torch.testing.assert_close(step.log_prob(m1.detach(), m0.detach(), u, 1), lq1.detach())
    assert isinstance(prop.step_flow.layers[0].net[0], nn.Linear)
