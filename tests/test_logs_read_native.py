"""The reader's C path (logs/read_native.c) against its pure-Python twin and mcap's own reader.

Every file here is read twice, DDMR_HIL_NATIVE=on and =off: the same topics, counts, log times,
columns (dtype, shape, bytes; object columns by value) and the same LogError, on a real run's log,
on rows of every odd layout the C decoder hands back, and on truncated and corrupted files.
"""
from __future__ import annotations

import contextlib
import math
import os
import struct
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

import logs.reader as reader
from logs.metrics import USED_FIELDS, compute_metrics
from logs.protorow import RowCodec
from logs.reader import LogError, load_run
from logs.recorder import Recorder

REPO = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def native(mode: str):
    old = os.environ.get("DDMR_HIL_NATIVE")
    os.environ["DDMR_HIL_NATIVE"] = mode
    try:
        yield
    finally:
        if old is None:
            del os.environ["DDMR_HIL_NATIVE"]
        else:
            os.environ["DDMR_HIL_NATIVE"] = old


def _frozen(columns: dict) -> dict:
    return {n: (str(c.dtype), c.shape, list(c) if c.dtype == object else c.tobytes()) for n, c in columns.items()}


def _outcome(path, wants=(None,)) -> dict | tuple:
    """What the reader makes of a file: its LogError, or every topic's tables for each of wants."""
    try:
        run = load_run(path, check_version=False)
    except LogError as exc:
        return ("load_run", str(exc))
    out: dict = {"partial": run.partial, "counts": run.counts(), "topics": run.topics,
                 "log_ns": {n: run._topics[n].log_ns.tobytes() for n in run.topics}}
    for topic in run.topics:
        for want in wants:
            try:
                out[topic, want] = _frozen(run.table(topic, want))
            except LogError as exc:
                out[topic, want] = ("table", str(exc))
            run._tables.clear()
    return out


def _both(path, wants=(None,)):
    with native("off"):
        assert reader.native_module() is None
        python = _outcome(path, wants)
    with native("on"):
        assert reader.native_module() is not None
        compiled = _outcome(path, wants)
    return python, compiled


@pytest.fixture(scope="module")
def real_log(tmp_path_factory):
    """A real run over the full stack, with faults: events, CRC failures and gaps are in it."""
    import tomllib

    from hil.runner import run_scenario
    from hil.scenario import parse_scenario

    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = 6.0
    data["faults"] = {"seed": 3, "frames": [{"frames": ["TorqueCommand"], "corrupt": 0.05, "drop": 0.02}]}
    data["events"] = [{"t": 3.0, "set": {"scale_friction": 1.5}}]
    res = run_scenario(parse_scenario(data, path="native.toml"), out_dir=tmp_path_factory.mktemp("native") / "run",
                       gcs=None)
    assert res.ok, res.error
    return res.mcap_path


def test_a_real_log_reads_the_same_columns_natively_in_python_and_on_the_plain_path(real_log):
    python, compiled = _both(real_log, wants=(None, ("t", "x*", "kind", "direction", "nope")))
    assert compiled == python
    with native("on"):
        run = load_run(real_log)
        assert set(run.tables({t: USED_FIELDS.get(t) for t in run.topics if t in USED_FIELDS})) <= set(run.topics)
        for topic in run.topics:
            if run._topics[topic].codec is None:
                continue  # Foxglove's nested messages: the Python path only
            plain = load_run(real_log).table(topic, batched=False)
            assert _frozen(run.table(topic)) == _frozen(plain), topic
            fields = USED_FIELDS.get(topic)
            if fields:
                got = run.table(topic, fields)
                assert _frozen(got) == _frozen({n: c for n, c in plain.items() if n in got}), topic
        metrics = compute_metrics(run)
    with native("off"):
        assert compute_metrics(load_run(real_log)) == metrics
    assert metrics["bus"]["crc_failures"] > 0 and metrics["events"]


def test_every_message_is_the_one_mcaps_own_reader_reads(real_log):
    """Topic, log time and bytes of every message, against mcap.reader.make_reader; and each
    protobuf row's columns against the protobuf runtime's decoding of mcap's bytes."""
    expected = defaultdict(list)
    with open(real_log, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            expected[channel.topic].append((message.log_time, bytes(message.data)))
    assert sum(map(len, expected.values())) > 5000
    for mode in ("on", "off"):
        with native(mode):
            run = load_run(real_log)
            got = {topic: list(zip(run._topics[topic].log_ns, run._data(run._topics[topic])))
                   for topic in run.topics}
            assert {t: m for t, m in got.items() if m} == dict(expected), mode
            for topic in ("/plant/state", "/can/raw", "/drive/status"):
                cls = run._topics[topic].codec.message_class
                rows = [dict((f.name, v) for f, v in cls.FromString(data).ListFields()) for _, data in expected[topic]]
                table = run.table(topic)
                for name in run.schema(topic)["properties"]:
                    values = [r.get(name) for r in rows]
                    col = table[name]
                    if col.dtype == np.float64:
                        values = [math.nan if v is None or not math.isfinite(v) else float(v) for v in values]
                        assert np.array_equal(col, np.array(values), equal_nan=True), (mode, topic, name)
                    else:
                        assert col.tolist() == values, (mode, topic, name)


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    return bytes(out + bytes([n]))


def test_rows_the_c_decoder_hands_back_read_as_the_python_path_reads_them(tmp_path):
    codec = RowCodec("ddmr_hil.Odd", {"t": float, "n": int, "ok": bool, "s": str, "u": str})
    cls = codec.message_class
    full = lambda k: codec.pack({"t": k * 0.1, "n": k - 5, "ok": k % 2 == 0, "s": "tx" if k % 3 else "ré", "u": "x"})  # noqa: E731
    tag = {name: _varint(((i + 1) << 3) | (1 if kind in (float, int) else 0 if kind is bool else 2))
           for i, (name, kind) in enumerate(codec.kinds.items())}
    odd = [
        cls(t=math.nan, n=1, ok=True, s="a", u="x").SerializeToString(),  # a NaN: None, then NaN
        cls(t=math.inf, n=1, ok=True, s="a", u="x").SerializeToString(),
        cls(t=1.0, ok=True, s="a", u="x").SerializeToString(),  # an integer left out: float64 column
        cls(t=1.0, n=2, s="a", u="x").SerializeToString(),  # a boolean left out
        cls(t=1.0, n=2, ok=False, u="x").SerializeToString(),  # a string left out: None
        cls(n=3, ok=True, s="b", u="y").SerializeToString(),  # a float left out: NaN
        tag["s"] + b"\x01z" + full(2),  # a field twice, another order: the runtime's last value
        full(3)[:-3] + tag["u"] + b"\x81\x00x",  # an overlong length varint
        full(5).replace(tag["ok"] + b"\x00", tag["ok"] + b"\x02"),  # a bool of 2: True
        full(9) + _varint((9 << 3) | 1) + struct.pack("<d", 2.5),  # an unknown field
        full(6)[:-1] + b"\xff",  # invalid UTF-8 (the runtime reads bytes)
        tag["u"] + b"\x03\xe2\x82\xac" + full(7)[:-3],  # non-ASCII, first
    ]
    assert tag["ok"] + b"\x02" in odd[8] and odd[8] != full(5)
    path = tmp_path / "odd.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=300)
        w.start(profile="ddmr-hil")
        w.add_metadata("run", {"schema_version": "1"})
        sid = w.register_schema(codec.full_name, "protobuf", codec.schema_data)
        # /odd: every odd row; /kept: those that leave every field in every row (integer and boolean columns)
        for topic, rows in (("/odd", odd), ("/kept", odd[6:])):
            cid = w.register_channel(topic, "protobuf", sid)
            messages = [full(k) for k in range(30)]
            for i, data in enumerate(rows):
                messages.insert(3 + 2 * i, data)
            for k, data in enumerate(messages):
                w.add_message(cid, 1000 * k, data, 1000 * k)
        w.finish()
    python, compiled = _both(path, wants=(None, ("n", "s"), ("ok",), ("nope",)))
    assert compiled == python
    table = python["/odd", None]
    assert table["n"][0] == "float64" and table["ok"][0] == "float64" and table["s"][0] == "object"
    assert python["/kept", None]["n"][0] == "int64" and python["/kept", None]["ok"][0] == "bool"
    with native("on"):
        run = load_run(path)
        s = run.table("/odd")["s"]
        assert None in list(s) and b"x\xff"[1:] not in list(s)
        assert sum(isinstance(v, bytes) for v in run.table("/odd")["u"]) == 1  # the invalid UTF-8 row


def _recording(path, compression="zstd"):
    with Recorder(path, chunk_size=400, compression=compression) as rec:
        for k in range(60):
            t = k * 0.01
            rec.write("/plant/state", t, {"t": t, "x": math.sin(t), "step": k, "ok": k % 3 != 0})
            rec.write("/events", t, {"t": t, "kind": "tick" if k % 5 else "tock", "detail": f"{k}"})
            if k % 7 == 0:
                rec.write("/late", t, {"t": t, "v": float(k)})
    return path


def _records(data: bytes):
    """(opcode, offset, length) of the file's top-level records."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((data[pos], pos, 9 + n))
        pos += 9 + n
    return out


def test_truncated_files_read_the_same_both_ways(tmp_path):
    data = _recording(tmp_path / "whole.mcap").read_bytes()
    cuts = sorted({*range(0, len(data), max(1, len(data) // 40)), len(data) - 1, len(data) - 30})
    for cut in cuts:
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[:cut])
        python, compiled = _both(path)
        assert compiled == python, cut


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_corrupt_files_read_the_same_both_ways(tmp_path, compression):
    """Bytes flipped all over the file; for uncompressed chunks also with their CRCs zeroed, so that
    the damage reaches the record scans (a torn record, a foreign opcode, an unknown channel)."""
    data = bytearray(_recording(tmp_path / "whole.mcap", compression).read_bytes())
    variants = [bytes(data)]
    if compression == "none":
        unchecked = bytearray(data)
        for opcode, offset, _ in _records(data):
            if opcode == 0x06:  # chunk: start, end, uncompressed size (8 each), then the CRC
                unchecked[offset + 9 + 24:offset + 9 + 28] = b"\0\0\0\0"
        variants.append(bytes(unchecked))
    seen_errors = set()
    for base in variants:
        step = max(1, len(base) // 60)
        for at in range(8, len(base), step):
            for flip in (0xFF, 0x01):
                damaged = bytearray(base)
                damaged[at] ^= flip
                path = tmp_path / "bad.mcap"
                path.write_bytes(bytes(damaged))
                python, compiled = _both(path)
                assert compiled == python, (at, flip)
                if isinstance(python, tuple):
                    seen_errors.add(python[1].split(": ", 1)[1][:20])
    assert len(seen_errors) >= 2  # the damage was seen, in more than one way


def test_native_off_on_and_the_build_line():
    from logs import read_native

    with native("off"):
        assert read_native.module() is None and "pure Python" in read_native.build()
    with native("on"):
        mod = read_native.module(build=True)
        assert mod is not None and "C extension" in read_native.build()
        assert mod.index_chunk(b"") == {}
        assert mod.index_chunk(b"\x05" + struct.pack("<Q", 21) + bytes(21)) is None  # a message too short
        assert mod.decode_rows(b"", 1, (), [], 0, {}) == (0, [])
