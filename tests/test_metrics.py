"""Tests for latentbench.metrics against hand-computed references."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from latentbench import metrics as M
from latentbench.errors import UsageError

# ------------------------------------------------------------------------------------------ probe


def test_state_names() -> None:
    assert M.STATE_NAMES == ("x", "x_dot", "theta", "theta_dot")


def _affine_data(rng: np.random.Generator, n: int, d: int, s: int = 4):
    z = rng.normal(size=(n, d)) * rng.uniform(0.1, 10.0, size=d) + rng.normal(size=d) * 5
    lin = rng.normal(size=(d, s))
    bias = rng.normal(size=s)
    return z, lin, bias


def test_probe_recovers_exact_affine_map() -> None:
    rng = np.random.default_rng(0)
    z, lin, bias = _affine_data(rng, 200, 6)
    probe = M.fit_probe(z, z @ lin + bias, ridge=0.0)
    np.testing.assert_allclose(probe.linear, lin, rtol=0, atol=1e-8)
    np.testing.assert_allclose(probe.bias, bias, rtol=0, atol=1e-8)
    assert probe.weight.shape == (7, 4)
    z_new = rng.normal(size=(3, 5, 6))
    np.testing.assert_allclose(probe.apply(z_new), z_new @ lin + bias, atol=1e-8)


def test_probe_default_ridge_is_tiny() -> None:
    rng = np.random.default_rng(1)
    z, lin, bias = _affine_data(rng, 500, 4)
    y = z @ lin + bias
    probe = M.fit_probe(z, y)
    # Shrinkage of the standardized coefficients is of order ridge = 1e-6 (relative), so the
    # fitted values are off by about 1e-6 of the spread of y; R^2 is 1 to 1e-10.
    err = np.abs(probe.apply(z) - y).max(axis=0) / y.std(axis=0)
    assert np.all(err < 1e-5)
    np.testing.assert_allclose(M.r2_per_dim(probe.apply(z), y), 1.0, atol=1e-10)


def test_probe_ridge_shrinks_standardized_slope_exactly() -> None:
    # One feature: the standardized slope is cov / (var + ridge) = a / (1 + ridge); bias free.
    z = np.array([[0.0], [1.0], [2.0], [3.0]])
    y = 2.0 * z + 1.0
    probe = M.fit_probe(z, y, ridge=0.5)
    slope = 2.0 / 1.5
    assert probe.linear[0, 0] == pytest.approx(slope, abs=1e-12)
    assert probe.bias[0] == pytest.approx(y.mean() - slope * z.mean(), abs=1e-12)


def test_probe_constant_and_duplicate_columns() -> None:
    rng = np.random.default_rng(2)
    base = rng.normal(size=(100, 2))
    z = np.column_stack([base, np.full(100, 3.0), base[:, 0]])  # constant and duplicate columns
    y = base @ np.array([[1.0], [-2.0]]) + 0.5
    probe = M.fit_probe(z, y)
    assert np.all(np.isfinite(probe.weight))
    assert probe.linear[2, 0] == 0.0
    np.testing.assert_allclose(probe.apply(z), y, atol=1e-5)


def test_probe_signature_takes_only_train_data() -> None:
    params = list(inspect.signature(M.fit_probe).parameters)
    assert params == ["z", "states", "ridge"]
    assert inspect.signature(M.fit_probe).parameters["ridge"].kind is inspect.Parameter.KEYWORD_ONLY


def test_probe_fitted_on_train_cannot_see_test_targets() -> None:
    rng = np.random.default_rng(3)
    d = 3
    z_train, z_test = rng.normal(size=(300, d)), rng.normal(size=(200, d))
    lin_train, lin_test = rng.normal(size=(d, 2)), rng.normal(size=(d, 2))
    y_train = z_train @ lin_train + 1.0
    y_test = z_test @ lin_test - 2.0  # a different exact map on test
    cheat = M.fit_probe(z_test, y_test, ridge=0.0)
    np.testing.assert_allclose(M.r2_per_dim(cheat.apply(z_test), y_test), 1.0, atol=1e-10)
    honest = M.fit_probe(z_train, y_train, ridge=0.0)
    pred = z_test @ lin_train + 1.0  # by hand: the train map, applied unchanged
    expected = 1 - ((pred - y_test) ** 2).sum(0) / ((y_test - y_test.mean(0)) ** 2).sum(0)
    got = M.r2_per_dim(honest.apply(z_test), y_test)
    np.testing.assert_allclose(got, expected, atol=1e-10)
    assert np.all(got < 0.5)


def test_probe_on_targets_independent_of_z_scores_at_most_zero() -> None:
    rng = np.random.default_rng(4)
    z_train, z_test = rng.normal(size=(400, 5)), rng.normal(size=(400, 5))
    y_train, y_test = rng.normal(size=(400, 4)), rng.normal(size=(400, 4))
    honest = M.fit_probe(z_train, y_train, ridge=0.0)
    design = np.column_stack([z_train, np.ones(400)])
    w_hand = np.linalg.lstsq(design, y_train, rcond=None)[0]
    pred_hand = np.column_stack([z_test, np.ones(400)]) @ w_hand
    got = M.r2_per_dim(honest.apply(z_test), y_test)
    np.testing.assert_allclose(got, M.r2_per_dim(pred_hand, y_test), atol=1e-12)
    assert np.all(got <= 0.0)
    # A probe fitted on the test split itself would score above zero on every dimension.
    assert np.all(M.r2_per_dim(M.fit_probe(z_test, y_test).apply(z_test), y_test) > 0.0)


@pytest.mark.parametrize(
    ("z", "y", "match"),
    [
        (np.full((10, 2), np.nan), np.zeros((10, 1)), "NaN"),
        (np.zeros((10, 2)), np.full((10, 1), np.inf), "NaN or inf"),
        (np.zeros((4, 3)), np.zeros((4, 1)), "n >= d \\+ 2"),
        (np.zeros((10, 2)), np.zeros((9, 1)), "rows"),
        (np.zeros(10), np.zeros((10, 1)), "axes"),
    ],
)
def test_fit_probe_rejects_bad_input(z: np.ndarray, y: np.ndarray, match: str) -> None:
    with pytest.raises(UsageError, match=match):
        M.fit_probe(z, y)


def test_fit_probe_rejects_negative_ridge() -> None:
    with pytest.raises(UsageError, match="ridge"):
        M.fit_probe(np.random.default_rng(0).normal(size=(10, 2)), np.zeros((10, 1)), ridge=-1.0)


def test_probe_apply_shape_check_and_push_covariance() -> None:
    probe = M.Probe(np.array([[1.0, 0.0], [2.0, 3.0], [0.5, -0.5]]))
    with pytest.raises(UsageError, match="last axis"):
        probe.apply(np.zeros((4, 3)))
    cov = np.array([[1.0, 0.5], [0.5, 2.0]])
    lin = probe.linear
    np.testing.assert_allclose(probe.push_covariance(cov), lin.T @ cov @ lin)
    with pytest.raises(ValueError):
        probe.weight[0, 0] = 5.0  # frozen and read-only


# ----------------------------------------------------------------------------------- accuracy


def test_r2_perfect_mean_and_hand_example() -> None:
    true = np.array([[1.0, 0.0], [2.0, 2.0], [3.0, 7.0]])
    np.testing.assert_array_equal(M.r2_per_dim(true, true), [1.0, 1.0])
    np.testing.assert_allclose(M.r2_per_dim(np.tile(true.mean(0), (3, 1)), true), [0.0, 0.0])
    # Column 0: true 1, 2, 3 (mean 2, SST 2); pred 1, 3, 3 -> SSE 1 -> R^2 0.5.
    # Column 1: true 0, 2, 7 (mean 3, SST 9 + 1 + 16 = 26); pred 1, 1, 1 -> SSE 1 + 1 + 36 = 38.
    pred = np.array([[1.0, 1.0], [3.0, 1.0], [3.0, 1.0]])
    np.testing.assert_allclose(M.r2_per_dim(pred, true), [0.5, 1 - 38 / 26], rtol=1e-15)


def test_r2_constant_dimension_is_nan() -> None:
    true = np.array([[1.0, 5.0], [2.0, 5.0], [3.0, 5.0]])
    r2 = M.r2_per_dim(true, true)
    assert r2[0] == 1.0 and math.isnan(r2[1])


def test_rmse_and_nrmse_hand_example() -> None:
    true = np.array([[1.0, 0.0], [2.0, 2.0], [3.0, 7.0]])
    pred = np.array([[1.0, 1.0], [3.0, 1.0], [3.0, 1.0]])
    # MSE: col 0 = 1/3, col 1 = 38/3; Var: col 0 = 2/3, col 1 = 26/3.
    np.testing.assert_allclose(M.rmse_per_dim(pred, true), np.sqrt([1 / 3, 38 / 3]), rtol=1e-15)
    expected = math.sqrt(0.5 * (0.5 + 38 / 26))
    assert M.nrmse(pred, true) == pytest.approx(expected, rel=1e-14)
    r2 = M.r2_per_dim(pred, true)
    assert M.nrmse(pred, true) == pytest.approx(math.sqrt(np.mean(1 - r2)), rel=1e-14)
    assert M.nrmse(true, true) == 0.0


def test_kstep_rmse_is_normalized_and_accepts_reference_variance() -> None:
    true = np.array([[1.0, 0.0], [2.0, 2.0], [3.0, 7.0]])
    pred = np.array([[1.0, 1.0], [3.0, 1.0], [3.0, 1.0]])
    assert M.kstep_rmse(pred, true) == pytest.approx(M.nrmse(pred, true), rel=1e-15)
    # Units do not matter: scaling one dimension by 1000 leaves the score unchanged.
    scale = np.array([1000.0, 1.0])
    assert M.kstep_rmse(pred * scale, true * scale) == pytest.approx(M.nrmse(pred, true))
    got = M.kstep_rmse(pred, true, var=np.array([1.0, 2.0]))
    assert got == pytest.approx(math.sqrt(0.5 * (1 / 3 + 38 / 3 / 2)), rel=1e-14)
    with pytest.raises(UsageError, match="var"):
        M.kstep_rmse(pred, true, var=np.array([1.0, 0.0]))


def test_accuracy_shape_and_finiteness_checks() -> None:
    with pytest.raises(UsageError, match="shape"):
        M.r2_per_dim(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(UsageError, match="NaN"):
        M.rmse_per_dim(np.array([[np.nan]]), np.array([[1.0]]))
    with pytest.raises(UsageError, match="axes"):
        M.nrmse(np.zeros(3), np.zeros(3))


# ------------------------------------------------------------------------- probabilistic scores


def test_nll_standard_normal_at_zero() -> None:
    nll = M.state_nll_gaussian(np.zeros((1, 1)), np.ones((1, 1, 1)), np.zeros((1, 1)))
    assert nll == pytest.approx(0.5 * math.log(2 * math.pi), rel=1e-15)


def test_nll_matches_scipy_for_full_covariances() -> None:
    rng = np.random.default_rng(5)
    n, s = 20, 4
    mean = rng.normal(size=(n, s))
    root = rng.normal(size=(n, s, s))
    cov = root @ np.swapaxes(root, 1, 2) + 0.1 * np.eye(s)
    true = rng.normal(size=(n, s))
    ref = -np.mean([multivariate_normal(mean[i], cov[i]).logpdf(true[i]) for i in range(n)])
    assert M.state_nll_gaussian(mean, cov, true) == pytest.approx(ref, rel=1e-12)


def test_nll_floor_applies_to_degenerate_covariance() -> None:
    # Zero covariance, error 0.01 in one dim: each eigenvalue becomes the floor f.
    f = 1e-4
    mean = np.zeros((1, 2))
    true = np.array([[0.01, 0.0]])
    got = M.state_nll_gaussian(mean, np.zeros((1, 2, 2)), true, var_floor=f)
    assert got == pytest.approx(0.5 * (2 * math.log(2 * math.pi) + 2 * math.log(f) + 1.0))
    # Eigenvalues above the floor are untouched.
    cov = np.array([[[4.0, 0.0], [0.0, 1e-8]]])
    got = M.state_nll_gaussian(mean, cov, np.array([[2.0, 0.0]]), var_floor=f)
    assert got == pytest.approx(0.5 * (2 * math.log(2 * math.pi) + math.log(4 * f) + 1.0))


def test_gaussian_inputs_checked() -> None:
    with pytest.raises(UsageError, match="cov has shape"):
        M.state_nll_gaussian(np.zeros((2, 2)), np.zeros((2, 3, 3)), np.zeros((2, 2)))
    with pytest.raises(UsageError, match="symmetric"):
        M.coverage_gaussian(
            np.zeros((1, 2)), np.array([[[1.0, 1.0], [0.0, 1.0]]]), np.zeros((1, 2))
        )
    with pytest.raises(UsageError, match="var_floor"):
        M.state_nll_gaussian(np.zeros((1, 1)), np.ones((1, 1, 1)), np.zeros((1, 1)), var_floor=0)
    with pytest.raises(UsageError, match="level"):
        M.coverage_gaussian(np.zeros((1, 1)), np.ones((1, 1, 1)), np.zeros((1, 1)), level=1.0)
    with pytest.raises(UsageError, match="negative variance"):
        M.coverage_gaussian(np.zeros((1, 1)), -np.ones((1, 1, 1)), np.zeros((1, 1)))


def _gaussian_problem(rng: np.random.Generator, n: int):
    mean = rng.normal(size=(n, 2)) * 3
    cov = np.array([[2.0, 0.6], [0.6, 0.5]])
    true = mean + rng.multivariate_normal(np.zeros(2), cov, size=n)
    return mean, np.broadcast_to(cov, (n, 2, 2)), true


def test_gaussian_coverage_calibrated() -> None:
    mean, cov, true = _gaussian_problem(np.random.default_rng(6), 20_000)
    # 40,000 (sample, dim) pairs: binomial standard error sqrt(0.09 / 40000) = 0.0015.
    assert M.coverage_gaussian(mean, cov, true) == pytest.approx(0.9, abs=0.006)
    assert M.coverage_gaussian(mean, cov, true, level=0.5) == pytest.approx(0.5, abs=0.01)


def test_gaussian_coverage_degenerate() -> None:
    mean = np.zeros((5, 2))
    true = np.ones((5, 2))
    assert M.coverage_gaussian(mean, np.broadcast_to(1e6 * np.eye(2), (5, 2, 2)), true) == 1.0
    assert M.coverage_gaussian(mean, np.broadcast_to(1e-6 * np.eye(2), (5, 2, 2)), true) == 0.0
    assert M.coverage_gaussian(true, np.zeros((5, 2, 2)), true) == 1.0  # exact hit, zero width
    # Interval half-width 1.6449 * sd: a point 1.6 sd away is in, 1.7 sd away is out.
    assert (
        M.coverage_gaussian(np.zeros((2, 1)), np.ones((2, 1, 1)), np.array([[1.6], [1.7]])) == 0.5
    )


def test_particles_moments_hand_example() -> None:
    particles = np.array([[[0.0, 2.0], [1.0, 0.0]]])  # one sample, two particles, S = 2
    log_w = np.log(np.array([[0.25, 0.75]])) + 7.0  # unnormalized
    mean, cov = M.particles_moments(particles, log_w)
    np.testing.assert_allclose(mean, [[0.75, 0.5]], rtol=1e-15)
    # x: var 0.25*0.75 = 0.1875; y: 0.25*2.25 + 0.75*0.25 = 0.75; cov: 0.25*(-.75)(1.5) + ...
    expected = np.array([[0.1875, -0.375], [-0.375, 0.75]])
    np.testing.assert_allclose(cov[0], expected, rtol=1e-14)


def test_particles_zero_weight_and_bad_weights() -> None:
    particles = np.array([[[0.0], [1.0], [100.0]]])
    mean, cov = M.particles_moments(particles, np.array([[0.0, 0.0, -np.inf]]))
    assert mean[0, 0] == pytest.approx(0.5) and cov[0, 0, 0] == pytest.approx(0.25)
    with pytest.raises(UsageError, match="all have weight zero"):
        M.particles_moments(particles, np.full((1, 3), -np.inf))
    with pytest.raises(UsageError, match="NaN"):
        M.particles_moments(particles, np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(UsageError, match="log_weights has shape"):
        M.particles_moments(particles, np.zeros((1, 2)))


def test_particle_coverage_hand_example() -> None:
    # Four equal-weight particles 1..4; level 0.5 -> [Q(0.25), Q(0.75)] = [1, 3] (inverted CDF).
    particles = np.tile(np.array([4.0, 1.0, 3.0, 2.0])[None, :, None], (4, 1, 1))
    true = np.array([[0.5], [1.0], [3.0], [3.5]])
    got = M.coverage_particles(particles, np.zeros((4, 4)), true, level=0.5)
    assert got == 0.5
    # Weighted: particle 4 carries 0.7 of the mass; sorted 1, 2, 3, 4 have cumulative weights
    # 0.1, 0.2, 0.3, 1.0 -> Q(0.25) = 3 and Q(0.75) = 4: 3 and 4 are covered, 2 is not.
    log_w = np.log(np.tile([0.7, 0.1, 0.1, 0.1], (3, 1)))
    got = M.coverage_particles(particles[:3], log_w, np.array([[4.0], [3.0], [2.0]]), level=0.5)
    assert got == pytest.approx(2 / 3, abs=1e-15)


def test_particle_coverage_matches_numpy_weighted_quantiles() -> None:
    rng = np.random.default_rng(9)
    n, m, s = 30, 41, 3
    particles = rng.normal(size=(n, m, s))
    log_w = rng.normal(size=(n, m)) * 2
    true = rng.normal(size=(n, s)) * 1.5
    w = np.exp(log_w - log_w.max(1, keepdims=True))
    w /= w.sum(1, keepdims=True)
    inside = 0
    for i in range(n):
        for j in range(s):
            lo, hi = np.quantile(
                particles[i, :, j], [0.05, 0.95], weights=w[i], method="inverted_cdf"
            )
            inside += int(lo <= true[i, j] <= hi)
    assert M.coverage_particles(particles, log_w, true) == inside / (n * s)


def test_particle_versions_agree_with_gaussian() -> None:
    rng = np.random.default_rng(7)
    n, m = 200, 4000
    mean, cov, true = _gaussian_problem(rng, n)
    chol = np.linalg.cholesky(cov[0])
    particles = mean[:, None, :] + rng.normal(size=(n, m, 2)) @ chol.T
    log_w = np.zeros((n, m))
    nll_g = M.state_nll_gaussian(mean, cov, true)
    nll_p = M.state_nll_particles(particles, log_w, true)
    # Moment-matching error with 4000 particles: about 0.01 nats here.
    assert nll_p == pytest.approx(nll_g, abs=0.02)
    cov_g = M.coverage_gaussian(mean, cov, true)
    cov_p = M.coverage_particles(particles, log_w, true)
    # Empirical 5%/95% quantiles of 4000 draws are within ~0.03 sd of the exact ones,
    # so at most a few of the 400 pairs change sides.
    assert abs(cov_p - cov_g) <= 0.0125


def test_particle_coverage_chunking_matches_unchunked(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(8)
    particles = rng.normal(size=(37, 50, 3))
    log_w = rng.normal(size=(37, 50))
    true = rng.normal(size=(37, 3))
    whole = M.coverage_particles(particles, log_w, true)
    monkeypatch.setattr(M, "CHUNK_ELEMENTS", 150 * 4)  # chunks of 4 samples
    assert M.coverage_particles(particles, log_w, true) == whole


# ---------------------------------------------------------------------------------- bits per dim


def test_bits_per_dim_hand_values() -> None:
    t_steps, dims = 10, 3 * 32 * 32
    assert M.bits_per_dim(np.zeros(4), n_steps=t_steps, n_dims=dims) == 8.0
    full = t_steps * dims * math.log(256)
    assert M.bits_per_dim(np.full(3, full), n_steps=t_steps, n_dims=dims) == pytest.approx(
        0.0, abs=1e-12
    )
    # Mean log evidence T*D*ln 2 (nats) = one bit per dimension above uniform -> 7 bits/dim.
    le = np.array([0.0, 2.0]) * t_steps * dims * math.log(2)
    assert M.bits_per_dim(le, n_steps=t_steps, n_dims=dims) == pytest.approx(7.0, rel=1e-14)
    assert math.isnan(M.bits_per_dim(None, n_steps=t_steps, n_dims=dims))


def test_bits_per_dim_rejects_bad_input() -> None:
    with pytest.raises(UsageError, match="NaN or inf"):
        M.bits_per_dim(np.array([0.0, -np.inf]), n_steps=2, n_dims=3)
    with pytest.raises(UsageError, match="n_steps"):
        M.bits_per_dim(np.zeros(2), n_steps=0, n_dims=3)
    with pytest.raises(UsageError, match="n_dims"):
        M.bits_per_dim(np.zeros(2), n_steps=2, n_dims=2.5)  # type: ignore[arg-type]
    with pytest.raises(UsageError, match="empty"):
        M.bits_per_dim(np.zeros(0), n_steps=2, n_dims=3)


# -------------------------------------------------------------------------------------- dynamics


# ----------------------------------------------------------------------------------------- masks


def test_burn_in_mask_counts() -> None:
    mask = M.burn_in_mask(3, 10, 4)
    assert mask.shape == (3, 10) and mask.dtype == bool
    assert mask.sum() == 3 * 6
    assert not mask[:, :4].any() and mask[:, 4:].all()
    assert M.burn_in_mask(2, 5, 0).all()
    assert M.burn_in_mask(0, 5, 2).shape == (0, 5)
    with pytest.raises(UsageError, match="no step"):
        M.burn_in_mask(2, 5, 5)
    with pytest.raises(UsageError, match="burn_in"):
        M.burn_in_mask(2, 5, -1)


# ------------------------------------------------------------------------- physics recovery
