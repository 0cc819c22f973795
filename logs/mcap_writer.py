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
"""
from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata,
    MetadataIndex, Schema, Statistics, SummaryOffset,
)

__all__ = ["ChunkedWriter", "MAGIC", "MESSAGE_HEAD"]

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


class ChunkedWriter:
    """Write one MCAP file: chunks of messages, indexes and a summary.

    The calls mirror ``mcap.writer.Writer`` (start, register_schema,
    register_channel, add_message, add_metadata, add_attachment, flush,
    finish). ``flush`` writes the chunk in progress (if it holds a message)
    and flushes the stream. Not thread-safe.
    """

    def __init__(self, stream: BinaryIO, compression: str = "zstd"):
        self._stream = stream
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

    def start(self, profile: str = "", library: str = "") -> None:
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
        self._chunks += 1
        start_ns = min(min(flat[0::2]) for flat in index.values())
        end_ns = max(max(flat[0::2]) for flat in index.values())
        counts = self._channel_counts
        for channel_id, flat in index.items():
            counts[channel_id] = counts.get(channel_id, 0) + len(flat) // 2
        if self._start_ns is None or start_ns < self._start_ns:
            self._start_ns = start_ns
        self._end_ns = max(self._end_ns, end_ns)
        raw = bytes(self.chunk_buffer)
        packed = raw if self._compress is None else self._compress(raw)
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
        self.chunk_buffer.clear()
        index.clear()

    def flush(self) -> None:
        self._finish_chunk()
        self._stream.flush()

    # -- metadata and attachments -------------------------------------------------
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._stream.tell()
        self._metadata += 1
        length = self._write_records(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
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
        summary offsets) and footer. Does not close the stream."""
        self._finish_chunk()
        self._write_records(DataEnd(0))
        summary_start = self._stream.tell()
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []
        statistics = Statistics(
            attachment_count=self._attachments, channel_count=len(self._channels),
            channel_message_counts=self._channel_counts, chunk_count=self._chunks,
            message_count=sum(self._channel_counts.values()), metadata_count=self._metadata,
            message_start_time=self._start_ns or 0, message_end_time=self._end_ns, schema_count=len(self._schemas))
        groups = [(Opcode.SCHEMA, list(self._schemas.values())), (Opcode.CHANNEL, list(self._channels.values())),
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
