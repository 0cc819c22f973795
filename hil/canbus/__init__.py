"""CAN buses of the project: the default ``ddmr_socket`` bus and one spec string that opens any bus.

- :mod:`hil.canbus.unix_socket`: :class:`UnixSocketBus`, python-can interface ``ddmr_socket``.
- :mod:`hil.canbus.shm`: :class:`ShmBus`, python-can interface ``ddmr_shm`` (``shm:NAME``): the same
  promises with no broker on the frame path (a shared-memory ring per channel, C: ``shm_native.c``).
- :mod:`hil.canbus.mesh`: :class:`MeshBus`, python-can interface ``ddmr_mesh`` (``mesh:NAME``): no broker
  on the frame path and senders vouched for by the kernel (a full mesh of Unix sockets, pure Python).
- :mod:`hil.canbus.spec`: :func:`parse_bus_spec`, :func:`open_bus`, :data:`STANDALONE_BUS`.
- :mod:`hil.canbus.broker`: the broker process of a ``ddmr_socket`` channel (stdlib-only Python),
  and ``broker.c``, the same broker in C that nodes start by default (:mod:`hil.canbus.broker_build`
  compiles and caches it; ``DDMR_CANBUS_BROKER=auto|c|python`` chooses).
"""
from hil.canbus.spec import STANDALONE_BUS, SCHEMES, BusSpec, BusSpecError, open_bus, parse_bus_spec
from hil.canbus.unix_socket import (
    BrokerChoiceError,
    BrokerLostError,
    ChannelPathError,
    FrameError,
    UnixSocketBus,
    channel_path,
    default_socket_dir,
)

__all__ = [
    "STANDALONE_BUS", "SCHEMES", "BusSpec", "BusSpecError", "open_bus", "parse_bus_spec",
    "UnixSocketBus", "BrokerChoiceError", "BrokerLostError", "ChannelPathError", "FrameError",
    "channel_path", "default_socket_dir",
]
