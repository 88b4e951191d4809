"""The state-coverage table behind the default behaviour policy (lqr at epsilon 0.5).

Run: `.venv/bin/python bench/policy_coverage.py [--episodes 20]`. For each policy, epsilon and
initial-state scale it rolls gymnasium's CartPole-v1 and prints episode lengths and state
standard deviations (`latentbench.policies.measure_coverage`).
"""

from __future__ import annotations

import argparse

from latentbench.policies import POLICIES, make_policy, measure_coverage

COLUMNS = ("mean_length", "median_length", "x_std", "x_dot_std", "theta_std", "theta_dot_std")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="episodes per row")
    episodes = parser.parse_args().episodes
    print(f"{episodes} episodes of at most 200 steps; lengths in steps, x in m, theta in deg")
    print("policy  eps  init_scale  " + "  ".join(COLUMNS))
    for init_scale in (1.0, 2.0, 4.0):
        for name in POLICIES:
            for epsilon in (0.1, 0.2, 0.3, 0.5) if name != "random" else (1.0,):
                policy = make_policy(name, epsilon=epsilon)
                s = measure_coverage(policy, episodes=episodes, init_scale=init_scale)
                values = "  ".join(f"{s[c]:{len(c)}.2f}" for c in COLUMNS)
                print(f"{name:6s}  {epsilon:.1f}  {init_scale:10.0f}  {values}")


if __name__ == "__main__":
    main()
