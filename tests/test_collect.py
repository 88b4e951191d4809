from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from latentbench.collect import collect
from latentbench.data import load_dataset
from latentbench.envs.cartpole import make_env
from latentbench.presets import PRESETS
from latentbench.render import in_view


def test_replay_reproduces_every_state(tiny_dataset: Path) -> None:
    ds = load_dataset(tiny_dataset)
    env = make_env()
    env.reset(seed=0)
    checked = 0
    for ep in range(ds.n_episodes):
        idx = np.flatnonzero(ds.episode == ep)
        env.unwrapped.state = ds.states[idx[0]].copy()
        for i in idx[:-1]:
            assert ds.actions[i] in (0, 1)
            env.step(int(ds.actions[i]))
            # exact equality: the recorded state is gymnasium's own float64 state
            np.testing.assert_array_equal(env.unwrapped.state, ds.states[i + 1])
            checked += 1
        assert ds.actions[idx[-1]] == -1
    env.close()
    assert checked > 100


def test_every_frame_is_in_view_and_splits_cover(tiny_dataset: Path) -> None:
    ds = load_dataset(tiny_dataset)
    assert in_view(ds.states, ds.attrs["view"]["name"]).all()
    assert sorted(set(ds.episode_split.tolist())) == [0, 1, 2]
    assert ds.images.shape[1:] == (32, 32, 1)
    assert ds.attrs["env_id"] == "CartPole-v1"
    assert ds.attrs["policy"]["policy"] == "lqr"


def test_same_seed_same_checksum_other_seed_differs(tmp_path: Path) -> None:
    cfg = replace(PRESETS["quick"].collect, episodes=4, max_steps=30, policy="lqr")
    a = collect(cfg, tmp_path / "a.h5").checksum
    b = collect(cfg, tmp_path / "b.h5").checksum
    c = collect(replace(cfg, seed=1), tmp_path / "c.h5").checksum
    assert a == b
    assert a != c


def test_init_scale_widens_the_start(tmp_path: Path) -> None:
    cfg = replace(PRESETS["quick"].collect, episodes=20, max_steps=1, policy="random")
    narrow = load_dataset(collect(cfg, tmp_path / "n.h5").path)
    wide = load_dataset(collect(replace(cfg, init_scale=3.0), tmp_path / "w.h5").path)
    first_n = narrow.states[narrow.step == 0]
    first_w = wide.states[wide.step == 0]
    assert np.abs(first_n).max() <= 0.05
    assert np.abs(first_w).max() > 0.05 and np.abs(first_w).max() <= 0.15


def test_killed_collect_leaves_no_file(tmp_path: Path) -> None:
    out = tmp_path / "killed.h5"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "latentbench",
            "collect",
            "--out",
            str(out),
            "--episodes",
            "3000",
            "--max-steps",
            "200",
            "--policy",
            "lqr",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    time.sleep(6.0)
    assert proc.poll() is None, "collect finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert not out.exists()
    leftovers = [p for p in tmp_path.iterdir() if p.name != "killed.h5"]
    # a SIGKILL can leave the temp file, but never anything that looks finished
    assert all(p.name.startswith(".killed.h5.") and p.suffix == ".tmp" for p in leftovers)
