"""Studies over several datasets: `latentbench suite` (every task) and `latentbench robustness`
(the standard task with one appearance option changed at a time).

A study is a list of datasets (`StudyDataset`: a name, a collect config and the command that
collects it). For each, in order, it collects the dataset (an existing file holding the same
dataset is kept) and runs `compare` on it into `<out>/<name>/`, exactly as

    latentbench collect ... --out DATA
    latentbench compare --data DATA --preset PRESET --out OUT/NAME ...

would, so any dataset's folder can be resumed or re-reported on its own. Then it writes, in
`out`: `runs.csv` (every dataset's rows, the study's column first: `task` or `variant`),
`summary.md` (each dataset's table under its name; the robustness study adds one table of
every method across the variants), `plots/grid.png` (`plots.plot_study_grid`: methods x
datasets) and `run_info.json` (per dataset: its path, checksum, the two commands, the wall time
and the compare's own run info). A local run (`--jobs`) and a cluster (`--backend dask --address
...`, workers that see the same files) give the same rows.

The suite's datasets are the tasks at the preset (`data/<task>-<preset>.h5`, `data/<preset>.h5`
for the standard task). The robustness variants (`ROBUSTNESS_VARIANTS`) are the standard task
at the preset with one collect setting changed (`data/robustness-<variant>-<preset>.h5`); the
random policy's short episodes come with more of them and shorter scored segments (`Variant`).
A dataset the compare cannot score (episodes all shorter than its segments) is reported as such
in `run_info.json` and `summary.md`, and the study goes on.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pandas as pd

from latentbench.errors import DatasetError, UsageError
from latentbench.io import atomic_write_text
from latentbench.presets import CollectConfig, Preset, with_eval_length
from latentbench.registry import MethodSpec

__all__ = [
    "ROBUSTNESS_VARIANTS",
    "StudyDataset",
    "StudyOutcome",
    "Variant",
    "parse_names",
    "robustness_datasets",
    "run_study",
    "task_datasets",
]


@dataclass(frozen=True)
class Variant:
    """A robustness variant: the collect settings it changes from the standard task's, what it
    tests, and for a policy whose episodes are short, how many times the preset's episodes it
    collects (to keep about the standard's frame count) and the segment length it is scored on
    (`compare --eval-length`; 0: the preset's)."""

    changes: dict[str, Any]
    description: str
    episodes_factor: int = 1
    eval_length: int = 0


ROBUSTNESS_VARIANTS: dict[str, Variant] = {
    "standard": Variant({}, "the standard task itself, the reference column"),
    "full-view": Variant({"view": "full"}, "the whole screen: the cart and pole at half the scale"),
    "size24": Variant({"image_size": 24}, "24x24 frames"),
    "size48": Variant({"image_size": 48}, "48x48 frames"),
    "size64": Variant({"image_size": 64}, "64x64 frames"),
    "rgb": Variant({"channels": 3}, "RGB frames"),
    "dqn": Variant(
        {"policy": "dqn", "epsilon": 0.2},
        "the DQN policy (at epsilon 0.2: above it its episodes collapse)",
    ),
    # the pole falls after about 24 steps (standard: 169): 7x the episodes give about the
    # standard's frames, and 20-frame segments (15 scored after the burn-in) fit half of them
    "random": Variant(
        {"policy": "random"},
        "uniform random actions: episodes of about 24 frames, 7x as many, 20-frame segments",
        episodes_factor=7,
        eval_length=20,
    ),
    "epsilon0.2": Variant({"epsilon": 0.2}, "the LQR policy with fewer random actions"),
}


@dataclass(frozen=True)
class StudyDataset:
    """One dataset of a study: its name (the folder and the study column's value), a line on
    what it is, its collect config and file, the command that collects it by hand, and the
    length of its scored segments (0: the preset's)."""

    name: str
    description: str
    config: CollectConfig
    path: Path
    collect_command: str
    eval_length: int = 0


@dataclass
class StudyOutcome:
    """What a study produced: every dataset's rows (the study's column first), how many runs
    failed, per dataset its folder and summary (`compare`'s), and the datasets that could not
    be scored with the reason."""

    runs: pd.DataFrame
    failed: int
    folders: dict[str, Path]
    summaries: dict[str, pd.DataFrame]
    unscored: dict[str, str]


def parse_names(text: str | None, known: Sequence[str], what: str) -> list[str]:
    """'all' or None: every name in `known`, in order; else comma-separated names (UsageError on
    an unknown or repeated one). `what` is the option's noun ("task", "variant")."""
    if text is None or text.strip() in ("", "all"):
        return list(known)
    names = [t.strip() for t in text.split(",") if t.strip()]
    for name in names:
        if name not in known:
            raise UsageError(f"unknown {what} {name!r}; known {what}s: {', '.join(known)}")
    if len(set(names)) != len(names):
        raise UsageError(f"--{what}s names a {what} twice: {text!r}")
    if not names:
        raise UsageError(f"--{what}s needs at least one {what}")
    return names


def task_datasets(tasks: Sequence[str], preset: str, data_dir: Path) -> list[StudyDataset]:
    """The suite's datasets: each task at `preset`, where `collect --task TASK` writes it."""
    from latentbench.defaults import default_data_path
    from latentbench.tasks import get_task

    out = []
    for name in tasks:
        task = get_task(name)
        path = Path(data_dir) / default_data_path(preset, name).name
        named = "" if name == "standard" else f" --task {name}"
        command = f"latentbench collect{named} --preset {preset} --out {path}"
        out.append(StudyDataset(name, task.description, task.collect_config(preset), path, command))
    return out


def robustness_datasets(variants: Sequence[str], preset: str, data_dir: Path) -> list[StudyDataset]:
    """The robustness study's datasets: the standard task at `preset`, one setting changed."""
    from latentbench.tasks import get_task

    base = get_task("standard").collect_config(preset)
    out = []
    for name in variants:
        v = ROBUSTNESS_VARIANTS[name]
        changes = dict(v.changes)
        if v.episodes_factor != 1:
            changes["episodes"] = base.episodes * v.episodes_factor
        path = Path(data_dir) / f"robustness-{name}-{preset}.h5"
        flags = "".join(f" --{k.replace('_', '-')} {val}" for k, val in changes.items())
        command = f"latentbench collect --preset {preset}{flags} --out {path}"
        config = replace(base, **changes)
        out.append(StudyDataset(name, v.description, config, path, command, v.eval_length))
    return out


def _compare_command(data: Path, out: Path, preset: str, extra: Sequence[str]) -> str:
    return " ".join(
        ["latentbench compare", f"--data {data}", f"--preset {preset}", f"--out {out}", *extra]
    )


def run_study(
    datasets: Sequence[StudyDataset],
    *,
    column: str,
    title: str,
    specs: list[MethodSpec],
    seeds: list[int],
    out: Path,
    preset: Preset,
    compare_flags: Sequence[str] = (),
    say: Callable[[str], None] = print,
    **compare_kw: Any,
) -> StudyOutcome:
    """Collect each dataset and compare on it (see the module docstring).

    Arguments:
        datasets: the study's datasets, run in this order.
        column: the name of the study's column in runs.csv ("task", "variant").
        title: the first line of summary.md.
        specs, seeds: the grid of every dataset.
        out: the study's folder; dataset d's compare writes `out/d.name/`.
        preset: the preset of every compare (its evaluation and training budgets).
        compare_flags: the compare options as typed (recorded in run_info.json's commands).
        say: prints one line per stage.
        compare_kw: passed to `run_compare` as they are (device, jobs, backend, address,
            resume, force, threads, progress, control_episodes).

    Returns:
        the combined rows, how many runs failed, each dataset's folder and summary, and the
        datasets the compare refused, with its message.
    """
    from latentbench.collect import collect_or_reuse
    from latentbench.compare import run_compare
    from latentbench.plots import plot_study_grid
    from latentbench.progress import Stages
    from latentbench.results import read_runs_csv, write_runs_csv

    if not datasets:
        raise UsageError("a study needs at least one dataset")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder")
    for ds in datasets:
        ds.config.validate()
    t0 = time.perf_counter()
    frames: list[pd.DataFrame] = []
    info: dict[str, Any] = {"preset": preset.name, "column": column, "datasets": {}}
    outcome = StudyOutcome(pd.DataFrame(), 0, {}, {}, {})
    for i, ds in enumerate(datasets, 1):
        folder = out / ds.name
        say(f"[{i}/{len(datasets)}] {column} {ds.name}: {ds.description}")
        t_one = time.perf_counter()
        with Stages(enabled=bool(compare_kw.get("progress", True))) as stages:
            collected = collect_or_reuse(ds.config, ds.path, progress=stages.update)
        say(
            f"  dataset {ds.path} ({'kept' if collected.reused else 'collected'}, "
            f"checksum {collected.checksum[:12]})"
        )
        # a dataset with its own segment length: the preset's, but scored on those segments
        ds_preset = with_eval_length(preset, ds.eval_length or None)
        flags = [*compare_flags, *([f"--eval-length {ds.eval_length}"] if ds.eval_length else [])]
        entry: dict[str, Any] = {
            "description": ds.description,
            "dataset": str(ds.path),
            "dataset_checksum": collected.checksum,
            "collect": ds.collect_command,
            "compare": _compare_command(ds.path, folder, preset.name, flags),
        }
        info["datasets"][ds.name] = entry
        try:
            res = run_compare(
                data=ds.path, specs=specs, seeds=seeds, out=folder, preset=ds_preset, **compare_kw
            )
        except DatasetError as exc:  # a dataset this preset cannot score (segments too long)
            outcome.unscored[ds.name] = entry["unscored"] = str(exc)
            say(f"  not scored: {exc}")
            continue
        outcome.folders[ds.name], outcome.summaries[ds.name] = folder, res.summary
        outcome.failed += int((res.runs["status"] == "error").sum())
        df = read_runs_csv(folder / "runs.csv")  # one block per column: insert would warn
        frames.append(pd.concat([pd.DataFrame({column: ds.name}, index=df.index), df], axis=1))
        entry.update(
            wall_s=round(time.perf_counter() - t_one, 1),
            runs_computed=res.n_computed,
            runs_reused=res.n_reused,
            compare_run_info=json.loads((folder / "run_info.json").read_text()),
        )
        say(f"  {folder}: {res.n_computed} runs computed, {res.n_reused} reused")
    out.mkdir(parents=True, exist_ok=True)
    outcome.runs = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    if frames:
        write_runs_csv(outcome.runs, out / "runs.csv")
        (out / "plots").mkdir(exist_ok=True)
        plot_study_grid(outcome.runs, out / "plots" / "grid.png", column=column)
    atomic_write_text(out / "summary.md", _summary_md(datasets, outcome, column, title))
    info["wall_s"] = round(time.perf_counter() - t0, 1)
    atomic_write_text(out / "run_info.json", json.dumps(info, indent=1, sort_keys=True) + "\n")
    return outcome


def _summary_md(
    datasets: Sequence[StudyDataset], outcome: StudyOutcome, column: str, title: str
) -> str:
    """summary.md: the across-datasets table (robustness), then each dataset's own table."""
    parts = [f"# {title}\n"]
    if column == "variant" and not outcome.runs.empty:
        parts.append(across_table(outcome.runs, column) + "\n")
    for ds in datasets:
        if ds.name in outcome.unscored:
            parts.append(
                f"## {ds.name}: {ds.description}\n\nnot scored: {outcome.unscored[ds.name]}\n"
            )
            continue
        table = (outcome.folders[ds.name] / "summary.md").read_text().strip()
        parts.append(f"## {ds.name}: {ds.description}\n\n{table}\n")
    return "\n".join(parts)


def across_table(runs: pd.DataFrame, column: str) -> str:
    """One markdown table of every method label across the study's datasets: per cell the four
    R^2 (x, x_dot, theta, theta_dot) and coverage90 in brackets, means over a dataset's ok runs
    ("-" where a method has none)."""
    ok = runs[runs["status"] == "ok"]
    names = list(dict.fromkeys(runs[column]))
    labels = sorted(dict.fromkeys(runs["method_label"].astype(str)))
    metrics = ("r2_x", "r2_x_dot", "r2_theta", "r2_theta_dot", "coverage90")
    means = ok.groupby([ok["method_label"].astype(str), ok[column]])[list(metrics)].mean()
    lines = [
        "Every method across the datasets: R^2 of x, x_dot, theta, theta_dot (test split, mean "
        "over seeds) and coverage90 in brackets.\n",
        "| method | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for label in labels:
        cells = []
        for name in names:
            if (label, name) not in means.index:
                cells.append("-")
                continue
            row = means.loc[(label, name)]
            r2 = " ".join("n/a" if pd.isna(row[m]) else f"{row[m]:.2f}" for m in metrics[:4])
            cov = row["coverage90"]
            cells.append(r2 + ("" if pd.isna(cov) else f" ({cov:.2f})"))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
