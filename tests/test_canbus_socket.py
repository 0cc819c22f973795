"""The ddmr_socket bus behaves as one CAN bus: delivery, order, echo, filters, FD, errors, lifetime.

Run as a script, this file is also the node process of the multi-process tests:
    python tests/test_canbus_socket.py sender CHANNEL INDEX N_FRAMES N_SENDERS OUT
    python tests/test_canbus_socket.py listener CHANNEL N_TOTAL OUT
    python tests/test_canbus_socket.py stream CHANNEL        (sends until killed)
"""
from __future__ import annotations

import os
import shutil
import signal
import stat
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

from hil.canbus.broker_build import BROKER_ENV, BROKER_EXE_NAME, find_compiler  # noqa: E402
from hil.canbus.unix_socket import (  # noqa: E402
    BrokerLostError,
    ChannelPathError,
    FrameError,
    UnixSocketBus,
    channel_path,
)

BROKER_SCRIPT = str(ROOT / "hil" / "canbus" / "broker.py")
STREAM_BASE_ID = 0x100
SEQ = struct.Struct("<I")


# -- helpers ---------------------------------------------------------------
def live_brokers(directory: Path) -> list[int]:
    """PIDs of broker processes (not zombies) serving a channel in ``directory``, from /proc."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            state = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state in ("Z", "X"):
            continue
        is_broker = os.path.basename(cmd[0]) == BROKER_EXE_NAME.encode() or any(c.endswith(b"broker.py") for c in cmd)
        if is_broker and any(c.startswith(os.fsencode(directory) + b"/") for c in cmd):
            found.append(int(entry))
    return found


def wait_until(cond, timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


def assert_clean(directory: Path) -> None:
    """Once every node has left: no socket file and no broker process remain."""
    wait_until(lambda: not list(directory.iterdir()), what=f"an empty {directory}")
    wait_until(lambda: not live_brokers(directory), what=f"no broker process for {directory}")


@pytest.fixture(params=["c", "python"])
def broker_kind(request, monkeypatch):
    """Every test runs on both brokers: the nodes (and node processes) start the one named here."""
    if request.param == "c" and find_compiler() is None:
        pytest.skip("no C compiler: the C broker cannot be built")
    monkeypatch.setenv(BROKER_ENV, request.param)
    return request.param


@pytest.fixture
def chan_dir(broker_kind):
    # Short path under /tmp: a Unix socket path holds at most 107 bytes.
    d = Path(tempfile.mkdtemp(prefix="ddmrt-", dir="/tmp"))
    os.chmod(d, 0o700)
    yield d
    try:
        assert_clean(d)
    finally:
        for pid in live_brokers(d):
            os.kill(pid, signal.SIGKILL)
        shutil.rmtree(d, ignore_errors=True)


def msg(arb: int, data: bytes = b"", **kw) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


def node_cmd(*args: object) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *map(str, args)]


# -- delivery, echo, order, timestamps ---------------------------------------
def test_frame_reaches_every_other_node_not_the_sender(chan_dir):
    path = chan_dir / "c"
    with UnixSocketBus(str(path)) as a, UnixSocketBus(str(path)) as b, UnixSocketBus(str(path)) as c:
        t0 = time.time()
        a.send(msg(0x10, b"\x01\x02"))
        got_b, got_c = b.recv(5), c.recv(5)
        t1 = time.time()
        for got in (got_b, got_c):
            assert got.arbitration_id == 0x10 and bytes(got.data) == b"\x01\x02" and got.is_rx
            assert t0 <= got.timestamp <= t1
            assert got.channel == str(path)
        assert got_b.timestamp == got_c.timestamp  # one bus time, as one physical bus
        assert a.recv(0.05) is None  # no echo unless asked
        assert b.recv(0) is None and c.recv(0) is None  # exactly once


def test_a_short_receive_timeout_is_kept_and_a_frame_still_ends_it(chan_dir):
    # the kernel keeps SO_RCVTIMEO in jiffies: a 1 ms timeout once waited 6-8 ms (HZ 250), and a
    # real-time step waiting for the controller until its next step was due went out that late.
    # The quickest of 20 waits is what the timer gives (load only adds to some of them).
    path = str(chan_dir / "c")
    with UnixSocketBus(path) as a, UnixSocketBus(path) as b:
        waits = []
        for _ in range(20):
            t0 = time.perf_counter()
            assert b.recv(0.001) is None
            waits.append(time.perf_counter() - t0)
        assert 0.001 <= min(waits) < 0.004, f"recv(timeout=1 ms) waited {min(waits) * 1e3:.2f} ms at the least"
        a.send(msg(0x11, b"\x05"))
        got = b.recv(0.05)
        assert got is not None and got.arbitration_id == 0x11 and bytes(got.data) == b"\x05"


def test_a_node_that_leaves_with_unread_input_loses_none_of_what_it_sent(chan_dir):
    # The kernel resets a Unix socket closed with unread input; the broker then lost the
    # records of that node it had not read yet (0 of 200 arrived). shutdown() half-closes
    # and drains until the broker has taken everything.
    path = str(chan_dir / "c")
    with UnixSocketBus(path) as listener:
        leaver = UnixSocketBus(path)
        for _ in range(50):  # input the leaver never reads
            listener.send(msg(0x100, b"x"))
        for i in range(200):
            leaver.send(msg(0x200, i.to_bytes(2, "little")))
        leaver.shutdown()
        got = list(iter(lambda: listener.recv(2.0), None))
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(200))


def test_own_messages_echoed_in_bus_order_when_asked(chan_dir):
    path = str(chan_dir / "c")
    with UnixSocketBus(path, receive_own_messages=True) as a, UnixSocketBus(path) as b:
        b.send(msg(0x1, b"b1"))
        got = a.recv(5)
        assert got.arbitration_id == 0x1 and got.is_rx
        a.send(msg(0x2, b"a1"))
        echo = a.recv(5)
        assert echo.arbitration_id == 0x2 and not echo.is_rx  # own frame: is_rx False
        assert b.recv(5).arbitration_id == 0x2
        assert echo.timestamp >= got.timestamp


def test_timestamps_follow_the_total_order(chan_dir):
    # Two senders interleave; the broker's read order is the bus's one order (which of
    # two ready senders goes first is the broker's choice, as arbitration on a wire):
    # every listener sees the same sequence with the same, rising timestamps, and each
    # sender's frames in the order it sent them.
    path = str(chan_dir / "c")
    with UnixSocketBus(path) as a, UnixSocketBus(path) as b, UnixSocketBus(path) as l1, \
            UnixSocketBus(path) as l2:
        for i in range(200):
            (a if i % 2 else b).send(msg(0x100 + (i % 2), SEQ.pack(i)))
        got1 = [l1.recv(5) for _ in range(200)]
        got2 = [l2.recv(5) for _ in range(200)]
        seq1 = [SEQ.unpack(bytes(m.data))[0] for m in got1]
        assert seq1 == [SEQ.unpack(bytes(m.data))[0] for m in got2]
        assert sorted(seq1) == list(range(200))
        assert [i for i in seq1 if i % 2 == 0] == list(range(0, 200, 2))
        assert [i for i in seq1 if i % 2 == 1] == list(range(1, 200, 2))
        stamps = [m.timestamp for m in got1]
        assert stamps == sorted(stamps) and stamps == [m.timestamp for m in got2]


def test_filters_select_frames(chan_dir):
    path = str(chan_dir / "c")
    filters = [{"can_id": 0x120, "can_mask": 0x7F0, "extended": False}, {"can_id": 0x1ABCDE00, "can_mask": 0x1FFFFF00,
                                                                         "extended": True}]
    with UnixSocketBus(path) as tx, UnixSocketBus(path, can_filters=filters) as rx:
        sent = [msg(0x121), msg(0x130), msg(0x12F), msg(0x1ABCDE42, is_extended_id=True),
                msg(0x1ABCDF42, is_extended_id=True), msg(0x121, is_extended_id=True)]
        for m in sent:
            tx.send(m)
        got = [(m.arbitration_id, m.is_extended_id) for m in iter(lambda: rx.recv(2.0), None)]
        assert got == [(0x121, False), (0x12F, False), (0x1ABCDE42, True)]
        rx.set_filters([{"can_id": 0x130, "can_mask": 0x7FF}])  # filters can change on a live bus
        tx.send(msg(0x121))
        tx.send(msg(0x130))
        assert rx.recv(5).arbitration_id == 0x130
        assert rx.recv(0.1) is None


def test_the_frames_of_one_record_come_out_in_order_and_filtered(chan_dir):
    # recv hands out the rest of a multi-frame record (send_many) from the node's queue without
    # BusABC.recv's layers, but only while no filter is set: a filter still drops what it must
    path = str(chan_dir / "c")
    with UnixSocketBus(path) as tx, UnixSocketBus(path) as rx, \
            UnixSocketBus(path, can_filters=[{"can_id": 0x120, "can_mask": 0x7FF}]) as picky:
        frames = [msg(0x120, bytes([k])) for k in range(3)] + [msg(0x080, b"\x09"), msg(0x120, b"\x07")]
        tx.send_many(frames)
        got = [(m.arbitration_id, bytes(m.data)) for m in iter(lambda: rx.recv(0.5), None)]
        assert got == [(m.arbitration_id, bytes(m.data)) for m in frames]
        got = [(m.arbitration_id, bytes(m.data)) for m in iter(lambda: picky.recv(0.5), None)]
        assert got == [(0x120, b"\x00"), (0x120, b"\x01"), (0x120, b"\x02"), (0x120, b"\x07")]


@pytest.mark.parametrize("frame", [
    dict(arbitration_id=0x1ABCDEF0, is_extended_id=True, is_fd=True, bitrate_switch=True,
         error_state_indicator=True, data=bytes(range(64))),
    dict(arbitration_id=0x7FF, is_extended_id=False, is_fd=True, bitrate_switch=False, data=bytes(range(12))),
    dict(arbitration_id=0x0, is_extended_id=False, is_fd=True, data=b""),
    dict(arbitration_id=0x123, is_extended_id=False, data=bytes(range(8))),
    dict(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=6),
    dict(arbitration_id=0x1FFFFFFF, is_extended_id=True, is_remote_frame=True, dlc=0),
    dict(arbitration_id=0x4, is_extended_id=True, is_error_frame=True, data=bytes(8)),
])
def test_frame_kinds_round_trip(chan_dir, frame):
    path = str(chan_dir / "c")
    sent = can.Message(**frame)
    with UnixSocketBus(path) as a, UnixSocketBus(path) as b:
        a.send(sent)
        got = b.recv(5)
    assert got.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
    assert (got.is_fd, got.bitrate_switch, got.error_state_indicator, got.is_remote_frame, got.dlc) == \
        (sent.is_fd, sent.bitrate_switch, sent.error_state_indicator, sent.is_remote_frame, sent.dlc)


@pytest.mark.parametrize("frame, words", [
    (dict(arbitration_id=1, data=bytes(9)), ("classic", "9", "at most 8")),
    (dict(arbitration_id=1, data=bytes(65), is_fd=True), ("FD", "65", "at most 64")),
    (dict(arbitration_id=1, data=bytes(9), is_fd=True), ("FD", "9", "valid CAN FD lengths")),
    (dict(arbitration_id=1, data=bytes(33), is_fd=True), ("33", "valid CAN FD lengths")),
    (dict(arbitration_id=0x800, data=b""), ("0x800", "0..0x7FF")),
    (dict(arbitration_id=0x20000000, is_extended_id=True), ("0x20000000", "0..0x1FFFFFFF")),
    (dict(arbitration_id=1, is_fd=True, is_remote_frame=True), ("remote",)),
])
def test_invalid_frames_are_refused_with_their_values(chan_dir, frame, words):
    path = str(chan_dir / "c")
    frame.setdefault("is_extended_id", False)
    with UnixSocketBus(path) as a, UnixSocketBus(path) as b:
        with pytest.raises(FrameError) as err:
            a.send(can.Message(**frame))
        assert isinstance(err.value, can.CanError)
        for w in words:
            assert w in str(err.value)
        a.send(msg(0x5, b"ok"))  # the bus still works, and nothing of the refused frame went out
        assert b.recv(5).arbitration_id == 0x5
        assert b.recv(0.05) is None


def test_fd_false_refuses_fd_frames(chan_dir):
    with UnixSocketBus(str(chan_dir / "c"), fd=False) as a:
        assert a.protocol == can.CanProtocol.CAN_20
        with pytest.raises(FrameError, match="fd=False"):
            a.send(msg(1, bytes(12), is_fd=True))


# -- channel paths --------------------------------------------------------
def test_directory_others_can_enter_is_refused(chan_dir):
    open_dir = chan_dir / "open"
    open_dir.mkdir(mode=0o700)
    os.chmod(open_dir, 0o755)
    with pytest.raises(ChannelPathError) as err:
        UnixSocketBus(str(open_dir / "c"))
    assert str(open_dir) in str(err.value) and "0755" in str(err.value) and "0700" in str(err.value)
    assert isinstance(err.value, can.CanError)
    os.rmdir(open_dir)


def test_missing_directory_is_created_private(chan_dir):
    path = chan_dir / "sub" / "c"
    with UnixSocketBus(str(path)):
        assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700
        assert stat.S_ISSOCK(os.stat(path).st_mode)
    wait_until(lambda: not path.exists(), what="the socket file removed")
    os.rmdir(path.parent)


def test_uncreatable_path_names_the_path(chan_dir):
    afile = chan_dir / "plain-file"
    afile.write_text("x")
    with pytest.raises(ChannelPathError, match="plain-file"):
        UnixSocketBus(str(afile / "c"))
    with pytest.raises(ChannelPathError, match="not a socket"):
        UnixSocketBus(str(afile))  # an existing non-socket file is never removed
    assert afile.read_text() == "x"
    afile.unlink()
    with pytest.raises(ChannelPathError, match="at most 107"):
        UnixSocketBus(str(chan_dir / ("x" * 120)))


def test_bare_name_lives_in_default_dir(chan_dir, monkeypatch):
    monkeypatch.setenv("DDMR_CANBUS_DIR", str(chan_dir / "default"))
    assert channel_path("can7") == chan_dir / "default" / "can7"
    with can.Bus(interface="ddmr_socket", channel="can7") as a, can.Bus(interface="ddmr_socket", channel="can7") as b:
        assert isinstance(a, UnixSocketBus)
        assert (chan_dir / "default" / "can7").exists()
        a.send(msg(0x77))
        assert b.recv(5).arbitration_id == 0x77
        configs = UnixSocketBus._detect_available_configs()
        assert {"interface": "ddmr_socket", "channel": str(chan_dir / "default" / "can7")} in configs
    wait_until(lambda: not (chan_dir / "default" / "can7").exists(), what="socket removed")
    os.rmdir(chan_dir / "default")


# -- back-pressure ----------------------------------------------------------
def test_slow_receiver_slows_the_sender_and_loses_nothing(chan_dir):
    path = str(chan_dir / "c")
    with UnixSocketBus(path) as tx, UnixSocketBus(path) as slow:
        sent = 0
        with pytest.raises(can.CanTimeoutError, match="back-pressured"):
            while sent < 1_000_000:  # the receiver never reads: sending must stall, not drop
                tx.send(msg(0x100, SEQ.pack(sent)), timeout=0.3)
                sent += 1
        assert sent < 1_000_000
        got = [SEQ.unpack(bytes(m.data))[0] for m in iter(lambda: slow.recv(2.0), None)]
        assert got == list(range(sent))  # every frame the sender was told went out, in order


def test_two_nodes_sending_without_reading_do_not_deadlock(chan_dir):
    path = str(chan_dir / "c")
    n = 6000  # more than the socket buffers hold, so each sender drains its input while blocked
    import threading

    with UnixSocketBus(path) as a, UnixSocketBus(path) as b:
        got = {id(a): [], id(b): []}
        errors = []

        def node(bus, arb):
            # send everything without reading, then read what the other sent: a node that
            # has stopped sending must read, or back-pressure (by design) holds the bus
            try:
                for i in range(n):
                    bus.send(msg(arb, SEQ.pack(i)), timeout=30)
                deadline = time.monotonic() + 60
                while len(got[id(bus)]) < n and time.monotonic() < deadline:
                    m = bus.recv(0.05)
                    if m is not None:
                        got[id(bus)].append(SEQ.unpack(bytes(m.data))[0])
            except Exception as e:  # surfaced below
                errors.append(e)

        threads = [threading.Thread(target=node, args=(bus, arb)) for bus, arb in ((a, 0x1), (b, 0x2))]
        for th in threads:
            th.start()
        for th in threads:
            th.join(120)
        assert not any(th.is_alive() for th in threads) and not errors, errors
        assert a.recv(0.2) is None and b.recv(0.2) is None  # nothing beyond the n frames each
        assert got[id(a)] == list(range(n)) and got[id(b)] == list(range(n))


def test_a_send_only_node_is_heard_and_never_holds_the_bus(chan_dir):
    # A player that never reads: opened send_only, the broker forwards it nothing, so
    # 20 000 frames of another node pass while it sits there (a plain node that never
    # reads would stall the bus once its socket buffer is full, by design).
    import threading

    path = str(chan_dir / "c")
    n = 20000
    with UnixSocketBus(path, send_only=True) as player, UnixSocketBus(path) as a, UnixSocketBus(path) as b:
        player.send(msg(0x7A, b"\x01"))
        first = a.recv(5)
        assert (first.arbitration_id, bytes(first.data)) == (0x7A, b"\x01")
        assert b.recv(5).arbitration_id == 0x7A
        got = []

        def read_b():
            deadline = time.monotonic() + 60
            while len(got) < n and time.monotonic() < deadline:
                m = b.recv(0.1)
                if m is not None:
                    got.append(SEQ.unpack(bytes(m.data))[0])

        reader = threading.Thread(target=read_b)
        reader.start()
        for i in range(n):
            a.send(msg(0x100, SEQ.pack(i)), timeout=30)
        reader.join(90)
        assert got == list(range(n))
        with pytest.raises(can.CanOperationError, match="send_only"):
            player.recv(0)
    with pytest.raises(ValueError, match="send_only"):
        UnixSocketBus(path, send_only=True, receive_own_messages=True)


# -- many processes: fan-out and total order -------------------------------
N_SENDERS = 3
N_PER_SENDER = 8000  # 24 000 frames on the bus; each sender receives 16 000, the listener 24 000


def _start_nodes(chan: Path, out: Path):
    listener = subprocess.Popen(node_cmd("listener", chan, N_SENDERS * N_PER_SENDER, out / "listener"),
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    senders = [subprocess.Popen(node_cmd("sender", chan, i, N_PER_SENDER, N_SENDERS, out / f"sender{i}"),
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE) for i in range(N_SENDERS)]
    return listener, senders


def _read_order(path: Path) -> list[tuple[int, int]]:
    raw = path.read_bytes()
    return [struct.unpack_from("<II", raw, off) for off in range(0, len(raw), 8)]


def test_fanout_every_node_gets_every_other_nodes_frames_in_one_total_order(chan_dir, tmp_path):
    chan = chan_dir / "fan"
    listener, senders = _start_nodes(chan, tmp_path)
    procs = [listener, *senders]
    try:
        for p in procs:  # every node has joined before anyone sends
            assert p.stdout.readline().strip() == b"joined"
        for p in procs:
            p.stdin.write(b"go\n")
            p.stdin.flush()
        for p in procs:
            assert p.wait(timeout=120) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    total = _read_order(tmp_path / "listener")
    # the passive listener saw everything, each sender's stream complete and in order
    assert len(total) == N_SENDERS * N_PER_SENDER
    for s in range(N_SENDERS):
        assert [q for (k, q) in total if k == s] == list(range(N_PER_SENDER))
    # every sender saw exactly the others' frames, in the same total order as the listener
    for s in range(N_SENDERS):
        seen = _read_order(tmp_path / f"sender{s}")
        assert seen == [(k, q) for (k, q) in total if k != s]
    # the senders really were concurrent: the total order interleaves them
    switches = sum(1 for x, y in zip(total, total[1:]) if x[0] != y[0])
    assert switches > N_SENDERS


# -- leaving, rejoining, killing ---------------------------------------------
def test_leave_rejoin_and_broker_exits_with_the_last_node(chan_dir):
    path = str(chan_dir / "c")
    a = UnixSocketBus(path)
    b = UnixSocketBus(path)
    broker = a.broker_pid
    assert b.broker_pid == broker and live_brokers(chan_dir) == [broker]
    b.shutdown()
    a.send(msg(0x1))  # nobody else there: the frame goes nowhere, nothing breaks
    b = UnixSocketBus(path)
    assert b.broker_pid == broker  # the broker survived a node leaving
    a.send(msg(0x2))
    assert b.recv(5).arbitration_id == 0x2  # the rejoined node gets new frames only
    assert b.recv(0.05) is None
    a.shutdown()
    b.shutdown()
    assert_clean(chan_dir)  # the last node left: broker gone, socket file removed
    with UnixSocketBus(path) as c, UnixSocketBus(path) as d:
        assert c.broker_pid != broker
        d.send(msg(0x3))
        assert c.recv(5).arbitration_id == 0x3


def drain(buses, quiet: float = 1.5) -> list[list[int]]:
    """Read every bus round-robin until none has had a frame for ``quiet`` s; the stream numbers each got.

    Round-robin, because a node that does not read holds the whole bus (back-pressure), so
    reading one bus to its end before the next could wait on the other."""
    seqs: list[list[int]] = [[] for _ in buses]
    last = time.monotonic()
    while time.monotonic() - last < quiet:
        for bus, seq in zip(buses, seqs):
            m = bus.recv(0.01)
            while m is not None:
                seq.append(SEQ.unpack(bytes(m.data))[0])
                last = time.monotonic()
                m = bus.recv(0)
    return seqs


def test_sigkill_of_a_sending_node_leaves_the_channel_working(chan_dir):
    path = str(chan_dir / "c")
    with UnixSocketBus(path) as a, UnixSocketBus(path) as b:
        streamer = subprocess.Popen(node_cmd("stream", path), stdout=subprocess.PIPE)
        try:
            assert streamer.stdout.readline().strip() == b"joined"
            seqs = [SEQ.unpack(bytes(a.recv(10).data))[0] for _ in range(500)]
            assert seqs == list(range(500))
        finally:
            streamer.kill()
            streamer.wait()
        rest_a, got_b = drain([a, b])
        # what the streamer had put on the bus before dying reaches both, complete and in order
        assert rest_a == list(range(500, 500 + len(rest_a)))
        assert got_b == list(range(500 + len(rest_a)))
        b.send(msg(0x42, b"after"))
        assert bytes(a.recv(5).data) == b"after"
        assert live_brokers(chan_dir) == [a.broker_pid]


def test_sigkill_of_the_broker_then_the_channel_works_again(chan_dir):
    path = chan_dir / "c"
    a = UnixSocketBus(str(path))
    b = UnixSocketBus(str(path))
    try:
        for i in range(100):
            a.send(msg(0x1, SEQ.pack(i)))
        os.kill(a.broker_pid, signal.SIGKILL)
        wait_until(lambda: not live_brokers(chan_dir), what="the broker dead")
        assert stat.S_ISSOCK(os.lstat(path).st_mode)  # its socket file is stale now
        with pytest.raises(BrokerLostError, match=str(path)):
            for _ in range(10_000):
                b.recv(1)  # what was delivered before the kill, then the loss
        with pytest.raises(BrokerLostError, match="vanished"):
            a.send(msg(0x1))
        with pytest.raises(BrokerLostError):
            a.send(msg(0x1))  # stays lost: the node must be opened again
    finally:
        a.shutdown()
        b.shutdown()
    with UnixSocketBus(str(path)) as c, UnixSocketBus(str(path)) as d:  # the stale socket is replaced
        assert live_brokers(chan_dir) == [c.broker_pid]
        c.send(msg(0x9, b"again"))
        assert bytes(d.recv(5).data) == b"again"


def test_sigkill_of_every_node_leaves_nothing_behind(chan_dir):
    path = str(chan_dir / "c")
    streamers = [subprocess.Popen(node_cmd("stream", path), stdout=subprocess.PIPE) for _ in range(2)]
    for s in streamers:
        assert s.stdout.readline().strip() == b"joined"
    assert len(live_brokers(chan_dir)) == 1
    for s in streamers:
        s.kill()
        s.wait()
    assert_clean(chan_dir)


# -- node processes ---------------------------------------------------------
def _node_main(argv: list[str]) -> int:
    role, chan = argv[0], argv[1]
    if role == "stream":
        bus = UnixSocketBus(chan)
        print("joined", flush=True)
        i = 0
        while True:
            bus.send(msg(STREAM_BASE_ID, SEQ.pack(i)))
            i += 1
    if role == "sender":
        index, n, n_senders, out = int(argv[2]), int(argv[3]), int(argv[4]), argv[5]
        expect = n * (n_senders - 1)
    else:
        index, n, out = -1, 0, argv[3]
        expect = int(argv[2])
    bus = UnixSocketBus(chan)
    print("joined", flush=True)
    assert sys.stdin.readline().strip() == "go"
    order = bytearray()
    for i in range(n):  # send everything first: receiving is only possible via drain-while-blocked
        bus.send(msg(STREAM_BASE_ID + index, SEQ.pack(i)), timeout=60)
    while len(order) < 8 * expect:
        m = bus.recv(30)
        if m is None:
            print(f"timed out after {len(order) // 8} of {expect} frames", file=sys.stderr)
            return 1
        order += struct.pack("<II", m.arbitration_id - STREAM_BASE_ID, SEQ.unpack(bytes(m.data[:4]))[0])
    extra = bus.recv(0.2)
    bus.shutdown()
    Path(out).write_bytes(bytes(order))
    if extra is not None:
        print(f"duplicate or extra frame {extra}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_node_main(sys.argv[1:]))


def test_send_many_delivers_back_to_back_frames_in_order(chan_dir):
    path = str(chan_dir / "many")
    with UnixSocketBus(path) as a, UnixSocketBus(path) as b, UnixSocketBus(path) as c:
        frames = [msg(0x100 + i, bytes([i] * (i % 9))) for i in range(5)]
        c.send(msg(0x7F0, b"x"))
        a.send_many(frames)
        c.send(msg(0x7F1, b"y"))
        got = [b.recv(2) for _ in range(7)]
        ids = [m.arbitration_id for m in got]
        # c's frames may fall before or after the batch (two senders), never inside it
        i = ids.index(0x100)
        assert ids[i:i + 5] == [0x100, 0x101, 0x102, 0x103, 0x104] and sorted(ids) == sorted(ids[i:i + 5] + [0x7F0, 0x7F1])
        assert ids.index(0x7F0) < ids.index(0x7F1)
        assert [bytes(m.data) for m in got[i:i + 5]] == [bytes(f.data) for f in frames]
        assert sorted(m.arbitration_id for m in (a.recv(2), a.recv(2))) == [0x7F0, 0x7F1]  # not its own
        assert a.recv(0.05) is None
        with pytest.raises(FrameError, match="at most"):
            a.send_many(frames * 20)
