"""A nonlinear probe beside the affine one: does a curved latent hold the state?

An affine probe reads a latent that holds the state along a curve as a failure of the method
(Botev et al. 2021 gate their metric on a nonlinear probe; DVBF regresses cos and sin of the
angle). This probe is the affine probe (`metrics.fit_probe`) plus a ridge regression of its
residual on every monomial of degree 2 and 3 of the standardized latents (scikit-learn's
`PolynomialFeatures`, standardized again). It is fitted exactly where the affine probe is (the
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

__all__ = ["ALPHAS", "DEGREE", "FOLDS", "NonlinearProbe", "fit_nonlinear_probe"]

DEGREE = 3
FOLDS = 5
ALPHAS = (*(float(a) for a in np.logspace(-3, 3, 7)), 1e8)


class NonlinearProbe:
    """A fitted probe: `apply(z)` maps (..., d) latents to (..., S) targets.

    Attributes:
        affine: the affine probe. model: the ridge on the nonlinear features of the residual.
        lo, hi: (d,) the train range of the latents (the nonlinear terms' inputs are clipped
            to it). alpha: the chosen ridge strength.
    """

    def __init__(
        self, affine: Probe, model: object, lo: np.ndarray, hi: np.ndarray, alpha: float
    ) -> None:
        self.affine, self.model, self.lo, self.hi, self.alpha = affine, model, lo, hi, alpha

    def apply(self, z: np.ndarray) -> np.ndarray:
        """(..., d) -> (..., S)."""
        z = np.asarray(z, dtype=np.float64)
        flat = np.clip(z.reshape(-1, z.shape[-1]), self.lo, self.hi)
        resid = np.asarray(self.model.predict(flat)).reshape(len(flat), -1)  # type: ignore[attr-defined]
        out = self.affine.apply(z.reshape(-1, z.shape[-1])) + resid
        return out.reshape(*z.shape[:-1], out.shape[-1])


def fit_nonlinear_probe(z: np.ndarray, targets: np.ndarray, groups: np.ndarray) -> NonlinearProbe:
    """The probe, its ridge strength chosen by cross-validation over the segments.

    Arguments:
        z: (n, d) posterior means of the train segments (burn-in removed).
        targets: (n, S) true targets at the same steps.
        groups: (n,) the segment of each row (the cross-validation folds keep segments whole).
    """
    from sklearn.linear_model import Ridge
    from sklearn.model_selection import GridSearchCV, GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import PolynomialFeatures, StandardScaler

    x = check_array("z", z, 2)
    y = check_array("targets", targets, 2)
    g = np.asarray(groups)
    if len(y) != len(x) or g.shape != (len(x),):
        raise UsageError(f"z {x.shape}, targets {y.shape} and groups {g.shape} differ in rows")
    affine = fit_probe(x, y)
    resid = y - affine.apply(x)
    pipe = make_pipeline(
        StandardScaler(),
        PolynomialFeatures((2, DEGREE), include_bias=False),
        StandardScaler(),
        Ridge(),
    )
    lo, hi = x.min(axis=0), x.max(axis=0)
    folds = min(FOLDS, len(np.unique(g)))
    if folds < 2:  # one segment: nothing to choose on, the affine probe alone
        pipe.set_params(ridge__alpha=ALPHAS[-1])
        return NonlinearProbe(affine, pipe.fit(x, resid), lo, hi, ALPHAS[-1])
    search = GridSearchCV(pipe, {"ridge__alpha": list(ALPHAS)}, cv=GroupKFold(folds))
    search.fit(x, resid, groups=g)
    alpha = float(search.best_params_["ridge__alpha"])
    return NonlinearProbe(affine, search.best_estimator_, lo, hi, alpha)
