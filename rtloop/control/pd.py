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

from dataclasses import dataclass

from rtloop.settings import MAX_GAIN, Section


@dataclass(frozen=True)
class PdParams:
    kp: float  # V/rad
    kd: float  # V/(rad/s)
    hold_ticks: int  # compute the voltage every hold_ticks ticks


def parse(s: Section, period: float) -> PdParams:
    t = s.section("pd", required=True)
    kp = t.number("kp", gt=0.0, le=MAX_GAIN)
    kd = t.number("kd", 0.0, ge=0.0, le=MAX_GAIN)
    hold = t.number("hold", 0.0, ge=0.0, le=60.0)
    ticks = max(1, round(hold / period))
    if hold and abs(ticks * period - hold) > 1e-9 * hold:
        raise t.error("hold", f"must be a multiple of run.period = {period:g} s (got {hold:g} s)")
    t.finish()
    return PdParams(kp, kd, ticks)


class PdRegulator:
    """``V = kp (nu_d - q) - kd q'``, recomputed every ``hold_ticks`` ticks and held."""

    kind = "pd"
    signal_names = ("hold_phase",)

    def __init__(self, params: PdParams, period: float) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.desired = 0.0
        self.voltage = 0.0
        self.phase = 0  # ticks since the voltage was last computed

    def step(self, reference: float, position: float, velocity: float) -> float:
        p = self.params
        self.desired = reference
        if self.phase == 0:
            self.voltage = p.kp * (reference - position) - p.kd * velocity
        self.phase = (self.phase + 1) % p.hold_ticks
        return self.voltage

    def signals(self) -> tuple[float, ...]:
        return (float(self.phase),)
