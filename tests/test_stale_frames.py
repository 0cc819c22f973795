"""Stale frames and clocks (issue 14, items 4-6): no old command passes for a fresh one.

TorqueCommand echoes 12 bits of the step of the Sync it answers (hil/ddmr.dbc),
so the drives know a command's true age even after delays a 4-bit counter
aliased (8 steps and more).
"""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from hil.runner import run_scenario
from hil.scenario import parse_scenario
from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]


def scenario(duration, faults=None, **sections):
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = duration
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    if faults:
        data["faults"] = faults
    return parse_scenario(data, path="stale.toml")


def test_commands_delayed_ten_steps_are_stale_and_never_applied(tmp_path):
    # 10 steps = 100 ms, twice the drive timeout: every delayed command is too old to apply
    sc = scenario(2.0, {"frames": [{"frames": ["TorqueCommand"], "delay_steps": 10, "start": 0.5, "stop": 1.5}]},
                  drives={"timeout": 0.05})
    r = run_scenario(sc, out_dir=tmp_path / "run")
    assert r.ok, r.error
    log = load_run(r.mcap_path)
    st, status = log.table("/plant/state"), log.table("/drive/status")
    t = st["t"]
    during = (t >= 0.6 - 1e-9) & (t < 1.5 - 1e-9)  # the delayed frames arrive from 0.6 s on
    accepted = status["accepted"]
    assert accepted[during][-1] == accepted[during][0]  # not one of them accepted
    assert status["stale_frames"][-1] >= 89
    zero = during & (t > 0.5 + 0.05 + 1e-9)
    assert (st["tau_L"][zero] == 0).all() and (st["tau_R"][zero] == 0).all()
    assert status["timeout"][zero].all()
    after = t > 1.7
    assert (st["tau_L"][after] != 0).all()  # fresh commands are taken again once the delay ends


# ---- item 5: an older Sync is not a clock wrap -------------------------------------
from hil.frames import FrameCodec  # noqa: E402
from hil.node import ControllerNode, Pose, build_controller  # noqa: E402

codec = FrameCodec()


def _node():
    sc = scenario(1.0)
    ctrl = build_controller(sc.controller_name, sc.controller_settings, sc.trajectory, sc.control_period)
    return ControllerNode(ctrl, armed=True, stale_after=0.05)


def _sync(k, us):
    return codec.decode(codec.sync(k, 0.0)) if us is None else codec.decode(
        __import__("can").Message(arbitration_id=0x080, is_extended_id=False,
                                  data=k.to_bytes(4, "little") + (us % (1 << 32)).to_bytes(4, "little")))


def _fb(k):
    return codec.decode(codec.wheel_feedback(0.0, 0.0, counter=k))


def test_an_older_sync_is_ignored_and_counted_not_taken_as_a_clock_wrap():
    n = _node()
    pose = lambda t: Pose(t, 2.2, -0.2, 1.5707963)  # noqa: E731
    for k in range(0, 101):
        n.on_frame(_fb(k), pose)
        assert n.on_frame(_sync(k, k * 10_000), pose) is not None
    assert n.t == 1.0
    # a capture played onto the live bus: Syncs of steps 5..9 again
    for k in range(5, 10):
        assert n.on_frame(_sync(k, k * 10_000), pose) is None
    assert n.t == 1.0 and n.health.backwards_syncs == 5  # the clock did not jump 4295 s
    n.on_frame(_fb(101), pose)
    cmd = n.on_frame(_sync(101, 1_010_000), pose)
    assert cmd is not None and n.t == 1.01 and codec.decode(cmd).signals["enable"] == 1


def test_a_later_sync_with_an_earlier_time_wraps_only_if_the_steps_agree():
    n = _node()
    pose = lambda t: Pose(t, 2.2, -0.2, 1.5707963)  # noqa: E731
    k0 = (1 << 32) // 10_000  # the 32-bit microsecond clock wraps between steps k0 and k0 + 1
    n.on_frame(_sync(0, 0), pose)
    assert n.on_frame(_sync(k0, k0 * 10_000), pose) is not None
    assert n.on_frame(_sync(k0 + 1, (k0 + 1) * 10_000), pose) is not None
    assert n.t == (k0 + 1) * 10_000 / 1e6  # a true wrap: one step, one period later
    # a later step number but a time from long ago: no wrap, a Sync from the past
    assert n.on_frame(_sync(k0 + 2, 1_000), pose) is None  # before step k0 + 1, not 71 min on
    assert n.t == (k0 + 1) * 10_000 / 1e6 and n.health.backwards_syncs == 1


def test_a_repeated_sync_gets_the_same_answer_without_a_second_step():
    n = _node()
    pose = lambda t: Pose(t, 2.2, -0.2, 1.5707963)  # noqa: E731
    for k in range(3):
        n.on_frame(_fb(k), pose)
        first = n.on_frame(_sync(k, k * 10_000), pose)
    again = n.on_frame(_sync(2, 20_000), pose)
    assert bytes(again.data) == bytes(first.data) and n.health.backwards_syncs == 0


def test_step_0_sent_again_gets_the_first_answer_even_after_arming():
    # a plant resends step 0 until a controller answers; a ground station armed the controller
    # between the two copies: a new answer would be a second, different command for step 0
    n = _node()
    n.armed = False
    pose = lambda t: Pose(t, 2.2, -0.2, 1.5707963)  # noqa: E731
    n.on_frame(_fb(0), pose)
    first = n.on_frame(_sync(0, 0), pose)
    n.armed = True
    again = n.on_frame(_sync(0, 0), pose)
    assert bytes(again.data) == bytes(first.data)
    for k in (1, 2):  # the run goes on; a later step 0 is a new run, answered afresh (and armed)
        n.on_frame(_fb(k), pose)
        n.on_frame(_sync(k, k * 10_000), pose)
    n.on_frame(_fb(0), pose)
    fresh = codec.decode(n.on_frame(_sync(0, 0), pose))
    assert fresh.signals["enable"] == 1 and codec.decode(first).signals["enable"] == 0


# ---- item 4: after a stall the controller answers only the newest Sync ----------------
def test_a_stalled_controller_answers_only_the_newest_sync_and_reports_the_stall(tmp_path):
    import json
    import os
    import select
    import signal
    import subprocess
    import sys
    import time
    import uuid

    from hil.canbus.spec import open_bus
    from hil.frames import TORQUE_ID
    from hil.mavlink import PoseSender

    sc_path = tmp_path / "rt.toml"
    sc_path.write_text((REPO / "scenarios" / "circle.toml").read_text().replace('mode = "lockstep"', 'mode = "realtime"'))
    bus_spec = f"socket:stall-{uuid.uuid4().hex[:8]}"
    sim = open_bus(bus_spec, node_name="sim")
    r, w = os.pipe()
    proc = subprocess.Popen([sys.executable, "-m", "hil.controller_process", "--scenario", str(sc_path), "--bus",
                             bus_spec, "--pose", "udpin:127.0.0.1:0", "--gcs", "none", "--arm",
                             "--telemetry-fd", str(w)], pass_fds=(w,), stdin=subprocess.DEVNULL)
    os.close(w)
    buf = b""

    def records(timeout, first=False):
        nonlocal buf
        deadline = time.monotonic() + timeout
        out = []
        while time.monotonic() < deadline and not (first and out):
            ready, _, _ = select.select([r], [], [], 0.05)
            if ready:
                chunk = os.read(r, 1 << 16)
                if not chunk:
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                # object lines; a compact /controller/state line ("[t, *values]") is not looked at here
                out += [json.loads(ln) for ln in lines if ln.startswith(b"{")]
        return out

    try:
        ready = records(30, first=True)
        assert ready and ready[0]["topic"] == "/ready"
        pose = PoseSender(ready[0]["msg"]["pose_url"].replace("udpin:", "udpout:"))
        # joined after the controller: the broker hands each frame to the controller first,
        # so once the witness has a frame, it is in the controller's socket too
        witness = open_bus(bus_spec)
        codec = FrameCodec()

        def step(k):
            t = k / 100
            pose.send(t, 2.2, -0.2, 1.5707963, 0.0, 0.0)
            sim.send_many([codec.wheel_feedback(0.0, 0.0, counter=k), codec.sync(k, t)])

        step(0)
        deadline = time.monotonic() + 10
        while (m := sim.recv(0.5)) is None or m.arbitration_id != TORQUE_ID:
            assert time.monotonic() < deadline
        os.kill(proc.pid, signal.SIGSTOP)
        while Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "T":
            time.sleep(0.01)
        for k in range(1, 51):  # 0.5 s of steps while it is stopped
            step(k)
        seen = []
        while (m := witness.recv(5)) is not None:
            if m.arbitration_id == 0x080 and (seen := [*seen, int(codec.decode(m).signals["step"])])[-1] == 50:
                break
        assert seen and seen[-1] == 50
        witness.shutdown()
        os.kill(proc.pid, signal.SIGCONT)
        answers = []
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            m = sim.recv(0.2)
            if m is not None and m.arbitration_id == TORQUE_ID:
                answers.append(int(codec.decode(m).signals["step"]))
        assert answers == [50]  # the backlog's 49 answers would all be stale: never sent
        tele = records(1.0)
        stalls = [x for x in tele if x["topic"] == "/events" and x["msg"]["kind"] == "stall"]
        assert len(stalls) == 1 and "answered only the newest, step 50" in stalls[0]["msg"]["detail"]
        pose.close()
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.terminate()
        proc.wait(10)
        os.close(r)
        sim.shutdown()


# ---- item 6: lockstep steps with the step's own pose, however late it comes -----------
class _DelayingProxy:
    """Holds each UDP datagram for `delay` seconds of wall time, then forwards it."""

    def __init__(self, dst_port: int, delay: float):
        import socket
        import threading

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.dst, self.delay = ("127.0.0.1", dst_port), delay
        self.stop = threading.Event()
        self.forwarded = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        import heapq
        import socket
        import time

        held = []
        while not self.stop.is_set():
            now = time.monotonic()
            while held and held[0][0] <= now:
                _, _, data = heapq.heappop(held)
                self.sock.sendto(data, self.dst)
                self.forwarded += 1
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            heapq.heappush(held, (time.monotonic() + self.delay, self.forwarded + len(held), data))

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def test_lockstep_with_the_pose_link_delayed_80_ms_is_bit_identical(tmp_path):
    import subprocess
    import sys
    import uuid

    from hil.canbus.remote_hub import free_port

    bus = f"socket:late-{uuid.uuid4().hex[:8]}"
    sc = scenario(0.3, run={"bus": bus})
    sc_path = tmp_path / "late.toml"
    sc_path.write_text(sc.text)
    ref = run_scenario(sc, out_dir=tmp_path / "ref", in_process=True)
    assert ref.ok, ref.error
    pose_port = free_port()
    ctl = subprocess.Popen([sys.executable, "-m", "hil.cli", "controller", "--scenario", str(sc_path), "--bus", bus,
                            "--pose", f"udpin:127.0.0.1:{pose_port}", "--gcs", "none", "--arm"],
                           stdin=subprocess.DEVNULL)
    proxy = _DelayingProxy(pose_port, 0.08)  # > the 50 ms the controller used to wait
    try:
        late = run_scenario(sc, out_dir=tmp_path / "late", external_pose_url=f"udpout:127.0.0.1:{proxy.port}")
    finally:
        proxy.close()
        ctl.terminate()
        ctl.wait(10)
    assert late.ok, late.error
    assert proxy.forwarded >= 30
    a, b = load_run(ref.mcap_path).table("/plant/state"), load_run(late.mcap_path).table("/plant/state")
    for name in ("x", "y", "psi", "v", "w", "tau_L", "tau_R"):
        assert np.array_equal(a[name], b[name]), name


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:  # gone meanwhile
        return b""


def test_a_real_time_run_with_a_stall_does_not_end_as_plain_completed(tmp_path):
    import os
    import signal
    import threading
    import time

    sc = scenario(3.0, run={"mode": "realtime"})
    stopped = threading.Event()

    def stall():  # SIGSTOP the controller process for 0.5 s (50 steps), once it is answering
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            kids = [int(c) for task in os.listdir("/proc/self/task")
                    for c in open(f"/proc/self/task/{task}/children").read().split()]
            # the controller process, not the bus broker (also a child of this process)
            kids = [k for k in kids if b"controller" in _cmdline(k)]
            mcap = tmp_path / "rt" / "run.mcap"
            if kids and mcap.exists() and mcap.stat().st_size > 50_000:
                os.kill(kids[0], signal.SIGSTOP)
                time.sleep(0.5)
                os.kill(kids[0], signal.SIGCONT)
                stopped.set()
                return
            time.sleep(0.02)

    th = threading.Thread(target=stall, daemon=True)
    th.start()
    r = run_scenario(sc, out_dir=tmp_path / "rt")
    th.join(10)
    assert stopped.is_set()
    assert r.ok, r.error
    assert r.exit_reason == "completed_with_faults"
    log = load_run(r.mcap_path)
    ev = log.table("/events")
    assert "stall" in list(ev["kind"])
    assert log.table("/run/summary")["stalls"][-1] >= 1
    status = log.table("/drive/status")
    assert status["timeouts"][-1] >= 1  # the drives zeroed the torque meanwhile
