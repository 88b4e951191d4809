"""Whether a probed posterior's uncertainty can be trusted: consistency and proper scores.

A run's posterior over the probe targets is a Gaussian (mean, covariance pushed through the
affine probe) or a weighted particle cloud (the particles pushed through it). The probe's own
residual on the train split is NOT added to that posterior, for every method alike: the columns
judge the method's uncertainty about its latent as the probe reads it (docs/design.md 5).

- NEES (Bar-Shalom, Li & Kirubarajan 2001, ch. 5.4): e^T C^-1 e of the error e = true - mean,
  per step; chi-square with S degrees of freedom when the posterior is calibrated and Gaussian.
  `anees` is its mean over steps divided by S (1 when calibrated), `nees_in95` the fraction of
  steps inside the central 95% chi-square(S) interval (0.95), `nees_<name>` the mean of
  e_s^2 / C_ss per target (1). A particle cloud is moment-matched first (as `state_nll` is);
  covariance eigenvalues are floored at `VAR_FLOOR`, as `state_nll`'s are. `anees_lo95` and
  `anees_hi95` are the 95% band of `anees` for independent steps, chi-square(N S) / (N S);
  steps of one segment are correlated, so the band is a lower bound on the spread to expect.
- Coverage per target at 50% and 90% (`cov50_<name>`, `cov90_<name>`; `cov50` pooled,
  `coverage90` is the pooled 90%), from Gaussian marginals or weighted particle quantiles.
- Reliability: the pooled coverage of the central interval at nominal 0.1 ... 0.9
  (`rel10` ... `rel90`); a calibrated posterior lies on the diagonal (`plots.reliability`).
- CRPS per target (`crps_<name>`, in the target's units, lower is better; Gneiting & Raftery
  2007): the closed form of the Gaussian marginal, or the weighted ensemble's, both from the
  `scoringrules` package (its `crps_normal` and `crps_ensemble` with member weights, the
  quantile-decomposition estimator, numpy backend).
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from latentbench.errors import UsageError
from latentbench.metrics import (
    CHUNK_ELEMENTS,
    gaussian_inputs,
    normalized_weights,
    particles_moments,
    weighted_quantiles,
)

__all__ = [
    "RELIABILITY_LEVELS",
    "VAR_FLOOR",
    "calibration_gaussian",
    "calibration_particles",
    "nees",
]

VAR_FLOOR = 1e-6  #: floor on each covariance eigenvalue (squared target units), as state_nll's
RELIABILITY_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
_COVERAGE_LEVELS = (0.5, 0.9)


def nees(mean: np.ndarray, cov: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Normalized estimation error squared per step: (n,) e^T C^-1 e, e = true - mean.

    Arguments:
        mean: (n, S). cov: (n, S, S), eigenvalues floored at `VAR_FLOOR`. true: (n, S).
    """
    m, c, t = gaussian_inputs(mean, cov, true)
    eigval, eigvec = np.linalg.eigh(c)
    proj = np.einsum("nij,ni->nj", eigvec, t - m)
    return np.asarray(np.sum(proj**2 / np.maximum(eigval, VAR_FLOOR), axis=1))


def _consistency(
    mean: np.ndarray, cov: np.ndarray, true: np.ndarray, names: tuple[str, ...]
) -> dict[str, float]:
    """The NEES columns of a Gaussian posterior (mean (n, S), cov (n, S, S))."""
    n, s = true.shape
    eps = nees(mean, cov, true)
    lo, hi = stats.chi2.ppf([0.025, 0.975], s)
    band = stats.chi2.ppf([0.025, 0.975], n * s) / (n * s)
    var = np.maximum(np.diagonal(cov, axis1=1, axis2=2), VAR_FLOOR)
    per_dim = np.mean((true - mean) ** 2 / var, axis=0)
    out = {
        "anees": float(np.mean(eps) / s),
        "anees_lo95": float(band[0]),
        "anees_hi95": float(band[1]),
        "nees_in95": float(np.mean((eps >= lo) & (eps <= hi))),
    }
    out.update({f"nees_{name}": float(v) for name, v in zip(names, per_dim, strict=True)})
    return out


def _coverage_columns(inside: dict[float, np.ndarray], names: tuple[str, ...]) -> dict[str, float]:
    """Coverage columns from the (n, S) inside-the-interval masks at each level."""
    out: dict[str, float] = {}
    for level in _COVERAGE_LEVELS:
        pct = round(100 * level)
        dims = inside[level].mean(axis=0)
        out.update({f"cov{pct}_{name}": float(v) for name, v in zip(names, dims, strict=True)})
    out["cov50"] = float(inside[0.5].mean())
    for level in RELIABILITY_LEVELS:
        out[f"rel{round(100 * level)}"] = float(inside[level].mean())
    return out


def _levels() -> tuple[float, ...]:
    return tuple(sorted(set(RELIABILITY_LEVELS) | set(_COVERAGE_LEVELS)))


def _check_names(true: np.ndarray, names: tuple[str, ...]) -> None:
    if true.ndim != 2 or true.shape[1] != len(names):
        raise UsageError(f"true has shape {true.shape}; expected (n, {len(names)}) for {names}")


def calibration_gaussian(
    mean: np.ndarray, cov: np.ndarray, true: np.ndarray, names: tuple[str, ...]
) -> dict[str, float]:
    """Every calibration column of a Gaussian posterior.

    Arguments:
        mean: (n, S) posterior means of the targets. cov: (n, S, S) their covariances.
        true: (n, S) the true targets. names: the S target names (column suffixes).
    """
    import scoringrules as sr

    m, c, t = gaussian_inputs(mean, cov, true)
    _check_names(t, names)
    sd = np.sqrt(np.maximum(np.diagonal(c, axis1=1, axis2=2), 0.0))
    dist = np.abs(t - m)
    inside = {lv: dist <= stats.norm.ppf(0.5 + 0.5 * lv) * sd for lv in _levels()}
    # the CRPS of a point mass is |error|; a floor on sigma keeps the closed form defined
    crps = np.mean(sr.crps_normal(t, m, np.maximum(sd, np.sqrt(VAR_FLOOR)), backend="numpy"), 0)
    out = _consistency(m, c, t, names) | _coverage_columns(inside, names)
    out.update({f"crps_{name}": float(v) for name, v in zip(names, crps, strict=True)})
    return out


def calibration_particles(
    particles: np.ndarray, log_weights: np.ndarray, true: np.ndarray, names: tuple[str, ...]
) -> dict[str, float]:
    """Every calibration column of a weighted particle posterior.

    Arguments:
        particles: (n, M, S) particles of the targets. log_weights: (n, M).
        true: (n, S) the true targets. names: the S target names.
    """
    import scoringrules as sr

    p, w = normalized_weights(particles, log_weights)
    t = np.asarray(true, dtype=np.float64)
    _check_names(t, names)
    n, m_count, s = p.shape
    if t.shape != (n, s):
        raise UsageError(f"true has shape {t.shape}; expected {(n, s)}")
    levels = _levels()
    probs = tuple(q for lv in levels for q in (0.5 - 0.5 * lv, 0.5 + 0.5 * lv))
    inside = {lv: np.zeros((n, s), dtype=bool) for lv in levels}
    crps = np.zeros((n, s))
    chunk = max(1, CHUNK_ELEMENTS // (m_count * s))
    for start in range(0, n, chunk):
        sl = slice(start, start + chunk)
        values = np.swapaxes(p[sl], 1, 2)  # (k, S, M)
        qs = weighted_quantiles(values, w[sl], probs)
        for i, lv in enumerate(levels):
            inside[lv][sl] = (t[sl] >= qs[2 * i]) & (t[sl] <= qs[2 * i + 1])
        ens_w = np.broadcast_to(w[sl][:, None, :], values.shape)
        crps[sl] = sr.crps_ensemble(t[sl], values, ens_w=ens_w, backend="numpy")
    mean, cov = particles_moments(p, log_weights)
    out = _consistency(mean, cov, t, names) | _coverage_columns(inside, names)
    out.update({f"crps_{name}": float(v) for name, v in zip(names, crps.mean(0), strict=True)})
    return out
