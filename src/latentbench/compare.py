"""`latentbench compare`: build the grid, run what is missing, write CSVs, tables and plots.

The output folder holds one experiment: `experiment.json` (dataset checksum and the grid's run
ids), `runs/<run_id>.json` per finished run, then `runs.csv`, `summary.csv`, `summary.md` and
`plots/`. `--resume` redoes only the runs without a stored ok/skipped result (failed runs are
retried, finished ones never recomputed); a folder holding a different experiment is refused.
"""

from __future__ import annotations

import json
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from latentbench.backends import check_backend, run_all, threads_per_job
from latentbench.errors import DatasetError, UsageError
from latentbench.io import atomic_write_text
from latentbench.presets import Preset
from latentbench.progress import Bar
from latentbench.registry import MethodSpec
from latentbench.results import runs_frame, write_runs_csv, write_summary
from latentbench.runner import (
    CompareContext,
    RunSpec,
    build_grid,
    checkpoint_params,
    load_run,
    longest_first,
    store_run,
)
from latentbench.tasks import preset_of_dataset

__all__ = ["CompareOutcome", "run_compare", "report"]

MANIFEST = "experiment.json"
CACHE = "cache"  # models shared between the runs (`latentbench.model_cache`)


@dataclass
class CompareOutcome:
    """What a compare produced."""

    runs: pd.DataFrame
    summary: pd.DataFrame
    n_computed: int
    n_reused: int


def _warn_checkpoint_params(runs: list[RunSpec], trained: dict[str, dict[str, Any]]) -> None:
    """Warn once per label whose parameters differ from those its checkpoint was trained with
    (the rows report the checkpoint's, `base_row`)."""
    seen: set[str] = set()
    for r in runs:
        ckpt = trained.get(r.method, {})
        diff = [f"{k}={ckpt[k]}" for k in sorted(ckpt) if k in r.params and r.params[k] != ckpt[k]]
        if diff and r.label not in seen:
            seen.add(r.label)
            warnings.warn(
                f"--checkpoint {r.method}: the model was trained with {', '.join(diff)}, not as "
                f"the label {r.label!r} says; its rows report the checkpoint's settings",
                UserWarning,
                stacklevel=3,
            )


def _manifest(
    checksum: str,
    runs: list[RunSpec],
    preset: Preset,
    device: str,
    checkpoints: dict[str, str],
    control_episodes: int,
) -> dict[str, Any]:
    """What makes two compares the same experiment (so --resume may mix their runs)."""
    return {
        "dataset_checksum": checksum,
        "device": device,
        "checkpoints": {k: _file_digest(Path(v)) for k, v in sorted(checkpoints.items())},
        "preset": preset.name,
        "eval_length": preset.compare.eval_length,
        "burn_in": preset.compare.burn_in,
        "control_episodes": control_episodes,
        "runs": sorted(r.run_id for r in runs),
    }


def _file_digest(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _prepare_out(out: Path, manifest: dict[str, Any], *, resume: bool, force: bool) -> None:
    """Check the output folder may receive this experiment (UsageError otherwise)."""
    path = out / MANIFEST
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            raise UsageError(f"{path}: unreadable experiment manifest; use another --out") from None
        same = {k: old.get(k) for k in manifest} == manifest
        if force:
            for name in ("runs", "plots", CACHE):
                shutil.rmtree(out / name, ignore_errors=True)
            for name in ("runs.csv", "summary.csv", "summary.md"):
                (out / name).unlink(missing_ok=True)
        elif not same:
            what = (
                "dataset checksum"
                if old.get("dataset_checksum") != manifest["dataset_checksum"]
                else "grid or settings"
            )
            raise UsageError(
                f"{out} holds a different experiment ({what} differ); choose another --out "
                "or pass --force to replace it"
            )
        elif not resume:
            raise UsageError(
                f"{out} already holds this experiment; pass --resume to finish it or --force to "
                "recompute everything"
            )
    elif out.exists() and any(out.iterdir()) and not force:
        raise UsageError(
            f"{out} is not empty and holds no latentbench experiment; use another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(manifest, indent=1, sort_keys=True) + "\n")


def run_compare(
    *,
    data: Path,
    specs: list[MethodSpec],
    seeds: list[int],
    out: Path,
    preset: Preset,
    device: str = "cpu",
    jobs: int = 1,
    backend: str = "auto",
    address: str | None = None,
    resume: bool = False,
    force: bool = False,
    checkpoints: dict[str, str] | None = None,
    threads: int | None = None,
    progress: bool = True,
    control_episodes: int | None = None,
) -> CompareOutcome:
    """Run the grid methods x seeds on `data` into `out` (see module docstring).

    `threads` is torch's thread count in each run (default: the cores divided by `jobs`).
    Torch's CPU kernels split reductions by thread count, so metrics agree bit for bit across
    backends when `threads` is the same, and to float rounding otherwise.
    `control_episodes` closed-loop episodes per run (None: the preset's; 0: no control).
    """
    from latentbench.data import load_dataset

    if jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {jobs}")
    control = preset.compare.control_episodes if control_episodes is None else control_episodes
    if control < 0:
        raise UsageError(f"--control must be 0 or more episodes, got {control}")
    if threads is not None and threads < 1:
        raise UsageError(f"--threads must be at least 1, got {threads}")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder")
    if not seeds:
        raise UsageError("--seeds needs at least one seed")
    t_start = time.perf_counter()
    check_backend(backend, address)
    ds = load_dataset(data)
    collected_as = preset_of_dataset(ds.attrs)  # the dataset's task's sizes
    if collected_as is not None and collected_as != preset.name:
        warnings.warn(
            f"{data} has the {collected_as} preset's size but compare runs --preset "
            f"{preset.name} (its evaluation and training budgets); pass --preset {collected_as} "
            "for the published settings",
            UserWarning,
            stacklevel=2,
        )
    gap_every = ds.attrs.get("collect_config", {}).get("test_segment", 0)
    if "observed" in ds.nuisance and gap_every != preset.compare.eval_length:
        warnings.warn(
            f"{data} has one gap in every {gap_every} test frames but compare scores segments "
            f"of {preset.compare.eval_length} (--preset {preset.name}); collect the dropout "
            "task at the preset you compare with",
            UserWarning,
            stacklevel=2,
        )
    runs = build_grid(specs, seeds, ds.checksum, preset.compare.method_params)
    for split in ("train", "test"):
        if len(ds.split(split).window_starts(preset.compare.eval_length)) == 0:
            raise DatasetError(
                f"{data}: the {split} split has no episode of at least "
                f"{preset.compare.eval_length} frames (the segment length; --eval-length "
                "scores shorter ones)"
            )
    trained = {m: checkpoint_params(m, Path(p)) for m, p in (checkpoints or {}).items()}
    _warn_checkpoint_params(runs, trained)
    manifest = _manifest(ds.checksum, runs, preset, device, dict(checkpoints or {}), control)
    _prepare_out(out, manifest, resume=resume, force=force)
    stored: dict[str, dict[str, Any]] = {}
    for r in runs:
        row = load_run(out / "runs" / f"{r.run_id}.json")
        if row is not None and row.get("status") in ("ok", "skipped"):
            stored[r.run_id] = row
    todo = longest_first([r for r in runs if r.run_id not in stored])
    remote = backend in ("dask", "ray")
    ctx = CompareContext(
        dataset_path=str(Path(data).resolve()),
        dataset_checksum=ds.checksum,
        out_dir=str(out),
        eval_length=preset.compare.eval_length,
        burn_in=preset.compare.burn_in,
        probe_segments=preset.compare.probe_segments,
        device=device,
        # remote workers: one thread per task unless told, the local core count means nothing
        torch_threads=threads or (1 if remote else threads_per_job(jobs)),
        checkpoints=dict(checkpoints or {}),
        checkpoint_params=trained,
        control_episodes=control,
        # local runs share the models one method trains as another's first stage
        model_cache="" if remote else str(Path(out) / CACHE),
    )
    del ds
    with _GridProgress(len(runs), len(stored), enabled=progress) as bar:

        def on_start(spec: RunSpec) -> None:
            bar.started(spec)

        def on_done(spec: RunSpec, row: dict[str, Any], traj: dict[str, Any]) -> None:
            store_run(row, traj, out)
            stored[spec.run_id] = row
            bar.finished(spec, row)

        run_all(
            todo,
            ctx,
            backend=backend,
            jobs=jobs,
            address=address,
            on_start=on_start,
            on_done=on_done,
        )
    df = runs_frame([stored[r.run_id] for r in runs if r.run_id in stored])
    summary = write_outputs(df, out)
    _write_run_info(
        out,
        ctx,
        backend=backend,
        jobs=jobs,
        n_computed=len(todo),
        wall_s=time.perf_counter() - t_start,
    )
    return CompareOutcome(df, summary, n_computed=len(todo), n_reused=len(runs) - len(todo))


def _write_run_info(out: Path, ctx: CompareContext, **extra: Any) -> None:
    """run_info.json: the exact command, versions and machine of the last compare here."""
    import os
    import platform
    import sys

    import gymnasium
    import torch

    from latentbench import __version__
    from latentbench.runner import git_info

    commit, dirty = git_info()
    info = {
        "command": " ".join(["latentbench", *sys.argv[1:]]) if sys.argv else "",
        "latentbench_version": __version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "device": ctx.device,
        "torch_threads": ctx.torch_threads,
        **extra,
    }
    atomic_write_text(out / "run_info.json", json.dumps(info, indent=1, sort_keys=True) + "\n")


def write_outputs(df: pd.DataFrame, out: Path) -> pd.DataFrame:
    """runs.csv, then summary.csv, summary.md and plots/ from it as written.

    The summary is computed from the CSV read back, so `latentbench report runs.csv` gives the
    same table to the last digit.
    """
    from latentbench.plots import write_plots
    from latentbench.results import read_runs_csv

    write_runs_csv(df, out / "runs.csv")
    df = read_runs_csv(out / "runs.csv")
    summary = write_summary(df, out)
    write_plots(df, summary, out, runs_dir=out / "runs")
    return summary


def report(csv: Path, out: Path | None = None) -> pd.DataFrame:
    """Re-render summary.csv, summary.md and plots from a runs CSV (into its folder by default)."""
    from latentbench.plots import write_plots
    from latentbench.results import read_runs_csv

    df = read_runs_csv(csv)
    target = out or csv.parent
    summary = write_summary(df, target)
    write_plots(df, summary, target, runs_dir=csv.parent / "runs")
    return summary


class _GridProgress:
    """A rich progress line across the grid: done, running, failed, time left."""

    def __init__(self, total: int, done: int, *, enabled: bool) -> None:
        self.total, self.done, self.failed = total, done, 0
        self._running: set[str] = set()
        self.enabled = enabled

    def __enter__(self) -> _GridProgress:
        self._bar = Bar("runs", self.total, completed=self.done, enabled=self.enabled)
        self._bar.__enter__()
        self._bar.update(info=self._status())
        return self

    def _status(self) -> str:
        return f"running {len(self._running)}, failed {self.failed}"

    def started(self, spec: RunSpec) -> None:
        self._running.add(spec.run_id)
        self._update(f"{spec.label} seed {spec.replicate}")

    def finished(self, spec: RunSpec, row: dict[str, Any]) -> None:
        self._running.discard(spec.run_id)
        self.done += 1
        if row.get("status") == "error":
            self.failed += 1
            self._bar.print(
                f"[red]run failed[/red] {spec.label} seed {spec.replicate}: {row['reason']}"
            )
        self._update("")

    def _update(self, current: str) -> None:
        status = self._status() + (f" | {current}" if current else "")
        self._bar.update(completed=self.done, info=status)

    def __exit__(self, *exc: object) -> None:
        self._bar.__exit__(*exc)
