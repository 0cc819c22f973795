"""The hostile-bus checks of issue 14 on the mesh: bus, through the runner (as tests/test_foreign_nodes.py
does on socket:): a forger answering every Sync is caught by its kernel pid and the run stops safely; a
second plant on a channel is refused at start; a foreign Sync is a named fault.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid

import numpy as np

from test_foreign_nodes import FORGED_TAU, REPO, Forger, scenario

from hil.runner import run_scenario
from logs.reader import load_run


def test_forged_commands_stop_a_lockstep_run_on_the_mesh_bus(tmp_path):
    bus = f"mesh:forge-{uuid.uuid4().hex[:8]}"
    forger = Forger(bus)
    try:
        r = run_scenario(scenario(3.0, bus=bus), out_dir=tmp_path / "run")
    finally:
        forger.close()
    assert forger.sent >= 1
    assert not r.ok and r.exit_reason == "foreign_sender", r.error
    assert "TorqueCommand from controller (node" in r.error and f"pid {os.getpid()}" in r.error
    log = load_run(r.mcap_path)
    assert not np.isclose(log.table("/plant/state")["tau_L"], FORGED_TAU).any()  # never applied
    raw = log.table("/can/raw")
    forged = raw["sender"] == "foreign"
    assert forged.any() and (raw["sender_pid"][forged] == os.getpid()).all()
    assert (raw["sender_pid"][raw["sender"] == "controller"] != os.getpid()).all()


def test_a_second_plant_on_a_mesh_channel_is_refused_at_start(tmp_path):
    bus = f"mesh:twice-{uuid.uuid4().hex[:8]}"
    scen = tmp_path / "s.toml"
    # in real time, so the first is still on the channel when the second starts (lockstep ends in seconds)
    scen.write_text((REPO / "scenarios" / "circle.toml").read_text().replace('mode = "lockstep"', 'mode = "realtime"'))
    cmd = [sys.executable, "-m", "hil.cli", "run", str(scen), "--bus", bus, "--gcs", "none", "--no-report"]
    first = subprocess.Popen([*cmd, "--out", str(tmp_path / "a")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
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


def test_a_run_on_the_mesh_bus_records_the_kernel_pids_of_both_sides(tmp_path):
    bus = f"mesh:ok-{uuid.uuid4().hex[:8]}"
    r = run_scenario(scenario(2.0, bus=bus), out_dir=tmp_path / "run")
    assert r.ok, r.error
    raw = load_run(r.mcap_path).table("/can/raw")
    ctl = raw["sender"] == "controller"
    assert ctl.any() and len(set(raw["sender_pid"][ctl])) == 1 and raw["sender_pid"][ctl][0] != os.getpid()
    assert not (raw["sender"] == "foreign").any()
