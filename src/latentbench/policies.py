"""Behaviour policies that drive CartPole while a dataset is collected: dqn, lqr and random.

Every policy maps gymnasium's internal (4,) float64 state to an action 0 or 1 and explores
epsilon-greedily: with probability epsilon a uniform random action, else the greedy one. All
randomness comes from the `rng` passed to `act`, so the same rng seed gives the same actions.

- dqn: a stable-baselines3 DQN agent with the rl-baselines3-zoo CartPole-v1 settings, trained
  once on CPU. The greedy action comes from a plain torch MLP rebuilt from the Q-network's state
  dict, so collection needs no SB3 objects. Agents are found in this order: the shipped asset
  (seed 0, default timesteps), then `cache_dir/dqn-<key>.pt`, then training (saved to the cache).
- lqr: discrete-time LQR on the upright linearization; the sign of the LQR force picks the push.
- random: uniform actions (epsilon is 1 by definition).

Reproduce the shipped agent with `python -m latentbench.policies --write-asset`; print the
state-coverage table behind `DEFAULT_POLICY` / `DEFAULT_EPSILON` with `--coverage`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import random
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from latentbench.envs.cartpole import ENV_ID, PARAMS, CartPoleParams, linearize_upright, make_env
from latentbench.errors import UsageError
from latentbench.io import atomic_path

__all__ = [
    "POLICIES",
    "DEFAULT_POLICY",
    "DEFAULT_EPSILON",
    "RECOMMENDED_EPSILON",
    "DQN_DEFAULT_TIMESTEPS",
    "DQN_HYPERPARAMS",
    "LQR_Q",
    "LQR_R",
    "SHIPPED_ASSET",
    "Policy",
    "DQNPolicy",
    "LQRPolicy",
    "RandomPolicy",
    "make_policy",
    "train_dqn",
    "dqn_cache_key",
    "build_q_network",
    "save_dqn_agent",
    "load_dqn_agent",
    "evaluate_greedy",
    "lqr_gain",
    "measure_coverage",
]

POLICIES = ("dqn", "lqr", "random")
# Chosen for state coverage (`--coverage`; 100 episodes of at most 200 steps from gymnasium's
# reset): lqr at 0.5 gives theta std 3.4 deg, x std 0.36 m, mean length 138 (median 170), and
# changes smoothly with epsilon; dqn at 0.2 is close (3.5 deg, 0.23 m, 135) but its lengths fall
# off a cliff above it (0.3: median 38). The greedy LQR alone leaves theta std under 0.5 deg.
RECOMMENDED_EPSILON: Mapping[str, float] = MappingProxyType({"dqn": 0.2, "lqr": 0.5, "random": 1.0})
DEFAULT_POLICY = "lqr"
DEFAULT_EPSILON = RECOMMENDED_EPSILON[DEFAULT_POLICY]
DQN_DEFAULT_TIMESTEPS = 50_000

# rl-baselines3-zoo hyperparams/dqn.yml, CartPole-v1; the last three are SB3 defaults, written out
# so that a change of SB3's defaults cannot silently change what a cache key means.
DQN_HYPERPARAMS: Mapping[str, Any] = MappingProxyType(
    {
        "learning_rate": 2.3e-3,
        "batch_size": 64,
        "buffer_size": 100_000,
        "learning_starts": 1000,
        "gamma": 0.99,
        "target_update_interval": 10,
        "train_freq": 256,
        "gradient_steps": 128,
        "exploration_fraction": 0.16,
        "exploration_final_eps": 0.04,
        "net_arch": (256, 256),
        "exploration_initial_eps": 1.0,
        "tau": 1.0,
        "max_grad_norm": 10.0,
    }
)
_KEY_VERSION = 1  # bump when the training procedure changes in a way the settings do not show
_AGENT_FORMAT = "latentbench-dqn-agent"
_EVAL_EPISODES = 10
_EVAL_SEED = 10_000  # evaluation episodes reset with seeds _EVAL_SEED + i

LQR_Q = (1.0, 1.0, 10.0, 1.0)  # state cost diag(x, x_dot, theta, theta_dot)
LQR_R = 1.0  # force cost (per newton squared)

SHIPPED_ASSET = Path(__file__).parent / "assets" / "dqn_cartpole_seed0.pt"


@runtime_checkable
class Policy(Protocol):
    """A behaviour policy: state to action, with exploration drawn from the caller's rng."""

    name: str

    def act(self, state: np.ndarray, rng: np.random.Generator) -> int:
        """Return 0 or 1 for a (4,) float64 state; all randomness from `rng`."""
        ...

    def describe(self) -> dict[str, str | int | float]:
        """Return the policy's name and parameters (dataset attributes)."""
        ...


class _EpsilonGreedy:
    """Base: epsilon-greedy exploration around a deterministic `greedy(state)`."""

    name = "greedy"

    def __init__(self, epsilon: float) -> None:
        self.epsilon = _check_epsilon(epsilon)

    def greedy(self, state: np.ndarray) -> int:
        """Return the deterministic action for a (4,) state."""
        raise NotImplementedError

    def act(self, state: np.ndarray, rng: np.random.Generator) -> int:
        """One uniform draw decides exploration; an exploring step draws its action from `rng`.

        Arguments:
            state: (4,) float64 state (x, x_dot, theta, theta_dot).
            rng: the source of all randomness.

        Returns:
            0 or 1.
        """
        if rng.random() < self.epsilon:
            return int(rng.integers(2))
        return self.greedy(state)

    def describe(self) -> dict[str, str | int | float]:
        return {"policy": self.name, "epsilon": self.epsilon}


class RandomPolicy:
    """Uniform random actions (epsilon 1)."""

    name = "random"

    def act(self, state: np.ndarray, rng: np.random.Generator) -> int:
        """Return a uniform action from `rng`; `state` (4,) is ignored."""
        return int(rng.integers(2))

    def describe(self) -> dict[str, str | int | float]:
        return {"policy": self.name, "epsilon": 1.0}


def lqr_gain(
    q: tuple[float, ...] = LQR_Q, r: float = LQR_R, p: CartPoleParams = PARAMS
) -> np.ndarray:
    """Discrete-time LQR gain on `linearize_upright(p)`.

    Arguments:
        q: (4,) diagonal of the state cost.
        r: the force cost.

    Returns:
        (1, 4) K such that the force u = -K x minimizes sum x'Qx + r u^2 for the linear model.
    """
    from scipy.linalg import solve_discrete_are  # type: ignore[import-untyped]

    a, b = linearize_upright(p)
    rr = np.array([[float(r)]])
    s = solve_discrete_are(a, b, np.diag(np.asarray(q, dtype=np.float64)), rr)
    return np.linalg.solve(rr + b.T @ s @ b, b.T @ s @ a)


class LQRPolicy(_EpsilonGreedy):
    """Greedy action: push right (1) if the LQR force -K x is positive, else left (0)."""

    name = "lqr"

    def __init__(self, epsilon: float) -> None:
        super().__init__(epsilon)
        self.gain = lqr_gain()[0]

    def greedy(self, state: np.ndarray) -> int:
        """Return 1 if -K state > 0 else 0, for a (4,) state."""
        return int(-float(self.gain @ np.asarray(state, dtype=np.float64)) > 0.0)

    def describe(self) -> dict[str, str | int | float]:
        return {
            **super().describe(),
            "lqr_q": ",".join(f"{v:g}" for v in LQR_Q),
            "lqr_r": LQR_R,
            "lqr_gain": ",".join(f"{v:.6g}" for v in self.gain),
        }


def build_q_network(state_dict: Mapping[str, torch.Tensor]) -> nn.Sequential:
    """Rebuild SB3's DQN Q-network MLP (Linear, ReLU, ..., Linear) from its state dict.

    Arguments:
        state_dict: keys "0.weight", "0.bias", "2.weight", ... as in SB3's `q_net.q_net`.

    Returns:
        An eval-mode float32 nn.Sequential mapping (B, 4) observations to (B, 2) Q-values.
    """
    indices = sorted(int(k.split(".")[0]) for k in state_dict if k.endswith(".weight"))
    if not indices or indices != list(range(0, 2 * len(indices), 2)):
        raise ValueError(f"unexpected Q-network keys {sorted(state_dict)}")
    layers: list[nn.Module] = []
    for j, i in enumerate(indices):
        out_dim, in_dim = state_dict[f"{i}.weight"].shape
        layers.append(nn.Linear(in_dim, out_dim))
        if j < len(indices) - 1:
            layers.append(nn.ReLU())
    net = nn.Sequential(*layers)
    net.load_state_dict(dict(state_dict), strict=True)
    first, last = net[0], net[-1]
    assert isinstance(first, nn.Linear) and isinstance(last, nn.Linear)
    if first.in_features != 4 or last.out_features != 2:
        raise ValueError(f"Q-network maps {first.in_features} to {last.out_features}, not 4 to 2")
    return net.float().eval()


class DQNPolicy(_EpsilonGreedy):
    """Greedy action: argmax of the Q-network on the float32 observation, as it was trained."""

    name = "dqn"

    def __init__(
        self,
        state_dict: Mapping[str, torch.Tensor],
        config: Mapping[str, Any],
        *,
        epsilon: float,
        agent_source: str,
    ) -> None:
        super().__init__(epsilon)
        self.net = build_q_network(state_dict)
        self.config = dict(config)
        self.agent_source = agent_source

    def greedy(self, state: np.ndarray) -> int:
        """Return argmax_a Q(float32(state), a) for a (4,) state (first index on ties)."""
        obs = torch.from_numpy(np.asarray(state, dtype=np.float32).reshape(1, 4))
        with torch.inference_mode():
            return int(self.net(obs).argmax(dim=1)[0])

    def describe(self) -> dict[str, str | int | float]:
        return {
            **super().describe(),
            "dqn_seed": int(self.config["seed"]),
            "dqn_timesteps": int(self.config["timesteps"]),
            "dqn_key": str(self.config["key"]),
            "dqn_eval_return": float(self.config["eval_mean_return"]),
            "agent_source": self.agent_source,
        }


def _check_epsilon(epsilon: float) -> float:
    if isinstance(epsilon, bool) or not isinstance(epsilon, int | float):
        raise UsageError(f"epsilon must be a number in [0, 1], got {epsilon!r}")
    if not 0.0 <= float(epsilon) <= 1.0:  # also rejects NaN
        raise UsageError(f"epsilon must be in [0, 1], got {epsilon}")
    return float(epsilon)


def _check_int(value: int, what: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise UsageError(f"{what} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _hyperparams(overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    hp = dict(DQN_HYPERPARAMS)
    unknown = sorted(set(overrides or {}) - set(hp))
    if unknown:
        raise UsageError(f"unknown DQN hyper-parameters {unknown}")
    hp.update(overrides or {})
    hp["net_arch"] = [int(v) for v in hp["net_arch"]]
    return hp


def dqn_cache_key(seed: int, timesteps: int, *, overrides: Mapping[str, Any] | None = None) -> str:
    """Hash of everything that decides a trained agent: env, seed, timesteps, hyper-parameters.

    Arguments:
        seed: the training seed.
        timesteps: the training budget in environment steps.
        overrides: replaced hyper-parameters (tests only); they change the key.

    Returns:
        16 hex digits.
    """
    identity = {
        "key_version": _KEY_VERSION,
        "env_id": ENV_ID,
        "seed": int(seed),
        "timesteps": int(timesteps),
        "hyperparams": _hyperparams(overrides),
    }
    blob = json.dumps(identity, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]


@contextmanager
def _isolated_training() -> Iterator[None]:
    """One CPU thread, and the global torch / numpy / random RNG states restored afterwards."""
    threads = torch.get_num_threads()
    np_state, py_state = np.random.get_state(), random.getstate()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):
            yield
    finally:
        torch.set_num_threads(threads)
        np.random.set_state(np_state)
        random.setstate(py_state)


def _progress_callback(total: int) -> Any:
    """An SB3 callback drawing a rich progress bar (SB3's own bar needs tqdm)."""
    from rich.progress import Progress
    from stable_baselines3.common.callbacks import BaseCallback

    class _RichProgress(BaseCallback):
        def _on_training_start(self) -> None:
            self._bar = Progress(transient=True)
            self._bar.start()
            self._task = self._bar.add_task("training DQN", total=total)

        def _on_step(self) -> bool:
            self._bar.update(self._task, advance=self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self._bar.stop()

    return _RichProgress()


def _q_state_dict(model: Any) -> dict[str, torch.Tensor]:
    """Plain, detached CPU copies of an SB3 DQN model's online Q-network MLP parameters."""
    return {k: v.detach().cpu().clone() for k, v in model.q_net.q_net.state_dict().items()}


def train_dqn(
    *,
    seed: int,
    timesteps: int,
    progress: bool = False,
    overrides: Mapping[str, Any] | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Train SB3's DQN on CartPole-v1 (true-state observations) on one CPU thread.

    Arguments:
        seed: the training seed (SB3 seeds torch, numpy, random and the env with it).
        timesteps: environment steps of training.
        progress: draw a progress bar.
        overrides: replaced hyper-parameters, for tests with tiny budgets only.

    Returns:
        The Q-network state dict (plain tensors, see `build_q_network`) and a plain config dict:
        hyper-parameters, seed, timesteps, key, library versions and the greedy agent's mean
        return over 10 evaluation episodes.
    """
    import gymnasium
    import stable_baselines3
    from stable_baselines3 import DQN

    seed = _check_int(seed, "DQN seed", 0)
    timesteps = _check_int(timesteps, "DQN timesteps", 1)
    hp = _hyperparams(overrides)
    kwargs = {k: v for k, v in hp.items() if k != "net_arch"}
    with _isolated_training():
        env = make_env()
        model = DQN(
            "MlpPolicy",
            env,
            policy_kwargs={"net_arch": hp["net_arch"]},
            seed=seed,
            device="cpu",
            verbose=0,
            **kwargs,
        )
        callback = _progress_callback(timesteps) if progress else None
        model.learn(total_timesteps=timesteps, callback=callback)
        env.close()
        state_dict = _q_state_dict(model)
    returns = evaluate_greedy(build_q_network(state_dict), episodes=_EVAL_EPISODES)
    config: dict[str, Any] = {
        "format": _AGENT_FORMAT,
        "algo": "dqn",
        "env_id": ENV_ID,
        "seed": seed,
        "timesteps": timesteps,
        "key": dqn_cache_key(seed, timesteps, overrides=overrides),
        "hyperparams": hp,
        "eval_episodes": _EVAL_EPISODES,
        "eval_seed": _EVAL_SEED,
        "eval_mean_return": float(np.mean(returns)),
        "eval_returns": [float(r) for r in returns],
        "sb3_version": str(stable_baselines3.__version__),
        "gymnasium_version": str(gymnasium.__version__),
        "torch_version": str(torch.__version__),
    }
    return state_dict, config


def evaluate_greedy(net: nn.Module, *, episodes: int, seed: int = _EVAL_SEED) -> list[float]:
    """Returns of the greedy Q-network on CartPole-v1 (TimeLimit 500), episode i reset with seed+i.

    Arguments:
        net: maps (1, 4) float32 observations to (1, 2) Q-values.
        episodes: the number of episodes.

    Returns:
        `episodes` undiscounted returns (= episode lengths).
    """
    env = make_env()
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            with torch.inference_mode():
                action = int(net(torch.from_numpy(obs.reshape(1, 4))).argmax(dim=1)[0])
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


def save_dqn_agent(
    path: str | Path, state_dict: Mapping[str, torch.Tensor], config: Mapping[str, Any]
) -> None:
    """Write {"state_dict": tensors, "config": plain dict} atomically with torch.save."""
    plain_config = json.loads(json.dumps(dict(config)))  # only str, int, float, list, dict
    payload = {
        "state_dict": {k: v.contiguous() for k, v in state_dict.items()},
        "config": plain_config,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_dqn_agent(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Load an agent file with weights_only=True and check it.

    Returns:
        The Q-network state dict and its config dict.

    Raises:
        UsageError: naming the file, when it is unreadable or not a latentbench DQN agent.
    """
    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
        state_dict, config = payload["state_dict"], payload["config"]
        if config.get("format") != _AGENT_FORMAT:
            raise ValueError(f"format {config.get('format')!r} is not {_AGENT_FORMAT!r}")
        for name in ("seed", "timesteps", "key", "eval_mean_return"):
            if name not in config:
                raise ValueError(f"config lacks {name!r}")
        build_q_network(state_dict)
    except Exception as exc:  # any failure to read or rebuild means the file is unusable
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise UsageError(f"corrupt DQN agent file {path}: {reason}") from exc
    return dict(state_dict), dict(config)


def _resolve_dqn_agent(
    seed: int, timesteps: int, cache_dir: Path | None, progress: bool
) -> tuple[dict[str, torch.Tensor], dict[str, Any], str]:
    """Shipped asset, else cache file, else train and cache: (state dict, config, source)."""
    key = dqn_cache_key(seed, timesteps)
    if SHIPPED_ASSET.exists():
        state_dict, config = load_dqn_agent(SHIPPED_ASSET)
        if config["key"] == key:
            return state_dict, config, "shipped"
    cache_file = None if cache_dir is None else Path(cache_dir) / f"dqn-{key}.pt"
    if cache_file is not None and cache_file.exists():
        state_dict, config = load_dqn_agent(cache_file)
        if config["key"] != key:
            raise UsageError(f"corrupt DQN agent file {cache_file}: its key is {config['key']}")
        return state_dict, config, "cache"
    state_dict, config = train_dqn(seed=seed, timesteps=timesteps, progress=progress)
    if cache_file is not None:
        save_dqn_agent(cache_file, state_dict, config)
        state_dict, config = load_dqn_agent(cache_file)
    return state_dict, config, "trained"


def make_policy(
    name: str,
    *,
    epsilon: float | None = None,
    seed: int = 0,
    cache_dir: Path | None = None,
    dqn_timesteps: int = DQN_DEFAULT_TIMESTEPS,
    progress: bool = False,
) -> Policy:
    """Build a policy by name.

    Arguments:
        name: one of POLICIES.
        epsilon: exploration probability in [0, 1]; None takes RECOMMENDED_EPSILON[name]
            ("random" is epsilon 1 whatever is given).
        seed: the DQN training seed (dqn only; act's rng decides everything else).
        cache_dir: folder for trained agents `dqn-<key>.pt`; None reads and writes no cache.
        dqn_timesteps: the DQN training budget.
        progress: draw a progress bar if a DQN agent must be trained.

    Raises:
        UsageError: an unknown name, epsilon outside [0, 1], a negative seed, non-positive
            timesteps, or a corrupt cache file.
    """
    if name not in POLICIES:
        raise UsageError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")
    epsilon = _check_epsilon(RECOMMENDED_EPSILON[name] if epsilon is None else epsilon)
    seed = _check_int(seed, "DQN seed", 0)
    dqn_timesteps = _check_int(dqn_timesteps, "DQN timesteps", 1)
    if name == "random":
        return RandomPolicy()
    if name == "lqr":
        return LQRPolicy(epsilon)
    state_dict, config, source = _resolve_dqn_agent(seed, dqn_timesteps, cache_dir, progress)
    return DQNPolicy(state_dict, config, epsilon=epsilon, agent_source=source)


def measure_coverage(
    policy: Policy,
    *,
    episodes: int = 20,
    max_steps: int = 200,
    init_scale: float = 1.0,
    seed: int = 0,
) -> dict[str, float]:
    """How much of the state space a policy visits on CartPole-v1.

    Episode i is reset with seed+i and reset bounds +-0.05 * init_scale (gymnasium's default
    at 1); actions come from one rng seeded with `seed`. Statistics pool the states at which the
    policy acted.

    Returns:
        mean_length and median_length (steps per episode), x_std (m), x_dot_std (m/s),
        theta_std (deg), theta_dot_std (deg/s), theta_absmax (deg).
    """
    env = make_env()
    rng = np.random.default_rng(seed)
    bound = 0.05 * init_scale
    lengths, visited = [], []
    for i in range(episodes):
        env.reset(seed=seed + i, options={"low": -bound, "high": bound})
        length = 0
        while length < max_steps:
            state = np.array(env.unwrapped.state, dtype=np.float64)
            visited.append(state)
            length += 1
            _, _, terminated, _, _ = env.step(policy.act(state, rng))
            if terminated:
                break
        lengths.append(length)
    env.close()
    states = np.stack(visited)
    std = np.std(states, axis=0)
    return {
        "mean_length": float(np.mean(lengths)),
        "median_length": float(np.median(lengths)),
        "x_std": float(std[0]),
        "x_dot_std": float(std[1]),
        "theta_std": math.degrees(float(std[2])),
        "theta_dot_std": math.degrees(float(std[3])),
        "theta_absmax": math.degrees(float(np.max(np.abs(states[:, 2])))),
    }


def _write_asset() -> None:
    state_dict, config = train_dqn(seed=0, timesteps=DQN_DEFAULT_TIMESTEPS, progress=True)
    save_dqn_agent(SHIPPED_ASSET, state_dict, config)
    SHIPPED_ASSET.chmod(0o644)  # a package file, not a private temp file
    print(f"wrote {SHIPPED_ASSET} (key {config['key']})")
    print(f"greedy returns over {_EVAL_EPISODES} episodes: {config['eval_returns']}")
    print(f"mean return {config['eval_mean_return']:.1f}")


def _print_coverage(episodes: int) -> None:
    columns = ("mean_length", "median_length", "x_std", "x_dot_std", "theta_std", "theta_dot_std")
    print(f"{episodes} episodes of at most 200 steps; lengths in steps, x in m, theta in deg")
    print("policy  eps  init_scale  " + "  ".join(columns))
    for init_scale in (1.0, 2.0, 4.0):
        for name in POLICIES:
            for epsilon in (0.1, 0.2, 0.3, 0.5) if name != "random" else (1.0,):
                policy = make_policy(name, epsilon=epsilon)
                s = measure_coverage(policy, episodes=episodes, init_scale=init_scale)
                values = "  ".join(f"{s[c]:{len(c)}.2f}" for c in columns)
                print(f"{name:6s}  {epsilon:.1f}  {init_scale:10.0f}  {values}")


def main(argv: list[str] | None = None) -> None:
    """`python -m latentbench.policies --write-asset | --coverage [--episodes N]`."""
    parser = argparse.ArgumentParser(prog="python -m latentbench.policies")
    parser.add_argument("--write-asset", action="store_true", help="train and ship the agent")
    parser.add_argument("--coverage", action="store_true", help="print the state-coverage table")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per coverage row")
    args = parser.parse_args(argv)
    if not (args.write_asset or args.coverage):
        parser.error("give --write-asset and/or --coverage")
    if args.write_asset:
        _write_asset()
    if args.coverage:
        _print_coverage(args.episodes)


if __name__ == "__main__":
    main()
