"""Bad input anywhere gets one clear error naming file, key and value: never a traceback."""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from hil.canbus.remote_hub import free_port  # noqa: E402
from hil.scenario import ScenarioError, parse_scenario  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

KEYS = {
    "run": ["duration", "control_period", "mode", "speed", "bus", "answer_timeout", "bogus"],
    "start": ["x", "y", "psi", "v", "w", "z"],
    "noise": ["sigma_v", "sigma_w", "seed"],
    "disturbance": ["a", "omega", "b", "on"],
    "drives": ["timeout"],
    "controller": ["name", "k1", "k2", "alpha", "mu", "lambda1", "K_v", "b_A", "projection", "fractional_method",
                   "nonsense"],
    "trajectory": ["kind", "radius", "omega", "speed"],
    "plant": ["m", "J_z", "r", "L", "c_r", "coulomb", "h_max", "scale_mass", "mass"],
}
values = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), st.floats(allow_nan=True, allow_infinity=True),
                   st.text(max_size=8), st.lists(st.integers(), max_size=2))
tables = st.dictionaries(st.sampled_from(sorted(KEYS)), st.none(), max_size=4).flatmap(
    lambda secs: st.fixed_dictionaries({s: st.dictionaries(st.sampled_from(KEYS[s]), values.filter(
        lambda v: v is not None), max_size=3) for s in secs}))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables)
def test_scenario_loader_accepts_or_names_the_problem(data):
    data = {"run": {"duration": 1.0, **data.get("run", {})}, **{k: v for k, v in data.items() if k != "run"}}
    try:
        sc = parse_scenario(data, path="prop.toml")
    except ScenarioError as e:
        assert e.file == "prop.toml" and e.key and e.reason
        assert "prop.toml" in str(e) and e.key in str(e)
        return
    assert sc.duration > 0 and sc.control_period > 0 and sc.steps >= 1
    assert all(math.isfinite(v) for v in sc.start.values())


@pytest.mark.parametrize("run, key, words", [
    ({"control_period": 4.263366515835546e-164}, "run.control_period", "1 us"),  # 0 us: no clock
    ({"control_period": 1.797693134862316e+302, "duration": 1e303}, "run.control_period", "between"),
    ({"duration": 1.797693134862316e+306}, "run.duration", "32 bits"),  # more steps than the Sync counts
])
def test_timing_out_of_what_the_frames_carry_is_named(run, key, words):
    # found by the property test above: each used to end in a numpy or overflow error
    with pytest.raises(ScenarioError) as exc:
        parse_scenario({"run": {"duration": 1.0, **run}}, path="t.toml")
    assert exc.value.key == key and words in str(exc.value)


def test_a_plant_parameter_refused_by_the_fmu_exits_2_naming_it(tmp_path):
    p = tmp_path / "bad_plant.toml"
    p.write_text("[run]\nduration = 1.0\n[plant]\nm = -1.0\n")
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(p), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{p}: plant.m = -1.0" in r.stderr and "refused" in r.stderr


@pytest.mark.parametrize("args, words", [
    (["run", "scenarios/circle.toml", "--bus", "carrier-pigeon:1"], ["carrier-pigeon"]),
    (["run", "scenarios/circle.toml", "--controller", "nonexistent"], ["controller.name", "nonexistent"]),
    (["run", "does/not/exist.toml"], ["does/not/exist.toml", "no such file"]),
    (["controller", "--gcs", "udpout:10.1.2.3:14550"], ["10.1.2.3", "loopback", "--gcs-allow-remote"]),
    (["controller", "--mavlink-key", "abc"], ["--mavlink-key", "64 hex"]),
    (["plant", "scenarios/circle.toml", "--bus", "socket:p", "--pose", "udpout:10.1.2.3:14560"],
     ["--pose", "10.1.2.3", "loopback"]),
    # no AF_CAN here (no such interface where the kernel has it): the bus says why, the log is closed
    (["run", "scenarios/circle.toml", "--duration", "0.5", "--bus", "socketcan:ddmrnone0", "--out", "{tmp}"],
     ["socketcan:ddmrnone0", "cannot open it"]),
])
def test_cli_errors_are_one_line_with_exit_2(args, words, tmp_path):
    args = [a.replace("{tmp}", str(tmp_path / "out")) for a in args]
    r = subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=120,
                       cwd=REPO)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in r.stderr
    if "--out" in args:  # a run that fails to open its bus still leaves a readable, closed log
        from logs.reader import load_run

        run = load_run(tmp_path / "out" / "run.mcap")
        assert not run.partial
        assert run.table("/run/summary")["exit_reason"][-1] == "error"
        assert "cannot open it" in run.table("/events")["detail"][-1]


def test_signed_ground_station_link_refuses_unsigned_commands(tmp_path):
    key = bytes(range(32))
    gcs_port = free_port()
    ctrl = subprocess.Popen([sys.executable, "-m", "hil.cli", "controller", "--bus", f"socket:sign-{os.getpid()}",
                             "--pose", f"udpin:127.0.0.1:{free_port()}", "--gcs", f"udpout:127.0.0.1:{gcs_port}",
                             "--mavlink-key", key.hex()], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
    try:
        def answer(kind, timeout=2.0):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                m = gcs.recv_match(type=kind, blocking=True, timeout=0.2)
                if m is not None:
                    return m
            return None

        hb = answer("HEARTBEAT", 30.0)  # idle, it still announces itself: signed
        assert hb is not None and hb.get_header().incompat_flags & mavutil.mavlink.MAVLINK_IFLAG_SIGNED
        gcs.mav.param_request_read_send(1, 1, b"K1", -1)
        assert answer("PARAM_VALUE", 2.0) is None  # unsigned requests are dropped
        gcs.setup_signing(key, sign_outgoing=True)
        gcs.mav.param_request_read_send(1, 1, b"K1", -1)
        m = answer("PARAM_VALUE", 10.0)
        assert m is not None and m.param_id == "K1" and m.param_value == pytest.approx(1.5)
    finally:
        ctrl.terminate()
        ctrl.wait(timeout=10)
        gcs.close()


@pytest.mark.parametrize("h_max", ["", "0.001", True])
def test_an_h_max_that_is_not_a_number_is_named(h_max, tmp_path):
    # Hypothesis found h_max = "" reaching a numeric comparison (TypeError traceback)
    from hil.scenario import ScenarioError, parse_scenario

    with pytest.raises(ScenarioError, match=r"plant\.h_max.*must be a number"):
        parse_scenario({"run": {"duration": 1.0}, "plant": {"h_max": h_max}}, path="s.toml")
