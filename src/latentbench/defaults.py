"""Where the bare commands read and write, and the default dataset made on demand.

`latentbench collect` writes `data/<preset>.h5`, `latentbench train METHOD` reads
`data/quick.h5` and writes `models/<METHOD>.pt`, `latentbench compare` reads `data/<preset>.h5`
(quick by default) and writes `results/<dataset name>/`. All paths are relative to the current
folder. A default dataset that does not exist yet is collected first (seconds for quick,
deterministic: the same file `latentbench collect` writes); an explicit path that does not
exist is an error.

Nothing here imports torch at module level, so the CLI can resolve defaults cheaply.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from latentbench.errors import DatasetError

__all__ = [
    "DEFAULT_PRESET",
    "DEFAULT_DATA",
    "default_data_path",
    "default_model_path",
    "default_results_dir",
    "ensure_dataset",
]

DEFAULT_PRESET = "quick"


def default_data_path(preset: str = DEFAULT_PRESET, task: str = "standard") -> Path:
    """The dataset file `latentbench collect --preset PRESET --task TASK` writes:
    `data/<preset>.h5` for the standard task, `data/<task>-<preset>.h5` for another."""
    return Path("data") / (f"{preset}.h5" if task == "standard" else f"{task}-{preset}.h5")


#: the dataset `train` and `compare` use when no --data is given
DEFAULT_DATA = default_data_path(DEFAULT_PRESET)


def default_model_path(method: str) -> Path:
    """The checkpoint `latentbench train METHOD` writes without --out: `models/<method>.pt`."""
    return Path("models") / f"{method}.pt"


def default_results_dir(data: Path) -> Path:
    """The folder `latentbench compare` writes without --out: `results/<dataset file stem>`."""
    return Path("results") / Path(data).stem


def ensure_dataset(
    data: Path | None,
    *,
    say: Callable[[str], None],
    preset: str = DEFAULT_PRESET,
    progress: Callable[[str, int, int], None] | None = None,
) -> Path:
    """The dataset a command reads: an explicit `--data`, or the default, collected if missing.

    Use it in every command that reads a dataset, before loading it, e.g. in `train`:

        data = ensure_dataset(data, say=console.print)            # --data, or data/quick.h5
        out = out or default_model_path(method)                   # --out, or models/<method>.pt

    Arguments:
        data: the `--data` the user gave, or None for the default `data/<preset>.h5`.
        say: prints one line (a note that the default is being collected, with the explicit
            command that does the same); called only when something is collected.
        preset: whose collect settings make the default dataset (quick unless the command has
            its own --preset).
        progress: optional `(what, done, total)` callback while collecting.

    Returns:
        the dataset path (which exists). Its checksum is not verified here; `load_dataset`
        does that.

    Raises:
        DatasetError (a UsageError, exit status 2): an explicit `data` that does not exist or is
            not a file, exactly as `load_dataset` words it.
    """
    if data is not None:
        if not data.exists():
            raise DatasetError(f"{data}: no such dataset file")
        if not data.is_file():
            raise DatasetError(f"{data}: not a file")
        return data
    path = default_data_path(preset)
    if path.is_file():
        return path
    from latentbench.collect import collect_or_reuse
    from latentbench.presets import get_preset

    cfg = get_preset(preset).collect
    say(
        f"{path} does not exist yet: collecting it first "
        f"(same as `latentbench collect --preset {preset} --out {path}`)"
    )
    res = collect_or_reuse(cfg, path, progress=progress)
    say(describe_collect(res))
    return path


def describe_collect(res: Any) -> str:
    """The one line `collect` prints about a CollectResult (written or reused)."""
    splits = ", ".join(f"{k} {v}" for k, v in res.split_episodes.items())
    what = (
        f"reused {res.path} (same settings and content checksum; --force rewrites it)"
        if res.reused
        else f"wrote {res.path}"
    )
    return (
        f"{what}: {res.n_frames} frames, {res.n_episodes} episodes ({splits}), policy "
        f"{res.policy.get('policy')}, checksum {res.checksum[:12]}"
    )
