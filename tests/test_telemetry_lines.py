"""The controller process's telemetry lines, as the runner reads them back.

/controller/state goes as a compact ``[t, *values]`` line while its fields stay those of
the last object line; the runner must record from it exactly the record the object line
stands for (every field, int kept int, NaN kept NaN), and an object line again after the
fields change. Written through the real Telemetry into a real pipe, read by the real
ProcessTransport.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import orjson

from hil.controller_process import Telemetry
from hil.runner import ProcessTransport
from hil.scenario import load_scenario
from hil.sim import dict_rows
from logs.topics import CONTROLLER_STATE, EVENTS

REPO = Path(__file__).resolve().parents[1]


def _same(a, b) -> bool:
    """Equal, NaN equal to NaN, and of the same type (an int stays an int)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def test_compact_state_lines_record_what_the_object_lines_stand_for():
    sc = load_scenario(REPO / "scenarios" / "circle.toml")
    states = [{"t": 0.01 * k, "ex": 0.1 * k + 1e-17, "s_v": -3.25, "tau_L": math.nan if k == 2 else 1.5,
               "armed": 1, "stale": k % 2} for k in range(4)]
    states.append({"t": 0.04, "ex": 1.0, "armed": 0, "stale": 0})  # other fields (a plugin's): an object line
    states.append({"t": 0.05, "ex": math.inf, "armed": 1, "stale": 0})
    r, w = os.pipe()
    tele = Telemetry(w)
    tele.emit(EVENTS, 0.0, {"t": 0.0, "kind": "controller", "detail": "armed"})
    for s in states:
        tele.emit_state(s["t"], s)
    tele.flush()
    raw = os.read(r, 1 << 16)
    lines = raw.split(b"\n")[:-1]
    assert [ln[:1] for ln in lines] == [b"{", b"{", b"[", b"[", b"[", b"{", b"["]
    assert orjson.loads(lines[2]) == [0.01, *states[1].values()]  # no field names in the compact line

    got: list[tuple[str, float, dict]] = []
    tr = ProcessTransport(sc, lambda *a: got.append(a), bus="virtual:x", gcs=None, scenario_path=None,
                          record_late=lambda *a: got.append(a))
    tr.late_rows = dict_rows(lambda *a: got.append(a))
    os.set_blocking(r, False)  # as ProcessTransport.launch leaves its pipe
    tr._tele_fd, tr._buf = r, raw
    tr._drain_telemetry(0.05, states=len(states))
    os.close(r)
    tele.close()
    assert [(topic, t) for topic, t, _ in got] == [(EVENTS, 0.0)] + [(CONTROLLER_STATE, s["t"]) for s in states]
    for (_, _, msg), want in zip(got[1:], states):
        # inf goes as orjson's null, like NaN: it comes back NaN, as the object line always had it
        want = {k: math.nan if isinstance(v, float) and math.isinf(v) else v for k, v in want.items()}
        assert list(msg) == list(want)
        assert all(_same(msg[k], want[k]) for k in want), (msg, want)


def test_state_values_write_the_bytes_state_record_writes():
    """The controller process writes ControllerNode.state_values() (no dict a step): the same
    lines, byte for byte, as emit_state of state_record(), through steps with and without inputs."""
    from hil.frames import FrameCodec
    from hil.node import ControllerNode, Pose, build_controller

    sc = load_scenario(REPO / "scenarios" / "circle.toml")
    codec = FrameCodec()

    def node():
        ctrl = build_controller(sc.controller_name, sc.controller_settings, sc.trajectory, sc.control_period)
        return ControllerNode(ctrl, armed=True, stale_after=sc.drive_timeout)

    a, b = node(), node()
    pipes = [os.pipe(), os.pipe()]
    ta, tb = Telemetry(pipes[0][1]), Telemetry(pipes[1][1])
    for k in range(12):
        t = 0.01 * k
        fb = codec.decode(codec.wheel_feedback(1.0 + 0.1 * k, 1.2, counter=k))
        sync = codec.decode(codec.sync(k, t))
        pose = None if k in (0, 5) else Pose(t, 0.1 * k, -0.05 * k, 0.3, 0.2, 0.01)
        for n in (a, b):
            if k != 3:  # a step without feedback
                n.on_frame(fb, lambda _t: pose)
            n.on_frame(sync, lambda _t: pose)
        if k == 7:
            a.armed = b.armed = False
        fields, values = b.state_values()
        assert dict(zip(fields, values)) == a.state_record()
        ta.emit_state(t, a.state_record())
        tb.emit_state_values(t, fields, values)
    ta.flush()
    tb.flush()
    got = [os.read(r, 1 << 16) for r, _ in pipes]
    ta.close()
    tb.close()
    for r, _ in pipes:
        os.close(r)
    lines = got[0].split(b"\n")[:-1]
    assert got[0] == got[1] and [ln[:1] for ln in lines] == [b"{"] + [b"["] * 11


def test_a_step_drain_records_each_step_whole_and_in_order():
    """Lockstep drains once a step (states=1): a step whose pipe holds its state line alone
    (taken in one read) and steps with events before it (line by line) record the same
    records, in the order they were written; nothing of a later step is taken early."""
    sc = load_scenario(REPO / "scenarios" / "circle.toml")
    r, w = os.pipe()
    tele = Telemetry(w)
    got: list[tuple[str, float, dict]] = []
    tr = ProcessTransport(sc, lambda *a: got.append(a), bus="virtual:x", gcs=None, scenario_path=None,
                          record_late=lambda *a: got.append(a))
    tr.late_rows = dict_rows(lambda *a: got.append(a))
    os.set_blocking(r, False)  # as ProcessTransport.launch leaves its pipe
    tr._tele_fd, tr._buf = r, b""
    want: list[tuple[str, float, dict]] = []
    for k in range(8):
        t = 0.01 * k
        if k in (0, 3, 4):  # events before the step's state: more than the state line in the pipe
            ev = {"t": t, "kind": "controller", "detail": f"step {k}"}
            tele.emit(EVENTS, t, ev)
            want.append((EVENTS, t, ev))
        state = {"t": t, "ex": 0.5 * k, "tau_L": math.nan if k == 5 else -1.25, "armed": 1, "stale": k % 2}
        tele.emit_state(t, state)
        want.append((CONTROLLER_STATE, t, state))
        tele.flush()
        tr._drain_telemetry(t, states=1)
        assert len(got) == len(want), k  # the step's records, no more
    os.close(r)
    tele.close()
    assert [(topic, t) for topic, t, _ in got] == [(topic, t) for topic, t, _ in want]
    for (_, _, msg), (_, _, m) in zip(got, want):
        assert list(msg) == list(m) and all(_same(msg[f], m[f]) for f in m), (msg, m)
