"""latentbench.kalman against exact dense references on small random systems.

The reference stacks the whole sequence: (x_0..x_T-1, y_0..y_T-1) is one Gaussian whose mean and
covariance are built from the model directly, so the exact log-likelihood is a
scipy multivariate normal log-density, the filtered posterior at t is the conditional of x_t on
y_0..t, and the smoothed posterior the conditional on all of y.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from latentbench import kalman as K


def random_params(rng: np.random.Generator, d: int = 3, p: int = 5, m: int = 1) -> K.LGSSMParams:
    a = rng.normal(size=(d, d))
    a *= 0.95 / max(abs(np.linalg.eigvals(a)))
    lq = rng.normal(size=(d, d)) * 0.3
    lp = rng.normal(size=(d, d)) * 0.5
    return K.LGSSMParams(
        A=a,
        B=rng.normal(size=(d, m)),
        Q=lq @ lq.T + 0.05 * np.eye(d),
        C=rng.normal(size=(p, d)),
        c=rng.normal(size=p),
        R_diag=rng.uniform(0.1, 0.5, size=p),
        mu0=rng.normal(size=d),
        P0=lp @ lp.T + 0.1 * np.eye(d),
        drift=rng.normal(size=d) * 0.1,
    )


def simulate(params: K.LGSSMParams, u: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Latents (N, T, d) and observations (N, T, p) drawn from the model."""
    n, t_total, _ = u.shape
    d, p = params.latent_dim, params.obs_dim
    x = np.zeros((n, t_total, d))
    x[:, 0] = rng.multivariate_normal(params.mu0, params.P0, size=n)
    for t in range(1, t_total):
        q = rng.multivariate_normal(np.zeros(d), params.Q, size=n)
        x[:, t] = x[:, t - 1] @ params.A.T + u[:, t - 1] @ params.B.T + params.drift + q
    y = x @ params.C.T + params.c + rng.normal(size=(n, t_total, p)) * np.sqrt(params.R_diag)
    return x, y


def dense_joint(params: K.LGSSMParams, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (T d + T p,) and covariance of the stacked (x_0..x_T-1, y_0..y_T-1) of one sequence."""
    t_total = u.shape[0]
    d = params.latent_dim
    mx = np.zeros((t_total, d))
    mx[0] = params.mu0
    var = [params.P0]
    for t in range(1, t_total):
        mx[t] = params.A @ mx[t - 1] + params.B @ u[t - 1] + params.drift
        var.append(params.A @ var[-1] @ params.A.T + params.Q)
    sxx = np.zeros((t_total * d, t_total * d))
    for t in range(t_total):
        for s in range(t + 1):  # Cov(x_t, x_s) = A^(t-s) Var(x_s)
            blk = np.linalg.matrix_power(params.A, t - s) @ var[s]
            sxx[t * d : (t + 1) * d, s * d : (s + 1) * d] = blk
            sxx[s * d : (s + 1) * d, t * d : (t + 1) * d] = blk.T
    cbig = np.kron(np.eye(t_total), params.C)
    mean = np.concatenate((mx.ravel(), (mx @ params.C.T + params.c).ravel()))
    syy = cbig @ sxx @ cbig.T + np.diag(np.tile(params.R_diag, t_total))
    sxy = sxx @ cbig.T
    cov = np.block([[sxx, sxy], [sxy.T, syy]])
    return mean, cov


def condition(mean: np.ndarray, cov: np.ndarray, obs_idx: np.ndarray, y: np.ndarray, x_idx):
    """Mean and covariance of entries x_idx given entries obs_idx = y."""
    s_oo = cov[np.ix_(obs_idx, obs_idx)]
    s_xo = cov[np.ix_(x_idx, obs_idx)]
    gain = np.linalg.solve(s_oo, s_xo.T).T
    m = mean[x_idx] + gain @ (y - mean[obs_idx])
    c = cov[np.ix_(x_idx, x_idx)] - gain @ s_xo.T
    return m, c


@pytest.fixture(scope="module")
def system():
    rng = np.random.default_rng(3)
    params = random_params(rng)
    u = rng.choice([-1.0, 1.0], size=(4, 7, 1))
    _, y = simulate(params, u, rng)
    return params, u, y


def test_log_likelihood_equals_dense_gaussian(system) -> None:
    params, u, y = system
    res = K.kalman_filter(params, y, u)
    t_total, d, p = y.shape[1], params.latent_dim, params.obs_dim
    for i in range(y.shape[0]):
        mean, cov = dense_joint(params, u[i])
        yi = slice(t_total * d, t_total * (d + p))
        ref = multivariate_normal(mean[yi], cov[yi, yi]).logpdf(y[i].ravel())
        assert res.log_lik[i] == pytest.approx(ref, abs=1e-8, rel=1e-10)


def test_filtered_and_smoothed_posteriors_equal_dense_conditionals(system) -> None:
    params, u, y = system
    filt = K.kalman_filter(params, y, u)
    sm = K.rts_smoother(params, filt)
    t_total, d, p = y.shape[1], params.latent_dim, params.obs_dim
    for i in range(y.shape[0]):
        mean, cov = dense_joint(params, u[i])
        for t in range(t_total):
            obs = t_total * d + np.arange((t + 1) * p)
            xi = np.arange(t * d, (t + 1) * d)
            m, c = condition(mean, cov, obs, y[i, : t + 1].ravel(), xi)
            np.testing.assert_allclose(filt.means[i, t], m, atol=1e-9)
            np.testing.assert_allclose(filt.covs[i, t], c, atol=1e-9)
        allobs = t_total * d + np.arange(t_total * p)
        xall = np.arange(t_total * d)
        m, c = condition(mean, cov, allobs, y[i].ravel(), xall)
        np.testing.assert_allclose(sm.means[i], m.reshape(t_total, d), atol=1e-9)
        for t in range(t_total):
            blk = slice(t * d, (t + 1) * d)
            np.testing.assert_allclose(sm.covs[i, t], c[blk, blk], atol=1e-9)
            if t > 0:
                prev = slice((t - 1) * d, t * d)
                np.testing.assert_allclose(sm.cross_covs[i, t], c[blk, prev], atol=1e-9)


def naive_kf(params: K.LGSSMParams, y: np.ndarray, u: np.ndarray, observed=None):
    """Textbook covariance-form KF with the dense innovation covariance S (p x p); no update
    where `observed` (T,) is False."""
    t_total = y.shape[0]
    mu, cov = params.mu0, params.P0
    r = np.diag(params.R_diag)
    means, covs, ll = [], [], 0.0
    for t in range(t_total):
        if t > 0:
            mu = params.A @ mu + params.B @ u[t - 1] + params.drift
            cov = params.A @ cov @ params.A.T + params.Q
        if observed is not None and not observed[t]:
            means.append(mu)
            covs.append(cov)
            continue
        s = params.C @ cov @ params.C.T + r
        ll += multivariate_normal(params.C @ mu + params.c, s).logpdf(y[t])
        gain = cov @ params.C.T @ np.linalg.inv(s)
        mu = mu + gain @ (y[t] - params.C @ mu - params.c)
        cov = (np.eye(len(mu)) - gain @ params.C) @ cov
        means.append(mu)
        covs.append(cov)
    return np.array(means), np.array(covs), ll


def test_low_dimensional_observation_equals_naive_kf() -> None:
    """p = 2 observations of a 4-d latent (the ae-kf use) against the textbook filter."""
    rng = np.random.default_rng(7)
    params = random_params(rng, d=4, p=2)
    u = rng.choice([-1.0, 1.0], size=(3, 30, 1))
    _, y = simulate(params, u, rng)
    res = K.kalman_filter(params, y, u)
    for i in range(3):
        m, c, ll = naive_kf(params, y[i], u[i])
        np.testing.assert_allclose(res.means[i], m, atol=1e-8)
        np.testing.assert_allclose(res.covs[i], c, atol=1e-8)
        assert res.log_lik[i] == pytest.approx(ll, abs=1e-8, rel=1e-11)


@pytest.mark.parametrize("p", [2, 5])
def test_missing_observations_equal_the_naive_kf_that_skips_them(p: int) -> None:
    """observed=False steps get no update and no likelihood; all True is the unmasked filter."""
    rng = np.random.default_rng(11)
    params = random_params(rng, d=4, p=p)
    u = rng.choice([-1.0, 1.0], size=(4, 25, 1))
    _, y = simulate(params, u, rng)
    observed = rng.random((4, 25)) > 0.4
    observed[0, :] = True
    observed[1, 0] = False  # a missing first frame: the prior is the posterior
    observed[2, 8:20] = False
    res = K.kalman_filter(params, y, u, observed=observed)
    for i in range(4):
        m, c, ll = naive_kf(params, y[i], u[i], observed[i])
        np.testing.assert_allclose(res.means[i], m, atol=1e-8)
        np.testing.assert_allclose(res.covs[i], c, atol=1e-8)
        assert res.log_lik[i] == pytest.approx(ll, abs=1e-8, rel=1e-11)
    full = K.kalman_filter(params, y, u)
    every = K.kalman_filter(params, y, u, observed=np.ones((4, 25), bool))
    np.testing.assert_array_equal(every.means, full.means)
    np.testing.assert_allclose(res.means[0], full.means[0], atol=1e-10)


def test_lengths_ignore_trailing_padding(system) -> None:
    params, u, y = system
    lengths = np.array([7, 3, 5, 1])
    res = K.kalman_filter(params, y, u, lengths)
    sm = K.rts_smoother(params, res, lengths)
    for i, n in enumerate(lengths):
        alone = K.kalman_filter(params, y[i : i + 1, :n], u[i : i + 1, :n])
        alone_sm = K.rts_smoother(params, alone)
        assert res.log_lik[i] == pytest.approx(alone.log_lik[0], abs=1e-10)
        np.testing.assert_allclose(res.means[i, :n], alone.means[0], atol=1e-12)
        np.testing.assert_allclose(sm.means[i, :n], alone_sm.means[0], atol=1e-10)
        np.testing.assert_allclose(sm.covs[i, :n], alone_sm.covs[0], atol=1e-10)
    flat = K.unpad(y, lengths)
    assert flat.shape == (int(lengths.sum()), y.shape[2])
    np.testing.assert_array_equal(K.unpad(K.pad(flat, lengths), lengths), flat)
    ll = K.log_likelihood(params, flat, K.unpad(u, lengths), lengths)
    np.testing.assert_allclose(ll, res.log_lik, atol=1e-10)


def test_em_is_monotone_and_approaches_the_true_likelihood() -> None:
    rng = np.random.default_rng(11)
    true = random_params(rng, d=2, p=6)
    lengths = np.array([60, 45, 80, 30, 70, 55])
    u = rng.choice([-1.0, 1.0], size=(len(lengths), int(lengths.max()), 1))
    _, y = simulate(true, u, rng)
    yf, uf = K.unpad(y, lengths), K.unpad(u, lengths)
    z = yf @ np.linalg.pinv(true.C).T + rng.normal(size=(len(yf), 2))  # a poor start
    start = K.init_params(z, yf, uf, lengths)
    fitted, hist = K.em_fit(start, yf, uf, lengths, iters=60)
    diffs = np.diff(hist)
    assert (diffs >= -1e-6 * abs(np.array(hist[1:]))).all(), diffs.min()
    assert hist[-1] > hist[0] + 10
    ll_true = float(K.log_likelihood(true, yf, uf, lengths).sum())
    # ML on 340 frames beats the true parameters by about half the number of free parameters
    assert hist[-1] > ll_true - 5
    assert hist[-1] < ll_true + 60
    iso, hist_iso = K.em_fit(start, yf, uf, lengths, iters=10, noise="isotropic")
    assert np.ptp(iso.R_diag) == 0
    assert (np.diff(hist_iso[1:]) >= -1e-6 * abs(np.array(hist_iso[2:]))).all()


def test_bad_shapes_are_named() -> None:
    rng = np.random.default_rng(0)
    params = random_params(rng)
    with pytest.raises(ValueError, match="y must be"):
        K.kalman_filter(params, np.zeros((2, 3, 4)), np.zeros((2, 3, 1)))
    with pytest.raises(ValueError, match="u must be"):
        K.kalman_filter(params, np.zeros((2, 3, 5)), np.zeros((2, 4, 1)))
    with pytest.raises(ValueError, match="lengths"):
        K.kalman_filter(params, np.zeros((2, 3, 5)), np.zeros((2, 3, 1)), np.array([0, 3]))


def test_the_step_filter_is_the_batch_filter_one_step_at_a_time(system) -> None:
    """`StepFilter` (the online Kalman rows' constant-cost step) against `kalman_filter`."""
    params, u, y = system
    res = K.kalman_filter(params, y, u)
    kf = K.StepFilter(params)
    for i in range(y.shape[0]):
        kf.reset()
        for t in range(y.shape[1]):
            mean, cov = kf.step(y[i, t], None if t == 0 else u[i, t - 1])
            np.testing.assert_allclose(mean, res.means[i, t], atol=1e-12, rtol=0)
            np.testing.assert_allclose(cov, res.covs[i, t], atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="needs the previous control"):
        kf.step(y[0, 0], None)


def test_smoother_and_em_with_missing_observations(system) -> None:
    """Missing steps: the smoother equals the dense conditional on the observed steps alone,
    the E-step's statistics skip those frames for the observation model, EM climbs the
    likelihood of the observed frames, and all True is the unmasked path exactly."""
    params, u, y = system
    n, t_total, p = y.shape
    d = params.latent_dim
    rng = np.random.default_rng(5)
    observed = rng.random((n, t_total)) > 0.35
    observed[0, 0] = False
    filt = K.kalman_filter(params, y, u, observed=observed)
    sm = K.rts_smoother(params, filt, observed=observed)
    for i in range(n):
        mean, cov = dense_joint(params, u[i])
        seen = np.flatnonzero(observed[i])
        obs_idx = np.concatenate([t_total * d + t * p + np.arange(p) for t in seen])
        m, c = condition(mean, cov, obs_idx, y[i, seen].ravel(), np.arange(t_total * d))
        np.testing.assert_allclose(sm.means[i], m.reshape(t_total, d), atol=1e-8)
        for t in range(t_total):
            blk = slice(t * d, (t + 1) * d)
            np.testing.assert_allclose(sm.covs[i, t], c[blk, blk], atol=1e-8)
            if t > 0:
                prev = slice((t - 1) * d, t * d)
                np.testing.assert_allclose(sm.cross_covs[i, t], c[blk, prev], atol=1e-8)
    lengths = np.full(n, t_total)
    flat_y, flat_u, flat_seen = y.reshape(-1, p), u.reshape(n * t_total, -1), observed.ravel()
    st, syy, _ = K.em_statistics(params, flat_y, flat_u, lengths, observed=flat_seen)
    assert st.n_frames == int(observed.sum()) and st.n_pairs == n * (t_total - 1)
    np.testing.assert_allclose(syy, (flat_y[flat_seen] ** 2).sum(0))
    _, history = K.em_fit(params, flat_y, flat_u, lengths, iters=4, observed=flat_seen)
    assert all(b >= a - 1e-6 for a, b in zip(history, history[1:], strict=False)), history
    every = np.ones(n * t_total, dtype=bool)
    full, _ = K.em_step(params, flat_y, flat_u, lengths)
    same, _ = K.em_step(params, flat_y, flat_u, lengths, observed=every)
    np.testing.assert_array_equal(full.A, same.A)
    np.testing.assert_array_equal(full.R_diag, same.R_diag)


def test_q_floor_raises_only_the_small_eigenvalues() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    q = a @ np.diag([1e-7, 1e-6, 0.1, 1.0]) @ a.T
    params = K.LGSSMParams(
        A=np.eye(4), B=np.zeros((4, 1)), Q=q, C=np.eye(2, 4), c=np.zeros(2),
        R_diag=np.ones(2), mu0=np.zeros(4), P0=np.eye(4),
    )  # fmt: skip
    assert K.with_q_floor(params, 0.0) is params
    w_old, w_new = np.linalg.eigvalsh(q), np.linalg.eigvalsh(K.with_q_floor(params, 1e-3).Q)
    np.testing.assert_allclose(w_new, np.maximum(w_old, 1e-3), rtol=1e-9, atol=1e-12)
