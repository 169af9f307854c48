"""Progress reporting for long work: a rich progress bar, or nothing when quiet.

The library takes a ``Reporter``; the CLI passes a rich one (``--quiet`` passes the silent one).
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Any


class Reporter(AbstractContextManager):
    """Silent reporter: the interface, doing nothing."""

    def task(self, description: str, total: float | None = None) -> Any:
        return None

    def advance(self, task: Any, amount: float = 1.0) -> None:
        return None

    def done(self, task: Any) -> None:
        return None

    def describe(self, task: Any, description: str) -> None:
        """Change a task's text (e.g. a batch's per-worker throughput)."""
        return None

    def note(self, message: str) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


class RichReporter(Reporter):
    """Progress bars on stderr with rich (spinner, bar, counts, elapsed time)."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
        )

        self.console = Console(stderr=True)
        self._progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                  MofNCompleteColumn(), TimeElapsedColumn(), console=self.console, transient=False)

    def __enter__(self) -> RichReporter:
        self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._progress.stop()

    def task(self, description: str, total: float | None = None) -> Any:
        return self._progress.add_task(description, total=total)

    def advance(self, task: Any, amount: float = 1.0) -> None:
        self._progress.advance(task, amount)

    def done(self, task: Any) -> None:
        t = self._progress.tasks[[x.id for x in self._progress.tasks].index(task)]
        self._progress.update(task, completed=t.total if t.total is not None else 1, total=t.total or 1)

    def describe(self, task: Any, description: str) -> None:
        self._progress.update(task, description=description)

    def note(self, message: str) -> None:
        self._progress.console.print(message)
