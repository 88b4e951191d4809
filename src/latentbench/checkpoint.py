"""Checkpoint files: tensors plus a plain config dict, safe to load (docs/design.md section 7).

A checkpoint is one `torch.save` file holding only tensors and plain Python values (dict, list,
str, int, float, bool, None), so it loads with ``torch.load(..., weights_only=True)``: no code is
unpickled. It records what produced it (`kind`, e.g. "nfpf"), the model config, the sha256
checksum of the dataset it was trained on, free training state (epoch, optimizer state,
history), and a sha256 digest over all of that. Loading recomputes the digest, so a file whose
bytes were changed, cut short or replaced is refused with a `UsageError` naming the file.

Writes go through `latentbench.io.atomic_path`: a crash mid-write never leaves a half file.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import Tensor

from latentbench.errors import UsageError
from latentbench.io import atomic_path

__all__ = [
    "FORMAT",
    "VERSION",
    "Checkpoint",
    "config_from_dict",
    "save_checkpoint",
    "load_checkpoint",
]

FORMAT = "latentbench-checkpoint"
VERSION = 1


C = TypeVar("C")


@dataclass
class Checkpoint:
    """A loaded checkpoint.

    Attributes:
        kind: what wrote it (a trainer name, e.g. "nfpf").
        tensors: model parameters and buffers by name (a state dict), on the CPU.
        config: the plain config dict the model is rebuilt from.
        dataset_checksum: sha256 of the dataset the model was trained on ("" if unknown).
        state: free training state (epoch, optimizer state dict, history, ...).
    """

    kind: str
    tensors: dict[str, Tensor]
    config: dict[str, Any]
    dataset_checksum: str = ""
    state: dict[str, Any] = field(default_factory=dict)


def _digest(obj: Any, h: Any) -> None:
    """Feed a canonical encoding of a nested plain structure of tensors into sha256 `h`."""
    if isinstance(obj, Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}".encode())
        for key in sorted(obj, key=repr):
            h.update(repr(key).encode())
            _digest(obj[key], h)
    elif isinstance(obj, list | tuple):
        h.update(f"L{len(obj)}".encode())
        for item in obj:
            _digest(item, h)
    elif obj is None or isinstance(obj, bool | int | float | str):
        h.update(repr(obj).encode())
    else:
        raise TypeError(f"checkpoint values must be tensors or plain values, got {type(obj)}")


def _content_digest(payload: dict[str, Any]) -> str:
    h = hashlib.sha256()
    _digest({k: v for k, v in payload.items() if k != "digest"}, h)
    return h.hexdigest()


def save_checkpoint(
    path: str | Path,
    *,
    kind: str,
    tensors: dict[str, Tensor],
    config: dict[str, Any],
    dataset_checksum: str = "",
    state: dict[str, Any] | None = None,
) -> None:
    """Write a checkpoint atomically.

    Arguments:
        path: the file to write (its folder is created).
        kind: what wrote it, checked on load.
        tensors: name -> tensor (e.g. `module.state_dict()`); stored on the CPU.
        config: plain, JSON-serializable config dict.
        dataset_checksum: sha256 of the training dataset.
        state: plain training state (tensors allowed inside, e.g. an optimizer state dict).
    """
    try:
        json.dumps(config)
    except TypeError as exc:
        raise UsageError(f"checkpoint config must be plain JSON values ({exc})") from None
    payload: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind,
        "config": config,
        "dataset_checksum": dataset_checksum,
        "tensors": {k: v.detach().cpu() for k, v in tensors.items()},
        "state": state or {},
    }
    payload["digest"] = _content_digest(payload)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: str | Path, *, kind: str | None = None) -> Checkpoint:
    """Read and verify a checkpoint written by `save_checkpoint`.

    Arguments:
        path: the checkpoint file.
        kind: if given, the checkpoint must have been written by this trainer.

    Raises:
        UsageError: missing, unreadable, corrupt, tampered or foreign file (message names it).
    """
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{p}: no such checkpoint file")
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to unpickle means a bad file
        first = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise UsageError(f"{p}: not a readable checkpoint ({first})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise UsageError(f"{p}: not a latentbench checkpoint")
    if payload.get("version") != VERSION:
        raise UsageError(f"{p}: checkpoint version {payload.get('version')}, expected {VERSION}")
    try:
        digest = _content_digest(payload)
    except TypeError as exc:
        raise UsageError(f"{p}: checkpoint holds unexpected values ({exc})") from None
    if digest != payload.get("digest"):
        raise UsageError(f"{p}: checkpoint digest mismatch: the file was modified or is corrupt")
    if kind is not None and payload["kind"] != kind:
        raise UsageError(f"{p}: a {payload['kind']!r} checkpoint, expected {kind!r}")
    return Checkpoint(
        kind=str(payload["kind"]),
        tensors=dict(payload["tensors"]),
        config=dict(payload["config"]),
        dataset_checksum=str(payload["dataset_checksum"]),
        state=dict(payload["state"]),
    )


def config_from_dict(cls: type[C], data: Any, *, source: str | Path) -> C:
    """Rebuild a config dataclass from a checkpoint's stored dict, field for field.

    A stored config must name exactly the fields of `cls`. Filling a missing field with today's
    default would silently build another architecture (and then fail on the tensor shapes with
    an obscure message), so a config written by another latentbench version is refused with a
    message that names the fields that differ; the one exception is a field declared with
    `option(..., backfill=(value,))`, added later, which an older checkpoint lacks: it loads with
    the value every older checkpoint had.

    Arguments:
        cls: a dataclass type such as `NFPFConfig`.
        data: the stored dict. source: the checkpoint file, named in errors.

    Raises:
        UsageError: `data` is not a dict, lacks a field of `cls` or has one `cls` lacks.
    """
    if not isinstance(data, dict):
        raise UsageError(f"{source}: checkpoint config for {cls.__name__} is not a dict")
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    backfill = {
        f.name: f.metadata["backfill"][0]
        for f in fields(cls)  # type: ignore[arg-type]
        if f.metadata.get("backfill") is not None
    }
    data = {**{k: v for k, v in backfill.items() if k not in data}, **data}
    missing, extra = sorted(names - data.keys()), sorted(set(data) - names)
    if missing or extra:
        parts = ([f"lacks {', '.join(missing)}"] if missing else []) + (
            [f"has unknown {', '.join(map(str, extra))}"] if extra else []
        )
        raise UsageError(
            f"{source}: checkpoint config {' and '.join(parts)}; it was written by another "
            "latentbench version, so train it again"
        )
    kwargs = dict(data)
    for f in fields(cls):  # type: ignore[arg-type]
        inner = f.metadata.get("nested")  # a config holding another (`latentbench.config.nested`)
        if isinstance(inner, type):
            kwargs[f.name] = config_from_dict(inner, data[f.name], source=source)
    return cls(**kwargs)
