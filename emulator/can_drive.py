"""Emulated VESC motor drives on a python-can bus, driving a plant, as the firmware behaves.

One drive per joint, all on one bus and one plant from :mod:`emulator.plant` (the identified
T(s) of (62) or the arm of (1)-(8)): each drive puts ``duty * V_in`` volts on its motor. What it
reports is what the VESC firmware (vedderb/bldc) reports, read off its sources:

- the settings of ``[emulator.can]`` are the drive's app configuration with the firmware's
  defaults (``applications/appconf_default.h``): **no status messages at all**
  (``can_status_msgs_r1 = r2 = 0``, rates 50 and 5 Hz), a 1000 ms command timeout. A stock
  drive is silent; ``configs/can_step.toml`` enables what the driver reads (0x19).
- Status sets go out per rate group as ``comm_can.c`` ``cancom_status_thread`` sends them: the
  set at time 0, then every ``CH_CFG_ST_FREQUENCY / rate`` system ticks (10 kHz, an integer:
  300 Hz is every 3.3 ms), in the order of ``send_can_status`` (bit 0 STATUS .. bit 5 STATUS_6).
- per drive (``[emulator.can.joints.<joint>]``, defaults from ``[driver.can.joints.<joint>]``, so
  the emulated rig can differ from what the driver believes): the controller id, gear, sign,
  pole pairs, ``position_sensor = "encoder" | "hall" | "sensorless"``, ``motor_type = "foc" |
  "bldc" | "dc"``, where the encoder and the rotor's electrical angle are at the joint's zero,
  ``p_pid_offset``, ``p_pid_ang_div``. From them, :class:`FirmwarePosition` computes the
  tachometer, pid_pos and ERPM as ``mcpwm_foc.c`` and ``mcpwm.c`` do (see :mod:`rtloop.wire.vesc`
  for what they mean).
- SET_DUTY (clamped to +-``max_duty``; below ``min_duty`` the bridge is off, 0 V) and SET_CURRENT
  (an integrating current loop on the plant's motor current: only plants that have one, the
  arm; elsewhere the command releases the motor and counts as unsupported); the motor is
  released (0 V) when no SET_* came for ``timeout_ms`` (``timeout.c``), until the next one.
- a PING is answered with a PONG to the id in its payload, ``data[0]`` = the id the PING was
  addressed to (255 for a broadcast PING: every drive answers, each with 255), ``comm_can.c``
  ``decode_msg``.
- frames not for it (standard or error frames, other ids, packets it does not handle, wrong
  lengths) are ignored and counted. Nothing on the bus can make it raise.

The run's handshake (not the firmware's: a packet a VESC ignores,
:func:`rtloop.wire.vesc.encode_hello`): the driver says its clock and period, the drive answers with
its own, and whether another run is going (a command within ``BUSY_S``: it then changes nothing,
the driver asks again and refuses the run if it stays busy). When they agree the drive starts
the run from rest: plant at its initial state, drives
off, tachometer and pid_pos as after a power-on, drive time 0 and the time-0 status set; when
they differ it changes nothing and the driver refuses the run (a hand-started drive in another
clock, as the DAQ emulator's hello).

Time is the drive's own (``time``, s, in fixed physics steps). Realtime: :meth:`advance_to` from
the wall clock (:meth:`run`). Lockstep (``period`` given): the time advances only with commands;
when every drive has received a SET_* since the last step, the plant advances exactly one control
period, the status sets due in it going out as they fall due. With ``CAN Status Rate 1`` at the
loop rate that is one set per tick, in phase with the commands; slower, some ticks get none (the
driver then reports the drive silent, naming the setting). In lockstep the drive's time stops
when the controller does, so the command timeout also runs on the wall clock
(:meth:`CanDriveEmulator.expire_commands`, called by :meth:`run`): a controller killed mid-run
leaves the motor released after ``timeout_ms`` of wall time, as a real drive would.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from emulator.bus_drives import BusDrives, check_joint_tables
from rtloop.errors import ConfigError
from rtloop.settings.declare import Section, declared_keys, read_settings, setting
from rtloop.wire import vesc

if TYPE_CHECKING:  # python-can itself only where frames are sent: not for a daq run's config
    import can

SENSORS = ("encoder", "hall", "sensorless")
MOTOR_TYPES = vesc.MOTOR_TYPES
SYSTEM_TICK_HZ = 10_000  # ChibiOS CH_CFG_ST_FREQUENCY (chconf.h): the status threads sleep in ticks
BUSY_S = 0.25  # s of wall time since the last command: a run is still going, a hello must wait


@dataclass(frozen=True)
class DriveParams:
    """``[emulator.can]``: the drives' app configuration (the firmware's defaults) and supply.

    The drive's own settings, not the driver's: ``max_duty`` here is the firmware's
    ``l_max_duty``, which clamps every SET_DUTY; ``[driver.can] max_duty`` is the host's bound
    on what it sends. ``timeout_ms`` is the drive's command timeout; ``[driver.can]
    command_timeout_ms`` is how long the driver's safe stop expects it to be."""

    # The defaults are the firmware's (appconf_default.h, mcconf_default.h) but the supply: 24 V
    # with max duty 0.95 gives +-22.8 V, room for the paper's +-12 V.
    v_in: float = setting(24.0, "V, the supply", gt=0.0, lt=3276.7)  # int16 x 10 in STATUS_5
    status_msgs_r1: int = setting(0, "CAN Messages Rate 1: bit 0..5 STATUS..STATUS_6",
                                  ge=0, le=0x3F)  # APPCONF_CAN_STATUS_MSGS_R1: none
    status_rate_1_hz: int = setting(50, "Hz, CAN Status Rate 1",
                                    ge=1, le=SYSTEM_TICK_HZ)  # APPCONF_CAN_STATUS_RATE_1
    status_msgs_r2: int = setting(0, "CAN Messages Rate 2",
                                  ge=0, le=0x3F)  # APPCONF_CAN_STATUS_MSGS_R2
    status_rate_2_hz: int = setting(5, "Hz, CAN Status Rate 2",
                                    ge=1, le=SYSTEM_TICK_HZ)  # APPCONF_CAN_STATUS_RATE_2
    timeout_ms: float = setting(1000.0, "no SET_* this long: the motor is released",
                                gt=0.0)  # APPCONF_TIMEOUT_MSEC
    max_duty: float = setting(0.95, "the firmware's duty clamp (not the host's)",
                              gt=0.0, le=1.0)  # MCCONF_L_MAX_DUTY
    min_duty: float = setting(0.005, "below it 0 V; < max_duty",
                              ge=0.0, lt=1.0)  # MCCONF_L_MIN_DUTY
    temperature: float = setting(25.0, "deg C of the FETs and the motor",
                                 ge=-3276.8, le=3276.7)  # int16 x 10 in STATUS_4
    current_loop_gain: float = setting(1.0, "SET_CURRENT: V per A of error, per step",
                                       gt=0.0)


@dataclass(frozen=True)
class DriveSetup:
    """One emulated drive, ``[emulator.can.joints.<joint>]``: how it sits on its joint (the
    keys of :class:`rtloop.wire.vesc.Mounting`, by default what ``[driver.can.joints.<joint>]``
    believes) and how its position sensing is set up (the keys below: how the drive is, which
    the driver's ``encoder``, ``motor_type`` and ``p_pid_ang_div`` only believe)."""

    mount: vesc.Mounting
    position_sensor: str = setting("sensorless", "default: encoder if the driver's encoder",
                                   choices=SENSORS)
    motor_type: str = setting("foc", "default: the driver's motor_type",
                              choices=MOTOR_TYPES)
    encoder_offset_deg: float = setting(0.0, "motor deg the encoder reads at the zero",
                                         ge=-360.0, le=360.0)
    electrical_offset_deg: float = setting(0.0, "deg, the electrical angle at the zero",
                                            ge=-360.0, le=360.0)
    p_pid_offset: float = setting(0.0, "deg, subtracted from pid_pos",
                                   ge=-360.0, le=360.0)
    p_pid_ang_div: float = setting(1.0, "pid_pos's divider on the drive", gt=0.0, le=1e6)


def parse_drive(s: Section) -> DriveParams:
    """``[emulator.can]`` without its ``joints`` tables."""
    params = read_settings(DriveParams, s)
    if params.min_duty >= params.max_duty:
        raise s.error("min_duty", f"must be < max_duty = {params.max_duty:g}")
    return params


def parse_setup(s: Section, believed: vesc.JointDrive) -> DriveSetup:
    """``[emulator.can.joints.<joint>]``; what is not given is what the driver believes (its
    mounting, whether there is an encoder, the motor type)."""
    mount = read_settings(vesc.Mounting, s, adjust={
        name: {"default": getattr(believed, name)} for name in declared_keys(vesc.Mounting)})
    if mount.sign == 0:
        raise s.error("sign", "must be 1 or -1 (got 0)")
    setup = read_settings(DriveSetup, s, mount=mount, adjust={
        "position_sensor": {"default": "encoder" if believed.encoder else "sensorless"},
        "motor_type": {"default": believed.motor_type}})
    if setup.motor_type == "dc" and setup.position_sensor == "hall":
        raise s.error("position_sensor", 'a DC motor has no hall sensors: "encoder" or '
                                         '"sensorless" (no position at all)')
    s.finish()
    return setup


def parse_emulator_can(data: dict, file: str, joints: Sequence[str],
                       believed: Mapping[str, vesc.JointDrive],
                       ) -> tuple[DriveParams, list[DriveSetup]]:
    """``[emulator.can]`` of a CAN config's table ``data``: the bus settings and one drive per
    joint (in the order of ``joints``), the defaults from what the driver believes
    (``believed``: ``[driver.can.joints]`` as :func:`rtloop.wire.vesc.parse_joint_drive` reads
    it). Errors name the file and key."""
    if sorted(believed) != sorted(joints):
        raise ConfigError(file, "driver.can.joints", f"needs one table per joint "
                          f"({', '.join(joints)}), got {', '.join(believed) or 'none'}")
    top = Section(data.get("emulator", {}), file, "emulator")
    s = top.section("can")
    params = parse_drive(s)
    js = s.section("joints")
    setups = [parse_setup(js.section(name), believed[name]) for name in joints]
    check_joint_tables(js, joints, [d.mount.controller_id for d in setups],
                       "two drives share a controller id")
    s.finish()
    return params, setups


def norm_deg(angle: float) -> float:
    """``utils_norm_angle``: into [0, 360)."""
    angle = math.fmod(angle, 360.0)
    return angle + 360.0 if angle < 0.0 else angle


class FirmwarePosition:
    """The tachometer, pid_pos and RPM of one drive as the firmware computes them.

    FOC (``mcpwm_foc.c``, each control interrupt, ``mcpwm_foc_adc_int_handler``: "Update
    tachometer", "Track position control angle"; ``mc_interface.c``
    ``mc_interface_get_pid_pos_now``): as below. BLDC and DC (``mcpwm.c``): pid_pos is
    ``encoder_read_deg()`` (0 without an encoder) minus ``p_pid_offset``, no ``p_pid_ang_div``;
    the BLDC tachometer counts the same 60-degree steps from 0 at boot (``update_rpm_tacho``), a
    DC motor's never moves (``update_rpm_tacho`` runs only for BLDC commutation); a DC motor's
    RPM is the encoder's shaft RPM from ``pll_run(-DEG2RAD_f(pos), ...)``, note the sign (0
    without an encoder), the others' the electrical RPM.

    The interrupt runs at tens of kHz, fast enough never to miss a step; here the count is exact
    at every physics step (the 60-degree boundaries crossed since boot), with the firmware's
    first count at boot: the step of the boot angle minus 0, wrapped into -2..3. pid_pos with
    ``p_pid_ang_div`` != 1 is the firmware's accumulator in closed form: the unwrapped angle since
    boot divided by it, starting from the boot angle taken in (-90, 270].
    """

    def __init__(self, setup: DriveSetup) -> None:
        self.setup = setup
        self.boot(0.0)

    def electrical_deg(self, position: float) -> float:
        """The rotor's electrical angle (deg, unwrapped) at a joint position (rad)."""
        s = self.setup
        return (s.mount.pole_pairs * math.degrees(s.mount.motor_angle(position))
                + s.electrical_offset_deg)

    def tracked_deg(self, position: float) -> float:
        """What the position tracking follows (deg, unwrapped): the encoder's angle with one,
        the electrical phase without (``angle_now = RAD2DEG_f(state_now->phase)``)."""
        s = self.setup
        if s.position_sensor == "encoder":
            return math.degrees(s.mount.motor_angle(position)) + s.encoder_offset_deg
        return self.electrical_deg(position)

    @staticmethod
    def _step(electrical: float) -> int:
        """The unwrapped 60-degree step index: ``floor((phase + pi) / (2 pi) * 6)``."""
        return math.floor((electrical + 180.0) / 60.0)

    def boot(self, position: float) -> None:
        """Power-on at ``position``: the counters start again."""
        e = self.electrical_deg(position)
        first = self._step(e) % 6  # the step of the normalised phase, 0..5
        self._tacho_at_boot = first - 6 if first > 3 else first  # diff = step - 0, wrapped
        self._step_at_boot = self._step(e)
        a = self.tracked_deg(position)
        a0 = norm_deg(a)
        self._tracked_at_boot = a
        self._tracked_start = a0 - 360.0 if a0 > 270.0 else a0  # m_pid_div_angle_last = 0

    def tachometer(self, position: float) -> int:
        steps = self._step(self.electrical_deg(position)) - self._step_at_boot
        if self.setup.motor_type == "dc":
            return 0
        if self.setup.motor_type == "bldc":
            return steps
        return self._tacho_at_boot + steps

    def rpm(self, velocity: float) -> float:
        """What STATUS reports as ERPM at a joint velocity (rad/s)."""
        s = self.setup
        if s.motor_type != "dc":
            return s.mount.erpm(velocity)
        if s.position_sensor != "encoder":
            return 0.0
        return -s.mount.gear_ratio * s.mount.sign * velocity * (30.0 / math.pi)

    def pid_pos(self, position: float) -> float:
        s = self.setup
        a = self.tracked_deg(position)
        if s.motor_type != "foc":
            angle = norm_deg(a) if s.position_sensor == "encoder" else 0.0
        elif 0.98 < s.p_pid_ang_div < 1.02:
            angle = norm_deg(a)
        else:
            angle = norm_deg((a - self._tracked_at_boot + self._tracked_start) / s.p_pid_ang_div)
        return norm_deg(angle - s.p_pid_offset)


OFF, DUTY, CURRENT = "off", "duty", "current"


class _Drive:
    """One drive's state: its mode and set-point, the duty it applies, its watchdog."""

    def __init__(self, joint: int, setup: DriveSetup) -> None:
        self.joint = joint  # index in the plant
        self.setup = setup
        self.mount = setup.mount
        self.position = FirmwarePosition(setup)
        self.reset()

    def reset(self) -> None:
        self.mode = OFF
        self.duty_set = 0.0
        self.current_set = 0.0
        self.duty_now = 0.0
        self.last_command = -math.inf  # drive time of the last SET_* frame
        self.last_command_wall = -math.inf  # wall-clock time of it (the lockstep timeout)
        self.commanded = False  # lockstep: a SET_* frame since the last step


class _StatusGroup:
    """One of the firmware's two status threads: a set of messages every ``ticks`` ticks."""

    def __init__(self, mask: int, rate_hz: int) -> None:
        self.mask = mask
        self.interval = max(1, SYSTEM_TICK_HZ // rate_hz) / SYSTEM_TICK_HZ
        self.sent = 0  # sets sent since time 0; the next is due at sent * interval

    def due(self, t: float) -> bool:
        return self.mask != 0 and t >= self.sent * self.interval - 1e-9


class CanDriveEmulator(BusDrives):
    """The drives of ``setups`` on ``bus`` (one per plant joint, in order) driving ``plant``.

    ``period`` set: lockstep (see the module docstring); ``None``: the drives' time is moved by
    :meth:`advance_to` (:meth:`run` does it from the wall clock). ``setups`` may also be plain
    :class:`rtloop.wire.vesc.Mounting` (a sensorless drive each). ``stats`` counts every frame in
    and out by what became of it.
    """

    def __init__(self, bus: can.BusABC, plant, setups: Sequence[DriveSetup | vesc.Mounting],
                 params: DriveParams, physics_step: float, period: float | None = None) -> None:
        super().__init__(bus, plant, len(setups), "drives", physics_step, period,
                         extended_id=True)
        drive_setups = [s if isinstance(s, DriveSetup) else DriveSetup(s) for s in setups]
        self.params = params
        self.drives = [_Drive(j, s) for j, s in enumerate(drive_setups)]
        self._by_id = {d.mount.controller_id: d for d in self.drives}
        self.stats = {"frames_in": 0, "frames_out": 0, "commands": 0, "pings": 0,
                      "foreign": 0, "unknown": 0, "malformed": 0, "unsupported": 0,
                      "timeouts": 0, "send_errors": 0, "runs": 0, "refused_runs": 0, "busy": 0}
        self._last_command_wall = -math.inf  # wall_clock() of the last SET_* frame
        self._restart()

    @property
    def clock(self) -> str:
        return "lockstep" if self.lockstep else "realtime"

    def applied_voltages(self) -> list[float]:
        """The voltages (plant side) of the last physics step."""
        return list(self.voltages)

    def _restart(self) -> None:
        """Power-on at rest: the plant's initial state, drive time 0, the counters at boot."""
        super()._restart()
        p = self.params
        self._groups = [_StatusGroup(p.status_msgs_r1, p.status_rate_1_hz),
                        _StatusGroup(p.status_msgs_r2, p.status_rate_2_hz)]
        for d in self.drives:
            d.reset()
            d.position.boot(self.plant.positions[d.joint])
        self._send_due_status()  # the status threads' set at time 0

    # ------------------------------------------------------------------ frames in

    def handle(self, msg: can.Message) -> None:
        """Take one frame off the bus at the drives' current time; never raises."""
        stats = self.stats
        stats["frames_in"] += 1
        if not msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            stats["foreign"] += 1
            return
        packet, controller_id = vesc.split_id(msg.arbitration_id)
        if controller_id == vesc.BROADCAST_ID:
            targets = self.drives
        else:
            drive = self._by_id.get(controller_id)
            if drive is None:
                stats["foreign"] += 1
                return
            targets = [drive]
        try:
            if packet == vesc.SET_DUTY:
                self._command(targets, DUTY, vesc.decode_set_duty(msg.data))
            elif packet == vesc.SET_CURRENT:
                self._command(targets, CURRENT, vesc.decode_set_current(msg.data))
            elif packet == vesc.PING:
                sender = vesc.decode_ping(msg.data)
                stats["pings"] += 1
                for _ in targets:  # buffer[0] = id: the id the PING was addressed to
                    self._send(vesc.frame_id(vesc.PONG, sender), vesc.encode_pong(controller_id))
            elif packet == vesc.RTLOOP_HELLO and controller_id == vesc.BROADCAST_ID:
                self._hello(*vesc.decode_hello(msg.data))
            else:
                stats["unknown"] += 1
        except vesc.FrameError:
            stats["malformed"] += 1

    def _hello(self, clock: str, period: float) -> None:
        """A run starts: reply with our clock; if it is the run's and no other run is going
        (a command within ``BUSY_S``), start it from rest."""
        own_period = self.period if self.period is not None else 0.0  # None: realtime
        busy = self.wall_clock() - self._last_command_wall < BUSY_S
        self._send(vesc.frame_id(vesc.RTLOOP_HELLO_REPLY, 255),
                   vesc.encode_hello_reply(self.clock, own_period, busy))
        if clock != self.clock or (self.period is not None and abs(period - self.period) > 1e-6):
            self.stats["refused_runs"] += 1
            return
        if busy:
            self.stats["busy"] += 1
            return
        self.stats["runs"] += 1
        self._restart()

    def _command(self, targets: list[_Drive], mode: str, value: float) -> None:
        self.stats["commands"] += 1
        wall = self._last_command_wall = self.wall_clock()
        for drive in targets:
            drive.last_command = self.time
            drive.last_command_wall = wall
            drive.commanded = True
            if mode == CURRENT and not hasattr(self.plant, "currents"):
                self.stats["unsupported"] += 1
                drive.mode = OFF
                continue
            if mode == DUTY:
                drive.duty_set = value
            else:  # the current loop starts from the duty applied now: bumpless
                drive.current_set = value
            drive.mode = mode
        if self.lockstep and all(d.commanded for d in self.drives):
            for d in self.drives:
                d.commanded = False
            self._step_period()

    # ------------------------------------------------------------------ time

    def expire_commands(self) -> None:
        """Lockstep: release every drive whose last SET_* frame is ``timeout_ms`` of wall time
        old (no physics step runs without commands, so the release is applied here)."""
        now = self.wall_clock()
        limit = self.params.timeout_ms * 1e-3
        for j, d in enumerate(self.drives):
            if d.mode != OFF and now - d.last_command_wall > limit:
                d.mode = OFF
                d.duty_now = 0.0
                self.voltages[j] = 0.0
                self.stats["timeouts"] += 1

    def advance_to(self, t: float) -> None:
        """Realtime: integrate up to drive time ``t`` in physics steps, status sets when due."""
        self._send_due_status()
        super().advance_to(t)

    def _control(self, h: float) -> None:
        p = self.params
        currents = getattr(self.plant, "currents", None)
        voltages = self.voltages
        for j, d in enumerate(self.drives):
            if d.mode != OFF and self.time - d.last_command > p.timeout_ms * 1e-3:
                d.mode = OFF  # the firmware's timeout: release the motor until the next command
                self.stats["timeouts"] += 1
            if d.mode == DUTY:
                duty = min(max(d.duty_set, -p.max_duty), p.max_duty)
                d.duty_now = duty if abs(duty) >= p.min_duty else 0.0
            elif d.mode == CURRENT and currents is not None:
                current = d.mount.sign * currents[j]
                duty = d.duty_now + p.current_loop_gain * (d.current_set - current) / p.v_in
                d.duty_now = min(max(duty, -p.max_duty), p.max_duty)
            else:
                d.duty_now = 0.0
            voltages[j] = d.mount.sign * d.duty_now * p.v_in

    def _stepped(self, h: float) -> None:
        self._send_due_status()

    def next_status_due(self) -> float:
        """Drive time of the next status set (a group that sends nothing is never due; with
        none, 10 ms on: the realtime loop's longest sleep)."""
        return min((g.sent * g.interval for g in self._groups if g.mask),
                   default=self.time + 0.01)

    # ------------------------------------------------------------------ frames out

    def _send_due_status(self) -> None:
        for group in self._groups:
            if group.due(self.time):
                for d in self.drives:
                    self._send_status(d, group.mask)
                group.sent = math.floor(self.time / group.interval + 1e-6) + 1

    def _send_status(self, d: _Drive, mask: int) -> None:
        """``send_can_status``: the messages of ``mask`` in bit order."""
        j, m = d.joint, d.mount
        p = self.params
        q, qd = self.plant.positions[j], self.plant.velocities[j]
        currents = getattr(self.plant, "currents", None)
        current = m.sign * currents[j] if currents is not None else 0.0
        cid = m.controller_id
        for bit, packet in vesc.STATUS_BITS:
            if not (mask >> bit) & 1:
                continue
            if packet == vesc.STATUS:
                data = vesc.encode_status(d.position.rpm(qd), current, d.duty_now)
            elif packet == vesc.STATUS_4:
                data = vesc.encode_status_4(p.temperature, p.temperature, current * d.duty_now,
                                            d.position.pid_pos(q))
            elif packet == vesc.STATUS_5:
                data = vesc.encode_status_5(d.position.tachometer(q), p.v_in)
            else:  # energy counters and ADC inputs: zero here
                data = bytes(8)
            self._send(vesc.frame_id(packet, cid), data)

    # ------------------------------------------------------------------ running

    def run(self, stop: threading.Event, clock: Callable[[], float] = time.monotonic) -> None:
        """Serve until ``stop`` is set: lockstep, frames drive time; realtime, the wall clock
        (restarted at each run's hello). Not :meth:`BusDrives.run`'s loop: the firmware has no
        slip, its bus waits until the next status set, and in lockstep the wall clock serves
        only the command timeout (:meth:`expire_commands`)."""
        if self.lockstep:
            wake = min(0.1, self.params.timeout_ms * 1e-3 / 5)
            while not stop.is_set():
                self.expire_commands()
                msg = self.bus.recv(wake)
                if msg is not None:
                    self.handle(msg)
            return
        self.wall_clock = clock
        self._t0 = clock()
        while not stop.is_set():
            wait = self.next_status_due() - (clock() - self._t0)
            msg = self.bus.recv(min(max(wait, 0.0), 0.01))
            self.advance_to(clock() - self._t0)  # the plant catches up to the frame's arrival
            if msg is not None:
                self.handle(msg)
