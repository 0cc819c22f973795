"""A report writer started ahead of time: ``python -m logs.report_worker``.

The report's libraries (matplotlib above all) take 0.5-0.7 s to import and
their first figure another 0.1 s; a run pays that after its last step,
in its exit. The runner starts this process as the run begins, on a CPU the
run does not use, so that the imports and a first small figure happen while
the run steps; after the last step it sends one JSON line on stdin,
``{"runs": [path, ...], "out": folder, "cpus": [...]}`` (the CPUs now free, on
which the figures are drawn by up to three processes), and reads one back: ``{"ok": true}``,
``{"ok": false, "log_error": message}`` (the run's log could not be read: the
same LogError as in-process), or ``{"ok": false, "error": message}`` (anything
else; the runner then writes the report itself, so that the error shows as it
would have). End of stdin without a request (no report wanted, the runner gone)
ends it. Started in its own session: a Ctrl-C at the terminal is the runner's
to handle, not this process's.
"""
from __future__ import annotations

import json
import os
import sys

MAX_JOBS = 3  # processes drawing the five figures (three even on two CPUs: the figures differ in cost)


def _warm_up() -> None:
    import io

    from matplotlib.figure import Figure

    from . import report  # noqa: F401  (the report's own imports: metrics, reader, numpy)

    fig = Figure(figsize=(2, 2))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([0.0, 1.0], [0.0, 1.0], label="x")
    ax.set_title("warm-up")
    ax.legend()
    fig.savefig(io.BytesIO(), format="png", dpi=50)  # the fonts and the Agg renderer, loaded once


def serve(stdin=sys.stdin, stdout=sys.stdout) -> int:
    _warm_up()
    line = stdin.readline()
    if not line.strip():
        return 0
    from .reader import LogError
    from .report import write_report

    try:
        req = json.loads(line)
        jobs = 1
        if req.get("cpus") and hasattr(os, "sched_setaffinity"):
            # the run is over: the CPUs it kept busy are free for the figures
            os.sched_setaffinity(0, [int(c) for c in req["cpus"]])
            jobs = MAX_JOBS if len(req["cpus"]) > 1 else 1
        write_report([str(p) for p in req["runs"]], str(req["out"]), jobs=jobs)
        reply = {"ok": True}
    except LogError as e:
        reply = {"ok": False, "log_error": str(e)}
    except Exception as e:  # the runner writes the report itself: the error shows as it would have
        reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
    stdout.write(json.dumps(reply) + "\n")
    stdout.flush()
    return 0


if __name__ == "__main__":
    status = serve()
    sys.stdout.flush()
    # the report is written and its files closed: the interpreter's teardown (matplotlib's, ~0.1 s)
    # would only keep the runner waiting
    os._exit(status)
