"""Read a recorded run back: one table of numpy columns per topic.

load_run() reads the whole file in one pass, in file order, with mcap's own
record parser. A file the Recorder closed ends in a footer; a file whose
writer was killed does not, and is read up to its last complete record
(Run.partial is then True): the Recorder writes chunks whole and flushes
after each, so that is every chunk completed before the kill. Anything that
goes wrong becomes a LogError naming the file, never a traceback from inside
mcap.

Messages are decoded lazily, per topic, on the first table() call: metrics
need a few topics, and /can/raw alone can hold more messages than all the
others. The file is not held in memory: load_run() checks every chunk and
keeps, per topic, the log times and which chunks hold its messages; table()
reads those chunks again from the file, one at a time, and decodes them in
batches of BATCH_ROWS messages straight into numpy columns, keeping only the
fields asked for. So a report's memory is its columns, not the run's JSON.
(``table(..., batched=False)``, the plain path, decodes a topic whole, as
before: the same columns, bit for bit; a topic whose rows are irregular in
a way batches cannot merge exactly falls back to it.) ``Run.tables({topic:
fields})`` reads several topics' tables in one pass over their chunks, each
chunk decompressed once (compute_metrics reads its topics so).

The hot paths are compiled (logs/read_native.c, ``logs._read_native``, chosen
by DDMR_HIL_NATIVE like the project's other C paths): load_run indexes a
chunk of plain Message records with a C scan (per channel its log times; a
chunk holding schemas or channels, or damaged, goes through mcap's parser,
which raises mcap's errors), and table() decodes rows of logs.protorow's own
layout straight into column buffers (a row not of the exact full layout -
a field left out, a NaN, invalid UTF-8 - is decoded by RowCodec.decode, as
on the Python path). Without the module, or with DDMR_HIL_NATIVE=off, the
Python path reads the same files into the same columns, bit for bit
(tests/test_logs_read_native.py).

Two message encodings are read into the same dicts: protobuf (the
Recorder's, one flat message of scalars per record, logs.protorow; other
protobuf messages, such as Foxglove's, as nested dicts) and JSON with a
jsonschema (files of earlier versions, or ``Recorder(encoding="json")``).
"""
from __future__ import annotations

import json
import os
import struct
import heapq
import zlib
from array import array
from collections.abc import Iterable, Iterator, Mapping
from io import BytesIO
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

from ddmr_errors import UserError

from . import read_native
from .protorow import JSON_TYPE, RowCodec, runtime_class
from .topics import LOG_TIME_COLUMN, META_RUN, SCHEMA_VERSION

__all__ = ["LogError", "Run", "load_run", "native_module"]

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_PREFIX = 9  # opcode (1) + length (8)
_U64, _U16 = struct.Struct("<Q"), struct.Struct("<H")


class LogError(UserError, ValueError):
    """A recording that cannot be read as asked; the message names the file."""


BATCH_ROWS = 4096  # messages decoded at once by table(): bounds its transient Python objects


def native_module():
    """logs._read_native as DDMR_HIL_NATIVE selects it (None: the pure-Python path)."""
    return read_native.module()


class _Schema:
    """A schema record as the reader uses it: a jsonschema dict (for protobuf rows, the
    one their fields make), for protobuf the decoder of one message's bytes, and for rows
    of logs.protorow's own layout their RowCodec (what the C decoder reads)."""
    __slots__ = ("json", "decode", "codec")

    def __init__(self, json_schema: dict | None, decode=None, codec: RowCodec | None = None):
        self.json = json_schema
        self.decode = decode
        self.codec = codec


def _read_schema(record: Schema) -> _Schema:
    if record.encoding == "jsonschema" and record.data:
        try:
            return _Schema(json.loads(record.data))
        except ValueError:
            return _Schema(None)
    if record.encoding == "protobuf":
        try:
            codec = RowCodec.from_schema(record.name, record.data)
            return _Schema(codec.json_schema(), codec.decode, codec if codec._segments is not None else None)
        except ValueError:  # not one flat message of scalars (e.g. a Foxglove schema): nested dicts
            pass
        except Exception:  # a schema the protobuf runtime does not accept
            return _Schema(None)
        try:
            cls = runtime_class(record.data, record.name)
        except Exception:
            return _Schema(None)
        from google.protobuf.json_format import MessageToDict

        def decode(data: bytes, _cls=cls) -> dict:
            return MessageToDict(_cls.FromString(data), preserving_proto_field_name=True)

        return _Schema(None, decode)
    return _Schema(None)


class _Topic:
    __slots__ = ("channel", "schema", "decode", "codec", "log_ns", "segments")

    def __init__(self, channel: Channel, schema: _Schema | None):
        self.channel = channel
        self.schema = schema.json if schema is not None else None
        self.decode = schema.decode if schema is not None else None  # protobuf: bytes -> dict
        self.codec = schema.codec if schema is not None else None
        self.log_ns = array("q")  # one int64 per message, in file order
        # where its messages are, in file order: a chunk's index in Run._chunks, or a message's
        # own data (a message outside any chunk)
        self.segments: list[int | bytes] = []

    def __len__(self) -> int:
        return len(self.log_ns)


class _NativePlan:
    """One topic's table in the making by logs._read_native: the layout of its rows as decode_rows
    reads them (fields in wire order, the kept ones with their column), and its columns, allocated
    whole (the topic's message count is known from load_run) and filled chunk by chunk."""

    def __init__(self, t: _Topic, want: tuple | None):
        self.t = t
        codec = t.codec
        self.kept = [n for n in _declared_types(t.schema) if _wanted(n, want)]
        self.kinds = [codec.kinds[n] for n in self.kept]
        slot = {n: i for i, n in enumerate(self.kept)}
        (_, fixed_names, fixed_tags), strings = codec._segments[0], codec._segments[1:]
        wire = [*zip(fixed_names, fixed_tags), *((name, tag) for _, name, tag in strings)]
        self.spec = tuple((read_native.KIND_CODE[codec.kinds[n]], tag, slot.get(n, -1)) for n, tag in wire)
        n = len(t)
        self.outputs: list = [[] if k is str else np.empty(n, dtype=_NATIVE_DTYPE[k]) for k in self.kinds]
        self.rows = 0
        self.others: list[tuple[int, bytes]] = []
        self.interned: dict[str, str] = {}
        self.chunks = set(t.segments)


_NATIVE_DTYPE = {float: np.float64, int: np.int64, bool: np.bool_}


class _Source:
    """The file a Run was read from, kept open: chunks are read again from it on demand."""

    def __init__(self, path: Path, fd: int | None, chunks: list[tuple[int, int]]):
        self.path, self.fd, self.chunks = path, fd, chunks

    def __del__(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass

    def chunk_bytes(self, index: int) -> bytes:
        """The chunk's records, decompressed (its CRC was checked by load_run)."""
        offset, length = self.chunks[index]
        chunk = _parse_record(os.pread(self.fd, length, offset))
        data = _chunk_records(chunk, check_crc=False)
        if data is None:
            stream, size = get_chunk_data_stream(chunk, validate_crc=False)  # raises mcap's error
            data = stream.read(size)
        return data

    def chunk_data(self, index: int, channel_id: int) -> Iterator[bytes]:
        """The data of the chunk's messages on one channel, in order (the other records skipped unparsed)."""
        buf = self.chunk_bytes(index)
        size = len(buf)
        pos = 0
        while pos + _RECORD_PREFIX <= size:
            opcode = buf[pos]
            (n,) = _U64.unpack_from(buf, pos + 1)
            body = pos + _RECORD_PREFIX
            # a message: channel id (u16), sequence (u32), log and publish time (u64 each), then its data
            if opcode == Opcode.MESSAGE and _U16.unpack_from(buf, body)[0] == channel_id:
                yield buf[body + 22:body + n]
            pos = body + n


class Run:
    """One recorded run. Built by load_run(); read-only.

    path: the file. topics: topic names in the order their channels appear.
    metadata: name -> {key: value}, records of one name merged in file order.
    attachments: name -> content bytes. partial: True when the footer was
    missing (the writer was killed): the tables hold what was in complete
    chunks. profile: the MCAP header's profile. schema_version: from the
    "run" metadata, None if absent.
    """

    def __init__(self, path: Path, topics: dict[str, _Topic], metadata: dict[str, dict[str, str]],
                 attachments: dict[str, bytes], partial: bool, profile: str, source: _Source | None = None):
        self.path = path
        self._source = source
        self._topics = topics
        self.topics: list[str] = list(topics)
        self.metadata = metadata
        self.attachments = attachments
        self.partial = partial
        self.profile = profile
        version = metadata.get(META_RUN, {}).get("schema_version")
        self.schema_version: int | None = int(version) if version is not None and version.isdigit() else None
        self._tables: dict[tuple, dict[str, np.ndarray]] = {}

    def __repr__(self) -> str:
        state = "partial" if self.partial else "complete"
        return f"Run({str(self.path)!r}, {state}, {len(self.topics)} topics, {sum(self.counts().values())} messages)"

    def has(self, topic: str) -> bool:
        """True if the file has a channel for ``topic`` (even with no messages)."""
        return topic in self._topics

    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        return {name: len(t) for name, t in self._topics.items()}

    def schema(self, topic: str) -> dict | None:
        """The channel's jsonschema as a dict (None for a schemaless channel); for a
        protobuf channel of scalars, the jsonschema of its fields."""
        return self._get(topic).schema

    def require(self, *topics: str) -> None:
        """Raise LogError naming every one of ``topics`` the file lacks."""
        missing = [t for t in topics if t not in self._topics]
        if missing:
            where = " (the recording was cut short: partial file)" if self.partial else ""
            raise LogError(
                f"{self.path}: missing channel{'s' if len(missing) > 1 else ''} {', '.join(missing)}{where}; "
                f"it has: {', '.join(self.topics) or 'no channels'}"
            )

    def _get(self, topic: str) -> _Topic:
        try:
            return self._topics[topic]
        except KeyError:
            self.require(topic)
            raise  # unreachable: require raised

    def _data(self, t: _Topic) -> Iterator[bytes]:
        """The topic's message data in file order, read from the file chunk by chunk."""
        cid = t.channel.id
        for seg in t.segments:
            if isinstance(seg, bytes):
                yield seg
            else:
                yield from self._source.chunk_data(seg, cid)

    def _decode(self, topic: str, t: _Topic, batch: list[bytes]) -> list:
        if t.decode is not None:  # protobuf
            try:
                return list(map(t.decode, batch))
            except Exception as exc:  # DecodeError, a torn string
                raise LogError(f"{self.path}: topic {topic}: a message does not decode with its protobuf "
                               f"schema ({type(exc).__name__}: {exc})") from None
        try:
            return json.loads(b"[" + b",".join(batch) + b"]")
        except ValueError as exc:
            raise LogError(f"{self.path}: topic {topic}: a message is not valid JSON ({exc})") from None

    def _check_json(self, topic: str, t: _Topic) -> None:
        """The topic is one this reader decodes: JSON, or protobuf with a schema it can use."""
        encoding = t.channel.message_encoding
        if encoding == "json" or (encoding == "protobuf" and t.decode is not None):
            return
        raise LogError(f"{self.path}: topic {topic} is encoded as {encoding!r}"
                       f"{' without a schema this reader can use' if encoding == 'protobuf' else ''}; "
                       "only JSON and protobuf channels are read")

    def _batches(self, topic: str, t: _Topic) -> Iterator[list]:
        """The topic's rows decoded, BATCH_ROWS at a time, in file order."""
        batch: list[bytes] = []
        for data in self._data(t):
            batch.append(data)
            if len(batch) >= BATCH_ROWS:
                yield self._decode(topic, t, batch)
                batch = []
        if batch:
            yield self._decode(topic, t, batch)

    def messages(self, topic: str) -> list[dict[str, Any]]:
        """The topic's messages decoded, in log-time order (non-finite numbers are None)."""
        t = self._get(topic)
        self._check_json(topic, t)
        rows = [row for batch in self._batches(topic, t) for row in batch]
        order = _log_time_order(t.log_ns)
        return rows if order is None else [rows[i] for i in order]

    def iter_messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, float, dict[str, Any]]]:
        """(topic, log time in s, decoded message) of the given topics (default
        all), merged in log-time order; messages of one log time keep their
        order within a topic, and topics follow the order of ``self.topics``.
        For replay: decode once, then pace by the log time."""
        names = self.topics if topics is None else list(topics)
        self.require(*names)
        streams = []
        for rank, name in enumerate(n for n in self.topics if n in set(names)):
            t = self._topics[name]
            order = _log_time_order(t.log_ns)
            times = t.log_ns if order is None else [t.log_ns[i] for i in order]
            rows = self.messages(name)
            streams.append([(ns, rank, i, name, row) for i, (ns, row) in enumerate(zip(times, rows))])
        for ns, _, _, name, row in heapq.merge(*streams):
            yield name, ns / 1e9, row

    def table(self, topic: str, fields: Iterable[str] | None = None, *, batched: bool = True
              ) -> dict[str, np.ndarray]:
        """One array per field, rows in log-time order, plus "log_time" (s).

        Numbers are float64 (a missing field or a null is NaN); integers are
        int64 and booleans bool when no row lacks them (float64 with NaN
        otherwise); strings are object arrays (None where missing). fields:
        only these (those the topic has; "log_time" always; "KA_*" a prefix), to keep memory
        to what is used. batched=False decodes the topic whole (the plain
        path: the same columns). The returned dict is cached: copy an array
        before changing it.
        """
        want = None if fields is None else tuple(dict.fromkeys(fields))
        key = (topic, want)
        cached = self._tables.get(key) or self._tables.get((topic, None))
        if cached is not None:
            return cached if want is None else {n: c for n, c in cached.items()
                                                if _wanted(n, want) or n == LOG_TIME_COLUMN}
        t = self._get(topic)
        self._check_json(topic, t)
        columns = None
        if batched:
            columns = self._tables_native({topic: want}).get(topic)
            if columns is None:
                columns = self._table_batched(topic, t, want)
        if columns is None:
            columns = self._table_whole(topic, t)
            if want is not None:
                columns = {n: c for n, c in columns.items() if _wanted(n, want) or n == LOG_TIME_COLUMN}
        self._tables[key] = columns
        return columns

    def tables(self, wanted: Mapping[str, Iterable[str] | None]) -> dict[str, dict[str, np.ndarray]]:
        """table(topic, fields) of each topic of ``wanted`` (topic -> fields, None for all): the same
        columns (and LogErrors), each chunk the topics share read once (for the C decoder's topics;
        the others are read by table())."""
        for topic in wanted:
            self._check_json(topic, self._get(topic))
        wants = {topic: None if fields is None else tuple(dict.fromkeys(fields)) for topic, fields in wanted.items()}
        todo = {topic: want for topic, want in wants.items()
                if self._tables.get((topic, want)) is None and self._tables.get((topic, None)) is None}
        for topic, columns in self._tables_native(todo).items():
            self._tables[(topic, todo[topic])] = columns
        return {topic: self.table(topic, wanted[topic]) for topic in wanted}

    def _tables_native(self, wants: Mapping[str, tuple | None]) -> dict[str, dict[str, np.ndarray]]:
        """The batched path's columns of the topics logs._read_native can decode (protobuf rows of
        logs.protorow's layout, in chunks), read in one pass over their chunks, each row written
        straight into its place in the columns; the other topics left out. A row the C decoder does
        not take whole is decoded by RowCodec.decode, as on that path."""
        native = native_module()
        if native is None or self._source is None:
            return {}
        plans: dict[str, _NativePlan] = {}
        for topic, want in wants.items():
            t = self._topics[topic]
            if t.codec is not None and all(type(seg) is int for seg in t.segments):
                plans[topic] = _NativePlan(t, want)
        for index in sorted(set().union(*(plan.chunks for plan in plans.values()))):
            data = self._source.chunk_bytes(index)
            for topic in [topic for topic, plan in plans.items() if index in plan.chunks]:
                plan = plans[topic]
                try:
                    got = native.decode_rows(data, plan.t.channel.id, plan.spec, plan.outputs, plan.rows,
                                             plan.interned)
                except ValueError:  # more rows than its columns hold
                    got = None
                if got is None or plan.rows + got[0] > len(plan.t):  # not what load_run indexed
                    del plans[topic]  # (cannot happen with an unchanged file): the Python path reads it
                    continue
                plan.rows += got[0]
                plan.others += got[1]
        return {topic: self._native_columns(topic, plans.pop(topic)) for topic in list(plans)
                if plans[topic].rows == len(plans[topic].t)}

    def _native_columns(self, topic: str, plan: _NativePlan) -> dict[str, np.ndarray]:
        """A topic's columns from decode_rows' output: the rows it did not take decoded here."""
        t = plan.t
        columns: dict[str, np.ndarray] = {}
        for name, kind, col in zip(plan.kept, plan.kinds, plan.outputs):
            if kind is str:
                strings, col = col, np.empty(len(col), dtype=object)
                col[:] = strings
            columns[name] = col
        missing: dict[str, list[int]] = {}
        if plan.others:
            decoded = self._decode(topic, t, [data for _, data in plan.others])
            for (r, _), row in zip(plan.others, decoded):
                for name in plan.kept:
                    v = row.get(name)
                    if v is None:
                        missing.setdefault(name, []).append(r)
                    else:
                        columns[name][r] = plan.interned.setdefault(v, v) if isinstance(v, str) else v
        for name, at in missing.items():
            col = columns[name]
            if col.dtype == object:
                continue  # None already
            if col.dtype != np.float64:  # an integer or boolean field some row lacks: float64 with NaN
                col = columns[name] = col.astype(np.float64)
            col[at] = np.nan
        return self._finish(t, columns)

    def _table_batched(self, topic: str, t: _Topic, want: tuple | None) -> dict[str, np.ndarray] | None:
        """table() one batch at a time; None when the batches cannot be merged into exactly the whole
        topic's columns (a field whose type differs between batches, a non-object message, ...)."""
        declared = _declared_types(t.schema)
        names = list(declared)
        seen = set(names)
        parts: dict[str, list[np.ndarray]] = {}
        lengths: list[int] = []
        interned: dict[str, str] = {}
        for rows in self._batches(topic, t):
            if not all(map(dict.__instancecheck__, rows)):
                return None  # the plain path names the problem
            for shape in dict.fromkeys(map(tuple, rows)):
                for name in shape:
                    if name not in seen:
                        seen.add(name)
                        names.append(name)
            keep = [n for n in names if _wanted(n, want)]
            for name, values in zip(keep, _transpose(rows, keep)):
                col = _column(values, declared.get(name))
                if col.dtype == object:  # one object per distinct string, not one per row
                    col[:] = [interned.setdefault(v, v) if isinstance(v, str) else v for v in values]
                parts.setdefault(name, [None] * len(lengths)).append(col)
            for name, got in parts.items():
                if len(got) < len(lengths) + 1:
                    got.append(None)  # not in this batch's fields (kept names only)
            lengths.append(len(rows))
        columns: dict[str, np.ndarray] = {}
        for name in names:
            if not _wanted(name, want):
                continue
            got = parts.get(name, [None] * len(lengths))
            arrays = [g if g is not None else _column([None] * n, declared.get(name)) for g, n in zip(got, lengths)]
            if not arrays:
                columns[name] = _column([], declared.get(name))
                continue
            if len({a.dtype for a in arrays}) != 1:
                return None  # e.g. an integer field with a null in one batch: float64 for the whole topic
            columns[name] = arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
        return self._finish(t, columns)

    def _finish(self, t: _Topic, columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        log_ns = np.frombuffer(t.log_ns, dtype=np.int64) if len(t.log_ns) else np.zeros(0, dtype=np.int64)
        order = _log_time_order(log_ns)
        if order is not None:
            log_ns = log_ns[order]
            columns = {n: c[order] for n, c in columns.items()}
        if LOG_TIME_COLUMN not in columns:
            columns[LOG_TIME_COLUMN] = log_ns / 1e9
        return columns

    def _table_whole(self, topic: str, t: _Topic) -> dict[str, np.ndarray]:
        rows = self.messages(topic)
        declared = _declared_types(t.schema)
        names = list(declared)
        seen = set(names)
        if not all(map(dict.__instancecheck__, rows)):
            raise LogError(f"{self.path}: topic {topic}: a message is not a JSON object")
        for shape in dict.fromkeys(map(tuple, rows)):  # distinct field lists, first seen first
            for name in shape:
                if name not in seen:
                    seen.add(name)
                    names.append(name)
        columns: dict[str, np.ndarray] = {}
        for name, values in zip(names, _transpose(rows, names)):
            columns[name] = _column(values, declared.get(name))
        log_ns = np.frombuffer(t.log_ns, dtype=np.int64) if len(t.log_ns) else np.zeros(0, dtype=np.int64)
        if _log_time_order(log_ns) is not None:
            log_ns = log_ns[_log_time_order(log_ns)]
        if LOG_TIME_COLUMN not in columns:
            columns[LOG_TIME_COLUMN] = log_ns / 1e9
        return columns


def _wanted(name: str, want: tuple | None) -> bool:
    """Whether table(fields=want) keeps the field ``name`` (a trailing "*" in want is a prefix)."""
    return want is None or name in want or any(w.endswith("*") and name.startswith(w[:-1]) for w in want)


def _log_time_order(log_ns) -> np.ndarray | None:
    """None when already in order (the Recorder's files always are), else a stable order."""
    times = np.asarray(log_ns, dtype=np.int64)
    if times.size < 2 or bool(np.all(times[1:] >= times[:-1])):
        return None
    return np.argsort(times, kind="stable")


def _transpose(rows: list[dict], names: list[str]) -> list[list[Any]]:
    """Column lists of the rows' fields (None where a row lacks one)."""
    if not rows or not names:
        return [[] for _ in names]
    if len(names) > 1:
        try:  # the usual case, every row with every field: one C-level pass
            return [list(col) for col in zip(*map(itemgetter(*names), rows))]
        except KeyError:
            pass
    return [[row.get(name) for row in rows] for name in names]


def _declared_types(schema: dict | None) -> dict[str, str | None]:
    if not isinstance(schema, dict):
        return {}
    props = schema.get("properties")
    if not isinstance(props, dict):
        return {}
    return {name: (p.get("type") if isinstance(p, dict) and isinstance(p.get("type"), str) else None)
            for name, p in props.items()}


def _column(values: list[Any], declared: str | None) -> np.ndarray:
    if declared is None:  # not declared: infer from the values present
        present = [v for v in values if v is not None]
        if present and all(isinstance(v, bool) for v in present):
            declared = "boolean"
        elif present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
            declared = "number"
        else:
            declared = "string"
    if not values:
        return np.zeros(0, dtype={"integer": np.int64, "boolean": bool, "number": np.float64}.get(declared, object))
    if declared == "integer":
        try:
            return np.array(values, dtype=np.int64)
        except (TypeError, ValueError, OverflowError):
            pass  # a row lacks it (None): float64 with NaN below
    if declared == "boolean" and None not in values:
        return np.array(values, dtype=bool)
    if declared in ("number", "integer", "boolean"):
        try:
            return np.array(values, dtype=np.float64)  # None becomes NaN
        except (TypeError, ValueError):
            pass  # a value of another type slipped in: keep the values as they are
    column = np.empty(len(values), dtype=object)
    column[:] = values
    return column


def _scan_records(fd: int, size: int) -> tuple[list[tuple[int, int, int]], bool]:
    """(opcode, offset, length) of every complete top-level record, and whether a footer was reached."""
    records = []
    pos = len(_MAGIC)
    while pos + _RECORD_PREFIX <= size:
        head = os.pread(fd, _RECORD_PREFIX, pos)
        if len(head) < _RECORD_PREFIX:
            break
        opcode = head[0]
        (length,) = struct.unpack_from("<Q", head, 1)
        end = pos + _RECORD_PREFIX + length
        if end > size:
            break
        records.append((opcode, pos, end - pos))
        pos = end
        if opcode == Opcode.FOOTER:
            return records, True
    return records, False


def _chunk_records(chunk: Chunk, check_crc: bool = True) -> bytes | None:
    """The chunk's records decompressed as mcap's get_chunk_data_stream does, its CRC checked;
    None where that raises (the caller then lets mcap raise its own error)."""
    try:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        else:
            data = chunk.data
    except Exception:
        return None
    if check_crc and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        return None
    return data


def _parse_record(raw: bytes):
    """One MCAP record from its bytes (opcode, length, body), with mcap's own parser."""
    return next(iter(StreamReader(BytesIO(raw), skip_magic=True, emit_chunks=True).records))


# top-level records load_run reads; the others (message indexes, the summary's indexes, ...) are skipped
_READ_OPCODES = {Opcode.HEADER, Opcode.FOOTER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK,
                 Opcode.METADATA, Opcode.ATTACHMENT}


def load_run(path: str | Path, *, check_version: bool = True) -> Run:
    """Read a recording made by logs.recorder.Recorder.

    Raises LogError for a missing file, a file that is not MCAP, one cut
    short before any complete chunk of messages, a corrupt chunk, and (with
    check_version) a file without the "run" metadata's schema_version or with
    another version than this reader's (logs.topics.SCHEMA_VERSION).
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
        try:
            if not os.path.isfile(path) and os.path.isdir(path):
                raise IsADirectoryError
            size = os.fstat(fd).st_size
            data = os.pread(fd, len(_MAGIC), 0)
        except BaseException:
            os.close(fd)
            raise
    except FileNotFoundError:
        raise LogError(f"{path}: no such recording") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, not an MCAP recording") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    source = _Source(path, fd, [])  # closes fd when the Run (or this call) lets go of it
    if size == 0:
        raise LogError(f"{path}: empty file, not an MCAP recording")
    if len(data) < len(_MAGIC) or not data.startswith(_MAGIC):
        if _MAGIC.startswith(data):
            raise LogError(f"{path}: truncated inside the MCAP magic ({len(data)} bytes): nothing to read")
        raise LogError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")

    records, complete = _scan_records(fd, size)
    topics, metadata, attachments, profile, saw_header = _parse(path, source, records, complete)
    partial = not complete
    if not saw_header:
        raise LogError(f"{path}: truncated before the MCAP header: nothing to read")
    if partial and not any(len(t) for t in topics.values()):
        raise LogError(
            f"{path}: truncated beyond use: no footer and no complete chunk of messages "
            f"({size} bytes; the recording was killed before its first chunk was written)"
        )
    run = Run(path, topics, metadata, attachments, partial, profile, source)
    if check_version:
        _check_version(run)
    return run


def _check_version(run: Run) -> None:
    raw = run.metadata.get(META_RUN, {}).get("schema_version")
    if raw is None:
        raise LogError(
            f"{run.path}: no schema_version in its {META_RUN!r} metadata: not recorded by ddmr-hil's "
            f"Recorder, or older than log schema 1 (this reader reads schema {SCHEMA_VERSION}); "
            "load_run(path, check_version=False) reads it anyway"
        )
    if run.schema_version is None:
        raise LogError(f"{run.path}: schema_version {raw!r} in its {META_RUN!r} metadata is not an integer")
    if run.schema_version < SCHEMA_VERSION:
        raise LogError(
            f"{run.path}: recorded with the older log schema {run.schema_version}; this reader reads schema "
            f"{SCHEMA_VERSION} (topics or units changed, see logs/README.md): record the run again"
        )
    if run.schema_version > SCHEMA_VERSION:
        raise LogError(
            f"{run.path}: recorded with log schema {run.schema_version}, newer than this reader's "
            f"{SCHEMA_VERSION}: update ddmr-hil"
        )


def _parse(path: Path, source: _Source, records: list[tuple[int, int, int]], complete: bool):
    schemas: dict[int, _Schema] = {}
    channels: dict[int, _Topic] = {}
    topics: dict[str, _Topic] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    profile = ""
    saw_header = False

    def add_schema(record: Schema) -> None:
        schemas[record.id] = _read_schema(record)

    def add_channel(record: Channel) -> None:
        if record.id in channels:
            return  # the summary repeats every channel
        if record.schema_id != 0 and record.schema_id not in schemas:
            raise LogError(f"{path}: channel {record.topic} refers to schema {record.schema_id}, "
                           "which the file does not hold")
        entry = _Topic(record, schemas.get(record.schema_id))
        channels[record.id] = entry
        if record.topic in topics:
            # Several channels on one topic: keep them apart but findable.
            topics[f"{record.topic}#{record.id}"] = entry
        else:
            topics[record.topic] = entry

    def add_message(record: Message, segment: int | None) -> None:
        entry = channels.get(record.channel_id)
        if entry is None:
            raise LogError(f"{path}: a message on channel {record.channel_id} comes before that channel's record")
        entry.log_ns.append(record.log_time)
        if segment is None:
            entry.segments.append(bytes(record.data))
        elif not entry.segments or entry.segments[-1] != segment:
            entry.segments.append(segment)

    native = native_module()

    def index_natively(record: Chunk, offset: int, length: int) -> bool:
        """The chunk indexed by the C scan (True), or not (False): one that holds other records
        than messages (schemas, channels), is corrupt or torn, goes through mcap's parser."""
        data = _chunk_records(record)
        index = native.index_chunk(data) if data is not None else None
        if index is None:
            return False
        segment = len(source.chunks)
        source.chunks.append((offset, length))
        for channel_id, times in index.items():
            entry = channels.get(channel_id)
            if entry is None:
                raise LogError(f"{path}: a message on channel {channel_id} comes before that channel's record")
            entry.log_ns.frombytes(times)
            entry.segments.append(segment)
        return True

    def records_of_file():
        for opcode, offset, length in records:
            if opcode in _READ_OPCODES:
                yield offset, length, _parse_record(os.pread(source.fd, length, offset))

    try:
        for offset, length, record in records_of_file():
            if isinstance(record, Chunk):
                if native is not None and index_natively(record, offset, length):
                    continue
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # CRC mismatch, zstd error, short record
                    if not complete:
                        break  # a torn last chunk of a killed recording: stop at the previous one
                    raise LogError(f"{path}: corrupt chunk ({type(exc).__name__}: {exc})") from None
                segment = len(source.chunks)
                source.chunks.append((offset, length))
                for item in inner:
                    if isinstance(item, Message):
                        add_message(item, segment)
                    elif isinstance(item, Schema):
                        add_schema(item)
                    elif isinstance(item, Channel):
                        add_channel(item)
            elif isinstance(record, Message):
                add_message(record, None)
            elif isinstance(record, Schema):
                if record.id not in schemas:
                    add_schema(record)
            elif isinstance(record, Channel):
                add_channel(record)
            elif isinstance(record, Metadata):
                metadata.setdefault(record.name, {}).update(record.metadata)
            elif isinstance(record, Attachment):
                attachments[record.name] = bytes(record.data)
            elif isinstance(record, Header):
                profile = record.profile
                saw_header = True
            elif isinstance(record, Footer):
                break
    except LogError:
        raise
    except McapError as exc:
        # EndOfFile (no footer, by design of the partial read) and the like.
        if complete:
            raise LogError(f"{path}: unreadable MCAP ({type(exc).__name__}: {exc})") from None
    except (struct.error, ValueError, UnicodeDecodeError, IndexError) as exc:
        if complete:
            raise LogError(f"{path}: corrupt MCAP record ({type(exc).__name__}: {exc})") from None
    return topics, metadata, attachments, profile, saw_header


def load_runs(paths: Iterable[str | Path], **kwargs: Any) -> list[Run]:
    """load_run() for each path."""
    return [load_run(p, **kwargs) for p in paths]
