"""Emulated ODrive axes on a python-can bus speaking CAN Simple, driving a plant, as the firmware
behaves (odriverobotics/ODrive fw-v0.5.6; the frames and names are :mod:`rtloop.wire.odrive`).

One axis per joint, each a CAN Simple node, on one bus and one plant from :mod:`emulator.plant`:

- stock by default, the firmware's defaults (``axis.hpp``, ``controller.hpp``): the axis IDLE,
  the motor and encoder not calibrated (a closed loop request then sets INVALID_STATE and the
  axis stays IDLE; ``calibrated = true`` is an ODrive whose calibration was saved, and
  FULL_CALIBRATION_SEQUENCE calibrates in ``calibration_time``), position control in
  passthrough, ``vel_limit`` 2 turn/s with the overspeed error at 1.2 times it, ``pos_gain`` 20,
  ``vel_gain`` 1/6, ``vel_integrator_gain`` 2/6, the watchdog off;
- the state machine of ``axis.cpp``'s ``run_state_machine_loop``: a request is consumed (the
  invalid-state error cleared), closed loop needs a calibrated motor and encoder and no error,
  any axis error disarms the motor and ends in IDLE, where it stays until Clear_Errors;
- the controller of ``controller.cpp`` ``Controller::update`` at the physics step: the input
  modes passthrough, vel ramp and torque ramp (others: INVALID_INPUT_MODE), the velocity limit
  on the setpoints, position P, velocity PI with its anti-windup (the integrator decays by 0.99
  at the torque limit), the torque-mode velocity limit (``limitVel``), the torque limit
  ``current_lim x torque_constant``, the overspeed error; an ideal current loop, bounded by the
  bus voltage (:class:`emulator.plant.Motor`);
- the watchdog: every frame to the axis feeds it (``do_command``), entering closed loop too; with
  ``enable_watchdog`` and none for ``watchdog_timeout`` s: WATCHDOG_TIMER_EXPIRED, IDLE;
- frames: Set_Axis_State, Set_Controller_Mode, Set_Input_Pos / Vel / Torque, Set_Limits,
  Set_Pos_Gain, Set_Vel_Gains, Set_Axis_Node_ID, Estop, Clear_Errors, Reboot, and the Get_
  requests (a remote frame or no data) for the encoder estimates and count, the motor, encoder
  and controller errors, Iq and the bus voltage; the heartbeat every ``heartbeat_rate_ms`` and the
  encoder estimates every ``encoder_rate_ms`` (0: only on request). Frames for other nodes,
  extended ones and unknown commands are ignored and counted; nothing on the bus makes it raise.

Positions are the motor's, in turns from where the axis booted (an incremental encoder), as
``pos_estimate``; the joint is the motor over the rig's gear.

Time is the drive's own, in fixed physics steps. Realtime: from the wall clock (:meth:`run`).
Lockstep (``period`` given): when every axis has had a setpoint (Set_Input_*) since the last
step, the plant advances one period; a request is answered at once, with the state then. The
heartbeat and the watchdog run on the wall clock in both (a master that dies in lockstep still
finds its axes idle). A Reboot while every axis is IDLE restarts the rig from rest (the
emulator's convention for a run from rest, as a power cycle of the bench would).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import can

from emulator.bus_drives import BusDrives, check_joint_tables
from emulator.plant import Motor, Plant, motors
from rtloop.settings.declare import Section, read_settings, setting
from rtloop.wire import odrive as od

SETPOINTS = (od.SET_INPUT_POS, od.SET_INPUT_VEL, od.SET_INPUT_TORQUE)


@dataclass(frozen=True)
class OdriveParams:
    """``[emulator.odrive]``: the board's supply and its CAN rates."""

    vbus_voltage: float = setting(24.0, "V, the DC bus", gt=0.0, le=60.0)
    heartbeat_rate_ms: int = setting(100, "axis.config.can.heartbeat_rate_ms (0: none)",
                                     ge=0, le=60000)
    encoder_rate_ms: int = setting(10, "axis.config.can.encoder_rate_ms (0: on request)",
                                   ge=0, le=60000)
    calibration_time: float = setting(1.0, "s each of motor and encoder offset calibration",
                                      gt=0.0, le=60.0)


@dataclass(frozen=True)
class AxisSetup:
    """``[emulator.odrive.joints.<joint>]``: one axis as configured and saved on the ODrive
    (odrivetool), the firmware's defaults unless set."""

    node_id: int = setting(0, "axis.config.can.node_id", ge=0, le=od.MAX_NODE_ID)
    calibrated: bool = setting(False, "motor and encoder calibrated and saved (pre_calibrated)")
    enable_watchdog: bool = setting(False, "axis.config.enable_watchdog")
    watchdog_timeout: float = setting(0.0, "s, axis.config.watchdog_timeout", ge=0.0, le=3600.0)
    torque_constant: float | None = setting(None, "N m/A, motor.config.torque_constant "
                                                  "(default: the rig motor's)", gt=0.0)
    current_lim: float = setting(10.0, "A, motor.config.current_lim", gt=0.0, le=200.0)
    vel_limit: float = setting(2.0, "turn/s, controller.config.vel_limit", gt=0.0)
    vel_limit_tolerance: float = setting(1.2, "overspeed error beyond this times vel_limit",
                                         ge=1.0)
    pos_gain: float = setting(20.0, "(turn/s)/turn", ge=0.0)
    vel_gain: float = setting(1.0 / 6.0, "N m/(turn/s)", ge=0.0)
    vel_integrator_gain: float = setting(2.0 / 6.0, "N m/(turn/s s)", ge=0.0)
    vel_ramp_rate: float = setting(1.0, "(turn/s)/s, VEL_RAMP", gt=0.0)
    torque_ramp_rate: float = setting(0.01, "N m/s, TORQUE_RAMP", gt=0.0)
    control_mode: int = setting(od.POSITION_CONTROL, "controller.config.control_mode",
                                ge=0, le=3)
    input_mode: int = setting(od.PASSTHROUGH, "controller.config.input_mode", ge=0, le=8)
    cpr: int = setting(8192, "encoder.config.cpr", ge=4, le=2**24)


def parse_axes(s: Section, joints: Sequence[str]) -> tuple[OdriveParams, list[AxisSetup]]:
    """``[emulator.odrive]`` and one axis per joint (node ids 0, 1, ... by default)."""
    js = s.section("joints")
    setups = []
    for i, name in enumerate(joints):
        j = js.section(name)
        setups.append(read_settings(AxisSetup, j, adjust={"node_id": {"default": i}}))
        j.finish()
    check_joint_tables(js, joints, [a.node_id for a in setups], "two axes share a node id")
    params = read_settings(OdriveParams, s)
    s.finish()
    return params, setups


class OdriveAxis:
    """One axis: its configuration, state, errors, controller and watchdog."""

    def __init__(self, setup: AxisSetup, params: OdriveParams, motor: Motor) -> None:
        self.setup = setup
        self.params = params
        self.motor = motor
        self.turns_per_rad = motor.gear_reduction / (2.0 * math.pi)  # motor turns / joint rad
        self.q = self.w = 0.0  # the joint as measured (set by the emulator each step)
        self.boot(0.0, 0.0)

    def boot(self, position: float, wall: float) -> None:
        """Power-on: the saved configuration, IDLE, no error, the encoder counting from here."""
        s = self.setup
        self.node_id = s.node_id
        self.torque_constant = s.torque_constant or self.motor.torque_constant
        self.current_lim, self.vel_limit = s.current_lim, s.vel_limit
        self.pos_gain, self.vel_gain, self.vel_integrator_gain = (s.pos_gain, s.vel_gain,
                                                                  s.vel_integrator_gain)
        self.control_mode, self.input_mode = s.control_mode, s.input_mode
        self.motor_calibrated = self.encoder_ready = s.calibrated
        self.state = od.IDLE
        self.chain: list[int] = []  # the task chain of a sequence still to run
        self.state_until = 0.0  # drive time a calibration state ends
        self.axis_error = self.motor_error = self.encoder_error = self.controller_error = 0
        self.offset = position  # the joint position at which the encoder counted 0
        self.input_pos = self.input_vel = self.input_torque = 0.0
        self.pos_setpoint = self.vel_setpoint = self.torque_setpoint = 0.0
        self.integrator = 0.0
        self.torque = 0.0
        self.last_feed = wall
        self.setpoint_since_step = False
        self.next_heartbeat = wall
        self.next_encoder = 0.0

    # ------------------------------------------------------------------ what it measures

    @property
    def pos_estimate(self) -> float:
        return (self.q - self.offset) * self.turns_per_rad

    @property
    def vel_estimate(self) -> float:
        return self.w * self.turns_per_rad

    @property
    def torque_limit(self) -> float:
        return self.current_lim * self.torque_constant

    def heartbeat(self) -> od.Heartbeat:
        return od.Heartbeat(self.axis_error, self.state, self.motor_error != 0,
                            self.encoder_error != 0, self.controller_error != 0, False)

    # ------------------------------------------------------------------ state machine

    def request_state(self, requested: int, time_now: float, wall: float) -> None:
        """``run_state_machine_loop`` taking a request: the invalid-state error cleared, the
        task chain started."""
        self.axis_error &= ~od.ERROR_INVALID_STATE
        if requested == od.FULL_CALIBRATION_SEQUENCE:
            chain = [od.MOTOR_CALIBRATION, od.ENCODER_OFFSET_CALIBRATION]
        elif requested == od.STARTUP_SEQUENCE:
            chain = []  # every startup_* is false on a stock axis
        elif requested == od.UNDEFINED:
            return
        else:
            chain = [requested]
        self._disarm()
        self.chain = chain + [od.IDLE]
        self._next_state(time_now, wall)

    def _next_state(self, time_now: float, wall: float) -> None:
        state = self.chain.pop(0) if self.chain else od.IDLE
        if state == od.IDLE:
            self.chain = []
            self.state = od.IDLE
        elif state == od.MOTOR_CALIBRATION or (state == od.ENCODER_OFFSET_CALIBRATION
                                                and self.motor_calibrated):
            self.state, self.state_until = state, time_now + self.params.calibration_time
        elif state == od.CLOSED_LOOP_CONTROL and self.motor_calibrated and self.encoder_ready:
            if self.axis_error:  # a pending error ends it at once (check_for_errors)
                self.chain, self.state = [], od.IDLE
            else:
                self._start_closed_loop(wall)
        else:  # not calibrated, or a state this emulator does not have: invalid_state_label
            self.axis_error |= od.ERROR_INVALID_STATE
            self.chain, self.state = [], od.IDLE

    def _start_closed_loop(self, wall: float) -> None:
        """``start_closed_loop_control``: the setpoints from where the motor is, no integrator,
        the watchdog fed."""
        self.state = od.CLOSED_LOOP_CONTROL
        self.chain = [od.IDLE]
        self.last_feed = wall
        self.vel_setpoint = self.torque_setpoint = 0.0
        self.integrator = 0.0
        if self.control_mode >= od.POSITION_CONTROL:
            self.pos_setpoint = self.input_pos = self.pos_estimate

    def _disarm(self) -> None:
        self.torque = 0.0
        if self.state == od.CLOSED_LOOP_CONTROL:
            self.state = od.IDLE

    def fail(self, error: int) -> None:
        """An axis error: the motor disarmed, IDLE (``check_for_errors`` fails the state)."""
        self.axis_error |= error
        self._disarm()
        self.chain = []
        self.state = od.IDLE

    def feed(self, wall: float) -> None:
        self.last_feed = wall

    def check_watchdog(self, wall: float) -> None:
        s = self.setup
        if s.enable_watchdog and wall - self.last_feed > s.watchdog_timeout:
            if not self.axis_error & od.ERROR_WATCHDOG_TIMER_EXPIRED:
                self.fail(od.ERROR_WATCHDOG_TIMER_EXPIRED)
            else:
                self._disarm()

    def set_controller_modes(self, control_mode: int, input_mode: int) -> None:
        self.control_mode, self.input_mode = control_mode, input_mode
        if self.control_mode >= od.POSITION_CONTROL:  # control_mode_updated: no jump
            self.pos_setpoint = self.input_pos = self.pos_estimate

    def clear_errors(self) -> None:
        self.axis_error = self.motor_error = self.encoder_error = self.controller_error = 0

    # ------------------------------------------------------------------ the controller

    def step(self, h: float, time_now: float) -> float:
        """One physics step: the calibration states' clock, the controller; the armature
        voltage (disarmed: no current, the motor's own back-EMF)."""
        if self.state in (od.MOTOR_CALIBRATION, od.ENCODER_OFFSET_CALIBRATION):
            if time_now >= self.state_until:
                if self.state == od.MOTOR_CALIBRATION:
                    self.motor_calibrated = True
                else:
                    self.encoder_ready = True
                self._next_state(time_now, 0.0)
        if self.state != od.CLOSED_LOOP_CONTROL:
            self.torque = 0.0
            return self.motor.voltage(0.0, self.w)
        torque = self._update(h)
        if torque is None:
            self.fail(od.ERROR_CONTROLLER_FAILED)
            return self.motor.voltage(0.0, self.w)
        volts = self.motor.voltage(torque, self.w)
        vbus = self.params.vbus_voltage
        if abs(volts) > vbus:
            volts = math.copysign(vbus, volts)
            torque = self.motor.torque(volts, self.w)
        self.torque = torque
        return volts

    def _update(self, h: float) -> float | None:
        """``Controller::update`` (the input modes emulated: inactive, passthrough, vel ramp,
        torque ramp); None when it sets a controller error."""
        mode = self.input_mode
        if mode == od.PASSTHROUGH:
            self.pos_setpoint, self.vel_setpoint = self.input_pos, self.input_vel
            self.torque_setpoint = self.input_torque
        elif mode == od.VEL_RAMP:
            limit = abs(h * self.setup.vel_ramp_rate)
            self.vel_setpoint += max(-limit, min(limit, self.input_vel - self.vel_setpoint))
            self.torque_setpoint = 0.0  # inertia 0
        elif mode == od.TORQUE_RAMP:
            limit = abs(h * self.setup.torque_ramp_rate)
            self.torque_setpoint += max(-limit, min(limit,
                                                    self.input_torque - self.torque_setpoint))
        elif mode != od.INACTIVE:
            self.controller_error |= od.CONTROLLER_INVALID_INPUT_MODE
            return None
        vel_lim = self.vel_limit
        self.vel_setpoint = max(-vel_lim, min(vel_lim, self.vel_setpoint))
        t_lim = self.torque_limit
        self.torque_setpoint = max(-t_lim, min(t_lim, self.torque_setpoint))
        vel_des = self.vel_setpoint
        if self.control_mode >= od.POSITION_CONTROL:
            vel_des += self.pos_gain * (self.pos_setpoint - self.pos_estimate)
        vel_des = max(-vel_lim, min(vel_lim, vel_des))
        vel = self.vel_estimate
        if abs(vel) > self.setup.vel_limit_tolerance * vel_lim:
            self.controller_error |= od.CONTROLLER_OVERSPEED
            return None
        torque = self.torque_setpoint
        v_err = 0.0
        if self.control_mode >= od.VELOCITY_CONTROL:
            v_err = vel_des - vel
            torque += self.vel_gain * v_err + self.integrator
        elif self.control_mode == od.TORQUE_CONTROL:  # limitVel
            torque = max((-vel_lim - vel) * self.vel_gain,
                         min((vel_lim - vel) * self.vel_gain, torque))
        else:
            torque = 0.0  # voltage control: not emulated, no torque
        limited = abs(torque) > t_lim
        torque = max(-t_lim, min(t_lim, torque))
        if self.control_mode < od.VELOCITY_CONTROL:
            self.integrator = 0.0
        elif limited:
            self.integrator *= 0.99
        else:
            self.integrator += self.vel_integrator_gain * h * v_err
        return torque


class OdriveEmulator(BusDrives):
    """The axes of ``setups`` on ``bus`` (one per plant joint, in order) driving ``plant``;
    ``period`` set: lockstep. ``stats`` counts the frames by what became of them."""

    def __init__(self, bus: can.BusABC, plant: Plant, setups: Sequence[AxisSetup],
                 params: OdriveParams, physics_step: float, period: float | None = None) -> None:
        super().__init__(bus, plant, len(setups), "axes", physics_step, period,
                         extended_id=False)
        self.params = params
        self.stats = {"frames_in": 0, "frames_out": 0, "commands": 0, "requests": 0,
                      "setpoints": 0, "foreign": 0, "unknown": 0, "heartbeats": 0,
                      "estimates": 0, "watchdog": 0, "send_errors": 0, "restarts": 0,
                      "slips": 0}
        self.axes = [OdriveAxis(s, params, m) for s, m in zip(setups, motors(plant))]
        self._restart()

    def _restart(self) -> None:
        super()._restart()
        for j, a in enumerate(self.axes):
            a.q, a.w = self.plant.positions[j], self.plant.velocities[j]
            a.boot(a.q, self._t0)

    def _axis(self, node_id: int) -> OdriveAxis | None:
        for a in self.axes:
            if a.node_id == node_id:
                return a
        return None

    # ------------------------------------------------------------------ frames in

    def handle(self, msg: can.Message) -> None:
        """One frame off the bus at the drive's current time; never raises."""
        self.stats["frames_in"] += 1
        if msg.is_extended_id or msg.is_error_frame or len(msg.data) > 8:
            self.stats["foreign"] += 1
            return
        node_id, cmd = od.split_id(msg.arbitration_id)
        axis = self._axis(node_id)
        if axis is None:
            self.stats["foreign"] += 1
            return
        wall = self.wall_clock()
        axis.feed(wall)  # do_command: every frame to the axis feeds its watchdog
        data, remote = bytes(msg.data), msg.is_remote_frame
        request = od.is_request(data, remote)
        if cmd in SETPOINTS:
            self.stats["setpoints"] += 1
            if cmd == od.SET_INPUT_POS:
                axis.input_pos, axis.input_vel, axis.input_torque = od.decode_set_input_pos(data)
            elif cmd == od.SET_INPUT_VEL:
                axis.input_vel, axis.input_torque = od.decode_set_input_vel(data)
            else:
                axis.input_torque = od.decode_set_input_torque(data)
            axis.setpoint_since_step = True
            if self.lockstep and all(a.setpoint_since_step for a in self.axes):
                for a in self.axes:
                    a.setpoint_since_step = False
                self._step_period()
            return
        self.stats["commands"] += 1
        if cmd == od.SET_AXIS_STATE:
            axis.request_state(od.decode_set_axis_state(data), self.time, wall)
        elif cmd == od.SET_CONTROLLER_MODE:
            axis.set_controller_modes(*od.decode_set_controller_mode(data))
        elif cmd == od.SET_LIMITS:
            axis.vel_limit, axis.current_lim = od.decode_floats(data)
        elif cmd == od.SET_POS_GAIN:
            axis.pos_gain = od.decode_float(data)
        elif cmd == od.SET_VEL_GAINS:
            axis.vel_gain, axis.vel_integrator_gain = od.decode_floats(data)
        elif cmd == od.SET_AXIS_NODE_ID:
            new = od.decode_set_axis_state(data)
            if 0 <= new <= od.MAX_NODE_ID:
                axis.node_id = new
        elif cmd == od.ESTOP:
            axis.fail(od.ERROR_ESTOP_REQUESTED)
        elif cmd == od.CLEAR_ERRORS:
            axis.clear_errors()
        elif cmd == od.REBOOT:
            self._reboot(wall)
        elif cmd in (od.GET_ENCODER_ESTIMATES, od.GET_ENCODER_COUNT, od.GET_MOTOR_ERROR,
                     od.GET_ENCODER_ERROR, od.GET_CONTROLLER_ERROR, od.GET_IQ,
                     od.GET_BUS_VOLTAGE_CURRENT, od.GET_SENSORLESS_ERROR):
            if request or cmd == od.GET_CONTROLLER_ERROR:  # that one answers any frame
                self.stats["requests"] += 1
                self._answer(axis, cmd)
        elif cmd in (od.NMT, od.HEARTBEAT, od.SET_AXIS_STARTUP_CONFIG):
            pass  # the firmware does nothing with these
        else:
            self.stats["unknown"] += 1

    def _reboot(self, wall: float) -> None:
        """The board reboots (NVIC_SystemReset): every axis boots; with every one IDLE the rig
        restarts from rest."""
        if all(a.state == od.IDLE for a in self.axes):
            self.stats["restarts"] += 1
            self._restart()
            return
        for a in self.axes:
            a.boot(a.q, wall)

    def _answer(self, axis: OdriveAxis, cmd: int) -> None:
        if cmd == od.GET_ENCODER_ESTIMATES:
            data = od.encode_floats(axis.pos_estimate, axis.vel_estimate)
        elif cmd == od.GET_ENCODER_COUNT:
            shadow = math.floor(axis.pos_estimate * axis.setup.cpr)
            data = od.encode_ints(max(-(2**31), min(2**31 - 1, shadow)), shadow % axis.setup.cpr)
        elif cmd == od.GET_MOTOR_ERROR:
            data = axis.motor_error.to_bytes(8, "little")
        elif cmd == od.GET_ENCODER_ERROR:
            data = axis.encoder_error.to_bytes(4, "little").ljust(8, b"\x00")
        elif cmd == od.GET_CONTROLLER_ERROR:
            data = axis.controller_error.to_bytes(4, "little").ljust(8, b"\x00")
        elif cmd == od.GET_IQ:
            iq = axis.torque / axis.torque_constant
            data = od.encode_floats(iq, iq)
        elif cmd == od.GET_BUS_VOLTAGE_CURRENT:
            power = sum(a.torque * a.vel_estimate * 2.0 * math.pi for a in self.axes)
            data = od.encode_floats(self.params.vbus_voltage, power / self.params.vbus_voltage)
        else:
            data = bytes(8)  # no sensorless estimator here
        self._send(od.frame_id(axis.node_id, cmd), data)

    # ------------------------------------------------------------------ time

    def _control(self, h: float) -> None:
        for j, a in enumerate(self.axes):
            self.voltages[j] = a.step(h, self.time)

    def _stepped(self, h: float) -> None:
        for j, a in enumerate(self.axes):
            q = self.plant.positions[j]
            a.w, a.q = (q - a.q) / h, q  # the encoder's velocity: its position's difference
        self._send_due_estimates()

    def _send_due_estimates(self) -> None:
        rate = self.params.encoder_rate_ms * 1e-3
        if rate <= 0:
            return
        for a in self.axes:
            if self.time >= a.next_encoder - 1e-9:
                a.next_encoder = self.time + rate
                self.stats["estimates"] += 1
                self._send(od.frame_id(a.node_id, od.GET_ENCODER_ESTIMATES),
                           od.encode_floats(a.pos_estimate, a.vel_estimate))

    def service(self) -> None:
        """The wall clock's: each axis's watchdog and heartbeat."""
        wall = self.wall_clock()
        rate = self.params.heartbeat_rate_ms * 1e-3
        for a in self.axes:
            expired = a.axis_error & od.ERROR_WATCHDOG_TIMER_EXPIRED
            a.check_watchdog(wall)
            if not expired and a.axis_error & od.ERROR_WATCHDOG_TIMER_EXPIRED:
                self.stats["watchdog"] += 1
            if rate > 0 and wall >= a.next_heartbeat:
                a.next_heartbeat = max(a.next_heartbeat + rate, wall)
                self.stats["heartbeats"] += 1
                self._send(od.frame_id(a.node_id, od.HEARTBEAT), od.encode_heartbeat(a.heartbeat()))
