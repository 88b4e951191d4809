"""Models shared between the runs of one compare: trained once, loaded by every run needing it.

`compare` gives each local run the folder ``<out>/cache``. A method whose training contains
another method's (CNFPF pre-trains exactly the NFPF model the ``nfpf`` row of the same
replicate trains) asks `shared_checkpoint` for it: the first run trains it under a file lock,
the others wait for that lock and load the finished checkpoint. The key hashes the training
config with the train split's bytes, the device and torch's thread count, so a reused model is
the one the run would have trained itself, bit for bit: sharing changes what a run costs,
never its numbers. The training seconds are kept beside the checkpoint, so that a run which
reuses a model still reports its full cost (`Estimator.reused_fit_s`).

Shared trainings nest: NFPF's staged start is ae-kf's autoencoder, shared with the ae-kf row,
and CNFPF shares NFPF's whole model. A model's recorded seconds are its full cost, the nested
models it reused included, and each call says how much of that it did not spend itself.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from latentbench.config import config_identity
from latentbench.datatypes import SplitData
from latentbench.io import atomic_write_text
from latentbench.training import Trainer, load_with, train_with

if TYPE_CHECKING:
    from latentbench.checkpoint import Checkpoint

__all__ = ["shared_checkpoint", "split_digest", "take_waited_s", "train_shared"]


def split_digest(split: SplitData) -> str:
    """sha256 of a split's images, controls and episode lengths (what a training run reads)."""
    h = hashlib.sha256()
    for t in (split.images, split.controls, split.lengths):
        h.update(t.contiguous().numpy().tobytes())
    return h.hexdigest()


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold an exclusive lock on `path` (created if missing) for the block; waits for it."""
    try:
        import fcntl
    except ImportError:  # no flock (Windows): runs then may train the same model twice
        yield
        return
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


_LOCAL = threading.local()  # per thread: .open, the shared trainings running; .waited


@dataclass
class _Open:
    """A shared training running in this thread: the seconds of the models it reused, and the
    seconds it spent waiting for another run to finish one."""

    reused: float = 0.0
    waited: float = 0.0


def _open() -> list[_Open]:
    if not hasattr(_LOCAL, "open"):
        _LOCAL.open = []
    return _LOCAL.open


def take_waited_s() -> float:
    """Seconds this thread's shared-model calls spent waiting for other runs since the last
    call (outside any shared training), and reset: the harness takes them out of `fit_s`."""
    waited = float(getattr(_LOCAL, "waited", 0.0))
    _LOCAL.waited = 0.0
    return waited


def shared_checkpoint(
    cache_dir: Path, name: str, key: dict[str, Any], train: Callable[[Path], None]
) -> tuple[Path, float, float]:
    """The finished checkpoint for `key`, trained here unless another run already did.

    Arguments:
        cache_dir: the compare's shared folder. name: file prefix (the method trained).
        key: JSON-able description of the training (config, data digest, device); torch's
            thread count is added, since it changes the floats.
        train: writes the finished checkpoint to the path it is given (resuming a checkpoint
            left there by a run that died).

    Returns:
        (checkpoint path, seconds its training cost in all, seconds of that not spent in this
        call: all of them where the model was loaded, else those of the shared models its
        training reused). Neither counts the time spent waiting for another run to finish a
        model (`take_waited_s`).
    """
    full = {**key, "torch_threads": torch.get_num_threads()}
    digest = hashlib.sha256(json.dumps(full, sort_keys=True, default=str).encode()).hexdigest()
    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"{name}-{digest[:16]}.pt"
    meta = path.with_suffix(".json")  # written last: its presence means the model is finished
    stack = _open()
    asked = time.perf_counter()
    with _locked(path.with_suffix(".lock")):
        waited = time.perf_counter() - asked
        if meta.exists():
            fit_s = float(json.loads(meta.read_text())["fit_s"])
            reused = fit_s
        else:
            t0 = time.perf_counter()
            stack.append(_Open())
            try:
                train(path)
            finally:
                inner = stack.pop()
            reused, waited = inner.reused, waited + inner.waited
            fit_s = time.perf_counter() - t0 - inner.waited + reused
            record = {"fit_s": fit_s, "reused_s": reused, "key": full}
            atomic_write_text(meta, json.dumps(record, indent=1, default=str))
    if stack:  # inside another shared training: its cost includes what this one reused
        stack[-1].reused += reused
        stack[-1].waited += waited
    else:
        _LOCAL.waited = float(getattr(_LOCAL, "waited", 0.0)) + waited
    return path, fit_s, reused


def device_key(device: str | torch.device) -> str:
    """The device a model is trained on, spelled one way: "cuda" and "cuda:0" (a parameter's
    device) name the same GPU, and so the same shared model."""
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", torch.cuda.current_device())
    return str(dev)


def train_shared(
    trainer_class: type[Trainer],
    train: SplitData,
    val: SplitData,
    cfg: Any,
    cache_dir: Path,
    *,
    device: str = "cpu",
) -> tuple[Any, Checkpoint, float, float]:
    """`train_with(trainer_class, ...)` once per compare: the model of `cfg` on these splits from
    the compare's shared folder, trained here (resumably) if no run has trained it yet; its
    training may share its own first stage through the same folder.

    Returns:
        (model in eval mode, its checkpoint, the seconds its training cost in all, the seconds
        of that not spent here: see `shared_checkpoint`).
    """
    key = {
        "config": config_identity(cfg),
        "train": split_digest(train),
        "val": split_digest(val),
        "device": device_key(device),
    }

    def run(path: Path) -> None:
        train_with(
            trainer_class, train, val, cfg, out=path, resume=True, device=device,
            cache_dir=Path(cache_dir),
        )  # fmt: skip

    path, fit_s, reused = shared_checkpoint(Path(cache_dir), trainer_class.kind, key, run)
    model, ckpt = load_with(trainer_class, path, device)
    return model, ckpt, fit_s, reused
