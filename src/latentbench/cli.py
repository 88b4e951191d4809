"""The `latentbench` command line: a thin Typer layer over the library.

Errors become one line on stderr and an exit status (2 bad usage or input, 1 a failure during
work, 130 interrupted by Ctrl-C or SIGTERM); tracebacks only with --debug.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from latentbench.errors import LatentbenchError, UsageError
from latentbench.progress import Stages
from latentbench.train_cli import build_train_app, check_device

__all__ = ["app", "main"]

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Benchmark of state estimators that see CartPole-v1 only through images. "
    "Add --debug anywhere on the command line to see tracebacks.",
)
console = Console()
#: the --data option of compare and control
DataOption = Annotated[
    Path | None,
    typer.Option(
        "--data",
        help="Dataset file; the default is collected first if it does not exist.",
        show_default="data/<preset>.h5",
    ),
]
app.add_typer(build_train_app(console), name="train")


#: `info` warns where one standard deviation of a position moves the frame by fewer pixels
MOTION_WARN_PX = 1.0


def _say(text: str) -> None:
    """One line on stdout (the terminal may wrap it; a log keeps it whole)."""
    console.print(text, markup=False, highlight=False, soft_wrap=True)


def _say_defaults(command: str, explicit: str) -> None:
    """One line naming the defaults a bare command used, in the explicit form."""
    console.print(
        f"defaults: latentbench {command} {explicit}",
        style="dim",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )


@app.command()
def collect(
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Dataset file to write (HDF5); an existing one with the same content is reused.",
            show_default="data/<preset>.h5",
        ),
    ] = None,
    preset: Annotated[str, typer.Option(help="quick or standard; flags override it.")] = "quick",
    task: Annotated[
        str,
        typer.Option(
            help="standard (balance from gymnasium's reset), swingup, or a nuisance task: "
            "dropout, noise, distractors (docs/tasks.md)."
        ),
    ] = "standard",
    severity: Annotated[
        float | None,
        typer.Option(
            help="A nuisance task's strength: dropout the missing-frame probability (0.5), "
            "noise the largest pixel-noise std of full scale (0.25), distractors the largest "
            "disc radius of the image side (0.1)."
        ),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Base seed.")] = None,
    episodes: Annotated[int | None, typer.Option(help="Number of episodes.")] = None,
    max_steps: Annotated[int | None, typer.Option(help="Truncate episodes after this.")] = None,
    policy: Annotated[str | None, typer.Option(help="dqn, lqr, random or swingup.")] = None,
    epsilon: Annotated[float | None, typer.Option(help="Random-action probability.")] = None,
    init_scale: Annotated[float | None, typer.Option(help="Widen the initial range.")] = None,
    image_size: Annotated[int | None, typer.Option(help="Frame side in pixels.")] = None,
    channels: Annotated[int | None, typer.Option(help="1 grayscale or 3 RGB.")] = None,
    renderer: Annotated[str | None, typer.Option(help="raster or gymnasium.")] = None,
    view: Annotated[str | None, typer.Option(help="crop, full or swingup.")] = None,
    train_frac: Annotated[float | None, typer.Option(help="Train fraction of episodes.")] = None,
    val_frac: Annotated[float | None, typer.Option(help="Validation fraction.")] = None,
    test_frac: Annotated[float | None, typer.Option(help="Test fraction.")] = None,
    dqn_timesteps: Annotated[int | None, typer.Option(help="DQN training budget.")] = None,
    device: Annotated[
        str, typer.Option(help="Where the raster renderer draws: cpu (the reference) or cuda.")
    ] = "cpu",
    force: Annotated[
        bool, typer.Option("--force", help="Replace an existing file, even the same dataset.")
    ] = False,
) -> None:
    """Roll out CartPole-v1 under a policy, render frames and write a dataset file.

    Bare `latentbench collect` writes the quick preset of the standard task to data/quick.h5;
    `--task swingup` (or dropout, noise, distractors) writes data/<task>-<preset>.h5.
    """
    from latentbench.collect import collect_or_reuse
    from latentbench.defaults import default_data_path, describe_collect
    from latentbench.policies import POLICIES
    from latentbench.presets import get_preset, with_overrides
    from latentbench.render import RENDERERS
    from latentbench.tasks import get_task

    get_preset(preset)  # an unknown preset is named before an unknown task
    check_device(device)
    cfg = with_overrides(
        get_task(task).collect_config(preset),
        seed=seed,
        episodes=episodes,
        max_steps=max_steps,
        policy=policy,
        epsilon=epsilon,
        init_scale=init_scale,
        image_size=image_size,
        channels=channels,
        renderer=renderer,
        view=view,
        train_frac=train_frac,
        val_frac=val_frac,
        test_frac=test_frac,
        dqn_timesteps=dqn_timesteps,
        severity=severity,
    )
    cfg.validate()
    get_task(task).check_severity(cfg.severity)
    if cfg.policy not in POLICIES:
        raise UsageError(f"unknown policy {cfg.policy!r}; known policies: {', '.join(POLICIES)}")
    if cfg.renderer not in RENDERERS:
        raise UsageError(
            f"unknown renderer {cfg.renderer!r}; known renderers: {', '.join(RENDERERS)}"
        )
    if out is None:
        out = default_data_path(preset, task)
        named = "" if task == "standard" else f" --task {task}"
        _say_defaults("collect", f"--preset {preset}{named} --out {out}")
    with Stages() as stages:
        res = collect_or_reuse(cfg, out, force=force, progress=stages.update, device=device)
    _say(describe_collect(res))


@app.command()
def info(path: Annotated[Path, typer.Argument(help="Dataset file.")]) -> None:
    """Describe a dataset: splits, episode lengths, state ranges, image, checksum status."""
    import numpy as np

    from latentbench.data import SPLITS, load_dataset
    from latentbench.render import motion_pixels_per_std
    from latentbench.tasks import task_of
    from latentbench.tasks.coverage import COVERAGE_TARGETS, coverage

    ds = load_dataset(path)
    a = ds.attrs
    lengths = ds.episode_lengths()
    console.print(f"[bold]{path}[/bold]  checksum OK ({ds.checksum[:16]})")
    console.print(
        f"frames {len(ds.images)}, episodes {ds.n_episodes} ("
        + ", ".join(f"{s} {int((ds.episode_split == i).sum())}" for i, s in enumerate(SPLITS))
        + f"); episode length min {lengths.min()}, mean {lengths.mean():.1f}, max {lengths.max()}"
    )
    pol = a.get("policy", {})
    pol_text = ", ".join(f"{k}={v}" for k, v in pol.items()) if isinstance(pol, dict) else pol
    view = a.get("view", {})
    view_name = view.get("name", "?") if isinstance(view, dict) else view
    console.print(
        f"image {a['image_size']}x{a['image_size']}x{a['channels']}, renderer "
        f"{a.get('renderer')}, view {view_name}; policy {pol_text}; env {a.get('env_id')} "
        f"(gymnasium {a.get('gymnasium_version')}), dt {a.get('dt')} s, seed {a.get('seed')}"
    )
    task = task_of(a)
    params = {**task.describe(), **{k: v for k, v in a.get("task", {}).items() if k != "name"}}
    console.print(
        f"task {task.name}: {task.description}; "
        + ", ".join(f"{k}={v}" for k, v in params.items() if k != "name"),
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    if ds.nuisance:
        from latentbench.tasks.nuisance import describe_nuisance

        severity = a.get("collect_config", {}).get("severity", "?")
        _say(f"nuisance: severity {severity}; {describe_nuisance(ds.nuisance)}")
    std = ds.states.std(axis=0)
    px = motion_pixels_per_std(std, image_size=int(a["image_size"]), view=str(view_name))
    table = Table("state", "min", "max", "std", "image px per std")
    for i, name in enumerate(("x", "x_dot", "theta", "theta_dot")):
        col = ds.states[:, i]
        table.add_row(name, f"{col.min():.4f}", f"{col.max():.4f}", f"{std[i]:.4f}", f"{px[i]:.2f}")
    console.print(table)
    for i, name in ((0, "x"), (2, "theta")):  # the positions a frame shows
        if px[i] < MOTION_WARN_PX:
            _say(
                f"warning: one standard deviation of {name} moves the picture by {px[i]:.2f} "
                f"image pixels (under {MOTION_WARN_PX:g}): a learned latent may miss it, as "
                "the reconstruction loss barely sees it (a larger --image-size shows more)"
            )
    cov = coverage(ds.states, ds.episode, str(view_name))
    swingup = task.name == "swingup"  # the targets are the swing-up task's own
    ctable = Table("coverage (theta wrapped)", "value", *(["swing-up target"] if swingup else []))
    targets = dict(COVERAGE_TARGETS)
    for key, value in cov.items():
        text = f"{value:.1f}" if key == "mean_episode_length" else f"{value:.3f}"
        goal = targets.get(key)
        target = ["" if goal is None else f">= {goal:g}"] if swingup else []
        ctable.add_row(key, text, *target)
    console.print(ctable)
    del np


@app.command(name="list")
def list_cmd(
    method: Annotated[
        str | None, typer.Argument(help="A method: print its parameters, grouped by stage.")
    ] = None,
) -> None:
    """One line per method (name, kind, description) and the presets; with a METHOD, that
    method's parameters and defaults grouped by the stage of training they set."""
    from latentbench.presets import PRESETS
    from latentbench.registry import available, get_class

    if method is not None:
        _list_params(method, get_class(method))
        return
    known = available()
    table = Table("method", "kind", "description")
    table.columns[0].min_width = max(map(len, known))
    table.columns[1].min_width = len("supervised")
    for name, rec in known.items():
        try:
            cls = get_class(name)
        except UsageError as exc:
            table.add_row(name, "broken", f"[red]{exc}[/red]")
            continue
        table.add_row(name, _kind(cls), cls.description or rec.estimator)
    console.print(table)
    console.print("[dim]latentbench list METHOD: its parameters[/dim]")
    ptable = Table("preset", "description", "episodes", "max steps", "image", "eval length")
    for p in PRESETS.values():
        c = p.collect
        ptable.add_row(
            p.name,
            p.description,
            str(c.episodes),
            str(c.max_steps),
            f"{c.image_size}x{c.image_size}x{c.channels}",
            str(p.compare.eval_length),
        )
    console.print(ptable)


def _kind(cls: Any) -> str:
    """What a method is, from what it declares: an oracle, a supervised ceiling, learned (it
    has a trainer) or a reference."""
    if cls.needs_states:
        return "oracle"
    if cls.needs_train_states:
        return "supervised"
    return "learned" if cls.trainer_class is not None else "reference"


def _list_params(name: str, cls: Any) -> None:
    """`latentbench list NAME`: the parameters by stage, then the presets' overrides."""
    from latentbench.presets import PRESETS

    console.print(f"[bold]{name}[/bold] ({_kind(cls)}): {cls.description}")
    stages: dict[str, list[tuple[str, Any]]] = {}
    for key, spec in cls.params.items():
        stages.setdefault(spec.stage or "filtering and other settings", []).append((key, spec))
    for stage, items in stages.items():
        table = Table("parameter", "default", "description", title=stage, title_justify="left")
        for key, spec in items:
            choices = f" ({' | '.join(map(str, spec.choices))})" if spec.choices else ""
            table.add_row(key, repr(spec.default), spec.help + choices)
        console.print(table)
    for p in PRESETS.values():
        own = p.compare.method_params.get(name)
        if own:
            shown = ", ".join(f"{k}={v!r}" for k, v in own.items())
            console.print(f"preset {p.name} sets: {shown}")
    if not cls.params:
        console.print("no parameters")


def _parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UsageError(f"--seeds takes comma-separated integers, got {text!r}") from None
    if not seeds:
        raise UsageError("--seeds needs at least one seed")
    return sorted(set(seeds), key=seeds.index)


def _parse_checkpoints(items: list[str], methods: set[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, eq, path = item.partition("=")
        if not eq or not name or not path:
            raise UsageError(f"--checkpoint takes NAME=PATH, got {item!r}")
        if name not in methods:
            raise UsageError(
                f"--checkpoint {name}: no such method in the grid ({', '.join(sorted(methods))})"
            )
        if not Path(path).is_file():
            raise UsageError(f"--checkpoint {name}: no such file {path}")
        out[name] = str(Path(path).resolve())
    return out


WIDE_HELP = "Print every column of the table, however wide the terminal."


def _print_summary(
    summary: Any, *, folder: Path, wide: bool = False, to: Console | None = None
) -> None:
    """The headline table, mean across seeds, with whole numbers only.

    At the console's width it shows the columns that fit whole (method, R^2 per dimension and
    a cost column at least; see `results.terminal_columns`) and one line naming the others and
    where they are; `wide` shows every column and lets the terminal wrap the lines.
    """
    from latentbench.results import headline_rows, table_width, terminal_columns

    out = to or console
    header, rows = headline_rows(summary, with_std=False)
    keep, method_width = terminal_columns(header, rows, None if wide else out.width)
    table = Table(
        title=f"mean across seeds (test split, probe fitted on train); {folder}/summary.md "
        "has the std",
        title_justify="left",
    )
    widths = [method_width] + [max(len(r[i]) for r in [header, *rows]) for i in keep[1:]]
    for i, w in zip(keep, widths, strict=True):
        if i == 0:
            table.add_column(header[i], width=w, overflow="fold")
        else:
            table.add_column(header[i], width=w, no_wrap=True, justify="right")
    for r in rows:  # Text, not markup: a label such as `pca[components=8]` is not a style tag
        table.add_row(*(Text(r[i]) for i in keep))
    shown_at = out.width
    if table_width(widths) <= shown_at:
        out.print(table)
    else:  # --wide, or too narrow even for the required columns: long lines, no number cut
        saved = out._width  # rich caps print(width=) at the console's width; lift it for now
        out.width = table_width(widths)
        try:
            out.print(table, crop=False)
        finally:
            out._width = saved
    left = [header[i] for i in range(len(header)) if i not in keep]
    if left:
        out.print(
            f"not shown at {shown_at} columns: {', '.join(left)}; see {folder}/summary.md "
            "or pass --wide",
            style="dim",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )


@app.command()
def compare(
    data: DataOption = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Results folder.", show_default="results/<dataset name>"),
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option(help=r"all, or run labels: 'ekf\[measure=full],nfpf\[particles=100|1000]'."),
    ] = None,
    config: Annotated[Path | None, typer.Option("--config", help="TOML grid file.")] = None,
    seeds: Annotated[str, typer.Option(help="Comma-separated replicate seeds.")] = "0",
    preset: Annotated[
        str,
        typer.Option(
            help="quick or standard: eval length, probe segments and training budgets; "
            "match the dataset's preset."
        ),
    ] = "quick",
    eval_length: Annotated[
        int | None,
        typer.Option(
            "--eval-length",
            help="Frames per scored test (and probe) segment, for episodes shorter than the "
            "preset's.",
            show_default="the preset's: quick 50, standard 100",
        ),
    ] = None,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    jobs: Annotated[int, typer.Option(help="Parallel local jobs.")] = 1,
    threads: Annotated[
        int | None,
        typer.Option(help="Torch threads per run (default: cores / jobs; 1 on dask and ray)."),
    ] = None,
    backend: Annotated[str, typer.Option(help="auto, sequential, loky, dask or ray.")] = "auto",
    address: Annotated[str | None, typer.Option(help="Cluster address for dask/ray.")] = None,
    checkpoint: Annotated[
        list[str] | None, typer.Option(help="NAME=PATH: use a trained checkpoint.")
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Redo only missing runs.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace the folder's results.")] = False,
    control: Annotated[
        int | None,
        typer.Option(
            "--control",
            help="Closed-loop control episodes per run after scoring (0: off).",
            show_default="the preset's: quick 5, standard 20",
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress display.")] = False,
    wide: Annotated[bool, typer.Option("--wide", help=WIDE_HELP)] = False,
) -> None:
    """Run methods x parameters x seeds on a dataset; write runs.csv, summary and plots.

    Bare `latentbench compare --methods all` reads data/quick.h5 (collecting it first if it is
    missing) and writes results/quick/.
    """
    from latentbench.compare import run_compare
    from latentbench.defaults import default_results_dir, ensure_dataset
    from latentbench.presets import get_preset, with_eval_length
    from latentbench.registry import load_grid_toml, parse_methods

    p = with_eval_length(get_preset(preset), eval_length)
    check_device(device)
    if config is not None and methods is not None:
        raise UsageError("give either --methods or --config, not both")
    specs = load_grid_toml(config) if config is not None else parse_methods(methods or "all")
    checkpoints = _parse_checkpoints(checkpoint or [], {s.name for s in specs})
    seed_list = _parse_seeds(seeds)  # bad options fail before a default dataset is collected
    defaulted = [name for name, value in (("--data", data), ("--out", out)) if value is None]
    data = ensure_dataset(data, say=_say, preset=p.name)
    out = out if out is not None else default_results_dir(data)
    if defaulted:
        _say_defaults("compare", f"--data {data} --out {out}")
    res = run_compare(
        data=data,
        specs=specs,
        seeds=seed_list,
        out=out,
        preset=p,
        device=device,
        jobs=jobs,
        backend=backend,
        address=address,
        resume=resume,
        force=force,
        checkpoints=checkpoints,
        threads=threads,
        progress=not quiet,
        control_episodes=control,
    )
    _print_summary(res.summary, folder=out, wide=wide)
    console.print(
        f"wrote {out}/runs.csv, summary.csv, summary.md, plots/ "
        f"({res.n_computed} runs computed, {res.n_reused} reused)"
    )
    failed = res.runs[res.runs["status"] == "error"]
    if len(failed):
        for _, r in failed.iterrows():
            _error_line(f"run failed: {r['method_label']} seed {r['seed']}: {r['reason']}")
        raise typer.Exit(1)


def _run_study_cli(
    datasets: Any,
    *,
    column: str,
    title: str,
    out: Path,
    methods: str,
    seeds: str,
    preset: Any,
    device: str,
    jobs: int,
    threads: int | None,
    backend: str,
    address: str | None,
    resume: bool,
    force: bool,
    control: int | None,
    quiet: bool,
) -> None:
    """What `suite` and `robustness` share: the grid, the compare flags, the run, the tables."""
    from latentbench.registry import parse_methods
    from latentbench.studies.suite import run_study

    check_device(device)
    specs = parse_methods(methods)
    seed_list = _parse_seeds(seeds)
    flags = [f"--methods '{methods}'", f"--seeds {seeds}", f"--jobs {jobs}"]
    flags += [
        f"--{k} {v}" for k, v in (("threads", threads), ("control", control)) if v is not None
    ]
    flags += [f"--{k} {v}" for k, v in (("backend", backend), ("address", address)) if v]
    flags += [f"--device {device}"] if device != "cpu" else []
    res = run_study(
        datasets,
        column=column,
        title=title,
        specs=specs,
        seeds=seed_list,
        out=out,
        preset=preset,
        compare_flags=flags,
        say=_say,
        device=device,
        jobs=jobs,
        backend=backend,
        address=address,
        resume=resume,
        force=force,
        threads=threads,
        progress=not quiet,
        control_episodes=control,
    )
    for name, folder in res.folders.items():
        console.print(f"[bold]{column} {name}[/bold] ({folder})")
        _print_summary(res.summaries[name], folder=folder)
    for name, why in res.unscored.items():
        _say(f"{column} {name}: not scored: {why}")
    console.print(
        f"wrote {out}/runs.csv, summary.md, plots/grid.png, run_info.json ({len(res.runs)} runs)"
    )
    if res.failed:
        _error_line(f"{res.failed} runs failed; see each folder's runs.csv")
        raise typer.Exit(1)


StudyMethods = Annotated[str, typer.Option(help="all, or run labels as for compare.")]
StudySeeds = Annotated[str, typer.Option(help="Comma-separated replicate seeds.")]
StudyPreset = Annotated[str, typer.Option(help="quick or standard, for every dataset.")]
StudyDataDir = Annotated[
    Path, typer.Option("--data-dir", help="Where each dataset is (or is collected).")
]
StudyDevice = Annotated[str, typer.Option(help="cpu or cuda.")]
StudyJobs = Annotated[int, typer.Option(help="Parallel local jobs.")]
StudyThreads = Annotated[
    int | None,
    typer.Option(help="Torch threads per run (default: cores / jobs; 1 on dask and ray)."),
]
StudyBackend = Annotated[str, typer.Option(help="auto, sequential, loky, dask or ray.")]
StudyAddress = Annotated[str | None, typer.Option(help="Cluster address for dask/ray.")]
StudyResume = Annotated[bool, typer.Option("--resume", help="Redo only missing runs.")]
StudyForce = Annotated[bool, typer.Option("--force", help="Replace the folders' results.")]
StudyControl = Annotated[
    int | None,
    typer.Option(
        "--control",
        help="Closed-loop control episodes per run (0: off).",
        show_default="the preset's",
    ),
]
StudyQuiet = Annotated[bool, typer.Option("--quiet", help="No progress display.")]


@app.command()
def suite(
    out: Annotated[Path, typer.Option("--out", help="Suite folder (one folder per task).")] = Path(
        "results/suite"
    ),
    tasks: Annotated[
        str,
        typer.Option(help="all, or comma-separated: standard,swingup,dropout,noise,distractors."),
    ] = "all",
    methods: StudyMethods = "all",
    seeds: StudySeeds = "0,1,2",
    preset: StudyPreset = "standard",
    data_dir: StudyDataDir = Path("data"),
    device: StudyDevice = "cpu",
    jobs: StudyJobs = 1,
    threads: StudyThreads = None,
    backend: StudyBackend = "auto",
    address: StudyAddress = None,
    resume: StudyResume = False,
    force: StudyForce = False,
    control: StudyControl = None,
    quiet: StudyQuiet = False,
) -> None:
    """Every task at one preset: collect its dataset, compare every method on it, one task
    after the other; write OUT/<task>/ (a compare folder each), OUT/runs.csv (a task column
    first), OUT/summary.md, OUT/plots/grid.png and OUT/run_info.json."""
    from latentbench.presets import get_preset
    from latentbench.studies.suite import parse_names, task_datasets
    from latentbench.tasks import TASKS

    p = get_preset(preset)
    names = parse_names(tasks, list(TASKS), "task")
    _run_study_cli(
        task_datasets(names, p.name, data_dir),
        column="task",
        title=f"latentbench suite, preset {p.name}",
        out=out,
        methods=methods,
        seeds=seeds,
        preset=p,
        device=device,
        jobs=jobs,
        threads=threads,
        backend=backend,
        address=address,
        resume=resume,
        force=force,
        control=control,
        quiet=quiet,
    )


@app.command()
def robustness(
    out: Annotated[
        Path, typer.Option("--out", help="Study folder (one folder per variant).")
    ] = Path("results/robustness"),
    variants: Annotated[
        str,
        typer.Option(
            help="all, or comma-separated: standard, full-view, size24, size48, size64, rgb, "
            "dqn, random, epsilon0.2."
        ),
    ] = "all",
    methods: Annotated[
        str, typer.Option(help="Run labels as for compare (default: the learned rows, readout).")
    ] = "ae-kf,sindy-ae,nfpf,cnfpf,readout",
    seeds: StudySeeds = "0",
    preset: StudyPreset = "standard",
    data_dir: StudyDataDir = Path("data"),
    device: StudyDevice = "cpu",
    jobs: StudyJobs = 1,
    threads: StudyThreads = None,
    backend: StudyBackend = "auto",
    address: StudyAddress = None,
    resume: StudyResume = False,
    force: StudyForce = False,
    control: StudyControl = None,
    quiet: StudyQuiet = False,
) -> None:
    """The standard task with one appearance setting changed at a time (view, image size,
    colour, policy, epsilon): collect each variant, compare the learned rows and the readout
    ceiling on it; write OUT/<variant>/, OUT/runs.csv (a variant column first), OUT/summary.md
    (one table of every method across the variants first), OUT/plots/grid.png and
    OUT/run_info.json."""
    from latentbench.presets import get_preset
    from latentbench.studies.suite import ROBUSTNESS_VARIANTS, parse_names, robustness_datasets

    p = get_preset(preset)
    names = parse_names(variants, list(ROBUSTNESS_VARIANTS), "variant")
    _run_study_cli(
        robustness_datasets(names, p.name, data_dir),
        column="variant",
        title=f"latentbench robustness, preset {p.name}: the standard task, one setting changed",
        out=out,
        methods=methods,
        seeds=seeds,
        preset=p,
        device=device,
        jobs=jobs,
        threads=threads,
        backend=backend,
        address=address,
        resume=resume,
        force=force,
        control=control,
        quiet=quiet,
    )


@app.command()
def particles(
    checkpoint: Annotated[
        Path, typer.Option("--checkpoint", help="A CNFPF checkpoint (latentbench train cnfpf).")
    ],
    data: DataOption = None,
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("results/particles"),
    counts: Annotated[str, typer.Option(help="Comma-separated particle counts.")] = (
        "10,30,100,300,1000"
    ),
    filter_seeds: Annotated[
        int, typer.Option(help="Filter seeds per proposal and count (the variance of log Z).")
    ] = 5,
    segments: Annotated[int, typer.Option(help="The first this many test segments (0: all).")] = 0,
    preset: Annotated[
        str, typer.Option(help="quick or standard: eval length, burn-in and probe segments.")
    ] = "quick",
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    jobs: Annotated[int, typer.Option(help="(proposal, count) cells run side by side.")] = 1,
    threads: Annotated[
        int | None, typer.Option(help="Torch threads per job.", show_default="cores / jobs")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace the folder's sweep.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress display.")] = False,
) -> None:
    """Filter one CNFPF model with its learned proposal and with the bootstrap proposal on the
    same model, over particle counts and filter seeds: R2, ESS/M, the variance of the
    log-evidence across seeds, coverage90, ms/step; writes runs.csv, log_evidence.csv,
    summary.csv, summary.md and particles.png."""
    from latentbench.backends import threads_per_job
    from latentbench.defaults import ensure_dataset
    from latentbench.presets import get_preset
    from latentbench.studies.particles import SweepSettings, run_sweep

    p = get_preset(preset)
    check_device(device)
    try:
        count_list = tuple(int(c) for c in counts.split(",") if c.strip())
    except ValueError:
        raise UsageError(f"--counts takes comma-separated integers, got {counts!r}") from None
    settings = SweepSettings(
        counts=count_list,
        filter_seeds=filter_seeds,
        eval_length=p.compare.eval_length,
        burn_in=p.compare.burn_in,
        probe_segments=p.compare.probe_segments,
        test_segments=segments,
        device=device,
        threads=threads_per_job(jobs) if threads is None else threads,
    )
    settings.validate()
    if jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {jobs}")
    if not checkpoint.is_file():
        raise UsageError(f"--checkpoint: no such file {checkpoint}")
    if (out / "runs.csv").exists() and not force:
        raise UsageError(f"{out} already holds a sweep; add --force to replace it")
    data = ensure_dataset(data, say=_say, preset=p.name)
    run_sweep(checkpoint, data, out, settings, jobs=jobs, progress=not quiet)
    _say((out / "summary.md").read_text())
    console.print(f"wrote {out}/runs.csv, log_evidence.csv, summary.csv, summary.md, particles.png")


@app.command("control")
def control_cmd(
    method: Annotated[
        str, typer.Option("--method", help=r"One run label: 'pca', 'nfpf\[particles=100]'.")
    ],
    data: DataOption = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option("--checkpoint", help="Use a trained checkpoint instead of fitting."),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(
            help="Closed-loop episodes.", show_default="the preset's: quick 5, standard 20"
        ),
    ] = None,
    video: Annotated[
        Path | None, typer.Option("--video", help="Write the first episode as an animated GIF.")
    ] = None,
    preset: Annotated[
        str, typer.Option(help="quick or standard: evaluation settings and training budgets.")
    ] = "quick",
    seed: Annotated[int, typer.Option(help="Replicate seed (as compare --seeds).")] = 0,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    threads: Annotated[int, typer.Option(help="Torch threads (0: torch's default).")] = 0,
) -> None:
    """Fit (or load) one method, fit the probe as compare does, and run closed-loop episodes.

    Prints the control columns, the probe's R2 and the random-action reference on the same
    initial states; --video writes the first episode (true state, probed estimate in red).
    """
    import math

    from latentbench.control import CTRL_COLUMNS, EpisodeRecord, random_episodes, write_gif
    from latentbench.data import load_dataset
    from latentbench.defaults import ensure_dataset
    from latentbench.presets import get_preset
    from latentbench.registry import parse_methods
    from latentbench.runner import CompareContext, build_grid, run_one

    p = get_preset(preset)
    check_device(device)
    specs = parse_methods(method)
    if len(specs) != 1:
        raise UsageError(f"--method takes one run label, got {len(specs)}: {method!r}")
    n = p.compare.control_episodes if episodes is None else episodes
    if n < 1:
        raise UsageError(f"--episodes must be at least 1, got {n}")
    if checkpoint is not None and not checkpoint.is_file():
        raise UsageError(f"--checkpoint: no such file {checkpoint}")
    if data is None:
        data = ensure_dataset(data, say=_say, preset=p.name)
        _say_defaults("control", f"--data {data} --method {method} --episodes {n}")
    ds = load_dataset(data)
    spec = build_grid(specs, [seed], ds.checksum, p.compare.method_params)[0]
    ctx = CompareContext(
        dataset_path=str(Path(data).resolve()),
        dataset_checksum=ds.checksum,
        out_dir="",
        eval_length=p.compare.eval_length,
        burn_in=p.compare.burn_in,
        probe_segments=p.compare.probe_segments,
        device=device,
        torch_threads=threads,
        checkpoints={} if checkpoint is None else {spec.method: str(checkpoint.resolve())},
        control_episodes=n,
    )
    keep: dict[str, Any] = {"record": EpisodeRecord()}
    row = run_one(spec, ctx, keep)
    if row.get("status") == "skipped":
        raise UsageError(f"{spec.label} declines this dataset: {row.get('reason')}")

    def fmt(v: Any) -> str:
        return "nan" if isinstance(v, float) and math.isnan(v) else f"{v:.4g}"

    _say(f"{spec.label} on {data}, {n} episodes (seed {seed}, run seed {spec.seed})")
    _say("probe R2 (test): " + ", ".join(
        f"{k[3:]} {fmt(row[k])}" for k in ("r2_x", "r2_x_dot", "r2_theta", "r2_theta_dot")
    ))  # fmt: skip
    _say("  ".join(f"{c} {fmt(row[c])}" for c in CTRL_COLUMNS))
    if row.get("ctrl_reason"):
        _say(f"ctrl_reason: {row['ctrl_reason']}")
    ref = random_episodes(n, spec.seed + 3)
    _say(f"random actions on the same initial states: mean {ref.mean():.1f} steps, min {ref.min()}")
    if video is not None:
        record = keep["record"]
        if not record.states:
            raise UsageError(f"no episode to write to {video}: {row.get('ctrl_reason')}")
        frames = write_gif(record, dict(ds.attrs), video)
        _say(f"wrote {video} ({frames} frames)")


@app.command()
def report(
    csv: Annotated[Path, typer.Argument(help="A runs.csv written by compare.")],
    out: Annotated[
        Path | None, typer.Option(help="Folder for the outputs.", show_default="the CSV's folder")
    ] = None,
    wide: Annotated[bool, typer.Option("--wide", help=WIDE_HELP)] = False,
) -> None:
    """Re-render summary.csv, summary.md and plots from a results CSV."""
    from latentbench.compare import report as do_report

    _print_summary(do_report(csv, out), folder=out or csv.parent, wide=wide)


def _error_line(text: str) -> None:
    """One unwrapped line on stderr."""
    print(" ".join(text.split()), file=sys.stderr, flush=True)


def _click_exception_type() -> type[Exception]:
    """The ClickException class typer raises: its bundled click (typer >= 0.2x) or click itself."""
    from typer import BadParameter

    return next(c for c in BadParameter.__mro__ if c.__name__ == "ClickException")


def _warning_line(message: Warning | str, category: type[Warning], *_: Any, **__: Any) -> str:
    """Warnings as one line, like errors: `warning: <message>`."""
    return f"warning: {' '.join(str(message).split())}\n"


def _terminate_as_interrupt(signum: int, frame: Any) -> None:
    """SIGTERM (`kill`, a scheduler's time limit) unwinds as Ctrl-C does, so a compare stops
    its worker processes (`backends`) instead of leaving them training without a parent."""
    raise KeyboardInterrupt


_RESUMABLE = ("compare", "suite", "robustness")  #: commands whose --resume redoes missing runs


def _interrupted(command: str) -> None:
    """One line saying what an interrupted `command` kept and how to continue; status 130."""
    if command == "train":
        text = "interrupted: --out holds the last finished epoch, if any; rerun train with --resume"
    elif command in _RESUMABLE:
        text = f"interrupted: finished runs are stored; rerun {command} with --resume to continue"
    else:
        text = "interrupted"
    _error_line(text)
    sys.exit(130)


def main() -> None:
    """Console-script entry point: run the app and map errors to exit statuses."""
    import signal
    import warnings

    from typer import Abort, Exit

    from latentbench.heap import keep_freed_memory

    keep_freed_memory()  # process-wide, before any tensor: see its docstring
    signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    warnings.formatwarning = _warning_line  # type: ignore[assignment]
    click_exception = _click_exception_type()
    args = [a for a in sys.argv[1:] if a != "--debug"]  # --debug works before or after the command
    debug = len(args) < len(sys.argv) - 1 or bool(os.environ.get("LATENTBENCH_DEBUG"))
    if debug:
        os.environ["LATENTBENCH_DEBUG"] = "1"
    command = next((a for a in args if not a.startswith("-")), "")
    try:
        rc = app(args=args, standalone_mode=False)  # typer returns an Exit's code, not raising it
    except LatentbenchError as exc:
        if debug:
            raise
        _error_line(f"error: {exc}")
        sys.exit(exc.exit_code)
    except Exit as exc:  # typer returns it in non-standalone mode; an older one may raise it
        rc = exc.exit_code
    except click_exception as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":  # a bare group: its help, then status 2
            exc.show()  # type: ignore[attr-defined]
        else:  # a parser error (unknown option, missing or ill-typed value): one line
            ctx = getattr(exc, "ctx", None)
            hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            _error_line(f"error: {exc.format_message()}{hint}")  # type: ignore[attr-defined]
        sys.exit(int(getattr(exc, "exit_code", 2)))
    except (KeyboardInterrupt, Abort):
        _interrupted(command)
    except Exception as exc:  # a bug: still one line unless --debug
        if debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else ""
        _error_line(f"error: {type(exc).__name__}: {msg} (rerun with --debug for details)")
        sys.exit(1)
    if rc == 130:  # typer turns Ctrl-C into Exit(130)
        _interrupted(command)
    sys.exit(rc if isinstance(rc, int) else 0)
