"""The run's report writer, started while the run steps (logs.report_worker).

A lockstep run keeps one CPU busy (the runner, the controller process and the
broker are pinned to it); the report's imports and first figure (0.5-0.8 s)
then cost nothing on another. ``ReportAhead.start`` spawns the worker there
(real-time runs do not: it would take CPU from the paced processes), and
``write`` hands it the finished log, falling back to writing the report in
this process when the worker is not there or failed for any reason other
than an unreadable log, so the outcome is what the in-process report gives.
"""
from __future__ import annotations

import json
import os
import select
import subprocess
import sys
from pathlib import Path

from logs.reader import LogError

REPLY_TIMEOUT_S = 600.0  # a report of an hour at 1 kHz takes ~30 s: ten times that is a wedged worker


class ReportAhead:
    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None

    def start(self, cpus: set[int] | None) -> None:
        """Spawn the worker on ``cpus`` (those a pinned run leaves free; None: where the scheduler
        puts it). None is started when a pinned run leaves no CPU: it would only slow the run down."""
        if cpus is not None and not cpus:
            return
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "logs.report_worker"], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, start_new_session=True)
        except OSError:
            self._proc = None
            return
        if cpus:
            try:
                os.sched_setaffinity(self._proc.pid, cpus)
            except OSError:
                pass

    def write(self, runs: list[Path], out: Path) -> None:
        """Write the report of ``runs`` into ``out``; raises LogError as logs.report.write_report does."""
        proc, self._proc = self._proc, None
        if proc is not None:
            try:
                cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
                proc.stdin.write((json.dumps({"runs": [str(p) for p in runs], "out": str(out), "cpus": cpus})
                                  + "\n").encode())
                proc.stdin.close()
                # a worker wedged for this long is ended and the report written here instead
                ready, _, _ = select.select([proc.stdout], [], [], REPLY_TIMEOUT_S)
                reply = json.loads(proc.stdout.readline() or b"null") if ready else None
                if not ready:
                    proc.kill()
            except (OSError, ValueError):
                reply = None
            finally:
                _end(proc)
            if isinstance(reply, dict):
                if reply.get("ok"):
                    return
                if "log_error" in reply:
                    raise LogError(str(reply["log_error"]))
        from logs.report import write_report

        write_report(runs, out)

    def close(self) -> None:
        """No report after all (or it was written): the worker ends at the end of its stdin."""
        proc, self._proc = self._proc, None
        if proc is not None:
            try:
                proc.stdin.close()
            except OSError:
                pass
            _end(proc)


def _end(proc: subprocess.Popen) -> None:
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    for f in (proc.stdout, proc.stdin):
        if f is not None:
            try:
                f.close()
            except OSError:
                pass
