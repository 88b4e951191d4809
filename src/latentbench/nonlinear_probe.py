"""A nonlinear probe beside the affine one: does a curved latent hold the state?

An affine probe reads a latent that holds the state along a curve as a failure of the method
(Botev et al. 2021 gate their metric on a nonlinear probe; DVBF regresses cos and sin of the
angle). This probe is the affine probe (`metrics.fit_probe`) plus a ridge regression of its
residual on every monomial of degree 2 and 3 of the standardized latents (scikit-learn's
`PolynomialFeatures`, standardized again; the ridge solved through one SVD per fold for every
strength). It is fitted exactly where the affine probe is (the
train segments' filtered means after burn-in); the ridge strength is chosen among `ALPHAS` by
cross-validation over those segments (`FOLDS` folds of whole segments, so that neighbouring
steps of one segment never sit on both sides; R^2 averaged over the targets), the largest
strength being nearly the affine probe itself, so the nonlinear terms enter only where they
predict held-out segments better. It is then refitted on all of them and applied unchanged to
the test split, with each standardized latent clipped to its train range first (a cubic grows
without bound outside the data it was fitted on). The headline keeps the affine R^2; this one
is the `r2nl_<target>` columns.
"""

from __future__ import annotations

import numpy as np

from latentbench.arrays import check_array
from latentbench.errors import UsageError
from latentbench.metrics import Probe, fit_probe

__all__ = ["ALPHAS", "DEGREE", "FOLDS", "Monomials", "NonlinearProbe", "fit_nonlinear_probe"]

DEGREE = 3
FOLDS = 5
ALPHAS = (*(float(a) for a in np.logspace(-3, 3, 7)), 1e8)


class NonlinearProbe:
    """A fitted probe: `apply(z)` maps (..., d) latents to (..., S) targets.

    Attributes:
        affine: the affine probe. features: the monomials (`Monomials`).
        mean, scale: (F,) standardization of the monomials. coef: (F, S) ridge weights.
        lo, hi: (d,) the train range of the latents (the nonlinear terms' inputs are clipped
            to it). alpha: the chosen ridge strength.
    """

    def __init__(
        self,
        affine: Probe,
        features: Monomials,
        mean: np.ndarray,
        scale: np.ndarray,
        coef: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        alpha: float,
    ) -> None:
        self.affine, self.features, self.mean, self.scale = affine, features, mean, scale
        self.coef, self.lo, self.hi, self.alpha = coef, lo, hi, alpha

    def apply(self, z: np.ndarray) -> np.ndarray:
        """(..., d) -> (..., S)."""
        z = np.asarray(z, dtype=np.float64)
        flat = z.reshape(-1, z.shape[-1])
        phi = self.features.transform(np.clip(flat, self.lo, self.hi))
        out = self.affine.apply(flat) + ((phi - self.mean) / self.scale) @ self.coef
        return out.reshape(*z.shape[:-1], out.shape[-1])


class Monomials:
    """Every monomial of degree 2 to `DEGREE` of the latent standardized by (mu, sd): (n, d)
    -> (n, F) (scikit-learn's `PolynomialFeatures`)."""

    def __init__(self, mu: np.ndarray, sd: np.ndarray) -> None:
        from sklearn.preprocessing import PolynomialFeatures

        self.mu, self.sd = mu, sd
        self.poly = PolynomialFeatures((2, DEGREE), include_bias=False).fit(np.zeros((1, len(mu))))

    def transform(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(self.poly.transform((z - self.mu) / self.sd))


def _ridge_paths(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One SVD of a centred design x (n, F) for ridge at every strength: (U^T y, s, V^T)."""
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    return u.T @ y, s, vt


def _ridge(uty: np.ndarray, s: np.ndarray, vt: np.ndarray, alpha: float) -> np.ndarray:
    """Ridge weights (F, S) of the centred problem, penalty alpha ||w||^2."""
    return vt.T @ ((s / (s**2 + alpha))[:, None] * uty)


def fit_nonlinear_probe(z: np.ndarray, targets: np.ndarray, groups: np.ndarray) -> NonlinearProbe:
    """The probe, its ridge strength chosen by cross-validation over the segments.

    Arguments:
        z: (n, d) posterior means of the train segments (burn-in removed).
        targets: (n, S) true targets at the same steps.
        groups: (n,) the segment of each row (the cross-validation folds keep segments whole).
    """
    from sklearn.model_selection import GroupKFold

    x = check_array("z", z, 2)
    y = check_array("targets", targets, 2)
    g = np.asarray(groups)
    if len(y) != len(x) or g.shape != (len(x),):
        raise UsageError(f"z {x.shape}, targets {y.shape} and groups {g.shape} differ in rows")
    affine = fit_probe(x, y)
    resid = y - affine.apply(x)
    mu, sd = x.mean(axis=0), x.std(axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    monomials = Monomials(mu, sd)
    phi = monomials.transform(x)  # then standardized themselves
    p_mean, p_scale = phi.mean(axis=0), phi.std(axis=0)
    p_scale = np.where(p_scale > 0, p_scale, 1.0)
    phi = (phi - p_mean) / p_scale
    lo, hi = x.min(axis=0), x.max(axis=0)
    folds = min(FOLDS, len(np.unique(g)))
    alpha = ALPHAS[-1]  # one segment: nothing to choose on, (nearly) the affine probe alone
    if folds >= 2:
        score = np.zeros(len(ALPHAS))
        for train_idx, test_idx in GroupKFold(folds).split(phi, resid, g):
            a_mean, r_mean = phi[train_idx].mean(0), resid[train_idx].mean(0)
            paths = _ridge_paths(phi[train_idx] - a_mean, resid[train_idx] - r_mean)
            held = phi[test_idx] - a_mean
            y_held = y[test_idx]
            base = affine.apply(x[test_idx])
            sst = np.maximum(((y_held - y_held.mean(0)) ** 2).sum(0), 1e-300)
            for i, a in enumerate(ALPHAS):
                pred = base + r_mean + held @ _ridge(*paths, a)
                score[i] += np.mean(1 - ((y_held - pred) ** 2).sum(0) / sst)  # R^2 over targets
        alpha = ALPHAS[int(np.argmax(score))]
    r_mean = resid.mean(0)
    coef = _ridge(*_ridge_paths(phi, resid - r_mean), alpha)
    # the intercept of the residual is folded into the affine part's bias
    affine = Probe(affine.weight + np.vstack([np.zeros((x.shape[1], y.shape[1])), r_mean]))
    return NonlinearProbe(affine, monomials, p_mean, p_scale, coef, lo, hi, alpha)
