"""Emulated VESC-compatible motor drives on a python-can bus, driving a plant.

One drive per joint (its controller id, gear, sign and pole pairs:
:class:`rtloop.wire.vesc.Mounting`), all on one bus and one plant from :mod:`emulator.plant` (the
identified T(s) of (62) or the arm of (1)-(8)): each drive is a brushed-DC H-bridge that puts
``duty * V_in`` volts on its motor. Like the firmware (vedderb/bldc ``comm_can.c``, ``mcpwm.c``,
``timeout.c``) a drive

- takes SET_DUTY (clamped to +-``max_duty``; below ``min_duty`` the bridge is off, 0 V) and
  SET_CURRENT (an integrating current loop on the plant's motor current: only plants that have
  one, the arm; elsewhere the command releases the motor and counts as unsupported);
- answers a PING with a PONG addressed to the id in the PING;
- sends STATUS, STATUS_4 and STATUS_5 (``status_rate_hz``);
- releases the motor (0 V) when no SET_* frame came for ``timeout_ms`` (the firmware default is
  1 s), and resumes on the next one;
- ignores and counts what is not for it: standard or error frames, other controller ids,
  packets it does not handle, payloads of the wrong length. Nothing on the bus can make it raise.

Time is the drive's own: ``time`` (s), advanced in fixed physics steps, so it can be driven by
the wall clock (:meth:`CanDriveEmulator.run` in realtime) or by a test, step by step
(:meth:`advance_to`): the watchdog then runs on the same time as the plant.

Lockstep (``period`` given): the drives' time advances only with the controller's commands.
When every drive has received a SET_* frame since the last step, the plant advances exactly
one control period and every drive sends its three status frames; a PING is answered with the
PONG and the drive's status frames, so a controller that has just connected reads the state
before its first command. The traffic is exactly a real drive's whose status rate equals the
control rate and is in phase with the commands: SET_DUTY out, STATUS/STATUS_4/STATUS_5 back.
No frame that a VESC would not send is needed, and the controller, by waiting for fresh status
frames after each command, is paced by the emulator's steps.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can

from rtloop.settings import Section
from rtloop.wire import vesc


@dataclass(frozen=True)
class DriveParams:
    """``[driver.can.emulator]``: what the emulated drives are (the firmware's defaults)."""

    v_in: float = 24.0  # V, supply; max duty 0.95 gives +-22.8 V, room for the paper's +-12 V
    status_rate_hz: float = 200.0  # realtime: STATUS, STATUS_4, STATUS_5 this often
    timeout_ms: float = 1000.0  # release the motor after this long without a SET_* frame
    max_duty: float = 0.95
    min_duty: float = 0.005
    temperature: float = 25.0  # deg C reported for the FETs and the motor
    current_loop_gain: float = 1.0  # V per A of current error, per physics step (SET_CURRENT)


def parse_drive(s: Section) -> DriveParams:
    d = DriveParams()
    params = DriveParams(
        v_in=s.number("v_in", d.v_in, gt=0.0, lt=3276.7),
        status_rate_hz=s.number("status_rate_hz", d.status_rate_hz, gt=0.0, le=10000.0),
        timeout_ms=s.number("timeout_ms", d.timeout_ms, gt=0.0),
        max_duty=s.number("max_duty", d.max_duty, gt=0.0, le=1.0),
        min_duty=s.number("min_duty", d.min_duty, ge=0.0, lt=1.0),
        temperature=s.number("temperature", d.temperature),
        current_loop_gain=s.number("current_loop_gain", d.current_loop_gain, gt=0.0),
    )
    if params.min_duty >= params.max_duty:
        raise s.error("min_duty", f"must be < max_duty = {params.max_duty:g}")
    s.finish()
    return params


OFF, DUTY, CURRENT = "off", "duty", "current"


class _Drive:
    """One drive's state: its mode and set-point, the duty it applies, its watchdog."""

    def __init__(self, joint: int, mount: vesc.Mounting) -> None:
        self.joint = joint  # index in the plant
        self.mount = mount
        self.mode = OFF
        self.duty_set = 0.0
        self.current_set = 0.0
        self.duty_now = 0.0
        self.last_command = -math.inf  # drive time of the last SET_* frame
        self.commanded = False  # lockstep: a SET_* frame since the last step


class CanDriveEmulator:
    """The drives of ``mounts`` on ``bus`` (one per plant joint, in order) driving ``plant``.

    ``period`` set: lockstep (see the module docstring); ``None``: the drives' time is moved by
    :meth:`advance_to` (:meth:`run` does it from the wall clock) and status frames go out at
    ``status_rate_hz``. ``stats`` counts every frame in and out by what became of it.
    """

    def __init__(self, bus: can.BusABC, plant, mounts: Sequence[vesc.Mounting],
                 params: DriveParams, physics_step: float, period: float | None = None) -> None:
        if len(mounts) != plant.dof:
            raise ValueError(f"{len(mounts)} drives for a plant of {plant.dof} joints")
        self.bus = bus
        self.plant = plant
        self.params = params
        self.h = physics_step
        self.period = period
        self.substeps = round(period / physics_step) if period is not None else 0
        self.drives = [_Drive(j, m) for j, m in enumerate(mounts)]
        self._by_id = {m.controller_id: d for m, d in zip(mounts, self.drives)}
        self.time = 0.0
        self.steps = 0  # physics steps done
        self.status_interval = 1.0 / params.status_rate_hz
        self._next_status = 0.0
        self._voltages = [0.0] * plant.dof
        self.stats = {"frames_in": 0, "frames_out": 0, "commands": 0, "pings": 0,
                      "foreign": 0, "unknown": 0, "malformed": 0, "unsupported": 0,
                      "timeouts": 0, "send_errors": 0}
        plant.reset()

    @property
    def lockstep(self) -> bool:
        return self.period is not None

    def applied_voltages(self) -> list[float]:
        """The voltages (plant side) of the last physics step."""
        return list(self._voltages)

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
                for drive in targets:
                    self._send(vesc.frame_id(vesc.PONG, sender),
                               vesc.encode_pong(drive.mount.controller_id))
                    if self.lockstep:
                        self._send_status(drive)
            else:
                stats["unknown"] += 1
        except vesc.FrameError:
            stats["malformed"] += 1

    def _command(self, targets: list[_Drive], mode: str, value: float) -> None:
        self.stats["commands"] += 1
        for drive in targets:
            drive.last_command = self.time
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
            for _ in range(self.substeps):
                self._physics_step()
            for d in self.drives:
                d.commanded = False
                self._send_status(d)

    # ------------------------------------------------------------------ time

    def advance_to(self, t: float) -> None:
        """Realtime: integrate up to drive time ``t`` in physics steps, status frames when due."""
        h = self.h
        while self.time + h <= t + 1e-12:
            self._physics_step()
            if self.time >= self._next_status - 1e-12:
                for d in self.drives:
                    self._send_status(d)
                self._next_status += self.status_interval

    def _physics_step(self) -> None:
        p = self.params
        plant = self.plant
        currents = getattr(plant, "currents", None)
        voltages = self._voltages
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
        plant.step(voltages, self.h)
        self.steps += 1
        self.time = self.steps * self.h

    # ------------------------------------------------------------------ frames out

    def _send_status(self, d: _Drive) -> None:
        j, m = d.joint, d.mount
        p = self.params
        q, qd = self.plant.positions[j], self.plant.velocities[j]
        currents = getattr(self.plant, "currents", None)
        current = m.sign * currents[j] if currents is not None else 0.0
        cid = m.controller_id
        self._send(vesc.frame_id(vesc.STATUS, cid),
                   vesc.encode_status(m.erpm(qd), current, d.duty_now))
        self._send(vesc.frame_id(vesc.STATUS_4, cid),
                   vesc.encode_status_4(p.temperature, p.temperature, current * d.duty_now,
                                        m.pid_pos(q)))
        self._send(vesc.frame_id(vesc.STATUS_5, cid),
                   vesc.encode_status_5(m.tachometer(q), p.v_in))

    def _send(self, arbitration_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                      is_extended_id=True))
            self.stats["frames_out"] += 1
        except (can.CanError, OSError):
            self.stats["send_errors"] += 1

    # ------------------------------------------------------------------ running

    def receive(self, timeout: float = 0.0) -> int:
        """Handle every frame waiting on the bus (the first within ``timeout``); how many."""
        n = 0
        msg = self.bus.recv(timeout)
        while msg is not None:
            self.handle(msg)
            n += 1
            msg = self.bus.recv(0.0)
        return n

    def run(self, stop: threading.Event, clock: Callable[[], float] = time.monotonic) -> None:
        """Serve until ``stop`` is set: lockstep, frames drive time; realtime, the wall clock."""
        if self.lockstep:
            while not stop.is_set():
                msg = self.bus.recv(0.1)
                if msg is not None:
                    self.handle(msg)
            return
        t0 = clock()
        while not stop.is_set():
            wait = self._next_status - (clock() - t0)
            msg = self.bus.recv(min(max(wait, 0.0), 0.01))
            self.advance_to(clock() - t0)  # the plant catches up to the frame's arrival
            if msg is not None:
                self.handle(msg)
