"""Recorder.row_writer / encoded_writer: the bytes write() writes, through the C extension and its Python twin.

Each test writes the same calls three ways: write() with dicts, row writers on
the pure-Python channel state (native=False) and on the C one
(logs._row_native, native=True: built here if needed), and compares the
files byte for byte, then reads them back with mcap's own reader.
"""
from __future__ import annotations

import math
import random

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from logs.reader import load_run
from logs.recorder import Recorder
from logs.rowwriter import PyChannelState, channel_state_class

KINDS = {"/plant/state": {"t": float, "x": float, "y": float, "n": int, "ok": bool},
         "/can/raw": {"t": float, "arbitration_id": int, "is_fd": bool, "data": str, "sender": str, "dlc": int,
                      "direction": str},
         "/wide": {f"f{i:02d}": float for i in range(20)}}  # field numbers past 15: two-byte tags


@pytest.fixture(scope="module", autouse=True)
def _native_built():
    # the C extension is part of what is tested: build it (once) whatever DDMR_HIL_NATIVE says
    mp = pytest.MonkeyPatch()
    mp.setenv("DDMR_HIL_NATIVE", "on")
    try:
        assert channel_state_class(True) is not PyChannelState
        yield
    finally:
        mp.undo()


def _value(rng: random.Random, kind: type):
    if kind is float:
        return rng.choice([0.0, -0.0, 1.5, -2.25e-300, 1e308, rng.uniform(-1e3, 1e3), rng.gauss(0, 1)])
    if kind is int:
        return rng.choice([0, 1, -1, 2**63 - 1, -2**63, rng.randint(-10**12, 10**12)])
    if kind is bool:
        return rng.random() < 0.5
    return rng.choice(["", "tx", "rx", "plant", "héllo wörld ✓", "x" * 200, rng.randbytes(8).hex()])


def _script(seed: int, *, nonfinite: bool = True):
    """(topic, t, row) calls on several topics, times not decreasing per topic."""
    rng = random.Random(seed)
    t = {topic: 0.0 for topic in KINDS}
    calls = []
    for _ in range(rng.randint(200, 900)):
        topic = rng.choice(list(KINDS))
        t[topic] += rng.choice([0.0, 0.01, 0.001, 1e-9, 0.5e-9, 1.5e-9])
        row = {name: _value(rng, kind) for name, kind in KINDS[topic].items()}
        if nonfinite and rng.random() < 0.05:
            floats = [n for n, k in KINDS[topic].items() if k is float]
            row[rng.choice(floats)] = rng.choice([math.nan, math.inf, -math.inf])
        calls.append((topic, t[topic], row))
    return calls


def _write(path, calls, how: str, *, chunk_size: int = 2048, sinks=()):
    with Recorder(path, chunk_size=chunk_size, native=how == "native", sinks=sinks) as rec:
        writers = {}
        for topic, t, row in calls:
            if how == "write":
                rec.write(topic, t, row)
                continue
            w = writers.get(topic)
            if w is None:
                w = writers[topic] = rec.row_writer(topic, list(KINDS[topic]), list(KINDS[topic].values()))
            w(t, *row.values())
        counts = rec.nonfinite_counts(), rec.counts()
    return path.read_bytes(), counts


def _records(path, decode: bool = True):
    """(topic, log time, publish time, sequence, data, fields) of each message, by mcap's reader."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        if decode:
            out = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data,
                    {fd.name: v for fd, v in dec.ListFields()}) for _, ch, m, dec in reader.iter_decoded_messages(log_time_order=False)]
        else:
            out = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data, None)
                   for _, ch, m in reader.iter_messages(log_time_order=False)]
        summary = reader.get_summary()
    return out, summary


@pytest.mark.parametrize("seed", range(5))
def test_row_writers_write_the_bytes_write_writes(tmp_path, seed):
    calls = _script(seed)
    files = {how: _write(tmp_path / f"{how}.mcap", calls, how) for how in ("write", "python", "native")}
    assert files["python"] == files["write"]  # the whole file, and the non-finite and message counts
    assert files["native"] == files["write"]
    records, summary = _records(tmp_path / "native.mcap")
    assert len(records) == len(calls) == summary.statistics.message_count
    nonfinite = 0
    for (topic, t, row), (r_topic, log, pub, _seq, _data, decoded) in zip(calls, records):
        assert (r_topic, log, pub) == (topic, round(t * 1e9), round(t * 1e9))
        for name, value in row.items():
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(decoded[name])
            else:
                assert decoded[name] == value
        nonfinite += sum(1 for v in row.values() if isinstance(v, float) and not math.isfinite(v))
    assert sum(files["native"][1][0].values()) == nonfinite
    # per topic, sequences count from 0 as write() numbers them
    for topic in KINDS:
        seqs = [r[3] for r in records if r[0] == topic]
        assert seqs == list(range(len(seqs)))


def test_values_not_of_their_exact_kind_go_the_way_write_takes_them(tmp_path):
    # an int for a float field, numpy scalars: write() writes them through the protobuf runtime
    calls = [("/plant/state", 0.0, {"t": 0.0, "x": 1.0, "y": 2.0, "n": 3, "ok": False}),  # (write() takes kinds from it)
             ("/plant/state", 0.01, {"t": 0.01, "x": 1, "y": np.float64(2.5), "n": np.int64(-3), "ok": np.bool_(True)}),
             ("/plant/state", 0.02, {"t": 0.02, "x": float("nan"), "y": np.float32("inf"), "n": 3, "ok": True})]
    files = {how: _write(tmp_path / f"{how}.mcap", calls, how) for how in ("write", "python", "native")}
    assert files["python"] == files["write"] and files["native"] == files["write"]
    assert files["native"][1][0] == {"/plant/state": 2}
    rows = load_run(tmp_path / "native.mcap").messages("/plant/state")
    assert rows[1] == {"t": 0.01, "x": 1.0, "y": 2.5, "n": -3, "ok": True}


@pytest.mark.parametrize("native", [False, True])
def test_errors_are_writes_errors(tmp_path, native):
    rec = Recorder(tmp_path / "e.mcap", native=native)
    w = rec.row_writer("/plant/state", ["t", "x"], [float, float])
    w(1.0, 1.0, 2.0)
    with pytest.raises(ValueError, match=r"topic '/plant/state': field 'x' = 'oops' \(str\) but the schema says number"):
        w(1.5, 1.5, "oops")
    with pytest.raises(ValueError, match=r"sim_time 0.5 s is before the previous message's 1.0 s"):
        w(0.5, 0.5, 1.0)
    with pytest.raises(ValueError, match=r"sim_time must be a finite number of seconds, got nan"):
        w(math.nan, 0.5, 1.0)
    with pytest.raises(ValueError, match=r"a row of 1 values, but the channel has 2 fields \(t, x\)"):
        w(2.0, 2.0)
    with pytest.raises(ValueError, match=r"row_writer fields .* are not the channel's"):
        rec.row_writer("/plant/state", ["t", "y"], [float, float])
    with pytest.raises(ValueError, match=r"kind <class 'list'> is not one of float, int, bool, str"):
        rec.row_writer("/other", ["t"], [list])
    e = rec.encoded_writer("/blob", schema_name="b", schema_data=b"", schema_encoding="jsonschema",
                           message_encoding="json")
    e(1.0, b"{}")
    with pytest.raises(ValueError, match=r"topic '/blob': sim_time 0.5 s is before"):
        e(0.5, b"{}")
    rec.close()
    with pytest.raises(ValueError, match=r"recorder for .*e.mcap is closed"):
        w(3.0, 3.0, 1.0)
    with pytest.raises(ValueError, match=r"is closed"):
        e(3.0, b"{}")
    run = load_run(tmp_path / "e.mcap")
    assert run.messages("/plant/state") == [{"t": 1.0, "x": 2.0}] and not run.partial


def test_a_row_writer_never_called_leaves_no_channel(tmp_path):
    with Recorder(tmp_path / "n.mcap", native=True) as rec:
        rec.row_writer("/never", ["t"], [float])
        rec.write("/used", 0.0, {"t": 0.0})
        assert rec.counts() == {"/used": 1}
    _, summary = _records(tmp_path / "n.mcap")
    assert [c.topic for c in summary.channels.values()] == ["/used"]


class _Sink:
    def __init__(self):
        self.got: list[tuple[str, bytes, int]] = []

    def open(self, topic, schema_name, schema_encoding, schema_data, message_encoding):
        return lambda data, log_ns: self.got.append((topic, bytes(data), log_ns))


def test_live_sinks_and_encoded_messages(tmp_path):
    calls = _script(7, nonfinite=False)
    outs = {}
    for how in ("write", "python", "native"):
        sink = _Sink()
        path = tmp_path / f"{how}.mcap"
        with Recorder(path, chunk_size=512, native=how == "native", sinks=[sink]) as rec:
            writers = {}
            t_enc = 0.0  # /enc's own time, not decreasing
            for i, (topic, t, row) in enumerate(calls):
                t_enc = max(t_enc, t)
                if how == "write":
                    rec.write(topic, t, row)
                    if i % 7 == 0:
                        rec.write_encoded("/enc", t_enc, bytes([i % 256]) * (i % 5), schema_name="E", schema_data=b"x")
                    continue
                if topic not in writers:
                    writers[topic] = rec.row_writer(topic, list(KINDS[topic]), list(KINDS[topic].values()))
                writers[topic](t, *row.values())
                if i % 7 == 0:
                    if "/enc" not in writers:
                        writers["/enc"] = rec.encoded_writer("/enc", schema_name="E", schema_data=b"x")
                    writers["/enc"](t_enc, bytes([i % 256]) * (i % 5))
            durable, total = rec.durable_count, sum(rec.counts().values())
        outs[how] = (path.read_bytes(), sink.got)
        assert 0 < durable < total  # complete chunks were flushed on the way
    assert outs["python"] == outs["write"] and outs["native"] == outs["write"]
    records, _ = _records(tmp_path / "native.mcap", decode=False)
    assert [(r[0], r[4], r[1]) for r in records] == outs["native"][1]  # the sink saw every message as written


def test_foxglove_pose_packers_in_c_write_the_python_packers_bytes():
    # logs.scene records /tf and /pose/* with these; tests/test_foxglove.py checks the Python
    # packer against foxglove-sdk's own encode
    from logs.rowwriter import native_choice
    from logs.scene import _Packer

    _, native = native_choice(True)
    packer = _Packer()
    rng = random.Random(3)
    times = [0.0, 1e-9, 0.5e-9, 1.5e-9, 0.01, 59.99, 1e6 + 0.123456789, 4e9]
    for t in times + [rng.uniform(0, 1e4) for _ in range(300)]:
        x, y, psi = rng.uniform(-1e3, 1e3), rng.choice([0.0, -0.0, rng.gauss(0, 5)]), rng.uniform(-10, 10)
        assert native.pose_in_frame(t, x, y, psi) == packer.pose_in_frame(t, x, y, psi)
        assert native.frame_transform(t, x, y, psi) == packer.frame_transform(t, x, y, psi)
    with pytest.raises(ValueError, match=r"time must be a float >= 0 s, got -1.0"):
        native.pose_in_frame(-1.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("native", [False, True])
def test_a_negative_wall_time_is_an_error_naming_the_topic(tmp_path, native):
    with Recorder(tmp_path / "w.mcap", native=native) as rec:
        rec.write("/x", 0.0, {"t": 0.0}, wall_time=1.0)
        with pytest.raises(ValueError, match=r"topic '/x': log time 1000000000 ns and publish time -1000000000 ns"):
            rec.write("/x", 1.0, {"t": 1.0}, wall_time=-1.0)
        assert rec.counts() == {"/x": 1}
