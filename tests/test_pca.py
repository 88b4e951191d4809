"""The PCA floor (latentbench.estimators.pca) on synthetic frames with a known linear latent."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from latentbench.data import SplitData
from latentbench.errors import UsageError, WorkError
from latentbench.estimators import pca
from latentbench.estimators.base import Observations
from latentbench.estimators.pca import PCAEstimator, fit_linear_dynamics

A_TRUE = np.array([[0.95, 0.10, 0.00], [-0.10, 0.95, 0.00], [0.00, 0.05, 0.90]])
B_TRUE = np.array([[0.05], [0.00], [0.08]])
C_TRUE = np.array([0.01, -0.02, 0.00])


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Tiny matrices: one thread is faster than two contending ones (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _latents(lengths: list[int], seed: int, spread: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Episodes of the known linear system, each from a random start.

    Returns:
        z (F, 3) float64 and controls (F, 1) in {-1, +1}, 0 after each episode's last frame.
    """
    rng = np.random.default_rng(seed)
    zs, us = [], []
    for n in lengths:
        z = np.empty((n, 3))
        u = rng.choice([-1.0, 1.0], size=(n, 1))
        u[-1] = 0.0
        z[0] = rng.uniform(-spread, spread, 3)
        for t in range(n - 1):
            z[t + 1] = A_TRUE @ z[t] + B_TRUE[:, 0] * u[t, 0] + C_TRUE
        zs.append(z)
        us.append(u)
    return np.concatenate(zs), np.concatenate(us)


def _split(z: np.ndarray, u: np.ndarray, lengths: list[int], seed: int = 0) -> SplitData:
    """Frames (F, 1, 8, 8) uint8 = clamp(0.5 + z @ W) quantized: an exact linear image of z."""
    w = np.random.default_rng(100 + seed).normal(0.0, 0.12, (3, 64))
    frames = np.clip(0.5 + z @ w, 0.0, 1.0)
    images = torch.from_numpy(np.round(frames * 255).astype(np.uint8)).view(-1, 1, 8, 8)
    return SplitData(
        images=images,
        controls=torch.from_numpy(u.astype(np.float32)),
        lengths=torch.tensor(lengths, dtype=torch.int64),
        name="train",
    )


def _r2_after_affine_probe(means: np.ndarray, target: np.ndarray) -> np.ndarray:
    """R^2 per target dim of the least-squares affine map means (n, d) -> target (n, k)."""
    x = np.c_[means, np.ones(len(means))]
    w, *_ = np.linalg.lstsq(x, target, rcond=None)
    resid = target - x @ w
    return 1.0 - resid.var(0) / target.var(0)


@pytest.fixture(scope="module")
def synthetic() -> tuple[SplitData, np.ndarray, list[int]]:
    lengths = [120, 80, 100, 150, 90, 110, 100, 130]
    z, u = _latents(lengths, seed=0)
    return _split(z, u, lengths), z, lengths


@pytest.fixture(scope="module")
def fitted(synthetic) -> PCAEstimator:
    split, _, _ = synthetic
    est = PCAEstimator(components=3, ridge=0.0)
    est.fit(split, split, seed=0, device="cpu")
    return est


def test_pca_recovers_a_linear_latent(synthetic, fitted) -> None:
    split, z, _ = synthetic
    out = fitted.filter(split.episode(3), seed=0)
    assert out.means.shape == (1, 150, 3) and out.means.dtype == torch.float32
    assert out.covariances is None and out.particles is None and out.log_evidence is None
    # Across all train frames (one trajectory per episode, concatenated).
    means = torch.cat([fitted.filter(split.episode(i), seed=0).means[0] for i in range(8)])
    r2 = _r2_after_affine_probe(means.numpy(), z)
    assert (r2 > 0.999).all(), r2
    assert 0.999 < fitted.extra_columns()["pca_explained_var"] <= 1.0


def test_dynamics_fit_recovers_known_a_and_b() -> None:
    lengths = [60, 40, 80]
    z, u = _latents(lengths, seed=1)
    a, b, c = fit_linear_dynamics(
        torch.from_numpy(z), torch.from_numpy(u), torch.tensor(lengths), ridge=0.0
    )
    np.testing.assert_allclose(a.numpy(), A_TRUE, atol=1e-8)
    np.testing.assert_allclose(b.numpy(), B_TRUE, atol=1e-8)
    np.testing.assert_allclose(c.numpy(), C_TRUE, atol=1e-8)
    # The default (relative) ridge shrinks [A B] only slightly, whatever the latent's scale.
    a_r, b_r, _ = fit_linear_dynamics(
        torch.from_numpy(z), torch.from_numpy(u), torch.tensor(lengths), ridge=1e-3
    )
    assert 1e-5 < np.abs(a_r.numpy() - A_TRUE).max() < 5e-3
    assert np.abs(b_r.numpy() - B_TRUE).max() < 1e-3


def _roll_from(z0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The known system rolled from z0 (3,) with controls u (n, 1): (n, 3)."""
    z = np.empty((len(u), 3))
    z[0] = z0
    for t in range(len(u) - 1):
        z[t + 1] = A_TRUE @ z[t] + B_TRUE[:, 0] * u[t, 0] + C_TRUE
    return z


def test_dynamics_fit_never_crosses_episodes() -> None:
    # The second episode starts far from where the first ends: a pair across the junction
    # would be an outlier of size ~50 and corrupt the fit.
    z1, u1 = _latents([50], seed=2)
    _, u2 = _latents([50], seed=3)
    z2 = _roll_from(np.full(3, 50.0), u2)
    z, u = np.concatenate([z1, z2]), np.concatenate([u1, u2])
    args = (torch.from_numpy(z), torch.from_numpy(u))
    a, b, _ = fit_linear_dynamics(*args, torch.tensor([50, 50]), ridge=0.0)
    np.testing.assert_allclose(a.numpy(), A_TRUE, atol=1e-8)
    np.testing.assert_allclose(b.numpy(), B_TRUE, atol=1e-8)
    a_cross, _, _ = fit_linear_dynamics(*args, torch.tensor([100]), ridge=0.0)
    assert np.abs(a_cross.numpy() - A_TRUE).max() > 0.05  # the junction would corrupt it


def test_estimator_fit_never_crosses_episodes() -> None:
    # Two image episodes, from latent -0.8 and from +0.8: crossing the junction would bias A.
    _, u1 = _latents([100], seed=5)
    _, u2 = _latents([100], seed=6)
    z = np.concatenate([_roll_from(np.full(3, -0.8), u1), _roll_from(np.full(3, 0.8), u2)])
    split = _split(z, np.concatenate([u1, u2]), [100, 100])
    merged = SplitData(split.images, split.controls, torch.tensor([200]))
    true_eig = np.sort_complex(np.linalg.eigvals(A_TRUE))

    def eig_error(data: SplitData) -> float:
        est = PCAEstimator(components=3, ridge=0.0)
        est.fit(data, data, seed=0, device="cpu")
        eig = np.sort_complex(np.linalg.eigvals(est.dynamics_matrices()[0]))
        return float(np.abs(eig - true_eig).max())

    assert eig_error(split) < 2e-3
    assert eig_error(merged) > 5e-3  # what a fit across the junction would give


def test_estimator_dynamics_are_similar_to_the_true_ones(fitted) -> None:
    a, b = fitted.dynamics_matrices()
    assert a.shape == (3, 3) and b.shape == (3, 1) and a.dtype == np.float64
    eig = np.sort_complex(np.linalg.eigvals(a))
    np.testing.assert_allclose(eig, np.sort_complex(np.linalg.eigvals(A_TRUE)), atol=2e-3)


def test_predict_rolls_the_fitted_dynamics(synthetic, fitted) -> None:
    split, _, _ = synthetic
    obs = split.segments(50)
    out = fitted.filter(obs, seed=0)
    assert out.predict is not None
    n = obs.n_traj
    a, b = (torch.from_numpy(m) for m in fitted.dynamics_matrices())
    c = fitted._dynamics()[2]
    for k in (1, 10, 49):
        assert out.predict(k).shape == (n, 50 - k, 3)
    one = out.means.double()[:, :-1] @ a.T + obs.controls.double()[:, :-1] @ b.T + c
    np.testing.assert_allclose(out.predict(1).numpy(), one.float().numpy(), rtol=1e-5, atol=1e-6)
    assert torch.equal(out.predict(0), out.means)
    with pytest.raises(UsageError):
        out.predict(51)


def test_stack_two_doubles_the_input_and_duplicates_the_first_frame(synthetic) -> None:
    split, _, _ = synthetic
    est = PCAEstimator(components=4, stack=2)
    est.fit(split, split, seed=0, device="cpu")
    assert est.feature_dim == 2 * 64
    obs = split.episode(0)
    dup = Observations(
        images=torch.cat((obs.images[:, :1], obs.images), 1),
        controls=torch.cat((obs.controls[:, :1], obs.controls), 1),
    )
    m = est.filter(obs, seed=0).means
    m_dup = est.filter(dup, seed=0).means
    assert m.shape == (1, 120, 4)
    # Feature at t = 0 is [f0, f0], the same as the duplicated trajectory's t = 1, and so on.
    torch.testing.assert_close(m_dup[:, 1:], m, rtol=0, atol=1e-5)
    single = PCAEstimator(components=4)
    single.fit(split, split, seed=0, device="cpu")
    assert single.feature_dim == 64


def test_subsample_is_seeded(synthetic, monkeypatch) -> None:
    split, _, _ = synthetic
    monkeypatch.setattr(pca, "MAX_FIT_FRAMES", 300)

    def means(seed: int) -> torch.Tensor:
        est = PCAEstimator(components=3)
        est.fit(split, split, seed=seed, device="cpu")
        return est.filter(split.episode(0), seed=0).means

    assert torch.equal(means(1), means(1))
    assert not torch.equal(means(1), means(2))


def test_bad_use() -> None:
    lengths = [20, 20]
    z, u = _latents(lengths, seed=4)
    split = _split(z, u, lengths)
    with pytest.raises(UsageError, match="components"):
        PCAEstimator(components=65).fit(split, split, seed=0, device="cpu")
    with pytest.raises(UsageError, match="stack"):
        PCAEstimator(stack=3)
    with pytest.raises(WorkError, match="before fit"):
        PCAEstimator().filter(split.episode(0), seed=0)
    with pytest.raises(WorkError, match="before fit"):
        PCAEstimator().dynamics_matrices()


def test_streamed_fit_equals_dense_fit(synthetic, monkeypatch) -> None:
    split, _, _ = synthetic

    def means() -> torch.Tensor:
        est = PCAEstimator(components=3, stack=2)
        est.fit(split, split, seed=0, device="cpu")
        return est.filter(split.episode(1), seed=0).means

    dense = means()
    monkeypatch.setattr(pca, "_DENSE_BYTES", 0)
    torch.testing.assert_close(means(), dense, rtol=0, atol=1e-5)
