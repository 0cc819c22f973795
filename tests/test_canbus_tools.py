"""python-can's own tools attach to the ddmr_socket bus: can.logger records it, can.player replays onto it."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.canbus.unix_socket import UnixSocketBus  # noqa: E402

FRAMES = [
    can.Message(arbitration_id=0x123, data=bytes([1, 2, 3]), is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDE01, data=bytes(range(8)), is_extended_id=True),
    can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x222, is_remote_frame=True, dlc=4, is_extended_id=False),
    can.Message(arbitration_id=0x18FF0102, data=bytes(range(64)), is_extended_id=True, is_fd=True,
                bitrate_switch=True),
    can.Message(arbitration_id=0x333, data=bytes(range(12)), is_extended_id=False, is_fd=True),
] + [can.Message(arbitration_id=0x400 + i, data=i.to_bytes(2, "little"), is_extended_id=False) for i in range(200)]
SENTINEL = can.Message(arbitration_id=0x7AA, data=b"end", is_extended_id=False)


def _same(a: can.Message, b: can.Message) -> bool:
    return a.equals(b, timestamp_delta=None, check_channel=False, check_direction=False)


def _recv_queue_bytes(pid: int) -> int | None:
    """Bytes waiting in the receive queues of the Unix sockets of process ``pid`` (from ss)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = subprocess.run(["ss", "-xnH"], capture_output=True, text=True, check=True).stdout
    total, found = 0, False
    for line in out.splitlines():
        tok = line.split()
        if len(tok) >= 6 and tok[5] in inodes:
            total += int(tok[2])
            found = True
    return total if found else None


@pytest.fixture
def chan_dir():
    d = Path(tempfile.mkdtemp(prefix="ddmrt-", dir="/tmp"))
    os.chmod(d, 0o700)
    yield d
    deadline = time.monotonic() + 10
    while list(d.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.02)
    left = list(d.iterdir())
    shutil.rmtree(d, ignore_errors=True)
    assert not left, f"left behind: {left}"


@pytest.mark.skipif(shutil.which("ss") is None, reason="needs ss (iproute2) to see when the logger has read all")
def test_can_logger_records_and_can_player_replays(chan_dir, tmp_path):
    chan = str(chan_dir / "tools")
    asc = tmp_path / "bus.asc"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with UnixSocketBus(chan, receive_own_messages=True) as tx:
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "ddmr_socket", "-c", chan, "-f", str(asc)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
        try:
            line = logger.stdout.readline()
            assert line.startswith("Connected to UnixSocketBus"), line + logger.stderr.read()
            for m in FRAMES + [SENTINEL]:
                tx.send(m)
            # The broker echoes to the sender last, so once the sentinel's echo is here the logger's copy
            # is in its socket; once that socket is empty the logger has read the sentinel, hence it has
            # written every frame before it. No sleep decides anything here.
            echoes = [tx.recv(10) for _ in range(len(FRAMES) + 1)]
            assert _same(echoes[-1], SENTINEL)
            deadline = time.monotonic() + 30
            while _recv_queue_bytes(logger.pid):
                assert time.monotonic() < deadline, "the logger did not read its frames"
                time.sleep(0.02)
        finally:
            logger.send_signal(signal.SIGINT)
            logger.wait(timeout=30)
    logged = list(can.ASCReader(str(asc)))
    assert len(logged) >= len(FRAMES)
    for got, sent in zip(logged, FRAMES):
        assert _same(got, sent), f"{got} != {sent}"

    with UnixSocketBus(chan) as rx:
        player = subprocess.run(
            [sys.executable, "-m", "can.player", "-i", "ddmr_socket", "-c", chan, "--ignore-timestamps", str(asc)],
            capture_output=True, text=True, env=env, timeout=120)
        assert player.returncode == 0, player.stderr
        replayed = list(iter(lambda: rx.recv(2.0), None))
    assert len(replayed) == len(logged)
    for got, sent in zip(replayed, logged):
        assert _same(got, sent), f"{got} != {sent}"
        assert got.is_rx


def test_can_viewer_shows_frames_of_the_bus(chan_dir):
    import pty
    import select

    chan = str(chan_dir / "view")
    with UnixSocketBus(chan) as tx:
        pid, fd = pty.fork()
        if pid == 0:  # the child: can.viewer on a terminal of its own
            os.environ["TERM"] = "xterm"
            os.execv(sys.executable, [sys.executable, "-m", "can.viewer", "-i", "ddmr_socket", "-c", chan])
        screen = b""
        try:
            deadline = time.monotonic() + 30
            while b"DE AD BE EF" not in screen and time.monotonic() < deadline:
                tx.send(can.Message(arbitration_id=0x5A5, data=b"\xde\xad\xbe\xef", is_extended_id=False))
                if select.select([fd], [], [], 0.1)[0]:
                    try:
                        screen += os.read(fd, 1 << 16)
                    except OSError:
                        break
        finally:
            os.kill(pid, signal.SIGINT)
            _, status = os.waitpid(pid, 0)
            os.close(fd)
    assert b"5A5" in screen and b"DE AD BE EF" in screen


def test_can_logger_opens_a_digit_only_channel(chan_dir, monkeypatch):
    """python-can turns ``-c 7`` into the int 7: ddmr_socket takes it as the channel named "7"."""
    monkeypatch.setenv("DDMR_CANBUS_DIR", str(chan_dir))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with UnixSocketBus("7", receive_own_messages=True) as tx:
        assert tx.path == chan_dir / "7"
        logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "ddmr_socket", "-c", "7"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
        try:
            line = logger.stdout.readline()
            assert line.startswith("Connected to UnixSocketBus"), line + logger.stderr.read()
            for m in FRAMES[:3] + [SENTINEL]:
                tx.send(m)
            lines = []
            while not any(" 7aa " in ln.lower() or "0x7aa" in ln.lower() for ln in lines[-1:]):
                ln = logger.stdout.readline()
                assert ln, "the logger ended before the sentinel: " + logger.stderr.read()
                if ln.startswith("Timestamp:"):
                    lines.append(ln)
        finally:
            logger.send_signal(signal.SIGINT)
            logger.wait(timeout=30)
    assert len(lines) == 4, lines
    assert all(ln.rstrip().endswith("Channel: 7") for ln in lines), lines
    assert "123" in lines[0] and "1abcde01" in lines[1].lower()


def test_shutdown_follows_busabc_and_a_closed_bus_says_closed(chan_dir):
    from unittest import mock

    bus = UnixSocketBus(str(chan_dir / "closing"))
    with mock.patch.object(can.BusABC, "shutdown", autospec=True,
                           side_effect=can.BusABC.shutdown) as parent:
        bus.shutdown()
        bus.shutdown()  # idempotent, and BusABC.shutdown is reached every time
    assert parent.call_count == 2
    for use in (lambda: bus.send(FRAMES[0]), lambda: bus.recv(0.1)):
        with pytest.raises(can.CanOperationError, match="closed") as exc:
            use()
        assert "broker" not in str(exc.value)


def test_any_channel_python_can_passes_is_a_name_or_a_path(monkeypatch, tmp_path):
    from hil.canbus.unix_socket import ChannelPathError, channel_path

    monkeypatch.setenv("DDMR_CANBUS_DIR", str(tmp_path))
    assert channel_path(7) == channel_path("7") == tmp_path / "7"
    assert channel_path(0) == tmp_path / "0"
    assert channel_path(tmp_path / "x") == tmp_path / "x"
    for bad in (None, "", True, 1.5):
        with pytest.raises(ChannelPathError):
            channel_path(bad)
