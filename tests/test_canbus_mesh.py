"""The mesh: bus (python-can ``ddmr_mesh``): no broker on the frame path, and the kernel's senders.

Delivery, one total order, lossless back-pressure (a stopped reader holds the senders),
dead nodes dropped, a forged sender caught by its kernel pid, a claimed name refused,
passive listeners (can.logger, Notifier), clear errors.

Run as a script, this file is also the node process of the multi-process tests:
    python tests/test_canbus_mesh.py sender CHANNEL INDEX N_FRAMES N_SENDERS OUT
    python tests/test_canbus_mesh.py listener CHANNEL N_TOTAL OUT [SLEEP_EVERY_S]
    python tests/test_canbus_mesh.py stream CHANNEL        (sends until killed)
    python tests/test_canbus_mesh.py sleeper CHANNEL       (joins, never reads)
    python tests/test_canbus_mesh.py forger CHANNEL        (a raw socket posing as another node)
"""
from __future__ import annotations

import os
import signal
import socket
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

from hil.canbus.unix_socket import ChannelBusyError, ChannelPathError, FrameError  # noqa: E402
from hil.canbus.mesh import MeshBus  # noqa: E402
from hil.canbus import mesh as mesh_mod  # noqa: E402
from test_canbus_brokerless import FRAMES, SEQ, chan_dir, drain, msg  # noqa: E402,F401 (shared with the shm: bus)

RING = 4096  # frames: more than a socket buffer of them (each ~1 KiB of the kernel's)
BASE_ID = 0x100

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
        with MeshBus(path) as a:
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

def test_a_node_that_does_not_read_holds_the_sender_and_loses_nothing(chan_dir):
    path = str(chan_dir / "c")
    with MeshBus(path) as a, MeshBus(path) as b:
        with pytest.raises(can.CanTimeoutError, match="back-pressured"):
            for i in range(100 * RING):  # b's socket buffer fills: a waits for it (no loss)
                a.send(msg(0x1, SEQ.pack(i)), timeout=0.2)
        sent = i
        assert sent > 10
        assert drain([b], quiet=0.2)[0] == list(range(sent))
        a.send(msg(0x1), timeout=1)  # room again

def test_two_nodes_sending_without_reading_do_not_deadlock(chan_dir):
    path = str(chan_dir / "c")
    n = 2 * RING + 100  # each sends two rings before it reads at all: both block, and drain while blocked
    with MeshBus(path) as a, MeshBus(path) as b:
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
    with MeshBus(path, send_only=True) as tx, MeshBus(path) as rx, MeshBus(path) as other:
        for i in range(2 * RING):  # tx never reads: it must not count as a reader
            other.send(msg(0x1, SEQ.pack(i)), timeout=5)
            if i % 500 == 499:  # a timed send waits for a quarter of a socket buffer's room (~600 frames)
                assert len(drain([rx], quiet=0.05)[0]) == 500
        assert len(drain([rx], quiet=0.05)[0]) == 2 * RING % 500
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
        with MeshBus(path) as a, MeshBus(path) as b:
            i = 0
            got = []
            with pytest.raises(can.CanTimeoutError, match="nothing was sent"):  # alive, it holds the sender
                while True:
                    a.send(msg(0x1, SEQ.pack(i)), timeout=0.3)
                    i += 1
                    if i % 100 == 0:
                        got += drain([b], quiet=0.001)[0]
            sleeper.kill()
            sleeper.wait()
            for j in range(i, i + 3 * RING):  # dead, it is dropped
                a.send(msg(0x1, SEQ.pack(j)), timeout=10)
                if j % 100 == 0:
                    got += drain([b], quiet=0.001)[0]
            got += drain([b], quiet=0.2)[0]
            assert got == list(range(i + 3 * RING))  # b lost nothing, and the timed-out frame never went out
            assert {p.node_id for p in a._conns.values()} == {b.node_id}
    finally:
        if sleeper.poll() is None:
            sleeper.kill()
            sleeper.wait()

def test_a_stopped_reader_holds_the_senders_and_loses_nothing_when_it_resumes(chan_dir, tmp_path):
    path = str(chan_dir / "stop")
    n = 3 * RING
    out = tmp_path / "stopped"
    reader = subprocess.Popen(node_cmd("listener", path, 2 * n, out), stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert reader.stdout.readline().strip() == b"joined"
        reader.stdin.write(b"go\n")
        reader.stdin.flush()
        with MeshBus(path) as a, MeshBus(path) as b:
            os.kill(reader.pid, signal.SIGSTOP)
            progress = {BASE_ID + 1: 0, BASE_ID + 2: 0}
            errors = []

            def blast(bus, arb):
                try:
                    for i in range(n):
                        bus.send(msg(arb, SEQ.pack(i)), timeout=60)
                        progress[arb] = i + 1
                    while sum(progress.values()) < 2 * n:  # a node that stops reading would hold the other
                        bus.recv(0.01)
                except Exception as e:  # noqa: BLE001 (reported below)
                    errors.append(e)

            threads = [threading.Thread(target=blast, args=(bus, arb)) for bus, arb in ((a, BASE_ID + 1), (b, BASE_ID + 2))]
            for t in threads:
                t.start()
            time.sleep(1.0)
            held = dict(progress)
            time.sleep(0.5)
            assert progress == held and sum(held.values()) < 2 * n, "a stopped reader did not hold the senders"
            os.kill(reader.pid, signal.SIGCONT)
            for t in threads:
                t.join(60)
            assert not errors and progress == {BASE_ID + 1: n, BASE_ID + 2: n}
            assert a.send_waits + b.send_waits > 0  # they waited for room, draining their own input meanwhile
        assert reader.wait(timeout=60) == 0
    finally:
        if reader.poll() is None:
            os.kill(reader.pid, signal.SIGCONT)
            reader.kill()
            reader.wait()
    order = [struct.unpack_from("<II", out.read_bytes(), off) for off in range(0, 16 * n, 8)]
    for k in (1, 2):
        assert [q for (arb, q) in order if arb == k] == list(range(n))

def test_a_killed_sender_leaves_the_channel_working(chan_dir):
    path = str(chan_dir / "c")
    with MeshBus(path) as a, MeshBus(path) as b:
        streamer = subprocess.Popen(node_cmd("stream", path), stdout=subprocess.PIPE)
        try:
            assert streamer.stdout.readline().strip() == b"joined"
            assert [SEQ.unpack(bytes(a.recv(10).data))[0] for _ in range(500)] == list(range(500))
        finally:
            streamer.kill()
            streamer.wait()
        rest_a, got_b = drain([a, b])
        # what it published before dying reaches both in order, with nothing missing in between;
        # a frame it was writing when killed may have reached one of them only (its writes are
        # one per receiver: no broker reads it whole first, as on socket:)
        got_a = list(range(500)) + rest_a
        assert got_a == list(range(len(got_a))) and got_b == list(range(len(got_b)))
        assert abs(len(got_a) - len(got_b)) <= 1
        with MeshBus(path) as c:  # a node joins the slot table the dead one left
            b.send(msg(0x42, b"after"))
            assert bytes(a.recv(5).data) == b"after" and bytes(c.recv(5).data) == b"after"

def test_a_node_killed_holding_the_send_lock_does_not_wedge_the_channel(chan_dir):
    path = str(chan_dir / "c")
    with MeshBus(path) as a, MeshBus(path) as b:
        holder = subprocess.Popen(node_cmd("hold", path), stdout=subprocess.PIPE)
        try:
            assert holder.stdout.readline().strip() == b"holding"
            done = []
            t = threading.Thread(target=lambda: done.append(a.send(msg(0x1, b"x"), timeout=30)))
            t.start()
            t.join(0.3)
            assert t.is_alive()  # the lock is held: the send waits for it
        finally:
            holder.kill()
            holder.wait()
        t.join(10)
        assert done == [None]  # the kernel released the flock with its owner's death
        assert bytes(b.recv(5).data) == b"x"
        with MeshBus(path) as c:
            a.send(msg(0x2))
            assert c.recv(5).arbitration_id == 0x2

def test_killed_nodes_leave_files_the_next_node_takes_over_and_the_last_removes(chan_dir):
    path = str(chan_dir / "c")
    procs = [subprocess.Popen(node_cmd("sleeper", path), stdout=subprocess.PIPE) for _ in range(2)]
    for p in procs:
        assert p.stdout.readline().strip() == b"joined"
    for p in procs:
        p.kill()
        p.wait()
    assert (chan_dir / "c.mesh").exists() and len(list(chan_dir.iterdir())) == 3
    with MeshBus(path) as a, MeshBus(path) as b:
        b.send(msg(0x6))  # a takes b's connection when it reads (or sends) next
        assert a.recv(5).arbitration_id == 0x6
        assert set(a.peers) == set(b.peers) == {a.node_id, b.node_id}  # the dead are gone
        assert sorted(f.name for f in chan_dir.iterdir()) == ["c.mesh", f"c.mesh.{a.node_id}", f"c.mesh.{b.node_id}"]
        a.send(msg(0x7))
        assert b.recv(5).arbitration_id == 0x7
    # chan_dir's fixture: nothing left behind

def test_a_forged_sender_is_caught_by_its_kernel_pid(chan_dir):
    """A raw socket that joins the mesh by hand (no flock, its own hello) and writes frames
    whose origin field is the controller's node id: the receiver names the kernel's pid."""
    path = str(chan_dir / "f")
    with MeshBus(path, node_name="sim") as sim, MeshBus(path, node_name="controller") as ctl:
        ctl.send(msg(0x110, b"real"))
        real = sim.recv(5)
        assert (real.sender.node_id, real.sender.pid, real.sender.name) == (ctl.node_id, os.getpid(), "controller")
        for how in ("fresh", "same_id"):
            forger = subprocess.Popen(node_cmd("forger", path, sim.node_id, ctl.node_id, how),
                                      stdout=subprocess.PIPE, stdin=subprocess.PIPE)
            try:
                assert forger.stdout.readline().strip() == b"sent"
                got = sim.recv(1)
                if how == "fresh":  # a node of its own: named, but with its pid, not the controller's
                    assert got is not None and bytes(got.data) == b"forged"
                    assert got.sender.name == "controller" and got.sender.pid == forger.pid
                    assert got.sender.node_id != ctl.node_id and sim.peers[ctl.node_id].pid == os.getpid()
                else:  # posing as the controller's node id: refused, nothing delivered
                    assert got is None
            finally:
                forger.stdin.close()
                forger.wait(10)
        ctl.send(msg(0x110, b"again"))
        after = sim.recv(5)
        assert bytes(after.data) == b"again" and after.sender.pid == os.getpid()

def test_a_second_sim_is_refused_while_the_first_lives_in_another_process(chan_dir):
    path = str(chan_dir / "sim")
    code = ("import sys; sys.path.insert(0, sys.argv[2]); from hil.canbus.mesh import MeshBus; "
            "b = MeshBus(sys.argv[1], node_name='sim', claim=True); print('joined', flush=True); sys.stdin.read()")
    first = subprocess.Popen([sys.executable, "-c", code, path, str(ROOT)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert first.stdout.readline().strip() == b"joined"
        with pytest.raises(ChannelBusyError, match=rf"already has a 'sim' node \(pid {first.pid}\)"):
            MeshBus(path, node_name="sim", claim=True)
        first.kill()
        first.wait()
        with MeshBus(path, node_name="sim", claim=True) as again:  # the dead holder's claim is gone
            assert again.node_id
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()

def test_a_claimed_name_is_exclusive_while_its_holder_lives(chan_dir):
    path = str(chan_dir / "c")
    with MeshBus(path, node_name="sim", claim=True):
        with pytest.raises(ChannelBusyError, match="sim"):
            MeshBus(path, node_name="sim", claim=True)
        with MeshBus(path, node_name="sim"):  # a name alone is not a claim
            pass
    with MeshBus(path, node_name="sim", claim=True):  # free again once it left
        pass

# -- python-can's own tools: passive listeners ---------------------------------
def test_can_logger_records_every_frame_as_a_passive_listener(chan_dir, tmp_path):
    chan = str(chan_dir / "tools")
    asc = tmp_path / "bus.asc"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
    sent = FRAMES[:6] + [msg(0x400 + i, i.to_bytes(2, "little")) for i in range(300)]
    with MeshBus(chan) as tx:
        logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "ddmr_mesh", "-c", chan, "-f", str(asc)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
        try:
            line = logger.stdout.readline()
            assert line.startswith("Connected to MeshBus"), line + logger.stderr.read()
            for m in sent:
                tx.send(m)
            time.sleep(2.0)  # its writer buffers: what it has is seen once it stops; 306 frames take ms to read
        finally:
            logger.send_signal(signal.SIGINT)
            logger.wait(timeout=30)
    logged = list(can.ASCReader(str(asc)))
    assert len(logged) == len(sent)
    for got, want in zip(logged, sent):
        assert got.equals(want, timestamp_delta=None, check_channel=False, check_direction=False), f"{got} != {want}"

# -- bad input: clear errors -------------------------------------------------
def test_a_file_that_is_not_a_channel_is_refused_by_name(chan_dir):
    (chan_dir / "junk.mesh").write_bytes(b"not a table")
    (chan_dir / "dir.mesh").mkdir()
    try:
        with pytest.raises(ChannelPathError, match=r"junk\.mesh.*not the .* bytes of a mesh channel"):
            MeshBus(str(chan_dir / "junk"))
        with pytest.raises(ChannelPathError, match=r"dir\.mesh"):
            MeshBus(str(chan_dir / "dir"))
    finally:
        (chan_dir / "junk.mesh").unlink()
        (chan_dir / "dir.mesh").rmdir()

def test_the_python_and_compiled_frame_decoders_give_the_same_frames(chan_dir, monkeypatch):
    path = str(chan_dir / "c")
    got = {}
    for mode in ("on", "off"):
        monkeypatch.setenv("DDMR_HIL_NATIVE", mode)
        with MeshBus(path, node_name="tx", receive_own_messages=True) as tx, MeshBus(path) as rx:
            assert (rx._can_frames is None) == (mode == "off")
            tx.send_many(FRAMES[:6])
            frames = [rx.recv(5) for _ in range(6)] + [tx.recv(5) for _ in range(6)]
            got[mode] = [(m.arbitration_id, bytes(m.data), m.dlc, m.is_rx, m.is_fd, m.is_remote_frame,
                          m.is_extended_id, m.is_error_frame, m.bitrate_switch, m.error_state_indicator,
                          m.sender.name, type(m).__name__) for m in frames]
    assert got["on"] == got["off"] and len(got["on"]) == 12

def _frame_fields(m: can.Message) -> tuple:
    """Every field of a delivered frame but its timestamp (the bus time differs run to run)."""
    return (type(m).__name__, m.arbitration_id, bytes(m.data), type(m.data).__name__, m.dlc, m.is_rx, m.is_fd,
            m.is_remote_frame, m.is_extended_id, m.is_error_frame, m.bitrate_switch, m.error_state_indicator,
            m.channel, m.sender.node_id, m.sender.pid, m.sender.name)

def _mesh_traffic(path: str, modes: dict[str, str], monkeypatch) -> dict:
    """The same traffic among four nodes, each on the frame path ``modes`` gives it ("on": C, "off":
    Python): what each delivered, in order, and the table's bytes before anyone leaves."""
    def node(name, **kw):
        monkeypatch.setenv("DDMR_HIL_NATIVE", modes[name])
        bus = MeshBus(path, node_name=name, **kw)
        assert (bus._native is None) == (modes[name] == "off")
        return bus

    got: dict = {}
    t0 = time.time()
    with node("a", receive_own_messages=True) as a, node("b") as b, node("c") as c, node("s", send_only=True) as s:
        buses = {"a": a, "b": b, "c": c}
        frames = {k: [] for k in buses}

        def read_all():
            for k, bus in buses.items():
                m = bus.recv(0.5)
                while m is not None:
                    frames[k].append(m)
                    m = bus.recv(0.05)

        a.send(FRAMES[0])
        b.send(FRAMES[1])
        with c._io_lock:  # b's record (a later number) read first: it waits in the reorder heap for a's
            assert c._read_one(c._by_id[b.node_id]) is not None
            heaped = len(c._heap)
        s.send(FRAMES[2])
        a.send_many(FRAMES)
        b.send_many([msg(0x400 + i, bytes([i] * 8)) for i in range(64)])  # a whole record
        c.send(FRAMES[4])
        read_all()
        for i in range(20):  # round trips, as the bench's
            (a if i % 2 else b).send(msg(0x500 + i, SEQ.pack(i)))
            s.send(msg(0x600 + i, bytes([i])))
            read_all()
        got["table"] = bytes(a._map)
        got["state"] = [(bus._expected, bus.skipped, bus.send_waits, len(bus._heap), sorted(bus.peers))
                        for bus in buses.values()]
    t1 = time.time()
    for k, ms in frames.items():
        stamps = [m.timestamp for m in ms]
        assert stamps == sorted(stamps) and t0 <= stamps[0] and stamps[-1] <= t1, k  # the bus time, in bus order
    got["frames"] = {k: [_frame_fields(m) for m in ms] for k, ms in frames.items()}
    got["heaped"] = heaped
    return got

def test_the_c_and_python_frame_paths_deliver_the_same_frames_and_table(chan_dir, monkeypatch):
    """mesh_native.c against its Python twin: every node in C, every node in Python, and a mix
    (each path's records read by the other), the same traffic: the same frames (all fields,
    the sender's too) in the same order to every node, the same table, the same counters."""
    try:
        monkeypatch.setenv("DDMR_HIL_NATIVE", "on")
        mesh_mod.native()
    except Exception as e:  # no compiler: nothing to compare with
        pytest.skip(f"the C frame path cannot be built here: {e}")
    names = ("a", "b", "c", "s")
    runs = {"python": dict.fromkeys(names, "off"), "c": dict.fromkeys(names, "on"),
            "mixed": {"a": "on", "b": "off", "c": "on", "s": "off"},
            "mixed2": {"a": "off", "b": "on", "c": "off", "s": "on"}}
    # one channel, opened anew each run (the last node to leave removed its files)
    got = {run: _mesh_traffic(str(chan_dir / "c"), modes, monkeypatch) for run, modes in runs.items()}
    ref = got["python"]
    assert ref["heaped"] == 1 and len(ref["frames"]["a"]) > 100 and len(ref["frames"]["c"]) > 100
    for run in runs:
        assert got[run]["frames"] == ref["frames"], run
        assert got[run]["table"] == ref["table"], run
        assert got[run]["state"] == ref["state"], run
        assert got[run]["heaped"] == ref["heaped"], run

def test_the_c_encoder_gives_the_python_encoders_bytes_or_leaves_the_frame_to_it(chan_dir, monkeypatch):
    """mesh_native.c's encode against UnixSocketBus._encode on random frames, valid and not: the
    same 80 bytes, or None where _encode raises (its error, with the values, is then the one seen)."""
    import random

    monkeypatch.setenv("DDMR_HIL_NATIVE", "on")
    try:
        nat = mesh_mod.native()
    except Exception as e:
        pytest.skip(f"the C frame path cannot be built here: {e}")
    rng = random.Random(13)
    with MeshBus(str(chan_dir / "c")) as bus, MeshBus(str(chan_dir / "c"), fd=False) as classic:
        checked = refused = 0
        for i in range(5000):
            m = can.Message(check=False)
            m.is_extended_id = rng.random() < 0.5
            m.arbitration_id = rng.choice([rng.randrange(0, 0x800), rng.randrange(0, 0x20000000), -1, 0x800,
                                           0x20000000, 0x1FFFFFFF, 0x7FF])
            m.is_fd = rng.random() < 0.3
            m.is_remote_frame = rng.random() < 0.15
            m.is_error_frame = rng.random() < 0.1
            m.bitrate_switch, m.error_state_indicator = rng.random() < 0.5, rng.random() < 0.5
            m.dlc = rng.choice([0, 3, 8, 9, -1])
            n = rng.choice([0, 1, 7, 8, 9, 12, 13, 64, 65])
            m.data = rng.choice([bytearray, bytes])(rng.randbytes(n)) if rng.random() < 0.95 else None
            for node in (bus, classic):
                try:
                    want = node._encode(m)
                except FrameError:
                    want = None
                    refused += 1
                assert nat.encode(m, node._fd_allowed) == want, (i, m, node._fd_allowed)
                checked += 1
        assert refused > 1000 and checked - refused > 1000  # both kinds were met

# -- node processes ---------------------------------------------------------
def _forge(chan: str, target: int, victim: int, how: str) -> int:
    """Connect to node ``target`` by hand and send it a frame that says it comes from ``victim``."""
    import mmap

    table = mesh_mod.mesh_file(chan)
    with open(table, "r+b") as f:
        mp = mmap.mmap(f.fileno(), mesh_mod.TABLE_SIZE)
    seq = mesh_mod.SEQ.unpack_from(mp, 8)[0]  # a number the channel gave out: the receiver cannot tell
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sock.connect(f"{table}.{target}")
    nid = victim if how == "same_id" else 4242
    sock.send(mesh_mod.HELLO.pack(mesh_mod.MAGIC, nid, 0, b"controller"))
    frame = mesh_mod.FRAME.pack(time.time(), victim, 0, 6, 0x110, b"forged".ljust(64, b"\0"))
    try:
        sock.send(mesh_mod.SEQ.pack(seq) + frame)
    except OSError:
        pass
    print("sent", flush=True)
    sys.stdin.read()
    return 0

def _node_main(argv: list[str]) -> int:
    role, chan = argv[0], argv[1]
    if role == "stream":
        bus = MeshBus(chan)
        print("joined", flush=True)
        i = 0
        while True:
            bus.send(msg(BASE_ID, SEQ.pack(i)))
            i += 1
    if role == "hold":
        bus = MeshBus(chan)
        import fcntl

        fcntl.flock(bus._fd, fcntl.LOCK_EX)
        print("holding", flush=True)
        time.sleep(600)
        return 0
    if role == "forger":
        return _forge(chan, int(argv[2]), int(argv[3]), argv[4])
    if role == "sleeper":
        bus = MeshBus(chan)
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
    bus = MeshBus(chan)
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

