"""Sim to controller: the robot's pose and velocities each step as MAVLink ODOMETRY.

Message: ODOMETRY (id 331, MAVLink 2 "common"), one per control step,
stamped with sim time.

Frame mapping. The paper's planar frame (section 2) is ENU-like: x east-ish,
y north-ish, z up, heading psi counter-clockwise from +x, w = dpsi/dt.
MAVLink's local frame is NED (north, east, down) and yaw is clockwise from
north; the body frame is FRD (forward, right, down). So:

    ODOMETRY field        paper quantity
    time_usec             round(t * 1e6)            sim time, us
    frame_id              MAV_FRAME_LOCAL_NED       (pose frame)
    child_frame_id        MAV_FRAME_BODY_FRD        (velocity frame)
    x  (north)            y                          m
    y  (east)             x                          m
    z  (down)             0                          (planar: z_paper = 0)
    q  (w, x, y, z)       (cos(yaw/2), 0, 0, sin(yaw/2)),  yaw = pi/2 - psi
    vx (body forward)     v                          m/s
    vy, vz                0                          (no lateral slip, planar)
    rollspeed, pitchspeed 0
    yawspeed (about down) -w                         rad/s
    pose_covariance[0], velocity_covariance[0]   NaN   (MAVLink: unknown)
    estimator_type        MAV_ESTIMATOR_TYPE_MOCAP  (simulator ground truth)
    quality               100

Examples: heading +y (psi = pi/2) is yaw 0, north; heading +x (psi = 0) is
yaw pi/2, east, and moving forward at v there is NED velocity (0, v, 0);
turning counter-clockwise (w > 0) is a negative NED yaw rate.

x, y are whatever point the plant reports (the model's point a0 ahead of the
wheel axle, paper section 2); v is the state v (forward speed of the axle
midpoint), not that point's velocity, so decode gives back the state exactly.

Precision: MAVLink carries float32, so decode returns x, y, v, w rounded to
float32 (bit-exact: decode(encode(x)) == float32(x)), psi to about 1e-7 rad
and wrapped to (-pi, pi] (the number of turns is not carried; the paper uses
psi only through cos and sin, Eq. 3.3), and t to 1 us.
"""
from __future__ import annotations

import math
import socket
import time
from typing import Any, NamedTuple

from . import wire as _spec
from .transport import MavlinkEndpoint, check_finite
from .wire import MessageWire, native_wire, struct_codec_enabled

__all__ = ["PoseSample", "encode_pose", "decode_pose", "pose_message", "wrap_angle",
           "PoseSender", "PoseReceiver"]

_NAN21 = [math.nan] + [0.0] * 20
POSE_RECEIVE_BUFFER = 4 << 20  # bytes asked for the pose socket's receive buffer
# ODOMETRY framed with struct (hil.mavlink.wire), byte-identical to pymavlink's; pymavlink
# frames it when signing is on, and DDMR_HIL_MAVLINK_CODEC=pymavlink forces its path. Its
# layout and enum values are hil.mavlink.wire's copy of the dialect's: importing this module
# does not import pymavlink (the paths that need its codec import it when they run).
ODOMETRY_WIRE = MessageWire(_spec.ODOMETRY)
_FRAME_LOCAL_NED, _FRAME_BODY_FRD = _spec.MAV_FRAME_LOCAL_NED, _spec.MAV_FRAME_BODY_FRD
_MOCAP = _spec.MAV_ESTIMATOR_TYPE_MOCAP
_NAN20 = (0.0,) * 20
_NATIVE_WIRES: dict[int, Any] = {}  # id of the native module -> its ODOMETRY framing
_POSE_FNS: dict[int, tuple[Any, Any, Any]] = {}  # id of a native framing -> its module's (pose_pack, pose_unpack, recv_poses)


def odometry_wire(native: bool | None = None) -> Any:
    """The ODOMETRY framing the struct path uses now: compiled (hil/wire_native.c) when
    DDMR_HIL_NATIVE selects it (or native=True: compiled if needed), else ODOMETRY_WIRE;
    the same bytes either way."""
    from hil import wire_native

    if native is False:
        return ODOMETRY_WIRE
    mod = wire_native.required() if native else wire_native.module()
    if mod is None:
        return ODOMETRY_WIRE
    w = _NATIVE_WIRES.get(id(mod))
    if w is None:
        w = _NATIVE_WIRES[id(mod)] = native_wire(_spec.ODOMETRY) or ODOMETRY_WIRE
        if w is not ODOMETRY_WIRE:
            _POSE_FNS[id(w)] = (mod.pose_pack, mod.pose_unpack, getattr(mod, "recv_poses", None))
    return w


class PoseSample(NamedTuple):
    """One pose in the paper's frame: t [s], x, y [m], psi [rad], v [m/s], w [rad/s]."""
    t: float
    x: float
    y: float
    psi: float
    v: float
    w: float


def wrap_angle(a: float) -> float:
    """a wrapped to (-pi, pi]."""
    r = math.remainder(a, 2.0 * math.pi)
    return r + 2.0 * math.pi if r <= -math.pi else r


def _checked(t: float, x: float, y: float, psi: float, v: float, w: float):
    """(time_usec, x, y, q, v, w) of a pose: validated, yaw and quaternion of the mapping."""
    t = check_finite("t", t)
    if t < 0:
        raise ValueError(f"t must be >= 0 (sim time), got {t!r}")
    x, y, psi, v, w = (check_finite("x", x), check_finite("y", y), check_finite("psi", psi),
                       check_finite("v", v), check_finite("w", w))
    yaw = wrap_angle(math.pi / 2 - psi)
    return round(t * 1e6), x, y, [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], v, w


def pack_pose(seq: int, sysid: int, compid: int, t: float, x: float, y: float, psi: float,
              v: float, w: float, wire: Any = ODOMETRY_WIRE) -> bytes:
    """The unsigned ODOMETRY frame of a pose with struct (or ``wire``, e.g. odometry_wire()):
    the bytes pymavlink packs."""
    if wire is not ODOMETRY_WIRE:  # compiled: the mapping below in C, None for what Python must say
        buf = _POSE_FNS[id(wire)][0](wire, seq, sysid, compid, t, x, y, psi, v, w, _FRAME_LOCAL_NED,
                                     _FRAME_BODY_FRD, _MOCAP, 100)
        if buf is not None:
            return buf
    time_usec, x, y, q, v, w = _checked(t, x, y, psi, v, w)
    # wire order: time_usec, x, y, z, q[4], vx, vy, vz, rollspeed, pitchspeed, yawspeed,
    # pose_covariance[21], velocity_covariance[21], frame_id, child_frame_id, reset_counter,
    # estimator_type, quality (see the module doc for the mapping)
    return wire.pack(seq, sysid, compid, time_usec, y, x, 0.0, q[0], q[1], q[2], q[3],
                              v, 0.0, 0.0, 0.0, 0.0, -w, math.nan, *_NAN20, math.nan, *_NAN20,
                              _FRAME_LOCAL_NED, _FRAME_BODY_FRD, 0, _MOCAP, 100)


def unpack_pose(buf: bytes, wire: Any = ODOMETRY_WIRE) -> tuple[tuple[int, int, int], PoseSample] | None:
    """((seq, sysid, compid), pose) of an unsigned ODOMETRY frame with struct, or None for
    anything else (another message, signed, bad CRC): then pymavlink decodes it.
    Raises ValueError, as decode_pose does, for an ODOMETRY in other frames."""
    if wire is not ODOMETRY_WIRE:  # compiled; False: other frames or non-finite fields, Python's below
        got = _POSE_FNS[id(wire)][1](wire, buf, _FRAME_LOCAL_NED, _FRAME_BODY_FRD, PoseSample)
        if got is not False:
            return got
    got = wire.unpack(buf)
    if got is None:
        return None
    return got[0], _pose_of_fields(got[1])


def _pose_of_fields(f: tuple) -> PoseSample:
    # f in wire order: time_usec, x, y, z, q0..q3, vx, vy, vz, roll, pitch, yawspeed,
    # 42 covariances, frame_id, child_frame_id, reset_counter, estimator_type, quality
    return _pose_of(f[0], f[56], f[57], f[4], f[5], f[6], f[7], f[1], f[2], f[8], f[13])


def recv_poses(sock: Any, wire: Any, frame_id: int, child_frame_id: int, make: Any) -> list:
    """Every datagram queued on a non-blocking UDP socket, in arrival order, each as
    ``(seq, sysid, compid, make(t, x, y, psi, v, w), data)`` if it is an unsigned ODOMETRY in
    those frames with finite fields, else its bytes: the Python twin of hil/wire_native.c's
    recv_poses (the same list). ``wire``: ODOMETRY's framing (MessageWire or the compiled one)."""
    out: list = []
    recv = sock.recv
    while True:
        try:
            data = recv(_spec.UDP_MAX_PACKET_LEN)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return out
        got = wire.unpack(data)
        if got is not None:
            (seq, sysid, compid), f = got
            # f in wire order: time_usec, x, y, z, q0..q3, vx, ..., yawspeed (13), ..., frame_id (56), child (57)
            if f[56] == frame_id and f[57] == child_frame_id and _finite(f[1], f[2], f[4], f[5], f[6], f[7], f[8],
                                                                         f[13]):
                pose = _pose_of(f[0], f[56], f[57], f[4], f[5], f[6], f[7], f[1], f[2], f[8], f[13])
                out.append((seq, sysid, compid, make(*pose), data))
                continue
        out.append(data)


def _finite(*xs: float) -> bool:
    isfinite = math.isfinite
    return all(isfinite(x) for x in xs)


def pose_message(mav: Any, t: float, x: float, y: float, psi: float,
                 v: float, w: float) -> Any:
    """The ODOMETRY message for a pose (not packed), from ``mav`` (a mavlink2.MAVLink).
    See the module doc for the mapping."""
    time_usec, x, y, q, v, w = _checked(t, x, y, psi, v, w)
    return mav.odometry_encode(
        time_usec=time_usec,
        frame_id=_FRAME_LOCAL_NED,
        child_frame_id=_FRAME_BODY_FRD,
        x=y, y=x, z=0.0, q=q,
        vx=v, vy=0.0, vz=0.0,
        rollspeed=0.0, pitchspeed=0.0, yawspeed=-w,
        pose_covariance=_NAN21, velocity_covariance=_NAN21,
        reset_counter=0, estimator_type=_MOCAP, quality=100)


def encode_pose(mav: Any, t: float, x: float, y: float, psi: float,
                v: float, w: float) -> bytes:
    """Pack one pose as an ODOMETRY frame with ``mav``'s ids, sequence and signing.

    Advances ``mav.seq`` as ``MAVLink.send`` does.
    """
    if not mav.signing.sign_outgoing and struct_codec_enabled():
        buf = pack_pose(mav.seq, mav.srcSystem, mav.srcComponent, t, x, y, psi, v, w, odometry_wire())
    else:
        buf = pose_message(mav, t, x, y, psi, v, w).pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


def decode_pose(msg: Any) -> PoseSample:
    """The pose of an ODOMETRY message (inverse of encode_pose, see module doc).

    Raises ValueError for another message type or other frames.
    """
    kind = msg.get_type() if hasattr(msg, "get_type") else type(msg).__name__
    if kind != "ODOMETRY":
        raise ValueError(f"decode_pose needs an ODOMETRY message, got {kind}")
    q0, q1, q2, q3 = msg.q
    return _pose_of(msg.time_usec, msg.frame_id, msg.child_frame_id, q0, q1, q2, q3, msg.x, msg.y, msg.vx,
                    msg.yawspeed)


def _pose_of(time_usec: int, frame_id: int, child_frame_id: int, q0: float, q1: float, q2: float, q3: float,
             nx: float, ey: float, vx: float, yawspeed: float) -> PoseSample:
    """The pose of ODOMETRY fields (both decoders: pymavlink's message, struct's tuple)."""
    if frame_id != _FRAME_LOCAL_NED:
        raise ValueError(f"ODOMETRY frame_id must be MAV_FRAME_LOCAL_NED "
                         f"({_FRAME_LOCAL_NED}), got {frame_id}")
    if child_frame_id != _FRAME_BODY_FRD:
        raise ValueError(f"ODOMETRY child_frame_id must be MAV_FRAME_BODY_FRD "
                         f"({_FRAME_BODY_FRD}), got {child_frame_id}")
    # Full ZYX yaw of the quaternion, so a source with small roll/pitch still decodes.
    yaw = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return PoseSample(t=time_usec / 1e6, x=float(ey), y=float(nx),
                      psi=wrap_angle(math.pi / 2 - yaw), v=float(vx), w=-float(yawspeed))


class PoseSender:
    """Sim side: publishes one ODOMETRY per step on a pymavlink connection.

    ``PoseSender("udpout:127.0.0.1:PORT")``; ``compid`` defaults to
    MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY (197), a localisation source of system ``sysid``.
    """

    def __init__(self, url: str, sysid: int = 1,
                 compid: int = _spec.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, *,
                 allow_remote: bool = False, signing_key: bytes | None = None) -> None:
        self._ep = MavlinkEndpoint(url, sysid=sysid, compid=compid, allow_remote=allow_remote,
                                   signing_key=signing_key)
        self._struct = struct_codec_enabled()
        self._wire = odometry_wire()

    def send(self, t: float, x: float, y: float, psi: float, v: float, w: float) -> bytes:
        """Send the pose for sim time t; return the frame's bytes."""
        ep = self._ep
        if ep.signing_enabled or ep._hooks or not self._struct:
            return ep._send(pose_message(ep.mav, t, x, y, psi, v, w))
        mav = ep.mav
        buf = pack_pose(mav.seq, mav.srcSystem, mav.srcComponent, t, x, y, psi, v, w, self._wire)
        ep._write_raw(buf, "ODOMETRY")
        return buf

    @property
    def endpoint(self) -> MavlinkEndpoint:
        """Counters (messages_sent), on_message hook, local_address."""
        return self._ep

    def on_message(self, callback) -> None:
        self._ep.on_message(callback)

    def close(self) -> None:
        self._ep.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PoseReceiver:
    """Controller side: receives ODOMETRY poses.

    ``PoseReceiver("udpin:127.0.0.1:PORT")`` (port 0: a free port, read back
    from ``local_address``). ``poll()`` never blocks and returns the newest pose
    (older queued ones are dropped: the real-time mode); ``recv(timeout)``
    returns poses in arrival order, blocking (the lockstep mode). Other
    message types are counted and ignored; an ODOMETRY in other frames is
    counted in ``messages_rejected["pose_frame"]`` and skipped. ``lost`` counts
    gaps in the senders' MAVLink sequence numbers.
    """

    def __init__(self, url: str, *, from_sysid: int | None = None, allow_remote: bool = False,
                 signing_key: bytes | None = None) -> None:
        # Our own ids are never sent (the receiver only listens); 255 is the GCS-style id.
        # listen_only: a udpin/udp socket without pymavlink (imported only if a datagram needs it)
        self._ep = MavlinkEndpoint(url, sysid=255, compid=_spec.MAV_COMP_ID_ONBOARD_COMPUTER,
                                   allow_remote=allow_remote, signing_key=signing_key, listen_only=True)
        # The default UDP receive buffer holds ~166 ODOMETRY datagrams (1.7 s at 100 Hz): a
        # controller that stalls longer would lose poses. Ask for POSE_RECEIVE_BUFFER (the
        # kernel caps it at net.core.rmem_max).
        sock = getattr(self._ep._conn, "port", None)
        if sock is not None and hasattr(sock, "setsockopt"):
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, POSE_RECEIVE_BUFFER)
            except OSError:
                pass
        self._from_sysid = from_sysid
        self._queue: list[PoseSample] = []
        self._last_seq: dict[tuple[int, int], int] = {}
        self.lost = 0
        self.poses_received = 0
        self._last_message: Any = None
        self._last_raw: bytes | None = None  # the newest pose frame taken by the struct path
        # the struct path: unsigned UDP datagrams, read without pymavlink (and without its
        # EAGAIN exception per empty read); anything it does not frame goes to pymavlink
        self._fast = (self._ep.scheme.startswith("udp") and not self._ep.signing_enabled and sock is not None
                      and struct_codec_enabled())
        self._sock = sock
        self._wire = odometry_wire()
        self._pose_unpack = _POSE_FNS[id(self._wire)][1] if self._wire is not ODOMETRY_WIRE else None
        # a listen-only socket (no pymavlink, no one to answer): each read is recv_poses, compiled
        # (hil/wire_native.c) with the compiled framing, else its Python twin below; (fn, arg)
        self._recv_poses: tuple[Any, Any] | None = None
        if self._fast and getattr(self._ep._conn, "listen_only", False):
            fns = _POSE_FNS.get(id(self._wire))
            self._recv_poses = (fns[2], sock.fileno()) if fns is not None and fns[2] is not None else (
                recv_poses, sock)

    @property
    def last_message(self) -> Any:
        """The newest ODOMETRY received, as a pymavlink message."""
        if self._last_raw is not None:
            self._last_message = self._ep.mav.decode(bytearray(self._last_raw))
            self._last_raw = None
        return self._last_message

    @property
    def local_address(self) -> tuple[str, int] | None:
        return self._ep.local_address

    @property
    def endpoint(self) -> MavlinkEndpoint:
        return self._ep

    def on_message(self, callback) -> None:
        self._ep.on_message(callback)

    def poll(self) -> PoseSample | None:
        """The newest pose received since the last call, or None (non-blocking)."""
        self._pump()
        if not self._queue:
            return None
        newest = self._queue[-1]
        self._queue.clear()
        return newest

    def recv(self, timeout: float, *, at_time: float | None = None) -> PoseSample:
        """The next pose in arrival order, waiting up to ``timeout`` s.

        With ``at_time``: skip poses stamped earlier than at_time (to 1 us) and
        return the first at or after it. Raises TimeoutError.
        """
        timeout = check_finite("timeout", timeout)
        deadline = None
        queue = self._queue
        while True:
            if self._recv_poses is not None and not self._ep._hooks:  # _pump's choice, one call fewer
                self._pump_poses()
            elif self._fast and not self._ep._hooks:
                self._pump_struct()
            else:
                self._pump()
            while queue:
                p = queue.pop(0)
                if at_time is None or p.t >= at_time - 0.5e-6:
                    return p
            if deadline is None:  # the step's pose is normally there at the first read: no clock read for it
                deadline = time.monotonic() + timeout
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                at = "" if at_time is None else f" for t={at_time:.6f} s"
                raise TimeoutError(
                    f"no pose{at} on {self._ep.url} within {timeout} s "
                    f"(received {self.poses_received}, lost {self.lost}, "
                    f"rejected {dict(self._ep.messages_rejected)})")
            self._ep._wait_readable(remaining)

    def _pump(self) -> None:
        if self._recv_poses is not None and not self._ep._hooks:
            self._pump_poses()
            return
        if self._fast and not self._ep._hooks:
            self._pump_struct()
            return
        for m in self._ep._drain():
            if m.get_type() == "ODOMETRY":
                self._take(m, (m.get_srcSystem(), m.get_srcComponent()), m.get_seq(), None, None)

    def _pump_struct(self) -> None:
        ep = self._ep
        datagrams = ep._read_datagrams()
        if not datagrams:
            return
        pose_unpack = self._pose_unpack
        for data in datagrams:
            if pose_unpack is not None:  # compiled: the pose decoded in C
                got = pose_unpack(self._wire, data, _FRAME_LOCAL_NED, _FRAME_BODY_FRD, PoseSample)
                if got:
                    (seq, sysid, compid), pose = got
                    ep.messages_received["ODOMETRY"] += 1
                    self._take_decoded((sysid, compid), seq, pose, data)
                    continue
            self._datagram(data)

    def _pump_poses(self) -> None:
        """_pump_struct for a listen-only socket: the datagrams read and the poses decoded in one
        recv_poses call; a datagram it leaves as bytes goes the struct path's way (_datagram)."""
        ep = self._ep
        with ep._lock:
            ep._check_open()
            got = self._recv_poses[0](self._recv_poses[1], self._wire, _FRAME_LOCAL_NED, _FRAME_BODY_FRD, PoseSample)
        for item in got:
            if item.__class__ is bytes:
                self._datagram(item)
                continue
            seq, sysid, compid, pose, data = item
            ep.messages_received["ODOMETRY"] += 1
            self._take_decoded((sysid, compid), seq, pose, data)

    def _take_decoded(self, src: tuple[int, int], seq: int, pose, data: bytes) -> None:
        """A pose decoded in C: _take's common case (a source already seen, no sysid filter) without
        its general path, else _take."""
        if self._from_sysid is None and src in self._last_seq:
            gap = (seq - self._last_seq[src] - 1) % 256
            if gap < 128:
                self.lost += gap
            self._last_seq[src] = seq
            self.poses_received += 1
            self._last_message, self._last_raw = None, data
            self._queue.append(pose)
        else:
            self._take(None, src, seq, None, data, pose)

    def _datagram(self, data: bytes) -> None:
        """One datagram the compiled pose decode left (or every one, without it): framed by struct
        if it is an unsigned ODOMETRY, else decoded, counted and said by pymavlink."""
        got = self._wire.unpack(data)
        ep = self._ep
        if got is None:
            for m in ep._decode_all(data):
                ep._count_rx(m)
                if m.get_type() == "ODOMETRY":
                    self._take(m, (m.get_srcSystem(), m.get_srcComponent()), m.get_seq(), None, None)
            return
        (seq, sysid, compid), fields = got
        ep.messages_received["ODOMETRY"] += 1
        self._take(None, (sysid, compid), seq, fields, data)

    def _take(self, m: Any, src: tuple[int, int], seq: int, fields: tuple | None, raw: bytes | None,
              pose: PoseSample | None = None) -> None:
        """One ODOMETRY received (m: pymavlink's message, or its fields and raw from struct, or
        its pose decoded by the compiled path and raw)."""
        if self._from_sysid is not None and src[0] != self._from_sysid:
            return
        if src in self._last_seq:
            gap = (seq - self._last_seq[src] - 1) % 256
            if gap < 128:  # a larger "gap" is a duplicate or reordered frame, not a loss
                self.lost += gap
        self._last_seq[src] = seq
        try:
            if pose is None:
                pose = decode_pose(m) if fields is None else _pose_of_fields(fields)
        except ValueError:
            self._ep.messages_rejected["pose_frame"] += 1
            return
        self.poses_received += 1
        self._last_message, self._last_raw = m, raw
        self._queue.append(pose)

    def close(self) -> None:
        self._ep.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PoseCodec:
    """Encode and decode a pose through real ODOMETRY bytes, with no socket.

    The runner's in-process mode passes every pose through this, so the
    controller sees exactly the float32-rounded values a separate process gets.
    native: as FrameCodec's (None: DDMR_HIL_NATIVE decides); :attr:`path` says which runs.
    """

    def __init__(self, sysid: int = 1, compid: int = _spec.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, *,
                 native: bool | None = None):
        from .transport import mavlink2

        self._tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = mavlink2.MAVLink(None)
        self._struct = struct_codec_enabled()
        self._wire = odometry_wire(native)
        #: "pymavlink", "native" (hil/wire_native.c) or "struct" (Python): the pose codec that runs
        self.path = "pymavlink" if not self._struct else "struct" if self._wire is ODOMETRY_WIRE else "native"

    def encode(self, t: float, x: float, y: float, psi: float, v: float, w: float) -> bytes:
        if self._struct:
            mav = self._tx
            buf = pack_pose(mav.seq, mav.srcSystem, mav.srcComponent, t, x, y, psi, v, w, self._wire)
            mav.seq = (mav.seq + 1) % 256
            return buf
        return encode_pose(self._tx, t, x, y, psi, v, w)

    def decode(self, buf: bytes) -> PoseSample:
        if self._struct:
            got = unpack_pose(buf, self._wire)
            if got is not None:
                return got[1]
        # one whole frame: MAVLink.decode unpacks it (CRC checked) without the byte-wise parser
        return decode_pose(self._rx.decode(bytearray(buf)))

    def roundtrip(self, t: float, x: float, y: float, psi: float, v: float, w: float) -> tuple[bytes, PoseSample]:
        buf = self.encode(t, x, y, psi, v, w)
        return buf, self.decode(buf)
