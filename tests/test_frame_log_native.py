"""The runner's CAN frame log through the compiled frame_rows (hil/wire_native.c) against its
Python twin (hil.runner._FrameLog._rows_py): the same rows, value for value and type for type,
to the same writers, in the same order, for the frames a run meets and the odd ones a fault or
a foreign node brings (an extended id, an id the DBC lacks, a short frame, a bad CRC, a frame's
data as bytes, a sender the bus names, a sender label from the guard).

Skipped (saying why) only where no C compiler exists.
"""
from __future__ import annotations

import math
import os
import random
import shutil

import can
import pytest

from hil.canbus.unix_socket import Frame, NodeInfo
from hil.frames import FEEDBACK_ID, SYNC_ID, TORQUE_ID, FrameCodec
from hil.runner import _Decodes, _FrameLog

_COMPILER = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(not _COMPILER, reason="no C compiler: the compiled wire codecs cannot be built")


@pytest.fixture(scope="module")
def codec():
    mp = pytest.MonkeyPatch()
    mp.setenv("DDMR_HIL_NATIVE", "on")
    try:
        c = FrameCodec(native=True)
        assert c.path == "native"
        yield c
    finally:
        mp.undo()


def _bits(v):
    return (type(v).__name__, v.hex() if isinstance(v, float) else v)


class _Rows:
    """A Rows factory that keeps every row written, in order, with its topic."""

    def __init__(self):
        self.written: list[tuple] = []

    def __call__(self, topic, fields, kinds):
        assert len(fields) == len(kinds)

        def write(t, *values):
            assert len(values) == len(fields)
            self.written.append((topic, _bits(t), tuple(map(_bits, values))))
        return write


def _frames(codec: FrameCodec, rng: random.Random) -> list[can.Message]:
    k = rng.randrange(0, 5000)
    out = [codec.wheel_feedback(rng.uniform(-80, 80), rng.uniform(-80, 80), counter=k,
                                fault_timeout=rng.random() < 0.3, fault_saturated=rng.random() < 0.3),
           codec.sync(k, k * 0.01),
           codec.torque_command(rng.uniform(-3, 3), rng.uniform(-3, 3), enable=rng.random() < 0.8, step=k)]
    bad = bytearray(out[2].data)
    bad[rng.randrange(8)] ^= 1 << rng.randrange(8)  # a bit flipped: the CRC fails
    out.append(can.Message(arbitration_id=TORQUE_ID, data=bad, is_extended_id=False))
    out.append(can.Message(arbitration_id=TORQUE_ID, data=bytes(out[2].data), is_extended_id=False))  # bytes data
    out.append(can.Message(arbitration_id=SYNC_ID, data=out[1].data, is_extended_id=True))  # extended: no decode
    out.append(can.Message(arbitration_id=0x7AB, data=b"\x01\x02", is_extended_id=False))  # not in the DBC
    out.append(can.Message(arbitration_id=FEEDBACK_ID, data=out[0].data[:5], is_extended_id=False))  # short
    fr = Frame(arbitration_id=TORQUE_ID, data=out[2].data, is_extended_id=False)
    fr.sender = NodeInfo(3, 4242, "controller")  # the socket bus names the sender
    out.append(fr)
    fr2 = Frame(arbitration_id=SYNC_ID, data=out[1].data, is_extended_id=False)
    fr2.sender = None
    out.append(fr2)
    rng.shuffle(out)
    return out


def _log(codec: FrameCodec, native: bool, calls) -> list[tuple]:
    rows = _Rows()
    log = _FrameLog(lambda topic, t, msg: None, _Decodes(codec), rows=rows, codec=codec)
    if not native:
        log._native = None
    else:
        assert log._native is not None
    labels = {}

    def label(msg, sender):  # as the guard's: a word from the frame, called once a frame
        labels[id(msg)] = labels.get(id(msg), 0) + 1
        return sender if msg.arbitration_id != 0x7AB else "foreign"

    for frames, t, direction in calls:
        log.decode.next_step()
        log.guard = type("G", (), {"label": staticmethod(label)})() if direction == "rx" else None
        log(frames, t, "sim" if direction == "tx" else "controller", direction)
    assert all(n == 1 for n in labels.values())
    # the wall time of a call is the clock's: the same for both only by chance, so compared as a float
    return [(topic, t, tuple(v if i != 1 or topic != "/can/raw" else v[0] for i, v in enumerate(values)))
            for topic, t, values in rows.written]


def test_frame_rows_are_the_twins(codec):
    rng = random.Random(11)
    calls = [(_frames(codec, rng), k * 0.01, rng.choice(("tx", "rx"))) for k in range(300)]
    calls.append(([], 3.5, "tx"))
    py, nat = _log(codec, False, calls), _log(codec, True, calls)
    assert len(py) > 300 * 10
    assert py == nat
    topics = {r[0] for r in py}
    assert {"/can/raw", "/can/TorqueCommand", "/can/Sync", "/can/WheelFeedback"} <= topics


def test_frame_rows_values_are_the_decoders(codec):
    """Independent of the twin: a decoded row is the codec's decode of the frame, as floats."""
    rows = _Rows()
    log = _FrameLog(lambda topic, t, msg: None, _Decodes(codec), rows=rows, codec=codec)
    msgs = [codec.torque_command(1.25, -0.5, enable=True, step=77), codec.sync(77, 0.77)]
    for _ in range(3):  # the first call teaches frame_rows the ids; the others are its own
        log.decode.next_step()
        log(msgs, 0.77, "sim", "tx")
    tq = [r for r in rows.written if r[0] == "/can/TorqueCommand"]
    assert len(tq) == 3 and tq[0] == tq[2]
    signals, crc_ok = codec.codecs[TORQUE_ID].decode(msgs[0].data)
    assert tq[2][2] == (_bits(0.77), *(_bits(float(v)) for v in signals.values()), _bits(int(crc_ok)),
                        _bits("tx"))
    raw = [r for r in rows.written if r[0] == "/can/raw"]
    assert raw[-1][2][6] == _bits(bytes(msgs[1].data).hex()) and raw[-1][2][2] == _bits(SYNC_ID)
    assert raw[-1][2][1][0] == "float" and math.isfinite(float.fromhex(raw[-1][2][1][1]))  # the wall time


def test_frame_rows_fill_the_steps_decode_memo(codec):
    """A frame decoded by frame_rows is in the step's memo as the codec decodes it (names, values
    and their types, CRC verdict): the drives and the controller read it without a second decode."""
    calls = []
    decodes = _Decodes(codec)
    inner = decodes._decode

    def counted(msg):
        calls.append(msg)
        return inner(msg)
    log = _FrameLog(lambda topic, t, msg: None, decodes, rows=_Rows(), codec=codec)
    decodes._decode = counted  # after the log took the memo: its decodes are counted from here
    sync, tq = codec.sync(5, 0.05), codec.torque_command(0.5, -0.25, enable=True, step=5)
    bad = can.Message(arbitration_id=TORQUE_ID, data=bytes(b ^ 0xFF for b in tq.data), is_extended_id=False)
    log([sync, tq, bad], 0.05, "sim", "tx")  # the first sight of each id: the twin's, which decodes
    decodes.next_step()
    calls.clear()
    log([sync, tq, bad], 0.06, "sim", "tx")
    assert calls == []  # frame_rows decoded them itself
    for msg in (sync, tq, bad):
        dec = decodes(msg)
        want = codec.decode(msg)
        assert dec == want and list(map(_bits, dec.signals.values())) == list(map(_bits, want.signals.values()))
    assert calls == [] and decodes(bad).crc_ok is False
    other = codec.sync(6, 0.06)
    assert decodes(other) == codec.decode(other) and calls == [other]  # not in the memo: decoded
