"""Foreign nodes on the bus (issue 14, items 2-3): forged commands, a second plant.

A forger on the channel answers every Sync with the right step echo and a valid
CRC, before the controller does: CAN cannot refuse it, but the default bus tells
the true sender of each frame, and every bus shows a second, different command
for one step. The run must stop safely and say so, never report success.
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import tomllib
import uuid
from pathlib import Path

import can
import numpy as np

from hil.bus_guard import BusGuard
from hil.canbus.spec import open_bus
from hil.frames import SYNC_ID, FrameCodec
from hil.runner import run_scenario
from hil.scenario import parse_scenario
from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]
FORGED_TAU = 4.0


def scenario(duration, **run):
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"].update(duration=duration, **run)
    return parse_scenario(data, path="foreign.toml")


class Forger:
    """A node that answers each Sync with a valid TorqueCommand of its own, at once."""

    def __init__(self, bus_spec: str):
        self.bus = open_bus(bus_spec, node_name="controller")  # it may call itself what it likes
        self.codec = FrameCodec()
        self.stop = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanError:
                return
            if msg is not None and msg.arbitration_id == SYNC_ID:
                step = int(self.codec.decode(msg).signals["step"])
                self.bus.send(self.codec.torque_command(FORGED_TAU, FORGED_TAU, enable=True, step=step))
                self.sent += 1

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.bus.shutdown()


def test_forged_commands_stop_a_lockstep_run_and_are_logged_as_foreign(tmp_path):
    bus = f"socket:forge-{uuid.uuid4().hex[:8]}"
    forger = Forger(bus)
    try:
        r = run_scenario(scenario(3.0, bus=bus), out_dir=tmp_path / "run")
    finally:
        forger.close()
    assert forger.sent >= 1
    assert not r.ok and r.exit_reason == "foreign_sender"
    assert "TorqueCommand from controller (node" in r.error and f"pid {os.getpid()}" in r.error
    log = load_run(r.mcap_path)
    st = log.table("/plant/state")
    assert not np.isclose(st["tau_L"], FORGED_TAU).any()  # no forged command was ever applied
    ev = log.table("/events")
    kinds = list(ev["kind"])
    assert "fault" in kinds and "safe_stop" in kinds
    stop = kinds.index("safe_stop")
    t_stop = ev["t"][stop]
    assert (st["tau_L"][st["t"] > t_stop] == 0).all()  # zero torque at once
    raw = log.table("/can/raw")
    forged = raw["sender"] == "foreign"
    assert forged.any() and (raw["sender_pid"][forged] == os.getpid()).all()
    assert (raw["sender_pid"][raw["sender"] == "controller"] != os.getpid()).all()
    assert log.table("/run/summary")["exit_reason"][-1] == "foreign_sender"


def test_forged_commands_are_counted_and_dropped_in_real_time(tmp_path):
    bus = f"socket:forge-{uuid.uuid4().hex[:8]}"
    forger = Forger(bus)
    try:
        r = run_scenario(scenario(1.0, bus=bus, mode="realtime"), out_dir=tmp_path / "run")
    finally:
        forger.close()
    log = load_run(r.mcap_path)
    status = log.table("/drive/status")
    assert status["foreign_frames"][-1] >= 1
    assert not np.isclose(log.table("/plant/state")["tau_L"], FORGED_TAU).any()
    details = [d for k, d in zip(log.table("/events")["kind"], log.table("/events")["detail"]) if k == "fault"]
    assert any(d.startswith("foreign sender") for d in details)
    from logs.metrics import compute_metrics

    assert compute_metrics(log)["bus"]["foreign_frames"] == status["foreign_frames"][-1]


def test_a_second_different_command_for_one_step_is_a_fault_on_any_bus():
    # plain can.Message frames: a bus that cannot tell senders apart (socketcan, virtual, remote)
    codec = FrameCodec()
    guard = BusGuard(codec)
    real = codec.torque_command(0.5, 0.5, enable=True, step=7)
    forged = codec.torque_command(FORGED_TAU, FORGED_TAU, enable=True, step=7)
    assert guard.check(forged, 7) is None  # the first answer to step 7 (the forger was faster)
    assert guard.check(forged, 8) is None  # an identical copy: a duplicate, for the drives
    fault = guard.check(real, 8)
    assert fault is not None and fault.kind == "conflicting_command" and "step 7" in fault.detail
    assert guard.count_record()["conflicting_commands"] == 1
    sync = codec.sync(3, 0.03)
    guard.sent([sync])
    assert guard.check(can.Message(arbitration_id=SYNC_ID, data=sync.data, is_extended_id=False), 3) is None
    other = codec.sync(50, 0.5)
    assert guard.check(other, 3).kind == "foreign_sync"


def test_a_second_plant_on_a_channel_is_refused_at_start(tmp_path):
    bus = f"socket:twice-{uuid.uuid4().hex[:8]}"
    scen = tmp_path / "s.toml"
    # the first plant runs in real time, so it is surely still on the channel when the second starts
    # (a lockstep run of the 60 s circle ends in about two seconds)
    data = (REPO / "scenarios" / "circle.toml").read_text()
    assert 'mode = "lockstep"' in data
    scen.write_text(data.replace('mode = "lockstep"', 'mode = "realtime"'))
    cmd = [sys.executable, "-m", "hil.cli", "run", str(scen), "--bus", bus, "--gcs", "none", "--no-report"]
    first = subprocess.Popen([*cmd, "--out", str(tmp_path / "a")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        # the first is on the channel once its log has steps in it
        import time

        deadline = time.monotonic() + 60
        while not (tmp_path / "a" / "run.mcap").exists() or (tmp_path / "a" / "run.mcap").stat().st_size < 20000:
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.1)
        second = subprocess.run([*cmd, "--out", str(tmp_path / "b")], capture_output=True, text=True, timeout=60)
    finally:
        first.terminate()
        first.communicate(timeout=30)
    assert second.returncode == 2, second.stderr
    lines = [ln for ln in second.stderr.splitlines() if ln.startswith("ddmr-hil:")]
    assert len(lines) == 1 and "already has a 'sim' node (pid" in lines[0], second.stderr
    assert "Traceback" not in second.stderr
    if (tmp_path / "b" / "run.mcap").exists():  # a log, if any, says how it ended
        log = load_run(tmp_path / "b" / "run.mcap")
        assert not log.partial and log.has("/run/summary")


def test_a_foreign_sync_during_a_run_is_a_named_fault(tmp_path):
    bus = f"socket:sync-{uuid.uuid4().hex[:8]}"
    other = open_bus(bus, node_name="replayer")  # not claiming the sim role: a can.player, say
    codec = FrameCodec()
    stop = threading.Event()

    def inject():
        while not stop.is_set():
            msg = other.recv(0.05)
            if msg is not None and msg.arbitration_id == SYNC_ID and codec.decode(msg).signals["step"] == 20:
                other.send(codec.sync(3, 0.03))  # an old Sync, as from a capture played back
                return

    th = threading.Thread(target=inject, daemon=True)
    th.start()
    try:
        r = run_scenario(scenario(2.0, bus=bus), out_dir=tmp_path / "run")
    finally:
        stop.set()
        th.join(5)
        other.shutdown()
    assert not r.ok and r.exit_reason == "foreign_sync"
    assert "a Sync frame from replayer (node" in r.error and "another sim side" in r.error
    log = load_run(r.mcap_path)
    assert log.table("/run/summary")["foreign_syncs"][-1] == 1
    raw = log.table("/can/raw")
    assert ((raw["sender"] == "foreign") & (raw["arbitration_id"] == SYNC_ID)).sum() == 1


def test_on_a_bus_without_senders_a_forger_is_caught_by_its_second_command(tmp_path):
    from hil.canbus.remote_hub import remote_hub

    with remote_hub() as bus:
        forger = Forger(bus)
        try:
            r = run_scenario(scenario(3.0, bus=bus), out_dir=tmp_path / "run")
        finally:
            forger.close()
    assert not r.ok and r.exit_reason == "conflicting_command", r.error
    assert "a second, different TorqueCommand for step" in r.error
    log = load_run(r.mcap_path)
    st = log.table("/plant/state")
    forged = np.isclose(st["tau_L"], FORGED_TAU)
    # the forger wins each step until the controller's own answer to one of them arrives
    t_fault = [t for k, t in zip(log.table("/events")["kind"], log.table("/events")["t"]) if k == "fault"][0]
    assert not forged[st["t"] > t_fault].any() and t_fault < 1.0


def test_the_second_command_check_remembers_exactly_the_last_64_steps_also_out_of_order():
    """The guard forgets answered steps older than the newest step sent less 64 (once it holds
    more than 64); late answers of older steps, same or different, are checked against an
    independent model of that rule: the same faults at the same frames, the same steps held."""
    import random

    from hil.bus_guard import _KEEP_STEPS
    from hil.frames import answered_step

    codec = FrameCodec()
    rng = random.Random(3)
    guard = BusGuard(codec)
    held: dict[int, bytes] = {}  # the model
    conflicts = 0
    for k in range(3000):
        frames = [codec.torque_command(0.1, 0.0, enable=True, step=k % codec.step_modulo)]
        if rng.random() < 0.05:  # a late copy of an older step's answer, the same or a different one
            j = max(0, k - rng.randrange(1, 120))
            frames.append(codec.torque_command(0.1 if rng.random() < 0.5 else 0.3, 0.0, enable=True,
                                               step=j % codec.step_modulo))
        for m in frames:
            m.is_rx = True
            step = answered_step(k, int(codec.decode(m).signals["step"]), codec.step_modulo)
            want = None
            if step not in held:
                held[step] = bytes(m.data)
                if len(held) > _KEEP_STEPS:
                    held = {s: d for s, d in held.items() if s >= k - _KEEP_STEPS}
            elif held[step] != bytes(m.data):
                want = "conflicting_command"
            fault = guard.check(m, k)
            assert (fault.kind if fault else None) == want, (k, step)
            conflicts += want is not None
            assert sorted(guard._answers) == sorted(held), k
    assert conflicts > 10  # the late different answers were there to find
