"""Lockstep runs put the sim side, the controller process and the bus broker on one CPU."""
from __future__ import annotations

import os
import tomllib
from pathlib import Path

import pytest

from hil import runner
from hil.runner import CPU_ENV, choose_cpu, run_scenario
from hil.scenario import parse_scenario
from logs.reader import load_run

CIRCLE = Path(__file__).resolve().parents[1] / "scenarios" / "circle.toml"

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs sched_setaffinity")


def circle(duration: float):
    data = tomllib.loads(CIRCLE.read_text())
    data["run"].update(duration=duration)
    return parse_scenario(data, path=str(CIRCLE))


def _watch(monkeypatch) -> dict:
    seen: dict = {}
    close = runner.ProcessTransport.close

    def close_and_look(transport):
        seen["runner"] = os.sched_getaffinity(0)
        seen["controller"] = os.sched_getaffinity(transport.proc.pid)
        broker = getattr(transport.bus, "broker_pid", None)
        if broker:
            seen["broker"] = os.sched_getaffinity(broker)
        close(transport)

    monkeypatch.setattr(runner.ProcessTransport, "close", close_and_look)
    return seen


def test_a_lockstep_run_shares_one_cpu_and_says_which(tmp_path, monkeypatch):
    before = os.sched_getaffinity(0)
    seen = _watch(monkeypatch)
    res = run_scenario(circle(0.3), out_dir=tmp_path)
    assert res.ok, res.error
    cpu = load_run(res.mcap_path).metadata["run"]["cpu_affinity"]
    assert seen["runner"] == seen["controller"] == {int(cpu)}
    assert seen["broker"] == {int(cpu)}  # the default bus's broker, started by this run
    assert os.sched_getaffinity(0) == before  # the caller's mask back after the run


def test_pinning_is_off_or_a_given_cpu_on_request(tmp_path, monkeypatch):
    before = os.sched_getaffinity(0)
    seen = _watch(monkeypatch)
    monkeypatch.setenv(CPU_ENV, "off")
    res = run_scenario(circle(0.2), out_dir=tmp_path / "off")
    assert res.ok and load_run(res.mcap_path).metadata["run"]["cpu_affinity"] == "off"
    assert seen["controller"] == before
    last = max(before)
    res = run_scenario(circle(0.2), out_dir=tmp_path / "given", cpu=last)
    assert res.ok and load_run(res.mcap_path).metadata["run"]["cpu_affinity"] == str(last)
    assert seen["controller"] == {last}


def test_a_bad_cpu_setting_names_the_variable():
    with pytest.raises(ValueError, match=CPU_ENV):
        choose_cpu("fast")
    with pytest.raises(ValueError, match="not one this process may use"):
        choose_cpu(10_000)
    assert choose_cpu("off") is None and choose_cpu("auto") in os.sched_getaffinity(0)
