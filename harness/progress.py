"""Progress bars (rich) that degrade to quiet logging when stdout is not a terminal."""

from __future__ import annotations

import contextlib
import sys
import time

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console(stderr=True)


def make_progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        console=console,
        transient=False,
        disable=not sys.stderr.isatty(),
    )


class Bar:
    """A single bar: ``with Bar("collect pusht", total) as bar: bar.update(done, info="...")``.

    Off a terminal it prints one line every ``log_every`` seconds instead."""

    def __init__(self, description: str, total: int, log_every: float = 30.0):
        self.description, self.total, self.log_every = description, total, log_every
        self._p = make_progress()
        self._last = 0.0
        self._t0 = time.perf_counter()

    def __enter__(self):
        self._p.__enter__()
        self._task = self._p.add_task(self.description, total=self.total, info="")
        return self

    def update(self, completed: int, total: int | None = None, info: str = "") -> None:
        if total is not None:
            self.total = total
            self._p.update(self._task, total=total)
        self._p.update(self._task, completed=completed, info=info)
        now = time.perf_counter()
        if self._p.disable and (now - self._last > self.log_every or completed == self.total):
            self._last = now
            console.print(f"{self.description}: {completed}/{self.total} "
                          f"({now - self._t0:.0f}s) {info}", highlight=False)

    def __exit__(self, *exc):
        with contextlib.suppress(Exception):
            self._p.__exit__(*exc)
        return False
