"""Progress on long work: a rich bar per item (a scan, a take) with its elapsed time on a terminal, plain
timestamped lines otherwise (a log file, a farm's stdout), nothing at all when quiet."""
from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

__all__ = ["Progress", "quiet"]


class Progress:
    """``with Progress() as progress:`` then ``progress.item(name, steps)`` per unit of work, ``step(name,
    what)`` as it goes, ``finish(name, summary)`` at its end, ``note(text)`` for anything else.

    Everything goes to ``stream`` (stderr by default), so stdout stays free for a command's result and ``--json``.
    """

    def __init__(self, stream: TextIO | None = None, *, enabled: bool = True, rich: bool | None = None,
                 log: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self.log = log
        """Where every line also goes, timestamped, shown or not (a build's log file)."""
        self.enabled = enabled
        self.use_rich = enabled and (self.stream.isatty() if rich is None else rich)
        self._bar = None
        self._tasks: dict[str, int] = {}
        self._started: dict[str, float] = {}
        self.durations: dict[str, float] = {}
        """Seconds from ``item`` to ``finish``, per finished item."""

    def __enter__(self) -> Progress:
        if self.use_rich:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, \
                TimeElapsedColumn

            self._bar = RichProgress(TextColumn("{task.fields[name]:<14}"), BarColumn(bar_width=24),
                                     MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("{task.description}"),
                                     console=Console(file=self.stream), transient=False)
            self._bar.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def item(self, name: str, steps: int, what: str = "") -> None:
        self._started[name] = time.perf_counter()
        self._log(f"{name}: {what or 'started'}")
        if self._bar is not None:
            self._tasks[name] = self._bar.add_task(what, total=steps, name=name)
        elif self.enabled:
            self._line(f"{name}: {what}" if what else f"{name}: started")

    def step(self, name: str, what: str) -> None:
        """``name`` has done one more step and is now doing ``what``."""
        self._log(f"{name}: {what}")
        if self._bar is not None and name in self._tasks:
            self._bar.update(self._tasks[name], advance=1, description=what)
        elif self.enabled:
            self._line(f"{name}: {what} ({time.perf_counter() - self._started.get(name, time.perf_counter()):.1f} s)")

    def finish(self, name: str, summary: str) -> None:
        self.durations[name] = time.perf_counter() - self._started.get(name, time.perf_counter())
        self._log(f"{name}: {summary} ({self.durations[name]:.1f} s)")
        if self._bar is not None and name in self._tasks:
            task = self._bar.tasks[[t.id for t in self._bar.tasks].index(self._tasks[name])]
            self._bar.update(self._tasks[name], completed=task.total, description=summary)
        elif self.enabled:
            self._line(f"{name}: {summary} ({self.durations[name]:.1f} s)")

    def note(self, text: str) -> None:
        self._log(text)
        if self._bar is not None:
            self._bar.console.print(text, markup=False, highlight=False)
        elif self.enabled:
            self._line(text)

    def callback(self, name: str) -> Callable[[str], None]:
        """``step`` bound to one item, for algorithms that report what they are doing."""
        return lambda what: self.step(name, what)

    def _log(self, text: str) -> None:
        if self.log is not None:
            self.log.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {text}\n")
            self.log.flush()

    def _line(self, text: str) -> None:
        print(f"  {text}", file=self.stream, flush=True)


def quiet() -> Progress:
    return Progress(enabled=False)
