"""The sim side's compiled step (hil/wire_native.c sim_outgoing, sim_frames, sim_rows) against its Python twin.

Two SimSides on the same scenario (sensor noise, a parameter change, the disturbance switched
on) are stepped through the same TorqueCommands (good ones, a bad CRC, a repeat, a disabled
drive, one beyond the torque limit): one makes its Sync and WheelFeedback in C, the other
in Python. Every frame (each can.Message slot, every data byte), the pose and every recorded
row must be the same. The noise drawn in blocks must be numpy's stream of one draw a step.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import can
import numpy as np
import pytest

from hil.frames import FrameCodec
from hil.scenario import parse_scenario
from hil.sim import NOISE_BLOCK, SimSide

REPO = Path(__file__).resolve().parents[1]
SLOTS = ("arbitration_id", "bitrate_switch", "channel", "data", "dlc", "error_state_indicator", "is_error_frame",
         "is_extended_id", "is_fd", "is_remote_frame", "is_rx", "timestamp")


def _scenario(sigma_v: float = 0.02, sigma_w: float = 0.03):
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = 6.0
    data["noise"] = {"sigma_v": sigma_v, "sigma_w": sigma_w, "seed": 11}
    data["events"] = [{"t": 1.5, "set": {"scale_friction": 1.4}}, {"t": 2.0, "disturbance": "on"}]
    return parse_scenario(data, path="circle-sim-native.toml")


def _native_codec() -> FrameCodec:
    codec = FrameCodec(native=True)
    assert codec.path == "native"
    return codec


def _slots(msg: can.Message) -> tuple:
    return tuple(getattr(msg, s) for s in SLOTS) + (type(msg), type(msg.data))


def _commands(codec: FrameCodec, k: int) -> list[can.Message]:
    """The controller's answer to step k, now and then a faulty one."""
    tau = 0.3 * math.sin(0.01 * k)
    cmd = codec.torque_command(tau, -tau, enable=k % 97 != 5, step=k)
    if k % 53 == 7:  # a bad CRC
        bad = bytearray(cmd.data)
        bad[7] ^= 0xFF
        return [can.Message(arbitration_id=cmd.arbitration_id, data=bad, is_extended_id=False)]
    if k % 41 == 3:  # beyond the torque limit, then a repeat of it
        big = codec.torque_command(50.0, -50.0, enable=True, step=k)
        return [big, codec.torque_command(50.0, -50.0, enable=True, step=k)]
    if k % 61 == 9:  # no answer this step: the drives age it
        return []
    return [cmd]


def _step_both(steps: int, sigma_v: float = 0.02, sigma_w: float = 0.03):
    rows = {"native": [], "python": []}
    sims = {}
    for name in rows:
        log = rows[name]
        sims[name] = SimSide(_scenario(sigma_v, sigma_w), lambda topic, t, msg, log=log: log.append((topic, t, msg)),
                             codec=_native_codec())
    sims["python"]._sim_outgoing = sims["python"]._sim_rows = None  # the Python twin
    assert sims["native"]._sim_outgoing is not None and sims["native"]._sim_rows is not None
    answers = _native_codec()
    try:
        for k in range(steps):
            outs = {name: sim.outgoing(k) for name, sim in sims.items()}
            a, b = outs["native"], outs["python"]
            assert (a.step, a.t, a.pose) == (b.step, b.t, b.pose)
            # made as their dataclass __init__ makes them: the same class, the same attributes in order
            assert (type(a), type(a.pose), list(vars(a)), list(vars(a.pose))) == \
                (type(b), type(b.pose), list(vars(b)), list(vars(b.pose)))
            assert all(getattr(a.pose, f) is getattr(b.pose, f) or getattr(a.pose, f) == getattr(b.pose, f)
                       for f in vars(b.pose))
            assert _slots(a.sync) == _slots(b.sync), k
            assert _slots(a.feedback) == _slots(b.feedback), k
            for name, sim in sims.items():
                sim.incoming(k, _commands(answers, k))
                sim.advance(k)
    finally:
        for sim in sims.values():
            sim.close()
    return rows


def test_compiled_frames_and_rows_are_the_twins():
    rows = _step_both(600)
    assert len(rows["native"]) > 3 * 600  # plant state, reference, drive status a step, and the events
    assert repr(rows["native"]) == repr(rows["python"])  # every value to the bit (NaN too)
    kinds = {topic for topic, _, _ in rows["native"]}
    assert {"/plant/state", "/reference", "/drive/status", "/events"} <= kinds


@pytest.mark.parametrize("sigma_v,sigma_w", [(0.02, 0.0), (0.0, 0.05)])
def test_one_sided_noise(sigma_v, sigma_w):
    rows = _step_both(300, sigma_v, sigma_w)
    assert repr(rows["native"]) == repr(rows["python"])


@pytest.mark.parametrize("sigma_v,sigma_w", [(0.02, 0.03), (0.02, 0.0), (0.0, 0.05), (0.0, 0.0)])
def test_noise_blocks_are_numpys_stream_of_one_draw_a_step(sigma_v, sigma_w):
    sim = SimSide(_scenario(sigma_v, sigma_w), codec=_native_codec())
    rng = np.random.default_rng(11)
    try:
        n = 2 * NOISE_BLOCK + 17  # across two block boundaries
        got = [sim._noise() if sim._noisy else (0.0, 0.0) for _ in range(n)]
    finally:
        sim.close()
    want = [(rng.normal(0.0, sigma_v) if sigma_v > 0 else 0.0, rng.normal(0.0, sigma_w) if sigma_w > 0 else 0.0)
            for _ in range(n)]
    assert got == want
    assert all(type(x) is float for pair in got for x in pair)


def _fail_row(*args):
    raise AssertionError(f"a row written: {args}")


def test_a_writers_error_goes_up_from_the_c_rows():
    sim = SimSide(_scenario(), codec=_native_codec())
    try:
        def bad_row(*args):
            raise KeyError("the writer's own error")
        with pytest.raises(KeyError, match="the writer's own error"):
            sim._sim_rows(sim._plant_row, bad_row, sim._drive_row, sim._sample_xy, sim.drives.status.values,
                          sim.guard.count_values, sim._out, 0.0, 1.0, -1.0, 0.0, sim.tau_max, 1.0, 1.0, 1.0)
        with pytest.raises(ValueError, match="not enough values to unpack"):
            sim._sim_rows(sim._plant_row, sim._reference_row, sim._drive_row, lambda t: ((1.0, 2.0), 0.0),
                          sim.drives.status.values, sim.guard.count_values, sim._out, 0.0, 1.0, -1.0, 0.0,
                          sim.tau_max, 1.0, 1.0, 1.0)
    finally:
        sim.close()


def test_what_the_c_path_does_not_take_goes_to_the_twin():
    """A value not an exact float (a numpy scalar) gives None (the twin codes it); NaN is the
    same ValueError on both paths."""
    codec = _native_codec()
    sim = SimSide(_scenario(), codec=codec)
    try:
        o = sim._out
        # sim_rows: a torque not a float writes nothing (False) and the twin writes the rows
        assert sim._sim_rows(*(_fail_row,) * 4, sim.drives.status.values, sim.guard.count_values, o, 0.0, 0, 0.0,
                             0.0, sim.tau_max, 1.0, 1.0, 1.0) is False
        from hil import wire_native

        f = wire_native.module().sim_frames  # what sim_outgoing makes its frames with
        args = (sim._sync_layout, sim._feedback_layout, can.Message, 3, 0.03)
        tail = (0.0, 0.0, sim.d, sim.r, 16, False, False, False, False)
        assert f(*args, np.float64(0.2), 0.1, *tail) is None
        assert f(*args, 0.2, 0.1, *tail[:-1], 1) is None  # an int for a fault bit
        fb, sync = f(*args, 0.2, 0.1, *tail)
        assert _slots(sync) == _slots(codec.sync(3, 0.03))
        omega_L, omega_R = (0.2 - sim.d * 0.1) / sim.r, (0.2 + sim.d * 0.1) / sim.r
        assert _slots(fb) == _slots(codec.wheel_feedback(omega_L, omega_R, counter=3))
        with pytest.raises(ValueError) as c_err:
            f(*args, math.nan, 0.1, *tail)
        with pytest.raises(ValueError) as py_err:
            codec.wheel_feedback(math.nan, 0.1, counter=3)
        assert str(c_err.value) == str(py_err.value)
    finally:
        sim.close()
