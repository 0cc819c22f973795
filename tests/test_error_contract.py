"""One error contract: every user-facing error is a ddmr_errors.UserError; the CLI checks that alone.

Each error class is triggered once through the real command line: one line
naming the thing the user gave, and the class's exit status.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ddmr_errors import EXIT_BAD_INPUT, EXIT_RUN_FAILED, RunFailedError, UserError

REPO = Path(__file__).resolve().parents[1]


def _cli(args, cwd, env=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env={**os.environ, **(env or {})})


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def _plain_file_in_private_dir(tmp: Path) -> Path:
    (tmp / "private").mkdir(mode=0o700)
    (tmp / "private" / "plain").write_text("")
    return tmp / "private" / "plain"


# (error class, how to trigger it from the command line, words the one line must hold)
CASES = {
    "ScenarioError": (lambda tmp: ["run", _write(tmp / "s.toml", "[run]\nduration = 1.0\nbogus = 3\n")],
                      None, ["s.toml", "run.bogus", "3"]),
    "SweepError": (lambda tmp: ["sweep", _write(tmp / "w.toml", f"[sweep]\nname = \"x\"\nscenario = "
                                                 f"\"{REPO}/scenarios/circle.toml\"\n")],
                   None, ["w.toml", "vary = {}", "nothing varied"]),
    # found by the scenario's check of [controller]; named in the scenario's terms
    "SettingsError": (lambda tmp: ["run", _write(tmp / "c.toml", "[run]\nduration = 1.0\n[controller]\nk1 = -7.0\n")],
                      None, ["c.toml", "k1", "-7.0"]),
    "PlantParameterError": (lambda tmp: ["run", _write(tmp / "p.toml", "[run]\nduration = 0.1\n[plant]\nm = -1.0\n"),
                                         "--out", str(tmp / "o")], None, ["p.toml", "plant.m", "-1.0"]),
    "LogError": (lambda tmp: ["report", _write(tmp / "x.mcap", "not a log"), "-o", str(tmp / "r")],
                 None, ["x.mcap"]),
    "BusSpecError": (lambda tmp: ["controller", "--bus", "carrier-pigeon:1"], None, ["carrier-pigeon:1"]),
    # a channel path that is a plain file, not the broker's socket
    "ChannelPathError": (lambda tmp: ["run", "scenarios/circle.toml", "--duration", "0.1", "--gcs", "none", "--out",
                                      str(tmp / "o"), "--bus", f"socket:{_plain_file_in_private_dir(tmp)}"],
                         None, ["{tmp}/private/plain", "not a socket"]),
    "BrokerChoiceError": (lambda tmp: ["controller", "--bus", f"socket:{tmp}/ch"], {"DDMR_CANBUS_BROKER": "rust"},
                          ["DDMR_CANBUS_BROKER", "rust"]),
    "MavlinkOptionError": (lambda tmp: ["controller", "--mavlink-key", "abc"], None, ["--mavlink-key", "'abc'"]),
    "CompilerNotFoundError": (lambda tmp: ["fmu", "build", "-o", str(tmp / "D.fmu")],
                              {"CC": "/no/such/cc", "DDMR_HIL_CACHE": "{tmp}/cache"}, ["/no/such/cc", "$CC"]),
    # the plant alone on the per-run default bus: the controller could not be told where it is
    "plant without --bus": (lambda tmp: ["plant", "scenarios/circle.toml", "--bus", "socket:"], None,
                            ["run.bus", "'socket:'", "--bus"]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_error_class_is_one_line_naming_the_thing_with_its_exit_status(name, tmp_path):
    make_args, env, words = CASES[name]
    env = {k: v.replace("{tmp}", str(tmp_path)) for k, v in (env or {}).items()}
    r = _cli(make_args(tmp_path), cwd=REPO, env=env)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == EXIT_BAD_INPUT, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("ddmr-hil: error:")]
    assert len(lines) == 1, r.stderr
    assert r.stderr.rstrip().endswith(lines[0])  # the error is the last line, and one line
    for w in words:
        w = w.replace("{tmp}", str(tmp_path))
        assert w in lines[0], (w, lines[0])


def test_every_user_facing_error_class_carries_the_marker():
    from controller.errors import SettingsError
    from hil.canbus.spec import BusSpecError
    from hil.canbus.unix_socket import BrokerChoiceError, BrokerLostError, ChannelPathError
    from hil.cli import MavlinkOptionError
    from hil.scenario import ScenarioError
    from hil.sweep import DaskConnectError, SweepError
    from logs.reader import LogError
    from plant_fmu.build import CompilerNotFoundError
    from plant_fmu.plant import PlantParameterError

    bad_input = [SettingsError, BusSpecError, BrokerChoiceError, ChannelPathError, MavlinkOptionError, ScenarioError,
                 DaskConnectError, SweepError, LogError, CompilerNotFoundError, PlantParameterError]
    for cls in bad_input:
        assert issubclass(cls, UserError) and cls.exit_status == EXIT_BAD_INPUT, cls
    assert issubclass(BrokerLostError, RunFailedError) and BrokerLostError.exit_status == EXIT_RUN_FAILED
    # no class is a subclass of another only to be matched
    assert not issubclass(SweepError, ScenarioError) and not issubclass(BrokerChoiceError, ChannelPathError)


def test_the_cli_matches_the_marker_not_a_name(monkeypatch, capsys):
    import hil.cli as cli

    class LogError(ValueError):  # a third party's class of the same name is a bug, not bad input
        pass

    class Renamed(UserError):  # a renamed class keeps its exit status
        exit_status = 2

    for exc, status in ((Renamed("a.toml: run.x = 1: bad\nsecond line", file="a.toml", key="run.x", value=1), 2),
                        (RunFailedError("bus lost"), 1)):
        monkeypatch.setattr(cli, "_dispatch", lambda args, exc=exc: (_ for _ in ()).throw(exc))
        assert cli.main(["report", "x.mcap"]) == status
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("ddmr-hil: error: ")
    monkeypatch.setattr(cli, "_dispatch", lambda args: (_ for _ in ()).throw(LogError("x")))
    with pytest.raises(LogError):
        cli.main(["report", "x.mcap"])


def test_user_error_str_is_one_line_and_keeps_what_it_names():
    e = UserError("f.toml: a.b = 3: bad\n  because\tof this", file=Path("f.toml"), key="a.b", value=3)
    assert str(e) == "f.toml: a.b = 3: bad because of this"
    assert (e.file, e.key, e.value, e.exit_status) == ("f.toml", "a.b", 3, 2)
