"""ae-kf's linear-Gaussian state-space model of the codes, for every method that builds on
an ae-kf autoencoder (ae-kf itself, SINDy-AE's dense start, NFPF's staged start).

The state is x_t = [a_t, a_t - a_{t-1}] (a_t the code, p numbers; d = 2p):

    x_t = A x_{t-1} + B u_{t-1} + drift + q_t,    a_t = C x_t + c + e_t,

started by least squares (`init_code_ssm`), then EM with Kalman smoothing (`fit_code_ssm`).
`KFTerms` and `code_nll` score windows of codes under a fixed model (joint fine-tuning), and
`window_prior` is the latent's spread over the train frames (a window's prior).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from latentbench import kalman
from latentbench.errors import UsageError

__all__ = [
    "init_code_ssm",
    "fit_code_ssm",
    "observed_runs",
    "KFTerms",
    "code_nll",
    "window_prior",
]


def observed_runs(
    codes: list[np.ndarray], controls: list[np.ndarray], observed: list[np.ndarray] | None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The codes and controls cut into runs of consecutive observed frames (a missing frame's
    code carries nothing, so no difference may span it); unchanged where `observed` is None.

    Arguments:
        codes: per episode (T_e, p); controls: per episode (T_e, 1); observed: per episode
            (T_e,) bool, or None.
    """
    if observed is None:
        return codes, controls
    lengths = np.array([len(a) for a in codes])
    idx, runs = kalman.observed_runs(lengths, np.concatenate(observed))
    cut = np.cumsum(runs)[:-1]
    return np.split(np.concatenate(codes)[idx], cut), np.split(np.concatenate(controls)[idx], cut)


def _flat_observed(observed: list[np.ndarray] | None) -> np.ndarray | None:
    """(F,) bool of per-episode masks, or None."""
    return None if observed is None else np.concatenate(observed).astype(bool)


def init_code_ssm(
    codes: list[np.ndarray], controls: list[np.ndarray], *, r_floor: float
) -> kalman.LGSSMParams:
    """Second-order least-squares start of the state-space model of the codes.

    The state is x_t = [a_t, a_t - a_{t-1}]: on each episode without its first frame,
    `kalman.init_params` regresses x_t on [x_{t-1}, u_{t-1}, 1] (so the code rows and the
    velocity rows of A, B share the same acceleration model) and a_t on [x_t, 1] (C = [I 0],
    c = 0, exactly). The code noise, which that regression cannot see, starts at a sixth of the
    velocity residual variance (the variance of a second difference of white noise is 6 times
    its own), floored at `r_floor`.

    Arguments:
        codes: per episode (T_e, p) codes; controls: per episode (T_e, 1) controls.
        r_floor: lower bound of the code noise variances.

    Raises:
        UsageError: too few pairs of consecutive velocities to fit the model.
    """
    z, y, u, lengths = [], [], [], []
    for a, ctl in zip(codes, controls, strict=True):
        if len(a) < 3:
            continue
        z.append(np.concatenate([a[1:], a[1:] - a[:-1]], 1))
        y.append(a[1:])
        u.append(ctl[1:])
        lengths.append(len(a) - 1)
    p = codes[0].shape[1] if codes else 0
    n_pairs = sum(n - 1 for n in lengths)
    if n_pairs < 4 * (2 * p + 2):
        raise UsageError(
            f"ae-kf: the train split has {n_pairs} steps of code velocity; the state-space model "
            f"needs at least {4 * (2 * p + 2)} (more or longer episodes)"
        )
    params = kalman.init_params(
        np.concatenate(z), np.concatenate(y), np.concatenate(u), np.array(lengths), r_floor=r_floor
    )
    r = np.maximum(np.diag(params.Q)[p:] / 6.0, r_floor)
    return kalman.LGSSMParams(
        A=params.A,
        B=params.B,
        Q=params.Q + 1e-6 * np.eye(2 * p),
        C=params.C,
        c=params.c,
        R_diag=r,
        mu0=params.mu0,
        P0=params.P0,
        drift=params.drift,
    )


def fit_code_ssm(
    codes: list[np.ndarray],
    controls: list[np.ndarray],
    *,
    em_iters: int,
    r_floor: float,
    observed: list[np.ndarray] | None = None,
) -> tuple[kalman.LGSSMParams, list[float]]:
    """The state-space model of the codes: `init_code_ssm` (on the runs of observed frames),
    then `em_iters` EM iterations (on the full episodes, a missing frame's code unused).

    Arguments:
        codes, controls: per episode (T_e, p) and (T_e, 1). observed: per episode (T_e,) bool,
            False where the frame is missing, or None (every frame observed).

    Returns:
        the parameters and the total log-likelihood of the observed codes (nats) under the
        start and after each EM iteration (em_iters + 1 values, non-decreasing up to rounding).
    """
    params = init_code_ssm(*observed_runs(codes, controls, observed), r_floor=r_floor)
    y = np.concatenate(codes)
    u = np.concatenate(controls).astype(np.float64)
    lengths = np.array([len(a) for a in codes])
    params, history = kalman.em_fit(
        params, y, u, lengths, iters=em_iters, r_floor=r_floor, observed=_flat_observed(observed)
    )
    return params, history


class KFTerms:
    """The fixed model of the codes that joint fine-tuning scores windows with (float64 tensors).

    Arguments:
        params: the model. prior_mean (d,), prior_cov (d, d): the distribution of the latent at
            a window's first frame (the spread of the filtered latent over the train frames).
    """

    def __init__(
        self, params: kalman.LGSSMParams, prior_mean: np.ndarray, prior_cov: np.ndarray
    ) -> None:
        def t(a: np.ndarray) -> Tensor:
            return torch.from_numpy(np.asarray(a, dtype=np.float64))

        self.a, self.b, self.q, self.cmat = t(params.A), t(params.B), t(params.Q), t(params.C)
        self.c, self.r, self.drift = t(params.c), t(params.R_diag), t(params.drift_or_zero())
        self.mean, self.cov = t(prior_mean), t(prior_cov)

    def to(self, device: torch.device) -> KFTerms:
        for k, v in vars(self).items():
            setattr(self, k, v.to(device))
        return self


def code_nll(
    kf: KFTerms, codes: Tensor, u: Tensor, skip: int = 2, seen: Tensor | None = None
) -> Tensor:
    """Negative Kalman log-likelihood of windows of codes per code value, steps >= `skip`.

    Arguments:
        kf: the fixed model. codes: (B, K, p) codes; u: (B, K, 1) controls (u_t after frame t).
        skip: first steps whose likelihood is left out (the window's prior is broad).
        seen: (B, K) bool, False where the frame is missing (its code gets no update and no
            likelihood), or None (every frame observed).

    Returns:
        a scalar (float64), differentiable with respect to the codes: the mean over the
        observed code values at steps >= skip.
    """
    y, u = codes.double(), u.double()
    n, k, p = y.shape
    mu = kf.mean.expand(n, -1)
    cov = kf.cov.expand(n, -1, -1) if seen is not None else kf.cov
    total = y.new_zeros(())
    count = n * max(k - skip, 1) if seen is None else max(int(seen[:, skip:].sum()), 1)
    for t in range(k):
        if t > 0:
            mu = mu @ kf.a.T + u[:, t - 1] @ kf.b.T + kf.drift
            cov = kf.a @ cov @ kf.a.T + kf.q
        s = kf.cmat @ cov @ kf.cmat.T + torch.diag(kf.r)
        chol = torch.linalg.cholesky(0.5 * (s + s.mT))
        e = y[:, t] - mu @ kf.cmat.T - kf.c  # (B, p)
        w = torch.cholesky_solve(e[..., None], chol)[..., 0]  # S^-1 e
        on = None if seen is None else seen[:, t].to(y.dtype)  # (B,)
        if t >= skip:
            logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
            term = 0.5 * ((e * w).sum(1) + logdet + p * math.log(2 * math.pi))
            total = total + (term.sum() if on is None else (term * on).sum())
        gain = cov @ kf.cmat.T  # P C^T; the update is mu + P C^T S^-1 e
        if on is None:
            mu = mu + w @ gain.T
            cov = cov - gain @ torch.cholesky_solve(gain.T, chol)
        else:  # a missing frame: the posterior is the prediction
            mu = mu + on[:, None] * (w[:, None, :] @ gain.mT)[:, 0]
            cov = cov - on[:, None, None] * (gain @ torch.cholesky_solve(gain.mT, chol))
    return total / (count * p)


def window_prior(
    params: kalman.LGSSMParams,
    codes: list[np.ndarray],
    controls: list[np.ndarray],
    observed: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the filtered latent over all train frames (a window's prior);
    `observed` as in `fit_code_ssm`."""
    lengths = np.array([len(a) for a in codes])
    y = kalman.pad(np.concatenate(codes), lengths)
    u = kalman.pad(np.concatenate(controls), lengths)
    flat = _flat_observed(observed)
    seen = None if flat is None else kalman.pad(flat, lengths)
    res = kalman.kalman_filter(params, y, u, lengths, observed=seen)
    means = kalman.unpad(res.means, lengths)
    covs = kalman.unpad(np.ascontiguousarray(res.covs), lengths)
    return means.mean(0), np.cov(means.T, bias=True) + covs.mean(0)
