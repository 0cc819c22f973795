"""A chunked MCAP writer for the Recorder's rate: one struct.pack per message.

mcap's ``Writer.add_message`` builds a ``Message`` dataclass and writes it
field by field through a ``RecordBuilder``: 4-5 us a message here, which at a
dozen messages a control step was the recorder's largest cost. This writer
assembles each chunk's records itself (a Message record is one
``struct.pack`` of its 31-byte head, then the data) and serializes everything
else (header, schemas, channels, chunks, message indexes, metadata,
attachments, statistics, summary, footer) with mcap's own record classes.

Its output is the MCAP that ``mcap.writer.Writer(stream, chunk_size=<never
reached>, compression=...)`` writes for the same calls, byte for byte:
tests/test_logs_mcap_writer.py writes both on random inputs and compares the
files, and reads this writer's file back with mcap's seeking reader
(summary, indexes, CRCs). The caller cuts chunks (``flush``); there is no
size limit of its own.

``background=True`` moves every stream operation (compression, file writes,
flushes) to one writer thread, in call order: the caller's thread only appends
records and hands each finished chunk over (a copy of its bytes and its message
index), so a real-time loop never waits for zstd or the disk (a chunk's
compression and write took up to 1.4 ms in the 1 kHz loop). The bytes are the
same as without it. A chunk handed over is written and flushed at once, not
held; a full queue (``max_pending`` chunks) makes the caller wait (bounded
memory); an error of the writer thread is raised, as
:class:`ChunkWriteError`, by the caller's next call to the writer and by
``finish``.
"""
from __future__ import annotations

import queue
import struct
import threading
import zlib
from typing import Any, BinaryIO, Callable

from ddmr_errors import RunFailedError
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata,
    MetadataIndex, Schema, Statistics, SummaryOffset,
)

__all__ = ["ChunkWriteError", "ChunkedWriter", "MAGIC", "MESSAGE_HEAD"]

MAGIC = b"\x89MCAP0\r\n"
MESSAGE_HEAD = _MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_LENGTH_BASE = _MESSAGE_HEAD.size - 9  # the record length counts what follows opcode and length
_FOOTER_HEAD = struct.Struct("<BQQQ")


def _compressor(compression: str):
    if compression == "zstd":
        import zstandard

        # one compressor for the writer's life: zstandard.compress makes a new context per call
        # (~290 us a 64 KB chunk against ~160 reused, measured), for the same bytes (level 3)
        return zstandard.ZstdCompressor().compress
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress
    if compression in ("", "none"):
        return None
    raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")


class ChunkWriteError(RunFailedError, OSError):
    """The writer thread of a ``background`` ChunkedWriter failed (a full disk, a closed
    stream): what it was writing and why; nothing after it reaches the file. A run that
    meets it has failed (exit status 1), as one whose disk fills without the thread would."""


_STOP = object()  # the writer thread's last task


class _WriterThread:
    """Runs a ChunkedWriter's stream tasks in order on one daemon thread (daemon: a
    recorder closed by its finalizer at interpreter exit still finds it running)."""

    def __init__(self, name: str, max_pending: int):
        self.tasks: queue.Queue = queue.Queue(maxsize=max_pending)
        self.error: BaseException | None = None
        self.failed_at = ""
        self.thread = threading.Thread(target=self._work, name=name, daemon=True)
        self.thread.start()

    def _work(self) -> None:
        tasks = self.tasks
        while True:
            task = tasks.get()
            if task is _STOP:
                return
            if self.error is not None:
                continue  # after a failure nothing more is written (the caller is told)
            fn, args = task
            try:
                fn(*args)
            except BaseException as e:  # noqa: BLE001 - handed to the caller's thread
                self.error, self.failed_at = e, fn.__name__.strip("_").replace("_", " ")

    def submit(self, fn: Callable[..., Any], args: tuple) -> None:
        self.tasks.put((fn, args))  # blocks while max_pending tasks wait: the back-pressure

    def stop(self) -> None:
        if self.thread.is_alive():
            self.tasks.put(_STOP)
            self.thread.join()


class ChunkedWriter:
    """Write one MCAP file: chunks of messages, indexes and a summary.

    The calls mirror ``mcap.writer.Writer`` (start, register_schema,
    register_channel, add_message, add_metadata, add_attachment, flush,
    finish). ``flush`` writes the chunk in progress (if it holds a message)
    and flushes the stream. Call it from one thread. ``background``: the
    stream is written by a writer thread (see the module docstring), at most
    ``max_pending`` chunks and records waiting for it.
    """

    def __init__(self, stream: BinaryIO, compression: str = "zstd", *, background: bool = False,
                 max_pending: int = 16):
        self._stream = stream
        self._thread = _WriterThread(f"mcap writer {getattr(stream, 'name', '')}", max_pending) if background else None
        #: messages in chunks written and flushed to the stream (by the writer thread if background)
        self.durable_messages = 0
        self.handed_messages = 0  # messages in chunks finished (handed to the thread if background)
        self._unflushed_messages = 0
        self._compress = _compressor(compression)
        self._compression = "" if self._compress is None else compression
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}  # of finished chunks; first seen first, as mcap's
        self._start_ns: int | None = None  # of finished chunks
        self._end_ns = 0
        self._attachments = 0
        self._metadata = 0
        self._chunks = 0
        # The open chunk's records (before compression) and its message index, channel id ->
        # [log time, offset, log time, offset, ...]: the same two objects for the writer's life
        # (emptied when a chunk is written), so logs.rowwriter's channel states append to them.
        self.chunk_buffer = bytearray()
        self.chunk_index: dict[int, list[int]] = {}

    @property
    def pending_bytes(self) -> int:
        """Bytes of the open chunk's records so far: the next record's offset in it."""
        return len(self.chunk_buffer)

    # -- records outside the hot path ---------------------------------------
    def _write_records(self, *records) -> int:
        """Write records straight to the stream; returns their length."""
        builder = RecordBuilder()
        for r in records:
            r.write(builder)
        data = builder.end()
        self._stream.write(data)
        return len(data)

    def _chunk_record(self, record) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self.chunk_buffer += builder.end()

    def _run(self, fn: Callable[..., Any], *args: Any) -> None:
        """A stream task: now, or in order on the writer thread."""
        thread = self._thread
        if thread is None:
            fn(*args)
            return
        self.check()
        thread.submit(fn, args)

    @property
    def thread_id(self) -> int | None:
        """The writer thread's native id (background), else None: e.g. to give it the
        scheduling of a real-time loop, which waits for the GIL it holds."""
        return self._thread.thread.native_id if self._thread is not None else None

    def check(self) -> None:
        """Raise the writer thread's error, if it had one (ChunkWriteError)."""
        thread = self._thread
        if thread is not None and thread.error is not None:
            e = thread.error
            raise ChunkWriteError(f"writing {getattr(self._stream, 'name', 'the MCAP stream')}: the writer thread "
                                  f"failed at {thread.failed_at}: {type(e).__name__}: {e}; "
                                  "nothing after it is in the file") from e

    def start(self, profile: str = "", library: str = "") -> None:
        self._run(self._write_start, profile, library)

    def _write_start(self, profile: str, library: str) -> None:
        self._stream.write(MAGIC)
        self._write_records(Header(profile, library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas[schema.id] = schema
        self._chunk_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels[channel.id] = channel
        self._chunk_record(channel)
        return channel.id

    # -- the hot path -----------------------------------------------------------
    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        # Only the message index is kept per message: times and counts of a chunk
        # (and so of the file) are taken from it when the chunk is finished.
        buf = self.chunk_buffer
        index = self.chunk_index.get(channel_id)
        if index is None:
            index = self.chunk_index[channel_id] = []
        index += (log_time, len(buf))
        buf += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_LENGTH_BASE + len(data), channel_id, sequence,
                                  log_time, publish_time)
        buf += data

    # -- chunks -------------------------------------------------------------------
    def _finish_chunk(self) -> None:
        index = self.chunk_index
        if not index:
            return  # mcap's Writer keeps schemas and channels of an empty chunk for the next one
        raw = bytes(self.chunk_buffer)
        # the index's lists go with the chunk; the channel states make new ones (they look
        # their channel's list up on every message)
        taken = dict(index)
        self.chunk_buffer.clear()
        index.clear()
        self.handed_messages += sum(map(len, taken.values())) // 2
        self._run(self._write_chunk, raw, taken)

    def _write_chunk(self, raw: bytes, index: dict[int, list[int]]) -> None:
        """Compress one chunk's records, write the chunk and its message indexes."""
        packed = raw if self._compress is None else self._compress(raw)
        self._chunks += 1
        start_ns = min(min(flat[0::2]) for flat in index.values())
        end_ns = max(max(flat[0::2]) for flat in index.values())
        counts = self._channel_counts
        messages = 0
        for channel_id, flat in index.items():
            n = len(flat) // 2
            counts[channel_id] = counts.get(channel_id, 0) + n
            messages += n
        self._unflushed_messages += messages
        if self._start_ns is None or start_ns < self._start_ns:
            self._start_ns = start_ns
        self._end_ns = max(self._end_ns, end_ns)
        chunk = Chunk(compression=self._compression, data=packed, message_start_time=start_ns,
                      message_end_time=end_ns, uncompressed_crc=zlib.crc32(raw),
                      uncompressed_size=len(raw))
        start = self._stream.tell()
        length = self._write_records(chunk)
        index_start = start + length
        offsets: dict[int, int] = {}
        out = bytearray()
        for channel_id, flat in index.items():
            offsets[channel_id] = index_start + len(out)
            n = len(flat)
            out += struct.pack(f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 6 + 8 * n, channel_id, 8 * n, *flat)
        self._stream.write(out)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start_ns, message_end_time=end_ns, chunk_start_offset=start,
            chunk_length=length, message_index_offsets=offsets, message_index_length=len(out),
            compression=self._compression, compressed_size=len(packed), uncompressed_size=len(raw)))

    def _flush_stream(self) -> None:
        self._stream.flush()
        self.durable_messages += self._unflushed_messages
        self._unflushed_messages = 0

    def flush(self) -> None:
        """Write the chunk in progress (if any) and flush the stream (background: hand both over)."""
        self._finish_chunk()
        self._run(self._flush_stream)

    def flush_stream(self) -> None:
        """Flush the stream (background: after what was handed over before)."""
        self._run(self._flush_stream)

    # -- metadata and attachments -------------------------------------------------
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._run(self._write_metadata, name, dict(data))

    def _write_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._stream.tell()
        self._metadata += 1
        length = self._write_records(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self._run(self._write_attachment, create_time, log_time, name, media_type, bytes(data))

    def _write_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        offset = self._stream.tell()
        self._attachments += 1
        length = self._write_records(Attachment(create_time=create_time, log_time=log_time, name=name,
                                                media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=length, create_time=create_time, log_time=log_time, data_size=len(data),
            name=name, media_type=media_type))

    # -- the end ------------------------------------------------------------------
    def finish(self) -> None:
        """The last chunk, data end, summary (schemas, channels, statistics, indexes,
        summary offsets) and footer, and the writer thread's end (after which its error,
        if it had one, is raised). Does not close the stream."""
        try:
            self._finish_chunk()
            self._run(self._write_end, list(self._schemas.values()), list(self._channels.values()))
        finally:
            if self._thread is not None:
                self._thread.stop()  # everything handed over is written (or the thread failed)
        self.check()

    def _write_end(self, schemas: list[Schema], channels: list[Channel]) -> None:
        self._write_records(DataEnd(0))
        summary_start = self._stream.tell()
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []
        statistics = Statistics(
            attachment_count=self._attachments, channel_count=len(channels),
            channel_message_counts=self._channel_counts, chunk_count=self._chunks,
            message_count=sum(self._channel_counts.values()), metadata_count=self._metadata,
            message_start_time=self._start_ns or 0, message_end_time=self._end_ns, schema_count=len(schemas))
        groups = [(Opcode.SCHEMA, schemas), (Opcode.CHANNEL, channels),
                  (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes)]
        for opcode, records in groups:
            group_start = builder.count
            for r in records:
                r.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(_FOOTER_HEAD.pack(Opcode.FOOTER, 20, summary_start if summary else 0,
                                           summary_offset_start), crc)
        self._stream.write(summary)
        self._write_records(Footer(summary_start=summary_start if summary else 0,
                                   summary_offset_start=summary_offset_start, summary_crc=crc))
        self._stream.write(MAGIC)
