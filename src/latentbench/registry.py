"""Method registry and the run-label grammar.

One record per method (`MethodRecord`): where its estimator class lives and, for a learned
method, its settings dataclass. Both `compare` and `latentbench train` read it. Records hold
import paths, so nothing heavy is imported until used (the config modules import no torch, so
the `train` command line is built without torch). The estimator class carries the rest of the
record (`Estimator.config_class`, `Estimator.trainer_class`). Third-party estimators register
through the entry-point group `latentbench.estimators` (name = "module:Class"); one that sets
`config_class` and `trainer_class` is trained by `latentbench train NAME` like a built-in.
Method specs use benchopt's run-label form:

    ekf[measure=full],nfpf[particles=100|1000]

A `|` list expands into the grid. Labels are deterministic: name plus the explicit parameters
with keys sorted, e.g. `nfpf[particles=100]`.
"""

from __future__ import annotations

import importlib
import importlib.util
import itertools
import tomllib
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any

from latentbench.config import ParamSpec, ParamValue
from latentbench.errors import UsageError

if TYPE_CHECKING:  # the base imports torch; the command line is built without it
    from latentbench.estimators.base import Estimator

__all__ = [
    "ENTRY_POINT_GROUP",
    "BUILTIN",
    "MethodRecord",
    "MethodSpec",
    "available",
    "get_class",
    "record",
    "parse_methods",
    "load_grid_toml",
    "parse_value",
]

ENTRY_POINT_GROUP = "latentbench.estimators"


@dataclass(frozen=True)
class MethodRecord:
    """Where a method lives: its estimator class and, for a learned method, its settings
    dataclass ("module:attribute" paths; `config` is "" for a method with nothing to train,
    and equals the estimator's `config_class`, a test checks it)."""

    estimator: str
    config: str = ""

    def estimator_class(self) -> Any:
        """The estimator class (imports its module)."""
        return _import_path(self.estimator)

    def config_class(self) -> type | None:
        """The settings dataclass without importing the estimator (None: not trainable here)."""
        return _import_path(self.config) if self.config else None


_M = "latentbench.methods"
BUILTIN: dict[str, MethodRecord] = {
    "ekf": MethodRecord("latentbench.estimators.ekf:EKFEstimator"),
    "pca": MethodRecord("latentbench.estimators.pca:PCAEstimator"),
    "nfpf": MethodRecord(f"{_M}.nfpf.estimator:NFPFEstimator", f"{_M}.nfpf.config:NFPFConfig"),
    "sindy-ae": MethodRecord(
        f"{_M}.sindy_ae.estimator:SindyAEEstimator", f"{_M}.sindy_ae.config:SindyAEConfig"
    ),
    "cnfpf": MethodRecord(f"{_M}.cnfpf.estimator:CNFPFEstimator", f"{_M}.cnfpf.config:CNFPFConfig"),
    "lgssm": MethodRecord("latentbench.estimators.lgssm:LGSSMEstimator"),
    "readout": MethodRecord("latentbench.estimators.readout:ReadoutEstimator"),
    "ae-kf": MethodRecord(f"{_M}.ae_kf.estimator:AEKFEstimator", f"{_M}.ae_kf.config:AEKFConfig"),
}


@dataclass(frozen=True)
class MethodSpec:
    """One point of the grid: a method and its explicitly given parameters."""

    name: str
    params: dict[str, ParamValue] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """Deterministic run label, keys sorted: `name[k1=v1,k2=v2]` (or `name`)."""
        if not self.params:
            return self.name
        inner = ",".join(f"{k}={format_value(self.params[k])}" for k in sorted(self.params))
        return f"{self.name}[{inner}]"


def format_value(v: ParamValue) -> str:
    """Canonical text of a parameter value in labels and CSV columns."""
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def _import_path(path: str) -> Any:
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


def available() -> dict[str, MethodRecord]:
    """Every method's record: built-ins that import, then entry points (whose settings class
    is read from the estimator when it is loaded)."""
    found: dict[str, MethodRecord] = {}
    for name, rec in BUILTIN.items():
        module = rec.estimator.partition(":")[0]
        if importlib.util.find_spec(module) is not None:
            found[name] = rec
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, MethodRecord(ep.value))
    return found


def record(name: str) -> MethodRecord:
    """The record of method `name` (UsageError listing known names)."""
    known = available()
    if name not in known:
        raise UsageError(f"unknown method {name!r}; known methods: {', '.join(known)}")
    return known[name]


def get_class(name: str) -> type[Estimator]:
    """The estimator class registered as `name` (UsageError listing known names)."""
    from latentbench.estimators.base import Estimator

    path = record(name).estimator
    try:
        cls = _import_path(path)
    except Exception as exc:  # a broken plug-in must not crash the CLI with a traceback
        raise UsageError(f"method {name!r} ({path}) failed to import: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, Estimator)):
        raise UsageError(f"method {name!r} ({path}) is not an Estimator subclass")
    return cls


def parse_value(name: str, key: str, spec: ParamSpec, text: str | ParamValue) -> ParamValue:
    """Parse a parameter value to the type of its default (UsageError on a bad value)."""
    default = spec.default
    if not isinstance(text, str):
        value: Any = text
    elif isinstance(default, bool):
        low = text.lower()
        if low not in ("true", "false", "1", "0", "yes", "no"):
            raise UsageError(f"parameter {key} of {name!r} takes true/false, got {text!r}")
        value = low in ("true", "1", "yes")
    elif isinstance(default, int):
        try:
            value = int(text)
        except ValueError:
            raise UsageError(
                f"parameter {key} of {name!r} takes an integer, got {text!r}"
            ) from None
    elif isinstance(default, float):
        try:
            value = float(text)
        except ValueError:
            raise UsageError(f"parameter {key} of {name!r} takes a number, got {text!r}") from None
    else:
        value = text
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not type(default):
        raise UsageError(
            f"parameter {key} of {name!r} takes {type(default).__name__}, got {value!r}"
        )
    if spec.choices is not None and value not in spec.choices:
        raise UsageError(
            f"parameter {key}={value!r} of {name!r} must be one of "
            f"{', '.join(map(format_value, spec.choices))}"
        )
    return value


def _split_top(text: str) -> list[str]:
    """Split on commas that are not inside brackets."""
    parts: list[str] = []
    cur: list[str] = []
    depth = 0
    for ch in text:
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
            if depth < 0:
                raise UsageError(f"unbalanced ']' in method spec {text!r}")
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    if depth != 0:
        raise UsageError(f"unbalanced '[' in method spec {text!r}")
    parts.append("".join(cur))
    return [p.strip() for p in parts if p.strip()]


def expand(name: str, grid: dict[str, list[Any]]) -> list[MethodSpec]:
    """Validate parameter names and values of `name` and expand the `|` lists into specs."""
    cls = get_class(name)
    unknown = sorted(set(grid) - set(cls.params))
    if unknown:
        known = ", ".join(sorted(cls.params)) or "none"
        raise UsageError(
            f"unknown parameter {', '.join(unknown)} for method {name!r}; known parameters: {known}"
        )
    keys = sorted(grid)
    values = [[parse_value(name, k, cls.params[k], v) for v in grid[k]] for k in keys]
    return [
        MethodSpec(name, dict(zip(keys, combo, strict=True)))
        for combo in itertools.product(*values)
    ]


def parse_methods(text: str) -> list[MethodSpec]:
    """Parse `--methods` (`all` or a comma list of run labels) into the expanded grid."""
    if text.strip() == "all":
        return [MethodSpec(n) for n in available()]
    specs: list[MethodSpec] = []
    for item in _split_top(text):
        name, bracket, rest = item.partition("[")
        name = name.strip()
        grid: dict[str, list[Any]] = {}
        if bracket:
            if not rest.endswith("]"):
                raise UsageError(f"method spec {item!r} must end with ']'")
            for kv in _split_top(rest[:-1]):
                key, eq, val = kv.partition("=")
                if not eq or not key.strip():
                    raise UsageError(f"parameter {kv!r} in {item!r} must be key=value")
                grid[key.strip()] = [v.strip() for v in val.split("|")]
        specs.extend(expand(name, grid))
    if not specs:
        raise UsageError("no methods given")
    return _dedupe(specs)


def load_grid_toml(path: Path) -> list[MethodSpec]:
    """Read a grid from TOML: one table per method, list values expand.

    [methods.nfpf]
    particles = [100, 1000]
    [methods.ekf]
    measure = "full"
    """
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no such config file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: not valid TOML ({exc})") from None
    methods = doc.get("methods")
    if not isinstance(methods, dict) or not methods:
        raise UsageError(f"{path}: needs a [methods.NAME] table per method")
    specs: list[MethodSpec] = []
    for name, table in methods.items():
        if not isinstance(table, dict):
            raise UsageError(f"{path}: methods.{name} must be a table")
        grid = {k: (v if isinstance(v, list) else [v]) for k, v in table.items()}
        specs.extend(expand(name, grid))
    return _dedupe(specs)


def _dedupe(specs: list[MethodSpec]) -> list[MethodSpec]:
    seen: dict[str, MethodSpec] = {}
    for s in specs:
        seen.setdefault(s.label, s)
    return list(seen.values())
