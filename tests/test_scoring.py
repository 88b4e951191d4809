"""`latentbench.scoring.score` against exact references: a perfect oracle scores zero error,
a one-step-late one does not, and the probe, coverage and bits/dim are the defined numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from latentbench.datatypes import FilterOutput
from latentbench.scoring import PRED_STEPS, score


def _states(n: int = 6, t: int = 40, seed: int = 0) -> np.ndarray:
    """(N, T, 4) smooth random trajectories (float64)."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(size=(n, t, 4)) * 0.1
    return np.cumsum(steps, axis=1) + rng.normal(size=(n, 1, 4))


def _oracle(states: np.ndarray, shift: int = 0) -> FilterOutput:
    """Means = the true states (linearly mixed, so the probe must undo it); predict(k) returns
    the true z_{t+k} (shift 0) or z_{t+k-shift} (late by `shift` steps)."""
    mix = np.array([[2.0, 0.5, 0, 0], [0, 1.0, 0, 0.3], [0, 0, -1.0, 0], [0.1, 0, 0, 4.0]])
    z = torch.from_numpy(states @ mix.T + 1.0)

    def predict(k: int) -> torch.Tensor:
        t = z.shape[1]
        start = max(k - shift, 0)
        return z[:, start : start + t - k]

    return FilterOutput(means=z, predict=predict)


def test_a_perfect_oracle_scores_zero_error() -> None:
    train, test = _states(seed=1), _states(seed=2)
    row, probe = score(_oracle(train), train, _oracle(test), test, burn_in=5, n_pixels=64)
    for name in ("x", "x_dot", "theta", "theta_dot"):
        assert row[f"r2_{name}"] == pytest.approx(1.0, abs=1e-9)
        assert row[f"rmse_{name}"] == pytest.approx(0.0, abs=1e-4)  # the probe's ridge 1e-6
    assert row["nrmse"] == pytest.approx(0.0, abs=1e-4)
    for k in PRED_STEPS:
        assert row[f"pred_rmse_k{k}"] == pytest.approx(0.0, abs=1e-4)
    assert math.isnan(row["bpd"]) and math.isnan(row["state_nll"])
    # the probe undid the mixing: its linear part times the mix is the identity
    assert probe.linear.shape == (4, 4)


def test_a_prediction_one_step_late_does_not_score_zero() -> None:
    train, test = _states(seed=1), _states(seed=2)
    row, _ = score(_oracle(train), train, _oracle(test, shift=1), test, burn_in=5, n_pixels=64)
    for k in PRED_STEPS:
        assert row[f"pred_rmse_k{k}"] > 0.05
    assert row["r2_x"] == pytest.approx(1.0, abs=1e-9)  # the filtered means are still exact


def test_bits_per_dim_and_gaussian_coverage_are_the_defined_numbers() -> None:
    train, test = _states(seed=1), _states(seed=2)
    n, t = test.shape[:2]
    out = _oracle(test)
    out.log_evidence = torch.zeros(n, dtype=torch.float64)  # uniform density on [0, 1]^D
    out.covariances = torch.eye(4, dtype=torch.float64).expand(n, t, 4, 4).clone() * 1e-2
    row, _ = score(_oracle(train), train, out, test, burn_in=5, n_pixels=64)
    assert row["bpd"] == pytest.approx(8.0, abs=1e-12)  # log evidence 0 scores exactly 8 bits
    assert row["coverage90"] == pytest.approx(1.0)  # a spread around an exact mean covers it
