"""Virtual drives: what is applied, what is refused, and the timeout."""
import pytest

from hil.drives import VirtualDrives
from hil.frames import FrameCodec

codec = FrameCodec()


def cmd(tau_L, tau_R, step, enable=True, corrupt=False):
    msg = codec.torque_command(tau_L, tau_R, enable=enable, step=step)
    if corrupt:
        data = bytearray(msg.data)
        data[0] ^= 0x10
        msg.data = data
    return codec.decode(msg)


def test_applies_newest_valid_command_and_times_out():
    d = VirtualDrives(timeout=0.05, tau_max=5.0, period=0.01)
    assert d.torques(0.0) == (0.0, 0.0) and d.status.timeout  # nothing received yet
    assert d.on_command(cmd(1.0, 2.0, 0), 0.0, 0)
    assert d.torques(0.0) == (1.0, 2.0) and not d.status.timeout
    assert d.torques(0.05) == (1.0, 2.0)  # exactly at the timeout: still fresh
    assert d.torques(0.06) == (0.0, 0.0) and d.status.timeout and d.status.timeouts == 1
    assert d.feedback_faults()["fault_timeout"]


def test_corrupted_duplicate_and_old_frames_are_never_applied():
    d = VirtualDrives(timeout=1.0, tau_max=5.0, period=0.01)
    d.on_command(cmd(1.0, 1.0, 4), 0.0, 4)
    assert not d.on_command(cmd(3.0, 3.0, 5, corrupt=True), 0.01, 5)
    assert not d.on_command(cmd(3.0, 3.0, 4), 0.01, 5)   # repeat of 4
    assert not d.on_command(cmd(3.0, 3.0, 2), 0.01, 5)   # older than 4
    assert d.torques(0.01) == (1.0, 1.0)
    s = d.status
    assert (s.crc_failures, s.duplicates, s.stale_frames) == (1, 1, 1)
    assert d.feedback_faults()["fault_bad_command"] and not d.feedback_faults()["fault_bad_command"]


def test_counter_gap_is_counted_and_fresh_frame_applied():
    d = VirtualDrives(timeout=1.0, tau_max=5.0, period=0.01)
    d.on_command(cmd(1.0, 1.0, 14), 0.14, 14)
    assert d.on_command(cmd(2.0, 2.0, 17), 0.17, 17)  # 15 and 16 lost
    assert d.torques(0.17) == (2.0, 2.0) and d.status.counter_gaps == 1


def test_enable_off_zeroes_torque_and_saturation_is_flagged():
    d = VirtualDrives(timeout=1.0, tau_max=5.0, period=0.01)
    d.on_command(cmd(1.0, 1.0, 0, enable=False), 0.0, 0)
    assert d.torques(0.0) == (0.0, 0.0) and d.feedback_faults()["fault_disabled"]
    d.on_command(cmd(7.0, 1.0, 1), 0.01, 1)
    assert d.torques(0.01) == pytest.approx((7.0, 1.0))  # the actuator (FMU) saturates; the drive flags
    assert d.feedback_faults()["fault_saturated"]


# ---- stale frames beyond the old 4-bit window (issue 14, item 4) ----------------------
def test_a_command_ten_steps_old_is_stale_not_fresh():
    # a 4-bit counter took a frame 10 steps old for one 6 steps ahead (10 = -6 mod 16)
    d = VirtualDrives(timeout=0.05, tau_max=5.0, period=0.01)
    for k in range(21):
        assert d.on_command(cmd(1.0, 1.0, k), k / 100, k)
    assert not d.on_command(cmd(4.0, 4.0, 11), 0.21, 21)  # answers step 11, arrives at step 21
    assert d.status.stale_frames == 1 and d.torques(0.21) == (1.0, 1.0)
    assert d.on_command(cmd(2.0, 2.0, 21), 0.21, 21)  # the fresh one still goes through
    assert d.torques(0.21) == (2.0, 2.0)


def test_a_command_answering_an_old_step_ages_from_that_step():
    # the first command after a stall answers a step older than the timeout: never applied
    d = VirtualDrives(timeout=0.05, tau_max=5.0, period=0.01)
    assert d.on_command(cmd(1.0, 1.0, 0), 0.0, 0)
    assert not d.on_command(cmd(3.0, 3.0, 1), 0.30, 30)  # the backlog's answer to step 1, 290 ms late
    assert d.status.stale_frames == 1
    assert d.on_command(cmd(2.0, 2.0, 27), 0.30, 30)  # 30 ms old: within the timeout, applied, aged
    assert d.torques(0.30) == (2.0, 2.0) and d.status.cmd_age == pytest.approx(0.03)
    assert d.torques(0.33) == (0.0, 0.0)  # 60 ms after its step: timed out


@pytest.mark.parametrize("delay", [8, 10, 15, 16, 100, 4000])
def test_no_delay_below_the_echo_window_passes_for_fresh(delay):
    d = VirtualDrives(timeout=0.05, tau_max=5.0, period=0.01)
    k = 5000
    assert d.on_command(cmd(1.0, 1.0, k - delay - 1), (k - 1) / 100, k - 1) == (delay + 1 <= 5)
    assert not d.on_command(cmd(9.0, 9.0, k - delay), k / 100, k)
    assert d.status.accepted == (1 if delay + 1 <= 5 else 0)
