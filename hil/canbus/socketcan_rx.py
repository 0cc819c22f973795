"""SocketCAN receive side: a sized receive buffer and the kernel's count of dropped frames.

A CAN_RAW socket never slows a sender: when its receive queue is full the kernel drops
the frame for that socket and only counts it. With the default buffer (212992 bytes,
about 450 frames: each frame costs an skb, not 16 bytes) a receiver that falls behind
for a moment loses frames, and python-can says nothing. So a ``socketcan:`` bus here

- asks for a 4 MiB receive buffer: ``SO_RCVBUFFORCE`` (root, or CAP_NET_ADMIN, may pass
  the ``net.core.rmem_max`` cap), else ``SO_RCVBUF`` (capped at ``rmem_max``);
- turns on ``SO_RXQ_OVFL``: each received frame then carries the socket's drop counter
  as ancillary data, read here off the same ``recvmsg`` (python-can's own receive asks
  for the timestamp only and fails on a second control message, so this bus reads it
  and hands python-can the rest);
- reads the same counter with ``SO_MEMINFO`` when asked (:func:`rx_dropped`), so drops
  after the last frame received are not missed either.

The count is cumulative for the socket. Nodes record its increase as a ``bus_drop``
event on ``/events`` and a row of ``/bus/drops`` (``hil.runner``,
``hil.controller_process``), and ``logs.metrics`` sums those into ``bus.rx_dropped``. A dropped frame is then what any missing frame is: the drive
counts a counter gap or a timeout and stops on its timeout; the controller sees stale
feedback and disables torque.
"""
from __future__ import annotations

import os
import select
import socket
import struct
from typing import Any

import can
from can.interfaces.socketcan.socketcan import SocketcanBus, capture_message

__all__ = ["DEFAULT_RCVBUF", "DropCountingSocketcanBus", "DropWatch", "rx_dropped", "set_receive_buffer"]

DEFAULT_RCVBUF = 4 << 20  # bytes asked for (the kernel doubles it for its bookkeeping); $DDMR_SOCKETCAN_RCVBUF
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_MEMINFO = 55  # linux/sock_diag.h: u32[SK_MEMINFO_VARS]; [8] is SK_MEMINFO_DROPS
_SK_MEMINFO_DROPS = 8
_U32 = struct.Struct("=I")
_ANCILLARY = socket.CMSG_SPACE(struct.calcsize("@ll")) + socket.CMSG_SPACE(_U32.size)


def set_receive_buffer(sock: socket.socket, size: int) -> int:
    """Ask for a receive buffer of size bytes (forced past rmem_max when allowed); what the kernel gave."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


class _OverflowReader:
    """What python-can's capture_message reads from: the socket's recvmsg, with room for the
    drop counter too; the counter is taken off and the timestamp passed on."""

    def __init__(self, bus: DropCountingSocketcanBus):
        self.bus = bus

    def recvmsg(self, bufsize: int, _ancbufsize: int = 0, flags: int = 0):
        data, ancdata, msg_flags, addr = self.bus.socket.recvmsg(bufsize, _ANCILLARY, flags)
        rest = []
        for level, kind, payload in ancdata:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(payload) >= _U32.size:
                self.bus._saw_counter(_U32.unpack_from(payload)[0])
            else:
                rest.append((level, kind, payload))
        return data, rest, msg_flags, addr


class DropCountingSocketcanBus(SocketcanBus):
    """python-can's SocketCAN bus with a sized receive buffer and the kernel's drop counter.

    ``rx_dropped``: frames the kernel dropped for this socket (its queue was full), as last
    seen; :func:`rx_dropped` refreshes it. ``rcvbuf``: the buffer the kernel gave, bytes.
    """

    def __init__(self, channel: str = "", *, rcvbuf: int | None = DEFAULT_RCVBUF, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.rx_dropped = 0
        self._reader = _OverflowReader(self)
        try:
            self.rcvbuf = (set_receive_buffer(self.socket, rcvbuf) if rcvbuf is not None  # None: the kernel's default
                           else self.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
            self.socket.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        except OSError:
            self.shutdown()
            raise

    def _saw_counter(self, total: int) -> None:
        if total > self.rx_dropped:  # cumulative; a frame queued before a later drop carries the older count
            self.rx_dropped = total

    def refresh_dropped(self) -> int:
        """The drop counter now (SO_MEMINFO), also for drops after the last frame received."""
        try:
            info = self.socket.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * (_SK_MEMINFO_DROPS + 1))
        except OSError:  # a kernel without SO_MEMINFO (before 3.x): the ancillary count alone
            return self.rx_dropped
        if len(info) >= 4 * (_SK_MEMINFO_DROPS + 1):
            self._saw_counter(_U32.unpack_from(info, 4 * _SK_MEMINFO_DROPS)[0])
        return self.rx_dropped

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            ready, _, _ = select.select([self.socket], [], [], timeout)
        except OSError as error:
            raise can.CanOperationError(f"Failed to receive: {error.strerror}", error.errno) from error
        if not ready:
            return None, self._is_filtered
        msg = capture_message(self._reader, self.channel == "")  # type: ignore[arg-type]
        if msg is not None and not msg.channel and self.channel:
            msg.channel = self.channel
        return msg, self._is_filtered


def rx_dropped(bus: Any) -> int | None:
    """Frames the kernel dropped at this bus's receiver so far; None for a bus that cannot tell
    (the project's socket: bus is lossless: its broker holds a sender back instead)."""
    refresh = getattr(bus, "refresh_dropped", None)
    return refresh() if refresh is not None else None


def open_socketcan(options: dict[str, Any]) -> DropCountingSocketcanBus:
    """The bus ``socketcan:CHANNEL`` opens: ``can.Bus`` keyword arguments (interface, channel,
    SocketcanBus options), plus ``rcvbuf``."""
    options = dict(options)
    options.pop("interface", None)
    if "rcvbuf" not in options and os.environ.get("DDMR_SOCKETCAN_RCVBUF"):
        options["rcvbuf"] = int(os.environ["DDMR_SOCKETCAN_RCVBUF"])
    return DropCountingSocketcanBus(options.pop("channel"), **options)



class DropWatch:
    """Turns a bus's drop counter into log records: :meth:`check` returns, when the counter went
    up since the last check, a ``bus_drop`` event for ``/events`` and a ``/bus/drops`` row
    (``node``, ``dropped`` since the last row, ``total``); else None, and always None for a
    bus that cannot count drops."""

    def __init__(self, bus: Any, node: str):
        self.bus, self.node = bus, node
        self.seen = 0
        #: whether the bus counts drops at all (else check is always None: a caller on a step's
        #: path can skip it)
        self.counting = getattr(bus, "refresh_dropped", None) is not None

    def check(self, t: float) -> tuple[dict[str, Any], dict[str, Any]] | None:
        total = rx_dropped(self.bus)
        if total is None or total <= self.seen:
            return None
        new, self.seen = total - self.seen, total
        event = {"t": t, "kind": "bus_drop",
                 "detail": f"{self.node}: the kernel dropped {new} CAN frame(s) at this node's receiver "
                           f"(its queue was full; {total} in all)"}
        return event, {"t": t, "node": self.node, "dropped": new, "total": total}
