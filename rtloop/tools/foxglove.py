"""``rtloop watch --foxglove [ws://127.0.0.1:8765]``: a run's telemetry, live in Foxglove.

A bridge, not a second publisher: it is a listener of :class:`rtloop.tools.watch.Watcher`, a ZeroMQ
subscriber like any other, so the loop pays nothing more. Each valid telemetry message is
re-published through the official ``foxglove-sdk`` WebSocket server (the Foxglove WebSocket
protocol), on JSON channels with a JSON Schema each:

- ``/<joint>``: ``{"t", "stamp", "seq", "<signal>": ...}`` per joint (its reference, desired,
  position, velocity, error, voltages and the controller's signals);
- ``/timing``: the loop's live timing statistics, when the run publishes them.

The log time of each message is its ``stamp`` (the wall clock: the run's start + t, in ns), so
Foxglove's timeline runs with the clock and a rerun follows the previous run instead of
starting again at 0. A run whose signals change (another controller) gets fresh channels.
Needs the optional extra ``foxglove`` (``pip install -e '.[foxglove]'``).
"""

from __future__ import annotations

from typing import Any
from urllib.parse import urlsplit

from rtloop.runner.telemetry import joints_of

DEFAULT_URL = "ws://127.0.0.1:8765"
TIMING_TOPIC = "/timing"


class BridgeError(Exception):
    """The Foxglove WebSocket server cannot start (the port is in use, no permission)."""


def parse_url(url: str) -> tuple[str, int]:
    """``ws://HOST:PORT`` as (host, port); port 0 picks a free one. Raises ValueError."""
    parts = urlsplit(url if "://" in url else f"ws://{url}")
    if parts.scheme != "ws" or not parts.hostname or parts.path not in ("", "/"):
        raise ValueError(f"--foxglove takes ws://HOST:PORT (got {url!r})")
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"--foxglove: bad port in {url!r}") from None
    return parts.hostname, 8765 if port is None else port


def _schema(title: str, fields: list[str]) -> dict[str, Any]:
    return {"title": title, "type": "object",
            "properties": {name: {"type": "number"} for name in fields}}


class FoxgloveBridge:
    """Serves telemetry messages to Foxglove (``add(msg)``, a :class:`Watcher` listener)."""

    def __init__(self, url: str = DEFAULT_URL) -> None:
        try:
            import foxglove
        except ImportError:
            raise ImportError("rtloop watch --foxglove needs the optional extra: "
                              "pip install -e '.[foxglove]'") from None
        self._foxglove = foxglove
        host, port = parse_url(url)
        self.context = foxglove.Context()  # our own: nothing else logs into it
        try:
            self.server = foxglove.start_server(name="rtloop", host=host, port=port,
                                                context=self.context)
        except RuntimeError as exc:  # foxglove-sdk's FoxgloveError: "Failed to bind port: ..."
            raise BridgeError(f"cannot serve Foxglove on ws://{host}:{port}: {exc}") from None
        self.url = f"ws://{host}:{self.server.port}"
        self.channels: dict[str, tuple[tuple[str, ...], Any]] = {}
        self.messages = 0

    def _channel(self, topic: str, fields: tuple[str, ...]) -> Any:
        known = self.channels.get(topic)
        if known is not None and known[0] == fields:
            return known[1]
        if known is not None:  # the signals changed (a new run): advertise afresh
            known[1].close()
        channel = self._foxglove.Channel(topic, schema=_schema(f"rtloop {topic}", list(fields)),
                                         context=self.context)
        self.channels[topic] = (fields, channel)
        return channel

    def add(self, msg: dict[str, Any]) -> None:
        """Publish one valid telemetry message (as :func:`rtloop.tools.watch.decode` returns it)."""
        stamp = msg.get("stamp", msg["t"])
        log_time = max(0, round(stamp * 1e9))
        head = {"t": msg["t"], "stamp": stamp, "seq": msg["seq"]}
        for joint in joints_of(msg):
            payload = {**head, **msg[joint]}
            self._channel(f"/{joint}", tuple(payload)).log(payload, log_time=log_time)
        timing = msg.get("timing")
        if timing:
            flat = {k: v for k, v in timing.items() if isinstance(v, (int, float))}
            payload = {**head, **flat}
            self._channel(TIMING_TOPIC, tuple(payload)).log(payload, log_time=log_time)
        self.messages += 1

    def close(self) -> None:
        for _, channel in self.channels.values():
            channel.close()
        self.server.stop()
