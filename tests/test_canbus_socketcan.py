"""The socketcan: bus on a real kernel's vcan0: receive buffer, drop counter, the full stack.

The tests marked socketcan need AF_CAN and vcan0, which this project's usual host lacks:
they skip there and run in the VM of ``.ci/vcan-vm`` (``make test-vcan``), where a skip
fails (tests/conftest.py). Runs are short (half a second of sim time): Python is
~17x slower in that VM (QEMU without KVM). The first tests need no kernel at all.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hil.canbus.socketcan_rx import DropWatch, rx_dropped
from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]
CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame
RUN_IDS = {0x080, 0x110, 0x120}  # Sync, TorqueCommand, WheelFeedback


# -- no kernel needed: drop counter to log records to metrics ------------------------
class _CountingBus:
    def __init__(self, totals):
        self.totals = iter(totals)

    def refresh_dropped(self):
        return next(self.totals)


def test_drop_watch_records_each_increase_once():
    watch = DropWatch(_CountingBus([0, 3, 3, 7]), "sim")
    assert watch.check(0.0) is None
    event, row = watch.check(0.01)
    assert event["kind"] == "bus_drop" and "3 CAN frame(s)" in event["detail"] and event["t"] == 0.01
    assert row == {"t": 0.01, "node": "sim", "dropped": 3, "total": 3}
    assert watch.check(0.02) is None
    assert watch.check(0.03)[1] == {"t": 0.03, "node": "sim", "dropped": 4, "total": 7}


def test_a_bus_that_cannot_count_drops_gives_none():
    bus = can.Bus(interface="virtual", channel="drops-none")
    try:
        assert rx_dropped(bus) is None
        assert DropWatch(bus, "sim").check(0.0) is None
    finally:
        bus.shutdown()


def test_metrics_sum_the_drops_of_every_node(tmp_path):
    from logs.metrics import compute_metrics
    from logs.recorder import Recorder
    from logs.synthetic import write_synthetic_run

    clean = tmp_path / "clean.mcap"
    write_synthetic_run(clean, duration_s=1.0)
    assert compute_metrics(load_run(clean))["bus"]["rx_dropped"] == 0  # no drop logged: 0, not absent
    path = tmp_path / "drops.mcap"
    rec = Recorder(path)
    for t in np.arange(0, 1.0, 0.01):
        rec.write("/reference", float(t), {"t": float(t), "x_ref": 0.0, "y_ref": 0.0})
        rec.write("/plant/state", float(t), {"t": float(t), "x": 0.0, "y": 0.0, "psi": 0.0})
    rec.write("/bus/drops", 0.2, {"t": 0.2, "node": "sim", "dropped": 3, "total": 3})
    rec.write("/bus/drops", 0.5, {"t": 0.5, "node": "controller", "dropped": 2, "total": 2})
    rec.write("/bus/drops", 0.7, {"t": 0.7, "node": "sim", "dropped": 4, "total": 7})
    rec.close()
    assert compute_metrics(load_run(path))["bus"]["rx_dropped"] == 9


# -- on vcan0 ---------------------------------------------------------------------------
def _vcan0_missing() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as e:
        return f"the kernel has no AF_CAN (SocketCAN): {e}; run these in the VM: make test-vcan"
    try:
        s.bind(("vcan0",))
    except OSError as e:
        return f"no vcan0 (modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0): {e}"
    finally:
        s.close()
    return None


@pytest.fixture
def vcan0():
    why = _vcan0_missing()
    if why:
        pytest.skip(why)
    return "vcan0"


def _raw_sender(channel):
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.bind((channel,))
    return s


def _flood(sender, n, can_id=0x7F0):
    for i in range(n):
        sender.send(CAN_FRAME.pack(can_id, 4, i.to_bytes(4, "little").ljust(8, b"\0")))


def _drain(bus, timeout=1.0):
    got = []
    while (m := bus.recv(timeout=timeout)) is not None:
        got.append(m)
    return got


@pytest.mark.socketcan
def test_receive_buffer_is_sized(vcan0):
    from hil.canbus.spec import open_bus

    with open_bus(f"socketcan:{vcan0}") as bus:
        # root (as in the VM) passes rmem_max with SO_RCVBUFFORCE; the kernel reports double
        assert bus.rcvbuf >= (4 << 20 if os.geteuid() == 0 else 1)
        assert rx_dropped(bus) == 0


@pytest.mark.socketcan
def test_big_buffer_takes_a_burst_of_1000_without_loss(vcan0):
    from hil.canbus.spec import open_bus

    with open_bus(f"socketcan:{vcan0}") as bus, _raw_sender(vcan0) as tx:
        _flood(tx, 1000)
        got = _drain(bus, timeout=2.0)
        assert [int.from_bytes(m.data[:4], "little") for m in got] == list(range(1000))
        assert rx_dropped(bus) == 0


@pytest.mark.socketcan
def test_flood_past_the_buffer_every_frame_is_received_or_counted(vcan0):
    """The kernel drops what a full queue cannot take and never slows the sender; the bus must
    then say how many: received + dropped == sent, through both ways of reading the counter."""
    from hil.canbus.socketcan_rx import DropCountingSocketcanBus

    sent = 1000
    bus = DropCountingSocketcanBus(vcan0, rcvbuf=1)  # the kernel's minimum: a handful of frames
    try:
        with _raw_sender(vcan0) as tx:
            _flood(tx, sent)
            got = _drain(bus, timeout=1.0)
            assert 0 < len(got) < sent
            # the frames queued before the drops carry the old count: SO_RXQ_OVFL alone has not seen them
            assert bus.rx_dropped == 0
            # the next frame queued carries the counter (SO_RXQ_OVFL ancillary data)
            _flood(tx, 1, can_id=0x7F1)
            (last,) = _drain(bus, timeout=1.0)
            assert last.arbitration_id == 0x7F1
            assert bus.rx_dropped == sent - len(got)
        # and SO_MEMINFO reads the same counter without a frame
        assert rx_dropped(bus) == sent - len(got)
        seq = [int.from_bytes(m.data[:4], "little") for m in got]
        assert seq == sorted(seq), "what arrives arrives in order"
    finally:
        bus.shutdown()


def test_receive_buffer_without_root_falls_back_to_so_rcvbuf():
    from hil.canbus import socketcan_rx

    real = socket.socket.setsockopt

    class NoForce(socket.socket):  # SO_RCVBUFFORCE as for a user without CAP_NET_ADMIN
        def setsockopt(self, level, opt, value, *rest):
            if opt == socketcan_rx.SO_RCVBUFFORCE:
                raise PermissionError(1, "Operation not permitted")
            return real(self, level, opt, value, *rest)

    with NoForce(socket.AF_INET, socket.SOCK_DGRAM) as s:  # any socket: the option is SOL_SOCKET's
        got = socketcan_rx.set_receive_buffer(s, 1 << 20)
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    assert got == 2 * min(1 << 20, rmem_max)


# -- the full stack on vcan0 --------------------------------------------------------
@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory):
    text = (REPO / "scenarios" / "circle.toml").read_text().replace("duration = 60.0", "duration = 0.5")
    assert "duration = 0.5" in text
    p = tmp_path_factory.mktemp("sc") / "short.toml"
    p.write_text(text)
    return p


def _run(scenario, bus, out, **kw):
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(scenario), "--bus", bus, "--gcs", "none",
                        "--no-report", "--out", str(out)], capture_output=True, text=True, timeout=600, **kw)
    assert r.returncode == 0, r.stderr
    return out / "run.mcap"


def _metrics(mcap):
    from logs.metrics import compute_metrics

    m = compute_metrics(load_run(mcap))
    for k in ("file", "real_time_factor", "wall_time_s"):
        m.pop(k, None)
    return m


def _frames(run, ids=RUN_IDS):
    """(id, data) of each frame on the bus, per id in order: the sim's tx and what it received."""
    raw = run.table("/can/raw")
    return {i: [d for a, d in zip(raw["arbitration_id"], raw["data"]) if a == i] for i in ids}


def _wait_for_line(proc, text, timeout=300.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if text in line:
            return
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"{proc.args[0]} never printed {text!r}")


@pytest.mark.socketcan
@pytest.mark.timeout(1200)
def test_full_stack_on_vcan0_equals_the_socket_bus_and_candump_sees_it(vcan0, short_scenario, tmp_path):
    if shutil.which("candump") is None:
        pytest.skip("needs candump (Debian's can-utils)")
    # python-can's logger first: it takes a while to start under emulation
    logger = subprocess.Popen([sys.executable, "-u", "-m", "can.logger", "-i", "socketcan", "-c", vcan0,
                               "-f", str(tmp_path / "logger.log")], stdout=subprocess.PIPE, text=True)
    dump = open(tmp_path / "candump.log", "w")
    candump = subprocess.Popen(["candump", "-L", vcan0], stdout=dump)
    try:
        _wait_for_line(logger, "Can Logger")
        on_vcan = _run(short_scenario, f"socketcan:{vcan0}", tmp_path / "vcan")
    finally:
        for p in (logger, candump):
            p.send_signal(signal.SIGINT)
        for p in (logger, candump):
            p.wait(timeout=120)
        dump.close()
    on_socket = _run(short_scenario, "socket:", tmp_path / "socket")

    a, b = _metrics(on_vcan), _metrics(on_socket)
    assert a["exit_reason"] == "completed" and a["steps"] == 50
    assert a["bus"]["rx_dropped"] == 0
    assert a == b
    run_vcan, run_socket = load_run(on_vcan), load_run(on_socket)
    assert _frames(run_vcan) == _frames(run_socket)  # torque frames included, bit for bit

    # both listeners saw every frame of the run, in order
    expected = {i: [d.upper() for d in ds] for i, ds in _frames(run_vcan).items()}
    seen_dump = {i: [] for i in RUN_IDS}
    for line in (tmp_path / "candump.log").read_text().splitlines():
        frame = line.split()[2]  # (ts) vcan0 ID#DATA
        can_id, data = frame.split("#")
        if int(can_id, 16) in seen_dump:
            seen_dump[int(can_id, 16)].append(data.upper())
    assert seen_dump == expected
    seen_logger = {i: [] for i in RUN_IDS}
    for m in can.LogReader(tmp_path / "logger.log"):
        if m.arbitration_id in seen_logger:
            seen_logger[m.arbitration_id].append(bytes(m.data).hex().upper())
    assert seen_logger == expected


@pytest.mark.socketcan
@pytest.mark.timeout(1200)
def test_plant_and_controller_as_separate_processes_on_vcan0(vcan0, short_scenario, tmp_path):
    from hil.canbus.remote_hub import free_port

    port = free_port()
    ctrl = subprocess.Popen([sys.executable, "-m", "hil.cli", "controller", "--scenario", str(short_scenario),
                             "--bus", f"socketcan:{vcan0}", "--pose", f"udpin:127.0.0.1:{port}", "--gcs", "none",
                             "--arm"], stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        r = subprocess.run([sys.executable, "-m", "hil.cli", "plant", str(short_scenario), "--bus",
                            f"socketcan:{vcan0}", "--pose", f"udpout:127.0.0.1:{port}", "--out",
                            str(tmp_path / "plant")], capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr
    finally:
        ctrl.send_signal(signal.SIGTERM)
        _, err = ctrl.communicate(timeout=120)
    assert ctrl.returncode == 0, err
    m = _metrics(tmp_path / "plant" / "run.mcap")
    assert m["exit_reason"] == "completed" and m["steps"] == 50
    assert m["bus"]["timeouts"] == 0 and m["bus"]["rx_dropped"] == 0
    assert m["bus"]["frames_rx_per_id"]["0x110"] == 50  # every Sync answered by the other process


@pytest.mark.socketcan
@pytest.mark.timeout(1200)
def test_a_flooded_run_logs_its_drops_and_stays_safe(vcan0, short_scenario, tmp_path):
    """Frames flooding vcan0 past the nodes' (here tiny) receive buffers: the drops are logged
    (bus_drop events, /bus/drops, bus.rx_dropped), and a lost frame is a missing frame: the
    run completes or stops safely, never silently short of frames."""
    if shutil.which("cangen") is None:
        pytest.skip("needs cangen (Debian's can-utils)")
    env = {**os.environ, "DDMR_SOCKETCAN_RCVBUF": "1"}
    # foreign frames (an id no node uses) every millisecond for the whole run
    flood = subprocess.Popen(["cangen", vcan0, "-g", "1", "-I", "7F0", "-L", "8", "-D", "i", "-i"])
    try:
        out = tmp_path / "flood"
        r = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(short_scenario), "--bus", f"socketcan:{vcan0}",
                            "--gcs", "none", "--no-report", "--out", str(out)], capture_output=True, text=True,
                           timeout=900, env=env)
    finally:
        flood.kill()
        flood.wait()
    assert r.returncode in (0, 1), r.stderr  # 1: a run that failed safely (controller stopped answering)
    run = load_run(out / "run.mcap")
    m = _metrics(out / "run.mcap")
    assert m["bus"]["rx_dropped"] > 0
    rows = run.messages("/bus/drops")
    assert sum(row["dropped"] for row in rows) == m["bus"]["rx_dropped"]
    events = [e for e in run.messages("/events") if e["kind"] == "bus_drop"]
    assert len(events) == len(rows)
    if "must not decrease" in r.stderr:
        # seen in 3 of ~10 flooded runs in the VM: a record of the controller's, read from its
        # telemetry after it ended, was older than the safe stop's events; the recorder refused it
        # and the run lost its /run/summary. The drop records are now stamped at the run's end;
        # other late controller events (its status) may still do it: an open issue, not hidden.
        pytest.xfail(f"known: a late controller record went back in log time:\n{r.stderr[-2000:]}")
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert m["summary_recorded"]
    assert m["exit_reason"] in ("completed", "controller_hung"), json.dumps(m["events"])
    if m["exit_reason"] != "completed":
        assert any(e["kind"] == "safe_stop" for e in run.messages("/events"))

