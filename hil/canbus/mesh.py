"""``ddmr_mesh``: a CAN bus with no broker on the frame path and kernel-verified senders.

    bus = can.Bus(interface="ddmr_mesh", channel="can0")     # in the default directory
    bus = open_bus("mesh:can0")                               # the same, by bus spec

Why. ``socket:`` sends every frame through a broker process (two wake-ups a hop);
``shm:`` has none but its senders are what they wrote in shared memory. Here every
node is connected to every other by a SOCK_SEQPACKET Unix socket: a sender writes
each frame straight to its receivers (one wake-up a hop), and a receiver knows
who sent a frame by the connection it came on, whose pid the kernel gives
(SO_PEERCRED): ``Frame.sender.pid`` cannot be forged.

The per-frame send and receive run in C (``mesh_native.c``, built by :mod:`ddmr_build`
into the per-user cache on first use, and by ``make setup``; ``python -m hil.canbus.mesh``
builds it and says which path runs) where ``DDMR_HIL_NATIVE`` allows (``auto``: if it
builds; ``on``: an error if it cannot; ``off``: this module's Python twin). The C covers
the usual case only: a frame's encoding, the send lock free, no joiner, room in every
receiver's socket, the ready connections' records (the next in order built as Frames, the
others handed to the reorder heap); anything else (joins, leaves, hellos, gaps, lock waits,
back-pressure, a refused frame's error) is the Python path below, the same on both. Both
give the same frames and table (tests/test_canbus_mesh.py runs the same traffic both ways).

Design. A channel ``NAME`` is the file ``NAME.mesh`` (the member table and the
channel's sequence counter, mapped by every node) and one listening socket per
node, ``NAME.mesh.<node id>``, in the same 0700 per-user directory as the socket
bus (:func:`hil.canbus.unix_socket.default_socket_dir`).

- Joining, under the directory's flock (as on the socket bus) and the send lock:
  the node connects to every member in the table (one that refuses is dead: its
  entry and socket file are removed), takes the kernel's pid of each (another
  uid is refused), sends each its hello (node id, name, flags), then enters its
  own entry and bumps the table's generation. A claimed name held by a live
  member refuses the joiner (:class:`ChannelBusyError`, the holder's pid).
  Members accept the joiner's connection when they next send (the generation
  changed) or read (the listening socket is readable); its hello gives the node
  id and name, SO_PEERCRED its pid.
- One total order: the send lock is an flock on ``NAME.mesh`` (released by the
  kernel if its holder dies), held only while a sender takes the next sequence
  number, enters itself as that number's owner (a ring of 16384 in the table)
  and reads the bus time (``time.time()``). It writes the stamped frames to
  every receiver after the unlock, so the receiver a write wakes never finds
  the lock taken (held across the writes, it was taken on nearly every hop on
  one CPU). A receiver delivers in sequence order: when a later number comes
  first, it waits for the missing one while that number's owner is connected
  (the frame is on its way; it keeps reading every connection meanwhile), and
  skips it once the owner is gone (it died between number and write). Each
  frame's origin is overwritten by the receiver with the node id of its
  connection: the peer table (``peers``, ``Frame.sender``) comes from the
  connections alone.
- Back-pressure, no loss: a write to a full socket waits, draining this node's
  own connections into memory meanwhile (``send_waits`` counts those waits), so
  two nodes that write to each other without reading cannot deadlock. A send
  with a timeout first waits until every receiver has room (the kernel reports
  a socket writable while a quarter of its buffer is free) and times out before
  it takes a number: a numbered frame always reaches every live receiver.
- A node that dies: its connections close, every node drops it; its entry is
  removed by the next node that joins or leaves. The last node to leave removes
  the channel's files. ``fileno()`` is an epoll descriptor of the node's sockets,
  readable while frames may be unread.

A node killed between its writes leaves its last frame with some receivers only (socket:'s
broker reads a record whole before it forwards it); every receiver still sees the frames of
the live nodes complete and in one order.

What the kernel does not vouch for: a same-user process can edit the table or connect by
hand. It is then a node of its own, named by its own pid (``Frame.sender.pid``; a hello
with the node id of a connected node is refused), so it cannot pass as the controller, but
a sequence number it makes up can disturb the order it is delivered in. A missing number
whose owner the ring no longer holds (16384 numbers later) is skipped.
"""
from __future__ import annotations

import collections
import errno
import fcntl
import heapq
import logging
import mmap
import os
import select
import socket
import stat
import struct
import threading
import time
from pathlib import Path
from typing import Any, Optional

import can
from can import CanProtocol, Message

import ddmr_build
from hil.canbus import broker as _wire
from hil.canbus.unix_socket import (
    BusClosedError,
    ChannelBusyError,
    ChannelPathError,
    Frame,
    NodeInfo,
    UnixSocketBus,
    _DirLock,
    _ensure_private_dir,
    _native_can_frames,
    _SUN_PATH_MAX,
    channel_path,
    channels_by_suffix,
    open_channel_file,
)

__all__ = ["MeshBus", "mesh_file", "native"]

SOURCE = Path(__file__).resolve().with_name("mesh_native.c")
MODULE = "hil.canbus._mesh_native"

SUFFIX = ".mesh"
FRAME = _wire.FRAME
FRAME_SIZE = _wire.FRAME_SIZE
MAX_FRAMES = _wire.MAX_FRAMES_PER_RECORD
SEQ = struct.Struct("<Q")  # a record: its sequence number, then 1..64 frames (the socket bus's layout)
STAMP = _wire.STAMP  # timestamp, origin: the first two fields of a frame
ORIGIN = struct.Struct("<H")
_SEQ_STAMP = struct.Struct("<QdH")  # a one-frame record's head: sequence number, then the frame's stamp
MAGIC = b"DDMRMSH1"
# the member table: magic, sequence counter, generation (bumped by each join), next node id
HEADER = struct.Struct("<8sQQH6x")
SLOT = struct.Struct("<HHI32s")  # node id (0: free), flags, pid (the node's word; the kernel's is used), name
SLOTS = 256
# who took each recent sequence number: (seq << 16) | node id, at OWNERS_AT + 8 * (seq % OWNERS)
OWNERS = 16384
OWNERS_AT = HEADER.size + SLOTS * SLOT.size
OWNER = struct.Struct("<Q")
TABLE_SIZE = OWNERS_AT + OWNERS * OWNER.size
# a connection's first record, from the node that connected: magic, node id, flags, name
HELLO = struct.Struct("<8sHH32s")
F_SEND_ONLY = _wire.HELLO_SEND_ONLY
F_CLAIM = _wire.HELLO_CLAIM
SOCKET_BUFFER = _wire.SOCKET_BUFFER
LEAVE_TIMEOUT_S = 2.0
_RCVTIMEO_MIN_S = 0.1  # waits shorter than this go through select (epoll rounds up to ms)
_LOCK_SPIN_S = 0.0002  # a node waiting for the send lock drains, then looks again this soon
_LOCK_YIELDS = 200  # tries with a sched_yield between them before that (~0.1-0.3 ms)
_DONTWAIT = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_CAN_LOG = logging.getLogger("can.bus")
_MAX_EVENTS = 64  # epoll events taken a wait (Python allocates room for 1023 by default)
_PEERCRED = struct.Struct("3i")
_GEN = struct.Struct("<Q")  # the table's generation, at offset 16
_LOCK_NOW = fcntl.LOCK_EX | fcntl.LOCK_NB
_BUF = SEQ.size + FRAME_SIZE * MAX_FRAMES + 1  # +1: a longer record is seen as one


def mesh_file(channel: Any) -> Path:
    """The member table of a channel: ``<channel path>.mesh`` (a bare name in the default directory)."""
    path = channel_path(channel)
    return path.with_name(path.name + SUFFIX)


def native(*, build: bool = True) -> Any:
    """The compiled frame path (hil.canbus._mesh_native) as DDMR_HIL_NATIVE selects it, built on
    first use; None for the Python twin (``off``, or ``auto`` without a compiler). Raises
    ddmr_build.BuildError under ``on`` when it cannot be built."""
    mode = ddmr_build.native_mode()
    try:
        mod = ddmr_build.native_module(MODULE, [SOURCE], build=build)
    except ddmr_build.BuildError:
        if mode == "on":
            raise
        return None
    if mod is not None and (mod.TABLE_SIZE, mod.OWNERS_AT, mod.OWNERS, mod.FRAME_SIZE) != (
            TABLE_SIZE, OWNERS_AT, OWNERS, FRAME_SIZE):
        raise ddmr_build.BuildError(f"{SOURCE.name} does not match {Path(__file__).name}'s table layout")
    return mod


def _peercred(sock: socket.socket) -> tuple[int, int]:
    pid, uid, _gid = _PEERCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size))
    return pid, uid


def _unlink_socket(path: str) -> None:
    """A member's socket file, if it is one (anything else is not ours to remove)."""
    try:
        if stat.S_ISSOCK(os.lstat(path).st_mode):
            os.unlink(path)
    except OSError:
        pass


class _Peer:
    __slots__ = ("sock", "fd", "node_id", "pid", "name", "receiver", "info", "origin")

    def __init__(self, sock: socket.socket, pid: int) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.pid = pid
        self.node_id = 0  # 0 until its hello (an accepted connection)
        self.name = ""
        self.receiver = False
        self.info: Optional[NodeInfo] = None


class MeshBus(can.BusABC):
    """One node on a ``mesh:`` CAN channel (classic CAN and CAN FD); the keywords of
    :class:`hil.canbus.unix_socket.UnixSocketBus` (``senders`` is accepted: the sender is always known).

    :param channel: a bare name in the default directory, or a path whose directory has mode 0700.
    :param can_filters: python-can filters (applied in this node).
    :param receive_own_messages: also receive this node's own frames (``is_rx=False``) in their place.
    :param fd: accept CAN FD frames on send (default True).
    :param send_only: this node only sends: nobody writes to it, so it never holds the bus.
    :param node_name: the name other nodes see (``Frame.sender.name``, at most 32 bytes of UTF-8).
    :param claim: the name is exclusive on the channel (:class:`ChannelBusyError` if a live node holds it).
    :param connect_timeout: seconds to wait for the send lock while joining (a stopped reader holds it).
    """

    def __init__(self, channel: Any, can_filters: Optional[can.typechecking.CanFilters] = None,
                 receive_own_messages: bool = False, fd: bool = True, send_only: bool = False,
                 node_name: str = "", claim: bool = False, senders: Optional[bool] = None,
                 connect_timeout: float = 10.0, **kwargs: object) -> None:
        if send_only and receive_own_messages:
            raise ValueError("send_only and receive_own_messages exclude each other: a send-only node receives nothing")
        path = mesh_file(channel)
        longest = len(os.fsencode(str(path))) + 6  # ".65535"
        if longest > _SUN_PATH_MAX:
            raise ChannelPathError(f"CAN channel path {path} is too long for its node sockets ({longest} bytes; a "
                                   f"Unix socket path holds at most {_SUN_PATH_MAX}): use a shorter path or a bare name")
        _ensure_private_dir(path.parent, str(channel))
        self.path = path
        self.channel = str(channel)
        self.channel_info = f"ddmr_mesh {path}"
        self.receive_own_messages = bool(receive_own_messages)
        self.send_only = bool(send_only)
        self.node_name = str(node_name)
        self._name_bytes = self.node_name.encode()[:32]
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd_allowed = bool(fd)
        self._rx_queue: collections.deque[Message] = collections.deque()
        self._rx_lock = threading.Lock()  # one blocking reader at a time
        self._io_lock = threading.RLock()  # the sockets' reads, the peer table, the reorder heap
        self._tx_lock = threading.Lock()  # one sender of this process at a time (then the flock)
        self._lost: Optional[str] = None
        self._closed = False
        self.peers: dict[int, NodeInfo] = {}
        self._conns: dict[int, _Peer] = {}  # by fd
        self._by_id: dict[int, _Peer] = {}  # the connections whose hello came, by node id
        self.send_waits = 0  # writes that found a receiver's socket full (back-pressure)
        self._receivers: tuple[_Peer, ...] = ()
        self._receiver_fds: tuple[int, ...] = ()  # the same, as the C send takes them
        self._origins: dict[int, int] = {}  # fd -> node id of the connections whose hello came (the C receive's)
        self._heap: list[tuple[int, int, list]] = []  # (seq, tiebreak, frames or None for an own record)
        self._tie = 0
        self._can_frames = _native_can_frames()
        self._native = native()
        # what the C receive builds an in-order record's frames with: the compiled can_frames or its twin
        self._frames_fn = self._can_frames or (lambda frames, _cls, _channel, _own, _peers: self._frames(frames))
        self.lock_yields = 0  # sends that found the send lock taken (its holder about to let go, mostly)
        self.lock_waits = 0  # of those, the ones that found it still taken after yielding: drained while waiting
        self.skipped = 0  # sequence numbers lost with a sender that died mid-write
        self._ep = select.epoll()
        self._wake_r = self._wake_w = -1  # fileno()'s "frames queued" flag, made on first use
        self._fd = -1  # the table's file: its flock is the send lock
        self._listener: Optional[socket.socket] = None
        try:
            with _DirLock(path.parent):
                self._join(claim, connect_timeout)
        except BaseException:
            self._closed = True
            self._close_sockets()
            self._close_table()
            raise
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- joining -----------------------------------------------------------
    def _open_table(self) -> None:
        path = self.path
        try:
            fd = open_channel_file(path, lambda fd: os.write(fd, HEADER.pack(MAGIC, 0, 0, 1)
                                                             + bytes(TABLE_SIZE - HEADER.size)))
        except OSError as e:
            raise ChannelPathError(f"cannot open {path} (mesh CAN channel {self.channel!r}): {e.strerror}") from None
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode) or st.st_size != TABLE_SIZE:
                raise ChannelPathError(f"{path} (mesh CAN channel {self.channel!r}) is not the {TABLE_SIZE} bytes of "
                                       "a mesh channel's table; remove it if no node uses it, or pick another channel")
            self._map = mmap.mmap(fd, TABLE_SIZE)
            if self._map[:8] != MAGIC:
                self._map.close()
                raise ChannelPathError(f"{path} (mesh CAN channel {self.channel!r}) is not a mesh channel's table "
                                       "(bad magic); remove it if no node uses it, or pick another channel")
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    def _slots(self) -> list[tuple[int, int, int, int, bytes]]:
        """(index, node id, flags, pid, name) of each used slot."""
        out = []
        for i in range(SLOTS):
            nid, flags, pid, name = SLOT.unpack_from(self._map, HEADER.size + i * SLOT.size)
            if nid:
                out.append((i, nid, flags, pid, name))
        return out

    def _clear_slot(self, index: int) -> None:
        SLOT.pack_into(self._map, HEADER.size + index * SLOT.size, 0, 0, 0, b"")

    def _sock_path(self, node_id: int) -> str:
        return f"{self.path}.{node_id}"

    def _join(self, claim: bool, timeout: float) -> None:
        self._open_table()
        self._lock_send(time.monotonic() + timeout, joining=True)
        try:
            me = os.geteuid()
            live: list[tuple[_Peer, int]] = []
            hello_to: list[socket.socket] = []
            try:
                for index, nid, flags, _pid, name in self._slots():
                    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                    try:
                        sock.settimeout(timeout)
                        sock.connect(self._sock_path(nid))
                        pid, uid = _peercred(sock)
                    except (FileNotFoundError, ConnectionRefusedError):  # it died: its entry goes
                        sock.close()
                        self._clear_slot(index)
                        _unlink_socket(self._sock_path(nid))
                        continue
                    except OSError:
                        sock.close()
                        continue
                    if uid != me or any(p.node_id == nid for p, _ in live):  # not one of ours
                        sock.close()
                        continue
                    hello_to.append(sock)
                    peer = _Peer(sock, pid)
                    peer.node_id, peer.name = nid, name.rstrip(b"\0").decode(errors="replace")
                    peer.receiver = not flags & F_SEND_ONLY
                    live.append((peer, flags))
                holder = next((p for p, f in live if claim and f & F_CLAIM
                               and p.name.encode()[:32] == self._name_bytes), None)
                if holder is not None:
                    raise ChannelBusyError(f"CAN channel {self.path} already has a {self.node_name!r} node "
                                           f"(pid {holder.pid}): one per channel; use another channel")
                _, seq, gen, next_id = HEADER.unpack_from(self._map)[0:4]
                used = {nid for _, nid, _, _, _ in self._slots()}
                while next_id in used or next_id == 0:
                    next_id = (next_id + 1) & 0xFFFF
                self._node_id = next_id
                free = next(i for i in range(SLOTS) if i not in {s[0] for s in self._slots()})
                listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                _unlink_socket(self._sock_path(next_id))
                listener.bind(self._sock_path(next_id))
                listener.listen(128)
                listener.setblocking(False)
                self._listener = listener
                self._ep.register(listener.fileno(), select.EPOLLIN)
                flags = (F_SEND_ONLY if self.send_only else 0) | (F_CLAIM if claim else 0)
                hello = HELLO.pack(MAGIC, next_id, flags, self._name_bytes)
                for peer, _ in live:
                    try:
                        peer.sock.send(hello, socket.MSG_NOSIGNAL)
                    except OSError:  # it died just now: as if it had been gone
                        peer.sock.close()
                        continue
                    self._add(peer)
                SLOT.pack_into(self._map, HEADER.size + free * SLOT.size, next_id, flags, os.getpid(), self._name_bytes)
                HEADER.pack_into(self._map, 0, MAGIC, seq, gen + 1, (next_id + 1) & 0xFFFF)
                self._gen = gen + 1
                self._expected = seq + 1  # the first sequence number this node is sent
            except BaseException:
                for sock in hello_to:
                    sock.close()
                raise
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        self.peers[self._node_id] = self._me = NodeInfo(self._node_id, os.getpid(), self.node_name)

    def _add(self, peer: _Peer) -> None:
        """A connection whose peer is known (io lock held)."""
        try:
            peer.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
        except OSError:
            pass
        peer.sock.setblocking(False)
        peer.info = NodeInfo(peer.node_id, peer.pid, peer.name)
        peer.origin = ORIGIN.pack(peer.node_id)
        self.peers[peer.node_id] = peer.info
        self._conns[peer.fd] = peer
        self._by_id[peer.node_id] = peer
        if not self.send_only:
            self._ep.register(peer.fd, select.EPOLLIN)
        self._rebuild()

    def _rebuild(self) -> None:
        self._receivers = tuple(p for p in self._conns.values() if p.receiver and p.node_id)
        self._receiver_fds = tuple(p.fd for p in self._receivers)
        self._origins = {p.fd: p.node_id for p in self._conns.values() if p.node_id}

    def _drop(self, peer: _Peer) -> None:
        if self._conns.pop(peer.fd, None) is None:
            return
        if self._by_id.get(peer.node_id) is peer:
            del self._by_id[peer.node_id]
        try:
            self._ep.unregister(peer.fd)
        except (OSError, ValueError):
            pass
        peer.sock.close()
        self._rebuild()

    def _accept(self) -> None:
        """Take the connections of nodes that joined (io lock held)."""
        me = os.geteuid()
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            try:
                pid, uid = _peercred(sock)
            except OSError:
                sock.close()
                continue
            if uid != me:
                sock.close()
                continue
            peer = _Peer(sock, pid)
            sock.setblocking(False)
            self._conns[peer.fd] = peer
            self._ep.register(peer.fd, select.EPOLLIN)  # its hello, then (unless send_only here) its frames
            self._hello(peer)

    def _hello(self, peer: _Peer) -> None:
        """Read an accepted connection's hello if it is there (io lock held)."""
        try:
            rec = peer.sock.recv(_BUF, _DONTWAIT)
        except BlockingIOError:
            return
        except OSError:
            self._drop(peer)
            return
        if len(rec) != HELLO.size:
            self._drop(peer)
            return
        magic, nid, flags, name = HELLO.unpack(rec)
        if magic != MAGIC or not nid or any(p.node_id == nid for p in self._conns.values()) or nid == self._node_id:
            self._drop(peer)  # not our protocol, or a node id taken: refused rather than trusted
            return
        del self._conns[peer.fd]
        try:
            self._ep.unregister(peer.fd)
        except (OSError, ValueError):
            pass
        peer.node_id, peer.name = nid, name.rstrip(b"\0").decode(errors="replace")
        peer.receiver = not flags & F_SEND_ONLY
        self._add(peer)

    @property
    def node_id(self) -> int:
        """This node's id on the channel (unique among the nodes present)."""
        return self._node_id

    def fileno(self) -> int:
        """An epoll descriptor of this node's sockets: readable while frames may be unread."""
        with self._io_lock:
            if self._wake_r < 0:
                self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
                self._ep.register(self._wake_r, select.EPOLLIN)
                self._flag_queue()
        return self._ep.fileno()

    def _flag_queue(self) -> None:
        """fileno()'s readiness follows the queue: a byte in the pipe while it holds frames."""
        if self._wake_r < 0:
            return
        try:
            if self._rx_queue:
                os.write(self._wake_w, b"x")
            else:
                while os.read(self._wake_r, 64):
                    pass
        except (BlockingIOError, OSError):
            pass

    # -- sending -----------------------------------------------------------
    _encode = UnixSocketBus._encode  # the same frame layout and checks

    def send(self, msg: Message, timeout: Optional[float] = None) -> None:
        """Put ``msg`` on the bus; blocks while a receiver is back-pressured (``timeout`` s at most)."""
        nat = self._native
        frame = None if nat is None else nat.encode(msg, self._fd_allowed)  # None: _encode's, its error
        self._send_frames(frame or self._encode(msg), 1, timeout)

    def send_many(self, msgs: list[Message], timeout: Optional[float] = None) -> None:
        """Several frames back to back, in order, with nothing of another node's in between."""
        if not msgs:
            return
        if len(msgs) > MAX_FRAMES:
            raise can.CanOperationError(f"send_many takes at most {MAX_FRAMES} frames, got {len(msgs)}")
        nat = self._native
        if nat is None:
            self._send_frames(b"".join(self._encode(m) for m in msgs), len(msgs), timeout)
            return
        fd_allowed = self._fd_allowed
        self._send_frames(b"".join(nat.encode(m, fd_allowed) or self._encode(m) for m in msgs), len(msgs), timeout)

    def _lock_send(self, deadline: Optional[float], joining: bool = False) -> None:
        """The channel's send lock (an flock), held by a sender only while it takes a sequence
        number; a joiner holds it while it connects. Waiting long, drain this node's connections."""
        try:
            fcntl.flock(self._fd, _LOCK_NOW)
            return
        except BlockingIOError:
            pass
        # the holder only takes a number and lets go: yield to it (it may share this CPU) before sleeping
        self.lock_yields += 1
        for _ in range(_LOCK_YIELDS):
            os.sched_yield()
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                pass
        if not joining:
            self.lock_waits += 1
        while True:
            if not joining and not self.send_only:
                with self._io_lock:
                    self._drain()
                    self._deliver()
                select.select((), (), (), _LOCK_SPIN_S)
            else:
                time.sleep(_LOCK_SPIN_S)
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                pass
            if deadline is not None and time.monotonic() >= deadline:
                if joining:
                    raise ChannelPathError(f"CAN channel {self.path}: no turn to join within the timeout (a node "
                                           "that does not read its frames holds the whole bus, by design)")
                raise can.CanTimeoutError(f"send on CAN channel {self.path} timed out: the bus is back-pressured "
                                          "by a node that does not read")

    def _send_frames(self, frames: bytes, n: int, timeout: Optional[float]) -> None:
        if self._lost:
            raise self._unusable()
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._tx_lock:
            if deadline is not None:
                self._wait_room(deadline)  # a send that may time out does so before it takes a number
            # Under the lock only what orders the bus: the sequence number, its owner, the bus time.
            # The writes come after the unlock, so a receiver they wake never finds the lock taken;
            # a receiver that gets a later number first waits for this one while its owner lives.
            nat = self._native
            taken = None if nat is None else nat.take(self._fd, self._map, self._gen, self._node_id, frames, n)
            if taken is None:  # the Python path: the lock taken (or no C), wait for it here
                try:
                    fcntl.flock(self._fd, _LOCK_NOW)
                except BlockingIOError:
                    self._lock_send(deadline)
            unlocked = False
            try:
                if taken:  # the C numbered and built it, the lock still held
                    seq, record = taken
                else:
                    seq, record = self._number(frames, n)
                if not self.send_only:
                    with self._io_lock:
                        if self.receive_own_messages:
                            self._tie += 1
                            heapq.heappush(self._heap, (seq, self._tie, bytes(record[SEQ.size:])))
                        elif seq == self._expected and not self._heap:
                            self._expected = seq + 1
                        else:
                            self._tie += 1
                            heapq.heappush(self._heap, (seq, self._tie, None))
                if nat is not None:
                    failed = nat.send(self._fd, bytes(record), self._receiver_fds)  # unlocks, then writes
                    unlocked = True
            finally:
                if not unlocked:
                    fcntl.flock(self._fd, fcntl.LOCK_UN)
            if nat is not None:
                if failed:
                    receivers = self._receivers
                    for index, err in failed:
                        peer = receivers[index]
                        if self._conns.get(peer.fd) is not peer:
                            continue  # dropped meanwhile (a drain of an earlier peer's wait)
                        if err == errno.EAGAIN:
                            self._send_blocked(peer, record, deadline)
                        else:
                            with self._io_lock:
                                self._drop(peer)
            else:
                for peer in self._receivers:
                    try:
                        peer.sock.send(record, _DONTWAIT)
                    except BlockingIOError:
                        self._send_blocked(peer, record, deadline)
                    except OSError:
                        with self._io_lock:
                            self._drop(peer)  # it died or left: dropped, the others go on
            if self.receive_own_messages:
                with self._io_lock:
                    self._deliver()  # in its place: after what came before it

    def _number(self, frames: bytes, n: int) -> tuple[int, Any]:
        """Under the send lock: the next sequence number, its owner, the bus time, the record
        (the Python twin of mesh_native.c's take; it first takes a joiner's connection)."""
        mp = self._map
        if _GEN.unpack_from(mp, 16)[0] != self._gen:  # a node joined: take its connection first
            with self._io_lock:
                self._gen = _GEN.unpack_from(mp, 16)[0]
                self._accept()
                for p in [p for p in self._conns.values() if not p.node_id]:
                    self._hello(p)
        seq = SEQ.unpack_from(mp, 8)[0] + 1
        SEQ.pack_into(mp, 8, seq)
        nid = self._node_id
        OWNER.pack_into(mp, OWNERS_AT + 8 * (seq % OWNERS), seq << 16 | nid)
        now = time.time()
        if n == 1:
            return seq, _SEQ_STAMP.pack(seq, now, nid) + frames[STAMP.size:]
        record = bytearray(SEQ.pack(seq))
        record += frames
        for off in range(SEQ.size, SEQ.size + n * FRAME_SIZE, FRAME_SIZE):
            STAMP.pack_into(record, off, now, nid)
        return seq, record

    def _wait_room(self, deadline: float) -> None:
        """Until every receiver's socket has room (a record is far smaller than the room the kernel
        reports writable), draining this node's connections meanwhile; CanTimeoutError at the
        deadline, nothing sent. Once numbered, a frame must reach every receiver: a receiver waits
        for a missing number while its owner lives."""
        poller = select.poll()
        fds = set()
        for peer in self._receivers:
            poller.register(peer.fd, select.POLLOUT)
            fds.add(peer.fd)
        wait_ms = 0
        while True:
            ready = {fd for fd, ev in poller.poll(wait_ms) if ev & (select.POLLOUT | select.POLLERR | select.POLLHUP)}
            if ready >= fds:
                return
            self.send_waits += 1
            if not self.send_only:
                with self._io_lock:
                    self._drain()
                    self._deliver()
            if time.monotonic() >= deadline:
                full = [str(p.info) for p in self._receivers if p.fd not in ready]
                raise can.CanTimeoutError(
                    f"send on CAN channel {self.path} timed out: the bus is back-pressured by a node that does "
                    f"not read ({', '.join(full)}); nothing was sent")
            wait_ms = 1

    def _send_blocked(self, peer: _Peer, record: bytearray, deadline: Optional[float]) -> None:
        """The receiver's socket is full: wait for room (back-pressure), draining this node's own
        connections meanwhile: the receiver may itself be waiting for room in them."""
        self.send_waits += 1
        poller = select.poll()
        poller.register(peer.fd, select.POLLOUT)
        while True:
            if not self.send_only:
                with self._io_lock:
                    self._drain()
                    self._deliver()
            poller.poll(1)
            try:
                peer.sock.send(record, _DONTWAIT)
                return
            except BlockingIOError:
                pass
            except OSError:
                with self._io_lock:
                    self._drop(peer)
                return
            if deadline is not None and time.monotonic() >= deadline:
                # the frame has its number: the receivers that got it deliver it, the others skip it
                # once this node is gone (or get it from a later send of the same record: none here)
                raise can.CanTimeoutError(
                    f"send on CAN channel {self.path} timed out: the bus is back-pressured by "
                    f"{peer.info} that does not read (the frame reached only some nodes)")

    # -- receiving ---------------------------------------------------------
    def _read_one(self, peer: _Peer) -> Optional[int]:
        """One record of ``peer``: queued at once if it is next in the bus's order, else into the
        heap; its sequence number, or None if there was none (io lock held)."""
        if not peer.node_id:
            self._hello(peer)
            return None
        nat = self._native
        if nat is not None:
            got = nat.recv(peer.fd, peer.node_id, -1 if self._heap else self._expected, self._frames_fn, Frame,
                           self.channel, self._node_id, self.peers)
            if got is None:
                return None
            if got is False:
                self._drop(peer)
                return None
            seq, frames = got
            if frames.__class__ is list:  # it was next in order: its frames, built
                self._expected = seq + 1
                self._rx_queue.extend(frames)
            else:
                self._tie += 1
                heapq.heappush(self._heap, (seq, self._tie, frames))
            return seq
        try:
            rec = peer.sock.recv(_BUF, _DONTWAIT)
        except BlockingIOError:
            return None
        except OSError:
            self._drop(peer)
            return None
        n = len(rec)
        if n <= SEQ.size or (n - SEQ.size) % FRAME_SIZE or n >= _BUF:
            if n:
                self._drop(peer)  # not our protocol: refused rather than corrupt the bus
            else:
                self._drop(peer)  # it left, or died
            return None
        origin = peer.origin
        if n == SEQ.size + FRAME_SIZE:
            if rec[16:18] != origin:  # the origin is the connection's, not the sender's word
                rec = rec[:16] + origin + rec[18:]
        elif any(rec[off:off + 2] != origin for off in range(SEQ.size + 8, n, FRAME_SIZE)):
            fixed = bytearray(rec)
            for off in range(SEQ.size + 8, n, FRAME_SIZE):
                fixed[off:off + 2] = origin
            rec = bytes(fixed)
        seq = SEQ.unpack_from(rec)[0]
        frames = memoryview(rec)[SEQ.size:]
        if seq == self._expected and not self._heap:  # the usual case: next in order
            self._expected = seq + 1
            self._rx_queue.extend(self._frames(frames))
            return seq
        self._tie += 1
        heapq.heappush(self._heap, (seq, self._tie, frames))
        return seq

    def _drain(self) -> None:
        """Every record already waiting on every connection, and every pending connection (io lock held)."""
        self._accept()
        for peer in list(self._conns.values()):
            while peer.fd in self._conns and self._read_one(peer) is not None:
                pass

    def _deliver(self) -> None:
        """Move the frames that are next in the bus's order from the heap to the queue (io lock held).

        A gap (the next number missing, a later one here) waits while the number's owner (the
        table's ring) is connected: its frame is on the way. An owner that is gone took its frame
        with it: the number is skipped. A number whose owner the ring no longer holds (wrapped)
        is looked for once on every connection, and skipped if it is not there."""
        heap = self._heap
        drained = False
        while heap:
            seq = heap[0][0]
            if seq <= self._expected:
                self._pop()
                continue
            missing = self._expected
            word = OWNER.unpack_from(self._map, OWNERS_AT + 8 * (missing % OWNERS))[0]
            owner = word & 0xFFFF if word >> 16 == missing else None
            if not drained:
                self._drain()  # it may be here already, or its owner's connection just closed
                drained = True
                continue
            if owner is not None and owner != self._node_id and (
                    owner in self._by_id or any(not p.node_id for p in self._conns.values())):
                break  # on its way: wait for it
            self.skipped += 1
            self._expected = missing + 1
        if self._wake_r >= 0 and self._rx_queue:
            self._flag_queue()

    def _pop(self) -> None:
        seq, _, frames = heapq.heappop(self._heap)
        if seq > self._expected:
            self.skipped += seq - self._expected
        self._expected = max(self._expected, seq + 1)
        if frames is not None:
            self._rx_queue.extend(self._frames(frames))

    def _frames(self, frames: bytes) -> list[Message]:
        if self._can_frames is not None:
            return self._can_frames(frames, Frame, self.channel, self._node_id, self.peers)
        return [self._decode(frames, off) for off in range(0, len(frames), FRAME_SIZE)]

    _decode = UnixSocketBus._decode

    def recv(self, timeout: Optional[float] = None) -> Optional[Message]:
        """BusABC.recv, without its timing and filter layers while no filter is set (as UnixSocketBus)."""
        if self._filters is not None:
            return super().recv(timeout)
        msg, _ = self._recv_internal(timeout)
        if msg is not None and _CAN_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
            _CAN_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
        return msg

    def _pop_queue(self) -> Message:
        msg = self._rx_queue.popleft()
        if self._wake_r >= 0 and not self._rx_queue:
            with self._io_lock:
                self._flag_queue()
        return msg

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[Message], bool]:
        if self._rx_queue:
            if self._wake_r < 0:
                return self._rx_queue.popleft(), False
            return self._pop_queue(), False
        if self._lost:
            raise self._unusable()
        if self.send_only:
            raise can.CanOperationError(f"recv on CAN channel {self.path}: this node was opened send_only")
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        if not self._rx_lock.acquire(timeout=-1 if timeout is None else max(0.0, timeout)):
            return None, False
        try:
            ep = self._ep
            wait = timeout
            while True:
                if self._rx_queue:
                    return self._pop_queue(), False
                if self._lost:
                    raise self._unusable()
                if self._heap:  # a sender's drain or own frame left something to place
                    with self._io_lock:
                        self._deliver()
                    if self._rx_queue:
                        return self._pop_queue(), False
                if wait is not None and wait <= 0:
                    events = ep.poll(0, _MAX_EVENTS)
                elif wait is not None and wait < _RCVTIMEO_MIN_S:
                    # a short wait by select, whose timer is exact (epoll's rounds up to a millisecond)
                    events = ep.poll(0, _MAX_EVENTS) if select.select((ep,), (), (), wait)[0] else []
                else:
                    events = ep.poll(-1 if wait is None else wait, _MAX_EVENTS)
                if events:
                    with self._io_lock:
                        conns = self._conns
                        if self._native is not None:
                            self._read_ready(events)
                        else:
                            for fd, _ev in events:
                                peer = conns.get(fd)
                                if peer is not None:
                                    self._read_one(peer)
                                elif self._listener is not None and fd == self._listener.fileno():
                                    self._accept()
                        if self._heap:
                            self._deliver()
                        elif self._wake_r >= 0 and self._rx_queue:
                            self._flag_queue()
                queue = self._rx_queue
                if queue:
                    if self._wake_r < 0:
                        return queue.popleft(), False
                    return self._pop_queue(), False
                if deadline is not None:
                    wait = deadline - time.monotonic()
                    if wait <= 0:
                        return None, False
        finally:
            self._rx_lock.release()

    def _read_ready(self, events: list[tuple[int, int]]) -> None:
        """The C twin of the loop over ``events`` above: one record of each ready connection read
        and placed in C, the rest (the listener, hellos, a connection gone) here (io lock held)."""
        conns = self._conns
        for fd, got in self._native.read_ready(events, self._origins, -1 if self._heap else self._expected,
                                               self._frames_fn, Frame, self.channel, self._node_id, self.peers):
            if got is None:
                continue
            if got is True:
                peer = conns.get(fd)
                if peer is not None:
                    self._read_one(peer)
                elif self._listener is not None and fd == self._listener.fileno():
                    self._accept()
            elif got is False:
                peer = conns.get(fd)
                if peer is not None:
                    self._drop(peer)
            else:
                seq, frames = got
                if frames.__class__ is list:  # next in order: its frames, built
                    self._expected = seq + 1
                    self._rx_queue.extend(frames)
                else:
                    self._tie += 1
                    heapq.heappush(self._heap, (seq, self._tie, frames))

    def _unusable(self) -> can.CanOperationError:
        return BusClosedError(self._lost)

    # -- leaving -----------------------------------------------------------
    def shutdown(self) -> None:
        """Leave the channel; safe to call again. The last node to leave removes the channel's files."""
        was_open = not self._is_shutdown
        super().shutdown()
        if not was_open or self._closed:
            return
        self._closed = True
        self._lost = f"CAN channel {self.path} is closed: this bus was shut down; open the channel again"
        self._rx_queue.clear()
        try:
            with _DirLock(self.path.parent):
                try:
                    self._lock_send(time.monotonic() + LEAVE_TIMEOUT_S)
                except (can.CanTimeoutError, OSError):
                    pass  # leave anyway: the kernel closes our sockets
                try:
                    for index, nid, _flags, _pid, _name in self._slots():
                        if nid == self._node_id:
                            self._clear_slot(index)
                        else:  # a dead node's entry: removed, so the last to leave can clean up
                            probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                            try:
                                probe.connect(self._sock_path(nid))
                            except (FileNotFoundError, ConnectionRefusedError):
                                self._clear_slot(index)
                                _unlink_socket(self._sock_path(nid))
                            except OSError:
                                pass
                            finally:
                                probe.close()
                    with self._io_lock:
                        self._drain()  # unread input would reset the connection: nothing of theirs is lost
                        self._heap.clear()
                    self._close_sockets()
                    _unlink_socket(self._sock_path(self._node_id))
                    if not self._slots():
                        try:
                            os.unlink(self.path)
                        except OSError:
                            pass
                finally:
                    fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            self._close_sockets()
            self._rx_queue.clear()
            self._close_table()

    def _close_table(self) -> None:
        try:
            self._map.close()
        except (AttributeError, ValueError, BufferError):
            pass
        if self._fd >= 0:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = -1

    def _close_sockets(self) -> None:
        for peer in list(self._conns.values()):
            peer.sock.close()
        self._conns.clear()
        self._by_id.clear()
        self._receivers = ()
        self._receiver_fds = ()
        self._origins = {}
        listener = getattr(self, "_listener", None)
        if listener is not None:
            listener.close()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        try:
            self._ep.close()
        except OSError:
            pass

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        """The mesh channels in the default directory."""
        return channels_by_suffix("ddmr_mesh", SUFFIX)


def main() -> int:
    return ddmr_build.say_native("mesh bus: frame path", native, SOURCE)


if __name__ == "__main__":
    raise SystemExit(main())
