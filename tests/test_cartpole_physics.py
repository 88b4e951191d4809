"""CartPole physics (latentbench.envs.cartpole) against gymnasium's own step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from latentbench.envs import cartpole


def _random_states(n: int, seed: int) -> np.ndarray:
    """(n, 4) states spread over and beyond the region an episode visits (large angles too)."""
    rng = np.random.default_rng(seed)
    scale = np.array([2.4, 3.0, 0.5, 3.0])
    states = rng.uniform(-1.0, 1.0, (n, 4)) * scale
    states[: n // 4, 2] = rng.uniform(-np.pi, np.pi, n // 4)
    return states


@pytest.mark.filterwarnings("ignore:.*not within the observation space")
def test_step_equals_gymnasium_env_step() -> None:
    env = cartpole.make_env()
    env.reset(seed=0)
    states = _random_states(200, seed=1)
    for action in (0, 1):
        force = cartpole.PARAMS.force_mag if action == 1 else -cartpole.PARAMS.force_mag
        ours = cartpole.step(states, force)
        for s, mine in zip(states, ours, strict=True):
            env.unwrapped.state = s.copy()
            env.unwrapped.steps_beyond_terminated = None
            env.step(action)
            np.testing.assert_allclose(env.unwrapped.state, mine, rtol=0, atol=1e-12)
    env.close()


def test_step_is_bitwise_gymnasium_along_an_episode() -> None:
    env = cartpole.make_env()
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    s = np.array(env.unwrapped.state, dtype=np.float64)
    for _ in range(40):
        a = int(rng.integers(2))
        env.unwrapped.steps_beyond_terminated = None
        env.step(a)
        s = cartpole.step(s, (2 * a - 1) * cartpole.PARAMS.force_mag)
        assert np.array_equal(s, env.unwrapped.state)
    env.close()


@pytest.mark.parametrize("force", [-10.0, 0.0, 10.0])
def test_jacobian_matches_central_differences(force: float) -> None:
    h = 1e-6
    for s in _random_states(50, seed=2):
        jac = cartpole.jacobian(s, force)
        fd = np.empty((4, 4))
        for j in range(4):
            e = np.zeros(4)
            e[j] = h
            fd[:, j] = (cartpole.step(s + e, force) - cartpole.step(s - e, force)) / (2 * h)
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-8)


def test_step_torch_equals_step_float64() -> None:
    states = _random_states(500, seed=4)
    forces = np.where(np.random.default_rng(5).random(500) < 0.5, -10.0, 10.0)
    ours = cartpole.step(states, forces)
    theirs = cartpole.step_torch(torch.from_numpy(states), torch.from_numpy(forces))
    assert theirs.dtype == torch.float64
    np.testing.assert_allclose(theirs.numpy(), ours, rtol=1e-14, atol=1e-15)


def test_linearize_upright_is_open_loop_unstable_and_affine_in_force() -> None:
    a, b = cartpole.linearize_upright()
    np.testing.assert_array_equal(a, cartpole.jacobian(np.zeros(4), 0.0))
    eig = np.abs(np.linalg.eigvals(a))
    assert (eig > 1 + 1e-6).sum() == 1
    # The step is affine in the force, so B is exact: step(0, f) = f * B.
    np.testing.assert_allclose(cartpole.step(np.zeros(4), 10.0), 10.0 * b[:, 0], rtol=1e-8)
