"""The default bus tells receivers who sent each frame, and a name can be claimed (issue 14, items 2-3).

CAN frames carry no sender, so on a real bus any node can send any id. The
default bus's broker knows which socket each frame came from: it tells every
node the sender's node id, its pid (from the kernel, SO_PEERCRED) and the name
the node gave, so a receiver can tell the controller's TorqueCommand from a
forged one. Both brokers, C and Python, behave the same.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

import can
import pytest

from test_canbus_socket import broker_kind, chan_dir  # noqa: F401  (fixtures: every test on both brokers)

from hil.canbus.unix_socket import ChannelBusyError, ChannelPathError, Frame, NodeInfo, UnixSocketBus

INTRUDER = textwrap.dedent("""
    import sys, can
    from hil.canbus.unix_socket import UnixSocketBus
    bus = UnixSocketBus(sys.argv[1], node_name="controller")   # it may call itself anything
    print("joined", flush=True)
    sys.stdin.readline()
    bus.send(can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False))
    sys.stdin.readline()
    bus.shutdown()
""")


def test_each_frame_carries_its_true_sender(chan_dir):
    path = str(chan_dir / "s")
    with UnixSocketBus(path, node_name="sim") as sim, UnixSocketBus(path, node_name="controller",
                                                                    receive_own_messages=True) as ctl:
        ctl.send(can.Message(arbitration_id=0x110, data=b"\1" * 8, is_extended_id=False))
        got = sim.recv(5)
        assert isinstance(got, Frame) and isinstance(got, can.Message)
        assert got.sender == NodeInfo(ctl.node_id, __import__("os").getpid(), "controller")
        assert ctl.recv(5).sender.node_id == ctl.node_id  # its own echo names it too
        proc = subprocess.Popen([sys.executable, "-c", INTRUDER, path], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "joined"
            proc.stdin.write("\n")
            proc.stdin.flush()
            forged = sim.recv(5)
            assert forged.arbitration_id == 0x110
            # same name, but not the same node: the pid is the kernel's, not the node's word
            assert forged.sender.name == "controller" and forged.sender.pid == proc.pid
            assert forged.sender.node_id not in (sim.node_id, ctl.node_id)
            assert sim.peers[forged.sender.node_id].pid == proc.pid
        finally:
            proc.stdin.write("\n")
            proc.stdin.close()
            proc.wait(10)


def test_a_claimed_name_is_refused_to_a_second_node_until_it_leaves(chan_dir):
    path = str(chan_dir / "c")
    first = UnixSocketBus(path, node_name="sim", claim=True)
    try:
        with UnixSocketBus(path, node_name="sim"):  # without a claim: a name is only a label
            pass
        with pytest.raises(ChannelBusyError, match=r"already has a 'sim' node \(pid \d+\)"):
            UnixSocketBus(path, node_name="sim", claim=True)
        assert issubclass(ChannelBusyError, ChannelPathError)  # the CLI's "your input" family: exit 2
        with UnixSocketBus(path, node_name="logger", claim=True):  # another name is free
            pass
    finally:
        first.shutdown()
    with UnixSocketBus(path, node_name="sim", claim=True) as again:  # free once the holder left
        assert again.node_id


def test_python_can_bus_keeps_working_with_sender_info(chan_dir):
    path = str(chan_dir / "p")
    with can.Bus(interface="ddmr_socket", channel=path, senders=True) as a, UnixSocketBus(path) as b:
        b.send(can.Message(arbitration_id=0x7, data=b"x", is_extended_id=False))
        m = a.recv(5)
        assert m.arbitration_id == 0x7 and m.sender.node_id == b.node_id and m.sender.name == ""
        a.send(can.Message(arbitration_id=0x8, data=b"y", is_extended_id=False))
        assert b.recv(5).sender is None  # b did not ask: frames only, as python-can's tools expect
