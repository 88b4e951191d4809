"""Rebuild the shipped seed-0 DQN agent (`src/latentbench/assets/dqn_cartpole_seed0.pt`).

Run from a checkout: `.venv/bin/python bench/dqn_asset.py [--out PATH]`. It trains SB3's DQN
with the default budget on one CPU thread (a few minutes) and writes the agent file into the
source tree (never into an installed package); the same versions give the same bytes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from latentbench.dqn import DQN_DEFAULT_TIMESTEPS, EVAL_EPISODES, save_dqn_agent, train_dqn

ASSET = Path(__file__).resolve().parents[1] / "src" / "latentbench" / "assets"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ASSET / "dqn_cartpole_seed0.pt")
    args = parser.parse_args()
    state_dict, config = train_dqn(seed=0, timesteps=DQN_DEFAULT_TIMESTEPS, progress=True)
    save_dqn_agent(args.out, state_dict, config)
    args.out.chmod(0o644)  # a package file, not a private temp file
    print(f"wrote {args.out} (key {config['key']})")
    print(f"greedy returns over {EVAL_EPISODES} episodes: {config['eval_returns']}")
    print(f"mean return {config['eval_mean_return']:.1f}")


if __name__ == "__main__":
    main()
