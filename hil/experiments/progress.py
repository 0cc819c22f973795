"""The one progress display: rich on a terminal, plain lines otherwise (logs, CI).

Counts runs done of a total (some may be done before this call: a resumed
sweep or tuning), the failures, the time left, and optionally the best value
so far (``ddmr-hil tune``). Without a terminal it prints a line per tenth of
the runs to do, or, with ``every_run``, a line per run with its text.
"""
from __future__ import annotations

import sys
import time

__all__ = ["Progress"]


class Progress:
    def __init__(self, label: str, total: int, *, done: int = 0, failed: int = 0, enabled: bool = True,
                 every_run: bool = False, best: bool = False):
        self.label, self.total, self.done, self.failed = label, total, done, failed
        self.enabled, self.every_run, self.show_best = enabled, every_run, best
        self.best: str = "-"
        self.bar = None
        self.task = None
        self.t0 = time.monotonic()
        self.todo = 0
        self.this_call = 0

    def start(self, todo: int, intro: str | None = None) -> "Progress":
        self.t0, self.todo = time.monotonic(), todo
        if not self.enabled:
            return self
        if intro:
            print(intro, file=sys.stderr, flush=True)
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                       TextColumn("{task.fields[failed]} failed")]
            if self.show_best:
                columns.append(TextColumn("best {task.fields[best]}"))
            columns += [TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn()]
            self.bar = RichProgress(*columns, console=Console(stderr=True))
            self.task = self.bar.add_task(self.label, total=self.total, completed=self.done, failed=self.failed,
                                          best=self.best)
            self.bar.start()
        return self

    def advance(self, failed: bool = False, text: str | None = None, best: str | None = None) -> None:
        self.done += 1
        self.this_call += 1
        self.failed += int(failed)
        if best is not None:
            self.best = best
        if self.bar is not None:
            self.bar.update(self.task, completed=self.done, failed=self.failed, best=self.best)
            if text and self.every_run:
                self.bar.console.print(text, markup=False, highlight=False)
        elif not self.enabled:
            return
        elif self.every_run:
            print(f"[{self.done}/{self.total} {time.monotonic() - self.t0:6.1f} s] {text or ''}", file=sys.stderr,
                  flush=True)
        elif self.this_call % max(1, self.todo // 10) == 0 or self.this_call == self.todo:
            rate = self.this_call / max(1e-9, time.monotonic() - self.t0)
            left = (self.todo - self.this_call) / rate if rate > 0 else float("nan")
            best = f", best {self.best}" if self.show_best else ""
            print(f"{self.label}: {self.done}/{self.total} done, {self.failed} failed{best}, "
                  f"about {left:.0f} s left", file=sys.stderr, flush=True)

    def note(self, text: str) -> None:
        if self.bar is not None:
            self.bar.console.print(text)
        elif self.enabled:
            print(text, file=sys.stderr, flush=True)

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None
