"""The coverage sweep behind the swing-up policy's constants and epsilon (docs/tasks.md).

Run: `.venv/bin/python bench/swingup_coverage.py [--episodes 100]`. Each row rolls the
swing-up task (its standard size, `--episodes` episodes, the standard seed) with one setting of
the policy's braking bounds and epsilon changed, and prints `tasks.coverage.coverage` of the
states (no rendering). The first row is the shipped setting.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from types import MappingProxyType

from latentbench import policies
from latentbench.collect import rollout
from latentbench.tasks import get_task
from latentbench.tasks.coverage import coverage

ROWS = (  # (pump_bound, balance_bound, epsilon)
    (0.45, 0.50, 0.15),
    (0.40, 0.50, 0.20),
    (0.45, 0.55, 0.20),
    (0.35, 0.45, 0.20),
    (0.50, 0.70, 0.10),
    (0.30, 0.50, 0.20),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100, help="episodes per row")
    episodes = parser.parse_args().episodes
    base = dict(policies.SWINGUP)
    cfg = replace(get_task("swingup").collect_config("standard"), episodes=episodes)
    print("| pump bound | balance bound | epsilon | beyond pi/2 | near upright | rotations "
          "| mean length | frames |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for pump, balance, eps in ROWS:
        swing = base | {"pump_bound": pump, "balance_bound": balance}
        policies.SWINGUP = MappingProxyType(swing)  # type: ignore[misc]
        arrays, _ = rollout(replace(cfg, epsilon=eps))
        c = coverage(arrays["states"], arrays["episode"], cfg.view)
        print(f"| {pump:.2f} | {balance:.2f} | {eps:.2f} | {c['frac_beyond_horizontal']:.3f} | "
              f"{c['frac_near_upright']:.3f} | {c['frac_rotation_episodes']:.2f} | "
              f"{c['mean_episode_length']:.1f} | {len(arrays['states'])} |")  # fmt: skip
    policies.SWINGUP = MappingProxyType(base)  # type: ignore[misc]


if __name__ == "__main__":
    main()
