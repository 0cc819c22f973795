"""A live Foxglove WebSocket server during a run: the same topics and bytes as the log.

``ddmr-hil run --foxglove [[HOST:]PORT]`` starts one (foxglove-sdk's server,
protocol ``foxglove.websocket.v1``) before the first step and stops it after
the last. It is a sink of the run's Recorder: each channel the log opens is
advertised with the same topic, schema and encoding, and each message the log
records is sent as it is written (log time = sim time), so Foxglove shows
live what it shows for the file afterwards. Only when asked for: without
``--foxglove`` nothing of it is imported and the Recorder does one ``is None``
check a message. It binds 127.0.0.1 unless a host is given.
"""
from __future__ import annotations

from collections.abc import Callable

from ddmr_errors import UserError

__all__ = ["DEFAULT_PORT", "FoxgloveAddressError", "FoxgloveLive", "parse_address"]

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"


class FoxgloveAddressError(UserError, ValueError):
    """--foxglove names an address that is not [HOST:]PORT, or one the server cannot bind."""


def parse_address(spec: str | int | None) -> tuple[str, int]:
    """'8765', ':8765', 'HOST:PORT' or None (the default port) -> (host, port); FoxgloveAddressError otherwise."""
    if spec is None or spec == "":
        return DEFAULT_HOST, DEFAULT_PORT
    text = str(spec)
    host, sep, port = text.rpartition(":")
    host = (host or DEFAULT_HOST) if sep else DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise FoxgloveAddressError(f"--foxglove {text!r}: expected PORT or HOST:PORT (e.g. 8765 or 0.0.0.0:8765)",
                                   key="--foxglove", value=text) from None
    if not 0 <= number <= 65535:
        raise FoxgloveAddressError(f"--foxglove {text!r}: port {number} is not in 0..65535", key="--foxglove",
                                   value=text)
    return host.strip("[]"), number


class FoxgloveLive:
    """foxglove-sdk's WebSocket server on (host, port) (port 0: any free one, see .port), with
    its own foxglove Context so that nothing else logged in the process reaches it."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, name: str = "ddmr-hil"):
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        except Exception as e:  # the port is taken, the host is not this machine's: foxglove-sdk's message
            raise FoxgloveAddressError(f"--foxglove {host}:{port}: cannot serve there: {e}", key="--foxglove",
                                       value=f"{host}:{port}") from None
        self.host = host
        self.port = self.server.port
        self._channels: list = []

    def open(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
             message_encoding: str) -> Callable[[bytes, int], None]:
        """Advertise a channel; returns log(data, log_time_ns)."""
        fg = self._foxglove
        channel = fg.Channel(topic, schema=fg.Schema(name=schema_name, encoding=schema_encoding, data=schema_data),
                             message_encoding=message_encoding, context=self.context)
        self._channels.append(channel)
        log = channel.log

        def send(data: bytes, log_ns: int) -> None:
            log(data, log_time=log_ns)

        return send

    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def close(self) -> None:
        for channel in self._channels:
            channel.close()
        self.server.stop()
