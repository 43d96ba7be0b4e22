"""Baselines behind the controller interface: PID with anti-windup, PD with gravity compensation.

What an engineer would use instead of the RAC, tuned on the same plant. With ``e = nu_d - q``:

    V = kp e + I + D + g(q),   D = -kd q'_f,   g(q) = gravity_voltage cos(q)

- ``q'_f``: the joint velocity, from the tacho (``derivative = "tacho"``) or from a filtered
  derivative of the measured position (``"filtered"``, cut-off ``derivative_cutoff_hz``); on the
  measurement, not on the error, so a reference step gives no derivative kick.
- ``I``: ``I += T ki e`` with anti-windup (``antiwindup``):
  ``"back_calculation"``: ``I += T (ki e - kt s)`` where s is the saturation excess (requested
  minus applied voltage, told by the loop after its clamp; the tracking gain ``kt``, in 1/s,
  defaults to ``ki / kp``: a tracking time constant equal to the integral time, the usual rule);
  ``"conditional"``: no integration on a tick where the output is saturated and the error pushes
  further into the saturation; ``"none"``: the plain integrator that winds up.
- ``pd_gravity``: the same law with ``ki = 0`` and a gravity model (``gravity_voltage`` is
  required): the textbook PD plus gravity compensation of robot arms.

The loop reports the saturation through :meth:`PidController.clamp_feedback` after each clamp.

``output`` is the command interface the law outputs (:mod:`rtloop.settings.interfaces`): volts
by default; a current or a torque for a joint whose drive closes the current loop, a velocity
for one whose drive closes the velocity loop (then ``V`` above is a speed command, ``kp`` in
1/s). The gains, the feedforward and the saturation excess are in that interface's unit.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass
from typing import ClassVar

from rtloop.control.base import Controller, ParameterLayout, choice
from rtloop.control.derivative import FilteredDerivative
from rtloop.settings.declare import (
    MAX_GAIN,
    Section,
    declared_keys,
    read_setting,
    read_settings,
    setting,
)

ANTIWINDUP = ("back_calculation", "conditional", "none")
DERIVATIVES = ("tacho", "filtered")
# What the law may output (:mod:`rtloop.settings.interfaces`): an effort, or a speed for a drive
# that closes its own velocity loop (a position command would need no PID of ours).
OUTPUTS = ("voltage", "current", "torque", "velocity")


@dataclass(frozen=True, kw_only=True)
class PidParams:
    """``[controller.pid]``: the PID law's keys, declared here."""

    kp: float = setting(MISSING, "V/rad (or the output's unit per rad)", gt=0.0, le=MAX_GAIN)
    ki: float = setting(0.0, "V/(rad s)", ge=0.0, le=MAX_GAIN)
    kd: float = setting(0.0, "V s/rad, on the measured velocity",
                        ge=0.0, le=MAX_GAIN)
    output: str = setting("voltage", "the command interface it outputs, in whose unit the gains "
                                     "are: the joint's actuator must take it", choices=OUTPUTS)
    antiwindup: str = setting("back_calculation", "the integrator while saturated",
                              choices=ANTIWINDUP)
    # None: unset, the default ki / kp comes at the read (the params always hold a number)
    tracking_gain: float = setting(None, "1/s, kt of back_calculation; unset: ki / kp",
                                   ge=0.0, le=MAX_GAIN)
    derivative: str = setting("tacho", "the velocity: the tacho, or the position's "
                                       "filtered derivative", choices=DERIVATIVES)
    derivative_cutoff_hz: float = setting(20.0, "Hz, the filtered derivative's cut-off; "
                                                "< 0.5 / run.period", gt=0.0)
    gravity_voltage: float = setting(0.0, "V (the output's unit), the gravity feedforward "
                                          "g cos(q)", ge=-MAX_GAIN, le=MAX_GAIN)


@dataclass(frozen=True, kw_only=True)
class PdGravityParams(PidParams):
    """``[controller.pd_gravity]``: the PID law with no integrator (its keys are not read) and
    the gravity model required."""

    ki: float = 0.0
    antiwindup: str = "none"
    tracking_gain: float = 0.0
    gravity_voltage: float = setting(MISSING, "V, the gravity compensation g cos(q)",
                                     ge=-MAX_GAIN, le=MAX_GAIN)


_FIELDS = ("kp", "ki", "kd", "antiwindup", "tracking_gain", "derivative",
           "derivative_cutoff_hz", "gravity_voltage", "output")  # the numeric form, a float each
_CHOICES = {"antiwindup": ANTIWINDUP, "derivative": DERIVATIVES, "output": OUTPUTS}


def _parse(s: Section, period: float, kind: str, cls: type[PidParams]) -> PidParams:
    t = s.section(kind)
    keys = declared_keys(cls)
    kp = read_setting(cls, t, "kp")
    ki = read_setting(cls, t, "ki") if "ki" in keys else cls.ki
    params = read_settings(cls, t, adjust={"tracking_gain": {"default": ki / kp},
                                           "derivative_cutoff_hz": {"lt": 0.5 / period}},
                           kp=kp, ki=ki)
    t.finish()
    return params


def parse_pid(s: Section, period: float) -> PidParams:
    return _parse(s, period, "pid", PidParams)


def parse_pd_gravity(s: Section, period: float) -> PidParams:
    return _parse(s, period, "pd_gravity", PdGravityParams)


class PidController(Controller):
    """PID with anti-windup, see the module docstring. ``desired`` is the reference itself."""

    kind = "pid"
    params_class: type[PidParams] = PidParams  # pd_gravity's has its own defaults
    keys: ClassVar[type | None] = params_class
    parse = staticmethod(parse_pid)
    signal_names = ("proportional", "integral", "derivative", "gravity", "saturation_excess")

    def __init__(self, params: PidParams, period: float) -> None:
        self._velocity = FilteredDerivative(params.derivative_cutoff_hz, period)
        super().__init__(params, period)

    @classmethod
    def output_interface(cls, params: PidParams) -> str:
        return params.output

    @classmethod
    def layout(cls, params: PidParams) -> ParameterLayout:
        return ParameterLayout(*((name, 1) for name in _FIELDS))

    @classmethod
    def encode(cls, params: PidParams, period: float) -> list[float]:
        return [float(_CHOICES[name].index(getattr(params, name))) if name in _CHOICES else
                getattr(params, name) for name in _FIELDS]

    @classmethod
    def decode(cls, fields: dict[str, list[float]]) -> PidParams:
        f = {name: fields[name][0] for name in _FIELDS}
        return cls.params_class(kp=f["kp"], ki=f["ki"], kd=f["kd"],
                                antiwindup=ANTIWINDUP[int(f["antiwindup"])],
                                tracking_gain=f["tracking_gain"],
                                derivative=DERIVATIVES[int(f["derivative"])],
                                derivative_cutoff_hz=f["derivative_cutoff_hz"],
                                gravity_voltage=f["gravity_voltage"],
                                output=OUTPUTS[int(f["output"])])

    def _load(self, fields: dict[str, list[float]]) -> None:
        antiwindup = choice(ANTIWINDUP, fields["antiwindup"][0], "antiwindup")
        derivative = choice(DERIVATIVES, fields["derivative"][0], "derivative")
        if choice(OUTPUTS, fields["output"][0], "output") != self.command_interface:
            raise ValueError(f"{self.kind}: the command interface cannot change while running "
                             f"(it outputs {self.command_interface})")
        cutoff = fields["derivative_cutoff_hz"][0]  # > 0: checked as declared (base class)
        self.kp, self.ki, self.kd = fields["kp"][0], fields["ki"][0], fields["kd"][0]
        self.antiwindup, self.derivative_source = antiwindup, derivative
        self.tracking_gain = fields["tracking_gain"][0]
        self.gravity_voltage = fields["gravity_voltage"][0]
        self._velocity.set_cutoff(cutoff)

    def reset(self) -> None:
        self._velocity.reset()
        self.integral = 0.0
        self._last_increment = 0.0
        self.desired = 0.0
        self.error = self.proportional = self.derivative = self.gravity = 0.0
        self.excess = 0.0
        self.voltage = 0.0

    def step(self, reference: float, position: float, velocity: float) -> float:
        dt = self.period
        self.desired = reference
        self.error = e = reference - position
        # The filter runs on every tick, so that a run-time switch to it is bumpless.
        filtered = self._velocity.update(position)
        if self.derivative_source == "filtered":
            velocity = filtered
        self.proportional = self.kp * e
        self.derivative = -self.kd * velocity
        self.gravity = self.gravity_voltage * math.cos(position) if self.gravity_voltage else 0.0
        self.voltage = self.proportional + self.integral + self.derivative + self.gravity
        self._last_increment = dt * self.ki * e
        self.integral += self._last_increment
        return self.voltage

    def clamp_feedback(self, excess: float) -> None:
        """The loop's clamp cut ``excess`` volts off this tick's request (0 when it did not)."""
        self.excess = excess
        if self.antiwindup == "back_calculation":
            self.integral -= self.period * self.tracking_gain * excess
        elif self.antiwindup == "conditional" and excess * self.error > 0.0:
            self.integral -= self._last_increment  # saturated and pushing further: hold I

    def signals(self) -> tuple[float, ...]:
        return (self.proportional, self.integral, self.derivative, self.gravity, self.excess)


class PdGravityController(PidController):
    """PD plus gravity compensation: the PID law with ``ki = 0`` (its parser sets it)."""

    kind = "pd_gravity"
    params_class = PdGravityParams
    keys = params_class
    parse = staticmethod(parse_pd_gravity)
