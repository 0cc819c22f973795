"""``ddmr_shm``: a CAN bus with no broker on the frame path: one shared-memory ring per channel.

    bus = can.Bus(interface="ddmr_shm", channel="can0")     # in the default directory
    bus = open_bus("shm:can0")                                # the same, by bus spec
    python -m hil.canbus.shm                                  # build its C ring now; say where

Why. The default ``socket:`` bus sends every frame through a broker process: node ->
broker -> node is two wake-ups a hop where a raw socket has one, and on a VM a wake-up
across vCPUs costs tens of microseconds. Here the sender writes the frame into memory
every node has mapped and wakes the receivers that sleep, itself: one wake-up a hop.

Design (the C side, ``shm_native.c``, holds the details). A channel ``NAME`` is the file
``NAME.shm`` in the same 0700 per-user directory as the socket bus
(:func:`hil.canbus.unix_socket.default_socket_dir`) and one FIFO per node beside it
(``NAME.shm.<slot>``). The file holds a ring of 4096 frames (the socket bus's 80-byte
frame layout), a process-shared robust mutex and a slot per node (up to 256): its read
index, its name, and whether it sleeps. Writers take the mutex, so the ring's order is
the bus's one total order: every node reads every frame in that order (each sender's in
the order sent), stamped with one bus time (``time.time()`` at the write). Lossless: a
writer waits while the slowest live reader is a whole ring behind, draining its own
frames into memory meanwhile, so two senders cannot deadlock (as on the socket bus). A
node's FIFO is flock'ed for its life: a writer that waits for a reader it finds unlocked
drops that reader (it died), and a writer that dies holding the mutex leaves it to the
next (robust mutex). ``fileno()`` is the node's FIFO, readable while frames may be
unread (it may also be readable with none: ``recv(0)`` then returns None).
Membership (joining, the last node's clean-up of the files) is serialised by the
directory's flock, as on the socket bus; the frame path takes no lock but the mutex.

Needs the C module (built by :mod:`ddmr_build` into the per-user cache on first use): the
ring's mutex and atomics have no pure-Python equivalent. Without a C compiler, or with
``DDMR_HIL_NATIVE=off``, opening a channel raises :class:`ShmUnavailableError` (a
UserError naming the reason and the ``socket:`` bus, which needs none).

Differences from ``socket:``: ``Frame.sender`` comes from the slot table (the pid is the
one the node wrote, not the kernel's SO_PEERCRED); no ``send_only`` back-pressure concern
(a send-only node has no read index); a node that does not read holds the bus after 4096
frames instead of after its socket buffer.
"""
from __future__ import annotations

import collections
import glob
import logging
import os
import stat
import threading
import time
import weakref
from pathlib import Path
from typing import Any, Optional

import can
from can import CanProtocol, Message

import ddmr_build
from hil.canbus import broker as _wire
from hil.canbus.unix_socket import (
    BrokerLostError,
    ChannelBusyError,
    ChannelPathError,
    Frame,
    NodeInfo,
    UnixSocketBus,
    _DirLock,
    _ensure_private_dir,
    _FAST_MESSAGE,
    channel_path,
    channels_by_suffix,
    open_channel_file,
)
from ddmr_errors import UserError

__all__ = ["ShmBus", "ShmUnavailableError", "ShmNodeLostError", "shm_file", "native"]

SOURCE = Path(__file__).resolve().with_name("shm_native.c")
MODULE = "hil.canbus._shm_native"
SUFFIX = ".shm"
FRAME_SIZE = _wire.FRAME_SIZE
_BLOCKED_WAIT_S = 0.0005  # a writer that found the ring full looks again this soon
_REAP_EVERY_S = 0.05  # and this often checks whether the reader holding it is dead
_CAN_LOG = logging.getLogger("can.bus")


class ShmUnavailableError(UserError, can.CanInitializationError):
    """The shm bus cannot run here: its C module cannot be built or is switched off."""


class ShmNodeLostError(BrokerLostError):
    """This node was dropped from its shm channel (its slot reclaimed): open the channel again.
    A BrokerLostError, so that what handles a lost socket bus (the runner's "bus_lost") handles it."""


def native():
    """The compiled ring (hil.canbus._shm_native), built on first use; ShmUnavailableError if it cannot be."""
    mode = ddmr_build.native_mode()
    if mode == "off":
        raise ShmUnavailableError(
            f"the shm: CAN bus needs its C module and {ddmr_build.NATIVE_ENV}=off forbids compiled code; "
            "use the socket: bus (e.g. socket:ddmr0) or unset " + ddmr_build.NATIVE_ENV,
            key="$" + ddmr_build.NATIVE_ENV, value="off")
    try:
        mod = ddmr_build.native_module(MODULE, [SOURCE], build=True)
    except ddmr_build.CompilerNotFoundError as e:
        raise ShmUnavailableError(f"the shm: CAN bus needs a C compiler to build its ring ({e}); "
                                  "use the socket: bus (e.g. socket:ddmr0), which needs none") from None
    if mod is None:
        raise ShmUnavailableError("the shm: CAN bus needs a C compiler to build its ring (none found: install gcc "
                                  "or set $CC); use the socket: bus (e.g. socket:ddmr0), which needs none")
    return mod


def shm_file(channel: Any) -> Path:
    """The ring file of a channel: ``<channel path>.shm`` (a bare name in the default directory)."""
    path = channel_path(channel)
    return path.with_name(path.name + SUFFIX)


def _open_ring(mod, path: Path, channel: str):
    """The channel's ring, the file created if there is none (under the directory lock)."""
    def init(fd: int) -> None:
        _sweep_stale(mod, path.parent)  # a new channel: the directory's dead ones go (its temp file is skipped)
        mod.init(fd)

    try:
        fd = open_channel_file(path, init)
    except OSError as e:
        raise ChannelPathError(f"cannot open the ring {path} of shm CAN channel {channel!r}: {e.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ChannelPathError(f"shm CAN channel path {path} exists and is not a regular file; "
                                   "remove it or pick another channel")
        try:
            return mod.Ring(str(path), fd)
        except mod.RingError as e:
            raise ChannelPathError(f"{path} (shm CAN channel {channel!r}) {e}; remove it if no node uses it") from None
    finally:
        os.close(fd)  # the mapping stays


def _sweep_stale(mod, directory: Path) -> None:
    """Remove the channels of ``directory`` whose every node died (killed runs leave their ring,
    300 KiB, often in RAM: $XDG_RUNTIME_DIR is a tmpfs). Run when a channel is created, under the
    directory lock, so no node joins one meanwhile."""
    for name in os.listdir(directory):
        if not name.endswith(SUFFIX) or name.startswith("."):
            continue
        path = directory / name
        try:
            fd = os.open(path, os.O_RDWR | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK)
        except OSError:
            continue
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                continue
            ring = mod.Ring(str(path), fd)
        except (OSError, mod.RingError):  # not one of ours: not ours to remove
            continue
        finally:
            os.close(fd)
        if not ring.nodes():
            _remove_files(path)


def _remove_files(path: Path) -> None:
    """The ring and its FIFOs, when the last node left."""
    for p in [str(path), *glob.glob(glob.escape(str(path)) + ".[0-9]*")]:
        try:
            os.unlink(p)
        except OSError:
            pass


class ShmBus(can.BusABC):
    """One node on a ``shm:`` CAN channel (classic CAN and CAN FD); the same keywords as
    :class:`hil.canbus.unix_socket.UnixSocketBus` (``senders`` aside: the sender is always known).

    :param channel: a bare name in the default directory, or a path whose directory has mode 0700.
    :param can_filters: python-can filters (applied in this node).
    :param receive_own_messages: also receive this node's own frames (``is_rx=False``), in their
        place in the bus's total order.
    :param fd: accept CAN FD frames on send (default True).
    :param send_only: this node only sends: it has no read index, so it never holds the ring.
    :param node_name: the name other nodes see (``Frame.sender.name``, at most 32 bytes of UTF-8).
    :param claim: the name is exclusive on the channel (:class:`ChannelBusyError` if taken).
    Other keyword arguments python-can's tools pass (bitrate, ...) are accepted and ignored.
    """

    def __init__(self, channel: Any, can_filters: Optional[can.typechecking.CanFilters] = None,
                 receive_own_messages: bool = False, fd: bool = True, send_only: bool = False,
                 node_name: str = "", claim: bool = False, senders: Optional[bool] = None,
                 connect_timeout: float = 10.0, **kwargs: object) -> None:
        if send_only and receive_own_messages:
            raise ValueError("send_only and receive_own_messages exclude each other: a send-only node receives nothing")
        path = shm_file(channel)
        _ensure_private_dir(path.parent, str(channel))
        mod = native()
        self.path = path
        self.channel = str(channel)
        self.channel_info = f"ddmr_shm {path}"
        self.receive_own_messages = bool(receive_own_messages)
        self.send_only = bool(send_only)
        self.node_name = str(node_name)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd_allowed = bool(fd)
        self._rx_queue: collections.deque[Message] = collections.deque()
        self._rx_lock = threading.Lock()
        self._lost: Optional[str] = None
        self.peers: dict[int, NodeInfo] = {}
        self._ring_error = mod.RingError
        self._reader_flag = mod.F_READER
        flags = (0 if send_only else mod.F_READER) | (mod.F_ECHO if receive_own_messages else 0) | (
            mod.F_CLAIM if claim else 0)
        with _DirLock(path.parent):
            self._ring = _open_ring(mod, path, self.channel)
            joined = self._ring.join(flags, self.node_name.encode()[:32])
        if joined[0] == "busy":
            self._ring = None
            raise ChannelBusyError(f"CAN channel {path} already has a {self.node_name!r} node (pid {joined[1]}): "
                                   "one per channel; use another channel")
        self.slot, self._node_id, self._fifo = joined
        self._fast = _FAST_MESSAGE  # frames built in C (the slots _decode sets), else by _decode
        me = weakref.ref(self)  # not the bound method: the ring would keep this bus alive (no GC of cycles in C)
        self._ring.configure(Frame, self.channel, self.peers, lambda: (bus := me()) and bus._refresh_peers())
        self._refresh_peers()
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    @property
    def node_id(self) -> int:
        """This node's id on the channel (unique among the nodes present; the frames' origin)."""
        return self._node_id

    def fileno(self) -> int:
        return self._fifo

    def unread(self) -> dict[NodeInfo, int]:
        """Each live reader on the channel (this node too) and how many frames of the ring it has not
        read yet (its own frames count until it reads past them): who holds the bus, and when a
        passive listener has seen everything."""
        seq = self._ring.write_seq
        return {NodeInfo(nid, pid, name.decode(errors="replace")): seq - read_seq
                for nid, pid, name, flags, read_seq in self._ring.nodes() if flags & self._reader_flag}

    def _refresh_peers(self) -> None:
        self.peers.update({nid: NodeInfo(nid, pid, name.decode(errors="replace"))
                           for nid, pid, name, _flags, _read_seq in self._ring.nodes()})

    # -- sending ---------------------------------------------------------
    _encode = UnixSocketBus._encode  # the same frame layout and checks

    def send(self, msg: Message, timeout: Optional[float] = None) -> None:
        """Put ``msg`` on the bus; blocks while a live reader is a ring behind (``timeout`` s at most)."""
        self._send_record(self._encode(msg), timeout)

    def send_many(self, msgs: list[Message], timeout: Optional[float] = None) -> None:
        """Several frames back to back, in order, with nothing of another node's in between."""
        if not msgs:
            return
        if len(msgs) > _wire.MAX_FRAMES_PER_RECORD:
            raise can.CanOperationError(f"send_many takes at most {_wire.MAX_FRAMES_PER_RECORD} frames, "
                                        f"got {len(msgs)}")
        self._send_record(b"".join(self._encode(m) for m in msgs), timeout)

    def _send_record(self, record: bytes, timeout: Optional[float]) -> None:
        # no lock of ours: ring.send runs whole under the GIL (the channel's mutex orders processes)
        try:
            if not self._ring.send(record):
                return
        except self._ring_error as e:
            raise self._lost_error(e) from None
        self._send_blocked(record, timeout)

    def _send_blocked(self, record: bytes, timeout: Optional[float]) -> None:
        """The ring is full: a reader is a ring behind. Drain our own input meanwhile (it may be us,
        or a node that waits for us to read), drop readers that died, look again."""
        deadline = None if timeout is None else time.monotonic() + timeout
        next_reap = time.monotonic()
        while True:
            if not self.send_only and self._rx_lock.acquire(blocking=False):
                try:
                    self._drain_into_queue()
                finally:
                    self._rx_lock.release()
            now = time.monotonic()
            try:
                if now >= next_reap:
                    self._ring.reap()
                    next_reap = now + _REAP_EVERY_S
                if not self._ring.send(record):
                    return
            except self._ring_error as e:
                raise self._lost_error(e) from None
            if deadline is not None and time.monotonic() >= deadline:
                raise can.CanTimeoutError(
                    f"send on CAN channel {self.path} timed out after {timeout} s: the bus is back-pressured "
                    "by a node that does not read")
            time.sleep(_BLOCKED_WAIT_S)

    def _drain_into_queue(self) -> None:
        while True:
            msgs = self._take(0.0)
            if not msgs:
                return
            self._rx_queue.extend(msgs)

    # -- receiving -------------------------------------------------------
    _decode = UnixSocketBus._decode

    def _lost_error(self, e: Exception) -> can.CanOperationError:
        if self._is_shutdown:  # shut down (perhaps by another thread, waking this one's wait)
            return can.CanOperationError(f"CAN channel {self.path} is closed: this bus was shut down; "
                                         "open the channel again")
        self._lost = f"CAN channel {self.path}: {e}; open the channel again"
        return ShmNodeLostError(self._lost)

    def _take(self, timeout: Optional[float]) -> list[Message]:
        """The next 0..64 frames (0: timed out), taken from the ring."""
        try:
            if self._fast:
                return self._ring.recv_msgs(timeout)
            record = self._ring.recv(timeout)
        except self._ring_error as e:
            raise self._lost_error(e) from None
        if any(int.from_bytes(record[off:off + 2], "little") not in self.peers
               for off in range(8, len(record), FRAME_SIZE)):
            self._refresh_peers()
        return [self._decode(record, off) for off in range(0, len(record), FRAME_SIZE)]

    def recv(self, timeout: Optional[float] = None) -> Optional[Message]:
        """BusABC.recv, without its timing and filter layers while no filter is set (as UnixSocketBus)."""
        if self._filters is not None:
            return super().recv(timeout)
        msg, _ = self._recv_internal(timeout)
        if msg is not None and _CAN_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
            _CAN_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
        return msg

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[Message], bool]:
        queue = self._rx_queue
        if queue:
            return queue.popleft(), False
        if self.send_only:
            raise can.CanOperationError(f"recv on CAN channel {self.path}: this node was opened send_only")
        lock = self._rx_lock
        if not lock.acquire(blocking=False):  # another thread reads, or a blocked sender drains
            if not lock.acquire(timeout=-1 if timeout is None else max(0.0, timeout)):
                return None, False
            if queue:
                lock.release()
                return queue.popleft(), False
            timeout = 0.0 if timeout is not None else None  # the wait is spent; look once (or wait on)
        try:
            msgs = self._take(timeout)
        finally:
            lock.release()
        if not msgs:
            return None, False
        if len(msgs) > 1:
            queue.extend(msgs[1:])
        return msgs[0], False

    # -- leaving ---------------------------------------------------------
    def shutdown(self) -> None:
        """Leave the channel; safe to call again. The last node to leave removes the channel's files."""
        was_open = not self._is_shutdown
        super().shutdown()
        if not was_open:
            return
        self._lost = f"CAN channel {self.path} is closed: this bus was shut down; open the channel again"
        self._rx_queue.clear()
        ring = self._ring  # kept: a call after shutdown gets RingError "not joined", then "closed"
        try:
            with _DirLock(self.path.parent):
                ring.leave()
                if not ring.nodes():
                    _remove_files(self.path)
        except OSError:
            ring.leave()

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        """The shm channels in the default directory."""
        return channels_by_suffix("ddmr_shm", SUFFIX)


def main() -> int:
    try:
        mod = native()
    except ShmUnavailableError as e:
        print(f"shm bus: {e}")
        return 1
    print(f"shm bus: ring {mod.__file__}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
