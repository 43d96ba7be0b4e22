"""The settings helper: read TOML tables with type and range checks, every error naming its file
and dotted key (:class:`Section`), ``--set`` overrides, and bounded TOML reading.

A table's plain keys can be declared once, as the fields of a frozen dataclass made with
:func:`setting` (default, bounds, choices, a one-line doc): :func:`read_settings` then reads the
table from that declaration and :func:`declared_keys` lists it (the README's key reference is
tested against it), so the default is written in one place, not in the dataclass and again in
the parser.

This is the bottom layer of the project's settings: it imports nothing of rtloop but its errors,
so the schema (:mod:`rtloop.config`), the drivers and the emulator can all build on it.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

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

    def choose(self, registry: Mapping[str, Callable[[Section], Any]], default: str | None = None,
               ) -> tuple[str, Any]:
        """Read ``kind``, then let that kind parse its own table ``[<this>.<kind>]``.

        The tables of the other registered kinds are allowed, and validated too, so that a typo
        there does not wait for the day someone switches kinds.
        """
        kind = self.string("kind", default if default is not None else _MISSING,
                           choices=sorted(registry))
        for other in registry:
            if other != kind and self.has(other):
                registry[other](self.section(other))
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


# ---------------------------------------------------------------------------- writing TOML


def toml_value(value: Any) -> str:
    """One TOML value (inline form) for the types a config holds."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(v)}"
                               for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as TOML")


def write_toml(data: dict[str, Any], path: str | Path) -> None:
    """Write a config table as TOML that ``tomllib`` reads back equal (one line per key)."""
    lines = [f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in data.items()]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------- declared tables

T = TypeVar("T")


def setting(default: Any, doc: str, *, gt: float | None = None, ge: float | None = None,
            lt: float | None = None, le: float | None = None,
            choices: Sequence[str] | None = None) -> Any:
    """One key of a table, declared as a dataclass field: its default, bounds (numbers),
    choices (strings) and a one-line doc."""
    bounds = {"gt": gt, "ge": ge, "lt": lt, "le": le}
    return dataclasses.field(default=default, metadata={
        "doc": doc, "bounds": {k: v for k, v in bounds.items() if v is not None},
        "choices": tuple(choices) if choices is not None else None})


def declared_keys(cls: type) -> dict[str, dataclasses.Field]:
    """The keys that ``cls`` (a dataclass) declares with :func:`setting`, in order."""
    return {f.name: f for f in dataclasses.fields(cls) if "doc" in f.metadata}


def read_setting(cls: type, s: Section, name: str) -> Any:
    """The key ``name`` of ``s`` as the dataclass ``cls`` declares it with :func:`setting`: by
    its annotated type (bool, int, float, str), bounds, choices and default (none: required)."""
    f = declared_keys(cls)[name]
    kind = typing.get_type_hints(cls)[name]
    bounds = f.metadata["bounds"]
    default = _MISSING if f.default is dataclasses.MISSING else f.default
    if kind is bool:
        return s.boolean(name, default)
    if kind is int:
        return s.integer(name, default, ge=bounds.get("ge"), le=bounds.get("le"))
    if kind is float:
        return s.number(name, default, **bounds)
    if kind is str:
        return s.string(name, default, choices=f.metadata["choices"])
    raise TypeError(f"{cls.__name__}.{name}: a declared key is a bool, int, float or str")


def read_settings(cls: type[T], s: Section, **given: Any) -> T:
    """``cls`` read from ``s``: each key it declares with :func:`setting`
    (:func:`read_setting`), and the fields in ``given`` (sub-tables, keys with checks of their
    own) as they are. Does not finish ``s``."""
    values = dict(given)
    for name in declared_keys(cls):
        if name not in values:
            values[name] = read_setting(cls, s, name)
    return cls(**values)


def _number_text(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def key_reference(table: str, cls: type) -> str:
    """The keys ``cls`` declares as a TOML block: each at its default, its doc, bounds and
    choices as a comment. The README's key reference is this text (tests/test_settings.py)."""
    rows = []
    for name, f in declared_keys(cls).items():
        left = f"# {name} (required)" if f.default is dataclasses.MISSING \
            else f"{name} = {toml_value(f.default)}"
        note = f.metadata["doc"]
        bounds = f.metadata["bounds"]
        limits = [f"{word} {_number_text(bounds[key])}" for key, word in
                  (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")) if key in bounds]
        if f.metadata["choices"]:
            limits.append("one of " + ", ".join(map(toml_value, f.metadata["choices"])))
        rows.append((left, f"{note} ({'; '.join(limits)})" if limits else note))
    width = max(len(left) for left, _ in rows)
    return "\n".join([f"[{table}]", *(f"{left.ljust(width)}  # {note}" for left, note in rows)])
