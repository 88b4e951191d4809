"""Config dataclasses and the estimator parameters derived from them (no torch import).

A learned method declares its settings once, as a dataclass whose fields are made with
`option(default, help, choices, stage=...)`. From that one declaration come the estimator's
parameters (`config_params`: default, help text and choices per field), the `latentbench train
METHOD` flags, the validation of choices (`check_choices`), and the config rebuilt from a run's
parameters (`config_from_params`).

A field made with `nested(OtherConfig)` holds a whole other method's settings (CNFPF holds the
NFPF it starts from): its parameters are the other config's, named `field.name` (for example
`cnfpf[nfpf.flow_steps=1000]`), and they are not copied.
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
    "nested",
    "config_params",
    "config_from_params",
    "check_choices",
    "field_help",
    "identity",
    "config_identity",
    "at_backfill",
]

ParamValue = int | float | str | bool
C = TypeVar("C")


@dataclass
class ParamSpec:
    """A declared estimator parameter: its default, a one-line help text, its allowed values
    (None: any of its type) and the stage of training it belongs to ("" for test-time and
    other settings), by which `latentbench list NAME` groups it. `backfill`: as `option`'s."""

    default: ParamValue
    help: str = ""
    choices: tuple[ParamValue, ...] | None = None
    stage: str = ""
    backfill: tuple[ParamValue] | None = None


def option(
    default: ParamValue,
    help: str,
    choices: tuple[ParamValue, ...] | None = None,
    *,
    stage: str = "",
    backfill: tuple[ParamValue] | None = None,
) -> Any:
    """A config field with its one default, one help text, (optionally) allowed values and the
    stage of training it belongs to. `backfill`: the field was added after checkpoints were
    written, and `(value,)` is what every one of them did, so a checkpoint without the field
    loads with that value (`checkpoint.config_from_dict`; it may differ from today's default)."""
    meta = {"help": help, "choices": choices, "stage": stage, "backfill": backfill}
    return dataclasses.field(default=default, metadata=meta)


def nested(cls: type, help: str) -> Any:
    """A config field holding another config dataclass `cls` (its defaults unless given)."""
    return dataclasses.field(default_factory=cls, metadata={"help": help, "nested": cls})


def _nested_class(f: dataclasses.Field[Any]) -> type | None:
    cls = f.metadata.get("nested")
    return cls if isinstance(cls, type) else None


def field_help(f: dataclasses.Field[Any]) -> str:
    """The help text of a config field made with `option` ("" otherwise)."""
    return str(f.metadata.get("help", ""))


def config_params(cls: type, *, exclude: tuple[str, ...] = ("seed",)) -> dict[str, ParamSpec]:
    """Estimator parameters of a config dataclass: one ParamSpec per field but `exclude`.

    `seed` is excluded by default: the harness gives every run its own seed.
    """
    out: dict[str, ParamSpec] = {}
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        inner = _nested_class(f)
        if inner is not None:  # the other config's fields, all but its seed (this run's)
            for key, spec in config_params(inner, exclude=("seed",)).items():
                stage = f"{f.name}: {spec.stage}" if spec.stage else f.name
                out[f"{f.name}.{key}"] = dataclasses.replace(spec, stage=stage)
            continue
        out[f.name] = ParamSpec(
            f.default,  # type: ignore[arg-type]
            field_help(f),
            f.metadata.get("choices"),
            f.metadata.get("stage", ""),
            f.metadata.get("backfill"),
        )
    return out


def at_backfill(backfill: tuple[ParamValue] | None, value: Any) -> bool:
    """Whether `value` is a backfilled field's `(value,)`: what runs did before it existed."""
    return backfill is not None and value == backfill[0]


def identity(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    """A config of `cls` as a dict (as `asdict` gives it or a checkpoint stores it) without the
    fields at their backfill value (nested configs likewise).

    This is what a run id, a shared model's key, a resume check and a stage's parent compare:
    a field added later at the value that reproduces what came before leaves them as they
    were, so adding an option does not orphan the runs, models and checkpoints already made.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out: dict[str, Any] = {}
    for key, value in data.items():
        f = fields.get(key)
        inner = None if f is None else _nested_class(f)
        if inner is not None and isinstance(value, dict):
            out[key] = identity(inner, value)
        elif f is None or not at_backfill(f.metadata.get("backfill"), value):
            out[key] = value
    return out


def config_identity(cfg: Any) -> dict[str, Any]:
    """`identity` of a config dataclass instance."""
    return identity(type(cfg), dataclasses.asdict(cfg))


def config_from_params(cls: type[C], params: dict[str, Any], **fixed: Any) -> C:
    """The config `cls` from estimator parameters: its fields' values, plus `fixed` ones.

    Parameters that are not fields of `cls` (test-time settings such as particle counts) are
    the estimator's own and are left out; every field of `cls` keeps one default.
    """
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        inner = _nested_class(f)
        if inner is not None:
            prefix = f.name + "."
            sub = {k[len(prefix) :]: v for k, v in params.items() if k.startswith(prefix)}
            kwargs[f.name] = config_from_params(inner, sub)
        elif f.name in params:
            kwargs[f.name] = params[f.name]
    return cls(**kwargs, **fixed)


def check_choices(cfg: Any, method: str) -> None:
    """Raise UsageError when a field made with `choices` holds another value (nested configs
    included)."""
    for f in dataclasses.fields(cfg):
        if _nested_class(f) is not None:
            check_choices(getattr(cfg, f.name), f"{method} {f.name}")
            continue
        allowed = f.metadata.get("choices")
        if allowed is not None and getattr(cfg, f.name) not in allowed:
            raise UsageError(
                f"{method}: {f.name} must be one of {', '.join(map(str, allowed))}, "
                f"got {getattr(cfg, f.name)!r}"
            )
