"""TOML configuration: load, override with ``--set``, validate into typed settings.

Every value read from a config file goes through a :class:`Section`, which knows the file and the
dotted key it is reading, so that any error names both (exit code 2, no traceback). Each plant,
driver, controller and signal kind validates its own table (python-can style: each interface
owns its parameters); this module holds the mechanism and the top-level layout:

``[run]`` (duration, period, clock, seed, out), ``[plant]``, ``[driver]`` and one
``[joints.<name>]`` table per joint, in the plant's joint order.

A kind-specific table sits beside the ``kind`` key, named after the kind (``[plant.arm]``,
``[joints.j1.controller.rac]``), so that ``--set plant.kind=arm`` switches kinds without the other
kind's parameters turning into unknown keys.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtloop.errors import ConfigError

_MISSING = object()


def _type_name(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(value), type(value).__name__)


class Section:
    """One table of the config, read with type and range checks.

    Reading a key marks it used; :meth:`finish` rejects keys nobody read (typos, keys of another
    version). ``path`` is the dotted key of this table, for messages.
    """

    def __init__(self, data: dict[str, Any], file: str, path: str = "") -> None:
        if not isinstance(data, dict):
            raise ConfigError(file, path, f"must be a table (got {_type_name(data)})")
        self.data, self.file, self.path = data, file, path
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        """The dotted key of ``name`` in this table."""
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, problem: str) -> ConfigError:
        return ConfigError(self.file, self.key(name), problem)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        self._used.add(name)
        if name in self.data:
            return self.data[name]
        if default is _MISSING:
            raise self.error(name, "missing (required)")
        return default

    def ignore(self, *names: str) -> None:
        """Mark keys as known without reading them (e.g. another kind's parameter table)."""
        self._used.update(names)

    def number(self, name: str, default: Any = _MISSING, *, gt: float | None = None,
               ge: float | None = None, lt: float | None = None,
               le: float | None = None) -> float:
        """A finite float (TOML integers accepted), optionally bounded."""
        value = self.raw(name, default)
        return self._check_number(name, value, gt, ge, lt, le)

    def _check_number(self, name: str, value: Any, gt: float | None, ge: float | None,
                      lt: float | None, le: float | None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(name, f"must be a number (got {_type_name(value)} {value!r})")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(name, f"must be finite (got {value})")
        for bound, ok, word in ((gt, lambda v, b: v > b, ">"), (ge, lambda v, b: v >= b, ">="),
                                (lt, lambda v, b: v < b, "<"), (le, lambda v, b: v <= b, "<=")):
            if bound is not None and not ok(value, bound):
                raise self.error(name, f"must be {word} {bound:g} (got {value:g})")
        return value

    def integer(self, name: str, default: Any = _MISSING, *, ge: int | None = None,
                le: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"must be an integer (got {_type_name(value)} {value!r})")
        if ge is not None and value < ge:
            raise self.error(name, f"must be >= {ge} (got {value})")
        if le is not None and value > le:
            raise self.error(name, f"must be <= {le} (got {value})")
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"must be true or false (got {_type_name(value)} {value!r})")
        return value

    def string(self, name: str, default: Any = _MISSING,
               choices: Sequence[str] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"must be a string (got {_type_name(value)} {value!r})")
        if choices is not None and value not in choices:
            raise self.error(name, f"must be one of {', '.join(map(repr, choices))} "
                                   f"(got {value!r})")
        return value

    def numbers(self, name: str, default: Any = _MISSING, *, length: int | None = None,
                min_length: int = 0, gt: float | None = None, ge: float | None = None,
                lt: float | None = None, le: float | None = None) -> list[float]:
        """An array of finite floats, optionally of a given length, each bounded."""
        value = self.raw(name, default)
        if not isinstance(value, list):
            raise self.error(name, f"must be an array of numbers (got {_type_name(value)})")
        if length is not None and len(value) != length:
            raise self.error(name, f"must have {length} elements (got {len(value)})")
        if len(value) < min_length:
            raise self.error(name, f"must have at least {min_length} elements "
                                   f"(got {len(value)})")
        return [self._check_number(f"{name}[{i}]", v, gt, ge, lt, le)
                for i, v in enumerate(value)]

    def section(self, name: str, required: bool = False) -> Section:
        """A sub-table; an absent one reads as empty unless ``required``."""
        value = self.raw(name, _MISSING if required else {})
        return Section(value, self.file, self.key(name))

    def tables(self) -> Iterator[tuple[str, Section]]:
        """Every key of this table as a sub-table, in file order (for ``[joints.<name>]``)."""
        for name in list(self.data):
            yield name, self.section(name)

    def choose(self, registry: dict[str, Callable[[Section], Any]], default: str | None = None,
               ) -> tuple[str, Any]:
        """Read ``kind``, then let that kind parse its own table ``[<this>.<kind>]``.

        The tables of the other registered kinds are allowed and left unread.
        """
        kind = self.string("kind", default if default is not None else _MISSING,
                           choices=sorted(registry))
        self.ignore(*(k for k in registry if k != kind))
        return kind, registry[kind](self.section(kind))

    def finish(self) -> None:
        """Reject any key of this table that nothing read."""
        unknown = [k for k in self.data if k not in self._used]
        if unknown:
            raise self.error(unknown[0], "unknown key" + _did_you_mean(unknown[0], self._used))


def _did_you_mean(name: str, known: set[str]) -> str:
    import difflib

    close = difflib.get_close_matches(name, sorted(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


# ---------------------------------------------------------------------------- loading


def parse_override(text: str, file: str = "--set") -> tuple[list[str], Any]:
    """Parse ``dotted.key=value``; the value is read as TOML, or taken as a bare string."""
    if "=" not in text:
        raise ConfigError(file, text, "an override must look like dotted.key=value")
    key, _, value_text = text.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ConfigError(file, key, "an override needs a dotted key such as run.duration")
    try:
        value = tomllib.loads(f"v = {value_text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = value_text.strip()
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: Sequence[str], file: str) -> dict[str, Any]:
    """Return a copy of ``data`` with each ``dotted.key=value`` of ``overrides`` set."""
    data = copy.deepcopy(data)
    for text in overrides:
        parts, value = parse_override(text, f"{file} (--set)")
        table = data
        for i, part in enumerate(parts[:-1]):
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                raise ConfigError(f"{file} (--set)", ".".join(parts[: i + 1]),
                                  "is not a table, cannot set a key inside it")
        table[parts[-1]] = value
    return data


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing, unreadable or malformed file is a ConfigError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), "", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), "", f"cannot read: {exc}") from None
    if len(text) > 1_000_000:
        raise ConfigError(str(path), "", "larger than 1 MB: not a config file")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "", f"not valid TOML: {exc}") from None


# ---------------------------------------------------------------------------- top level


@dataclass(frozen=True)
class RunSettings:
    """``[run]``: how long, how fast, which clock, which seed, where the log goes."""

    duration: float
    period: float
    clock: str
    seed: int
    out: str

    @property
    def ticks(self) -> int:
        """Number of control ticks: t = 0, T, ..., duration - T."""
        return int(round(self.duration / self.period))


@dataclass(frozen=True)
class JointSettings:
    """``[joints.<name>]``: one joint's limits, signals and controller (all validated)."""

    name: str
    vmax: float
    reference: Any
    disturbance: Any
    controller_kind: str
    controller: Any
    position_limit: float | None = None
    speed_limit: float | None = None


@dataclass(frozen=True)
class Config:
    """A whole validated config, plus the raw table it came from (kept in the run log)."""

    file: str
    raw: dict[str, Any]
    run: RunSettings
    plant_kind: str
    plant: Any
    physics_substeps: int
    driver_kind: str
    driver: Any
    joints: list[JointSettings] = field(default_factory=list)


CLOCKS = ("lockstep", "realtime")


def _parse_run(s: Section) -> RunSettings:
    period = s.number("period", 0.005, gt=0.0, le=1.0)
    duration = s.number("duration", gt=0.0, le=7 * 24 * 3600.0)
    if duration < period:
        raise s.error("duration", f"must be at least one period ({period:g} s)")
    run = RunSettings(
        duration=duration,
        period=period,
        clock=s.string("clock", "lockstep", choices=CLOCKS),
        seed=s.integer("seed", 1, ge=0, le=2**63 - 1),
        out=s.string("out", "runs"),
    )
    s.finish()
    return run


def _parse_joint(name: str, s: Section, period: float) -> JointSettings:
    from rtloop import control, signals

    vmax = s.number("vmax", 12.0, gt=0.0, le=1000.0)
    reference = signals.parse_signal(s.section("reference", required=True))
    disturbance = signals.parse_signal(s.section("disturbance")) if s.has("disturbance") \
        else signals.parse_signal(Section({"kind": "hold", "value": 0.0}, s.file,
                                          s.key("disturbance")))
    c = s.section("controller", required=True)
    kind, params = control.parse_controller(c, period)
    limits = s.section("limits")
    position_limit = limits.number("position", None, gt=0.0) if limits.has("position") else None
    speed_limit = limits.number("speed", None, gt=0.0) if limits.has("speed") else None
    limits.finish()
    s.finish()
    return JointSettings(name, vmax, reference, disturbance, kind, params, position_limit,
                         speed_limit)


def parse_config(data: dict[str, Any], file: str) -> Config:
    """Validate a whole config table (after overrides) into a :class:`Config`."""
    import drivers
    from emulator import plant as plants

    top = Section(data, file)
    run = _parse_run(top.section("run", required=True))
    ps = top.section("plant", required=True)
    plant_kind, plant = ps.choose(plants.PLANTS)
    physics_step = ps.number("physics_step", 0.0005, gt=0.0, le=run.period)
    substeps = round(run.period / physics_step)
    if abs(substeps * physics_step - run.period) > 1e-9 * run.period:
        raise ps.error("physics_step", f"must divide run.period = {run.period:g} s "
                                       f"(got {physics_step:g} s)")
    ps.finish()
    driver_section = top.section("driver")
    driver_kind, driver = driver_section.choose(drivers.DRIVERS, default="inprocess")
    driver_section.finish()
    top.ignore("emulator")  # the hardware side's table: validated by emulator/ where it is used

    joints_section = top.section("joints", required=True)
    joints = [_parse_joint(name, js, run.period) for name, js in joints_section.tables()]
    if not joints:
        raise joints_section.error("", "needs at least one [joints.<name>] table")
    dof = plant.dof
    if len(joints) != dof:
        raise ConfigError(file, "joints", f"the {plant_kind} plant has {dof} joint(s), "
                                          f"the config names {len(joints)}")
    top.finish()
    return Config(file, data, run, plant_kind, plant, substeps, driver_kind, driver, joints)


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Read, override and validate a config file. Raises ConfigError naming file and key."""
    file = str(path)
    data = apply_overrides(read_toml(path), overrides, file)
    return parse_config(data, file)
