"""The safety envelope: the one place between every controller and every driver.

Every value that reaches an actuator passes :meth:`Envelope.voltage`, and every measurement and
reference the controllers see passes :meth:`Envelope.check_sensor` and
:meth:`Envelope.reference`, each tick, whatever the controller, the signal or a run-time change
computed:

- the voltage space (9): ``|V| <= vmax`` of the joint (a NaN becomes 0 V, inf the rail), and
  ``|V| <=`` what the hardware can apply at this tick (``Driver.voltage_bounds()``: the card's
  D/A range through the amplifier's gain and offset, within its supply; the CAN drive's ``V_in
  x`` its duty limit); nothing but 0 V while the safety latch is tripped (it boots tripped, a
  fault latches it: :class:`SafetyLatch`);
- a joint whose actuator takes another command interface (:mod:`rtloop.settings.interfaces`:
  current, torque, velocity, position) is bounded the same way in its own unit, by its
  actuator's ``max`` (and the driver's bound for it, if any); its safe value, for a NaN and
  while latched, is the interface's: 0 A, 0 N m, 0 rad/s, or the present position held;
- at start (:meth:`Envelope.admit`, after the driver is open and knows its hardware):
  ``vmax <=`` the hardware's bound, else a config error naming ``joints.<name>.vmax``, the keys
  that set the bound (``Driver.bound_reasons()``) and the file (exit 2): a vmax the hardware
  cannot apply would clip silently and make the log lie;
- the sensors: a non-finite value (exit 4), q moving unlike the integral of q'
  (:class:`rtloop.core.safety.Plausibility`, exit 4), ``|q|`` beyond ``limits.position`` or
  ``|q'|`` beyond ``limits.speed`` (exit 5), all in the tick that reads them, whatever the
  command interface;
- the reference nu_d clipped to ``+-limits.position`` (the config refuses at load a reference
  whose range exceeds it, :func:`rtloop.config.schema.parse_joint`; the clip holds for whatever a
  signal returns at run time); a non-finite reference or controller output is exit 6.

The values the envelope holds (``vmax``, the limits) are plain lists read each tick, so a
change swapped in at a tick boundary is enforced from that tick on, and the hardware's bound
holds whatever ``vmax`` a change brings. The hardware is told the value returned by
:meth:`Envelope.voltage`; the log's ``voltage_applied`` is what the motor gets for it as the
rig table says it (``Driver.motor_voltage()``: the D/A's code through the amplifier).

The bounds the parsers put on what the envelope takes are declared once, with the settings
(:data:`rtloop.settings.declare.MAX_VMAX`, ``MAX_POSITION``, ``MAX_SPEED``, ``MAX_GAIN``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from rtloop.core.safety import Plausibility, SafetyLatch
from rtloop.errors import ConfigError, ExitCode, FaultError
from rtloop.settings.interfaces import INTERFACES, VOLTAGE

if TYPE_CHECKING:
    from drivers.base import VoltageBounds

def clamp(voltage: float, vmax: float) -> float:
    """The voltage space (9): ``|V| <= vmax``; a NaN becomes 0 V (inf clamps to the rail)."""
    if voltage != voltage:
        return 0.0
    return vmax if voltage > vmax else -vmax if voltage < -vmax else voltage


class Envelope:
    """The per-joint limits of a run and their checks (see the module docstring)."""

    def __init__(self, joints: Sequence[Any], period: float) -> None:
        self.names = [j.name for j in joints]
        # Each joint's command interface, and its bound in that unit (vmax for a voltage).
        self.interfaces = [INTERFACES[j.actuator.command] for j in joints]
        self.holds_position = [i.holds_position for i in self.interfaces]
        self.vmax = [j.command_bound for j in joints]
        # The positions the last tick read, which a position command's safe value holds (the
        # loop sets them each tick when a joint takes one); and each joint's clamp, in its
        # unit: voltage() (a safe value of 0), or position_command() (the position held).
        self.positions: Sequence[float] = [0.0] * len(joints)
        self.clamps = [self.position_command if hold else self.voltage
                       for hold in self.holds_position]
        self.position_limit = [math.inf if j.position_limit is None else j.position_limit
                               for j in joints]
        self.speed_limit = [math.inf if j.speed_limit is None else j.speed_limit
                            for j in joints]
        self.plausibility_tolerance = [j.plausibility for j in joints]
        self.plausibility_ms = [j.plausibility_window * period * 1e3 for j in joints]
        self.plausibility = [Plausibility(period, j.plausibility_window)
                             if j.plausibility > 0 else None for j in joints]
        # What the hardware can apply, per joint (V), as admit() found it at start, and what
        # sets it (the keys, for the words refusing a vmax above it).
        self.hardware = [math.inf] * len(joints)
        self.hardware_reasons = [""] * len(joints)
        # Boots tripped: no volts leave the envelope before the run arms it; a fault latches it.
        self.latch = SafetyLatch()

    # ------------------------------------------------------------------ at start

    def arm(self) -> None:
        """The operator's explicit reset at the start of a run: the latch cleared, the
        plausibility windows emptied (a window must not span two runs)."""
        for check in self.plausibility:
            if check is not None:
                check.reset()
        self.latch.reset()

    def admit(self, bounds: VoltageBounds, file: str, reasons: Sequence[str] = ()) -> None:
        """Refuse (exit 2) a ``vmax`` above what the open driver's hardware can apply;
        ``reasons``: per joint, what sets that bound (``Driver.bound_reasons()``)."""
        for j, vmax in enumerate(self.vmax):
            self.hardware[j] = bounds[j]
            if j < len(reasons):
                self.hardware_reasons[j] = reasons[j]
            self.check_vmax(j, vmax, file)

    def check_vmax(self, j: int, vmax: float, file: str) -> None:
        """A ConfigError naming ``joints.<name>.vmax`` in ``file`` if the hardware cannot
        apply ``vmax`` (for a run-time change too); for a joint in another interface, its
        ``actuator.max`` against the driver's bound in that unit."""
        bound = self.hardware[j]
        interface = self.interfaces[j]
        if interface.name != VOLTAGE:
            if not 0.0 < vmax <= bound:
                raise ConfigError(file, f"joints.{self.names[j]}.actuator.max",
                                  f"{vmax:g} {interface.unit} is more than the driver's joint "
                                  f"can take ({bound:g} {interface.unit})")
            return
        if not 0.0 < vmax <= bound:
            why = self.hardware_reasons[j] or "the amplifier's supply, or the drive's V_in x " \
                                              "max duty"
            raise ConfigError(file, f"joints.{self.names[j]}.vmax",
                              f"{vmax:g} V is more than the hardware can apply ({bound:g} V: "
                              f"{why})")

    # ------------------------------------------------------------------ every tick

    def check_sensor(self, j: int, position: float, velocity: float, dt: float = 0.0) -> None:
        """Finite, plausible (exit 4) and within the position and speed limits (exit 5).
        ``dt``: the hardware's time since the previous sample (0: one period)."""
        if position - position != 0.0 or velocity - velocity != 0.0:
            raise FaultError(f"joint {self.names[j]}: sensor value not finite "
                             f"(position {position}, velocity {velocity})", ExitCode.SENSOR)
        check = self.plausibility[j]
        if check is not None:
            mismatch = check.update(position, velocity, dt)
            if mismatch > self.plausibility_tolerance[j]:
                raise FaultError(f"joint {self.names[j]}: the position moved {mismatch:.3f} rad "
                                 f"unlike the velocity over {self.plausibility_ms[j]:.0f} ms "
                                 f"(limit {self.plausibility_tolerance[j]:g} rad): a frozen, "
                                 "noisy or disconnected sensor?", ExitCode.SENSOR)
        limit = self.position_limit[j]
        if position > limit or position < -limit:
            raise FaultError(f"joint {self.names[j]}: position {position:.4f} rad beyond its "
                             f"limit +-{limit:g} rad", ExitCode.LIMIT)
        limit = self.speed_limit[j]
        if velocity > limit or velocity < -limit:
            raise FaultError(f"joint {self.names[j]}: speed {velocity:.4f} rad/s beyond its "
                             f"limit +-{limit:g} rad/s", ExitCode.LIMIT)

    def reference(self, j: int, reference: float, t: float) -> float:
        """The reference nu_d clipped to the position limit; a non-finite one is exit 6."""
        if reference - reference != 0.0:
            raise FaultError(f"joint {self.names[j]}: the reference is not finite "
                             f"({reference}) at t = {t:.3f} s", ExitCode.CONTROLLER)
        limit = self.position_limit[j]
        return limit if reference > limit else -limit if reference < -limit else reference

    def check_command(self, j: int, command: float, t: float) -> None:
        """The controller's command must be finite (exit 6): NaN would otherwise read as the
        safe value."""
        if command - command != 0.0:
            raise FaultError(f"joint {self.names[j]}: the controller's "
                             f"{self.interfaces[j].name} is not finite ({command}) at "
                             f"t = {t:.3f} s", ExitCode.CONTROLLER)

    def voltage(self, j: int, requested: float, hardware: float) -> float:
        """What joint ``j``'s actuator is told: ``requested`` within ``+-vmax`` and within
        ``+-hardware`` (what the hardware can apply at this tick); 0 V while latched. The same
        for a current, torque or velocity command in its unit (``vmax[j]`` is its actuator's
        ``max``): their safe value is 0 too; a position command goes through :meth:`command`."""
        if self.latch.tripped:
            return 0.0
        vmax = self.vmax[j]
        return clamp(requested, vmax if vmax < hardware else hardware)

    def command(self, j: int, requested: float, hardware: float, position: float) -> float:
        """:meth:`voltage` for a joint of any command interface, in its unit: ``requested``
        within ``+-max`` and the driver's bound; the interface's safe value for a NaN and while
        latched (0, or ``position``, the present one, for a position command)."""
        if not self.holds_position[j]:
            return self.voltage(j, requested, hardware)
        if self.latch.tripped or requested != requested:
            return position
        bound = self.vmax[j]
        return clamp(requested, bound if bound < hardware else hardware)

    def position_command(self, j: int, requested: float, hardware: float) -> float:
        """:meth:`command` of a position command, holding the position the tick read."""
        return self.command(j, requested, hardware, self.positions[j])

    def safe_value(self, j: int, position: float) -> float:
        """Joint ``j``'s safe value: 0 in its unit, or ``position`` held (a position command)."""
        return position if self.holds_position[j] else 0.0
