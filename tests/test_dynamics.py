"""Tests of the linear latent dynamics: densities, controllability, rollout, drift."""

from __future__ import annotations

import pytest
import torch

from latentbench.filtering import GaussianInitial, LinearGaussianTransition
from latentbench.models.dynamics import LinearDynamics


def _dyn(**kw: object) -> LinearDynamics:
    torch.manual_seed(0)
    dyn = LinearDynamics(4, 1, **kw).double()  # type: ignore[arg-type]
    with torch.no_grad():
        dyn.A_raw.add_(0.3 * torch.randn(4, 4, dtype=torch.float64))
        dyn.B_raw.copy_(torch.randn(4, 1, dtype=torch.float64))
        dyn.q_raw.copy_(torch.tensor([-1.0, 0.0, 0.5, -2.0]))
        dyn.mu0.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0]))
    return dyn


def test_densities_match_the_reference_gaussian_classes() -> None:
    dyn = _dyn()
    A, B = dyn.matrices()
    ref = LinearGaussianTransition(A, B, torch.diag(dyn.q_var()))
    x_prev = torch.randn(3, 5, 4, dtype=torch.float64)
    u = torch.tensor([[1.0], [-1.0], [1.0]], dtype=torch.float64)
    x = dyn.transition().sample(x_prev, u, 1)
    torch.testing.assert_close(
        dyn.transition().log_prob(x, x_prev, u, 1), ref.log_prob(x, x_prev, u, 1)
    )
    init = GaussianInitial(dyn.mu0, torch.diag(dyn.s0_var()))
    x0 = dyn.initial().sample(3, 5)
    torch.testing.assert_close(dyn.initial().log_prob(x0), init.log_prob(x0))


def test_sampling_is_reparameterized_and_seeded() -> None:
    dyn = _dyn()
    x_prev = torch.zeros(2, 4, 4, dtype=torch.float64)
    u = torch.ones(2, 1, dtype=torch.float64)
    a = dyn.transition(torch.Generator().manual_seed(5)).sample(x_prev, u, 1)
    b = dyn.transition(torch.Generator().manual_seed(5)).sample(x_prev, u, 1)
    torch.testing.assert_close(a, b)
    a.sum().backward()
    assert dyn.B_raw.grad is not None and dyn.q_raw.grad is not None
    assert torch.all(dyn.q_raw.grad != 0)


def test_unconstrained_default_allows_unstable_a() -> None:
    dyn = _dyn()
    with torch.no_grad():
        dyn.A_raw.copy_(torch.diag(torch.tensor([1.2, 1.0, 0.5, 0.1], dtype=torch.float64)))
    assert dyn.diagnostics()["spectral_radius"] == pytest.approx(1.2)


def test_state_mode_starts_at_the_global_model() -> None:
    glob, state = _dyn(), _dyn(mode="state")
    with torch.no_grad():
        state.A_raw.copy_(glob.A_raw)
        state.B_raw.copy_(glob.B_raw)
    x = torch.randn(2, 3, 4, dtype=torch.float64)
    u = torch.tensor([[1.0], [-1.0]], dtype=torch.float64)
    torch.testing.assert_close(state.mean(x, u), glob.mean(x, u))
    A, B = state.matrices(x)
    assert A.shape == (2, 3, 4, 4) and B.shape == (2, 3, 4, 1)


def test_controllability_rank() -> None:
    dyn = _dyn()
    with torch.no_grad():  # a chain of integrators driven at the end: controllable
        dyn.A_raw.copy_(torch.eye(4, dtype=torch.float64) + torch.diag(torch.ones(3), 1))
        dyn.B_raw.copy_(torch.tensor([[0.0], [0.0], [0.0], [1.0]]))
    assert dyn.diagnostics()["ctrb_rank"] == 4
    with torch.no_grad():  # A = I, only one direction reachable
        dyn.A_raw.copy_(torch.eye(4, dtype=torch.float64))
    assert dyn.diagnostics()["ctrb_rank"] == 1


def test_rollout_applies_controls_in_order() -> None:
    dyn = _dyn()
    A, B = (m.detach() for m in dyn.matrices())
    x = torch.randn(2, 3, 4, dtype=torch.float64)
    u = torch.tensor([[[1.0], [-1.0], [1.0]], [[-1.0], [-1.0], [1.0]]], dtype=torch.float64)
    expected = x.clone()
    for j in range(3):
        expected = expected @ A.T + (u[:, j] @ B.T)[:, None]
    torch.testing.assert_close(dyn.rollout(x, u).detach(), expected)


def test_unknown_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="mode must be"):
        LinearDynamics(4, 1, mode="bogus")


def test_drift_adds_a_constant_to_the_mean_and_the_rollout() -> None:
    dyn = _dyn(drift=True)
    x = torch.randn(2, 3, 4, dtype=torch.float64)
    u = torch.tensor([[1.0], [-1.0]], dtype=torch.float64)
    before = dyn.mean(x, u)
    with torch.no_grad():
        dyn.drift.copy_(torch.tensor([0.5, -1.0, 0.0, 2.0]))
    torch.testing.assert_close(dyn.mean(x, u) - before, dyn.drift.expand(2, 3, 4))
    assert _dyn().drift is None
