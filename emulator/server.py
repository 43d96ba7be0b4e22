"""The emulator process's link: the card of :mod:`emulator.daq_card` served over ZeroMQ.

A REP socket that speaks to REQ clients in small msgpack maps with str keys, at channel level
as comedi does: a subdevice (0 A/D, 1 D/A, 2 DI, 3 DO), a channel, a range code, raw codes
(the link itself: :mod:`rtloop.wire.daq`). Never pickle. Requests (``op``) and replies (``ok``:
true, or false with ``error``; every reply has ``service``: ``"rtloop-emulator"``, so that a
client that reached another service can tell):

- every ``hello`` and ``io`` reply carries ``boot``, a random id of the serving process: a
  client that sees it change knows the emulator restarted under it.
- ``hello`` -> ``protocol``, ``clock``, ``period_ns``, ``physics_step_ns``, ``time_ns`` and the
  card (``board``, ``ai``: channels, maxdata, ranges; ``ao``; ``di``/``do`` bit counts), and
  ``calibration``: the rig table's calibration it serves (:func:`rtloop.settings.rig.calibration`,
  dotted keys such as ``rig.joints.joint1.pot_gain``), which the driver compares with its own.
- ``reset`` -> plant, sensors and card back to power-on (amplifier off), time 0; injected
  faults stay until ``clear``.
- ``io`` with ``write``: [[subdevice, channel, value], ...] (D/A codes, DO bits), ``advance``:
  n control periods (``lockstep`` only), ``read``: [[subdevice, channel, range], ...], done in
  that order -> ``read``: [codes or bits], ``time_ns``. An ``io`` with the ``seq`` of the one
  before it is a retry: it gets the same reply again and is not executed twice.
- ``scan`` with ``read``: [[subdevice, channel, range], ...] (``realtime`` over ``shm://``
  only; ``[]`` stops it): from now on the card acquires these channels at every physics step on
  its own clock, as a pacer-clocked comedi command does (``scan_begin_src`` TRIG_TIMER into the
  card's buffer), and the newest scan is published in the link's scan mailbox
  (:meth:`rtloop.wire.shm.ShmServer.publish_scan`: ``ok``, ``boot``, ``time_ns``, ``read``,
  ``service``, as an ``io`` reply, and ``seq``: that of the last ``io`` carried out, so a driver
  can take a scan that shows its last write; an ``io`` that writes publishes one at once), so a
  driver reads it without a request. A ``reset`` or the ``silence`` fault stops the publishing
  (an unplugged card acquires nothing).
- ``fault`` with ``action``: ``freeze`` / ``noise`` (``std`` V) / ``disconnect`` (``volts``) on
  ``subdevice``/``channel``, ``silence`` (answer nothing for ``seconds``, default forever, then
  drop what queued up meanwhile), or ``clear``; its numbers finite (``seconds`` may be inf).
- ``status`` -> counters: requests, errors (malformed or refused), dropped, retried, stalls.

Clocks. ``lockstep``: time moves only by ``advance``, so a run is reproducible and as fast as the
link allows. ``realtime``: the card integrates at its physics step on CLOCK_MONOTONIC, catching
up to the present before each request, so a read returns the latest sample, like hardware (a lag
beyond 0.2 s is counted as a stall and skipped, not replayed); while it scans, it also wakes at
every physics step to acquire and publish the scan.

Limits: ``zmq.MAXMSGSIZE`` (a larger message drops its sender's connection, inside ZeroMQ),
bounded msgpack lengths; a malformed request gets an error reply and is counted, never a crash.
Binds loopback (or ipc) by default. While it serves, the process holds /dev/cpu_dma_latency at
0 us (``[emulator] hold_cpu_dma_latency``, default true) where permitted.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import msgpack
import zmq

from emulator import add_arguments
from emulator.config import (
    EmulatorConfig,
    EmulatorSettings,
    check_endpoint,
    load_emulator_config,
    parse_settings,
)
from emulator.daq_card import CardError, DaqCard, card_params
from emulator.plant import make_plant
from emulator.sensors import sensor_params
from rtloop.errors import ConfigError, ExitCode
from rtloop.settings.declare import Section
from rtloop.settings.rig import calibration
from rtloop.system.endpoints import EMULATOR_SERVICE
from rtloop.system.process import hold_dma_latency, on_stop_signals, online_cpus, parent_watch
from rtloop.system.security import (
    CurveServer,
    curve_server_socket,
    is_loopback,
    start_authenticator,
)
from rtloop.wire import shm
from rtloop.wire.daq import MAX_MESSAGE, PROTOCOL, unpack

MAX_ADVANCE = 100_000  # control periods in one request
MAX_LAG = 0.2  # s: a realtime emulator further behind than this skips ahead (a stall)


def make_card(config: EmulatorConfig, settings: EmulatorSettings) -> DaqCard:
    """The config's plant inside the card, at the config's physics step and seed, with the rig
    table's sensors, wiring and amplifiers (the true ones of ``[emulator.truth]``); its hello
    reports the rig's calibration, which the driver compares with its own."""
    h = config.physics_step
    plant = make_plant(config.plant.kind, config.plant.params, h)
    rig = config.rig
    card = card_params(settings.card, rig, settings.hardware, config.file)
    hardware = settings.hardware or rig.joints
    sensors = [sensor_params(j, not settings.card.ideal_sensors) for j in hardware]
    return DaqCard(card, sensors, plant, h, config.plant.substeps, config.run.seed,
                   calibration=calibration(rig))


class RequestError(ValueError):
    """A request that is well-formed msgpack but not a valid request."""


def _ints(item: Any, n: int, what: str) -> list[int]:
    if (not isinstance(item, list) or len(item) != n
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in item)):
        raise RequestError(f"{what}: each item must be [{n} integers] (got {item!r:.80})")
    return item


def _number(msg: dict, name: str, default: float, forever: bool = False) -> float:
    """The finite number ``name`` of ``msg`` (``forever``: +inf too, e.g. a silence's
    ``seconds``); NaN and infinities would reach the card's arithmetic as they are."""
    value = msg.get(name, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RequestError(f"{name} must be a number")
    value = float(value)
    if not (math.isfinite(value) or (forever and value == math.inf)):
        raise RequestError(f"{name} must be a finite number (got {value!r})")
    return value


MULTIPART, DROPPED = object(), object()  # what a link's receive says instead of a request
LOCKSTEP_SPIN = 0.0  # s: the shm link's busy wait for the next request (0: see rtloop.wire.shm)


class ZmqLink:
    """The server's ZeroMQ REP socket (ipc:// or tcp://): one request, then its reply."""

    def __init__(self, endpoint: str, context: zmq.Context, curve: CurveServer | None) -> None:
        self.context, self.curve = context, curve
        self._timeout_ms = 100
        self.socket = self._bind(endpoint)
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def _bind(self, endpoint: str) -> zmq.Socket:
        sock = self.context.socket(zmq.REP)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, 1000)
        sock.setsockopt(zmq.SNDHWM, 1000)
        sock.setsockopt(zmq.RCVTIMEO, self._timeout_ms)
        if self.curve is not None:
            curve_server_socket(sock, self.curve)
        sock.bind(endpoint)
        return sock

    def receive(self, timeout: float) -> Any:
        """A request's bytes, None after ``timeout`` s, or MULTIPART (answer it an error)."""
        timeout_ms = max(1, round(timeout * 1000))
        sock = self.socket
        if timeout_ms != self._timeout_ms:
            sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
            self._timeout_ms = timeout_ms
        try:
            body = sock.recv()
        except zmq.Again:
            return None
        if sock.getsockopt(zmq.RCVMORE):  # a multi-part request: not ours
            while sock.getsockopt(zmq.RCVMORE):
                sock.recv()
            return MULTIPART
        return body

    def send(self, reply: bytes) -> bool:
        try:
            self.socket.send(reply, zmq.NOBLOCK)
            return True
        except zmq.ZMQError:  # the client went away: its loss
            return False

    def drop_pending(self) -> None:
        """Drop whatever queued up: a fresh socket on the same endpoint."""
        self.socket.close(0)
        self.socket = self._bind(self.endpoint)

    def close(self) -> None:
        self.socket.close(0)
        if self.endpoint.startswith("ipc://"):
            try:
                os.unlink(self.endpoint[len("ipc://"):])
            except OSError:
                pass


class ShmLink:
    """The server's shared-memory link (:mod:`rtloop.wire.shm`): the same requests, replies."""

    def __init__(self, endpoint: str, spin: float) -> None:
        self.server = shm.ShmServer(endpoint, MAX_MESSAGE)
        self.endpoint, self.spin = self.server.endpoint, spin
        self._malformed = 0

    def receive(self, timeout: float) -> Any:
        """A request's bytes, None after ``timeout`` s, or DROPPED (one malformed: counted)."""
        body = self.server.receive(timeout, self.spin)
        if body is None and self.server.malformed != self._malformed:
            self._malformed = self.server.malformed
            return DROPPED
        return body

    def send(self, reply: bytes) -> bool:
        self.server.send(reply)
        return True

    def drop_pending(self) -> None:
        self.server.drop_pending()

    def close(self) -> None:
        self.server.close()


class DaqServer:
    """Serves one :class:`DaqCard` on ``endpoint`` with the ``lockstep`` or ``realtime`` clock."""

    def __init__(self, card: DaqCard, clock: str, period: float, endpoint: str,
                 context: zmq.Context | None = None, curve: CurveServer | None = None) -> None:
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"unknown clock {clock!r}")
        self.card, self.clock, self.period = card, clock, period
        self.h_ns = round(card.h * 1e9)
        self._own_context = context is None
        self.context = context or zmq.Context()
        self.curve = curve
        if endpoint.startswith(shm.SCHEME):
            if curve is not None:
                raise ValueError("CURVE is for the network: shm:// stays on this machine")
            self._auth = None
            self.link: ZmqLink | ShmLink = ShmLink(
                endpoint, LOCKSTEP_SPIN if clock == "lockstep" else 0.0)
        else:
            self._auth = start_authenticator(self.context, curve) if curve else None
            self.link = ZmqLink(endpoint, self.context, curve)
        self.endpoint = self.link.endpoint
        self.counters = {"requests": 0, "errors": 0, "dropped": 0, "retried": 0, "stalls": 0}
        self.last_error = ""
        self._silent_until = 0.0
        self._last_seq: Any = None
        self._last_reply = b""
        self._scan: list[list[int]] = []  # the channels each physics step acquires (``scan``)
        self._applied_seq = 0  # the seq of the last io carried out, told in every scan
        self._start_ns = time.monotonic_ns()
        # Told in every hello and io reply: a driver that sees it change knows a new process
        # answers at its endpoint (an emulator restarted mid-run) and stops.
        self.boot = int.from_bytes(os.urandom(6), "big")
        self._ops: dict[str, Callable[[dict], dict]] = {
            "hello": self._hello, "reset": self._reset, "io": self._io, "scan": self._scan_op,
            "fault": self._fault, "status": self._status}

    # ------------------------------------------------------------------ serving

    def serve(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        """Answer requests until ``should_stop()`` (checked at least every 100 ms)."""
        realtime = self.clock == "realtime"
        wait = 0.1  # s: wake up to check for a stop
        if realtime:
            wait = 0.001  # the physics needs a turn every ms
            self._start_ns = time.monotonic_ns() - self.card.steps * self.h_ns
        elif self.card.params.wall_watchdog > 0:  # its wall-clock watchdog needs a turn too
            wait = max(0.001, min(0.1, round(self.card.params.wall_watchdog * 200) / 1000))
        link = self.link
        check_wall_watchdog = self.card.check_wall_watchdog
        while not should_stop():
            check_wall_watchdog()  # lockstep: card time stops with a dead controller
            if realtime:
                self._catch_up()
            if self._silent_until:
                self._keep_silent(should_stop)
                continue
            timeout = wait
            if self._scan:  # wake at the next physics step to acquire it
                timeout = max(20e-6, (self._start_ns + (self.card.steps + 1) * self.h_ns
                                      - time.monotonic_ns()) * 1e-9)
            body = link.receive(timeout)
            if body is None:
                continue
            self.counters["requests"] += 1
            if body is DROPPED:  # malformed at the link's level: no reply to send
                self.counters["dropped"] += 1
                self._error("a malformed message on the shared-memory link (too long or torn)")
                continue
            if body is MULTIPART:
                reply = self._error("a request is one msgpack frame")
            else:
                if realtime:
                    self._catch_up()
                reply = self.reply(body)
            if not link.send(reply):
                self.counters["dropped"] += 1

    def _keep_silent(self, should_stop: Callable[[], bool]) -> None:
        """The ``silence`` fault: answer nothing until it ends, then drop whatever queued up,
        as a card that was unplugged would."""
        while time.monotonic() < self._silent_until and not should_stop():
            self.card.check_wall_watchdog()
            if self.clock == "realtime":
                self._catch_up(publish=False)
            time.sleep(0.001)
        self._silent_until = 0.0
        self.link.drop_pending()

    def _catch_up(self, publish: bool = True) -> None:
        """Realtime: the card's physics up to the present; then its newest scan, if scanning."""
        card = self.card
        due = (time.monotonic_ns() - self._start_ns) // self.h_ns
        lag = due - card.steps
        if lag * self.h_ns > MAX_LAG * 1e9:
            self.counters["stalls"] += 1
            self._start_ns += lag * self.h_ns
        elif lag > 0:
            card.run(lag)
        else:
            return
        if publish and self._scan:
            self._publish_scan()

    def _publish_scan(self) -> None:
        """The scan's channels now, in the link's scan mailbox, stamped with the time of the
        physics step they were acquired at (CLOCK_MONOTONIC ns)."""
        card, steps = self.card, self.card.steps
        read = card.read
        scan = {"ok": True, "boot": self.boot, "seq": self._applied_seq,
                "time_ns": steps * self.h_ns,
                "read": [read(s, c, r) for s, c, r in self._scan],
                "service": EMULATOR_SERVICE}
        assert isinstance(self.link, ShmLink)  # _scan_op refuses the others
        self.link.server.publish_scan(self._start_ns + steps * self.h_ns, msgpack.packb(scan))

    def reply(self, body: bytes) -> bytes:
        """The packed reply to one packed request; errors become ``ok: false`` and count."""
        try:
            msg = unpack(body)
            if not isinstance(msg, dict) or not isinstance(msg.get("op"), str):
                raise RequestError("a request is a map with a string 'op'")
            op = self._ops.get(msg["op"])
            if op is None:
                raise RequestError(f"unknown op {msg['op']!r:.40} (one of {', '.join(self._ops)})")
            if op == self._io and msg.get("seq") is not None and msg.get("seq") == self._last_seq:
                self.counters["retried"] += 1
                return self._last_reply
            result = op(msg)
        except (RequestError, CardError, ValueError, TypeError, OverflowError) as exc:
            return self._error(str(exc))
        except Exception as exc:  # noqa: BLE001 - a bug must not take the card down
            return self._error(f"internal error: {type(exc).__name__}: {exc}")
        result["service"] = EMULATOR_SERVICE
        packed = msgpack.packb(result)
        if op == self._io:
            self._last_seq, self._last_reply = msg.get("seq"), packed
        return packed

    def _error(self, message: str) -> bytes:
        self.counters["errors"] += 1
        self.last_error = message
        return msgpack.packb({"ok": False, "error": message, "service": EMULATOR_SERVICE})

    # ------------------------------------------------------------------ ops

    def _hello(self, msg: dict) -> dict:
        return {"ok": True, "protocol": PROTOCOL, "clock": self.clock, "boot": self.boot,
                "period_ns": round(self.period * 1e9), "physics_step_ns": self.h_ns,
                "time_ns": self.card.steps * self.h_ns, **self.card.info()}

    def _reset(self, msg: dict) -> dict:
        self.card.reset()
        self._scan = []
        self._applied_seq = 0
        self._last_seq = None
        self._start_ns = time.monotonic_ns()
        return {"ok": True, "time_ns": 0}

    def _io(self, msg: dict) -> dict:
        card = self.card
        writes, reads = msg.get("write", []), msg.get("read", [])
        if not isinstance(writes, list) or not isinstance(reads, list):
            raise RequestError("write and read must be arrays")
        advance = msg.get("advance", 0)
        if isinstance(advance, bool) or not isinstance(advance, int) \
                or not 0 <= advance <= MAX_ADVANCE:
            raise RequestError(f"advance must be an integer 0..{MAX_ADVANCE}")
        if advance and self.clock != "lockstep":
            raise RequestError("advance: this emulator runs the realtime clock")
        writes = [_ints(w, 3, "write") for w in writes]
        reads = [_ints(r, 3, "read") for r in reads]
        for subdevice, channel, value in writes:
            card.write(subdevice, channel, value)
        if advance:
            card.advance(advance)
        seq = msg.get("seq")
        if isinstance(seq, int) and not isinstance(seq, bool):
            self._applied_seq = seq
        if writes and self._scan:  # at once, a scan that shows what the write did
            self._publish_scan()
        read = card.read
        return {"ok": True, "seq": msg.get("seq"), "boot": self.boot,
                "time_ns": card.steps * self.h_ns,
                "read": [read(s, c, r) for s, c, r in reads]}

    def _scan_op(self, msg: dict) -> dict:
        if self.clock != "realtime" or not isinstance(self.link, ShmLink):
            raise RequestError("scan: a realtime card over the shm:// link acquires on its own "
                               "clock (in lockstep, or over a socket, read with io)")
        reads = msg.get("read", [])
        if not isinstance(reads, list) or len(reads) > 64:
            raise RequestError("scan: read must be an array of at most 64 channels")
        reads = [_ints(r, 3, "read") for r in reads]
        for subdevice, channel, range_code in reads:  # what io's read would refuse
            self.card.read(subdevice, channel, range_code)  # CardError
        self._scan = reads
        if reads:
            self._publish_scan()  # the first one now: a read right after finds one
        return {"ok": True, "boot": self.boot, "time_ns": self.card.steps * self.h_ns}

    def _fault(self, msg: dict) -> dict:
        action = msg.get("action")
        if not isinstance(action, str):
            raise RequestError("fault: give an 'action'")
        if action == "silence":
            seconds = _number(msg, "seconds", math.inf, forever=True)
            self._silent_until = time.monotonic() + seconds if seconds > 0 else 0.0
        else:
            subdevice, channel = msg.get("subdevice", 0), msg.get("channel", 0)
            _ints([subdevice, channel], 2, "fault")
            self.card.inject(action, subdevice, channel, _number(msg, "std", 0.0),
                             _number(msg, "volts", 0.0))
        return {"ok": True, "time_ns": self.card.steps * self.h_ns}

    def _status(self, msg: dict) -> dict:
        card = self.card
        return {"ok": True, "time_ns": card.steps * self.h_ns, "enabled": card.enabled,
                "watchdog_tripped": card.watchdog_tripped, "motor": list(card.motor),
                "last_error": self.last_error,
                **self.counters}

    def close(self) -> None:
        self.link.close()
        if self._auth is not None:
            self._auth.stop()
        if self._own_context:
            self.context.term()


def warn_if_not_loopback(endpoint: str, curve: bool = False) -> None:
    """Say so on stderr when the card listens beyond this machine without CURVE."""
    if not curve and not is_loopback(endpoint):
        print(f"emulator: warning: listening on {endpoint}, beyond loopback, with no "
              "authentication (set [emulator.curve])", file=sys.stderr)


# ---------------------------------------------------------------------------- the process


def hold_cpu_dma_latency() -> Any:
    """Hold /dev/cpu_dma_latency at 0 us while the returned file stays open: idle CPUs then
    poll instead of halting, which on this VM makes a round trip 3-4x faster. Where it is
    refused, say so once and carry on (returns None)."""
    try:
        return hold_dma_latency()
    except OSError as exc:
        print(f"emulator: note: cannot hold /dev/cpu_dma_latency at 0 "
              f"({exc.strerror or exc}): round trips will be slower", file=sys.stderr)
        return None


class _Stop(Exception):
    """Raised by the signal handler to leave the serving loop."""


def _serve_can(args: Any) -> int:
    """``rtloop emulator`` on a config whose driver is ``can``: the emulated VESC drive(s)
    behind a socketcand server (:mod:`emulator.can_server`); ``--endpoint tcp://HOST:PORT``
    chooses where it listens."""
    from emulator import can_server

    argv = [args.config, *(f"--set={s}" for s in args.set or [])]
    if args.clock:
        argv += ["--clock", args.clock]
    if args.endpoint:
        host, _, port = args.endpoint.removeprefix("tcp://").rpartition(":")
        if not args.endpoint.startswith("tcp://") or not port.isdigit():
            print(f"emulator: a CAN drive listens on tcp://HOST:PORT (got {args.endpoint})",
                  file=sys.stderr)
            return 2
        argv += ["--host", host.strip("[]"), "--port", port]
    return can_server.main(argv)


def place_for_realtime(realtime: Any) -> None:
    """A realtime run's emulator (``[run.realtime] emulator_priority``, ``emulator_cpu``,
    ``cpu``): SCHED_FIFO below the loop, so that the loop's every read waits on a peer that
    other load cannot delay; when the loop is pinned, on its CPU (``same``: the emulator runs
    while the loop waits for it) or on the others (``other``). This process exits with the
    run: nothing to undo. A refusal is a note and the run goes on."""
    cpu, fifo = realtime.cpu, realtime.emulator_fifo
    try:
        cpus = online_cpus()  # not this process's mask: it may be the loop's, inherited
        if cpu >= 0 and realtime.emulator_cpu == "same":
            os.sched_setaffinity(0, {cpu})
        elif cpu >= 0 and cpus - {cpu}:
            os.sched_setaffinity(0, cpus - {cpu})
        if fifo > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
    except OSError as exc:
        print(f"emulator: note: SCHED_FIFO {fifo} / CPU placement ({realtime.emulator_cpu} "
              f"as cpu {cpu}) refused "
              f"({exc.strerror}); serving at the default priority", file=sys.stderr)


def run(args: Any) -> int:
    """Load the config, bind, print one JSON line ``{"ready": true, "endpoint": ...}`` on
    stdout, serve until SIGINT/SIGTERM/SIGHUP (or the parent's end). Raises ConfigError."""
    import json

    config = load_emulator_config(args.config, list(args.set or []), args.config_name)
    if config.driver_kind == "can":  # the config's hardware is a CAN drive, not the card
        return _serve_can(args)
    settings = parse_settings(config)
    endpoint = settings.endpoint
    if args.endpoint:
        endpoint = check_endpoint(Section({}, "command line", ""), "--endpoint",
                                  args.endpoint)
    clock = args.clock or config.run.clock
    if clock == "realtime":
        place_for_realtime(config.run.realtime)  # before ZeroMQ's threads: they inherit it
    card = make_card(config, settings)
    try:
        server = DaqServer(card, clock, config.run.period, endpoint, curve=settings.curve)
    except (zmq.ZMQError, OSError, ValueError) as exc:
        print(f"emulator: cannot listen on {endpoint}: {exc}", file=sys.stderr)
        return int(ExitCode.DRIVER)
    warn_if_not_loopback(server.endpoint, settings.curve is not None)
    stop: list[str] = []

    def on_signal(name: str) -> None:
        stop.append(name)
        raise _Stop  # out of a blocking recv at once, not at its next timeout

    parent_gone = parent_watch() if args.exit_with_parent else (lambda: False)

    def should_stop() -> bool:
        if parent_gone():
            stop.append("the end of its parent")
        return bool(stop)

    latency = hold_cpu_dma_latency() if settings.hold_cpu_dma_latency else None
    if clock == "realtime":  # no full collection of the imports' objects mid-request
        import gc

        gc.collect()
        gc.freeze()
    try:
        with on_stop_signals(on_signal):
            print(json.dumps({"ready": True, "service": EMULATOR_SERVICE,
                              "endpoint": server.endpoint, "clock": clock,
                              "protocol": PROTOCOL, "pid": os.getpid()}), flush=True)
            server.serve(should_stop)
    except _Stop:
        pass
    finally:
        server.close()
        if latency is not None:
            latency.close()
    c = server.counters
    print(f"emulator: stopped by {stop[0] if stop else 'request'} at t = {card.time:.3f} s: "
          f"{c['requests']} requests, {c['errors']} errors, {c['dropped']} dropped, "
          f"{c['retried']} retried, {c['stalls']} stalls", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m emulator",
        description="The hardware-in-the-loop emulator: a PCL-818L-style card and the "
                    "config's plant, served over ZeroMQ.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        print(f"emulator: config error: {exc}", file=sys.stderr)
        return int(ExitCode.CONFIG)
