"""The shm: bus (python-can ``ddmr_shm``) keeps the socket bus's promises without a broker:
delivery, one total order, lossless back-pressure, dead nodes dropped, passive listeners, errors.

Run as a script, this file is also the node process of the multi-process tests:
    python tests/test_canbus_shm.py sender CHANNEL INDEX N_FRAMES N_SENDERS OUT
    python tests/test_canbus_shm.py listener CHANNEL N_TOTAL OUT [SLEEP_EVERY_S]
    python tests/test_canbus_shm.py stream CHANNEL        (sends until killed)
    python tests/test_canbus_shm.py sleeper CHANNEL       (joins, never reads)
    python tests/test_canbus_shm.py hold CHANNEL          (joins, takes the channel's mutex, keeps it)
"""
from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddmr_errors import UserError  # noqa: E402
from hil.canbus.broker_build import find_compiler  # noqa: E402
from hil.canbus.spec import open_bus  # noqa: E402
from hil.canbus.unix_socket import ChannelBusyError, ChannelPathError, FrameError  # noqa: E402

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="the shm bus needs a C compiler")

from hil.canbus.shm import ShmBus, ShmUnavailableError  # noqa: E402
from test_canbus_brokerless import FRAMES, SEQ, chan_dir, drain, msg  # noqa: E402,F401 (shared with the mesh: bus)

RING = 4096  # frames in a channel's ring (shm_native.c RING_FRAMES)
BASE_ID = 0x100

@pytest.fixture(autouse=True)
def _native_ring(monkeypatch):
    """The ring is the compiled one whatever DDMR_HIL_NATIVE the suite runs under (no Python path)."""
    monkeypatch.delenv("DDMR_HIL_NATIVE", raising=False)

def node_cmd(*args: object) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *map(str, args)]

# -- delivery, echo, frame contents ------------------------------------------
# (delivery, echo, frame contents, refused frames, send_many, filters, fileno: tests/test_canbus_brokerless.py)

def test_slow_reader_slows_the_sender_and_loses_nothing(chan_dir, tmp_path):
    path = str(chan_dir / "slow")
    n = 3 * RING
    out = tmp_path / "slow"
    reader = subprocess.Popen(node_cmd("listener", path, n, out, 0.0002), stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE)
    try:
        assert reader.stdout.readline().strip() == b"joined"
        reader.stdin.write(b"go\n")
        reader.stdin.flush()
        with ShmBus(path) as a:
            t0 = time.monotonic()
            for i in range(n):
                a.send(msg(BASE_ID, SEQ.pack(i)), timeout=60)
            sent_in = time.monotonic() - t0
        assert reader.wait(timeout=120) == 0
    finally:
        if reader.poll() is None:
            reader.kill()
            reader.wait()
    order = [struct.unpack_from("<II", out.read_bytes(), off) for off in range(0, 8 * n, 8)]
    assert order == [(0, i) for i in range(n)]
    # the reader sleeps 0.2 ms every 64 frames: 3 rings cannot go out faster than 2 rings of sleeps
    assert sent_in >= 2 * RING / 64 * 0.0002

def test_a_node_that_does_not_read_holds_the_sender_after_a_ring(chan_dir):
    path = str(chan_dir / "c")
    with ShmBus(path) as a, ShmBus(path) as b:
        for i in range(RING):
            a.send(msg(0x1, SEQ.pack(i)), timeout=1)
        with pytest.raises(can.CanTimeoutError, match="back-pressured"):
            a.send(msg(0x1, SEQ.pack(RING)), timeout=0.2)
        assert [b.unread()[k] for k in b.unread() if k.node_id == b.node_id] == [RING]
        assert [SEQ.unpack(bytes(b.recv(1).data))[0] for _ in range(RING)] == list(range(RING))
        a.send(msg(0x1), timeout=1)  # room again

def test_two_nodes_sending_without_reading_do_not_deadlock(chan_dir):
    path = str(chan_dir / "c")
    n = 2 * RING + 100  # each sends two rings before it reads at all: both block, and drain while blocked
    with ShmBus(path) as a, ShmBus(path) as b:
        errors, got = [], {}

        def blast(bus, arb):
            try:
                for i in range(n):
                    bus.send(msg(arb, SEQ.pack(i)), timeout=30)
                got[arb] = [SEQ.unpack(bytes(bus.recv(30).data))[0] for _ in range(n)]
            except Exception as e:  # noqa: BLE001 (reported below)
                errors.append(e)

        threads = [threading.Thread(target=blast, args=(bus, arb)) for bus, arb in ((a, 0x1), (b, 0x2))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(90)
        assert not errors and not any(t.is_alive() for t in threads)
        assert a.recv(0.1) is None and b.recv(0) is None
    assert got == {0x1: list(range(n)), 0x2: list(range(n))}

def test_a_send_only_node_is_heard_and_never_holds_the_bus(chan_dir):
    path = str(chan_dir / "c")
    with ShmBus(path, send_only=True) as tx, ShmBus(path) as rx, ShmBus(path) as other:
        for i in range(2 * RING):  # tx never reads: it must not count as a reader
            other.send(msg(0x1, SEQ.pack(i)), timeout=5)
            if i % 1000 == 999:
                assert len(drain([rx], quiet=0.05)[0]) == 1000
        assert len(drain([rx], quiet=0.05)[0]) == 2 * RING % 1000
        tx.send(msg(0x2, b"tx"))
        assert bytes(rx.recv(5).data) == b"tx"
        with pytest.raises(can.CanOperationError, match="send_only"):
            tx.recv(0)

# -- many processes: one total order ------------------------------------------
N_SENDERS = 3
N_PER_SENDER = 5000  # 15 000 frames: more than three rings, so the senders block and drain

def test_three_senders_and_a_listener_in_four_processes_see_one_total_order(chan_dir, tmp_path):
    chan = chan_dir / "fan"
    listener = subprocess.Popen(node_cmd("listener", chan, N_SENDERS * N_PER_SENDER, tmp_path / "listener"),
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    senders = [subprocess.Popen(node_cmd("sender", chan, i, N_PER_SENDER, N_SENDERS, tmp_path / f"sender{i}"),
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE) for i in range(N_SENDERS)]
    procs = [listener, *senders]
    try:
        for p in procs:
            assert p.stdout.readline().strip() == b"joined"
        for p in procs:
            p.stdin.write(b"go\n")
            p.stdin.flush()
        for p in procs:
            assert p.wait(timeout=180) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()

    def order(path):
        raw = path.read_bytes()
        return [struct.unpack_from("<II", raw, off) for off in range(0, len(raw), 8)]

    total = order(tmp_path / "listener")
    assert len(total) == N_SENDERS * N_PER_SENDER
    for s in range(N_SENDERS):
        assert [q for (k, q) in total if k == s] == list(range(N_PER_SENDER))
    for s in range(N_SENDERS):
        assert order(tmp_path / f"sender{s}") == [(k, q) for (k, q) in total if k != s]
    assert sum(1 for x, y in zip(total, total[1:]) if x[0] != y[0]) > N_SENDERS  # really interleaved

# -- dying nodes ------------------------------------------------------------
def test_a_killed_reader_is_dropped_and_does_not_wedge_the_sender(chan_dir):
    path = str(chan_dir / "c")
    sleeper = subprocess.Popen(node_cmd("sleeper", path), stdout=subprocess.PIPE)
    try:
        assert sleeper.stdout.readline().strip() == b"joined"
        with ShmBus(path) as a, ShmBus(path) as b:
            for i in range(RING):
                a.send(msg(0x1, SEQ.pack(i)), timeout=5)
            assert drain([b], quiet=0.1)[0] == list(range(RING))
            with pytest.raises(can.CanTimeoutError):  # alive, it holds the ring: lossless
                a.send(msg(0x1, SEQ.pack(RING)), timeout=0.3)
            sleeper.kill()
            sleeper.wait()
            for i in range(RING, 3 * RING):  # dead, it is dropped
                a.send(msg(0x1, SEQ.pack(i)), timeout=10)
                if i % 1000 == 0:
                    drain([b], quiet=0.01)
            assert len(b.unread()) == 2
    finally:
        if sleeper.poll() is None:
            sleeper.kill()
            sleeper.wait()

def test_a_killed_sender_leaves_the_channel_working(chan_dir):
    path = str(chan_dir / "c")
    with ShmBus(path) as a, ShmBus(path) as b:
        streamer = subprocess.Popen(node_cmd("stream", path), stdout=subprocess.PIPE)
        try:
            assert streamer.stdout.readline().strip() == b"joined"
            assert [SEQ.unpack(bytes(a.recv(10).data))[0] for _ in range(500)] == list(range(500))
        finally:
            streamer.kill()
            streamer.wait()
        rest_a, got_b = drain([a, b])
        # what it published before dying reaches both, complete and in order
        assert rest_a == list(range(500, 500 + len(rest_a)))
        assert got_b == list(range(500 + len(rest_a)))
        with ShmBus(path) as c:  # a node joins the slot table the dead one left
            b.send(msg(0x42, b"after"))
            assert bytes(a.recv(5).data) == b"after" and bytes(c.recv(5).data) == b"after"

def test_a_writer_killed_holding_the_mutex_does_not_wedge_the_channel(chan_dir):
    path = str(chan_dir / "c")
    with ShmBus(path) as a, ShmBus(path) as b:
        holder = subprocess.Popen(node_cmd("hold", path), stdout=subprocess.PIPE)
        try:
            assert holder.stdout.readline().strip() == b"holding"
            done = []
            t = threading.Thread(target=lambda: done.append(a.send(msg(0x1, b"x"), timeout=30)))
            t.start()
            t.join(0.3)
            assert t.is_alive()  # the mutex is held: the send waits for it
        finally:
            holder.kill()
            holder.wait()
        t.join(10)
        assert done == [None]  # the robust mutex passed on with its owner's death
        assert bytes(b.recv(5).data) == b"x"
        with ShmBus(path) as c:
            a.send(msg(0x2))
            assert c.recv(5).arbitration_id == 0x2

def test_killed_nodes_leave_files_the_next_node_takes_over_and_the_last_removes(chan_dir):
    path = str(chan_dir / "c")
    procs = [subprocess.Popen(node_cmd("stream", path), stdout=subprocess.PIPE) for _ in range(2)]
    for p in procs:
        assert p.stdout.readline().strip() == b"joined"
    for p in procs:
        p.kill()
        p.wait()
    assert (chan_dir / "c.shm").exists()
    with ShmBus(path) as a, ShmBus(path) as b:
        assert {n.node_id for n in a.unread()} == {a.node_id, b.node_id}  # the dead are gone
        a.send(msg(0x7))
        assert b.recv(5).arbitration_id == 0x7
    # chan_dir's fixture: nothing left behind

def test_a_new_channel_sweeps_the_rings_of_channels_whose_nodes_all_died(chan_dir):
    path = str(chan_dir / "dead")
    p = subprocess.Popen(node_cmd("stream", path), stdout=subprocess.PIPE)
    assert p.stdout.readline().strip() == b"joined"
    with ShmBus(str(chan_dir / "alive")):
        pass  # an existing channel: created earlier, so it is no sweep
    p.kill()
    p.wait()
    assert sorted(f.name for f in chan_dir.iterdir()) == ["dead.shm", "dead.shm.0"]
    (chan_dir / "other.shm").write_bytes(b"not ours")  # not a ring: left alone
    with ShmBus(str(chan_dir / "fresh")) as a:
        assert sorted(f.name for f in chan_dir.iterdir()) == ["fresh.shm", f"fresh.shm.{a.slot}", "other.shm"]
    (chan_dir / "other.shm").unlink()

def test_a_claimed_name_is_exclusive_while_its_holder_lives(chan_dir):
    path = str(chan_dir / "c")
    with ShmBus(path, node_name="sim", claim=True):
        with pytest.raises(ChannelBusyError, match="sim"):
            ShmBus(path, node_name="sim", claim=True)
        with ShmBus(path, node_name="sim"):  # a name alone is not a claim
            pass
    with ShmBus(path, node_name="sim", claim=True):  # free again once it left
        pass

# -- python-can's own tools: passive listeners ---------------------------------
def test_can_logger_records_every_frame_as_a_passive_listener(chan_dir, tmp_path):
    chan = str(chan_dir / "tools")
    asc = tmp_path / "bus.asc"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
    sent = FRAMES[:6] + [msg(0x400 + i, i.to_bytes(2, "little")) for i in range(300)]
    with ShmBus(chan) as tx:
        logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "ddmr_shm", "-c", chan, "-f", str(asc)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
        try:
            line = logger.stdout.readline()
            assert line.startswith("Connected to ShmBus"), line + logger.stderr.read()
            for m in sent:
                tx.send(m)
            # the logger's read index, in the ring: once it reaches the end, it has every frame
            deadline = time.monotonic() + 30
            while any(n.pid == logger.pid and behind for n, behind in tx.unread().items()):
                assert time.monotonic() < deadline, "the logger did not read its frames"
                time.sleep(0.02)
            time.sleep(0.2)  # read is not yet written: can.logger writes each frame as it returns it
        finally:
            logger.send_signal(signal.SIGINT)
            logger.wait(timeout=30)
    logged = list(can.ASCReader(str(asc)))
    assert len(logged) == len(sent)
    for got, want in zip(logged, sent):
        assert got.equals(want, timestamp_delta=None, check_channel=False, check_direction=False), f"{got} != {want}"

# -- bad input: clear errors -------------------------------------------------
def test_a_file_that_is_not_a_channel_is_refused_by_name(chan_dir):
    (chan_dir / "junk.shm").write_bytes(b"not a ring")
    (chan_dir / "dir.shm").mkdir()
    try:
        with pytest.raises(ChannelPathError, match=r"junk\.shm.*not the .* bytes of a shm CAN channel"):
            ShmBus(str(chan_dir / "junk"))
        with pytest.raises(ChannelPathError, match=r"dir\.shm"):
            ShmBus(str(chan_dir / "dir"))
    finally:
        (chan_dir / "junk.shm").unlink()
        (chan_dir / "dir.shm").rmdir()

def test_no_compiled_ring_is_a_clear_user_error(chan_dir, monkeypatch):
    monkeypatch.setenv("DDMR_HIL_NATIVE", "off")
    with pytest.raises(ShmUnavailableError, match="socket:") as e:
        open_bus(f"shm:{chan_dir}/c")
    assert isinstance(e.value, UserError)

# -- node processes ---------------------------------------------------------
def _node_main(argv: list[str]) -> int:
    role, chan = argv[0], argv[1]
    if role == "stream":
        bus = ShmBus(chan)
        print("joined", flush=True)
        i = 0
        while True:
            bus.send(msg(BASE_ID, SEQ.pack(i)))
            i += 1
    if role == "hold":
        bus = ShmBus(chan)
        bus._ring._hold_mutex()
        print("holding", flush=True)
        time.sleep(600)
        return 0
    if role == "sleeper":
        bus = ShmBus(chan)
        print("joined", flush=True)
        time.sleep(600)
        return 0
    sleep_s = 0.0
    if role == "sender":
        index, n, n_senders, out = int(argv[2]), int(argv[3]), int(argv[4]), argv[5]
        expect = n * (n_senders - 1)
    else:
        index, n, out = -1, 0, argv[3]
        expect = int(argv[2])
        sleep_s = float(argv[4]) if len(argv) > 4 else 0.0
    bus = ShmBus(chan)
    print("joined", flush=True)
    assert sys.stdin.readline().strip() == "go"
    order = bytearray()
    for i in range(n):  # everything first: receiving only by the drain of a blocked send
        bus.send(msg(BASE_ID + index, SEQ.pack(i)), timeout=60)
    while len(order) < 8 * expect:
        m = bus.recv(30)
        if m is None:
            print(f"timed out after {len(order) // 8} of {expect} frames", file=sys.stderr)
            return 1
        order += struct.pack("<II", m.arbitration_id - BASE_ID, SEQ.unpack(bytes(m.data[:4]))[0])
        if sleep_s and len(order) % (8 * 64) == 0:
            time.sleep(sleep_s)
    extra = bus.recv(0.2)
    bus.shutdown()
    Path(out).write_bytes(bytes(order))
    if extra is not None:
        print(f"duplicate or extra frame {extra}", file=sys.stderr)
        return 1
    return 0

if __name__ == "__main__":
    sys.exit(_node_main(sys.argv[1:]))

