"""ddmr-hil run --foxglove: foxglove-sdk's WebSocket server, checked with a plain WebSocket client
speaking the published protocol: advertise -> subscribe -> messageData.

The protocol's subprotocol name was foxglove.websocket.v1; servers of foxglove-sdk (and
foxglove_bridge 3.x) accept only its new name, foxglove.sdk.v1, for the same messages
(foxglove/ros-foxglove-bridge#383). The client offers both, as Foxglove's app does."""
from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from websockets.sync.client import connect

from hil.foxglove_live import FoxgloveLive, parse_address
from logs.recorder import Recorder
from logs.scene import FoxgloveTopics
from logs.topics import FOXGLOVE_ROBOT_POSE, PLANT_STATE

REPO = Path(__file__).resolve().parents[1]
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # binary opcode: subscription id (u32), log time (u64), payload


def _advertised(ws, topics: set[str], timeout: float = 10.0) -> dict[str, dict]:
    """The channels the server advertises, by topic, until every one of ``topics`` was seen."""
    seen: dict[str, dict] = {}
    deadline = time.monotonic() + timeout
    while not topics <= set(seen):
        frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "advertise":
                seen.update({c["topic"]: c for c in msg["channels"]})
    return seen


def test_a_subscribed_client_receives_the_pose_messages_of_the_log(tmp_path):
    live = FoxgloveLive("127.0.0.1", 0)
    path = tmp_path / "run.mcap"
    received: list[tuple[int, bytes]] = []
    try:
        rec = Recorder(path, sinks=[live])
        write = FoxgloveTopics(rec)
        step = [0]

        def one_step():
            t = step[0] * 0.01
            write(PLANT_STATE, t, {"t": t, "x": 1.0 + 0.01 * step[0], "y": -0.5 * t, "psi": 0.1 * step[0], "v": 0.3})
            step[0] += 1

        one_step()  # the channels exist (and are advertised) from their first message on
        with connect(f"ws://127.0.0.1:{live.port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            channels = _advertised(ws, {FOXGLOVE_ROBOT_POSE, PLANT_STATE})
            pose = channels[FOXGLOVE_ROBOT_POSE]
            assert (pose["encoding"], pose["schemaName"]) == ("protobuf", "foxglove.PoseInFrame")
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": pose["id"]}]}))
            deadline = time.monotonic() + 20
            while len(received) < 50 and time.monotonic() < deadline:
                one_step()  # messages sent before the server took the subscription are not for us
                try:
                    while True:
                        frame = ws.recv(timeout=0.005)
                        if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                            sub, log_ns = struct.unpack_from("<IQ", frame, 1)
                            assert sub == 7
                            received.append((log_ns, frame[13:]))
                except TimeoutError:
                    pass
        rec.close()
    finally:
        live.close()
    assert len(received) >= 50
    with open(path, "rb") as f:
        logged = {m.log_time: m.data for _, _, m in make_reader(f).iter_messages(topics=[FOXGLOVE_ROBOT_POSE])}
    for log_ns, payload in received:
        assert logged[log_ns] == payload  # the same bytes as the log's message at that time


def test_parse_address():
    assert parse_address(None) == ("127.0.0.1", 8765)
    assert parse_address("") == ("127.0.0.1", 8765)
    assert parse_address("9000") == ("127.0.0.1", 9000)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    for bad in ("x", "1:2:x", "70000"):
        with pytest.raises(ValueError, match="--foxglove"):
            parse_address(bad)


def test_run_with_foxglove_serves_and_exits(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(REPO / "scenarios" / "circle.toml"),
                           "--in-process", "--duration", "0.5", "--no-report", "--out", str(tmp_path),
                           "--foxglove", "127.0.0.1:0"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "foxglove: live on ws://127.0.0.1:" in proc.stderr
    bad = subprocess.run([sys.executable, "-m", "hil.cli", "run", "x.toml", "--foxglove", "abc"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--foxglove 'abc'" in bad.stderr and "Traceback" not in bad.stderr
