"""Stale frames and clocks (issue 14, items 4-6): no old command passes for a fresh one.

TorqueCommand echoes 12 bits of the step of the Sync it answers (hil/ddmr.dbc),
so the drives know a command's true age even after delays a 4-bit counter
aliased (8 steps and more).
"""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from hil.runner import run_scenario
from hil.scenario import parse_scenario
from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]


def scenario(duration, faults=None, **sections):
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = duration
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    if faults:
        data["faults"] = faults
    return parse_scenario(data, path="stale.toml")


def test_commands_delayed_ten_steps_are_stale_and_never_applied(tmp_path):
    # 10 steps = 100 ms, twice the drive timeout: every delayed command is too old to apply
    sc = scenario(2.0, {"frames": [{"frames": ["TorqueCommand"], "delay_steps": 10, "start": 0.5, "stop": 1.5}]},
                  drives={"timeout": 0.05})
    r = run_scenario(sc, out_dir=tmp_path / "run")
    assert r.ok, r.error
    log = load_run(r.mcap_path)
    st, status = log.table("/plant/state"), log.table("/drive/status")
    t = st["t"]
    during = (t >= 0.6 - 1e-9) & (t < 1.5 - 1e-9)  # the delayed frames arrive from 0.6 s on
    accepted = status["accepted"]
    assert accepted[during][-1] == accepted[during][0]  # not one of them accepted
    assert status["stale_frames"][-1] >= 89
    zero = during & (t > 0.5 + 0.05 + 1e-9)
    assert (st["tau_L"][zero] == 0).all() and (st["tau_R"][zero] == 0).all()
    assert status["timeout"][zero].all()
    after = t > 1.7
    assert (st["tau_L"][after] != 0).all()  # fresh commands are taken again once the delay ends
