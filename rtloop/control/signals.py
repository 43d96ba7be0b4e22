"""Reference trajectories and disturbance schedules: functions of time, chosen by ``kind``.

Each signal is a small object with ``value(t) -> float`` (plain floats: it runs every tick).
The same kinds serve as a joint's ``reference`` (the paper's nu_d) and its ``disturbance`` (a
voltage added to the controller's output before the saturation, as (65) is).

Kinds: ``hold`` (a constant), ``step``, ``steps`` (a sum of steps: (65) is
``times = [4, 10, 16], values = [20, -10, 5]``), ``ramp``, ``sine``, ``cycloid`` (66), ``table``
(piecewise linear or held, from inline points or a two-column CSV file).

Every signal knows its range over a run, :meth:`Signal.bounds` (``t`` from 0 to a horizon), so
that a reference beyond a joint's position limit is refused at load (the envelope,
:mod:`rtloop.core.envelope`, also clips it in the tick), and its numeric form, plain numbers
(:meth:`Signal.encode`, :meth:`Signal.decode`), in which a run-time change reaches the loop.
The kinds are resolved by the signals' registry, :data:`rtloop.settings.registry.SIGNALS`:
the built-ins below, installed plugins (entry-point group ``rtloop.signals``) and import
paths ``package.module:Class``. A ``table`` file is read through the
config's :class:`rtloop.settings.declare.FileAccess`: a regular UTF-8 file under the config's
directory (or one ``run.table_dirs`` allows), at most 16 MB and :data:`MAX_TABLE_POINTS` rows; a
run-time change (the control channel) reads no file at all: its tables come by value (``points``).
Errors name the row, never echo its contents.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, field
from typing import Any, ClassVar

from rtloop.settings.declare import Section, read_setting, read_settings, setting
from rtloop.settings.registry import SIGNALS


class Signal:
    """A scalar function of time (seconds since the start of the run).

    A signal kind of one's own (an installed plugin in the entry-point group
    ``rtloop.signals``, or ``kind = "package.module:Class"``) is a subclass that provides:

    - ``kind``: its name;
    - its keys, beside ``kind`` in the signal's table: declared with
      :func:`rtloop.settings.declare.setting` on ``keys`` (a frozen dataclass), or on the
      class itself when it is a frozen dataclass of them (then the default ``parse`` reads
      them: ``Step`` is one);
    - ``parse(s) -> Signal`` (a classmethod): ``s`` is the signal's table;
    - ``value(t)`` (plain floats: it runs every tick), ``bounds(horizon)`` (never narrower
      than the values it takes), ``jumps()`` if it has any;
    - ``encode() -> list[float]`` and ``decode(numbers) -> Signal`` (a classmethod; raises
      ValueError for numbers that do not fit): its numeric form, in which a run-time change
      of its keys reaches the loop (a change keeps a plugin's kind: it never loads code).
      Two signals of equal keys compare equal (a dataclass does).

    ``rtloop.testing.check_signal`` runs the contract the built-ins pass on a kind. A parser
    that raises is a config error naming the key (exit 2); a ``value`` that raises, or is not
    finite, ends the run in a safe stop with exit 6.
    """

    kind: ClassVar[str] = ""
    keys: ClassVar[type | None] = None
    tables: ClassVar[Mapping[str, type]] = {}
    required: ClassVar[tuple[str, ...]] = ("value", "bounds", "encode", "decode")

    @classmethod
    def parse(cls, s: Section) -> Any:
        """The signal of its table ``s``: the keys the class declares, read from it."""
        return read_settings(cls, s)

    def value(self, t: float) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def encode(self) -> list[float]:  # pragma: no cover - interface
        """The numbers that make this signal again through :meth:`decode`."""
        raise NotImplementedError

    @classmethod
    def decode(cls, numbers: Sequence[float]) -> Signal:  # pragma: no cover - interface
        """The signal of :meth:`encode`'s numbers; ValueError if they do not fit."""
        raise NotImplementedError

    def jumps(self) -> tuple[float, ...]:
        """Times at which the signal jumps (for settling times); none for smooth signals."""
        return ()

    def bounds(self, horizon: float = math.inf) -> tuple[float, float]:
        """The least and greatest value for ``0 <= t <= horizon`` (or wider: never narrower)."""
        raise NotImplementedError  # pragma: no cover - interface


@dataclass(frozen=True)
class HoldSettings:
    """The keys of a ``hold`` (the signal, :class:`Hold`, names it ``level``)."""

    value: float = setting(0.0, "the constant value")


@dataclass(frozen=True)
class Hold(Signal):
    """A constant ``level``, the key ``value`` of :class:`HoldSettings`."""

    level: float
    kind: ClassVar[str] = "hold"
    keys: ClassVar[type | None] = HoldSettings

    @classmethod
    def parse(cls, s: Section) -> Hold:
        return cls(read_setting(HoldSettings, s, "value"))

    def value(self, t: float) -> float:
        return self.level

    def bounds(self, horizon: float = math.inf) -> tuple[float, float]:
        return self.level, self.level

    def encode(self) -> list[float]:
        return [self.level]

    @classmethod
    def decode(cls, numbers: Sequence[float]) -> Hold:
        return cls(*_fixed(numbers, 1, "hold"))


@dataclass(frozen=True)
class Step(Signal):
    """``initial`` before ``time``, ``final`` from ``time`` on (u(t - time) of (65))."""

    time: float = setting(0.0, "s, when it jumps")
    initial: float = setting(0.0, "the value before time")
    final: float = setting(1.0, "the value from time on")
    kind: ClassVar[str] = "step"

    def value(self, t: float) -> float:
        return self.final if t >= self.time else self.initial

    def encode(self) -> list[float]:
        return [self.time, self.initial, self.final]

    @classmethod
    def decode(cls, numbers: Sequence[float]) -> Step:
        return cls(*_fixed(numbers, 3, "step"))

    def jumps(self) -> tuple[float, ...]:
        return (self.time,) if self.final != self.initial else ()

    def bounds(self, horizon: float = math.inf) -> tuple[float, float]:
        return min(self.initial, self.final), max(self.initial, self.final)


@dataclass(frozen=True)
class Steps(Signal):
    """``initial + sum_i values[i] u(t - times[i])``, e.g. the disturbance (65)."""

    times: tuple[float, ...] = setting(MISSING, "s, when each step comes (at most 1000)",
                                       min_length=1)
    values: tuple[float, ...] = setting(MISSING, "the height of each step, as many as times")
    initial: float = setting(0.0, "the value before the first step")
    _edges: list[float] = field(init=False, repr=False, compare=False, default_factory=list)
    _levels: list[float | None] = field(init=False, repr=False, compare=False,
                                        default_factory=list)
    kind: ClassVar[str] = "steps"

    @classmethod
    def parse(cls, s: Section) -> Steps:
        return _parse_steps(s)

    def encode(self) -> list[float]:
        return [float(len(self.times)), self.initial, *self.times, *self.values]

    @classmethod
    def decode(cls, numbers: Sequence[float]) -> Steps:
        times, values, initial = _points(numbers, "steps")
        return cls(times, values, initial)

    def __post_init__(self) -> None:
        # The value is constant between successive step times: each stretch's is summed the
        # first time a tick falls in it (by _sum, in the list's order: the same float a sum at
        # every tick gives), then found by bisection: 0.08 us a tick of (65) instead of 0.26
        # (4 % of a lockstep run of experiment 1), and no tick more than the sum and a bisection.
        edges = sorted(set(self.times))
        object.__setattr__(self, "_edges", edges)
        object.__setattr__(self, "_levels", [None] * (len(edges) + 1))

    def value(self, t: float) -> float:
        if t != t:  # NaN is after no step (and bisects after all of them)
            return self.initial
        stretch = bisect.bisect_right(self._edges, t)
        level = self._levels[stretch]
        if level is None:
            level = self._levels[stretch] = self._sum(t)
        return level

    def _sum(self, t: float) -> float:
        total = self.initial
        for time, jump in zip(self.times, self.values):
            if t >= time:
                total += jump
        return total

    def jumps(self) -> tuple[float, ...]:
        return tuple(t for t, v in zip(self.times, self.values) if v != 0.0)

    def bounds(self, horizon: float = math.inf) -> tuple[float, float]:
        lo = hi = total = self.initial  # every partial sum, in time order
        for _, jump in sorted(zip(self.times, self.values)):
            total += jump
            lo, hi = min(lo, total), max(hi, total)
        return lo, hi


@dataclass(frozen=True)
class Ramp(Signal):
    """``initial`` until ``start``, then rising at ``slope`` per second until ``stop`` (held;
    None: for ever)."""

    slope: float = setting(MISSING, "per second, from start on")
    start: float = setting(0.0, "s, when it starts rising")
    stop: float | None = setting(None, "s, when it stops rising (then held); unset: never")
    initial: float = setting(0.0, "the value until start")
    kind: ClassVar[str] = "ramp"

    def encode(self) -> list[float]:
        stop = math.inf if self.stop is None else self.stop  # None: it rises for ever
        return [self.slope, self.start, stop, self.initial]

    @classmethod
    def decode(cls, numbers: Sequence[float]) -> Ramp:
        slope, start, stop, initial = _fixed(numbers, 4, "ramp", infinite=2)
        return cls(slope, start, None if stop == math.inf else stop, initial)

    def value(self, t: float) -> float:
        t = max(t, self.start)
        if self.stop is not None and t > self.stop:
            t = self.stop
        return self.initial + self.slope * (t - self.start)

    def bounds(self, horizon: float = math.inf) -> tuple[float, float]:
        end = horizon if self.stop is None else min(horizon, self.stop)
        ends = (self.value(0.0), self.value(end)) if self.slope else (self.initial, self.initial)
        return min(ends), max(ends)


@dataclass(frozen=True)
class Sine(Signal):
    """``offset + amplitude sin(2 pi frequency (t - start) + phase)`` from ``start`` on."""

    amplitude: float = setting(MISSING, "the amplitude")
    frequency: float = setting(MISSING, "Hz", gt=0.0)
    phase: float = setting(0.0, "rad, at start")
    offset: float = setting(0.0, "the mean")
    start: float = setting(0.0, "s, when it starts oscillating (the value at phase before)")
    kind: ClassVar[str] = "sine"

    def encode(self) -> list[float]:
        return [self.amplitude, self.frequency, self.phase, self.offset, self.start]

    @classmethod
    def decode(cls, numbers: Sequence[float]) -> Sine:
        v = _fixed(numbers, 5, "sine")
        if not v[1] > 0.0:
            raise ValueError("a sine's frequency must be > 0")
        return cls(*v)

    def value(self, t: float) -> float:
        if t < self.start:
            return self.offset + self.amplitude * math.sin(self.phase)
        return self.offset + self.amplitude * math.sin(
            2.0 * math.pi * self.frequency * (t - self.start) + self.phase)

    def bounds(self, horizon: float = math.inf) -> tuple[float, float]:
        a = abs(self.amplitude)
        return self.offset - a, self.offset + a


@dataclass(frozen=True)
class Cycloid(Signal):
    """The cycloid (66): a rest-to-rest move of ``distance`` in ``duration`` seconds, then hold.

    ``x(t) = initial + distance / (2 pi) (2 pi s / duration - sin(2 pi s / duration))``,
    ``s = t - start``. The paper's (66), ``0.25 (0.2 pi t - sin(0.2 pi t))`` for t <= 10 and
    pi/2 after, is ``distance = pi/2, duration = 10``.
    """

    distance: float = setting(MISSING, "the length of the move")
    duration: float = setting(MISSING, "s, the time of the move", gt=0.0)
    start: float = setting(0.0, "s, when it starts moving")
    initial: float = setting(0.0, "the value before the move")
    kind: ClassVar[str] = "cycloid"

    def encode(self) -> list[float]:
        return [self.distance, self.duration, self.start, self.initial]

    @classmethod
    def decode(cls, numbers: Sequence[float]) -> Cycloid:
        v = _fixed(numbers, 4, "cycloid")
        if not v[1] > 0.0:
            raise ValueError("a cycloid's duration must be > 0")
        return cls(*v)

    def value(self, t: float) -> float:
        s = min(max(t - self.start, 0.0), self.duration)
        w = 2.0 * math.pi / self.duration
        return self.initial + self.distance / (2.0 * math.pi) * (w * s - math.sin(w * s))

    def bounds(self, horizon: float = math.inf) -> tuple[float, float]:
        end = self.initial + self.distance  # monotone from initial to initial + distance
        return min(self.initial, end), max(self.initial, end)


INTERPOLATIONS = ("linear", "hold")


@dataclass(frozen=True)
class TableSettings:
    """The keys of a ``table`` (the signal, :class:`Table`, holds the points as times and
    values): exactly one of ``points`` and ``file``."""

    points: tuple[tuple[float, float], ...] | None = setting(
        None, "[[t, value], ...], t in s strictly increasing; or file")
    file: str | None = setting(None, "a CSV of t, value rows, relative to the config's "
                                     "folder; or points")
    interpolation: str = setting("linear", "between the points (held beyond the ends)",
                                 choices=INTERPOLATIONS)


@dataclass(frozen=True)
class Table(Signal):
    """Piecewise ``linear`` (or ``hold``: zero-order) through (time, value) points; held
    beyond the ends."""

    times: tuple[float, ...]
    values: tuple[float, ...]
    interpolation: str  # one of INTERPOLATIONS, as TableSettings declares it
    kind: ClassVar[str] = "table"
    keys: ClassVar[type | None] = TableSettings

    @classmethod
    def parse(cls, s: Section) -> Table:
        return _parse_table(s)

    def encode(self) -> list[float]:
        return [float(len(self.times)), float(INTERPOLATIONS.index(self.interpolation)),
                *self.times, *self.values]

    @classmethod
    def decode(cls, numbers: Sequence[float]) -> Table:
        times, values, mode = _points(numbers, "table")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("a table's times must be strictly increasing")
        if mode not in (0.0, 1.0):
            raise ValueError(f"interpolation: {mode!r} is not an integer in 0..1")
        return cls(times, values, INTERPOLATIONS[int(mode)])

    def value(self, t: float) -> float:
        i = bisect.bisect_right(self.times, t)
        if i == 0:
            return self.values[0]
        if i == len(self.times) or self.interpolation == "hold":
            return self.values[i - 1]
        t0, t1 = self.times[i - 1], self.times[i]
        v0, v1 = self.values[i - 1], self.values[i]
        return v0 + (v1 - v0) * (t - t0) / (t1 - t0)

    def bounds(self, horizon: float = math.inf) -> tuple[float, float]:
        return min(self.values), max(self.values)  # linear or held: never beyond the points


MAX_TABLE_POINTS = 1_000_000


def _read_csv_points(s: Section, name: str) -> list[list[float]]:
    if s.files is None:
        raise s.error(name, "a table file is read only from a config file; give the table by "
                            "value here: points = [[t, value], ...]")
    text = s.files.read_text(s, name, "CSV table")
    points: list[list[float]] = []
    rows = 0
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        for row in reader:
            if not row or row[0].lstrip().startswith("#"):
                continue
            rows += 1
            try:
                point = [float(row[0]), float(row[1])]
            except (ValueError, IndexError):
                if rows == 1:  # a header row
                    continue
                raise s.error(name, f"row {reader.line_num} is not two numbers") from None
            if not (math.isfinite(point[0]) and math.isfinite(point[1])):
                raise s.error(name, f"row {reader.line_num}: the numbers must be finite")
            points.append(point)
            if len(points) > MAX_TABLE_POINTS:
                raise s.error(name, f"more than {MAX_TABLE_POINTS} points")
    except csv.Error:  # a field beyond csv's size limit, a stray quote
        raise s.error(name, f"row {reader.line_num} is not CSV") from None
    return points


@dataclass(frozen=True)
class _Point:
    """One ``[t, value]`` of a table's ``points``."""

    t: float = setting(MISSING, "s")
    v: float = setting(MISSING, "the value at t")


def _parse_table(s: Section) -> Table:
    if s.has("file") == s.has("points"):
        raise s.error("points", "give exactly one of 'points' or 'file'")
    if s.has("file"):
        read_setting(TableSettings, s, "file")  # a string (the files' rules: FileAccess)
        points = _read_csv_points(s, "file")
    else:
        raw = s.raw("points")
        if not isinstance(raw, list):
            raise s.error("points", "must be an array of [time, value] pairs")
        points = []
        for i, p in enumerate(raw):
            if not (isinstance(p, list) and len(p) == 2):
                raise s.error(f"points[{i}]", "must be a [time, value] pair")
            point = read_settings(_Point, Section({"t": p[0], "v": p[1]}, s.file,
                                                  s.key(f"points[{i}]")))
            points.append([point.t, point.v])
    if not 1 <= len(points) <= MAX_TABLE_POINTS:
        raise s.error("points", f"needs 1 to {MAX_TABLE_POINTS} points (got {len(points)})")
    times = [p[0] for p in points]
    if any(b <= a for a, b in zip(times, times[1:])):
        raise s.error("points", "times must be strictly increasing")
    interpolation = read_setting(TableSettings, s, "interpolation")
    return Table(tuple(times), tuple(p[1] for p in points), interpolation)


MAX_STEPS = 1000  # a steps signal sums every step each tick: bounded (a table holds more)


def _parse_steps(s: Section) -> Steps:
    times = read_setting(Steps, s, "times")
    if len(times) > MAX_STEPS:
        raise s.error("times", f"has {len(times)} steps; at most {MAX_STEPS} (a table with "
                               "interpolation = \"hold\" takes more)")
    return read_settings(Steps, s, adjust={"values": {"length": len(times)}}, times=times)


def _fixed(numbers: Sequence[float], count: int, kind: str,
           infinite: int | None = None) -> list[float]:
    """``count`` finite numbers as plain floats (``infinite``: the index of one that may be
    +-inf); ValueError naming the ``kind`` otherwise."""
    v = [float(x) for x in numbers]
    if len(v) != count:
        raise ValueError(f"a {kind} signal has {count} numbers (got {len(v)})")
    if not all(math.isfinite(x) or (i == infinite and x == x) for i, x in enumerate(v)):
        raise ValueError(f"a {kind} signal's numbers must be finite")
    return v


def _points(numbers: Sequence[float], kind: str,
            ) -> tuple[tuple[float, ...], tuple[float, ...], float]:
    """``[n, extra, *times, *values]`` of a steps or table signal: its n (at least 1) times
    and values, and the extra number; ValueError if the numbers do not fit."""
    v = [float(x) for x in numbers]
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"a {kind} signal's numbers must be finite")
    n = v[0] if v else 0.0
    if len(v) < 4 or n != int(n) or len(v) != 2 + 2 * int(n):
        raise ValueError(f"a {kind} signal of {n:g} points needs 2 + 2 x {n:g} numbers "
                         f"(got {len(v)})")
    count = int(n)
    return tuple(v[2:2 + count]), tuple(v[2 + count:]), v[1]


@dataclass(frozen=True)
class SignalSettings:
    """A signal's table (``[joints.<name>.reference]``, ``[joints.<name>.disturbance]``):
    ``kind``, and that kind's keys beside it (``rtloop settings signal.<kind>``)."""

    kind: str = setting(MISSING, "the signal; its keys beside it", kinds=SIGNALS)


def parse_signal(s: Section) -> Signal:
    """Build a signal from its table (``kind`` and that kind's keys, in the same table)."""
    kind, cls = SIGNALS.resolve(s, SignalSettings)
    signal = SIGNALS.parse(cls, s)
    if not isinstance(signal, Signal):
        raise s.error("kind", f"the {kind} signal's parse returned {type(signal).__name__}, "
                              "not a Signal")
    s.finish()
    return signal
