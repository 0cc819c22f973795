"""A run records the same messages with the recorder's C hot path (DDMR_HIL_NATIVE=on) as without it (off).

Every topic, every field, every log time and sequence number, read back with
mcap's own reader (mcap-protobuf-support); only what the wall clock or the OS
gives (wall times, the controller process's pid, the run's wall duration)
differs between two runs and is left out.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from hil.runner import run_scenario
from hil.scenario import parse_scenario

REPO = Path(__file__).resolve().parents[1]
WALL = {"wall_time", "wall_time_s", "real_time_factor", "sender_pid"}


def _scenario(duration: float):
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = duration
    data["noise"] = {"sigma_v": 0.02, "sigma_w": 0.02, "seed": 5}
    data["events"] = [{"t": duration / 2, "set": {"scale_friction": 1.4}}, {"t": duration / 3, "disturbance": "on"}]
    return parse_scenario(data, path="circle-native.toml")


def _messages(path: Path):
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        channels = [(c.id, c.topic, c.message_encoding) for c in reader.get_summary().channels.values()]
        for _, ch, m, dec in reader.iter_decoded_messages():
            fields = {fd.name: v for fd, v in dec.ListFields()} if hasattr(dec, "ListFields") else None
            if ch.topic.startswith("/ddmr") or fields is None or ch.topic in ("/tf", "/pose/robot", "/pose/reference",
                                                                                "/scene"):
                row = m.data  # Foxglove's messages: their bytes (all sim-time stamped)
            else:
                row = {k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in fields.items()
                       if k not in WALL}
            out.append((ch.topic, m.log_time, m.sequence, row))
    return channels, out


def _run(tmp_path: Path, monkeypatch, mode: str, **kw):
    monkeypatch.setenv("DDMR_HIL_NATIVE", mode)
    res = run_scenario(_scenario(kw.pop("duration")), out_dir=tmp_path / mode, **kw)
    assert res.ok, res.error
    with open(res.mcap_path, "rb") as f:
        run_meta = [m.metadata for m in make_reader(f).iter_metadata() if m.name == "run"][-1]  # the run's own (the first: the schema version)
    assert run_meta["record_rows"] == ("native" if mode == "on" else "python")  # the run took the C path, or not
    return res


@pytest.mark.parametrize("in_process,duration", [(True, 2.5), (False, 0.4)], ids=["in_process", "full_stack"])
def test_native_on_and_off_record_the_same_messages(tmp_path, monkeypatch, in_process, duration):
    on = _run(tmp_path, monkeypatch, "on", in_process=in_process, duration=duration)
    off = _run(tmp_path, monkeypatch, "off", in_process=in_process, duration=duration)
    ch_on, msgs_on = _messages(on.mcap_path)
    ch_off, msgs_off = _messages(off.mcap_path)
    assert ch_on == ch_off
    assert on.counts == off.counts
    steps = round(duration / 0.01)
    assert on.counts["/plant/state"] == steps and on.counts["/can/raw"] == 3 * steps
    assert len(msgs_on) == len(msgs_off) == sum(on.counts.values())
    for a, b in zip(msgs_on, msgs_off):
        assert a == b
    # and the records hold what the step did: a decoded frame matches its raw bytes' step counter
    syncs = [m[3] for m in msgs_on if m[0] == "/can/Sync"]
    assert [round(s["step"]) for s in syncs] == list(range(steps))
