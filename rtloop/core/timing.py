"""Timing statistics of a run, in constant memory: how late each tick woke, how long each phase
took, how many ticks overran or were missed, and the period actually achieved.

- :class:`LogHistogram`: integer nanoseconds in log-scale bins (HDR-histogram style: 32 bins per
  octave, so a bin is at most 1/32 = 3.1 % of its value wide; exact below 64 ns), from 0 to about
  19.5 hours; percentiles (the upper edge of the bin holding the rank, never above the maximum),
  exact count, mean, min and max. Recording is a few integer operations on plain ints;
  :meth:`LogHistogram.record_many` enters a batch sorted, a bin at a time, for the same figures.
- :class:`Welford`: running mean and standard deviation (Welford's update), for the period.
- :class:`TimingStats`: one run's figures. The clock records wake-ups (``woke``) and overruns;
  the loop records the compute time of each phase of the tick (``phases``), at once or (the
  lockstep clock's ``batch``) a batch of ticks at a time. ``summary()`` is the nested map that
  goes into the JSON summary and the run log's closing record; ``live()`` is a flat map of plain
  numbers for telemetry, to call a few times a second.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from itertools import accumulate
from operator import add
from typing import Any

SUB_BITS = 5  # 2**5 = 32 bins per octave
_SUB = 1 << SUB_BITS
_LINEAR = 2 * _SUB  # values below this have a bin of their own
_MAX_SHIFT = 40  # regular bins up to 2**46 ns (19.5 h); the last bin takes everything above
NBINS = (_MAX_SHIFT + 2) * _SUB
_EMPTY_MIN = 1 << 63  # above every value (the last bin takes all beyond 2**46 ns)

PERCENTILES = (("p50", 0.5), ("p99", 0.99), ("p999", 0.999), ("p9999", 0.9999))
PHASES = ("read", "control", "write", "publish")
# Ticks whose phases a batched TimingStats holds at most (the lockstep clock's): 4 ints a tick,
# ~300 kB at most; entering a full batch takes ~1.5 ms, once every 10 s of simulated time at 5 ms.
BATCH_TICKS = 2048


def bin_index(value: int) -> int:
    """The bin of a value in ns (negative values count as 0)."""
    if value < _LINEAR:
        return value if value > 0 else 0
    shift = value.bit_length() - SUB_BITS - 1
    index = (shift << SUB_BITS) + (value >> shift)
    return index if index < NBINS else NBINS - 1


def bin_range(index: int) -> tuple[int, int]:
    """The values ``[low, high)`` (ns) of bin ``index`` (the last bin also takes all above)."""
    if index < _LINEAR:
        return index, index + 1
    shift = (index >> SUB_BITS) - 1
    mantissa = index - (shift << SUB_BITS)
    return mantissa << shift, (mantissa + 1) << shift


class LogHistogram:
    """Integer-ns values in log-scale bins; constant memory (NBINS counters)."""

    def __init__(self) -> None:
        self.counts = [0] * NBINS
        self.count = 0
        self.total = 0
        self.max = 0
        self._min = _EMPTY_MIN

    @property
    def min(self) -> int:
        """The least value recorded (0 for an empty histogram)."""
        return self._min if self.count else 0

    def record(self, value: int) -> None:
        # bin_index(value), inlined (six of these a tick); the occupied bins are those of
        # min to max, so nothing more is tracked here
        if value < _LINEAR:
            if value < 0:
                value = 0
            index = value
        else:
            shift = value.bit_length() - SUB_BITS - 1
            index = (shift << SUB_BITS) + (value >> shift)
            if index >= NBINS:
                index = NBINS - 1
        self.counts[index] += 1
        self.count += 1
        self.total += value
        if value > self.max:
            self.max = value
        if value < self._min:
            self._min = value

    def record_many(self, values: list[int]) -> None:
        """What :meth:`record` of each of ``values`` gives (``values`` is sorted in place, its
        negative values set to 0 as record() counts them): the count, total, min and max by
        C-level built-ins, the bins one occupied bin at a time, its values found by bisection:
        the work per value is the sort's, in C, and a few operations per bin are Python's."""
        if not values:
            return
        values.sort()
        n = len(values)
        if values[0] < 0:
            negatives = bisect_left(values, 0)
            values[:negatives] = [0] * negatives
        self.count += n
        self.total += sum(values)
        if values[-1] > self.max:
            self.max = values[-1]
        if values[0] < self._min:
            self._min = values[0]
        counts, first = self.counts, 0
        while first < n:
            index = bin_index(values[first])
            end = n if index == NBINS - 1 else bisect_left(values, bin_range(index)[1], first)
            counts[index] += end - first
            first = end

    def mean(self) -> float:
        return self.total / self.count if self.count else 0.0

    def percentiles(self, fractions: tuple[float, ...]) -> list[int]:
        """For each fraction q the smallest bin holding at least ``ceil(q * count)`` values,
        as that bin's largest value (capped at the maximum seen): within one bin of the exact
        percentile. All 0 for an empty histogram."""
        if not self.count:
            return [0 for _ in fractions]
        low = bin_index(self._min)
        cumulative = list(accumulate(self.counts[low:bin_index(self.max) + 1]))
        out = []
        for q in fractions:
            rank = max(1, math.ceil(q * self.count))
            index = low + bisect_left(cumulative, rank)
            top = bin_range(index)[1] - 1 if index < NBINS - 1 else self.max  # last: open
            out.append(max(self._min, min(top, self.max)))
        return out

    def summary_us(self) -> dict[str, float]:
        """p50, p99, p999 (p99.9), p9999 (p99.99: a long run's tail), max, min and mean in
        microseconds."""
        values = self.percentiles(tuple(q for _, q in PERCENTILES))
        out = {name: v / 1e3 for (name, _), v in zip(PERCENTILES, values)}
        out.update(max=self.max / 1e3, min=self.min / 1e3, mean=self.mean() / 1e3)
        return out


class Welford:
    """Running mean and (sample) standard deviation, Welford's update: constant memory, no
    cancellation."""

    def __init__(self) -> None:
        self.count = 0
        self.mean = 0.0
        self._m2 = 0.0

    def add(self, x: float) -> None:
        self.count += 1
        delta = x - self.mean
        self.mean += delta / self.count
        self._m2 += delta * (x - self.mean)

    @property
    def std(self) -> float:
        return math.sqrt(self._m2 / (self.count - 1)) if self.count > 1 else 0.0


class TimingStats:
    """The timing figures of one run (see the module docstring); all times in ns.

    ``batch`` > 0 (the lockstep clock's): the phases of up to that many ticks wait in a list
    and enter their histograms together (:meth:`LogHistogram.record_many`), whenever the list
    is full or a figure is read: the same figures as a record per phase per tick, for about
    1 us a tick less (5 % of a lockstep run of experiment 1). 0 (the realtime clock's): each
    tick's phases are recorded as it ends, so that no tick pays for a batch.
    """

    def __init__(self, period_ns: int, batch: int = 0) -> None:
        self.period_ns = period_ns
        self._lateness = LogHistogram()
        self._phase = {name: LogHistogram() for name in PHASES}
        self._phases = tuple(self._phase[name] for name in PHASES)
        self._tick = LogHistogram()  # read + control + write + publish
        # The phases not yet entered, four a tick (read, control, write, publish), up to
        # ``batch`` ticks; None: recorded at once.
        self._pending: list[int] | None = [] if batch > 0 else None
        self._pending_limit = 4 * batch
        self._period = Welford()  # between successive wake-ups of executed ticks
        # Wake-ups exactly on their deadline one period after the previous (every one of the
        # lockstep clock's virtual time), not yet entered into lateness and period: they are,
        # all at once, when either is read. The same figures as one record a tick, for less.
        self._on_grid = 0
        self.ticks = 0
        self.overruns = 0
        self.missed = 0
        self.first_overrun_tick = -1
        self.last_overrun_tick = -1
        self._last_wake = -1
        # The last tick's figures (ns), for the run's companion: the loop sends them along
        # with the tick's row (rtloop.runner.session.RingRecorder).
        self.last_lateness = 0
        self.last_read = self.last_control = self.last_write = self.last_publish = 0
        # Set by the clock: what the real-time set-up got (shown in the summary).
        self.setup: dict[str, Any] = {}
        self.policy = ""
        # Set by the realtime clock with [run.realtime] stall_us: a rtloop.core.clock.StallProbe.
        self.stalls: Any = None

    @property
    def lateness(self) -> LogHistogram:
        """How late each tick woke (ns)."""
        if self._on_grid:
            self._settle()
        return self._lateness

    @property
    def period(self) -> Welford:
        """The time between successive wake-ups of executed ticks (ns)."""
        if self._on_grid:
            self._settle()
        return self._period

    @property
    def phase(self) -> dict[str, LogHistogram]:
        """The compute time of each phase of the tick (ns), by name (:data:`PHASES`)."""
        if self._pending:
            self._enter_phases()
        return self._phase

    @property
    def tick(self) -> LogHistogram:
        """The compute time of the whole tick, read + control + write + publish (ns)."""
        if self._pending:
            self._enter_phases()
        return self._tick

    def woke(self, wake_ns: int, lateness_ns: int) -> None:
        """A tick started at ``wake_ns`` (the clock's time), ``lateness_ns`` after its deadline;
        the period is the time since the previous tick started."""
        self.last_lateness = lateness_ns
        self.ticks += 1
        if lateness_ns == 0 and wake_ns - self._last_wake == self.period_ns \
                and self._last_wake >= 0:
            self._on_grid += 1  # on its deadline, one period on: entered when read
            self._last_wake = wake_ns
            return
        if self._on_grid:
            self._settle()
        self._lateness.record(lateness_ns)
        if self._last_wake >= 0:
            self._period.add(wake_ns - self._last_wake)
        self._last_wake = wake_ns

    def _settle(self) -> None:
        """Enter the pending on-grid wake-ups: n times lateness 0 and the period, as n calls of
        record(0) and add(period_ns) would (in one go where that is exact: n equal values into
        an empty or already constant Welford leave mean and m2 as they are)."""
        n, self._on_grid = self._on_grid, 0
        lateness, period = self._lateness, self._period
        lateness.counts[0] += n
        lateness.count += n
        lateness._min = 0
        if period.count == 0:
            period.add(self.period_ns)
            n -= 1
        if period.mean == self.period_ns and period._m2 == 0.0:
            period.count += n
        else:
            for _ in range(n):
                period.add(self.period_ns)

    def phases(self, read_ns: int, control_ns: int, write_ns: int, publish_ns: int) -> None:
        """The compute time of each phase of one tick."""
        self.last_read, self.last_control = read_ns, control_ns
        self.last_write, self.last_publish = write_ns, publish_ns
        pending = self._pending
        if pending is not None:  # entered with the batch
            pending += (read_ns, control_ns, write_ns, publish_ns)
            if len(pending) >= self._pending_limit:
                self._enter_phases()
            return
        read, control, write, publish = self._phases
        read.record(read_ns)
        control.record(control_ns)
        write.record(write_ns)
        publish.record(publish_ns)
        self._tick.record(read_ns + control_ns + write_ns + publish_ns)

    def settle(self) -> None:
        """Enter everything held back (on-grid wake-ups, batched phases), as reading a figure
        would: the lockstep clock's stop() does, so that a run's wall time counts it."""
        if self._on_grid:
            self._settle()
        self._enter_phases()

    def _enter_phases(self) -> None:
        """Enter the pending ticks' phases, as one :meth:`phases` record each would have."""
        pending = self._pending
        if not pending:  # nothing held back (or not batched)
            return
        self._pending = []
        columns = [pending[i::4] for i in range(4)]  # read, control, write, publish
        read, control, write, publish = columns
        self._tick.record_many(list(map(add, map(add, read, control), map(add, write, publish))))
        for histogram, values in zip(self._phases, columns):
            histogram.record_many(values)

    def overran(self, tick: int, missed: int) -> None:
        """Tick ``tick`` ended after the next one was due; ``missed`` grid points are skipped."""
        self.overruns += 1
        self.missed += missed
        if self.first_overrun_tick < 0:
            self.first_overrun_tick = tick
        self.last_overrun_tick = tick

    def summary(self) -> dict[str, Any]:
        """Everything, nested, in microseconds: for the JSON summary and the run log."""
        out: dict[str, Any] = {
            "ticks": self.ticks, "overruns": self.overruns, "missed": self.missed,
            "overrun_policy": self.policy,
            "first_overrun_tick": self.first_overrun_tick,
            "last_overrun_tick": self.last_overrun_tick,
            "period_us": self.period_ns / 1e3,
            "period_mean_us": self.period.mean / 1e3, "period_std_us": self.period.std / 1e3,
            "lateness_us": self.lateness.summary_us(),
            "tick_us": self.tick.summary_us(),
        }
        for name, histogram in self.phase.items():
            out[f"{name}_us"] = histogram.summary_us()
        out["realtime"] = dict(self.setup)
        if self.stalls is not None:
            out["stalls"] = self.stalls.summary(self.setup.get("cpu", -1))
        return out

    def live(self) -> dict[str, float]:
        """A flat map of plain numbers for telemetry. It walks six histograms (25-60 us, more
        for wide distributions): call it a few times a second, not every tick."""
        late_p50, late_p99, late_p999 = self.lateness.percentiles((0.5, 0.99, 0.999))
        tick_p50, tick_p99 = self.tick.percentiles((0.5, 0.99))
        live = {
            "ticks": self.ticks, "overruns": self.overruns, "missed": self.missed,
            "lateness_p50_us": late_p50 / 1e3, "lateness_p99_us": late_p99 / 1e3,
            "lateness_p999_us": late_p999 / 1e3, "lateness_max_us": self.lateness.max / 1e3,
            "tick_p50_us": tick_p50 / 1e3, "tick_p99_us": tick_p99 / 1e3,
            "tick_max_us": self.tick.max / 1e3,
            "period_mean_us": self.period.mean / 1e3, "period_std_us": self.period.std / 1e3,
        }
        for name, histogram in self.phase.items():
            live[f"{name}_p99_us"] = histogram.percentiles((0.99,))[0] / 1e3
        return live


def format_summary(timing: dict[str, Any], clock: str) -> list[str]:
    """A few lines for the end of a run (the ``timing`` map of a summary)."""

    def four(h: dict[str, float]) -> str:
        return (f"p50 {h['p50']:.1f} / p99 {h['p99']:.1f} / p99.9 {h['p999']:.1f} / "
                f"max {h['max']:.1f} us")

    lines = []
    phases = ", ".join(f"{name} {timing[f'{name}_us']['p99']:.1f}" for name in PHASES)
    lines.append(f"tick compute {four(timing['tick_us'])} (p99: {phases} us)")
    if clock != "lockstep":
        lines.append(f"wake-up lateness {four(timing['lateness_us'])}; "
                     f"period {timing['period_mean_us']:.2f} +- {timing['period_std_us']:.2f} us")
        lines.append(f"{timing['overruns']} overruns, {timing['missed']} missed ticks "
                     f"(policy {timing['overrun_policy']})")
        setup = timing.get("realtime") or {}
        if setup:
            granted = ", ".join(setup.get("granted", [])) or "nothing"
            refused = ", ".join(setup.get("refused", {})) or "nothing"
            lines.append(f"real-time set-up: {granted}; refused: {refused}")
    return lines
