"""The second-order sparse (SINDy) model of the codes as a linear-Gaussian state-space model, and
its fit by EM with sequentially thresholded least squares (STLSQ) as the M-step of Xi.

The state is s_t = [z_t, z'_t] (d = 2p): z_t the position in code units and z'_t its rate in
code units per second. The model integrates by explicit Euler, as CartPole-v1 does:

    z_{t+1}  = z_t  + dt z'_t                         + q^z_t
    z'_{t+1} = z'_t + dt Theta(z_t, z'_t, u_t) Xi     + q^v_t,     q ~ N(0, diag(q))
    a_t      = z_t  + e_t,                                          e ~ N(0, diag(r))

with a_t the autoencoder's code, u_t the control applied after frame t, and the library
Theta = [1, z_0 .. z_{p-1}, z'_0 .. z'_{p-1}, u] (L = 2p + 2 columns; Xi is (L, p), column j
the right side of (z_j)''). The library is linear in the state, so the Kalman filter and RTS
smoother are exact, and with diagonal noise the M-step is exact too: row p + j of the dynamics
depends only on Xi[:, j], and its maximizer is the least-squares regression of the smoothed
(z'_{t+1, j} - z'_{t, j}) / dt on Theta under the smoothed second moments. STLSQ removes the
coefficients below the threshold and solves again on the rest (Brunton et al. 2016); with a
fixed mask, every EM iteration raises the likelihood of the codes.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from latentbench import kalman
from latentbench.errors import UsageError
from latentbench.methods.ae_kf.ssm import fit_code_ssm, observed_runs

__all__ = [
    "term_names",
    "format_equations",
    "to_lgssm",
    "smoothed_codes",
    "init_sparse_ssm",
    "sparse_m_step",
    "fit_sparse_ssm",
    "SparseFit",
    "EM_STARTS",
]

EM_STARTS = ("smooth", "raw")  #: the EM starts `fit_sparse_ssm` knows (`init_sparse_ssm`)

_Q_FLOOR = 1e-10  # process noise variances stay positive (the Kalman filter needs it)


def term_names(p: int) -> list[str]:
    """The L = 2p + 2 library columns: ["1", "z0", .., "z0'", .., "u"]."""
    return ["1", *(f"z{i}" for i in range(p)), *(f"z{i}'" for i in range(p)), "u"]


def format_equations(xi: np.ndarray, precision: int = 3) -> list[str]:
    """One line per code: "(z0)'' = -0.500 z0 + 2.000 u" (zero coefficients left out).

    Arguments:
        xi: (L, p) coefficients, rows in `term_names(p)` order.
    """
    names = term_names(xi.shape[1])
    out = []
    for j in range(xi.shape[1]):
        terms = [
            f"{c:.{precision}f} {n}"
            for c, n in zip(xi[:, j], names, strict=True)
            if np.round(c, precision) != 0
        ]
        out.append(f"(z{j})'' = " + (" + ".join(terms) if terms else f"{0:.{precision}f}"))
    return out


def _theta_index(d: int) -> np.ndarray:
    """(L,) where each library column sits in the EM regressor [s (d); u; 1]."""
    return np.array([d + 1, *range(d), d])


def _dynamics(xi: np.ndarray, dt: float) -> np.ndarray:
    """W = [A B drift] (d, d + 2) in the EM regressor's order [s; u; 1]."""
    p = xi.shape[1]
    d = 2 * p
    w = np.zeros((d, d + 2))
    w[:d, :d] = np.eye(d)
    w[:p, p:d] = dt * np.eye(p)
    w[p:, _theta_index(d)] += dt * xi.T
    return w


def to_lgssm(
    xi: np.ndarray,
    q: np.ndarray,
    r: np.ndarray,
    mu0: np.ndarray,
    p0: np.ndarray,
    dt: float,
) -> kalman.LGSSMParams:
    """The state-space model of the module docstring.

    Arguments:
        xi: (L, p) coefficients; q: (2p,) process noise variances; r: (p,) code noise
            variances; mu0 (2p,), p0 (2p, 2p): the state at an episode's first frame.
        dt: seconds per step.
    """
    p = xi.shape[1]
    d = 2 * p
    w = _dynamics(xi, dt)
    return kalman.LGSSMParams(
        A=w[:, :d],
        B=w[:, d : d + 1],
        Q=np.diag(np.maximum(q, _Q_FLOOR)),
        C=np.eye(p, d),
        c=np.zeros(p),
        R_diag=np.asarray(r, dtype=np.float64),
        mu0=np.asarray(mu0, dtype=np.float64),
        P0=np.asarray(p0, dtype=np.float64),
        drift=w[:, d + 1].copy(),
    )


def _masked_lstsq(gram: np.ndarray, rhs: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """argmin over x with x[~keep] = 0 of x^T gram x - 2 rhs^T x (a tiny ridge for safety)."""
    x = np.zeros(len(rhs))
    if keep.any():
        g = gram[np.ix_(keep, keep)]
        ridge = 1e-10 * np.trace(g) / len(g)
        x[keep] = np.linalg.solve(g + ridge * np.eye(len(g)), rhs[keep])
    return x


def _stlsq(
    gram: np.ndarray, rhs: np.ndarray, keep: np.ndarray, threshold: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Least squares on `keep`, then (threshold not None) drop |x| < threshold and solve again
    until no coefficient falls below it. Returns (x, keep)."""
    keep = keep.copy()
    x = _masked_lstsq(gram, rhs, keep)
    while threshold is not None:
        small = keep & (np.abs(x) < threshold)
        if not small.any():
            break
        keep &= ~small
        x = _masked_lstsq(gram, rhs, keep)
    return x, keep


def sparse_m_step(
    st: kalman.EMStats,
    syy: np.ndarray,
    mask: np.ndarray,
    dt: float,
    *,
    r_floor: float,
    threshold: float | None,
) -> tuple[kalman.LGSSMParams, np.ndarray, np.ndarray]:
    """Maximize the expected log-likelihood over Xi (within `mask`, then STLSQ), q, r, mu0, P0.

    Arguments:
        st, syy: the E-step's statistics (`kalman.em_statistics`) under the current model.
        mask: (L, p) bool, the active terms. dt: seconds per step.
        r_floor: lower bound of the code noise variances. threshold: STLSQ's, or None (mask kept).

    Returns:
        (params, xi (L, p), mask (L, p)).
    """
    p = mask.shape[1]
    d = 2 * p
    idx = _theta_index(d)
    gram = st.szz[np.ix_(idx, idx)]
    xi = np.zeros(mask.shape)
    new_mask = np.zeros_like(mask)
    for j in range(p):
        rhs = (st.sxz[p + j, idx] - st.szz[p + j, idx]) / dt  # sum E[theta (z'_next - z') / dt]
        xi[:, j], new_mask[:, j] = _stlsq(gram, rhs, mask[:, j], threshold)
    w = _dynamics(xi, dt)
    n = max(st.n_pairs, 1)
    res = np.diag(st.sxx_dyn) - 2 * np.einsum("ik,ik->i", w, st.sxz)
    res = res + np.einsum("ik,kl,il->i", w, st.szz, w)
    q = np.maximum(res / n, _Q_FLOOR)
    r = (syy - 2 * np.diag(st.sxy[:p, :p]) + np.diag(st.sxx[:p, :p])) / st.n_frames
    r = np.maximum(r, max(r_floor, 1e-300))
    mu0, p0 = kalman.initial_state_m_step(st)
    p0 = p0 + 1e-9 * np.eye(d)
    return to_lgssm(xi, q, r, mu0, p0, dt), xi, new_mask


def smoothed_codes(
    codes: list[np.ndarray],
    controls: list[np.ndarray],
    *,
    em_iters: int,
    r_floor: float,
    observed: list[np.ndarray] | None = None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """The codes as the RTS smoother of a dense linear-Gaussian model of them sees them.

    The model is ae-kf's (`fit_code_ssm`: second-order least squares, then `em_iters` EM
    iterations), with no sparsity and no structure imposed; only its smoothed codes
    C E[x_t | all codes] + c and its code noise are used, as SINDy's start. A missing frame
    (`observed` per episode (T_e,) bool, or None) gets the smoother's code from its neighbours.

    Returns:
        (per episode (T_e, p) smoothed codes, (p,) the dense model's code noise variances).
    """
    dense, _ = fit_code_ssm(codes, controls, em_iters=em_iters, r_floor=r_floor, observed=observed)
    lengths = np.array([len(a) for a in codes])
    y = kalman.pad(np.concatenate(codes), lengths)
    u = kalman.pad(np.concatenate(controls).astype(np.float64), lengths)
    seen = None if observed is None else kalman.pad(np.concatenate(observed), lengths)
    filt = kalman.kalman_filter(dense, y, u, lengths, observed=seen)
    sm = kalman.rts_smoother(dense, filt, lengths, observed=seen)
    flat = kalman.unpad(sm.means, lengths) @ dense.C.T + dense.c
    return np.split(flat, np.cumsum(lengths)[:-1]), dense.R_diag


def init_sparse_ssm(
    codes: list[np.ndarray],
    controls: list[np.ndarray],
    dt: float,
    *,
    r_floor: float,
    smooth_iters: int = 0,
    observed: list[np.ndarray] | None = None,
) -> tuple[kalman.LGSSMParams, np.ndarray]:
    """A least-squares start from finite differences: z'_t = (a_{t+1} - a_t) / dt, Xi by least
    squares of (z'_{t+1} - z'_t) / dt on Theta(a_t, z'_t, u_t) (all terms).

    On raw codes (`smooth_iters` 0) the code noise starts at a sixth of the second differences'
    residual variance (that of white noise is 6 times its own). Raw differences share noise: the
    e_{t+1} in z'_t = (a_{t+1} - a_t) / dt enters z'_{t+1} - z'_t with the opposite sign, which
    biases the z' coefficients towards strong damping. With `smooth_iters` > 0 the differences
    are taken of `smoothed_codes` (a dense model's RTS smoother, that many EM iterations), and
    the code noise starts at that model's.

    Arguments:
        codes: per episode (T_e, p) standardized codes; controls: per episode (T_e, 1).
        observed: per episode (T_e,) bool, False where the frame is missing, or None: the
            smoothed codes fill the gaps; raw differences are taken inside runs of observed
            frames only.

    Returns:
        (params, xi (L, p)).

    Raises:
        UsageError: too few steps with a second difference to fit Xi.
    """
    p = codes[0].shape[1]
    if smooth_iters > 0:
        codes, r_dense = smoothed_codes(
            codes, controls, em_iters=smooth_iters, r_floor=r_floor, observed=observed
        )
    else:
        r_dense = None
        codes, controls = observed_runs(codes, controls, observed)
    n_rows = sum(max(len(a) - 2, 0) for a in codes)
    n_terms = 2 * p + 2
    if n_rows < 4 * n_terms:
        raise UsageError(
            f"sindy-ae: the train split has {n_rows} steps with a second difference of the "
            f"codes; the model needs at least {4 * n_terms} (more or longer episodes)"
        )
    feats, targets, starts = [], [], []
    for a, u in zip(codes, controls, strict=True):
        if len(a) < 3:
            continue
        v = np.diff(a, axis=0) / dt  # (T - 1, p): z'_t for t < T - 1
        n = len(v) - 1
        feats.append(np.concatenate([np.ones((n, 1)), a[:n], v[:n], u[:n]], 1))
        targets.append((v[1:] - v[:-1]) / dt)
        starts.append(np.concatenate([a[0], v[0]]))
    f, y = np.concatenate(feats), np.concatenate(targets)
    xi = np.linalg.lstsq(f, y, rcond=None)[0]  # (L, p)
    res = y - f @ xi
    r = r_dense if r_dense is not None else res.var(0) * dt**2 / 6.0
    r = np.maximum(r, r_floor)
    q = np.concatenate([0.1 * r, 0.1 * res.var(0) * dt**2])  # per-step variances
    s0 = np.stack(starts)
    p0 = np.atleast_2d(np.cov(s0.T, bias=True)) + 1e-6 * np.eye(2 * p)
    return to_lgssm(xi, q, r, s0.mean(0), p0, dt), xi


class SparseFit(NamedTuple):
    """`fit_sparse_ssm`'s result: the winning start's fit and every start's final score.

    Attributes:
        params: the state-space model. xi: (L, p) coefficients. mask: (L, p) bool active terms.
        history: the codes' total log-likelihood (nats) under the winner's start and after every
            EM iteration (em_iters + 1 values; non-decreasing while the mask stays the same).
        final: start -> its final total log-likelihood (the winner's is the highest).
    """

    params: kalman.LGSSMParams
    xi: np.ndarray
    mask: np.ndarray
    history: list[float]
    final: dict[str, float]

    @property
    def start(self) -> str:
        """The winner's start."""
        return max(self.final, key=self.final.__getitem__)


def fit_sparse_ssm(
    codes: list[np.ndarray],
    controls: list[np.ndarray],
    dt: float,
    *,
    em_iters: int,
    threshold: float,
    threshold_start: int,
    r_floor: float,
    starts: tuple[str, ...] = ("smooth",),
    observed: list[np.ndarray] | None = None,
) -> SparseFit:
    """EM of the sparse model from each start in `starts`; the fit whose codes' log-likelihood
    is highest wins (unsupervised: only the codes are used).

    A start is "smooth" (`init_sparse_ssm` on `smoothed_codes` with `em_iters` dense EM
    iterations) or "raw" (on the raw codes). From each, `em_iters` EM iterations of the sparse
    model follow; from iteration `threshold_start` on, each M-step thresholds Xi (STLSQ).

    Arguments:
        codes: per episode (T_e, p) standardized codes; controls: per episode (T_e, 1).
        observed: per episode (T_e,) bool, False where the frame is missing (its code gets no
            update and no likelihood), or None.

    Raises:
        UsageError: an unknown or no start.
    """
    if not starts or any(a not in EM_STARTS for a in starts):
        raise UsageError(f"sindy-ae: EM starts must be among {list(EM_STARTS)}, got {list(starts)}")
    y = np.concatenate(codes)
    u = np.concatenate(controls).astype(np.float64)
    lengths = np.array([len(a) for a in codes])
    seen = None if observed is None else np.concatenate(observed).astype(bool)
    best: SparseFit | None = None
    final: dict[str, float] = {}
    for start in starts:
        smooth_iters = em_iters if start == "smooth" else 0
        params, xi = init_sparse_ssm(
            codes, controls, dt, r_floor=r_floor, smooth_iters=smooth_iters, observed=observed
        )
        mask = np.ones(xi.shape, dtype=bool)
        history = []
        for it in range(em_iters):
            st, syy, ll = kalman.em_statistics(params, y, u, lengths, observed=seen)
            history.append(float(ll.sum()))
            params, xi, mask = sparse_m_step(
                st,
                syy,
                mask,
                dt,
                r_floor=r_floor,
                threshold=threshold if it >= threshold_start else None,
            )
        history.append(float(kalman.log_likelihood(params, y, u, lengths, observed=seen).sum()))
        final[start] = history[-1]
        if best is None or history[-1] > best.history[-1]:
            best = SparseFit(params, xi, mask, history, final)
    assert best is not None
    return best
