"""Any CAN interface python-can can load runs the stack (issue 15 part 2).

The interface is a real distribution on sys.path (a dist-info folder with a
``can.interface`` entry point, as pip would leave it): python-can puts it in
its registry (``can.interfaces.BACKENDS``) in every process, and
``--bus ddmr_testcan:CHANNEL`` reaches it through the generic path of
hil/canbus/spec.py, with its options, in the sim side and in the controller
process alike. The test interface carries frames over the project's socket
bus, so a lockstep run over it must equal the same run over ``socket:``.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np
import pytest

from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]

INTERFACE = textwrap.dedent('''
    """A python-can interface of a third party: it wants an int bitrate, as hardware does."""
    import json
    import os

    import can
    from hil.canbus.unix_socket import UnixSocketBus


    class TestCanBus(UnixSocketBus):
        def __init__(self, channel, bitrate=None, unplugged=False, **kwargs):
            if unplugged:
                raise can.CanInitializationError("adapter unplugged (test)")
            if not isinstance(bitrate, int):
                raise can.CanInitializationError(f"bitrate must be an int, got {bitrate!r}")
            with open(os.environ["DDMR_TESTCAN_LOG"], "a") as f:
                f.write(json.dumps({"pid": os.getpid(), "channel": channel, "bitrate": bitrate}) + "\\n")
            super().__init__(channel, **kwargs)
''')


@pytest.fixture(scope="module")
def interface_path(tmp_path_factory):
    root = tmp_path_factory.mktemp("canplugin")
    (root / "ddmr_testcan.py").write_text(INTERFACE)
    info = root / "ddmr_testcan-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ddmr-testcan\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[can.interface]\nddmr_testcan = ddmr_testcan:TestCanBus\n")
    return root


@pytest.fixture
def env(interface_path, tmp_path):
    chan_dir = Path(tempfile.mkdtemp(prefix="ddmrc-", dir="/tmp"))  # short: a socket path has 107 bytes
    os.chmod(chan_dir, 0o700)
    yield {**os.environ, "PYTHONPATH": os.pathsep.join([str(interface_path), str(REPO)]),
           "DDMR_CANBUS_DIR": str(chan_dir), "DDMR_TESTCAN_LOG": str(tmp_path / "opened.jsonl")}
    shutil.rmtree(chan_dir, ignore_errors=True)


def _cli(env, *args):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=300)


def test_a_lockstep_run_over_an_entry_point_interface_equals_the_socket_run(env, tmp_path):
    common = ("run", "scenarios/circle.toml", "--duration", "2", "--gcs", "none", "--no-report")
    over = _cli(env, *common, "--bus", "ddmr_testcan:e2e", "--bus-option", "bitrate=500000",
                "--out", str(tmp_path / "testcan"))
    assert over.returncode == 0, over.stderr
    assert "ddmr_testcan:e2e?bitrate=500000" in over.stderr
    opened = [json.loads(line) for line in Path(env["DDMR_TESTCAN_LOG"]).read_text().splitlines()]
    assert len({o["pid"] for o in opened}) == 2  # the sim side and the controller process
    assert all(o == {**o, "channel": "e2e", "bitrate": 500000} for o in opened)

    ref = _cli(env, *common, "--bus", "socket:e2e-ref", "--out", str(tmp_path / "socket"))
    assert ref.returncode == 0, ref.stderr
    a, b = load_run(tmp_path / "testcan" / "run.mcap"), load_run(tmp_path / "socket" / "run.mcap")
    assert len(a.table("/plant/state")["x"]) == 200  # 2 s at 100 Hz
    for k in ("x", "y", "psi", "v", "w", "tau_L", "tau_R"):
        np.testing.assert_array_equal(a.table("/plant/state")[k], b.table("/plant/state")[k])


def test_the_spec_syntax_carries_options_too(env, tmp_path):
    res = _cli(env, "run", "scenarios/circle.toml", "--duration", "0.5", "--gcs", "none", "--no-report",
               "--bus", "ddmr_testcan:e2e-q?bitrate=250000", "--out", str(tmp_path / "q"))
    assert res.returncode == 0, res.stderr
    opened = [json.loads(line) for line in Path(env["DDMR_TESTCAN_LOG"]).read_text().splitlines()]
    assert opened and all(o["bitrate"] == 250000 for o in opened)


def test_an_interface_that_cannot_open_names_itself_and_its_message(env, tmp_path):
    res = _cli(env, "plant", "scenarios/circle.toml", "--bus", "ddmr_testcan:e2e-x",
               "--bus-option", "bitrate=500000", "--bus-option", "unplugged=true", "--out", str(tmp_path / "x"))
    assert res.returncode == 2, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert "python-can interface 'ddmr_testcan' cannot open channel 'e2e-x'" in last
    assert "adapter unplugged (test)" in last


def test_an_unknown_interface_lists_what_python_can_knows(env):
    res = _cli(env, "controller", "--bus", "nosuchcan:0", "--gcs", "none")
    assert res.returncode == 2
    assert "unknown scheme 'nosuchcan'" in res.stderr and "ddmr_testcan" in res.stderr and "pcan" in res.stderr
