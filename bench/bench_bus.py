"""CAN bus round trips: the default ddmr_socket bus against a raw Unix-domain socket and python-can-remote.

Each figure is a ping-pong between two processes: this one sends a frame with
8 data bytes and waits for the echo process to send it back. The raw baseline
is the same exchange of 8 bytes over a SOCK_SEQPACKET socketpair, with no
python-can objects and no broker in between; the default bus pays for two
broker hops and a can.Message on each side. The default bus runs the broker
DDMR_CANBUS_BROKER picks (the C broker when it builds; the figure's "what" says
which); ``bus.socket_python_broker_rtt`` is the same bus with the Python broker
forced, measured in the same run. ``bus.{c,python}_broker_raw_rtt`` send bare
80-byte records through each broker (no python-can on either side): the
broker's own share. ``bus.broker_cpu.*`` is each broker's CPU time per record.
``bus.shm_rtt`` (and ``_1cpu``) is the ``shm:`` bus (hil.canbus.shm): no broker, the
sender writes into a shared ring and wakes the receiver's FIFO: one wake-up a hop, as the
raw socket, so its ratio to ``bus.raw_unix_rtt`` is python-can's and the ring's cost.
``bus.mesh_rtt`` (and ``_1cpu``) is the ``mesh:`` bus (hil.canbus.mesh): no broker either, the
sender writes to the receiver's own socket under the channel's flock: one wake-up a hop, with
the kernel's pid of each sender; its per-frame send and receive in C (mesh_native.c) where it
builds. ``bus.mesh_python_rtt`` (and ``_1cpu``) is the same bus on its Python twin
(DDMR_HIL_NATIVE=off in both of its processes), measured in the same run.

Placement matters more than code here: on this kind of VM a wakeup across vCPUs
costs tens of microseconds, and where the scheduler puts a path's three
processes (two nodes and the broker) varies from path to path and run to run.
The ``*_1cpu`` figures therefore repeat the raw baseline and both buses with all
their processes pinned to one CPU, where a wakeup is a plain context switch:
those ratios compare the brokers; the unpinned ones are what a user gets.
"""
from __future__ import annotations

import contextlib
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench._common import proc_usage
from hil.canbus.broker_build import find_compiler
from hil.canbus.remote_hub import remote_hub

ROOT = Path(__file__).resolve().parent.parent
ROUNDS = 20
BLOCK = {"raw": 500, "relay": 500, "socket": 500, "socket_python": 500, "remote": 150,
         "broker_c_raw": 500, "broker_python_raw": 500, "raw_1cpu": 500, "socket_1cpu": 500, "socket_python_1cpu": 500,
         "shm": 500, "shm_1cpu": 500, "mesh": 500, "mesh_1cpu": 500, "mesh_python": 500,
         "mesh_python_1cpu": 500}  # round trips per path per round
WARMUP = 200
PAYLOAD = bytes(range(8))
STOP_ID = 0x7FF


def _figures(prefix: str, what: str, samples_ns: list[int], baseline: str | None) -> list[dict]:
    us = sorted(s / 1000.0 for s in samples_ns)
    p99 = us[min(len(us) - 1, int(0.99 * len(us)))]
    figs = [
        {"name": f"{prefix}.mean", "value": statistics.fmean(us), "unit": "us",
         "what": f"{what}: mean round trip over {len(us)} frames"},
        {"name": f"{prefix}.p50", "value": us[len(us) // 2], "unit": "us",
         "what": f"{what}: median round trip over {len(us)} frames"},
        {"name": f"{prefix}.p99", "value": p99, "unit": "us",
         "what": f"{what}: 99th percentile round trip over {len(us)} frames"},
    ]
    if baseline:
        for fig in figs:
            fig["baseline"] = f"{baseline}.{fig['name'].rsplit('.', 1)[1]}"
    return figs


# -- echo processes -------------------------------------------------------
def _echo_raw(fd: int) -> None:
    sock = socket.socket(fileno=fd)
    while True:
        data = sock.recv(256)
        if not data or data == b"stop":
            return
        sock.send(data)


def _echo_bus(spec: str) -> None:
    from hil.canbus.spec import open_bus

    bus = open_bus(spec)
    try:
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        while True:
            msg = bus.recv(timeout=30)
            if msg is None or msg.arbitration_id == STOP_ID:
                return
            bus.send(msg)
    finally:
        bus.shutdown()


def _spawn(code: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, **kw)


# -- the paths measured: each a context manager yielding ping() -> round trip in ns ----
@contextlib.contextmanager
def raw_path():
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    proc = _spawn(f"from bench.bench_bus import _echo_raw; _echo_raw({theirs.fileno()})", pass_fds=(theirs.fileno(),))
    theirs.close()

    def ping() -> int:
        t0 = time.perf_counter_ns()
        mine.send(PAYLOAD)
        mine.recv(256)
        return time.perf_counter_ns() - t0

    ping.pids = [proc.pid]
    try:
        yield ping
    finally:
        mine.close()  # the echo process reads EOF and exits
        proc.wait(timeout=30)


def _relay(fd_a: int, fd_b: int) -> None:
    """The least a broker hop in Python can do: epoll, recv_into, send to the other side."""
    import select

    socks = {fd: socket.socket(fileno=fd) for fd in (fd_a, fd_b)}
    other = {fd_a: socks[fd_b], fd_b: socks[fd_a]}
    ep = select.epoll()
    for fd in socks:
        ep.register(fd, select.EPOLLIN)
    buf = bytearray(5120)
    view = memoryview(buf)
    while True:
        for fd, _ev in ep.poll():
            n = socks[fd].recv_into(buf)
            if n == 0:
                return
            other[fd].send(view[:n])


@contextlib.contextmanager
def relay_path():
    """Raw ping-pong through a minimal Python relay process: the floor of any pure-Python broker."""
    a, relay_a = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    relay_b, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    relay = _spawn(f"from bench.bench_bus import _relay; _relay({relay_a.fileno()}, {relay_b.fileno()})",
                   pass_fds=(relay_a.fileno(), relay_b.fileno()))
    echo = _spawn(f"from bench.bench_bus import _echo_raw; _echo_raw({b.fileno()})", pass_fds=(b.fileno(),))
    for s in (relay_a, relay_b, b):
        s.close()

    def ping() -> int:
        t0 = time.perf_counter_ns()
        a.send(PAYLOAD)
        a.recv(256)
        return time.perf_counter_ns() - t0

    ping.pids = [relay.pid, echo.pid]
    try:
        yield ping
    finally:
        a.close()  # the relay reads EOF and exits, closing the echo's socket
        relay.wait(timeout=30)
        echo.wait(timeout=30)


@contextlib.contextmanager
def _native_env(native: str | None):
    """$DDMR_HIL_NATIVE set to ``native`` (None: as it is) while a node opens its bus."""
    before = os.environ.get("DDMR_HIL_NATIVE")
    if native is not None:
        os.environ["DDMR_HIL_NATIVE"] = native
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("DDMR_HIL_NATIVE", None)
        else:
            os.environ["DDMR_HIL_NATIVE"] = before


@contextlib.contextmanager
def _broker_env(broker: str | None):
    """$DDMR_CANBUS_BROKER set to ``broker`` (None: as it is) while a node starts a channel's broker."""
    from hil.canbus.broker_build import BROKER_ENV

    before = os.environ.get(BROKER_ENV)
    if broker is not None:
        os.environ[BROKER_ENV] = broker
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(BROKER_ENV, None)
        else:
            os.environ[BROKER_ENV] = before


@contextlib.contextmanager
def bus_path(spec: str, broker: str | None = None, kinds: dict[str, str] | None = None, native: str | None = None):
    """Ping-pong over ``spec``; for a socket bus, ``broker`` forces its broker, ``kinds[spec]`` gets which ran;
    ``native`` sets $DDMR_HIL_NATIVE for both of its nodes (None: as it is)."""
    import can

    from hil.canbus.spec import open_bus

    with _broker_env(broker), _native_env(native):
        bus = open_bus(spec)  # first, so that the echo process joins an existing bus
    kind = getattr(bus, "broker_kind", None)
    if broker is not None and kind != broker:
        bus.shutdown()
        raise RuntimeError(f"asked for the {broker} broker on {spec}, got {kind}")
    if kinds is not None:
        kinds[spec] = kind
    with _native_env(native):
        proc = _spawn(f"from bench.bench_bus import _echo_bus; _echo_bus({spec!r})", stdout=subprocess.PIPE)
    msg = can.Message(arbitration_id=0x100, data=PAYLOAD, is_extended_id=False)

    def ping() -> int:
        t0 = time.perf_counter_ns()
        bus.send(msg)
        if bus.recv(timeout=10) is None:
            raise RuntimeError(f"no echo on {spec}")
        return time.perf_counter_ns() - t0

    ping.broker_pid = getattr(bus, "broker_pid", None)
    ping.pids = [proc.pid] + ([ping.broker_pid] if ping.broker_pid else [])
    try:
        if proc.stdout.readline().strip() != b"ready":
            raise RuntimeError(f"echo process on {spec} did not start")
        yield ping
        bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        bus.shutdown()


def _join_raw(path: str) -> socket.socket:
    """A node of a ddmr_socket channel in bare bytes: HELLO, WELCOME, then 80-byte frame records."""
    from hil.canbus import broker as wire

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sock.connect(path)
    sock.send(wire.HELLO.pack(wire.MAGIC, wire.VERSION, 0))
    if len(sock.recv(wire.MAX_RECORD)) != wire.WELCOME.size:
        raise RuntimeError(f"no WELCOME from the broker of {path}")
    return sock


def _echo_raw_node(path: str) -> None:
    sock = _join_raw(path)
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    while True:
        record = sock.recv(8192)
        if not record or record[12:16] == STOP_ID.to_bytes(4, "little"):  # FRAME's arbitration id
            return
        sock.send(record)


@contextlib.contextmanager
def broker_raw_path(directory: str, kind: str):
    """Bare 80-byte frame records through a ``kind`` broker ("c" or "python"), no python-can on either side:
    what the broker itself adds to a round trip."""
    import fcntl

    from hil.canbus import broker as wire
    from hil.canbus.broker_build import resolve_broker

    path = f"{directory}/raw-{kind}"
    lock = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    fcntl.flock(lock, fcntl.LOCK_EX)  # as a node does: the broker must not leave before the first node joins
    try:
        out = subprocess.run([*resolve_broker(kind).argv, path], capture_output=True, text=True, timeout=30)
        if not out.stdout.startswith("ready"):
            raise RuntimeError(f"the {kind} broker did not start: {out.stderr.strip()}")
        sock = _join_raw(path)
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        os.close(lock)
    proc = _spawn(f"from bench.bench_bus import _echo_raw_node; _echo_raw_node({path!r})", stdout=subprocess.PIPE)
    record = wire.FRAME.pack(0.0, 0, 0, len(PAYLOAD), 0x100, PAYLOAD.ljust(64, b"\0"))

    def ping() -> int:
        t0 = time.perf_counter_ns()
        sock.send(record)
        sock.recv(8192)
        return time.perf_counter_ns() - t0

    ping.broker_pid = int(out.stdout.split()[1])
    ping.pids = [proc.pid, ping.broker_pid]
    try:
        if proc.stdout.readline().strip() != b"ready":
            raise RuntimeError(f"echo process on {path} did not start")
        yield ping
        sock.send(wire.FRAME.pack(0.0, 0, 0, 0, STOP_ID, bytes(64)))
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()  # the broker's last node: it exits


def _cpu_seconds(pid: int | None) -> float | None:
    """CPU time of a process so far, in ns resolution (/proc/<pid>/schedstat: time on a CPU), else None.
    Finer than the 10 ms ticks of /proc/<pid>/stat, which a few seconds of a fast broker barely fill."""
    if not pid:
        return None
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[0]) / 1e9
    except (OSError, ValueError, IndexError):
        usage = proc_usage(pid)
        return usage["user"] + usage["system"] if usage else None


@contextlib.contextmanager
def _on_cpu(cpu: int | None):
    """This process on one CPU while the block runs (None: as it is)."""
    if cpu is None:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def measure(rounds: int = ROUNDS) -> tuple[dict[str, list[int]], str | None, dict[str, float]]:
    """Round trips of every path, in interleaved blocks, so that each sees the same machine load;
    which broker the default bus ran; and each broker's CPU seconds over the measured blocks.

    The ``*_1cpu`` paths run all their processes on one CPU: on a VM, a wakeup across vCPUs
    can cost tens of microseconds, so where the scheduler happens to place the three
    processes of a broker path decides its round trip more than the broker does."""
    samples: dict[str, list[int]] = {k: [] for k in BLOCK}
    kinds: dict[str, str] = {}
    cpu: dict[str, float] = {}
    one_cpu = min(os.sched_getaffinity(0))
    with contextlib.ExitStack() as stack:
        d = stack.enter_context(tempfile.TemporaryDirectory(prefix="ddmr-bench-"))
        os.chmod(d, 0o700)
        remote_spec = stack.enter_context(remote_hub())
        pings = {
            "raw": stack.enter_context(raw_path()),
            "relay": stack.enter_context(relay_path()),
            "socket": stack.enter_context(bus_path(f"socket:{d}/bench", kinds=kinds)),
            "socket_python": stack.enter_context(bus_path(f"socket:{d}/bench-py", broker="python")),
            "remote": stack.enter_context(bus_path(remote_spec)),
        }
        if find_compiler() is not None:
            pings["shm"] = stack.enter_context(bus_path(f"shm:{d}/bench-shm"))
        pings["mesh"] = stack.enter_context(bus_path(f"mesh:{d}/bench-mesh"))
        pings["mesh_python"] = stack.enter_context(bus_path(f"mesh:{d}/bench-mesh-py", native="off"))
        if find_compiler() is not None:
            pings["broker_c_raw"] = stack.enter_context(broker_raw_path(d, "c"))
        pings["broker_python_raw"] = stack.enter_context(broker_raw_path(d, "python"))
        pinned = {
            "raw_1cpu": stack.enter_context(raw_path()),
            "socket_1cpu": stack.enter_context(bus_path(f"socket:{d}/bench-1")),
            "socket_python_1cpu": stack.enter_context(bus_path(f"socket:{d}/bench-py-1", broker="python")),
        }
        if find_compiler() is not None:
            pinned["shm_1cpu"] = stack.enter_context(bus_path(f"shm:{d}/bench-shm-1"))
        pinned["mesh_1cpu"] = stack.enter_context(bus_path(f"mesh:{d}/bench-mesh-1"))
        pinned["mesh_python_1cpu"] = stack.enter_context(bus_path(f"mesh:{d}/bench-mesh-py-1", native="off"))
        for name, ping in pinned.items():
            for pid in ping.pids:
                os.sched_setaffinity(pid, {one_cpu})
        pings.update(pinned)
        for name, ping in pings.items():
            with _on_cpu(one_cpu if name in pinned else None):
                for _ in range(WARMUP):
                    ping()
        cpu_before = {name: _cpu_seconds(getattr(ping, "broker_pid", None)) for name, ping in pings.items()}
        for _ in range(rounds):
            for name, ping in pings.items():
                with _on_cpu(one_cpu if name in pinned else None):
                    samples[name].extend(ping() for _ in range(BLOCK[name]))
        for name, ping in pings.items():
            after = _cpu_seconds(getattr(ping, "broker_pid", None))
            if after is not None and cpu_before[name] is not None:
                cpu[name] = after - cpu_before[name]
    return samples, kinds.get(f"socket:{d}/bench"), cpu


def _broker_cpu_figure(path: str, kind: str, cpu: dict[str, float], samples: dict[str, list[int]],
                       baseline: str | None = "python") -> list[dict]:
    """Broker CPU per record (two records per round trip), from /proc: what it takes from the other processes."""
    if path not in cpu:
        return []
    records = 2 * len(samples[path])
    return [{"name": f"bus.broker_cpu.{kind}", "value": cpu[path] / records * 1e6, "unit": "us/record",
             "what": f"CPU time (/proc/<pid>/schedstat) of the broker per record forwarded, "
                     f"over {records} records of the {path} round trips",
             **({"baseline": f"bus.broker_cpu.{baseline}"} if not kind.startswith("python") else {})}]


def run() -> list[dict]:
    s, default_broker, cpu = measure()
    from hil.canbus import mesh

    mesh_path = "C (mesh_native.c)" if mesh.native() is not None else "Python"
    return (
        _figures("bus.raw_unix_rtt", "raw SOCK_SEQPACKET socketpair, 8 bytes, two processes", s["raw"], None)
        + _figures("bus.python_relay_rtt", "raw 8 bytes through a minimal Python epoll relay process (the "
                   "floor of a pure-Python broker), three processes", s["relay"], "bus.raw_unix_rtt")
        + _figures("bus.socket_rtt", f"default bus (ddmr_socket via its broker: the {default_broker} one), "
                   "8-byte frame, two processes", s["socket"], "bus.raw_unix_rtt")
        + _figures("bus.socket_python_broker_rtt", "ddmr_socket with the Python broker forced "
                   "(DDMR_CANBUS_BROKER=python), 8-byte frame, two processes", s["socket_python"], "bus.raw_unix_rtt")
        + (_figures("bus.c_broker_raw_rtt", "bare 80-byte frame records (no python-can) through the C broker, "
                    "two processes and the broker", s["broker_c_raw"], "bus.raw_unix_rtt") if s["broker_c_raw"] else [])
        + _figures("bus.python_broker_raw_rtt", "bare 80-byte frame records (no python-can) through the Python "
                   "broker, two processes and the broker", s["broker_python_raw"], "bus.raw_unix_rtt")
        + (_broker_cpu_figure("socket", "c", cpu, s) if default_broker == "c" else [])
        + _broker_cpu_figure("socket_python", "python", cpu, s)
        + _figures("bus.raw_unix_rtt_1cpu", "raw SOCK_SEQPACKET socketpair, 8 bytes, two processes on one CPU",
                   s["raw_1cpu"], None)
        + _figures("bus.socket_rtt_1cpu", f"default bus (the {default_broker} broker), 8-byte frame, the two "
                   "processes and the broker on one CPU", s["socket_1cpu"], "bus.raw_unix_rtt_1cpu")
        + _figures("bus.socket_python_broker_rtt_1cpu", "ddmr_socket with the Python broker, 8-byte frame, the "
                   "two processes and the broker on one CPU", s["socket_python_1cpu"], "bus.raw_unix_rtt_1cpu")
        + (_broker_cpu_figure("socket_1cpu", "c_1cpu", cpu, s, "python_1cpu") if default_broker == "c" else [])
        + _broker_cpu_figure("socket_python_1cpu", "python_1cpu", cpu, s)
        + (_figures("bus.shm_rtt", "shm: bus (ddmr_shm: shared-memory ring, no broker; the sender wakes the "
                    "receiver through its FIFO), 8-byte frame, two processes", s["shm"], "bus.raw_unix_rtt")
           if s["shm"] else [])
        + (_figures("bus.shm_rtt_1cpu", "shm: bus, 8-byte frame, the two processes on one CPU", s["shm_1cpu"],
                    "bus.raw_unix_rtt_1cpu") if s["shm_1cpu"] else [])
        + _figures("bus.mesh_rtt", f"mesh: bus (ddmr_mesh: a Unix socket between each two nodes, no broker, the "
                   f"kernel's senders; frame path {mesh_path}), 8-byte frame, two processes", s["mesh"],
                   "bus.raw_unix_rtt")
        + _figures("bus.mesh_rtt_1cpu", f"mesh: bus (frame path {mesh_path}), 8-byte frame, the two processes on "
                   "one CPU", s["mesh_1cpu"], "bus.raw_unix_rtt_1cpu")
        + _figures("bus.mesh_python_rtt", "mesh: bus on its Python frame path (DDMR_HIL_NATIVE=off), 8-byte frame, "
                   "two processes", s["mesh_python"], "bus.raw_unix_rtt")
        + _figures("bus.mesh_python_rtt_1cpu", "mesh: bus on its Python frame path, 8-byte frame, the two processes "
                   "on one CPU", s["mesh_python_1cpu"], "bus.raw_unix_rtt_1cpu")
        + _figures("bus.remote_rtt", "python-can-remote (websocket hub, virtual bus), 8-byte frame, two processes",
                   s["remote"], "bus.raw_unix_rtt")
    )


if __name__ == "__main__":
    for fig in run():
        print(f"{fig['name']:26s} {fig['value']:9.1f} {fig['unit']}  {fig['what']}")
