"""The nuisance tasks (dropout, noise, distractors): their generators' stated statistics, the
standard task's states kept byte for byte, the data layer's blanking, and their scoring."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import torch

from conftest import run_cli
from latentbench.collect import collect
from latentbench.data import load_dataset
from latentbench.datatypes import Observations
from latentbench.errors import UsageError
from latentbench.estimators.base import Estimator, FilterOutput
from latentbench.render import render
from latentbench.tasks import get_task
from latentbench.tasks import nuisance as nz

NUISANCE_TASKS = ("dropout", "noise", "distractors")


def _small(task: str, **changes: object):
    """The task's quick preset at a test's size (12 episodes of at most 120 steps)."""
    return replace(get_task(task).collect_config("quick"), episodes=12, max_steps=120, **changes)


@pytest.fixture(scope="module")
def small_sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The standard task and each nuisance task at the same small size and seed."""
    root = tmp_path_factory.mktemp("nuisance")
    out = {}
    for task in ("standard", *NUISANCE_TASKS):
        out[task] = root / f"{task}.h5"
        collect(_small(task), out[task])
    return out


@pytest.mark.parametrize("task", NUISANCE_TASKS)
def test_the_standard_tasks_states_to_the_byte(small_sets: dict[str, Path], task: str) -> None:
    """Same physics, policy, seeds and split: the EKF oracle, which reads the states, is the
    standard task's."""
    ref, ds = load_dataset(small_sets["standard"]), load_dataset(small_sets[task])
    for name in ("states", "actions", "episode", "step", "episode_split"):
        assert np.array_equal(getattr(ref, name), getattr(ds, name)), name
    assert (
        not ref.nuisance
        and set(ds.nuisance)
        == {
            "dropout": {"observed"},
            "noise": {"noise_level", "jitter"},
            "distractors": {"distractors"},
        }[task]
    )
    if task != "dropout":  # the frames themselves change (dropout stores the real ones)
        assert not np.array_equal(ref.images, ds.images)


def test_the_ekf_oracle_is_unchanged(small_sets: dict[str, Path]) -> None:
    from latentbench.estimators.ekf import EKFEstimator

    outs = []
    for task in ("standard", *NUISANCE_TASKS):
        ds = load_dataset(small_sets[task])
        train, val, test = (ds.split(s) for s in ("train", "val", "test"))
        est = EKFEstimator()
        est.fit(train, val, seed=3, device="cpu")
        obs = test.segments(50)
        outs.append(est.filter(Observations(obs.images, obs.controls, obs.states), seed=4))
    for out in outs[1:]:
        assert torch.equal(out.means, outs[0].means)


@pytest.mark.parametrize("task", NUISANCE_TASKS)
def test_same_seed_same_bytes(tmp_path: Path, small_sets: dict[str, Path], task: str) -> None:
    again = collect(_small(task), tmp_path / "again.h5")
    assert again.checksum == load_dataset(small_sets[task]).checksum
    other = collect(_small(task, seed=1), tmp_path / "other.h5")
    assert other.checksum != again.checksum


def test_dropout_mask_rate_first_frames_and_test_gaps() -> None:
    rng = np.random.default_rng(0)
    lengths = np.array([200, 120, 49, 150] * 25)
    test = np.arange(len(lengths)) % 4 == 0
    segment = 50
    obs = nz.dropout_mask(lengths, test, 0.5, rng, segment).astype(bool)
    starts = np.cumsum(lengths) - lengths
    step = np.arange(lengths.sum()) - np.repeat(starts, lengths)
    assert obs[step < nz.FIRST_SEEN].all()
    not_test = ~np.repeat(test, lengths) & (step >= nz.FIRST_SEEN)
    rate = 1 - obs[not_test].mean()  # about 14k Bernoulli(0.5) draws: sd 0.004
    assert abs(rate - 0.5) < 0.02
    for e in np.flatnonzero(test):
        for seg in range(0, lengths[e] - segment + 1, segment):
            seen = obs[starts[e] + seg : starts[e] + seg + segment]
            # a gap of GAP missing frames that starts after the segment's first FIRST_SEEN
            assert any(
                not seen[g : g + nz.GAP].any() for g in range(nz.FIRST_SEEN, segment - nz.GAP + 1)
            )
    # the gaps are what the random drops are not: test frames are missing more often
    in_test = np.repeat(test, lengths) & (step >= nz.FIRST_SEEN)
    assert 1 - obs[in_test].mean() > rate + 0.1


def test_the_gap_is_per_segment_of_the_presets_eval_length() -> None:
    from latentbench.presets import get_preset

    for preset in ("quick", "standard"):
        cfg = get_task("dropout").collect_config(preset)
        assert cfg.test_segment == get_preset(preset).compare.eval_length
    assert get_task("standard").collect_config("standard").test_segment == 0
    with pytest.raises(ValueError, match="segment must be at least 25"):
        nz.dropout_mask(np.array([60]), np.array([True]), 0.5, np.random.default_rng(0), 20)


def test_noise_levels_stay_in_range_drift_and_reach_both_ends() -> None:
    lengths = np.full(40, 300)
    lv = nz.noise_levels(lengths, 0.25, np.random.default_rng(0))
    assert lv.dtype == np.float32 and lv.min() >= 0 and lv.max() <= 0.25
    assert lv.min() < 0.01 and lv.max() > 0.24
    inside = np.ones(len(lv) - 1, dtype=bool)
    inside[np.cumsum(lengths)[:-1] - 1] = False  # steps across an episode boundary
    step = np.abs(np.diff(lv.astype(np.float64)))[inside]
    # N(0, 0.025^2) steps, reflected: mean |step| 0.025 sqrt(2 / pi) = 0.020
    assert 0.017 < step.mean() < 0.022
    assert np.corrcoef(lv[:-1][inside], lv[1:][inside])[0, 1] > 0.9  # a walk, not i.i.d.
    assert np.all(nz.noise_levels(lengths, 0.0, np.random.default_rng(0)) == 0)


def test_shake_and_noise_shift_and_noise_level() -> None:
    rng = np.random.default_rng(0)
    img = np.full((3, 16, 16, 1), 128, dtype=np.uint8)
    img[:, 8, 8] = 0  # one dark pixel to follow
    jitter = np.array([[0, 0], [2, -1], [-2, 2]], dtype=np.int8)
    out = nz.shake_and_noise(img, jitter, np.zeros(3, np.float32), rng)
    for k, (dy, dx) in enumerate(jitter):
        assert out[k, 8 + dy, 8 + dx, 0] == 0 and (out[k] == 0).sum() == 1
    flat = np.full((2, 64, 64, 1), 128, dtype=np.uint8)
    levels = np.array([0.05, 0.2], dtype=np.float32)
    noisy = nz.shake_and_noise(flat, np.zeros((2, 2), np.int8), levels, rng).astype(float)
    for k in range(2):  # 4096 pixels each, unclipped at mid grey: std within 5%
        assert abs((noisy[k] - 128).std() / (255 * levels[k]) - 1) < 0.05
    offsets = nz.jitter_offsets(5000, rng)
    assert set(np.unique(offsets)) == set(range(-nz.JITTER_PX, nz.JITTER_PX + 1))


def test_distractors_move_bounce_and_vary() -> None:
    lengths = np.full(30, 200)
    d = nz.distractor_discs(lengths, 32, 0.1, np.random.default_rng(0))
    assert d.shape == (6000, nz.MAX_DISCS, 5)
    present = d[..., 2] > 0
    per_episode = present[np.cumsum(lengths) - lengths].sum(1)
    assert per_episode.min() == 3 and per_episode.max() == nz.MAX_DISCS
    assert present[:, :3].all()  # the three slots `distractor_targets` reads
    r = d[..., 2][present]
    assert r.min() >= 0.5 * 3.2 - 1e-6 and r.max() <= 3.2 + 1e-6
    xy = d[..., :2][present]
    assert xy.min() >= 0 and xy.max() <= 32
    speed = np.linalg.norm(np.diff(d[:199, 0, :2], axis=0), axis=1)
    assert (speed > 0.2).mean() > 0.9  # moving every step (a bounce shortens one)
    front = d[..., 4][present]
    assert 0.3 < front.mean() < 0.7


def test_a_disc_in_front_hides_the_pole_and_one_behind_is_hidden() -> None:
    upright = np.zeros((1, 4))
    # at 128 px of the crop view the upright pole is about 4.7 pixels wide, its middle at
    # column 64, row 58: that pixel is all pole
    row, col = 58, 64
    clean = render(upright, image_size=128, channels=1)[0, :, :, 0]
    disc = np.array([[[64.0, 58.0, 10.0, 0.5, 0.0]]], dtype=np.float32)
    behind = render(upright, image_size=128, channels=1, discs=disc)[0, :, :, 0]
    disc[..., 4] = 1.0
    front = render(upright, image_size=128, channels=1, discs=disc)[0, :, :, 0]
    assert clean[row, col] == 161  # the pole's luma (202, 152, 101)
    assert behind[row, col] == 161 and front[row, col] == 128
    assert behind[row, col - 8] == 128 and clean[row, col - 8] == 255  # beside the pole


def test_the_data_layer_blanks_missing_frames(small_sets: dict[str, Path]) -> None:
    ds = load_dataset(small_sets["dropout"])
    observed = ds.nuisance["observed"].astype(bool)
    assert (ds.images[~observed] > 0).any()  # the file keeps the real frames
    for name in ("train", "val", "test"):
        split = ds.split(name)
        seen = observed[ds.split_frames(name)]
        assert torch.equal(split.observed, torch.from_numpy(seen))
        assert (split.images[~split.observed] == 0).all()
        kept = ds.images[ds.split_frames(name)[seen]].transpose(0, 3, 1, 2)
        assert torch.equal(split.images[split.observed], torch.from_numpy(kept))
    seg = ds.split("test").segments(50)
    assert seg.observed is not None and (seg.images[~seg.observed] == 0).all()
    assert seg.without_states().observed is seg.observed


def test_severity_is_checked(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="the standard task takes no --severity"):
        get_task("standard").check_severity(0.2)
    with pytest.raises(UsageError, match=r"--severity of the noise task .* must be in \[0, 1\]"):
        get_task("noise").check_severity(1.5)
    res = run_cli(
        "collect", "--task", "dropout", "--severity", "1", "--out", str(tmp_path / "d.h5")
    )
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "--severity of the dropout task" in res.stderr and not list(tmp_path.iterdir())


def test_step_groups_and_distractor_targets() -> None:
    frames = np.arange(12).reshape(2, 6)
    observed = np.ones(12, dtype=np.uint8)
    observed[[3, 7]] = 0
    g = nz.step_groups("dropout", {"observed": observed}, frames, 0.5)
    assert list(g) == ["missing"] and np.flatnonzero(g["missing"].ravel()).tolist() == [3, 7]
    level = np.linspace(0, 0.2, 12).astype(np.float32)
    g = nz.step_groups("noise", {"noise_level": level}, frames, 0.2)
    assert list(g) == ["noise1", "noise2", "noise3", "noise4"]
    assert sum(m.sum() for m in g.values()) == 12 and g["noise4"].ravel()[-1]
    assert nz.step_groups("", {}, frames, 0.0) == {}
    d = nz.distractor_discs(np.array([12]), 32, 0.1, np.random.default_rng(0))
    t = nz.distractor_targets({"distractors": d}, frames)
    assert t.shape == (2, 6, 6) and np.allclose(t[1, 0], d[6, :3, :2].ravel())


class _Recorder(Estimator):
    """Records every image tensor and mask the harness hands it, in fit and in filter."""

    name = "recorder"
    seen: ClassVar[list[tuple[str, torch.Tensor, torch.Tensor | None]]] = []

    def fit(self, train, val, *, seed, device) -> None:
        self.seen.extend([("train", train.images, train.observed),
                          ("val", val.images, val.observed)])  # fmt: skip

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        self.seen.append(("filter", obs.images, obs.observed))
        z = obs.float_images().flatten(2)
        return FilterOutput(means=torch.stack((z.mean(2), z.std(2)), -1))


def test_no_estimator_reads_a_missing_frame(small_sets: dict[str, Path], monkeypatch) -> None:
    """Through the harness: every frame an estimator is handed where the file's frame is
    missing is blank, and it is told which ones those are (train, val, probe and test)."""
    from latentbench import runner
    from latentbench.registry import MethodSpec

    path = small_sets["dropout"]
    ds = load_dataset(path)
    monkeypatch.setattr(runner, "get_class", lambda name: _Recorder)
    (spec,) = runner.build_grid([MethodSpec("pca")], [0], ds.checksum)  # any real name
    ctx = runner.CompareContext(str(path), ds.checksum, "unused")
    _Recorder.seen.clear()
    row, _ = runner.execute_run(spec, ctx)
    assert row["status"] == "ok", row["reason"]
    assert [k for k, _, _ in _Recorder.seen] == ["train", "val", "filter", "filter"]
    n_missing = 0
    for _, images, observed in _Recorder.seen:
        assert observed is not None and observed.shape == images.shape[: observed.ndim]
        assert (images[~observed] == 0).all()
        n_missing += int((~observed).sum())
    assert n_missing > 500
    # the scores on the missing steps alone
    assert np.isfinite(row["r2_x_missing"]) and "cov90_missing" in row


def test_per_frame_methods_predict_or_hold_through_a_gap(small_sets: dict[str, Path]) -> None:
    """pca rolls its fitted dynamics through a missing frame; the readout holds the last
    observed frame's reading; both read the frames they saw as before."""
    from latentbench.estimators.pca import PCAEstimator
    from latentbench.estimators.readout import ReadoutEstimator

    ds = load_dataset(small_sets["dropout"])
    train, val, test = (ds.split(s) for s in ("train", "val", "test"))
    obs = test.segments(50).without_states()
    pca = PCAEstimator(components=4)
    pca.fit(train.without_states(), val, seed=0, device="cpu")
    out = pca.filter(obs, seed=0).means.double()
    a, b, c = pca._dynamics()
    seen = obs.observed
    for i, t in zip(*torch.nonzero(~seen[:, 1:], as_tuple=True), strict=True):
        want = out[i, t] @ a.T + obs.controls[i, t].double() @ b.T + c
        torch.testing.assert_close(out[i, t + 1], want, atol=1e-4, rtol=1e-4)
    clean = pca.filter(Observations(obs.images, obs.controls), seed=0).means
    assert torch.equal(clean[seen], pca.filter(obs, seed=0).means[seen])
    readout = ReadoutEstimator(model="ridge")
    readout.fit(train, val, seed=0, device="cpu")
    held = readout.filter(obs, seed=0).means
    last = obs.last_seen()
    for i, t in zip(*torch.nonzero(~seen, as_tuple=True), strict=True):
        assert torch.equal(held[i, t], held[i, last[i, t]])


def _run(path: Path, cls: type | None, method: str, monkeypatch) -> dict:
    from latentbench import runner
    from latentbench.registry import MethodSpec

    ds = load_dataset(path)
    if cls is not None:
        monkeypatch.setattr(runner, "get_class", lambda name: cls)
    (spec,) = runner.build_grid([MethodSpec(method)], [0], ds.checksum)
    row, _ = runner.execute_run(spec, runner.CompareContext(str(path), ds.checksum, "unused"))
    assert row["status"] == "ok", row["reason"]
    return row


def test_the_noise_and_distractor_columns(small_sets: dict[str, Path], monkeypatch) -> None:
    """Per noise level, the oracle's coverage is there; the distractor probe reads nothing of
    the discs from the oracle's state, and all of them from a latent that holds them."""
    from latentbench.scoring import distractor_r2

    noise = _run(small_sets["noise"], None, "ekf", monkeypatch)
    for k in range(1, nz.NOISE_BINS + 1):
        assert 0.5 < noise[f"cov90_noise{k}"] <= 1.0 and noise[f"r2_theta_noise{k}"] > 0.9
    assert not np.isfinite(noise.get("r2_distractor", np.nan))
    oracle = _run(small_sets["distractors"], None, "ekf", monkeypatch)
    assert np.isfinite(oracle["r2_distractor"]) and oracle["r2_distractor"] < 0.1
    # the metric itself: a latent that holds the discs' positions (plus a little noise)
    d = nz.distractor_discs(np.full(40, 50), 32, 0.1, np.random.default_rng(1))
    frames = np.arange(2000).reshape(40, 50)
    target = nz.distractor_targets({"distractors": d}, frames)
    g = torch.Generator().manual_seed(0)
    z = torch.from_numpy(target) + 0.1 * torch.randn(target.shape, generator=g, dtype=torch.float64)
    out_a, out_b = FilterOutput(means=z[:20]), FilterOutput(means=z[20:])
    assert distractor_r2(out_a, target[:20], out_b, target[20:], burn_in=5) > 0.99
    blind_a, blind_b = (FilterOutput(means=torch.randn(20, 50, 6, generator=g)) for _ in "ab")
    assert distractor_r2(blind_a, target[:20], blind_b, target[20:], burn_in=5) < 0.05


def test_predecessors_never_point_at_a_missing_frame() -> None:
    seen = torch.tensor([[False, False, True, False, True, True]])
    obs = Observations(torch.zeros(1, 6, 1, 4, 4, dtype=torch.uint8), torch.zeros(1, 6, 1),
                       observed=seen)  # fmt: skip
    assert obs.predecessors().tolist() == [0, 1, 2, 2, 2, 4]
    assert obs.last_seen().tolist() == [[0, 1, 2, 2, 4, 5]]
    from latentbench.datatypes import SplitData

    split = SplitData(torch.zeros(10, 1, 4, 4, dtype=torch.uint8), torch.zeros(10, 1),
                      torch.tensor([4, 6]),
                      observed=torch.tensor([1, 0, 0, 1, 0, 0, 1, 0, 0, 1]).bool())  # fmt: skip
    assert split.predecessors().tolist() == [0, 0, 0, 0, 4, 5, 6, 6, 6, 6]


def test_compare_warns_when_the_gaps_are_not_per_scored_segment(tmp_path: Path) -> None:
    from latentbench.compare import run_compare
    from latentbench.presets import PRESETS
    from latentbench.registry import parse_methods

    path = tmp_path / "d.h5"
    collect(_small("dropout", test_segment=25), path)
    with pytest.warns(UserWarning, match="one gap in every 25 test frames but compare scores"):
        run_compare(data=path, specs=parse_methods("ekf"), seeds=[0], out=tmp_path / "r",
                    preset=PRESETS["quick"], progress=False, control_episodes=0)  # fmt: skip
