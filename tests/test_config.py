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


def test_cnfpf_holds_an_nfpf_config_not_copies_of_its_fields() -> None:
    from latentbench.methods.cnfpf.config import CNFPFConfig
    from latentbench.methods.nfpf.config import NFPFConfig

    names = {f.name for f in dataclasses.fields(CNFPFConfig)}
    assert "nfpf" in names and not any(n.startswith("nfpf_") for n in names)
    cfg = config_from_params(CNFPFConfig, {"nfpf.flow_steps": 7}, seed=3)
    assert cfg.nfpf_config() == NFPFConfig(flow_steps=7, seed=3)
