"""The broker of one ddmr_socket CAN channel: a standalone, stdlib-only process.

``broker.c`` is the same program in C, which nodes start by default (see
``unix_socket.py``, "Two brokers"); this file stays the reference and the one
place of the wire constants, which ``broker_build.py`` passes to the C compiler.
A change of behaviour here needs the same change there.

Run by the first node that opens a channel (see ``unix_socket.py`` for the
whole design); never imported by the nodes, so that starting it costs a bare
interpreter start and not an import of python-can. Usage::

    python -I -S broker.py /path/to/channel

It binds a SOCK_SEQPACKET listening socket at the channel path, forks (the
parent prints ``ready <pid>`` and exits, so the node that spawned it reaps it
at once and the broker itself is re-parented to init), and then serves:

- a node connects and sends HELLO (magic, version, flags), optionally followed
  by its name (HELLO_NAME); the broker answers WELCOME (magic, version, node
  id, broker pid) and from then on forwards it every frame. The broker reads
  the node's pid from the kernel (SO_PEERCRED), so a node cannot lie about it;
- who sent what: a node that asks (HELLO_PEERS) gets a PEER record (node id,
  pid, name) for every node present right after its WELCOME, and one for every
  node that joins later, before any frame of that node. Every frame carries
  its sender's node id, so receivers know the true sender of each frame;
- a name can be claimed (HELLO_CLAIM): while a node holding a claim on a name
  is on the channel, another node claiming the same name is refused (WELCOME
  with node id 0 and the holder's pid) and dropped. The sim side claims "sim",
  so a second plant on one channel is refused at start;
- a record from a node is one or more fixed-size frames (``FRAME`` below); the
  broker stamps each with the bus time and the sender's node id and sends the
  same bytes to every other node (and to the sender last, if it asked for its
  own frames). The order in which the broker reads records is the bus's one
  total order: every node receives the frames in that order;
- back-pressure instead of loss: a send to a node whose socket buffer is full
  is parked, and the broker stops reading any node until every parked record
  has gone out, so a slow receiver slows every sender and nothing is dropped;
- it exits as soon as its last node has left, under the directory's flock, so a
  node that is joining at that moment either was already queued on the
  listening socket (and is served) or finds no socket file and starts a new
  broker.
"""
from __future__ import annotations

import errno
import fcntl
import os
import select
import signal
import socket
import stat
import struct
import sys
import time

# One frame on the wire, fixed size so a record is k * FRAME.size bytes.
# timestamp (bus time, set by the broker), origin (sender's node id, set by the
# broker), flags, length (data length; DLC for remote frames), arbitration id,
# 64 data bytes (zero padded).
FRAME = struct.Struct("<dHBBI64s")
STAMP = struct.Struct("<dH")  # the broker's overwrite of the first two fields
FRAME_SIZE = FRAME.size  # 80
MAX_FRAMES_PER_RECORD = 64
MAX_RECORD = FRAME_SIZE * MAX_FRAMES_PER_RECORD

MAGIC = b"DDMRCAN1"
VERSION = 1
HELLO = struct.Struct("<8sHB")  # magic, version, flags
WELCOME = struct.Struct("<8sHHI")  # magic, version, node id, broker pid
HELLO_ECHO_OWN = 0x01
HELLO_SEND_ONLY = 0x02  # the node never reads: forward nothing to it, so it cannot hold the bus
HELLO_PEERS = 0x04  # send this node a PEER record for each node on the channel (who sends what)
HELLO_CLAIM = 0x08  # the name is exclusive: refuse this node if a node holding the claim is present
HELLO_NAME = struct.Struct("<32s")  # optional tail of HELLO: the node's name, UTF-8, NUL padded
# PEER_MAGIC, node id, pid (the kernel's, SO_PEERCRED), name. 46 bytes: never a whole number
# of frames, so a receiver tells it from a frame record by its size.
PEER = struct.Struct("<8sHI32s")
PEER_MAGIC = b"DDMRPEER"

# Socket buffers: bigger buffers mean fewer congestion stalls; the kernel caps
# the request at net.core.wmem_max.
SOCKET_BUFFER = 1 << 20

# Not wire format, but behaviour both brokers share (broker.c takes these too):
LISTEN_BACKLOG = 128  # connections the kernel queues while the broker is busy
EXIT_RETRY_SECONDS = 0.02  # with no node left and a joiner holding the lock: look again this soon


class _Node:
    __slots__ = ("sock", "fd", "node_id", "echo", "send_only", "joined", "can_write", "pending", "pid", "name",
                 "claim", "peers")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.node_id = 0
        self.echo = False
        self.send_only = False
        self.joined = False  # HELLO received, WELCOME sent
        self.can_write = True  # False once a send failed with EPIPE: keep reading until EOF
        self.pending: bytes | None = None  # a record that did not fit in its socket buffer
        self.pid = 0  # from SO_PEERCRED at accept
        self.name = b""  # HELLO_NAME, NUL padded to its 32 bytes
        self.claim = False
        self.peers = False


class Broker:
    def __init__(self, path: str, listener: socket.socket, dir_fd: int) -> None:
        self.path = path
        self.listener = listener
        self.dir_fd = dir_fd
        self.ino = os.stat(path).st_ino
        self.nodes: dict[int, _Node] = {}
        self.receivers: list[_Node] = []  # joined nodes we can write to, in join order
        self.next_id = 1
        self.ep_in = select.epoll()
        self.ep_out = select.epoll()
        self.ep_in.register(listener.fileno(), select.EPOLLIN)
        self.buf = bytearray(MAX_RECORD)
        self.view = memoryview(self.buf)
        self.congested: list[_Node] = []

    # -- membership ------------------------------------------------------
    def _accept_all(self) -> int:
        accepted = 0
        while True:
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return accepted
            except OSError as e:  # e.g. EMFILE: leave it queued and retry later
                if e.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    return accepted
                raise
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
            except OSError:
                pass
            node = _Node(sock)
            try:
                node.pid = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, 12))[0]
            except OSError:
                node.pid = 0
            self.nodes[node.fd] = node
            self.ep_in.register(node.fd, select.EPOLLIN)
            accepted += 1

    def _new_id(self) -> int:
        used = {n.node_id for n in self.nodes.values()}
        while self.next_id in used or self.next_id == 0:
            self.next_id = (self.next_id + 1) & 0xFFFF
        nid = self.next_id
        self.next_id = (self.next_id + 1) & 0xFFFF
        return nid

    def _hello(self, node: _Node, n: int) -> None:
        if n not in (HELLO.size, HELLO.size + HELLO_NAME.size):
            self._drop(node)
            return
        magic, version, flags = HELLO.unpack_from(self.buf)
        if magic != MAGIC or version != VERSION:
            self._drop(node)
            return
        if n > HELLO.size:
            node.name = HELLO_NAME.unpack_from(self.buf, HELLO.size)[0]
        node.claim = bool(flags & HELLO_CLAIM)
        if node.claim:
            holder = next((o for o in self.nodes.values() if o.joined and o.claim and o.name == node.name), None)
            if holder is not None:  # refused: node id 0, and who holds the name
                try:
                    node.sock.send(WELCOME.pack(MAGIC, VERSION, 0, holder.pid), socket.MSG_NOSIGNAL)
                except OSError:
                    pass
                self._drop(node)
                return
        node.node_id = self._new_id()
        node.send_only = bool(flags & HELLO_SEND_ONLY)
        node.echo = bool(flags & HELLO_ECHO_OWN) and not node.send_only
        node.peers = bool(flags & HELLO_PEERS) and not node.send_only
        try:
            node.sock.send(WELCOME.pack(MAGIC, VERSION, node.node_id, os.getpid()), socket.MSG_NOSIGNAL)
            if node.peers:  # who is here already (itself included)
                for other in self.nodes.values():
                    if other.joined or other is node:
                        node.sock.send(PEER.pack(PEER_MAGIC, other.node_id, other.pid, other.name),
                                       socket.MSG_NOSIGNAL)
        except OSError:
            self._drop(node)
            return
        node.joined = True
        self._rebuild()
        self._announce(node)

    def _announce(self, node: _Node) -> None:
        """Tell the nodes that asked who has joined, before any frame of it (parked if need be)."""
        record = PEER.pack(PEER_MAGIC, node.node_id, node.pid, node.name)
        lost = False
        for other in self.receivers:
            if other is node or not other.peers:
                continue
            try:
                other.sock.send(record, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL)
            except BlockingIOError:
                other.pending = record
                self.congested.append(other)
            except OSError:
                other.can_write = False
                other.pending = None
                lost = True
        if lost:
            self._rebuild()
        for c in self.congested:
            self.ep_out.register(c.fd, select.EPOLLOUT)

    def _rebuild(self) -> None:
        self.receivers = [n for n in self.nodes.values() if n.joined and n.can_write and not n.send_only]

    def _drop(self, node: _Node) -> None:
        if self.nodes.pop(node.fd, None) is None:
            return
        for ep in (self.ep_in, self.ep_out):
            try:
                ep.unregister(node.fd)
            except (OSError, ValueError):
                pass
        node.sock.close()
        node.pending = None
        self._rebuild()

    def _cannot_write(self, node: _Node) -> None:
        """The node closed its end: forward nothing more, but still read what it sent."""
        node.can_write = False
        node.pending = None
        self._rebuild()

    # -- the hot path ----------------------------------------------------
    def _read(self, node: _Node) -> None:
        try:
            n = node.sock.recv_into(self.buf, MAX_RECORD)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(node)
            return
        if n == 0:  # EOF: the node left (or died)
            self._drop(node)
            return
        if not node.joined:
            self._hello(node, n)
            return
        if n % FRAME_SIZE:
            self._drop(node)  # not our protocol: refuse rather than corrupt the bus
            return
        if n == FRAME_SIZE:
            STAMP.pack_into(self.buf, 0, time.time(), node.node_id)
        else:
            now = time.time()
            for off in range(0, n, FRAME_SIZE):
                STAMP.pack_into(self.buf, off, now, node.node_id)
        record = self.view[:n]
        flags = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
        lost = False
        for other in self.receivers:
            if other is node:
                continue
            try:
                other.sock.send(record, flags)
            except BlockingIOError:
                other.pending = bytes(record)
                self.congested.append(other)
            except OSError:
                other.can_write = False
                other.pending = None
                lost = True
        if node.echo and node.can_write:  # the sender last: its echo means "on the bus for all"
            try:
                node.sock.send(record, flags)
            except BlockingIOError:
                node.pending = bytes(record)
                self.congested.append(node)
            except OSError:
                node.can_write = False
                lost = True
        if lost:
            self._rebuild()
        if self.congested:
            for c in self.congested:
                self.ep_out.register(c.fd, select.EPOLLOUT)

    def _flush_congested(self) -> None:
        """Wait until every parked record has been sent; read nobody meanwhile (back-pressure)."""
        while self.congested:
            for fd, _ev in self.ep_out.poll():
                node = self.nodes.get(fd)
                if node is None or node.pending is None:
                    continue
                try:
                    node.sock.send(node.pending, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL)
                except BlockingIOError:
                    continue
                except OSError:
                    self._cannot_write(node)
                node.pending = None
                self.ep_out.unregister(fd)
            self.congested = [c for c in self.congested if c.pending is not None and c.fd in self.nodes]

    # -- leaving ---------------------------------------------------------
    def _try_exit(self) -> bool:
        """Exit if no node is connected or queued; False if someone holds the lock (joining)."""
        try:
            fcntl.flock(self.dir_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        try:
            if self._accept_all():
                return False
            self._remove_socket_file()
            self.listener.close()
            return True
        finally:
            fcntl.flock(self.dir_fd, fcntl.LOCK_UN)

    def _remove_socket_file(self) -> None:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return
        if st.st_ino == self.ino and stat.S_ISSOCK(st.st_mode):
            os.unlink(self.path)

    def serve(self) -> None:
        while True:
            if not self.nodes:
                if self._try_exit():
                    return
                events = self.ep_in.poll(EXIT_RETRY_SECONDS)  # a joiner holds the lock: look again soon
            else:
                events = self.ep_in.poll()
            lfd = self.listener.fileno()
            for fd, ev in events:
                if fd == lfd:
                    self._accept_all()
                    continue
                node = self.nodes.get(fd)
                if node is None:
                    continue
                if ev & select.EPOLLIN:
                    self._read(node)
                    if self.congested:
                        self._flush_congested()
                elif ev & (select.EPOLLHUP | select.EPOLLERR):
                    self._drop(node)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: broker.py CHANNEL_PATH", file=sys.stderr)
        return 2
    path = argv[1]
    dir_fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY | os.O_DIRECTORY)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        listener.bind(path)
    except OSError as e:
        print(f"cannot bind the CAN channel socket {path}: {e}", file=sys.stderr)
        return 1
    listener.listen(LISTEN_BACKLOG)
    listener.setblocking(False)
    pid = os.fork()
    if pid:  # the launcher: report and leave, so the spawning node reaps us at once
        sys.stdout.write(f"ready {pid}\n")
        sys.stdout.flush()
        os._exit(0)
    os.setsid()
    devnull = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(devnull, fd)
    os.chdir("/")
    broker = Broker(path, listener, dir_fd)

    def _terminate(_signum, _frame):
        broker._remove_socket_file()
        os._exit(0)

    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    broker.serve()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
