"""Tests for latentbench.policies: lqr, epsilon-greedy, the shipped DQN agent, the agent cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from latentbench import dqn, policies
from latentbench.dqn import (
    DQN_DEFAULT_TIMESTEPS,
    SHIPPED_ASSET,
    build_q_network,
    dqn_cache_key,
    load_dqn_agent,
    train_dqn,
)
from latentbench.envs.cartpole import linearize_upright, make_env
from latentbench.errors import UsageError
from latentbench.policies import DEFAULT_EPSILON, DEFAULT_POLICY, POLICIES, Policy, make_policy

TINY = 300  # DQN timesteps for tests: below learning_starts, so no gradient step unless overridden


def balance_steps(policy: Policy, seed: int, max_steps: int = 200) -> int:
    """Steps survived from gymnasium's default reset (seed), stepping the real env."""
    env = make_env()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for t in range(max_steps):
        state = np.array(env.unwrapped.state, dtype=np.float64)
        _, _, terminated, _, _ = env.step(policy.act(state, rng))
        if terminated:
            return t + 1
    return max_steps


def test_defaults_are_consistent() -> None:
    assert POLICIES == ("dqn", "lqr", "random", "swingup")
    assert DEFAULT_POLICY in POLICIES
    assert 0.0 <= DEFAULT_EPSILON <= 1.0
    assert make_policy(DEFAULT_POLICY).describe()["epsilon"] == DEFAULT_EPSILON


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_lqr_balances_200_steps(seed: int) -> None:
    assert balance_steps(make_policy("lqr", epsilon=0.0), seed) == 200


def test_lqr_gain_stabilizes_the_linearization() -> None:
    a, b = linearize_upright()
    k = policies.lqr_gain()
    assert k.shape == (1, 4)
    assert np.max(np.abs(np.linalg.eigvals(a))) > 1.0  # open loop unstable
    assert np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1.0


def test_lqr_greedy_is_the_sign_of_the_lqr_force() -> None:
    policy = make_policy("lqr", epsilon=0.0)
    k = policies.lqr_gain()[0]
    states = np.random.default_rng(0).normal(scale=0.1, size=(200, 4))
    rng = np.random.default_rng(0)
    got = [policy.act(s, rng) for s in states]
    assert got == [int(-(k @ s) > 0) for s in states]
    assert 0 < sum(got) < len(got)


def reference_actions(eps: float, greedy: int, seed: int, n: int) -> list[int]:
    """Epsilon-greedy by hand: one uniform draw per step, then a uniform action if exploring."""
    rng = np.random.default_rng(seed)
    return [int(rng.integers(2)) if rng.random() < eps else greedy for _ in range(n)]


@pytest.mark.parametrize("name", ["lqr", "dqn"])
@pytest.mark.parametrize("eps", [0.0, 0.3, 1.0])
def test_epsilon_greedy_matches_reference(name: str, eps: float) -> None:
    policy = make_policy(name, epsilon=eps)
    state = np.array([0.0, 0.0, 0.05, 0.0])  # pole leaning right: both push right
    greedy = make_policy(name, epsilon=0.0).act(state, np.random.default_rng(0))
    assert greedy == 1
    rng = np.random.default_rng(7)
    got = [policy.act(state, rng) for _ in range(4000)]
    assert got == reference_actions(eps, greedy, 7, 4000)


def test_epsilon_statistics() -> None:
    state = np.array([0.0, 0.0, 0.05, 0.0])
    n = 20000
    for eps, expected_left in [(1.0, 0.5), (0.3, 0.15), (0.0, 0.0)]:
        policy = make_policy("lqr", epsilon=eps)
        rng = np.random.default_rng(3)
        left = np.mean([policy.act(state, rng) == 0 for _ in range(n)])
        assert abs(left - expected_left) < 4 * np.sqrt(0.25 / n) + 1e-12


def test_random_policy_uniform_and_deterministic() -> None:
    policy = make_policy("random")
    state = np.zeros(4)
    a = [policy.act(state, np.random.default_rng(11)) for _ in range(3)]
    assert len(set(a)) == 1
    rng = np.random.default_rng(11)
    got = [policy.act(state, rng) for _ in range(20000)]
    ref = np.random.default_rng(11).integers(2, size=20000)
    assert got == ref.tolist()
    assert policy.describe() == {"policy": "random", "epsilon": 1.0}


def test_same_rng_seed_same_rollout() -> None:
    for name in ("lqr", "dqn", "random"):
        policy = make_policy(name, epsilon=0.5)
        assert balance_steps(policy, 5) == balance_steps(policy, 5)
        states = np.random.default_rng(1).normal(scale=0.05, size=(300, 4))
        runs = [[policy.act(s, np.random.default_rng(9)) for s in states] for _ in range(2)]
        assert runs[0] == runs[1]


def test_shipped_asset_loads_weights_only() -> None:
    payload = torch.load(SHIPPED_ASSET, weights_only=True)
    assert set(payload) == {"state_dict", "config"}
    assert all(isinstance(v, torch.Tensor) for v in payload["state_dict"].values())
    config = payload["config"]
    assert config["seed"] == 0 and config["timesteps"] == DQN_DEFAULT_TIMESTEPS
    assert config["key"] == dqn_cache_key(0, DQN_DEFAULT_TIMESTEPS)
    assert config["hyperparams"]["net_arch"] == [256, 256]


def test_shipped_agent_is_used_and_balances(tmp_path) -> None:
    policy = make_policy("dqn", epsilon=0.0, seed=0, cache_dir=tmp_path)
    assert policy.describe()["agent_source"] == "shipped"
    assert list(tmp_path.iterdir()) == []
    for seed in (0, 1, 2):
        assert balance_steps(policy, seed) >= 195


def test_greedy_acts_on_float32_observation() -> None:
    policy = make_policy("dqn", epsilon=0.0)
    net = build_q_network(load_dqn_agent(SHIPPED_ASSET)[0])
    states = np.random.default_rng(2).normal(scale=0.1, size=(100, 4))
    q = net(torch.tensor(states, dtype=torch.float32)).detach()
    rng = np.random.default_rng(0)
    assert [policy.act(s, rng) for s in states] == q.argmax(dim=1).tolist()


def test_rebuilt_network_equals_sb3_q_network() -> None:
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", make_env(), policy_kwargs={"net_arch": [256, 256]}, seed=3)
    net = build_q_network(dqn.q_state_dict(model))
    obs = torch.randn(50, 4)
    with torch.no_grad():
        torch.testing.assert_close(net(obs), model.q_net(obs), rtol=0, atol=0)


def test_train_dqn_is_deterministic_and_learns() -> None:
    overrides = {"learning_starts": 100}
    sd1, cfg1 = train_dqn(seed=1, timesteps=TINY, overrides=overrides)
    sd2, cfg2 = train_dqn(seed=1, timesteps=TINY, overrides=overrides)
    assert cfg1 == cfg2
    assert cfg1["key"] == dqn_cache_key(1, TINY, overrides=overrides)
    assert cfg1["key"] != dqn_cache_key(1, TINY)
    assert cfg1["hyperparams"]["learning_starts"] == 100
    assert len(cfg1["eval_returns"]) == 10
    for k in sd1:
        assert torch.equal(sd1[k], sd2[k])
    sd0, _ = train_dqn(seed=1, timesteps=TINY)  # no gradient step before learning_starts
    assert any(not torch.equal(sd0[k], sd1[k]) for k in sd1)


def test_train_dqn_leaves_no_logger_folder(tmp_path, monkeypatch) -> None:
    import tempfile

    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    train_dqn(seed=0, timesteps=TINY)
    assert list(tmp_path.iterdir()) == []


def test_train_then_cache(tmp_path, monkeypatch) -> None:
    first = make_policy("dqn", epsilon=0.1, seed=7, cache_dir=tmp_path, dqn_timesteps=TINY)
    d = first.describe()
    assert d["agent_source"] == "trained"
    assert (d["dqn_seed"], d["dqn_timesteps"], d["epsilon"]) == (7, TINY, 0.1)
    key = dqn_cache_key(7, TINY)
    assert d["dqn_key"] == key
    assert [p.name for p in tmp_path.iterdir()] == [f"dqn-{key}.pt"]

    def no_training(**kwargs: object) -> None:
        raise AssertionError("trained although a cache file exists")

    monkeypatch.setattr(dqn, "train_dqn", no_training)
    second = make_policy("dqn", epsilon=0.1, seed=7, cache_dir=tmp_path, dqn_timesteps=TINY)
    assert second.describe() == {**d, "agent_source": "cache"}
    states = np.random.default_rng(4).normal(scale=0.1, size=(50, 4))
    acts = [[p.act(s, np.random.default_rng(0)) for s in states] for p in (first, second)]
    assert acts[0] == acts[1]


def test_cache_keys() -> None:
    key = dqn_cache_key(0, DQN_DEFAULT_TIMESTEPS)
    assert key == dqn_cache_key(0, DQN_DEFAULT_TIMESTEPS)
    assert len({key, dqn_cache_key(1, DQN_DEFAULT_TIMESTEPS), dqn_cache_key(0, 40000)}) == 3
    assert key != dqn_cache_key(0, DQN_DEFAULT_TIMESTEPS, overrides={"gamma": 0.98})
    with pytest.raises(UsageError, match="unknown DQN hyper-parameters"):
        dqn_cache_key(0, 1, overrides={"gama": 0.98})


@pytest.mark.parametrize("content", [b"not a torch file", None])
def test_corrupt_cache_file(tmp_path, content: bytes | None) -> None:
    path = tmp_path / f"dqn-{dqn_cache_key(5, TINY)}.pt"
    if content is None:
        torch.save({"state_dict": {}, "config": {"format": "something else"}}, path)
    else:
        path.write_bytes(content)
    with pytest.raises(UsageError, match="corrupt DQN agent file") as info:
        make_policy("dqn", seed=5, cache_dir=tmp_path, dqn_timesteps=TINY)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"name": "ppo"}, "unknown policy 'ppo'"),
        ({"name": "lqr", "epsilon": 1.5}, "epsilon"),
        ({"name": "lqr", "epsilon": -0.1}, "epsilon"),
        ({"name": "dqn", "epsilon": float("nan")}, "epsilon"),
        ({"name": "dqn", "dqn_timesteps": 0}, "timesteps"),
        ({"name": "dqn", "dqn_timesteps": -5}, "timesteps"),
        ({"name": "dqn", "seed": -1}, "seed"),
    ],
)
def test_bad_arguments(kwargs: dict, match: str) -> None:
    name = kwargs.pop("name")
    with pytest.raises(UsageError, match=match):
        make_policy(name, **kwargs)


def test_measure_coverage_reports_spread() -> None:
    greedy = policies.measure_coverage(make_policy("lqr", epsilon=0.0), episodes=3, max_steps=50)
    noisy = policies.measure_coverage(make_policy("lqr", epsilon=0.5), episodes=3, max_steps=50)
    assert greedy["mean_length"] == 50.0
    assert noisy["theta_std"] > greedy["theta_std"] > 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_swingup_greedy_swings_up_and_balances(seed: int) -> None:
    """From hanging (theta = pi + reset noise), epsilon 0: upright within 250 steps, and held
    near upright for at least 40 steps in a row (the LQR catch; the centring bound drops it
    later, by design), the cart inside |x| < 1 throughout."""
    from latentbench.circular import wrap_angle

    policy = make_policy("swingup", epsilon=0.0)
    env = make_env()
    env.reset(seed=seed, options={"low": -0.05, "high": 0.05})
    env.unwrapped.state = env.unwrapped.state + np.array([0.0, 0.0, np.pi, 0.0])
    rng = np.random.default_rng(seed)
    thetas, xs = [], []
    for _ in range(400):
        s = np.array(env.unwrapped.state, dtype=np.float64)
        thetas.append(float(wrap_angle(s[2])))
        xs.append(s[0])
        env.unwrapped.steps_beyond_terminated = None
        env.unwrapped.step(policy.act(s, rng))
    env.close()
    up = np.abs(np.array(thetas)) < 0.3
    first = int(np.argmax(up))
    assert up.any() and first < 250, first
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, up.astype(int), 0])))[::2]  # upright runs
    assert runs.max() >= 40, runs
    assert np.abs(np.array(xs)).max() < 1.0


def test_swingup_pumps_energy_and_centres_the_cart() -> None:
    policy = make_policy("swingup", epsilon=0.0)
    bound = policies.SWINGUP["pump_bound"]
    # hanging, swinging right (theta_dot > 0, cos < 0): push right (1) adds energy
    assert policy.greedy(np.array([0.0, 0.0, np.pi - 0.3, 1.0])) == 1
    assert policy.greedy(np.array([0.0, 0.0, np.pi - 0.3, -1.0])) == 0
    # the cart's braking point past the bound: push back, whatever the pole does
    assert policy.greedy(np.array([bound, 0.5, np.pi - 0.3, 1.0])) == 0
    assert policy.greedy(np.array([-bound, -0.5, np.pi - 0.3, -1.0])) == 1
    # near upright: the LQR's push, on the wrapped angle
    lqr = make_policy("lqr", epsilon=0.0)
    for s in (np.array([0.1, 0.0, 0.05, 0.1]), np.array([0.0, 0.2, -0.1, -0.3])):
        turned = s + np.array([0.0, 0.0, 4 * np.pi, 0.0])
        assert policy.greedy(turned) == lqr.greedy(s)
    assert policy.describe()["swingup_catch"] == policies.SWINGUP["catch"]
