"""The ``daq`` driver: a PCL-818L-style card behind the emulator's link (:mod:`emulator.server`),
or any server of the same protocol.

Channel level, as comedi is: each joint's potentiometer and tacho are A/D channels read with a
range (gain) code, its motor command one D/A channel, the amplifier's enable a DO bit and its
ready signal a DI bit. The card tells its ranges and resolution in its hello (as
``comedi_get_range`` / ``comedi_get_maxdata`` would); the wiring and calibration of the rig
table (``[rig]``, per joint ``[rig.joints.<name>]``, :mod:`rtloop.settings.rig`: the same table the
emulated card is built from) turn codes into physical units with comedi's ``to_phys`` /
``from_phys`` (:func:`rtloop.wire.daq.comedi_to_phys`, the very function the card and the
in-process path use):

- position ``q = (to_phys(raw) - pot_offset) / pot_gain`` (V/rad, V),
- velocity ``q' = to_phys(raw) / tacho_gain`` (V per rad/s),
- D/A code ``from_phys(V / amplifier_gain + amplifier_offset)`` on the D/A's 0..10 V range
  (:func:`rtloop.wire.daq.dac_code`): the amplifier maps 0..10 V onto -12..+12 V; the most it
  gives the motor (``voltage_bounds``) is the D/A's range through ``amplifier_gain`` about
  ``amplifier_offset``, within the supply, and what it gives for a voltage (``motor_voltage``,
  the log's ``voltage_applied``) the code's output through the same amplifier.

The emulator's hello reports the calibration it serves; where it differs from this run's rig
table the driver refuses at open with one line naming the key (a :class:`DriverError`, exit 3).

No ``endpoint``: :meth:`DaqDriver.open` starts its own emulator as a child process
(:mod:`rtloop.system.launch`) on a private ``ipc://`` path, with the run's effective config, waits
for it to be ready, and stops it in :meth:`close`. With an ``endpoint`` it connects to one already
running (``rtloop emulator CONFIG`` in another terminal, or on another host over tcp).

One exchange per tick in ``lockstep``: ``write`` sends the D/A codes, "advance one period" and
the reads of the next tick, whose codes ``read`` then returns (the card's time does not move in
between). In ``realtime`` the card runs on its own clock. Over ``shm://`` (``scan``, the
default) the driver starts the card's pacer-clocked scan of its channels at open (the ``scan``
request: the card acquires them at every physics step, as a comedi command with a timer does),
and ``read`` takes the newest scan from the shared memory, with no request and no process
switch; a scan older than ``scan_age`` (the card is late: a stall, a fault, a restart) is waited
for up to ``timeout``, then asked for by an exchange, with that exchange's checks, retries and
errors. Otherwise ``read`` is an exchange. ``write``
sends its D/A codes and returns, as a card's register write does: the next exchange (the next
tick's read, or the safe stop) first takes the write's reply, with the same checks and retries,
so a refused or lost write ends the run one tick later, and the tick does not wait a round trip
for an acknowledgement. Every exchange waits at most ``timeout`` per attempt, ``retries`` more
attempts on a fresh socket (a retry carries the same ``seq``, so the card does not run it
twice); then a :class:`rtloop.errors.DriverError` says the emulator is dead or silent.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import zmq

from drivers.base import Driver, Sample, check_rails
from rtloop.errors import DriverError
from rtloop.settings.declare import Section, read_setting, read_settings, setting
from rtloop.settings.rig import calibration, calibration_mismatch, motor_bound
from rtloop.system.endpoints import EMULATOR_SERVICE, wrong_service
from rtloop.system.security import CurveClient, parse_curve_client, secure_client
from rtloop.wire import shm
from rtloop.wire.daq import (
    PROTOCOL,
    SUBDEV_AI,
    SUBDEV_AO,
    SUBDEV_DI,
    SUBDEV_DO,
    amplifier_output,
    comedi_to_phys,
    dac_code,
    dac_output,
    endpoint_problem,
    unpack,
)
from rtloop.wire.shm import ShmClient


@dataclass(frozen=True)
class DaqParams:
    """``[driver.daq]``: the link (the wiring and calibration are the rig table's)."""

    endpoint: str | None = setting(None, "a running emulator's ipc://, tcp:// or shm:// "
                                         "endpoint; unset: start a child")
    child_link: str = setting("shm", "the link to that child: shared memory (faster) or ipc",
                              choices=("shm", "ipc"))
    timeout: float = setting(0.05, "s per attempt of an exchange", gt=0.0, le=60.0)
    retries: int = setting(2, "more attempts, each on a fresh socket", ge=0, le=100)
    reset: bool = setting(True, "reset the emulated plant at the start")
    scan: bool = setting(True, "realtime over shm://: read the card's newest scan, acquired "
                               "on its own clock, instead of asking for each sample")
    scan_age: float = setting(0.002, "s: the oldest scan a read takes (at least two physics "
                                     "steps); older, it waits for the next, then asks",
                              gt=0.0, le=1.0)
    curve: CurveClient | None = None  # for an emulator with [emulator.curve]


# The safe stop's attempts at most (each of driver.daq.timeout): a dead link must not hold the
# stop for retries x timeout, however many retries the run's exchanges are allowed.
SAFE_STOP_ATTEMPTS = 3
_MOVED = ("pot_channels", "tacho_channels", "ao_channels", "pot_range", "tacho_range",
          "pot_gain", "pot_offset", "tacho_gain", "amplifier_gain", "amplifier_offset",
          "enable_bit", "ready_bit")


def parse(s: Section) -> DaqParams:
    for name in _MOVED:
        if s.has(name):
            raise s.error(name, "the wiring and calibration are written once, in [rig] (per "
                                "joint: [rig.joints.<name>])")
    endpoint = read_setting(DaqParams, s, "endpoint") or None  # "": none, as absent
    if endpoint is not None and (problem := endpoint_problem(endpoint)) is not None:
        raise s.error("endpoint", problem)
    params = read_settings(DaqParams, s, endpoint=endpoint,
                           curve=parse_curve_client(s.section("curve")))
    if params.curve is not None and endpoint is not None and endpoint.startswith(shm.SCHEME):
        raise s.error("curve", "CURVE is for the network: a shm:// link stays on this machine")
    s.finish()
    return params


class DaqDriver(Driver):
    """See the module docstring."""

    kind = "daq"
    parse = staticmethod(parse)
    keys = DaqParams
    tables = {"curve": CurveClient}
    # The card's D/A drives a voltage amplifier: volts (a torque amplifier behind it would still
    # be volts at the card).
    command_interfaces = ("voltage",)

    def __init__(self, params: DaqParams, config: Any) -> None:
        self.params, self.config = params, config
        dof = config.plant.dof
        self.dof = dof
        rig = self.rig = config.rig
        self.joints = rig.joints  # the calibration this driver converts with
        self.pot = [j.pot_channel for j in rig.joints]
        self.tacho = [j.tacho_channel for j in rig.joints]
        self.ao = [j.ao_channel for j in rig.joints]
        self.enable_bit, self.ready_bit = rig.enable_bit, rig.ready_bit
        self.lockstep = config.run.clock == "lockstep"
        self._reads = ([[SUBDEV_AI, j.pot_channel, j.pot_range] for j in rig.joints]
                       + [[SUBDEV_AI, j.tacho_channel, j.tacho_range] for j in rig.joints])
        if self.ready_bit >= 0:
            self._reads.append([SUBDEV_DI, self.ready_bit, 0])
        self.endpoint = params.endpoint or ""
        self.child: Any = None
        self._launched: Any = None  # the child launch() started, until open() waits for it
        self.context: zmq.Context | None = None
        self.link: ShmClient | ZmqClient | None = None
        self.hello: dict[str, Any] = {}
        self._enabled = False  # the amplifier: enabled by the first write
        self._boot: int | None = None  # the emulator process's id, from its hello
        self._seq = 0
        self._pending: Sample | None = None
        self._unanswered: tuple[bytes, str] | None = None  # a posted request (realtime write)
        self._timeout_ms = max(1, round(params.timeout * 1000))
        self._scanning = False  # the card publishes its scans (realtime over shm, at open)
        physics_step = config.run.period / config.physics_substeps
        self._scan_age_ns = round(max(params.scan_age, 2 * physics_step) * 1e9)
        self.scan_reads = 0  # reads that took the card's scan
        self.late_scans = 0  # reads that found the newest scan too old and asked instead
        self._written_seq = 0  # the seq of the last write: a scan after it carries one as high
        self.last_written: list[float] = [0.0] * dof
        # What the amplifier can give each motor: unknown (0 V) until the hello.
        self._bounds = [0.0] * dof
        self._bound_reasons = ["no hello from the card yet"] * dof

    # ------------------------------------------------------------------ the link

    def _connect(self) -> None:
        """The transport the endpoint's scheme names: shared memory or a ZeroMQ socket."""
        if self.endpoint.startswith(shm.SCHEME):
            self.link = ShmClient(self.endpoint)
        else:
            assert self.context is not None  # open() made it
            self.link = ZmqClient(self.context, self.endpoint, self.params.curve,
                                  self._timeout_ms)

    def _exchange(self, message: dict[str, Any], what: str, attempts: int | None = None,
                  ) -> dict[str, Any]:
        """Send one request, return its reply; DriverError after the bounded wait."""
        self._settle()
        data = msgpack.packb(message)
        attempts = self.params.retries + 1 if attempts is None else attempts
        return self._answer(self._attempts(data, what, attempts), what)

    def _post(self, message: dict[str, Any], what: str) -> None:
        """Send one request and return at once: the next exchange takes its reply first
        (:meth:`_settle`), with the same checks, retries and errors as :meth:`_exchange`. A
        scanning card is not woken for it: it wakes at every physics step and takes it then,
        and the loop's CPU sends no wake-up (on another CPU: an interrupt there and back)."""
        self._settle()
        data = msgpack.packb(message)
        link = self.link
        assert link is not None  # open() connected it
        posted = (link.post(data, wake=False) if self._scanning and isinstance(link, ShmClient)
                  else link.post(data))
        if posted:
            self._unanswered = (data, what)
        else:  # no server (yet): the bounded attempts of a plain exchange
            self._answer(self._attempts(data, what, self.params.retries + 1), what)

    def _settle(self, attempts: int | None = None) -> None:
        """The reply to a posted request (:meth:`_post`), checked; a lost one is sent again
        (the same ``seq``: the card does not run it twice), ``retries`` times by default."""
        if self._unanswered is None:
            return
        data, what = self._unanswered
        self._unanswered = None
        attempts = self.params.retries + 1 if attempts is None else attempts
        self._answer(self._attempts(data, what, attempts, posted=True), what)

    def _attempts(self, data: bytes, what: str, attempts: int, posted: bool = False) -> bytes:
        """The reply to ``data`` (already posted: collect its reply first), at most
        ``attempts`` waits of ``timeout``; DriverError then."""
        link = self.link
        assert link is not None  # open() connected it
        timeout = self.params.timeout
        for attempt in range(attempts):
            if posted and attempt == 0:
                reply = link.collect(timeout)
            else:
                reply = link.exchange(data, timeout)
            if reply is not None:
                return reply
            if self.child is not None and not self.child.alive():
                raise DriverError(f"the emulator process died ({self.child.describe_exit()})"
                                  f" during the {what} exchange") from None
        raise DriverError(f"the emulator at {self.endpoint} did not answer the {what} request "
                          f"within {attempts} x {self._timeout_ms} ms: it is dead, stopped "
                          "or silent")

    def _answer(self, reply: bytes, what: str) -> dict[str, Any]:
        """The checked reply: one of this service's, and ``ok``."""
        try:
            answer = unpack(reply)
        except ValueError as exc:
            raise DriverError(f"malformed reply from the emulator at {self.endpoint}: "
                              f"{exc}") from None
        problem = wrong_service(self.endpoint, answer, EMULATOR_SERVICE)  # a control channel?
        if problem is not None:
            raise DriverError(problem)
        if answer.get("ok") is not True:
            raise DriverError(f"the emulator at {self.endpoint} refused the {what} request: "
                              f"{answer.get('error')}")
        return answer

    def _io(self, what: str, writes: list[list[int]], advance: int = 0,
            read: bool = False) -> dict[str, Any]:
        self._seq += 1
        message: dict[str, Any] = {"op": "io", "seq": self._seq, "write": writes}
        if advance:
            message["advance"] = advance
        if read:
            message["read"] = self._reads
        return self._exchange(message, what)

    # ------------------------------------------------------------------ the protocol

    def launch(self) -> None:
        """Without an endpoint: start the emulator child of the run (open() waits for it)."""
        if self.params.endpoint is not None or self._launched is not None:
            return
        from rtloop.system.launch import EmulatorProcess

        child = EmulatorProcess(self.config.raw, config_name=str(Path(self.config.file).resolve()))
        endpoint = (f"{shm.SCHEME}{child.directory.name}"
                    if self.params.child_link == "shm" else child.ipc_endpoint("daq"))
        child.args = ["--endpoint", endpoint, "--clock", self.config.run.clock]
        try:
            child.spawn()
        except BaseException:
            child.stop()  # its directory
            raise
        self.child = self._launched = child

    def open(self) -> None:
        self.context = zmq.Context()
        if self.params.endpoint is None:
            self.launch()
            child, self._launched = self._launched, None
            assert child is not None
            self.endpoint = child.wait_ready()["endpoint"]
        self._connect()
        self.hello = self._exchange({"op": "hello"}, "hello")
        self._check_hello(self.hello)
        self._boot = self.hello.get("boot")
        if self.params.reset:
            self._exchange({"op": "reset"}, "reset")
        self._scanning = self._start_scan()
        self._seq = self._written_seq = 0
        self._pending = None
        self._unanswered = None
        # The amplifier is enabled by the first write, with the first D/A codes: not at open,
        # where the real-time set-up that follows (mlockall, gc) could outlast its watchdog.
        self._enabled = self.enable_bit < 0

    def _start_scan(self) -> bool:
        """Realtime over shm://: ask the card to publish its scans of this driver's channels;
        True if it does (a server that refuses the ``scan`` request is asked per sample)."""
        if self.lockstep or not self.params.scan or not isinstance(self.link, ShmClient):
            return False
        reply = self._attempts(msgpack.packb({"op": "scan", "read": self._reads}), "scan",
                               self.params.retries + 1)
        try:
            return unpack(reply).get("ok") is True
        except (ValueError, AttributeError):
            return False

    def _newest_scan(self) -> Sample | None:
        """The card's newest scan if it was acquired within ``scan_age`` and after the last
        write took effect (its ``seq``, the last request the card carried out, is at least the
        write's: a read sees what the write did, the amplifier's enable included), waiting up
        to ``timeout`` for one; None if none came (the caller asks the card)."""
        self._settle()  # the last write's reply first: a refused write ends the run here
        link = self.link
        assert isinstance(link, ShmClient)
        now = time.monotonic_ns()
        since, deadline = now - self._scan_age_ns, now + round(self.params.timeout * 1e9)
        while (got := link.scan(since, max(0, deadline - time.monotonic_ns()) * 1e-9)):
            reply = self._answer(got[1], "scan")
            seq = reply.get("seq")
            if isinstance(seq, int) and seq >= self._written_seq:
                self.scan_reads += 1
                return self._sample(reply)
            since = got[0] + 1  # acquired before the write took effect: the next one
        self.late_scans += 1
        return None

    def _check_hello(self, hello: dict[str, Any]) -> None:
        where = f"the emulator at {self.endpoint}"
        try:
            if hello["protocol"] != PROTOCOL:
                raise DriverError(f"{where} speaks protocol {hello['protocol']}, this driver "
                                  f"{PROTOCOL}")
            clock = self.config.run.clock
            if hello["clock"] != clock:
                raise DriverError(f"{where} runs the {hello['clock']} clock, this run the "
                                  f"{clock} clock: start it with --clock {clock}")
            period_ns = round(self.config.run.period * 1e9)
            if self.lockstep and hello["period_ns"] != period_ns:
                raise DriverError(f"{where} advances {hello['period_ns'] * 1e-9:g} s a period, "
                                  f"this run's period is {self.config.run.period:g} s")
            if "calibration" in hello:  # an emulator tells the rig it serves; a card cannot
                mismatch = calibration_mismatch(calibration(self.rig), hello["calibration"])
                if mismatch:
                    raise DriverError(f"{where} {mismatch}")
            ai, ao = hello["ai"], hello["ao"]
            ranges = ai["ranges"]
            for name, j in zip(self.rig.names, self.joints):
                for key, limit in (("pot_channel", ai["channels"]),
                                   ("tacho_channel", ai["channels"]),
                                   ("ao_channel", ao["channels"])):
                    if getattr(j, key) >= limit:
                        raise DriverError(f"{where} has no channel {getattr(j, key)} for "
                                          f"rig.joints.{name}.{key} (it has {limit})")
                for key in ("pot_range", "tacho_range"):
                    if getattr(j, key) >= len(ranges):
                        raise DriverError(f"{where} has no A/D range {getattr(j, key)} for "
                                          f"rig.joints.{name}.{key} (it has {len(ranges)})")
            maxdata = int(ai["maxdata"])
            self._pot_scale = [(float(ranges[j.pot_range][0]), float(ranges[j.pot_range][1]),
                                maxdata) for j in self.joints]
            self._tacho_scale = [(float(ranges[j.tacho_range][0]),
                                  float(ranges[j.tacho_range][1]), maxdata) for j in self.joints]
            lo, hi = map(float, ao["ranges"][0])
            if lo != 0.0:
                raise DriverError(f"{where}: the D/A range must be unipolar from 0 V")
            self._ao_scale = (hi, int(ao["maxdata"]))
            supply = float(ao["supply"])  # the amplifier's saturation: what it can apply
            if not 0.0 < supply < float("inf"):
                raise DriverError(f"{where} reports an amplifier supply of {supply} V")
            bounds = [motor_bound(self.rig, j, 0.0, hi, supply,
                                  "the card's amplifier supply, as its hello says")
                      for j in range(self.dof)]
            self._bounds = [bound for bound, _ in bounds]
            self._bound_reasons = [why for _, why in bounds]
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise DriverError(f"{where} sent an unexpected hello ({type(exc).__name__}: "
                              f"{exc})") from None

    def voltage_bounds(self) -> list[float]:
        """Per joint, what the amplifier can give the motor: the card's D/A range (its hello)
        through the rig's amplifier calibration, within the supply (the rig's and the hello's;
        :func:`rtloop.settings.rig.motor_bound`)."""
        return self._bounds

    def bound_reasons(self) -> list[str]:
        return self._bound_reasons

    def motor_voltage(self, joint: int, volts: float) -> float:
        """The D/A code's voltage through the amplifier, as the rig table says them."""
        hi, maxdata = self._ao_scale
        j = self.joints[joint]
        code = dac_code(volts, j.amplifier_gain, j.amplifier_offset, hi, maxdata)
        return amplifier_output(dac_output(code, 0.0, hi, maxdata), j.amplifier_gain,
                                j.amplifier_offset, j.supply, j.dead_band)

    def _sample(self, reply: dict[str, Any]) -> Sample:
        codes = reply.get("read")
        n = self.dof
        if not isinstance(codes, list) or len(codes) != len(self._reads) \
                or not all(isinstance(c, int) for c in codes):
            raise DriverError(f"the emulator at {self.endpoint} sent a malformed io reply")
        if reply.get("boot") != self._boot:
            raise DriverError(f"the emulator at {self.endpoint} restarted during the run (a new "
                              "process answers): its plant and card are not this run's")
        if self.ready_bit >= 0 and self._enabled and codes[-1] != 1:
            raise DriverError("the amplifier is disabled (its watchdog tripped, or its enable "
                              "was lost): no torque on the joints")
        pot, tacho = codes[:n], codes[n:2 * n]
        check_rails(pot, self._pot_scale[0][2], "potentiometer")
        positions = [(comedi_to_phys(raw, lo, hi, maxdata) - j.pot_offset) / j.pot_gain
                     for (lo, hi, maxdata), raw, j in zip(self._pot_scale, pot, self.joints)]
        check_rails(tacho, self._tacho_scale[0][2], "tacho")
        velocities = [comedi_to_phys(raw, lo, hi, maxdata) / j.tacho_gain
                      for (lo, hi, maxdata), raw, j in zip(self._tacho_scale, tacho, self.joints)]
        return Sample(reply.get("time_ns", 0) * 1e-9, positions, velocities, tuple(codes))

    def read(self) -> Sample:
        if self._pending is not None:
            sample, self._pending = self._pending, None
            return sample
        if self._scanning and (scanned := self._newest_scan()) is not None:
            return scanned
        return self._sample(self._io("read", [], read=True))

    def counters(self) -> dict[str, int]:
        """With the card's scans: how many reads took one, and how many asked (a late scan)."""
        if not self._scanning:
            return {}
        return {"scan_reads": self.scan_reads, "late_scans": self.late_scans}

    def codes(self, voltages: Sequence[float]) -> list[int]:
        """The D/A codes of motor voltages, with the amplifier's calibration."""
        hi, maxdata = self._ao_scale
        return [dac_code(v, j.amplifier_gain, j.amplifier_offset, hi, maxdata)
                for v, j in zip(voltages, self.joints)]

    def write(self, voltages: Sequence[float]) -> None:
        self.last_written = list(voltages)
        writes = [[SUBDEV_AO, c, code] for c, code in zip(self.ao, self.codes(voltages))]
        if not self._enabled:  # the run's first write: the amplifier on, then the codes
            writes.insert(0, [SUBDEV_DO, self.enable_bit, 1])
        if self.lockstep:
            reply = self._io("write", writes, advance=1, read=True)
            self._enabled = True
            self._pending = self._sample(reply)
        else:  # as a card's D/A register write: out at once, its reply checked at the next read
            self._seq += 1
            self._written_seq = self._seq
            self._post({"op": "io", "seq": self._seq, "write": writes}, "write")
            self._enabled = True

    def safe_stop(self) -> str | None:
        """The 0 V codes and the amplifier disabled, within the link's bounded attempts
        (``retries`` + 1 of ``timeout`` each); never raises. Says whether the card's reply
        confirmed it."""
        self.last_written = [0.0] * self.dof
        self._pending = None
        if self.link is None or not hasattr(self, "_ao_scale"):
            return None
        writes = [[SUBDEV_AO, c, code] for c, code in zip(self.ao, self.codes(self.last_written))]
        if self.enable_bit >= 0:
            writes.append([SUBDEV_DO, self.enable_bit, 0])
        try:
            self._settle(attempts=1)  # the last write's reply (refused, or lost: stop anyway)
        except Exception:  # noqa: BLE001 - the stop's own attempt follows
            pass
        self._seq += 1
        attempts = min(self.params.retries + 1, SAFE_STOP_ATTEMPTS)
        try:
            self._exchange({"op": "io", "seq": self._seq, "write": writes}, "safe stop",
                           attempts=attempts)
        except Exception:  # noqa: BLE001 - the link may be gone; the amplifier's watchdog acts
            return (f"safe stop not confirmed: the card did not answer {attempts} x "
                    f"{self.params.timeout:g} s; an amplifier with a watchdog disables itself "
                    "once the writes stop (the emulated card's: emulator.card.watchdog)")
        return "safe stop confirmed by the card: 0 V on every D/A channel" + (
            ", the amplifier's enable bit cleared" if self.enable_bit >= 0 else "")

    def close(self) -> None:
        self._unanswered = None
        self._launched = None
        if self.link is not None:
            self.link.close()
            self.link = None
        if self.context is not None:
            self.context.term()
            self.context = None
        if self.child is not None:
            self.child.stop()
            if self.endpoint.startswith(shm.SCHEME):  # a killed child leaves its file
                with contextlib.suppress(OSError):
                    shm.path_of(self.endpoint).unlink()


class ZmqClient:
    """The ZeroMQ REQ link (ipc:// or tcp://): one request, its reply, or None at the timeout;
    a fresh socket after a timeout (a lost reply must not wedge REQ)."""

    def __init__(self, context: zmq.Context, endpoint: str, curve: CurveClient | None,
                 timeout_ms: int) -> None:
        self.context, self.endpoint, self.curve = context, endpoint, curve
        self.timeout_ms = timeout_ms
        self.socket: zmq.Socket | None = None
        self._connect()

    def _connect(self) -> None:
        if self.socket is not None:
            self.socket.close(0)
        sock = self.context.socket(zmq.REQ)
        if self.curve is not None:
            secure_client(sock, self.curve)
        for option, value in ((zmq.LINGER, 0), (zmq.RCVTIMEO, self.timeout_ms),
                              (zmq.SNDTIMEO, self.timeout_ms),
                              (zmq.MAXMSGSIZE, 64 * 1024)):
            sock.setsockopt(option, value)
        sock.connect(self.endpoint)
        self.socket = sock

    def post(self, data: bytes) -> bool:
        """Send ``data`` (its reply: :meth:`collect`); False (and a fresh socket) if refused."""
        assert self.socket is not None
        try:
            self.socket.send(data)
            return True
        except zmq.ZMQError:  # Again (a timeout), or a socket left in a bad state
            self._connect()
            return False

    def collect(self, timeout: float) -> bytes | None:
        """The reply to the request sent last, or None (the socket's own timeout,
        ``timeout_ms``; then a fresh socket: a late reply must not wedge REQ)."""
        assert self.socket is not None
        try:
            return self.socket.recv()
        except zmq.ZMQError:
            self._connect()
            return None

    def exchange(self, data: bytes, timeout: float) -> bytes | None:
        """The reply to ``data``, or None."""
        return self.collect(timeout) if self.post(data) else None

    def close(self) -> None:
        if self.socket is not None:
            self.socket.close(0)
            self.socket = None
