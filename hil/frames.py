"""The robot's CAN frames, defined once in ``ddmr.dbc`` and coded with cantools.

Every frame is classic CAN, 8 bytes, little endian. Integrity follows AUTOSAR
E2E profile 1: a CRC-8/SAE-J1850 over the frame id (2 bytes, little endian) and
data bytes 0..6, carried in byte 7, and a sequence number: WheelFeedback's 4-bit
rolling counter; TorqueCommand's 12-bit ``step``, the step of the Sync it
answers mod 4096, so that a command delayed by up to 4095 steps is still known
for what it is (see :func:`answered_step`). Values beyond a signal's DBC range
saturate at the range (cantools would refuse them).

=============  ======  ===========  ==================================================
frame          id      sender       signals
=============  ======  ===========  ==================================================
Sync           0x080   SIM          step (uint32), sim_time_us (uint32, wraps at 71 min)
TorqueCommand  0x110   CONTROLLER   tau_L, tau_R (N m, 1e-5, +-10.49), enable, ctrl_fault, step (12 bits), crc
WheelFeedback  0x120   DRIVES       omega_L, omega_R (rad/s, 1e-4), counter, fault bits, crc
=============  ======  ===========  ==================================================
"""
from __future__ import annotations

import hashlib
import json
import keyword
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import can

from ddmr_errors import FileKeyError

DBC_PATH = Path(__file__).with_name("ddmr.dbc")
# The frames the code names; their ids, the counters' moduli and the CRC's byte are read
# from the DBC below (wire_constants), so an edit of the DBC is an edit of the code.
SYNC_NAME, TORQUE_NAME, FEEDBACK_NAME = "Sync", "TorqueCommand", "WheelFeedback"


_DATABASES: dict[tuple[str, int, int], Any] = {}


def load_dbc(dbc_path: Path = DBC_PATH):
    """The cantools database of a DBC file, loaded once per process (per file version)."""
    st = os.stat(dbc_path)
    key = (str(dbc_path), st.st_mtime_ns, st.st_size)
    db = _DATABASES.get(key)
    if db is None:
        import cantools  # here, not at import: a process whose DBC layout is cached never loads it (~20 ms)

        db = _DATABASES[key] = cantools.database.load_file(str(dbc_path))
    return db


# --------------------------------------------------------------------------
# The DBC's layouts, cached
#
# What the codecs below read of a message (id, length, cycle time, senders, attributes; each signal's
# start, length, byte order, sign, conversion, range) is written, once per DBC content, as JSON
# to the per-user build cache (ddmr_build's, in dbc-layouts/, named by the DBC's sha256), and
# read from there by every later process instead of importing cantools and parsing the DBC
# (~25 ms of every controller process's start). The layout is cantools' own reading of the
# DBC, copied attribute for attribute (JSON keeps ints and floats apart and floats exact), and
# only when every signal is a plain integer one the generated codecs write (identity or linear
# conversion, no choices, no multiplexing): otherwise the cantools database is used as before.
# tests/test_frames.py checks the cached layouts against cantools' (the same generated codec
# source, the same bytes). A cache that cannot be read or written is no error.

LAYOUT_FAMILY = "dbc-layouts"
_LAYOUT_FORMAT = 2  # the JSON's shape: a change to it is a new format, older files are not read
_SIGNAL_KEYS = ("name", "start", "length", "byte_order", "is_signed", "minimum", "maximum")


class _CachedConversion:
    __slots__ = ("kind", "scale", "offset")
    is_float = False

    def __init__(self, kind: str, scale: float, offset: float):
        self.kind, self.scale, self.offset = kind, scale, offset  # kind: "identity" or "linear"


class _CachedSignal:
    """The attributes of a cantools Signal the codecs read, of a plain integer signal."""

    is_float = False
    is_multiplexer = False
    multiplexer_ids = None

    def __init__(self, d: dict[str, Any]):
        for k in _SIGNAL_KEYS:
            setattr(self, k, d[k])
        self.conversion = _CachedConversion(*d["conversion"])


class _CachedMessage:
    """The attributes of a cantools Message the codecs read (signals as _CachedSignal)."""

    def __init__(self, d: dict[str, Any]):
        self.name, self.frame_id, self.length, self.cycle_time = d["name"], d["frame_id"], d["length"], d["cycle_time"]
        self.senders: list[str] = d["senders"]
        self.attributes: dict[str, Any] = d["attributes"]
        self.signals = [_CachedSignal(s) for s in d["signals"]]

    def get_signal_by_name(self, name: str) -> _CachedSignal:
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(name)


class _CachedDatabase:
    def __init__(self, messages: list[dict[str, Any]]):
        self.messages = [_CachedMessage(m) for m in messages]

    def get_message_by_frame_id(self, frame_id: int) -> _CachedMessage:
        for m in self.messages:
            if m.frame_id == frame_id:
                return m
        raise KeyError(frame_id)


def _attributes(m) -> dict[str, Any]:
    """A message's DBC attributes by name (a cantools Message's, or a cached one's)."""
    if isinstance(m, _CachedMessage):
        return m.attributes
    return {k: a.value for k, a in (m.dbc.attributes.items() if m.dbc else ())}


def _conversion_kind(conv) -> str:
    """"identity", "linear" or "linear_int" (cantools' conversion classes), else "other"."""
    if isinstance(conv, _CachedConversion):
        return conv.kind
    from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion

    return {IdentityConversion: "identity", LinearConversion: "linear",
            LinearIntegerConversion: "linear_int"}.get(type(conv), "other")


def _describe(db) -> list[dict[str, Any]] | None:
    """The cantools database's messages as the layout cache keeps them; None if a signal is
    not one the cache describes (then the cantools database is used)."""
    out = []
    for m in db.messages:
        signals = []
        for s in m.signals:
            conv = s.conversion
            kind = _conversion_kind(conv)
            if (kind not in ("identity", "linear") or conv.is_float or s.is_float or s.choices
                    or s.multiplexer_ids or s.is_multiplexer):
                return None
            signals.append({**{k: getattr(s, k) for k in _SIGNAL_KEYS}, "conversion": [kind, conv.scale, conv.offset]})
        out.append({"name": m.name, "frame_id": m.frame_id, "length": m.length, "cycle_time": m.cycle_time,
                    "senders": list(m.senders), "attributes": _attributes(m), "signals": signals})
    return out


_LAYOUTS: dict[tuple[str, str], Any] = {}


def dbc_layout(dbc_path: Path = DBC_PATH, *, cache_root: Path | None = None):
    """The DBC's messages as the generated codecs read them: from the layout cache (no cantools),
    else the cantools database (load_dbc), whose layouts are then cached for the next process."""
    data = Path(dbc_path).read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    memo = (str(dbc_path), digest)
    if memo in _LAYOUTS:
        return _LAYOUTS[memo]
    from ddmr_build import default_cache_root

    folder = (cache_root if cache_root is not None else default_cache_root()) / LAYOUT_FAMILY
    path = folder / f"{digest[:32]}.json"
    layout = None
    try:
        doc = json.loads(path.read_bytes())
        if doc["format"] == _LAYOUT_FORMAT and doc["sha256"] == digest:
            layout = _CachedDatabase(doc["messages"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):  # absent, torn, another shape: anew
        layout = None
    if layout is None:
        layout = load_dbc(dbc_path)
        messages = _describe(layout)
        if messages is not None:
            _save_layout(folder, path, {"format": _LAYOUT_FORMAT, "sha256": digest, "messages": messages})
    _LAYOUTS[memo] = layout
    return layout


def _save_layout(folder: Path, path: Path, doc: dict[str, Any]) -> None:
    tmp = None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f)
        os.replace(tmp, path)  # whole or not at all: another process may read it now
    except OSError:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


# --------------------------------------------------------------------------
# cycle times and E2E layout, from the DBC's attributes
#
# GenMsgCycleTime (BO_, INT, ms): the nominal period of the frame (the de-facto
# standard attribute of Vector's tools; cantools reads it as Message.cycle_time).
# E2EProfile (BO_, STRING): "P01" for AUTOSAR E2E profile 1 style protection;
# E2ECounterSignal and E2ECRCSignal (BO_, STRING): the names of the frame's
# rolling-counter and CRC signals. The CRC covers the frame id (2 bytes LE) and
# every data byte before the CRC's byte.


@dataclass(frozen=True)
class E2ELayout:
    profile: str
    counter: str  # signal name
    crc: str  # signal name
    counter_modulo: int  # 2 ** the counter's length
    crc_byte: int  # the byte the CRC is in


def dbc_timing_and_e2e(db, dbc_path: Path = DBC_PATH) -> tuple[dict[int, float], dict[int, E2ELayout]]:
    """Frame id -> cycle time (s) and frame id -> E2E layout, from the DBC's attributes.

    Refuses a layout this codec cannot honour (a CRC not a whole byte, or not the frame's
    last byte), so a DBC edit fails loudly here instead of mis-coding.
    """
    cycle_times, e2e = {}, {}
    for m in db.messages:
        attrs = _attributes(m)
        if m.cycle_time:
            cycle_times[m.frame_id] = m.cycle_time / 1000
        profile = attrs.get("E2EProfile") or ""
        if not profile:
            continue
        counter, crc = m.get_signal_by_name(attrs["E2ECounterSignal"]), m.get_signal_by_name(attrs["E2ECRCSignal"])
        layout = E2ELayout(profile, counter.name, crc.name, 1 << counter.length, crc.start // 8)
        # any counter length codes: its modulus is the layout's (COUNTER_MODULO, STEP_MODULO)
        if profile != "P01" or crc.length != 8 or crc.start % 8 or layout.crc_byte != m.length - 1:
            raise ValueError(f"{Path(dbc_path).name}: {m.name}: E2E layout {layout} is not what hil/frames.py "
                             f"codes (profile P01, an 8-bit CRC in the last byte)")
        e2e[m.frame_id] = layout
    return cycle_times, e2e


class DBCError(FileKeyError):
    """The DBC lacks what the code takes from it (a frame by name, its E2E attributes)."""

    unnamed = DBC_PATH.name


@dataclass(frozen=True)
class WireConstants:
    """What the code takes from the DBC by name, read once at import (module names below)."""

    sync_id: int
    torque_id: int
    feedback_id: int
    counter_modulo: int  # WheelFeedback's rolling counter wraps at this: 2 ** its length
    step_modulo: int  # TorqueCommand's step echo (its E2E counter) wraps at this
    crc_byte: int  # the byte every E2E frame carries its CRC in; the CRC covers the bytes before it


def wire_constants(dbc_path: Path = DBC_PATH) -> WireConstants:
    """The frame ids by name, the counters' moduli and the CRC's byte, from the DBC's
    messages and E2E attributes (see dbc_timing_and_e2e), so the DBC is their one source."""
    db = dbc_layout(dbc_path)
    by_name = {m.name: m for m in db.messages}
    for name in (SYNC_NAME, TORQUE_NAME, FEEDBACK_NAME):
        if name not in by_name:
            raise DBCError(dbc_path, "BO_", name, f"no such message; it has {', '.join(sorted(by_name)) or 'none'}")
    _, e2e = dbc_timing_and_e2e(db, dbc_path)
    for name in (TORQUE_NAME, FEEDBACK_NAME):
        if by_name[name].frame_id not in e2e:
            raise DBCError(dbc_path, f"{name}.E2EProfile", "", "the frame needs E2E protection (P01)")
    torque, feedback = e2e[by_name[TORQUE_NAME].frame_id], e2e[by_name[FEEDBACK_NAME].frame_id]
    if torque.crc_byte != feedback.crc_byte:  # crc8 knows one CRC position
        raise DBCError(dbc_path, f"{TORQUE_NAME}.{torque.crc}", f"byte {torque.crc_byte}",
                       f"the CRC must be in the same byte as {FEEDBACK_NAME}'s (byte {feedback.crc_byte})")
    return WireConstants(by_name[SYNC_NAME].frame_id, by_name[TORQUE_NAME].frame_id,
                         by_name[FEEDBACK_NAME].frame_id, feedback.counter_modulo, torque.counter_modulo,
                         feedback.crc_byte)


_WIRE = wire_constants()
SYNC_ID, TORQUE_ID, FEEDBACK_ID = _WIRE.sync_id, _WIRE.torque_id, _WIRE.feedback_id  # 0x080, 0x110, 0x120
COUNTER_MODULO = _WIRE.counter_modulo  # 16: WheelFeedback's 4-bit rolling counter
STEP_MODULO = _WIRE.step_modulo  # 4096: TorqueCommand's 12-bit step echo
CRC_BYTE = _WIRE.crc_byte  # 7: the last byte of the 8-byte frames


def _crc8_table(poly: int = 0x1D) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        c = byte
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


# A 256-entry table by hand: the `crc` package's loop costs ~36 us a frame, this ~2 us,
# and the hot loop codes three frames a step. tests/test_frames.py checks it against `crc`.
_CRC8_TABLE = _crc8_table()


def crc8(frame_id: int, data: bytes) -> int:
    """CRC-8/SAE-J1850 over the data id and the data bytes before the CRC's (E2E profile 1 style)."""
    c = 0xFF
    table = _CRC8_TABLE
    for b in (frame_id & 0xFF, frame_id >> 8, *data[:CRC_BYTE]):
        c = table[c ^ b]
    return c ^ 0xFF


def dbc_sha256() -> str:
    return hashlib.sha256(DBC_PATH.read_bytes()).hexdigest()


class Decoded:
    """One decoded frame: its DBC name, signal values and CRC verdict.

    Decoded once where the frame enters (the runner's step, the controller process's
    receive) and passed along to every reader: do not modify its signals.
    """

    __slots__ = ("name", "signals", "crc_ok")

    def __init__(self, name: str, signals: dict[str, float], crc_ok: bool):
        self.name, self.signals, self.crc_ok = name, signals, crc_ok

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, Decoded) and self.name == other.name and self.signals == other.signals
                and self.crc_ok == other.crc_ok)

    __hash__ = None  # type: ignore[assignment]  # signals is a dict

    def __repr__(self) -> str:
        return f"Decoded({self.name!r}, {self.signals!r}, crc_ok={self.crc_ok})"


# ---------------------------------------------------------------------------
# Codecs generated from the DBC
#
# For each message whose signals are plain integers of one byte order (any start bit,
# length, scale, offset, signedness), load time writes the source of one encode and one
# decode function with the message's layout as constants (shifts, masks, the DBC range to
# clip to, the conversion) and compiles it: a frame is then a few integer operations, with
# no generic layers and no dict of values built on encode. The arithmetic is cantools'
# own (raw = round((value - offset) / scale), value = raw * scale + offset), so the bytes
# and values are cantools' bit for bit: tests/test_frames.py runs random values through
# both, for this DBC and for layouts it does not have (big endian, offsets). Other
# messages (float or multiplexed signals) go through cantools.
#
# DDMR_HIL_CAN_CODEC=cantools, or FrameCodec(reference=True), codes every frame through
# cantools instead: the plain path that tells a speed bug from a logic bug.

CODEC_ENV = "DDMR_HIL_CAN_CODEC"
CODECS = ("generated", "cantools")


def _shift_of(sig, nbytes: int) -> int:
    """Bit position of the signal's least significant bit in the frame read as one integer
    (little endian signals: the bytes read little endian; big endian: read big endian)."""
    if sig.byte_order == "little_endian":
        return sig.start
    # DBC big endian (Motorola): start is the most significant bit, numbered byte * 8 + bit
    # with bit 7 the byte's MSB; msb = its index counted from the frame's first bit sent
    msb = (sig.start // 8) * 8 + (7 - sig.start % 8)
    return nbytes * 8 - (msb + sig.length)


def _conversion_source(sig, var: str, env: dict[str, Any], n: int) -> tuple[str, str]:
    """(scaled -> raw, raw r -> scaled) expressions of the signal's cantools conversion."""
    conv = sig.conversion
    kind = _conversion_kind(conv)
    if kind == "identity" and not conv.is_float:
        return f"round({var})", "r"
    if kind == "linear" and not conv.is_float:
        return (f"round(({var} - {conv.offset!r}) / {conv.scale!r})",
                f"r * {conv.scale!r} + {conv.offset!r}")
    # any other conversion (integer scale, choices): cantools' own methods
    env[f"_to_raw{n}"], env[f"_to_val{n}"] = conv.numeric_scaled_to_raw, conv.raw_to_scaled
    return f"_to_raw{n}({var})", f"_to_val{n}(r, False)"


def _check_crc_signal(m, crc: str | None) -> None:
    """The CRC signal must be the frame's last byte, 8 bits (what dbc_timing_and_e2e accepts)."""
    if crc is None:
        return
    sig = m.get_signal_by_name(crc)
    if sig.length != 8 or sig.start % 8 or sig.start // 8 != 7 or m.length != 8:
        raise ValueError(f"{m.name}.{crc}: a CRC must be byte 7 of an 8-byte frame")


class _GeneratedCodec:
    """encode(**signals) -> bytes and decode(data) -> ({signal: value}, crc_ok) of one DBC message.

    crc: the name of the message's E2E CRC signal (FrameCodec.e2e[frame_id].crc), None for none.
    """

    def __init__(self, m, *, crc: str | None = None):
        _check_crc_signal(m, crc)
        with_crc = crc is not None
        orders = {s.byte_order for s in m.signals}
        if len(orders) != 1:
            raise ValueError(f"{m.name}: mixed byte orders")
        for s in m.signals:
            if s.is_float or s.multiplexer_ids or s.is_multiplexer:
                raise ValueError(f"{m.name}.{s.name}: not a plain integer signal")
            if not s.name.isidentifier() or keyword.iskeyword(s.name):
                raise ValueError(f"{m.name}.{s.name}: not usable as a Python name")
        order = "big" if orders == {"big_endian"} else "little"
        nbytes = m.length
        env: dict[str, Any] = {"_crc_table": _CRC8_TABLE}
        params, enc, dec = [], [], []
        for n, sig in enumerate(m.signals):
            var = sig.name
            if var == crc:  # set by the CRC below, not given
                dec.append(f"    out[{var!r}] = (raw >> {_shift_of(sig, nbytes)}) & {(1 << sig.length) - 1:#x}")
                continue
            mask = (1 << sig.length) - 1
            shift = _shift_of(sig, nbytes)
            to_raw, to_val = _conversion_source(sig, var, env, n)
            lo, hi = sig.minimum, sig.maximum
            clip = (f"min(max({var}, {lo!r}), {hi!r})" if lo is not None and hi is not None
                    else f"max({var}, {lo!r})" if lo is not None else f"min({var}, {hi!r})" if hi is not None
                    else var)
            # a value beyond the range saturates at it; a signal not given is 0, unclipped
            if clip != var and not ((lo is None or lo <= 0) and (hi is None or 0 <= hi)):
                params.append(f"{var}=None")
                enc.append(f"    {var} = 0 if {var} is None else {clip}")
            else:
                params.append(f"{var}=0")
                if clip != var:
                    enc.append(f"    {var} = {clip}")
            enc.append(f"    raw |= ({to_raw} & {mask:#x}) << {shift}")
            get = f"(raw >> {shift}) & {mask:#x}" if shift else f"raw & {mask:#x}"
            if sig.is_signed:
                sign = 1 << (sig.length - 1)
                get = f"(({get}) ^ {sign:#x}) - {sign:#x}"
            dec.append(f"    r = {get}")
            dec.append(f"    out[{sig.name!r}] = {to_val}")
        src = [f"def encode(*, {', '.join(params)}):", "    raw = 0", *enc,
               f"    data = raw.to_bytes({nbytes}, {order!r})"]
        if with_crc:  # E2E: CRC-8 over the id (2 bytes, little endian, folded in here) and bytes 0..6
            c = 0xFF
            for b in (m.frame_id & 0xFF, m.frame_id >> 8):
                c = _CRC8_TABLE[c ^ b]
            src += [f"    c = {c}", "    for b in data[:7]:", "        c = _crc_table[c ^ b]",
                    "    return data[:7] + bytes((c ^ 0xFF,))"]
        else:
            src.append("    return data")
        # decode(data) -> (signals, crc_ok): the CRC over bytes 0..6 against byte 7
        src += ["", "def decode(data):", f"    raw = int.from_bytes(data, {order!r})", "    out = {}", *dec]
        if with_crc:
            src += [f"    c = {c}", "    for b in data[:7]:", "        c = _crc_table[c ^ b]",
                    "    return out, (c ^ 0xFF) == data[7]"]
        else:
            src.append("    return out, True")
        self.source = "\n".join(src) + "\n"
        exec(compile(self.source, f"<{m.name} codec generated from the DBC>", "exec"), env)
        self.encode, self.decode = env["encode"], env["decode"]


def _native_layout(native, m, crc: str | None):
    """The compiled codec (hil/wire_native.c's FrameLayout) of a message the generator writes,
    from the same DBC layout; None for a conversion or range it does not code exactly (then
    the generated Python codec runs). Call after _GeneratedCodec accepted m."""
    sigs = []
    for sig in m.signals:
        conv, is_crc = sig.conversion, sig.name == crc
        kind = _conversion_kind(conv)
        # linear: 0 identity; 1 a float value; 2 cantools' integer scale and offset, an int value. Its
        # scaled_to_raw (divmod, then a division) is round((value - offset) / scale) on doubles
        # wherever the C side takes the layout (|value - offset| <= 2^53)
        if kind == "identity" and not conv.is_float:
            linear, scale, offset = 0, 1.0, 0.0
        elif kind == "linear" and not conv.is_float:
            linear, scale, offset = 1, float(conv.scale), float(conv.offset)
        elif kind == "linear_int" and conv.scale:
            linear, scale, offset = 2, float(conv.scale), float(conv.offset)
        else:
            return None
        lo, hi = (0.0, 0.0) if is_crc else (sig.minimum, sig.maximum)
        if lo is None or hi is None:  # unbounded: Python's big ints, not doubles
            return None
        sigs.append((sig.name, _shift_of(sig, m.length), sig.length, sig.is_signed, linear, scale, offset,
                     float(lo), float(hi), is_crc))
    try:
        return native.FrameLayout(m.frame_id, m.length, any(s.byte_order == "big_endian" for s in m.signals),
                                  crc is not None, sigs)
    except ValueError:  # beyond what doubles hold exactly
        return None


class _NativeCodec:
    """The generated codec's interface on the compiled FrameLayout (same bytes, same values).

    encode(**signals) maps keywords to the layout's positional order; anything the layout
    does not take (an unknown name, None, a value neither int nor float) goes to the
    generated Python codec, which codes it or says what is wrong, as without the native path.
    """

    def __init__(self, layout, py: _GeneratedCodec, m, crc: str | None):
        self.layout, self.py, self.source = layout, py, py.source
        self.decode = layout.decode
        self.encode_values = layout.encode  # positional, DBC order, the CRC left out
        # a signal not given: 0 clipped, or, if 0 is outside its range, 0 unclipped (None), as py's defaults
        self._defaults = tuple((s.name, None if (s.minimum is not None and s.minimum > 0)
                                or (s.maximum is not None and s.maximum < 0) else 0)
                               for s in m.signals if s.name != crc)
        self._names = frozenset(n for n, _ in self._defaults)

    def encode(self, **values: float) -> bytes:
        if values.keys() <= self._names and None not in values.values():
            try:
                return self.layout.encode(*[values.get(n, d) for n, d in self._defaults])
            except TypeError:  # a value type only Python's arithmetic takes (a numpy scalar)
                pass
        return self.py.encode(**values)


class _CantoolsCodec:
    """The reference path: cantools' encode and decode, with the same clipping and CRC."""

    def __init__(self, m, *, crc: str | None = None):
        _check_crc_signal(m, crc)
        self.msg, self.crc, self.with_crc = m, crc, crc is not None
        self.limits = {s.name: (s.minimum, s.maximum) for s in m.signals}

    def encode(self, **values: float) -> bytes:
        def clip(k, v):
            lo, hi = self.limits[k]
            return min(max(v, lo), hi) if lo is not None and hi is not None else v

        # a signal not given is 0; strict=False: the values are clipped to the DBC ranges already
        full = {s.name: 0 for s in self.msg.signals}
        full.update((k, clip(k, v)) for k, v in values.items())
        data = self.msg.encode(full, strict=False)
        if self.with_crc:
            data = bytearray(data)
            data[7] = crc8(self.msg.frame_id, data)
            return bytes(data)
        return data

    def decode(self, data: bytes) -> tuple[dict[str, float], bool]:
        data = bytes(data)
        return (self.msg.decode(data, decode_choices=False),
                crc8(self.msg.frame_id, data) == data[7] if self.with_crc else True)


class FrameCodec:
    """Encode and decode the robot's frames by name, from the DBC.

    reference=True (or DDMR_HIL_CAN_CODEC=cantools) codes through cantools; the default
    runs the codecs generated from the DBC: compiled (hil/wire_native.c) when DDMR_HIL_NATIVE
    selects them (see hil/wire_native.py), else the generated Python. native=True or False
    chooses here instead (True compiles if needed; ddmr_build.BuildError if it cannot).
    All give the same bytes and values; :attr:`path` says which runs.
    """

    def __init__(self, dbc_path: Path = DBC_PATH, *, reference: bool | None = None, native: bool | None = None):
        if reference is None:
            choice = os.environ.get(CODEC_ENV, "generated") or "generated"
            if choice not in CODECS:
                raise ValueError(f"{CODEC_ENV}={choice!r}: must be one of {', '.join(CODECS)}")
            reference = choice == "cantools"
        self.reference = reference
        from hil import wire_native
        native = None if reference or native is False else wire_native.required() if native else wire_native.module()
        #: "cantools", "native" (hil/wire_native.c) or "generated" (Python): the frame codec that runs
        self.path = "cantools" if reference else "generated" if native is None else "native"
        self._dbc_path = dbc_path
        # the cantools database codes the reference path; the generated codecs are written from the
        # cached layouts (dbc_layout), which spare a process cantools' import and the DBC's parse
        layouts = self.db if reference else dbc_layout(dbc_path)
        self.codecs: dict[int, _GeneratedCodec | _CantoolsCodec] = {}
        # frame id -> (name, length, decode(data) -> (signals, crc_ok))
        self._decoders: dict[int, tuple[str, int, Callable[[bytes], tuple[dict, bool]]]] = {}
        #: TorqueCommand's step echo wraps at this (from its DBC length: 4096)
        self.step_modulo = 1 << layouts.get_message_by_frame_id(TORQUE_ID).get_signal_by_name("step").length
        self.cycle_times, self.e2e = dbc_timing_and_e2e(layouts, dbc_path)  # from the DBC's attributes
        self._crc_names: dict[int, str] = {}  # frame id -> its E2E CRC signal
        for m in layouts.messages:
            crc = self.e2e[m.frame_id].crc if m.frame_id in self.e2e else None
            if crc is not None:
                self._crc_names[m.frame_id] = crc
            c: _GeneratedCodec | _NativeCodec | _CantoolsCodec
            try:
                c = _CantoolsCodec(m, crc=crc) if reference else _GeneratedCodec(m, crc=crc)
            except ValueError:  # a layout the generator does not write: cantools
                c = _CantoolsCodec(self.db.get_message_by_frame_id(m.frame_id), crc=crc)
            if native is not None and isinstance(c, _GeneratedCodec):
                layout = _native_layout(native, m, crc)
                if layout is not None:
                    c = _NativeCodec(layout, c, m, crc)
            self.codecs[m.frame_id] = c
            self._decoders[m.frame_id] = (m.name, m.length, c.decode)
        self._enc_sync = self.codecs[SYNC_ID].encode
        self._enc_torque = self.codecs[TORQUE_ID].encode
        self._enc_feedback = self.codecs[FEEDBACK_ID].encode
        # the compiled codecs, called positionally, where the DBC's signal order is the one
        # these methods pass (else None: the keyword path above)
        self._nat_sync, self._nat_torque, self._nat_feedback = (
            self._positional(i, order) for i, order in (
                (SYNC_ID, ("step", "sim_time_us")),
                (TORQUE_ID, ("tau_L", "tau_R", "enable", "ctrl_fault", "step")),
                (FEEDBACK_ID, ("omega_L", "omega_R", "counter", "fault_timeout", "fault_disabled",
                               "fault_bad_command", "fault_saturated"))))

    @property
    def db(self):
        """The DBC's cantools database (loaded on first use: the generated codecs do not need it)."""
        return load_dbc(self._dbc_path)

    @property
    def sync_msg(self):
        return self.db.get_message_by_frame_id(SYNC_ID)

    @property
    def torque_msg(self):
        return self.db.get_message_by_frame_id(TORQUE_ID)

    @property
    def feedback_msg(self):
        return self.db.get_message_by_frame_id(FEEDBACK_ID)

    def _positional(self, frame_id: int, order: tuple[str, ...]):
        c = self.codecs[frame_id]
        if isinstance(c, _NativeCodec) and tuple(n for n, _ in c._defaults) == order:
            return c.encode_values
        return None

    def encode(self, frame_id: int, values: dict[str, float]) -> bytes:
        """The data bytes of one frame from its signal values (clipped to the DBC range; the
        CRC, if the frame has one, is computed: a given crc value is ignored)."""
        crc = self._crc_names.get(frame_id)
        if crc is not None and crc in values:
            values = {k: v for k, v in values.items() if k != crc}
        return self.codecs[frame_id].encode(**values)

    def sync(self, step: int, t: float) -> can.Message:
        if self._nat_sync is not None:
            data = self._nat_sync(step, int(round(t * 1e6)) % (1 << 32))
        else:
            data = self._enc_sync(step=step, sim_time_us=int(round(t * 1e6)) % (1 << 32))
        return can.Message(arbitration_id=SYNC_ID, data=data, is_extended_id=False)

    def torque_command(self, tau_L: float, tau_R: float, *, enable: bool, step: int,
                       ctrl_fault: bool = False) -> can.Message:
        """The TorqueCommand answering the Sync of ``step`` (carried mod :attr:`step_modulo`)."""
        if self._nat_torque is not None:
            data = self._nat_torque(tau_L, tau_R, int(enable), int(ctrl_fault), step % self.step_modulo)
            return can.Message(arbitration_id=TORQUE_ID, data=data, is_extended_id=False)
        data = self._enc_torque(tau_L=tau_L, tau_R=tau_R, enable=int(enable), ctrl_fault=int(ctrl_fault),
                                step=step % self.step_modulo)
        return can.Message(arbitration_id=TORQUE_ID, data=data, is_extended_id=False)

    def wheel_feedback(self, omega_L: float, omega_R: float, *, counter: int, fault_timeout=False,
                       fault_disabled=False, fault_bad_command=False, fault_saturated=False) -> can.Message:
        if self._nat_feedback is not None:
            data = self._nat_feedback(omega_L, omega_R, counter % COUNTER_MODULO, int(fault_timeout),
                                      int(fault_disabled), int(fault_bad_command), int(fault_saturated))
            return can.Message(arbitration_id=FEEDBACK_ID, data=data, is_extended_id=False)
        data = self._enc_feedback(omega_L=omega_L, omega_R=omega_R, counter=counter % COUNTER_MODULO,
                                  fault_timeout=int(fault_timeout), fault_disabled=int(fault_disabled),
                                  fault_bad_command=int(fault_bad_command), fault_saturated=int(fault_saturated))
        return can.Message(arbitration_id=FEEDBACK_ID, data=data, is_extended_id=False)

    def decode(self, msg: can.Message) -> Decoded | None:
        """Decoded signals and CRC verdict; None for a frame id the DBC lacks or a short frame.

        Each call decodes: decode a frame once and pass the result to its readers.
        """
        if msg.is_extended_id:  # the DBC's ids are 11-bit: 0x110 extended is another frame
            return None
        d = self._decoders.get(msg.arbitration_id)
        if d is None:
            return None
        name, length, decode = d
        data = msg.data
        if len(data) != length:
            return None
        signals, crc_ok = decode(data)
        return Decoded(name, signals, crc_ok)


def answered_step(newest: int, echo: int, modulo: int) -> int:
    """The step a TorqueCommand answers: the latest step <= ``newest`` (the newest Sync sent)
    whose low bits are ``echo``. Exact for any command delayed by less than ``modulo`` steps."""
    return newest - ((newest - echo) % modulo)


def counter_delta(previous: int | None, counter: int) -> int:
    """Steps the rolling counter advanced: 1 is normal, 0 a repeat, >= 8 an old frame."""
    if previous is None:
        return 1
    return (counter - previous) % COUNTER_MODULO
