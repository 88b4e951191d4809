"""CartPole-v1: environment construction and its physics as vectorized array functions.

The equations are gymnasium's `CartPoleEnv.step` (explicit Euler, tau = 0.02 s), written once
for numpy and torch so the EKF oracle, the LQR policy and the tests share them. State order is
gymnasium's: (x, x_dot, theta, theta_dot); the action is 0 (push left) or 1 (push right).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "ENV_ID",
    "STATE_NAMES",
    "CartPoleParams",
    "PARAMS",
    "make_env",
    "step",
    "step_torch",
    "jacobian",
    "linearize_upright",
    "pole_energy",
]

ENV_ID = "CartPole-v1"
STATE_NAMES = ("x", "x_dot", "theta", "theta_dot")


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants of gymnasium's CartPole-v1."""

    gravity: float = 9.8
    masscart: float = 1.0
    masspole: float = 0.1
    length: float = 0.5  # half the pole's length
    force_mag: float = 10.0
    tau: float = 0.02
    x_threshold: float = 2.4
    theta_threshold: float = 12 * 2 * math.pi / 360

    @property
    def total_mass(self) -> float:
        return self.masspole + self.masscart

    @property
    def polemass_length(self) -> float:
        return self.masspole * self.length


PARAMS = CartPoleParams()


def make_env(render_mode: str | None = None) -> Any:
    """Create gymnasium's CartPole-v1 (with its TimeLimit wrapper) and return it."""
    import gymnasium as gym

    return gym.make(ENV_ID, render_mode=render_mode)


def _accelerations(
    xp: Any, x_dot: Any, theta: Any, theta_dot: Any, force: Any, p: CartPoleParams
) -> tuple[Any, Any]:
    costheta = xp.cos(theta)
    sintheta = xp.sin(theta)
    temp = (force + p.polemass_length * theta_dot**2 * sintheta) / p.total_mass
    thetaacc = (p.gravity * sintheta - costheta * temp) / (
        p.length * (4.0 / 3.0 - p.masspole * costheta**2 / p.total_mass)
    )
    xacc = temp - p.polemass_length * thetaacc * costheta / p.total_mass
    return xacc, thetaacc


def step(state: np.ndarray, force: np.ndarray | float, p: CartPoleParams = PARAMS) -> np.ndarray:
    """One Euler step of CartPole in numpy, exactly as gymnasium computes it.

    Arguments:
        state: (..., 4) float64 states (x, x_dot, theta, theta_dot).
        force: (...) or scalar force in newtons (+force_mag for action 1, -force_mag for 0).

    Returns:
        (..., 4) next states.
    """
    s = np.asarray(state, dtype=np.float64)
    x, x_dot, theta, theta_dot = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    xacc, thetaacc = _accelerations(np, x_dot, theta, theta_dot, np.asarray(force), p)
    return np.stack(
        (
            x + p.tau * x_dot,
            x_dot + p.tau * xacc,
            theta + p.tau * theta_dot,
            theta_dot + p.tau * thetaacc,
        ),
        axis=-1,
    )


def step_torch(state: Any, force: Any, p: CartPoleParams = PARAMS) -> Any:
    """Torch version of `step`: (..., 4) states and (...) forces to (..., 4) next states."""
    import torch

    x, x_dot, theta, theta_dot = state.unbind(-1)
    xacc, thetaacc = _accelerations(torch, x_dot, theta, theta_dot, force, p)
    return torch.stack(
        (
            x + p.tau * x_dot,
            x_dot + p.tau * xacc,
            theta + p.tau * theta_dot,
            theta_dot + p.tau * thetaacc,
        ),
        dim=-1,
    )


def jacobian(state: np.ndarray, force: float, p: CartPoleParams = PARAMS) -> np.ndarray:
    """Analytic Jacobian d step(state, force) / d state.

    Arguments:
        state: (4,) state.
        force: the force applied during the step.

    Returns:
        (4, 4) matrix F with F[i, j] = d next_i / d state_j.
    """
    _, x_dot, theta, theta_dot = (float(v) for v in state)
    m, mt, lp, g = p.masspole, p.total_mass, p.length, p.gravity
    pml = p.polemass_length
    c, s = math.cos(theta), math.sin(theta)
    temp = (force + pml * theta_dot**2 * s) / mt
    dtemp_dth = pml * theta_dot**2 * c / mt
    dtemp_dthd = 2.0 * pml * theta_dot * s / mt
    den = lp * (4.0 / 3.0 - m * c**2 / mt)
    dden_dth = lp * (2.0 * m * c * s / mt)
    num = g * s - c * temp
    dnum_dth = g * c + s * temp - c * dtemp_dth
    dnum_dthd = -c * dtemp_dthd
    thetaacc = num / den
    dthacc_dth = (dnum_dth * den - num * dden_dth) / den**2
    dthacc_dthd = dnum_dthd / den
    # xacc = temp - pml * thetaacc * c / mt
    dxacc_dth = dtemp_dth - pml / mt * (dthacc_dth * c - thetaacc * s)
    dxacc_dthd = dtemp_dthd - pml / mt * dthacc_dthd * c
    tau = p.tau
    del x_dot
    return np.array(
        [
            [1.0, tau, 0.0, 0.0],
            [0.0, 1.0, tau * dxacc_dth, tau * dxacc_dthd],
            [0.0, 0.0, 1.0, tau],
            [0.0, 0.0, tau * dthacc_dth, 1.0 + tau * dthacc_dthd],
        ]
    )


def linearize_upright(p: CartPoleParams = PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """Discrete-time linearization at the upright equilibrium with zero force.

    Returns:
        A (4, 4) = d step / d state and B (4, 1) = d step / d force at state 0, force 0.
    """
    a = jacobian(np.zeros(4), 0.0, p)
    eps = 1e-6
    b = (step(np.zeros(4), eps, p) - step(np.zeros(4), -eps, p)) / (2 * eps)
    return a, b.reshape(4, 1)


def pole_energy(state: np.ndarray, p: CartPoleParams = PARAMS) -> np.ndarray:
    """The pole's mechanical energy about the axle, relative to resting upright (joules).

    E = 1/2 J theta_dot^2 + m g l (cos theta - 1), J = 4/3 m l^2 (the rod about its end, as in
    gymnasium's equations); 0 upright at rest, -2 m g l = -0.98 J hanging at rest. The cart's
    motion is left out: it is the quantity a swing-up controller pumps, not a conserved one.

    Arguments:
        state: (..., 4) states.

    Returns:
        (...) energies.
    """
    s = np.asarray(state, dtype=np.float64)
    inertia = 4.0 / 3.0 * p.masspole * p.length**2
    return 0.5 * inertia * s[..., 3] ** 2 + p.polemass_length * p.gravity * (np.cos(s[..., 2]) - 1)
