"""What the broker-less buses (``shm:`` and ``mesh:``) promise alike, run on each: a frame reaches
every other node with its sender, own frames echoed in bus order when asked, frame contents and
timestamps, refused frames, send_many, filters, fileno() and a woken recv, a Notifier, opening by
interface name and by spec, python-can's config detection, and the clear errors of a bad path or a
closed bus.

Each bus's own file (tests/test_canbus_shm.py, tests/test_canbus_mesh.py) holds what only it does
and the cases that need other processes.
"""
from __future__ import annotations

import os
import select
import shutil
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.canbus.broker_build import find_compiler  # noqa: E402
from ddmr_errors import UserError  # noqa: E402
from hil.canbus.spec import BusSpecError, open_bus, parse_bus_spec  # noqa: E402
from hil.canbus.unix_socket import ChannelPathError, FrameError  # noqa: E402

SEQ = struct.Struct("<I")


@pytest.fixture(params=["shm", "mesh"])
def kind(request) -> str:
    """The bus under test: its spec scheme (its python-can interface is ddmr_<kind>)."""
    return request.param


@pytest.fixture
def Bus(kind, monkeypatch):  # noqa: N802 (a class)
    """The bus class under test (mesh on the frame path DDMR_HIL_NATIVE picks: the suite runs it
    with both; shm has no Python path)."""
    if kind == "shm":
        monkeypatch.delenv("DDMR_HIL_NATIVE", raising=False)
        if find_compiler() is None:
            pytest.skip("the shm bus needs a C compiler")
        from hil.canbus.shm import ShmBus

        return ShmBus
    from hil.canbus.mesh import MeshBus

    return MeshBus


@pytest.fixture
def chan_dir():
    d = Path(tempfile.mkdtemp(prefix="ddmrb-", dir="/tmp"))
    os.chmod(d, 0o700)
    yield d
    deadline = time.monotonic() + 10
    while list(d.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.02)
    left = sorted(p.name for p in d.iterdir())
    shutil.rmtree(d, ignore_errors=True)
    assert not left, f"left behind once every node had left: {left}"


def msg(arb: int, data: bytes = b"", **kw) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


def drain(buses, quiet: float = 1.0) -> list[list[int]]:
    """Read every bus round-robin until none had a frame for ``quiet`` s; the stream numbers each got."""
    seqs: list[list[int]] = [[] for _ in buses]
    last = time.monotonic()
    while time.monotonic() - last < quiet:
        for bus, seq in zip(buses, seqs):
            m = bus.recv(0.01)
            while m is not None:
                seq.append(SEQ.unpack(bytes(m.data[:4]))[0])
                last = time.monotonic()
                m = bus.recv(0)
    return seqs


def test_frame_reaches_every_other_node_with_its_sender_not_the_sender_itself(Bus, chan_dir):
    path = str(chan_dir / "c")
    with Bus(path, node_name="alpha") as a, Bus(path) as b, Bus(path) as c:
        a.send(msg(0x10, b"\x01\x02"))
        for rx in (b, c):
            got = rx.recv(5)
            assert (got.arbitration_id, bytes(got.data), got.is_rx) == (0x10, b"\x01\x02", True)
            assert (got.sender.node_id, got.sender.pid, got.sender.name) == (a.node_id, os.getpid(), "alpha")
            assert rx.recv(0) is None
        assert a.recv(0.05) is None  # no echo unless asked


def test_own_frames_echoed_in_bus_order_when_asked(Bus, chan_dir):
    path = str(chan_dir / "c")
    with Bus(path, receive_own_messages=True) as a, Bus(path) as b:
        a.send(msg(0x1))
        b.send(msg(0x2))
        a.send(msg(0x3))
        got = [a.recv(5) for _ in range(3)]
        assert [(m.arbitration_id, m.is_rx) for m in got] == [(0x1, False), (0x2, True), (0x3, False)]
        assert [m.arbitration_id for m in (b.recv(5), b.recv(5))] == [0x1, 0x3]


FRAMES = [
    msg(0x123, bytes([1, 2, 3])),
    msg(0x1ABCDE01, bytes(range(8)), is_extended_id=True),
    msg(0x7FF),
    can.Message(arbitration_id=0x222, is_remote_frame=True, dlc=4, is_extended_id=False),
    can.Message(arbitration_id=0x18FF0102, data=bytes(range(64)), is_extended_id=True, is_fd=True,
                bitrate_switch=True, error_state_indicator=True),
    can.Message(arbitration_id=0x333, data=bytes(range(12)), is_extended_id=False, is_fd=True),
    can.Message(arbitration_id=0x0, is_error_frame=True, data=bytes(4), is_extended_id=False),
]


@pytest.mark.parametrize("frame", FRAMES, ids=lambda m: f"{m.arbitration_id:X}")
def test_bytes_ids_flags_and_timestamps_round_trip(Bus, chan_dir, frame):
    path = str(chan_dir / "c")
    with Bus(path) as a, Bus(path) as b, Bus(path) as c:
        before = time.time()
        a.send(frame)
        after = time.time()
        got_b, got_c = b.recv(5), c.recv(5)
    for got in (got_b, got_c):
        assert got.equals(frame, timestamp_delta=None, check_channel=False, check_direction=False), f"{got} != {frame}"
        assert bytes(got.data) == (b"" if frame.is_remote_frame else bytes(frame.data))
        assert got.dlc == frame.dlc
        assert (got.is_fd, got.bitrate_switch, got.error_state_indicator, got.is_error_frame) == (
            frame.is_fd, frame.bitrate_switch, frame.error_state_indicator, frame.is_error_frame)
        assert before <= got.timestamp <= after  # the bus time of the write
    assert got_b.timestamp == got_c.timestamp  # one bus time for every receiver


def test_timestamps_follow_the_total_order(Bus, chan_dir):
    path = str(chan_dir / "c")
    with Bus(path) as a, Bus(path) as b, Bus(path) as rx:
        for i in range(300):
            (a if i % 2 else b).send(msg(0x1, SEQ.pack(i)))
        got = [rx.recv(5) for _ in range(300)]
    assert [SEQ.unpack(bytes(m.data))[0] for m in got] == list(range(300))
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)


@pytest.mark.parametrize("frame, words", [
    (msg(0x800), "0x800"),
    (msg(0x20000000, is_extended_id=True), "0x20000000"),
    (msg(0x1, bytes(9)), "9 data bytes"),
    (can.Message(arbitration_id=0x1, data=bytes(13), is_fd=True, is_extended_id=False), "13 data bytes"),
])
def test_invalid_frames_are_refused_with_their_values(Bus, chan_dir, frame, words):
    with Bus(str(chan_dir / "c")) as a:
        with pytest.raises(FrameError, match=words):
            a.send(frame)


def test_send_many_comes_out_back_to_back_in_order(Bus, chan_dir):
    path = str(chan_dir / "c")
    with Bus(path) as a, Bus(path) as b, Bus(path) as c:
        c.send(msg(0x7F0))
        a.send_many([msg(0x100 + i, bytes([i] * i)) for i in range(5)])
        c.send(msg(0x7F1))
        ids = [b.recv(2).arbitration_id for _ in range(7)]
    assert ids == [0x7F0, 0x100, 0x101, 0x102, 0x103, 0x104, 0x7F1]


def test_filters_select_frames(Bus, chan_dir):
    path = str(chan_dir / "c")
    with Bus(path) as a, Bus(path, can_filters=[{"can_id": 0x200, "can_mask": 0x700}]) as b:
        for arb in (0x100, 0x201, 0x300, 0x2FF):
            a.send(msg(arb))
        assert [m.arbitration_id for m in iter(lambda: b.recv(0.2), None)] == [0x201, 0x2FF]


# -- fileno(): selectable -----------------------------------------------------
def test_fileno_is_readable_while_frames_are_unread(Bus, chan_dir):
    path = str(chan_dir / "c")
    with Bus(path) as a, Bus(path) as b:
        assert b.recv(0) is None
        assert not select.select([b], [], [], 0.05)[0]

        def later():
            time.sleep(0.2)
            for i in range(3):
                a.send(msg(0x1, SEQ.pack(i)))

        t = threading.Thread(target=later)
        t.start()
        t0 = time.monotonic()
        assert select.select([b.fileno()], [], [], 5)[0], "a frame did not wake a select on fileno()"
        assert time.monotonic() - t0 < 4
        t.join()
        got = []
        while len(got) < 3:  # one frame a select: readable until every frame has been read
            assert select.select([b], [], [], 2)[0], f"fileno() not readable with {3 - len(got)} frames unread"
            m = b.recv(0)
            if m is not None:
                got.append(SEQ.unpack(bytes(m.data))[0])
        assert got == [0, 1, 2]


def test_a_recv_in_another_thread_is_woken_by_a_frame(Bus, chan_dir):
    path = str(chan_dir / "c")
    with Bus(path) as a, Bus(path) as b:
        out = []
        t = threading.Thread(target=lambda: out.append(b.recv(10)))
        t.start()
        time.sleep(0.2)
        t0 = time.monotonic()
        a.send(msg(0x55))
        t.join(10)
        assert out and out[0].arbitration_id == 0x55 and time.monotonic() - t0 < 5


# -- back-pressure: lossless -------------------------------------------------


# -- python-can, specs and clear errors --------------------------------------
def test_a_notifier_hears_every_frame(Bus, kind, chan_dir):
    path = str(chan_dir / "c")
    with Bus(path) as tx, Bus(path) as rx:
        reader = can.BufferedReader()
        notifier = can.Notifier(rx, [reader], timeout=0.05)
        try:
            for i in range(2000):
                tx.send(msg(0x300, SEQ.pack(i)))
            got = []
            deadline = time.monotonic() + 30
            while len(got) < 2000 and time.monotonic() < deadline:
                m = reader.get_message(0.5)
                if m is not None:
                    got.append(SEQ.unpack(bytes(m.data))[0])
        finally:
            notifier.stop()
    assert got == list(range(2000))


def test_can_bus_opens_it_by_interface_name(Bus, kind, chan_dir):
    path = str(chan_dir / "c")
    with can.Bus(interface=f"ddmr_{kind}", channel=path) as a, Bus(path) as b:
        assert isinstance(a, Bus)
        b.send(msg(0x9))
        assert a.recv(5).arbitration_id == 0x9


def test_spec_parses_and_opens(Bus, kind, chan_dir):
    spec = parse_bus_spec(f"{kind}:{chan_dir}/x")
    assert (spec.scheme, spec.interface, spec.channel) == (kind, f"ddmr_{kind}", f"{chan_dir}/x")
    with open_bus(f"{kind}:{chan_dir}/x", node_name="n") as a, open_bus(f"{kind}:{chan_dir}/x") as b:
        a.send(msg(0x5))
        got = b.recv(5)
        assert got.arbitration_id == 0x5 and got.sender.name == "n"
    with pytest.raises(BusSpecError, match="give a channel name"):
        parse_bus_spec(f"{kind}:")


def test_directory_others_can_enter_is_refused(Bus, kind, chan_dir):
    open_dir = chan_dir / "open"
    open_dir.mkdir(mode=0o755)
    os.chmod(open_dir, 0o755)
    try:
        with pytest.raises(ChannelPathError, match=r"has mode 0755") as e:
            Bus(str(open_dir / "c"))
        assert isinstance(e.value, UserError) and str(open_dir) in str(e.value)
    finally:
        open_dir.rmdir()


def test_uncreatable_path_names_the_path(Bus, kind, chan_dir):
    blocker = chan_dir / "file"
    blocker.write_text("x")
    try:
        with pytest.raises(ChannelPathError, match=str(blocker)):
            Bus(str(blocker / "c"))
    finally:
        blocker.unlink()


def test_a_closed_bus_says_so(Bus, kind, chan_dir):
    path = str(chan_dir / "c")
    a = Bus(path)
    a.shutdown()
    with pytest.raises(can.CanOperationError, match="shut down"):
        a.send(msg(0x1))
    with pytest.raises(can.CanOperationError, match="shut down"):
        a.recv(0)
    a.shutdown()  # again: nothing


def test_python_can_finds_the_channels_in_the_default_directory(Bus, kind, chan_dir, monkeypatch):
    """can.detect_available_configs lists this bus's open channels (its table files), and no other."""
    monkeypatch.setenv("DDMR_CANBUS_DIR", str(chan_dir))
    with Bus("found-a"), Bus("found-b"):
        (chan_dir / "not-a-channel.txt").write_text("")
        found = can.detect_available_configs(interfaces=[f"ddmr_{kind}"])
        (chan_dir / "not-a-channel.txt").unlink()
    assert sorted((c["interface"], c["channel"]) for c in found) == [
        (f"ddmr_{kind}", str(chan_dir / "found-a")), (f"ddmr_{kind}", str(chan_dir / "found-b"))]
