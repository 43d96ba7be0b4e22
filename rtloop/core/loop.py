"""The control loop: one tick reads read -> control -> disturbance -> envelope -> write -> record.

:meth:`Loop.tick` is the whole data flow of a tick, in order, in one function. :meth:`Loop.run` is
the run's life: a small state machine (configured -> armed -> running -> stopping -> stopped, or
fault, latched), with every way out of ``running`` writing zero volts through the driver's
``safe_stop()``, closing the run log and saying why with a distinct exit code
(:class:`rtloop.errors.ExitCode`).
"""

from __future__ import annotations

import collections
import enum
import time
import traceback
from collections.abc import Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any, Protocol

from drivers.base import Driver
from rtloop.config.schema import Config
from rtloop.control import make_controller, make_rig_controller
from rtloop.core.changes import ChangeAssembly
from rtloop.core.changes import apply as apply_change
from rtloop.core.envelope import Envelope, clamp  # noqa: F401 - clamp: the voltage space (9)
from rtloop.core.safety import SafetyLatch
from rtloop.core.timing import TimingStats
from rtloop.errors import ExitCode, FaultError, RtloopError
from rtloop.settings.interfaces import INTERFACES
from rtloop.system.process import on_stop_signals

# The envelope's checks of what a part gave it, by the part (Loop._failure).
_ENVELOPE_INPUTS = {"check_sensor": "the driver", "check_command": "the controller",
                    "voltage": "the controller", "reference": "the reference signal"}

# Per-joint columns of every row (then the controller's ``signal_names``), for a joint whose
# actuator takes volts; another command interface names its two columns after itself
# (``torque_command``, ``torque_applied``: :func:`joint_columns`).
JOINT_COLUMNS = ("reference", "desired", "position", "velocity", "error", "voltage_command",
                 "disturbance", "voltage_applied")


def joint_columns(interface: str) -> tuple[str, ...]:
    """A joint's columns (before its controller's signals) for its command interface."""
    i = INTERFACES[interface]
    return ("reference", "desired", "position", "velocity", "error", i.command_column,
            "disturbance", i.applied_column)


def stop_on_signals(loop: Loop) -> AbstractContextManager[None]:
    """While inside, SIGINT, SIGTERM and SIGHUP ask ``loop`` to stop at its next tick boundary
    (a safe stop, exit 130); the previous handlers come back on the way out."""
    return on_stop_signals(loop.request_stop)


class RunState(enum.Enum):
    CONFIGURED = "configured"
    ARMED = "armed"
    RUNNING = "running"
    STOPPING = "stopping"
    STOPPED = "stopped"
    FAULT = "fault"


class JointMetrics:
    """Per-joint figures of merit, accumulated in constant memory, one update a tick.

    ``error`` is against the reference nu_d, ``error_desired`` against the reference model's yd;
    the least and greatest command applied are named after its interface (``min_voltage``).
    """

    def __init__(self, period: float, interface: str = "voltage") -> None:
        self.period = period
        self.interface = interface
        self.ticks = 0
        self.saturated = 0
        self.max_error = self.final_error = self.iae = self.ise = 0.0
        self.max_error_desired = self.final_error_desired = 0.0
        self.iae_desired = self.ise_desired = 0.0
        self.min_voltage = float("inf")
        self.max_voltage = float("-inf")

    def update(self, error: float, error_desired: float, voltage: float, saturated: bool) -> None:
        dt = self.period
        a, ad = abs(error), abs(error_desired)
        self.ticks += 1
        self.final_error, self.final_error_desired = a, ad
        if a > self.max_error:
            self.max_error = a
        if ad > self.max_error_desired:
            self.max_error_desired = ad
        self.iae += a * dt
        self.ise += a * a * dt
        self.iae_desired += ad * dt
        self.ise_desired += ad * ad * dt
        if voltage < self.min_voltage:
            self.min_voltage = voltage
        if voltage > self.max_voltage:
            self.max_voltage = voltage
        if saturated:
            self.saturated += 1

    def summary(self) -> dict[str, Any]:
        n = max(self.ticks, 1)
        return {
            "max_abs_error": self.max_error, "final_abs_error": self.final_error,
            "iae": self.iae, "ise": self.ise,
            "max_abs_error_desired": self.max_error_desired,
            "final_abs_error_desired": self.final_error_desired,
            "iae_desired": self.iae_desired, "ise_desired": self.ise_desired,
            "command_interface": self.interface,
            f"min_{self.interface}": self.min_voltage if self.ticks else 0.0,
            f"max_{self.interface}": self.max_voltage if self.ticks else 0.0,
            "saturation_fraction": self.saturated / n,
        }


@dataclass
class RunResult:
    """How a run ended."""

    exit_code: ExitCode
    reason: str
    message: str
    ticks: int  # the grid position reached (ticks run + ticks skipped by the overrun policy)
    wall_time: float
    ticks_run: int = 0  # the ticks that ran: the rows of the run log
    summary: dict[str, Any] = field(default_factory=dict)


class Clock(Protocol):
    """What the loop asks of its clock (:mod:`rtloop.core.clock`: ``lockstep``, ``realtime``)."""

    name: str
    timing: TimingStats  # wake-ups and overruns (the clock's), the tick's phases (the loop's)

    def start(self) -> None: ...

    def wait(self, tick: int) -> int:
        """Return when tick ``tick`` is due; its lateness in ns."""
        ...

    def next_tick(self, tick: int) -> int:
        """The tick after ``tick`` (the overrun policy: ``tick + 1`` or a later one; may raise
        FaultError)."""
        ...

    def stop(self) -> None: ...


class Sink(Protocol):
    """A consumer of each tick's row (telemetry, an online estimator): never blocks."""

    def record(self, row: Sequence[float]) -> None: ...


class RunRecorder(Sink, Protocol):
    """The run log's writer (:class:`rtloop.runner.runlog.Recorder`): rows, events, the end;
    ``error`` is set (never raised) once writing failed."""

    error: str | None

    def event(self, kind: str, **fields: Any) -> None: ...

    def close(self, end: dict[str, Any]) -> None: ...

    def explain(self, message: str) -> str:
        """After the safe stop, off the real-time path: ``message`` (a failure of this
        recorder, exit 8) with what only a system call can tell (what became of the process
        that writes the log)."""
        ...


class Loop:
    """One run of the controllers of ``config`` against ``driver`` on ``clock``."""

    def __init__(self, config: Config, driver: Driver, clock: Clock,
                 recorder: RunRecorder | None = None,
                 sinks: Sequence[Sink] | None = None) -> None:
        self.config = config
        self.driver = driver
        self.clock = clock
        # The run's timing statistics: the clock records wake-ups and overruns, the tick the
        # compute time of its phases; ``timing.live()`` is for telemetry.
        self.timing = clock.timing
        self.recorder = recorder
        # The run's companion process's messages (rtloop.runner.session.RingRecorder: stop requests,
        # run-time changes, the run log's failure), looked at each tick boundary; or None.
        self.inbox: Any = None
        # Other consumers of each tick's row (telemetry): ``record(row)`` must never block.
        self.sinks = list(sinks or [])
        self.period = config.run.period
        self.joints = config.joints
        # One law across every joint ([controller]), or one per joint.
        self.rig_controller = None if config.controller_kind is None else make_rig_controller(
            config.controller_kind, config.controller, self.period, len(config.joints))
        self.controllers = [] if self.rig_controller is not None else [
            make_controller(j.controller_kind or "", j.controller, self.period)
            for j in config.joints]
        # Run-time changes: records of rtloop.core.changes (plain numbers, prepared off this
        # thread), appended by the control channel, applied at a tick boundary.
        self.changes: collections.deque = collections.deque()
        self.change_assembly = ChangeAssembly()
        self.last_row: list[float] | None = None
        self.references = [j.reference for j in config.joints]
        self.disturbances = [j.disturbance for j in config.joints]
        # The safety envelope: every sensor value, reference and command of a tick passes it.
        self.envelope = Envelope(config.joints, self.period)
        # A law across joints, or a joint whose safe value is not 0 (a position command holds
        # the position the tick read): the tick's one test of either.
        self._special = self.rig_controller is not None or any(self.envelope.holds_position)
        self.metrics = [JointMetrics(self.period, j.actuator.command) for j in config.joints]
        self.columns = ["t"]
        for j, joint in enumerate(config.joints):
            signals = self.rig_controller.signal_names if self.rig_controller is not None \
                else self.controllers[j].signal_names
            self.columns += [f"{joint.name}.{c}"
                             for c in joint_columns(joint.actuator.command) + signals]
        self.state = RunState.CONFIGURED
        self.ticks_done = 0  # the grid position reached: the last tick run + 1
        self.ticks_run = 0  # the ticks that ran (rows in the log); fewer after skipped ones
        self._last_sample_time = 0.0
        self.last_written: list[float] = [0.0] * len(config.joints)
        self._stop_reason: str | None = None

    @property
    def vmax(self) -> list[float]:
        """The envelope's per-joint vmax (set an item to change one; the list is its own)."""
        return self.envelope.vmax

    @property
    def latch(self) -> SafetyLatch:
        """The envelope's safety latch: boots tripped, a fault latches it until reset."""
        return self.envelope.latch

    def request_stop(self, reason: str) -> None:
        """Ask the loop to stop at the next tick boundary (safe to call from a signal handler)."""
        self._stop_reason = reason

    # ------------------------------------------------------------------ the tick

    def tick(self, k: int) -> None:
        """One tick: read -> control -> disturbance -> envelope -> write -> record -> publish.

        The control is each joint's controller in turn, or, for a law across joints, that law
        once on the whole joint vector (:meth:`_control_across`: the same steps, each joint's
        sensors and reference through the envelope before it, each command after). The compute
        time of each phase (read, control with the envelope, write, record + publish) goes into
        ``self.timing``.
        """
        if self.changes:
            self._apply_changes(k)
        if self.inbox is not None and self.inbox.pending():
            self.inbox.take_messages(k)
        clock_ns = time.perf_counter_ns
        t = k * self.period
        envelope, driver = self.envelope, self.driver
        at_motor = driver.motor_voltage
        references, disturbances, metrics = self.references, self.disturbances, self.metrics
        started = clock_ns()
        sample = driver.read()  # read
        hardware = driver.voltage_bounds()  # what the hardware can apply now, per joint
        read_done = clock_ns()
        positions, velocities = sample.positions, sample.velocities
        # the hardware's own time between samples: a stall stretches it (0: the driver has none)
        dt, self._last_sample_time = sample.time - self._last_sample_time, sample.time
        row = [t]
        voltages: list[float] = []  # each joint's command after the envelope, in its unit
        if self._special:
            envelope.positions = positions  # what a position command's safe value holds
            if self.rig_controller is not None:
                self._control_across(t, positions, velocities, dt, hardware, row, voltages)
        clamps = envelope.clamps  # each joint's, in its command's unit
        for j, controller in enumerate(self.controllers):
            q, qd = positions[j], velocities[j]
            envelope.check_sensor(j, q, qd, dt)  # finite, plausible, within the limits
            reference = envelope.reference(j, references[j].value(t), t)  # clipped
            command = controller.step(reference, q, qd)  # control
            envelope.check_command(j, command, t)
            disturbance = disturbances[j].value(t)
            requested = command + disturbance  # the disturbance enters before the saturation
            # eq. (9) and the hardware's bound, each in the command's unit; nothing but the
            # safe value (0 V, or the position held) while the latch is tripped
            applied = clamps[j](j, requested, hardware[j])
            controller.clamp_feedback(requested - applied)  # what was cut off: anti-windup
            voltages.append(applied)
            motor = at_motor(j, applied)  # what the motor gets, as the rig table says it
            error, desired = reference - q, controller.desired
            metrics[j].update(error, desired - q, motor, applied != requested)
            row += (reference, desired, q, qd, error, command, disturbance, motor)
            row += controller.signals()
        control_done = clock_ns()
        driver.write(voltages)  # write
        write_done = clock_ns()
        self.last_written = voltages
        if self.recorder is not None:
            self.recorder.record(row)  # record
        for sink in self.sinks:
            sink.record(row)  # publish
        self.timing.phases(read_done - started, control_done - read_done,
                           write_done - control_done, clock_ns() - write_done)
        self.last_row = row
        self.ticks_done = k + 1
        self.ticks_run += 1

    def _control_across(self, t: float, positions: Sequence[float],
                        velocities: Sequence[float], dt: float, hardware: Any,
                        row: list[float], applied_out: list[float]) -> None:
        """The control phase of a law across joints: every joint's sensors and reference
        through the envelope, then the law once on the whole vector, then each joint's command
        through the envelope (as the per-joint path of :meth:`tick`, in the same order)."""
        envelope, disturbances, metrics = self.envelope, self.disturbances, self.metrics
        controller = self.rig_controller
        assert controller is not None
        n = len(self.joints)
        references = []
        for j in range(n):
            envelope.check_sensor(j, positions[j], velocities[j], dt)
            references.append(envelope.reference(j, self.references[j].value(t), t))
        commands = controller.update(t, references, positions, velocities)  # control
        if len(commands) != n:
            raise FaultError(f"the {controller.kind} controller gave {len(commands)} commands "
                             f"for {n} joint(s)", ExitCode.CONTROLLER)
        excesses = []
        clamps = envelope.clamps
        for j in range(n):
            command, q = commands[j], positions[j]
            envelope.check_command(j, command, t)
            disturbance = disturbances[j].value(t)
            requested = command + disturbance
            applied = clamps[j](j, requested, hardware[j])
            excesses.append(requested - applied)
            applied_out.append(applied)
            reference, desired = references[j], controller.desired[j]
            error = reference - q
            metrics[j].update(error, desired - q, applied, applied != requested)
            row += (reference, desired, q, velocities[j], error, command, disturbance, applied)
            row += controller.joint_signals(j)
        controller.clamp_feedback(excesses)

    def _apply_changes(self, k: int) -> None:
        """Take the queued run-time changes (prepared off this thread) at this tick boundary."""
        while self.changes:
            apply_change(self, self.changes.popleft(), k)

    # ------------------------------------------------------------------ the run

    def run(self) -> RunResult:
        """Arm, run every tick (or until stopped or faulted), safe-stop, close the log.

        Arming is the explicit reset of the safety latch (the operator starting the run); a
        loop whose last run faulted stays latched and refuses until :meth:`reset`.
        """
        ticks = self.config.run.ticks
        exit_code, reason, message = ExitCode.OK, "completed", "the trajectory ran to its end"
        started = time.perf_counter()
        if self.state is RunState.FAULT:
            raise RuntimeError(f"the safety latch is tripped ({self.latch.reason}): "
                               "reset() before running again")
        self.envelope.arm()
        self._last_sample_time = 0.0  # a plausibility interval must not span two runs
        self.ticks_done = self.ticks_run = 0  # a second run counts its own ticks
        self.state = RunState.ARMED
        try:
            self.driver.open()
            # vmax within what the open driver's hardware can apply, else a config error
            self.envelope.admit(self.driver.voltage_bounds(), self.config.file,
                                self.driver.bound_reasons())
            self.state = RunState.RUNNING
            self.clock.start()
            wait, tick, next_tick = self.clock.wait, self.tick, self.clock.next_tick
            recorder = self.recorder
            k = 0
            while k < ticks:
                wait(k)
                tick(k)
                if self._stop_reason is not None:
                    exit_code, reason = ExitCode.INTERRUPTED, "interrupted"
                    message = f"stopped by {self._stop_reason}"
                    break
                if recorder is not None and recorder.error is not None:
                    raise FaultError(recorder.error, ExitCode.LOG)
                k = next_tick(k)  # the overrun policy: k + 1, or a later grid point; may trip
        except RtloopError as exc:  # a fault, a driver error, the hardware refusing the config
            exit_code, reason, message = exc.exit_code, exc.exit_code.name.lower(), str(exc)
        except KeyboardInterrupt:
            exit_code, reason, message = ExitCode.INTERRUPTED, "interrupted", "stopped by SIGINT"
        except BaseException as exc:  # noqa: BLE001 - a kind's failure, a bug: a safe stop
            exit_code, message = self._failure(exc)  # (a kind's SystemExit too)
            reason = exit_code.name.lower()
        self.state = RunState.STOPPING if exit_code in (ExitCode.OK, ExitCode.INTERRUPTED) \
            else RunState.FAULT
        self.latch.trip(message)  # outputs off from here until the next arming
        stop_account = None
        try:
            stop_account = self._safe_stop()
        finally:
            self.clock.stop()  # gives back SCHED_FIFO, mlockall, gc, ... whatever happened
        if exit_code == ExitCode.LOG and self.recorder is not None:
            message = self.recorder.explain(message)
        if stop_account and exit_code != ExitCode.OK:  # confirmed by the hardware, or not
            message = f"{message}; {stop_account}"
        wall = time.perf_counter() - started
        result = RunResult(exit_code, reason, message, self.ticks_done, wall,
                           ticks_run=self.ticks_run)
        result.summary = self.summary(result)
        if self.recorder is not None:
            if exit_code != ExitCode.OK:
                self.recorder.event(reason, tick=self.ticks_done, message=message)
            if stop_account:
                self.recorder.event("safe_stop", tick=self.ticks_done, message=stop_account,
                                    confirmed=stop_account.startswith("safe stop confirmed"))
            self.recorder.close(result.summary)
            if self.recorder.error and exit_code == ExitCode.OK:
                result.exit_code, result.reason = ExitCode.LOG, "log"
                result.message = self.recorder.error
                result.summary.update(exit_code=int(ExitCode.LOG), exit_reason="log",
                                      message=self.recorder.error)
        if self.state is RunState.STOPPING:
            self.state = RunState.STOPPED
        return result

    def _failure(self, exc: BaseException) -> tuple[ExitCode, str]:
        """What an exception nobody expected means: the exit code and message of a failure
        of the part whose code raised it (found in its traceback, off the per-tick path): a
        controller's or a signal's is exit 6, the driver's (its plant's too) exit 3, a
        non-number a kind returned (the envelope could not compare it) that kind's code; any
        other is a bug of rtloop's (exit 1)."""
        what = f"{type(exc).__name__}: {exc}"
        t = f" at t = {self.ticks_done * self.period:.3f} s"
        for frame, _ in traceback.walk_tb(exc.__traceback__):
            owner = frame.f_locals.get("self", frame.f_locals.get("cls"))
            if owner is self.driver:
                return ExitCode.DRIVER, f"the {self.config.driver_kind} driver failed: {what}"
            part = self._part(owner)
            if part is not None:
                return ExitCode.CONTROLLER, f"{part} failed{t}: {what}"
            if owner is self.envelope and frame.f_code.co_name in _ENVELOPE_INPUTS:
                source = _ENVELOPE_INPUTS[frame.f_code.co_name]
                code = ExitCode.DRIVER if source == "the driver" else ExitCode.CONTROLLER
                return code, f"{source} gave a value that is not a number{t}: {what}"
        return ExitCode.INTERNAL, f"internal error: {what}"

    def _part(self, owner: Any) -> str | None:
        """``owner`` (the ``self`` or ``cls`` of a frame) as the run's controller or signal it
        is (by the joint), else None."""
        for joints, what in ((self.controllers, "controller"), (self.references, "reference"),
                             (self.disturbances, "disturbance")):
            for j, part in enumerate(joints):
                if owner is part or owner is type(part):
                    kind = getattr(part, "kind", "") or type(part).__qualname__
                    return f"joint {self.joints[j].name}: the {kind} {what}"
        return None

    def reset(self) -> None:
        """Clear a latched fault (the operator's explicit reset): the loop can run again."""
        if self.state is RunState.FAULT:
            self.state = RunState.CONFIGURED

    def _safe_stop(self) -> str | None:
        """The driver's safe stop, then close; returns the driver's account of the stop."""
        self.last_written = [self.envelope.safe_value(j, q)
                             for j, q in enumerate(self.envelope.positions)]
        try:
            account = self.driver.safe_stop()
            return account if isinstance(account, str) else None
        finally:
            try:
                self.driver.close()
            except Exception:  # noqa: BLE001 - closing a dead link must not hide the reason
                pass

    def summary(self, result: RunResult) -> dict[str, Any]:
        run = self.config.run
        return {
            "ticks": result.ticks,  # grid positions reached (ticks run + skipped)
            "ticks_run": result.ticks_run,  # the rows of the log
            "clock": self.clock.name,
            "period": run.period,
            "simulated_time": result.ticks * run.period,
            "wall_time": result.wall_time,
            "exit_reason": result.reason,
            "exit_code": int(result.exit_code),
            "message": result.message,
            "joints": {j.name: m.summary() for j, m in zip(self.joints, self.metrics)},
            "timing": self.timing.summary(),
            "driver": self.driver.counters(),
        }
