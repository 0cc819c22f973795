"""One spec string opens any bus: parsing, errors, and real exchanges on every bus this machine can run."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import can
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from test_canbus_socketcan import _vcan0_missing  # noqa: E402
from hil.canbus.spec import STANDALONE_BUS, SCHEMES, BusSpec, BusSpecError, open_bus, parse_bus_spec  # noqa: E402
from hil.canbus.unix_socket import UnixSocketBus  # noqa: E402


# -- parsing ------------------------------------------------------------------
@pytest.mark.parametrize("spec, expected", [
    ("socket:/run/user/1000/ddmr/can0", BusSpec("socket", "ddmr_socket", "/run/user/1000/ddmr/can0")),
    ("socket:ddmr0", BusSpec("socket", "ddmr_socket", "ddmr0")),
    ("socketcan:vcan0", BusSpec("socketcan", "socketcan", "vcan0")),
    ("socketcan:can0", BusSpec("socketcan", "socketcan", "can0")),
    ("remote:ws://127.0.0.1:54701", BusSpec("remote", "remote", "ws://127.0.0.1:54701")),
    ("remote:127.0.0.1:54701", BusSpec("remote", "remote", "ws://127.0.0.1:54701")),
    ("udp_multicast:239.74.163.2", BusSpec("udp_multicast", "udp_multicast", "239.74.163.2", {"port": 43113})),
    ("udp_multicast:239.74.163.2:5000", BusSpec("udp_multicast", "udp_multicast", "239.74.163.2", {"port": 5000})),
    ("udp_multicast:[ff15::5]:5001", BusSpec("udp_multicast", "udp_multicast", "ff15::5", {"port": 5001})),
    ("udp_multicast:ff15::5", BusSpec("udp_multicast", "udp_multicast", "ff15::5", {"port": 43113})),
    ("virtual:test", BusSpec("virtual", "virtual", "test")),
])
def test_parse_known_schemes(spec, expected):
    parsed = parse_bus_spec(spec)
    assert parsed == expected
    assert parse_bus_spec(str(parsed)) == parsed  # the canonical text parses back to the same spec


def test_default_bus_is_the_socket_bus():
    assert parse_bus_spec(STANDALONE_BUS).interface == "ddmr_socket"


@pytest.mark.parametrize("spec, words", [
    ("can0", ("'can0'", "no scheme", "socket:")),
    ("nosuchcan:0", ("'nosuchcan'", "unknown scheme", *(f"{s}:" for s in SCHEMES), "pcan", "kvaser")),
    ("pcan:", ("nothing after", "'pcan'")),
    ("pcan:PCAN_USBBUS1?bitrate", ("'bitrate'", "KEY=VALUE")),
    ("pcan:PCAN_USBBUS1?1x=2", ("'1x=2'", "KEY=VALUE")),
    ("socket:", ("'socket:'", "nothing after")),
    ("socketcan:not an interface", ("'not an interface'", "network interface")),
    ("socketcan:waytoolonginterfacename", ("waytoolong",)),
    ("remote:ws://127.0.0.1", ("no port",)),
    ("remote:ws://127.0.0.1:99999", ("port", "0..65535")),
    ("remote:http://127.0.0.1:54701", ("'http'", "ws or wss")),
    ("udp_multicast:10.0.0.1", ("10.0.0.1", "not a multicast group")),
    ("udp_multicast:hostname", ("'hostname'", "not an IP address")),
    ("udp_multicast:239.74.163.2:0", ("port '0'", "1..65535")),
    ("udp_multicast:239.74.163.2:x", ("port 'x'",)),
    ("udp_multicast:[ff15::5", ("']'",)),
])
def test_bad_specs_say_what_is_wrong(spec, words):
    with pytest.raises(BusSpecError) as err:
        parse_bus_spec(spec)
    assert isinstance(err.value, ValueError)
    assert repr(spec) in str(err.value)
    for w in words:
        assert w in str(err.value)


def test_non_string_spec_is_refused():
    with pytest.raises(BusSpecError, match="string"):
        parse_bus_spec(None)  # type: ignore[arg-type]


# -- opening real buses -----------------------------------------------------
def _exchange(a: can.BusABC, b: can.BusABC, n: int = 20) -> None:
    """a sends n frames, b receives them in order; and back once."""
    for i in range(n):
        a.send(can.Message(arbitration_id=0x100 + i, data=i.to_bytes(4, "little"), is_extended_id=False))
    got = [b.recv(10) for _ in range(n)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x100 + i, i.to_bytes(4, "little")) for i in range(n)]
    b.send(can.Message(arbitration_id=0x7, data=b"back", is_extended_id=False))
    back = a.recv(10)
    assert back.arbitration_id == 0x7 and bytes(back.data) == b"back"


def test_open_socket_name_and_path(monkeypatch):
    d = Path(tempfile.mkdtemp(prefix="ddmrs-", dir="/tmp"))
    os.chmod(d, 0o700)
    try:
        monkeypatch.setenv("DDMR_CANBUS_DIR", str(d))
        with open_bus("socket:spec0") as a, open_bus(f"socket:{d}/spec0", receive_own_messages=True) as b:
            assert isinstance(a, UnixSocketBus) and a.path == d / "spec0" == b.path
            _exchange(a, b)
            echo = b.recv(5)  # b asked for its own frames: its reply comes back to it, marked as sent
            assert echo.arbitration_id == 0x7 and not echo.is_rx
        deadline = time.monotonic() + 10
        while list(d.iterdir()) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not list(d.iterdir())
    finally:
        shutil.rmtree(d, ignore_errors=True)


def test_open_virtual_and_own_messages():
    with open_bus("virtual:spec-test") as a, open_bus("virtual:spec-test") as b:
        _exchange(a, b)
        with open_bus("virtual:spec-test", receive_own_messages=True) as c:
            c.send(can.Message(arbitration_id=0x9, is_extended_id=False))
            assert c.recv(1).arbitration_id == 0x9  # echoed, as asked
            assert a.recv(1).arbitration_id == 0x9
            assert a.recv(0.05) is None and b.recv(1).arbitration_id == 0x9


def test_open_remote_through_python_can_remote_server():
    from hil.canbus.remote_hub import remote_hub

    with remote_hub() as spec:
        assert spec.startswith("remote:ws://127.0.0.1:")
        with open_bus(spec) as a, open_bus(spec) as b:
            _exchange(a, b)


def test_udp_multicast_refuses_own_messages_clearly():
    with pytest.raises(BusSpecError, match="receive_own_messages"):
        open_bus("udp_multicast:239.74.163.2", receive_own_messages=True)


_NETNS_SCRIPT = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {root!r})
    from hil.canbus.spec import open_bus
    import can
    a = open_bus("udp_multicast:239.74.163.2:43999")
    b = open_bus("udp_multicast:239.74.163.2:43999")
    got = []
    for i in range(20):
        a.send(can.Message(arbitration_id=0x100 + i, data=i.to_bytes(4, "little"), is_extended_id=False))
        m = b.recv(5)
        got.append(None if m is None else [m.arbitration_id, bytes(m.data).hex()])
    own = a.recv(0.2)
    a.shutdown(); b.shutdown()
    print(json.dumps({{"got": got, "own": own is not None}}))
""")


def test_open_udp_multicast_inside_a_private_network_namespace():
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare and ip (util-linux, iproute2) to make a loopback-only network namespace")
    probe = subprocess.run(["unshare", "-rn", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"user+network namespaces not permitted here: {probe.stderr.strip()}")
    # Loopback only: the namespace has no other interface, so no frame can leave it.
    shell = ("ip link set lo up && ip route add 224.0.0.0/4 dev lo && "
             f"exec {sys.executable} -c \"$0\"")
    res = subprocess.run(["unshare", "-rn", "sh", "-c", shell, _NETNS_SCRIPT.format(root=str(ROOT))],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["got"] == [[0x100 + i, i.to_bytes(4, "little").hex()] for i in range(20)]
    # python-can's udp_multicast cannot be asked for own frames, yet multicast loopback delivers them:
    # a node on this bus hears itself (documented in the spec table).
    assert out["own"] is True


_vcan0_usable = _vcan0_missing  # one probe for every SocketCAN test


@pytest.mark.socketcan
def test_open_socketcan_vcan0():
    why = _vcan0_usable()
    if why:
        pytest.skip(why)
    with open_bus("socketcan:vcan0") as a, open_bus("socketcan:vcan0") as b:
        _exchange(a, b)


@pytest.mark.parametrize("spec, expected", [
    ("pcan:PCAN_USBBUS1", BusSpec("pcan", "pcan", "PCAN_USBBUS1")),
    ("kvaser:0", BusSpec("kvaser", "kvaser", 0)),  # digit-only: an int, as python-can's tools make it
    ("pcan:PCAN_USBBUS1?bitrate=500000", BusSpec("pcan", "pcan", "PCAN_USBBUS1", {"bitrate": 500000})),
    ("slcan:/dev/ttyACM0?bitrate=500000&sleep_after_open=0.5&rtscts=true&tty_baudrate=115200",
     BusSpec("slcan", "slcan", "/dev/ttyACM0",
             {"bitrate": 500000, "sleep_after_open": 0.5, "rtscts": True, "tty_baudrate": 115200})),
    ("vector:1?app_name=My%20App", BusSpec("vector", "vector", 1, {"app_name": "My App"})),
    ("socket:robot0?connect_timeout=2.5", BusSpec("socket", "ddmr_socket", "robot0", {"connect_timeout": 2.5})),
    ("udp_multicast:239.74.163.2?ttl=2", BusSpec("udp_multicast", "udp_multicast", "239.74.163.2",
                                                 {"port": 43113, "ttl": 2})),
])
def test_any_python_can_interface_with_options(spec, expected):
    parsed = parse_bus_spec(spec)
    assert parsed == expected and parsed.options == expected.options
    again = parse_bus_spec(str(parsed))
    assert again == parsed and again.options == parsed.options


def test_bus_options_from_the_command_line_append_to_the_spec():
    from hil.canbus.spec import with_options

    spec = with_options("pcan:PCAN_USBBUS1", ["bitrate=500000", "fd=false"])
    assert spec == "pcan:PCAN_USBBUS1?bitrate=500000&fd=false"
    assert parse_bus_spec(spec).options == {"bitrate": 500000, "fd": False}
    assert with_options(spec, ["state=PASSIVE"]).endswith("&state=PASSIVE")
    with pytest.raises(BusSpecError, match="--bus-option 'bitrate'"):
        with_options("pcan:PCAN_USBBUS1", ["bitrate"])


def test_an_interface_that_cannot_open_names_itself_and_python_cans_message():
    # python-can's serial-port adapter on a device that does not exist: its own error, named
    with pytest.raises(BusSpecError) as err:
        open_bus("slcan:/dev/ddmr-no-such-tty?bitrate=500000")
    text = str(err.value)
    assert "python-can interface 'slcan' cannot open channel '/dev/ddmr-no-such-tty'" in text
    assert "ddmr-no-such-tty" in text.split("cannot open channel")[1].split(":", 1)[1]
