"""The C broker: its cached build, the choice of broker, and the wire protocol spoken exactly as broker.py's.

The bus semantics (fan-out, total order, echo, filters, FD, back-pressure, lifetime,
BrokerLostError) run on both brokers in test_canbus_socket.py (its ``broker_kind``
fixture). Here: the build (cached, rebuilt on change, concurrent, refused without the
constants from broker.py), $DDMR_CANBUS_BROKER, and the protocol edge cases, checked
byte for byte with raw sockets against both brokers.
"""
from __future__ import annotations

import fcntl
import logging
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.canbus import broker as wire  # noqa: E402
from hil.canbus import broker_build  # noqa: E402
from hil.canbus.broker_build import (  # noqa: E402
    BROKER_ENV,
    BROKER_SOURCE,
    BrokerBuildError,
    build_broker,
    find_compiler,
    resolve_broker,
)
from hil.canbus.unix_socket import BrokerChoiceError, UnixSocketBus  # noqa: E402

needs_cc = pytest.mark.skipif(find_compiler() is None, reason="no C compiler (cc/gcc/$CC): the C broker cannot be built")


@pytest.fixture
def chan_dir():
    d = Path(tempfile.mkdtemp(prefix="ddmrc-", dir="/tmp"))  # short: sun_path holds 107 bytes
    os.chmod(d, 0o700)
    yield d
    for p in d.iterdir():
        if p.is_socket():  # a test that failed half-way: stop its broker
            pids = [pid for pid in _brokers_of(p)]
            for pid in pids:
                os.kill(pid, signal.SIGKILL)
    shutil.rmtree(d, ignore_errors=True)


def _brokers_of(path: Path) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                cmd = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if os.fsencode(path) in cmd:
                found.append(int(entry))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _wait(cond, what: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


# -- building -----------------------------------------------------------------
def _counting_cc(tmp_path: Path) -> tuple[str, Path]:
    """A real compiler behind a wrapper that counts its runs (a line per run in the log)."""
    log = tmp_path / "cc.log"
    wrapper = tmp_path / "counting-cc"
    # a "--version" query (the build key's compiler identity) is not a compile
    wrapper.write_text(f'#!/bin/sh\n[ "$1" = --version ] || echo run >> "{log}"\n'
                       f'exec {shutil.which("gcc") or shutil.which("cc")} "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper), log


def _runs(log: Path) -> int:
    return len(log.read_text().splitlines()) if log.exists() else 0


@needs_cc
def test_build_is_cached_and_a_changed_source_rebuilds(tmp_path, monkeypatch, caplog):
    cc, log = _counting_cc(tmp_path)
    monkeypatch.setenv("CC", cc)
    cache = tmp_path / "cache"
    with caplog.at_level(logging.WARNING, logger="hil.canbus"):
        exe = build_broker(cache_root=cache)
    assert not caplog.records, "broker.c compiles with warnings: " + "; ".join(r.getMessage() for r in caplog.records)
    assert exe.parent.parent == cache / "canbus-broker" and exe.name == broker_build.BROKER_EXE_NAME
    assert os.access(exe, os.X_OK) and _runs(log) == 1
    first = os.stat(exe)
    assert build_broker(cache_root=cache) == exe  # the second call: no compiler run, the same file
    again = os.stat(exe)
    assert _runs(log) == 1 and (again.st_ino, again.st_mtime_ns) == (first.st_ino, first.st_mtime_ns)

    changed = tmp_path / "broker.c"
    changed.write_bytes(BROKER_SOURCE.read_bytes() + b"\n/* a change */\n")
    rebuilt = build_broker(changed, cache_root=cache)
    assert rebuilt != exe and os.access(rebuilt, os.X_OK) and _runs(log) == 2
    assert build_broker(cache_root=cache) == exe and _runs(log) == 2  # the first build is still cached
    assert not [p for p in cache.rglob("*.tmp")]  # no builder's temporary file left


@needs_cc
def test_concurrent_builds_end_with_one_complete_executable(tmp_path):
    cache = tmp_path / "cache"
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from pathlib import Path; "
            "from hil.canbus.broker_build import build_broker; print(build_broker(cache_root=Path(sys.argv[2])))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(ROOT), str(cache)], stdout=subprocess.PIPE, text=True)
             for _ in range(3)]
    paths = {p.communicate(timeout=120)[0].strip() for p in procs}
    assert all(p.returncode == 0 for p in procs)
    assert len(paths) == 1
    exe = paths.pop()
    usage = subprocess.run([exe], capture_output=True, text=True, timeout=10)  # it runs: a complete binary
    assert usage.returncode == 2 and "usage" in usage.stderr
    assert [p.name for p in Path(exe).parent.iterdir() if p.name != ".last-used"] == [broker_build.BROKER_EXE_NAME]


@needs_cc
def test_broker_c_does_not_compile_without_the_constants_of_broker_py(tmp_path):
    cc = find_compiler()
    out = subprocess.run([*cc, "-fsyntax-only", str(BROKER_SOURCE)], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "broker_build.py" in out.stderr
    defines = broker_build.wire_defines()  # ... and with them, from broker.py:
    assert f"-DWIRE_FRAME_SIZE={wire.FRAME.size}" in defines and f"-DWIRE_VERSION={wire.VERSION}" in defines
    assert "-DWIRE_MAGIC_BYTES=" + ",".join(f"0x{b:02x}" for b in wire.MAGIC) in defines


def test_a_changed_wire_layout_in_broker_py_stops_the_build(monkeypatch):
    monkeypatch.setattr(wire, "FRAME", struct.Struct("<dHBBI8s"))
    with pytest.raises(BrokerBuildError, match=r"FRAME layout is '<dHBBI8s'.*update broker.c"):
        broker_build.wire_defines()


def test_the_cache_root_is_the_fmu_builds(monkeypatch, tmp_path):
    from plant_fmu.build import default_cache_root as fmu_cache_root

    monkeypatch.delenv("DDMR_HIL_CACHE", raising=False)
    assert broker_build.default_cache_root() == fmu_cache_root()
    monkeypatch.setenv("DDMR_HIL_CACHE", str(tmp_path / "c"))
    assert broker_build.default_cache_root() == fmu_cache_root() == tmp_path / "c"


def test_no_compiler_gives_none(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    assert find_compiler() is None
    assert build_broker(cache_root=tmp_path) is None


# -- choosing the broker ------------------------------------------------------------
def _exe_of(pid: int) -> str:
    return os.path.realpath(f"/proc/{pid}/exe")


@needs_cc
@pytest.mark.parametrize("setting", ["c", "auto", None])
def test_c_broker_runs_by_default_and_when_asked(chan_dir, monkeypatch, setting):
    if setting is None:
        monkeypatch.delenv(BROKER_ENV, raising=False)
    else:
        monkeypatch.setenv(BROKER_ENV, setting)
    with UnixSocketBus(str(chan_dir / "c")) as a, UnixSocketBus(str(chan_dir / "c")) as b:
        assert _exe_of(a.broker_pid) == os.path.realpath(build_broker())
        assert a.broker_kind == b.broker_kind == "c"
        a.send(can.Message(arbitration_id=0x12, data=b"c", is_extended_id=False))
        assert bytes(b.recv(5).data) == b"c"


def test_python_broker_forced(chan_dir, monkeypatch):
    monkeypatch.setenv(BROKER_ENV, "python")
    with UnixSocketBus(str(chan_dir / "c")) as a, UnixSocketBus(str(chan_dir / "c")) as b:
        assert _exe_of(a.broker_pid) == os.path.realpath(sys.executable)
        cmdline = Path(f"/proc/{a.broker_pid}/cmdline").read_bytes().split(b"\0")
        assert os.fsencode(ROOT / "hil" / "canbus" / "broker.py") in cmdline
        assert a.broker_kind == "python"
        a.send(can.Message(arbitration_id=0x12, data=b"py", is_extended_id=False))
        assert bytes(b.recv(5).data) == b"py"


def test_a_bad_choice_names_the_variable_and_value(chan_dir, monkeypatch):
    monkeypatch.setenv(BROKER_ENV, "rust")
    with pytest.raises(BrokerChoiceError, match=r"DDMR_CANBUS_BROKER='rust' is not one of auto, c, python"):
        UnixSocketBus(str(chan_dir / "c"))
    assert not list(chan_dir.iterdir())


def test_c_without_a_compiler_is_an_error_and_auto_falls_back(chan_dir, monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv(BROKER_ENV, "c")
    with pytest.raises(BrokerChoiceError, match="DDMR_CANBUS_BROKER=c but there is no C compiler") as err:
        UnixSocketBus(str(chan_dir / "c"))
    assert isinstance(err.value, can.CanInitializationError)
    monkeypatch.setenv(BROKER_ENV, "auto")
    with UnixSocketBus(str(chan_dir / "c")) as a:
        assert a.broker_kind == "python"


def test_a_failing_build_falls_back_with_a_warning_under_auto(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("DDMR_HIL_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", shutil.which("false"))  # a "compiler" that always fails
    with caplog.at_level(logging.WARNING, logger="hil.canbus"):
        chosen = resolve_broker("auto")
    assert chosen.kind == "python" and "cannot be built" in caplog.text
    with pytest.raises(ValueError, match="DDMR_CANBUS_BROKER=c but the C broker cannot be built"):
        resolve_broker("c")


# -- the wire protocol, byte for byte, on both brokers ---------------------------------
def _argv(kind: str) -> list[str]:
    if kind == "c" and find_compiler() is None:
        pytest.skip("no C compiler: the C broker cannot be built")
    return resolve_broker(kind).argv


@pytest.fixture(params=["c", "python"])
def kind(request):
    return request.param


class _DirLock:
    """The socket directory's flock, as a joining node takes it around spawning and connecting."""

    def __init__(self, directory: Path) -> None:
        self.fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)

    def __enter__(self):
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)


def _spawn(kind: str, path: Path) -> int:
    out = subprocess.run([*_argv(kind), str(path)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    word, pid = out.stdout.split()
    assert word == "ready"
    return int(pid)


def _start(kind: str, path: Path, flags: int = 0) -> tuple[int, socket.socket, int]:
    """A broker and its first node (a broker with no node exits at once, as it should)."""
    with _DirLock(path.parent):
        pid = _spawn(kind, path)
        sock, node_id, welcome_pid = _join(path, flags)
    assert welcome_pid == pid  # WELCOME carries the pid the launcher reported
    return pid, sock, node_id


def _join(path: Path, flags: int = 0) -> tuple[socket.socket, int, int]:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    s.settimeout(5)
    s.connect(str(path))
    s.send(wire.HELLO.pack(wire.MAGIC, wire.VERSION, flags))
    magic, version, node_id, pid = wire.WELCOME.unpack(s.recv(wire.MAX_RECORD))
    assert (magic, version) == (wire.MAGIC, wire.VERSION)
    return s, node_id, pid


def _frame(arb: int, data: bytes, ts: float = -1.0, origin: int = 0xBEEF) -> bytes:
    return wire.FRAME.pack(ts, origin, 0, len(data), arb, data.ljust(64, b"\0"))


def test_welcome_ids_stamps_and_echo(chan_dir, kind):
    path = chan_dir / "w"
    pid, a, id_a = _start(kind, path)
    b, id_b, pid_b = _join(path, wire.HELLO_ECHO_OWN)
    assert (id_a, id_b) == (1, 2) and pid_b == pid
    t0 = time.time()
    b.send(_frame(0x321, b"abc"))  # the node's own timestamp and origin are overwritten
    got_a, echo_b = a.recv(wire.MAX_RECORD), b.recv(wire.MAX_RECORD)
    t1 = time.time()
    assert got_a == echo_b  # the same bytes to everyone, the echo included
    ts, origin, flags, length, arb, data = wire.FRAME.unpack(got_a)
    assert t0 <= ts <= t1 and origin == id_b  # bus time is time.time(), as both brokers stamp it
    assert (flags, length, arb, data[:3]) == (0, 3, 0x321, b"abc")
    a.send(_frame(0x1, b"x"))
    assert wire.FRAME.unpack(b.recv(wire.MAX_RECORD))[1] == id_a
    a.settimeout(0.1)
    with pytest.raises(TimeoutError):
        a.recv(wire.MAX_RECORD)  # no echo for a node that did not ask
    a.close()
    c, id_c, _ = _join(path)
    assert id_c == 3  # ids are not reused at once
    b.close()
    c.close()
    _wait(lambda: not path.exists() and not _alive(pid), "the broker gone with its last node")


def test_a_record_is_stamped_as_one_and_capped_at_max_frames(chan_dir, kind):
    path = chan_dir / "r"
    _, a, id_a = _start(kind, path)
    b, _, _ = _join(path)
    record = b"".join(_frame(0x100 + i, bytes([i])) for i in range(wire.MAX_FRAMES_PER_RECORD + 1))
    a.send(record)  # one frame more than a record holds: the kernel truncates what the broker reads
    got = b.recv(2 * wire.MAX_RECORD)
    assert len(got) == wire.MAX_RECORD
    frames = [wire.FRAME.unpack_from(got, off) for off in range(0, len(got), wire.FRAME_SIZE)]
    assert [f[4] for f in frames] == [0x100 + i for i in range(wire.MAX_FRAMES_PER_RECORD)]
    assert len({f[0] for f in frames}) == 1 and {f[1] for f in frames} == {id_a}  # one bus time, one origin
    a.close()
    b.close()


@pytest.mark.parametrize("bad", ["magic", "version", "short_hello", "torn_record"])
def test_a_node_off_the_protocol_is_dropped_and_the_bus_goes_on(chan_dir, kind, bad):
    path = chan_dir / "p"
    _, good, _ = _start(kind, path)
    other, _, _ = _join(path)
    rogue = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    rogue.settimeout(5)
    rogue.connect(str(path))
    if bad == "torn_record":
        rogue.send(wire.HELLO.pack(wire.MAGIC, wire.VERSION, 0))
        rogue.recv(wire.MAX_RECORD)
        rogue.send(_frame(0x5, b"t")[:79])  # not whole frames
    else:
        hello = {"magic": wire.HELLO.pack(b"NOTDDMR1", wire.VERSION, 0),
                 "version": wire.HELLO.pack(wire.MAGIC, wire.VERSION + 1, 0),
                 "short_hello": wire.HELLO.pack(wire.MAGIC, wire.VERSION, 0)[:-1]}[bad]
        rogue.send(hello)
    assert rogue.recv(wire.MAX_RECORD) == b""  # closed by the broker, nothing forwarded
    good.send(_frame(0x7, b"ok"))
    assert wire.FRAME.unpack(other.recv(wire.MAX_RECORD))[4] == 0x7
    other.settimeout(0.1)
    with pytest.raises(TimeoutError):
        other.recv(wire.MAX_RECORD)  # nothing of the rogue's
    for s in (rogue, good, other):
        s.close()


def test_the_broker_cannot_exit_while_a_joiner_holds_the_directory_lock(chan_dir, kind):
    path = chan_dir / "l"
    pid, a, _ = _start(kind, path)
    with _DirLock(chan_dir):  # as a joining node holds it around its connect
        a.close()  # the last node left: the broker would exit, but must wait for the lock
        time.sleep(0.15)
        assert path.exists() and _alive(pid)
        b, _, pid_b = _join(path)  # the joiner is served by the broker that was about to leave
        assert pid_b == pid
    time.sleep(0.05)
    assert _alive(pid)  # it has a node again: it stays
    b.close()
    _wait(lambda: not path.exists() and not _alive(pid), "the broker gone with its last node")


def _catches_sigterm(pid: int) -> bool:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) & (1 << (signal.SIGTERM - 1)))
    return False


def test_sigterm_removes_its_own_socket_file_only(chan_dir, kind):
    path = chan_dir / "t"
    with _DirLock(chan_dir):  # no node yet: only the lock keeps it from leaving on its own
        pid = _spawn(kind, path)
        # broker.py installs its handler a moment after "ready" (broker.c before it)
        _wait(lambda: _catches_sigterm(pid), "the SIGTERM handler in place")
        os.kill(pid, signal.SIGTERM)
        _wait(lambda: not _alive(pid), "the broker ended by SIGTERM")
        assert not path.exists()
    pid, a, _ = _start(kind, path)
    path.unlink()
    path.write_text("someone else's")  # the path now belongs to someone else: never removed
    os.kill(pid, signal.SIGINT)  # ignored, as SIGHUP
    os.kill(pid, signal.SIGHUP)
    time.sleep(0.05)
    assert _alive(pid)
    os.kill(pid, signal.SIGTERM)
    _wait(lambda: not _alive(pid), "the broker ended by SIGTERM")
    assert path.read_text() == "someone else's"
    a.settimeout(5)
    assert a.recv(wire.MAX_RECORD) == b""
    a.close()


def test_start_errors_are_reported_before_ready(chan_dir, kind):
    argv = _argv(kind)
    usage = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    assert usage.returncode == 2 and "usage" in usage.stderr
    taken = chan_dir / "taken"
    taken.write_text("x")
    out = subprocess.run([*argv, str(taken)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 1 and out.stdout == ""
    assert f"cannot bind the CAN channel socket {taken}: [Errno 98]" in out.stderr
    long_path = chan_dir / ("x" * 120)
    out = subprocess.run([*argv, str(long_path)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 1 and "AF_UNIX path too long" in out.stderr
