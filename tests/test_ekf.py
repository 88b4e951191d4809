"""The EKF oracle (latentbench.estimators.ekf) against gymnasium and a hand-computed update."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from latentbench.envs import cartpole
from latentbench.errors import UsageError
from latentbench.estimators.base import Observations
from latentbench.estimators.ekf import EKFEstimator

T_STEPS = 30


def _gym_episodes(n: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """The first n random-action gymnasium episodes lasting at least `length` frames.

    Returns:
        states (n, length, 4) float64 (gymnasium's internal state at each frame) and
        actions (n, length) in {0, 1} (taken after each frame).
    """
    env = cartpole.make_env()
    rng = np.random.default_rng(0)
    states, actions = [], []
    seed = 0
    while len(states) < n:
        env.reset(seed=seed)
        seed += 1
        s, a = [], []
        for _ in range(length):
            s.append(np.array(env.unwrapped.state, dtype=np.float64))
            a.append(int(rng.integers(2)))
            _, _, terminated, truncated, _ = env.step(a[-1])
            if terminated or truncated:
                break
        if len(s) == length:
            states.append(np.stack(s))
            actions.append(np.array(a))
    env.close()
    return np.stack(states), np.stack(actions)


@pytest.fixture(scope="module")
def episodes() -> tuple[np.ndarray, np.ndarray]:
    return _gym_episodes(8, T_STEPS)


def _obs(states: np.ndarray, actions: np.ndarray) -> Observations:
    n, t = actions.shape
    controls = torch.from_numpy((2.0 * actions - 1.0).astype(np.float32))[..., None]
    images = torch.zeros((n, t, 1, 2, 2), dtype=torch.uint8)
    return Observations(images=images, controls=controls, states=torch.from_numpy(states))


def _rmse(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Per-dimension RMSE over all trajectories and steps: (..., 4) -> (4,)."""
    return np.sqrt(((est - true) ** 2).reshape(-1, 4).mean(0))


def test_predicted_mean_is_gymnasiums_next_state() -> None:
    env = cartpole.make_env()
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    ekf = EKFEstimator().make_filter()
    for _ in range(50):
        s = rng.uniform(-1, 1, 4) * np.array([2.0, 2.0, 0.2, 2.0])
        action = int(rng.integers(2))
        env.unwrapped.state = s.copy()
        env.step(action)
        ekf.x = s.reshape(4, 1).copy()
        p = np.diag(rng.uniform(0.1, 1.0, 4))
        ekf.P = p.copy()
        ekf.predict(2 * action - 1)
        assert ekf.x.shape == (4, 1)
        np.testing.assert_array_equal(ekf.x[:, 0], env.unwrapped.state)
        f = cartpole.jacobian(s, (2 * action - 1) * cartpole.PARAMS.force_mag)
        np.testing.assert_allclose(ekf.P, f @ p @ f.T + ekf.Q, rtol=1e-13, atol=1e-15)
    env.close()


@pytest.mark.parametrize("measure", ["positions", "full"])
def test_single_update_matches_hand_kalman_update(measure: str) -> None:
    rng = np.random.default_rng(2)
    est = EKFEstimator(measure=measure)
    ekf = est.make_filter()
    m = 2 if measure == "positions" else 4
    x = rng.standard_normal((4, 1))
    g = rng.standard_normal((4, 4))
    p = g @ g.T + 0.1 * np.eye(4)
    z = rng.standard_normal((m, 1))
    ekf.x, ekf.P = x.copy(), p.copy()
    ekf.update_z(z)
    h = np.eye(4)[[0, 2]] if measure == "positions" else np.eye(4)
    r = np.diag(est.measurement_std() ** 2)
    k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    assert ekf.x.shape == (4, 1)
    np.testing.assert_allclose(ekf.x, x + k @ (z - h @ x), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ekf.P, (np.eye(4) - k @ h) @ p, rtol=1e-8, atol=1e-12)


def test_update_refuses_a_flat_measurement() -> None:
    ekf = EKFEstimator().make_filter()
    ekf.x = np.zeros((4, 1))
    with pytest.raises(ValueError, match=r"\(2, 1\) column"):
        ekf.update_z(np.zeros(2))


def test_filter_recovers_positions_and_velocities(episodes) -> None:
    states, actions = episodes
    est = EKFEstimator()
    out = est.filter(_obs(states, actions), seed=0)
    n, t = actions.shape
    out.validate(n, t)
    assert out.means.shape == (n, t, 4) and out.means.dtype == torch.float64
    assert out.covariances is not None and out.covariances.shape == (n, t, 4, 4)
    assert out.log_evidence is None and out.particles is None
    cov = out.covariances.numpy()
    np.testing.assert_allclose(cov, cov.transpose(0, 1, 3, 2), atol=1e-15)
    assert (np.linalg.eigvalsh(cov) > 0).all()
    means = out.means.numpy()
    rmse_all = _rmse(means, states)
    assert rmse_all[0] < 0.01 and rmse_all[2] < 0.005  # below the measurement noise
    rmse = _rmse(means[:, 5:], states[:, 5:])  # after the harness's default burn-in
    std = states[:, 5:].reshape(-1, 4).std(0)
    assert rmse[0] < 0.75 * 0.01 and rmse[2] < 0.75 * 0.005
    assert rmse[1] < 0.15 * std[1] and rmse[3] < 0.15 * std[3]
    # The covariances are calibrated: errors over the posterior std have an RMS near 1.
    z = (means - states) / np.sqrt(np.diagonal(cov, axis1=2, axis2=3))
    calib = np.sqrt((z[:, 5:] ** 2).reshape(-1, 4).mean(0))
    assert ((calib > 0.6) & (calib < 1.6)).all(), calib


def test_measure_full(episodes) -> None:
    states, actions = episodes
    out = EKFEstimator(measure="full").filter(_obs(states, actions), seed=1)
    rmse = _rmse(out.means.numpy()[:, 5:], states[:, 5:])
    assert (rmse < np.array([0.01, 0.05, 0.005, 0.05]) * 0.6).all(), rmse


def test_noise_is_seeded(episodes) -> None:
    states, actions = episodes
    obs = _obs(states, actions)
    a = EKFEstimator().filter(obs, seed=3).means
    b = EKFEstimator().filter(obs, seed=3).means
    c = EKFEstimator().filter(obs, seed=4).means
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_predict_hook_rolls_gymnasium_from_the_filtered_means(episodes) -> None:
    states, actions = episodes
    out = EKFEstimator().filter(_obs(states, actions), seed=0)
    assert out.predict is not None
    k = 3
    pred = out.predict(k)
    n, t = actions.shape
    assert pred.shape == (n, t - k, 4)
    env = cartpole.make_env()
    env.reset(seed=0)
    for i, s in [(0, 0), (1, 7), (5, t - k - 1)]:
        env.unwrapped.state = out.means[i, s].numpy().copy()
        env.unwrapped.steps_beyond_terminated = None
        for j in range(k):
            env.step(int(actions[i, s + j]))
        np.testing.assert_array_equal(pred[i, s].numpy(), env.unwrapped.state)
    env.close()
    assert torch.equal(out.predict(0), out.means)
    with pytest.raises(UsageError):
        out.predict(t + 1)


def test_bad_parameters_and_missing_states() -> None:
    with pytest.raises(UsageError, match="measure"):
        EKFEstimator(measure="images")
    with pytest.raises(UsageError, match="noise_x"):
        EKFEstimator(noise_x=0.0)
    with pytest.raises(UsageError, match="unknown parameter"):
        EKFEstimator(bogus=1)
    obs = Observations(
        images=torch.zeros((1, 3, 1, 2, 2), dtype=torch.uint8), controls=torch.ones((1, 3, 1))
    )
    with pytest.raises(UsageError, match="true states"):
        EKFEstimator().filter(obs, seed=0)


def test_dynamics_matrices_are_upright_linearization_in_the_unit_control() -> None:
    a, b = EKFEstimator().dynamics_matrices()
    assert a.shape == (4, 4) and b.shape == (4, 1)
    np.testing.assert_array_equal(a, cartpole.jacobian(np.zeros(4), 0.0))
    # step is affine in the force: one step from rest with u = +1 moves the state by B.
    np.testing.assert_allclose(b[:, 0], cartpole.step(np.zeros(4), 10.0), rtol=1e-8)


def test_wrapped_innovation_crosses_the_cut() -> None:
    """Circular: a measurement just past -pi of a state just below +pi is 0.02 rad away, not
    2 pi - 0.02; the update moves the angle by a fraction of 0.02 and keeps it wrapped."""
    est = EKFEstimator()
    est.circular = True
    ekf = est.start_filter(np.array([0.0, np.pi - 0.01]))
    ekf.update_z(np.array([[0.0], [-np.pi + 0.01]]))
    theta = float(ekf.x[2, 0])
    assert -np.pi <= theta < np.pi
    assert abs(abs(theta) - np.pi) < 0.011
    plain = EKFEstimator().start_filter(np.array([0.0, np.pi - 0.01]))
    plain.update_z(np.array([[0.0], [-np.pi + 0.01]]))
    assert abs(float(plain.x[2, 0])) < 1.0  # without wrapping it jumps most of the way round


def test_circular_ekf_on_the_swingup_task(swingup_quick) -> None:
    """Through the harness on the swing-up quick dataset: the EKF reads the task from the file,
    filters wrapped angles and is scored on (x, x_dot, cos, sin, theta_dot)."""
    from latentbench import runner
    from latentbench.data import load_dataset
    from latentbench.registry import MethodSpec

    checksum = load_dataset(swingup_quick).checksum
    (spec,) = runner.build_grid([MethodSpec("ekf")], [0], checksum)
    ctx = runner.CompareContext(str(swingup_quick), checksum, "unused", control_episodes=2)
    row, traj = runner.execute_run(spec, ctx)
    assert row["status"] == "ok", row["reason"]
    for name in ("x", "x_dot", "cos_theta", "sin_theta", "theta_dot"):
        assert row[f"r2_{name}"] >= 0.98, (name, row[f"r2_{name}"])
    assert row["angle_err_deg"] < 1.0
    assert np.isnan(row["r2_theta"]) and np.isnan(row["spectral_radius"])
    assert 0.5 < row["coverage90"] <= 1.0 and np.isfinite(row["state_nll"])
    assert row["pred_rmse_k10"] < 0.2
    assert np.isnan(row["ctrl_steps_mean"]) and "swingup" in row["ctrl_reason"]
    assert traj["true"].shape[1] == 5
