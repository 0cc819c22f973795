"""One MAVLink 2 endpoint over a pymavlink connection string.

Shared by the pose link (sim to controller) and the ground-station link
(controller to GCS): URL checks (loopback only unless asked), a MAVLink 2
"common" codec whatever pymavlink's global dialect state is, non-blocking
draining of every datagram, optional MAVLink 2 signing, per-type counters and
a hook that sees every message in both directions (for the MCAP log).

Connection strings are pymavlink's: ``udpout:HOST:PORT`` (send to HOST:PORT,
answers come back to our ephemeral port, bound to 127.0.0.1 when HOST is loopback), ``udpin:HOST:PORT`` / ``udp:`` (bind
HOST:PORT, answer whoever sent last; port 0 picks a free port, read it back
from ``local_address``), ``tcp:HOST:PORT`` (client), ``tcpin:HOST:PORT``
(server), or a serial device path ``/dev/...`` (a telemetry radio).

pymavlink is imported when an endpoint first needs it: a ``listen_only`` udpin/udp
endpoint without signing (the pose receiver) binds its socket itself and makes
pymavlink's codec only for a datagram that its caller's own framing leaves to it.
"""
from __future__ import annotations

import functools
import ipaddress
import math
import os
import select
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from .wire import UDP_MAX_PACKET_LEN

# pymavlink picks its wire protocol from this variable when mavutil is first
# imported; the codec below is forced to MAVLink 2 regardless.
os.environ.setdefault("MAVLINK20", "1")

__all__ = ["MessageEvent", "MavlinkEndpoint", "check_url", "mavlink2", "SIGNING_KEY_LEN"]


def __getattr__(name: str) -> Any:
    """``mavutil`` and ``mavlink2`` (pymavlink's "common" dialect, v2), imported on first use:
    pymavlink costs ~75 ms of a process's start (mavutil loads every dialect), which a
    controller receiving only poses (its own framing, hil.mavlink.wire) never needs."""
    if name == "mavutil":
        mod = _mavutil()
    elif name == "mavlink2":
        mod = _mavlink2()
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = mod
    return mod


def _mavutil():
    from pymavlink import mavutil

    return mavutil


def _mavlink2():
    from pymavlink.dialects.v20 import common

    return common

SIGNING_KEY_LEN = 32  # MAVLink 2 signing: a 32-byte secret key (sha256 HMAC-like)

_NET_SCHEMES = ("udpout", "udpin", "udp", "tcp", "tcpin")


def check_url(url: str, *, allow_remote: bool = False, allow_port_zero: bool = True) -> tuple[str, str, int]:
    """Validate a connection string; return (scheme, host, port).

    Network hosts must be loopback (127.0.0.0/8, ::1, localhost) unless
    ``allow_remote`` is true. A serial device (``/dev/...``) returns
    ("serial", path, 0).
    """
    if not isinstance(url, str) or not url:
        raise ValueError(f"url must be a non-empty string, got {url!r}")
    if url.startswith("/dev/"):
        return "serial", url, 0
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in _NET_SCHEMES:
        raise ValueError(
            f"url {url!r}: scheme {scheme!r} not supported; use one of "
            f"{', '.join(s + ':HOST:PORT' for s in _NET_SCHEMES)} or a /dev/ serial device")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"url {url!r}: expected {scheme}:HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"url {url!r}: port {port_text!r} is not an integer") from None
    low = 0 if (allow_port_zero and scheme in ("udpin", "udp", "tcpin")) else 1
    if not low <= port <= 65535:
        raise ValueError(f"url {url!r}: port {port} out of range {low}..65535")
    if not allow_remote and not _is_loopback(host):
        raise ValueError(
            f"url {url!r}: host {host!r} is not a loopback address; "
            "pass allow_remote=True to talk to another machine")
    return scheme, host, port


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name other than localhost: could resolve anywhere


@dataclass(frozen=True)
class MessageEvent:
    """One MAVLink message seen by an endpoint, as plain values for a log.

    direction: "tx" (sent by this endpoint) or "rx" (received). msg_type is the
    MAVLink name ("HEARTBEAT", ...; "BAD_DATA" for a frame that failed CRC or
    the signature check). fields: the message's fields (arrays as lists; floats
    may be NaN where MAVLink means "unknown"). raw: the bytes on the wire.
    """
    direction: str
    msg_type: str
    msg_id: int
    src_system: int
    src_component: int
    seq: int
    signed: bool
    fields: dict[str, Any]
    raw: bytes


def _fields_of(msg: Any) -> dict[str, Any]:
    d = msg.to_dict()
    d.pop("mavpackettype", None)
    for k, v in d.items():
        if isinstance(v, (bytes, bytearray)):
            d[k] = list(v)
    return d


@dataclass
class _Signing:
    key: bytes
    allowed_unsigned: frozenset[int] = field(default_factory=frozenset)


class _UdpListenConn:
    """What MavlinkEndpoint uses of pymavlink's mavudp for a udpin/udp endpoint that only
    receives (listen_only: the pose link's receiver): the same socket (SO_REUSEADDR, bound
    to HOST:PORT, non-blocking, close-on-exec) and recv, without the senders' bookkeeping
    (``clients``: whom mavudp.write answers; this endpoint writes nothing). The MAVLink codec
    is pymavlink's, made on first use (a datagram the struct path does not frame)."""

    fd = None  # as mavudp: select on the socket itself
    listen_only = True  # PoseReceiver reads it with recv_poses (no sender bookkeeping: it answers nobody)
    udp_server = True
    broadcast = False

    def __init__(self, host: str, port: int, sysid: int, compid: int) -> None:
        self.port = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # close-on-exec: Python's default
        try:
            self.port.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.port.bind((host, port))
            self.port.setblocking(False)
        except OSError:
            self.port.close()
            raise
        self.last_address = None
        self.clients: set = set()
        self.clients_last_alive: dict = {}
        self._ids = (sysid, compid)
        self._mav: Any = None

    @property
    def mav(self) -> Any:
        if self._mav is None:
            mav = self._mav = _mavlink2().MAVLink(self, srcSystem=self._ids[0], srcComponent=self._ids[1])
            mav.robust_parsing = True  # bad frames come back as BAD_DATA, never raise
        return self._mav

    def recv(self, n: int | None = None) -> bytes:
        """mavudp.recv: one datagram, or b"" if none is queued."""
        try:
            return self.port.recv(UDP_MAX_PACKET_LEN)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b""

    def write(self, buf: bytes) -> None:
        raise RuntimeError("a listen-only MAVLink endpoint sends nothing")

    def close(self) -> None:
        self.port.close()


class MavlinkEndpoint:
    """A MAVLink 2 connection with counters, a message hook and optional signing.

    Not meant to be used alone: PoseSender, PoseReceiver and GroundStationLink
    build on it. All socket and codec operations hold one lock, so a link may
    be polled from one thread and written from another.
    """

    def __init__(self, url: str, *, sysid: int, compid: int, allow_remote: bool = False,
                 signing_key: bytes | None = None,
                 allowed_unsigned: Iterable[int] = (), listen_only: bool = False) -> None:
        _check_id("sysid", sysid, 1, 255)
        _check_id("compid", compid, 0, 255)
        if signing_key is not None:
            _check_key(signing_key)  # before the socket is opened, so a bad key leaks nothing
        self.url = url
        self.scheme, self.host, self.port = check_url(url, allow_remote=allow_remote)
        self.sysid = sysid
        self.compid = compid
        self.messages_sent: Counter[str] = Counter()
        self.messages_received: Counter[str] = Counter()
        #: frames dropped at reception, by reason ("signature", "crc/framing")
        self.messages_rejected: Counter[str] = Counter()
        self._hooks: list[Callable[[MessageEvent], None]] = []
        self._lock = threading.RLock()
        self._closed = False
        self._recv_datagrams: tuple[Callable[[Any], list], Any] | None = None  # (fn, arg): see _read_datagrams
        if listen_only and self.scheme in ("udpin", "udp") and signing_key is None:
            # a receiving UDP endpoint: the socket pymavlink's mavudp would bind, without
            # pymavlink; its codec is made the first time a frame needs it (_UdpListenConn.mav)
            self._conn = _UdpListenConn(self.host, self.port, sysid, compid)
            self.signing_enabled = False
            self._sendto = None
            return
        mavutil, mavlink2 = _mavutil(), _mavlink2()
        self._conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
        if self.scheme == "udpout" and _is_loopback(self.host):
            # pymavlink leaves a udpout socket unbound, so its first send binds it to
            # 0.0.0.0: anyone reaching this machine's network address could then send
            # it commands. Bound to loopback, it hears only local peers.
            try:
                self._conn.port.bind(("127.0.0.1", 0))
            except OSError:
                self._conn.close()
                raise
        # Force the MAVLink 2 "common" codec: mavutil's own choice depends on
        # global state (MAVLINK20 at import, set_dialect calls by others).
        self._conn.mav = mavlink2.MAVLink(self._conn, srcSystem=sysid, srcComponent=compid)
        self._conn.mav.robust_parsing = True  # bad frames come back as BAD_DATA, never raise
        self._conn.first_byte = False  # no protocol auto-switch on the first byte
        self._conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.signing_enabled = False
        # udpout: the struct path's frames go out with one plain sendto to the resolved
        # address (what pymavlink's mavudp.write does for an unconnected udpout link, less its
        # per-call bookkeeping); None: through pymavlink's write
        self._sendto: tuple[Callable[..., Any], tuple[str, int]] | None = None
        if self.scheme == "udpout" and isinstance(self._conn, mavutil.mavudp) and not self._conn.broadcast:
            host, port = self._conn.destination_addr
            try:
                self._sendto = (self._conn.port.sendto, (socket.gethostbyname(host), port))
            except OSError:  # a name that does not resolve now: pymavlink's write tries each time
                pass
        if signing_key is not None:
            self._setup_signing(signing_key, frozenset(allowed_unsigned))

    # ---- public -------------------------------------------------------
    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) the socket is bound to (udp/tcp), else None."""
        sock = getattr(self._conn, "port", None)
        if sock is None or not hasattr(sock, "getsockname"):
            return None
        try:
            name = sock.getsockname()
        except OSError:
            return None
        return name[0], name[1]

    def on_message(self, callback: Callable[[MessageEvent], None]) -> None:
        """Call ``callback(event)`` for every message sent or received."""
        if not callable(callback):
            raise TypeError(f"on_message callback must be callable, got {callback!r}")
        self._hooks.append(callback)

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- for subclasses -----------------------------------------------
    @property
    def mav(self) -> Any:
        """The endpoint's pymavlink codec (mavlink2.MAVLink)."""
        return self._conn.mav

    def _send(self, msg: Any) -> bytes:
        """Pack (and sign) msg, write it, count it; return the wire bytes."""
        with self._lock:
            self._check_open()
            buf = msg.pack(self._conn.mav)
            self._conn.mav.seq = (self._conn.mav.seq + 1) % 256
            self._write(buf, msg)
            return buf

    def _write(self, buf: bytes, msg: Any) -> None:
        """Write already packed bytes (caller holds the lock)."""
        self._conn.write(buf)
        name = msg.get_type()
        self.messages_sent[name] += 1
        if self._hooks:
            self._emit("tx", msg, buf)

    def _write_raw(self, buf: bytes, name: str) -> None:
        """Write a frame the caller packed for this endpoint's ids and current sequence
        (unsigned: the struct path), advance the sequence, count it. No hooks are called:
        callers take this path only when there are none."""
        with self._lock:
            self._check_open()
            conn = self._conn
            conn.mav.seq = (conn.mav.seq + 1) % 256
            if self._sendto is not None:
                sendto, addr = self._sendto
                try:
                    sendto(buf, addr)
                except OSError:  # as mavudp.write: a datagram that cannot go now is lost, not an error
                    pass
            else:
                conn.write(buf)
            self.messages_sent[name] += 1

    def _read_datagrams(self) -> list[bytes]:
        """Every datagram queued on a UDP endpoint now, not decoded, in one compiled recvmmsg
        call (hil/wire_native.c's recv_datagrams, as DDMR_HIL_NATIVE selects) or its Python
        twin recv_datagrams: no poll first, and no EAGAIN exception per empty read (pymavlink's
        recv raises and catches one). The sender bookkeeping is mavudp.recv's."""
        with self._lock:
            self._check_open()
            conn = self._conn
            recv = self._recv_datagrams
            if recv is None:
                recv = self._recv_datagrams = datagram_reader(conn.port, arg=True)
            got = recv[0](recv[1])
            if not got:
                return []
            out: list[bytes] = []
            for data, addr in got:
                if conn.udp_server:
                    conn.clients.add(addr)
                    conn.clients_last_alive[addr] = time.time()
                elif conn.broadcast:
                    conn.last_address = addr
                out.append(data)
        return out

    def _decode_all(self, data: bytes) -> list[Any]:
        """The messages of one datagram, through pymavlink (as _drain decodes them)."""
        with self._lock:
            msgs = self._decode_datagram(data) if self.scheme.startswith("udp") else None
            if msgs is None:
                msgs = self._conn.mav.parse_buffer(data) or []
            return msgs

    def _drain(self) -> list[Any]:
        """Read every datagram/byte chunk available now; return decoded messages."""
        out: list[Any] = []
        with self._lock:
            self._check_open()
            while True:
                data = self._conn.recv()
                if not data:
                    break
                msgs = self._decode_datagram(data) if self.scheme.startswith("udp") else None
                if msgs is None:
                    msgs = self._conn.mav.parse_buffer(data) or []
                for m in msgs:
                    self._count_rx(m)
                    out.append(m)
                if self.scheme == "serial":
                    break  # a serial read returns what is there; don't spin on it
        return out

    def _decode_datagram(self, data: bytes) -> list[Any] | None:
        """A datagram holding exactly one MAVLink 2 frame, decoded in one call (CRC and
        signature checked by MAVLink.decode); None to leave it to the byte-wise parser,
        which costs ~50 us a frame in pure Python."""
        if len(data) < 12 or data[0] != 0xFD or len(data) != 12 + data[1] + (13 if data[2] & 0x01 else 0):
            return None
        try:
            return [self._conn.mav.decode(bytearray(data))]
        except Exception:  # bad CRC, bad signature, unknown id: the parser says which
            return None

    def _wait_readable(self, timeout: float) -> bool:
        fd = self._conn.fd if self._conn.fd is not None else self._conn.port.fileno()
        r, _, _ = select.select([fd], [], [], max(0.0, timeout))
        return bool(r)

    # ---- internals ----------------------------------------------------
    def _count_rx(self, m: Any) -> None:
        name = m.get_type()
        if name == "BAD_DATA":
            reason = "signature" if "signature" in str(getattr(m, "reason", "")).lower() else "crc/framing"
            self.messages_rejected[reason] += 1
        self.messages_received[name] += 1
        if self._hooks:
            self._emit("rx", m, bytes(m.get_msgbuf()))

    def _emit(self, direction: str, msg: Any, buf: bytes) -> None:
        if msg.get_type() == "BAD_DATA":
            ev = MessageEvent(direction, "BAD_DATA", -1, 0, 0, 0, False,
                              {"reason": str(getattr(msg, "reason", ""))}, bytes(buf))
        else:
            ev = MessageEvent(direction, msg.get_type(), msg.get_msgId(), msg.get_srcSystem(),
                              msg.get_srcComponent(), msg.get_seq(),
                              bool(direction == "tx" and self.signing_enabled) or bool(msg.get_signed()),
                              _fields_of(msg), bytes(buf))
        for hook in self._hooks:
            hook(ev)

    def _setup_signing(self, key: bytes, allowed_unsigned: frozenset[int]) -> None:
        # Unsigned frames are refused at the parser (pymavlink returns them as
        # BAD_DATA "Invalid signature"), except the harmless ids listed.
        self._conn.setup_signing(bytes(key), sign_outgoing=True,
                                 allow_unsigned_callback=lambda _mav, msg_id: msg_id in allowed_unsigned)
        self.signing_enabled = True

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"MAVLink endpoint {self.url!r} is closed")


def _check_key(key: bytes) -> None:
    if not isinstance(key, (bytes, bytearray)) or len(key) != SIGNING_KEY_LEN:
        raise ValueError(f"signing_key must be {SIGNING_KEY_LEN} bytes, got "
                         f"{type(key).__name__} of length {len(key) if hasattr(key, '__len__') else '?'}")


def _check_id(name: str, value: int, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in {low}..{high}, got {value!r}")


def check_finite(name: str, value: float) -> float:
    """Return value as float, or raise ValueError naming the field."""
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return f



def recv_datagrams(sock, poll: Callable[[int], list] | None = None) -> list[tuple[bytes, Any]]:
    """Every datagram queued on a UDP socket, as [(data, address)], without waiting: the
    Python twin of hil/wire_native.c's recv_datagrams (the same list). A poll says whether
    one is there (poll: a select.poll's, the socket registered for POLLIN), so an empty
    socket costs no EAGAIN exception (slower than the poll, cold as a step finds it)."""
    if poll is None:
        poller = select.poll()
        poller.register(sock.fileno(), select.POLLIN)
        poll = poller.poll
    out = []
    recvfrom = sock.recvfrom
    while poll(0):
        try:
            out.append(recvfrom(UDP_MAX_PACKET_LEN))
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            break
    return out


def datagram_reader(sock, native: bool | None = None, *, arg: bool = False):
    """recv_datagrams of sock, compiled when DDMR_HIL_NATIVE selects it (native=True: compiled
    if needed, False: Python) and the socket is IPv4 (the compiled one reads AF_INET only):
    a function of no argument, or with arg=True (fn, x) to call as fn(x), one call fewer."""
    from hil import wire_native

    mod = None
    if native is not False and sock.family == socket.AF_INET:
        mod = wire_native.required() if native else wire_native.module()
    if mod is None or not hasattr(mod, "recv_datagrams"):
        poller = select.poll()
        poller.register(sock.fileno(), select.POLLIN)
        fn, x = functools.partial(recv_datagrams, poll=poller.poll), sock
    else:
        fn, x = mod.recv_datagrams, sock.fileno()
    return (fn, x) if arg else functools.partial(fn, x)
