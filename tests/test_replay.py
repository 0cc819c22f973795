"""Replay: the determinism proof of a run, frame playback, open-loop re-simulation."""
from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap.writer import Writer

from hil.replay import check, play, resimulate
from hil.runner import run_scenario
from hil.scenario import parse_scenario

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = 3.0
    data["noise"] = {"sigma_v": 0.02, "sigma_w": 0.02, "seed": 3}  # noise: the feedback is not trivial
    data["events"] = [{"t": 1.5, "set": {"scale_friction": 1.7}}]
    sc = parse_scenario(data, path="circle-noise.toml")
    r = run_scenario(sc, out_dir=tmp_path_factory.mktemp("replay"))
    assert r.ok, r.error
    return r.mcap_path


def cli(*args):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=120)


def test_check_passes_on_a_real_run(recorded):
    res = check(recorded)
    assert res.ok, res.message
    assert res.steps == 300
    r = cli("replay", str(recorded), "--check")
    assert r.returncode == 0 and "300 steps replayed" in r.stdout


def rewrite(src: Path, dst: Path, topic: str, index: int, field: str, delta: float) -> None:
    """Copy an MCAP, changing one field of the index-th message on topic."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g)
        w.start(profile=reader.get_header().profile, library="test")
        schema_ids, channel_ids, seen = {}, {}, 0
        for sid, s in summary.schemas.items():
            schema_ids[sid] = w.register_schema(s.name, s.encoding, s.data)
        for cid, c in summary.channels.items():
            channel_ids[cid] = w.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id], c.metadata)
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            data = msg.data
            if channel.topic == topic:
                if seen == index:
                    if channel.message_encoding == "json":
                        d = json.loads(data)
                        d[field] += delta
                        data = json.dumps(d).encode()
                    else:  # protobuf, through mcap's own decoder
                        d = DecoderFactory().decoder_for("protobuf", schema)(data)
                        setattr(d, field, getattr(d, field) + delta)
                        data = d.SerializeToString()
                seen += 1
            w.add_message(channel_ids[channel.id], msg.log_time, data, msg.publish_time, msg.sequence)
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        w.finish()


def test_check_fails_naming_the_step_when_a_torque_was_altered(recorded, tmp_path):
    bad = tmp_path / "altered.mcap"
    rewrite(recorded, bad, "/controller/state", 123, "tau_L", 1e-12)
    res = check(bad)
    assert not res.ok and res.first_step == 123
    r = cli("replay", str(bad), "--check")
    assert r.returncode == 1 and "step 123" in r.stdout and "Traceback" not in r.stderr


def test_plant_resimulation_matches_the_log_exactly(recorded):
    worst = resimulate(recorded)
    assert set(worst) == {"x", "y", "psi", "v", "w"}
    assert max(worst.values()) == 0.0  # same FMU, same inputs, same event times


def test_frames_played_back_onto_a_bus(recorded, tmp_path):
    from hil.canbus.spec import open_bus

    spec = f"socket:replay-{tmp_path.name[-8:]}"
    with open_bus(spec) as listener:
        n = play(recorded, spec, pace="fast")
        got = []
        while len(got) < n:
            m = listener.recv(timeout=5)
            assert m is not None, f"only {len(got)} of {n} frames arrived"
            got.append(m)
    assert n == 900
    assert [m.arbitration_id for m in got[:3]] == [0x120, 0x080, 0x110]


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", None])
def test_bad_inputs_get_one_clear_line(tmp_path, recorded, content):
    p = tmp_path / "bad.mcap"
    if content is None:  # truncated in the middle of a real log
        p.write_bytes(recorded.read_bytes()[:600])
    else:
        p.write_bytes(content)
    r = cli("replay", str(p), "--check")
    assert r.returncode == 2, r.stderr
    assert str(p) in r.stderr and "Traceback" not in r.stderr
    r = cli("report", str(p), "-o", str(tmp_path / "rep"))
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_missing_channels_are_named(tmp_path):
    from logs.recorder import Recorder

    p = tmp_path / "other.mcap"
    with Recorder(p) as rec:
        rec.write("/something/else", 0.0, {"a": 1.0})
    r = cli("replay", str(p), "--check")
    assert r.returncode == 2 and "/can/raw" in r.stderr and "Traceback" not in r.stderr


def test_check_replays_a_gain_retuned_live_from_a_ground_station(tmp_path):
    import os
    import threading

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from hil.canbus.remote_hub import free_port

    port = free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="common")
    answered = []

    def ground_station():
        # retune as soon as the rover shows up, while the run goes on
        if gcs.recv_match(type="ATTITUDE", blocking=True, timeout=60) is None:  # sent only while stepping
            return
        gcs.mav.param_set_send(1, 1, b"K1", 3.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=30)
        answered.append(m)

    th = threading.Thread(target=ground_station, daemon=True)
    th.start()
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = 20.0
    r = run_scenario(parse_scenario(data, path="live.toml"), out_dir=tmp_path / "live", gcs=f"udpout:127.0.0.1:{port}")
    th.join(timeout=30)
    gcs.close()
    assert r.ok, r.error
    assert answered and answered[0].param_id == "K1" and answered[0].param_value == pytest.approx(3.0)
    from logs.reader import load_run

    ev = load_run(r.mcap_path).table("/controller/events")
    assert list(ev["kind"]) == ["param_set"] and 0 < int(ev["before_step"][0]) < 2000
    res = check(r.mcap_path)
    assert res.ok, res.message
    # and without the event the replay would differ: the change really took effect
    bad = tmp_path / "no_event.mcap"
    rewrite(r.mcap_path, bad, "/controller/events", 0, "before_step", 10_000)
    assert not check(bad).ok
