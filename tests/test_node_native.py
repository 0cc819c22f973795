"""The controller node's compiled step (hil/node_native.c, StepCore.on_message) against its Python
twin (ControllerNode._on_message_py): the same frames, hostile ones among them (stale and bad
feedback, repeats, Syncs from the past, a new run, a clock wrap, lost poses, disarming), give
the same commands byte for byte, the same state lines, health and events."""
import math
import random
from pathlib import Path

import can
import orjson
import pytest

from hil import node_native
from hil.frames import FEEDBACK_ID, SYNC_ID, FrameCodec
from hil.mavlink.pose_link import PoseSample
from hil.node import ControllerNode, Pose, build_controller
from hil.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "circle.toml"


@pytest.fixture(scope="module")
def native():
    try:
        mod = node_native.module(build=True)
    except Exception as e:  # no compiler
        pytest.skip(f"hil._node_native not built: {e}")
    if mod is None:
        pytest.skip("DDMR_HIL_NATIVE=off: the Python twin only")
    return mod


def _node(sc, events, fallbacks=None):
    ctrl = build_controller(sc.controller_name, sc.controller_settings, sc.trajectory, sc.control_period)
    node = ControllerNode(ctrl, armed=True, stale_after=sc.drive_timeout, on_state_change=events.append)
    if fallbacks is None:
        node.on_message, node.state_values = node._on_message_py, node._state_values_py  # the twin alone
    else:  # count what the compiled side hands to the twin
        py = node._on_message_py

        def counted(msg, pose_for):
            fallbacks.append(msg.arbitration_id)
            return py(msg, pose_for)

        node._on_message_py = counted
        core = node._native_core()
        node.on_message, node.state_values = core.on_message, core.state_values
    return node


def _frames(seed: int, n: int):
    """(frame, pose or None) of n steps of a run, with hostile frames mixed in."""
    rnd = random.Random(seed)
    codec = FrameCodec()
    out = []
    t_us, step, x, y, psi = 0, 0, 0.0, 0.0, 0.0
    wrap_at = n // 2
    for i in range(n):
        if i == wrap_at:  # the 32-bit microsecond clock about to wrap
            t_us = (1 << 32) - 25_000
        if i == n // 3:  # a new run: step 0 again
            step, t_us = 0, 0
        t = t_us / 1e6
        x, y, psi = x + rnd.uniform(-0.01, 0.02), y + rnd.uniform(-0.01, 0.02), psi + rnd.uniform(-0.05, 0.05)
        pose = PoseSample(t, x, y, psi, rnd.uniform(0, 1), rnd.uniform(-1, 1))
        r = rnd.random()
        if r < 0.05:
            pose = None  # lost
        elif r < 0.08:
            pose = Pose(t, x, y, psi)  # the other pose type the node takes
        if 40 <= i % 97 <= 48:
            pose = None  # long enough to go stale
        fb = codec.wheel_feedback(rnd.uniform(-20, 20), rnd.uniform(-20, 20), counter=step)
        r = rnd.random()
        if r < 0.04:
            fb = codec.wheel_feedback(1.0, 2.0, counter=step + 3)  # stale counter
        elif r < 0.08:
            data = bytearray(fb.data)
            data[2] ^= 0x10  # bad CRC
            fb = can.Message(arbitration_id=FEEDBACK_ID, data=data, is_extended_id=False)
        if rnd.random() > 0.03:  # else no feedback this step
            out.append((fb, None))
        r = rnd.random()
        if r < 0.02:
            out.append((can.Message(arbitration_id=FEEDBACK_ID, data=fb.data, is_extended_id=True), None))
        elif r < 0.04:
            out.append((can.Message(arbitration_id=SYNC_ID, data=bytes(5), is_extended_id=False), None))
        elif r < 0.06:
            out.append((can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False), None))
        sync = codec.sync(step, t_us / 1e6)
        out.append((sync, pose))
        r = rnd.random()
        if r < 0.03:
            out.append((sync, pose))  # the same Sync again
        elif r < 0.05 and step > 3:
            out.append((codec.sync(step - 2, (t_us - 20_000) / 1e6), pose))  # one from the past
        elif r < 0.06 and t_us > 600_000:
            out.append((codec.sync(step + 1, t_us / 1e6 - 0.5), pose))  # a later step at an earlier time
        step += 1
        t_us = (t_us + 10_000) % (1 << 32)
    return out


def _line(node) -> bytes:
    fields, values = node.state_values()
    return orjson.dumps([node.t, *values]) + orjson.dumps(fields)


def _run(node, frames, disarm_at: int):
    got = []
    for i, (msg, pose) in enumerate(frames):
        if i == disarm_at:
            node.armed = False
        if i == 2 * disarm_at:
            node.armed = True
        cmd = node.on_message(msg, lambda t, p=pose: p)
        h = node.health
        got.append((None if cmd is None else (cmd.arbitration_id, bytes(cmd.data), cmd.is_extended_id),
                    _line(node) if cmd is not None else None,
                    (h.feedback_age, h.pose_age, h.stale, h.bad_feedback, h.backwards_syncs),
                    (node.t, node._last_us, node._last_step, node._wraps, node._last_fb, node._last_pose)))
    return got


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_compiled_step_is_the_python_one(native, seed):
    sc = load_scenario(SCENARIO)
    frames = _frames(seed, 700)
    ev_py, ev_c, fallbacks = [], [], []
    py, c = _node(sc, ev_py), _node(sc, ev_c, fallbacks)
    assert py.on_message == py._on_message_py and type(c.on_message).__name__ == "builtin_function_or_method"
    assert type(c.state_values).__name__ == "builtin_function_or_method"
    assert _line(py) == _line(c)  # before any step: the controller's initial state
    a, b = _run(py, frames, 250), _run(c, frames, 250)
    for i, (x, y) in enumerate(zip(a, b)):
        assert x == y, f"frame {i}: {frames[i][0]}"
    assert ev_py == ev_c and any("stale" in e for e in ev_py) and any("older" in e for e in ev_py)
    answered = sum(1 for x in a if x[0] is not None)
    syncs = sum(1 for m, _ in frames if m.arbitration_id == SYNC_ID)
    assert answered > 600 and py.health.bad_feedback > 10 and py.health.backwards_syncs > 5
    # the compiled side answered most Syncs itself
    assert fallbacks.count(SYNC_ID) < 0.15 * syncs


def test_the_python_twin_runs_without_the_compiled_step(monkeypatch):
    monkeypatch.setattr(node_native, "module", lambda **_: None)
    sc = load_scenario(SCENARIO)
    node = _node(sc, [])
    assert node.on_message == node._on_message_py
    frames = _frames(4, 50)
    cmds = [node.on_message(m, lambda t, p=p: p) for m, p in frames]
    assert sum(c is not None for c in cmds) >= 45
    assert all(math.isfinite(node.health.feedback_age) for _ in [0])
