"""`latentbench train METHOD`: train one learned method on a dataset and save a checkpoint.

`build_train_app()` makes one command per entry of `TRAINERS`, with one `--flag` per field of
the method's config dataclass (its default and help text come from the field's `option`). The
config modules import no torch, so building the commands is cheap; torch and the trainer are
imported when a command runs. Every method trains through the shared loop
(`latentbench.training.fit`): a progress bar, a checkpoint after every epoch written
atomically, `--resume`, `--device`, weights-only loading.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from latentbench.errors import UsageError

__all__ = ["TRAINERS", "TrainerEntry", "build_train_app", "run_training", "check_device"]


@dataclass(frozen=True)
class TrainerEntry:
    """Where a method's config and train function live ("module:attribute")."""

    config: str
    train: str
    #: "module:function(trainer, split with states) -> str", printed after training when the
    #: dataset's train split has true states (a diagnostic, never a training signal)
    report: str | None = None

    def load_config(self) -> type:
        return _attr(self.config)

    def load_train(self) -> Any:
        return _attr(self.train)


TRAINERS: dict[str, TrainerEntry] = {
    "nfpf": TrainerEntry(
        "latentbench.methods.nfpf.config:NFPFConfig", "latentbench.methods.nfpf.train:train_nfpf"
    ),
    "sindy-ae": TrainerEntry(
        "latentbench.methods.sindy_ae.config:SindyAEConfig",
        "latentbench.methods.sindy_ae.train:train_sindy_ae",
        "latentbench.methods.sindy_ae.estimator:training_report",
    ),
    "cnfpf": TrainerEntry(
        "latentbench.methods.cnfpf.config:CNFPFConfig",
        "latentbench.methods.cnfpf.train:train_cnfpf",
    ),
    "ae-kf": TrainerEntry(
        "latentbench.methods.ae_kf.config:AEKFConfig",
        "latentbench.methods.ae_kf.train:train_ae_kf",
    ),
}
_TYPES: dict[Any, type] = {"int": int, "float": float, "str": str, "bool": bool}


def _attr(path: str) -> Any:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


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
    from latentbench.data import load_dataset
    from latentbench.defaults import default_model_path, ensure_dataset

    entry = TRAINERS[method]
    check_device(device)
    cfg = entry.load_config()(**{k: v for k, v in overrides.items() if v is not None})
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
    trainer = entry.load_train()(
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
    if entry.report is not None and train.states is not None:
        say(_attr(entry.report)(trainer, train))
    return trainer, out


def _option(name: str, annotation: Any, default: Any = None) -> inspect.Parameter:
    return inspect.Parameter(
        name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation
    )


def _command(method: str, console: Console) -> Any:
    """The typer command function of `latentbench train METHOD`."""
    cfg_cls = TRAINERS[method].load_config()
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
    names = []
    for f in dataclasses.fields(cfg_cls):
        typ = _TYPES.get(f.type, f.type)
        if f.name in ("data", "out", "resume", "device") or typ not in (int, float, str, bool):
            continue
        flag = "--" + f.name.replace("_", "-")
        decl = (f"{flag}/--no-{f.name.replace('_', '-')}",) if typ is bool else (flag,)
        help_text = f"{f.metadata.get('help', '')} [default: {f.default!r}]"
        opt = typer.Option(*decl, help=help_text, show_default=False)
        params.append(_option(f.name, Annotated[typ | None, opt]))
        names.append(f.name)

    def command(**kwargs: Any) -> None:
        overrides = {k: kwargs[k] for k in names}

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
    """The `train` command group: one command per method of `TRAINERS`."""
    app = typer.Typer(no_args_is_help=True, help="Train one estimator and save a checkpoint.")
    for method in TRAINERS:
        app.command(name=method)(_command(method, console))
    return app
