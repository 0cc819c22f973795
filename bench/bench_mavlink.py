"""MAVLink link costs over loopback UDP: pose encode/send/decode, one send_state, loss.

All in one process on one machine: absolute numbers move with load, the
ratios to the baselines less so.
"""
from __future__ import annotations

import math
import subprocess
import sys
import time

from hil.mavlink import (GroundStationLink, ParamTable, PoseReceiver, PoseSender, decode_pose,
                         encode_pose, mavlink2)

N = 5000
KEY = bytes(range(32))


def _per_call_us(fn, n: int = N) -> float:
    t0 = time.perf_counter()
    for k in range(n):
        fn(k)
    return (time.perf_counter() - t0) / n * 1e6


def _pose_args(k: int):
    t = k * 0.01
    return t, 2.0 * math.cos(0.15 * t), 2.0 * math.sin(0.15 * t), 0.15 * t + math.pi / 2, 0.3, 0.15


# The echo process: receives N poses, sends each back (a controller stand-in).
_ECHO = """
import sys
from hil.mavlink import PoseReceiver, PoseSender
rx = PoseReceiver("udpin:127.0.0.1:0")
print(rx.local_address[1], flush=True)
back = PoseSender(f"udpout:127.0.0.1:{sys.stdin.readline().strip()}", sysid=2)
for _ in range(int(sys.argv[1])):
    back.send(*rx.recv(timeout=10.0))
print(rx.lost, flush=True)
"""


def _cross_process(n: int = 3000) -> list[dict]:
    child = subprocess.Popen([sys.executable, "-c", _ECHO, str(n)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        port = int(child.stdout.readline())
        with PoseReceiver("udpin:127.0.0.1:0") as rx, PoseSender(f"udpout:127.0.0.1:{port}") as tx:
            child.stdin.write(f"{rx.local_address[1]}\n")
            child.stdin.flush()
            t0 = time.perf_counter()
            for k in range(n):
                args = _pose_args(k)
                tx.send(*args)
                rx.recv(timeout=10.0, at_time=args[0])
            us = (time.perf_counter() - t0) / n * 1e6
            lost = rx.lost + int(child.stdout.readline())
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return [
        dict(name="mavlink.pose.xproc_round_trip", value=us, unit="us",
             what="pose sent to another process and echoed back, lockstep (two ODOMETRY hops)",
             baseline="mavlink.pose.lockstep_send_recv"),
        dict(name="mavlink.pose.xproc_lost", value=float(lost), unit="frames",
             what=f"sequence gaps over {n} cross-process round trips (both directions)"),
    ]


def _native_figures() -> list[dict]:
    """pack_pose/unpack_pose per call: the struct path (Python) and the compiled one (baseline: Python)."""
    from hil.mavlink.pose_link import ODOMETRY_WIRE, odometry_wire, pack_pose, unpack_pose

    try:
        native = odometry_wire(native=True)
    except Exception:  # noqa: BLE001 - no compiler or DDMR_HIL_NATIVE=off: Python only
        native = None
    figs = []
    buf = pack_pose(1, 1, 197, *_pose_args(7))
    for label, wire in (("python", ODOMETRY_WIRE), ("native", native)):
        if wire is None or (label == "native" and wire is ODOMETRY_WIRE):
            continue
        pack_us = _per_call_us(lambda k: pack_pose(k & 0xFF, 1, 197, *_pose_args(k), wire))
        unpack_us = _per_call_us(lambda k: unpack_pose(buf, wire))
        base = {"baseline": "mavlink.pose.pack.python"} if label == "native" else {}
        figs.append(dict(name=f"mavlink.pose.pack.{label}", value=pack_us, unit="us",
                         what=f"pack_pose: one pose to its ODOMETRY frame, {label} path", **base))
        base = {"baseline": "mavlink.pose.unpack.python"} if label == "native" else {}
        figs.append(dict(name=f"mavlink.pose.unpack.{label}", value=unpack_us, unit="us",
                         what=f"unpack_pose: one ODOMETRY frame to its pose, {label} path", **base))
    return figs


def run() -> list[dict]:
    figs: list[dict] = []

    mav = mavlink2.MAVLink(None, 1, 197)
    encode_us = _per_call_us(lambda k: encode_pose(mav, *_pose_args(k)))
    figs.append(dict(name="mavlink.pose.encode", value=encode_us, unit="us",
                     what="encode_pose: build + pack one ODOMETRY, no socket"))

    figs += _native_figures()

    frames = [encode_pose(mav, *_pose_args(k)) for k in range(N)]
    parser = mavlink2.MAVLink(None, 255, 0)
    parse_us = _per_call_us(lambda k: decode_pose(parser.parse_char(frames[k])))
    figs.append(dict(name="mavlink.pose.parse_decode", value=parse_us, unit="us",
                     what="pymavlink parse of one ODOMETRY frame + decode_pose, no socket"))

    with PoseReceiver("udpin:127.0.0.1:0") as rx, \
            PoseSender(f"udpout:127.0.0.1:{rx.local_address[1]}") as tx:
        # Lockstep: each pose is sent, then received before the next one.
        def lockstep(k):
            args = _pose_args(k)
            tx.send(*args)
            rx.recv(timeout=2.0, at_time=args[0])
        rt_us = _per_call_us(lockstep)
        figs.append(dict(name="mavlink.pose.lockstep_send_recv", value=rt_us, unit="us",
                         what="PoseSender.send + PoseReceiver.recv of the same pose (one process)",
                         baseline="mavlink.pose.encode"))
        figs.append(dict(name="mavlink.pose.lockstep_lost", value=float(rx.lost), unit="frames",
                         what=f"sequence gaps in {N} lockstep poses over loopback UDP"))

        send_us = _per_call_us(lambda k: tx.send(*_pose_args(k)))
        figs.append(dict(name="mavlink.pose.encode_send", value=send_us, unit="us",
                         what="PoseSender.send: encode + sendto one ODOMETRY on loopback UDP",
                         baseline="mavlink.pose.encode"))
        rx.endpoint._drain()  # the back-to-back sends above overflowed the socket buffer: discard
        # Receive cost: batches small enough for the socket buffer, sent, then drained.
        batch, rounds, got, spent = 100, 50, 0, 0.0
        for r in range(rounds):
            for k in range(batch):
                tx.send(*_pose_args(k))
            rx.endpoint._wait_readable(1.0)
            time.sleep(0.002)  # let the batch land: the timed part is the reading only
            before = rx.poses_received
            t0 = time.perf_counter()
            rx._pump()
            spent += time.perf_counter() - t0
            got += rx.poses_received - before
        figs.append(dict(name="mavlink.pose.recv_decode", value=spent / max(got, 1) * 1e6, unit="us",
                         what="PoseReceiver: recvfrom + parse + decode per queued pose",
                         baseline="mavlink.pose.parse_decode"))
        figs.append(dict(name="mavlink.pose.batch_lost_pct", value=100.0 * (batch * rounds - got) / (batch * rounds),
                         unit="%", what=f"poses not read back from {rounds} batches of {batch} sent back to back"))
        # Burst: how many unread poses the receiving socket holds before dropping.
        burst = 2000
        for k in range(burst):
            tx.send(*_pose_args(k))
        time.sleep(0.05)
        before = rx.poses_received
        rx._pump()
        held = rx.poses_received - before
        figs.append(dict(name="mavlink.pose.burst_held", value=float(held), unit="frames",
                         what=f"unread poses the socket held of {burst} sent back to back (default buffer; "
                              "the rest are dropped; lockstep never queues more than one)"))

    figs += _cross_process()

    with PoseReceiver("udpin:127.0.0.1:0") as gcs_sink:
        port = gcs_sink.local_address[1]
        named = {"err_pos": 0.01, "s_v": -0.002, "s_w": 0.003}
        with GroundStationLink(f"udpout:127.0.0.1:{port}", params=ParamTable({"K1": 1.5})) as link:
            state_us = _per_call_us(lambda k: link.send_state(*_pose_args(k), named))
            hb_us = _per_call_us(lambda k: link.send_heartbeat(), 1000)
            poll_us = _per_call_us(lambda k: link.poll(), 2000)
            gcs_sink.endpoint._drain()
        with GroundStationLink(f"udpout:127.0.0.1:{port}", signing_key=KEY) as signed:
            signed_us = _per_call_us(lambda k: signed.send_state(*_pose_args(k), named), 2000)
            gcs_sink.endpoint._drain()
    figs += [
        dict(name="mavlink.gcs.send_state", value=state_us, unit="us",
             what="GroundStationLink.send_state: LOCAL_POSITION_NED, ATTITUDE, 3 NAMED_VALUE_FLOAT, SYS_STATUS",
             baseline="mavlink.pose.encode_send"),
        dict(name="mavlink.gcs.send_state_signed", value=signed_us, unit="us",
             what="the same with MAVLink 2 signing", baseline="mavlink.gcs.send_state"),
        dict(name="mavlink.gcs.heartbeat", value=hb_us, unit="us", what="one HEARTBEAT"),
        dict(name="mavlink.gcs.poll_idle", value=poll_us, unit="us",
             what="GroundStationLink.poll with nothing to read"),
    ]
    return figs


if __name__ == "__main__":
    for f in run():
        print(f"{f['name']:40s} {f['value']:10.3f} {f['unit']:6s} {f['what']}")
