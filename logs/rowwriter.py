"""A recorded channel's hot path: its sequence and times, and each message onto the open chunk.

One ``ChannelState`` per channel of a logs.recorder.Recorder. It appends a
message's MCAP Message record to the ChunkedWriter's chunk buffer and message
index (what ``ChunkedWriter.add_message`` does), counts it, hands its bytes to
the live sinks and has the recorder flush a complete chunk. Its three entries:

- ``append(log_ns, data, publish_ns)``: a message Recorder.write checked and encoded;
- ``row(t, *values)``: a row of every field of the channel, positional, in field
  order (``Recorder.row_writer``): packed here exactly as logs.protorow's
  ``RowCodec.pack`` packs the same row (the same bytes), with no dict. A value
  not of exactly its field's type, a time that is not a float or goes back, a
  closed recorder: handed to the recorder's Python path (``Recorder._row_slow``),
  which writes what write() would write or raises write()'s error;
- ``encoded(t, data)``: a message already encoded (``Recorder.encoded_writer``).

Two implementations, the same bytes (tests/test_logs_row_writer.py writes the
same calls through both and compares the files): the C extension
``logs._row_native`` (logs/row_native.c; built and cached by ``ddmr_build``,
``python -m logs.rowwriter`` builds it) and ``PyChannelState`` here. The
environment variable ``DDMR_HIL_NATIVE`` picks: ``auto`` (default: the C one
if it is built), ``on`` (built if needed; an error if it cannot be), ``off``.
"""
from __future__ import annotations

import math
import struct
import sys
from operator import is_
from pathlib import Path
from typing import Any, Callable

import ddmr_build

from .mcap_writer import MESSAGE_HEAD
from .protorow import _varint

__all__ = ["PyChannelState", "KIND_CODE", "layout", "native_module", "channel_state_class", "build"]

KIND_CODE = {float: 0, int: 1, bool: 2, str: 3}  # as row_native.c numbers them
_WIRE = {float: 1, int: 1, bool: 0, str: 2}  # protobuf wire types: double and sfixed64 are 64-bit
_FMT = {float: "d", int: "q", bool: "?"}
SOURCE = Path(__file__).with_name("row_native.c")
MODULE = "logs._row_native"


def layout(kinds: list[type]) -> tuple[tuple[int, ...], tuple[bytes, ...]]:
    """(kind codes, field tags) of a row of these kinds, field i numbered i + 1 (logs.protorow)."""
    return (tuple(KIND_CODE[k] for k in kinds),
            tuple(_varint(((i + 1) << 3) | _WIRE[k]) for i, k in enumerate(kinds)))


class PyChannelState:
    """The pure-Python twin of logs._row_native.ChannelState (see the module docstring)."""

    def __init__(self, channel_id: int, topic: str, buf: bytearray, index: dict, chunk_size: int,
                 recorder: Callable[[], Any] | None, kinds: tuple[int, ...] = (), tags: tuple[bytes, ...] = ()):
        if len(kinds) != len(tags):
            raise ValueError("kinds and tags must have the same length")
        self.channel_id, self.topic = channel_id, topic
        self._buf, self._index, self._chunk_size, self._recorder = buf, index, chunk_size, recorder
        self.seq = self.last_ns = self.nonfinite = 0
        self.closed = 0
        self.live = None
        by_code = {v: k for k, v in KIND_CODE.items()}
        types = tuple(by_code[c] for c in kinds)
        self._types = types
        self._n = len(types)
        fixed = [i for i, k in enumerate(types) if k is not str]
        self._strings = tuple((tags[i], i, {}) for i, k in enumerate(types) if k is str)
        self._fixed_at = fixed
        self._struct = struct.Struct("<" + "".join(f"{len(tags[i])}s{_FMT[types[i]]}" for i in fixed))
        self._template = [None] * (2 * len(fixed))
        self._template[0::2] = [tags[i] for i in fixed]
        self._doubles = tuple(j for j, i in enumerate(fixed) if types[i] is float)
        self._all_fixed = not self._strings

    def open(self, channel_id: int) -> None:
        """The channel is registered in the file as channel_id: messages may come."""
        self.channel_id = channel_id
        self.closed = 0

    def _slow(self, method: str, *args):
        rec = self._recorder() if self._recorder is not None else None
        if rec is None:
            raise ValueError(f"topic {self.topic!r}: its recorder is gone")
        return getattr(rec, method)(self.topic, *args)

    @staticmethod
    def _log_ns(t: Any) -> int | None:
        if type(t) is not float or not math.isfinite(t):
            return None
        p = t * 1e9
        return round(p) if -9.2e18 <= p <= 9.2e18 else None

    def row(self, t: float, *values: Any) -> None:
        log_ns = self._log_ns(t)
        if (self.closed or log_ns is None or log_ns < self.last_ns or len(values) != self._n
                or not all(map(is_, map(type, values), self._types))):
            return self._slow("_row_slow", t, *values)
        args = self._template.copy()
        if self._all_fixed:
            fixed = values
        else:
            fixed = [values[i] for i in self._fixed_at]
        args[1::2] = fixed
        try:
            head = self._struct.pack(*args)
        except struct.error:  # an int out of int64 range: write()'s error
            return self._slow("_row_slow", t, *values)
        if self._strings:
            parts = [head]
            for tag, i, cache in self._strings:
                s = values[i]
                piece = cache.get(s)
                if piece is None:
                    try:
                        b = s.encode()
                    except UnicodeEncodeError:  # a lone surrogate: write()'s error
                        return self._slow("_row_slow", t, *values)
                    piece = tag + _varint(len(b)) + b
                    if len(cache) < 32:  # the few words a field repeats ("tx", "plant"), as protorow caches them
                        cache[s] = piece
                parts.append(piece)
            data = b"".join(parts)
        else:
            data = head
        for j in self._doubles:
            if not math.isfinite(fixed[j]):
                self.nonfinite += 1
        self._add(log_ns, data, log_ns)

    def encoded(self, t: float, data: bytes) -> None:
        log_ns = self._log_ns(t)
        if self.closed or log_ns is None or log_ns < self.last_ns or type(data) is not bytes:
            return self._slow("_encoded_slow", t, data)
        self._add(log_ns, data, log_ns)

    def append(self, log_ns: int, data: bytes, publish_ns: int) -> None:
        if log_ns < 0 or publish_ns < 0:
            raise ValueError(f"topic {self.topic!r}: log time {log_ns} ns and publish time {publish_ns} ns "
                             "must be >= 0")
        self._add(log_ns, data, publish_ns)

    def _add(self, log_ns: int, data: bytes, publish_ns: int) -> None:
        buf = self._buf
        at = len(buf)
        index = self._index.get(self.channel_id)
        if index is None:
            index = self._index[self.channel_id] = []
        index += (log_ns, at)
        buf += MESSAGE_HEAD.pack(0x05, MESSAGE_HEAD.size - 9 + len(data), self.channel_id, self.seq, log_ns,
                                 publish_ns)
        buf += data
        self.seq += 1
        self.last_ns = log_ns
        if self.live is not None:
            self.live(bytes(data), log_ns)
        if len(buf) >= self._chunk_size:
            self._slow_flush()

    def _slow_flush(self) -> None:
        rec = self._recorder() if self._recorder is not None else None
        if rec is None:
            raise ValueError(f"topic {self.topic!r}: its recorder is gone")
        rec.flush()


def native_module(build: bool = False):
    """logs._row_native as ddmr_build gives it for DDMR_HIL_NATIVE (None: the Python twin)."""
    return ddmr_build.native_module(MODULE, [SOURCE], build=build)


def native_choice(native: bool | None = None):
    """(ChannelState class, the C module or None) for channel_state_class's ``native``."""
    cls = channel_state_class(native)
    return cls, (None if cls is PyChannelState else sys.modules.get(cls.__module__))


def channel_state_class(native: bool | None = None):
    """The ChannelState class to use: native None follows DDMR_HIL_NATIVE; True requires the C
    one (built if needed; ddmr_build.BuildError if it cannot be, or if DDMR_HIL_NATIVE=off);
    False is the Python twin."""
    if native is False:
        return PyChannelState
    mod = native_module(build=native is True)
    if mod is None and native is True:
        raise ddmr_build.BuildError(f"{MODULE} is not available (DDMR_HIL_NATIVE={ddmr_build.native_mode()})")
    return mod.ChannelState if mod is not None else PyChannelState


def build() -> str:
    """Build (or find cached) logs._row_native; returns which path the Recorder takes."""
    mod = native_module(build=True)
    mode = ddmr_build.native_mode()
    return (f"logs._row_native: {'C extension ' + str(getattr(mod, '__file__', '')) if mod is not None else 'pure Python'}"
            f" (DDMR_HIL_NATIVE={mode})")


if __name__ == "__main__":
    print(build())
