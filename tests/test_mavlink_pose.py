"""Pose link (sim to controller): ODOMETRY frame mapping, round trip, loopback UDP."""
from __future__ import annotations

import math
import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil.mavlink import (PoseReceiver, PoseSample, PoseSender, decode_pose, encode_pose,
                         mavlink2, pose_message, wrap_angle)
from hil.mavlink.transport import check_url


def _parse(buf: bytes):
    """Decode wire bytes with a fresh, independent pymavlink parser."""
    m = mavlink2.MAVLink(None, srcSystem=255, srcComponent=0).parse_char(buf)
    assert m is not None and m.get_type() == "ODOMETRY"
    return m


def _body_to_ned(q, vec):
    """Rotate a body-FRD vector to NED with the (w, x, y, z) quaternion (rotation matrix form)."""
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r @ np.asarray(vec, dtype=float)


def _f32(a: float) -> float:
    return float(np.float32(a))


# ---- frame mapping, checked against numbers worked out by hand -------------

def test_heading_plus_y_is_north_and_forward_motion_is_north():
    mav = mavlink2.MAVLink(None, 1, 197)
    m = _parse(encode_pose(mav, 1.5, 3.0, -1.0, math.pi / 2, 0.4, 0.0))
    assert (m.frame_id, m.child_frame_id) == (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD)
    assert m.time_usec == 1_500_000
    assert (m.x, m.y, m.z) == (-1.0, 3.0, 0.0)          # north = y_paper, east = x_paper
    assert m.q == pytest.approx([1.0, 0.0, 0.0, 0.0], abs=1e-7)  # yaw 0 = north
    assert _body_to_ned(m.q, [m.vx, m.vy, m.vz]) == pytest.approx([0.4, 0.0, 0.0], abs=1e-7)


def test_heading_plus_x_is_east_and_forward_motion_is_vy_ned():
    mav = mavlink2.MAVLink(None, 1, 197)
    m = _parse(encode_pose(mav, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0))
    yaw = 2 * math.atan2(m.q[3], m.q[0])
    assert yaw == pytest.approx(math.pi / 2, abs=1e-7)   # east
    assert (m.vx, m.vy) == (0.5, 0.0)                    # body forward
    assert _body_to_ned(m.q, [m.vx, m.vy, m.vz]) == pytest.approx([0.0, 0.5, 0.0], abs=1e-7)


def test_heading_minus_x_is_west_and_ccw_turn_is_negative_ned_yaw_rate():
    mav = mavlink2.MAVLink(None, 1, 197)
    m = _parse(encode_pose(mav, 0.0, 0.0, 0.0, math.pi, 0.2, 0.3))
    yaw = 2 * math.atan2(m.q[3], m.q[0])
    assert wrap_angle(yaw) == pytest.approx(-math.pi / 2, abs=1e-7)  # west
    assert _body_to_ned(m.q, [m.vx, m.vy, m.vz]) == pytest.approx([0.0, -0.2, 0.0], abs=1e-7)
    assert m.yawspeed == pytest.approx(-0.3)  # counter-clockwise seen from above = yaw decreasing in NED


def test_unknown_covariances_are_nan_per_mavlink():
    m = _parse(encode_pose(mavlink2.MAVLink(None, 1, 197), 0.0, 1, 2, 0.1, 0.2, 0.3))
    assert math.isnan(m.pose_covariance[0]) and math.isnan(m.velocity_covariance[0])


# ---- round trip ------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(t=st.floats(0, 1e5), x=st.floats(-1e3, 1e3), y=st.floats(-1e3, 1e3),
       psi=st.floats(-50, 50), v=st.floats(-5, 5), w=st.floats(-10, 10))
def test_round_trip_is_exact_to_float32_and_wraps_psi(t, x, y, psi, v, w):
    mav = mavlink2.MAVLink(None, 1, 197)
    p = decode_pose(_parse(encode_pose(mav, t, x, y, psi, v, w)))
    assert isinstance(p, PoseSample)
    assert p.t == round(t * 1e6) / 1e6
    assert (p.x, p.y, p.v, p.w) == (_f32(x), _f32(y), _f32(v), _f32(w))
    assert -math.pi < p.psi <= math.pi
    assert abs(wrap_angle(p.psi - psi)) < 3e-7  # float32 quaternion: ~1e-7 rad


@pytest.mark.parametrize("psi, expected", [
    (math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi / 2, -math.pi / 2),
    (7.0, 7.0 - 2 * math.pi), (-10.0, -10.0 + 4 * math.pi), (0.0, 0.0), (-math.pi / 2, -math.pi / 2),
])
def test_psi_wrap_values(psi, expected):
    p = decode_pose(_parse(encode_pose(mavlink2.MAVLink(None, 1, 197), 0.0, 0, 0, psi, 0, 0)))
    assert abs(wrap_angle(p.psi - expected)) < 3e-7
    assert -math.pi < p.psi <= math.pi


def test_wrap_angle_range():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(2 * math.pi + 0.25) == pytest.approx(0.25)
    assert wrap_angle(-2 * math.pi - 0.25) == pytest.approx(-0.25)


def test_decode_reads_yaw_of_a_tilted_quaternion():
    # A real localisation source may report a little roll: yaw must still come out.
    mav = mavlink2.MAVLink(None, 1, 197)
    yaw, roll = 0.7, 0.05
    cy, sy, cr, sr = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(roll / 2), math.sin(roll / 2)
    q = [cy * cr, cy * sr, sy * sr, sy * cr]  # q_yaw * q_roll (Hamilton product, ZYX, pitch 0)
    msg = pose_message(mav, 0.0, 0, 0, 0, 0, 0)
    msg.q = q
    assert decode_pose(_parse(msg.pack(mav))).psi == pytest.approx(math.pi / 2 - yaw, abs=1e-6)


def test_encode_advances_sequence():
    mav = mavlink2.MAVLink(None, 1, 197)
    seqs = [_parse(encode_pose(mav, k * 0.01, 0, 0, 0, 0, 0)).get_seq() for k in range(3)]
    assert seqs == [0, 1, 2]


@pytest.mark.parametrize("field, args", [
    ("x", (0.0, math.nan, 0, 0, 0, 0)), ("psi", (0.0, 0, 0, math.inf, 0, 0)),
    ("w", (0.0, 0, 0, 0, 0, "fast")), ("t", (-1.0, 0, 0, 0, 0, 0)),
])
def test_encode_rejects_bad_input_naming_the_field(field, args):
    with pytest.raises(ValueError, match=rf"^{field} "):
        encode_pose(mavlink2.MAVLink(None, 1, 197), *args)


def test_decode_rejects_other_messages_and_frames():
    mav = mavlink2.MAVLink(None, 1, 197)
    with pytest.raises(ValueError, match="ODOMETRY"):
        decode_pose(mav.heartbeat_encode(0, 0, 0, 0, 0))
    msg = pose_message(mav, 0.0, 0, 0, 0, 0, 0)
    msg.child_frame_id = mavlink2.MAV_FRAME_LOCAL_FLU
    with pytest.raises(ValueError, match="child_frame_id"):
        decode_pose(msg)


# ---- over loopback UDP ------------------------------------------------------

@pytest.fixture
def link():
    rx = PoseReceiver("udpin:127.0.0.1:0")
    tx = PoseSender(f"udpout:127.0.0.1:{rx.local_address[1]}")
    yield tx, rx
    tx.close()
    rx.close()


def test_lockstep_poses_arrive_in_order_over_udp(link):
    tx, rx = link
    n = 300
    for k in range(n):
        t = k * 0.01
        tx.send(t, math.cos(t), math.sin(t), t, 0.1 * k, -0.01 * k)
        p = rx.recv(timeout=2.0, at_time=t)
        assert p.t == pytest.approx(t, abs=1e-9)
        assert (p.x, p.y, p.v, p.w) == (_f32(math.cos(t)), _f32(math.sin(t)), _f32(0.1 * k), _f32(-0.01 * k))
    assert rx.poses_received == n and rx.lost == 0
    assert tx.endpoint.messages_sent["ODOMETRY"] == n
    assert rx.endpoint.messages_received["ODOMETRY"] == n


def test_a_stalled_receiver_keeps_seconds_of_poses(link):
    # 1000 poses (10 s at 100 Hz) sent while the controller reads nothing: all are kept
    # when the kernel grants the larger buffer (net.core.rmem_max), ~166 with the default
    import socket

    from pathlib import Path

    from hil.mavlink.pose_link import POSE_RECEIVE_BUFFER

    tx, rx = link
    granted = rx.endpoint._conn.port.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    try:
        rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    except OSError:
        pytest.skip("no /proc/sys/net/core/rmem_max to know what the kernel allows")
    assert granted >= 2 * min(POSE_RECEIVE_BUFFER, rmem_max)  # Linux reports twice what was set
    if granted < 2 << 20:
        pytest.skip(f"the kernel caps the receive buffer at {granted} bytes (net.core.rmem_max)")
    n = 1000
    for k in range(n):
        tx.send(k * 0.01, 0.0, 0.0, 0.0, 0.0, 0.0)
    got = [rx.recv(timeout=2.0).t for _ in range(n)]
    assert got == pytest.approx([k * 0.01 for k in range(n)], abs=1e-9) and rx.lost == 0


def test_poll_is_nonblocking_and_returns_newest(link):
    tx, rx = link
    assert rx.poll() is None
    for k in range(5):
        tx.send(k * 0.1, k, 0, 0, 0, 0)
    first = rx.recv(timeout=2.0)          # waits for the first; the rest follow on loopback
    assert first.t == 0.0
    while rx.poses_received < 5:
        rx.endpoint._wait_readable(2.0)
        rx._pump()
    newest = rx.poll()
    assert newest.t == pytest.approx(0.4) and newest.x == 4.0
    assert rx.poll() is None


def test_recv_at_time_skips_older_poses(link):
    tx, rx = link
    for k in range(4):
        tx.send(k * 0.5, k, 0, 0, 0, 0)
    p = rx.recv(timeout=2.0, at_time=1.5)
    assert p.t == 1.5 and p.x == 3.0


def test_recv_times_out_with_a_clear_error(link):
    _, rx = link
    with pytest.raises(TimeoutError, match="no pose for t=2.000000 s"):
        rx.recv(timeout=0.05, at_time=2.0)


def test_signed_pose_link_refuses_unsigned_sender():
    key = bytes(range(32))
    rx = PoseReceiver("udpin:127.0.0.1:0", signing_key=key)
    port = rx.local_address[1]
    with PoseSender(f"udpout:127.0.0.1:{port}", sysid=3) as unsigned, \
            PoseSender(f"udpout:127.0.0.1:{port}", sysid=1, signing_key=key) as signed, rx:
        unsigned.send(1.0, 9, 9, 0, 0, 0)
        signed.send(2.0, 1, 2, 0, 0, 0)
        p = rx.recv(timeout=2.0)           # the unsigned frame came first and was dropped
        assert (p.t, p.x, p.y) == (2.0, 1.0, 2.0)
        assert rx.endpoint.messages_rejected["signature"] == 1
        assert rx.last_message.get_signed()


def test_message_hook_sees_both_directions(link):
    tx, rx = link
    seen = []
    tx.on_message(seen.append)
    rx.on_message(seen.append)
    raw = tx.send(0.25, 1, 2, 0.5, 0.1, 0.2)
    rx.recv(timeout=2.0)
    assert [e.direction for e in seen] == ["tx", "rx"]
    assert all(e.msg_type == "ODOMETRY" and e.raw == raw for e in seen)
    assert seen[1].fields["time_usec"] == 250_000 and seen[1].fields["x"] == 2.0


@pytest.mark.parametrize("url, match", [
    ("udpout:10.0.0.5:14550", "not a loopback address; pass allow_remote=True"),
    ("udpout:example.com:14550", "not a loopback address"),
    ("udpin:0.0.0.0:14550", "not a loopback address"),
    ("serial:foo", "scheme 'serial' not supported"),
    ("udpout:127.0.0.1:http", "port 'http' is not an integer"),
    ("udpout:127.0.0.1:0", "port 0 out of range"),
    ("udpout:127.0.0.1", "expected udpout:HOST:PORT"),
])
def test_url_checks(url, match):
    with pytest.raises(ValueError, match=match):
        PoseSender(url)


def test_remote_url_allowed_only_explicitly():
    assert check_url("udpout:10.0.0.5:14550", allow_remote=True) == ("udpout", "10.0.0.5", 14550)
    assert check_url("udpin:127.0.0.1:0") == ("udpin", "127.0.0.1", 0)
    assert check_url("tcp:localhost:5760") == ("tcp", "localhost", 5760)


# ---- the struct path (hil.mavlink.wire) against pymavlink, byte for byte ----------------
from hil.mavlink.pose_link import ODOMETRY_WIRE, PoseCodec, pack_pose, unpack_pose  # noqa: E402
from hil.mavlink.wire import MessageWire, x25crc  # noqa: E402

_finite = st.floats(-1e6, 1e6, allow_nan=False)


@settings(deadline=None, max_examples=300)
@given(st.floats(0, 1e7), _finite, _finite, st.floats(-50, 50), _finite, _finite,
       st.integers(0, 255), st.integers(1, 255), st.integers(0, 255))
def test_struct_pose_frame_is_pymavlinks_bytes(t, x, y, psi, v, w, seq, sysid, compid):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    want = pose_message(mav, t, x, y, psi, v, w).pack(mav)
    got = pack_pose(seq, sysid, compid, t, x, y, psi, v, w)
    assert got == want
    # both decoders give the same pose, bit for bit, and the same ids
    ids, pose = unpack_pose(got)
    ref = decode_pose(mavlink2.MAVLink(None).decode(bytearray(want)))
    assert ids == (seq, sysid, compid)
    assert [v.hex() if isinstance(v, float) else v for v in pose] == \
           [v.hex() if isinstance(v, float) else v for v in ref]


@settings(deadline=None, max_examples=300)
@given(st.data())
def test_struct_framing_truncates_and_restores_trailing_zeros_as_pymavlink(data):
    # any ODOMETRY field values, zeros at the end included (MAVLink 2 cuts them off the payload)
    cls = mavlink2.MAVLink_odometry_message
    fmt = cls.unpacker.format
    codes = [c for c in fmt.lstrip("<").replace("4f", "ffff").replace("21f", "f" * 21)]
    zero_tail = data.draw(st.integers(0, len(codes)), "zero tail")
    values = []
    for i, c in enumerate(codes):
        if i >= len(codes) - zero_tail:
            values.append(0)
        elif c == "Q":
            values.append(data.draw(st.integers(0, 2**64 - 1)))
        elif c == "f":
            values.append(data.draw(st.floats(width=32)))
        elif c == "B":
            values.append(data.draw(st.integers(0, 255)))
        else:
            values.append(data.draw(st.integers(-128, 127)))
    seq, sysid, compid = (data.draw(st.integers(0, 255)) for _ in range(3))
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    names = cls.ordered_fieldnames
    kw, i = {}, 0
    for name, n in zip(names, cls.array_lengths):
        kw[name] = values[i:i + n] if n else values[i]
        i += n or 1
    want = cls(**{k: kw[k] for k in cls.fieldnames}).pack(mav)
    got = ODOMETRY_WIRE.pack(seq, sysid, compid, *values)
    assert got == want
    ids, fields = ODOMETRY_WIRE.unpack(got)
    ref = mavlink2.MAVLink(None).decode(bytearray(want))
    flat = []
    for name, n in zip(names, cls.array_lengths):
        flat += list(getattr(ref, name)) if n else [getattr(ref, name)]
    assert ids == (seq, sysid, compid)
    assert struct_bytes(fields) == struct_bytes(flat)


def struct_bytes(values):
    return ODOMETRY_WIRE.payload.pack(*values)


def test_struct_decode_leaves_everything_else_to_pymavlink():
    buf = bytearray(pack_pose(3, 1, 197, 1.0, 0.5, 0.25, 0.1, 0.2, 0.3))
    assert unpack_pose(bytes(buf)) is not None
    bad = bytearray(buf)
    bad[20] ^= 0x04
    assert unpack_pose(bytes(bad)) is None  # CRC
    assert unpack_pose(bytes(buf[:-1])) is None  # length
    mav = mavlink2.MAVLink(None, 1, 1)
    assert unpack_pose(mav.heartbeat_encode(0, 0, 0, 0, 0).pack(mav)) is None  # another message
    signed = mavlink2.MAVLink(None, 1, 197)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    frame = encode_pose(signed, 1.0, 0.5, 0.25, 0.1, 0.2, 0.3)  # signed: pymavlink packs it
    assert frame[2] & 0x01 and unpack_pose(frame) is None
    assert PoseCodec().decode(pack_pose(0, 1, 197, 2.0, 1, 2, 3, 4, 5)).t == 2.0


def test_x25_crc_is_pymavlinks():
    from pymavlink.generator.mavcrc import x25crc_slow

    rnd = np.random.default_rng(7)
    for n in (0, 1, 7, 240, 281):
        d = bytes(rnd.integers(0, 256, n, dtype=np.uint8))
        assert x25crc(d) == x25crc_slow(d).crc


def test_pymavlink_path_is_selectable(monkeypatch, link):
    tx, rx = link
    tx.send(0.5, 1.0, 2.0, 0.3, 0.1, 0.2)
    fast = rx.recv(timeout=2.0)
    monkeypatch.setenv("DDMR_HIL_MAVLINK_CODEC", "pymavlink")
    rx2 = PoseReceiver("udpin:127.0.0.1:0")
    tx2 = PoseSender(f"udpout:127.0.0.1:{rx2.local_address[1]}")
    try:
        assert not rx2._fast and not tx2._struct
        tx2.send(0.5, 1.0, 2.0, 0.3, 0.1, 0.2)
        assert rx2.recv(timeout=2.0) == fast
        assert rx2.last_message.get_type() == "ODOMETRY" and rx.last_message.get_type() == "ODOMETRY"
    finally:
        tx2.close()
        rx2.close()
    monkeypatch.setenv("DDMR_HIL_MAVLINK_CODEC", "cython")
    with pytest.raises(ValueError, match="DDMR_HIL_MAVLINK_CODEC"):
        PoseCodec()


def test_pose_datagrams_are_the_bytes_pymavlinks_write_sends():
    # the struct path sends each frame with one plain sendto; a raw UDP socket receives
    # exactly the datagrams pymavlink's own pack + mavudp.write send for the same poses
    import socket

    from hil.mavlink.pose_link import pose_message
    from hil.mavlink.transport import mavlink2

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    port = rx.getsockname()[1]
    poses = [(k * 0.01, math.cos(k) * 3, math.sin(k) * 2, 0.7 * k, 0.2 - 0.01 * k, 0.05 * k) for k in range(300)]
    fast = PoseSender(f"udpout:127.0.0.1:{port}", sysid=7, compid=42)
    slow = PoseSender(f"udpout:127.0.0.1:{port}", sysid=7, compid=42)
    try:
        assert fast._ep._sendto is not None  # the plain sendto is the path under test
        got_fast, got_slow = [], []
        for pose in poses:
            buf = fast.send(*pose)
            got_fast.append(rx.recv(512))
            assert got_fast[-1] == buf
        # pymavlink: its packer and its udpout write, with its own sequence numbers
        ep = slow._ep
        mav = mavlink2.MAVLink(ep._conn, srcSystem=7, srcComponent=42)
        for pose in poses:
            buf = pose_message(mav, *pose).pack(mav)
            mav.seq = (mav.seq + 1) % 256
            ep._conn.write(buf)
            got_slow.append(rx.recv(512))
        assert got_fast == got_slow
        assert fast.endpoint.messages_sent["ODOMETRY"] == len(poses)
    finally:
        fast.close()
        slow.close()
        rx.close()


# ---- the receive side without pymavlink -------------------------------------

def test_odometry_layout_and_enums_are_the_dialects():
    # hil.mavlink.wire's copy, which the receive side frames with: a dialect update that moved
    # any of them fails here
    from hil.mavlink import wire

    m = mavlink2.MAVLink_odometry_message
    assert (wire.ODOMETRY.id, wire.ODOMETRY.msgname, wire.ODOMETRY.crc_extra) == (m.id, m.msgname, m.crc_extra)
    assert wire.ODOMETRY.unpacker.format == m.unpacker.format and wire.ODOMETRY.unpacker.size == m.unpacker.size
    assert (wire.MAV_FRAME_LOCAL_NED, wire.MAV_FRAME_BODY_FRD, wire.MAV_ESTIMATOR_TYPE_MOCAP) == (
        mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, mavlink2.MAV_ESTIMATOR_TYPE_MOCAP)
    assert (wire.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, wire.MAV_COMP_ID_ONBOARD_COMPUTER) == (
        mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER)
    from pymavlink import mavutil

    assert wire.UDP_MAX_PACKET_LEN == mavutil.UDP_MAX_PACKET_LEN


def test_listen_only_socket_is_mavudps():
    # the socket a PoseReceiver binds without pymavlink has mavudp's options
    import socket

    rx = PoseReceiver("udpin:127.0.0.1:0")
    try:
        sock = rx.endpoint._conn.port
        assert type(rx.endpoint._conn).__name__ == "_UdpListenConn"
        assert (sock.family, sock.type) == (socket.AF_INET, socket.SOCK_DGRAM)
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR) == 1
        assert sock.getblocking() is False and not os.get_inheritable(sock.fileno())
        assert rx.local_address[0] == "127.0.0.1" and rx.local_address[1] > 0
    finally:
        rx.close()
    with pytest.raises(RuntimeError, match="closed"):
        rx.recv(0.0)


def test_pose_receiver_imports_pymavlink_only_for_what_it_does_not_frame():
    # a fresh interpreter (as the controller process with --gcs none): poses framed by
    # hil.mavlink.wire are received with no pymavlink module loaded; a HEARTBEAT (which the
    # struct path does not frame) loads it, and is counted as pymavlink decodes it
    import subprocess
    import sys

    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    heartbeat = mav.heartbeat_encode(0, 0, 0, 0, 0).pack(mav).hex()
    code = f"""
import socket, sys
from hil.mavlink import PoseReceiver
from hil.mavlink.pose_link import pack_pose
rx = PoseReceiver("udpin:127.0.0.1:0")
tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for k in range(3):
    tx.sendto(pack_pose(k, 1, 197, 0.01 * k, 1.5, -2.0, 0.5, 0.25, 0.125), rx.local_address)
    p = rx.recv(2.0, at_time=0.01 * k)
    assert (p.t, p.x, p.y, p.v, p.w) == (0.01 * k, 1.5, -2.0, 0.25, 0.125), p
assert not [m for m in sys.modules if m.startswith("pymavlink")], "pymavlink imported for poses"
tx.sendto(bytes.fromhex("{heartbeat}"), rx.local_address)
tx.sendto(pack_pose(3, 1, 197, 0.03, 1.5, -2.0, 0.5, 0.25, 0.125), rx.local_address)
assert rx.recv(2.0).t == 0.03
assert "pymavlink" in sys.modules and rx.endpoint.messages_received == {{"ODOMETRY": 4, "HEARTBEAT": 1}}
assert rx.last_message.get_type() == "ODOMETRY" and rx.last_message.time_usec == 30000
print("ok")
"""
    env = {k: v for k, v in os.environ.items() if k != "DDMR_HIL_MAVLINK_CODEC"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
