"""Tests of checkpoint files: round trip, refusal of tampered, truncated and foreign files."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from latentbench.checkpoint import config_from_dict, load_checkpoint, save_checkpoint
from latentbench.errors import UsageError


def _write(path: Path) -> dict[str, torch.Tensor]:
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters())
    net(torch.ones(1, 3)).sum().backward()
    opt.step()
    tensors = dict(net.state_dict())
    save_checkpoint(
        path,
        kind="demo",
        tensors=tensors,
        config={"a": 1, "b": [1.5, "x"]},
        dataset_checksum="abc123",
        state={"epoch": 3, "optimizer": opt.state_dict()},
    )
    return tensors


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "model.pt"
    tensors = _write(path)
    ckpt = load_checkpoint(path, kind="demo")
    assert ckpt.config == {"a": 1, "b": [1.5, "x"]}
    assert ckpt.dataset_checksum == "abc123" and ckpt.state["epoch"] == 3
    for k, v in tensors.items():
        torch.testing.assert_close(ckpt.tensors[k], v, rtol=0, atol=0)
    opt = torch.optim.Adam(torch.nn.Linear(3, 2).parameters())
    opt.load_state_dict(ckpt.state["optimizer"])
    assert [p.name for p in tmp_path.joinpath("sub").iterdir()] == ["model.pt"]  # no temp left


def test_tampered_content_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    marker = torch.arange(16, dtype=torch.float32) + 1000.5
    save_checkpoint(
        path, kind="demo", tensors={"w": marker}, config={"a": 1}, dataset_checksum="abc123"
    )
    ref = path.read_bytes()
    for old, new in ((marker.numpy().tobytes()[8:12], b"\x00\x00\x80\x3f"), (b"abc123", b"abd123")):
        assert ref.count(old) == 1
        path.write_bytes(ref.replace(old, new))
        with pytest.raises(UsageError, match="model.pt"):
            load_checkpoint(path)
    path.write_bytes(ref)
    torch.testing.assert_close(load_checkpoint(path).tensors["w"], marker)


def test_truncated_garbage_and_foreign_files_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    _write(path)
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(UsageError, match="model.pt"):
        load_checkpoint(path)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(UsageError, match="model.pt"):
        load_checkpoint(path)
    torch.save({"weights": torch.zeros(2)}, path)
    with pytest.raises(UsageError, match="not a latentbench checkpoint"):
        load_checkpoint(path)
    with pytest.raises(UsageError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_wrong_kind_and_bad_config(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    _write(path)
    with pytest.raises(UsageError, match="expected 'nfpf'"):
        load_checkpoint(path, kind="nfpf")
    with pytest.raises(UsageError, match="plain JSON"):
        save_checkpoint(path, kind="demo", tensors={}, config={"f": object()})


@dataclass
class _Cfg:
    width: int = 8
    depth: int = 2


def test_config_from_dict_needs_exactly_the_fields() -> None:
    assert config_from_dict(_Cfg, {"width": 3, "depth": 1}, source="m.pt") == _Cfg(3, 1)
    with pytest.raises(UsageError, match=r"m.pt: checkpoint config lacks depth; it was written"):
        config_from_dict(_Cfg, {"width": 3}, source="m.pt")
    with pytest.raises(UsageError, match="lacks width and has unknown heads"):
        config_from_dict(_Cfg, {"depth": 3, "heads": 2}, source="m.pt")
    with pytest.raises(UsageError, match="not a dict"):
        config_from_dict(_Cfg, [1, 2], source="m.pt")


def test_a_backfilled_field_missing_from_an_older_checkpoint_takes_what_they_did() -> None:
    """ae-kf's q_floor came after checkpoints without it, which floored nothing: they load
    with 0, not with today's default (1e-4)."""
    from dataclasses import asdict

    from latentbench.methods.ae_kf.config import AEKFConfig

    old = {k: v for k, v in asdict(AEKFConfig(epochs=3)).items() if k != "q_floor"}
    assert AEKFConfig().q_floor == 1e-4
    assert config_from_dict(AEKFConfig, old, source="m.pt") == AEKFConfig(epochs=3, q_floor=0.0)
    with pytest.raises(UsageError, match="lacks lr"):
        config_from_dict(AEKFConfig, {k: v for k, v in old.items() if k != "lr"}, source="m.pt")
