"""The plugin author's kit: the contract tests rtloop's own kinds pass, for a kind of one's own.

In one's own test suite (pytest, or anything that reports an AssertionError)::

    from rtloop.testing import check_controller, check_driver, check_plant, check_signal

    def test_my_lqr_keeps_the_contract():
        check_controller(Lqr, {"k1": 20.0, "k2": 2.0})

Each check takes the class and the keys of its table (as a config would give them), resolves
the class as a config naming it does (by its import path ``module:Class``, through the
family's registry: the class must be defined at the top level of an importable module), reads
the table with the kind's own parser, builds the kind, runs it and raises AssertionError
saying what broke: the registry's refusal, a table that does not parse, a value that is not a
finite float, a numeric form that does not round-trip, a reset that does not go back, a load
of bad numbers that is not refused or changes something. What each family requires is in
its base class's docstring (:class:`rtloop.Controller`, :class:`rtloop.Driver`,
:class:`rtloop.Plant`, :class:`rtloop.Signal`); rtloop's own kinds are tested with these
same functions.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

from rtloop.errors import ConfigError
from rtloop.settings.declare import Section, declared_keys
from rtloop.settings.registry import CONTROLLERS, DRIVERS, PLANTS, SIGNALS, KindError, Registry

__all__ = ["check_controller", "check_driver", "check_plant", "check_signal",
           "minimal_config"]

FILE = "rtloop.testing"  # the "file" of the tables a check reads


def _fail(cls: type, problem: str) -> AssertionError:
    return AssertionError(f"{cls.__module__}.{cls.__qualname__}: {problem}")


def _that(ok: bool, cls: type, problem: str) -> None:
    if not ok:
        raise _fail(cls, problem)


def _real(value: Any) -> bool:
    """A finite real number (an int or float, numpy's too; not a bool)."""
    try:
        return not isinstance(value, bool) and math.isfinite(value) and float(value) == value
    except (TypeError, ValueError):
        return False


def _resolve(registry: Registry, cls: type) -> str:
    """``cls``'s import path, resolved by the registry as a config naming it is."""
    path = f"{cls.__module__}:{cls.__qualname__}"
    _that("<locals>" not in cls.__qualname__, cls, "define it at the top level of a module: a "
                                                   "config names a kind as 'module:Class'")
    try:
        loaded = registry.load(path)
    except KindError as exc:
        raise _fail(cls, f"the {registry.family} registry refuses it: {exc}") from None
    _that(loaded is cls, cls, f"{path} imports another class: define it at the top level of "
                              "an importable module")
    return path


def _parse(cls: type, read: Any) -> Any:
    try:
        return read()
    except ConfigError as exc:
        raise _fail(cls, f"the table does not parse: {exc}") from None


# ---------------------------------------------------------------------------- controllers


def _inputs(n: int, start: int = 0) -> list[tuple[float, float, float]]:
    """A deterministic (reference, position, velocity) sequence that moves every state."""
    return [(0.5 + 0.3 * math.sin(0.05 * k), 0.2 * math.sin(0.03 * k), 0.3 * math.cos(0.04 * k))
            for k in range(start, start + n)]


def _drive(cls: type[Any], controller: Any, n: int, start: int = 0) -> list[tuple[float, ...]]:
    out = []
    for reference, q, qd in _inputs(n, start):
        v = controller.step(reference, q, qd)
        _that(_real(v), cls, f"step returned {v!r}, not a finite number")
        controller.clamp_feedback(max(0.0, abs(v) - 12.0) * (1.0 if v > 0 else -1.0))
        signals = tuple(controller.signals())
        _that(len(signals) == len(controller.signal_names), cls,
              f"signals() gave {len(signals)} values for {len(controller.signal_names)} "
              "signal_names")
        row = (v, controller.desired, *signals)
        _that(all(_real(x) for x in row), cls, f"a tick gave {row!r}: desired and every "
                                               "signal must be finite numbers")
        out.append(row)
    return out


def check_controller(cls: type[Any], table: Mapping[str, Any] | None = None, *,
                     shared: Mapping[str, Any] | None = None, period: float = 0.005) -> None:
    """The contract of a controller kind (:class:`rtloop.Controller`): ``table`` is its own
    table ``[joints.NAME.controller.<kind>]``, ``shared`` the controller table's own keys
    (``K``, ``K0``) if it reads them."""
    from rtloop.control import parse_controller

    path = _resolve(CONTROLLERS, cls)
    section = Section({"kind": path, **(shared or {}), cls.kind: dict(table or {})}, FILE,
                      "joints.joint1.controller")
    _, params = _parse(cls, lambda: parse_controller(section, period))
    layout = cls.layout(params)
    numbers = list(cls.encode(params, period))
    _that(len(numbers) == layout.size and all(_real(x) for x in numbers), cls,
          f"encode gave {numbers!r:.200}: {layout.size} finite numbers for its layout")
    _that(cls.structure_change(params, params) is None, cls,
          "structure_change of the same params is not None")
    c = cls(params, period)
    _that(c.parameter_count == len(c.parameters()) == layout.size, cls,
          "parameters() is not the layout's size")
    _that(c.parameters() == tuple(float(x) for x in numbers), cls,
          "parameters() after construction is not encode()'s numbers")
    _that(c.params == params, cls, f"the numeric form decodes to {c.params!r:.200}, not the "
                                   f"params {params!r:.200}")
    first = _drive(cls, c, 200)
    fresh = cls(params, period)
    _that(_drive(cls, fresh, 200) == first, cls, "two controllers of the same params give "
                                                  "different outputs (not deterministic?)")
    c.reset()
    _that(_drive(cls, c, 200) == first, cls, "after reset() it does not start again as a "
                                              "fresh one")
    twin = copy.deepcopy(c)
    c.load_parameters(c.parameters())
    _that(_drive(cls, c, 100, 200) == _drive(cls, twin, 100, 200), cls,
          "loading the numbers in use mid-run changes its output (not bumpless)")
    values = list(c.parameters())
    bad: list[tuple[str, list[float]]] = [
        ("one number short", values[:-1]), ("one number more", values + [1.0]),
        ("a NaN", [math.nan] + values[1:]), ("an inf", values[:-1] + [math.inf])]
    declared = declared_keys(cls.keys) if cls.keys is not None else {}
    offset = 0
    for name, n in layout.fields:
        bounds = declared[name].metadata["bounds"] if name in declared else {}
        for key, bound in bounds.items():  # just beyond each declared bound
            beyond = {"gt": bound, "ge": bound - 1.0, "lt": bound, "le": 2.0 * bound + 1.0}[key]
            bad.append((f"{name} beyond its bound ({key} {bound:g})",
                        values[:offset] + [beyond] + values[offset + 1:]))
        offset += n
    twin = copy.deepcopy(c)
    for what, numbers in bad:
        try:
            c.load_parameters(numbers)
        except ValueError:
            pass
        else:
            raise _fail(cls, f"load_parameters took {what}: it must raise ValueError")
        _that(c.parameters() == twin.parameters(), cls,
              f"a refused load ({what}) changed the parameters")
    _that(_drive(cls, c, 50, 300) == _drive(cls, twin, 50, 300), cls,
          "a refused load changed its output")


# ---------------------------------------------------------------------------- drivers


def minimal_config(**tables: Any) -> dict[str, Any]:
    """A small valid config (one joint ``joint1``, the identified plant, lockstep, 1 s), with
    ``tables`` laid over its top-level tables (``driver={...}``, ``plant={...}``)."""
    data: dict[str, Any] = {
        "run": {"duration": 1.0, "period": 0.005, "clock": "lockstep", "seed": 1},
        "plant": {"kind": "identified"},
        "driver": {"kind": "inprocess"},
        "joints": {"joint1": {
            "reference": {"kind": "step", "time": 0.1, "final": 0.2},
            "controller": {"kind": "pd", "pd": {"kp": 20.0, "kd": 1.0, "hold": 0.005}}}},
    }
    for name, table in tables.items():
        data[name] = {**data.get(name, {}), **table}
    return data


def check_driver(cls: type[Any], table: Mapping[str, Any] | None = None, *,
                 config: Mapping[str, Any] | None = None, ticks: int = 20) -> None:
    """The contract of a driver kind (:class:`rtloop.Driver`): ``table`` is its table
    ``[driver.<kind>]``; ``config`` the dict config to run it in (:func:`minimal_config` by
    default; its ``[driver]`` is replaced). It is opened, read and written ``ticks`` times
    with small voltages within its bounds, safe-stopped, closed; in lockstep (a driver that
    can be stepped), each write must advance its time by one period."""
    from drivers import make_driver
    from rtloop.config.schema import parse_config

    path = _resolve(DRIVERS, cls)
    data = dict(config) if config is not None else minimal_config()
    data["driver"] = {"kind": path, cls.kind: dict(table or {})}
    parsed = _parse(cls, lambda: parse_config(data, FILE))
    driver = _parse(cls, lambda: make_driver(parsed))
    steppable = driver.steppable
    _that(isinstance(steppable, bool), cls, f"steppable is {steppable!r}, not a bool")
    n, period = len(parsed.joints), parsed.run.period
    try:
        driver.open()
        times = []
        for k in range(ticks):
            sample = driver.read()
            _that(all(_real(x) for x in (sample.time, *sample.positions, *sample.velocities))
                  and len(sample.positions) == len(sample.velocities) == n, cls,
                  f"read() gave {sample!r:.200}: a Sample of {n} finite positions and "
                  "velocities, at a finite time")
            times.append(sample.time)
            bounds = driver.voltage_bounds()
            limits = [bounds[j] for j in range(n)]
            _that(all(isinstance(b, (int, float)) and b > 0.0 for b in limits), cls,
                  f"voltage_bounds() gave {limits!r}: each joint's bound > 0 V")
            volts = [min(0.5, b / 10) * math.sin(0.3 * k + j) for j, b in enumerate(limits)]
            _that(driver.write(volts) is None, cls, "write() returned a value")
        if steppable and parsed.run.clock == "lockstep":
            steps = [b - a for a, b in zip(times, times[1:])]
            _that(all(math.isclose(s, period, rel_tol=1e-6, abs_tol=1e-9) for s in steps),
                  cls, f"in lockstep each write advances its time by one period ({period} "
                       f"s): the steps of its reads were {steps[:5]!r}...")
        counters = driver.counters()
        _that(isinstance(counters, dict) and all(
            isinstance(k, str) and isinstance(v, int) for k, v in counters.items()), cls,
            f"counters() gave {counters!r:.200}: a dict of str to int")
    finally:
        account = driver.safe_stop()
        driver.close()
    _that(account is None or isinstance(account, str), cls,
          f"safe_stop() returned {account!r:.100}: None or one line")
    driver.safe_stop()  # whatever state the link is in: never raises


# ---------------------------------------------------------------------------- plants


def _state(plant: Any) -> tuple[list[float], list[float]]:
    return list(plant.positions), list(plant.velocities)


def check_plant(cls: type[Any], table: Mapping[str, Any] | None = None, *, h: float = 0.0005,
                steps: int = 200) -> None:
    """The contract of a plant kind (:class:`rtloop.Plant`): ``table`` is its table
    ``[plant.<kind>]``; ``h`` the physics step. It is stepped with a deterministic voltage
    sequence: finite states of ``dof`` joints, the same for the same inputs, back to the
    start at ``reset()``, and ``advance`` the same as that many steps."""
    from emulator.plant import MAX_JOINTS, parse_plant_settings

    path = _resolve(PLANTS, cls)
    section = Section({"kind": path, "physics_step": h, cls.kind: dict(table or {})}, FILE,
                      "plant")
    settings = _parse(cls, lambda: parse_plant_settings(section, h))
    params, dof = settings.params, settings.dof
    _that(isinstance(dof, int) and 1 <= dof <= MAX_JOINTS, cls, f"dof is {dof!r}")
    plant = cls(params, h)
    _that(plant.dof == dof, cls, f"the plant has dof = {plant.dof!r}, its params {dof}")
    start = _state(plant)

    def run(p: Any, n: int, offset: int = 0) -> list[tuple[list[float], list[float]]]:
        states = []
        for k in range(offset, offset + n):
            p.step([2.0 * math.sin(0.01 * k + j) for j in range(dof)], h)
            state = _state(p)
            _that(all(len(s) == dof and all(_real(x) for x in s) for s in state), cls,
                  f"after step {k} the state is {state!r:.200}: {dof} finite positions and "
                  "velocities")
            states.append(state)
        return states

    _that(all(len(s) == dof and all(_real(x) for x in s) for s in start), cls,
          f"the state at start is {start!r:.200}: {dof} finite positions and velocities")
    first = run(plant, steps)
    _that(run(cls(params, h), steps) == first, cls, "two plants of the same params and inputs "
                                                    "differ (not deterministic?)")
    _that(first[-1] != start, cls, "its state does not move under a voltage")
    plant.reset()
    _that(_state(plant) == start, cls, "reset() does not go back to the state at start")
    _that(run(plant, steps) == first, cls, "after reset() it does not run as a fresh one")
    stepped, advanced = cls(params, h), cls(params, h)
    volts = [1.5 - 0.5 * j for j in range(dof)]
    paths_stepped: list[list[float]] = [[] for _ in range(dof)]
    for _ in range(10):
        stepped.step(volts, h)
        for path_j, q in zip(paths_stepped, stepped.positions):
            path_j.append(q)
    paths = advanced.advance(volts, h, 10)
    _that([list(p) for p in paths] == paths_stepped and _state(advanced) == _state(stepped),
          cls, "advance(v, h, 10) is not 10 steps of step(v, h) (positions after each step, "
               "and the state)")


# ---------------------------------------------------------------------------- signals


def check_signal(cls: type[Any], table: Mapping[str, Any] | None = None, *,
                 horizon: float = 10.0) -> None:
    """The contract of a signal kind (:class:`rtloop.Signal`): ``table`` holds its keys
    (beside ``kind``). Its values over ``0..horizon`` are finite and within its bounds, its
    numeric form round-trips (as a run-time change carries it), and numbers that do not fit
    are refused."""
    from rtloop.control.signals import Signal, parse_signal
    from rtloop.core.changes import decode_signal, encode_signal

    path = _resolve(SIGNALS, cls)
    section = Section({"kind": path, **dict(table or {})}, FILE, "joints.joint1.reference")
    signal = _parse(cls, lambda: parse_signal(section))
    _that(type(signal) is cls, cls, f"parse made a {type(signal).__name__}")
    jumps = tuple(signal.jumps())
    _that(all(_real(t) for t in jumps), cls, f"jumps() gave {jumps!r:.200}")
    times = [horizon * k / 1000 for k in range(1001)]
    times += [t + d for t in jumps for d in (-1e-9, 0.0, 1e-9) if 0.0 <= t + d <= horizon]
    values = [signal.value(t) for t in times]
    bad = [(t, v) for t, v in zip(times, values) if not _real(v)]
    _that(not bad, cls, f"value({bad[0][0]!r}) is {bad[0][1]!r}, not a finite number"
          if bad else "")
    lo, hi = signal.bounds(horizon)
    outside = [(t, v) for t, v in zip(times, values) if not lo <= v <= hi]
    _that(not outside, cls, f"value({outside[0][0]!r}) = {outside[0][1]!r} is beyond its "
                            f"bounds({horizon}) = ({lo!r}, {hi!r})" if outside else "")
    _that([signal.value(t) for t in times] == values, cls, "value(t) is not a function of t "
                                                           "alone (a second pass differs)")
    numbers = [float(x) for x in signal.encode()]
    _that(all(not math.isnan(x) for x in numbers), cls, f"encode() gave a NaN: {numbers!r:.200}")
    again = cls.decode(numbers)
    _that(again == signal and type(again) is cls, cls,
          f"decode(encode()) is {again!r:.200}, not {signal!r:.200}")
    carried = decode_signal(encode_signal(signal), signal)  # as a run-time change carries it
    _that(carried == signal and [carried.value(t) for t in times] == values, cls,
          "the change record's numbers do not make the same signal")
    for what, damaged in (("one number short", numbers[:-1]),
                          ("one number more", numbers + [0.0])):
        try:
            cls.decode(damaged)
        except ValueError:
            continue
        raise _fail(cls, f"decode took {what}: it must raise ValueError")
    _that(isinstance(signal, Signal), cls, "it is not a Signal")

