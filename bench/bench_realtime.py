"""Real time at 1 kHz: missed deadlines and step lateness of a real-time run, against the goal.

`ddmr-hil run` of scenarios/circle.toml with control_period = 1 ms, ``--mode
realtime``, the controller as its own process on the default bus, MAVLink pose
link and recording on (and the report, which writes metrics.json), for DDMR_BENCH_REALTIME_S seconds of sim
time (default 60). Figures, from the run's metrics.json `realtime` (hil/pacing.py):
missed deadlines (steps that began a whole period late or more), the 50th, 99th
and 99.9th percentiles and the largest step lateness, and the goal of the
step-path issue: zero missed deadlines and a 99.9th percentile below 20 % of
the period (200 us), on a quiet machine. The machine's load while it runs is
reported with it (/proc/loadavg at the start and the end), since on a shared
machine the figure says as much about the neighbours as about the stack.

Each step's parts, timed in the loop (hil.pacing.PartTimes, /run/summary
``part_*``), are figures too (``realtime.1khz.part.<name>_<p>_us``): the sleep's
wake-up lateness, the spin, the send, the work in the receive window (the frame
log and the recorder's flush), how late the window's end was seen, and the
step's work after it. They say where the tail comes from and are less
sensitive to the neighbours than the lateness.

The run is made twice where the scheduler permits real-time priority (root,
or an RLIMIT_RTPRIO, as a real-time user's robot computer has): once as a user
runs it by default, and once with the loop thread under SCHED_FIFO
(DDMR_HIL_RT_PRIORITY, hil.pacing; figures ``realtime.1khz.fifo.*``), the
configuration a real-time deployment uses. On a shared machine the lateness's
tail is mostly the neighbours' preemption, which only the priority keeps off.
DDMR_BENCH_REALTIME_PRIORITY sets that priority (1-99, default 50; ``none``:
the plain run only). The figures say which priority each run had.

The machine's own floor, measured in the same run (``realtime.1khz.machine.*``,
and ``.machine_fifo.*``): the same Pacer (sleep, then spin for the last 0.3 ms,
timer slack 1 ns) pacing an empty step at 1 kHz for as long, in a process of
its own with the same priority. No step of the stack can be on time more
often than an empty one: where this baseline misses the goal, the machine
does, whatever the stack does.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import tomli_w

from bench._common import ROOT

DURATION_S = float(os.environ.get("DDMR_BENCH_REALTIME_S", "60"))
PRIORITY = os.environ.get("DDMR_BENCH_REALTIME_PRIORITY", "50")  # -> DDMR_HIL_RT_PRIORITY of the second run
PERIOD_S = 0.001
GOAL_P999_FRACTION = 0.2  # of the period


def _loadavg() -> float:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return -1.0


def fifo_permitted() -> bool:
    """Whether this process may take SCHED_FIFO (tried in a child, which then exits)."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], stderr=subprocess.DEVNULL).returncode == 0


def realtime_run(duration_s: float, period_s: float = PERIOD_S, priority: str = "") -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench_realtime_"))
    data = tomllib.loads((ROOT / "scenarios" / "circle.toml").read_text())
    data["run"].update(control_period=period_s, duration=duration_s, mode="realtime")
    scenario = tmp / "circle_1khz.toml"
    scenario.write_text(tomli_w.dumps(data))
    out = tmp / "run"
    load0, t0 = _loadavg(), time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(scenario), "--mode", "realtime",
                           "--out", str(out)], cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "DDMR_HIL_RT_PRIORITY": priority},
                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                          timeout=duration_s * 4 + 300)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"real-time run exited {proc.returncode}: {proc.stderr[-500:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    rt = next(iter(metrics["runs"].values()))["realtime"] or {}
    parts, priority = _summary(out / "run.mcap")
    return {"duration_s": duration_s, "period_s": period_s, "wall_s": wall, "realtime": rt, "parts": parts,
            "rt_priority": priority, "loadavg_start": load0, "loadavg_end": _loadavg()}


_BASELINE = """
import json, sys, time
from hil.pacing import Lateness, Pacer, fifo_priority, timer_slack
duration_s, period_s, priority = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
timer_slack(1)
_, granted = fifo_priority(priority)
wall0 = time.monotonic() + 0.05
pacer, late = Pacer(wall0, period_s), Lateness(wall0, period_s)
for k in range(int(round(duration_s / period_s))):
    late.mark(k, pacer.wait_due(k))  # an empty step: the wake-up and the spin only
print(json.dumps({**late.summary(), "rt_priority": granted}))
"""


def baseline_run(duration_s: float, period_s: float = PERIOD_S, priority: str = "") -> dict:
    """The machine's floor: the stack's Pacer pacing an empty step (see the module's docstring)."""
    load0 = _loadavg()
    prio = int(priority) if priority.strip().isdigit() else 0
    proc = subprocess.run([sys.executable, "-c", _BASELINE, str(duration_s), str(period_s), str(prio)],
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                          timeout=duration_s * 4 + 60)
    if proc.returncode != 0:
        raise RuntimeError(f"baseline loop exited {proc.returncode}: {proc.stderr[-500:]}")
    rt = json.loads(proc.stdout)
    return {"duration_s": duration_s, "period_s": period_s, "realtime": rt, "parts": {},
            "rt_priority": rt.pop("rt_priority"), "loadavg_start": load0, "loadavg_end": _loadavg()}


def _summary(mcap: Path) -> tuple[dict[str, float], int]:
    """The run's /run/summary part_* fields (s: each step part's percentiles, hil.pacing.PartTimes)
    and its loop thread's SCHED_FIFO priority (0: none)."""
    from logs.reader import load_run
    from logs.topics import RUN_SUMMARY

    summary = load_run(mcap).table(RUN_SUMMARY)
    parts = {name[len("part_"):]: float(col[-1]) for name, col in summary.items() if name.startswith("part_")}
    return parts, int(summary["rt_priority"][-1]) if "rt_priority" in summary else 0


def _figures(r: dict, prefix: str, goal_name: str) -> list[dict]:
    rt, period = r["realtime"], r["period_s"]
    what = ((f"real-time circle at {1 / period:g} Hz, {r['duration_s']:g} s of sim time, full stack (controller "
             f"process, default bus, MAVLink, recording)") if "wall_s" in r else
            (f"the machine's floor: an empty step paced by hil.pacing.Pacer at {1 / period:g} Hz for "
             f"{r['duration_s']:g} s, one process"))
    what += (f", loop thread SCHED_FIFO priority "
            f"{r['rt_priority']} (0: none), load average {r['loadavg_start']:.2f} -> "
            f"{r['loadavg_end']:.2f}")
    missed = rt.get("missed_deadlines", -1)
    p999 = rt.get("lateness_p999_s")
    met = missed == 0 and p999 is not None and p999 < GOAL_P999_FRACTION * period
    figs = [{"name": f"{prefix}.missed_deadlines", "value": missed, "unit": "steps",
             "what": f"{what}: steps that began a whole period late or more (of {rt.get('steps', 0)})"}]
    for key in ("p50", "p99", "p999", "max"):
        v = rt.get(f"lateness_{key}_s")
        figs.append({"name": f"{prefix}.lateness_{key}_us", "value": 1e6 * v if v is not None else -1.0,
                     "unit": "us", "what": f"{what}: step lateness, {key}"})
    for key in ("p50", "max"):
        v = rt.get(f"window_margin_{key}_s")
        if v is not None:
            figs.append({"name": f"{prefix}.window_margin_{key}_us", "value": 1e6 * v, "unit": "us",
                         "what": f"{what}: how early each step's receive window closed before the next step was "
                                 f"due (the measured advance plus a wake-up allowance; hil/pacing.py), {key}"})
    for name, v in sorted(r["parts"].items()):
        figs.append({"name": f"{prefix}.part.{name[:-2]}_us", "value": 1e6 * v, "unit": "us",
                     "what": f"{what}: the step part {name.rsplit('_', 2)[0]} timed in the loop "
                             f"(hil.pacing.PartTimes), {name.rsplit('_', 2)[1]}"})
    figs.append({"name": goal_name, "value": 1.0 if met else 0.0, "unit": "met",
                 "what": f"goal: zero missed deadlines and p99.9 lateness < {GOAL_P999_FRACTION:.0%} of the period "
                         f"({GOAL_P999_FRACTION * period * 1e6:.0f} us) at 1 kHz, {what}: "
                         + ("MET" if met else f"NOT MET ({missed} missed, p99.9 "
                            f"{1e6 * p999 if p999 is not None else float('nan'):.0f} us)")})
    return figs


def run() -> list[dict]:
    fifo = PRIORITY != "none" and fifo_permitted()
    figs = _figures(realtime_run(DURATION_S), "realtime.1khz", "realtime.goal.1khz")
    figs += _figures(baseline_run(DURATION_S), "realtime.1khz.machine", "realtime.goal.1khz_machine")
    if fifo:
        figs += _figures(realtime_run(DURATION_S, priority=PRIORITY), "realtime.1khz.fifo", "realtime.goal.1khz_fifo")
        figs += _figures(baseline_run(DURATION_S, priority=PRIORITY), "realtime.1khz.machine_fifo",
                         "realtime.goal.1khz_machine_fifo")
    return figs


if __name__ == "__main__":
    for f in run():
        print(f"{f['name']:34s} {f['value']:>12.4g} {f['unit']:8s} {f['what']}")
