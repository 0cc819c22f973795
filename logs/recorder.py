"""Record one run into one MCAP file: a protobuf message per record, a schema per channel.

Why it is shaped this way:
- One flat message of scalars per record and a schema per channel, derived
  from the channel's first message (or declared with register()): Foxglove
  plots every numeric field without a plugin, and the ``mcap`` reader with
  ``mcap-protobuf-support`` decodes it. Protobuf (logs.protorow) rather than
  JSON: 2-3x less CPU to encode and 2-2.5x fewer bytes a message (see
  logs/README.md for the measured figures). ``encoding="json"`` writes the
  JSON + jsonschema files of earlier versions, which the reader still reads.
- Log time is sim time (ns), so two runs of one scenario line up and a
  replay is paced by sim time; publish time is wall time when the caller
  gives it (and sim time otherwise, so a lockstep log stays deterministic).
- Crash safety: messages go into small chunks (``chunk_size`` bytes of
  records); each chunk, when complete, is written and the file object
  flushed, so after a SIGKILL the file holds every complete chunk and the
  reader (logs.reader.load_run) streams it up to the last one. close() writes
  the summary and footer; it also runs at interpreter exit (an exception or
  KeyboardInterrupt that ends the program still closes the file). A SIGKILL
  or a power cut loses at most the chunk in progress. ``background=True``
  (real-time runs) hands each complete chunk to a writer thread, which
  compresses, writes and flushes it at once (logs.mcap_writer): the same file,
  and the caller never waits for zstd or the disk; a kill loses at most the
  chunk in progress and the chunks still queued (milliseconds of them).
- The hot path (about 17 records a control step) has two doors. write(topic,
  t, dict): one C-level pass to check the value types against the channel's
  schema, one encode, one append to the chunk (logs.mcap_writer: mcap's file
  format, checked byte for byte against mcap's own Writer). row_writer(topic,
  fields, kinds) -> writer(t, *values), declared once per topic: no dict, no
  per-field dispatch; where the C extension logs._row_native is built (make
  setup; DDMR_HIL_NATIVE=auto|on|off, see logs.rowwriter) one C call checks
  the exact types, packs the protobuf row and appends the MCAP record. Its
  records are write()'s to the byte (tests/test_logs_row_writer.py), and
  anything unusual (a value of another type, a time going back, a closed
  recorder) takes write()'s path, so it is written as write() writes it or
  gets write()'s error naming the topic, field and value. encoded_writer is
  the same for already-encoded messages (the Foxglove topics). The runner
  records every per-step topic through row writers.
- Each channel's sequence, last log time, live sinks and append live in one
  channel state (logs.rowwriter), shared by both doors; a row writer's
  channel is registered in the file with its first message.
"""
from __future__ import annotations

import json
import math
import time
import weakref
from operator import is_
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

from orjson import OPT_SERIALIZE_NUMPY as _ORJSON_OPTS
from orjson import dumps as _orjson_dumps

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER

from .mcap_writer import ChunkedWriter
from .protorow import RowCodec, message_name, valid_field_names
from .rowwriter import layout, native_choice
from .topics import META_RUN, PROFILE, SCHEMA_VERSION

__all__ = ["Recorder", "schema_for_message", "ENCODINGS"]

_COMPRESSION = ("zstd", "lz4", "none")
ENCODINGS = ("protobuf", "json")

_JSON_TYPE_OF = {bool: "boolean", int: "integer", float: "number", str: "string"}
_PY_TYPE_OF = {"boolean": bool, "integer": int, "number": float, "string": str}
_ANY = object()  # a field a registered schema declares with a type we do not check


def _encode_default(value: Any) -> Any:
    # numpy scalars (np.int64, np.bool_, np.float32) are not JSON types;
    # .item() gives the Python scalar. Called only for such values.
    item = getattr(value, "item", None)
    if item is not None:
        return item()
    raise TypeError(f"{type(value).__name__} {value!r} is not a JSON scalar")


def _json_kind(name: str, value: Any, topic: str) -> type:
    """The Python type that stands for the JSON type of a first-message value."""
    if isinstance(value, (bool, np.bool_)):
        return bool
    if isinstance(value, str):
        return str
    if isinstance(value, (int, np.integer)):
        return int
    if isinstance(value, (float, np.floating)):
        return float
    raise ValueError(
        f"topic {topic!r}: field {name!r} = {value!r} ({type(value).__name__}) is not a scalar "
        "number, integer, string or boolean; flatten arrays into name_0, name_1, ..."
    )


def schema_for_message(topic: str, message: Mapping[str, Any]) -> dict:
    """The jsonschema the Recorder derives from a channel's first message."""
    props = {name: {"type": _JSON_TYPE_OF[_json_kind(name, v, topic)]} for name, v in message.items()}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": topic,
        "type": "object",
        "properties": props,
        "additionalProperties": False,
    }


def _guess_media_type(name: str, data: bytes | str) -> str:
    suffix = Path(name).suffix.lower()
    known = {".toml": "application/toml", ".json": "application/json", ".csv": "text/csv",
             ".txt": "text/plain", ".dbc": "text/plain", ".xml": "application/xml",
             ".html": "text/html", ".png": "image/png"}
    if suffix in known:
        return known[suffix]
    return "text/plain" if isinstance(data, str) else "application/octet-stream"


def _check_metadata(name: str, data: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(name, str) or not name:
        raise ValueError(f"metadata name must be a non-empty str, got {name!r}")
    if not isinstance(data, Mapping):
        raise ValueError(f"metadata {name!r} must be a mapping of str to str, got {type(data).__name__}")
    out = {}
    for key, value in data.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(
                f"metadata {name!r}: key {key!r} = {value!r} ({type(value).__name__}); "
                "MCAP metadata holds str keys and str values only"
            )
        out[key] = value
    return out


class _Channel:
    __slots__ = ("id", "topic", "types", "closed_fields", "has_wall_time", "codec", "float_names",
                 "make", "pack", "numeric", "nfields",
                 "fixed_values", "state", "schema", "pending")

    def __init__(self, channel_id: int, topic: str, types: dict[str, Any], closed_fields: bool,
                 codec: RowCodec | None, state: Any):
        self.codec = codec  # None: a JSON channel
        self.float_names = codec.float_names if codec is not None else ()
        self.make = codec.message_class if codec is not None else None  # the protobuf runtime's class
        self.pack = codec.pack if codec is not None else None  # the same bytes by struct, for a full row
        self.nfields = len(types)
        self.fixed_values = codec.fixed_values if codec is not None else None
        # sequence, last log time, live sinks and the append onto the chunk (logs.rowwriter)
        self.state = state
        self.schema: dict | None = None  # the jsonschema it was derived from
        self.pending = True  # no schema and channel records in the file yet (Recorder._register)
        self.numeric = str not in types.values()  # then sum(values) screens for NaN and infinities
        self.id = channel_id
        self.topic = topic
        self.types = types  # field name -> bool/int/float/str or _ANY
        self.closed_fields = closed_fields  # True: fields outside `types` are an error
        self.has_wall_time = "wall_time" in types

    @property
    def seq(self) -> int:
        return self.state.seq

    @property
    def last_ns(self) -> int:
        return self.state.last_ns


class _Sink:
    """The open file and its mcap writer; closed once, by close() or at exit."""

    def __init__(self, stream: BinaryIO, writer: ChunkedWriter):
        self.stream = stream
        self.writer = writer
        self.closed = False
        self.states: list[Any] = []  # the channels' states: told when the file is closed

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for state in self.states:
            state.closed = 1  # their fast paths hand every later call to the Recorder's (an error)
        try:
            self.writer.finish()
            self.stream.flush()
        finally:
            self.stream.close()


class Recorder:
    """Write one run to an MCAP file. See the module docstring for the why.

    path: the .mcap file to create (parent folders are made; an existing file
      is replaced).
    metadata: MCAP metadata records, name -> {str: str}; e.g. "scenario"
      {"toml", "path"} and "run" {"version", "controller", ...}. The "run"
      record always gets ``schema_version`` (logs.topics.SCHEMA_VERSION).
    attachments: name -> content (str is stored as UTF-8), e.g.
      {"scenario.toml": text, "settings.json": text}.
    chunk_size: bytes of message data per chunk; a chunk is written and the
      file flushed when it is complete, so this bounds what a crash loses.
    compression: "zstd" (default), "lz4" or "none".
    encoding: "protobuf" (default: one proto2 message of scalar fields per
      channel, see logs.protorow) or "json" (a jsonschema per channel: the
      format of earlier versions, still read by logs.reader). A channel
      whose schema is not scalars with identifier names (a registered
      jsonschema with other types) is JSON either way.
    profile: the MCAP header's profile string.
    sinks: live copies of what is written (e.g. hil.foxglove_live.FoxgloveLive):
      each gets open(topic, schema_name, schema_encoding, schema_data,
      message_encoding) per channel, returning log(data, log_ns) called with
      each message's bytes as written.
    native: the channels' hot path (logs.rowwriter): None follows the
      environment variable DDMR_HIL_NATIVE (auto: the C extension if built),
      True requires the C extension, False takes the pure-Python twin. The
      file is the same byte for byte either way.
    background: chunks are compressed and written by a writer thread
      (logs.mcap_writer), the same bytes; its failure is raised by the next
      flush (a chunk complete) or close() as logs.mcap_writer.ChunkWriteError.

    Not thread-safe: call it from one thread (the runner's loop).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: Mapping[str, Mapping[str, str]] = {},
        attachments: Mapping[str, bytes | str] = {},
        chunk_size: int = 64 * 1024,
        compression: str = "zstd",
        encoding: str = "protobuf",
        profile: str = PROFILE,
        sinks: Sequence[Any] = (),
        native: bool | None = None,
        background: bool = False,
    ):
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive int (bytes), got {chunk_size!r}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {list(ENCODINGS)}, got {encoding!r}")
        self.encoding = encoding
        self._State, self.native_module = native_choice(native)
        self.native = self.native_module is not None  # the C hot path (logs._row_native) is in use
        self._sinks = list(sinks)
        checked = {name: _check_metadata(name, data) for name, data in metadata.items()}
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        stream = open(self.path, "wb")
        # Chunks are cut here, at chunk_size bytes of records, and the file flushed.
        writer = ChunkedWriter(stream, compression=compression, background=background)
        self._sink = _Sink(stream, writer)
        self._finalizer = weakref.finalize(self, self._sink.close)
        self._writer = writer
        self._chunk_size = chunk_size
        self._channels: dict[str, _Channel] = {}
        self._registered: dict[str, dict] = {}
        self._nonfinite: dict[str, int] = {}
        self._encode = json.JSONEncoder(
            separators=(",", ":"), allow_nan=False, check_circular=False, default=_encode_default
        ).encode
        writer.start(profile=profile, library=f"ddmr-hil logs.recorder; {LIBRARY_IDENTIFIER}")
        checked.setdefault(META_RUN, {})
        for name, data in checked.items():
            self.add_metadata(name, data)
        for name, data in attachments.items():
            self.add_attachment(name, data, _guess_media_type(name, data))

    # -- context manager and closing -------------------------------------
    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; close the file. Idempotent."""
        self._finalizer()

    @property
    def writer_thread_id(self) -> int | None:
        """The native id of the writer thread (background=True), else None."""
        return self._writer.thread_id

    @property
    def closed(self) -> bool:
        return self._sink.closed

    def _check_open(self) -> None:
        if self._sink.closed:
            raise ValueError(f"recorder for {self.path} is closed")

    # -- schema ------------------------------------------------------------
    def register(self, topic: str, schema: Mapping[str, Any]) -> None:
        """Declare a topic's jsonschema before its first message (instead of
        deriving it from that message). Top-level "properties" with a scalar
        "type" are checked on write; additionalProperties: false makes other
        fields an error."""
        self._check_open()
        if topic in self._channels:
            raise ValueError(f"topic {topic!r}: register() must come before the first write()")
        if not isinstance(schema, Mapping) or schema.get("type") != "object":
            raise ValueError(f"topic {topic!r}: schema must be a JSON object schema with \"type\": \"object\"")
        import jsonschema  # only here: the hot path never needs it

        try:
            jsonschema.validators.validator_for(schema).check_schema(schema)
        except jsonschema.SchemaError as exc:
            raise ValueError(f"topic {topic!r}: invalid jsonschema: {exc.message}") from None
        self._registered[topic] = dict(schema)

    def _open_channel(self, topic: str, message: Mapping[str, Any], with_wall_time: bool,
                      register: bool = True) -> _Channel:
        """The channel of a topic's first message (or of a row writer's fields). register=False:
        its schema and channel records are written with its first message (a row writer
        declared for a topic that never gets one leaves no trace in the file)."""
        self._check_open()
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"topic must be a non-empty str, got {topic!r}")
        schema = self._registered.get(topic)
        if schema is None:
            first = dict(message)
            if with_wall_time:
                first["wall_time"] = 0.0
            schema = schema_for_message(topic, first)
        props = schema.get("properties", {})
        types = {}
        for name, prop in props.items():
            kind = prop.get("type") if isinstance(prop, Mapping) else None
            types[name] = _PY_TYPE_OF.get(kind, _ANY) if isinstance(kind, str) else _ANY
        closed_fields = schema.get("additionalProperties", True) is False
        codec = None
        if self.encoding == "protobuf" and types and _ANY not in types.values() and valid_field_names(types):
            codec = RowCodec(message_name(topic), types)
            closed_fields = True  # a protobuf message holds its declared fields only
        kinds, tags = layout(list(types.values())) if codec is not None else ((), ())
        channel = _Channel(0, topic, types, closed_fields, codec, self._new_state(0, topic, kinds, tags))
        channel.schema = schema
        self._channels[topic] = channel
        if register:
            self._register(channel)
        return channel

    def _register(self, channel: _Channel) -> None:
        """The channel's schema and channel records, and its live sinks: it takes messages from here on."""
        codec, topic = channel.codec, channel.topic
        if codec is not None:
            schema_id = self._writer.register_schema(name=codec.full_name, encoding="protobuf",
                                                     data=codec.schema_data)
            channel_id = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=schema_id)
        else:
            schema_id = self._writer.register_schema(
                name=topic.strip("/") or topic, encoding="jsonschema",
                data=json.dumps(channel.schema, separators=(",", ":")).encode(),
            )
            channel_id = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
        channel.id = channel_id
        channel.pending = False
        channel.state.open(channel_id)
        if self._sinks:
            if codec is not None:
                self._attach(channel, codec.full_name, "protobuf", codec.schema_data, "protobuf")
            else:
                self._attach(channel, topic.strip("/") or topic, "jsonschema",
                             json.dumps(channel.schema, separators=(",", ":")).encode(), "json")

    def _new_state(self, channel_id: int, topic: str, kinds: tuple[int, ...] = (), tags: tuple[bytes, ...] = ()):
        # the state holds the recorder weakly (its slow paths and flush): no cycle, so a
        # recorder nobody holds is still closed by its finalizer at once
        writer = self._writer
        state = self._State(channel_id, topic, writer.chunk_buffer, writer.chunk_index, self._chunk_size,
                            weakref.ref(self), kinds, tags)
        state.closed = 2  # not open yet: every call goes to the Recorder's path until _register
        self._sink.states.append(state)
        return state

    def _check_field(self, channel: _Channel, name: str, value: Any) -> None:
        """Slow path of write(): a value whose type is not exactly the declared one."""
        expected = channel.types.get(name)
        if expected is None:
            if not channel.closed_fields:
                return
            raise ValueError(
                f"topic {channel.topic!r}: field {name!r} = {value!r} is not in the channel's schema "
                f"(fields: {', '.join(channel.types)}); the schema comes from the first message "
                "unless register() declares it"
            )
        if expected is _ANY:
            return
        is_bool = isinstance(value, (bool, np.bool_))
        if expected is float and not is_bool and isinstance(value, (int, float, np.integer, np.floating)):
            return
        if expected is int and not is_bool and isinstance(value, (int, np.integer)):
            return
        if expected is bool and is_bool:
            return
        if expected is str and isinstance(value, str):
            return
        raise ValueError(
            f"topic {channel.topic!r}: field {name!r} = {value!r} ({type(value).__name__}) but the schema "
            f"says {_JSON_TYPE_OF[expected]} (from the first message unless registered); "
            "write 0.0, not 0, for a real-valued field"
        )

    # -- the hot path --------------------------------------------------------
    def write(self, topic: str, sim_time: float, message: Mapping[str, float | int | str | bool], *,
              wall_time: float | None = None) -> None:
        """Record one message at sim time ``sim_time`` (s, >= 0, not decreasing per topic).

        message: flat mapping of scalar fields. With ``wall_time`` (s, e.g.
        time.time()), the message gets a "wall_time" field and the MCAP
        publish time is that wall time. A non-finite float is written as JSON
        null (JSON has no NaN) and read back as NaN.
        """
        if type(message) is not dict:  # the JSON encoder takes dicts only
            message = dict(message)
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._open_channel(topic, message, wall_time is not None)
        elif channel.pending or self._sink.closed:
            self._check_open()
            if channel.pending:
                self._register(channel)  # declared by row_writer: this is its first message
        types = channel.types
        # every value of exactly its declared type (one C-level pass), else check each
        exact = all(map(is_, map(type, message.values()), map(types.get, message)))
        if not exact:
            for name, value in message.items():
                if type(value) is not types.get(name):
                    self._check_field(channel, name, value)
        try:
            log_ns = round(sim_time * 1e9)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"topic {topic!r}: sim_time must be a finite number of seconds, got {sim_time!r}") from None
        if log_ns < channel.last_ns:
            raise ValueError(
                f"topic {topic!r}: sim_time {sim_time!r} s is before the previous message's "
                f"{channel.last_ns / 1e9!r} s (log time is sim time and must not decrease; it starts at 0)"
            )
        if wall_time is not None:
            if not channel.has_wall_time:
                raise ValueError(f"topic {topic!r}: wall_time given but the channel's first message had none")
            message = {**message, "wall_time": wall_time}  # the argument wins over a field of that name
            publish_ns = round(wall_time * 1e9)
            exact = exact and type(wall_time) is float
        else:
            publish_ns = log_ns
        make = channel.make
        if make is not None:
            if exact and len(message) == channel.nfields:
                data = channel.pack(message)  # every field, of its exact type: one struct.pack
                # the sum of the numbers is finite if and only if each float is
                if channel.float_names and not math.isfinite(
                        sum(message.values()) if channel.numeric else sum(channel.fixed_values(message))):
                    self._count_nonfinite(topic, message)
            else:  # fields left out, numpy scalars: the protobuf runtime (a valid message all the same)
                data = make(**message).SerializeToString()
                self._count_nonfinite(topic, message)
        else:
            # orjson: ~1 us a message against ~15 us for json; it writes a
            # non-finite float as null, which is then counted here
            try:
                data = _orjson_dumps(message, option=_ORJSON_OPTS)
            except TypeError:
                data = self._encode(message).encode()
            if b"null" in data:
                self._count_nonfinite(topic, message)
        self._append(channel, log_ns, data, publish_ns)

    def row_writer(self, topic: str, field_names: Sequence[str],
                   kinds: Sequence[type]) -> Callable[..., None]:
        """A writer of whole rows of one topic: ``writer(sim_time, *values)``, the values of
        every field in the order of ``field_names``, each of its kind (float, int, bool, str).

        The record is the one ``write(topic, sim_time, dict(zip(field_names, values)))``
        writes, byte for byte, with no dict: where the C extension is built (see ``native``)
        one C call packs the protobuf row and appends it to the chunk. A value not of exactly
        its kind goes the way write() takes it (an int for a float field is written; a str
        for a float field is write()'s error, naming the topic, field and value). The channel
        opens now, with these fields (or, if it is open, must have exactly them); a JSON
        recorder's writer calls write().
        """
        self._check_open()
        names, kinds = tuple(field_names), tuple(kinds)
        if len(names) != len(kinds) or len(set(names)) != len(names):
            raise ValueError(f"topic {topic!r}: row_writer needs one kind per field and no field twice, "
                             f"got fields {names} and kinds {kinds}")
        bad = [k for k in kinds if k not in _JSON_TYPE_OF]
        if bad:
            raise ValueError(f"topic {topic!r}: kind {bad[0]!r} is not one of float, int, bool, str")
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._open_channel(topic, {n: k() for n, k in zip(names, kinds)}, False, register=False)
        if tuple(channel.types) != names or tuple(channel.types.values()) != kinds:
            raise ValueError(
                f"topic {topic!r}: row_writer fields {dict(zip(names, (k.__name__ for k in kinds)))} are not the "
                f"channel's {({n: getattr(k, '__name__', 'any') for n, k in channel.types.items()})}")
        if channel.codec is None:  # a JSON channel: write() encodes it
            return lambda sim_time, *values: self._row_slow(topic, sim_time, *values)
        return channel.state.row

    def _row_slow(self, topic: str, sim_time: float, *values: Any) -> None:
        """A row writer's call that its fast path does not take: write() of the same row."""
        self._check_open()
        channel = self._channels[topic]
        if len(values) != len(channel.types):
            raise ValueError(f"topic {topic!r}: a row of {len(values)} values, but the channel has "
                             f"{len(channel.types)} fields ({', '.join(channel.types)})")
        self.write(topic, sim_time, dict(zip(channel.types, values)))

    def write_encoded(self, topic: str, sim_time: float, data: bytes, *, schema_name: str, schema_data: bytes,
                      schema_encoding: str = "protobuf", message_encoding: str = "protobuf") -> None:
        """Record one message already encoded (e.g. a Foxglove well-known schema from
        foxglove-sdk) on a channel of its own schema; the channel opens on the first call.
        Log time and publish time are the sim time, not decreasing per topic."""
        if topic not in self._channels:
            self._open_encoded(topic, schema_name, schema_data, schema_encoding, message_encoding)
        self._encoded_slow(topic, sim_time, data)

    def _open_encoded(self, topic: str, schema_name: str, schema_data: bytes, schema_encoding: str,
                      message_encoding: str) -> _Channel:
        self._check_open()
        schema_id = self._writer.register_schema(name=schema_name, encoding=schema_encoding, data=schema_data)
        channel_id = self._writer.register_channel(topic=topic, message_encoding=message_encoding, schema_id=schema_id)
        channel = self._channels[topic] = _Channel(channel_id, topic, {}, True, None, self._new_state(channel_id, topic))
        channel.id, channel.pending = channel_id, False
        channel.state.open(channel_id)
        if self._sinks:
            self._attach(channel, schema_name, schema_encoding, schema_data, message_encoding)
        return channel

    def encoded_writer(self, topic: str, *, schema_name: str, schema_data: bytes, schema_encoding: str = "protobuf",
                       message_encoding: str = "protobuf") -> Callable[[float, bytes], None]:
        """write_encoded(topic, ...) as one call writer(sim_time, data) (the channel opens now).

        The same records as write_encoded; one C call a message where the C extension is
        built (see ``native``)."""
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._open_encoded(topic, schema_name, schema_data, schema_encoding, message_encoding)
        return channel.state.encoded

    def _encoded_slow(self, topic: str, sim_time: float, data: bytes) -> None:
        """write_encoded on an open channel (and what encoded_writer's fast path does not take)."""
        self._check_open()
        channel = self._channels[topic]
        log_ns = round(sim_time * 1e9)
        if log_ns < channel.last_ns:
            raise ValueError(f"topic {topic!r}: sim_time {sim_time!r} s is before the previous message's "
                             f"{channel.last_ns / 1e9!r} s (log time is sim time and must not decrease)")
        self._append(channel, log_ns, data, log_ns)

    def _append(self, channel: _Channel, log_ns: int, data: bytes, publish_ns: int) -> None:
        """One encoded message onto its channel: the file, the live sinks, the chunk flush
        (the channel's state does all three, as row writers do)."""
        channel.state.append(log_ns, data, publish_ns)

    def _attach(self, channel: _Channel, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> None:
        logs = [sink.open(channel.topic, schema_name, schema_encoding, schema_data, message_encoding)
                for sink in self._sinks]
        if len(logs) == 1:
            channel.state.live = logs[0]
        else:
            def live(data: bytes, log_ns: int) -> None:
                for log in logs:
                    log(data, log_ns)
            channel.state.live = live

    def _count_nonfinite(self, topic: str, message: Mapping[str, Any]) -> None:
        for value in message.values():
            if isinstance(value, (float, np.floating)) and not math.isfinite(value):
                self._nonfinite[topic] = self._nonfinite.get(topic, 0) + 1

    def flush(self) -> None:
        """Write the chunk in progress (if any) and flush the file: everything
        written so far survives a kill of this process from here on (background:
        once the writer thread has written it, at once unless it is behind)."""
        self._check_open()
        self._writer.flush()

    # -- metadata, attachments, counts -----------------------------------------
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add an MCAP metadata record (str -> str). Records of one name are
        merged by the reader, later keys winning."""
        self._check_open()
        checked = _check_metadata(name, data)
        if name == META_RUN:
            checked["schema_version"] = str(SCHEMA_VERSION)
        self._writer.add_metadata(name, checked)
        self._writer.flush_stream()

    def add_attachment(self, name: str, data: bytes | str, media_type: str = "text/plain") -> None:
        """Attach a file's content (a str is stored as UTF-8)."""
        self._check_open()
        if not isinstance(name, str) or not name:
            raise ValueError(f"attachment name must be a non-empty str, got {name!r}")
        if isinstance(data, str):
            data = data.encode()
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValueError(f"attachment {name!r} must be bytes or str, got {type(data).__name__}")
        self._writer.add_attachment(create_time=time.time_ns(), log_time=max((c.last_ns for c in self._channels.values()), default=0), name=name,
                                    media_type=media_type, data=bytes(data))
        self._writer.flush_stream()

    def counts(self) -> dict[str, int]:
        """Messages written per topic so far."""
        return {topic: c.seq for topic, c in self._channels.items() if not c.pending}

    @property
    def durable_count(self) -> int:
        """Messages in complete chunks already handed to the OS (they survive a SIGKILL);
        background: as the writer thread has written them."""
        return self._writer.durable_messages

    def nonfinite_counts(self) -> dict[str, int]:
        """Per topic, how many non-finite float values were written (NaN, infinities)."""
        out = dict(self._nonfinite)
        for topic, c in self._channels.items():
            if c.state.nonfinite:  # counted by the row writers' fast path
                out[topic] = out.get(topic, 0) + c.state.nonfinite
        return out
