"""A real-time run's loop: its recording through the writer thread, and its parts timed (/run/summary)."""
from __future__ import annotations

import threading

import pytest

from ddmr_errors import UserError

from hil.runner import run_scenario
from logs.reader import load_run
from tests.test_hil_stack import circle

PARTS = ("wake", "spin", "send", "while_waiting", "record_flush", "window_overrun", "after_window", "step_work")


def test_realtime_run_records_everything_through_the_writer_thread_and_times_its_parts(tmp_path, monkeypatch):
    import logs.mcap_writer as mw

    started = []
    real_init = mw._WriterThread.__init__

    def spy(self, *a, **kw):  # the real thread, noted
        real_init(self, *a, **kw)
        started.append(self.thread)
    monkeypatch.setattr(mw._WriterThread, "__init__", spy)
    r = run_scenario(circle(1.5, mode="realtime"), out_dir=tmp_path / "rt", record=True)
    assert r.ok, r.error
    assert len(started) == 1 and not started[0].is_alive()  # it wrote the log and ended with it
    assert not any(t.name.startswith("mcap writer") for t in threading.enumerate())
    run = load_run(r.mcap_path)
    assert not run.partial and run.counts() == r.counts  # nothing recorded was lost
    steps = r.steps
    assert run.table("/plant/state")["t"].size == steps
    summary = {k: v[-1] for k, v in run.table("/run/summary").items()}
    for name in PARTS:
        p50, p99, p999, mx = (summary[f"part_{name}_{p}_s"] for p in ("p50", "p99", "p999", "max"))
        assert p50 <= p99 <= p999 <= mx, name
    for name in ("send", "while_waiting", "record_flush", "after_window", "step_work"):
        assert summary[f"part_{name}_p50_s"] > 0, name  # durations, measured
    # the flush is inside the work in the window: never longer than it, step by step, so at the max
    assert summary["part_record_flush_max_s"] <= summary["part_while_waiting_max_s"]


def test_realtime_priority_is_opt_in_recorded_and_given_back(tmp_path, monkeypatch):
    import os

    policy = os.sched_getscheduler(0)
    monkeypatch.setenv("DDMR_HIL_RT_PRIORITY", "1")
    r = run_scenario(circle(0.5, mode="realtime"), out_dir=tmp_path / "prio", record=True)
    assert r.ok, r.error
    summary = load_run(r.mcap_path).table("/run/summary")
    # 1 where this process may use SCHED_FIFO (root, CAP_SYS_NICE), else 0: the run went on without it
    assert summary["rt_priority"][-1] in (0, 1)
    assert os.sched_getscheduler(0) == policy  # the loop's thread is back to what it was
    monkeypatch.setenv("DDMR_HIL_RT_PRIORITY", "urgent")
    with pytest.raises(UserError, match="DDMR_HIL_RT_PRIORITY='urgent': must be off or a SCHED_FIFO priority"):
        run_scenario(circle(0.5, mode="realtime"), out_dir=tmp_path / "bad", record=True)
    assert not (tmp_path / "bad" / "run.mcap").exists()  # refused before anything started
