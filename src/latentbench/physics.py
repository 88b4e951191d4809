"""What learned linear dynamics say, read through the harness's probe: CartPole's physics
coefficients against the linearization at upright (the `phys_*` columns), and the linear-system
diagnostics of (A, B) (spectral radius, controllability rank). Pure numpy functions.
"""

from __future__ import annotations

import numpy as np

from latentbench.arrays import check_array
from latentbench.errors import UsageError

__all__ = [
    "PHYSICS_COLUMNS",
    "physics_coefficients",
    "true_physics",
    "physics_error",
    "physics_columns",
    "spectral_radius",
    "controllability_rank",
]


def spectral_radius(a: np.ndarray) -> float:
    """Largest eigenvalue modulus of a square matrix.

    Arguments:
        a: (d, d) transition matrix.

    Returns:
        `max |eig(a)|` as a float.
    """
    m = check_array("a", a, 2)
    if m.shape[0] != m.shape[1] or m.shape[0] < 1:
        raise UsageError(f"a has shape {m.shape}; expected a non-empty square matrix")
    return float(np.max(np.abs(np.linalg.eigvals(m))))


#: (column, state row, source) of the four physics-recovery coefficients: the continuous-time
#: rate of x_dot (row 1) or theta_dot (row 3) per rad of theta (A column 2) or per unit of u (B)
PHYSICS_COLUMNS = (
    ("phys_xacc_theta", 1, "theta"),
    ("phys_thacc_theta", 3, "theta"),
    ("phys_xacc_u", 1, "u"),
    ("phys_thacc_u", 3, "u"),
)


def physics_coefficients(a: np.ndarray, b: np.ndarray, linear: np.ndarray, dt: float) -> dict:
    """A method's latent dynamics (A, B) read in physical units through the probe.

    With the probe's linear part W = `linear`^T (S x d), the one-step physical dynamics are
    A_phys = W A W^+ and B_phys = W B (u = +-1, force +-force_mag newtons), and the four numbers
    that define CartPole near upright are the continuous-time rates A_phys[1, 2] / dt,
    A_phys[3, 2] / dt, B_phys[1] / dt and B_phys[3] / dt (docs/design.md section 8).

    Arguments:
        a: (d, d) and b: (d, 1) the learned one-step dynamics z' = A z + B u.
        linear: (d, S) the probe's linear part (`Probe.linear`), S = 4.
        dt: seconds per step.

    Returns:
        {column: value} for the four `PHYSICS_COLUMNS`.
    """
    m_a, m_b = check_array("a", a, 2), check_array("b", np.asarray(b).reshape(len(a), -1), 2)
    w = check_array("linear", linear, 2).T
    if m_a.shape != (w.shape[1], w.shape[1]) or m_b.shape[0] != w.shape[1]:
        raise UsageError(f"a {m_a.shape}, b {m_b.shape} do not match the probe {w.shape}")
    a_phys = w @ m_a @ np.linalg.pinv(w)
    b_phys = w @ m_b[:, :1]
    out = {}
    for col, row, src in PHYSICS_COLUMNS:
        out[col] = float((a_phys[row, 2] if src == "theta" else b_phys[row, 0]) / dt)
    return out


def true_physics() -> dict:
    """The four coefficients of CartPole-v1 linearized at upright (`physics_coefficients` of
    the true dynamics in state coordinates: d x_dot/dt = -0.717 theta + 9.756 u, d theta_dot/dt
    = 15.78 theta - 14.63 u)."""
    from latentbench.envs.cartpole import PARAMS, linearize_upright

    a, b_force = linearize_upright()
    return physics_coefficients(a, b_force * PARAMS.force_mag, np.eye(4), PARAMS.tau)


def physics_error(learned: dict, true: dict) -> float:
    """`phys_err`: the largest relative error |learned - true| / |true| of the four."""
    return max(abs(learned[c] - true[c]) / abs(true[c]) for c, _, _ in PHYSICS_COLUMNS)


def physics_columns(a: np.ndarray, b: np.ndarray, linear: np.ndarray) -> dict:
    """The harness's physics-recovery columns: the four `physics_coefficients` of (A, B) read
    through the probe's linear part (CartPole-v1's time step) and `phys_err` against
    `true_physics()`."""
    from latentbench.envs.cartpole import PARAMS

    learned = physics_coefficients(a, b, linear, PARAMS.tau)
    return {**learned, "phys_err": physics_error(learned, true_physics())}


def controllability_rank(a: np.ndarray, b: np.ndarray, *, tol: float | None = None) -> int:
    """Numerical rank of the controllability matrix `[B, AB, ..., A^(d-1) B]`.

    Each column of the (d, d*m) controllability matrix is scaled to unit norm (zero columns stay
    zero; rank is unchanged by column scaling, conditioning improves when A is far from norm 1),
    and the rank is the number of singular values above `tol * s_max`. The default relative
    tolerance is `max(d, d*m) * eps`, with eps the machine epsilon of the less precise input
    dtype (float32 inputs, e.g. from a torch model, get float32's eps), as numpy's matrix_rank.

    Arguments:
        a: (d, d) transition matrix.
        b: (d, m) input matrix, or (d,) for one input.
        tol: optional relative tolerance in (0, 1).

    Returns:
        The rank, an int in [0, d]; d means controllable.
    """
    m_a = check_array("a", a, 2)
    b_raw = np.asarray(b) if b is not None else None
    if b_raw is None or b_raw.dtype == object:
        raise UsageError("b is not a numeric array")
    m_b = check_array("b", b_raw[:, None] if b_raw.ndim == 1 else b_raw, 2)
    d = m_a.shape[0]
    if m_a.shape != (d, d) or d < 1:
        raise UsageError(f"a has shape {m_a.shape}; expected a non-empty square matrix")
    if m_b.shape[0] != d or m_b.shape[1] < 1:
        raise UsageError(f"b has shape {m_b.shape}; expected ({d}, m) with m >= 1")
    blocks = [m_b]
    for _ in range(d - 1):
        blocks.append(m_a @ blocks[-1])
    ctrb = np.hstack(blocks)
    if not np.all(np.isfinite(ctrb)):
        raise UsageError("the controllability matrix overflowed (A^k B is not finite)")
    norms = np.linalg.norm(ctrb, axis=0)
    ctrb = ctrb / np.where(norms > 0, norms, 1.0)
    sv = np.linalg.svd(ctrb, compute_uv=False)
    if sv[0] == 0:
        return 0
    if tol is None:
        eps = max(_eps(np.asarray(a)), _eps(b_raw))
        tol = max(ctrb.shape) * eps
    elif not 0.0 < tol < 1.0:
        raise UsageError(f"tol must be in (0, 1), got {tol}")
    return int(np.sum(sv > tol * sv[0]))


def _eps(x: np.ndarray) -> float:
    """Machine epsilon of an array's floating dtype (float64's for integer arrays)."""
    if np.issubdtype(x.dtype, np.floating):
        return float(np.finfo(x.dtype).eps)
    return float(np.finfo(np.float64).eps)


# ---------------------------------------------------------------------------------------- masks
