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
from dataclasses import dataclass
from pathlib import Path

import can
import cantools

DBC_PATH = Path(__file__).with_name("ddmr.dbc")
SYNC_ID, TORQUE_ID, FEEDBACK_ID = 0x080, 0x110, 0x120
COUNTER_MODULO = 16  # WheelFeedback's rolling counter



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
    """CRC-8/SAE-J1850 over the data id and the first 7 data bytes (E2E profile 1 style)."""
    c = 0xFF
    table = _CRC8_TABLE
    for b in (frame_id & 0xFF, frame_id >> 8, *data[:7]):
        c = table[c ^ b]
    return c ^ 0xFF


def dbc_sha256() -> str:
    return hashlib.sha256(DBC_PATH.read_bytes()).hexdigest()


class _LittleEndianLayout:
    """One DBC message whose signals are all little-endian integers, packed as one integer.

    Built from the cantools message, so the DBC stays the single source: the scaling is
    the signal's own cantools conversion; only the bit packing is done here, in a few
    integer operations instead of cantools' generic layers (~5x faster; the hot loop codes
    several frames a step). tests/test_frames.py holds it to cantools bit for bit.
    """

    def __init__(self, message):
        self.length = message.length
        self.fields = []
        for sig in message.signals:
            if sig.byte_order != "little_endian" or sig.is_float or sig.multiplexer_ids or sig.is_multiplexer:
                raise ValueError(f"{message.name}.{sig.name}: not a plain little-endian integer signal")
            self.fields.append((sig.name, sig.start, sig.length, sig.is_signed, (1 << sig.length) - 1, sig.conversion))

    def encode(self, values: dict[str, float]) -> bytes:
        raw = 0
        for name, start, _, _, mask, conv in self.fields:
            raw |= (conv.numeric_scaled_to_raw(values.get(name, 0)) & mask) << start
        return raw.to_bytes(self.length, "little")

    def decode(self, data: bytes) -> dict[str, float]:
        raw = int.from_bytes(data, "little")
        out = {}
        for name, start, length, signed, mask, conv in self.fields:
            r = (raw >> start) & mask
            if signed and r >> (length - 1):
                r -= 1 << length
            out[name] = conv.raw_to_scaled(r, False)
        return out


@dataclass(frozen=True)
class Decoded:
    name: str
    signals: dict[str, float]
    crc_ok: bool


class FrameCodec:
    """Encode and decode the robot's frames by name, from the DBC."""

    def __init__(self, dbc_path: Path = DBC_PATH):
        self.db = cantools.database.load_file(str(dbc_path))
        self.sync_msg = self.db.get_message_by_frame_id(SYNC_ID)
        self.torque_msg = self.db.get_message_by_frame_id(TORQUE_ID)
        self.feedback_msg = self.db.get_message_by_frame_id(FEEDBACK_ID)
        #: TorqueCommand's step echo wraps at this (from its DBC length: 4096)
        self.step_modulo = 1 << self.torque_msg.get_signal_by_name("step").length
        self._limits = {
            m.frame_id: {s.name: (s.minimum, s.maximum) for s in m.signals} for m in self.db.messages
        }
        # The newest decode per frame id: a frame is decoded by several readers in one step
        # (the frame log, the drives, the runner's answer check), so the same bytes come back.
        self._last: dict[int, tuple[bytes, Decoded]] = {}
        self.cycle_times, self.e2e = dbc_timing_and_e2e(self.db)  # from the DBC's attributes
        self._layouts = {}
        for m in self.db.messages:
            try:
                self._layouts[m.frame_id] = _LittleEndianLayout(m)
            except ValueError:  # anything else goes through cantools
                pass

    def _encode(self, msg, values: dict[str, float], with_crc: bool) -> bytes:
        lim = self._limits[msg.frame_id]
        clipped = {k: min(max(v, lim[k][0]), lim[k][1]) for k, v in values.items()}
        layout = self._layouts.get(msg.frame_id)
        # strict=False: the values are clipped to the DBC ranges above already
        data = layout.encode(clipped) if layout else msg.encode(clipped, strict=False)
        if with_crc:
            data = bytearray(data)
            data[7] = crc8(msg.frame_id, data)
            return bytes(data)
        return data

    def sync(self, step: int, t: float) -> can.Message:
        data = self._encode(self.sync_msg, {"step": step, "sim_time_us": int(round(t * 1e6)) % (1 << 32)}, False)
        return can.Message(arbitration_id=SYNC_ID, data=data, is_extended_id=False)

    def torque_command(self, tau_L: float, tau_R: float, *, enable: bool, step: int,
                       ctrl_fault: bool = False) -> can.Message:
        """The TorqueCommand answering the Sync of ``step`` (carried mod :attr:`step_modulo`)."""
        data = self._encode(self.torque_msg, {"tau_L": tau_L, "tau_R": tau_R, "enable": int(enable),
                                              "ctrl_fault": int(ctrl_fault), "step": step % self.step_modulo},
                            True)
        return can.Message(arbitration_id=TORQUE_ID, data=data, is_extended_id=False)

    def wheel_feedback(self, omega_L: float, omega_R: float, *, counter: int, fault_timeout=False,
                       fault_disabled=False, fault_bad_command=False, fault_saturated=False) -> can.Message:
        data = self._encode(self.feedback_msg, {
            "omega_L": omega_L, "omega_R": omega_R, "counter": counter % COUNTER_MODULO,
            "fault_timeout": int(fault_timeout), "fault_disabled": int(fault_disabled),
            "fault_bad_command": int(fault_bad_command), "fault_saturated": int(fault_saturated)}, True)
        return can.Message(arbitration_id=FEEDBACK_ID, data=data, is_extended_id=False)

    def decode(self, msg: can.Message) -> Decoded | None:
        """Decoded signals and CRC verdict; None for a frame id the DBC lacks or a short frame.

        The result is shared with later decodes of the same bytes: do not modify its signals.
        """
        if msg.is_extended_id:  # the DBC's ids are 11-bit: 0x110 extended is another frame
            return None
        data = bytes(msg.data)
        last = self._last.get(msg.arbitration_id)
        if last is not None and last[0] == data:
            return last[1]
        try:
            m = self.db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            return None
        if len(data) != m.length:
            return None
        layout = self._layouts.get(msg.arbitration_id)
        signals = layout.decode(data) if layout else m.decode(data, decode_choices=False)
        crc_ok = True
        if "crc" in signals:
            crc_ok = crc8(msg.arbitration_id, data) == data[7]
        dec = Decoded(m.name, signals, crc_ok)
        self._last[msg.arbitration_id] = (data, dec)
        return dec


def answered_step(newest: int, echo: int, modulo: int) -> int:
    """The step a TorqueCommand answers: the latest step <= ``newest`` (the newest Sync sent)
    whose low bits are ``echo``. Exact for any command delayed by less than ``modulo`` steps."""
    return newest - ((newest - echo) % modulo)


def counter_delta(previous: int | None, counter: int) -> int:
    """Steps the rolling counter advanced: 1 is normal, 0 a repeat, >= 8 an old frame."""
    if previous is None:
        return 1
    return (counter - previous) % COUNTER_MODULO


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


def dbc_timing_and_e2e(db) -> tuple[dict[int, float], dict[int, E2ELayout]]:
    """Frame id -> cycle time (s) and frame id -> E2E layout, from the DBC's attributes.

    Refuses a layout this codec cannot honour (a CRC not a whole byte, a counter modulo
    other than COUNTER_MODULO on WheelFeedback), so a DBC edit fails loudly here instead of mis-coding.
    """
    cycle_times, e2e = {}, {}
    for m in db.messages:
        attrs = {k: a.value for k, a in (m.dbc.attributes.items() if m.dbc else ())}
        if m.cycle_time:
            cycle_times[m.frame_id] = m.cycle_time / 1000
        profile = attrs.get("E2EProfile") or ""
        if not profile:
            continue
        counter, crc = m.get_signal_by_name(attrs["E2ECounterSignal"]), m.get_signal_by_name(attrs["E2ECRCSignal"])
        layout = E2ELayout(profile, counter.name, crc.name, 1 << counter.length, crc.start // 8)
        # WheelFeedback's counter is coded modulo COUNTER_MODULO; TorqueCommand's step echo
        # takes its modulo from the DBC (FrameCodec.step_modulo), so any length codes
        expected_modulo = COUNTER_MODULO if m.frame_id == FEEDBACK_ID else layout.counter_modulo
        if profile != "P01" or crc.length != 8 or crc.start % 8 or layout.counter_modulo != expected_modulo \
                or layout.crc_byte != m.length - 1:
            raise ValueError(f"{DBC_PATH.name}: {m.name}: E2E layout {layout} is not what hil/frames.py codes "
                             f"(profile P01, an 8-bit CRC in the last byte, WheelFeedback's counter "
                             f"modulo {COUNTER_MODULO})")
        e2e[m.frame_id] = layout
    return cycle_times, e2e
