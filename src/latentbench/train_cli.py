"""`latentbench train METHOD`: train one learned method on a dataset and save a checkpoint.

`build_train_app()` makes one command per trainable method of the registry (`trainable`: a
built-in record with a settings class, or a plug-in estimator with `config_class` and
`trainer_class`), with one `--flag` per field of the settings dataclass (its default and help
text come from the field's `option`). The built-ins' config modules import no torch, so
building the commands is cheap; torch and the trainer are imported when a command runs. Every
method trains through the shared loop (`latentbench.training.train_with`): a progress bar, a
checkpoint after every epoch written atomically, `--resume`, `--device`, weights-only loading.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from latentbench.errors import UsageError

__all__ = ["trainable", "build_train_app", "run_training", "check_device"]


_TYPES: dict[Any, type] = {"int": int, "float": float, "str": str, "bool": bool}


def trainable() -> dict[str, type]:
    """Method name -> settings dataclass, for every method `latentbench train` can train: the
    built-ins with a settings class (read without importing torch), then the plug-ins whose
    estimator sets both `config_class` and `trainer_class` (a plug-in that fails to import is
    left out here; `compare` reports it)."""
    from latentbench.registry import BUILTIN, available, get_class

    out: dict[str, type] = {}
    for name, rec in available().items():
        cfg: type | None
        if name in BUILTIN:
            cfg = rec.config_class()
        else:
            try:
                cls = get_class(name)
            except UsageError:
                continue
            cfg = cls.config_class if cls.trainer_class is not None else None
        if cfg is not None:
            out[name] = cfg
    return out


def check_device(device: str) -> None:
    """UsageError unless `device` is cpu, or cuda with a CUDA device available to torch."""
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UsageError("--device cuda: no CUDA device is available to torch")
    elif device != "cpu":
        raise UsageError(f"--device must be cpu or cuda, got {device!r}")


def run_training(
    method: str,
    data: Path | None,
    out: Path | None,
    resume: bool,
    device: str,
    overrides: dict[str, Any],
    *,
    say: Callable[[str], None] = print,
) -> tuple[Any, Path]:
    """Build the method's config with `overrides`, load `data`, train, save to `out`.

    `data` None is the default dataset (`data/quick.h5`, collected first when missing); `out`
    None is `models/<method>.pt`; `say` prints the explicit form of the defaults used, the
    trainer's summary and, for a method with a report and a train split with true states, the
    report (SINDy-AE: its physics in physical units).

    Returns:
        the trained `latentbench.training.Trainer` (`.model`, `.history`, `.summary()`) and
        the checkpoint written.
    """
    from latentbench.config import config_from_params
    from latentbench.data import load_dataset
    from latentbench.defaults import default_model_path, ensure_dataset
    from latentbench.registry import get_class
    from latentbench.training import train_with

    cls = get_class(method)
    if cls.config_class is None or cls.trainer_class is None:
        raise UsageError(f"method {method!r} has nothing to train")
    check_device(device)
    given = {k: v for k, v in overrides.items() if v is not None}
    cfg: Any = config_from_params(cls.config_class, given)
    cfg.validate()
    explicit = []
    if out is None:
        out = default_model_path(method)
        explicit.append(f"--out {out}")
    if out.exists() and not resume:
        raise UsageError(f"{out} exists; pass --resume to continue it, or choose another --out")
    if data is None:
        data = ensure_dataset(None, say=say)
        explicit.insert(0, f"--data {data}")
    data = ensure_dataset(data, say=say)  # an explicit path that does not exist is an error
    if explicit:
        say(f"defaults: latentbench train {method} {' '.join(explicit)}")
    ds = load_dataset(data)
    trainer = train_with(
        cls.trainer_class,
        ds.split("train").without_states(),
        ds.split("val").without_states(),
        cfg,
        out=out,
        resume=resume,
        device=device,
        progress=True,
        dataset_checksum=ds.checksum,
    )
    text = trainer.summary()
    if text:
        say(text)
    train = ds.split("train")
    if train.states is not None:
        report = cls.training_report(trainer, train)
        if report:
            say(report)
    return trainer, out


def _flat_fields(cls: type, prefix: str = "") -> list[tuple[str, dataclasses.Field[Any]]]:
    """(setting name, field) of every field of a config dataclass, a nested config's fields
    named `field.name` (`latentbench.config.nested`), all but a nested config's seed."""
    out: list[tuple[str, dataclasses.Field[Any]]] = []
    for f in dataclasses.fields(cls):
        inner = f.metadata.get("nested")
        if isinstance(inner, type):
            out += [(k, g) for k, g in _flat_fields(inner, f"{f.name}.") if k != f"{f.name}.seed"]
        else:
            out.append((prefix + f.name, f))
    return out


def _option(name: str, annotation: Any, default: Any = None) -> inspect.Parameter:
    return inspect.Parameter(
        name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation
    )


def _command(method: str, cfg_cls: type, console: Console) -> Any:
    """The typer command function of `latentbench train METHOD` (settings `cfg_cls`)."""
    params = [
        _option(
            "data",
            Annotated[
                Path | None,
                typer.Option(
                    "--data",
                    help="Dataset file (collected first when the default is missing).",
                    show_default="data/quick.h5",
                ),
            ],
        ),
        _option(
            "out",
            Annotated[
                Path | None,
                typer.Option(
                    "--out", help="Checkpoint to write (.pt).", show_default=f"models/{method}.pt"
                ),
            ],
        ),
        _option(
            "resume",
            Annotated[
                bool, typer.Option("--resume", help="Continue from the checkpoint at --out.")
            ],
            False,
        ),
        _option("device", Annotated[str, typer.Option(help="cpu or cuda.")], "cpu"),
    ]
    names: dict[str, str] = {}  # python parameter name -> setting (dotted where nested)
    for key, f in _flat_fields(cfg_cls):
        typ = _TYPES.get(f.type, f.type)
        if key in ("data", "out", "resume", "device") or typ not in (int, float, str, bool):
            continue
        flag = key.replace("_", "-")
        decl = (f"--{flag}/--no-{flag}",) if typ is bool else (f"--{flag}",)
        help_text = f"{f.metadata.get('help', '')} [default: {f.default!r}]"
        opt = typer.Option(*decl, help=help_text, show_default=False)
        ident = key.replace(".", "__")
        params.append(_option(ident, Annotated[typ | None, opt]))
        names[ident] = key

    def command(**kwargs: Any) -> None:
        overrides = {key: kwargs[ident] for ident, key in names.items()}

        def say(text: str) -> None:
            console.print(text, markup=False, highlight=False, soft_wrap=True)

        trainer, out = run_training(
            method,
            kwargs["data"],
            kwargs["out"],
            kwargs["resume"],
            kwargs["device"],
            overrides,
            say=say,
        )
        if trainer.history:
            last = trainer.history[-1]
            shown = ", ".join(f"{k} {v:.4g}" for k, v in last.items() if isinstance(v, float))
            say(f"last epoch: {shown}")
        say(f"wrote checkpoint {out}")

    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    command.__doc__ = f"Train {method} on a dataset's train split (validation on val)."
    return command


def build_train_app(console: Console) -> typer.Typer:
    """The `train` command group: one command per `trainable` method."""
    app = typer.Typer(no_args_is_help=True, help="Train one estimator and save a checkpoint.")
    for method, cfg_cls in trainable().items():
        app.command(name=method)(_command(method, cfg_cls, console))
    return app
