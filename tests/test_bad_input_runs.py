"""Bad input and faults that used to end in a traceback, a hang or a silent overwrite (issue 14, items 7-9).

Each ends in one line naming the thing: exit 2 for input to fix, exit 1 for
a run that failed (its log closed and its report written).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]


def cli(*args, cwd=REPO, timeout=180, env=None):
    return subprocess.run([sys.executable, "-m", "hil.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env={**os.environ, **(env or {})})


def error_line(stderr: str) -> str:
    """The one line of the error: the last line of stderr, no traceback anywhere."""
    assert "Traceback" not in stderr, stderr
    return stderr.rstrip().splitlines()[-1]


# -- item 8: files that are not text, --out that cannot be a folder, a killed broker ------------------------


@pytest.mark.parametrize("kind", ["scenario", "sweep"])
@pytest.mark.parametrize("content", [b"[run]\nduration = \xff\xfe1.0\n", bytes(range(256)) * 4],
                         ids=["latin1", "binary"])
def test_a_file_that_is_not_utf8_text_is_one_line_exit_2(kind, content, tmp_path):
    p = tmp_path / f"bad.{kind}.toml"
    p.write_bytes(content)
    r = cli("run" if kind == "scenario" else "sweep", p, "--out" if kind == "scenario" else "-o", tmp_path / "o")
    line = error_line(r.stderr)
    assert r.returncode == 2, r.stderr
    assert line.startswith("ddmr-hil: error: ") and str(p) in line and ("UTF-8" in line or "TOML" in line), line


@pytest.mark.parametrize("where", ["existing file", "under a file", "unwritable"])
def test_out_that_cannot_be_a_folder_is_one_line_exit_2(where, tmp_path):
    if where == "existing file":
        out = tmp_path / "taken"
        out.write_text("mine")
    elif where == "under a file":
        (tmp_path / "file").write_text("mine")
        out = tmp_path / "file" / "run"
    else:
        if os.geteuid() == 0:
            out = Path("/proc/ddmr-out")  # root writes anywhere a mode allows; /proc takes no folders
        else:
            (tmp_path / "ro").mkdir(mode=0o500)
            out = tmp_path / "ro" / "run"
    r = cli("run", "scenarios/circle.toml", "--duration", "0.1", "--in-process", "--out", out)
    line = error_line(r.stderr)
    assert r.returncode == 2, r.stderr
    assert f"--out = '{out}'" in line, line
    if where != "unwritable":
        assert (tmp_path / ("taken" if where == "existing file" else "file")).read_text() == "mine"


def _broker_of(runner_pid: int, timeout: float = 60.0) -> tuple[int, str]:
    """The pid and socket of the broker of the per-run channel of the runner ``runner_pid``."""
    tag = f"ddmr-{runner_pid}-"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                argv = [a for a in Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0") if a]
            except OSError:
                continue
            if argv and "broker" in argv[-2 if len(argv) > 1 else 0].decode(errors="replace") + argv[0].decode(
                    errors="replace") and tag.encode() in argv[-1]:
                return int(d), argv[-1].decode()
        time.sleep(0.1)
    raise AssertionError("no broker found")


@pytest.mark.parametrize("attempt", [1, 2])  # which node notices first varies: the runner or the controller
def test_a_killed_broker_fails_the_run_with_its_report_and_no_stale_socket(attempt, tmp_path):
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "scenarios/circle.toml", "--duration", "60",
                          "--gcs", "none", "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        broker, sock = _broker_of(p.pid)
        deadline = time.monotonic() + 60  # the run is stepping: its log has chunks of steps in it
        while time.monotonic() < deadline and (not (out / "run.mcap").exists()
                                               or (out / "run.mcap").stat().st_size < 20_000):
            time.sleep(0.05)
        time.sleep(0.3 * attempt)
        os.kill(broker, signal.SIGKILL)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    line = error_line(err)
    assert p.returncode == 1, err
    assert line.startswith("ddmr-hil: run failed: ") and "broker of CAN channel" in line and sock in line, line
    assert (out / "report.html").is_file()
    run = load_run(out / "run.mcap")
    assert not run.partial and run.table("/run/summary")["exit_reason"][-1] in ("bus_lost", "controller_died")
    assert not os.path.exists(sock), "the killed broker's socket file was left behind"


def test_a_run_that_fails_before_its_first_step_exits_1_saying_there_is_no_report(tmp_path, monkeypatch):
    import hil.runner as runner
    from hil.canbus.unix_socket import BrokerLostError
    from hil.scenario import load_scenario

    def exchange(self, *a, **kw):
        raise BrokerLostError("the broker of CAN channel /x/ch vanished (test)")

    monkeypatch.setattr(runner.ProcessTransport, "exchange", exchange)
    sc = load_scenario(REPO / "scenarios" / "circle.toml").with_overrides(duration=1.0)
    res = runner.run_scenario(sc, out_dir=tmp_path / "o", gcs=None, report=True)
    assert not res.ok and res.exit_reason == "bus_lost"
    assert "/x/ch vanished" in res.error and "no report" in res.error and "\n" not in res.error
    assert load_run(res.mcap_path).table("/run/summary")["exit_reason"][-1] == "bus_lost"


def test_a_bus_lost_inside_the_runner_is_a_failed_run_with_its_report(tmp_path, monkeypatch):
    import hil.runner as runner
    from hil.canbus.unix_socket import BrokerLostError
    from hil.scenario import load_scenario

    real = runner.ProcessTransport.exchange
    calls = []

    def exchange(self, *a, **kw):
        calls.append(1)
        if len(calls) == 30:
            raise BrokerLostError("the broker of CAN channel /x/ch vanished (test); frames in flight may be lost")
        return real(self, *a, **kw)

    monkeypatch.setattr(runner.ProcessTransport, "exchange", exchange)
    sc = load_scenario(REPO / "scenarios" / "circle.toml").with_overrides(duration=2.0)
    res = runner.run_scenario(sc, out_dir=tmp_path / "o", gcs=None, report=True)
    assert not res.ok and res.exit_reason == "bus_lost" and "/x/ch vanished" in res.error
    assert "sim time 0.29" in res.error
    assert (tmp_path / "o" / "report.html").is_file()
    assert load_run(res.mcap_path).table("/run/summary")["exit_reason"][-1] == "bus_lost"


# -- item 9: one folder, one run at a time ------------------------------------------------------------------


def test_a_second_run_into_the_same_out_is_refused_while_the_first_writes(tmp_path):
    out = tmp_path / "o"
    first = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "scenarios/circle.toml", "--gcs", "none",
                              "--mode", "realtime", "--duration", "20", "--out", str(out)], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "run.mcap").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        r = cli("run", "scenarios/circle.toml", "--in-process", "--duration", "0.2", "--out", out)
        line = error_line(r.stderr)
        assert r.returncode == 2, r.stderr
        assert f"--out = '{out}'" in line and f"another run (pid {first.pid})" in line, line
        assert first.poll() is None  # the first run goes on, its log untouched
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    assert load_run(out / "run.mcap").table("/run/summary")["exit_reason"][-1] == "interrupted"
    assert not (out / ".lock").exists()
    r = cli("run", "scenarios/circle.toml", "--in-process", "--duration", "0.2", "--out", out)  # free again
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("text", ["", "\n# only a comment\n\n"])
def test_an_empty_scenario_file_says_what_is_missing(text, tmp_path):
    p = tmp_path / "empty.toml"
    p.write_text(text)
    r = cli("run", p, "--in-process", "--out", tmp_path / "o")
    line = error_line(r.stderr)
    assert r.returncode == 2, r.stderr
    assert f"{p}: run.duration = None: missing" in line and "empty" in line, line
    assert not (tmp_path / "o" / "run.mcap").exists()


def test_replay_check_of_a_truncated_log_says_it_is_partial_and_exits_1(tmp_path):
    r = cli("run", "scenarios/circle.toml", "--in-process", "--duration", "3", "--no-report", "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    whole = (tmp_path / "o" / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    r = cli("replay", cut, "--check")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    assert "partial log" in r.stdout and "of the scenario's 300 steps" in r.stdout, r.stdout
    assert "every torque equal" in r.stdout  # what is there is still checked
    assert cli("replay", tmp_path / "o" / "run.mcap", "--check").returncode == 0


# -- item 7: a tiny h_max, and signals while the FMU computes -----------------------------------------------


@pytest.mark.parametrize("h_max", [1e-12, 5e-324, 9.9e-7])
def test_an_h_max_that_would_hold_the_run_in_the_fmu_is_named(h_max):
    from hil.scenario import ScenarioError, parse_scenario

    with pytest.raises(ScenarioError) as exc:
        parse_scenario({"run": {"duration": 1.0}, "plant": {"h_max": h_max}}, path="h.toml")
    assert exc.value.key == "plant.h_max" and exc.value.value == h_max
    assert "internal RK4 steps per control period of 0.01 s; at most 10000: h_max >= 1e-06 s" in str(exc.value)
    parse_scenario({"run": {"duration": 1.0}, "plant": {"h_max": 1e-6}}, path="h.toml")  # the bound itself runs


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fmi_version", [2, 3])
def test_the_fmu_refuses_an_absurd_number_of_internal_steps_at_once(fmi_version):
    from plant_fmu.plant import Plant, PlantParameterError

    plant = Plant({"h_max": 1e-12}, fmi_version=fmi_version)
    try:
        t0 = time.monotonic()
        with pytest.raises(PlantParameterError, match=r"needs more than 1000000 internal steps; raise h_max"):
            plant.step(0.01, 0.0, 0.0)
        assert time.monotonic() - t0 < 5.0
    finally:
        plant.close()
    plant = Plant({"h_max": 1e-8}, fmi_version=fmi_version)  # 1e6 sub-steps: the most it takes, in well under 1 s
    try:
        t0 = time.monotonic()
        plant.step(0.01, 0.1, 0.1)
        assert time.monotonic() - t0 < 5.0
    finally:
        plant.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_ends_a_run_promptly_while_the_fmu_computes_and_the_log_is_closed(sig, tmp_path):
    # h_max at the bound: each step is 10000 RK4 sub-steps, so most of the time is spent inside the FMU
    sc = tmp_path / "slow.toml"
    import tomli_w

    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data.setdefault("plant", {})["h_max"] = 1e-6
    sc.write_text(tomli_w.dumps(data))
    assert tomllib.loads(sc.read_text())["plant"]["h_max"] == 1e-6
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", str(sc), "--duration", "600", "--gcs", "none",
                          "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not (out / "run.mcap").exists()
                                               or (out / "run.mcap").stat().st_size < 50_000):
            time.sleep(0.1)
        assert p.poll() is None, p.communicate()
        t_sig = time.monotonic()
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
        took = time.monotonic() - t_sig
    finally:
        if p.poll() is None:
            p.kill()
    line = error_line(err)
    assert p.returncode == 128 + sig, err
    assert line.startswith(f"ddmr-hil: interrupted by {signal.Signals(sig).name} at sim time "), line
    assert took < 30.0, took  # the log closed and the report written, not 12 minutes in one doStep
    from mcap.reader import make_reader

    with open(out / "run.mcap", "rb") as f:  # the mcap library's own reader reads it back: summary and all
        reader = make_reader(f)
        assert reader.get_summary() is not None
        topics = {c.topic for c in reader.get_summary().channels.values()}
    run = load_run(out / "run.mcap")
    assert not run.partial and "/plant/state" in topics
    summary = run.table("/run/summary")
    assert summary["exit_reason"][-1] == "interrupted" and summary["steps"][-1] > 10
    last_t = float(run.table("/plant/state")["t"][-1])
    assert abs(last_t - float(summary["sim_time_s"][-1])) <= 0.011  # its last steps are in it
    assert (out / "report.html").is_file()


def test_in_process_real_time_is_refused_not_run_as_lockstep(tmp_path):
    # it used to run lockstep while the banner and the log said realtime
    r = cli("run", "scenarios/circle.toml", "--in-process", "--mode", "realtime", "--duration", "0.2",
            "--out", tmp_path / "o")
    line = error_line(r.stderr)
    assert r.returncode == 2, r.stderr
    assert "run.mode = 'realtime'" in line and "--in-process runs lockstep only" in line, line
    assert not (tmp_path / "o" / "run.mcap").exists()
