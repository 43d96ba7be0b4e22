"""A signal of one's own: a square wave."""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass
from typing import ClassVar

import rtloop


@dataclass(frozen=True)
class Square(rtloop.Signal):
    """``offset + amplitude`` for the first half of each ``period``, ``offset - amplitude``
    for the second."""

    amplitude: float = rtloop.setting(MISSING, "the half height")
    period: float = rtloop.setting(1.0, "s", gt=0.0)
    offset: float = rtloop.setting(0.0, "the mean")
    kind: ClassVar[str] = "square"

    def value(self, t):
        phase = (t / self.period) % 1.0
        return self.offset + (self.amplitude if phase < 0.5 else -self.amplitude)

    def bounds(self, horizon=math.inf):
        a = abs(self.amplitude)
        return self.offset - a, self.offset + a

    def jumps(self):
        return ()

    def encode(self):
        return [self.amplitude, self.period, self.offset]

    @classmethod
    def decode(cls, numbers):
        if len(numbers) != 3 or not numbers[1] > 0.0:
            raise ValueError("a square signal has 3 numbers, its period > 0")
        return cls(*numbers)
