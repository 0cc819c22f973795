"""The controller node: clock, arming and stale inputs, with no transport."""
import pytest

from hil.frames import FrameCodec
from hil.node import ControllerNode, Pose, build_controller

codec = FrameCodec()
TRAJ = {"kind": "circle"}


def node(armed=True, stale_after=0.05):
    return ControllerNode(build_controller("fo-sta-ac", {}, TRAJ, 0.01), armed=armed, stale_after=stale_after)


def sync(k, us):
    m = codec.sync(k, 0.0)
    dec = codec.decode(m)
    dec.signals["sim_time_us"] = us % (1 << 32)
    return dec


def fb(k, oL=1.0, oR=1.2):
    return codec.decode(codec.wheel_feedback(oL, oR, counter=k))


def test_sync_clock_unwraps_the_32_bit_microsecond_counter():
    n = node()
    assert n.sync_time(sync(0, (1 << 32) - 10_000)) == pytest.approx(((1 << 32) - 10_000) / 1e6)
    assert n.sync_time(sync(1, (1 << 32) + 0)) == (1 << 32) / 1e6
    assert n.sync_time(sync(2, (1 << 32) + 10_000)) == ((1 << 32) + 10_000) / 1e6


def test_torque_only_while_armed_and_inputs_fresh():
    n = node(armed=False)
    pose = Pose(0.0, 2.2, -0.2, 1.5707963)
    dec = codec.decode(n.step(sync(0, 0), fb(0), pose))
    assert dec.signals["enable"] == 0 and dec.signals["ctrl_fault"] == 0  # disarmed, healthy
    n.armed = True
    dec = codec.decode(n.step(sync(1, 10_000), fb(1), Pose(0.01, 2.2, -0.2, 1.5707963)))
    assert dec.signals["enable"] == 1 and dec.crc_ok
    assert dec.signals["step"] == 1
    assert abs(dec.signals["tau_L"]) + abs(dec.signals["tau_R"]) > 0


def test_stale_feedback_disables_torque_and_recovers():
    n = node(stale_after=0.05)
    p = lambda t: Pose(t, 2.2, -0.2, 1.5707963)  # noqa: E731
    n.step(sync(0, 0), fb(0), p(0.0))
    # feedback lost for 50 ms: still fresh at the bound, stale beyond it
    for k in range(1, 6):
        dec = codec.decode(n.step(sync(k, k * 10_000), None, p(k / 100)))
        assert dec.signals["enable"] == 1, k
    dec = codec.decode(n.step(sync(6, 60_000), None, p(0.06)))
    assert dec.signals["enable"] == 0 and dec.signals["ctrl_fault"] == 1 and n.health.stale
    dec = codec.decode(n.step(sync(7, 70_000), fb(7), p(0.07)))
    assert dec.signals["enable"] == 1 and not n.health.stale


def test_corrupted_feedback_is_not_used():
    n = node()
    bad = codec.wheel_feedback(1.0, 1.0, counter=0)
    data = bytearray(bad.data)
    data[1] ^= 0xFF
    bad.data = data
    dec = codec.decode(n.step(sync(0, 0), codec.decode(bad), Pose(0.0, 2.2, -0.2, 1.5707963)))
    assert dec.signals["enable"] == 0 and n.health.bad_feedback == 1  # no valid feedback yet
