"""The one progress display: a rich bar with a label, done/total, a free text, time left.

Training loops and `compare` show their progress through `Bar`; with `enabled=False` it draws
nothing and costs nothing, so callers never branch on it.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Bar"]


class Bar:
    """A progress bar: `with Bar("nfpf", total) as bar: bar.advance(info="loss 0.1")`.

    Arguments:
        label: shown before the bar.
        total: steps in all. completed: steps already done (a resumed run).
        enabled: draw it (False: every method is a no-op).
    """

    def __init__(self, label: str, total: int, *, completed: int = 0, enabled: bool = True) -> None:
        self._progress: Any = None
        if enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                TextColumn("left"),
                TimeRemainingColumn(),
                transient=False,
            )
            self._task = self._progress.add_task(label, total=total, completed=completed, info="")

    def __enter__(self) -> Bar:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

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
