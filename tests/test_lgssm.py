"""The lgssm estimator: recovery of a known linear-Gaussian system lifted to pixels, exact
evidence, EM monotonicity, and its use on a real dataset."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from conftest import with_gaps
from latentbench import kalman as K
from latentbench.data import SplitData, load_dataset
from latentbench.dequant import dequantize
from latentbench.errors import UsageError, WorkError
from latentbench.estimators.base import Observations
from latentbench.estimators.lgssm import LGSSMEstimator

SIDE = 8  # 8 x 8 = 64 pixels
DT = 0.1


def true_system(rng: np.random.Generator) -> K.LGSSMParams:
    """A second-order system: positions p (2) and velocities v (2); the pixels see p only."""
    a = np.eye(4)
    a[:2, 2:] = DT * np.eye(2)
    a[2:, :2] = -3.0 * DT * np.array([[1.0, 0.2], [-0.2, 1.5]])
    a[2:, 2:] = 0.9 * np.eye(2)
    b = np.array([[0.0], [0.0], [0.1], [-0.07]])
    q = np.diag([1e-6, 1e-6, 4e-3, 4e-3])
    c_pos = rng.normal(size=(SIDE * SIDE, 2)) * 0.06
    return K.LGSSMParams(
        A=a,
        B=b,
        Q=q,
        C=np.concatenate((c_pos, np.zeros((SIDE * SIDE, 2))), 1),
        c=np.full(SIDE * SIDE, 0.5),
        R_diag=rng.uniform(3e-4, 5e-4, size=SIDE * SIDE),
        mu0=np.zeros(4),
        P0=np.diag([0.5, 0.5, 0.1, 0.1]),
        drift=np.zeros(4),
    )


def simulate(params: K.LGSSMParams, n: int, t: int, rng: np.random.Generator):
    """Controls (n, t, 1) and uint8 frames (n, t, 1, SIDE, SIDE) quantized from y = C x + c + e."""
    u = rng.choice([-1.0, 1.0], size=(n, t, 1))
    x = np.zeros((n, t, 4))
    x[:, 0] = rng.multivariate_normal(params.mu0, params.P0, size=n)
    for s in range(1, t):
        q = rng.multivariate_normal(np.zeros(4), params.Q, size=n)
        x[:, s] = x[:, s - 1] @ params.A.T + u[:, s - 1] @ params.B.T + q
    y = x @ params.C.T + params.c + rng.normal(size=(n, t, SIDE * SIDE)) * np.sqrt(params.R_diag)
    assert 0.0 < y.min() and y.max() < 1.0  # no clipping: quantization is the only change
    images = np.floor(y * 256).astype(np.uint8).reshape(n, t, 1, SIDE, SIDE)
    return u, images


@pytest.fixture(scope="module")
def synthetic():
    rng = np.random.default_rng(5)
    params = true_system(rng)
    u, images = simulate(params, 40, 100, rng)
    train = SplitData(
        images=torch.from_numpy(images.reshape(-1, 1, SIDE, SIDE)),
        controls=torch.from_numpy(u.reshape(-1, 1)).float(),
        lengths=torch.full((40,), 100, dtype=torch.long),
    )
    tu, timages = simulate(params, 10, 100, rng)
    test = Observations(images=torch.from_numpy(timages), controls=torch.from_numpy(tu).float())
    return params, train, test


def _reference(params: K.LGSSMParams, test: Observations, seed: int) -> K.FilterResult:
    """The true model's exact filter on the same dequantized frames the estimator sees.

    floor(256 y) + U differs from 256 y by the difference of two uniforms (variance 2/12 in
    pixel levels), so the true model of the dequantized frames has R + 2 / (12 * 256^2).
    """
    y = dequantize(test.images.flatten(2), torch.Generator().manual_seed(seed)).double()
    deq = K.LGSSMParams(**{**params.__dict__, "R_diag": params.R_diag + 2 / (12 * 256.0**2)})
    return K.kalman_filter(deq, y.numpy(), test.controls.double().numpy())


def _affine_r2(z: np.ndarray, target: np.ndarray) -> np.ndarray:
    """R^2 per target dim of the least-squares affine map z (n, d) -> target (n, k)."""
    design = np.concatenate((z, np.ones((len(z), 1))), 1)
    w = np.linalg.lstsq(design, target, rcond=None)[0]
    res = target - design @ w
    return 1 - res.var(0) / target.var(0)


def _bpd(log_lik: np.ndarray, steps: int) -> float:
    return float(
        -(log_lik.sum() / (len(log_lik) * steps * SIDE * SIDE) - math.log(256)) / math.log(2)
    )


@pytest.mark.parametrize(
    ("kw", "bpd_tol"),
    [
        # EM on the pixels is ML for the true model class: ~300 fitted numbers from 256k pixel
        # values cost about 150 nats over 4000 frames, ~0.001 bits/dim on held-out data
        # (measured 0.0015 after 60 iterations; a wrong Woodbury or determinant term is off by
        # far more, see test_kalman)
        ({"space": "pixels", "noise": "diag"}, 0.005),
        # EM on the PCA codes, lifted: the code noise absorbs V^T R V, not quite diagonal, and
        # the pixel noise is the PCA residual's (measured 0.0056)
        ({"space": "codes", "noise": "diag"}, 0.012),
    ],
)
def test_recovers_a_linear_gaussian_system_lifted_to_pixels(synthetic, kw, bpd_tol) -> None:
    params, train, test = synthetic
    est = LGSSMEstimator(latent_dim=4, em_iters=60, **kw)
    est.fit(train, train, seed=0, device="cpu")
    out = est.filter(test, seed=7)
    ref = _reference(params, test, seed=7)
    burn = 5
    z = out.means[:, burn:].reshape(-1, 4).numpy()
    r2 = _affine_r2(z, ref.means[:, burn:].reshape(-1, 4))
    assert (r2 > 0.99).all(), r2
    bpd_fit, bpd_true = _bpd(out.log_evidence.numpy(), 100), _bpd(ref.log_lik, 100)
    assert abs(bpd_fit - bpd_true) < bpd_tol, (bpd_fit, bpd_true)
    hist = np.array(est.history)
    assert (np.diff(hist) >= -1e-6 * np.abs(hist[1:])).all(), np.diff(hist).min()
    assert out.covariances is not None and out.covariances.shape == (10, 100, 4, 4)
    a, b = est.dynamics_matrices()
    assert a.shape == (4, 4) and b.shape == (4, 1)
    # the learned dynamics are similar to the true ones (same eigenvalues)
    ev = np.sort_complex(np.linalg.eigvals(a))
    ev_true = np.sort_complex(np.linalg.eigvals(params.A))
    np.testing.assert_allclose(ev, ev_true, atol=0.03)


def test_isotropic_codes_model_has_an_exact_factorized_evidence(synthetic) -> None:
    """space=codes, noise=isotropic: the evidence equals a dense pixel model's Kalman filter
    (codes model lifted with noise V R_z V^T + r (I - V V^T), built here densely), started from
    the estimator's filtering prior."""
    _, train, test = synthetic
    est = LGSSMEstimator(latent_dim=4, em_iters=5, noise="isotropic")
    est.fit(train, train, seed=0, device="cpu")
    sub = Observations(test.images[:3, :20], test.controls[:3, :20])
    out = est.filter(sub, seed=3)
    basis, mean = est._pca
    mu0, p0 = est._prior
    dyn, r = K.LGSSMParams(**{**est.dynamics.__dict__, "mu0": mu0, "P0": p0}), est._r_perp
    y = dequantize(sub.images.flatten(2), torch.Generator().manual_seed(3)).double().numpy()
    cov_noise = basis @ np.diag(dyn.R_diag) @ basis.T + r * (np.eye(64) - basis @ basis.T)
    # whiten the dense noise so that the reference filter has identity (diagonal) noise
    chol = np.linalg.cholesky(cov_noise)
    inv = np.linalg.inv(chol)
    white = K.LGSSMParams(
        **{
            **dyn.__dict__,
            "C": inv @ basis @ dyn.C,
            "c": inv @ (mean + basis @ dyn.c),
            "R_diag": np.ones(64),
        }
    )
    ref = K.kalman_filter(white, y @ inv.T, sub.controls.double().numpy())
    logdet = 2 * np.log(np.diag(chol)).sum()
    # the dense whitening (noise condition number ~1e3) loses ~1e-8 relative, thread-dependent;
    # a wrong term in the factorized evidence is off by nats, not 1e-3
    np.testing.assert_allclose(
        out.log_evidence.numpy(), ref.log_lik - 20 * logdet / 2, rtol=0, atol=1e-3
    )
    np.testing.assert_allclose(out.means.numpy(), ref.means, atol=1e-8)


@pytest.fixture(scope="module")
def tiny_fit(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    train, test = ds.split("train").without_states(), ds.split("test").segments(20)
    est = LGSSMEstimator(latent_dim=8, em_iters=3)
    est.fit(train, train, seed=1, device="cpu")
    return est, test.without_states()


def test_filter_on_real_frames(tiny_fit) -> None:
    est, obs = tiny_fit
    out = est.filter(obs, seed=2)
    out.validate(obs.n_traj, obs.n_steps)
    assert out.means.shape == (obs.n_traj, 20, 8)
    assert out.log_evidence is not None and torch.isfinite(out.log_evidence).all()
    assert out.predict is not None and out.predict(5).shape == (obs.n_traj, 15, 8)
    again = est.filter(obs, seed=2)
    torch.testing.assert_close(again.means, out.means, rtol=0, atol=0)
    other = est.filter(obs, seed=3)
    assert not torch.equal(other.log_evidence, out.log_evidence)  # dequantization is seeded
    cols = est.extra_columns()
    assert 0 < cols["lgssm_train_bpd"] < 8 and cols["lgssm_em_gain"] >= 0


def test_predict_rolls_the_fitted_dynamics(tiny_fit) -> None:
    est, obs = tiny_fit
    out = est.filter(obs, seed=2)
    dyn = est.dynamics
    z = out.means.numpy()
    u = obs.controls.double().numpy()
    step = z[:, :-1] @ dyn.A.T + u[:, :-1] @ dyn.B.T + dyn.drift
    np.testing.assert_allclose(out.predict(1).numpy(), step, atol=1e-10)


def test_bad_use(tiny_fit) -> None:
    with pytest.raises(UsageError, match="even"):
        LGSSMEstimator(latent_dim=3)
    with pytest.raises(UsageError, match="em_iters"):
        LGSSMEstimator(em_iters=-1)
    with pytest.raises(UsageError, match="must be one of"):
        LGSSMEstimator(space="latent")
    obs = tiny_fit[1]
    with pytest.raises(WorkError, match="before fit"):
        LGSSMEstimator().filter(obs, seed=0)
    small = Observations(obs.images[..., :16, :16], obs.controls)
    with pytest.raises(UsageError, match="pixel frames"):
        tiny_fit[0].filter(small, seed=0)


@pytest.mark.parametrize("space", ["pixels", "codes"])
def test_missing_train_frames_are_never_fitted(synthetic, space) -> None:
    """40% of the train frames missing: zeros or noise in them fit the same model (PCA, the
    start and the noise from the observed frames, EM skipping the rest)."""
    _, train, test = synthetic
    outs, hists = [], []
    for fill in ("zeros", "noise"):
        est = LGSSMEstimator(latent_dim=4, em_iters=5, space=space)
        est.fit(with_gaps(train, fill), train, seed=0, device="cpu")
        outs.append(est.filter(test, seed=7))
        hists.append(est.history)
    torch.testing.assert_close(outs[0].means, outs[1].means, rtol=0, atol=0)
    assert hists[0] == hists[1]


def test_missing_train_frames_still_give_the_true_dynamics(synthetic) -> None:
    params, train, _ = synthetic
    est = LGSSMEstimator(latent_dim=4, em_iters=60)
    est.fit(with_gaps(train, "zeros"), train, seed=0, device="cpu")
    ev = np.sort_complex(np.linalg.eigvals(est.dynamics_matrices()[0]))
    np.testing.assert_allclose(ev, np.sort_complex(np.linalg.eigvals(params.A)), atol=0.03)
