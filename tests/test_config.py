"""Settings dataclasses (`latentbench.config`): the parameters derived from them, nested configs
(`cnfpf[nfpf.flow_steps=...]`), the stage groups, and the checkpoint round trip."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import pytest

from latentbench.checkpoint import config_from_dict
from latentbench.config import (
    check_choices,
    config_from_params,
    config_identity,
    config_params,
    nested,
    option,
)
from latentbench.errors import UsageError


@dataclass
class Inner:
    steps: int = option(10, "steps", stage="fit")
    mode: str = option("a", "mode", ("a", "b"), stage="fit")
    seed: int = option(0, "seed")


@dataclass
class Outer:
    epochs: int = option(2, "epochs", stage="train")
    inner: Inner = nested(Inner, "the inner model")
    seed: int = option(0, "seed")


def test_nested_fields_become_dotted_parameters_without_the_inner_seed() -> None:
    params = config_params(Outer)
    assert list(params) == ["epochs", "inner.steps", "inner.mode"]
    assert params["inner.steps"].default == 10 and params["inner.mode"].choices == ("a", "b")
    assert params["epochs"].stage == "train" and params["inner.steps"].stage == "inner: fit"


def test_dotted_parameters_build_the_nested_config() -> None:
    cfg = config_from_params(Outer, {"epochs": 3, "inner.steps": 7, "particles": 5}, seed=4)
    assert cfg == Outer(epochs=3, inner=Inner(steps=7), seed=4)
    assert Outer().inner is not Outer().inner  # a fresh default per instance


def test_choices_are_checked_inside_nested_configs() -> None:
    with pytest.raises(UsageError, match="inner"):
        check_choices(Outer(inner=Inner(mode="c")), "outer")


def test_a_stored_nested_config_comes_back_field_for_field() -> None:
    cfg = Outer(epochs=5, inner=Inner(steps=3, mode="b", seed=2))
    assert config_from_dict(Outer, dataclasses.asdict(cfg), source=Path("x.pt")) == cfg
    stored = dataclasses.asdict(cfg)
    del stored["inner"]["mode"]
    with pytest.raises(UsageError, match="lacks mode"):
        config_from_dict(Outer, stored, source=Path("x.pt"))


@dataclass
class Later:
    """Inner with a field added after its runs were made (`backfill`: what they did)."""

    steps: int = option(10, "steps", stage="fit")
    mode: str = option("a", "mode", ("a", "b"), stage="fit")
    seed: int = option(0, "seed")
    added: int = option(3, "added later", stage="fit", backfill=(0,))


@dataclass
class OuterLater:
    epochs: int = option(2, "epochs", stage="train")
    inner: Later = nested(Later, "the inner model")
    seed: int = option(0, "seed")


def test_a_field_added_at_its_old_value_leaves_the_identity_as_it_was() -> None:
    """Run ids, cache keys and resume checks compare `config_identity`: a backfilled field at
    its backfill value is left out (nested configs too), at any other value it counts."""
    old = config_identity(Outer(epochs=5, inner=Inner(steps=3)))
    assert config_identity(OuterLater(epochs=5, inner=Later(steps=3, added=0))) == old
    new = config_identity(OuterLater(epochs=5, inner=Later(steps=3)))
    assert new != old and new["inner"]["added"] == 3
    assert config_params(Later)["added"].backfill == (0,)


def test_an_option_added_at_its_old_value_keeps_every_run_id(monkeypatch) -> None:
    """A compare made before an option existed resumes after it is added: a backfilled
    parameter at its backfill value is not part of the run id; at another value it is."""
    from latentbench.registry import get_class, parse_methods
    from latentbench.runner import build_grid

    cls = get_class("ae-kf")
    assert cls.params["whiten"].backfill == (0,)
    ids = [r.run_id for r in build_grid(parse_methods("ae-kf,ae-kf[whiten=8]"), [0, 1], "abc")]
    before = {k: v for k, v in cls.params.items() if k != "whiten"}
    monkeypatch.setattr(cls, "params", before)
    old = [r.run_id for r in build_grid(parse_methods("ae-kf"), [0, 1], "abc")]
    assert ids[:2] == old and not set(ids[2:]) & set(old)


def test_cnfpf_holds_an_nfpf_config_not_copies_of_its_fields() -> None:
    from latentbench.methods.cnfpf.config import CNFPFConfig
    from latentbench.methods.nfpf.config import NFPFConfig

    names = {f.name for f in dataclasses.fields(CNFPFConfig)}
    assert "nfpf" in names and not any(n.startswith("nfpf_") for n in names)
    cfg = config_from_params(CNFPFConfig, {"nfpf.flow_steps": 7}, seed=3)
    assert cfg.nfpf_config() == NFPFConfig(flow_steps=7, seed=3)
