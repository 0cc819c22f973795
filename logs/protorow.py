"""One flat row of scalars as a protobuf message: the Recorder's per-message encoding.

A channel's fields (name -> float, int, bool or str, from its first message
or a registered jsonschema) become one proto2 message with one optional
field per name, numbered in order: float -> ``double``, int -> ``sfixed64``
(fixed width: no varint loop, and Foxglove plots it), bool -> ``bool``,
str -> ``string``. The schema is the ``google.protobuf.FileDescriptorSet``
of MCAP's ``protobuf`` encoding, so the ``mcap`` reader with
``mcap-protobuf-support``, and Foxglove, decode it with nothing of ours;
proto2 ``optional`` keeps presence, so a field a message leaves out reads
back as missing, as in JSON. NaN and infinities are stored as they are
(JSON could not) and read back as None by ``decode``, as JSON's null was.

Encoding and decoding go through the protobuf runtime's C implementation
(upb): a message class built from the descriptor, ``Class(**row)``, and
``ListFields()`` to read back.
"""
from __future__ import annotations

import math
import re
import struct
from collections.abc import Mapping
from operator import itemgetter
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

__all__ = ["RowCodec", "message_name", "valid_field_names", "runtime_class", "JSON_TYPE"]

_FD = descriptor_pb2.FieldDescriptorProto
_PROTO_TYPE = {float: _FD.TYPE_DOUBLE, int: _FD.TYPE_SFIXED64, bool: _FD.TYPE_BOOL, str: _FD.TYPE_STRING}
_KIND_OF_PROTO = {_FD.TYPE_DOUBLE: float, _FD.TYPE_FLOAT: float, _FD.TYPE_BOOL: bool, _FD.TYPE_STRING: str,
                  **{t: int for t in (_FD.TYPE_SFIXED64, _FD.TYPE_INT64, _FD.TYPE_SINT64, _FD.TYPE_INT32,
                                      _FD.TYPE_SINT32, _FD.TYPE_SFIXED32, _FD.TYPE_UINT32, _FD.TYPE_UINT64,
                                      _FD.TYPE_FIXED32, _FD.TYPE_FIXED64, _FD.TYPE_ENUM)}}
JSON_TYPE = {float: "number", int: "integer", bool: "boolean", str: "string"}
PACKAGE = "ddmr_hil"
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def valid_field_names(names) -> bool:
    """True when every name can be a protobuf field name."""
    return all(isinstance(n, str) and _IDENT.match(n) for n in names)


def message_name(topic: str) -> str:
    """/plant/state -> ddmr_hil.PlantState, /can/TorqueCommand -> ddmr_hil.CanTorqueCommand."""
    parts = [p for p in re.split(r"[^A-Za-z0-9]+", topic) if p]
    name = "".join(p[0].upper() + p[1:] for p in parts) or "Row"
    return f"{PACKAGE}.{name if name[0].isalpha() else 'T' + name}"


def file_descriptor_set(full_name: str, kinds: Mapping[str, type]) -> bytes:
    package, _, name = full_name.rpartition(".")
    fdp = descriptor_pb2.FileDescriptorProto(name=f"{full_name.replace('.', '/')}.proto", package=package,
                                             syntax="proto2")
    msg = fdp.message_type.add(name=name)
    for i, (field, kind) in enumerate(kinds.items()):
        msg.field.add(name=field, number=i + 1, type=_PROTO_TYPE[kind], label=_FD.LABEL_OPTIONAL)
    return descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()


def runtime_class(fds_bytes: bytes, full_name: str):
    """The protobuf runtime's message class of ``full_name`` from a serialized FileDescriptorSet."""
    pool = descriptor_pool.DescriptorPool()
    pending = list(descriptor_pb2.FileDescriptorSet.FromString(fds_bytes).file)
    while pending:  # each file after its dependencies
        added = False
        for fdp in list(pending):
            try:
                pool.Add(fdp)
            except TypeError:
                continue
            pending.remove(fdp)
            added = True
        if not added:
            pool.Add(pending[0])  # raises the runtime's own message about the missing dependency
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(full_name))


_WIRE = {float: 1, int: 1, bool: 0, str: 2}
_FMT = {float: "d", int: "q", bool: "?"}


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _repeated(field) -> bool:
    flag = getattr(field, "is_repeated", None)  # protobuf >= 6; FieldDescriptor.label before
    return bool(flag) if flag is not None else field.label == _FD.LABEL_REPEATED


class RowCodec:
    """One channel's rows. kinds: field name -> float/int/bool/str, in field-number order."""

    def __init__(self, full_name: str, kinds: Mapping[str, type], schema_data: bytes | None = None):
        self.full_name = full_name
        self.kinds = dict(kinds)
        self.schema_data = schema_data if schema_data is not None else file_descriptor_set(full_name, self.kinds)
        self._cls = self.message_class = runtime_class(self.schema_data, full_name)
        self.float_names = tuple(n for n, k in self.kinds.items() if k is float)
        self._segments = self._layout() if schema_data is None or self._is_own_layout() else None
        self.pack = self._compile_pack() if self._segments is not None else self.encode

    def _is_own_layout(self) -> bool:
        fields = self._cls.DESCRIPTOR.fields
        return all(f.number == i + 1 and f.type == _PROTO_TYPE[self.kinds[f.name]] for i, f in enumerate(fields))

    def _layout(self):
        """The wire layout of a row with every field present, as pack() writes it: the fixed-size
        fields in field-number order as one Struct of (tag, value) pairs, then the strings in
        field-number order (protobuf lets fields come in any order on the wire)."""
        fmt, names, tags, strings = "<", [], [], []
        for i, (name, kind) in enumerate(self.kinds.items()):
            tag = _varint(((i + 1) << 3) | _WIRE[kind])
            if kind is str:
                strings.append((None, name, tag))
            else:
                fmt += f"{len(tag)}s" + _FMT[kind]
                names.append(name)
                tags.append(tag)
        return [(struct.Struct(fmt), tuple(names), tuple(tags))] + strings

    @classmethod
    def from_schema(cls, full_name: str, data: bytes) -> RowCodec:
        """The codec of a recorded channel (any message of scalar fields; others raise ValueError)."""
        klass = runtime_class(data, full_name)
        kinds = {}
        for f in klass.DESCRIPTOR.fields:
            kind = _KIND_OF_PROTO.get(f.type)
            if kind is None or _repeated(f):
                raise ValueError(f"field {f.name!r} of {full_name} is not a scalar")
            kinds[f.name] = kind
        return cls(full_name, kinds, data)

    def json_schema(self) -> dict:
        """The fields as the jsonschema a JSON channel carries (what Run.schema() returns)."""
        return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": self.full_name, "type": "object",
                "properties": {n: {"type": JSON_TYPE[k]} for n, k in self.kinds.items()},
                "additionalProperties": False}

    def _compile_pack(self):
        """pack(row): a row with every field, each of exactly its kind, by one struct.pack (and the
        strings after it); KeyError if a field is missing. Also sets fixed_values(row), the tuple
        of the fixed-size values (their sum is finite if and only if every float is)."""
        (st, names, tags), strings = self._segments[0], self._segments[1:]
        template = [None] * (2 * len(names))
        template[0::2] = tags
        if len(names) > 1:
            get = itemgetter(*names)
        elif names:
            get = lambda m, _n=names[0]: (m[_n],)  # noqa: E731
        else:
            get = lambda m: ()  # noqa: E731
        self.fixed_values = get
        pack = st.pack
        if not strings:
            def pack_fixed(row: Mapping[str, Any]) -> bytes:
                args = template.copy()
                args[1::2] = get(row)
                return pack(*args)

            return pack_fixed
        # A string field's bytes (tag, length, UTF-8) by value, for the first few values seen: most
        # are a handful of words ("tx", "rx", "plant", "pose"); a field of ever new values (hex
        # frames) fills its cache once and is then encoded each time.
        string_fields = [(tag, itemgetter(name), {}) for _, name, tag in strings]

        def pack_mixed(row: Mapping[str, Any]) -> bytes:
            args = template.copy()
            args[1::2] = get(row)
            parts = [pack(*args)]
            for tag, field, cache in string_fields:
                s = field(row)
                piece = cache.get(s)
                if piece is None:
                    b = s.encode()
                    piece = tag + _varint(len(b)) + b
                    if len(cache) < 32:
                        cache[s] = piece
                parts.append(piece)
            return b"".join(parts)

        return pack_mixed

    def encode(self, row: Mapping[str, Any]) -> bytes:
        """A row whose values are already checked against the kinds (numpy scalars are fine)."""
        return self._cls(**row).SerializeToString()

    def decode(self, data: bytes) -> dict[str, Any]:
        """One row as a dict, in field order; fields left out are absent; NaN and infinities are None."""
        if self._segments is not None:
            try:
                row = self._decode_layout(data)
            except (struct.error, IndexError, UnicodeDecodeError):
                row = None
            if row is not None:
                return row
        # a field left out, a NaN, or another encoder's layout: the runtime reads any valid message
        row = {f.name: v for f, v in self._cls.FromString(data).ListFields()}
        for name in self.float_names:
            v = row.get(name)
            if v is not None and not math.isfinite(v):
                row[name] = None
        return row

    def _decode_layout(self, data: bytes) -> dict[str, Any] | None:
        """The row if ``data`` has exactly the full layout, else None."""
        row: dict[str, Any] = {}
        pos = 0
        for st, names, tags in self._segments:
            if st is not None:
                vals = st.unpack_from(data, pos)
                if vals[0::2] != tags:
                    return None
                values = vals[1::2]
                if not math.isfinite(sum(values)):
                    return None  # a NaN or infinity: the general path turns it into None
                row.update(zip(names, values))
                pos += st.size
            else:
                end = pos + len(tags)
                if data[pos:end] != tags:
                    return None
                n = data[end]
                pos = end + 1
                if n & 0x80:
                    n, shift = n & 0x7F, 7
                    while True:
                        b = data[pos]
                        pos += 1
                        n |= (b & 0x7F) << shift
                        shift += 7
                        if not b & 0x80:
                            break
                if pos + n > len(data):
                    return None
                row[names] = data[pos:pos + n].decode()
                pos += n
        return row if pos == len(data) else None
