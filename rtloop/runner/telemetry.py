"""Telemetry: every tick (or every n-th) published on a ZeroMQ PUB socket as a msgpack map.

In ``rtloop run`` the :class:`Publisher` lives in the run's companion process
(:mod:`rtloop.runner.companion`), fed from the ring the loop writes, so subscriptions and their
floods cost that process and never the loop's; it can also be a sink of an in-process loop
(:attr:`rtloop.core.loop.Loop.sinks`). ``record(row)`` packs the row and hands it to ZeroMQ without
ever waiting. The socket keeps at most ``sndhwm`` messages per subscriber; beyond that ZeroMQ drops
them for that subscriber only (PUB semantics), and ``linger = 0`` while the run lasts, so a slow,
stuck or absent subscriber never holds up the loop. A subscriber sees what it missed as gaps in
``seq``. The run log does not depend on any of this: the recorder has its own queue
(:mod:`rtloop.runner.runlog`).

Wire format, layout version 1 (:data:`LAYOUT_VERSION`), two frames ``[topic, payload]``:

``payload`` is a msgpack map with str keys and plain int/float values only::

    {"t": 1.25,              # s, the tick's time in the run (restarts at 0 with each run)
     "seq": 250,             # tick number; consecutive messages differ by ``decimation``
     "stamp": 1765780000.25, # s since the Unix epoch: the run's start on the wall clock + t;
                             # PlotJuggler's timestamp field, so reruns follow each other
     "run_start": 1765780000.0,  # s since the Unix epoch: when tick 0 was published
     "layout": 1,            # this layout's version
     "decimation": 1,        # every n-th tick is published
     "joint1": {"reference": ..., "desired": ..., "position": ..., "velocity": ...,
                "error": ..., "voltage_command": ..., "disturbance": ...,
                "voltage_applied": ..., <the controller's signals: xi, theta, aleph, nu,
                mu1, mu0_1, mu0_2, ...>},
     "timing": {...}}        # the loop's live timing statistics, ~10 times a second, if any

A joint commanded in another interface than volts (:mod:`rtloop.settings.interfaces`) names its
two command signals after it, in its unit: ``"torque_command"``, ``"torque_applied"`` (N m),
``"velocity_command"`` (rad/s), ... (the run log's header has every column's unit, ``units``).

A joint's map holds the run log's columns ``<joint>.<signal>`` (:attr:`Loop.columns`), so
PlotJuggler, which flattens nested maps, shows ``joint1/position``. That is exactly what its ZMQ
subscriber with the msgpack parser reads; the three-frame form (timestamp as a third frame) is
avoided on purpose.
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Sequence
from typing import Any

import msgpack
import zmq

from rtloop.config.schema import TelemetrySettings
from rtloop.system import endpoints
from rtloop.system.security import SharedAuthenticator, is_loopback, secure_server

LAYOUT_VERSION = 1
# The keys of a message that are not joints (every other map is a joint's signals).
TOP_KEYS = ("t", "stamp", "run_start", "seq", "layout", "decimation", "timing")


def joints_of(msg: dict[str, Any]) -> list[str]:
    """The joint names of a message, in its order."""
    return [k for k, v in msg.items() if k not in TOP_KEYS and isinstance(v, dict)]
TIMING_RATE_HZ = 10.0  # how often the timing statistics ride along
CLOSE_LINGER_MS = 500  # at the end of a run, at most this long to flush to subscribers


class TelemetryError(Exception):
    """The publisher cannot bind its endpoint (in use, bad address, no permission)."""


def loopback_warning(endpoint: str, curve: bool = False) -> str | None:
    """A warning if ``endpoint`` is reachable from beyond this machine without CURVE."""
    if curve or is_loopback(endpoint):
        return None
    return (f"telemetry on {endpoint} is reachable from beyond this machine, without "
            "authentication; bind tcp://127.0.0.1:PORT or ipc://, or set [telemetry.curve]")


def numbers_only(value: Any) -> Any:
    """``value`` (a map of numbers, maybe nested) with str keys and int/float values only:
    booleans become 0/1, anything else is left out (PlotJuggler plots numbers only)."""
    out: dict[str, Any] = {}
    for key, v in value.items():
        if isinstance(v, numbers.Integral):  # bool and numpy integers too
            out[str(key)] = int(v)
        elif isinstance(v, numbers.Real):
            out[str(key)] = float(v)
        elif isinstance(v, dict):
            out[str(key)] = numbers_only(v)
    return out


class LoopTiming:
    """The loop's timing statistics (``loop.timing.live()``), looked up at each call: a loop
    may keep none, or create them only when the run starts."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop

    def live(self) -> dict[str, Any] | None:
        live = getattr(getattr(self.loop, "timing", None), "live", None)
        return live() if live is not None else None


class Publisher:
    """A sink of the loop that publishes each tick's row (see the module docstring).

    ``columns`` are the loop's column names (``t``, then ``<joint>.<signal>``); ``timing`` is
    any object with ``live() -> dict`` (the loop's timing statistics), or None.
    """

    def __init__(self, columns: Sequence[str], settings: TelemetrySettings | None = None,
                 timing: Any = None, period: float = 0.005,
                 context: zmq.Context | None = None) -> None:
        self.settings = settings or TelemetrySettings(enabled=True)
        if list(columns[:1]) != ["t"]:
            raise ValueError("the first column must be 't'")
        self.columns = list(columns)
        self.topic = self.settings.topic.encode("utf-8")
        self.decimation = self.settings.decimation
        # (joint, first column, signal names) for each joint, in column order
        self._joints: list[tuple[str, int, tuple[str, ...]]] = []
        for i, name in enumerate(self.columns[1:], start=1):
            joint, _, signal = name.partition(".")
            if not signal:
                raise ValueError(f"column {name!r} is not <joint>.<signal>")
            if not self._joints or self._joints[-1][0] != joint:
                self._joints.append((joint, i, ()))
            j, start, signals = self._joints[-1]
            self._joints[-1] = (j, start, signals + (signal,))
        self._live = getattr(timing, "live", None)
        self._timing_every = max(1, round(1.0 / (TIMING_RATE_HZ * period * self.decimation)))
        self._context = context or zmq.Context.instance()
        self._socket: zmq.Socket | None = None
        self._auth: SharedAuthenticator | None = None  # ZAP, with [telemetry.curve]
        self._packer = msgpack.Packer(use_bin_type=True)
        self.endpoint = self.settings.endpoint  # the bound address (a port chosen by "*")
        self.ticks = 0  # rows seen
        self.sent = 0  # messages handed to ZeroMQ
        self.dropped = 0  # messages not sent (an error); a full subscriber queue drops
        # silently instead, and the subscriber sees it as a gap in seq
        self.timing_errors = 0
        self.run_start: float | None = None  # wall-clock time of tick 0 (time.time())

    @classmethod
    def for_loop(cls, loop: Any, settings: TelemetrySettings) -> Publisher:
        """A publisher of ``loop``'s rows, with its timing statistics if it keeps any."""
        return cls(loop.columns, settings, LoopTiming(loop), loop.period)

    def bind(self) -> str:
        """Create and bind the socket; returns the endpoint bound (raises TelemetryError)."""
        # XPUB is PUB on the wire (any SUB, PlotJuggler's too) and also tells us when a
        # subscriber arrives, for wait_for_subscriber.
        sock = self._context.socket(zmq.XPUB)
        sock.setsockopt(zmq.SNDHWM, self.settings.sndhwm)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, 64)  # subscription messages, ignored after the start
        if self.settings.curve is not None:  # only allowed subscribers' keys get in
            self._auth = secure_server(sock, self.settings.curve, self._context)
        try:
            sock.bind(self.settings.endpoint)
        except zmq.ZMQError as exc:
            sock.close(0)
            self._stop_auth()
            raise TelemetryError(endpoints.telemetry_refused(self.settings.endpoint, exc)) from None
        self._socket = sock
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        return self.endpoint

    def wait_for_subscriber(self, timeout: float) -> bool:
        """Block (before the run) until a subscriber has subscribed, at most ``timeout`` s.
        Once it returns True, every later message reaches that subscriber's queue."""
        if self._socket is None:
            raise RuntimeError("bind() first")
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self._socket.poll(max(1, int(left * 1000)), zmq.POLLIN):
                return False
            message = self._socket.recv(zmq.NOBLOCK)
            if message[:1] == b"\x01":  # a subscription, not an unsubscription
                return True

    def message(self, row: Sequence[float], seq: int) -> dict[str, Any]:
        """The map published for ``row`` (tick ``seq``), layout :data:`LAYOUT_VERSION`."""
        if self.run_start is None:  # once, at the first row: the run's start, less its t
            self.run_start = time.time() - float(row[0])
        msg: dict[str, Any] = {"t": row[0], "seq": seq, "stamp": self.run_start + row[0],
                               "run_start": self.run_start, "layout": LAYOUT_VERSION,
                               "decimation": self.decimation}
        for joint, start, signals in self._joints:
            msg[joint] = dict(zip(signals, row[start:start + len(signals)]))
        return msg

    def record(self, row: Sequence[float]) -> None:
        """Publish one tick's row (every ``decimation``-th); never blocks, never raises."""
        seq = self.ticks
        self.ticks = seq + 1
        if seq % self.decimation or self._socket is None:
            return
        msg = self.message(row, seq)
        if self._live is not None and (seq // self.decimation) % self._timing_every == 0:
            try:
                live = self._live()
                if live:
                    msg["timing"] = numbers_only(live)
            except Exception:  # noqa: BLE001 - a statistics bug must not stop the loop
                self.timing_errors += 1
        try:
            self._socket.send_multipart((self.topic, self._packer.pack(msg)), zmq.NOBLOCK)
            self.sent += 1
        except (zmq.ZMQError, TypeError, ValueError, OverflowError):  # never stop the loop
            self.dropped += 1

    def close(self) -> None:
        """Close the socket, after at most :data:`CLOSE_LINGER_MS` for the last messages to
        reach connected subscribers (outside the run: the loop has stopped)."""
        if self._socket is not None:
            self._socket.setsockopt(zmq.LINGER, CLOSE_LINGER_MS)
            self._socket.close()
            self._socket = None
        self._stop_auth()

    def _stop_auth(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
