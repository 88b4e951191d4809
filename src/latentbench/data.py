"""The dataset file (docs/design.md section 3): write, read, validate, and batches for estimators.

One HDF5 file per dataset. Frames of an episode are contiguous and in order; splits are by
episode. The content checksum (sha256) covers images, states, actions, episode, step and
episode_split, and the nuisance arrays a task stores (`NUISANCE_ARRAYS`: which frames are
observed, each frame's pixel-noise level and camera jitter, the distractors' discs) where the
file has them, so a flipped byte anywhere in the data or a changed split is caught on load; a
file without nuisance arrays keeps the checksum it had before they existed.

Nuisance arrays are for the harness (scoring per noise level, the distractor probe), never for
an estimator, with one exception that is the point of the dropout task: `observed` reaches
every estimator as `SplitData.observed`, and the image of a frame that is not observed is
blanked (all zeros) here, whatever the file holds there, before anything else reads it.

Everything an estimator reads comes through `SplitData`: frames as uint8 tensors (moved to the
model's device by the estimator), controls u_t in {-1, +1} (0 after an episode's last frame),
and true states only when the harness allows it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from latentbench.datatypes import SplitData
from latentbench.errors import DatasetError
from latentbench.io import atomic_path

__all__ = [
    "FORMAT_VERSION",
    "SPLITS",
    "NUISANCE_ARRAYS",
    "Dataset",
    "SplitData",
    "checksum",
    "write_dataset",
    "load_dataset",
    "actions_to_controls",
]

FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
_ARRAYS = {
    "images": np.uint8,
    "states": np.float64,
    "actions": np.int64,
    "episode": np.int64,
    "step": np.int64,
    "episode_split": np.int8,
}
#: optional per-frame arrays of the nuisance tasks (`latentbench.tasks.nuisance`): name ->
#: (dtype, shape after the frame axis)
NUISANCE_ARRAYS: dict[str, tuple[type, tuple[int | None, ...]]] = {
    "observed": (np.uint8, ()),  # 1 where the frame was seen, 0 where it is missing
    "noise_level": (np.float32, ()),  # the pixel noise's standard deviation, of full scale
    "jitter": (np.int8, (2,)),  # the camera's shift (rows, columns) in image pixels
    "distractors": (np.float32, (None, 5)),  # (K, [x, y, radius, shade, front]), image px
}


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """sha256 (hex) over the content arrays in a fixed order, dtype and byte order.

    Arguments:
        arrays: images, states, actions, episode, step, episode_split, and the nuisance arrays
            present (other keys ignored).
    """
    h = hashlib.sha256()
    names = [*_ARRAYS, *(k for k in NUISANCE_ARRAYS if k in arrays)]
    for name in names:
        dtype = _ARRAYS.get(name) or NUISANCE_ARRAYS[name][0]
        a = np.ascontiguousarray(arrays[name], dtype=np.dtype(dtype).newbyteorder("<"))
        h.update(name.encode())
        h.update(np.asarray(a.shape, dtype="<i8").tobytes())
        h.update(a.tobytes())
    return h.hexdigest()


def actions_to_controls(actions: np.ndarray) -> np.ndarray:
    """Map actions (F,) in {0, 1, -1 = none} to controls (F, 1) float32 in {-1, +1, 0}."""
    u = np.where(actions < 0, 0.0, 2.0 * actions - 1.0).astype(np.float32)
    return u[:, None]


def write_dataset(path: str | Path, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> str:
    """Validate `arrays`, then write them and `attrs` atomically to `path`; return the checksum.

    Arguments:
        arrays: images (F, H, W, C) uint8, states (F, 4) float64, actions (F,) int64,
            episode (F,) int64, step (F,) int64, episode_split (E,) int8 codes into SPLITS;
            optionally the nuisance arrays (`NUISANCE_ARRAYS`), (F, ...) each.
        attrs: JSON-serializable metadata; dict values are stored as JSON strings.
    """
    extra: dict[str, np.ndarray] = {
        k: np.asarray(arrays[k], dtype=v[0]) for k, v in NUISANCE_ARRAYS.items() if k in arrays
    }
    arrays = {k: np.asarray(arrays[k], dtype=v) for k, v in _ARRAYS.items()} | extra
    _check_arrays(arrays, Path(path))
    digest = checksum(arrays)
    import h5py

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", track_order=True) as f:
            for name, a in arrays.items():
                if name == "images":
                    chunk = (min(len(a), 256), *a.shape[1:]) if len(a) else None
                    f.create_dataset(
                        name,
                        data=a,
                        chunks=chunk,
                        compression="gzip",
                        compression_opts=4,
                        shuffle=True,
                    )
                else:
                    f.create_dataset(name, data=a)
            for key, value in attrs.items():
                f.attrs[key] = json.dumps(value) if isinstance(value, dict | list) else value
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["split_names"] = ",".join(SPLITS)
            f.attrs["checksum"] = digest
    return digest


def _check_arrays(a: dict[str, np.ndarray], path: Path) -> None:
    """Raise DatasetError naming the first inconsistency in the content arrays."""
    where = f"{path}: "
    n = len(a["images"])
    if a["images"].ndim != 4 or a["images"].shape[3] not in (1, 3):
        raise DatasetError(where + f"images must be (frames, H, W, 1|3), got {a['images'].shape}")
    if n == 0:
        raise DatasetError(where + "dataset has no frames")
    if a["states"].shape != (n, 4):
        raise DatasetError(where + f"states must be ({n}, 4), got {a['states'].shape}")
    for name in ("actions", "episode", "step"):
        if a[name].shape != (n,):
            raise DatasetError(where + f"{name} must be ({n},), got {a[name].shape}")
    if not np.isfinite(a["states"]).all():
        raise DatasetError(where + "states contain NaN or inf")
    ep, st, act = a["episode"], a["step"], a["actions"]
    if ep[0] != 0 or np.any(np.diff(ep) < 0) or np.any(np.diff(ep) > 1):
        raise DatasetError(where + "episode ids must start at 0 and be contiguous and increasing")
    n_ep = int(ep[-1]) + 1
    starts = np.r_[0, np.flatnonzero(np.diff(ep)) + 1]
    lengths = np.diff(np.r_[starts, n])
    expected_step = np.arange(n) - np.repeat(starts, lengths)
    if not np.array_equal(st, expected_step):
        raise DatasetError(where + "step must count 0, 1, ... within each episode")
    last = np.zeros(n, dtype=bool)
    last[starts[1:] - 1] = True
    last[-1] = True
    if np.any(act[last] != -1) or np.any((act[~last] != 0) & (act[~last] != 1)):
        raise DatasetError(where + "actions must be 0/1, and -1 on each episode's last frame")
    sp = a["episode_split"]
    if sp.shape != (n_ep,):
        raise DatasetError(where + f"episode_split must have one code per episode ({n_ep})")
    if np.any((sp < 0) | (sp >= len(SPLITS))):
        raise DatasetError(where + "episode_split codes must be 0 (train), 1 (val) or 2 (test)")
    for name, (_, tail) in NUISANCE_ARRAYS.items():
        if name not in a:
            continue
        shape = a[name].shape
        if (
            shape[:1] != (n,)
            or len(shape) != 1 + len(tail)
            or any(
                want is not None and got != want for got, want in zip(shape[1:], tail, strict=True)
            )
        ):
            raise DatasetError(where + f"{name} must have one entry per frame, got {shape}")
        if name == "observed" and np.any(a[name] > 1):
            raise DatasetError(where + "observed must be 0 (missing) or 1 (seen)")


@dataclass
class Dataset:
    """A loaded, validated dataset: numpy arrays plus attributes."""

    path: Path
    images: np.ndarray  # (F, H, W, C) uint8
    states: np.ndarray  # (F, 4) float64
    actions: np.ndarray  # (F,) int64
    episode: np.ndarray  # (F,) int64
    step: np.ndarray  # (F,) int64
    episode_split: np.ndarray  # (E,) int8
    attrs: dict[str, Any]
    #: the nuisance arrays the file holds (`NUISANCE_ARRAYS`), (F, ...) each
    nuisance: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def checksum(self) -> str:
        return str(self.attrs["checksum"])

    @property
    def n_episodes(self) -> int:
        return int(self.episode_split.shape[0])

    def episode_lengths(self) -> np.ndarray:
        """(E,) frames per episode."""
        return np.bincount(self.episode, minlength=self.n_episodes)

    def split_frames(self, name: str) -> np.ndarray:
        """(F_split,) indices into the file's frames of the episodes in split `name`."""
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}")
        eps = np.flatnonzero(self.episode_split == SPLITS.index(name))
        return np.flatnonzero(np.isin(self.episode, eps))

    def split(self, name: str) -> SplitData:
        """Frames of the episodes in split `name` (train, val or test), with true states.

        Where the file has an `observed` array, the split carries it and the images of the
        frames that are not observed are all zeros, whatever the file holds there.
        """
        frames = self.split_frames(name)
        eps = np.flatnonzero(self.episode_split == SPLITS.index(name))
        lengths = self.episode_lengths()[eps]
        images = torch.from_numpy(np.ascontiguousarray(self.images[frames].transpose(0, 3, 1, 2)))
        observed = None
        if "observed" in self.nuisance:
            observed = torch.from_numpy(self.nuisance["observed"][frames].astype(bool))
            images[~observed] = 0
        return SplitData(
            images=images,
            controls=torch.from_numpy(actions_to_controls(self.actions[frames])),
            lengths=torch.from_numpy(lengths.astype(np.int64)),
            states=torch.from_numpy(self.states[frames]),
            name=name,
            observed=observed,
        )


def load_dataset(path: str | Path, *, verify: bool = True) -> Dataset:
    """Open, validate and read a dataset file; raise DatasetError saying exactly what is wrong."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such dataset file")
    if not p.is_file():
        raise DatasetError(f"{p}: not a file")
    import h5py

    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise DatasetError(f"{p}: not a readable HDF5 file ({_short(exc)})") from None
    try:
        with f:
            version = f.attrs.get("format_version")
            if version is None:
                raise DatasetError(f"{p}: not a latentbench dataset (no format_version attribute)")
            if int(version) != FORMAT_VERSION:
                raise DatasetError(
                    f"{p}: dataset format version {int(version)}, this latentbench reads "
                    f"{FORMAT_VERSION}"
                )
            missing = [k for k in _ARRAYS if k not in f]
            if missing:
                raise DatasetError(f"{p}: missing dataset(s) {', '.join(missing)}")
            arrays = {}
            for name, dtype in _ARRAYS.items():
                ds = f[name]
                if ds.dtype != np.dtype(dtype):
                    raise DatasetError(
                        f"{p}: {name} has dtype {ds.dtype}, expected {np.dtype(dtype)}"
                    )
                arrays[name] = ds[()]
            for name, (kind, _) in NUISANCE_ARRAYS.items():
                if name in f:
                    if f[name].dtype != np.dtype(kind):
                        raise DatasetError(
                            f"{p}: {name} has dtype {f[name].dtype}, expected {np.dtype(kind)}"
                        )
                    arrays[name] = f[name][()]
            attrs = {k: _attr(v) for k, v in f.attrs.items()}
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"{p}: corrupt or truncated HDF5 file ({_short(exc)})") from None
    _check_arrays(arrays, p)
    stored = attrs.get("checksum")
    if stored is None:
        raise DatasetError(f"{p}: no checksum attribute")
    if verify:
        actual = checksum(arrays)
        if actual != stored:
            raise DatasetError(
                f"{p}: checksum mismatch (stored {str(stored)[:12]}..., content "
                f"{actual[:12]}...): the file was modified or is corrupt"
            )
    for key in ("image_size", "channels"):
        if key not in attrs:
            raise DatasetError(f"{p}: missing attribute {key}")
    h, w, c = arrays["images"].shape[1:]
    if (h, w, c) != (int(attrs["image_size"]), int(attrs["image_size"]), int(attrs["channels"])):
        raise DatasetError(
            f"{p}: images are {h}x{w}x{c} but attributes say {attrs['image_size']} px, "
            f"{attrs['channels']} channel(s)"
        )
    nuisance = {k: arrays.pop(k) for k in NUISANCE_ARRAYS if k in arrays}
    return Dataset(path=p, attrs=attrs, nuisance=nuisance, **arrays)


def _attr(v: Any) -> Any:
    """Decode an HDF5 attribute: bytes to str, numpy scalars to Python, JSON strings to dicts."""
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v


def _short(exc: BaseException) -> str:
    return str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
