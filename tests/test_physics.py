"""Tests for latentbench.physics: the linear-system diagnostics and the physics columns against
hand-computed references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from latentbench import metrics as M
from latentbench import physics as P
from latentbench.errors import UsageError


def _true_dynamics() -> tuple[np.ndarray, np.ndarray]:
    from latentbench.envs.cartpole import PARAMS, linearize_upright

    a, b_force = linearize_upright()
    return a, b_force * PARAMS.force_mag


def test_spectral_radius_of_scaled_rotation() -> None:
    angle = 0.3
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    assert P.spectral_radius(0.5 * rot) == pytest.approx(0.5, rel=1e-14)
    assert P.spectral_radius(np.diag([0.2, -1.5, 1.1])) == pytest.approx(1.5, rel=1e-15)
    with pytest.raises(UsageError, match="square"):
        P.spectral_radius(np.zeros((2, 3)))


def test_controllability_rank_uncontrollable_and_chain() -> None:
    a = np.diag([0.5, 0.9, 1.2])
    b = np.array([[1.0], [1.0], [0.0]])  # third mode never excited
    assert P.controllability_rank(a, b) == 2
    assert P.controllability_rank(np.diag([0.5, 0.5, 0.9]), np.ones(3)) == 2  # repeated mode
    chain = np.diag(np.ones(3), k=1)  # x1 <- x2 <- x3 <- x4 <- u
    assert P.controllability_rank(chain, np.array([0.0, 0.0, 0.0, 1.0])) == 4
    assert P.controllability_rank(a, np.zeros((3, 2))) == 0


def test_controllability_rank_of_strongly_scaled_system() -> None:
    # Large eigenvalues make A^k B grow by 1e12; column normalization keeps the rank exact.
    a = np.diag([1e3, 2e3, 3e3, 4e3, 5e3])
    assert P.controllability_rank(a, np.ones((5, 1))) == 5
    # The CartPole-like pair: double integrator plus an unstable mode, one input.
    dt = 0.02
    a2 = np.array([[1, dt, 0, 0], [0, 1, -0.01, 0], [0, 0, 1, dt], [0, 0, 0.3, 1]], dtype=float)
    b2 = np.array([0.0, 0.2, 0.0, -0.3])
    assert P.controllability_rank(a2, b2) == 4


def test_controllability_rank_tolerance_and_float32() -> None:
    a = np.diag([0.5, 0.9])
    b = np.array([[1.0], [1e-9]])  # second mode barely excited
    assert P.controllability_rank(a, b) == 2  # float64 eps: counted
    assert P.controllability_rank(a, b, tol=1e-6) == 1
    assert P.controllability_rank(a.astype(np.float32), b.astype(np.float32)) == 1
    with pytest.raises(UsageError, match="tol"):
        P.controllability_rank(a, b, tol=2.0)
    with pytest.raises(UsageError, match="b has shape"):
        P.controllability_rank(a, np.ones((3, 1)))


@pytest.mark.parametrize("d", [4, 6])
def test_physics_error_is_zero_for_the_true_dynamics_in_other_coordinates(d: int) -> None:
    """z = M s (+ offset), s = W z + b with W = M^+: the true (A, B) written in z coordinates
    reads back exactly through the probe, whatever the (injective) change of coordinates."""
    from latentbench.envs.cartpole import PARAMS

    rng = np.random.default_rng(d)
    a, b = _true_dynamics()
    m = rng.normal(size=(d, 4))  # injective: rank 4
    w = np.linalg.pinv(m)  # (4, d), W M = I
    a_z, b_z = m @ a @ w, m @ b
    probe = M.Probe(np.vstack([w.T, rng.normal(size=(1, 4))]))  # linear part (d, 4) = W^T
    learned = P.physics_coefficients(a_z, b_z, probe.linear, PARAMS.tau)
    true = P.true_physics()
    assert P.physics_error(learned, true) < 1e-9
    assert true["phys_xacc_theta"] == pytest.approx(-0.717, abs=1e-3)
    assert true["phys_thacc_theta"] == pytest.approx(15.78, abs=1e-2)
    assert true["phys_xacc_u"] == pytest.approx(9.756, abs=1e-3)
    assert true["phys_thacc_u"] == pytest.approx(-14.63, abs=1e-2)


def test_physics_error_is_large_for_random_dynamics() -> None:
    from latentbench.envs.cartpole import PARAMS

    rng = np.random.default_rng(0)
    probe_linear = rng.normal(size=(4, 4))
    a, b = np.eye(4) + 0.05 * rng.normal(size=(4, 4)), 0.1 * rng.normal(size=(4, 1))
    learned = P.physics_coefficients(a, b, probe_linear, PARAMS.tau)
    assert P.physics_error(learned, P.true_physics()) > 0.5
    with pytest.raises(UsageError):
        P.physics_coefficients(np.eye(3), np.ones((3, 1)), probe_linear, PARAMS.tau)
