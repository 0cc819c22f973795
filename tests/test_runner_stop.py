"""The runner's signal handling between and inside steps (hil.runner._Stop), with real signals.

A signal inside an interruptible block (the wait for the controller) ends it at once; inside
a deferred block within it (the log written during the wait) it waits for the block's end;
outside both it is only noted, and acted on at the next check (between steps).
"""
from __future__ import annotations

import os
import signal

import pytest

from hil.runner import _Stop


def test_a_signal_ends_a_wait_at_once_but_never_cuts_a_log_write():
    stop = _Stop().install()
    try:
        reached = []
        with pytest.raises(KeyboardInterrupt):
            with stop.interruptible():
                with stop.deferred():
                    os.kill(os.getpid(), signal.SIGTERM)
                    reached.append("the rest of the log write")
                reached.append("after the write")  # not reached: the signal acts at the write's end
        assert reached == ["the rest of the log write"] and stop.signum == signal.SIGTERM
        assert not stop._interruptible
    finally:
        stop.restore()


def test_outside_a_wait_a_signal_is_noted_and_acted_on_between_steps():
    stop = _Stop().install()
    try:
        os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt here: mid-step
        assert stop.signum == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            with stop.interruptible():  # entering a wait with a signal pending: ends at once
                raise AssertionError("the wait must not start")
        with pytest.raises(KeyboardInterrupt):
            stop.check()
        assert not stop._interruptible
    finally:
        stop.restore()


def test_an_error_inside_a_log_write_goes_up_as_itself_and_restores_the_wait():
    stop = _Stop().install()
    try:
        with stop.interruptible():
            with pytest.raises(ValueError):
                with stop.deferred():
                    raise ValueError("a bad record")
            assert stop._interruptible  # still the wait: a signal now would end it at once
        assert not stop._interruptible
    finally:
        stop.restore()
