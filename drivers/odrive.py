"""The ``odrive`` driver: joints on ODrive axes over a CAN bus, ODrive's CAN Simple protocol
(python-can only; the frames and names are :mod:`rtloop.wire.odrive`, read off the firmware).

The bus is ``can.Bus(interface, channel, ...)`` from ``[driver.odrive]``: ``socketcand`` (with
``host``/``port``: the emulated ODrive of ``python -m emulator.drive_server --kind odrive``, or
a real socketcand), ``socketcan`` (``channel = "can0"``), ``pcan``, ... . Per joint
(``[driver.odrive.joints.<joint>]``) an axis: its node id (``axis.config.can.node_id``), the
control mode (torque, velocity, position: the joint's actuator command, checked at load), the
input mode, the gear (motor turns per joint turn: the ODrive counts motor turns) and the parts
of the axis's configuration CAN Simple can set (``Set_Limits``: ``vel_limit`` with
``current_lim``; ``Set_Pos_Gain``; ``Set_Vel_Gains``), in the ODrive's own units.

- open: a heartbeat from every axis within ``open_timeout_ms`` (none: the node id, the bit rate
  or the power), then per axis Clear_Errors, the limits and gains set, Set_Controller_Mode, the
  encoder estimates (the joint's zero is where it is at open), a hold setpoint (torque 0,
  velocity 0, the present position), Set_Axis_State CLOSED_LOOP_CONTROL, confirmed by a
  heartbeat in closed loop without error; an axis that stays in another state fails the open
  with the state and its errors by name.
- each tick: ``write`` sends each axis its setpoint (Set_Input_Torque in N m at the motor,
  Set_Input_Vel in turn/s, Set_Input_Pos in turns; the joint's value through the gear), which
  feeds the axis's watchdog, and with ``estimates = "request"`` a Get_Encoder_Estimates
  request (a frame without data: the firmware answers it as a remote frame, and socketcand
  carries no remote frames; ``remote_requests``: a remote frame, for a firmware that answers
  only those); ``read`` takes the answers (realtime: within
  ``estimates_timeout_ms``; lockstep: ``lockstep_timeout_ms`` of wall time). With
  ``estimates = "cyclic"`` (realtime only) the axes send them by themselves
  (``axis.config.can.encoder_rate_ms``) and ``read`` takes the newest, which must be younger
  than ``estimates_timeout_ms``. Turns and turn/s become rad and rad/s at the joint through
  the gear. In lockstep the emulated axes step one period when each has had its setpoint.
- A heartbeat with an axis error or another state than closed loop (the watchdog's
  WATCHDOG_TIMER_EXPIRED, an estop, a controller error), no heartbeat for
  ``heartbeat_timeout_ms``, or missing estimates: DriverError (exit 3) naming the joint, the
  node, the state and the errors as the firmware names them (the motor's, encoder's and
  controller's asked for when the heartbeat flags them).
- safe stop: Set_Axis_State IDLE to every axis (again every ``RESEND`` s) until a heartbeat
  shows each IDLE, or for ``stop_timeout_ms``; one line says which. Never raises.

CAN Simple (fw-v0.5.6) cannot set the watchdog (``axis.config.enable_watchdog``,
``watchdog_timeout``), the heartbeat or encoder rates: they are set with odrivetool and saved
on the drive; ``watchdog_timeout_ms`` states the drive's, so that a period too long for it is
refused at load and its message names it.

With ``spawn_emulator = true`` and a socketcand bus on a loopback host, open starts
``python -m emulator.drive_server CONFIG --kind odrive`` as a child and close stops it; on any
other bus the key does nothing (the docs' ODrive how-to).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from drivers.base import CanBusKeys, Sample
from drivers.bus import FrameBusDriver, one_line, read_bus_keys, take_id
from rtloop.errors import ConfigError, DriverError
from rtloop.settings.declare import Section, read_settings, setting
from rtloop.system.launch import EmulatorProcess
from rtloop.wire import odrive as od

# control mode -> the firmware's, and the command interface it takes (the same name)
CONTROL_MODES = {"torque": od.TORQUE_CONTROL, "velocity": od.VELOCITY_CONTROL,
                 "position": od.POSITION_CONTROL}
INPUT_MODES = {"passthrough": od.PASSTHROUGH, "vel_ramp": od.VEL_RAMP,
               "torque_ramp": od.TORQUE_RAMP}
SETPOINT = {"torque": od.SET_INPUT_TORQUE, "velocity": od.SET_INPUT_VEL,
            "position": od.SET_INPUT_POS}
REQUESTS = (od.GET_ENCODER_ESTIMATES, od.GET_MOTOR_ERROR, od.GET_ENCODER_ERROR,
            od.GET_CONTROLLER_ERROR)
RESEND = 0.05  # s between two Set_Axis_State of a safe stop, and two feeds while waiting
SLICE = 0.02  # s: a wait looks at the heartbeats at least this often
COMPONENT_WAIT = 0.1  # s for the motor / encoder / controller error words
TURN = 2.0 * math.pi
ERROR_ENCODER_FAILED = 0x100  # rtloop.wire.odrive.AXIS_ERRORS


@dataclass(frozen=True)
class AxisJoint:
    """``[driver.odrive.joints.<joint>]``: the axis of one joint; the limits and gains in the
    ODrive's units (motor turns), unset: as configured on the drive."""

    node_id: int = setting(0, "axis.config.can.node_id", ge=0, le=od.MAX_NODE_ID)
    control_mode: str = setting("velocity", "the axis's controller mode: the actuator's command",
                                choices=tuple(CONTROL_MODES))
    input_mode: str = setting("passthrough", "the axis's input mode (each tick sets the input)",
                              choices=tuple(INPUT_MODES))
    gear_ratio: float = setting(1.0, "motor turns per joint turn", gt=0.0, le=1e6)
    vel_limit: float | None = setting(None, "turn/s of the motor, controller.config.vel_limit "
                                            "(Set_Limits, with current_lim)", gt=0.0, le=1e4)
    current_lim: float | None = setting(None, "A, motor.config.current_lim (Set_Limits, with "
                                              "vel_limit)", gt=0.0, le=500.0)
    pos_gain: float | None = setting(None, "(turn/s)/turn, controller.config.pos_gain", ge=0.0,
                                     le=1e6)
    vel_gain: float | None = setting(None, "N m/(turn/s), controller.config.vel_gain "
                                           "(Set_Vel_Gains, with vel_integrator_gain)",
                                     ge=0.0, le=1e6)
    vel_integrator_gain: float | None = setting(None, "N m/turn, controller.config."
                                                      "vel_integrator_gain", ge=0.0, le=1e6)

    def turns(self, rad: float) -> float:
        """Motor turns of ``rad`` at the joint."""
        return rad * self.gear_ratio / TURN

    def rad(self, turns: float) -> float:
        """rad at the joint of ``turns`` of the motor."""
        return turns * TURN / self.gear_ratio


@dataclass(frozen=True, kw_only=True)
class OdriveParams(CanBusKeys):
    """``[driver.odrive]``: the python-can bus, the timeouts (ms) and the axes per joint."""

    interface: str = setting("socketcand", "python-can's: socketcand, socketcan, pcan, ...")
    channel: str = setting("can0", "the bus (socketcand's or SocketCAN's)")
    bitrate: int | None = setting(None, "bit/s, if the interface sets it (can.config.baud_rate "
                                        "on the ODrive); unset: the bus's", ge=1000,
                                  le=8_000_000)
    host: str = setting("127.0.0.1", "socketcand: the server's host")
    port: int = setting(29536, "socketcand: its port (a spawned one: any free)", ge=0,
                        le=65535)
    spawn_emulator: bool = setting(False, "socketcand on loopback: start the emulated ODrive")
    remote_requests: bool = setting(False, "the Get_ requests as remote frames (firmware "
                                           "that answers only those; not over socketcand), "
                                           "not frames without data")
    estimates: str = setting("request", "Get_Encoder_Estimates: asked each tick, or the axes' "
                                        "own (encoder_rate_ms; realtime only)",
                             choices=("request", "cyclic"))
    open_timeout_ms: float = setting(2000.0, "open: the first heartbeat, and closed loop "
                                             "confirmed by one", gt=0.0, le=60_000.0)
    heartbeat_timeout_ms: float = setting(500.0, "no heartbeat this long: lost (the ODrive's "
                                                 "heartbeat_rate_ms is 100)", gt=0.0,
                                          le=60_000.0)
    estimates_timeout_ms: float = setting(50.0, "realtime: the estimates of a tick within this",
                                          gt=0.0, le=60_000.0)
    lockstep_timeout_ms: float = setting(2000.0, "lockstep: wall time to wait for the estimates",
                                         gt=0.0, le=60_000.0)
    stop_timeout_ms: float = setting(1000.0, "the safe stop: IDLE in a heartbeat within this",
                                     gt=0.0, le=60_000.0)
    watchdog_timeout_ms: float | None = setting(None, "the axes' axis.config.watchdog_timeout "
                                                      "(odrivetool; CAN Simple cannot set it); "
                                                      "unset: not stated", gt=0.0,
                                                le=3_600_000.0)
    joints: dict[str, AxisJoint] = field(default_factory=dict)


def parse(s: Section) -> OdriveParams:
    """``[driver.odrive]`` and its joints' tables; finishes ``s``."""
    bus = read_bus_keys(OdriveParams, s)
    joints: dict[str, AxisJoint] = {}
    ids: set[int] = set()
    for name, j in s.section("joints", required=True).tables():
        axis = read_settings(AxisJoint, j)
        for a, b in (("vel_limit", "current_lim"), ("vel_gain", "vel_integrator_gain")):
            if (getattr(axis, a) is None) != (getattr(axis, b) is None):
                missing = b if getattr(axis, b) is None else a
                raise j.error(missing, f"needed with {a if missing == b else b}: CAN Simple "
                                       "sets both in one frame")
        take_id(j, "node_id", axis.node_id, ids)
        j.finish()
        joints[name] = axis
    params = read_settings(OdriveParams, s, **bus, joints=joints)
    if params.remote_requests and params.interface == "socketcand":
        raise s.error("remote_requests", "socketcand carries no remote frames")
    s.finish()
    return params


class _Axis:
    """What one axis last said, and what the driver waits for."""

    def __init__(self) -> None:
        self.heartbeat: od.Heartbeat | None = None
        self.heartbeat_at = -math.inf  # monotonic time of the last heartbeat
        self.heartbeats = 0  # counted, so a wait can ask for one after a moment
        self.position = self.velocity = 0.0  # turns, turn/s: the last estimates
        self.estimates_at = -math.inf
        self.pending = 0  # requests not yet answered
        self.unsolicited = 0  # estimates that came without a request
        self.zero = 0.0  # turns at open: the joint's zero
        self.errors: dict[int, int] = {}  # Get_*_Error answers by command


class OdriveDriver(FrameBusDriver):
    """ODrive axes over CAN Simple; see the module docstring."""

    kind = "odrive"
    server_args = ("--kind", "odrive")
    parse = staticmethod(parse)
    keys = OdriveParams
    tables = {"joints.NAME": AxisJoint}
    reports_si = True  # the axes' estimates through the gear, not the rig's sensor chain

    @classmethod
    def joint_interfaces(cls, params: Any, joints: Sequence[str]) -> list[tuple[str, ...]]:
        """Each joint takes its axis's control mode: torque, velocity or position."""
        return [(params.joints[n].control_mode,) if n in params.joints
                else tuple(CONTROL_MODES) for n in joints]

    @classmethod
    def interface_key(cls, joint: str) -> str:
        return f"driver.odrive.joints.{joint}.control_mode"

    def __init__(self, params: OdriveParams, config: Any) -> None:
        names = self.joint_names(params, config)
        self.lockstep = config.run.clock == "lockstep"
        self.period = config.run.period
        if self.lockstep and params.estimates == "cyclic":
            raise ConfigError(config.file, "driver.odrive.estimates",
                              '"cyclic" runs on the axes\' own clock: the lockstep clock needs '
                              '"request"')
        wd = params.watchdog_timeout_ms
        if wd is not None and wd < 2e3 * self.period:
            raise ConfigError(config.file, "driver.odrive.watchdog_timeout_ms",
                              f"{wd:g} ms is less than two periods ({2e3 * self.period:g} ms): "
                              "one late tick would fire the axes' watchdog")
        self.params = params
        self.config = config
        self.names = names
        self.joints = [params.joints[n] for n in names]
        self._index = {j.node_id: i for i, j in enumerate(self.joints)}
        self.bus: can.BusABC | None = None
        self.server: EmulatorProcess | None = None
        self.axes = [_Axis() for _ in self.joints]
        self.ticks = 0
        self._requested = False  # estimates asked for since the last read
        self._closed_loop = False  # every axis confirmed in closed loop
        self._opened_at = 0.0
        self.stats = {"frames_in": 0, "frames_out": 0, "requests": 0, "foreign": 0,
                      "malformed": 0}

    def _where(self, i: int) -> str:
        return f"joint {self.names[i]} (node {self.joints[i].node_id})"

    # ------------------------------------------------------------------ open / close

    def open(self) -> None:
        p = self.params
        port = self.server_port()  # (its emulated ODrive started by launch(), in parallel)
        where = self._open_bus(port, p.open_timeout_ms * 1e-3)
        self.axes = [_Axis() for _ in self.joints]
        self.ticks = 0
        self._closed_loop = False
        timeout = p.open_timeout_ms * 1e-3
        if not self._receive_until(lambda: all(a.heartbeat is not None for a in self.axes),
                                   timeout, watch=False):
            silent = [self._where(i) for i, a in enumerate(self.axes) if a.heartbeat is None]
            raise DriverError(f"no heartbeat within {p.open_timeout_ms:g} ms from "
                              f"{', '.join(silent)} on {where}: is it powered, on this bus "
                              "(can.config.baud_rate), with this node id "
                              "(axis.config.can.node_id)?")
        for j in self.joints:
            self._send(j.node_id, od.CLEAR_ERRORS)
            if j.vel_limit is not None and j.current_lim is not None:
                self._send(j.node_id, od.SET_LIMITS, od.encode_floats(j.vel_limit, j.current_lim))
            if j.pos_gain is not None:
                self._send(j.node_id, od.SET_POS_GAIN, od.encode_float(j.pos_gain))
            if j.vel_gain is not None and j.vel_integrator_gain is not None:
                self._send(j.node_id, od.SET_VEL_GAINS,
                           od.encode_floats(j.vel_gain, j.vel_integrator_gain))
            self._send(j.node_id, od.SET_CONTROLLER_MODE, od.encode_set_controller_mode(
                CONTROL_MODES[j.control_mode], INPUT_MODES[j.input_mode]))
        self._request()
        self._wait_estimates("at open", timeout)
        for a in self.axes:
            a.zero = a.position
        self._send_setpoints([0.0] * len(self.joints))  # no stale input in closed loop
        asked = time.monotonic()
        for j in self.joints:
            self._send(j.node_id, od.SET_AXIS_STATE,
                       od.encode_set_axis_state(od.CLOSED_LOOP_CONTROL))
        self._confirm_closed_loop(asked, timeout, where)
        self._closed_loop = True
        self._opened_at = time.monotonic()
        self._request()
        self._wait_estimates("at open, holding the joint", timeout)
        took = (self._opened_at - asked) * 1e3
        wd = (f"watchdog {p.watchdog_timeout_ms:g} ms" if p.watchdog_timeout_ms is not None
              else "watchdog as set on the drive")
        for i, j in enumerate(self.joints):
            print(f"odrive: {self._where(i)} in closed loop after {took:.0f} ms: "
                  f"{od.CONTROL_MODES[CONTROL_MODES[j.control_mode]]}, "
                  f"{od.INPUT_MODES[INPUT_MODES[j.input_mode]]}, gear {j.gear_ratio:g}, "
                  f"estimates by {p.estimates}, {wd}", file=sys.stderr, flush=True)

    def _confirm_closed_loop(self, asked: float, timeout: float, where: str) -> None:
        """A heartbeat after the request in closed loop without error from every axis; the
        second heartbeat after it in another state fails the open (the first may have left
        before the request arrived)."""
        seen = [a.heartbeats for a in self.axes]
        deadline = asked + timeout

        def done() -> bool:
            for i, a in enumerate(self.axes):
                hb = a.heartbeat
                if a.heartbeat_at <= asked or hb is None:
                    return False
                if hb.axis_state != od.CLOSED_LOOP_CONTROL or hb.axis_error:
                    if a.heartbeats - seen[i] >= 2 and hb.axis_state == od.IDLE:
                        raise DriverError(f"{self._where(i)} on {where} stays in "
                                          f"{hb.state_name} when asked for closed loop: "
                                          f"{self._errors(i, hb)}{_hint(hb)}")
                    return False
            return True

        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                stuck = []
                for i, a in enumerate(self.axes):
                    hb = a.heartbeat
                    if hb is None or hb.axis_state != od.CLOSED_LOOP_CONTROL or hb.axis_error:
                        state = hb.state_name if hb is not None else "no state"
                        stuck.append(f"{self._where(i)} in {state}" + (
                            f": {self._errors(i, hb)}{_hint(hb)}" if hb is not None else ""))
                raise DriverError(f"not in closed loop {timeout * 1e3:g} ms after the request "
                                  f"on {where}: {'; '.join(stuck)}")
            self._request()  # feeds the watchdogs (a request steps nothing)
            self._receive_until(lambda: False, min(remaining, RESEND), watch=False)

    # ------------------------------------------------------------------ the tick

    def read(self) -> Sample:
        p = self.params
        if p.estimates == "request":
            if self._requested:
                timeout = p.lockstep_timeout_ms if self.lockstep else p.estimates_timeout_ms
                self._wait_estimates(f"of tick {self.ticks}", timeout * 1e-3)
        else:
            self._drain()
            self._check_heartbeats()
            now = time.monotonic()
            for i, a in enumerate(self.axes):
                if now - a.estimates_at > p.estimates_timeout_ms * 1e-3:
                    raise DriverError(f"{self._where(i)}: no Get_Encoder_Estimates for "
                                      f"{p.estimates_timeout_ms:g} ms (estimates = \"cyclic\": "
                                      "axis.config.can.encoder_rate_ms must be at most that)")
        positions, velocities, raw = [], [], []
        for j, a in zip(self.joints, self.axes):
            positions.append(j.rad(a.position - a.zero))
            velocities.append(j.rad(a.velocity))
            raw.append((a.heartbeat.axis_state if a.heartbeat else 0, a.position, a.velocity))
        return Sample(self.sample_time(), positions, velocities, tuple(raw))

    def write(self, commands: Sequence[float]) -> None:
        self._send_setpoints(commands)
        if self.params.estimates == "request":
            self._request()
        self.ticks += 1

    def _send_setpoints(self, commands: Sequence[float]) -> None:
        for j, a, value in zip(self.joints, self.axes, commands):
            value = value if value == value else 0.0  # NaN: the safe value
            if j.control_mode == "torque":  # N m at the joint -> at the motor
                data = od.encode_set_input_torque(value / j.gear_ratio)
            elif j.control_mode == "velocity":
                data = od.encode_set_input_vel(j.turns(value))
            else:
                data = od.encode_set_input_pos(a.zero + j.turns(value))
            self._send(j.node_id, SETPOINT[j.control_mode], data)

    def _request(self) -> None:
        """Get_Encoder_Estimates of every axis: a frame without data."""
        for j, a in zip(self.joints, self.axes):
            self._send(j.node_id, od.GET_ENCODER_ESTIMATES)
            a.pending += 1
        self.stats["requests"] += len(self.joints)
        self._requested = True

    def _wait_estimates(self, when: str, timeout: float) -> None:
        """Every request answered within ``timeout``; the heartbeats watched meanwhile."""
        self._requested = False
        if self._receive_until(lambda: all(a.pending == 0 for a in self.axes), timeout,
                               watch=self._closed_loop):
            if self.lockstep:
                for i, a in enumerate(self.axes):
                    if a.unsolicited:
                        raise DriverError(
                            f"{self._where(i)} sends its encoder estimates by itself "
                            "(axis.config.can.encoder_rate_ms): in lockstep each must be the "
                            "answer to the tick's request; set encoder_rate_ms = 0 "
                            "([emulator.odrive])")
            if self._closed_loop:
                self._check_heartbeats()
            return
        late = [self._where(i) for i, a in enumerate(self.axes) if a.pending]
        raise DriverError(f"{', '.join(late)} {when}: no answer to Get_Encoder_Estimates "
                          f"within {timeout * 1e3:g} ms")

    def counters(self) -> dict[str, int]:
        return dict(self.stats)

    def voltage_bounds(self) -> list[float]:
        """A velocity-controlled joint: the axis's velocity limit at the joint, where set;
        otherwise no bound of the driver's (the drive clamps to its own)."""
        out = []
        for j in self.joints:
            if j.control_mode == "velocity" and j.vel_limit is not None:
                out.append(j.rad(j.vel_limit))
            else:
                out.append(math.inf)
        return out

    def bound_reasons(self) -> list[str]:
        return [f"the axis's vel_limit {j.vel_limit:g} turn/s of the motor through gear "
                f"{j.gear_ratio:g} (driver.odrive.joints.{n}.vel_limit)"
                if j.control_mode == "velocity" and j.vel_limit is not None else ""
                for n, j in zip(self.names, self.joints)]

    # ------------------------------------------------------------------ the heartbeats

    def _check_heartbeats(self) -> None:
        """DriverError for an axis whose heartbeat is late, or in error, or not closed loop
        (the frames waiting read first: a loop that stalled finds the heartbeats of its
        stall)."""
        self._drain()
        now = time.monotonic()
        limit = self.params.heartbeat_timeout_ms * 1e-3
        for i, a in enumerate(self.axes):
            if now - a.heartbeat_at > limit:
                raise DriverError(f"{self._where(i)}: no heartbeat for "
                                  f"{self.params.heartbeat_timeout_ms:g} ms "
                                  "(driver.odrive.heartbeat_timeout_ms): the axis is silent")
            hb = a.heartbeat
            if hb is not None and (hb.axis_error or hb.axis_state != od.CLOSED_LOOP_CONTROL):
                raise DriverError(f"{self._where(i)} left closed loop: {hb.state_name}, "
                                  f"{self._errors(i, hb)}{self._watchdog_words(hb)}")

    def _errors(self, i: int, hb: od.Heartbeat) -> str:
        """The axis error by name, with the motor's, encoder's and controller's where the
        heartbeat flags them (asked for; a component that does not answer: its flag)."""
        e = hb.axis_error  # firmware whose heartbeat leaves the flags reserved still says
        wanted = [cmd for cmd, flag in (  # MOTOR_FAILED, ENCODER_FAILED, CONTROLLER_FAILED
            (od.GET_MOTOR_ERROR, hb.motor_error or e & od.ERROR_MOTOR_FAILED),
            (od.GET_ENCODER_ERROR, hb.encoder_error or e & ERROR_ENCODER_FAILED),
            (od.GET_CONTROLLER_ERROR, hb.controller_error or e & od.ERROR_CONTROLLER_FAILED))
            if flag]
        a, node = self.axes[i], self.joints[i].node_id
        try:
            for cmd in wanted:
                a.errors.pop(cmd, None)
                self._send(node, cmd)
            self._receive_until(lambda: all(c in a.errors for c in wanted), COMPONENT_WAIT,
                                watch=False)
        except DriverError:
            pass
        text = od.describe_errors(hb.axis_error, a.errors.get(od.GET_MOTOR_ERROR, 0),
                                  a.errors.get(od.GET_ENCODER_ERROR, 0),
                                  a.errors.get(od.GET_CONTROLLER_ERROR, 0))
        missing = [what for cmd, what in ((od.GET_MOTOR_ERROR, "motor"),
                                          (od.GET_ENCODER_ERROR, "encoder"),
                                          (od.GET_CONTROLLER_ERROR, "controller"))
                   if cmd in wanted and not a.errors.get(cmd)]
        if missing:
            text += f" ({', '.join(missing)} error flagged)"
        return "no error" if text == "none" else text

    def _watchdog_words(self, hb: od.Heartbeat) -> str:
        if not hb.axis_error & od.ERROR_WATCHDOG_TIMER_EXPIRED:
            return ""
        wd = self.params.watchdog_timeout_ms
        within = f"within its {wd:g} ms" if wd is not None else "within axis.config."\
            "watchdog_timeout"
        return f" (no frame reached the axis {within}: the loop stalled, or the bus did)"

    # ------------------------------------------------------------------ the safe stop

    def safe_stop(self) -> str | None:
        """Set_Axis_State IDLE to every axis, again every ``RESEND`` s, until a heartbeat
        received after it shows each IDLE, or for ``stop_timeout_ms``. Never raises."""
        if self.bus is None:
            return None
        p = self.params
        start = time.monotonic()
        deadline = start + p.stop_timeout_ms * 1e-3
        done: list[od.Heartbeat | None] = [None] * len(self.axes)
        sent = [-math.inf] * len(self.axes)
        failures = ""
        while True:
            now = time.monotonic()
            for i, j in enumerate(self.joints):
                if done[i] is None and now - sent[i] >= RESEND:
                    sent[i] = now
                    try:
                        self._send(j.node_id, od.SET_AXIS_STATE,
                                   od.encode_set_axis_state(od.IDLE))
                    except DriverError as exc:
                        failures = str(exc)
            try:
                self._receive_until(lambda: False, min(RESEND, max(0.0, deadline - now)),
                                    watch=False)
            except Exception as exc:  # noqa: BLE001 - the stop never raises
                failures = one_line(exc)
                time.sleep(min(RESEND, max(0.0, deadline - time.monotonic())))
            for i, a in enumerate(self.axes):
                hb = a.heartbeat
                if done[i] is None and hb is not None and a.heartbeat_at > start \
                        and hb.axis_state == od.IDLE:
                    done[i] = hb
            took = (time.monotonic() - start) * 1e3
            if all(d is not None for d in done):
                states = ", ".join(f"{self._where(i)} IDLE" + (
                    f" ({od.describe_errors(d.axis_error)})" if d is not None and d.axis_error
                    else "") for i, d in enumerate(done))
                return (f"safe stop confirmed: Set_Axis_State IDLE, the heartbeat of {states} "
                        f"after {took:.0f} ms")
            if time.monotonic() >= deadline:
                failed = []
                for i, a in enumerate(self.axes):
                    if done[i] is not None:
                        continue
                    if a.heartbeat_at <= start:
                        failed.append(f"{self._where(i)}: no heartbeat, silent")
                    else:
                        failed.append(f"{self._where(i)}: still "
                                      f"{a.heartbeat.state_name if a.heartbeat else '?'}")
                last = f"; the link: {failures}" if failures else ""
                return (f"safe stop not confirmed within {p.stop_timeout_ms:g} ms "
                        f"(driver.odrive.stop_timeout_ms): {'; '.join(failed)}; an axis with "
                        f"its watchdog enabled goes IDLE by itself{last}")

    # ------------------------------------------------------------------ frames

    def _send(self, node_id: int, cmd: int, data: bytes = b"") -> None:
        """A frame to the axis; one without ``data`` is a request (with ``remote_requests``,
        a remote frame of the answer's length)."""
        remote = not data and self.params.remote_requests and cmd in REQUESTS
        self._put(can.Message(arbitration_id=od.frame_id(node_id, cmd), data=data,
                              is_extended_id=False, is_remote_frame=remote,
                              dlc=8 if remote else len(data)))

    def _receive_until(self, done: Callable[[], bool], timeout: float, watch: bool) -> bool:
        """Frames until ``done()`` or ``timeout``; ``watch``: the heartbeats checked at least
        every ``SLICE`` (a lost or faulted axis ends the wait at once)."""
        deadline = time.monotonic() + timeout
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return False
            msg = self._recv(min(remaining, SLICE) if watch else remaining)
            if msg is not None:
                self._handle(msg)
                self._drain()
            if watch:
                self._check_heartbeats()
        return True

    def _handle(self, msg: can.Message) -> None:
        self.stats["frames_in"] += 1
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.stats["foreign"] += 1
            return
        node_id, cmd = od.split_id(msg.arbitration_id)
        i = self._index.get(node_id)
        if i is None or len(msg.data) != 8:  # another node's, or a request on the bus
            self.stats["foreign"] += 1
            return
        a, data = self.axes[i], bytes(msg.data)
        if cmd == od.HEARTBEAT:
            a.heartbeat = od.decode_heartbeat(data)
            a.heartbeat_at = time.monotonic()
            a.heartbeats += 1
        elif cmd == od.GET_ENCODER_ESTIMATES:
            a.position, a.velocity = od.decode_encoder_estimates(data)
            a.estimates_at = time.monotonic()
            if a.pending:
                a.pending -= 1
            else:
                a.unsolicited += 1
            if not (math.isfinite(a.position) and math.isfinite(a.velocity)):
                raise DriverError(f"{self._where(i)}: the encoder estimates are not numbers "
                                  f"({a.position}, {a.velocity})")
        elif cmd == od.GET_MOTOR_ERROR:
            a.errors[cmd] = int.from_bytes(data, "little")
        elif cmd in (od.GET_ENCODER_ERROR, od.GET_CONTROLLER_ERROR):
            a.errors[cmd] = int.from_bytes(data[:4], "little")
        else:
            self.stats["foreign"] += 1


def _hint(hb: od.Heartbeat) -> str:
    """What a stock ODrive needs, where its errors say."""
    if hb.axis_error & od.ERROR_INVALID_STATE:
        return (" (closed loop needs a calibrated motor and encoder: odrivetool, "
                "axis.requested_state = AXIS_STATE_FULL_CALIBRATION_SEQUENCE, then "
                "motor.config.pre_calibrated = encoder.config.pre_calibrated = True and "
                "save_configuration())")
    return ""
