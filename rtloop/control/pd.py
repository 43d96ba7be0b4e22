"""A PD position regulator with sample-and-hold, kind ``pd``: the stabilising controller of the
closed-loop identification experiment (``rtloop identify``, the paper's Section 4).

The actuator is an integrator, so it cannot be identified in open loop; the paper closed the
loop with a self-tuning regulator, we use this documented fixed PD instead, which needs no model:

    V = kp (nu_d - q) - kd q'

(derivative on the measured velocity, so a set-point step gives no derivative kick). With
``hold`` > 0 the voltage is computed every ``hold`` seconds and held in between: the input is
then exactly piecewise constant at the model's sample time, which is what the ZOH model that
RLS fits assumes. ``hold`` must be a multiple of the loop period (0: compute every tick).

It is not a tracking controller for general use (the ``without_rac`` inner loop (13) and the
RAC are); a PID baseline would be a module of its own.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass

from rtloop.control.base import Controller, ParameterLayout
from rtloop.settings.declare import MAX_GAIN, Section, read_settings, setting

MAX_HOLD = 60.0  # s, the longest sample-and-hold


@dataclass(frozen=True)
class PdSettings:
    """``[controller.pd]``, the keys (``hold`` in seconds; the params hold it in ticks)."""

    kp: float = setting(MISSING, "V/rad", gt=0.0, le=MAX_GAIN)
    kd: float = setting(0.0, "V s/rad, on the measured velocity", ge=0.0, le=MAX_GAIN)
    hold: float = setting(0.0, "s the voltage is held, a multiple of run.period; "
                               "0: none", ge=0.0, le=MAX_HOLD)


@dataclass(frozen=True)
class PdParams:
    kp: float  # V/rad
    kd: float  # V/(rad/s)
    hold_ticks: int  # compute the voltage every hold_ticks ticks


def parse(s: Section, period: float) -> PdParams:
    t = s.section("pd", required=True)
    keys = read_settings(PdSettings, t)
    ticks = max(1, round(keys.hold / period))
    if keys.hold and abs(ticks * period - keys.hold) > 1e-9 * keys.hold:
        raise t.error("hold", f"must be a multiple of run.period = {period:g} s "
                              f"(got {keys.hold:g} s)")
    t.finish()
    return PdParams(keys.kp, keys.kd, ticks)


class PdRegulator(Controller):
    """``V = kp (nu_d - q) - kd q'``, recomputed every ``hold_ticks`` ticks and held."""

    kind = "pd"
    keys = PdSettings
    parse = staticmethod(parse)
    signal_names = ("hold_phase",)

    def __init__(self, params: PdParams, period: float) -> None:
        self.phase = 0
        super().__init__(params, period)

    @classmethod
    def layout(cls, params: PdParams) -> ParameterLayout:
        return ParameterLayout(("kp", 1), ("kd", 1), ("hold_ticks", 1))

    @classmethod
    def encode(cls, params: PdParams, period: float) -> list[float]:
        return [params.kp, params.kd, float(params.hold_ticks)]

    @classmethod
    def decode(cls, fields: dict[str, list[float]]) -> PdParams:
        return PdParams(fields["kp"][0], fields["kd"][0], int(fields["hold_ticks"][0]))

    def _load(self, fields: dict[str, list[float]]) -> None:
        hold_ticks = fields["hold_ticks"][0]
        most = max(1, round(MAX_HOLD / self.period))
        if hold_ticks != int(hold_ticks) or not 1 <= hold_ticks <= most:
            raise ValueError(f"pd: hold_ticks must be an integer from 1 to {most} "
                             f"(got {hold_ticks!r})")
        self.kp, self.kd, self.hold_ticks = fields["kp"][0], fields["kd"][0], int(hold_ticks)
        if self.phase >= self.hold_ticks:  # a shorter hold: compute next tick
            self.phase = 0

    def reset(self) -> None:
        self.desired = 0.0
        self.voltage = 0.0
        self.phase = 0  # ticks since the voltage was last computed

    def step(self, reference: float, position: float, velocity: float) -> float:
        self.desired = reference
        if self.phase == 0:
            self.voltage = self.kp * (reference - position) - self.kd * velocity
        self.phase = (self.phase + 1) % self.hold_ticks
        return self.voltage

    def signals(self) -> tuple[float, ...]:
        return (float(self.phase),)
