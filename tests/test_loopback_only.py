"""Every MAVLink socket binds loopback unless the user asks for another address (issue 14, item 1).

A `udpout:` link left to the kernel binds 0.0.0.0 on its first send: anyone who
can reach this machine's network address could then send it a COMMAND_LONG arm
or a PARAM_SET. The test sends those from this machine's own non-loopback
address (to this machine: no traffic leaves it) and checks that nothing arrives.
"""
from __future__ import annotations

import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest

from hil.mavlink import GroundStationLink, ParamTable, PoseSender, mavlink2
from pymavlink import mavutil


def _own_non_loopback_address() -> str | None:
    """This machine's address toward other hosts, found without sending anything."""
    candidates = []
    try:
        candidates += [ai[4][0] for ai in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)]
    except OSError:
        pass
    for probe in ("10.255.255.255", "192.0.2.255", "172.31.255.255"):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.connect((probe, 9))  # UDP connect: a route look-up, no datagram sent
            candidates.append(s.getsockname()[0])
        except OSError:
            pass
        finally:
            s.close()
    for a in candidates:
        if not a.startswith("127.") and a != "0.0.0.0":
            return a
    return None


EXTERNAL = _own_non_loopback_address()
needs_external = pytest.mark.skipif(EXTERNAL is None, reason="this machine has no non-loopback IPv4 address")


def _wait_for(gcs, msg_type, timeout=3.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = gcs.recv_match(type=msg_type, blocking=True, timeout=0.1)
        if m is not None:
            return m
    raise AssertionError(f"no {msg_type} within {timeout} s")


def test_gcs_link_binds_loopback_and_ignores_commands_sent_to_the_network_address():
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    port = gcs.port.getsockname()[1]
    applied = {}
    link = GroundStationLink(f"udpout:127.0.0.1:{port}", params=ParamTable({"K1": 1.5}, applied.__setitem__),
                             on_arm=lambda arm: True)
    try:
        link.send_heartbeat()
        _wait_for(gcs, "HEARTBEAT")
        host, link_port = link.local_address
        if EXTERNAL is not None:
            attacker = mavutil.mavlink_connection(f"udpout:{EXTERNAL}:{link_port}", source_system=255,
                                                  source_component=190)
            attacker.port.bind((EXTERNAL, 0))
            attacker.mav.command_long_send(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            attacker.mav.param_set_send(1, 1, b"K1", 9.0, mavlink2.MAV_PARAM_TYPE_REAL32)
            attacker.close()
        # a barrier from the real ground station: once it is answered, everything before is handled
        gcs.mav.param_request_read_send(1, 1, b"K1", -1)
        deadline = time.monotonic() + 3.0
        answered = False
        while time.monotonic() < deadline and not answered:
            link.poll()
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.05)
            answered = m is not None
        assert answered
        assert not link.armed
        assert applied == {}
        assert link.messages_received.get("COMMAND_LONG", 0) == 0
        assert host == "127.0.0.1"
    finally:
        link.close()
        gcs.close()


def test_pose_sender_binds_loopback():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = PoseSender(f"udpout:127.0.0.1:{rx.getsockname()[1]}")
    try:
        tx.send(0.0, 1.0, 2.0, 0.5, 0.0, 0.0)
        assert rx.recv(1024)
        assert tx.endpoint.local_address[0] == "127.0.0.1"
    finally:
        tx.close()
        rx.close()


@needs_external
def test_remote_link_stays_possible_when_asked():
    # allow_remote with a non-loopback destination: no loopback bind (it could not reach it)
    tx = PoseSender(f"udpout:{EXTERNAL}:9", allow_remote=True)
    try:
        assert tx.endpoint.local_address[0] != "127.0.0.1"
    finally:
        tx.close()
