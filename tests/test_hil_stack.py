"""The HIL stack end to end: controller in its own process on a real bus, MAVLink, MCAP.

The central property: a scenario run with the controller as a separate
process gives bit for bit the torques and states of the same scenario with
the controller called in-process, and the same frames on every bus.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.runner import run_scenario
from hil.scenario import parse_scenario
from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]
CIRCLE = REPO / "scenarios" / "circle.toml"


def circle(duration: float, **run) -> "Scenario":  # noqa: F821
    import tomllib

    data = tomllib.loads(CIRCLE.read_text())
    data["run"].update(duration=duration, **run)
    return parse_scenario(data, path=str(CIRCLE))


def columns(run, topic, skip=("wall_time", "log_time")):
    return {k: v for k, v in run.table(topic).items() if k not in skip}


def assert_tables_equal(a, b, topic):
    ta, tb = columns(a, topic), columns(b, topic)
    assert set(ta) == set(tb), topic
    for k in ta:
        assert len(ta[k]) == len(tb[k]), (topic, k)
        if ta[k].dtype == object:
            assert list(ta[k]) == list(tb[k]), (topic, k)
        else:
            assert np.array_equal(ta[k], tb[k], equal_nan=True), (topic, k, np.nonzero(ta[k] != tb[k])[0][:5])


@pytest.fixture(scope="module")
def process_and_inprocess(tmp_path_factory):
    sc = circle(8.0)
    out = tmp_path_factory.mktemp("stack")
    rp = run_scenario(sc, out_dir=out / "process")
    ri = run_scenario(sc, out_dir=out / "inproc", in_process=True)
    assert rp.ok, rp.error
    assert ri.ok, ri.error
    return rp, ri


def test_separate_process_equals_in_process_bit_for_bit(process_and_inprocess):
    rp, ri = process_and_inprocess
    a, b = load_run(rp.mcap_path), load_run(ri.mcap_path)
    assert rp.steps == ri.steps == 800
    for topic in ("/plant/state", "/controller/state", "/drive/status", "/can/TorqueCommand"):
        assert_tables_equal(a, b, topic)
    raw_a, raw_b = a.table("/can/raw"), b.table("/can/raw")
    assert list(raw_a["data"]) == list(raw_b["data"])
    assert list(raw_a["arbitration_id"]) == list(raw_b["arbitration_id"])


def test_the_run_tracks_and_the_log_holds_every_exchange(process_and_inprocess):
    rp, _ = process_and_inprocess
    run = load_run(rp.mcap_path)
    st = run.table("/plant/state")
    ref = run.table("/reference")
    err = np.hypot(st["x"] - ref["x_ref"], st["y"] - ref["y_ref"])
    assert err[0] == pytest.approx(np.hypot(0.2, 0.2 + 0.0), abs=0.05)  # starts off the circle
    assert err[-100:].max() < 0.02  # converged within 8 s
    # every step: one Sync and one WheelFeedback out, one TorqueCommand back, each raw and decoded
    c = run.counts()
    assert c["/can/raw"] == 3 * 800 and c["/can/Sync"] == c["/can/WheelFeedback"] == c["/can/TorqueCommand"] == 800
    raw = run.table("/can/raw")
    assert (raw["direction"] == "rx").sum() == 800 and (raw["sender"] == "controller").sum() == 800
    # the torque applied equals the commanded torque decoded from the frame (drives enabled)
    tc = run.table("/can/TorqueCommand")
    assert tc["enable"].all() and tc["crc_ok"].all()
    np.testing.assert_array_equal(st["tau_L"], np.clip(tc["tau_L"], -5, 5))
    # the controller's view of the state came over the process boundary
    cs = run.table("/controller/state")
    np.testing.assert_array_equal(cs["t"], st["t"])
    assert run.metadata["run"]["controller"] == "fo-sta-ac"
    assert run.metadata["run"]["dbc_sha256"] and run.metadata["run"]["fmu_sha256"]
    assert b"[trajectory]" in run.attachments["scenario.toml"]


def test_remote_bus_gives_the_same_frames(tmp_path, process_and_inprocess):
    from hil.canbus.remote_hub import remote_hub

    rp, _ = process_and_inprocess
    sc = circle(8.0)
    with remote_hub() as spec:
        rr = run_scenario(sc.with_overrides(bus=spec), out_dir=tmp_path / "remote")
    assert rr.ok, rr.error
    a, b = load_run(rp.mcap_path), load_run(rr.mcap_path)
    assert list(a.table("/can/raw")["data"]) == list(b.table("/can/raw")["data"])
    assert_tables_equal(a, b, "/plant/state")
    assert b.metadata["run"]["bus"] == spec


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _controller_child(pid: int, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for c in _children(pid):
            try:
                if b"hil.controller_process" in Path(f"/proc/{c}/cmdline").read_bytes():
                    return c
            except OSError:
                pass
        time.sleep(0.05)
    raise AssertionError("no controller process appeared")


def test_a_killed_controller_fails_the_run_clearly_and_the_log_survives(tmp_path):
    out = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", str(CIRCLE), "--duration", "600", "--out", str(out),
                          "--no-report"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ctrl = _controller_child(p.pid)
    mcap = out / "run.mcap"
    deadline = time.monotonic() + 60
    while (not mcap.exists() or mcap.stat().st_size < 200_000) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(ctrl, signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 1, stderr
    assert "controller process exited with status -9" in stderr and "at sim time" in stderr
    assert "Traceback" not in stderr
    run = load_run(mcap)
    assert not run.partial  # closed properly
    ev = run.table("/events")
    assert "fault" in list(ev["kind"])
    summary = run.table("/run/summary")
    assert summary["exit_reason"][0] == "controller_died"
    steps = int(summary["steps"][0])
    assert 0 < steps < 60000 and run.counts()["/plant/state"] == steps


def test_realtime_mode_is_paced_and_still_tracks(tmp_path):
    sc = circle(2.0, mode="realtime")
    t0 = time.monotonic()
    r = run_scenario(sc, out_dir=tmp_path / "rt", record=True)
    wall = time.monotonic() - t0
    assert r.ok, r.error
    assert wall >= 2.0  # paced: never faster than the wall clock at speed 1
    run = load_run(r.mcap_path)
    tc = run.table("/can/TorqueCommand")
    assert len(tc["tau_L"]) >= 150  # the controller answered (nearly) every Sync
    st = run.table("/plant/state")
    assert np.isfinite(st["x"]).all() and np.abs(st["v"]).max() < 1.0
    # every step's lateness against its wall-clock slot, in the metrics
    from logs.metrics import compute_metrics

    rt = compute_metrics(run)["realtime"]
    assert rt["steps"] == 200 and 0 <= rt["missed_deadlines"] <= 200
    assert 0.0 <= rt["lateness_p50_s"] <= rt["lateness_p99_s"] <= rt["lateness_p999_s"] <= rt["lateness_max_s"]
    assert rt["lateness_max_s"] < wall - 1.99  # step 199 went out 1.99 s after step 0 was due, plus its lateness


def test_cli_run_writes_log_and_report(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(CIRCLE), "--duration", "2", "--out",
                        str(tmp_path / "cli")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"log: {tmp_path / 'cli' / 'run.mcap'}" in r.stdout
    html = (tmp_path / "cli" / "report.html").read_text()
    assert "data:image/png;base64," in html
    assert load_run(tmp_path / "cli" / "run.mcap").counts()["/plant/state"] == 200


def test_nothing_exchanged_goes_unrecorded(tmp_path):
    from hil.canbus.remote_hub import free_port

    r = run_scenario(circle(3.0), out_dir=tmp_path / "counts", gcs=f"udpout:127.0.0.1:{free_port()}")
    assert r.ok, r.error
    run = load_run(r.mcap_path)
    summary = run.table("/controller/summary")
    raw = run.table("/can/raw")
    # CAN: every frame the controller sent is in the log, and every frame the sim sent
    assert summary["frames_sent"][0] == (raw["sender"] == "controller").sum() == 300
    assert run.table("/run/summary")["frames_sent"][0] == (raw["sender"] == "sim").sum() == 600
    # MAVLink: per message type, what the ground-station link sent equals what the log holds
    sent = {k[len("gcs_sent_"):]: int(v[0]) for k, v in summary.items() if k.startswith("gcs_sent_")}
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "NAMED_VALUE_FLOAT", "SYS_STATUS"} <= set(sent)
    for kind, n in sent.items():
        table = run.table(f"/mavlink/{kind}")
        assert (table["direction"] == "tx").sum() == n, kind
    assert run.counts()["/mavlink/ODOMETRY"] == 300


def test_sigkill_of_the_runner_leaves_a_readable_log_and_no_processes(tmp_path):
    from mcap.stream_reader import StreamReader

    out = tmp_path / "sigkill"
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", str(CIRCLE), "--duration", "600", "--out", str(out),
                          "--no-report", "--gcs", "none"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ctrl = _controller_child(p.pid)
    mcap = out / "run.mcap"
    deadline = time.monotonic() + 60
    while (not mcap.exists() or mcap.stat().st_size < 300_000) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    run = load_run(mcap)
    assert run.partial  # no footer: read up to the last complete chunk
    n = run.counts()["/plant/state"]
    assert n > 100
    st = run.table("/plant/state")
    np.testing.assert_allclose(np.diff(st["t"]), 0.01, atol=1e-12)  # an unbroken prefix of the run
    # mcap's own streaming reader reads the same prefix, up to where the file was cut
    from mcap.exceptions import EndOfFile
    from mcap.records import Message

    messages = 0
    with open(mcap, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                messages += isinstance(rec, Message)
        except EndOfFile:
            pass
    assert messages >= sum(run.counts().values())
    # the controller process notices its runner is gone and leaves (and the broker with it)
    deadline = time.monotonic() + 10
    while Path(f"/proc/{ctrl}").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not Path(f"/proc/{ctrl}").exists() or "Z" in Path(f"/proc/{ctrl}/stat").read_text().split()[2]


def test_a_run_without_a_folder_leaves_no_file_and_no_descriptor(tmp_path, monkeypatch):
    # the controller's scenario file was a mkstemp whose descriptor and file were never closed or removed
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    fds = set(os.listdir("/proc/self/fd"))
    r = run_scenario(circle(0.2), record=False)
    assert r.ok, r.error
    assert list(tmp_path.iterdir()) == []
    assert set(os.listdir("/proc/self/fd")) <= fds
