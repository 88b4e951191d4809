"""`latentbench suite`: every task at one preset, every method, each task's grid in turn.

For each task (`latentbench.tasks.TASKS`, in that order unless `tasks` names some) the suite
collects the task's dataset at the preset (`data/<task>-<preset>.h5`, `data/<preset>.h5` for
the standard task; an existing file holding the same dataset is kept) and runs `compare` on it
into `<out>/<task>/`, exactly as

    latentbench collect --task TASK --preset PRESET
    latentbench compare --data data/TASK-PRESET.h5 --preset PRESET --out OUT/TASK ...

would, so any task's folder can be resumed or re-reported on its own. Then it writes, in `out`:
`runs.csv` (every task's rows, a `task` column first), `summary.md` (each task's table under its
name), `plots/suite_grid.png` (`plots.plot_suite_grid`: methods x tasks) and `run_info.json`
(per task: the dataset, its checksum, the two commands, the wall time and the compare's own run
info). A local run (`--jobs`) and a cluster (`--backend dask --address ...`, workers that see
the same files) give the same rows.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from latentbench.errors import UsageError
from latentbench.io import atomic_write_text
from latentbench.presets import Preset
from latentbench.registry import MethodSpec

__all__ = ["SuiteOutcome", "parse_tasks", "run_suite"]


@dataclass
class SuiteOutcome:
    """What a suite produced: every task's rows (a `task` column first), how many runs failed,
    and per task its folder and summary (`compare`'s)."""

    runs: pd.DataFrame
    failed: int
    folders: dict[str, Path]
    summaries: dict[str, pd.DataFrame]


def parse_tasks(text: str | None) -> list[str]:
    """'all' or None: every task in `TASKS` order; else comma-separated names (UsageError on an
    unknown or repeated one)."""
    from latentbench.tasks import TASKS, get_task

    if text is None or text.strip() in ("", "all"):
        return list(TASKS)
    names = [t.strip() for t in text.split(",") if t.strip()]
    for name in names:
        get_task(name)
    if len(set(names)) != len(names):
        raise UsageError(f"--tasks names a task twice: {text!r}")
    return names


def _compare_command(data: Path, out: Path, preset: str, extra: Sequence[str]) -> str:
    return " ".join(
        ["latentbench compare", f"--data {data}", f"--preset {preset}", f"--out {out}", *extra]
    )


def run_suite(
    *,
    tasks: Sequence[str],
    specs: list[MethodSpec],
    seeds: list[int],
    out: Path,
    preset: Preset,
    data_dir: Path = Path("data"),
    compare_flags: Sequence[str] = (),
    say: Callable[[str], None] = print,
    **compare_kw: Any,
) -> SuiteOutcome:
    """Collect each task's dataset and compare on it (see the module docstring).

    Arguments:
        tasks: task names, run in this order. specs, seeds: the grid of every task.
        out: the suite's folder; task t's compare writes `out/t/`.
        preset: the preset of every dataset and compare.
        data_dir: where the datasets are (or are collected).
        compare_flags: the compare options as typed (recorded in run_info.json's commands).
        say: prints one line per stage.
        compare_kw: passed to `run_compare` as they are (device, jobs, backend, address,
            resume, force, threads, progress, control_episodes).

    Returns:
        the combined rows, how many runs failed, each task's folder and summary.
    """
    from latentbench.collect import collect_or_reuse
    from latentbench.compare import run_compare
    from latentbench.defaults import default_data_path
    from latentbench.plots import plot_suite_grid
    from latentbench.progress import Stages
    from latentbench.results import read_runs_csv, write_runs_csv
    from latentbench.tasks import get_task

    if not tasks:
        raise UsageError("--tasks needs at least one task")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder")
    t0 = time.perf_counter()
    frames: list[pd.DataFrame] = []
    info: dict[str, Any] = {"preset": preset.name, "tasks": {}}
    folders: dict[str, Path] = {}
    summaries: dict[str, pd.DataFrame] = {}
    failed = 0
    for i, name in enumerate(tasks, 1):
        task = get_task(name)
        data = Path(data_dir) / default_data_path(preset.name, name).name
        folder = out / name
        say(f"[{i}/{len(tasks)}] task {name}: {task.description}")
        t_task = time.perf_counter()
        cfg = task.collect_config(preset.name)
        cfg.validate()
        with Stages(enabled=bool(compare_kw.get("progress", True))) as stages:
            collected = collect_or_reuse(cfg, data, progress=stages.update)
        say(
            f"  dataset {data} ({'kept' if collected.reused else 'collected'}, "
            f"checksum {collected.checksum[:12]})"
        )
        res = run_compare(
            data=data, specs=specs, seeds=seeds, out=folder, preset=preset, **compare_kw
        )
        folders[name], summaries[name] = folder, res.summary
        failed += int((res.runs["status"] == "error").sum())
        df = read_runs_csv(folder / "runs.csv")
        df.insert(0, "task", name)
        frames.append(df)
        named = "" if name == "standard" else f" --task {name}"
        info["tasks"][name] = {
            "dataset": str(data),
            "dataset_checksum": collected.checksum,
            "collect": f"latentbench collect{named} --preset {preset.name} --out {data}",
            "compare": _compare_command(data, folder, preset.name, compare_flags),
            "wall_s": round(time.perf_counter() - t_task, 1),
            "runs_computed": res.n_computed,
            "runs_reused": res.n_reused,
            "compare_run_info": json.loads((folder / "run_info.json").read_text()),
        }
        say(f"  {folder}: {res.n_computed} runs computed, {res.n_reused} reused")
    runs = pd.concat(frames, ignore_index=True)
    write_runs_csv(runs, out / "runs.csv")
    (out / "plots").mkdir(exist_ok=True)
    plot_suite_grid(runs, out / "plots" / "suite_grid.png")
    parts = [f"# latentbench suite, preset {preset.name}\n"]
    for name in tasks:
        table = (out / name / "summary.md").read_text().strip()
        parts.append(f"## {name}: {get_task(name).description}\n\n{table}\n")
    atomic_write_text(out / "summary.md", "\n".join(parts))
    info["wall_s"] = round(time.perf_counter() - t0, 1)
    atomic_write_text(out / "run_info.json", json.dumps(info, indent=1, sort_keys=True) + "\n")
    return SuiteOutcome(runs, failed, folders, summaries)
