"""Config dataclasses and the estimator parameters derived from them (no torch import).

A learned method declares its settings once, as a dataclass whose fields are made with
`option(default, help, choices)`. From that one declaration come the estimator's parameters
(`config_params`: default, help text and choices per field), the `latentbench train METHOD`
flags, the validation of choices (`check_choices`), and the config rebuilt from a run's
parameters (`config_from_params`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, TypeVar

from latentbench.errors import UsageError

__all__ = [
    "ParamValue",
    "ParamSpec",
    "option",
    "config_params",
    "config_from_params",
    "check_choices",
    "field_help",
]

ParamValue = int | float | str | bool
C = TypeVar("C")


@dataclass
class ParamSpec:
    """A declared estimator parameter: its default and a one-line help text."""

    default: ParamValue
    help: str = ""
    choices: tuple[ParamValue, ...] | None = None


def option(default: ParamValue, help: str, choices: tuple[ParamValue, ...] | None = None) -> Any:
    """A config field with its one default, one help text and (optionally) allowed values."""
    return dataclasses.field(default=default, metadata={"help": help, "choices": choices})


def field_help(f: dataclasses.Field[Any]) -> str:
    """The help text of a config field made with `option` ("" otherwise)."""
    return str(f.metadata.get("help", ""))


def config_params(cls: type, *, exclude: tuple[str, ...] = ("seed",)) -> dict[str, ParamSpec]:
    """Estimator parameters of a config dataclass: one ParamSpec per field but `exclude`.

    `seed` is excluded by default: the harness gives every run its own seed.
    """
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        out[f.name] = ParamSpec(f.default, field_help(f), f.metadata.get("choices"))  # type: ignore[arg-type]
    return out


def config_from_params(cls: type[C], params: dict[str, Any], **fixed: Any) -> C:
    """The config `cls` from estimator parameters: its fields' values, plus `fixed` ones.

    Parameters that are not fields of `cls` (test-time settings such as particle counts) are
    the estimator's own and are left out; every field of `cls` keeps one default.
    """
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    return cls(**{k: v for k, v in params.items() if k in names}, **fixed)


def check_choices(cfg: Any, method: str) -> None:
    """Raise UsageError when a field made with `choices` holds another value."""
    for f in dataclasses.fields(cfg):
        allowed = f.metadata.get("choices")
        if allowed is not None and getattr(cfg, f.name) not in allowed:
            raise UsageError(
                f"{method}: {f.name} must be one of {', '.join(map(str, allowed))}, "
                f"got {getattr(cfg, f.name)!r}"
            )
