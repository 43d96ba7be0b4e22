"""Run-time tuning: a request/reply control channel on a running loop, and its client.

Like Simulink external mode's parameter tuning: while ``rtloop run --control`` runs, another
terminal reads and sets controller parameters and the reference, or stops the run:

    rtloop get joints.joint1.controller.rac.mu_integral
    rtloop set joints.joint1.controller.rac.mu_integral "[0.3]"
    rtloop set joints.joint1.reference '{kind = "hold", value = 0.5}'
    rtloop get joints.joint1.position          # a live signal of the last tick
    rtloop stop

The server is a thread with a ZeroMQ REP socket (:data:`rtloop.system.endpoints.CONTROL` by default;
loopback or ipc, a warning otherwise unless CURVE is configured: ``[control.curve]``, see
:mod:`rtloop.system.security`). A ``set`` goes through :func:`rtloop.core.changes.prepare` in the
server's thread: validated exactly as the config file is (the same parser, so the same ranges and
one-line errors), designed (scipy) and encoded as plain-number records, which are queued; the loop
applies them at the start of its next tick (a tick boundary) with :func:`rtloop.core.changes.apply`,
the controller keeping its state, and logs a ``set`` event (the channel logs the ``request`` it
accepted, with the key and value, under the same change number). The loop never waits for the
channel. What can and cannot change while running is listed in :mod:`rtloop.core.changes`; a refused
key is answered with the reason, in one line.

In ``rtloop run`` the server runs in the run's companion process (:mod:`rtloop.runner.companion`),
attached to a view of the loop there: requests, their parsing and design work and their CURVE
handshakes never touch the loop's process. There a ``set`` is answered once the loop has had its
say: ok with the ``tick`` it was applied at (the log holds its ``set`` event by then), or refused
with the reason (the loop refused it, or the run ended before the loop took it, a stop racing
it included), so that no ok is a change that never happened.

Requests and replies are msgpack maps of at most :data:`MAX_MESSAGE` bytes:
``{"op": "get" | "set" | "stop" | "status", "key": str, "value": TOML text}`` ->
``{"ok": true, "value": ...}`` or ``{"ok": false, "error": str}`` (one line, at most
:data:`MAX_ERROR` characters), each with ``"service": "rtloop-control"`` (a client checks it:
another service at the endpoint is told, not obeyed). A malformed request gets an error reply
and is counted, an over-long one (up to :data:`MAX_RECEIVE` bytes; ZeroMQ drops the
connection of a longer one) a reply that says the limit; no request ends the server (it
answers ``status`` and ``stop`` after anything); nothing is unpickled. A client whose CURVE
handshake fails is told why (a key needed, a key not allowed) instead of hearing nothing.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterable
from typing import Any, Protocol

import msgpack
import zmq

from rtloop.errors import ConfigError
from rtloop.system import endpoints
from rtloop.system.endpoints import CONTROL_SERVICE, WrongService, wrong_service
from rtloop.system.security import (
    CurveClient,
    CurveServer,
    SharedAuthenticator,
    handshake_refusal,
    is_loopback,
    secure_client,
    secure_server,
    watch_handshakes,
)

MAX_MESSAGE = 64 * 1024
MAX_RECEIVE = 1024 * 1024  # ZMQ_MAXMSGSIZE: a request up to this long is told MAX_MESSAGE
MAX_ERROR = 400  # characters of an error reply
OPS = ("get", "set", "stop", "status")
# s a set waits for the loop's word on it (a tick boundary, then the companion reading the
# event): within a client's default 2 s
CONFIRM_SECONDS = 1.5


class ChangeQueue(Protocol):
    def extend(self, records: Iterable[Any]) -> None: ...


class Recorder(Protocol):
    def event(self, kind: str, **fields: Any) -> None: ...


class ChannelLoop(Protocol):
    """What the channel reads of the loop: a :class:`rtloop.core.loop.Loop`, or a view of one in
    another process. ``changes`` takes the records of :func:`rtloop.core.changes.prepare` (the loop
    applies them at a tick boundary); ``recorder`` (or None) gets the ``request`` events."""

    config: Any
    columns: list[str]
    last_row: list[float] | None
    ticks_done: int
    period: float
    state: Any  # .value: the run state's name
    recorder: Recorder | None

    @property
    def changes(self) -> ChangeQueue: ...

    def request_stop(self, reason: str) -> None: ...


class ControlChannel:
    """The server side, attached to a :class:`ChannelLoop` (see the module docstring)."""

    def __init__(self, loop: ChannelLoop, endpoint: str = endpoints.CONTROL,
                 context: zmq.Context | None = None, curve: CurveServer | None = None) -> None:
        self.loop = loop
        self.endpoint = endpoint
        self.curve = curve
        self._auth: SharedAuthenticator | None = None
        self.requests = 0
        self.rejected = 0
        # The config with every change accepted so far (what ``get`` reads, what the next
        # ``set`` builds on).
        self.config = loop.config
        self._context = context or zmq.Context.instance()
        self._socket: zmq.Socket | None = None
        self._thread: threading.Thread | None = None
        self._running = False

    def start(self) -> None:
        """Bind (raises zmq.ZMQError if the endpoint is taken) and serve in a thread."""
        if not is_loopback(self.endpoint) and self.curve is None:
            print(f"rtloop: warning: the control channel listens on {self.endpoint}, beyond "
                  "this machine, without CURVE; anyone who reaches it can change the "
                  "controller", file=sys.stderr)
        sock = self._context.socket(zmq.REP)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_RECEIVE)
        if self.curve is not None:
            self._auth = secure_server(sock, self.curve, self._context)
        try:
            sock.bind(self.endpoint)
        except zmq.ZMQError:
            sock.close(0)
            self._stop_auth()
            raise
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)  # resolves a port of 0 / *
        self._socket, self._running = sock, True
        self._thread = threading.Thread(target=self._serve, name="rtloop-control", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._stop_auth()

    def _stop_auth(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None

    def _serve(self) -> None:
        sock = self._socket
        assert sock is not None  # start() bound it
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            while self._running:
                if not poller.poll(100):
                    continue
                try:
                    frames = sock.recv_multipart(zmq.NOBLOCK)
                except zmq.ZMQError:
                    continue
                reply = self.handle_bytes(frames)
                sock.send(msgpack.packb(reply, use_bin_type=True))
        finally:
            sock.close(0)

    # ------------------------------------------------------------------ requests

    def handle_bytes(self, frames: list[bytes]) -> dict[str, Any]:
        """The reply to one request (its frames); every reply names this service."""
        return {**self._answer(frames), "service": CONTROL_SERVICE}

    def _answer(self, frames: list[bytes]) -> dict[str, Any]:
        self.requests += 1
        try:
            if len(frames) != 1:
                raise ValueError("send one frame")
            if len(frames[0]) > MAX_MESSAGE:  # MAXMSGSIZE bounds it to MAX_RECEIVE
                raise ValueError(f"{len(frames[0])} bytes: a request is at most "
                                 f"{MAX_MESSAGE} bytes")
            request = msgpack.unpackb(frames[0], raw=False, strict_map_key=True)
            if not isinstance(request, dict):
                raise ValueError("a request is a map")
        except (ValueError, TypeError, RecursionError, msgpack.UnpackException) as exc:
            self.rejected += 1
            return {"ok": False,
                    "error": _one_line(f"malformed request: {exc or type(exc).__name__}")}
        try:
            reply = {"ok": True, **self.handle(request)}
            msgpack.packb(reply, use_bin_type=True)  # a reply that cannot be sent is an error
            return reply
        except (ConfigError, ValueError, KeyError, TypeError) as exc:
            self.rejected += 1
            text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            return {"ok": False, "error": _one_line(str(text))}
        except Exception as exc:  # noqa: BLE001 - no request may end the channel
            self.rejected += 1
            return {"ok": False, "error": _one_line(f"refused: {type(exc).__name__}")}

    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        op = request.get("op")
        if op not in OPS:
            raise ValueError("a request needs an 'op': get, set, stop or status" if op is None
                             else f"unknown op {_printable(op)}: use get, set, stop or status")
        if op == "status":
            loop = self.loop
            return {"value": {"tick": loop.ticks_done, "t": loop.ticks_done * loop.period,
                              "state": loop.state.value, "requests": self.requests,
                              "rejected": self.rejected}}
        if op == "stop":
            self.loop.request_stop("the control channel")
            return {"value": "stopping at the next tick"}
        key = request.get("key")
        if not isinstance(key, str) or not key:
            raise ValueError("'key' must be a non-empty string")
        if op == "get":
            return {"value": self.get(key)}
        value = request.get("value")  # a set
        if not isinstance(value, str):
            raise ValueError("'value' must be TOML text, e.g. \"1.5\" or \"[64, 16]\"")
        applied, tick = self.set(key, value)
        return {"value": applied} if tick is None else {"value": applied, "tick": tick}

    def _joint_key(self, key: str) -> tuple[str, str]:
        parts = key.split(".", 2)
        names = [j.name for j in self.config.joints]
        if len(parts) < 3 or parts[0] != "joints" or parts[1] not in names:
            raise ValueError(f"{key}: keys look like joints.<name>.<key>, joints are "
                             f"{', '.join(names)}")
        return parts[1], parts[2]

    def get(self, key: str) -> Any:
        """A config value as the run uses it now (what ``set`` changes), else a live signal of
        the last tick (a column of the run log, e.g. ``joints.joint1.position``); or a key of
        the law across joints (``controller.<kind>.*``)."""
        if key.split(".", 1)[0] == "controller" and "controller" in self.config.raw:
            value: Any = self.config.raw
            for part in key.split("."):
                if not isinstance(value, dict) or part not in value:
                    raise KeyError(f"{key}: not set in the config")
                value = value[part]
            return value
        name, rest = self._joint_key(key)
        value = self.config.raw["joints"][name]
        for part in rest.split("."):
            if not isinstance(value, dict) or part not in value:
                break
            value = value[part]
        else:
            return value
        column = f"{name}.{rest}"
        if column in self.loop.columns:
            row = self.loop.last_row
            return None if row is None else row[self.loop.columns.index(column)]
        raise KeyError(f"{key}: not set in the config, and not a signal of the run")

    def set(self, key: str, text: str) -> tuple[Any, int | None]:
        """Validate, prepare and queue a change; the loop applies it at its next tick. Where
        the loop's queue confirms (the companion's), wait for the loop's word: the value and
        the tick it was applied at, or a ValueError saying why it was not; else (a loop in
        this process) the value and None (queued)."""
        from rtloop.core.changes import CHANGE, prepare  # here: the client needs no scipy

        records, config = prepare(self.config, key, text)
        value: Any = config.raw
        for part in key.split("."):
            value = value[part]
        change = int(records[0][CHANGE])
        if self.loop.recorder is not None:
            self.loop.recorder.event("request", change=change, key=key, value=value,
                                     tick=self.loop.ticks_done)
        queue = self.loop.changes
        queue.extend(records)
        confirm = getattr(queue, "confirm", None)
        if confirm is None:
            self.config = config
            return value, None
        try:
            tick = confirm(change, CONFIRM_SECONDS)
        except ValueError as exc:
            if str(exc).startswith("not confirmed"):
                self.config = config  # queued: the next change builds on it
            raise
        self.config = config
        return value, tick


def _printable(value: Any) -> str:
    """A value of a request, quoted in a reply: its repr, at most 80 characters."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _one_line(text: str) -> str:
    """An error reply: one line, bounded (it may quote the request, never a file)."""
    text = " ".join(text.split())
    return text if len(text) <= MAX_ERROR else text[:MAX_ERROR - 3] + "..."


class HandshakeRefused(Exception):
    """The server at the endpoint refused our handshake (CURVE needed, or not, or our key is
    not allowed): it will never answer this client."""


def request(endpoint: str, message: dict[str, Any], timeout_ms: int = 2000,
            curve: CurveClient | None = None) -> dict[str, Any]:
    """Send one request to a running loop's control channel and return its reply (without
    ``service``, checked); raises TimeoutError when nothing answers, HandshakeRefused when
    the server refused our handshake (CURVE: a server says nothing to a client it refuses),
    WrongService when another service answered (an emulator, say), ValueError for a request
    longer than :data:`MAX_MESSAGE` (never sent)."""
    data = msgpack.packb(message, use_bin_type=True)
    if len(data) > MAX_MESSAGE:
        raise ValueError(f"the request is {len(data)} bytes: the control channel takes at "
                         f"most {MAX_MESSAGE}")
    context: zmq.Context = zmq.Context.instance()
    sock = context.socket(zmq.REQ)
    if curve is not None:
        secure_client(sock, curve)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
    sock.setsockopt(zmq.SNDTIMEO, timeout_ms)
    sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE)
    monitor = watch_handshakes(sock)
    try:
        sock.connect(endpoint)
        sock.send(data)
        try:
            data = sock.recv()
        except zmq.Again:
            refusal = handshake_refusal(monitor, endpoint, curve)
            if refusal is not None:
                raise HandshakeRefused(refusal) from None
            raise TimeoutError(f"no rtloop run answers on {endpoint}") from None
        try:
            reply = msgpack.unpackb(data, raw=False)
        except (ValueError, msgpack.UnpackException):
            reply = None
        if not isinstance(reply, dict):
            raise TimeoutError(f"{endpoint} answered something that is not rtloop")
        problem = wrong_service(endpoint, reply, CONTROL_SERVICE)
        if problem is not None:
            raise WrongService(problem)
        del reply["service"]
        return reply
    finally:
        sock.disable_monitor()
        monitor.close(0)
        sock.close(0)
