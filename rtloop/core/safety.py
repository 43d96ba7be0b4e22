"""Safety pieces of the envelope (:mod:`rtloop.core.envelope`): the latch, and a plausibility check
of position against velocity.

:class:`SafetyLatch` is LinuxCNC's estop_latch: it boots tripped, so no voltage leaves the loop
before an explicit :meth:`~SafetyLatch.reset` (the operator starting a run); any fault trips it
and it stays tripped, whatever happens next, until reset again.

:class:`Plausibility` cross-checks the two sensors of a joint. The potentiometer gives q, the
tacho gives q'; over a window of N ticks the change of q must match the integral of q' (the
trapezoid rule) to within ``tolerance`` rad. A frozen potentiometer (a stuck wiper, a dead A/D
channel) while the joint moves, a tacho that died, or noise far beyond the sensors' own, all
break that balance; ideal sensors, quantisation and the 10 Hz filter's lag do not (with the
default window of 20 ticks = 100 ms and 0.05 rad: the filter lags ~16 ms, i.e. 0.016 rad at
1 rad/s). Constant memory: a ring buffer of N samples.
"""

from __future__ import annotations


class SafetyLatch:
    """Tripped at boot and on any fault; only :meth:`reset` clears it."""

    def __init__(self) -> None:
        self.tripped = True
        self.reason: str | None = "not reset since start"

    def reset(self) -> None:
        self.tripped, self.reason = False, None

    def trip(self, reason: str) -> None:
        """Latch ``reason``; the first reason is kept until reset."""
        if not self.tripped:
            self.tripped, self.reason = True, reason


class Plausibility:
    """Does q move as the integral of q' says? ``update`` returns the mismatch (rad) once the
    window is full, else 0."""

    def __init__(self, period: float, window: int = 20) -> None:
        if window < 2:
            raise ValueError("the plausibility window needs at least 2 ticks")
        self.period, self.window = period, window
        self.reset()

    def reset(self) -> None:
        self._positions = [0.0] * self.window
        self._travel = [0.0] * self.window  # cumulative integral of q' at each tick
        self._count = 0
        self._integral = 0.0
        self._last_velocity = 0.0

    def update(self, position: float, velocity: float, dt: float = 0.0) -> float:
        """``dt``: the hardware's time since the previous sample (a stalled loop sees a longer
        one, and the position moved for all of it); 0 or less: one period."""
        count, integral = self._count, self._integral  # locals: every joint, every tick
        if count:
            integral += 0.5 * (dt if dt > 0.0 else self.period) * (velocity + self._last_velocity)
            self._integral = integral
        self._last_velocity = velocity
        i = count % self.window
        positions, travel = self._positions, self._travel
        oldest_position, oldest_travel = positions[i], travel[i]
        positions[i], travel[i] = position, integral
        self._count = count = count + 1
        if count <= self.window:
            return 0.0
        return abs((position - oldest_position) - (integral - oldest_travel))
