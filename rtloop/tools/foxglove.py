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

The SDK's server speaks the WebSocket subprotocols :data:`SUBPROTOCOLS` only: the Foxglove app
offers them; a client that offers only the older ``foxglove.websocket.v1`` (the
``@foxglove/ws-protocol`` library's client, older Foxglove Studio releases) is refused with HTTP
400, which the SDK logs as "handshake failed"; the bridge says that line in these words instead.
Like telemetry and the control channel it binds loopback by default and warns when told to
listen beyond the machine: the Foxglove WebSocket protocol has no authentication.
"""

from __future__ import annotations

import logging
import sys
from typing import Any
from urllib.parse import urlsplit

from rtloop.runner.telemetry import joints_of
from rtloop.system.security import is_loopback

DEFAULT_URL = "ws://127.0.0.1:8765"
TIMING_TOPIC = "/timing"
# What foxglove-sdk's WebSocket server accepts (tests/test_foxglove_mcap.py asks it).
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.sdk.v1.1")
OLD_SUBPROTOCOL = "foxglove.websocket.v1"
SDK_LOGGER = "foxglove.websocket.server"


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


def loopback_warning(url: str) -> str | None:
    """A warning if ``url``'s host is reachable from beyond this machine (the Foxglove
    WebSocket protocol authenticates no one)."""
    host, port = parse_url(url)
    if is_loopback(f"tcp://{host}:{port}"):
        return None
    return (f"Foxglove on {url} is reachable from beyond this machine, without "
            "authentication: anyone who reaches it sees the run; bind ws://127.0.0.1:PORT")


def handshake_refused(client: str) -> str:
    """What to say when the SDK's server refused ``client`` at the WebSocket handshake."""
    version = _sdk_version()
    return (f"{client} was refused at the WebSocket handshake (HTTP 400): this bridge "
            f"(foxglove-sdk{version}) speaks the subprotocol {' or '.join(SUBPROTOCOLS)}, "
            "which the Foxglove app (desktop, or app.foxglove.dev) offers; a client that "
            f"offers only {OLD_SUBPROTOCOL} (the @foxglove/ws-protocol library's client, older "
            "Foxglove Studio releases) cannot connect")


def _sdk_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f" {version('foxglove-sdk')}"
    except PackageNotFoundError:
        return ""


class _SdkLog(logging.Handler):
    """The SDK server's warnings and errors on stderr, one line each, its bare "Dropping client
    ADDR: handshake failed" said as :func:`handshake_refused`."""

    def __init__(self, stream: Any = None) -> None:
        super().__init__(logging.WARNING)
        self.stream = stream
        self.refused = 0  # clients refused at the handshake
        self.last = ""  # the last line said

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if text.endswith(": handshake failed") and text.startswith("Dropping client "):
            self.refused += 1
            text = handshake_refused(text[len("Dropping client "):-len(": handshake failed")])
        self.last = " ".join(text.split())
        stream = self.stream or sys.stderr
        stream.write(f"rtloop watch: foxglove: {self.last}\n")
        stream.flush()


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
        self.log = _SdkLog()
        sdk = logging.getLogger(SDK_LOGGER)
        sdk.addHandler(self.log)
        sdk.propagate = False  # our words, not the bare line Python's last resort prints
        try:
            self.server = foxglove.start_server(name="rtloop", host=host, port=port,
                                                context=self.context)
        except RuntimeError as exc:  # foxglove-sdk's FoxgloveError: "Failed to bind port: ..."
            self._release_log()
            raise BridgeError(f"cannot serve Foxglove on ws://{host}:{port}: {exc}; choose "
                              "another port with --foxglove ws://127.0.0.1:PORT (0: a free "
                              "one)") from None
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
        self._release_log()

    def _release_log(self) -> None:
        sdk = logging.getLogger(SDK_LOGGER)
        sdk.removeHandler(self.log)
        sdk.propagate = True
