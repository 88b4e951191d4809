from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from conftest import synthetic_arrays
from latentbench.data import checksum, load_dataset, write_dataset
from latentbench.errors import DatasetError


def test_round_trip(synthetic_dataset: Path) -> None:
    ds = load_dataset(synthetic_dataset)
    arrays = synthetic_arrays()
    for name in arrays:
        np.testing.assert_array_equal(getattr(ds, name), arrays[name])
    assert ds.checksum == checksum(arrays)
    assert ds.attrs["image_size"] == 8


def test_checksum_catches_a_flipped_byte(synthetic_dataset: Path) -> None:
    with h5py.File(synthetic_dataset, "r+") as f:
        img = f["images"][()]
        img[3, 2, 1, 0] ^= 1
        f["images"][...] = img
    with pytest.raises(DatasetError, match="checksum mismatch"):
        load_dataset(synthetic_dataset)


def test_checksum_covers_the_split(synthetic_dataset: Path) -> None:
    with h5py.File(synthetic_dataset, "r+") as f:
        sp = f["episode_split"][()]
        sp[0] = (sp[0] + 1) % 3
        f["episode_split"][...] = sp
    with pytest.raises(DatasetError, match="checksum"):
        load_dataset(synthetic_dataset)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda a: a.__setitem__("step", a["step"] + 1), "step must count"),
        (lambda a: a["actions"].__setitem__(11, 0), "actions must be"),
        (lambda a: a["states"].__setitem__((0, 0), np.nan), "NaN"),
        (lambda a: a.__setitem__("episode_split", a["episode_split"][:2]), "one code per episode"),
    ],
)
def test_invalid_content_is_refused(tmp_path: Path, mutate, message: str) -> None:
    arrays = synthetic_arrays()
    mutate(arrays)
    with pytest.raises(DatasetError, match=message):
        write_dataset(tmp_path / "bad.h5", arrays, {"image_size": 8, "channels": 1})
    assert not (tmp_path / "bad.h5").exists()
    assert list(tmp_path.iterdir()) == []


def test_not_hdf5_and_missing_and_truncated(tmp_path: Path, synthetic_dataset: Path) -> None:
    with pytest.raises(DatasetError, match="no such dataset file"):
        load_dataset(tmp_path / "nope.h5")
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        load_dataset(junk)
    data = synthetic_dataset.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError):
        load_dataset(cut)


def test_wrong_format(tmp_path: Path) -> None:
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(DatasetError, match="not a latentbench dataset"):
        load_dataset(path)


def test_splits_and_controls(synthetic_dataset: Path) -> None:
    ds = load_dataset(synthetic_dataset)
    train = ds.split("train")
    # episodes 0 and 3 are train (codes 0,1,2,0)
    assert train.lengths.tolist() == [12, 15]
    assert train.images.shape == (27, 1, 8, 8)
    a = synthetic_arrays()
    np.testing.assert_array_equal(train.states.numpy()[:12], a["states"][:12])
    u = train.controls[:, 0].numpy()
    expected = np.where(a["actions"][:12] < 0, 0, 2 * a["actions"][:12] - 1)
    np.testing.assert_array_equal(u[:12], expected)
    assert u[11] == 0 and u[-1] == 0


def test_windows_never_cross_episodes(synthetic_dataset: Path) -> None:
    ds = load_dataset(synthetic_dataset)
    train = ds.split("train")
    # mark each frame with its episode via the state column
    ep_of_frame = torch.repeat_interleave(torch.arange(train.n_episodes), train.lengths)
    train.states = ep_of_frame[:, None].double().repeat(1, 4)
    g = torch.Generator().manual_seed(0)
    seen = 0
    for _ in range(20):
        for batch in train.windows(5, 3, generator=g):
            assert batch.images.shape[1:] == (5, 1, 8, 8)
            assert batch.images.dtype == torch.uint8
            assert batch.controls.shape == (batch.n_traj, 5, 1)
            eps = batch.states[..., 0]
            assert (eps == eps[:, :1]).all()
            seen += batch.n_traj
    assert seen > 0
    with pytest.raises(DatasetError, match="no episode of at least"):
        next(train.windows(100, 2, generator=g))


def test_segments_are_non_overlapping(synthetic_dataset: Path) -> None:
    train = load_dataset(synthetic_dataset).split("train")
    seg = train.segments(6)
    # episode lengths 12 and 15 -> 2 + 2 segments of 6 frames
    assert seg.images.shape[:2] == (4, 6)
    starts = train.window_starts(6)
    assert starts.tolist() == [0, 6, 12, 18]
