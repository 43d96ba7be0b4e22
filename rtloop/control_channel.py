"""Run-time tuning: a request/reply control channel on a running loop, and its client.

Like Simulink external mode's parameter tuning: while ``rtloop run --control`` runs, another
terminal reads and sets controller parameters and the reference, or stops the run:

    rtloop get joints.joint1.controller.rac.mu_integral
    rtloop set joints.joint1.controller.rac.mu_integral "[0.3]"
    rtloop set joints.joint1.reference '{kind = "hold", value = 0.5}'
    rtloop get joints.joint1.position          # a live signal of the last tick
    rtloop stop

The server is a thread with a ZeroMQ REP socket (:data:`rtloop.endpoints.CONTROL` by default;
loopback or ipc, a warning otherwise unless CURVE is configured: ``[control.curve]``, see
:mod:`rtloop.security`). A ``set`` is validated exactly as the config file is (the same
parser, so the same ranges and one-line errors), the new controller is built in the server's
thread (its scipy design work stays off the loop), and the change is queued; the loop takes it
at the start of its next tick (a tick boundary), hands the running state over
(``adopt_state``), and records the change in the run log. The loop never waits for the channel.
What cannot change while running: a joint's controller kind and the RAC's order p (they would
change the logged signals); the plant and the driver.

Requests and replies are msgpack maps of at most :data:`MAX_MESSAGE` bytes:
``{"op": "get" | "set" | "stop" | "status", "key": str, "value": TOML text}`` ->
``{"ok": true, "value": ...}`` or ``{"ok": false, "error": str}``, each with ``"service":
"rtloop-control"`` (a client checks it: another service at the endpoint is told, not obeyed). A
malformed request gets an error reply and is counted; nothing is unpickled.
"""

from __future__ import annotations

import copy
import sys
import threading
from typing import TYPE_CHECKING, Any

import msgpack
import zmq

from rtloop import endpoints
from rtloop.config import parse_joint
from rtloop.endpoints import CONTROL_SERVICE, WrongService, wrong_service
from rtloop.errors import ConfigError
from rtloop.security import CurveClient, CurveServer, is_loopback, secure_client, secure_server
from rtloop.settings import Section, apply_overrides, parse_value

if TYPE_CHECKING:
    from zmq.auth.thread import ThreadAuthenticator

MAX_MESSAGE = 64 * 1024


class ControlChannel:
    """The server side, attached to a :class:`rtloop.loop.Loop` (see the module docstring)."""

    def __init__(self, loop: Any, endpoint: str = endpoints.CONTROL,
                 context: zmq.Context | None = None, curve: CurveServer | None = None) -> None:
        self.loop = loop
        self.endpoint = endpoint
        self.curve = curve
        self._auth: ThreadAuthenticator | None = None
        self.requests = 0
        self.rejected = 0
        self._tables = {j.name: copy.deepcopy(loop.config.raw["joints"][j.name])
                        for j in loop.config.joints}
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
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE)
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
            # MAXMSGSIZE already bounds the frame; unpackb takes no size limit of its own.
            request = msgpack.unpackb(frames[0], raw=False, strict_map_key=True)
            if not isinstance(request, dict):
                raise ValueError("a request is a map")
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            self.rejected += 1
            return {"ok": False, "error": f"malformed request: {exc}"}
        try:
            return {"ok": True, **self.handle(request)}
        except (ConfigError, ValueError, KeyError, TypeError) as exc:
            self.rejected += 1
            text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            return {"ok": False, "error": str(text)}

    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        op = request.get("op")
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
        if op == "set":
            value = request.get("value")
            if not isinstance(value, str):
                raise ValueError("'value' must be TOML text, e.g. \"1.5\" or \"[64, 16]\"")
            return {"value": self.set(key, value)}
        raise ValueError(f"unknown op {op!r}: use get, set, stop or status")

    def _joint_key(self, key: str) -> tuple[int, str, str]:
        parts = key.split(".", 2)
        names = [j.name for j in self.loop.config.joints]
        if len(parts) < 3 or parts[0] != "joints" or parts[1] not in names:
            raise ValueError(f"{key}: keys look like joints.<name>.<key>, joints are "
                             f"{', '.join(names)}")
        return names.index(parts[1]), parts[1], parts[2]

    def get(self, key: str) -> Any:
        """A config value as the run uses it now (what ``set`` changes), else a live signal of
        the last tick (a column of the run log, e.g. ``joints.joint1.position``)."""
        j, name, rest = self._joint_key(key)
        value: Any = self._tables[name]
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

    def set(self, key: str, text: str) -> Any:
        """Validate, prepare and queue a change; it takes effect at the next tick."""
        j, name, rest = self._joint_key(key)
        value = parse_value(text, "control channel", key)  # nesting bounded: no RecursionError
        table = apply_overrides({"joints": {name: self._tables[name]}},
                                [f"joints.{name}.{rest}={text}"], "control channel")
        table = table["joints"][name]
        config = self.loop.config
        old = config.joints[j]
        new = parse_joint(name, Section(table, "control channel", f"joints.{name}"),
                          config.run.period)
        if new.controller_kind != old.controller_kind:
            raise ValueError(f"{key}: the controller kind cannot change while running")
        controller = None
        if new.controller != self.loop.controller_settings[j]:
            if getattr(new.controller, "order", None) != getattr(old.controller, "order", None):
                raise ValueError(f"{key}: the RAC's order p cannot change while running")
            from rtloop.control import make_controller  # here: the client needs no scipy

            controller = make_controller(new.controller_kind, new.controller, config.run.period)
        self.loop.changes.append({"joint": j, "controller": controller,
                                  "controller_settings": new.controller,
                                  "reference": new.reference, "disturbance": new.disturbance,
                                  "vmax": new.vmax, "key": key, "value": value})
        self._tables[name] = table
        return value


def request(endpoint: str, message: dict[str, Any], timeout_ms: int = 2000,
            curve: CurveClient | None = None) -> dict[str, Any]:
    """Send one request to a running loop's control channel and return its reply (without
    ``service``, checked); raises TimeoutError (also when CURVE refuses us: the server then
    says nothing), WrongService when another service answered (an emulator, say)."""
    context: zmq.Context = zmq.Context.instance()
    sock = context.socket(zmq.REQ)
    if curve is not None:
        secure_client(sock, curve)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
    sock.setsockopt(zmq.SNDTIMEO, timeout_ms)
    sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE)
    try:
        sock.connect(endpoint)
        sock.send(msgpack.packb(message, use_bin_type=True))
        try:
            data = sock.recv()
        except zmq.Again:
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
        sock.close(0)
