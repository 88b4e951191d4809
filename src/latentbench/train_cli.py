"""`latentbench train METHOD`: train one estimator on a dataset and save a checkpoint.

Every trainer is a config dataclass plus a function
`train(train, val, cfg, *, dataset_checksum, out, resume, device, progress)`; this module
turns each config field into a `--flag` (help text from the field's `#:` comment) so the
commands share their conventions: a rich progress bar, a checkpoint after every epoch written
atomically, `--resume`, `--device`, weights-only loading.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import re
from pathlib import Path
from typing import Annotated, Any

import typer

from latentbench.cli import console, train_app
from latentbench.errors import UsageError

__all__ = ["TRAINERS", "run_training"]

#: method -> (module, config class, train function)
TRAINERS: dict[str, tuple[str, str, str]] = {
    "nfpf": ("latentbench.train_nfpf", "NFPFConfig", "train_nfpf"),
    "sindy-ae": ("latentbench.train_sindy", "SindyAEConfig", "train_sindy_ae"),
    "cnfpf": ("latentbench.train_cnfpf", "CNFPFConfig", "train_cnfpf"),
}


def _field_help(cls: type) -> dict[str, str]:
    """Help texts from `name: type = default  #: help` lines of a dataclass's source."""
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    out = {}
    for m in re.finditer(r"^\s+(\w+)\s*:[^=\n]+=[^\n]*?#:\s*(.+)$", src, re.M):
        out[m.group(1)] = m.group(2).strip()
    return out


def run_training(
    method: str,
    data: Path,
    out: Path,
    resume: bool,
    device: str,
    overrides: dict[str, Any],
    init_checkpoint: Path | None = None,
) -> Any:
    """Load `data`, build the method's config with `overrides`, train, save to `out`.

    `init_checkpoint` (CNFPF only) is a trained NFPF checkpoint to start from.
    """
    from latentbench.data import load_dataset

    module, cfg_name, fn_name = TRAINERS[method]
    mod = importlib.import_module(module)
    cfg_cls, train_fn = getattr(mod, cfg_name), getattr(mod, fn_name)
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UsageError("--device cuda: no CUDA device is available to torch")
    elif device != "cpu":
        raise UsageError(f"--device must be cpu or cuda, got {device!r}")
    if out.exists() and not resume:
        raise UsageError(f"{out} exists; pass --resume to continue it, or choose another --out")
    extra: dict[str, Any] = {}
    if init_checkpoint is not None:
        if "init_checkpoint" not in inspect.signature(train_fn).parameters:
            raise UsageError(f"--init-checkpoint: {method} cannot start from a checkpoint")
        if not Path(init_checkpoint).is_file():
            raise UsageError(f"--init-checkpoint {init_checkpoint}: no such checkpoint file")
        extra["init_checkpoint"] = Path(init_checkpoint)
    cfg = cfg_cls(**{k: v for k, v in overrides.items() if v is not None})
    if hasattr(cfg, "validate"):
        cfg.validate()
    ds = load_dataset(data)
    train = ds.split("train").without_states()
    val = ds.split("val").without_states()
    return train_fn(
        train,
        val,
        cfg,
        dataset_checksum=ds.checksum,
        out=out,
        resume=resume,
        device=device,
        progress=True,
        **extra,
    )


def _print_result(result: Any) -> None:
    """What a trainer returns worth showing: discovered equations, last epoch's numbers."""
    equations = getattr(result, "equations", None)
    if equations:
        console.print(
            f"discovered equations ({getattr(result, 'active_terms', '?')} active "
            "terms, pysindy refit on the encoded train latents):"
        )
        for eq in equations:
            console.print(f"  {eq}", markup=False, highlight=False)
    history = getattr(result, "history", None) or getattr(
        getattr(result, "model", None), "history", None
    )
    if history:
        last = history[-1]
        shown = ", ".join(f"{k} {v:.4g}" for k, v in last.items() if isinstance(v, float))
        console.print(f"last epoch: {shown}", markup=False, highlight=False)


def _make_command(method: str) -> None:
    module, cfg_name, fn_name = TRAINERS[method]
    try:
        mod = importlib.import_module(module)
        cfg_cls, train_fn = getattr(mod, cfg_name), getattr(mod, fn_name)
    except (ImportError, AttributeError):
        return  # trainer not available in this installation
    takes_init = "init_checkpoint" in inspect.signature(train_fn).parameters
    helps = _field_help(cfg_cls)
    params = [
        inspect.Parameter(
            "data",
            inspect.Parameter.KEYWORD_ONLY,
            annotation=Annotated[Path, typer.Option("--data", help="Dataset file.")],
        ),
        inspect.Parameter(
            "out",
            inspect.Parameter.KEYWORD_ONLY,
            annotation=Annotated[Path, typer.Option("--out", help="Checkpoint to write (.pt).")],
        ),
        inspect.Parameter(
            "resume",
            inspect.Parameter.KEYWORD_ONLY,
            default=False,
            annotation=Annotated[
                bool, typer.Option("--resume", help="Continue from the checkpoint at --out.")
            ],
        ),
        inspect.Parameter(
            "device",
            inspect.Parameter.KEYWORD_ONLY,
            default="cpu",
            annotation=Annotated[str, typer.Option(help="cpu or cuda.")],
        ),
    ]
    if takes_init:
        params.append(
            inspect.Parameter(
                "init_checkpoint",
                inspect.Parameter.KEYWORD_ONLY,
                default=None,
                annotation=Annotated[
                    Path | None,
                    typer.Option(
                        help="Start from this trained NFPF checkpoint (then train the proposal)."
                    ),
                ],
            )
        )
    names = []
    for f in dataclasses.fields(cfg_cls):
        if f.name in ("data", "out", "resume", "device") or f.type not in (
            "int",
            "float",
            "str",
            "bool",
            int,
            float,
            str,
            bool,
        ):
            continue
        types: dict[Any, type] = {"int": int, "float": float, "str": str, "bool": bool}
        typ: Any = types.get(f.type, f.type)
        default = f.default if f.default is not dataclasses.MISSING else None
        flag = "--" + f.name.replace("_", "-")
        decl = (f"{flag}/--no-{f.name.replace('_', '-')}",) if typ is bool else (flag,)
        opt = typer.Option(
            *decl, help=f"{helps.get(f.name, '')} [default: {default}]", show_default=False
        )
        params.append(
            inspect.Parameter(
                f.name,
                inspect.Parameter.KEYWORD_ONLY,
                default=None,
                annotation=Annotated[typ | None, opt],
            )
        )
        names.append(f.name)

    def command(**kwargs: Any) -> None:
        overrides = {k: kwargs[k] for k in names}
        result = run_training(
            method,
            kwargs["data"],
            kwargs["out"],
            kwargs["resume"],
            kwargs["device"],
            overrides,
            init_checkpoint=kwargs.get("init_checkpoint"),
        )
        summary = getattr(result, "summary", None)
        text = summary() if callable(summary) else None
        if text:
            console.print(text)
        console.print(f"wrote checkpoint {kwargs['out']}")

    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    command.__doc__ = f"Train {method} on a dataset's train split (validation on val)."
    train_app.command(name=method)(command)


for _method in TRAINERS:
    _make_command(_method)
