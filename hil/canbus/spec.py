"""One option chooses any CAN bus: ``--bus SCHEME:WHERE``.

=====================================  ==============================================================
spec                                   when to use it
=====================================  ==============================================================
``socket:NAME``, ``socket:/dir/PATH``  The default (``socket:ddmr0``). The project's own bus over
                                       Unix-domain sockets: any number of processes of one user on
                                       one machine, lossless, ordered, ~5x a raw socket round trip
                                       on one CPU (the broker's two hops). Each frame's sender is the
                                       kernel's (SO_PEERCRED): a forged TorqueCommand is caught.
                                       Needs nothing: no root, no kernel module, no network. A NAME
                                       lives in the per-user directory (``$DDMR_CANBUS_DIR``, else
                                       ``$XDG_RUNTIME_DIR/ddmr``, else ``/tmp/ddmr-<uid>``); a PATH's
                                       directory must have mode 0700.
``shm:NAME``, ``shm:/dir/PATH``        The same promises as ``socket:`` (lossless, one order, any
                                       number of nodes of one user, passive listeners) with no broker
                                       on the frame path: one shared-memory ring per channel
                                       (``NAME.shm`` and a FIFO per node in the same 0700 directory),
                                       the sender wakes the receivers itself. Needs a C compiler (its
                                       ring is C, built on first use); python-can interface
                                       ``ddmr_shm``. A separate channel from ``socket:`` of one name.
                                       ~2x a raw socket round trip. Not the default: a sender's
                                       identity is the one it wrote, so a same-user forger can pose
                                       as the controller (foreign-sender detection is advisory here).
``mesh:NAME``, ``mesh:/dir/PATH``      The same promises as ``socket:`` with no broker on the frame
                                       path and the kernel's senders: every node connected to every
                                       other by a Unix socket (``NAME.mesh`` and a socket per node
                                       in the same 0700 directory); a sender writes to each receiver
                                       itself, under the channel's flock (one order). Pure Python;
                                       python-can interface ``ddmr_mesh``. A separate channel from
                                       ``socket:`` of one name.
``socketcan:vcan0``, ``socketcan:can0`` Linux SocketCAN: ``vcan0`` to test against the kernel's
                                       virtual CAN, ``can0`` to face a real robot or ECU through a
                                       CAN adapter. Needs a kernel with AF_CAN (and root to create
                                       vcan0); not available in containers without it.
``remote:ws://127.0.0.1:54701``        python-can-remote's websocket hub (``python -m can_remote``):
                                       nodes on other machines, or a bus shared through a server
                                       that owns a real interface. Lossless, ~200 us a round trip.
``udp_multicast:239.74.163.2[:PORT]``  python-can's UDP multicast: nodes on several hosts of one LAN
                                       without a server. Needs routed multicast; may drop frames
                                       under load; a node hears its own frames (multicast
                                       loopback) and cannot be told not to.
``virtual:NAME``                       python-can's in-process bus: unit tests inside one process.
``INTERFACE:CHANNEL``                  Any other interface python-can can load, by its name in
                                       python-can's registry (``can.interfaces.BACKENDS``, which holds
                                       its built-in interfaces and every ``can.interface`` entry
                                       point): ``pcan:PCAN_USBBUS1``, ``kvaser:0``, ``slcan:/dev/ttyACM0``,
                                       ``gs_usb:0``, ``vector:0`` ... A digit-only channel is an int, as
                                       python-can's own tools make it.
=====================================  ==============================================================

Options. ``SPEC?KEY=VALUE&KEY=VALUE`` passes keyword arguments to the interface, e.g.
``pcan:PCAN_USBBUS1?bitrate=500000`` or ``slcan:/dev/ttyACM0?bitrate=500000&sleep_after_open=0.5``;
on the command line ``--bus-option bitrate=500000`` (repeatable) appends the same. Values are
read as python-can reads them (``can.util.cast_from_string``): ints, floats, ``true``/``false``,
else strings. ``remote:`` takes none (its URL keeps its own query).
"""
from __future__ import annotations

import errno
import ipaddress
import re
import urllib.parse
from dataclasses import dataclass, field
from typing import Any

import can
import can.interfaces
from can.util import cast_from_string

from ddmr_errors import UserError
from hil import STANDALONE_BUS  # noqa: F401 (exported: the standalone nodes' default)

__all__ = ["BusSpec", "BusSpecError", "STANDALONE_BUS", "SCHEMES", "parse_bus_spec", "open_bus",
           "python_can_interfaces", "with_options"]



#: scheme -> the python-can interface it opens
SCHEMES = {
    "socket": "ddmr_socket",
    "shm": "ddmr_shm",
    "mesh": "ddmr_mesh",
    "socketcan": "socketcan",
    "remote": "remote",
    "udp_multicast": "udp_multicast",
    "virtual": "virtual",
}

_UDP_MULTICAST_DEFAULT_PORT = 43113  # python-can's default
_IFNAME = re.compile(r"^[A-Za-z0-9_.\-]{1,15}$")  # Linux IFNAMSIZ is 16 with the NUL
_OPTION_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def python_can_interfaces() -> list[str]:
    """The interfaces python-can can load here, by name: its registry, entry points included."""
    return sorted(can.interfaces.BACKENDS)


class BusSpecError(UserError, ValueError):
    """A bus spec that cannot be parsed; the message names the spec and what is wrong."""


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus spec: ``scheme`` of :data:`SCHEMES`, python-can ``interface`` and ``channel``,
    and ``options`` (extra keyword arguments of that interface, e.g. ``port``)."""

    scheme: str
    interface: str
    channel: str | int
    options: dict[str, Any] = field(default_factory=dict, hash=False)

    def __str__(self) -> str:
        options = dict(self.options)
        if self.scheme == "udp_multicast":
            host = f"[{self.channel}]" if ":" in self.channel else self.channel
            text = f"udp_multicast:{host}:{options.pop('port')}"
        else:
            text = f"{self.scheme}:{self.channel}"
        return text + ("?" + "&".join(f"{k}={_option_text(v)}" for k, v in options.items()) if options else "")

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``can.Bus`` for this spec."""
        return {"interface": self.interface, "channel": self.channel, **self.options}


def _err(spec: str, what: str) -> BusSpecError:
    return BusSpecError(f"bus spec {spec!r}: {what}")


def _option_text(value: Any) -> str:
    return str(value).lower() if isinstance(value, bool) else urllib.parse.quote(str(value), safe="/:.-_")


def _parse_options(spec: str, query: str) -> dict[str, Any]:
    options: dict[str, Any] = {}
    for item in query.split("&"):
        key, eq, value = item.partition("=")
        key = urllib.parse.unquote(key)
        if not eq or not _OPTION_KEY.match(key):
            raise _err(spec, f"option {item!r} is not KEY=VALUE with KEY a keyword argument name "
                             "(e.g. ?bitrate=500000)")
        options[key] = cast_from_string(urllib.parse.unquote(value))
    return options


def with_options(spec: str, options: list[str] | None) -> str:
    """``spec`` with ``KEY=VALUE`` options (``--bus-option``) appended as ``?KEY=VALUE&...``."""
    if not options:
        return spec
    for item in options:
        key, eq, _ = item.partition("=")
        if not eq or not _OPTION_KEY.match(key):
            raise BusSpecError(f"--bus-option {item!r}: write KEY=VALUE with KEY a keyword argument of the "
                               "interface (e.g. --bus-option bitrate=500000)")
    joined = "&".join(k + "=" + urllib.parse.quote(v, safe="/:.-_")
                      for k, _, v in (item.partition("=") for item in options))
    return spec + ("&" if "?" in spec else "?") + joined


def parse_bus_spec(spec: str) -> BusSpec:
    """Parse ``SCHEME:WHERE[?KEY=VALUE&...]`` (see the module's table); raise :class:`BusSpecError`
    naming the problem."""
    if not isinstance(spec, str):
        raise BusSpecError(f"bus spec must be a string like {STANDALONE_BUS!r}, got {spec!r}")
    scheme, sep, rest = spec.strip().partition(":")
    known = ", ".join(f"{s}:" for s in SCHEMES)
    if not sep:
        raise _err(spec, f"no scheme; write SCHEME:WHERE with a scheme of {known} or INTERFACE:CHANNEL for "
                         f"a python-can interface (e.g. {STANDALONE_BUS!r}, 'pcan:PCAN_USBBUS1')")
    options: dict[str, Any] = {}
    if scheme != "remote" and "?" in rest:
        rest, _, query = rest.partition("?")
        options = _parse_options(spec, query)
    if scheme not in SCHEMES:
        if scheme not in can.interfaces.BACKENDS:
            raise _err(spec, f"unknown scheme {scheme!r}; known schemes: {known}; or a python-can "
                             f"interface: {', '.join(python_can_interfaces())}")
        if not rest:
            raise _err(spec, f"nothing after {scheme + ':'!r}; give the channel of python-can's "
                             f"{scheme!r} interface")
        channel: str | int = int(rest) if rest.isdigit() else rest
        return BusSpec(scheme, scheme, channel, options)
    if not rest:
        raise _err(spec, f"nothing after {scheme + ':'!r}; " + _EXAMPLES[scheme])
    parsed = _PARSERS[scheme](spec, rest)
    if options:
        parsed = BusSpec(parsed.scheme, parsed.interface, parsed.channel, {**parsed.options, **options})
    return parsed


_EXAMPLES = {
    "socket": "give a channel name (socket:ddmr0) or a path (socket:/run/user/1000/ddmr/can0)",
    "shm": "give a channel name (shm:ddmr0) or a path (shm:/run/user/1000/ddmr/can0)",
    "mesh": "give a channel name (mesh:ddmr0) or a path (mesh:/run/user/1000/ddmr/can0)",
    "socketcan": "give a network interface (socketcan:vcan0, socketcan:can0)",
    "remote": "give the hub's URL (remote:ws://127.0.0.1:54701)",
    "udp_multicast": "give a multicast group (udp_multicast:239.74.163.2 or udp_multicast:239.74.163.2:43113)",
    "virtual": "give a channel name (virtual:test)",
}


def _parse_unix_channel(scheme: str):
    """The parser of a bus whose channel is a name or a path in the per-user directory (socket:, shm:, mesh:)."""
    def parse(spec: str, rest: str) -> BusSpec:
        if "\0" in rest:
            raise _err(spec, "the channel contains a NUL byte")
        if "/" not in rest and rest in (".", ".."):
            raise _err(spec, f"{rest!r} is not a channel name; " + _EXAMPLES[scheme])
        return BusSpec(scheme, SCHEMES[scheme], rest)
    return parse


def _parse_socketcan(spec: str, rest: str) -> BusSpec:
    if not _IFNAME.match(rest):
        raise _err(spec, f"{rest!r} is not a network interface name (1-15 letters, digits, '_', '.', '-')")
    return BusSpec("socketcan", SCHEMES["socketcan"], rest)


def _parse_remote(spec: str, rest: str) -> BusSpec:
    url = urllib.parse.urlsplit(rest if "://" in rest else "ws://" + rest)
    if url.scheme not in ("ws", "wss"):
        raise _err(spec, f"URL scheme {url.scheme!r} is not ws or wss; " + _EXAMPLES["remote"])
    try:
        port = url.port
    except ValueError:
        raise _err(spec, f"port of {rest!r} is not a number in 0..65535") from None
    if not url.hostname:
        raise _err(spec, f"no host in {rest!r}; " + _EXAMPLES["remote"])
    if port is None:
        raise _err(spec, f"no port in {rest!r}; " + _EXAMPLES["remote"])
    return BusSpec("remote", SCHEMES["remote"], url.geturl())


def _parse_udp_multicast(spec: str, rest: str) -> BusSpec:
    port_text = None
    if rest.startswith("["):  # [IPv6]:port
        host, close, tail = rest[1:].partition("]")
        if not close:
            raise _err(spec, "an IPv6 group in brackets lacks its ']'")
        if tail:
            if not tail.startswith(":"):
                raise _err(spec, f"after ']' expected ':PORT', got {tail!r}")
            port_text = tail[1:]
    elif rest.count(":") == 1:
        host, port_text = rest.split(":")
    else:
        host = rest
    try:
        group = ipaddress.ip_address(host)
    except ValueError:
        raise _err(spec, f"{host!r} is not an IP address; " + _EXAMPLES["udp_multicast"]) from None
    if not group.is_multicast:
        raise _err(spec, f"{host} is not a multicast group (IPv4 224.0.0.0/4 or IPv6 ff00::/8)")
    port = _UDP_MULTICAST_DEFAULT_PORT
    if port_text is not None:
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise _err(spec, f"port {port_text!r} is not a number in 1..65535")
        port = int(port_text)
    return BusSpec("udp_multicast", SCHEMES["udp_multicast"], str(group), {"port": port})


def _parse_virtual(spec: str, rest: str) -> BusSpec:
    return BusSpec("virtual", SCHEMES["virtual"], rest)


_PARSERS = {
    "socket": _parse_unix_channel("socket"),
    "shm": _parse_unix_channel("shm"),
    "mesh": _parse_unix_channel("mesh"),
    "socketcan": _parse_socketcan,
    "remote": _parse_remote,
    "udp_multicast": _parse_udp_multicast,
    "virtual": _parse_virtual,
}


def open_bus(spec: str, *, receive_own_messages: bool = False, send_only: bool = False, node_name: str = "",
             claim: bool = False, **kwargs: Any) -> can.BusABC:
    """Open the bus a spec names; ``kwargs`` go to the interface (e.g. ``can_filters``, ``fd``).

    send_only: the caller never reads. On the default bus the broker then forwards it nothing,
    so it cannot hold the bus by back-pressure; the other buses ignore it.
    node_name, claim: on the default bus, the name other nodes see as this node's frames'
    sender, and whether it is exclusive on the channel (ChannelBusyError if taken); the
    other buses cannot tell senders apart and ignore both.
    """
    parsed = parse_bus_spec(spec)
    if parsed.scheme in ("socket", "shm", "mesh"):  # the project's own buses: one set of keywords
        if parsed.scheme == "socket":
            from hil.canbus.unix_socket import UnixSocketBus as bus_class
        elif parsed.scheme == "mesh":
            from hil.canbus.mesh import MeshBus as bus_class
        else:
            from hil.canbus.shm import ShmBus as bus_class

        return bus_class(parsed.channel, receive_own_messages=receive_own_messages, send_only=send_only,
                         node_name=node_name, claim=claim, **{**parsed.options, **kwargs})
    if parsed.scheme == "udp_multicast" and receive_own_messages:
        raise BusSpecError(f"bus spec {spec!r}: python-can's udp_multicast does not take "
                           "receive_own_messages=True (its multicast loopback delivers own frames anyway, "
                           "unmarked); use socket: or remote: for a marked echo")
    options = {**parsed.bus_kwargs(), **kwargs}
    if parsed.scheme != "udp_multicast":
        options["receive_own_messages"] = receive_own_messages
    if parsed.scheme not in SCHEMES:  # any python-can interface: its own words on why it cannot open
        try:
            return can.Bus(**options)
        except Exception as e:  # an interface may raise anything (ImportError, ValueError, its own errors)
            raise BusSpecError(f"bus spec {spec!r}: python-can interface {parsed.interface!r} cannot open "
                               f"channel {parsed.channel!r}: {type(e).__name__}: {e}") from None
    try:
        if parsed.scheme == "socketcan":  # sized receive buffer, kernel drop counter: hil.canbus.socketcan_rx
            from hil.canbus.socketcan_rx import open_socketcan

            return open_socketcan(options)
        return can.Bus(**options)
    except (OSError, can.CanError) as e:
        raise BusSpecError(f"bus spec {spec!r}: cannot open it: {_why_not(parsed, e)}") from None


def _why_not(parsed: BusSpec, e: Exception) -> str:
    """What a failed open means, in the words of the bus (the OS error alone says little)."""
    errno_ = getattr(e, "errno", None) or getattr(getattr(e, "__cause__", None), "errno", None)
    if parsed.scheme == "socketcan":
        if errno_ == errno.EAFNOSUPPORT:
            return ("this kernel has no SocketCAN (AF_CAN); use the default socket: bus, "
                    "or a Linux kernel with the can and vcan modules")
        if errno_ == errno.ENODEV:
            return (f"no CAN interface {parsed.channel!r}; for a virtual one: "
                    f"sudo ip link add dev {parsed.channel} type vcan && sudo ip link set up {parsed.channel}")
    return str(e) or type(e).__name__
