"""A real install (issue 15 part 3): the wheel, installed into a fresh virtual
environment with its dependencies from the package index (pip's cache makes a
rerun quicker), runs the shipped commands from a folder that is not the source
tree, building the FMU and the C broker from the sources it carries.

Slow (about 1.5 min on this 2-vCPU VM, most of it pip installing numpy, scipy,
matplotlib, dask ...), but part of ``make test``.
"""
from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def _run(cmd, **kwargs):
    res = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    root = tmp_path_factory.mktemp("install")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(root / "dist"), str(REPO)])
    wheel = next((root / "dist").glob("ddmr_hil-*.whl"))
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", str(venv)])  # no --system-site-packages: only what the wheel asks for
    _run([venv / "bin" / "python", "-m", "pip", "install", "-q", str(wheel)])
    return wheel, venv


def test_the_wheel_carries_what_the_command_line_needs(installed):
    wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for shipped in ("hil/scenarios/circle.toml", "hil/scenarios/paper/6_3_friction_change.toml",
                    "hil/sweeps/mass_friction.toml", "hil/tuning/fair.toml", "hil/scenarios/training/figure8.toml",
                    "hil/ddmr.dbc", "hil/canbus/broker.c",
                    "plant_fmu/c/model.c", "plant_fmu/c/include/fmi3Functions.h"):
        assert shipped in names, shipped
    # every compiled hot path's source, so an install builds them (else it runs the Python twins)
    sources = subprocess.run(["git", "ls-files", "*.c", "*.h"], cwd=REPO, capture_output=True, text=True,
                             check=True).stdout.split()
    assert "hil/node_native.c" in sources and "logs/row_native.c" in sources
    assert sorted(set(sources) - names) == []


def test_installed_commands_run_from_another_folder(installed, tmp_path):
    _, venv = installed
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(DDMR_HIL_CACHE=str(tmp_path / "cache"),  # a cold cache: FMU and broker built from the wheel's sources
               DDMR_CANBUS_DIR=str(tmp_path / "can"), PATH=f"{venv / 'bin'}{os.pathsep}{env['PATH']}")
    cli = str(venv / "bin" / "ddmr-hil")
    where = _run([venv / "bin" / "python", "-c", "import hil, plant_fmu; print(hil.__file__, plant_fmu.__file__)"],
                 cwd=work, env=env).stdout
    assert str(REPO) not in where and str(venv) in where

    demo = _run([cli, "demo", "--out", "demo"], cwd=work, env=env, timeout=600)
    assert "site-packages/hil/scenarios/circle.toml" in demo.stderr
    assert (work / "demo" / "circle" / "run.mcap").stat().st_size > 0
    assert (work / "demo" / "circle" / "report.html").is_file()

    _run([cli, "fmu", "build", "-o", "x.fmu"], cwd=work, env=env, timeout=300)
    assert "modelDescription.xml" in zipfile.ZipFile(work / "x.fmu").namelist()

    paper = _run([cli, "paper", "--only", "6.3", "--duration", "20", "-o", "paper"], cwd=work, env=env,
                 timeout=600)
    assert "6.3" in paper.stdout + paper.stderr
    assert (work / "paper" / "summary.json").is_file()
    assert any((tmp_path / "cache" / "canbus-broker").rglob("ddmr-canbus-broker"))  # the C broker, from the wheel
