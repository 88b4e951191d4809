"""Exact inference and EM for linear-Gaussian state-space models (numpy, float64).

The model, for trajectories of T steps with observations y_t (p,) and controls u_t (m,):

    x_0 ~ N(mu0, P0)
    x_t = A x_{t-1} + B u_{t-1} + drift + q_t,   q_t ~ N(0, Q)          (t >= 1)
    y_t = C x_t + c + e_t,                        e_t ~ N(0, diag(R_diag))

u_t is the control applied after observation t (the dataset's convention), so u_{T-1} is unused.
Everything is batched over N trajectories, (N, T, ...) arrays; `lengths` (N,) marks trailing
padding: steps t >= lengths[i] are ignored (no update, no likelihood, no statistics); there the
filtered means repeat the last valid one and the covariances are meaningless. The model is
time-invariant and every trajectory starts from (mu0, P0), so the filter's covariance sequence
is the same for every trajectory and is computed once.

The observation noise is diagonal and the update is written in information form, so a
D-dimensional observation (1024 pixels) never forms a D x D matrix: the filter needs only
J = C^T R^-1 C (d x d), h_t = C^T R^-1 (y_t - c) (d,) and s_t = (y_t - c)^T R^-1 (y_t - c). The
log-likelihood of each step uses the matrix determinant lemma and the Woodbury identity for
S = C P C^T + R:

    log det S = log det R + log det(I + P J)
    e^T S^-1 e = e^T R^-1 e - g^T (P^-1 + J)^-1 g,   e = y - c - C mu,  g = C^T R^-1 e.

The same functions serve a low-dimensional observation (an autoencoder's codes, p = 2).

Public API:
    LGSSMParams(A, B, Q, C, c, R_diag, mu0, P0, drift=None)
    kalman_filter(params, y, u, lengths=None) -> FilterResult(means, covs, log_lik,
        pred_means, pred_covs)
    rts_smoother(params, filtered, lengths=None) -> SmootherResult(means, covs, cross_covs)
    em_statistics(params, y, u, lengths) -> (EMStats, syy, log_lik)  (the E-step)
    em_step(params, y, u, lengths, *, noise="diag", r_floor=0.0) -> (LGSSMParams, log_lik)
    em_fit(params, y, u, lengths, *, iters, noise="diag", r_floor=0.0) -> (LGSSMParams, list)
    log_likelihood(params, y, u, lengths) -> (E,)
    filter_flat(params, y, u, lengths) -> FilterResult  (y as (F, p) frames, padded outputs)
    filter_projected(params, h, s, u, lengths=None) -> FilterResult  (y pre-projected)
    init_params(z, y, u, lengths, *, r_floor=0.0) -> LGSSMParams
    pad(flat, lengths) -> (E, T_max, ...) / unpad(padded, lengths) -> (F, ...)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

__all__ = [
    "LGSSMParams",
    "FilterResult",
    "SmootherResult",
    "kalman_filter",
    "StepFilter",
    "rts_smoother",
    "EMStats",
    "em_statistics",
    "initial_state_m_step",
    "em_step",
    "em_fit",
    "log_likelihood",
    "filter_flat",
    "filter_projected",
    "init_params",
    "observed_runs",
    "with_q_floor",
    "pad",
    "unpad",
]

_LOG2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class LGSSMParams:
    """Parameters of a linear-Gaussian state-space model (float64 arrays).

    Attributes:
        A: (d, d) dynamics matrix.
        B: (d, m) control matrix.
        Q: (d, d) process noise covariance.
        C: (p, d) observation matrix.
        c: (p,) observation offset.
        R_diag: (p,) observation noise variances (diagonal R), all > 0.
        mu0: (d,) initial state mean.
        P0: (d, d) initial state covariance.
        drift: (d,) dynamics offset, or None for zero.
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    C: np.ndarray
    c: np.ndarray
    R_diag: np.ndarray
    mu0: np.ndarray
    P0: np.ndarray
    drift: np.ndarray | None = None

    @property
    def latent_dim(self) -> int:
        return int(self.A.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.C.shape[0])

    def drift_or_zero(self) -> np.ndarray:
        """(d,) the dynamics offset (zeros when None)."""
        return np.zeros(self.latent_dim) if self.drift is None else self.drift

    def validate(self) -> None:
        """Check shapes and positivity of R_diag (ValueError naming the field)."""
        d, p = self.latent_dim, self.obs_dim
        want = {"A": (d, d), "Q": (d, d), "C": (p, d), "c": (p,), "R_diag": (p,)}
        want.update({"mu0": (d,), "P0": (d, d)})
        for name, shape in want.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must be {shape}, got {getattr(self, name).shape}")
        if self.B.ndim != 2 or self.B.shape[0] != d:
            raise ValueError(f"B must be ({d}, m), got {self.B.shape}")
        if self.drift is not None and self.drift.shape != (d,):
            raise ValueError(f"drift must be ({d},), got {self.drift.shape}")
        if not np.all(self.R_diag > 0):
            raise ValueError("R_diag must be positive")


class FilterResult(NamedTuple):
    """Kalman filter output.

    Attributes:
        means: (N, T, d) filtered means E[x_t | y_0:t].
        covs: (N, T, d, d) filtered covariances.
        log_lik: (N,) exact log p(y_0:T-1 | u) in nats (valid steps only).
        pred_means: (N, T, d) one-step predicted means E[x_t | y_0:t-1] (t = 0: mu0).
        pred_covs: (N, T, d, d) predicted covariances (t = 0: P0).
    """

    means: np.ndarray
    covs: np.ndarray
    log_lik: np.ndarray
    pred_means: np.ndarray
    pred_covs: np.ndarray


class SmootherResult(NamedTuple):
    """RTS smoother output.

    Attributes:
        means: (N, T, d) smoothed means E[x_t | y_0:T-1].
        covs: (N, T, d, d) smoothed covariances.
        cross_covs: (N, T, d, d) Cov(x_t, x_{t-1} | y_0:T-1) for t >= 1; entry 0 is zero.
    """

    means: np.ndarray
    covs: np.ndarray
    cross_covs: np.ndarray


def _mask(n: int, t: int, lengths: np.ndarray | None) -> np.ndarray:
    if lengths is None:
        return np.ones((n, t), dtype=bool)
    lengths = np.asarray(lengths)
    if lengths.shape != (n,) or lengths.min(initial=1) < 1 or lengths.max(initial=0) > t:
        raise ValueError(f"lengths must be ({n},) with values in [1, {t}]")
    return np.arange(t)[None, :] < lengths[:, None]


def _sym(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + np.swapaxes(m, -1, -2))


def _project(params: LGSSMParams, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """h = (y - c) R^-1 C (..., d) and s = sum((y - c)^2 / R) (...,) of observations y (..., p)."""
    e = (np.asarray(y, dtype=np.float64) - params.c) / params.R_diag
    h = e @ params.C
    s = np.einsum("...p,...p->...", e * params.R_diag, e)
    return h, s


def kalman_filter(
    params: LGSSMParams,
    y: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray | None = None,
    observed: np.ndarray | None = None,
) -> FilterResult:
    """Exact Kalman filter with the exact log-likelihood.

    Arguments:
        params: the model (observation dim p, latent dim d, control dim m).
        y: (N, T, p) observations.
        u: (N, T, m) controls; u[:, t] drives the step from t to t + 1.
        lengths: (N,) valid steps per trajectory (trailing padding), or None for all T.
        observed: (N, T) bool, False where y_t is missing (no update, no likelihood: the
            posterior is the prediction), or None for every step observed.

    Returns:
        FilterResult (means, covs, log_lik (N,), pred_means, pred_covs), float64.
    """
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 3 or y.shape[2] != params.obs_dim:
        raise ValueError(f"y must be (N, T, {params.obs_dim}), got {y.shape}")
    h, s = _project(params, y)
    return filter_projected(params, h, s, u, lengths, observed)


def filter_projected(
    params: LGSSMParams,
    h: np.ndarray,
    s: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray | None = None,
    observed: np.ndarray | None = None,
) -> FilterResult:
    """`kalman_filter` from projected observations (to stream large p without holding y).

    The model is time-invariant and every trajectory starts from (mu0, P0), so the covariance
    sequence is the same for all of them: it is computed once, (T, d, d), and the returned
    covariances are read-only broadcast views of it. Only the means are per trajectory. With
    missing observations (`observed` not all True) each trajectory has its own covariances
    (`_filter_missing`).

    Arguments:
        h: (N, T, d) C^T R^-1 (y_t - c); s: (N, T) (y_t - c)^T R^-1 (y_t - c); u, lengths,
        observed as in `kalman_filter`.
    """
    params.validate()
    n, t_total, d = h.shape
    u = np.asarray(u, dtype=np.float64)
    if u.shape[:2] != (n, t_total) or u.ndim != 3 or u.shape[2] != params.B.shape[1]:
        raise ValueError(f"u must be ({n}, {t_total}, {params.B.shape[1]}), got {u.shape}")
    mask = _mask(n, t_total, lengths)
    if observed is not None:
        observed = np.asarray(observed, dtype=bool)
        if observed.shape != (n, t_total):
            raise ValueError(f"observed must be ({n}, {t_total}), got {observed.shape}")
        if not observed.all():
            return _filter_missing(params, h, s, u, mask, observed)
    a, b, q = params.A, params.B, params.Q
    drift = params.drift_or_zero()
    jmat = _sym(params.C.T @ (params.C / params.R_diag[:, None]))  # (d, d)
    const = params.obs_dim * _LOG2PI + float(np.log(params.R_diag).sum())
    eye = np.eye(d)
    covs = np.zeros((t_total, d, d))
    pcovs = np.zeros((t_total, d, d))
    logdets = np.zeros(t_total)
    cov = params.P0
    for t in range(t_total):  # the shared covariance sequence
        if t > 0:
            cov = _sym(a @ covs[t - 1] @ a.T + q)
        pcovs[t] = cov
        big = eye + cov @ jmat  # I + P J
        covs[t] = _sym(np.linalg.solve(big, cov))  # (P^-1 + J)^-1
        logdets[t] = np.linalg.slogdet(big)[1]
    means = np.zeros((n, t_total, d))
    pmeans = np.zeros((n, t_total, d))
    log_lik = np.zeros(n)
    mu = np.broadcast_to(params.mu0, (n, d)).copy()
    drive = u @ b.T + drift  # (N, T, d)
    for t in range(t_total):
        if t > 0:
            mu = means[:, t - 1] @ a.T + drive[:, t - 1]
        pmeans[:, t] = mu
        m = mask[:, t]
        ht = h[:, t]
        g = ht - mu @ jmat
        gp = g @ covs[t]
        post_mu = mu + gp
        quad = s[:, t] - 2.0 * (mu * ht).sum(1) + ((mu @ jmat) * mu).sum(1) - (g * gp).sum(1)
        log_lik += np.where(m, -0.5 * (const + logdets[t] + quad), 0.0)
        if t > 0:  # padding keeps the last valid mean
            post_mu = np.where(m[:, None], post_mu, means[:, t - 1])
        means[:, t] = post_mu
    return FilterResult(
        means,
        np.broadcast_to(covs, (n, t_total, d, d)),
        log_lik,
        pmeans,
        np.broadcast_to(pcovs, (n, t_total, d, d)),
    )


def _filter_missing(
    params: LGSSMParams,
    h: np.ndarray,
    s: np.ndarray,
    u: np.ndarray,
    mask: np.ndarray,
    observed: np.ndarray,
) -> FilterResult:
    """`filter_projected` with missing observations: per-trajectory covariances (N, T, d, d).

    A step that is not observed (or is padding) gets no update and no likelihood: its
    posterior is its prediction (padding keeps the last valid posterior instead).
    """
    n, t_total, d = h.shape
    a, q = params.A, params.Q
    jmat = _sym(params.C.T @ (params.C / params.R_diag[:, None]))
    const = params.obs_dim * _LOG2PI + float(np.log(params.R_diag).sum())
    eye = np.eye(d)
    drive = u @ params.B.T + params.drift_or_zero()
    means, pmeans = np.zeros((n, t_total, d)), np.zeros((n, t_total, d))
    covs, pcovs = np.zeros((n, t_total, d, d)), np.zeros((n, t_total, d, d))
    log_lik = np.zeros(n)
    mu = np.broadcast_to(params.mu0, (n, d)).copy()
    cov = np.broadcast_to(params.P0, (n, d, d)).copy()
    for t in range(t_total):
        if t > 0:
            mu = means[:, t - 1] @ a.T + drive[:, t - 1]
            cov = _sym(a @ covs[:, t - 1] @ a.T + q)
        pmeans[:, t], pcovs[:, t] = mu, cov
        big = eye + cov @ jmat  # (N, d, d)
        post_cov = _sym(np.linalg.solve(big, cov))
        ht = h[:, t]
        g = ht - mu @ jmat
        gp = np.einsum("nd,nde->ne", g, post_cov)
        quad = s[:, t] - 2.0 * (mu * ht).sum(1) + ((mu @ jmat) * mu).sum(1) - (g * gp).sum(1)
        upd = mask[:, t] & observed[:, t]
        log_lik += np.where(upd, -0.5 * (const + np.linalg.slogdet(big)[1] + quad), 0.0)
        mu_t = np.where(upd[:, None], mu + gp, mu)
        cov_t = np.where(upd[:, None, None], post_cov, cov)
        if t > 0:  # padding keeps the last valid posterior
            mu_t = np.where(mask[:, t, None], mu_t, means[:, t - 1])
            cov_t = np.where(mask[:, t, None, None], cov_t, covs[:, t - 1])
        means[:, t], covs[:, t] = mu_t, cov_t
    return FilterResult(means, covs, log_lik, pmeans, pcovs)


class StepFilter:
    """The exact Kalman filter one observation at a time, at a constant cost per step.

    The arithmetic of `filter_projected` for a single trajectory (predict, then the
    information-form update), so stepping it through y_0, y_1, ... gives `kalman_filter`'s
    means and covariances up to float64 rounding of the batched products.
    """

    def __init__(self, params: LGSSMParams) -> None:
        params.validate()
        self.params = params
        self._jmat = _sym(params.C.T @ (params.C / params.R_diag[:, None]))
        self._eye = np.eye(params.latent_dim)
        self._drift = params.drift_or_zero()
        self.reset()

    def reset(self) -> None:
        """Forget the trajectory: the next step is step 0, from (mu0, P0)."""
        self.t = 0
        self.mean: np.ndarray = self.params.mu0.copy()
        self.cov: np.ndarray = self.params.P0.copy()

    def step(self, y: np.ndarray, u_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Filter observation y_t (p,) after the control u_{t-1} (m,) (ignored at t = 0).

        Returns:
            the posterior mean (d,) and covariance (d, d) of x_t.
        """
        p = self.params
        mu, cov = self.mean, self.cov
        if self.t > 0:
            if u_prev is None:
                raise ValueError(f"step {self.t} needs the previous control")
            mu = mu @ p.A.T + (np.asarray(u_prev, dtype=np.float64) @ p.B.T + self._drift)
            cov = _sym(p.A @ cov @ p.A.T + p.Q)
        h, _ = _project(p, np.asarray(y, dtype=np.float64)[None])
        post_cov = _sym(np.linalg.solve(self._eye + cov @ self._jmat, cov))
        self.mean = mu + (h[0] - mu @ self._jmat) @ post_cov
        self.cov, self.t = post_cov, self.t + 1
        return self.mean, self.cov


def _gains(params: LGSSMParams, filtered: FilterResult) -> np.ndarray:
    """(T - 1, d, d) smoother gains G_t = P_t|t A^T P_t+1|t^-1 of the shared covariances."""
    pf, pp = filtered.covs[0], filtered.pred_covs[0]
    return np.swapaxes(np.linalg.solve(pp[1:], params.A @ pf[:-1]), -1, -2)


def _smoothed_covs(
    filtered: FilterResult, gains: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed covariances and cross-covariances per distinct length L, (U, T, d, d) each:
    entry [j, t] is for a trajectory of length lengths[j] (valid for t < L)."""
    pf, pp = filtered.covs[0], filtered.pred_covs[0]
    t_total, d = pf.shape[0], pf.shape[1]
    u_n = len(lengths)
    ps = np.broadcast_to(pf, (u_n, t_total, d, d)).copy()
    cross = np.zeros((u_n, t_total, d, d))
    for t in range(t_total - 2, -1, -1):
        g = gains[t]
        sc = _sym(pf[t] + g @ (ps[:, t + 1] - pp[t + 1]) @ g.T)
        nxt = (lengths > t + 1)[:, None, None]
        ps[:, t] = np.where(nxt, sc, pf[t])
        cross[:, t + 1] = np.where(nxt, ps[:, t + 1] @ g.T, 0.0)
    return ps, cross


def _smoothed_means(filtered: FilterResult, gains: np.ndarray, mask: np.ndarray) -> np.ndarray:
    mf, mp = filtered.means, filtered.pred_means
    ms = mf.copy()
    for t in range(mf.shape[1] - 2, -1, -1):
        sm = mf[:, t] + (ms[:, t + 1] - mp[:, t + 1]) @ gains[t].T
        ms[:, t] = np.where(mask[:, t + 1, None], sm, mf[:, t])
    return ms


def _smooth_each(
    params: LGSSMParams, filtered: FilterResult, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RTS smoothing with each trajectory's own covariances (a filter with missing
    observations): smoothed means (N, T, d), covariances and cross-covariances (N, T, d, d)."""
    mf, mp = filtered.means, filtered.pred_means
    pf, pp = np.asarray(filtered.covs), np.asarray(filtered.pred_covs)
    gains = np.swapaxes(np.linalg.solve(pp[:, 1:], params.A @ pf[:, :-1]), -1, -2)
    ms, ps = mf.copy(), pf.copy()
    cross = np.zeros_like(ps)
    for t in range(mf.shape[1] - 2, -1, -1):
        g, nxt = gains[:, t], mask[:, t + 1]
        sm = mf[:, t] + np.einsum("nab,nb->na", g, ms[:, t + 1] - mp[:, t + 1])
        sc = _sym(pf[:, t] + g @ (ps[:, t + 1] - pp[:, t + 1]) @ np.swapaxes(g, -1, -2))
        ms[:, t] = np.where(nxt[:, None], sm, mf[:, t])
        ps[:, t] = np.where(nxt[:, None, None], sc, pf[:, t])
        cross[:, t + 1] = np.where(nxt[:, None, None], ps[:, t + 1] @ np.swapaxes(g, -1, -2), 0.0)
    return ms, ps, cross


def rts_smoother(
    params: LGSSMParams,
    filtered: FilterResult,
    lengths: np.ndarray | None = None,
    observed: np.ndarray | None = None,
) -> SmootherResult:
    """Rauch-Tung-Striebel smoother on a `kalman_filter` result.

    Arguments:
        params: the model the filter ran with.
        filtered: its FilterResult, (N, T, ...).
        lengths: the same lengths given to the filter, or None.
        observed: the same observed mask given to the filter, or None.

    Returns:
        SmootherResult (means (N, T, d), covs (N, T, d, d), cross_covs (N, T, d, d)); with
        every step observed the covariances depend only on each trajectory's length and are
        shared between equal ones.
    """
    n, t_total, _ = filtered.means.shape
    mask = _mask(n, t_total, lengths)
    if observed is not None and not np.asarray(observed, dtype=bool).all():
        return SmootherResult(*_smooth_each(params, filtered, mask))
    lens = mask.sum(1)
    gains = _gains(params, filtered)
    uniq, inv = np.unique(lens, return_inverse=True)
    ps, cross = _smoothed_covs(filtered, gains, uniq)
    return SmootherResult(_smoothed_means(filtered, gains, mask), ps[inv], cross[inv])


def pad(flat: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Frames concatenated episode after episode (F, ...) -> (E, T_max, ...), zero padded."""
    lengths = np.asarray(lengths, dtype=np.int64)
    t_max = int(lengths.max())
    out = np.zeros((len(lengths), t_max) + flat.shape[1:], dtype=flat.dtype)
    out[_mask(len(lengths), t_max, lengths)] = flat
    return out


def unpad(padded: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Inverse of `pad`: (E, T_max, ...) -> (F, ...), valid steps only, episode order."""
    lengths = np.asarray(lengths, dtype=np.int64)
    return padded[_mask(padded.shape[0], padded.shape[1], lengths)]


class EMStats(NamedTuple):
    """Sufficient statistics of one E-step (sums over valid steps)."""

    sxy: np.ndarray  # (d + 1, p) sum E[[x_t; 1]] y_t^T
    sxx: np.ndarray  # (d + 1, d + 1) sum E[[x_t; 1][x_t; 1]^T]
    szz: np.ndarray  # (d + m + 1, d + m + 1) sum over t >= 1 of E[z z^T], z = [x_t-1; u_t-1; 1]
    sxz: np.ndarray  # (d, d + m + 1) sum over t >= 1 of E[x_t z^T]
    sxx_dyn: np.ndarray  # (d, d) sum over t >= 1 of E[x_t x_t^T]
    m0: np.ndarray  # (E, d) smoothed initial means
    p0: np.ndarray  # (E, d, d) smoothed initial covariances
    n_frames: int
    n_pairs: int


def _expectations(
    params: LGSSMParams, filtered: FilterResult, u: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Smoother statistics except those involving y (the caller adds sum E[x] y^T).

    Returns:
        smoothed means (N, T, d), the smoothed covariances at t = 0 (N, d, d), Sxx, Szz, Sxz,
        Sxx_dyn (see EMStats) and the pair mask (N, T - 1).
    """
    n, t_total, d = filtered.means.shape
    mask = _mask(n, t_total, lengths)
    gains = _gains(params, filtered)
    ms = _smoothed_means(filtered, gains, mask)
    uniq, inv, counts = np.unique(lengths, return_inverse=True, return_counts=True)
    ps, cross = _smoothed_covs(filtered, gains, uniq)
    w = mask.astype(np.float64)
    pair = (mask[:, 1:] & mask[:, :-1]).astype(np.float64)  # (N, T - 1)
    valid_u = (np.arange(t_total)[None, :] < uniq[:, None]).astype(np.float64)  # (U, T)
    pair_u = valid_u[:, 1:] * valid_u[:, :-1]
    cov_all = np.einsum("j,jt,jtab->ab", counts, valid_u, ps)
    cov_prev = np.einsum("j,jt,jtab->ab", counts, pair_u, ps[:, :-1])
    cov_next = np.einsum("j,jt,jtab->ab", counts, pair_u, ps[:, 1:])
    cross_sum = np.einsum("j,jt,jtab->ab", counts, pair_u, cross[:, 1:])
    sums = _assemble(ms, u, w, pair, cov_all, cov_prev, cov_next, cross_sum)
    return (ms, ps[inv, 0], *sums, pair)


def _expectations_each(
    params: LGSSMParams,
    filtered: FilterResult,
    u: np.ndarray,
    lengths: np.ndarray,
    seen: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`_expectations` with each trajectory's own covariances (missing observations): Sxx over
    the observed steps (`seen` (N, T)), the dynamics' sums over every valid pair."""
    n, t_total, d = filtered.means.shape
    mask = _mask(n, t_total, lengths)
    ms, ps, cross = _smooth_each(params, filtered, mask)
    w = (mask & seen).astype(np.float64)
    pair = (mask[:, 1:] & mask[:, :-1]).astype(np.float64)
    cov_all = np.einsum("nt,ntab->ab", w, ps)
    cov_prev = np.einsum("nt,ntab->ab", pair, ps[:, :-1])
    cov_next = np.einsum("nt,ntab->ab", pair, ps[:, 1:])
    cross_sum = np.einsum("nt,ntab->ab", pair, cross[:, 1:])
    sums = _assemble(ms, u, w, pair, cov_all, cov_prev, cov_next, cross_sum)
    return (ms, ps[:, 0], *sums, pair)


def _assemble(
    ms: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    pair: np.ndarray,
    cov_all: np.ndarray,
    cov_prev: np.ndarray,
    cov_next: np.ndarray,
    cross_sum: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sxx, Szz, Sxz, Sxx_dyn (see EMStats) from the smoothed means ms (N, T, d), controls u,
    the step weights w (N, T) and pair mask (N, T - 1), and the summed covariances."""
    d = ms.shape[2]
    mp, up, mn = ms[:, :-1], u[:, :-1], ms[:, 1:]
    wm = ms * w[..., None]
    k = u.shape[2]
    sxx = np.zeros((d + 1, d + 1))
    sxx[:d, :d] = cov_all + np.einsum("nta,ntb->ab", wm, ms)
    sxx[:d, d] = sxx[d, :d] = wm.sum((0, 1))
    sxx[d, d] = w.sum()
    pm, pu = mp * pair[..., None], up * pair[..., None]
    szz = np.zeros((d + k + 1, d + k + 1))
    szz[:d, :d] = cov_prev + np.einsum("nta,ntb->ab", pm, mp)
    szz[:d, d : d + k] = np.einsum("nta,ntb->ab", pm, up)
    szz[:d, d + k] = pm.sum((0, 1))
    szz[d : d + k, d : d + k] = np.einsum("nta,ntb->ab", pu, up)
    szz[d : d + k, d + k] = pu.sum((0, 1))
    szz[d + k, d + k] = pair.sum()
    szz = np.triu(szz) + np.triu(szz, 1).T
    pn = mn * pair[..., None]
    sxz = np.zeros((d, d + k + 1))
    sxz[:, :d] = cross_sum + np.einsum("nta,ntb->ab", pn, mp)
    sxz[:, d : d + k] = np.einsum("nta,ntb->ab", pn, up)
    sxz[:, d + k] = pn.sum((0, 1))
    sxx_dyn = cov_next + np.einsum("nta,ntb->ab", pn, mn)
    return sxx, szz, sxz, sxx_dyn


def _m_step(
    params: LGSSMParams,
    st: EMStats,
    syy: np.ndarray,
    *,
    noise: str,
    r_floor: float,
) -> LGSSMParams:
    """Closed-form maximization given the sufficient statistics (syy: (p,) sum of y_t^2)."""
    d = params.latent_dim
    # observation model: [C c] = Sxy^T Sxx^-1, then R from the residual
    ctil = np.linalg.solve(st.sxx, st.sxy).T  # (p, d + 1)
    r = (syy - np.einsum("pk,kp->p", ctil, st.sxy)) / st.n_frames
    if noise == "isotropic":
        r = np.full_like(r, r.mean())
    r = np.maximum(r, r_floor) if r_floor > 0 else np.maximum(r, 1e-300)
    # dynamics: [A B drift] = Sxz Szz^-1, Q from the residual
    w = np.linalg.solve(st.szz, st.sxz.T).T  # (d, d + m + 1)
    k = params.B.shape[1]
    q = _sym((st.sxx_dyn - w @ st.sxz.T) / max(st.n_pairs, 1))
    mu0, p0 = initial_state_m_step(st)
    return _unstack(w, ctil, d, k, q=q, r=r, mu0=mu0, p0=p0)


def initial_state_m_step(st: EMStats) -> tuple[np.ndarray, np.ndarray]:
    """The M-step of the initial state: (mu0 (d,), P0 (d, d)) from the smoothed starts."""
    mu0 = st.m0.mean(0)
    dev = st.m0 - mu0
    return mu0, _sym((st.p0 + dev[:, :, None] * dev[:, None, :]).mean(0))


def _filter_flat(
    params: LGSSMParams,
    y: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    chunk: int,
    observed: np.ndarray | None = None,
) -> tuple[FilterResult, np.ndarray, np.ndarray]:
    """Filter frames concatenated episode after episode; also returns padded u and lengths.
    `observed` (F,) bool, or None: as `kalman_filter`'s, per frame."""
    lengths = np.asarray(lengths, dtype=np.int64)
    n_frames = int(y.shape[0])
    if lengths.ndim != 1 or int(lengths.sum()) != n_frames or lengths.min(initial=1) < 1:
        raise ValueError(f"lengths must be positive and sum to the {n_frames} frames")
    h = np.zeros((n_frames, params.latent_dim))
    s = np.zeros(n_frames)
    for a in range(0, n_frames, chunk):
        h[a : a + chunk], s[a : a + chunk] = _project(params, y[a : a + chunk])
    u_pad = pad(np.asarray(u, dtype=np.float64).reshape(n_frames, -1), lengths)
    seen = None  # all observed: the shared covariance sequence, as without a mask
    if observed is not None and not np.asarray(observed, dtype=bool).all():
        seen = pad(np.asarray(observed, dtype=bool), lengths)
    filt = filter_projected(params, pad(h, lengths), pad(s, lengths), u_pad, lengths, seen)
    return filt, u_pad, lengths


def with_q_floor(params: LGSSMParams, floor: float) -> LGSSMParams:
    """`params` with the process noise's eigenvalues raised to at least `floor` (same
    eigenvectors); unchanged where `floor` is 0."""
    if floor <= 0:
        return params
    w, v = np.linalg.eigh(0.5 * (params.Q + params.Q.T))
    q = (v * np.maximum(w, floor)) @ v.T
    return replace(params, Q=0.5 * (q + q.T))


def observed_runs(lengths: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The observed frames cut into runs of consecutive frames inside episodes: what a
    least-squares start of a dynamics model may difference (no pair spans a missing frame).

    Arguments:
        lengths: (E,) episode lengths; observed: (F,) bool over the frames of those episodes.

    Returns:
        (F_o,) int64 indices of the observed frames in order, and (R,) the lengths of their
        runs (summing to F_o).
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    seen = np.asarray(observed, dtype=bool)
    idx = np.flatnonzero(seen)
    start = np.zeros(len(seen), dtype=bool)
    start[np.cumsum(lengths)[:-1]] = True  # episode starts (the first is 0)
    start[0] = True
    new_run = start[idx] | np.concatenate(([True], np.diff(idx) > 1))
    bounds = np.flatnonzero(new_run)
    return idx, np.diff(np.concatenate((bounds, [len(idx)])))


def filter_flat(
    params: LGSSMParams,
    y: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    chunk: int = 4096,
    observed: np.ndarray | None = None,
) -> FilterResult:
    """`kalman_filter` on frames concatenated episode after episode (the `SplitData` layout).

    Arguments:
        y: (F, p) observations (any float dtype, touched in chunks of rows); u: (F, m)
            controls; lengths: (E,) episode lengths summing to F; observed: (F,) bool, or None
            (as `kalman_filter`'s, per frame).

    Returns:
        FilterResult padded to (E, max(lengths), ...); `unpad(result.means, lengths)` gives the
        (F, d) filtered means in frame order.
    """
    return _filter_flat(params, y, u, lengths, chunk, observed)[0]


def log_likelihood(
    params: LGSSMParams,
    y: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    chunk: int = 4096,
    observed: np.ndarray | None = None,
) -> np.ndarray:
    """(E,) exact log p(y | u) of each episode (of its observed frames); arguments as in
    em_step."""
    return _filter_flat(params, y, u, lengths, chunk, observed)[0].log_lik


def em_statistics(
    params: LGSSMParams,
    y: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    *,
    chunk: int = 4096,
    observed: np.ndarray | None = None,
) -> tuple[EMStats, np.ndarray, np.ndarray]:
    """The E-step: Kalman filter and RTS smoother, summed into sufficient statistics.

    Arguments:
        params: current model. y: (F, p) observations (frames concatenated episode after
            episode, touched in chunks of rows); u: (F, m) controls; lengths: (E,) episodes.
        observed: (F,) bool, False where y_t is missing, or None: the observation model's
            statistics (sxy, sxx, syy, n_frames) are over the observed frames, the dynamics'
            over every pair of consecutive steps (the state exists where the frame is missing).

    Returns:
        the statistics (`EMStats`), syy (p,) the sum of y_t^2 per dim, and the log-likelihood
        (E,) of each episode under `params`.
    """
    missing = observed is not None and not np.asarray(observed, dtype=bool).all()
    filt, u_pad, lengths = _filter_flat(params, y, u, lengths, chunk, observed)
    n_frames = int(y.shape[0])
    if missing:
        seen = np.asarray(observed, dtype=bool)
        ms, p0s, sxx, szz, sxz, sxx_dyn, pair = _expectations_each(
            params, filt, u_pad, lengths, pad(seen, lengths)
        )
    else:
        seen = np.ones(n_frames, dtype=bool)
        ms, p0s, sxx, szz, sxz, sxx_dyn, pair = _expectations(params, filt, u_pad, lengths)
    ex = np.concatenate((unpad(ms, lengths), np.ones((n_frames, 1))), 1)  # (F, d + 1)
    ex *= seen[:, None]
    sxy = np.zeros((params.latent_dim + 1, params.obs_dim))
    syy = np.zeros(params.obs_dim)
    for a in range(0, n_frames, chunk):
        yc = np.asarray(y[a : a + chunk], dtype=np.float64) * seen[a : a + chunk, None]
        sxy += ex[a : a + chunk].T @ yc
        syy += (yc * yc).sum(0)
    n_seen = int(seen.sum())
    st = EMStats(sxy, sxx, szz, sxz, sxx_dyn, ms[:, 0], p0s, n_seen, int(pair.sum()))
    return st, syy, filt.log_lik


def em_step(
    params: LGSSMParams,
    y: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    *,
    noise: str = "diag",
    r_floor: float = 0.0,
    chunk: int = 4096,
    observed: np.ndarray | None = None,
) -> tuple[LGSSMParams, np.ndarray]:
    """One EM iteration (Kalman filter + RTS smoother, then the closed-form M-step).

    Observations are frames concatenated episode after episode (the `SplitData` layout), so a
    large p (pixels) is only ever touched in chunks of rows: y (F, p) may be float32.

    Arguments:
        params: current model.
        y: (F, p) observations; u: (F, m) controls (u_t after frame t); lengths: (E,) episode
            lengths summing to F.
        noise: "diag" (one variance per observation dim) or "isotropic" (one shared variance).
        r_floor: lower bound on the noise variances (0: none).
        chunk: rows of y processed at a time.
        observed: (F,) bool, False where y_t is missing (see `em_statistics`), or None.

    Returns:
        the updated parameters (drift always estimated) and the log-likelihood (E,) of the data
        under the INPUT parameters (EM never decreases it from one call to the next).
    """
    if noise not in ("diag", "isotropic"):
        raise ValueError(f"noise must be 'diag' or 'isotropic', got {noise!r}")
    st, syy, log_lik = em_statistics(params, y, u, lengths, chunk=chunk, observed=observed)
    return _m_step(params, st, syy, noise=noise, r_floor=r_floor), log_lik


def em_fit(
    params: LGSSMParams,
    y: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    *,
    iters: int,
    noise: str = "diag",
    r_floor: float = 0.0,
    observed: np.ndarray | None = None,
) -> tuple[LGSSMParams, list[float]]:
    """`iters` EM iterations from `params` (arguments as in `em_step`).

    Returns:
        the final parameters and the total log-likelihood (nats) before each iteration and
        under the final parameters: iters + 1 values, non-decreasing up to rounding.
    """
    history: list[float] = []
    for _ in range(iters):
        params, ll = em_step(params, y, u, lengths, noise=noise, r_floor=r_floor, observed=observed)
        history.append(float(ll.sum()))
    history.append(float(log_likelihood(params, y, u, lengths, observed=observed).sum()))
    return params, history


def init_params(
    z: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    *,
    r_floor: float = 0.0,
    chunk: int = 4096,
) -> LGSSMParams:
    """A starting model from given latent codes by least squares (the usual EM start).

    C, c: least squares of y on [z, 1]; R_diag: residual variance per dim; A, B, drift: least
    squares of z_t on [z_t-1, u_t-1, 1] over pairs inside episodes; Q: their residual
    covariance; mu0, P0: mean and covariance of the codes at episode starts.

    Arguments:
        z: (F, d) codes; y: (F, p) observations; u: (F, m) controls; lengths: (E,) episodes.
    """
    z = np.asarray(z, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64).reshape(z.shape[0], -1)
    lengths = np.asarray(lengths, dtype=np.int64)
    n_frames, d = z.shape
    zt = np.concatenate((z, np.ones((n_frames, 1))), 1)
    sxx = zt.T @ zt
    sxy = np.zeros((d + 1, y.shape[1]))
    syy = np.zeros(y.shape[1])
    for a in range(0, n_frames, chunk):
        yc = np.asarray(y[a : a + chunk], dtype=np.float64)
        sxy += zt[a : a + chunk].T @ yc
        syy += (yc * yc).sum(0)
    ctil = np.linalg.lstsq(sxx, sxy, rcond=None)[0].T
    r = np.maximum((syy - np.einsum("pk,kp->p", ctil, sxy)) / n_frames, max(r_floor, 1e-300))
    starts = np.cumsum(lengths) - lengths
    last = np.cumsum(lengths) - 1
    valid = np.ones(n_frames, dtype=bool)
    valid[last] = False
    valid = valid[:-1]
    reg = np.concatenate((z[:-1], u[:-1], np.ones((n_frames - 1, 1))), 1)[valid]
    tgt = z[1:][valid]
    w = np.linalg.lstsq(reg, tgt, rcond=None)[0].T  # (d, d + m + 1)
    res = tgt - reg @ w.T
    q = _sym(res.T @ res / max(len(res), 1)) + 1e-9 * np.eye(d)
    z0 = z[starts]
    mu0 = z0.mean(0)
    p0 = _sym(np.atleast_2d(np.cov(z0.T, bias=True))) + 1e-9 * np.eye(d)
    k = u.shape[1]
    return _unstack(w, ctil, d, k, q=q, r=r, mu0=mu0, p0=p0)


def _unstack(
    w: np.ndarray,
    ctil: np.ndarray,
    d: int,
    k: int,
    *,
    q: np.ndarray,
    r: np.ndarray,
    mu0: np.ndarray,
    p0: np.ndarray,
) -> LGSSMParams:
    """Parameters from the stacked regressions: w (d, d + k + 1) = [A B drift] of the
    dynamics and ctil (p, d + 1) = [C c] of the observations."""
    return LGSSMParams(
        A=w[:, :d].copy(),
        B=w[:, d : d + k].copy(),
        Q=q,
        C=ctil[:, :d].copy(),
        c=ctil[:, d].copy(),
        R_diag=r,
        mu0=mu0,
        P0=p0,
        drift=w[:, d + k].copy(),
    )
