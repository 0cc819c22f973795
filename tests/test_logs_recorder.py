"""Recorder: what mcap's own reader sees, schemas, times, bad input."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from logs.reader import load_run
from logs.recorder import ENCODINGS, Recorder
from logs.topics import SCHEMA_VERSION

REPO = Path(__file__).resolve().parents[1]


def _read_independently(path: Path):
    """Every message through mcap's reader and decoders (not ours): (topic, schema dict, log_time,
    publish_time, obj). A protobuf channel's schema dict is the jsonschema of its descriptor's fields."""
    from google.protobuf.descriptor import FieldDescriptor as FD
    from mcap_protobuf.decoder import DecoderFactory

    json_type = {FD.TYPE_DOUBLE: "number", FD.TYPE_SFIXED64: "integer", FD.TYPE_BOOL: "boolean",
                 FD.TYPE_STRING: "string"}
    rows = []
    factory = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for s, c, m in reader.iter_messages(log_time_order=False):
            if c.message_encoding == "json":
                assert s.encoding == "jsonschema"
                rows.append((c.topic, json.loads(s.data), m.log_time, m.publish_time, json.loads(m.data)))
            else:
                assert c.message_encoding == s.encoding == "protobuf"
                obj = factory.decoder_for(c.message_encoding, s)(m.data)
                schema = {"type": "object", "properties": {
                    fd.name: {"type": json_type[fd.type]} for fd in obj.DESCRIPTOR.fields}}
                rows.append((c.topic, schema, m.log_time, m.publish_time,
                             {fd.name: v for fd, v in obj.ListFields()}))
    return summary, rows


def _write_mixed(path: Path, steps: int = 700, encoding: str = "protobuf") -> dict[str, int]:
    expected: dict[str, int] = {}
    with Recorder(path, chunk_size=4096, encoding=encoding,
                  metadata={"scenario": {"toml": "x = 1\n", "path": "s.toml"}},
                  attachments={"scenario.toml": "x = 1\n", "settings.json": b'{"a": 1}'}) as rec:
        for k in range(steps):
            t = k * 0.01
            rec.write("/plant/state", t, {"t": t, "x": math.cos(t), "y": math.sin(t), "v": 0.3})
            expected["/plant/state"] = expected.get("/plant/state", 0) + 1
            rec.write("/can/raw", t, {"t": t, "arbitration_id": 0x110, "is_extended": False,
                                      "data": f"{k:016x}", "direction": "tx"}, wall_time=1000.0 + t / 2)
            expected["/can/raw"] = expected.get("/can/raw", 0) + 1
            if k % 100 == 0:
                rec.write("/events", t, {"t": t, "kind": "mode", "detail": f"step {k}"})
                expected["/events"] = expected.get("/events", 0) + 1
        assert rec.counts() == expected
    return expected


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_counts_match_what_mcap_reader_sees(tmp_path, encoding):
    path = tmp_path / "run.mcap"
    expected = _write_mixed(path, encoding=encoding)
    summary, rows = _read_independently(path)
    seen: dict[str, int] = {}
    for topic, *_ in rows:
        seen[topic] = seen.get(topic, 0) + 1
    assert seen == expected
    # The statistics record of the summary agrees too.
    by_id = {c.id: c.topic for c in summary.channels.values()}
    assert {by_id[i]: n for i, n in summary.statistics.channel_message_counts.items()} == expected
    assert len(summary.chunk_indexes) > 3  # small chunks, as asked


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_every_message_validates_against_its_valid_jsonschema(tmp_path, encoding):
    path = tmp_path / "run.mcap"
    _write_mixed(path, steps=200, encoding=encoding)
    _, rows = _read_independently(path)
    checked = set()
    for topic, schema, _, _, obj in rows:
        if topic not in checked:
            jsonschema.Draft202012Validator.check_schema(schema)
            assert schema["type"] == "object"
            checked.add(topic)
        jsonschema.validate(obj, schema)
    assert checked == {"/plant/state", "/can/raw", "/events"}
    # Derived types: numbers, integers, booleans, strings, all scalar.
    schema = next(s for t, s, *_ in rows if t == "/can/raw")
    assert schema["properties"]["arbitration_id"] == {"type": "integer"}
    assert schema["properties"]["is_extended"] == {"type": "boolean"}
    assert schema["properties"]["data"] == {"type": "string"}
    assert schema["properties"]["wall_time"] == {"type": "number"}


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_log_time_is_sim_time_and_publish_time_is_wall_time(tmp_path, encoding):
    path = tmp_path / "run.mcap"
    _write_mixed(path, steps=50, encoding=encoding)
    _, rows = _read_independently(path)
    for topic, _, log_time, publish_time, obj in rows:
        assert log_time == round(obj["t"] * 1e9)
        if topic == "/can/raw":
            assert obj["wall_time"] == 1000.0 + obj["t"] / 2
            assert publish_time == round(obj["wall_time"] * 1e9)
        else:  # no wall time given: publish time is the sim time (deterministic logs)
            assert publish_time == log_time


def test_metadata_attachments_and_schema_version(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path, metadata={"run": {"controller": "fo_sta_ac"}},
                  attachments={"scenario.toml": "a = 1\n"}) as rec:
        rec.add_metadata("run", {"mode": "lockstep"})
        rec.add_attachment("notes.bin", b"\x00\x01", "application/octet-stream")
        rec.write("/x", 0.0, {"a": 1.0})
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = [(m.name, m.metadata) for m in reader.iter_metadata()]
        atts = {a.name: (a.media_type, a.data) for a in reader.iter_attachments()}
        assert reader.get_header().profile == "ddmr-hil"
    assert ("run", {"controller": "fo_sta_ac", "schema_version": str(SCHEMA_VERSION)}) in meta
    assert atts["scenario.toml"] == ("application/toml", b"a = 1\n")
    assert atts["notes.bin"] == ("application/octet-stream", b"\x00\x01")
    run = load_run(path)
    assert run.metadata["run"] == {"controller": "fo_sta_ac", "mode": "lockstep", "schema_version": "1"}
    assert run.attachments["notes.bin"] == b"\x00\x01"


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_nonfinite_is_null_in_json_and_nan_when_read(tmp_path, encoding):
    path = tmp_path / "run.mcap"
    with Recorder(path, encoding=encoding) as rec:
        rec.write("/x", 0.0, {"a": 1.5, "b": 2})
        rec.write("/x", 0.1, {"a": float("nan"), "b": 3})
        rec.write("/x", 0.2, {"a": float("inf"), "b": 4})
        assert rec.nonfinite_counts() == {"/x": 2}
    _, rows = _read_independently(path)
    a = [r[4]["a"] for r in rows]
    if encoding == "json":
        assert a == [1.5, None, None]
    else:  # protobuf holds IEEE doubles as they are
        assert a[0] == 1.5 and math.isnan(a[1]) and a[2] == math.inf
    assert [m["a"] for m in load_run(path).messages("/x")] == [1.5, None, None]  # the reader's dicts: as JSON
    a = load_run(path).table("/x")["a"]
    assert a[0] == 1.5 and np.isnan(a[1]) and np.isnan(a[2])


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_numpy_scalars_are_written_as_json_scalars(tmp_path, encoding):
    path = tmp_path / "run.mcap"
    with Recorder(path, encoding=encoding) as rec:
        rec.write("/x", 0.0, {"f": np.float64(0.25), "i": np.int64(7), "b": np.bool_(True), "g": np.float32(0.5)})
        rec.write("/x", 0.1, {"f": 1, "i": np.int32(8), "b": False, "g": 2.0})  # int in a number field is fine
    _, rows = _read_independently(path)
    assert rows[0][4] == {"f": 0.25, "i": 7, "b": True, "g": 0.5}
    assert rows[1][4] == {"f": 1, "i": 8, "b": False, "g": 2.0}
    schema = rows[0][1]
    assert [schema["properties"][k]["type"] for k in "fibg"] == ["number", "integer", "boolean", "number"]


@pytest.mark.parametrize("first, later, words", [
    ({"a": 0}, {"a": 0.5}, ["'a'", "0.5", "integer"]),       # int first, then a real value
    ({"a": 1.0}, {"a": True}, ["'a'", "True", "number"]),     # bool is not a number
    ({"a": 1.0}, {"a": "x"}, ["'a'", "'x'", "number"]),
    ({"a": 1.0}, {"a": 1.0, "extra": 2.0}, ["'extra'", "not in the channel's schema"]),
    ({"a": 1.0}, {"a": None}, ["'a'", "None"]),
])
@pytest.mark.parametrize("encoding", ENCODINGS)
def test_a_value_that_breaks_the_channel_schema_is_a_clear_error(tmp_path, first, later, words, encoding):
    with Recorder(tmp_path / "run.mcap", encoding=encoding) as rec:
        rec.write("/x", 0.0, first)
        with pytest.raises(ValueError) as info:
            rec.write("/x", 0.1, later)
        for word in words:
            assert word in str(info.value)
        assert "/x" in str(info.value)
        assert rec.counts() == {"/x": 1}


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_fields_may_be_left_out(tmp_path, encoding):
    path = tmp_path / "run.mcap"
    with Recorder(path, encoding=encoding) as rec:
        rec.write("/x", 0.0, {"a": 1.0, "b": 2.0})
        rec.write("/x", 0.1, {"a": 3.0})
    assert load_run(path).messages("/x") == [{"a": 1.0, "b": 2.0}, {"a": 3.0}]
    table = load_run(path).table("/x")
    assert table["a"].tolist() == [1.0, 3.0]
    assert table["b"][0] == 2.0 and np.isnan(table["b"][1])


def test_bad_first_message_time_and_closed_recorder(tmp_path):
    rec = Recorder(tmp_path / "run.mcap")
    with pytest.raises(ValueError, match="'v'.*not a scalar"):
        rec.write("/x", 0.0, {"v": [1.0, 2.0]})
    rec.write("/y", 1.0, {"a": 1.0})
    with pytest.raises(ValueError, match="before the previous"):
        rec.write("/y", 0.5, {"a": 1.0})
    with pytest.raises(ValueError, match="sim_time"):
        rec.write("/y", float("nan"), {"a": 1.0})
    with pytest.raises(ValueError, match="must not decrease"):
        rec.write("/z", -0.1, {"a": 1.0})
    with pytest.raises(ValueError, match="metadata 'run'.*'steps'"):
        rec.add_metadata("run", {"steps": 3})
    rec.close()
    rec.close()  # idempotent
    assert rec.closed
    with pytest.raises(ValueError, match="closed"):
        rec.write("/y", 2.0, {"a": 1.0})
    with pytest.raises(ValueError, match="chunk_size"):
        Recorder(tmp_path / "b.mcap", chunk_size=0)
    with pytest.raises(ValueError, match="compression"):
        Recorder(tmp_path / "c.mcap", compression="gzip")


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_register_declares_the_schema(tmp_path, encoding):
    path = tmp_path / "run.mcap"
    schema = {"type": "object", "properties": {"a": {"type": "number"}, "n": {"type": "integer"}},
              "additionalProperties": False}
    with Recorder(path, encoding=encoding) as rec:
        rec.register("/x", schema)
        rec.write("/x", 0.0, {"a": 0, "n": 1})  # 0 is a number: the declared type rules
        rec.write("/x", 0.1, {"a": 0.5})
        with pytest.raises(ValueError, match="'n'"):
            rec.write("/x", 0.2, {"n": 0.5})
        with pytest.raises(ValueError, match="before the first write"):
            rec.register("/x", schema)
        with pytest.raises(ValueError, match="invalid jsonschema"):
            rec.register("/y", {"type": "object", "properties": {"a": {"type": 3}}})
    _, rows = _read_independently(path)
    if encoding == "json":
        assert rows[0][1] == schema
    else:
        assert rows[0][1]["properties"] == schema["properties"]
    for _, s, _, _, obj in rows:
        jsonschema.validate(obj, s)


@pytest.mark.parametrize("background", [False, True], ids=["direct", "writer_thread"])
def test_an_uncaught_exception_still_closes_the_file(tmp_path, background):
    path = tmp_path / "run.mcap"
    script = (
        "from logs.recorder import Recorder\n"
        f"rec = Recorder({str(path)!r}, chunk_size=512, background={background})\n"
        "for k in range(100):\n"
        "    rec.write('/x', k * 0.01, {'k': k})\n"
        "raise KeyboardInterrupt\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "KeyboardInterrupt" in proc.stderr
    run = load_run(path)
    assert not run.partial  # the footer was written at exit
    assert run.table("/x")["k"].tolist() == list(range(100))


def test_a_registered_schema_with_other_types_stays_json(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path) as rec:
        rec.register("/x", {"type": "object", "properties": {"a": {"type": "number"}, "v": {"type": "array"}}})
        rec.write("/x", 0.0, {"a": 1.0, "v": [1, 2]})
        rec.write("/y", 0.0, {"a b": 1.0})  # not a protobuf field name
    run = load_run(path)
    assert run.messages("/x") == [{"a": 1.0, "v": [1, 2]}] and run.messages("/y") == [{"a b": 1.0}]
    with open(path, "rb") as f:
        encodings = {c.topic: c.message_encoding for c in make_reader(f).get_summary().channels.values()}
    assert encodings == {"/x": "json", "/y": "json"}


def test_bad_encoding_is_refused(tmp_path):
    with pytest.raises(ValueError, match="encoding"):
        Recorder(tmp_path / "a.mcap", encoding="cbor")


def _record_mix(rec: Recorder, steps: int) -> None:
    rows = rec.row_writer("/plant/state", ["t", "x", "n"], [float, float, int])
    for k in range(steps):
        rows(k * 0.001, k * 0.001, 0.25 * k, k)
        rec.write("/events", k * 0.001, {"t": k * 0.001, "kind": "tick", "detail": "x" * (k % 7)})
        if k == steps // 2:
            rec.add_metadata("mid", {"k": str(k)})


def test_writer_thread_writes_the_same_file_byte_for_byte(tmp_path):
    """background=True (real-time runs): the same bytes, metadata between chunks included."""
    files = {}
    for background in (False, True):
        path = tmp_path / f"{background}.mcap"
        rec = Recorder(path, chunk_size=4096, metadata={"run": {"controller": "x"}}, background=background)
        _record_mix(rec, 3000)
        rec.close()
        files[background] = path.read_bytes()
    assert files[True] == files[False]
    run = load_run(tmp_path / "True.mcap")
    assert not run.partial and run.table("/plant/state")["n"].tolist() == list(range(3000))


def test_writer_thread_a_failing_run_still_closes_its_log_with_everything(tmp_path):
    path = tmp_path / "failed.mcap"
    with pytest.raises(RuntimeError, match="the run failed"):
        with Recorder(path, chunk_size=2048, background=True) as rec:
            _record_mix(rec, 2500)
            raise RuntimeError("the run failed")
    run = load_run(path)
    assert not run.partial  # summary and footer written: the chunk in progress and the queue too
    assert run.table("/plant/state")["n"].tolist() == list(range(2500))
    assert run.counts()["/events"] == 2500


def test_writer_thread_failure_is_a_clear_error_of_the_run(tmp_path):
    from logs.mcap_writer import ChunkWriteError

    path = tmp_path / "broken.mcap"
    rec = Recorder(path, chunk_size=2048, background=True)
    rec._writer._stream.close()  # the file is gone under the writer thread (as a full disk would fail it)
    with pytest.raises(ChunkWriteError, match=f"writing {path}: the writer thread failed at .*closed file"):
        for k in range(100_000):
            rec.write("/x", k * 0.001, {"k": k, "pad": "y" * 50})
            if k % 100 == 0:
                time.sleep(0.002)
    with pytest.raises(ChunkWriteError):
        rec.close()
    assert rec.closed
