"""The readout oracle: ridge recovers a linear function of the pixels, the CNN is seeded, and the
harness gives a `needs_train_states` estimator the train split's states and nothing else."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import pytest
import torch

from latentbench import runner
from latentbench.data import SplitData, load_dataset
from latentbench.errors import UsageError, WorkError
from latentbench.estimators.base import Estimator, FilterOutput, Observations
from latentbench.estimators.readout import ReadoutEstimator, frame_features
from latentbench.registry import MethodSpec


def linear_split(rng: np.random.Generator, n: int, w: np.ndarray) -> SplitData:
    """Random 8x8 frames whose state is a known linear function of frame t's pixels."""
    images = torch.from_numpy(rng.integers(0, 256, (n, 1, 8, 8), dtype=np.uint8))
    states = images.flatten(1).double() / 255.0 @ torch.from_numpy(w) + 0.3
    lengths = torch.full((n // 50,), 50, dtype=torch.long)
    controls = torch.zeros(n, 1)
    return SplitData(images, controls, lengths, states)


@pytest.mark.parametrize("frames", [1, 3])
def test_ridge_recovers_a_linear_function_of_the_pixels(frames: int) -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=(64, 4))
    train, test = linear_split(rng, 2000, w), linear_split(rng, 500, w)
    est = ReadoutEstimator(model="ridge", frames=frames, ridge=1e-8)
    est.fit(train, train.without_states(), seed=0, device="cpu")
    obs = Observations(test.images.view(10, 50, 1, 8, 8), test.controls.view(10, 50, 1))
    out = est.filter(obs, seed=0)
    assert out.means.shape == (10, 50, 4) and out.covariances is None and out.predict is None
    pred = out.means.reshape(-1, 4).numpy()
    true = test.states.numpy()
    r2 = 1 - ((pred - true) ** 2).mean(0) / true.var(0)
    assert (r2 > 0.999).all(), r2
    assert est.dynamics_matrices() is None


def test_features_repeat_the_first_frame_and_take_differences() -> None:
    images = torch.arange(4, dtype=torch.uint8).view(4, 1, 1, 1) * 10
    prev = torch.tensor([0, 0, 1, 2])
    f = frame_features(images, prev, 3)[:, :, 0, 0, 0] * 255
    expect = torch.tensor([[0, 0, 0], [10, 10, 0], [20, 10, 10], [30, 10, 10]]).float()
    torch.testing.assert_close(f, expect, rtol=0, atol=1e-4)


@pytest.fixture(scope="module")
def tiny_splits(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    return ds.split("train"), ds.split("test").segments(20)


def test_cnn_is_seeded_and_scores_the_state(tiny_splits) -> None:
    train, test = tiny_splits
    outs = []
    for _ in range(2):
        est = ReadoutEstimator(epochs=3, max_steps=20, batch=32)
        est.fit(train, train.without_states(), seed=4, device="cpu")
        outs.append(est.filter(test.without_states(), seed=0).means)
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)
    assert outs[0].shape == (test.n_traj, 20, 4)
    assert len(est.losses) <= 3 and est.extra_columns()["readout_train_loss"] > 0


def test_bad_use(tiny_splits) -> None:
    train, test = tiny_splits
    with pytest.raises(UsageError, match="train split's true states"):
        ReadoutEstimator(model="ridge").fit(train.without_states(), train, seed=0, device="cpu")
    with pytest.raises(UsageError, match="must be one of"):
        ReadoutEstimator(frames=4)
    with pytest.raises(UsageError, match="epochs"):
        ReadoutEstimator(epochs=0)
    with pytest.raises(WorkError, match="before fit"):
        ReadoutEstimator().filter(test.without_states(), seed=0)
    est = ReadoutEstimator(model="ridge", frames=1)
    est.fit(train, train, seed=0, device="cpu")
    small = Observations(test.images[..., :16, :16], test.controls)
    with pytest.raises(UsageError, match="fitted on frames"):
        est.filter(small, seed=0)


class _Spy(Estimator):
    """Records which inputs arrived with true states; latent = the frame mean."""

    name = "spy"
    seen: ClassVar[list[tuple[str, bool]]] = []

    def fit(self, train, val, *, seed, device) -> None:
        self.seen.append(("train", train.states is not None))
        self.seen.append(("val", val.states is not None))

    def filter(self, obs: Observations, *, seed: int) -> FilterOutput:
        self.seen.append(("filter", obs.states is not None))
        z = obs.float_images().flatten(2)
        return FilterOutput(means=torch.stack((z.mean(2), z.std(2)), -1))


class _Blind(_Spy):
    seen: ClassVar[list[tuple[str, bool]]] = []


class _TrainStates(_Spy):
    needs_train_states = True
    seen: ClassVar[list[tuple[str, bool]]] = []


class _AllStates(_Spy):
    needs_states = True
    seen: ClassVar[list[tuple[str, bool]]] = []


@pytest.mark.parametrize(
    ("cls", "expect"),
    [
        (_Blind, {"train": False, "val": False, "filter": False}),
        (_TrainStates, {"train": True, "val": False, "filter": False}),
        (_AllStates, {"train": True, "val": True, "filter": True}),
    ],
)
def test_harness_gives_states_only_as_declared(tiny_dataset, monkeypatch, cls, expect) -> None:
    """needs_train_states: train states only; never val, probe or test (filter) states."""
    from latentbench.data import load_dataset

    monkeypatch.setattr(runner, "get_class", lambda name: cls)
    checksum = load_dataset(tiny_dataset).checksum
    (spec,) = runner.build_grid([MethodSpec("readout")], [0], checksum)  # any real name
    ctx = runner.CompareContext(str(tiny_dataset), checksum, "unused", eval_length=20)
    cls.seen.clear()
    row, _ = runner.execute_run(spec, ctx)
    assert row["status"] == "ok", row["reason"]
    kinds = [k for k, _ in cls.seen]
    assert kinds == ["train", "val", "filter", "filter"]  # probe segments, then test segments
    for kind, has_states in cls.seen:
        assert has_states == expect[kind], (kind, has_states)


def test_readout_is_a_supervised_method_in_the_listing() -> None:
    """`latentbench list` says which rows see true states: the readout (train states) is
    `supervised`, the EKF `oracle`."""
    from typer.testing import CliRunner

    from latentbench.cli import app

    res = CliRunner().invoke(app, ["list"], env={"COLUMNS": "300"})
    assert res.exit_code == 0
    rows = {x.split("│")[1].strip(): x.split("│")[2].strip() for x in res.output.splitlines()
            if x.startswith("│ ")}  # fmt: skip
    assert rows["readout"] == "supervised" and rows["ekf"] == "oracle"


def test_readout_regresses_the_swingup_targets(swingup_quick) -> None:
    """On the swing-up task the readout is fitted on, and outputs, the 5 probe targets."""
    checksum = load_dataset(swingup_quick).checksum
    (spec,) = runner.build_grid(
        [MethodSpec("readout", {"epochs": 3, "max_steps": 400})], [0], checksum
    )
    ctx = runner.CompareContext(str(swingup_quick), checksum, "unused")
    keep: dict = {}
    row = runner.run_one(spec, ctx, keep)
    assert keep["probe"].linear.shape == (5, 5)
    assert row["r2_x"] > 0.9 and row["r2_cos_theta"] > 0.8 and row["r2_sin_theta"] > 0.8, row
    assert row["angle_err_deg"] < 20
