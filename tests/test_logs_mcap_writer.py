"""logs.mcap_writer.ChunkedWriter: the same bytes as mcap's public Writer, read back by mcap's reader."""
from __future__ import annotations

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from logs.mcap_writer import ChunkedWriter

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _script(seed: int):
    """A random sequence of writer calls: channels opened late, chunks cut at random, metadata between."""
    rng = random.Random(seed)
    calls = [("start", "ddmr-hil", "test")]
    schemas = channels = 0
    t = 0
    for _ in range(rng.randint(0, 400)):
        r = rng.random()
        if channels == 0 or r < 0.02:
            schemas += 1
            calls.append(("register_schema", f"s{schemas}", rng.choice(["jsonschema", "protobuf"]),
                          rng.randbytes(rng.randint(0, 40))))
            channels += 1
            calls.append(("register_channel", f"/t{channels}", "json", schemas, {} if rng.random() < 0.5 else {"k": "v"}))
        elif r < 0.05:
            calls.append(("flush",))
        elif r < 0.06:
            calls.append(("add_metadata", f"m{rng.randint(0, 3)}", {"a": str(rng.random())}))
        elif r < 0.07:
            calls.append(("add_attachment", 123, t, f"a{rng.randint(0, 9)}.txt", "text/plain", rng.randbytes(20)))
        else:
            t += rng.choice([0, 0, 1, 10_000_000])
            log = max(t - rng.choice([0, 0, 0, 5]), 0)  # now and then a little back in time
            calls.append(("add_message", rng.randint(1, channels), log, rng.randbytes(rng.randint(0, 90)),
                          log + rng.randint(0, 9), rng.randint(0, 2**32 - 1)))
    calls.append(("finish",))
    return calls


def _run(writer, calls):
    for name, *args in calls:
        getattr(writer, name)(*args)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("seed", range(6))
def test_same_bytes_as_mcaps_writer(seed, compression):
    calls = _script(seed)
    ours, theirs = io.BytesIO(), io.BytesIO()
    _run(ChunkedWriter(ours, compression=compression), calls)
    _run(Writer(theirs, chunk_size=1 << 62, compression=_COMPRESSION[compression]), calls)
    assert ours.getvalue() == theirs.getvalue()


def test_read_back_by_mcaps_seeking_reader_with_its_summary():
    calls = _script(99)
    buf = io.BytesIO()
    _run(ChunkedWriter(buf), calls)
    buf.seek(0)
    reader = make_reader(buf)
    summary = reader.get_summary()
    sent = [c for c in calls if c[0] == "add_message"]
    got = [(m.channel_id, m.log_time, m.data, m.publish_time, m.sequence)
           for _, _, m in reader.iter_messages(log_time_order=False)]
    assert got == [tuple(c[1:]) for c in sent]
    assert summary.statistics.message_count == len(sent)
    assert len(summary.chunk_indexes) == summary.statistics.chunk_count
    # the message indexes point at the messages: reading in log-time order goes through them
    assert sorted(m.log_time for _, _, m in reader.iter_messages()) == sorted(c[2] for c in sent)
