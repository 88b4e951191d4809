"""Tests of the calibration columns (latentbench.calibration): NEES, coverage, reliability, CRPS."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from latentbench import kalman
from latentbench import metrics as M
from latentbench.calibration import calibration_gaussian, calibration_particles, nees
from latentbench.errors import UsageError

NAMES = ("a", "b")


def _lgssm_run(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An exact Kalman filter on data simulated from its own LGSSM: (means, covs, true), all
    steps of 200 trajectories of 40 steps flattened to (n, 2)."""
    rng = np.random.default_rng(seed)
    A = np.array([[1.0, 0.1], [-0.2, 0.95]])
    params = kalman.LGSSMParams(
        A=A, B=np.array([[0.0], [0.1]]), Q=np.diag([0.01, 0.02]), C=np.array([[1.0, 0.0]]),
        c=np.zeros(1), R_diag=np.array([0.05]), mu0=np.zeros(2), P0=np.eye(2) * 0.5,
    )  # fmt: skip
    n, t = 200, 40
    u = rng.choice([-1.0, 1.0], size=(n, t, 1))
    x = np.zeros((n, t, 2))
    x[:, 0] = rng.multivariate_normal(params.mu0, params.P0, size=n)
    for k in range(1, t):
        noise = rng.multivariate_normal(np.zeros(2), params.Q, size=n)
        x[:, k] = x[:, k - 1] @ A.T + u[:, k - 1] @ params.B.T + noise
    y = x @ params.C.T + rng.normal(size=(n, t, 1)) * np.sqrt(params.R_diag)
    res = kalman.kalman_filter(params, y, u)
    return res.means.reshape(-1, 2), res.covs.reshape(-1, 2, 2), x.reshape(-1, 2)


def test_nees_of_an_exact_kalman_filter_is_chi_square() -> None:
    """On its own model the Kalman filter's NEES is chi-square(2): mean 2, variance 4, 95% of
    steps inside the central 95% interval, per-dimension NEES 1. The errors of one trajectory
    are correlated in time, so the mean NEES of 8,000 steps spreads by about 0.08 over seeds
    (1.97, 1.92, 2.03 for seeds 0-2), not the 0.02 of independent steps."""
    mean, cov, true = _lgssm_run()
    eps = nees(mean, cov, true)
    assert abs(eps.mean() - 2.0) < 0.1
    assert abs(eps.var() - 4.0) < 0.5
    cols = calibration_gaussian(mean, cov, true, NAMES)
    assert abs(cols["nees_in95"] - 0.95) < 0.01
    assert abs(cols["nees_a"] - 1.0) < 0.05 and abs(cols["nees_b"] - 1.0) < 0.05
    assert abs(cols["anees"] - 1.0) < 0.05
    assert cols["anees_lo95"] < 1.0 < cols["anees_hi95"]
    assert abs(cols["cov90_a"] - 0.9) < 0.015 and abs(cols["cov50_b"] - 0.5) < 0.02
    # a deliberately overconfident posterior (covariance / 4) fails the band
    bad = calibration_gaussian(mean, cov / 4, true, NAMES)
    assert bad["nees_in95"] < 0.75 and bad["anees"] > 3.5
    assert not bad["anees_lo95"] <= bad["anees"] <= bad["anees_hi95"]
    assert bad["rel90"] < 0.7 and bad["cov90_a"] < 0.7


def test_gaussian_crps_is_the_closed_form() -> None:
    """CRPS(N(m, s^2), y) = s [z (2 Phi(z) - 1) + 2 phi(z) - 1/sqrt(pi)], z = (y - m) / s."""
    rng = np.random.default_rng(1)
    mean, true = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    sd = rng.uniform(0.2, 2.0, size=(50, 2))
    cov = np.einsum("ni,ij->nij", sd**2, np.eye(2))
    z = (true - mean) / sd
    want = sd * (z * (2 * stats.norm.cdf(z) - 1) + 2 * stats.norm.pdf(z) - 1 / math.sqrt(math.pi))
    cols = calibration_gaussian(mean, cov, true, NAMES)
    np.testing.assert_allclose([cols["crps_a"], cols["crps_b"]], want.mean(0), rtol=1e-10)


def test_particle_columns_agree_with_the_gaussian_ones_on_gaussian_draws() -> None:
    """Equal-weight draws of the same Gaussians give the same columns to Monte-Carlo error;
    reliability at 0.9 is the pooled coverage90 of `metrics`; reweighting is honoured."""
    rng = np.random.default_rng(2)
    n, m = 300, 2000
    mean = rng.normal(size=(n, 2))
    sd = rng.uniform(0.3, 1.0, size=(n, 2))
    cov = np.einsum("ni,ij->nij", sd**2, np.eye(2))
    true = mean + sd * rng.normal(size=(n, 2))
    parts = mean[:, None] + sd[:, None] * rng.normal(size=(n, m, 2))
    lw = np.zeros((n, m))
    g = calibration_gaussian(mean, cov, true, NAMES)
    p = calibration_particles(parts, lw, true, NAMES)
    for key in ("anees", "nees_a", "crps_a", "crps_b", "cov90_a", "cov50", "rel30"):
        assert p[key] == pytest.approx(g[key], rel=0.06, abs=0.02), key
    assert p["rel90"] == pytest.approx(M.coverage_particles(parts, lw, true), abs=1e-12)
    assert g["rel90"] == pytest.approx(M.coverage_gaussian(mean, cov, true), abs=1e-12)
    # half the particles at zero weight: the columns of the other half
    lw_half = np.where(np.arange(m) < m // 2, 0.0, -np.inf)[None].repeat(n, 0)
    half = calibration_particles(parts[:, : m // 2], lw[:, : m // 2], true, NAMES)
    assert calibration_particles(parts, lw_half, true, NAMES) == pytest.approx(half)


def test_bad_input_is_a_usage_error() -> None:
    with pytest.raises(UsageError, match="expected"):
        calibration_gaussian(np.zeros((3, 2)), np.ones((3, 2, 2)), np.zeros((3, 2)), ("a",))
    with pytest.raises(UsageError):
        calibration_particles(np.zeros((3, 4, 2)), np.zeros((3, 5)), np.zeros((3, 2)), NAMES)


def test_the_nonlinear_probe_finds_a_state_behind_a_curve() -> None:
    """z = (cos theta, sin theta): the affine probe misses theta over +-2.5 rad (R^2 about
    0.87), the cubic ridge probe, fitted and chosen on train segments only, finds it (> 0.98)."""
    from latentbench.nonlinear_probe import fit_nonlinear_probe

    rng = np.random.default_rng(0)

    def segments(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        theta = rng.uniform(-2.5, 2.5, size=(n, 40))
        z = np.stack([np.cos(theta), np.sin(theta)], -1) + 0.01 * rng.normal(size=(n, 40, 2))
        return z.reshape(-1, 2), theta.reshape(-1, 1), np.repeat(np.arange(n), 40)

    z_a, th_a, groups = segments(40)
    z_b, th_b, _ = segments(20)
    affine = M.r2_per_dim(M.fit_probe(z_a, th_a).apply(z_b), th_b)[0]
    nonlinear = M.r2_per_dim(fit_nonlinear_probe(z_a, th_a, groups).apply(z_b), th_b)[0]
    assert affine < 0.9 < 0.98 < nonlinear, (affine, nonlinear)


def test_valid_prediction_time_is_the_first_step_past_the_threshold() -> None:
    """A predictor whose error grows by a known amount per step crosses 0.025 at a known k;
    a perfect one is capped at the steps left in the segment; the median is over starts."""
    from latentbench.vpt import THRESHOLD, valid_prediction_time

    n, t, s = 3, 60, 2
    true = np.random.default_rng(3).normal(size=(n, t, s))
    var = np.ones(s)

    def drifting(k: int) -> np.ndarray:  # squared error k * 0.004 per target: crosses at k = 7
        return true[:, k:] + np.sqrt(0.004 * k)

    got = valid_prediction_time(drifting, true, var, burn_in=5)
    assert got["vpt_steps"] == 7 and 0.004 * 7 > THRESHOLD > 0.004 * 6
    assert got["vpt_s"] == pytest.approx(7 * 0.02)
    perfect = valid_prediction_time(lambda k: true[:, k:], true, var, burn_in=5)
    starts = np.arange(5, 31, 10)  # 5, 15, 25: 54, 44, 34 steps left
    assert perfect["vpt_steps"] == float(np.median(t - 1 - starts))
