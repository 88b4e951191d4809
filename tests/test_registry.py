from __future__ import annotations

from pathlib import Path

import pytest

from latentbench.errors import UsageError
from latentbench.registry import (
    MethodSpec,
    _split_top,
    available,
    get_class,
    load_grid_toml,
    parse_methods,
)


def test_labels_are_deterministic_and_sorted() -> None:
    a = MethodSpec("nfpf", {"particles": 100, "epochs": 2})
    b = MethodSpec("nfpf", {"epochs": 2, "particles": 100})
    assert a.label == b.label == "nfpf[epochs=2,particles=100]"
    assert MethodSpec("pca").label == "pca"


def test_split_respects_brackets() -> None:
    assert _split_top("ekf[measure=full,noise_x=0.1],pca") == [
        "ekf[measure=full,noise_x=0.1]",
        "pca",
    ]
    with pytest.raises(UsageError, match="unbalanced"):
        _split_top("ekf[measure=full")


def test_grid_expansion_and_types() -> None:
    specs = parse_methods("pca[components=4|8],ekf[measure=full]")
    assert [s.label for s in specs] == [
        "pca[components=4]",
        "pca[components=8]",
        "ekf[measure=full]",
    ]
    assert specs[0].params["components"] == 4 and isinstance(specs[0].params["components"], int)


def test_unknown_parameter_names_the_known_ones() -> None:
    with pytest.raises(UsageError, match="known parameters: .*components"):
        parse_methods("pca[bogus=1]")


def test_bad_values() -> None:
    with pytest.raises(UsageError, match="integer"):
        parse_methods("pca[components=many]")
    with pytest.raises(UsageError, match="must be one of"):
        parse_methods("ekf[measure=velocities]")
    with pytest.raises(UsageError, match="unknown method"):
        parse_methods("kalmanator")


def test_all_lists_builtins() -> None:
    names = [s.name for s in parse_methods("all")]
    assert {"ekf", "pca"} <= set(names)
    assert set(names) == set(available())
    assert get_class("pca").name == "pca"


def test_toml_grid(tmp_path: Path) -> None:
    cfg = tmp_path / "grid.toml"
    cfg.write_text('[methods.pca]\ncomponents = [4, 8]\n[methods.ekf]\nmeasure = "full"\n')
    assert [s.label for s in load_grid_toml(cfg)] == [
        "pca[components=4]",
        "pca[components=8]",
        "ekf[measure=full]",
    ]
    cfg.write_text("[methods.pca\n")
    with pytest.raises(UsageError, match="not valid TOML"):
        load_grid_toml(cfg)
    with pytest.raises(UsageError, match="no such config"):
        load_grid_toml(tmp_path / "missing.toml")


def test_each_record_names_its_estimators_settings_and_trainer() -> None:
    """The registry's settings path (read by `latentbench train` without importing torch) is
    the estimator's own `config_class`; every learned built-in has a trainer."""
    from latentbench.registry import BUILTIN

    for name, rec in BUILTIN.items():
        cls = get_class(name)
        assert rec.config_class() is cls.config_class, name
        assert (cls.trainer_class is None) == (cls.config_class is None), name
