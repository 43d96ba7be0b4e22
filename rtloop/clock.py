"""How time passes between ticks: the ``lockstep`` and ``realtime`` clocks.

The whole timing policy lives here. ``wait(k)`` returns when tick k is due.

- ``lockstep``: virtual time. Tick k is due at once; the driver's ``write`` advances the
  (emulated) hardware by one period, so a run is as fast as the backend allows and bit-for-bit
  reproducible.
- ``realtime``: an integer-nanosecond deadline grid ``t0 + k * period`` on CLOCK_MONOTONIC, so
  it cannot drift; it sleeps to the deadline. (Minimal: no busy-wait, no SCHED_FIFO yet.)
"""

from __future__ import annotations

import time


class LockstepClock:
    """Virtual time: every tick is due immediately."""

    name = "lockstep"

    def __init__(self, period: float) -> None:
        self.period_ns = round(period * 1e9)

    def start(self) -> None:
        pass

    def wait(self, tick: int) -> int:
        """Returns the lateness in ns (always 0)."""
        return 0

    def stop(self) -> None:
        pass


class RealtimeClock:
    """Deadlines on an integer-ns grid from the first tick; sleeps until each is due."""

    name = "realtime"

    def __init__(self, period: float) -> None:
        self.period_ns = round(period * 1e9)
        self.start_ns = 0

    def start(self) -> None:
        self.start_ns = time.monotonic_ns()

    def deadline(self, tick: int) -> int:
        return self.start_ns + tick * self.period_ns

    def wait(self, tick: int) -> int:
        deadline = self.deadline(tick)
        now = time.monotonic_ns()
        if now < deadline:
            time.sleep((deadline - now) * 1e-9)
            now = time.monotonic_ns()
        return now - deadline

    def stop(self) -> None:
        pass


CLOCKS = {"lockstep": LockstepClock, "realtime": RealtimeClock}


def make_clock(name: str, period: float) -> LockstepClock | RealtimeClock:
    return CLOCKS[name](period)
