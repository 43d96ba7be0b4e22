"""Controllers of one's own: a state feedback, and one that fails on purpose."""

from __future__ import annotations

import math
import time
from dataclasses import MISSING, dataclass

import rtloop


@dataclass(frozen=True)
class StateFeedbackKeys:
    """``[joints.NAME.controller.state_feedback]``."""

    k1: float = rtloop.setting(MISSING, "V/rad, on the position error", ge=0.0, le=1e4)
    k2: float = rtloop.setting(MISSING, "V s/rad, on the velocity", ge=0.0, le=1e4)


class StateFeedback(rtloop.Controller):
    """``V = k1 (reference - q) - k2 q'``."""

    kind = "state_feedback"
    keys = StateFeedbackKeys
    signal_names = ("proportional",)

    @classmethod
    def layout(cls, params):
        return rtloop.ParameterLayout(("k1", 1), ("k2", 1))

    @classmethod
    def encode(cls, params, period):
        return [params.k1, params.k2]

    @classmethod
    def decode(cls, fields):
        return cls.keys(k1=fields["k1"][0], k2=fields["k2"][0])

    def _load(self, fields):
        self.k1, self.k2 = fields["k1"][0], fields["k2"][0]

    def reset(self):
        self.error = 0.0

    def step(self, reference, position, velocity):
        self.desired = reference
        self.error = reference - position
        return self.k1 * self.error - self.k2 * velocity

    def signals(self):
        return (self.k1 * self.error,)


FAULTS = ("raise", "nan", "sleep", "exit")


@dataclass(frozen=True)
class FaultyKeys:
    """``[joints.NAME.controller.faulty]``: a state feedback that fails at ``at``."""

    k1: float = rtloop.setting(10.0, "V/rad", ge=0.0)
    k2: float = rtloop.setting(1.0, "V s/rad", ge=0.0)
    fault: str = rtloop.setting("raise", "how it fails", choices=FAULTS)
    at: float = rtloop.setting(0.1, "s, when (each tick from then on)", ge=0.0)
    sleep: float = rtloop.setting(0.02, "s, the step's sleep of fault = sleep", ge=0.0)


class Faulty(StateFeedback):
    """:class:`StateFeedback` until ``at``, then its ``fault``: it raises, returns NaN, sleeps
    ``sleep`` seconds in each step, or calls ``sys.exit``."""

    kind = "faulty"
    keys = FaultyKeys

    @classmethod
    def layout(cls, params):
        return rtloop.ParameterLayout(("k1", 1), ("k2", 1), ("fault", 1), ("at", 1),
                                      ("sleep", 1))

    @classmethod
    def encode(cls, params, period):
        return [params.k1, params.k2, float(FAULTS.index(params.fault)), params.at,
                params.sleep]

    @classmethod
    def decode(cls, fields):
        return cls.keys(k1=fields["k1"][0], k2=fields["k2"][0],
                        fault=FAULTS[int(fields["fault"][0])], at=fields["at"][0],
                        sleep=fields["sleep"][0])

    def _load(self, fields):
        super()._load(fields)
        self.fault, self.at = FAULTS[int(fields["fault"][0])], fields["at"][0]
        self.sleep_for = fields["sleep"][0]

    def reset(self):
        super().reset()
        self.ticks = 0

    def step(self, reference, position, velocity):
        t = self.ticks * self.period
        self.ticks += 1
        if t >= self.at - 1e-12:
            if self.fault == "raise":
                raise RuntimeError("the demo controller failed on purpose")
            if self.fault == "nan":
                return math.nan
            if self.fault == "exit":
                raise SystemExit(3)
            time.sleep(self.sleep_for)
        return super().step(reference, position, velocity)
