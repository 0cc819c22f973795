"""logs.mcap_writer.ChunkedWriter: the same bytes as mcap's public Writer, read back by mcap's reader."""
from __future__ import annotations

import io
import random
import threading
import time

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from logs.mcap_writer import ChunkedWriter, ChunkWriteError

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


@pytest.mark.parametrize("background", [False, True], ids=["direct", "writer_thread"])
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("seed", range(6))
def test_same_bytes_as_mcaps_writer(seed, compression, background):
    calls = _script(seed)
    ours, theirs = io.BytesIO(), io.BytesIO()
    _run(ChunkedWriter(ours, compression=compression, background=background), calls)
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


class _Stream(io.BytesIO):
    """A file that can be held (each write waits for ``go``) or fail after ``fail_after`` writes."""

    def __init__(self, fail_after: int | None = None):
        super().__init__()
        self.go = threading.Event()
        self.go.set()
        self.fail_after = fail_after
        self.writes = 0
        self.writer_threads: set[str] = set()

    def write(self, data):
        self.go.wait()
        self.writes += 1
        self.writer_threads.add(threading.current_thread().name)
        if self.fail_after is not None and self.writes > self.fail_after:
            raise OSError(28, "No space left on device")
        return super().write(data)


def _messages(writer, channel, t0, n, size=200):
    for i in range(n):
        writer.add_message(channel, t0 + i, bytes([i % 251]) * size, t0 + i, i)


def _open(writer):
    writer.start("p", "l")
    return writer.register_channel("/a", "json", writer.register_schema("s", "jsonschema", b"{}"))


def test_writer_thread_writes_a_handed_chunk_at_once_without_further_calls():
    stream = _Stream()
    writer = ChunkedWriter(stream, background=True)
    ch = _open(writer)
    _messages(writer, ch, 0, 50)
    writer.flush()
    deadline = time.monotonic() + 10
    while writer.durable_messages < 50 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert writer.durable_messages == 50 == writer.handed_messages
    # the file so far is read by mcap's stream reader up to that chunk: a killed run keeps it
    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    from mcap.exceptions import EndOfFile
    got = []
    try:
        for record in StreamReader(io.BytesIO(stream.getvalue())).records:
            if isinstance(record, Message):
                got.append(record.sequence)
    except EndOfFile:
        pass
    assert got == list(range(50))
    assert threading.current_thread().name not in stream.writer_threads  # the caller never wrote
    writer.finish()


def test_writer_thread_behind_holds_the_caller_then_writes_everything():
    stream = _Stream()
    writer = ChunkedWriter(stream, background=True, max_pending=4)
    ch = _open(writer)
    stream.go.clear()  # the disk stalls: the writer thread is stuck in its first write
    handed = []

    def produce():
        for k in range(20):
            _messages(writer, ch, 1000 * k, 10)
            writer.flush()  # two tasks: the chunk and the stream's flush
            handed.append(k)

    producer = threading.Thread(target=produce)
    producer.start()
    time.sleep(0.5)
    assert 0 < len(handed) < 20  # bounded: the caller waits for the writer, memory does not grow
    held = len(handed)
    time.sleep(0.2)
    assert len(handed) == held
    stream.go.set()
    producer.join(10)
    assert handed == list(range(20))
    writer.finish()
    reader = make_reader(io.BytesIO(stream.getvalue()))
    assert [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)] == [
        1000 * k + i for k in range(20) for i in range(10)]
    assert reader.get_summary().statistics.chunk_count == 20


def test_writer_thread_failure_is_raised_in_the_callers_thread():
    stream = _Stream(fail_after=4)  # magic, header, schema-less start, then the chunks fail
    writer = ChunkedWriter(stream, background=True)
    ch = _open(writer)
    with pytest.raises(ChunkWriteError, match="No space left on device") as err:
        for k in range(200):
            _messages(writer, ch, 1000 * k, 5)
            writer.flush()
            time.sleep(0.002)
    assert "writer thread failed at write chunk" in str(err.value)
    assert err.value.exit_status == 1  # a failed run, not bad input
    with pytest.raises(ChunkWriteError):
        writer.finish()  # the thread is stopped all the same
    assert not any(t.name.startswith("mcap writer") and t.is_alive() for t in threading.enumerate())
