"""MAVLink 2 framing of the per-step messages with struct, byte-identical to pymavlink's.

The pose goes out and comes in once per control step; pymavlink builds a message
object, a header object and walks the CRC per byte for it. Here one message type is
framed with precompiled ``struct`` formats and the X.25 CRC is computed in C by the
standard library (``binascii.crc_hqx`` on bit-reversed bytes: CRC-16/MCRF4XX is the
reflected form of the CCITT CRC that crc_hqx computes).

Everything that defines the frame comes from pymavlink's generated dialect (field
order and struct format, message id, CRC_EXTRA, payload size): read from its message
class, or, for ODOMETRY, copied here (:data:`ODOMETRY`, checked against the dialect
by the tests) so that a process receiving poses need not import pymavlink. Only unsigned frames are framed here (signing stays with
pymavlink); ``decode`` returns None for anything it does not frame (another message,
a signed frame, a bad CRC or length), and the caller hands that to pymavlink, which
says what it is. tests/test_mavlink_pose.py holds the two paths byte for byte on
random inputs: sequence numbers, ids, trailing-zero truncation, NaN fields.

DDMR_HIL_MAVLINK_CODEC=pymavlink turns the struct path off everywhere (the plain path).

:func:`native_wire` is the same framing compiled (hil/wire_native.c's MessageWire, built
from the same struct format, id and CRC_EXTRA), selected by DDMR_HIL_NATIVE (see
hil/wire_native.py); tests/test_wire_native.py holds it to this class and to pymavlink.
"""
from __future__ import annotations

import binascii
import os
import struct
from typing import Any, NamedTuple

CODEC_ENV = "DDMR_HIL_MAVLINK_CODEC"
CODECS = ("struct", "pymavlink")

_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit)
_CRC = struct.Struct("<H")
MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
UDP_MAX_PACKET_LEN = 65535  # pymavlink's mavutil.UDP_MAX_PACKET_LEN: a read takes any datagram whole


class MessageSpec(NamedTuple):
    """What MessageWire takes of a pymavlink message class (id, name, CRC_EXTRA, wire-order struct)."""
    id: int
    msgname: str
    crc_extra: int
    unpacker: struct.Struct


# ODOMETRY and the enum values the pose link writes, as pymavlink's "common" dialect (v2) has them,
# written here so that the controller's receive side frames poses without importing the dialect
# (~75 ms of a process's start: mavutil loads every dialect). tests/test_mavlink_pose.py holds them
# to pymavlink's generated module, so a dialect update that changed them fails there.
ODOMETRY = MessageSpec(331, "ODOMETRY", 91, struct.Struct("<Qfff4fffffff21f21fBBBBb"))
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_MOCAP = 6
MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY = 197
MAV_COMP_ID_ONBOARD_COMPUTER = 191


def struct_codec_enabled() -> bool:
    """False when DDMR_HIL_MAVLINK_CODEC=pymavlink asks for the plain path."""
    choice = os.environ.get(CODEC_ENV, "struct") or "struct"
    if choice not in CODECS:
        raise ValueError(f"{CODEC_ENV}={choice!r}: must be one of {', '.join(CODECS)}")
    return choice == "struct"


def _rev16(x: int) -> int:
    return (_REV8[x & 0xFF] << 8) | _REV8[x >> 8]


def x25crc(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX (X.25) from 0xFFFF, as pymavlink's x25crc(data).crc."""
    return _rev16(binascii.crc_hqx(bytes(data).translate(_REV8), 0xFFFF))


class MessageWire:
    """Framing of one MAVLink 2 message type from pymavlink's generated class."""

    def __init__(self, msg_class: Any):
        self.msg_id: int = msg_class.id
        self.name: str = msg_class.msgname
        self.crc_extra: int = msg_class.crc_extra
        self.payload = msg_class.unpacker  # struct.Struct of the wire order (largest fields first)
        self.size = self.payload.size
        self._extra = bytes((self.crc_extra,))
        self._id_lo, self._id_hi = self.msg_id & 0xFFFF, self.msg_id >> 16

    def pack(self, seq: int, sysid: int, compid: int, *values: Any) -> bytes:
        """The unsigned frame of the message whose wire-order fields are values."""
        payload = self.payload.pack(*values)
        payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2: trailing zeros cut (one kept)
        head = _HEADER.pack(MAGIC_V2, len(payload), 0, 0, seq, sysid, compid, self._id_lo, self._id_hi)
        body = head[1:] + payload
        crc = _rev16(binascii.crc_hqx((body + self._extra).translate(_REV8), 0xFFFF))
        return head + payload + _CRC.pack(crc)

    def unpack(self, buf: bytes) -> tuple[tuple[int, int, int], tuple] | None:
        """((seq, sysid, compid), wire-order fields) of one unsigned frame of this message,
        or None for anything else (the caller asks pymavlink)."""
        n = len(buf)
        if n < 12 or buf[0] != MAGIC_V2 or buf[2] or n != 12 + buf[1]:  # incompat flags: signed
            return None
        if buf[7] | (buf[8] << 8) | (buf[9] << 16) != self.msg_id:
            return None
        plen = buf[1]
        if plen > self.size:
            return None
        crc = _rev16(binascii.crc_hqx((bytes(buf[1:10 + plen]) + self._extra).translate(_REV8), 0xFFFF))
        if crc != buf[10 + plen] | (buf[11 + plen] << 8):
            return None
        payload = bytes(buf[10:10 + plen])
        if plen < self.size:
            payload += bytes(self.size - plen)  # the truncated zeros back
        return (buf[4], buf[5], buf[6]), self.payload.unpack(payload)


def native_wire(msg_class: Any) -> Any | None:
    """The compiled framing of msg_class (pack/unpack as MessageWire's), or None: the native
    path is off or not built (DDMR_HIL_NATIVE), or the format has fields it does not frame."""
    from hil import wire_native

    mod = wire_native.module()
    if mod is None:
        return None
    try:
        return mod.MessageWire(msg_class.id, msg_class.crc_extra, msg_class.unpacker.format)
    except ValueError:  # e.g. char arrays ('s'): the struct path frames them
        return None
