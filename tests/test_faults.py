"""Faults and failsafes: with the real controller process on the real bus.

Each injected fault is seeded, so each of these runs is reproducible.
"""
from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.canbus.remote_hub import free_port
from hil.runner import run_scenario
from hil.scenario import ScenarioError, parse_scenario
from logs.metrics import compute_metrics
from logs.reader import load_run
from plant_fmu.plant import PARAMETERS

REPO = Path(__file__).resolve().parents[1]


def scenario(duration, faults=None, **sections):
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = duration
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    if faults:
        data["faults"] = faults
    return parse_scenario(data, path="faulty.toml")


def run(tmp_path, sc, name="run", **kw):
    r = run_scenario(sc, out_dir=tmp_path / name, **kw)
    return r, load_run(r.mcap_path)


def injected(run_, what, frame_id):
    ev = run_.table("/events")
    return sum(1 for k, d in zip(ev["kind"], ev["detail"]) if k == "injected" and d.startswith(f"{what} 0x{frame_id:03X}"))


def rx_commands(run_):
    tc = run_.table("/can/TorqueCommand")
    rx = tc["direction"] == "rx"
    return {k: v[rx] for k, v in tc.items()}


def test_corrupted_commands_are_rejected_counted_and_never_applied(tmp_path):
    sc = scenario(4.0, {"seed": 5, "frames": [{"frames": ["TorqueCommand"], "corrupt": 0.2}]})
    r, log = run(tmp_path, sc)
    assert r.ok, r.error
    cmds, st = rx_commands(log), log.table("/plant/state")
    n_bad = int((cmds["crc_ok"] == 0).sum())
    assert n_bad == injected(log, "corrupt", 0x110) and 40 < n_bad < 130
    assert log.table("/drive/status")["crc_failures"][-1] == n_bad
    tau = st["tau_L"]
    for k in range(1, len(tau)):  # one command per step: a rejected one leaves the previous torque on
        if cmds["crc_ok"][k]:
            assert tau[k] == min(max(cmds["tau_L"][k], -5.0), 5.0)
        else:
            assert tau[k] == tau[k - 1], k


def test_duplicates_and_gaps_are_detected_and_counted(tmp_path):
    sc = scenario(4.0, {"seed": 2, "frames": [{"frames": ["TorqueCommand"], "duplicate": 0.1, "drop": 0.1}]})
    r, log = run(tmp_path, sc)
    assert r.ok, r.error
    counters = rx_commands(log)["step"].astype(int)
    deltas = counters[1:] - counters[:-1]
    status = log.table("/drive/status")
    assert status["duplicates"][-1] == (deltas == 0).sum() == injected(log, "duplicate", 0x110) > 0
    assert status["counter_gaps"][-1] == (deltas > 1).sum() > 0
    assert injected(log, "drop", 0x110) == 400 + injected(log, "duplicate", 0x110) - len(counters)


def test_a_silent_controller_zeroes_the_torque_and_the_plant_coasts_to_rest(tmp_path):
    t_cut, timeout = 1.0, 0.05
    sc = scenario(6.0, {"silence": [{"node": "controller", "start": t_cut}]}, drives={"timeout": timeout})
    r, log = run(tmp_path, sc)
    assert r.ok, r.error
    st, status, fb = log.table("/plant/state"), log.table("/drive/status"), log.table("/can/WheelFeedback")
    t = st["t"]
    last_cmd = t_cut - sc.control_period
    stale = t > last_cmd + timeout + 1e-9
    assert (st["tau_L"][stale] == 0).all() and (st["tau_R"][stale] == 0).all()
    assert (st["tau_L"][~stale][-5:] != 0).all()  # torque on until the timeout
    assert status["timeout"][stale].all() and status["timeouts"][-1] == 1
    assert fb["fault_timeout"][1:][stale[:-1]].all()  # reported in the next feedback
    # no torque: v, w decay as the plant's linear friction says (Coulomb off)
    p = {k: PARAMETERS[k].default for k in ("m", "J_z", "I_w", "r", "L", "c_r", "c_w")}
    d = p["L"] / 2
    tau_v = (p["m"] + 2 * p["I_w"] / p["r"] ** 2) / p["c_r"]
    tau_w = (p["J_z"] + 2 * p["I_w"] * d ** 2 / p["r"] ** 2) / p["c_w"]
    i0 = int(np.argmax(stale)) + 1  # the first state reached with zero torque all the way
    dt = t[-1] - t[i0]
    assert st["v"][-1] == pytest.approx(st["v"][i0] * math.exp(-dt / tau_v), rel=1e-9)
    assert st["w"][-1] == pytest.approx(st["w"][i0] * math.exp(-dt / tau_w), rel=1e-9)
    assert abs(st["w"][-1]) < 0.3 * abs(st["w"][i0]) and abs(st["v"][-1]) < 0.7 * abs(st["v"][i0])  # coming to rest


def test_a_killed_controller_stops_the_plant_safely_and_fails_clearly(tmp_path):
    text = (REPO / "scenarios" / "circle.toml").read_text().replace("duration = 60.0", "duration = 10.0")
    text += '\n[[faults.process]]\naction = "kill"\nt = 2.0\n'
    p = tmp_path / "kill.toml"
    p.write_text(text)
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(p), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1
    assert "controller process exited with status -9" in r.stderr and "at sim time 2.0" in r.stderr
    assert "Traceback" not in r.stderr
    assert (tmp_path / "out" / "report.html").exists()
    log = load_run(tmp_path / "out" / "run.mcap")
    assert not log.partial
    kinds = list(log.table("/events")["kind"])
    assert "fault" in kinds and "safe_stop" in kinds
    st = log.table("/plant/state")
    assert st["t"][-1] == pytest.approx(3.0 - 0.01)  # 1 s of safe stop recorded after the fault
    after = st["t"] >= 2.0 + 0.05 + 1e-9
    assert (st["tau_L"][after] == 0).all() and (st["tau_R"][after] == 0).all()
    assert log.table("/run/summary")["exit_reason"][0] == "controller_died"


def test_a_hung_controller_is_noticed_within_the_answer_timeout(tmp_path):
    sc = scenario(5.0, {"process": [{"action": "hang", "t": 1.0}]}, run={"answer_timeout": 1.0})
    r, log = run(tmp_path, sc)
    assert not r.ok and r.exit_reason == "controller_hung"
    assert "stopped answering" in r.error and "1.000 s" in r.error
    assert log.table("/plant/state")["t"][-1] == pytest.approx(2.0 - 0.01)


def test_restart_mid_run_is_supported_and_recorded(tmp_path):
    sc = scenario(6.0, {"process": [{"action": "restart", "t": 2.0}]})
    r, log = run(tmp_path, sc)
    assert r.ok, r.error
    ev = log.table("/events")
    assert "controller_restart" in list(ev["kind"])
    cs = log.table("/controller/state")
    assert len(cs["t"]) == 600
    # a fresh controller: its fractional memory and integrators start again at the restart
    i = int(np.argmax(cs["t"] >= 2.0))
    assert cs["dv_ref"][i] == 0.0 and cs["dv_ref"][i - 1] != 0.0
    st, ref = log.table("/plant/state"), log.table("/reference")
    err = np.hypot(st["x"] - ref["x_ref"], st["y"] - ref["y_ref"])
    assert err[-100:].max() < 0.02


def test_stale_pose_disables_torque_and_is_reported_to_the_ground_station(tmp_path):
    sc = scenario(3.0, {"link": [{"link": "pose", "start": 1.0, "stop": 1.3}]})
    r, log = run(tmp_path, sc, gcs=f"udpout:127.0.0.1:{free_port()}")
    assert r.ok, r.error
    cmds = rx_commands(log)
    t = log.table("/controller/state")["t"]
    stale = (t > 1.0 - 0.01 + 0.05 + 1e-9) & (t < 1.3)
    assert (cmds["enable"][stale] == 0).all() and (cmds["ctrl_fault"][stale] == 1).all()
    assert cmds["enable"][~stale].all()
    texts = [str(x) for x in log.table("/mavlink/STATUSTEXT")["text"]]
    assert any("stale" in x for x in texts) and any("fresh" in x for x in texts)
    assert log.counts()["/mavlink/ODOMETRY"] == 300 - 30  # the pose frames not sent are not in the log


def test_ten_percent_frame_loss_still_tracks_and_the_metrics_show_it(tmp_path):
    sc = scenario(20.0, {"seed": 11, "frames": [{"frames": ["TorqueCommand", "WheelFeedback"], "drop": 0.1}]})
    r, log = run(tmp_path, sc)
    assert r.ok, r.error
    m = compute_metrics(log)
    assert m["position_max_ss_m"] < 0.05  # stated bound: 5 cm after the 10 s transient
    st, ref = log.table("/plant/state"), log.table("/reference")
    err = np.hypot(st["x"] - ref["x_ref"], st["y"] - ref["y_ref"])
    assert err[st["t"] > 10].max() < 0.05  # stated bound: 5 cm after 10 s
    lost_fb = injected(log, "drop", 0x120)
    lost_cmd = injected(log, "drop", 0x110)
    assert 130 < lost_fb < 270 and 130 < lost_cmd < 270
    assert log.table("/drive/status")["counter_gaps"][-1] > 0
    bus = m["bus"]  # frames as their receivers got them
    assert bus["frames_rx_per_id"]["0x110"] == 2000 - lost_cmd
    assert bus["frames_per_id"]["0x120"] == 2000 - lost_fb and bus["frames_per_id"]["0x080"] == 2000
    assert bus["counter_gaps"] > 0


def test_faults_are_reproducible(tmp_path):
    sc = scenario(2.0, {"seed": 3, "frames": [{"frames": ["all"], "drop": 0.05}, {"frames": ["TorqueCommand"],
                                                                                    "corrupt": 0.05}]})
    a = run(tmp_path, sc, "a", in_process=True)[1]
    b = run(tmp_path, sc, "b")[1]
    assert list(a.table("/can/raw")["data"]) == list(b.table("/can/raw")["data"])
    assert list(a.table("/events")["detail"]) == list(b.table("/events")["detail"])


@pytest.mark.parametrize("faults, key", [
    ({"frames": [{"frames": ["Brake"]}]}, "faults.frames[0].frames"),
    ({"frames": [{"drop": 1.5}]}, "faults.frames[0].drop"),
    ({"frames": [{"frames": ["Sync"], "corrupt": 0.1}]}, "faults.frames[0].frames"),
    ({"process": [{"action": "explode", "t": 1.0}]}, "faults.process[0].action"),
    ({"link": [{"link": "pose", "start": 2.0, "stop": 1.0}]}, "faults.link[0].stop"),
    ({"silence": [{"node": "drives"}]}, "faults.silence[0].node"),
    ({"chaos": True}, "faults.chaos"),
])
def test_bad_fault_tables_name_the_key(faults, key):
    with pytest.raises(ScenarioError) as e:
        scenario(2.0, faults)
    assert e.value.key == key


def test_delayed_commands_arrive_late_in_order_and_age_by_the_delay(tmp_path):
    sc = scenario(2.0, {"frames": [{"frames": ["TorqueCommand"], "delay_steps": 3, "start": 0.5, "stop": 1.0}]})
    r, log = run(tmp_path, sc)
    assert r.ok, r.error
    raw = log.table("/can/raw")
    rx = raw["direction"] == "rx"
    t_rx = raw["t"][rx]
    counters = np.array([(int.from_bytes(bytes.fromhex(d), "little") >> 44) & 0xFFF for d in raw["data"][rx]])
    # frames sent in [0.5, 1.0) reach the drives 3 steps (30 ms) later, none lost
    assert len(counters) == 200
    assert not ((t_rx >= 0.5 - 1e-9) & (t_rx < 0.53 - 1e-9)).any()  # nothing arrives for 3 steps
    # when the delay ends, the last held frames arrive after newer ones: the drives take the
    # newest (one counter gap) and drop the two older ones as stale
    status = log.table("/drive/status")
    assert status["stale_frames"][-1] == 2 and status["counter_gaps"][-1] == 1
    st = log.table("/plant/state")
    cmds = rx_commands(log)
    k = 70  # mid-delay: the torque applied at step k is the command computed at step k - 3
    row = int(np.flatnonzero(np.isclose(cmds["t"], k / 100))[0])
    cs = log.table("/controller/state")
    assert st["tau_L"][k] == min(max(cmds["tau_L"][row], -5), 5)
    assert cmds["step"][row] == k - 3
    assert cs["tau_L"][k - 3] == pytest.approx(st["tau_L"][k], abs=1e-5)
    assert status["timeouts"][-1] == 0  # 30 ms < the 50 ms timeout


def test_ground_station_link_loss_silences_it_for_the_interval(tmp_path):
    sc = scenario(3.0, {"link": [{"link": "gcs", "start": 1.0, "stop": 2.0}]})
    r, log = run(tmp_path, sc, gcs=f"udpout:127.0.0.1:{free_port()}")
    assert r.ok, r.error
    for kind in ("HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED"):
        tab = log.table(f"/mavlink/{kind}")
        t = tab["t"] if "t" in tab else tab["log_time"]
        assert ((t < 1.0) | (t >= 2.0)).all(), kind
        assert (t >= 2.0).any() and (t < 1.0).any(), kind
    assert rx_commands(log)["enable"].all()  # the control loop itself is unaffected


def test_link_loss_on_pose_and_gcs_is_logged_as_injected_where_it_begins_and_ends(tmp_path):
    sc = scenario(1.0, {"link": [{"link": "pose", "start": 0.5, "stop": 0.7}, {"link": "gcs", "start": 0.0, "stop": 0.2},
                                 {"link": "gcs", "start": 0.9}]})
    r, log = run(tmp_path, sc, gcs=f"udpout:127.0.0.1:{free_port()}")
    assert r.ok, r.error
    ev = log.table("/events")
    got = [(round(float(t), 3), d) for t, k, d in zip(ev["t"], ev["kind"], ev["detail"]) if k == "injected"]
    assert got == [(0.0, "link gcs down"), (0.2, "link gcs up"), (0.5, "link pose down"), (0.7, "link pose up"),
                   (0.9, "link gcs down")]
