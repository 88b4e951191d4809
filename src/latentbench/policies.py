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
- swingup: the swing-up task's behaviour policy (`SwingUpPolicy`): energy pumping from the
  hanging pole, the LQR catch near upright, a cart-centring override; from epsilon-random
  actions the balanced pole falls again and rotates.

The DQN agent's training, cache and file format are in `latentbench.dqn`. The state-coverage
table behind `DEFAULT_POLICY` / `DEFAULT_EPSILON` is printed by `python bench/policy_coverage.py`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from latentbench.circular import wrap_angle
from latentbench.dqn import DQN_DEFAULT_TIMESTEPS, build_q_network, check_int, resolve_dqn_agent
from latentbench.envs.cartpole import (
    PARAMS,
    CartPoleParams,
    linearize_upright,
    make_env,
    pole_energy,
)
from latentbench.errors import UsageError

__all__ = [
    "POLICIES",
    "DEFAULT_POLICY",
    "DEFAULT_EPSILON",
    "RECOMMENDED_EPSILON",
    "LQR_Q",
    "LQR_R",
    "Policy",
    "DQNPolicy",
    "LQRPolicy",
    "RandomPolicy",
    "SwingUpPolicy",
    "SWINGUP",
    "make_policy",
    "lqr_gain",
    "measure_coverage",
]

POLICIES = ("dqn", "lqr", "random", "swingup")
# Chosen for state coverage (`--coverage`; 100 episodes of at most 200 steps from gymnasium's
# reset): lqr at 0.5 gives theta std 3.4 deg, x std 0.36 m, mean length 138 (median 170), and
# changes smoothly with epsilon; dqn at 0.2 is close (3.5 deg, 0.23 m, 135) but its lengths fall
# off a cliff above it (0.3: median 38). The greedy LQR alone leaves theta std under 0.5 deg.
RECOMMENDED_EPSILON: Mapping[str, float] = MappingProxyType(
    {"dqn": 0.2, "lqr": 0.5, "random": 1.0, "swingup": 0.15}
)
DEFAULT_POLICY = "lqr"
DEFAULT_EPSILON = RECOMMENDED_EPSILON[DEFAULT_POLICY]
LQR_Q = (1.0, 1.0, 10.0, 1.0)  # state cost diag(x, x_dot, theta, theta_dot)
LQR_R = 1.0  # force cost (per newton squared)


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


#: the swing-up policy's constants: the LQR catch region (rad, wrapped angle from upright), the
#: braking-point bounds of the cart while pumping and while balancing (m), the energy band
#: around upright in which the cart only holds its speed (J), and the cart's deceleration that
#: predicts its braking point (m/s^2, about force_mag / total mass). Chosen by a coverage sweep
#: (docs/tasks.md): wider bounds swing up sooner but leave the view; a tighter balancing bound
#: drops the pole sooner.
SWINGUP: Mapping[str, float] = MappingProxyType(
    {"catch": 0.4, "pump_bound": 0.45, "balance_bound": 0.5, "energy_band": 0.05, "brake": 9.0}
)


class SwingUpPolicy(_EpsilonGreedy):
    """Swing-up by energy pumping, the LQR catch near upright and a cart-centring override.

    Greedy action for a state (x, x_dot, theta, theta_dot), theta wrapped to [-pi, pi):

    1. centring: the cart's braking point b = x + x_dot |x_dot| / (2 brake); beyond
       `balance_bound` (inside the catch region) or `pump_bound` (outside it) push toward the
       centre, whatever the pole does (a balanced pole then falls: the task wants falls);
    2. catch: within `catch` rad of upright, the dataset LQR policy's push (`lqr_gain`);
    3. pumping: with the pole energy E (`pole_energy`, 0 upright), push with
       -sign(theta_dot cos theta) below -energy_band (adds energy: Astrom-Furuta), the opposite
       above +energy_band, and inside the band hold the cart's speed (push against x_dot).
    """

    name = "swingup"

    def __init__(self, epsilon: float) -> None:
        super().__init__(epsilon)
        self.gain = lqr_gain()[0]

    def greedy(self, state: np.ndarray) -> int:
        """Return 0 or 1 for a (4,) float64 state."""
        x, x_dot, theta, theta_dot = (float(v) for v in state)
        th = float(wrap_angle(theta))
        brake = x + x_dot * abs(x_dot) / (2.0 * SWINGUP["brake"])
        if abs(th) < SWINGUP["catch"]:
            if abs(brake) > SWINGUP["balance_bound"]:
                return int(brake < 0)
            return int(-float(self.gain @ np.array([x, x_dot, th, theta_dot])) > 0.0)
        if abs(brake) > SWINGUP["pump_bound"]:
            return int(brake < 0)
        energy = float(pole_energy(np.array([x, x_dot, th, theta_dot])))
        w = theta_dot * math.cos(th)
        if energy < -SWINGUP["energy_band"]:
            return int(w < 0)
        if energy > SWINGUP["energy_band"]:
            return int(w > 0)
        return int(x_dot < 0)

    def describe(self) -> dict[str, str | int | float]:
        return {
            **super().describe(),
            **{f"swingup_{k}": v for k, v in SWINGUP.items()},
            "lqr_gain": ",".join(f"{v:.6g}" for v in self.gain),
        }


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
    seed = check_int(seed, "DQN seed", 0)
    dqn_timesteps = check_int(dqn_timesteps, "DQN timesteps", 1)
    if name == "random":
        return RandomPolicy()
    if name == "lqr":
        return LQRPolicy(epsilon)
    if name == "swingup":
        return SwingUpPolicy(epsilon)
    state_dict, config, source = resolve_dqn_agent(seed, dqn_timesteps, cache_dir, progress)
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
