"""The pole angle as a point on the circle: wrapping, probe targets and the angle error.

Where the pole rotates (the swing-up task), gymnasium's internal theta grows by 2 pi with every
turn, so neither theta itself nor an affine map of a latent can be scored against it. The
harness then scores the embedding (x, x_dot, cos theta, sin theta, theta_dot) instead (the
task's probe targets) and reads the angle back with atan2 of the probed sine and cosine.

Shapes: S = 4 state dimensions (x, x_dot, theta, theta_dot); the circular targets have 5.
"""

from __future__ import annotations

import math

import numpy as np

from latentbench.errors import UsageError

__all__ = [
    "CIRCULAR_NAMES",
    "COS",
    "SIN",
    "wrap_angle",
    "circular_targets",
    "probed_angle",
    "angle_error_deg",
    "gaussian_circular_moments",
]

#: the probe targets of a task whose pole rotates
CIRCULAR_NAMES = ("x", "x_dot", "cos_theta", "sin_theta", "theta_dot")
COS, SIN = 2, 3  #: columns of cos theta and sin theta in the circular targets


def wrap_angle(theta: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi): same shape as `theta`, float64."""
    t = np.asarray(theta, dtype=np.float64)
    return (t + math.pi) % (2.0 * math.pi) - math.pi


def circular_targets(states: np.ndarray) -> np.ndarray:
    """(..., 4) states (x, x_dot, theta, theta_dot) to (..., 5) (x, x_dot, cos, sin, theta_dot)."""
    s = np.asarray(states, dtype=np.float64)
    if s.shape[-1] != 4:
        raise UsageError(f"states must have 4 columns (x, x_dot, theta, theta_dot), got {s.shape}")
    th = s[..., 2]
    return np.stack((s[..., 0], s[..., 1], np.cos(th), np.sin(th), s[..., 3]), axis=-1)


def probed_angle(targets: np.ndarray) -> np.ndarray:
    """(..., 5) probed circular targets to the (...) angle atan2(sin, cos) in [-pi, pi]."""
    t = np.asarray(targets, dtype=np.float64)
    if t.shape[-1] != len(CIRCULAR_NAMES):
        raise UsageError(f"circular targets must have 5 columns, got shape {t.shape}")
    return np.arctan2(t[..., SIN], t[..., COS])


def angle_error_deg(pred: np.ndarray, true: np.ndarray) -> float:
    """`angle_err_deg`: mean absolute circular error of the probed angle, in degrees.

    Arguments:
        pred: (n, 5) probed targets; the angle is atan2(pred sin, pred cos).
        true: (n, 5) true targets (their cos and sin are exact, so their atan2 is theta).

    Returns:
        mean over n of |wrap(angle(pred) - angle(true))| in degrees, in [0, 180].
    """
    p, t = np.asarray(pred, dtype=np.float64), np.asarray(true, dtype=np.float64)
    if p.shape != t.shape or p.ndim != 2 or p.shape[0] < 1:
        raise UsageError(f"pred {p.shape} and true {t.shape} must be the same (n, 5), n >= 1")
    err = wrap_angle(probed_angle(p) - probed_angle(t))
    return float(np.degrees(np.mean(np.abs(err))))


def gaussian_circular_moments(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact mean and covariance of the circular targets of a Gaussian state.

    For s ~ N(m, P) with theta's mean mu and variance v, E[cos theta] = exp(-v/2) cos mu,
    E[sin theta] = exp(-v/2) sin mu, the second moments of (cos, sin) follow from
    E[cos 2 theta] = exp(-2v) cos 2 mu (and likewise for sin), and the covariance of a linear
    dimension y with g(theta) is Cov(y, theta) E[g'(theta)] (Stein's lemma). So the
    moment-matched Gaussian of the targets is full rank, never the singular J P J^T.

    Arguments:
        mean: (..., 4) state means; cov: (..., 4, 4) state covariances.

    Returns:
        mean (..., 5) and covariance (..., 5, 5) of (x, x_dot, cos theta, sin theta, theta_dot).
    """
    m = np.asarray(mean, dtype=np.float64)
    p = np.asarray(cov, dtype=np.float64)
    if m.shape[-1] != 4 or p.shape != m.shape + (4,):
        raise UsageError(f"mean (..., 4) and cov (..., 4, 4) expected, got {m.shape}, {p.shape}")
    mu, v = m[..., 2], np.clip(p[..., 2, 2], 0.0, None)
    d1, d2 = np.exp(-0.5 * v), np.exp(-2.0 * v)
    ec, es = d1 * np.cos(mu), d1 * np.sin(mu)
    out_m = np.stack((m[..., 0], m[..., 1], ec, es, m[..., 3]), axis=-1)
    c2, s2 = d2 * np.cos(2 * mu), d2 * np.sin(2 * mu)
    var_c = 0.5 * (1.0 + c2) - ec**2
    var_s = 0.5 * (1.0 - c2) - es**2
    cov_cs = 0.5 * s2 - ec * es
    lin = [0, 1, 3]  # x, x_dot, theta_dot: linear in the state
    out_p = np.zeros(m.shape[:-1] + (5, 5))
    idx = [0, 1, 4]
    for a, ia in zip(lin, idx, strict=True):
        for b, ib in zip(lin, idx, strict=True):
            out_p[..., ia, ib] = p[..., a, b]
        # Cov(y, cos theta) = Cov(y, theta) E[-sin theta]; Cov(y, sin theta) = Cov(y, theta) E[cos]
        out_p[..., ia, 2] = out_p[..., 2, ia] = -p[..., a, 2] * es
        out_p[..., ia, 3] = out_p[..., 3, ia] = p[..., a, 2] * ec
    out_p[..., 2, 2], out_p[..., 3, 3] = var_c, var_s
    out_p[..., 2, 3] = out_p[..., 3, 2] = cov_cs
    return out_m, out_p
