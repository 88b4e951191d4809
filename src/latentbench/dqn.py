"""The DQN behaviour policy's agent: training with stable-baselines3, the cache key, the agent
file (weights-only), and where an agent comes from (shipped asset, cache, or training).

The greedy action at collection time needs only `build_q_network` (a plain torch MLP rebuilt
from the Q-network's state dict), so collecting needs no SB3 objects. The shipped seed-0 agent
is rebuilt, bit for bit, by `python bench/dqn_asset.py` (a developer script that writes into the
source tree, never into an installed package).
"""

from __future__ import annotations

import hashlib
import json
import random
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import torch
from torch import nn

from latentbench.envs.cartpole import ENV_ID, make_env
from latentbench.errors import UsageError
from latentbench.io import atomic_path

__all__ = [
    "DQN_DEFAULT_TIMESTEPS",
    "DQN_HYPERPARAMS",
    "EVAL_EPISODES",
    "SHIPPED_ASSET",
    "build_q_network",
    "q_state_dict",
    "check_int",
    "dqn_cache_key",
    "train_dqn",
    "evaluate_greedy",
    "save_dqn_agent",
    "load_dqn_agent",
    "resolve_dqn_agent",
]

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
EVAL_EPISODES = 10
_EVAL_SEED = 10_000  # evaluation episodes reset with seeds _EVAL_SEED + i

SHIPPED_ASSET = Path(__file__).parent / "assets" / "dqn_cartpole_seed0.pt"


def check_int(value: int, what: str, minimum: int) -> int:
    """`value` as an int, or UsageError naming `what` unless it is an integer >= minimum."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise UsageError(f"{what} must be an integer >= {minimum}, got {value!r}")
    return int(value)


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
    """An SB3 callback drawing `latentbench.progress.Bar` (SB3's own bar needs tqdm)."""
    from stable_baselines3.common.callbacks import BaseCallback

    from latentbench.progress import Bar

    class _BarCallback(BaseCallback):
        def _on_training_start(self) -> None:
            self._bar = Bar("training DQN", total).__enter__()

        def _on_step(self) -> bool:
            self._bar.advance(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self._bar.__exit__(None, None, None)

    return _BarCallback()


def q_state_dict(model: Any) -> dict[str, torch.Tensor]:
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
    from stable_baselines3.common.logger import Logger

    seed = check_int(seed, "DQN seed", 0)
    timesteps = check_int(timesteps, "DQN timesteps", 1)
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
        # SB3 would otherwise make an empty /tmp/SB3-<time> folder for its default logger
        model.set_logger(Logger(folder=None, output_formats=[]))
        callback = _progress_callback(timesteps) if progress else None
        model.learn(total_timesteps=timesteps, callback=callback)
        env.close()
        state_dict = q_state_dict(model)
    returns = evaluate_greedy(build_q_network(state_dict), episodes=EVAL_EPISODES)
    config: dict[str, Any] = {
        "format": _AGENT_FORMAT,
        "algo": "dqn",
        "env_id": ENV_ID,
        "seed": seed,
        "timesteps": timesteps,
        "key": dqn_cache_key(seed, timesteps, overrides=overrides),
        "hyperparams": hp,
        "eval_episodes": EVAL_EPISODES,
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


def resolve_dqn_agent(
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
