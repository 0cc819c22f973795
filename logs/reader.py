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
others.
"""
from __future__ import annotations

import json
import struct
import heapq
from collections.abc import Iterable, Iterator
from io import BytesIO
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from ddmr_errors import UserError

from .topics import LOG_TIME_COLUMN, META_RUN, SCHEMA_VERSION

__all__ = ["LogError", "Run", "load_run"]

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_PREFIX = 9  # opcode (1) + length (8)


class LogError(UserError, ValueError):
    """A recording that cannot be read as asked; the message names the file."""


class _Topic:
    __slots__ = ("channel", "schema", "log_ns", "data")

    def __init__(self, channel: Channel, schema: dict | None):
        self.channel = channel
        self.schema = schema
        self.log_ns: list[int] = []
        self.data: list[bytes] = []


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
                 attachments: dict[str, bytes], partial: bool, profile: str):
        self.path = path
        self._topics = topics
        self.topics: list[str] = list(topics)
        self.metadata = metadata
        self.attachments = attachments
        self.partial = partial
        self.profile = profile
        version = metadata.get(META_RUN, {}).get("schema_version")
        self.schema_version: int | None = int(version) if version is not None and version.isdigit() else None
        self._tables: dict[str, dict[str, np.ndarray]] = {}

    def __repr__(self) -> str:
        state = "partial" if self.partial else "complete"
        return f"Run({str(self.path)!r}, {state}, {len(self.topics)} topics, {sum(self.counts().values())} messages)"

    def has(self, topic: str) -> bool:
        """True if the file has a channel for ``topic`` (even with no messages)."""
        return topic in self._topics

    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        return {name: len(t.data) for name, t in self._topics.items()}

    def schema(self, topic: str) -> dict | None:
        """The channel's jsonschema as a dict (None for a schemaless channel)."""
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

    def messages(self, topic: str) -> list[dict[str, Any]]:
        """The topic's messages decoded, in log-time order (non-finite numbers are None)."""
        t = self._get(topic)
        if t.channel.message_encoding != "json":
            raise LogError(f"{self.path}: topic {topic} is encoded as {t.channel.message_encoding!r}; "
                           "only JSON channels are read")
        try:
            rows = json.loads(b"[" + b",".join(t.data) + b"]")
        except ValueError as exc:
            raise LogError(f"{self.path}: topic {topic}: a message is not valid JSON ({exc})") from None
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

    def table(self, topic: str) -> dict[str, np.ndarray]:
        """One array per field, rows in log-time order, plus "log_time" (s).

        Numbers are float64 (a missing field or a null is NaN); integers are
        int64 and booleans bool when no row lacks them (float64 with NaN
        otherwise); strings are object arrays (None where missing). The
        returned dict is cached: copy an array before changing it.
        """
        cached = self._tables.get(topic)
        if cached is not None:
            return cached
        t = self._get(topic)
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
        log_ns = np.asarray(t.log_ns, dtype=np.int64)
        order = _log_time_order(t.log_ns)
        if order is not None:
            log_ns = log_ns[order]
        if LOG_TIME_COLUMN not in columns:
            columns[LOG_TIME_COLUMN] = log_ns / 1e9
        self._tables[topic] = columns
        return columns


def _log_time_order(log_ns: list[int]) -> np.ndarray | None:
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


def _scan_complete_records(data: bytes) -> tuple[int, bool]:
    """End offset of the last complete record, and whether a footer was reached."""
    pos = len(_MAGIC)
    size = len(data)
    while pos + _RECORD_PREFIX <= size:
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + _RECORD_PREFIX + length
        if end > size:
            break
        pos = end
        if opcode == Opcode.FOOTER:
            return pos, True
    return pos, False


def load_run(path: str | Path, *, check_version: bool = True) -> Run:
    """Read a recording made by logs.recorder.Recorder.

    Raises LogError for a missing file, a file that is not MCAP, one cut
    short before any complete chunk of messages, a corrupt chunk, and (with
    check_version) a file without the "run" metadata's schema_version or with
    another version than this reader's (logs.topics.SCHEMA_VERSION).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"{path}: no such recording") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, not an MCAP recording") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if len(data) == 0:
        raise LogError(f"{path}: empty file, not an MCAP recording")
    if len(data) < len(_MAGIC) or not data.startswith(_MAGIC):
        if _MAGIC.startswith(data):
            raise LogError(f"{path}: truncated inside the MCAP magic ({len(data)} bytes): nothing to read")
        raise LogError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")

    end, complete = _scan_complete_records(data)
    topics, metadata, attachments, profile, saw_header = _parse(path, data, end, complete)
    partial = not complete
    if not saw_header:
        raise LogError(f"{path}: truncated before the MCAP header: nothing to read")
    if partial and not any(t.data for t in topics.values()):
        raise LogError(
            f"{path}: truncated beyond use: no footer and no complete chunk of messages "
            f"({len(data)} bytes; the recording was killed before its first chunk was written)"
        )
    run = Run(path, topics, metadata, attachments, partial, profile)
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


def _parse(path: Path, data: bytes, end: int, complete: bool):
    schemas: dict[int, dict | None] = {}
    channels: dict[int, _Topic] = {}
    topics: dict[str, _Topic] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    profile = ""
    saw_header = False

    def add_schema(record: Schema) -> None:
        if record.encoding == "jsonschema" and record.data:
            try:
                schemas[record.id] = json.loads(record.data)
            except ValueError:
                schemas[record.id] = None
        else:
            schemas[record.id] = None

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

    def add_message(record: Message) -> None:
        entry = channels.get(record.channel_id)
        if entry is None:
            raise LogError(f"{path}: a message on channel {record.channel_id} comes before that channel's record")
        entry.log_ns.append(record.log_time)
        entry.data.append(record.data)

    reader = StreamReader(BytesIO(data[:end]), emit_chunks=True)
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # CRC mismatch, zstd error, short record
                    if not complete:
                        break  # a torn last chunk of a killed recording: stop at the previous one
                    raise LogError(f"{path}: corrupt chunk ({type(exc).__name__}: {exc})") from None
                for item in inner:
                    if isinstance(item, Message):
                        add_message(item)
                    elif isinstance(item, Schema):
                        add_schema(item)
                    elif isinstance(item, Channel):
                        add_channel(item)
            elif isinstance(record, Message):
                add_message(record)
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
