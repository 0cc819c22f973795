"""The compiled wire codecs (hil/wire_native.c) against the Python paths and the libraries.

Random values go through three codecs that must agree bit for bit: the compiled one,
the pure-Python one (the generated CAN codec, the struct MAVLink framing) and the
library (cantools, pymavlink). Saturation at the DBC range, negative values, exact .5
ties in raw units and NaN/inf included. Then a whole lockstep run with
DDMR_HIL_NATIVE=on and =off records the same plant states and torques.

Skipped (saying why) only where no C compiler exists.
"""
from __future__ import annotations

import dataclasses
import math
import os
import shutil

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil.frames import DBC_PATH, FrameCodec, _GeneratedCodec, _native_layout, crc8

_COMPILER = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(not _COMPILER, reason="no C compiler: the compiled wire codecs cannot be built")


@pytest.fixture(scope="module")
def native():
    from hil import wire_native

    mp = pytest.MonkeyPatch()
    mp.setenv("DDMR_HIL_NATIVE", "on")
    try:
        yield wire_native.required()
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def codecs(native):
    fast, py, ref = FrameCodec(native=True), FrameCodec(native=False), FrameCodec(reference=True)
    assert fast.path == "native" and py.path == "generated" and ref.path == "cantools"
    assert {type(c).__name__ for c in fast.codecs.values()} == {"_NativeCodec"}
    return fast, py, ref


def _bits(values):
    """Values with floats as their bits (NaN, -0.0 exact) and types kept."""
    return [(type(v).__name__, v.hex() if isinstance(v, float) else v) for v in values]


@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=12))
def test_crc8_is_the_pythons(native, frame_id, data):
    assert native.crc8(frame_id, data) == crc8(frame_id, data)


# ---- CAN frames ---------------------------------------------------------------------------

_OTHER_DBC = """VERSION ""
BU_: A B
BO_ 273 Other: 8 A
 SG_ speed : 7|16@0- (0.01,-5) [-300|300] "m/s" B
 SG_ mode : 23|3@0+ (1,2) [2|9] "" B
 SG_ temp : 20|13@0+ (0.5,-40) [-40|4055.5] "C" B
 SG_ step : 39|24@0+ (1,0) [0|16777215] "" B
 SG_ flag : 63|1@0+ (1,0) [0|1] "" B
BO_ 274 Little: 7 A
 SG_ a : 3|11@1- (0.25,1.5) [-250|250] "" B
 SG_ b : 14|20@1+ (1e-3,0) [0|1048.575] "" B
 SG_ c : 34|9@1+ (1,-100) [-100|411] "" B
 SG_ d : 43|5@1- (1,0) [-16|15] "" B
 SG_ e : 48|8@1+ (1,0) [3|200] "" B
"""


def _value(sig, data):
    """A value of any kind the codecs must agree on: in range, beyond it, at its edges, an
    exact .5 tie in raw units, an int, -0.0."""
    lo, hi, scale, offset = sig.minimum, sig.maximum, sig.scale, sig.offset
    span = hi - lo
    kind = data.draw(st.sampled_from(["float", "beyond", "edge", "tie", "int", "zero"]), f"{sig.name} kind")
    if kind == "float":
        return data.draw(st.floats(lo, hi), sig.name)
    if kind == "beyond":
        return data.draw(st.floats(lo - 3 * span - 1, lo) | st.floats(hi, hi + 3 * span + 1)
                         | st.sampled_from([1e300, -1e300, math.inf, -math.inf]), sig.name)
    if kind == "edge":
        return data.draw(st.sampled_from([lo, hi, math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf),
                                          math.nextafter(lo, math.inf), math.nextafter(hi, -math.inf)]), sig.name)
    if kind == "tie":  # (raw + 0.5) units: exact in doubles for a binary scale, near one otherwise
        raw = data.draw(st.integers(int((lo - offset) / scale) - 2, int((hi - offset) / scale) + 1), sig.name)
        return (raw + 0.5) * scale + offset
    if kind == "int":
        return data.draw(st.integers(int(lo) - 5, int(hi) + 5) | st.integers(-2**70, 2**70)
                         | st.sampled_from([2**53 + 1, -2**53 - 1, 2**63, -2**64]), sig.name)
    return data.draw(st.sampled_from([0.0, -0.0, 0, False, True]), sig.name)


def _three_way(m, gen_fast, gen_py, values, ref_encode=None):
    """Encode values with the compiled and the Python codec: the same bytes, or the same error."""
    def attempt(enc):
        try:
            return enc(**values)
        except (ValueError, TypeError, OverflowError) as e:
            return (type(e), str(e))

    a, b = attempt(gen_fast), attempt(gen_py)
    assert a == b, values
    if isinstance(a, bytes) and ref_encode is not None:
        assert a == ref_encode(values)
    return a


@settings(deadline=None, max_examples=400)
@given(st.sampled_from(["Sync", "TorqueCommand", "WheelFeedback"]), st.data())
def test_the_compiled_frame_codec_is_the_generated_one_and_cantools(codecs, name, data):
    fast, py, ref = codecs
    m = fast.db.get_message_by_name(name)
    crc = fast._crc_names.get(m.frame_id)
    values = {s.name: _value(s, data) for s in m.signals if s.name != crc}
    if data.draw(st.booleans(), "leave some out"):  # a signal not given is 0 (unclipped if out of range)
        values = {k: v for k, v in values.items() if data.draw(st.booleans(), f"keep {k}")}
    nan = data.draw(st.sampled_from([None, *values]), "a NaN") if values else None
    if nan is not None:
        values[nan] = math.nan
    finite = all(not (isinstance(v, float) and math.isnan(v)) for v in values.values())
    out = _three_way(m, fast.codecs[m.frame_id].encode, py.codecs[m.frame_id].encode, values,
                     (lambda v: ref.encode(m.frame_id, v)) if finite else None)
    assert isinstance(out, bytes) == finite  # NaN: ValueError on both paths, as round(nan)
    # decode of any 8 bytes (CRC right or wrong): same values, same types, same verdict
    for raw in (out if finite else bytes(8), bytes(data.draw(st.binary(min_size=8, max_size=8), "raw"))):
        msg = can.Message(arbitration_id=m.frame_id, data=raw, is_extended_id=False)
        got, want, lib = fast.decode(msg), py.decode(msg), ref.decode(msg)
        assert got == want == lib
        assert _bits(got.signals.values()) == _bits(want.signals.values())
        assert list(got.signals) == list(want.signals)
        vals, ok = fast.codecs[m.frame_id].layout.decode_values(raw)
        assert _bits(vals) == _bits(want.signals.values()) and ok == want.crc_ok


@settings(deadline=None, max_examples=300)
@given(st.floats(-20, 20) | st.sampled_from([10.48575, -10.48576, 10.485755, -10.485765, 5e-6, -5e-6, 1.5e-5]),
       st.floats(-20, 20), st.booleans(), st.booleans(), st.integers(0, 10**6),
       st.floats(-900, 900) | st.sampled_from([0.00005, -0.00015, 838.86075]), st.floats(-900, 900),
       st.integers(0, 1000), st.booleans(), st.floats(0, 4000))
def test_the_hot_path_frames_are_the_pythons(codecs, tau_L, tau_R, enable, fault, step, oL, oR, counter, sat, t):
    fast, py, _ = codecs
    assert fast._nat_torque is not None and fast._nat_sync is not None and fast._nat_feedback is not None
    pairs = [(c.torque_command(tau_L, tau_R, enable=enable, step=step, ctrl_fault=fault),
              c.wheel_feedback(oL, oR, counter=counter, fault_saturated=sat, fault_timeout=not sat),
              c.sync(step, t)) for c in (fast, py)]
    for a, b in zip(*pairs):
        assert bytes(a.data) == bytes(b.data) and a.arbitration_id == b.arbitration_id


@settings(deadline=None, max_examples=300)
@given(st.sampled_from(["Other", "Little"]), st.data())
def test_the_compiled_layout_follows_any_integer_layout_of_a_dbc(native, tmp_path_factory, name, data):
    path = tmp_path_factory.getbasetemp() / "other_native.dbc"
    if not path.exists():
        path.write_text(_OTHER_DBC)
    db = cantools.database.load_file(str(path))
    m = db.get_message_by_name(name)
    gen = _GeneratedCodec(m)
    layout = _native_layout(native, m, None)
    assert layout is not None and layout.names == tuple(s.name for s in m.signals)
    from hil.frames import _NativeCodec

    fast = _NativeCodec(layout, gen, m, None)
    values = {s.name: _value(s, data) for s in m.signals}
    if data.draw(st.booleans(), "leave some out"):
        values = {k: v for k, v in values.items() if data.draw(st.booleans(), f"keep {k}")}
    finite = all(not (isinstance(v, float) and math.isnan(v)) for v in values.values())

    def lib(v):
        full = {s.name: 0 for s in m.signals}  # what the generated codec does with a signal not given
        for s in m.signals:
            if s.name in v:
                full[s.name] = min(max(v[s.name], s.minimum), s.maximum)
            elif s.minimum > 0 or s.maximum < 0:
                return None
        return m.encode(full, strict=False)

    out = _three_way(m, fast.encode, gen.encode, values)
    if finite and lib(values) is not None:
        assert out == lib(values)
    raw = bytes(data.draw(st.binary(min_size=m.length, max_size=m.length), "raw"))
    got, want = fast.decode(raw), gen.decode(raw)
    assert got == want and _bits(got[0].values()) == _bits(want[0].values())
    assert got[0] == m.decode(raw, decode_choices=False)


def test_anything_the_layout_does_not_take_goes_to_python(codecs):
    fast, py, _ = codecs
    c = fast.codecs[0x110]
    for values in ({"tau_L": np.float32(1.25)}, {"tau_L": np.int64(3)}, {"bogus": 1}, {"tau_L": None},
                   {"tau_L": "1"}):
        a = b = None
        try:
            a = c.encode(**values)
        except Exception as e:  # noqa: BLE001 - compared with the Python path's
            a = (type(e), str(e))
        try:
            b = py.codecs[0x110].encode(**values)
        except Exception as e:  # noqa: BLE001
            b = (type(e), str(e))
        assert a == b, values
    # a CRC given is ignored, as on the Python path
    assert fast.encode(0x110, {"tau_L": 1.0, "crc": 7}) == py.encode(0x110, {"tau_L": 1.0, "crc": 7})


def test_a_layout_doubles_cannot_hold_stays_python(native, tmp_path):
    path = tmp_path / "wide.dbc"
    path.write_text('VERSION ""\nBU_: A B\nBO_ 300 Wide: 8 A\n SG_ big : 0|64@1+ (1,0) [0|18446744073709551615] "" B\n')
    m = cantools.database.load_file(str(path)).get_message_by_name("Wide")
    assert _native_layout(native, m, None) is None  # FrameCodec keeps the generated codec for it
    assert _GeneratedCodec(m).encode(big=2**64 - 1) == bytes([0xFF] * 8)


def test_the_selection_follows_ddmr_hil_native(native, monkeypatch):
    from hil.mavlink.pose_link import PoseCodec

    monkeypatch.setenv("DDMR_HIL_NATIVE", "off")
    assert FrameCodec().path == "generated" and PoseCodec().path == "struct"
    monkeypatch.setenv("DDMR_HIL_NATIVE", "on")
    assert FrameCodec().path == "native" and PoseCodec().path == "native"
    monkeypatch.setenv("DDMR_HIL_CAN_CODEC", "cantools")
    monkeypatch.setenv("DDMR_HIL_MAVLINK_CODEC", "pymavlink")
    assert FrameCodec().path == "cantools" and PoseCodec().path == "pymavlink"


# ---- MAVLink ODOMETRY ---------------------------------------------------------------------

from hil.mavlink import mavlink2  # noqa: E402
from hil.mavlink.pose_link import (ODOMETRY_WIRE, PoseSample, decode_pose, encode_pose, odometry_wire,  # noqa: E402
                                   pack_pose, pose_message, unpack_pose)

_ODO = mavlink2.MAVLink_odometry_message
_CODES = list(_ODO.unpacker.format.lstrip("<").replace("4f", "ffff").replace("21f", "f" * 21))


@pytest.fixture(scope="module")
def wire(native):
    w = odometry_wire(native=True)
    assert w is not ODOMETRY_WIRE and w.size == ODOMETRY_WIRE.size
    return w


@dataclasses.dataclass(frozen=True)
class _Raised:
    type: type
    message: str


def _outcome(fn, *args):
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - compared across the paths
        return _Raised(type(e), str(e))


@settings(deadline=None, max_examples=300)
@given(st.data())
def test_the_compiled_framing_is_structs_and_pymavlinks(wire, data):
    zero_tail = data.draw(st.integers(0, len(_CODES)), "zero tail")
    values = []
    for i, c in enumerate(_CODES):
        if i >= len(_CODES) - zero_tail:
            values.append(data.draw(st.sampled_from([0, 0.0]), "zero"))
        elif c == "Q":
            values.append(data.draw(st.integers(0, 2**64 - 1)))
        elif c == "f":
            values.append(data.draw(st.floats(width=32) | st.floats(allow_nan=True) | st.integers(-2**30, 2**30)))
        elif c == "B":
            values.append(data.draw(st.integers(0, 255)))
        else:
            values.append(data.draw(st.integers(-128, 127)))
    if data.draw(st.booleans(), "a bad value"):  # errors: struct's on both paths
        i = data.draw(st.integers(0, len(values) - 1), "bad at")
        values[i] = data.draw(st.sampled_from([-1, 256, 2**64, 1e39, "x", 0.5]), "bad")
    seq, sysid, compid = (data.draw(st.integers(0, 255)) for _ in range(3))
    got, want = _outcome(wire.pack, seq, sysid, compid, *values), _outcome(ODOMETRY_WIRE.pack, seq, sysid, compid,
                                                                            *values)
    if isinstance(want, _Raised):  # the same error type (struct.error, OverflowError); the wording may differ
        assert isinstance(got, _Raised) and got.type is want.type, (got, want)
        return
    assert got == want
    # pymavlink frames the same bytes (it packs with the same struct; floats it rounds to float32)
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    ids, fields = wire.unpack(got)
    assert ids == (seq, sysid, compid)
    ref_ids, ref_fields = ODOMETRY_WIRE.unpack(want)
    assert _bits(fields) == _bits(ref_fields)
    ref = mavlink2.MAVLink(None).decode(bytearray(got))
    assert ref.get_type() == "ODOMETRY" and ref.get_seq() == seq
    # any corruption: neither frames it
    bad = bytearray(got)
    k = data.draw(st.integers(0, len(bad) - 1), "flip")
    bad[k] ^= 1 << data.draw(st.integers(0, 7), "bit")
    assert (wire.unpack(bytes(bad)) is None) == (ODOMETRY_WIRE.unpack(bytes(bad)) is None)
    if wire.unpack(bytes(bad)) is not None:
        assert _bits(wire.unpack(bytes(bad))[1]) == _bits(ODOMETRY_WIRE.unpack(bytes(bad))[1])
    assert wire.unpack(got[:-1]) is None and wire.unpack(b"") is None


_num = st.floats(-1e6, 1e6) | st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e39, -1e39]) \
    | st.integers(-1000, 1000)


@settings(deadline=None, max_examples=500)
@given(st.floats(0, 1e7) | st.sampled_from([-1.0, -0.0, 1e13, 1.8446744073709552e13, 2.5e-7, 1.5e-6]),
       _num, _num, st.floats(-50, 50) | st.sampled_from([math.pi, -math.pi, math.pi / 2, 3 * math.pi / 2, math.nan]),
       _num, _num, st.integers(0, 255), st.integers(1, 255), st.integers(0, 255))
def test_the_compiled_pose_is_pack_poses_and_pymavlinks(wire, t, x, y, psi, v, w, seq, sysid, compid):
    args = (seq, sysid, compid, t, x, y, psi, v, w)
    got, want = _outcome(pack_pose, *args, wire), _outcome(pack_pose, *args)
    assert got == want  # the same bytes, or the same error (Python's: it says which field)
    if isinstance(want, _Raised):
        return
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    assert got == pose_message(mav, t, x, y, psi, v, w).pack(mav)
    (ids, pose), (ref_ids, ref_pose) = unpack_pose(got, wire), unpack_pose(got)
    assert ids == ref_ids == (seq, sysid, compid) and type(pose) is PoseSample
    assert _bits(pose) == _bits(ref_pose) == _bits(decode_pose(mavlink2.MAVLink(None).decode(bytearray(got))))


@settings(deadline=None, max_examples=200)
@given(st.lists(st.floats(width=32) | st.sampled_from([math.nan, math.inf, -math.inf]), min_size=8, max_size=8),
       st.sampled_from([(1, 12), (0, 12), (1, 8)]), st.integers(0, 2**64 - 1))
def test_the_compiled_pose_decodes_any_odometry_as_python(wire, f, frames, time_usec):
    # fields no pack_pose makes: non-finite, a rolled quaternion, other frames, any time
    values = [time_usec, f[0], f[1], 0.0, f[2], f[3], f[4], f[5], f[6], 0.0, 0.0, 0.0, 0.0, f[7],
              *[0.0] * 42, frames[0], frames[1], 0, 6, 100]
    buf = ODOMETRY_WIRE.pack(1, 2, 3, *values)
    got, want = _outcome(unpack_pose, buf, wire), _outcome(unpack_pose, buf)
    if isinstance(want, _Raised):
        assert got == want  # other frames: the same ValueError
    else:
        assert got[0] == want[0] and _bits(got[1]) == _bits(want[1])


def test_the_pose_link_uses_the_compiled_path_end_to_end(wire):
    from hil.mavlink.pose_link import PoseCodec, PoseReceiver, PoseSender

    fast, py = PoseCodec(native=True), PoseCodec(native=False)
    for k in range(300):
        args = (k * 0.01, math.cos(k), math.sin(k), 0.1 * k, 0.3, -0.2 * k)
        a, b = fast.roundtrip(*args), py.roundtrip(*args)
        assert a[0] == b[0] and _bits(a[1]) == _bits(b[1])
    # over UDP: the receiver's native path takes what the sender's native path sends
    with PoseReceiver("udpin:127.0.0.1:0") as rx:
        assert rx._pose_unpack is not None
        from hil import wire_native

        assert rx._recv_poses[0] is wire_native.module().recv_poses  # the listen-only socket's one-call read
        with PoseSender(f"udpout:127.0.0.1:{rx.local_address[1]}") as tx:
            sent = [tx.send(k * 0.01, 1.0 + k, -2.0, 0.5, 0.25, 0.125) for k in range(20)]
            got = [rx.recv(timeout=5.0) for _ in range(20)]
        assert [p.x for p in got] == [float(np.float32(1.0 + k)) for k in range(20)] and rx.lost == 0
        assert rx.last_message.x == np.float32(-2.0) and sent[-1] == pack_pose(19, 1, 197, 0.19, 20.0, -2.0, 0.5,
                                                                               0.25, 0.125)


@settings(deadline=None, max_examples=60)
@given(st.lists(st.tuples(st.lists(st.floats(width=32) | st.sampled_from([math.nan, math.inf]), min_size=8,
                                   max_size=8),
                          st.sampled_from([(1, 12), (0, 12), (1, 8)]), st.integers(0, 2**64 - 1),
                          st.sampled_from(["pose", "odometry", "junk", "heartbeat", "signed", "empty"])),
                min_size=0, max_size=9))
def test_the_compiled_pose_read_is_the_pythons(wire, datagrams):
    # recv_poses: one read of every queued datagram with its poses decoded, compiled and Python,
    # on the same datagrams: poses, ODOMETRY in other frames or with non-finite fields, other
    # messages, signed frames, junk, empty datagrams; the same list, bit for bit
    import socket

    from hil import wire_native
    from hil.mavlink.pose_link import recv_poses

    native = wire_native.required()
    rx = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for r in rx:
            r.bind(("127.0.0.1", 0))
            r.setblocking(False)
            r.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        mav = mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)
        signer = mavlink2.MAVLink(None, srcSystem=4, srcComponent=197)
        signer.signing.secret_key, signer.signing.sign_outgoing = bytes(range(32)), True
        sent = []
        for k, (f, frames, time_usec, kind) in enumerate(datagrams):
            values = [time_usec, f[0], f[1], 0.0, f[2], f[3], f[4], f[5], f[6], 0.0, 0.0, 0.0, 0.0, f[7],
                      *[0.0] * 42, frames[0], frames[1], 0, 6, 100]
            data = {"pose": lambda: pack_pose(k, 1, 197, 0.01 * k, 1.0, 2.0, 0.3, 0.1, 0.2),
                    "odometry": lambda: ODOMETRY_WIRE.pack(k, 2, 3, *values),
                    "junk": lambda: bytes([0xFD, k]) + bytes(range(k)),
                    "heartbeat": lambda: mav.heartbeat_encode(0, 0, 0, 0, 0).pack(mav),
                    "signed": lambda: encode_pose(signer, 0.01 * k, 1.0, 2.0, 0.3, 0.1, 0.2),
                    "empty": lambda: b""}[kind]()
            sent.append(data)
            for r in rx:
                tx.sendto(data, r.getsockname())
        fast = native.recv_poses(rx[0].fileno(), wire, 1, 12, PoseSample)
        slow = recv_poses(rx[1], ODOMETRY_WIRE, 1, 12, PoseSample)
        assert len(fast) == len(slow) == len(sent)
        for a, b, data in zip(fast, slow, sent):
            assert type(a) is type(b)
            if isinstance(a, bytes):
                assert a == b == data
            else:
                assert a[:3] == b[:3] and a[4] == b[4] == data and type(a[3]) is PoseSample
                assert _bits(a[3]) == _bits(b[3]) == _bits(unpack_pose(data)[1])
        assert native.recv_poses(rx[0].fileno(), wire, 1, 12, PoseSample) == recv_poses(rx[1], ODOMETRY_WIRE, 1, 12,
                                                                                        PoseSample) == []
    finally:
        for r in rx + [tx]:
            r.close()


def test_the_compiled_datagram_read_is_the_pythons(native):
    """recv_datagrams (one recvmmsg) and its Python twin (recvfrom until EAGAIN) return the
    same datagrams and senders, in order: none, one, more than one recvmmsg batch, empty and
    64 KiB ones, from two senders; and the pose receiver reads its poses either way."""
    import socket

    from hil.mavlink.pose_link import PoseReceiver, PoseSender
    from hil.mavlink.transport import datagram_reader, recv_datagrams

    rx = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    tx = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    for s in rx:
        s.bind(("127.0.0.1", 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    for s in tx:
        s.bind(("127.0.0.1", 0))
    fast, slow = datagram_reader(rx[0], native=True), datagram_reader(rx[1], native=False)
    assert fast() == slow() == []
    for n in (1, 3, 4, 5, 11):
        sent = [(bytes([(k * 7 + n) % 256]) * ((k * 997) % 1500), tx[k % 2].getsockname()) for k in range(n)]
        sent[n // 2] = (b"", sent[n // 2][1])
        if n == 11:
            sent[-1] = (os.urandom(65507), sent[-1][1])  # the largest IPv4 UDP payload
        for data, src in sent:
            for r in rx:
                tx[0 if src == tx[0].getsockname() else 1].sendto(data, r.getsockname())
        got = fast()
        assert got == slow() == sent
        assert fast() == slow() == []
    assert native.recv_datagrams(rx[0].fileno()) == recv_datagrams(rx[1]) == []
    for s in rx + tx:
        s.close()
    with pytest.raises(OSError):
        native.recv_datagrams(rx[0].fileno())  # a closed descriptor: the OSError recvfrom raises
    for mode in ("on", "off"):
        mp = pytest.MonkeyPatch()
        mp.setenv("DDMR_HIL_NATIVE", mode)
        try:
            with PoseReceiver("udpin:127.0.0.1:0") as prx, \
                    PoseSender(f"udpout:127.0.0.1:{prx.local_address[1]}") as ptx:
                for k in range(6):
                    ptx.send(k * 0.01, 1.0 + k, -2.0, 0.5, 0.25, 0.125)
                got = [prx.recv(timeout=5.0, at_time=k * 0.01) for k in range(2, 6)]
                assert [p.x for p in got] == [3.0, 4.0, 5.0, 6.0] and prx.lost == 0
                assert prx.endpoint._conn.clients == set()  # listen-only: it answers nobody, keeps no senders
        finally:
            mp.undo()


_FRAME_SLOTS = ("sender", "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
                "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.floats(allow_nan=True, allow_infinity=True), st.integers(0, 0xFFFF), st.integers(0, 0xFF),
                          st.integers(0, 0xFF), st.integers(0, 0xFFFFFFFF), st.binary(min_size=64, max_size=64)),
                min_size=1, max_size=8),
       st.integers(1, 5))
def test_the_compiled_bus_record_decode_is_the_pythons(native, frames, own_id):
    """A socket bus record's frames built by hil/wire_native.c's can_frames are the ones
    UnixSocketBus._decode builds: every slot, type and value (NaN bits, each flag bit, lengths
    beyond 64, remote frames, a known and an unknown sender)."""
    from hil.canbus import unix_socket as us

    record = b"".join(us.FRAME.pack(*f) for f in frames)
    bus = object.__new__(us.UnixSocketBus)  # the state _decode reads, without a broker
    bus.channel, bus._node_id = "/tmp/ddmr/can0", own_id
    bus.peers = {2: us.NodeInfo(2, 1234, "sim"), own_id: us.NodeInfo(own_id, 99, "me")}
    got = native.can_frames(record, us.Frame, bus.channel, own_id, bus.peers)
    want = [bus._decode(record, off) for off in range(0, len(record), us.FRAME_SIZE)]
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert type(g) is type(w) is us.Frame
        for name in _FRAME_SLOTS:
            a, b = getattr(g, name), getattr(w, name)
            assert type(a) is type(b) and (a == b or (a != a and b != b)), name
            if isinstance(a, float):
                assert a.hex() == b.hex() or a != a
        assert g.equals(w, timestamp_delta=None)  # python-can's own comparison (timestamps compared above)
    with pytest.raises(ValueError, match=f"a {len(record) + 1}-byte record is not whole 80-byte frames"):
        native.can_frames(record + b"x", us.Frame, bus.channel, own_id, bus.peers)


def test_the_socket_bus_decodes_in_c_as_ddmr_hil_native_selects(native, monkeypatch, tmp_path):
    from hil.canbus.unix_socket import UnixSocketBus

    monkeypatch.setenv("DDMR_CANBUS_DIR", str(tmp_path))
    os.chmod(tmp_path, 0o700)
    got = {}
    for mode in ("on", "off"):
        monkeypatch.setenv("DDMR_HIL_NATIVE", mode)
        with UnixSocketBus("n", node_name="a") as a, UnixSocketBus("n", node_name="b") as b:
            assert (b._can_frames is not None) == (mode == "on")
            frames = [can.Message(arbitration_id=0x120 + k, data=bytes([k] * k), is_extended_id=False)
                      for k in range(4)]
            a.send_many(frames)
            a.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
            got[mode] = [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.dlc, m.is_rx, m.sender.name)
                         for m in iter(lambda: b.recv(0.5), None)]
    assert got["on"] == got["off"] and len(got["on"]) == 5 and got["on"][0][-1] == "a"


# ---- a whole run, each way ----------------------------------------------------------------

def test_a_lockstep_run_is_bit_identical_native_and_python(native, tmp_path, monkeypatch):
    from test_hil_stack import assert_tables_equal, circle

    from hil.runner import run_scenario
    from logs.reader import load_run

    runs = {}
    for mode in ("on", "off"):
        monkeypatch.setenv("DDMR_HIL_NATIVE", mode)
        r = run_scenario(circle(3.0), out_dir=tmp_path / mode, in_process=True)
        assert r.ok, r.error
        runs[mode] = load_run(r.mcap_path)
    a, b = runs["on"], runs["off"]
    assert a.metadata["run"]["wire_codec"] == "native" and b.metadata["run"]["wire_codec"] == "generated"
    assert a.metadata["run"]["plant_step"] == "native" and b.metadata["run"]["plant_step"] == "ctypes"
    assert a.metadata["run"]["sim_step"] == "native" and b.metadata["run"]["sim_step"] == "python"
    for topic in ("/plant/state", "/controller/state", "/drive/status", "/can/TorqueCommand",
                  "/can/WheelFeedback", "/pose"):
        if topic in a.counts():
            assert_tables_equal(a, b, topic)
    assert list(a.table("/can/raw")["data"]) == list(b.table("/can/raw")["data"])
    st_a = a.table("/plant/state")
    assert len(st_a["t"]) == 300 and np.abs(st_a["tau_L"]).max() > 0  # torques were commanded


def test_a_full_stack_run_is_bit_identical_native_and_python(native, tmp_path, monkeypatch):
    """The controller as its own process on the socket bus, DDMR_HIL_NATIVE=on and =off: the
    compiled bus record decode and datagram read (and codecs) against their Python twins,
    through real processes, give the same states, torques and frames."""
    from test_hil_stack import assert_tables_equal, circle

    from hil.runner import run_scenario
    from logs.reader import load_run

    runs = {}
    for mode in ("on", "off"):
        monkeypatch.setenv("DDMR_HIL_NATIVE", mode)
        r = run_scenario(circle(2.0), out_dir=tmp_path / mode)
        assert r.ok, r.error
        runs[mode] = load_run(r.mcap_path)
    a, b = runs["on"], runs["off"]
    for topic in ("/plant/state", "/controller/state", "/drive/status", "/can/TorqueCommand"):
        assert_tables_equal(a, b, topic)
    assert list(a.table("/can/raw")["data"]) == list(b.table("/can/raw")["data"])
    assert len(a.table("/controller/state")["t"]) == 200
