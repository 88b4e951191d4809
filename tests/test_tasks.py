"""The task registry and the swing-up task's data: gymnasium's physics exactly, the coverage
the issue asks for on the standard dataset, the standard task unchanged byte for byte."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from latentbench.circular import wrap_angle
from latentbench.collect import build, collect, collect_or_reuse, rollout
from latentbench.data import load_dataset
from latentbench.envs.cartpole import make_env
from latentbench.errors import UsageError
from latentbench.presets import PRESETS
from latentbench.render import in_view
from latentbench.tasks import TASKS, get_task, preset_of_dataset, task_of
from latentbench.tasks.coverage import COVERAGE_TARGETS, coverage

#: content checksum of `latentbench collect --preset quick` before tasks existed (main at
#: 972b7d3): the standard task must keep writing these very bytes
QUICK_CHECKSUM = "2fc89ca196f45708513b5e87e8df7ee03926f7a6d15a9845060a83c1d85b6fb1"
#: ... and of `--preset standard` since 45f6b96, whose axle arithmetic moved one pixel of one
#: frame by one grey level; the published standard run (d8bc1c9) has 2412d782f75a before it
STANDARD_CHECKSUM = "91e48b38a29565fca4167d871b189d21b292b8e5dd2c7cc2de57ccfb0005dbb2"


def test_registry_names_and_lookup() -> None:
    assert list(TASKS) == ["standard", "swingup", "dropout", "noise", "distractors"]
    assert get_task("swingup").circular and not get_task("standard").circular
    known = "known tasks: standard, swingup, dropout, noise, distractors"
    with pytest.raises(UsageError, match=f"unknown task 'balance'; {known}"):
        get_task("balance")


def test_the_standard_task_is_the_preset_itself() -> None:
    for name, preset in PRESETS.items():
        assert get_task("standard").collect_config(name) == preset.collect
    assert task_of({}).name == "standard"  # a dataset written before tasks
    assert task_of({"collect_config": json.dumps({"task": "swingup"})}).name == "swingup"


@pytest.mark.parametrize(
    ("preset", "checksum"), [("quick", QUICK_CHECKSUM), ("standard", STANDARD_CHECKSUM)]
)
def test_standard_datasets_keep_their_checksums(tmp_path: Path, preset, checksum) -> None:
    """A renderer or simulator change that moves a single byte of either preset fails here."""
    res = collect(get_task("standard").collect_config(preset), tmp_path / f"{preset}.h5")
    assert res.checksum == checksum


def test_a_file_from_before_tasks_is_reused(tmp_path: Path) -> None:
    import h5py

    cfg = replace(PRESETS["quick"].collect, episodes=3, max_steps=20)
    path = tmp_path / "old.h5"
    collect(cfg, path)
    with h5py.File(path, "r+") as f:  # as main wrote it: no task in its collect_config
        old = {k: v for k, v in asdict(cfg).items() if k != "task"}
        f.attrs["collect_config"] = json.dumps(old)
    assert collect_or_reuse(cfg, path).reused


def test_swingup_sizes_and_preset_of_dataset() -> None:
    task = get_task("swingup")
    for name in PRESETS:
        cfg = task.collect_config(name)
        assert (cfg.task, cfg.policy, cfg.view) == ("swingup", "swingup", "swingup")
        assert preset_of_dataset({"collect_config": asdict(cfg)}) == name
    assert preset_of_dataset({"collect_config": "not json"}) is None


def _replay(path: Path) -> int:
    """Step gymnasium's CartPoleEnv from every stored state with the stored action; assert the
    next stored state is its result exactly. Returns the number of transitions checked."""
    ds = load_dataset(path)
    env = make_env()
    env.reset(seed=0)
    raw = env.unwrapped
    worst, checked = 0.0, 0
    for i in np.flatnonzero(ds.actions >= 0):
        assert ds.episode[i + 1] == ds.episode[i]
        raw.state = ds.states[i].copy()
        raw.steps_beyond_terminated = None
        raw.step(int(ds.actions[i]))
        worst = max(worst, float(np.abs(raw.state - ds.states[i + 1]).max()))
        checked += 1
    env.close()
    assert worst == 0.0
    return checked


def test_swingup_replays_gymnasiums_step_exactly(swingup_quick: Path) -> None:
    assert _replay(swingup_quick) == 30 * 250


def test_swingup_starts_hanging_and_ignores_termination(swingup_quick: Path) -> None:
    ds = load_dataset(swingup_quick)
    first = ds.states[ds.step == 0]
    assert np.all(np.abs(first[:, 2] - np.pi) <= 0.05)  # theta = pi + gymnasium's reset noise
    assert np.all(np.abs(first[:, [0, 1, 3]]) <= 0.05)
    assert (ds.episode_lengths() == 251).all()  # none ended at gymnasium's 12 degrees
    assert ds.attrs["task"]["name"] == "swingup" and ds.attrs["view"]["name"] == "swingup"


def test_swingup_same_seed_same_bytes(tmp_path: Path) -> None:
    cfg = replace(get_task("swingup").collect_config("quick"), episodes=4, max_steps=60)
    a, _ = build(cfg, tmp_path / "a.h5")
    b, _ = build(cfg, tmp_path / "b.h5")
    c, _ = build(replace(cfg, seed=1), tmp_path / "c.h5")
    for key in ("images", "states", "actions", "episode", "step", "episode_split"):
        assert a[key].tobytes() == b[key].tobytes()
    assert a["states"].tobytes() != c["states"].tobytes()


@pytest.mark.slow
def test_standard_swingup_coverage_meets_the_targets() -> None:
    cfg = get_task("swingup").collect_config("standard")
    arrays, _ = rollout(cfg)
    cov = coverage(arrays["states"], arrays["episode"], cfg.view)
    for key, at_least in COVERAGE_TARGETS:
        assert cov[key] >= at_least, (key, cov)
    assert in_view(arrays["states"], cfg.view).all()


def test_coverage_counts_rotations_and_angles() -> None:
    # one episode hanging still, one turning once (theta pi -> -pi), one near upright
    still = np.tile([0.0, 0.0, np.pi, 0.0], (10, 1))
    turn = np.zeros((10, 4))
    turn[:, 2] = np.linspace(np.pi, -np.pi, 10)
    up = np.zeros((10, 4))
    up[:, 2] = 0.1 + 4 * np.pi  # two turns from upright: still near upright
    cov = coverage(np.concatenate([still, turn, up]), np.repeat([0, 1, 2], 10), "swingup")
    assert cov["frac_rotation_episodes"] == pytest.approx(1 / 3)
    near = np.abs(wrap_angle(turn[:, 2])) < 0.3
    assert cov["frac_near_upright"] == pytest.approx((10 + near.sum()) / 30)
    beyond = np.abs(wrap_angle(turn[:, 2])) > np.pi / 2
    assert cov["frac_beyond_horizontal"] == pytest.approx((10 + beyond.sum()) / 30)
    assert cov["mean_episode_length"] == 10.0 and cov["frac_in_view"] == 1.0


@pytest.mark.slow
def test_collecting_the_standard_swingup_dataset_takes_under_two_minutes(tmp_path: Path) -> None:
    t0 = time.perf_counter()
    res = collect(get_task("swingup").collect_config("standard"), tmp_path / "s.h5")
    assert time.perf_counter() - t0 < 120.0
    assert res.n_frames > 50_000


def test_cli_unknown_task_is_one_line_status_2(tmp_path: Path) -> None:
    res = run_cli("collect", "--task", "swing", "--out", str(tmp_path / "d.h5"))
    assert res.returncode == 2
    assert res.stderr.strip() == (
        "error: unknown task 'swing'; known tasks: standard, swingup, dropout, noise, distractors"
    )
    assert list(tmp_path.iterdir()) == []


def test_cli_collect_task_and_info(tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    res = run_cli("collect", "--task", "swingup", "--episodes", "3", "--max-steps", "40", "--out",
               str(out))  # fmt: skip
    assert res.returncode == 0, res.stderr
    info = run_cli("info", str(out))
    assert info.returncode == 0, info.stderr
    for word in ("task swingup", "start=hanging", "terminate=False", "cos_theta", "view swingup",
                 "policy=swingup", "swingup_catch=0.4", "frac_rotation_episodes"):  # fmt: skip
        assert word in info.stdout, (word, info.stdout)
    res = run_cli("collect", "--task", "swingup", "--renderer", "gymnasium", "--episodes", "3",
               "--out", str(tmp_path / "g.h5"))  # fmt: skip
    assert res.returncode == 2 and "use --renderer raster" in res.stderr
