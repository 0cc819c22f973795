"""Reader: tables as numpy columns, and a clear LogError for every bad file."""
from __future__ import annotations

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from logs.reader import LogError, load_run
from logs.recorder import Recorder


def _small_run(path, n=50):
    with Recorder(path, chunk_size=1024) as rec:
        for k in range(n):
            t = k * 0.02
            rec.write("/plant/state", t, {"t": t, "x": 2.0 * t, "step": k, "ok": k % 2 == 0})
            rec.write("/events", t, {"t": t, "kind": f"e{k}", "detail": "{}"})
    return path


def test_table_columns_types_and_order(tmp_path):
    run = load_run(_small_run(tmp_path / "r.mcap"))
    assert not run.partial
    assert run.topics == ["/plant/state", "/events"]
    assert run.counts() == {"/plant/state": 50, "/events": 50}
    table = run.table("/plant/state")
    assert set(table) == {"t", "x", "step", "ok", "log_time"}
    assert table["x"].dtype == np.float64 and np.allclose(table["x"], 2.0 * 0.02 * np.arange(50))
    assert table["step"].dtype == np.int64 and table["step"].tolist() == list(range(50))
    assert table["ok"].dtype == bool and table["ok"].tolist() == [k % 2 == 0 for k in range(50)]
    assert np.allclose(table["log_time"], table["t"], rtol=0, atol=1e-9)
    kinds = run.table("/events")["kind"]
    assert kinds.dtype == object and kinds[7] == "e7"
    assert run.schema("/plant/state")["properties"]["step"] == {"type": "integer"}


def test_rows_come_in_log_time_order_even_if_the_file_is_not(tmp_path):
    # A foreign writer may interleave out of order; the Recorder never does.
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start(profile="other")
        w.add_metadata("run", {"schema_version": "1"})
        sid = w.register_schema("s", "jsonschema", b'{"type":"object","properties":{"k":{"type":"integer"}}}')
        cid = w.register_channel("/x", "json", sid)
        for k, t in enumerate([3, 1, 2, 0]):
            w.add_message(cid, t * 1000, f'{{"k":{k}}}'.encode(), t * 1000)
        w.finish()
    table = load_run(path).table("/x")
    assert table["k"].tolist() == [3, 1, 2, 0]
    assert table["log_time"].tolist() == [0.0, 1e-6, 2e-6, 3e-6]


def test_missing_file_is_a_log_error(tmp_path):
    path = tmp_path / "nope.mcap"
    with pytest.raises(LogError, match="no such recording") as info:
        load_run(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("content", [b"", b"hello, this is a CSV file\n1,2,3\n", b"\x89PNG\r\n\x1a\n" + b"\0" * 64])
def test_a_file_that_is_not_mcap_is_a_log_error(tmp_path, content):
    path = tmp_path / "fake.mcap"
    path.write_bytes(content)
    with pytest.raises(LogError, match="not an MCAP") as info:
        load_run(path)
    assert str(path) in str(info.value)


def test_a_directory_is_a_log_error(tmp_path):
    with pytest.raises(LogError, match="directory"):
        load_run(tmp_path)


def test_missing_channels_are_named(tmp_path):
    run = load_run(_small_run(tmp_path / "r.mcap"))
    run.require("/plant/state", "/events")
    with pytest.raises(LogError) as info:
        run.require("/plant/state", "/controller/state", "/reference")
    text = str(info.value)
    assert "/controller/state" in text and "/reference" in text and "missing channels" in text
    assert "missing channels /controller/state, /reference;" in text  # not /plant/state
    with pytest.raises(LogError, match="/can/raw"):
        run.table("/can/raw")


def _with_run_metadata(path, run_meta):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ddmr-hil")
        if run_meta is not None:
            w.add_metadata("run", run_meta)
        sid = w.register_schema("x", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, 0, b'{"a":1.0}', 0)
        w.finish()
    return path


@pytest.mark.parametrize("meta, words", [
    ({"schema_version": "0"}, "older log schema 0"),
    ({"schema_version": "7"}, "newer than this reader"),
    ({"controller": "x"}, "no schema_version"),
    (None, "no schema_version"),
    ({"schema_version": "one"}, "not an integer"),
])
def test_another_schema_version_is_a_log_error(tmp_path, meta, words):
    path = _with_run_metadata(tmp_path / "old.mcap", meta)
    with pytest.raises(LogError, match=words) as info:
        load_run(path)
    assert str(path) in str(info.value)
    assert load_run(path, check_version=False).table("/x")["a"].tolist() == [1.0]


def test_a_corrupt_chunk_in_a_complete_file_is_a_log_error(tmp_path):
    path = tmp_path / "r.mcap"
    with Recorder(path, chunk_size=1 << 20, compression="none", encoding="json") as rec:  # bytes to find
        for k in range(200):
            rec.write("/x", k * 0.01, {"k": k, "name": "abcdefgh"})
    data = bytearray(path.read_bytes())
    at = data.index(b'"k":100')
    data[at + 5] = ord("9")  # still valid JSON: only the chunk CRC can tell
    path.write_bytes(bytes(data))
    with pytest.raises(LogError, match="corrupt chunk") as info:
        load_run(path)
    assert str(path) in str(info.value)


def test_iter_messages_merges_topics_in_log_time_order(tmp_path):
    path = tmp_path / "r.mcap"
    with Recorder(path, chunk_size=256) as rec:
        for k in range(30):
            rec.write("/a", k * 0.1, {"k": k})
            if k % 3 == 0:
                rec.write("/b", k * 0.1 + 0.05, {"k": k})
    run = load_run(path)
    merged = list(run.iter_messages())
    assert len(merged) == 30 + 10
    times = [t for _, t, _ in merged]
    assert times == sorted(times)
    assert [(n, m["k"]) for n, _, m in merged[:4]] == [("/a", 0), ("/b", 0), ("/a", 1), ("/a", 2)]
    only_b = list(run.iter_messages(["/b"]))
    assert [m["k"] for _, _, m in only_b] == list(range(0, 30, 3))
    with pytest.raises(LogError, match="/c"):
        list(run.iter_messages(["/c"]))


def test_a_log_in_the_earlier_json_format_reads_as_the_protobuf_one(tmp_path):
    # tests/data/json_run_v0.1.mcap: a 2 s run of logs.synthetic (every topic of the contract)
    # written by the Recorder of the JSON era (JSON messages, a jsonschema per channel). Its
    # messages, read by mcap's reader and json alone, are written again by today's Recorder
    # (protobuf); our reader must give the same dicts and columns for both files.
    import json
    from pathlib import Path

    from mcap.reader import make_reader

    from logs.recorder import Recorder

    old = Path(__file__).parent / "data" / "json_run_v0.1.mcap"
    new = tmp_path / "new.mcap"
    with open(old, "rb") as f:
        reader = make_reader(f)
        assert {c.message_encoding for c in reader.get_summary().channels.values()} == {"json"}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        with Recorder(new, metadata=metadata) as rec:
            for _, channel, message in reader.iter_messages(log_time_order=False):
                rec.write(channel.topic, message.log_time / 1e9,
                          {k: (float("nan") if v is None else v) for k, v in json.loads(message.data).items()})
    with open(new, "rb") as f:
        assert {c.message_encoding for c in make_reader(f).get_summary().channels.values()} == {"protobuf"}
    a, b = load_run(old), load_run(new)
    assert a.topics == b.topics and a.counts() == b.counts() and a.metadata == b.metadata
    for topic in a.topics:
        assert a.messages(topic) == b.messages(topic), topic
        ta, tb = a.table(topic), b.table(topic)
        assert list(ta) == list(tb), topic
        for name in ta:
            assert ta[name].dtype == tb[name].dtype and ta[name].tolist() == tb[name].tolist(), (topic, name)
    assert [r for r in a.iter_messages()] == [r for r in b.iter_messages()]
