"""How time passes between ticks: the ``lockstep`` and ``realtime`` clocks (the periodic
executive). The whole timing policy lives here.

The loop drives a clock as ``start()``, then for each tick ``wait(k)`` (returns when tick k is
due, with its lateness in ns), the tick itself, ``next_tick(k)`` (the overrun policy: which tick
comes next), and ``stop()`` at the end. Each clock keeps the run's :class:`TimingStats`
(``clock.timing``): the clock records wake-ups and overruns, the loop the compute time of each
phase.

- ``lockstep``: virtual time. Tick k is due at once; the driver's ``write`` advances the
  (emulated) hardware by one period, so a run is as fast as the backend allows and bit-for-bit
  reproducible. Nothing can overrun.
- ``realtime``: an integer-nanosecond deadline grid ``t0 + k * period`` on CLOCK_MONOTONIC, so
  it cannot drift. It sleeps to ``deadline - busy_wait_us`` and spins the rest, the spin only
  when SCHED_FIFO was granted (under SCHED_OTHER a spinning thread is preempted at the worst
  moment). At start, as ``[run.realtime]`` asks: CPU affinity, SCHED_FIFO, mlockall,
  /dev/cpu_dma_latency held at 0, 1 ns timer slack, ``gc.collect(); gc.freeze();
  gc.disable()``. A step the OS refuses is reported once on stderr and the run goes on;
  ``stop()`` undoes every step that was granted. A tick that ends after the next deadline is an
  overrun, handled by ``[run.overrun] policy``: ``skip`` (the next tick is the next grid point
  still ahead: the phase is kept, the skipped points are counted as missed), ``catch_up`` (the
  late ticks run back to back) or ``trip`` (as skip, and a safe stop with exit code 7 after
  ``consecutive`` overruns in a row or ``total`` in all).

The time source, the sleep and the OS calls are injectable (``now``, ``sleep``, ``system``) so
that tests feed known times and refuse privileges without touching the wall clock.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import time
from collections.abc import Callable
from fractions import Fraction
from typing import Any

from rtloop.errors import ExitCode, FaultError
from rtloop.process import DMA_LATENCY_PATH, hold_dma_latency
from rtloop.run_settings import OverrunSettings, RealtimeSettings
from rtloop.timing import TimingStats

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


class LockstepClock:
    """Virtual time: every tick is due immediately, the next tick is always k + 1."""

    name = "lockstep"

    def __init__(self, period: float) -> None:
        self.period_ns = round(period * 1e9)
        self.timing = TimingStats(self.period_ns)
        self.timing.policy = "none (virtual time)"

    def start(self) -> None:
        pass

    def wait(self, tick: int) -> int:
        """Returns the lateness in ns (always 0)."""
        self.timing.woke(tick * self.period_ns, 0)
        return 0

    def next_tick(self, tick: int) -> int:
        return tick + 1

    def stop(self) -> None:
        pass


class System:
    """The OS calls the realtime clock makes for the calling thread (Linux: pid 0 is the
    calling thread for the scheduler and affinity calls). Each raises OSError when refused;
    tests replace them to refuse without depending on who runs the tests."""

    def __init__(self) -> None:
        self._libc: Any = None

    def libc(self) -> Any:
        if self._libc is None:
            self._libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6",
                                     use_errno=True)
        return self._libc

    def _check(self, result: int) -> None:
        if result != 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))

    def get_scheduler(self) -> tuple[int, int]:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    def set_scheduler(self, policy: int, priority: int) -> None:
        os.sched_setscheduler(0, policy, os.sched_param(priority))

    def get_affinity(self) -> set[int]:
        return os.sched_getaffinity(0)

    def set_affinity(self, cpus: set[int]) -> None:
        os.sched_setaffinity(0, cpus)

    def mlockall(self) -> None:
        self._check(self.libc().mlockall(_MCL_CURRENT | _MCL_FUTURE))

    def munlockall(self) -> None:
        self._check(self.libc().munlockall())

    def get_timer_slack(self) -> int:
        return int(self.libc().prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))

    def set_timer_slack(self, ns: int) -> None:
        self._check(self.libc().prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0))

    def hold_dma_latency(self) -> Any:
        """Hold /dev/cpu_dma_latency at 0 us while the returned file is open."""
        return hold_dma_latency(DMA_LATENCY_PATH)


def _report(message: str) -> None:
    print(f"rtloop: {message}", file=sys.stderr)


class RealtimeClock:
    """Deadlines on an integer-ns grid from ``start()``; see the module docstring."""

    name = "realtime"

    def __init__(self, period: float, settings: RealtimeSettings | None = None,
                 overrun: OverrunSettings | None = None, *,
                 now: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep,
                 system: System | None = None,
                 report: Callable[[str], None] = _report) -> None:
        # The period as an exact rational number of ns (1/60 s stays 50000000/3 ns), so that
        # every deadline is exact integer arithmetic: no drift over any number of ticks.
        period_ns = (Fraction(period) * 10**9).limit_denominator(10**6)
        self._num, self._den = period_ns.numerator, period_ns.denominator
        self.period_ns = round(period_ns)
        self.settings = settings or RealtimeSettings()
        self.overrun = overrun or OverrunSettings()
        self.now, self.sleep = now, sleep
        self.system = system or System()
        self.report = report
        self.timing = TimingStats(self.period_ns)
        self.timing.policy = self.overrun.policy
        self.start_ns = 0
        self.busy_wait_ns = 0
        self.consecutive = 0
        self._undo: list[tuple[str, Callable[[], None]]] = []

    # ------------------------------------------------------------------ the schedule

    def start(self) -> None:
        """Ask the OS for what ``settings`` names, then put tick 0 due now."""
        self._set_up()
        self.consecutive = 0
        self.start_ns = self.now()

    def deadline(self, tick: int) -> int:
        """When tick ``tick`` is due (ns on the time source): ``t0 + floor(tick * period)``."""
        return self.start_ns + tick * self._num // self._den

    def wait(self, tick: int) -> int:
        """Return when tick ``tick`` is due; its lateness (ns) goes into ``timing``."""
        now, deadline = self.now, self.start_ns + tick * self._num // self._den
        t = now()
        wake = deadline - self.busy_wait_ns
        if t < wake:
            self.sleep((wake - t) * 1e-9)
            t = now()
        while t < deadline:  # the last busy_wait_ns (0 without SCHED_FIFO: at most a few ns)
            t = now()
        lateness = t - deadline
        self.timing.woke(t, lateness)
        return lateness

    def next_tick(self, tick: int) -> int:
        """The overrun policy: the tick to run after ``tick``. An overrun is tick ``tick``
        ending after tick ``tick + 1`` was due. Raises FaultError (OVERRUN) when ``trip``
        reaches a limit."""
        following = tick + 1
        t = self.now()
        due = self.start_ns + following * self._num // self._den
        if t <= due:
            self.consecutive = 0
            return following
        self.consecutive += 1
        policy = self.overrun.policy
        if policy == "catch_up":
            self.timing.overran(tick, 0)
            return following
        # The first grid point still ahead: the least j with floor(j * period) > t - t0.
        ahead = -(-(t - self.start_ns + 1) * self._den // self._num)
        self.timing.overran(tick, ahead - following)
        if policy == "trip":
            self._check_trip(tick, t - due)
        return ahead

    def _check_trip(self, tick: int, late_ns: int) -> None:
        limits = self.overrun
        total = self.timing.overruns
        if self.consecutive >= limits.consecutive or 0 < limits.total <= total:
            raise FaultError(
                f"tick {tick} overran: it ended {late_ns / 1e3:.0f} us after tick {tick + 1} "
                f"was due; {self.consecutive} overruns in a row (limit {limits.consecutive}), "
                f"{total} in all (limit {limits.total or 'none'}); run.overrun.policy = 'trip'",
                ExitCode.OVERRUN)

    def stop(self) -> None:
        """Undo every set-up step that was granted, last first."""
        while self._undo:
            name, undo = self._undo.pop()
            try:
                undo()
            except (OSError, ValueError) as exc:
                self.report(f"realtime: could not undo {name}: {exc}")

    # ------------------------------------------------------------------ the set-up

    def _set_up(self) -> None:
        s, system = self.settings, self.system
        granted: list[str] = []
        refused: dict[str, str] = {}

        def attempt(name: str, do: Callable[[], Any], undo: Callable[[Any], None]) -> bool:
            try:
                state = do()
            except (OSError, ValueError) as exc:
                reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
                refused[name] = reason
                self.report(f"realtime: {name} refused ({reason}); the run goes on without it")
                return False
            granted.append(name)
            self._undo.append((name, lambda: undo(state)))
            return True

        if s.cpu >= 0:
            def pin() -> set[int]:
                before = system.get_affinity()
                system.set_affinity({s.cpu})
                return before
            attempt(f"cpu {s.cpu} affinity", pin, system.set_affinity)
        fifo = False
        if s.priority > 0:
            def raise_priority() -> tuple[int, int]:
                before = system.get_scheduler()
                system.set_scheduler(os.SCHED_FIFO, s.priority)
                return before
            fifo = attempt(f"SCHED_FIFO {s.priority}", raise_priority,
                           lambda before: system.set_scheduler(*before))
        # Spinning only pays under SCHED_FIFO: a SCHED_OTHER thread is preempted mid-spin.
        self.busy_wait_ns = round(s.busy_wait_us * 1e3) if fifo else 0
        if s.mlockall:
            attempt("mlockall", system.mlockall, lambda _: system.munlockall())
        if s.cpu_dma_latency:
            attempt("cpu_dma_latency 0", system.hold_dma_latency, lambda f: f.close())

        def slack() -> int:
            before = system.get_timer_slack()
            system.set_timer_slack(1)
            return before
        attempt("timer slack 1 ns", slack, system.set_timer_slack)
        if s.gc_freeze:
            def freeze() -> bool:
                enabled = gc.isenabled()
                gc.collect()
                gc.freeze()
                gc.disable()
                return enabled

            def thaw(enabled: bool) -> None:
                gc.unfreeze()
                if enabled:
                    gc.enable()
            attempt("gc frozen", freeze, thaw)
        self.timing.setup = {"granted": granted, "refused": refused,
                             "busy_wait_us": self.busy_wait_ns / 1e3}


CLOCKS = {"lockstep": LockstepClock, "realtime": RealtimeClock}


def make_clock(name: str, period: float, realtime: RealtimeSettings | None = None,
               overrun: OverrunSettings | None = None, **options: Any,
               ) -> LockstepClock | RealtimeClock:
    """The clock called ``name``; ``realtime``/``overrun`` (and ``options``: ``now``, ``sleep``,
    ``system``, ``report``) apply to the realtime clock only."""
    if name == "lockstep":
        return LockstepClock(period)
    return CLOCKS[name](period, realtime, overrun, **options)
