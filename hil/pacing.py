"""Step lateness in real time: when each step went out against the wall-clock schedule.

Step k of a real-time run is due at ``wall0 + k * period / speed``. Its lateness is
how much later the sim side actually starts sending it (measured with
time.monotonic() just before the send, so it includes the sim side's own work for
the step: drives, FMU, encoding). A step whose lateness reaches a whole period
(scaled by ``speed``) has missed its deadline: its slot was over before it began.

Kept as an array of doubles (8 bytes a step), summarised once at the end of the
run into /run/summary; exact percentiles, no sketch.

:class:`Pacer` decides when each step's receive window closes and holds the
next step until it is due. The work between a window's close and the next
send (guard, frame log, drives, FMU, the next step's outputs) would otherwise
make every step late by that much (the median lateness at 1 kHz was that
work, ~230 us): the window closes early by the recent maximum of that work
plus a wake-up allowance, at most half the slot, and the send waits, sleeping
then spinning for the last stretch, until its due time. A command arriving
after its step's window closed is taken in the next step's window, as one
after the slot's end was before.

:class:`PartTimes` keeps the duration of each named part of every real-time
step (int64 ns, 8 bytes a step and part; time.perf_counter_ns around it), for
percentiles in /run/summary (``part_<name>_p50_s`` ... ``_max_s``): where the
tail of the lateness comes from, by measurement.
"""
from __future__ import annotations

import collections
import ctypes
import os
import sys
import time
from array import array
from typing import Callable

import numpy as np

from ddmr_errors import UserError

__all__ = ["Lateness", "Pacer", "PartTimes", "PRIORITY_ENV", "fifo_priority", "priority_setting",
           "restore_scheduling", "timer_slack"]

PRIORITY_ENV = "DDMR_HIL_RT_PRIORITY"  # real time: the loop thread's SCHED_FIFO priority (1-99), unset/off: none

_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30  # linux/prctl.h


def priority_setting(setting: str | None = None) -> int:
    """The SCHED_FIFO priority asked for: ``setting`` (None: the DDMR_HIL_RT_PRIORITY variable);
    unset, "", "off", "0": 0 (none). Anything else but a priority the OS has is bad input."""
    given = os.environ.get(PRIORITY_ENV, "") if setting is None else str(setting)
    text = given.strip().lower()
    if text in ("", "off", "none", "no", "false", "0"):
        return 0
    low, high = ((os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO))
                 if hasattr(os, "SCHED_FIFO") else (1, 99))
    try:
        priority = int(text)
    except ValueError:
        priority = -1
    if not low <= priority <= high:
        raise UserError(f"{PRIORITY_ENV}={given!r}: must be off or a SCHED_FIFO priority from {low} to {high}",
                        key=PRIORITY_ENV, value=given)
    return priority


def fifo_priority(priority: int, thread_id: int = 0) -> tuple[tuple[int, int] | None, int]:
    """Put a thread (``thread_id``, a native id; 0: the calling one, a real-time run's loop)
    under SCHED_FIFO at ``priority`` (priority_setting's; 0: not).

    Returns (the thread's (policy, priority) before, for restore_scheduling, or None if
    nothing changed; the priority in effect, 0 for none). Opt-in: on a shared machine the
    tail of the step lateness is the neighbours' preemption (20 s at 1 kHz, load ~2 on 2
    CPUs: p99 1.8 ms as a normal process, 5 us under FIFO 1). Children do not inherit it
    (SCHED_RESET_ON_FORK), and the kernel's real-time throttling leaves the other processes
    5 % of each CPU at least. Where it is not permitted (no CAP_SYS_NICE, RLIMIT_RTPRIO)
    the run goes on as it would without it and says so (priority 0 in /run/summary).
    """
    if priority <= 0 or not hasattr(os, "SCHED_FIFO"):
        return None, 0
    try:
        before = (os.sched_getscheduler(thread_id), os.sched_getparam(thread_id).sched_priority)
        os.sched_setscheduler(thread_id, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0),
                              os.sched_param(priority))
    except OSError:  # not permitted here (or the thread is gone): as it was
        return None, 0
    return before, priority


def restore_scheduling(before: tuple[int, int] | None, thread_id: int = 0) -> None:
    """A thread's scheduling as fifo_priority found it (a thread that has ended meanwhile: nothing)."""
    if before is not None:
        try:
            os.sched_setscheduler(thread_id, before[0], os.sched_param(before[1]))
        except ProcessLookupError:
            pass


def timer_slack(ns: int) -> int | None:
    """Set the calling thread's timer slack (Linux prctl PR_SET_TIMERSLACK); returns the one it had,
    or None where it cannot be set (another OS).

    Every timed wait of a thread (sleep, select's timeout) may end up to its slack late, so
    that the kernel can group wake-ups: 50 us by default, which each sleep and each window's
    end of a real-time step paid (their median overshoot here: 90-100 us with it, 40-55 us with
    1 ns). ``ns`` = 0 restores the thread's default.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    before = prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    if before < 0 or prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        return None
    return before


class Lateness:
    def __init__(self, wall0: float, slot_s: float):
        self.wall0 = wall0
        self.slot_s = slot_s  # control period / speed: the wall time one step may take
        self._late = array("d")

    def mark(self, k: int, now: float) -> None:
        """Step k goes out at monotonic time ``now``."""
        self._late.append(now - (self.wall0 + k * self.slot_s))

    def summary(self) -> dict[str, float | int]:
        """Percentiles (s), max (s), missed deadlines and steps measured: the /run/summary fields."""
        late = np.frombuffer(self._late, dtype=np.float64) if len(self._late) else np.zeros(0)
        if not late.size:
            return {"lateness_steps": 0, "missed_deadlines": 0}
        p50, p99, p999 = np.percentile(late, [50.0, 99.0, 99.9])
        return {"lateness_steps": int(late.size), "lateness_p50_s": float(p50), "lateness_p99_s": float(p99),
                "lateness_p999_s": float(p999), "lateness_max_s": float(late.max()),
                "missed_deadlines": int(np.count_nonzero(late >= self.slot_s)),
                "deadline_slot_s": float(self.slot_s)}


class PartTimes:
    """Durations (ns) of named parts of each step; ``add(name, ns)``, summary() at the end."""

    def __init__(self, names: tuple[str, ...]):
        self._ns = {name: array("q") for name in names}

    def add(self, name: str, ns: int) -> None:
        self._ns[name].append(ns)

    def summary(self) -> dict[str, float]:
        """``part_<name>_p50_s``, ``_p99_s``, ``_p999_s``, ``_max_s`` (s) of each part measured."""
        out: dict[str, float] = {}
        for name, ns in self._ns.items():
            if not len(ns):
                continue
            v = np.frombuffer(ns, dtype=np.int64) * 1e-9
            p50, p99, p999 = np.percentile(v, [50.0, 99.0, 99.9])
            out.update({f"part_{name}_p50_s": float(p50), f"part_{name}_p99_s": float(p99),
                        f"part_{name}_p999_s": float(p999), f"part_{name}_max_s": float(v.max())})
        return out


class Pacer:
    """Real time: when step k's receive window ends, and step k's wait until it is due.

    ``window_end(k)`` is step k+1's due time less the margin, the largest
    measured advance (window end to the next send's readiness) of the last
    ``history`` steps plus ``allowance_s`` (a wake-up's lateness on a busy
    machine), capped at ``max_fraction`` of the slot so that the controller
    always has the rest; ``initial_fraction`` of the slot until a step is
    measured. ``wait_due(k)`` returns when step k is due (or at once if it is
    already late): a sleep to ``spin_s`` before the due time, then a spin, since
    a sleep wakes late on a shared VM (median ~40 us with the 1 ns timer slack, 80-100 us
    without it, milliseconds when a vCPU stalls).
    """

    def __init__(self, wall0: float, slot_s: float, *, history: int = 200, allowance_s: float = 100e-6,
                 max_fraction: float = 0.5, initial_fraction: float = 0.25, spin_s: float = 300e-6,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 parts: PartTimes | None = None):
        self.wall0, self.slot_s = wall0, slot_s
        self.allowance_s, self.spin_s = allowance_s, spin_s
        self.max_margin_s = max_fraction * slot_s
        self.margin_s = min(initial_fraction * slot_s, self.max_margin_s)
        self._advance: collections.deque[float] = collections.deque(maxlen=history)
        self._margins = array("d")
        self._ended: float | None = None  # the last window's end (its target: the wake-up counts as advance)
        self.advance_max_s = 0.0
        self._clock, self._sleep = clock, sleep
        self.parts = parts  # given: the sleep's wake-up lateness ("wake") and the spin ("spin") per step

    def due(self, k: int) -> float:
        return self.wall0 + k * self.slot_s

    def window_end(self, k: int) -> float:
        """When step k's receive window closes: step k+1's due time less the margin."""
        end = self.due(k + 1) - self.margin_s
        self._ended = end
        self._margins.append(self.margin_s)
        return end

    def wait_due(self, k: int) -> float:
        """Measure the advance since the last window's end, then wait until step k is due; returns now."""
        clock = self._clock
        now = clock()
        if self._ended is not None:
            advance = now - self._ended
            self._advance.append(advance)
            self.advance_max_s = max(self.advance_max_s, advance)
            self.margin_s = min(max(self._advance) + self.allowance_s, self.max_margin_s)
        due = self.due(k)
        parts = self.parts
        if due - now > self.spin_s:
            self._sleep(due - now - self.spin_s)
            now = clock()
            if parts is not None:
                parts.add("wake", round((now - (due - self.spin_s)) * 1e9))
        spun = now
        while now < due:
            now = clock()
        if parts is not None:
            parts.add("spin", round((now - spun) * 1e9))
        return now

    def summary(self) -> dict[str, float]:
        """The receive windows' early close (s): median and largest, for /run/summary."""
        if not len(self._margins):
            return {}
        m = np.frombuffer(self._margins, dtype=np.float64)
        return {"window_margin_p50_s": float(np.percentile(m, 50.0)), "window_margin_max_s": float(m.max()),
                "advance_max_s": self.advance_max_s}
