"""The sparse second-order model of the codes and its EM (latentbench.methods.sindy_ae.ssm)."""

from __future__ import annotations

import numpy as np
import pysindy as ps
import pytest

from latentbench import kalman
from latentbench.errors import UsageError
from latentbench.methods.sindy_ae import ssm

DT = 0.05
#: (L, p) true Xi in term order [1, z0, z1, z0', z1', u]: a damped spring on z0 driven by u, a
#: pendulum-like z1 pushed by z0 and by -u
XI_TRUE = np.array([[0.0, 0.0], [-4.0, 1.5], [0.0, -3.0], [-0.8, 0.0], [0.0, -0.5], [6.0, -4.0]])


def _simulate(n_ep: int, steps: int, seed: int, r: float = 1e-3) -> tuple[list, list, list]:
    """Codes (explicit Euler of XI_TRUE, small process noise, code noise of variance r)."""
    rng = np.random.default_rng(seed)
    codes, controls, states = [], [], []
    for _ in range(n_ep):
        z, v = rng.normal(0, 0.5, 2), rng.normal(0, 0.5, 2)
        u = rng.choice([-1.0, 1.0])
        zs, us, ss = [], [], []
        for _ in range(steps):
            u = -u if rng.random() < 0.1 else u
            zs.append(z + rng.normal(0, np.sqrt(r), 2))
            us.append([u])
            ss.append(np.concatenate([z, v]))
            theta = np.concatenate([[1.0], z, v, [u]])
            z, v = z + DT * v, v + DT * theta @ XI_TRUE + rng.normal(0, 0.01, 2)
        codes.append(np.array(zs))
        controls.append(np.array(us))
        states.append(np.array(ss))
    return codes, controls, states


def test_to_lgssm_steps_the_explicit_euler_model() -> None:
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(6, 2))
    params = ssm.to_lgssm(xi, np.ones(4), np.ones(2), np.zeros(4), np.eye(4), DT)
    s, u = rng.normal(size=4), 0.7
    theta = np.concatenate([[1.0], s, [u]])
    expect = np.concatenate([s[:2] + DT * s[2:], s[2:] + DT * theta @ xi])
    got = params.A @ s + params.B[:, 0] * u + params.drift
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(params.C, np.eye(2, 4))


def test_stlsq_matches_pysindy() -> None:
    # the M-step's thresholded least squares on (gram, rhs) against pysindy's STLSQ on the data
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 6))
    coef = np.array([0.0, 2.0, 0.0, -0.3, 0.05, 1.0])
    y = x @ coef + 0.05 * rng.normal(size=500)
    ours, keep = ssm._stlsq(x.T @ x, x.T @ y, np.ones(6, dtype=bool), 0.1)
    opt = ps.STLSQ(threshold=0.1, alpha=0.0, max_iter=50).fit(x, y[:, None])
    np.testing.assert_allclose(ours, opt.coef_[0], rtol=0, atol=1e-8)
    np.testing.assert_array_equal(keep, np.abs(opt.coef_[0]) > 0)
    assert keep.tolist() == [False, True, False, True, False, True]


def test_em_never_lowers_the_likelihood_with_a_fixed_mask() -> None:
    codes, controls, _ = _simulate(20, 80, 0)
    _, _, mask, hist, _ = ssm.fit_sparse_ssm(
        codes, controls, DT, em_iters=15, threshold=0.3, threshold_start=15, r_floor=1e-6
    )
    assert mask.all() and len(hist) == 16
    assert np.all(np.diff(hist) >= -1e-8 * np.abs(hist[1:])), np.diff(hist)
    assert hist[-1] > hist[0] + 1.0


def test_em_with_stlsq_recovers_the_active_terms_and_the_state() -> None:
    codes, controls, states = _simulate(40, 100, 1)
    params, xi, mask, _, _ = ssm.fit_sparse_ssm(
        codes, controls, DT, em_iters=40, threshold=0.3, threshold_start=20, r_floor=1e-6
    )
    np.testing.assert_array_equal(mask, XI_TRUE != 0)
    np.testing.assert_allclose(xi, XI_TRUE, atol=0.15 * np.abs(XI_TRUE).max())
    assert np.all(np.sign(xi) == np.sign(XI_TRUE))
    # the Kalman filter of the fitted model recovers the rates the codes do not show
    lengths = np.array([len(c) for c in codes])
    res = kalman.kalman_filter(
        params,
        kalman.pad(np.concatenate(codes), lengths),
        kalman.pad(np.concatenate(controls), lengths),
        lengths,
    )
    est = kalman.unpad(res.means, lengths)[:, 2:]
    true = np.concatenate(states)[:, 2:]
    r2 = 1 - ((est - true) ** 2).sum(0) / ((true - true.mean(0)) ** 2).sum(0)
    assert r2.min() > 0.9, r2
    assert params.R_diag.max() < 3e-3  # the code noise (1e-3) is found, not absorbed


def test_equations_and_bad_input() -> None:
    eqs = ssm.format_equations(XI_TRUE)
    assert eqs[0] == "(z0)'' = -4.000 z0 + -0.800 z0' + 6.000 u"
    assert eqs[1] == "(z1)'' = 1.500 z0 + -3.000 z1 + -0.500 z1' + -4.000 u"
    assert ssm.term_names(1) == ["1", "z0", "z0'", "u"]
    with pytest.raises(UsageError, match="second difference"):
        ssm.init_sparse_ssm([np.zeros((3, 2))], [np.zeros((3, 1))], DT, r_floor=1e-3)


def test_smoothed_start_removes_the_damping_bias_of_raw_differences() -> None:
    # noisy codes (variance 1e-2): raw differences share the noise of a_{t+1} between z'_t and
    # z'_{t+1} - z'_t, which reads as strong damping; the dense model's smoother removes most
    codes, controls, _ = _simulate(40, 100, 3, r=1e-2)
    _, raw = ssm.init_sparse_ssm(codes, controls, DT, r_floor=1e-6)
    _, smooth = ssm.init_sparse_ssm(codes, controls, DT, r_floor=1e-6, smooth_iters=30)
    rates = [3, 4]  # the z' rows of Xi
    assert raw[rates].min() < -15 * np.abs(XI_TRUE[rates]).max()
    err_raw = np.abs(raw - XI_TRUE).sum()
    err_smooth = np.abs(smooth - XI_TRUE).sum()
    assert err_smooth < 0.4 * err_raw, (err_smooth, err_raw)


def test_several_starts_keep_the_fit_with_the_highest_code_likelihood() -> None:
    codes, controls, _ = _simulate(10, 60, 2)
    kw = dict(em_iters=8, threshold=0.3, threshold_start=4, r_floor=1e-6)
    both = ssm.fit_sparse_ssm(codes, controls, DT, starts=("smooth", "raw"), **kw)
    single = {
        a: ssm.fit_sparse_ssm(codes, controls, DT, starts=(a,), **kw) for a in ("smooth", "raw")
    }
    assert both.final == {a: f.history[-1] for a, f in single.items()}
    assert both.final["smooth"] != both.final["raw"]  # the two starts end in different fits
    winner = max(single, key=lambda a: single[a].history[-1])
    assert both.start == winner
    np.testing.assert_array_equal(both.xi, single[winner].xi)
    assert both.history == single[winner].history
    with pytest.raises(UsageError, match="EM starts"):
        ssm.fit_sparse_ssm(codes, controls, DT, starts=("dense",), **kw)


@pytest.mark.parametrize("start", ["smooth", "raw"])
def test_missing_codes_are_skipped_and_the_terms_still_found(start) -> None:
    """30% of the codes missing: whatever they hold is never read (two fills, one fit) and the
    sparse EM still finds the active terms from the observed ones."""
    codes, controls, _ = _simulate(40, 100, 1)
    rng = np.random.default_rng(2)
    observed = [rng.random(len(a)) > 0.3 for a in codes]
    kw = dict(em_iters=40, threshold=0.3, threshold_start=20, r_floor=1e-6, starts=(start,))
    fits = []
    for fill in (0.0, 1e3):
        filled = [np.where(seen[:, None], a, fill) for a, seen in zip(codes, observed, strict=True)]
        fits.append(ssm.fit_sparse_ssm(filled, controls, DT, observed=observed, **kw))
    np.testing.assert_array_equal(fits[0].xi, fits[1].xi)
    assert fits[0].history == fits[1].history
    np.testing.assert_array_equal(fits[0].mask, XI_TRUE != 0)
    np.testing.assert_allclose(fits[0].xi, XI_TRUE, atol=0.15 * np.abs(XI_TRUE).max())
