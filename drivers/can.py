"""The ``can`` driver: joints on VESC-compatible motor drives over a CAN bus (python-can only).

The bus is ``can.Bus(interface, channel, ...)`` from ``[driver.can]``: ``socketcand`` (with
``host``/``port``: the emulated drive of :mod:`emulator.can_server`, or a real socketcand),
``socketcan`` (a real bus: ``interface = "socketcan"``, ``channel = "can0"``), ``virtual``
(in-process tests) or any other python-can interface; the code below is the same for all.

Per joint (``[driver.can.joints.<joint>]``) a drive: its controller id, the gear ratio (motor
turns per joint turn), the sign and the motor's pole pairs (:class:`rtloop.wire.vesc.Mounting`).

- open: the bus, a PING to every drive (each must PONG within ``ping_timeout_ms``), then a full
  set of status frames from each; the supply V_in they report then is the nominal V_in. The
  driver's ``voltage_bounds()`` is ``V_in x`` the duty limit, and the safety envelope refuses a
  ``vmax`` above ``max_duty x V_in`` (the firmware clamps at 0.95) with a config error (exit 2):
  the run would clip silently.
- write: ``duty = sign * V / V_in`` (V_in from the drive's last STATUS_5) as SET_DUTY, and
  ``|duty| <= min(max_duty, vmax / nominal V_in)`` whatever V_in a frame claims: a spoofed or
  sagging V_in can make the drive apply less than asked, never more than ``vmax``. A V_in
  outside ``v_in_range`` or changing faster than ``v_in_rate`` between two STATUS_5 frames is a
  DriverError (exit 3) with the reason: a faulty supply or a frame that is not the drive's.
- read: position from STATUS_4's pid_pos (the motor angle modulo 360 deg) unwrapped from
  status to status, its turn count taken once from the tachometer (STATUS_5) at open and then
  cross-checked against it every tick (a mismatch of half a motor turn means the status rate
  no longer beats the shaft speed: a DriverError, not a silent jump); velocity from STATUS's
  ERPM / pole pairs; both through the gear and the sign.
- lockstep: after each command the driver waits for fresh STATUS, STATUS_4 and STATUS_5 from
  every drive (the emulator steps one period per command and then answers; see
  :mod:`emulator.can_drive`); no answer within ``lockstep_timeout_ms`` of wall time is a silent
  drive. realtime: read takes the latest frames without waiting; a drive whose last status is
  older than ``status_timeout_ms`` is silent.
- A silent drive, a lost link or a failing send raise :class:`rtloop.errors.DriverError`
  (exit code 3). safe_stop sends duty 0 to every drive and never raises; the drive's own
  command timeout covers a controller that dies.
- Frames that are not for this driver (other ids, standard frames, wrong lengths) are ignored
  and counted in ``stats``.

With ``spawn_emulator = true`` and a socketcand bus on a loopback host, open starts
``python -m emulator.can_server`` as a child (:class:`rtloop.launch.EmulatorProcess`) and close
stops it; on any other bus the key does nothing, so ``interface = "socketcan"`` and
``channel = "can0"`` are the only changes a real drive needs.
"""

from __future__ import annotations

import logging
import math
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from drivers.base import Driver, Sample
from rtloop import endpoints
from rtloop.errors import ConfigError, DriverError
from rtloop.launch import EmulatorProcess
from rtloop.settings import Section
from rtloop.wire import vesc

LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclass(frozen=True)
class CanParams:
    """``[driver.can]``: the python-can bus, the drives per joint, the timeouts."""

    interface: str
    channel: str
    bitrate: int | None
    host: str
    port: int
    tcp_tune: bool
    host_id: int
    ping_timeout: float
    status_timeout: float
    lockstep_timeout: float
    max_duty: float
    v_in_range: tuple[float, float]  # V: a STATUS_5 V_in outside it is a driver fault
    v_in_rate: float  # V/s: the fastest plausible change of V_in between STATUS_5 frames
    spawn_emulator: bool
    joints: dict[str, vesc.Mounting]


def parse(s: Section) -> CanParams:
    interface = s.string("interface", "socketcand", choices=sorted(can.VALID_INTERFACES))
    host = s.string("host", endpoints.CAN_EMULATOR_HOST)
    # Only a socketcand bus on this machine can be the emulator's; a real bus has real drives.
    spawn = s.boolean("spawn_emulator", False) and interface == "socketcand" and host in LOOPBACK
    joints: dict[str, vesc.Mounting] = {}
    ids: set[int] = set()
    js = s.section("joints", required=True)
    for name, j in js.tables():
        mount = vesc.parse_mounting(j)
        if mount.controller_id in ids:
            raise j.error("controller_id", f"{mount.controller_id} is used by another joint")
        ids.add(mount.controller_id)
        joints[name] = mount
    params = CanParams(
        interface=interface,
        channel=s.string("channel", endpoints.CAN_CHANNEL),
        bitrate=s.integer("bitrate", ge=1000, le=8_000_000) if s.has("bitrate") else None,
        host=host,
        port=s.integer("port", endpoints.CAN_EMULATOR_PORT, ge=0, le=65535),
        tcp_tune=s.boolean("tcp_tune", True),
        host_id=s.integer("host_id", 254, ge=0, le=254),
        ping_timeout=s.number("ping_timeout_ms", 1000.0, gt=0.0, le=60_000.0) * 1e-3,
        status_timeout=s.number("status_timeout_ms", 100.0, gt=0.0, le=60_000.0) * 1e-3,
        lockstep_timeout=s.number("lockstep_timeout_ms", 2000.0, gt=0.0, le=60_000.0) * 1e-3,
        max_duty=s.number("max_duty", 0.95, gt=0.0, le=1.0),
        v_in_range=_v_in_range(s),
        v_in_rate=s.number("v_in_rate", 100.0, gt=0.0, le=1e6),
        spawn_emulator=spawn,
        joints=joints,
    )
    s.ignore("emulator")  # [driver.can.emulator]: the emulated drives' (emulator.config)
    if params.host_id in ids:
        raise s.error("host_id", f"{params.host_id} is also a drive's controller_id")
    s.finish()
    return params


def _v_in_range(s: Section) -> tuple[float, float]:
    """``v_in_range = [min, max]`` V; the default is the VESC firmware's own input limits
    (``l_min_vin`` 8 V, ``l_max_vin`` 57 V)."""
    lo, hi = s.numbers("v_in_range", [8.0, 57.0], length=2, gt=0.0, le=1000.0)
    if lo >= hi:
        raise s.error("v_in_range", f"must be [min, max] with min < max (got [{lo:g}, {hi:g}])")
    return lo, hi


# V_in's resolution in STATUS_5 (int16, x 10): a change of one count is always plausible.
_V_IN_RESOLUTION = 0.1

_STATUS_BITS = {vesc.STATUS: 1, vesc.STATUS_4: 2, vesc.STATUS_5: 4}
_ALL_STATUS = 7


class _DriveState:
    """What one drive last said, and the unwrapped motor angle."""

    def __init__(self) -> None:
        self.fresh = 0  # bits of _STATUS_BITS received since the last command
        self.last_status = -math.inf  # monotonic time of the last status frame
        self.erpm = self.current = self.duty = 0.0
        self.pid_pos: float | None = None
        self.motor_degrees: float | None = None  # unwrapped pid_pos
        self.tachometer = 0
        self.v_in = 0.0
        self.v_in_time: float | None = None  # when the last V_in came (s, see _v_in_now)
        self.pong: int | None = None  # hw type of the PONG


class CanDriver(Driver):
    """VESC drives over python-can; see the module docstring."""

    kind = "can"

    def __init__(self, params: CanParams, config) -> None:
        names = [j.name for j in config.joints]
        if sorted(params.joints) != sorted(names):
            raise ConfigError(config.file, "driver.can.joints",
                              f"needs one table per joint ({', '.join(names)}), "
                              f"got {', '.join(params.joints) or 'none'}")
        self.params = params
        self.config = config
        self.names = names
        self.mounts = [params.joints[n] for n in names]
        self.vmax = [j.vmax for j in config.joints]
        # |duty| <= min(max_duty, vmax / nominal V_in) per joint, set at open.
        self.duty_limit = [params.max_duty] * len(names)
        self.lockstep = config.run.clock == "lockstep"
        self.period = config.run.period
        self._index = {m.controller_id: i for i, m in enumerate(self.mounts)}
        self.bus: can.BusABC | None = None
        self.server: EmulatorProcess | None = None
        self.ticks = 0
        self.stats = {"frames_in": 0, "frames_out": 0, "foreign": 0, "malformed": 0}
        self._states = [_DriveState() for _ in self.mounts]
        self._opened_at = 0.0

    # ------------------------------------------------------------------ open / close

    def open(self) -> None:
        p = self.params
        port = p.port
        if p.spawn_emulator:
            self.server = EmulatorProcess(
                self.config.raw, module="emulator.can_server",
                args=["--port", "0", "--once", "--host", p.host],
                config_name=str(Path(self.config.file).resolve()), stop_grace=2.0,
                echo_stderr=True)
            port = self.server.start()["port"]
        where = self._open_bus(port)
        self._states = [_DriveState() for _ in self.mounts]
        self.ticks = 0
        self._opened_at = time.monotonic()
        for mount in self.mounts:
            self._send(vesc.frame_id(vesc.PING, mount.controller_id), vesc.encode_ping(p.host_id))
        if not self._receive_until(lambda: all(s.pong is not None for s in self._states),
                                   p.ping_timeout):
            missing = [f"{n} (id {m.controller_id})" for n, m, s in
                       zip(self.names, self.mounts, self._states) if s.pong is None]
            raise DriverError(f"no PONG within {p.ping_timeout * 1e3:g} ms from the drive of "
                              f"{', '.join(missing)} on {where}: is it powered, on this bus, "
                              "with this controller id?")
        self._wait_status("after the PING", max(p.ping_timeout, p.status_timeout))
        for i, (vmax, state) in enumerate(zip(self.vmax, self._states)):
            nominal = max(state.v_in, _V_IN_RESOLUTION)  # in v_in_range: _handle checked it
            self.duty_limit[i] = min(p.max_duty, vmax / nominal)
        for i in range(len(self.mounts)):
            self._check_position(i)

    def _open_bus(self, port: int) -> str:
        """``can.Bus`` from the config; returns where it is, for messages."""
        p = self.params
        kwargs: dict[str, Any] = {"interface": p.interface, "channel": p.channel}
        if p.bitrate is not None:
            kwargs["bitrate"] = p.bitrate
        where = f"{p.interface} {p.channel}"
        if p.interface == "socketcand":
            kwargs.update(host=p.host, port=port, tcp_tune=p.tcp_tune)
            where += f" at {p.host}:{port}"
            # A TCP read that ends mid-frame is normal; the stock client warns of each one.
            logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
            # The stock client retries a refused connect for 10 s, logging each try: ask once.
            try:
                socket.create_connection((p.host, port), timeout=p.ping_timeout).close()
            except OSError as exc:
                raise DriverError(f"cannot reach the socketcand server at {p.host}:{port}: "
                                  f"{exc.strerror or exc}") from None
        try:
            self.bus = can.Bus(**kwargs)
        except Exception as exc:  # noqa: BLE001 - every interface fails its own way
            raise DriverError(f"cannot open the CAN bus ({where}): {exc}") from None
        return where

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:  # noqa: BLE001 - closing a dead link must not hide the reason
                pass
            self.bus = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    # ------------------------------------------------------------------ the tick

    def read(self) -> Sample:
        p = self.params
        if self.lockstep:
            self._wait_status(f"after the command of tick {self.ticks}", p.lockstep_timeout)
        else:
            self._drain()
            now = time.monotonic()
            for name, mount, s in zip(self.names, self.mounts, self._states):
                if now - s.last_status > p.status_timeout:
                    raise DriverError(f"the drive of joint {name} (id {mount.controller_id}) "
                                      f"is silent: no status for {p.status_timeout * 1e3:g} ms")
        positions, velocities, raw = [], [], []
        for i, (mount, s) in enumerate(zip(self.mounts, self._states)):
            positions.append(mount.joint_position(self._check_position(i)))
            velocities.append(mount.joint_velocity(s.erpm))
            raw.append((s.erpm, s.pid_pos, s.tachometer, s.duty, s.v_in))
        t = self.ticks * self.period if self.lockstep else time.monotonic() - self._opened_at
        return Sample(t, positions, velocities, tuple(raw))

    def voltage_bounds(self) -> list[float]:
        """``V_in x`` the duty limit per joint: what the duty sent can represent at this V_in."""
        return [limit * s.v_in for limit, s in zip(self.duty_limit, self._states)]

    def write(self, voltages: Sequence[float]) -> None:
        for mount, s, v, limit in zip(self.mounts, self._states, voltages, self.duty_limit):
            s.fresh = 0
            duty = mount.sign * v / s.v_in if s.v_in > 0.0 else 0.0
            # the last line, whatever V_in a frame claimed and whatever V reached us
            duty = limit if duty > limit else -limit if duty < -limit else duty
            self._send(vesc.frame_id(vesc.SET_DUTY, mount.controller_id),
                       vesc.encode_set_duty(duty if duty == duty else 0.0))
        self.ticks += 1

    def safe_stop(self) -> None:
        if self.bus is None:
            return
        for mount in self.mounts:
            try:
                self.bus.send(can.Message(arbitration_id=vesc.frame_id(vesc.SET_DUTY,
                                                                       mount.controller_id),
                                          data=vesc.encode_set_duty(0.0), is_extended_id=True))
            except Exception:  # noqa: BLE001 - the link may be gone; the drive's timeout acts
                pass

    # ------------------------------------------------------------------ frames

    def _send(self, arbitration_id: int, data: bytes) -> None:
        if self.bus is None:
            raise DriverError("the CAN bus is not open")
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                      is_extended_id=True))
        except (can.CanError, OSError) as exc:
            raise DriverError(f"CAN send failed ({self.params.interface} "
                              f"{self.params.channel}): {exc}") from None
        self.stats["frames_out"] += 1

    def _recv(self, timeout: float) -> can.Message | None:
        if self.bus is None:
            raise DriverError("the CAN bus is not open")
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise DriverError(f"CAN receive failed ({self.params.interface} "
                              f"{self.params.channel}): {exc}") from None

    def _drain(self) -> None:
        msg = self._recv(0.0)
        while msg is not None:
            self._handle(msg)
            msg = self._recv(0.0)

    def _receive_until(self, done, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return False
            msg = self._recv(remaining)
            if msg is not None:
                self._handle(msg)
        return True

    def _wait_status(self, when: str, timeout: float) -> None:
        states = self._states
        if self._receive_until(lambda: all(s.fresh == _ALL_STATUS for s in states), timeout):
            return
        silent = [f"{n} (id {m.controller_id})" for n, m, s in
                  zip(self.names, self.mounts, states) if s.fresh != _ALL_STATUS]
        raise DriverError(f"the drive of joint {', '.join(silent)} is silent: no STATUS, "
                          f"STATUS_4 and STATUS_5 within {timeout * 1e3:g} ms {when}")

    def _handle(self, msg: can.Message) -> None:
        self.stats["frames_in"] += 1
        if not msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.stats["foreign"] += 1
            return
        packet, controller_id = vesc.split_id(msg.arbitration_id)
        try:
            if packet == vesc.PONG:
                if controller_id != self.params.host_id:
                    self.stats["foreign"] += 1
                    return
                drive_id, hw_type = vesc.decode_pong(msg.data)
                i = self._index.get(drive_id)
                if i is None:
                    self.stats["foreign"] += 1
                    return
                self._states[i].pong = hw_type
                return
            i = self._index.get(controller_id)
            bit = _STATUS_BITS.get(packet)
            if i is None or bit is None:  # another node's frame, or a command on the bus
                self.stats["foreign"] += 1
                return
            s = self._states[i]
            if packet == vesc.STATUS:
                status = vesc.decode_status(msg.data)
                s.erpm, s.current, s.duty = status.erpm, status.current, status.duty
            elif packet == vesc.STATUS_4:
                pid_pos = vesc.decode_status_4(msg.data).pid_pos
                if s.motor_degrees is not None and s.pid_pos is not None:
                    s.motor_degrees += (pid_pos - s.pid_pos + 180.0) % 360.0 - 180.0
                s.pid_pos = pid_pos
            else:
                status5 = vesc.decode_status_5(msg.data)
                self._check_v_in(i, status5.v_in)
                s.tachometer, s.v_in = status5.tachometer, status5.v_in
        except vesc.FrameError:
            self.stats["malformed"] += 1
            return
        s.fresh |= bit
        s.last_status = time.monotonic()

    def _check_v_in(self, i: int, v_in: float) -> None:
        """A STATUS_5's V_in must lie in ``v_in_range`` and move no faster than ``v_in_rate``
        (plus one count) since the last: else it is not the drive's supply. DriverError."""
        p, s = self.params, self._states[i]
        now = self.ticks * self.period if self.lockstep else time.monotonic()
        lo, hi = p.v_in_range
        where = f"the drive of joint {self.names[i]} (id {self.mounts[i].controller_id})"
        if not lo <= v_in <= hi:
            raise DriverError(f"{where} reports V_in = {v_in:.1f} V, outside the plausible "
                              f"{lo:g}..{hi:g} V (driver.can.v_in_range): a faulty supply or a "
                              "frame that is not the drive's")
        if s.v_in_time is not None:
            allowed = p.v_in_rate * (now - s.v_in_time) + _V_IN_RESOLUTION + 1e-9
            if abs(v_in - s.v_in) > allowed:
                raise DriverError(f"{where} reports V_in = {v_in:.1f} V, {s.v_in:.1f} V "
                                  f"{(now - s.v_in_time) * 1e3:.0f} ms before: faster than "
                                  f"{p.v_in_rate:g} V/s (driver.can.v_in_rate), a faulty supply "
                                  "or a frame that is not the drive's")
        s.v_in_time = now

    def _check_position(self, i: int) -> float:
        """Take the turn count from the tachometer once, then hold the unwrap to it; returns
        the unwrapped motor angle (deg)."""
        s, mount, name = self._states[i], self.mounts[i], self.names[i]
        if s.v_in < 1.0:
            raise DriverError(f"joint {name}: the drive reports V_in = {s.v_in:.1f} V: "
                              "no motor supply")
        step = mount.tacho_step
        tacho_degrees = (s.tachometer + 0.5) * step  # the middle of the count's step
        if s.pid_pos is None:
            raise DriverError(f"joint {name}: no STATUS_4 (pid_pos) from its drive")
        if s.motor_degrees is None:
            turns = round((tacho_degrees - s.pid_pos) / 360.0)
            s.motor_degrees = 360.0 * turns + s.pid_pos
        elif abs(s.motor_degrees - tacho_degrees) > 180.0:
            raise DriverError(f"joint {name}: pid_pos and the tachometer disagree by "
                              f"{(s.motor_degrees - tacho_degrees) / 360.0:+.1f} motor turns: "
                              "the status rate is too low for the shaft speed")
        return s.motor_degrees
