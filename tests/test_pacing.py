"""Real-time step lateness (hil/pacing.py): exact percentiles and missed deadlines."""
import numpy as np
import pytest

from hil.pacing import Lateness


def test_lateness_is_the_send_time_against_the_slot_with_exact_percentiles():
    rng = np.random.default_rng(7)
    slot = 0.001
    late = rng.exponential(0.0002, 5000)
    late[[10, 20, 30]] = [0.001, 0.0015, 0.004]  # three steps a whole slot late or more
    lat = Lateness(wall0=100.0, slot_s=slot)
    for k, x in enumerate(late):
        lat.mark(k, 100.0 + k * slot + x)
    s = lat.summary()
    got = np.array([s["lateness_p50_s"], s["lateness_p99_s"], s["lateness_p999_s"], s["lateness_max_s"]])
    want = np.array([*np.percentile(late, [50, 99, 99.9]), late.max()])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)  # only the subtraction's rounding
    assert s["missed_deadlines"] == int(np.sum(late >= slot)) >= 3
    assert s["lateness_steps"] == 5000 and s["deadline_slot_s"] == slot


def test_no_steps_no_figures():
    assert Lateness(0.0, 0.01).summary() == {"lateness_steps": 0, "missed_deadlines": 0}


class _Clock:
    """A clock the test advances: the sleeps it is asked for, the spins' reads, and the work."""

    def __init__(self, t: float):
        self.t = t
        self.slept: list[float] = []

    def __call__(self) -> float:
        self.t += 1e-6  # a read costs a microsecond: a spin ends
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += s + 150e-6  # a sleep wakes 150 us late


def test_pacer_closes_the_window_by_the_measured_advance_and_sends_when_due():
    from hil.pacing import Pacer

    slot = 0.001
    clock = _Clock(10.0)
    pacer = Pacer(10.0, slot, allowance_s=100e-6, spin_s=300e-6, clock=clock, sleep=clock.sleep)
    assert pacer.window_end(-1) == 10.0 - 0.25 * slot  # before any measure: a quarter slot
    work = [200e-6, 260e-6, 180e-6, 240e-6, 230e-6]
    sent = []
    for k, w in enumerate(work):
        sent.append(pacer.wait_due(k))
        end = pacer.window_end(k)
        # the margin is the largest advance seen so far plus the allowance (the window's end is
        # next due time less it); the first step's window used the quarter slot
        assert end == pytest.approx(10.0 + (k + 1) * slot - pacer.margin_s, abs=1e-12)
        clock.t = max(clock.t, end) + w  # the window runs to its end, then the advance
    late = np.array(sent) - (10.0 + np.arange(len(work)) * slot)
    assert (late >= 0).all() and late.max() < 5e-6  # sent when due: the spin took the sleep's 150 us
    assert pacer.margin_s == pytest.approx(max(work) + 100e-6, abs=5e-6)
    s = pacer.summary()
    assert s["advance_max_s"] == pytest.approx(max(work), abs=5e-6)
    assert s["window_margin_max_s"] == pytest.approx(max(work) + 100e-6, abs=5e-6)


def test_pacer_margin_is_capped_at_half_the_slot_and_a_late_step_goes_at_once():
    from hil.pacing import Pacer

    slot = 0.001
    clock = _Clock(0.0)
    pacer = Pacer(0.0, slot, clock=clock, sleep=clock.sleep)
    pacer.window_end(0)
    clock.t = 0.0024  # step 1 was due at 1 ms; its window (step 0's) had ended at 0.75 ms: 1.65 ms of advance
    now = pacer.wait_due(1)
    assert now == pytest.approx(0.0024, abs=2e-6) and clock.slept == []  # already late: no wait
    assert pacer.margin_s == 0.5 * slot


def test_part_times_percentiles_are_exact_per_part():
    from hil.pacing import PartTimes

    rng = np.random.default_rng(3)
    flush = rng.integers(5_000, 2_000_000, 3000)
    send = rng.integers(1_000, 90_000, 2000)
    parts = PartTimes(("record_flush", "send", "never"))
    for ns in flush:
        parts.add("record_flush", int(ns))
    for ns in send:
        parts.add("send", int(ns))
    s = parts.summary()
    for name, ns in (("record_flush", flush), ("send", send)):
        want = np.array([*np.percentile(ns * 1e-9, [50, 99, 99.9]), ns.max() * 1e-9])
        got = np.array([s[f"part_{name}_{p}_s"] for p in ("p50", "p99", "p999", "max")])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
    assert not any(k.startswith("part_never") for k in s)  # a part never measured has no figures


def test_pacer_times_the_sleeps_wake_up_and_the_spin():
    from hil.pacing import Pacer, PartTimes

    slot = 0.001
    clock = _Clock(5.0)
    parts = PartTimes(("wake", "spin"))
    pacer = Pacer(5.0, slot, spin_s=300e-6, clock=clock, sleep=clock.sleep, parts=parts)
    for k in range(1, 6):
        pacer.window_end(k - 1)
        clock.t = 5.0 + k * slot - 0.0008  # 800 us before step k is due: a sleep of 500 us, then the spin
        pacer.wait_due(k)
    s = parts.summary()
    # the clock's sleep wakes 150 us late (plus the read's microsecond); the spin takes the rest of 300 us
    assert s["part_wake_p50_s"] == pytest.approx(151e-6, abs=1.5e-6)
    assert s["part_spin_max_s"] == pytest.approx(300e-6 - 151e-6, abs=3e-6)


@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="prctl timer slack is Linux's")
def test_timer_slack_is_set_for_the_thread_and_given_back():
    import threading

    from hil.pacing import timer_slack

    before = timer_slack(1)
    assert before is not None and before > 0
    try:
        assert timer_slack(1) == 1  # what the first call set
        seen = []
        t = threading.Thread(target=lambda: seen.append((timer_slack(777), timer_slack(777))))
        t.start()
        t.join()
        assert seen == [(1, 777)]  # a new thread starts with its creator's, and sets its own
    finally:
        assert timer_slack(before) == 1  # this thread's was not changed by the other
    assert timer_slack(before) == before


@pytest.mark.skipif(not hasattr(__import__("os"), "SCHED_FIFO"), reason="no SCHED_FIFO here")
def test_fifo_priority_is_opt_in_checked_and_given_back(monkeypatch):
    import os

    from ddmr_errors import UserError
    from hil.pacing import fifo_priority, priority_setting, restore_scheduling

    for off in ("", "off", "0", " OFF "):
        assert priority_setting(off) == 0
    monkeypatch.delenv("DDMR_HIL_RT_PRIORITY", raising=False)
    assert priority_setting() == 0  # unset: none
    monkeypatch.setenv("DDMR_HIL_RT_PRIORITY", "7")
    assert priority_setting() == 7
    for bad in ("high", "100", "-3"):
        with pytest.raises(UserError, match=f"DDMR_HIL_RT_PRIORITY={bad!r}: must be off or a SCHED_FIFO priority "
                                            "from 1 to 99"):
            priority_setting(bad)
    assert fifo_priority(0) == (None, 0)
    policy = os.sched_getscheduler(0)
    before, priority = fifo_priority(1)
    try:
        if before is None:  # not permitted here: nothing changed
            assert priority == 0 and os.sched_getscheduler(0) == policy
        else:
            assert priority == 1 and before[0] == policy
            assert os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 1
    finally:
        restore_scheduling(before)
    assert os.sched_getscheduler(0) == policy


@pytest.mark.skipif(not hasattr(__import__("os"), "SCHED_FIFO"), reason="no SCHED_FIFO here")
def test_fifo_priority_of_another_thread_and_of_one_gone(tmp_path):
    import os

    from hil.pacing import fifo_priority, restore_scheduling
    from logs.recorder import Recorder

    rec = Recorder(tmp_path / "x.mcap", background=True)
    tid = rec.writer_thread_id
    assert tid is not None and tid != __import__("threading").get_native_id()
    policy = os.sched_getscheduler(tid)
    before, priority = fifo_priority(2, tid)
    if before is not None:  # permitted here
        assert priority == 2 and before[0] == policy
        assert os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
        assert os.sched_getparam(tid).sched_priority == 2
        assert os.sched_getscheduler(0) == policy  # the caller's own is untouched
        restore_scheduling(before, tid)
        assert os.sched_getscheduler(tid) == policy
    rec.close()
    restore_scheduling((policy, 0), tid)  # the thread has ended: nothing to do, no error
    assert Recorder(tmp_path / "y.mcap").writer_thread_id is None  # no writer thread
