"""A filtered numerical derivative, for the error derivatives the RAC needs beyond xi'.

For p = 1 the RAC needs xi'' (delta_2 = xi'' - b1 xi'), and the hardware measures only q and q'.
We differentiate the velocity error xi' through ``s / (tau s + 1)``, a first-order low-pass of
cut-off ``f_c = 1 / (2 pi tau)`` on the ideal derivative, discretised by backward Euler:

    y_k = (tau y_{k-1} + u_k - u_{k-1}) / (tau + T)

It is exact for a ramp in steady state, attenuates tacho noise above f_c, and starts with no kick
(the first sample only primes it). Higher orders (p >= 2) cascade it.
"""

from __future__ import annotations

import math


class FilteredDerivative:
    """Backward-Euler ``s / (tau s + 1)``; ``cutoff_hz`` sets tau = 1 / (2 pi f_c)."""

    def __init__(self, cutoff_hz: float, period: float) -> None:
        self.period = period
        self.set_cutoff(cutoff_hz)
        self.reset()

    def set_cutoff(self, cutoff_hz: float) -> None:
        """A new cut-off, the state kept (a run-time change of the filter)."""
        self.tau = 1.0 / (2.0 * math.pi * cutoff_hz)
        self._gain = 1.0 / (self.tau + self.period)

    def reset(self) -> None:
        self.output = 0.0
        self._previous = 0.0
        self._primed = False

    def update(self, value: float) -> float:
        if not self._primed:
            self._previous, self._primed = value, True
            return self.output
        self.output = (self.tau * self.output + value - self._previous) * self._gain
        self._previous = value
        return self.output
