"""The one progress display: a rich bar with a label, done/total, a free text, time left.

Training loops and `compare` show their progress through `Bar`; with `enabled=False` it draws
nothing and costs nothing, so callers never branch on it.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Bar", "Stages"]


def _progress() -> Any:
    """The rich display every bar uses: label, bar, done/total, free text, elapsed, left."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        transient=False,
    )


class _Display:
    """Starts and stops the rich display (none when disabled)."""

    _progress: Any = None

    def __enter__(self) -> Any:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()


class Bar(_Display):
    """A progress bar: `with Bar("nfpf", total) as bar: bar.advance(info="loss 0.1")`.

    Arguments:
        label: shown before the bar.
        total: steps in all. completed: steps already done (a resumed run).
        enabled: draw it (False: every method is a no-op).
    """

    def __init__(self, label: str, total: int, *, completed: int = 0, enabled: bool = True) -> None:
        self._progress: Any = None
        if enabled:
            self._progress = _progress()
            self._task = self._progress.add_task(label, total=total, completed=completed, info="")

    def __enter__(self) -> Bar:
        return super().__enter__()  # type: ignore[no-any-return]

    def advance(self, steps: int = 1, *, info: str | None = None) -> None:
        """Count `steps` more done; replace the free text if `info` is given."""
        self.update(advance=steps, info=info)

    def update(
        self, *, completed: int | None = None, advance: int = 0, info: str | None = None
    ) -> None:
        """Set the count (`completed`) or add to it (`advance`), and the free text."""
        if self._progress is None:
            return
        kw: dict[str, Any] = {"advance": advance}
        if completed is not None:
            kw["completed"] = completed
        if info is not None:
            kw["info"] = info
        self._progress.update(self._task, **kw)

    def print(self, text: str) -> None:
        """A line above the bar (nothing when disabled)."""
        if self._progress is not None:
            self._progress.console.print(text)


class Stages(_Display):
    """One bar per stage, each added when it first reports; `update` is a progress callback
    `(what, done, total)`, e.g. for `collect` (episodes, then frames).

    Arguments:
        enabled: draw them (False: `update` is a no-op).
    """

    def __init__(self, *, enabled: bool = True) -> None:
        self._progress: Any = _progress() if enabled else None
        self._tasks: dict[str, Any] = {}

    def __enter__(self) -> Stages:
        return super().__enter__()  # type: ignore[no-any-return]

    def update(self, what: str, done: int, total: int) -> None:
        """Stage `what` has `done` of `total` steps."""
        if self._progress is None:
            return
        if what not in self._tasks:
            self._tasks[what] = self._progress.add_task(f"{what:>8}", total=total, info="")
        self._progress.update(self._tasks[what], completed=done)
