"""``ddmr_socket``: a python-can interface that behaves as one CAN bus, over Unix-domain sockets.

    bus = can.Bus(interface="ddmr_socket", channel="/run/user/1000/ddmr/can0")
    bus = can.Bus(interface="ddmr_socket", channel="can0")  # in the default directory

Design. A channel is a path; the socket file of that path belongs to a small
broker process (``broker.c`` or ``broker.py``, below) that every node of the channel
connects to with a SOCK_SEQPACKET socket, so frame boundaries are kept by the
kernel. Each frame is one fixed-size 80-byte struct (timestamp, sender id,
flags, length, arbitration id, 64 data bytes). The broker reads one record at a
time from whichever node is ready (epoll), stamps it with the bus time and the
sender's node id, and writes the same bytes to every other node (and back to
the sender last, if that node asked for its own frames). The order in which the
broker reads is the bus's single total order: every node sees all frames in
that order (so each sender's frames in the order sent), with the same
timestamp on every node, as hardware time stamps of one physical bus would be.
Nothing is dropped: when a node's socket buffer is full the broker parks the
record and reads nobody until it has gone out, so a slow receiver slows all
senders; a node blocked in ``send`` meanwhile drains its own incoming frames
into memory, so two nodes that both send without reading cannot deadlock.

Lifetime. The first node to open a channel starts the broker as a detached
process (double fork: no zombie, no controlling terminal); later nodes find it
and connect. Joining and the broker's decision to exit are serialised by an
flock on the socket directory, and the broker exits as soon as its last node
has left, removing its socket file; a socket file whose broker was killed
(connect refused) is detected and replaced by the next node that opens the
channel. Socket files live in a directory that only the user can enter (mode
0700, owned by the user; checked, never loosened): a bare channel name lives in
:func:`default_socket_dir` (``$DDMR_CANBUS_DIR``, else
``$XDG_RUNTIME_DIR/ddmr``, else ``/tmp/ddmr-<uid>``). If the broker dies, every
call on its nodes raises :class:`BrokerLostError`; opening the channel again
starts a new broker.

Two brokers. ``broker.c`` (C, libc and epoll only) and ``broker.py`` (stdlib-only
Python) are the same program: same wire protocol, same bus time
(``time.time()``), same back-pressure and lifetime, so a node cannot tell which
one serves its channel (except through :attr:`UnixSocketBus.broker_kind`). The C
one is the default because the broker sits twice on every round trip: it costs
a few microseconds per record where the Python one costs tens, and it leaves
the CPU to the runner and the controller. The node that starts a channel's
broker picks it by ``$DDMR_CANBUS_BROKER``: ``auto`` (default) starts the C
broker, compiled on first use by :mod:`hil.canbus.broker_build` into
``~/.cache/ddmr-hil/canbus-broker/`` (``$DDMR_HIL_CACHE``), and the Python one
if there is no C compiler (a failed build also falls back, with a warning
logged); ``c`` insists on the C one (:class:`BrokerChoiceError` without a
compiler); ``python`` forces the Python one. ``python -m
hil.canbus.broker_build`` pre-builds it and prints which one nodes will start.
The wire constants live in ``broker.py`` only; the build passes them to the C
compiler.
"""
from __future__ import annotations

import collections
import fcntl
import logging
import os
import select
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional

import can
from can import CanProtocol, Message

from ddmr_errors import RunFailedError, UserError

from hil.canbus import broker as _wire  # constants only: the broker runs as its own process

__all__ = [
    "UnixSocketBus",
    "ChannelPathError",
    "BrokerChoiceError",
    "BrokerLostError",
    "BusClosedError",
    "ChannelBusyError",
    "NodeInfo",
    "FrameError",
    "default_socket_dir",
    "channel_path",
    "CAN_FD_LENGTHS",
]

FRAME = _wire.FRAME
FRAME_SIZE = _wire.FRAME_SIZE
_MAX_RECORD = _wire.MAX_RECORD

# Valid CAN FD data lengths (ISO 11898-1:2015, DLC 0..15).
CAN_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_FD_OK = frozenset(CAN_FD_LENGTHS)

# Frame flag bits (the ``flags`` byte of FRAME).
F_EXTENDED = 0x01
F_REMOTE = 0x02
F_ERROR = 0x04
F_FD = 0x08
F_BRS = 0x10
F_ESI = 0x20

_SUN_PATH_MAX = 107  # sockaddr_un.sun_path is 108 bytes including the NUL
_DONTWAIT = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_RCVTIMEO_MIN_S = 0.1  # shorter receive timeouts wait in select (SO_RCVTIMEO rounds up to jiffies: ~8 ms)
LEAVE_TIMEOUT_S = 2.0  # how long shutdown() waits for the broker to take what this node sent
_NOSIGNAL = socket.MSG_NOSIGNAL
_ZERO64 = bytes(64)
_CAN_LOG = logging.getLogger("can.bus")  # python-can's BusABC logs received frames here

# Message.__init__ bypass for the receive path, only while Message has exactly the slots we set.
_new_message = object.__new__
_FAST_MESSAGE = set(getattr(Message, "__slots__", ())) - {"__weakref__"} == {
    "arbitration_id", "bitrate_switch", "channel", "data", "dlc", "error_state_indicator",
    "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame", "is_rx", "timestamp",
}


def _native_can_frames():
    """hil/wire_native.c's can_frames (a broker record's frames built in C, the slots _decode
    sets, the same values) when DDMR_HIL_NATIVE selects the compiled codecs and Message has
    the slots it sets (_FAST_MESSAGE); else None: _decode, its Python twin."""
    if not _FAST_MESSAGE:
        return None
    from hil import wire_native

    mod = wire_native.module()
    return getattr(mod, "can_frames", None) if mod is not None else None


class ChannelPathError(UserError, can.CanInitializationError):
    """The channel path or its directory cannot be used (missing, unsafe, too long, not a socket)."""


class BrokerLostError(RunFailedError, can.CanOperationError):
    """The broker of the channel vanished: frames in flight may be lost; open the channel again."""


class BusClosedError(can.CanOperationError):
    """This node was shut down: a closed bus neither sends nor receives; open the channel again."""


class ChannelBusyError(ChannelPathError):
    """The node claimed a name on the channel that another node holds (e.g. a second sim side)."""


class NodeInfo(NamedTuple):
    """Who sent a frame, as the broker sees it: its node id, its pid (from the kernel), its name."""

    node_id: int
    pid: int
    name: str

    def __str__(self) -> str:
        return f"{self.name or 'node'} (node {self.node_id}, pid {self.pid})"


class Frame(Message):
    """A received frame with its true sender (``sender``: a :class:`NodeInfo`, or None if unknown).

    A plain :class:`can.Message` otherwise: python-can's tools and filters see no difference.
    """

    __slots__ = ("sender",)


class FrameError(can.CanOperationError, ValueError):
    """A frame that no CAN bus could carry: data too long for its type, bad FD length, bad id."""


def default_socket_dir() -> Path:
    """Where bare channel names live: $DDMR_CANBUS_DIR, else $XDG_RUNTIME_DIR/ddmr, else /tmp/ddmr-<uid>."""
    env = os.environ.get("DDMR_CANBUS_DIR")
    if env:
        return Path(env).expanduser().absolute()
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isdir(xdg):
        return Path(xdg) / "ddmr"
    return Path("/tmp") / f"ddmr-{os.geteuid()}"


def channels_by_suffix(interface: str, suffix: str) -> list[dict[str, Any]]:
    """python-can's available configs of a broker-less bus: the regular files ``NAME<suffix>``
    in :func:`default_socket_dir`, as ``{"interface": interface, "channel": <dir>/NAME}``."""
    try:
        entries = list(os.scandir(default_socket_dir()))
    except OSError:
        return []
    return [{"interface": interface, "channel": e.path[: -len(suffix)]} for e in entries
            if e.name.endswith(suffix) and e.is_file(follow_symlinks=False)]


def channel_path(channel: str) -> Path:
    """The socket path of a channel: a name without '/' lives in :func:`default_socket_dir`.

    An int is the name of its digits: python-can turns a digit-only channel of the command
    line or of a config file into an int (``-c 7`` arrives as ``7``)."""
    if isinstance(channel, int) and not isinstance(channel, bool):
        channel = str(channel)
    if not isinstance(channel, (str, os.PathLike)) or not str(channel):
        raise ChannelPathError(f"ddmr_socket channel must be a non-empty path or name, got {channel!r}")
    text = os.fspath(channel)
    if "\0" in text:
        raise ChannelPathError(f"ddmr_socket channel {text!r} contains a NUL byte")
    if "/" not in text:
        if text in (".", ".."):
            raise ChannelPathError(f"ddmr_socket channel name {text!r} is not a name")
        return default_socket_dir() / text
    return Path(os.path.abspath(os.path.expanduser(text)))


def open_channel_file(path: Path, init: Callable[[int], None]) -> int:
    """A read-write fd of a broker-less bus's channel file (the shm: ring, the mesh: table). If
    there is none, one is made whole by ``init(fd)`` in a temporary file beside it and then renamed
    into place, so a node that opens it never sees it half made. Call it under the directory lock.
    OSError as the open, the creation or ``init`` raise it."""
    try:
        return os.open(path, os.O_RDWR | os.O_CLOEXEC | os.O_NOFOLLOW)
    except FileNotFoundError:
        pass
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", dir=path.parent)
    try:
        init(fd)
        os.rename(tmp, path)  # complete before anyone sees it
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd


def _ensure_private_dir(directory: Path, channel: str) -> None:
    try:
        if not directory.exists():
            os.makedirs(directory, mode=0o700, exist_ok=True)
            os.chmod(directory, 0o700)  # the umask may have removed bits we need
        st = os.stat(directory)
    except OSError as e:
        raise ChannelPathError(
            f"cannot create the socket directory {directory} of CAN channel {channel!r}: {e.strerror}"
        ) from None
    if not stat.S_ISDIR(st.st_mode):
        raise ChannelPathError(f"{directory} (the directory of CAN channel {channel!r}) is not a directory")
    if st.st_uid != os.geteuid():
        raise ChannelPathError(
            f"socket directory {directory} of CAN channel {channel!r} belongs to uid {st.st_uid}, "
            f"not to you (uid {os.geteuid()}); use a directory of your own"
        )
    if st.st_mode & 0o077:
        raise ChannelPathError(
            f"socket directory {directory} of CAN channel {channel!r} has mode "
            f"{stat.S_IMODE(st.st_mode):04o}: other users can enter it; use a directory of mode 0700 "
            f"(chmod 700 {directory}) or another channel path"
        )


class _DirLock:
    """flock on the socket directory: serialises joining against the broker's exit."""

    def __init__(self, directory: Path) -> None:
        self.fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)

    def __enter__(self) -> "_DirLock":
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc: object) -> None:
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)


class BrokerChoiceError(UserError, can.CanInitializationError, ValueError):
    """$DDMR_CANBUS_BROKER asks for a broker that cannot be started (bad value, or ``c`` without a C compiler)."""


def _broker_choice():
    """The broker a new channel gets: the C one if it builds, else the Python one ($DDMR_CANBUS_BROKER)."""
    from hil.canbus import broker_build  # here, not at import: a node that joins never needs it

    try:
        return broker_build.resolve_broker()
    except ValueError as e:
        raise BrokerChoiceError(str(e)) from None


def _spawn_broker(path: Path, timeout: float) -> None:
    choice = _broker_choice()
    proc = subprocess.Popen(
        [*choice.argv, str(path)],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        start_new_session=True, close_fds=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise ChannelPathError(
            f"the {choice.kind} broker of CAN channel {path} did not start within {timeout} s"
        ) from None
    if proc.returncode != 0 or not out.startswith(b"ready"):
        raise ChannelPathError(
            f"the {choice.kind} broker of CAN channel {path} failed to start: "
            f"{err.decode(errors='replace').strip()}"
        )


def _connect(path: Path, timeout: float) -> socket.socket:
    """Connect to the channel's broker, starting one if there is none (under the directory lock)."""
    with _DirLock(path.parent):
        for attempt in range(2):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                sock.connect(str(path))
                return sock
            except (FileNotFoundError, ConnectionRefusedError) as e:
                sock.close()
                if attempt:
                    raise ChannelPathError(f"cannot connect to the broker of CAN channel {path}: {e}") from None
                if isinstance(e, ConnectionRefusedError):
                    _remove_stale_socket(path)
                _spawn_broker(path, timeout)
            except OSError as e:
                sock.close()
                raise ChannelPathError(f"cannot connect to CAN channel {path}: {e.strerror}") from None
    raise AssertionError("unreachable")


def _remove_stale_socket(path: Path) -> None:
    """A socket file nobody listens on: its broker was killed. Anything else is not ours to remove."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise ChannelPathError(f"CAN channel path {path} exists and is not a socket; remove it or pick another")
    os.unlink(path)


def _remove_if_stale(path: Path) -> None:
    """Remove the channel's socket file if no broker listens on it any more (another node may have started one)."""
    try:
        with _DirLock(path.parent):
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                probe.connect(str(path))
            except ConnectionRefusedError:
                _remove_stale_socket(path)
            except OSError:
                pass
            finally:
                probe.close()
    except (OSError, ChannelPathError):
        pass


class UnixSocketBus(can.BusABC):
    """One node on a ddmr_socket CAN channel (classic CAN and CAN FD).

    :param channel: the channel's socket path, or a bare name in :func:`default_socket_dir`.
    :param can_filters: python-can filters (applied in this node).
    :param receive_own_messages: also receive this node's own frames (``is_rx=False``),
        in their place in the bus's total order.
    :param fd: accept CAN FD frames on send (default True); received FD frames are always kept.
    :param send_only: this node only sends (a player, a traffic generator): the broker forwards
        it nothing, so a node that never reads cannot hold the bus; ``recv`` is an error.
    :param connect_timeout: seconds to wait for a broker to start and welcome this node.
    :param node_name: this node's name as other nodes see it (``Frame.sender.name``; at most
        32 bytes of UTF-8). Names are self-declared; the pid beside them is the kernel's.
    :param claim: the name is exclusive: raise :class:`ChannelBusyError` if a node that
        claimed the same name is on the channel (the sim side claims "sim").
    :param senders: tell this node who sent each frame (``Frame.sender``; on by default for a
        named node). Off, the broker sends it nothing but frames, as python-can's tools expect:
        a node that only sends and closes with unread input would lose its last frames (the
        kernel resets a Unix socket closed with data unread).
    Other keyword arguments python-can's tools pass (bitrate, data_bitrate, ...) are accepted
    and ignored: a virtual bus has no bit timing.
    """

    def __init__(
        self,
        channel: Any,
        can_filters: Optional[can.typechecking.CanFilters] = None,
        receive_own_messages: bool = False,
        fd: bool = True,
        connect_timeout: float = 10.0,
        send_only: bool = False,
        node_name: str = "",
        claim: bool = False,
        senders: Optional[bool] = None,
        **kwargs: object,
    ) -> None:
        path = channel_path(channel)
        if send_only and receive_own_messages:
            raise ValueError("send_only and receive_own_messages exclude each other: a send-only node receives nothing")
        if len(os.fsencode(str(path))) > _SUN_PATH_MAX:
            raise ChannelPathError(
                f"CAN channel path {path} is {len(os.fsencode(str(path)))} bytes long; a Unix socket "
                f"path holds at most {_SUN_PATH_MAX}: use a shorter path or a bare name"
            )
        _ensure_private_dir(path.parent, str(channel))
        self.path = path
        self.channel = str(channel)
        self.channel_info = f"ddmr_socket {path}"
        self.receive_own_messages = bool(receive_own_messages)
        self.send_only = bool(send_only)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd_allowed = bool(fd)
        self._rx_queue: collections.deque[Message] = collections.deque()
        self._rx_lock = threading.Lock()
        self._rcvtimeo: Optional[float] = None  # the SO_RCVTIMEO now set (None: blocking)
        self._lost: Optional[str] = None
        self.node_name = str(node_name)
        self._name_bytes = self.node_name.encode()[: _wire.HELLO_NAME.size]
        self._claim = bool(claim)
        self._senders = bool(node_name or claim) if senders is None else bool(senders)
        #: the nodes on the channel as the broker announced them, by node id
        self.peers: dict[int, NodeInfo] = {}
        self._sock = _connect(path, connect_timeout)
        try:
            self._node_id, self.broker_pid = self._handshake(connect_timeout)
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _wire.SOCKET_BUFFER)
            except OSError:
                pass
        except BaseException:
            self._sock.close()
            raise
        self._poll = select.poll()
        self._poll.register(self._sock.fileno(), select.POLLIN)
        self._can_frames = _native_can_frames()  # a record's frames decoded in C, or None: _decode
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    def _handshake(self, timeout: float) -> tuple[int, int]:
        flags = (_wire.HELLO_ECHO_OWN if self.receive_own_messages else 0) | (
            _wire.HELLO_SEND_ONLY if self.send_only else 0) | (_wire.HELLO_CLAIM if self._claim else 0) | (
            _wire.HELLO_PEERS if self._senders and not self.send_only else 0)
        self._sock.settimeout(timeout)
        try:
            self._sock.send(_wire.HELLO.pack(_wire.MAGIC, _wire.VERSION, flags)
                            + _wire.HELLO_NAME.pack(self._name_bytes), _NOSIGNAL)
            reply = self._sock.recv(_MAX_RECORD)
        except socket.timeout:
            raise ChannelPathError(
                f"the broker of CAN channel {self.path} did not answer within {timeout} s (a node that "
                "does not read its frames holds the whole bus, by design)"
            ) from None
        except OSError as e:
            raise BrokerLostError(f"the broker of CAN channel {self.path} vanished while joining: {e}") from None
        finally:
            self._sock.settimeout(None)
        if len(reply) != _wire.WELCOME.size:
            raise BrokerLostError(f"the broker of CAN channel {self.path} closed or answered {len(reply)} bytes")
        magic, version, node_id, pid = _wire.WELCOME.unpack(reply)
        if magic != _wire.MAGIC or version != _wire.VERSION:
            raise ChannelPathError(f"{self.path} is not a ddmr_socket v{_wire.VERSION} CAN channel")
        if node_id == 0:
            raise ChannelBusyError(
                f"CAN channel {self.path} already has a {self.node_name!r} node (pid {pid}): "
                "one per channel; use another channel"
            )
        return node_id, pid

    @property
    def node_id(self) -> int:
        """This node's id on the channel (the broker's numbering, unique among the nodes present)."""
        return self._node_id

    @property
    def broker_kind(self) -> Optional[str]:
        """Which broker serves this channel: "c", "python", or None if it cannot be seen (gone, /proc hidden)."""
        try:
            argv = Path(f"/proc/{self.broker_pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            return None
        if os.path.basename(argv[0]) == b"ddmr-canbus-broker":
            return "c"
        if any(a.endswith(b"broker.py") for a in argv[1:]):
            return "python"
        return None

    # -- sending ---------------------------------------------------------
    def _encode(self, msg: Message) -> bytes:
        data = msg.data
        n = len(data) if data is not None else 0
        flags = 0
        arb = msg.arbitration_id
        if msg.is_extended_id:
            flags |= F_EXTENDED
            if not 0 <= arb <= 0x1FFFFFFF:
                raise FrameError(f"extended arbitration id 0x{arb:X} is out of range 0..0x1FFFFFFF")
        elif not 0 <= arb <= 0x7FF:
            raise FrameError(f"standard arbitration id 0x{arb:X} is out of range 0..0x7FF (set is_extended_id?)")
        if msg.is_fd:
            if not self._fd_allowed:
                raise FrameError(f"CAN FD frame 0x{arb:X} sent on {self.path}, a bus opened with fd=False")
            if n > 64:
                raise FrameError(f"CAN FD frame 0x{arb:X} has {n} data bytes; CAN FD carries at most 64")
            if n not in _FD_OK:
                raise FrameError(
                    f"CAN FD frame 0x{arb:X} has {n} data bytes; valid CAN FD lengths are {CAN_FD_LENGTHS}"
                )
            if msg.is_remote_frame:
                raise FrameError(f"CAN FD frame 0x{arb:X} is a remote frame; CAN FD has no remote frames")
            flags |= F_FD
            if msg.bitrate_switch:
                flags |= F_BRS
            if msg.error_state_indicator:
                flags |= F_ESI
        elif n > 8:
            raise FrameError(f"classic CAN frame 0x{arb:X} has {n} data bytes; classic CAN carries at most 8")
        if msg.is_remote_frame:
            flags |= F_REMOTE
            if not 0 <= msg.dlc <= 8:
                raise FrameError(f"remote frame 0x{arb:X} has DLC {msg.dlc}; classic CAN DLC is 0..8")
            return FRAME.pack(0.0, 0, flags, msg.dlc, arb, _ZERO64)
        if msg.is_error_frame:
            flags |= F_ERROR
        return FRAME.pack(0.0, 0, flags, n, arb, data if n else _ZERO64)

    def send(self, msg: Message, timeout: Optional[float] = None) -> None:
        """Put ``msg`` on the bus; blocks while the bus is back-pressured (``timeout`` seconds at most)."""
        self._send_record(self._encode(msg), timeout)

    def send_many(self, msgs: list[Message], timeout: Optional[float] = None) -> None:
        """Put several frames on the bus back to back, in order, as one broker record.

        Other nodes receive them as separate frames, in this order and with nothing of
        another node's in between, at the cost of one broker hop instead of one per frame.
        """
        if not msgs:
            return
        if len(msgs) > _MAX_RECORD // FRAME_SIZE:
            raise FrameError(f"send_many takes at most {_MAX_RECORD // FRAME_SIZE} frames, got {len(msgs)}")
        self._send_record(b"".join(self._encode(m) for m in msgs), timeout)

    def _send_record(self, record: bytes, timeout: Optional[float]) -> None:
        if self._lost:
            raise self._unusable()
        try:
            self._sock.send(record, _DONTWAIT)
            return
        except BlockingIOError:
            pass
        except OSError as e:
            self._broker_lost(f"send failed: {e.strerror}")
        self._send_blocked(record, timeout)

    def _send_blocked(self, record: bytes, timeout: Optional[float]) -> None:
        """The broker is not reading (the bus is back-pressured): wait, and drain our own input meanwhile."""
        deadline = None if timeout is None else time.monotonic() + timeout
        poller = select.poll()
        fd = self._sock.fileno()
        while True:
            draining = self._rx_lock.acquire(blocking=False)  # another thread in recv drains for us
            try:
                poller.register(fd, select.POLLOUT | (select.POLLIN if draining else 0))
                wait_ms = 50 if not draining else -1
                if deadline is not None:
                    left_ms = max(0, int((deadline - time.monotonic()) * 1000))
                    wait_ms = left_ms if wait_ms < 0 else min(wait_ms, left_ms)
                events = poller.poll(wait_ms)
                mask = events[0][1] if events else 0
                if draining and mask & (select.POLLIN | select.POLLHUP):
                    self._drain_into_queue()
                if mask & (select.POLLOUT | select.POLLERR | select.POLLHUP):
                    try:
                        self._sock.send(record, _DONTWAIT)
                        return
                    except BlockingIOError:
                        pass
                    except OSError as e:
                        self._broker_lost(f"send failed: {e.strerror}")
            finally:
                if draining:
                    self._rx_lock.release()
            if deadline is not None and time.monotonic() >= deadline:
                raise can.CanTimeoutError(
                    f"send on CAN channel {self.path} timed out after {timeout} s: the bus is back-pressured "
                    "by a node that does not read"
                )

    def _drain_into_queue(self) -> None:
        """Move every frame already waiting on the socket into the node's queue (rx lock held)."""
        while True:
            try:
                record = self._sock.recv(_MAX_RECORD, _DONTWAIT)
            except BlockingIOError:
                return
            except OSError as e:
                self._broker_lost(f"receive failed: {e.strerror}")
            if not record:
                self._broker_lost("the broker closed the connection")
            self._rx_queue.extend(self._decode_record(record))

    # -- receiving -------------------------------------------------------
    def _on_peer(self, record: bytes) -> None:
        magic, node_id, pid, name = _wire.PEER.unpack(record)
        if magic != _wire.PEER_MAGIC:
            self._broker_lost(f"the broker sent a {len(record)}-byte record that is no PEER record")
        self.peers[node_id] = NodeInfo(node_id, pid, name.rstrip(b"\0").decode(errors="replace"))

    def _decode(self, record: bytes, offset: int = 0) -> Message:
        ts, origin, flags, length, arb, data = FRAME.unpack_from(record, offset)
        remote = flags & F_REMOTE
        if not _FAST_MESSAGE:
            msg = Frame(
                timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & F_EXTENDED),
                is_remote_frame=bool(remote), is_error_frame=bool(flags & F_ERROR), channel=self.channel,
                dlc=length, data=None if remote else data[:length], is_fd=bool(flags & F_FD),
                is_rx=origin != self._node_id, bitrate_switch=bool(flags & F_BRS),
                error_state_indicator=bool(flags & F_ESI),
            )
            msg.sender = self.peers.get(origin)
            return msg
        # The same fields Message.__init__(check=False) sets, without its argument handling:
        # this is a third of the receive path's CPU time (guarded by _FAST_MESSAGE below).
        msg = _new_message(Frame)
        msg.sender = self.peers.get(origin)
        msg.timestamp = ts
        msg.arbitration_id = arb
        msg.is_extended_id = bool(flags & F_EXTENDED)
        msg.is_remote_frame = bool(remote)
        msg.is_error_frame = bool(flags & F_ERROR)
        msg.channel = self.channel
        msg.dlc = length
        msg.data = bytearray() if remote else bytearray(data[:length])
        msg.is_fd = bool(flags & F_FD)
        msg.is_rx = origin != self._node_id
        msg.bitrate_switch = bool(flags & F_BRS)
        msg.error_state_indicator = bool(flags & F_ESI)
        return msg

    def _decode_record(self, record: bytes) -> list[Message]:
        n = len(record)
        if n == _wire.PEER.size:
            self._on_peer(record)
            return []
        if n % FRAME_SIZE:
            self._broker_lost(f"the broker sent a {n}-byte record, not whole frames")
        if self._can_frames is not None:
            return self._can_frames(record, Frame, self.channel, self._node_id, self.peers)
        return [self._decode(record, off) for off in range(0, n, FRAME_SIZE)]

    def _set_rcvtimeo(self, timeout: Optional[float]) -> None:
        """A blocking recv's timeout, for waits of _RCVTIMEO_MIN_S and longer (lockstep's answer
        timeout): one system call a frame instead of select + recv."""
        if timeout == self._rcvtimeo:
            return
        if timeout is None:
            sec, usec = 0, 0  # 0 means: block
        else:
            sec = int(timeout)
            usec = max(1 if sec == 0 else 0, int((timeout - sec) * 1e6))
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))
        self._rcvtimeo = timeout

    def recv(self, timeout: Optional[float] = None) -> Optional[Message]:
        """BusABC.recv (the same frames, waits and errors) without its timing and filter layers
        while no filter is set: a frame the last record brought (the sim side sends a step's
        frames as one) is handed out at once, and a wait for a record is one _recv_internal
        call; BusABC.recv takes over only when that returned nothing (a timeout, a PEER record)."""
        if self._filters is not None:
            return super().recv(timeout)
        queue = self._rx_queue
        if queue:
            msg = queue.popleft()
        else:
            start = time.monotonic()
            msg, _ = self._recv_internal(timeout)
            if msg is None:
                if timeout is None:
                    return super().recv(None)
                left = timeout - (time.monotonic() - start)
                return super().recv(left) if left > 0 else None
        if _CAN_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):  # as BusABC.recv logs each frame
            _CAN_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
        return msg

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[Message], bool]:
        if self.send_only:
            raise can.CanOperationError(f"recv on CAN channel {self.path}: this node was opened send_only")
        if self._rx_queue:
            return self._rx_queue.popleft(), False
        if self._lost:
            raise self._unusable()
        if not self._rx_lock.acquire(timeout=-1 if timeout is None else max(0.0, timeout)):
            return None, False
        try:
            if self._rx_queue:  # a sender drained frames while we waited for the lock
                return self._rx_queue.popleft(), False
            nonblocking = timeout is not None and timeout <= 0
            while True:
                try:
                    if nonblocking:
                        record = self._sock.recv(_MAX_RECORD, _DONTWAIT)
                    elif timeout is not None and timeout < _RCVTIMEO_MIN_S:
                        # a short wait (real time: until the next step is due) by select, whose timer
                        # is exact: the kernel keeps SO_RCVTIMEO in jiffies, so a 0.2 ms timeout
                        # waited 8 ms here (HZ 250), a step's lateness at 1 kHz
                        if not select.select((self._sock,), (), (), timeout)[0]:
                            return None, False
                        record = self._sock.recv(_MAX_RECORD, _DONTWAIT)
                    else:
                        # SO_RCVTIMEO makes a blocking recv time out: one system call, not poll + recv.
                        self._set_rcvtimeo(timeout)
                        record = self._sock.recv(_MAX_RECORD)
                except BlockingIOError:
                    return None, False
                except OSError as e:
                    self._broker_lost(f"receive failed: {e.strerror}")
                if not record:
                    self._broker_lost("the broker closed the connection")
                n = len(record)
                if self._can_frames is not None and n % FRAME_SIZE == 0 and n:  # _decode_record's, inline
                    msgs = self._can_frames(record, Frame, self.channel, self._node_id, self.peers)
                    if n > FRAME_SIZE:
                        self._rx_queue.extend(msgs[1:])
                    return msgs[0], False
                if n == FRAME_SIZE:
                    return self._decode(record), False
                msgs = self._decode_record(record)
                if msgs:
                    self._rx_queue.extend(msgs[1:])
                    return msgs[0], False
                nonblocking = True  # a PEER record: a frame may be right behind it, do not wait again
        finally:
            self._rx_lock.release()

    def _unusable(self) -> can.CanOperationError:
        """Why this node can no longer be used: it was shut down, or its broker vanished."""
        return (BusClosedError if self._is_shutdown else BrokerLostError)(self._lost)

    def _broker_lost(self, why: str) -> None:
        if self._is_shutdown:  # our own close() woke another thread's send or recv
            raise self._unusable()
        self._lost = (
            f"the broker of CAN channel {self.path} vanished ({why}); frames in flight may be lost. "
            "Open the channel again to start a new broker"
        )
        raise BrokerLostError(self._lost)

    # -- leaving ---------------------------------------------------------
    def shutdown(self) -> None:
        """Leave the channel; safe to call again. BusABC.shutdown always runs first (it is
        idempotent and stops the periodic tasks), then this node closes its socket once."""
        was_open = not self._is_shutdown  # BusABC says True until __init__ completed
        super().shutdown()
        if not was_open:
            return
        broker_lost = bool(self._lost)
        self._lost = f"CAN channel {self.path} is closed: this bus was shut down; open the channel again"
        self._rx_queue.clear()
        if not broker_lost:
            self._leave_cleanly()
        try:
            self._sock.close()
        except OSError:
            pass
        # a killed broker leaves its socket file: whichever node leaves last removes it (a probe
        # connect; the broker may have died unnoticed by this node, e.g. while another saw it)
        _remove_if_stale(self.path)

    def _leave_cleanly(self, timeout: float = LEAVE_TIMEOUT_S) -> None:
        """Half-close, then read (and drop) what the broker still sends until it closes its end.

        A Unix socket closed with unread input is reset by the kernel, and the broker then
        loses the records this node sent but it had not read yet: the last frames of a node
        that sends and leaves (a player) while others talk. After shutdown(SHUT_WR) the
        broker reads everything we sent, then our end-of-file, and closes: only then is
        nothing of ours in flight. Bounded, so a wedged broker cannot hold a shutdown.
        """
        try:
            self._sock.shutdown(socket.SHUT_WR)
        except OSError:
            return
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                ready, _, _ = select.select([self._sock], [], [], left)
                if ready and not self._sock.recv(_MAX_RECORD, _DONTWAIT):
                    return  # the broker closed its end: it has read all we sent
            except BlockingIOError:
                continue
            except OSError:
                return

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        """The channels with a live broker in the default directory."""
        found = []
        directory = default_socket_dir()
        try:
            entries = list(os.scandir(directory))
        except OSError:
            return []
        for entry in entries:
            try:
                if stat.S_ISSOCK(entry.stat(follow_symlinks=False).st_mode):
                    found.append({"interface": "ddmr_socket", "channel": entry.path})
            except OSError:
                continue
        return found
