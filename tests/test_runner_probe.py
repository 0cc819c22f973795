"""The runner's probe hook: every named part exists, and a probed run reaches each part."""
from __future__ import annotations

import tomllib
from collections import Counter
from pathlib import Path

import pytest

from hil.runner import RunProbe, probe_points, run_scenario
from hil.scenario import parse_scenario

CIRCLE = Path(__file__).resolve().parents[1] / "scenarios" / "circle.toml"


def circle(duration: float):
    data = tomllib.loads(CIRCLE.read_text())
    data["run"].update(duration=duration)
    return parse_scenario(data, path=str(CIRCLE))


@pytest.mark.parametrize("in_process", [True, False])
def test_every_probe_point_is_a_callable_the_code_has(in_process):
    for owner, attr, part, _opts in probe_points(in_process):
        target = vars(owner).get(attr) if isinstance(owner, type) else getattr(owner, attr, None)
        assert callable(target), f"{owner}.{attr} ({part})"


class Counting(RunProbe):
    def __init__(self):
        self.calls: Counter[str] = Counter()
        self.restore = []
        self.loop: list[str] = []

    def wrap(self, owner, attr, part, *, absorb=False, cpu=False):
        original = vars(owner)[attr] if isinstance(owner, type) else getattr(owner, attr)
        calls = self.calls

        def counted(*a, **kw):
            calls[part] += 1
            return original(*a, **kw)

        setattr(owner, attr, counted)
        self.restore.append((owner, attr, original))

    def loop_started(self, transport):
        self.loop.append("start")

    def loop_ended(self, transport):
        self.loop.append("end")

    def unwrap(self):
        for owner, attr, original in reversed(self.restore):
            setattr(owner, attr, original)


@pytest.mark.parametrize("in_process", [True, False])
def test_a_probed_run_reaches_every_part_and_puts_the_code_back(tmp_path, in_process):
    from hil.sim import SimSide

    outgoing = vars(SimSide)["outgoing"]
    probe = Counting()
    res = run_scenario(circle(0.2), out_dir=tmp_path, in_process=in_process, probe=probe)
    assert res.ok, res.error
    parts = {"fmu", "fmu_dostep", "can_codec", "sim_side", "recording", "frame_log", "runner_glue", "startup"}
    parts |= ({"pose_codec", "controller_node", "controller_law"} if in_process
              else {"pose_send", "bus_send", "bus_wait", "telemetry"})
    assert parts <= {p for p, n in probe.calls.items() if n > 0}, probe.calls
    assert probe.calls["sim_side"] >= 3 * res.steps
    assert probe.loop == ["start", "end"]
    assert vars(SimSide)["outgoing"] is outgoing  # unwrapped
