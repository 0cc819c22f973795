"""A real-time run's loop: its recording through the writer thread, and its parts timed (/run/summary)."""
from __future__ import annotations

import threading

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
