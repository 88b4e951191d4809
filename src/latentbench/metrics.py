"""Scoring functions used by the harness (docs/design.md section 5); estimators never call them.

Every function is pure: numpy arrays in, numpy arrays or floats out, float64 inside. Bad input
(wrong shapes, NaN or inf where a finite number is needed, impossible options) raises
`latentbench.errors.UsageError` with a one-line message that names the argument.

Conventions:
- S is the number of state dimensions (4 for CartPole, in the order of `STATE_NAMES`); d is an
  estimator's own latent dimension; n is the number of scored (sample, step) pairs after the
  burn-in is removed; M is the number of particles.
- Variances used for normalization are population variances (ddof 0) of the true states passed in.
- `r2_per_dim`, `nrmse` and `kstep_rmse` return NaN for a state dimension whose true values are
  constant (R^2 and the normalized error are undefined there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from latentbench.arrays import check_array
from latentbench.envs.cartpole import STATE_NAMES
from latentbench.errors import UsageError

__all__ = [
    "STATE_NAMES",
    "Probe",
    "fit_probe",
    "r2_per_dim",
    "rmse_per_dim",
    "nrmse",
    "state_nll_gaussian",
    "particles_moments",
    "state_nll_particles",
    "coverage_gaussian",
    "coverage_particles",
    "gaussian_inputs",
    "normalized_weights",
    "weighted_quantiles",
    "CHUNK_ELEMENTS",
    "bits_per_dim",
    "kstep_rmse",
    "burn_in_mask",
]

_LOG_2PI = math.log(2.0 * math.pi)
_LOG_256 = math.log(256.0)
# Elements of one (chunk, S, M) block in coverage_particles: bounds its temporary memory (~32 MB).
CHUNK_ELEMENTS = 1 << 22


# ----------------------------------------------------------------------------- validation helpers


def _same_shape(pred: object, true: object) -> tuple[np.ndarray, np.ndarray]:
    """Validate a (n, S) prediction against (n, S) true values; n >= 1."""
    p = check_array("pred", pred, 2)
    t = check_array("true", true, 2)
    if p.shape != t.shape:
        raise UsageError(f"pred has shape {p.shape} but true has shape {t.shape}")
    if t.shape[0] < 1:
        raise UsageError("true has no samples (n = 0)")
    return p, t


def _int(name: str, value: object, minimum: int) -> int:
    """Return `value` as an int >= minimum (bools and non-integers rejected)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise UsageError(f"{name} must be an integer, got {value!r}")
    if int(value) < minimum:
        raise UsageError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _level(level: float) -> float:
    """Validate a central-interval probability strictly between 0 and 1."""
    if not 0.0 < float(level) < 1.0:
        raise UsageError(f"level must be strictly between 0 and 1, got {level}")
    return float(level)


def gaussian_inputs(
    mean: object, cov: object, true: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate mean (n, S), cov (n, S, S) and true (n, S); return them symmetrized, float64."""
    m, t = _same_shape(mean, true)
    c = check_array("cov", cov, 3)
    n, s = t.shape
    if c.shape != (n, s, s):
        raise UsageError(f"cov has shape {c.shape}; expected {(n, s, s)}")
    asym = np.max(np.abs(c - np.swapaxes(c, 1, 2)), initial=0.0)
    if asym > 1e-6 * max(1.0, float(np.max(np.abs(c), initial=0.0))):
        raise UsageError(f"cov is not symmetric (largest |C - C^T| = {asym:.3g})")
    return m, 0.5 * (c + np.swapaxes(c, 1, 2)), t


def normalized_weights(particles: object, log_weights: object) -> tuple[np.ndarray, np.ndarray]:
    """Validate particles (n, M, S) and log weights (n, M); return particles and weights (n, M).

    Log weights need not be normalized; -inf (zero weight) is allowed, but each sample needs at
    least one finite log weight, and NaN or +inf is rejected.
    """
    p = check_array("particles", particles, 3)
    lw = check_array("log_weights", log_weights, 2, finite=False)
    if lw.shape != p.shape[:2]:
        raise UsageError(f"log_weights has shape {lw.shape}; expected {p.shape[:2]}")
    if p.shape[0] < 1 or p.shape[1] < 1:
        raise UsageError(f"particles has shape {p.shape}; need at least one sample and particle")
    if np.any(np.isnan(lw)) or np.any(lw == np.inf):
        raise UsageError("log_weights contains NaN or +inf")
    top = np.max(lw, axis=1, keepdims=True)
    if not np.all(np.isfinite(top)):
        raise UsageError("log_weights has a sample whose particles all have weight zero (-inf)")
    w = np.exp(lw - top)
    return p, w / np.sum(w, axis=1, keepdims=True)


def _normalized_mse(p: np.ndarray, t: np.ndarray, var: np.ndarray | None) -> float:
    """sqrt(mean_d MSE_d / Var_d) for validated (n, S) arrays; Var_d from `t` unless given."""
    v = np.var(t, axis=0) if var is None else var
    mse = np.mean((p - t) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(v > 0, mse / np.where(v > 0, v, 1.0), np.nan)
    return float(np.sqrt(np.mean(ratio)))


# ---------------------------------------------------------------------------------------- probe


@dataclass(frozen=True)
class Probe:
    """An affine map from an estimator's latent posterior mean to the true state.

    Attributes:
        weight: (d + 1, S) float64; rows 0..d-1 are the linear part, the last row is the bias,
            so `state = z @ weight[:-1] + weight[-1]`.
    """

    weight: np.ndarray

    def __post_init__(self) -> None:
        w = np.asarray(self.weight, dtype=np.float64)
        if w.ndim != 2 or w.shape[0] < 2 or w.shape[1] < 1:
            raise UsageError(f"Probe weight has shape {w.shape}; expected (d + 1, S), d >= 1")
        if not np.all(np.isfinite(w)):
            raise UsageError("Probe weight contains NaN or inf")
        w = w.copy()
        w.flags.writeable = False
        object.__setattr__(self, "weight", w)

    @property
    def linear(self) -> np.ndarray:
        """The linear part L, shape (d, S); a latent covariance C maps to L^T C L."""
        return self.weight[:-1]

    @property
    def bias(self) -> np.ndarray:
        """The bias row, shape (S,)."""
        return self.weight[-1]

    def apply(self, z: np.ndarray) -> np.ndarray:
        """Map latents to states.

        Arguments:
            z: (..., d) latent points (posterior means or particles).

        Returns:
            (..., S) float64 states `z @ linear + bias`.
        """
        arr = np.asarray(z, dtype=np.float64)
        if arr.ndim < 1 or arr.shape[-1] != self.linear.shape[0]:
            raise UsageError(
                f"probe input has shape {arr.shape}; last axis must be d = {self.linear.shape[0]}"
            )
        return arr @ self.linear + self.bias

    def push_covariance(self, cov: np.ndarray) -> np.ndarray:
        """Map latent covariances to state covariances.

        Arguments:
            cov: (..., d, d) latent covariances.

        Returns:
            (..., S, S) float64 state covariances `L^T cov L`.
        """
        arr = np.asarray(cov, dtype=np.float64)
        d = self.linear.shape[0]
        if arr.ndim < 2 or arr.shape[-2:] != (d, d):
            raise UsageError(f"covariance has shape {arr.shape}; last two axes must be ({d}, {d})")
        return np.swapaxes(self.linear, 0, 1) @ arr @ self.linear


def fit_probe(z: np.ndarray, states: np.ndarray, *, ridge: float = 1e-6) -> Probe:
    """Fit the affine probe by ridge least squares on the train split (docs/design.md section 5).

    The latents are standardized internally (each column to mean 0, population standard deviation
    1; a constant column is only centred), the penalty is `ridge * n * ||W_std||^2` on the
    standardized linear part (so `ridge` is relative to each feature's unit variance and does not
    depend on n), the bias is not penalized, and the equivalent map on raw `z` is returned. With
    one feature the standardized slope is shrunk by exactly 1 / (1 + ridge). `ridge=0` gives
    ordinary least squares (minimum-norm when z is rank deficient).

    Arguments:
        z: (n, d) posterior means on the train split (burn-in steps already removed).
        states: (n, S) true states at the same steps.
        ridge: non-negative relative ridge strength.

    Returns:
        The fitted `Probe`, weight (d + 1, S).
    """
    x = check_array("z", z, 2)
    y = check_array("states", states, 2)
    n, d = x.shape
    if y.shape[0] != n:
        raise UsageError(f"z has {n} rows but states has {y.shape[0]}")
    if d < 1 or y.shape[1] < 1:
        raise UsageError(f"z {x.shape} and states {y.shape} need at least one column each")
    if n < d + 2:
        raise UsageError(f"fit_probe needs n >= d + 2 samples, got n = {n} for d = {d}")
    if not (math.isfinite(ridge) and ridge >= 0.0):
        raise UsageError(f"ridge must be finite and >= 0, got {ridge}")
    mu, y_mean = x.mean(axis=0), y.mean(axis=0)
    sigma = x.std(axis=0)
    sigma = np.where(sigma > 0, sigma, 1.0)
    xs, yc = (x - mu) / sigma, y - y_mean
    if ridge > 0:
        xs = np.vstack([xs, math.sqrt(ridge * n) * np.eye(d)])
        yc = np.vstack([yc, np.zeros((d, y.shape[1]))])
    w_std = np.linalg.lstsq(xs, yc, rcond=None)[0]
    w_raw = w_std / sigma[:, None]
    return Probe(np.vstack([w_raw, y_mean - mu @ w_raw]))


# ------------------------------------------------------------------------------ point accuracy


def r2_per_dim(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Coefficient of determination per state dimension.

    Arguments:
        pred: (n, S) predicted states.
        true: (n, S) true states.

    Returns:
        (S,) `1 - SSE_d / SST_d` with SST about the mean of `true`; NaN where SST_d = 0.
    """
    p, t = _same_shape(pred, true)
    sse = np.sum((p - t) ** 2, axis=0)
    sst = np.sum((t - t.mean(axis=0)) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sst > 0, 1.0 - sse / np.where(sst > 0, sst, 1.0), np.nan)


def rmse_per_dim(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Root mean squared error per state dimension, in the state's own units.

    Arguments:
        pred: (n, S) predicted states.
        true: (n, S) true states.

    Returns:
        (S,) `sqrt(mean_n (pred - true)^2)`.
    """
    p, t = _same_shape(pred, true)
    return np.sqrt(np.mean((p - t) ** 2, axis=0))


def nrmse(pred: np.ndarray, true: np.ndarray) -> float:
    """Normalized RMSE over all dimensions: `sqrt(mean_d MSE_d / Var_d)`, dimensionless.

    Var_d is the population variance of `true` (the scored split). Equals
    `sqrt(mean_d (1 - R^2_d))`; NaN if any dimension of `true` is constant.

    Arguments:
        pred: (n, S) predicted states.
        true: (n, S) true states.

    Returns:
        The normalized RMSE as a float (0 is perfect, 1 is as good as predicting the mean).
    """
    p, t = _same_shape(pred, true)
    return _normalized_mse(p, t, None)


def kstep_rmse(pred: np.ndarray, true: np.ndarray, *, var: np.ndarray | None = None) -> float:
    """Normalized k-step open-loop prediction error (the `pred_rmse_k*` columns).

    Same definition as `nrmse` (dimensionless, so dimensions in different units are comparable):
    `sqrt(mean_d MSE_d / Var_d)`. By default Var_d is the population variance of `true`, the
    states at t + k; pass `var` (for example the variance of the test split's scored states) to
    use one normalizer for every k.

    Arguments:
        pred: (n, S) states predicted k steps ahead, already mapped through the probe.
        true: (n, S) true states at t + k.
        var: optional (S,) positive reference variances.

    Returns:
        The normalized RMSE as a float.
    """
    p, t = _same_shape(pred, true)
    v = None
    if var is not None:
        v = check_array("var", var, 1)
        if v.shape != (t.shape[1],) or np.any(v <= 0):
            raise UsageError(f"var must be {t.shape[1]} positive numbers, got shape {v.shape}")
    return _normalized_mse(p, t, v)


# --------------------------------------------------------------------------- probabilistic scores


def state_nll_gaussian(
    mean: np.ndarray, cov: np.ndarray, true: np.ndarray, *, var_floor: float = 1e-6
) -> float:
    """Mean Gaussian negative log-likelihood of the true states, in nats per sample.

    The covariance is symmetrized and its eigenvalues are floored at `var_floor` (in squared
    state units), i.e. replaced by `max(lambda, var_floor)`; eigenvalues above the floor are
    unchanged. This keeps point-mass or collapsed posteriors finite while penalizing them.

    Arguments:
        mean: (n, S) predictive means.
        cov: (n, S, S) predictive covariances (positive semi-definite up to rounding).
        true: (n, S) true states.
        var_floor: positive floor on each covariance eigenvalue.

    Returns:
        `mean_n [0.5 (S log 2 pi + log det C_n + r_n^T C_n^-1 r_n)]` with r_n = true_n - mean_n,
        summed over the S dimensions (not divided by S).
    """
    m, c, t = gaussian_inputs(mean, cov, true)
    if not (math.isfinite(var_floor) and var_floor > 0.0):
        raise UsageError(f"var_floor must be finite and > 0, got {var_floor}")
    eigval, eigvec = np.linalg.eigh(c)
    eigval = np.maximum(eigval, var_floor)
    proj = np.einsum("nij,ni->nj", eigvec, t - m)
    quad = np.sum(proj**2 / eigval, axis=1)
    per_sample = 0.5 * (t.shape[1] * _LOG_2PI + np.sum(np.log(eigval), axis=1) + quad)
    return float(np.mean(per_sample))


def particles_moments(
    particles: np.ndarray, log_weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean and covariance of each sample's particle cloud.

    Arguments:
        particles: (n, M, S) particles (already mapped through the probe).
        log_weights: (n, M) log weights, normalized or not; -inf means weight zero.

    Returns:
        mean (n, S) `sum_m w_m x_m` and covariance (n, S, S) `sum_m w_m (x_m - mean)(x_m - mean)^T`
        (the weighted maximum-likelihood moments, no small-sample correction).
    """
    p, w = normalized_weights(particles, log_weights)
    mean = np.einsum("nm,nms->ns", w, p)
    centred = p - mean[:, None, :]
    cov = np.einsum("nm,nmi,nmj->nij", w, centred, centred)
    return mean, 0.5 * (cov + np.swapaxes(cov, 1, 2))


def state_nll_particles(
    particles: np.ndarray,
    log_weights: np.ndarray,
    true: np.ndarray,
    *,
    var_floor: float = 1e-6,
) -> float:
    """Gaussian NLL of the true states after moment-matching each particle cloud.

    Arguments:
        particles: (n, M, S) particles in state space.
        log_weights: (n, M) log weights.
        true: (n, S) true states.
        var_floor: eigenvalue floor, as in `state_nll_gaussian`.

    Returns:
        `state_nll_gaussian(*particles_moments(particles, log_weights), true)` in nats per sample.
    """
    mean, cov = particles_moments(particles, log_weights)
    return state_nll_gaussian(mean, cov, true, var_floor=var_floor)


def coverage_gaussian(
    mean: np.ndarray, cov: np.ndarray, true: np.ndarray, *, level: float = 0.9
) -> float:
    """Fraction of (sample, dimension) pairs whose true value lies in the central interval.

    The interval of dimension s is `mean_s +- q * sqrt(C_ss)` with q the standard normal
    quantile at (1 + level) / 2, closed at both ends (a zero variance covers only an exact hit).
    Only the marginal variances are used; no floor is applied.

    Arguments:
        mean: (n, S) predictive means.
        cov: (n, S, S) predictive covariances.
        true: (n, S) true states.
        level: central probability of the interval, in (0, 1).

    Returns:
        The covered fraction in [0, 1] (a calibrated predictive gives about `level`).
    """
    m, c, t = gaussian_inputs(mean, cov, true)
    lv = _level(level)
    var = np.diagonal(c, axis1=1, axis2=2)
    scale = np.maximum(1.0, np.max(np.abs(var), axis=1, keepdims=True))
    if np.any(var < -1e-9 * scale):
        raise UsageError("cov has a negative variance on its diagonal")
    half = NormalDist().inv_cdf(0.5 + 0.5 * lv) * np.sqrt(np.maximum(var, 0.0))
    return float(np.mean(np.abs(t - m) <= half))


def weighted_quantiles(
    values: np.ndarray, weights: np.ndarray, probs: tuple[float, ...]
) -> list[np.ndarray]:
    """Inverse weighted empirical CDF, `Q(p) = min{x : F(x) >= p}`, along the last axis.

    Arguments:
        values: (k, S, M) particle values.
        weights: (k, M) normalized weights.
        probs: probabilities in (0, 1).

    Returns:
        A list with one (k, S) array per probability.
    """
    order = np.argsort(values, axis=-1, kind="stable")
    sorted_values = np.take_along_axis(values, order, axis=-1)
    w = np.broadcast_to(weights[:, None, :], values.shape)
    cum = np.cumsum(np.take_along_axis(w, order, axis=-1), axis=-1)
    out = []
    for prob in probs:
        idx = np.argmax(cum >= prob - 1e-12, axis=-1)
        out.append(np.take_along_axis(sorted_values, idx[..., None], axis=-1)[..., 0])
    return out


def coverage_particles(
    particles: np.ndarray, log_weights: np.ndarray, true: np.ndarray, *, level: float = 0.9
) -> float:
    """Fraction of (sample, dimension) pairs inside the particles' central weighted interval.

    For each sample and dimension the interval is `[Q((1 - level) / 2), Q((1 + level) / 2)]`,
    closed, where Q is the inverse of the weighted empirical CDF of that marginal:
    `Q(p) = min{x_m : sum of weights of particles <= x_m >= p}` (numpy's "inverted_cdf").

    Arguments:
        particles: (n, M, S) particles in state space.
        log_weights: (n, M) log weights.
        true: (n, S) true states.
        level: central probability of the interval, in (0, 1).

    Returns:
        The covered fraction in [0, 1].
    """
    p, w = normalized_weights(particles, log_weights)
    t = check_array("true", true, 2)
    n, m_count, s = p.shape
    if t.shape != (n, s):
        raise UsageError(f"true has shape {t.shape}; expected {(n, s)}")
    lv = _level(level)
    probs = (0.5 - 0.5 * lv, 0.5 + 0.5 * lv)
    chunk = max(1, CHUNK_ELEMENTS // (m_count * s))
    inside = 0
    for start in range(0, n, chunk):
        sl = slice(start, start + chunk)
        lo, hi = weighted_quantiles(np.swapaxes(p[sl], 1, 2), w[sl], probs)
        inside += int(np.sum((t[sl] >= lo) & (t[sl] <= hi)))
    return inside / (n * s)


# ---------------------------------------------------------------------------------------- images


def bits_per_dim(
    log_evidence: np.ndarray | None,
    *,
    n_steps: int,
    n_dims: int,
    frames_seen: np.ndarray | None = None,
) -> float:
    """Bits per image dimension of 8-bit images from a dequantized density (docs/design.md 5).

    `log_evidence` is log p(y_1:T) in nats of the density on [0, 1]^(T*D) of uniformly
    dequantized images (integer / 256 plus uniform noise, or the method's equivalent). Rescaling
    to [0, 256)^(T*D) subtracts T*D*log 256, so
    `bpd = -(mean_N log_evidence - T*D*log 256) / (T*D*ln 2)`,
    i.e. `8 - mean_N log_evidence / (T*D*ln 2)`.
    A uniform density on [0, 1] (log evidence 0) scores exactly 8.

    Arguments:
        log_evidence: (N,) per-trajectory log evidence in nats, or None for a method without a
            density (returns NaN).
        n_steps: T, the number of frames each evidence covers.
        n_dims: D = C * H * W, dimensions per frame.
        frames_seen: (N,) the frames each evidence covers where some are missing (the
            evidence of the observed frames alone), or None for n_steps each; the bits are
            then per observed dimension, sum_N log_evidence over sum_N frames_seen * D.

    Returns:
        Bits per dimension as a float; NaN when `log_evidence` is None.
    """
    t_steps = _int("n_steps", n_steps, 1)
    dims = _int("n_dims", n_dims, 1)
    if log_evidence is None:
        return float("nan")
    le = check_array("log_evidence", log_evidence, 1)
    if le.shape[0] < 1:
        raise UsageError("log_evidence is empty")
    if frames_seen is not None:
        seen = np.asarray(frames_seen, dtype=np.float64)
        if seen.shape != le.shape or seen.sum() < 1:
            raise UsageError(f"frames_seen must be ({le.shape[0]},) with some frame seen")
        total = float(seen.sum()) * dims
        return float(-(np.sum(le) - total * _LOG_256) / (total * math.log(2.0)))
    total = t_steps * dims
    return float(-(np.mean(le) - total * _LOG_256) / (total * math.log(2.0)))


# -------------------------------------------------------------------------------------- dynamics


def burn_in_mask(n_traj: int, n_steps: int, burn_in: int) -> np.ndarray:
    """Mask of the steps that are fitted and scored (docs/design.md section 5).

    Arguments:
        n_traj: N, number of trajectories (>= 0).
        n_steps: T, steps per trajectory (>= 1).
        burn_in: steps left out at the start of each trajectory, 0 <= burn_in < T.

    Returns:
        (N, T) bool, False for steps t < burn_in and True for the rest.
    """
    n = _int("n_traj", n_traj, 0)
    t_steps = _int("n_steps", n_steps, 1)
    k = _int("burn_in", burn_in, 0)
    if k >= t_steps:
        raise UsageError(f"burn_in = {k} leaves no step to score in trajectories of {t_steps}")
    mask = np.ones((n, t_steps), dtype=bool)
    mask[:, :k] = False
    return mask
