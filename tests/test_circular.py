"""`latentbench.circular`: wrapping, the circular targets, the angle error and the exact
Gaussian moments of (cos, sin), and `score` on a task whose pole rotates."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from latentbench.circular import (
    CIRCULAR_NAMES,
    angle_error_deg,
    circular_targets,
    gaussian_circular_moments,
    probed_angle,
    wrap_angle,
)
from latentbench.datatypes import FilterOutput
from latentbench.errors import UsageError
from latentbench.scoring import score


def test_wrap_angle_lands_in_minus_pi_to_pi() -> None:
    theta = np.array([0.0, math.pi, -math.pi, 3 * math.pi + 0.1, -7.0, 2 * math.pi])
    w = wrap_angle(theta)
    assert ((w >= -math.pi) & (w < math.pi)).all()
    np.testing.assert_allclose(np.cos(w), np.cos(theta), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(theta), atol=1e-12)


def test_targets_and_angle_round_trip() -> None:
    states = np.array([[0.5, -1.0, 2.5 + 4 * math.pi, 3.0], [0.0, 0.0, -3.0, 0.0]])
    t = circular_targets(states)
    assert t.shape == (2, 5)
    np.testing.assert_array_equal(t[:, [0, 1, 4]], states[:, [0, 1, 3]])
    np.testing.assert_allclose(probed_angle(t), wrap_angle(states[:, 2]), atol=1e-12)
    with pytest.raises(UsageError):
        circular_targets(np.zeros((3, 5)))


def test_angle_error_is_circular_and_in_degrees() -> None:
    true = circular_targets(np.array([[0, 0, math.radians(179), 0], [0, 0, 0.0, 0]]))
    pred = circular_targets(np.array([[0, 0, math.radians(-179), 0], [0, 0, math.radians(10), 0]]))
    # 2 degrees across the wrap (not 358), 10 degrees plainly; the probe's radius is irrelevant
    assert angle_error_deg(pred * np.array([1, 1, 0.3, 0.3, 1]), true) == pytest.approx(6.0)
    assert angle_error_deg(true, true) == pytest.approx(0.0, abs=1e-12)


def test_gaussian_moments_match_monte_carlo() -> None:
    rng = np.random.default_rng(0)
    mean = np.array([0.3, -0.2, 2.9, 1.0])
    a = rng.normal(size=(4, 4)) * 0.3
    cov = a @ a.T + np.diag([0.01, 0.02, 0.25, 0.05])
    m5, c5 = gaussian_circular_moments(mean, cov)
    draws = circular_targets(rng.multivariate_normal(mean, cov, size=400_000))
    np.testing.assert_allclose(m5, draws.mean(0), atol=4e-3)
    np.testing.assert_allclose(c5, np.cov(draws.T), atol=5e-3)
    assert np.linalg.eigvalsh(c5).min() > 1e-4  # full rank, unlike J P J^T


def _trajectories(n: int, t: int, seed: int) -> np.ndarray:
    """(N, T, 4) states whose pole turns several times."""
    rng = np.random.default_rng(seed)
    s = np.cumsum(rng.normal(size=(n, t, 4)) * 0.05, axis=1)
    s[..., 2] = np.cumsum(rng.normal(0.3, 0.05, size=(n, t)), axis=1)
    return s


def test_score_on_circular_targets() -> None:
    train, test = _trajectories(6, 40, 1), _trajectories(6, 40, 2)
    exact = [FilterOutput(means=torch.from_numpy(circular_targets(s))) for s in (train, test)]
    row, probe = score(exact[0], circular_targets(train), exact[1], circular_targets(test),
                       burn_in=5, n_pixels=64, names=CIRCULAR_NAMES)  # fmt: skip
    for name in CIRCULAR_NAMES:
        assert row[f"r2_{name}"] == pytest.approx(1.0, abs=1e-6)
    assert row["angle_err_deg"] == pytest.approx(0.0, abs=1e-2)
    assert "r2_theta" not in row and probe.linear.shape == (5, 5)
    # the raw (unwrapped) angle as a latent: an affine probe cannot turn it into cos and sin
    raw = [FilterOutput(means=torch.from_numpy(s)) for s in (train, test)]
    bad, _ = score(raw[0], circular_targets(train), raw[1], circular_targets(test), burn_in=5,
                   n_pixels=64, names=CIRCULAR_NAMES)  # fmt: skip
    assert bad["r2_cos_theta"] < 0.5 and bad["angle_err_deg"] > 30
    with pytest.raises(ValueError, match="5 columns"):
        score(exact[0], train, exact[1], test, burn_in=5, n_pixels=64, names=CIRCULAR_NAMES)
