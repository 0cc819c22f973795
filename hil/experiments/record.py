"""One result record per run, written in one place (a failure is a record too).

A record is a plain dict (it crosses process and Dask boundaries and goes into
ledgers as JSON)::

    key          the caller's identifiers of the run (passed through unchanged)
    status       "ok", "failed" or "interrupted"
    error        why it failed (None when ok)
    exit_reason  the runner's exit reason (None when the run did not start)
    metrics      what the task's measure returned (None unless ok)
    mcap         the run's log (None when not kept)
    transport    "in-process" or "process"
    run_wall_s   the runner's own wall time of the run (None when it did not run)
    started, finished, wall_s   wall clock of the whole task (run + measure)
    pid, host    where it ran
"""
from __future__ import annotations

import os
import socket
import time
from typing import Any, Mapping

STATUSES = ("ok", "failed", "interrupted")


def new_record(task: Mapping[str, Any]) -> dict[str, Any]:
    """The record of a task not yet run (status ok until something fails)."""
    return {"key": dict(task.get("key", {})), "status": "ok", "error": None, "exit_reason": None, "metrics": None,
            "mcap": None, "transport": "in-process" if task.get("in_process", True) else "process",
            "run_wall_s": None, "started": time.time(), "finished": None, "wall_s": None,
            "pid": os.getpid(), "host": socket.gethostname()}


def finish(rec: dict[str, Any]) -> dict[str, Any]:
    rec["finished"] = time.time()
    rec["wall_s"] = rec["finished"] - rec["started"]
    return rec


def failure(task: Mapping[str, Any], error: str) -> dict[str, Any]:
    """The record of a task whose worker could not report (died, lost by Dask)."""
    rec = new_record(task)
    rec["status"], rec["error"], rec["pid"] = "failed", error, None
    rec = finish(rec)
    rec["wall_s"] = 0.0
    return rec
