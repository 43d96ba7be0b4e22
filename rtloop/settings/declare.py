"""The settings helper: read TOML tables with type and range checks, every error naming its file
and dotted key (:class:`Section`), ``--set`` overrides, and bounded reading of what comes from
outside.

A table's plain keys can be declared once, as the fields of a frozen dataclass made with
:func:`setting` (default, bounds, choices, a one-line doc): :func:`read_settings` then reads the
table from that declaration and :func:`declared_keys` lists it (the docs' key reference is
generated from it), so the default is written in one place, not in the dataclass and again in
the parser.

This is the bottom layer of the project's settings: it imports nothing of rtloop but its errors,
so the schema (:mod:`rtloop.config.schema`), the drivers and the emulator can all build on it.

Every input is bounded here, so that every path (a config file, a model file, ``--set``, the
control channel) gets the same checks: :func:`read_text_file` reads only a regular file of at
most a given size, as UTF-8 text (a FIFO, a device such as /dev/zero, a directory or a binary
file is refused in one line that never echoes the file's contents); :func:`parse_toml` refuses
values nested deeper than :data:`MAX_DEPTH` (a config is 6 levels deep; 500 would otherwise
end in a RecursionError, in a file's parser or in the control channel's thread). Files a config
names (``table`` CSVs) are read through its :class:`FileAccess`: only under the config's own
directory or the directories it allows, and nothing at all through a run-time change.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import os
import stat
import tomllib
import typing
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from rtloop.errors import ConfigError

_MISSING = object()

MAX_DEPTH = 32  # nesting of tables and arrays in any TOML input (configs are ~6 deep)
MAX_CONFIG_BYTES = 1_000_000  # a config file, or a model file `rtloop identify` wrote
# The largest |value| of any controller gain (V/rad, V s/rad, 1/s, weights of z, ...): finite
# and bounded, so that no accepted gain overflows a tick's arithmetic (1e308 did).
MAX_GAIN = 1e6
# The bounds the parsers put on what the safety envelope (rtloop.core.envelope) takes:
MAX_VMAX = 1000.0  # V: the largest vmax any parser accepts (the hardware's bound is lower)
MAX_POSITION = 1e4  # rad: the largest position limit (and plausibility tolerance)
MAX_SPEED = 1e4  # rad/s: the largest speed limit


def _type_name(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(value), type(value).__name__)


class Section:
    """One table of the config, read with type and range checks.

    Reading a key marks it used; :meth:`finish` rejects keys nobody read (typos, keys of another
    version). ``path`` is the dotted key of this table, for messages.
    """

    def __init__(self, data: dict[str, Any], file: str, path: str = "",
                 files: FileAccess | None = None) -> None:
        if not isinstance(data, dict):
            raise ConfigError(file, path, f"must be a table (got {_type_name(data)})")
        self.data, self.file, self.path = data, file, path
        # Where files this table names may be read (None: nowhere, e.g. a run-time change).
        self.files = files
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
        return Section(value, self.file, self.key(name), self.files)

    def tables(self) -> Iterator[tuple[str, Section]]:
        """Every key of this table as a sub-table, in file order (for ``[joints.<name>]``)."""
        for name in list(self.data):
            yield name, self.section(name)

    def choose(self, registry: Any, declared: type, *args: Any) -> tuple[str, Any]:
        """Read ``kind`` (the key ``declared`` declares), then let that kind parse its own
        table (``[<this>.<kind>]``); ``args`` go to its parser. ``registry`` is the family's
        :class:`rtloop.settings.registry.Registry`, which also validates the tables of the other
        kinds present here, so that a typo there does not wait for the day someone switches
        kinds."""
        return registry.choose(self, declared, *args)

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


def depth(value: Any) -> int:
    """How deeply tables and arrays nest in ``value`` (a scalar: 0), without recursion."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        item, level = stack.pop()
        children = item.values() if isinstance(item, dict) else item \
            if isinstance(item, list) else None
        if children is None:
            continue
        level += 1
        if level > deepest:
            deepest = level
            if deepest > MAX_DEPTH:  # no need to walk the rest
                break
        stack.extend((child, level) for child in children)
    return deepest


def _too_deep(file: str, key: str) -> ConfigError:
    return ConfigError(file, key, f"nested deeper than {MAX_DEPTH} tables or arrays: not a config")


def parse_toml(text: str, file: str, key: str = "") -> dict[str, Any]:
    """``tomllib.loads`` with the nesting bounded by :data:`MAX_DEPTH`; a ConfigError (naming
    ``file`` and ``key``) for malformed or too deeply nested text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, key, f"not valid TOML: {exc}") from None
    except RecursionError:  # tomllib recurses per level: a few hundred levels exhaust the stack
        raise _too_deep(file, key) from None
    if depth(data) > MAX_DEPTH:
        raise _too_deep(file, key)
    return data


def parse_value(text: str, file: str, key: str = "") -> Any:
    """A ``--set`` or control-channel value: TOML (``1.5``, ``[64, 16]``, ``{kind = "hold"}``),
    or a bare string when it is not TOML; nested at most :data:`MAX_DEPTH` deep."""
    text = text.strip()
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    except RecursionError:
        raise _too_deep(file, key) from None
    if depth(value) > MAX_DEPTH:
        raise _too_deep(file, key)
    return value


def parse_override(text: str, file: str = "--set") -> tuple[list[str], Any]:
    """Parse ``dotted.key=value``; the value is read as TOML, or taken as a bare string."""
    if "=" not in text:
        raise ConfigError(file, text, "an override must look like dotted.key=value")
    key, _, value_text = text.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ConfigError(file, key, "an override needs a dotted key such as run.duration")
    if len(parts) > MAX_DEPTH:
        raise ConfigError(file, key[:80], f"a key of more than {MAX_DEPTH} parts: not a config key")
    value = parse_value(value_text, file, key)
    if len(parts) + depth(value) > MAX_DEPTH:
        raise _too_deep(file, key)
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


def read_text_file(path: str | Path, max_bytes: int, what: str = "file",
                   follow_symlinks: bool = True) -> str:
    """The UTF-8 text of the regular file ``path``, at most ``max_bytes`` long.

    Anything else is a ConfigError naming the path and what it is, never its contents: a FIFO
    (opened without blocking, so a FIFO nobody writes cannot hang the reader), a device such as
    /dev/zero (it would be read until memory runs out), a directory, a socket, a file larger than
    the cap (also one that grows while read), a binary file (a NUL byte, or not UTF-8).
    """
    name = str(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC
                     | (0 if follow_symlinks else os.O_NOFOLLOW))
    except FileNotFoundError:
        raise ConfigError(name, "", "no such file") from None
    except OSError as exc:
        raise ConfigError(name, "", f"cannot read the {what}: {exc.strerror or exc}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                    else "a socket" if stat.S_ISSOCK(mode) else "a device"
                    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a regular file")
            raise ConfigError(name, "", f"is {kind}, not a regular {what}")
        chunks, size = [], 0
        while size <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise ConfigError(name, "", f"cannot read the {what}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if size > max_bytes:
        raise ConfigError(name, "", f"larger than {max_bytes} bytes: not a {what} rtloop reads")
    data = b"".join(chunks)
    if b"\0" in data:
        raise ConfigError(name, "", f"a binary file (it holds NUL bytes), not a text {what}")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(name, "", f"not UTF-8 text at byte {exc.start} (a binary file?), "
                                    f"not a {what}") from None


def read_toml(path: str | Path, max_bytes: int = MAX_CONFIG_BYTES) -> dict[str, Any]:
    """Read a TOML file: a regular UTF-8 file of at most ``max_bytes``, nested at most
    :data:`MAX_DEPTH` deep; anything else is a one-line ConfigError naming the file."""
    return parse_toml(read_text_file(path, max_bytes, "TOML file"), str(path))


@dataclass(frozen=True)
class FileAccess:
    """Where the files a config names (``table`` CSVs) may be read from: regular files under one
    of ``roots`` (the config's own directory, and those its ``run.table_dirs`` allows), after
    symlinks are resolved, of at most ``max_bytes``."""

    roots: tuple[Path, ...]
    max_bytes: int = 16 * 1024 * 1024

    @classmethod
    def for_config(cls, file: str, allowed: Sequence[str] = ()) -> FileAccess:
        """The config's directory, and ``allowed`` (relative to it, or absolute)."""
        here = Path(file).resolve().parent
        return cls(tuple([here] + [(here / a).resolve() for a in allowed]))

    def read_text(self, s: Section, name: str, what: str = "file") -> str:
        """The text of the file named by key ``name`` of ``s`` (relative to the config's
        directory); a ConfigError naming the key if it lies outside the roots or is no
        regular text file within the size cap."""
        given = s.string(name)
        path = Path(given)
        if not path.is_absolute():
            path = self.roots[0] / path
        real = path.resolve()
        if not any(real.is_relative_to(root) for root in self.roots):
            raise s.error(name, f"{given}: outside the config's directory {self.roots[0]} "
                                "(run.table_dirs allows others)")
        try:
            # No symlink followed: the path was resolved above, a swapped one is refused.
            return read_text_file(real, self.max_bytes, what, follow_symlinks=False)
        except ConfigError as exc:
            raise s.error(name, f"{given}: {exc.problem}") from None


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
    if isinstance(value, (list, tuple)):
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
            choices: Sequence[str] | None = None, length: int | None = None,
            min_length: int = 0, kinds: Any = None) -> Any:
    """One key of a table, declared as a dataclass field: its default (``dataclasses.MISSING``:
    required; ``None`` on an optional ``X | None`` field: unset), bounds (numbers, and each
    element of an array of numbers), choices (strings), the length of an array, and a one-line
    doc. ``kinds``: a ``kind`` key, whose value the family's registry
    (:class:`rtloop.settings.registry.Registry`) resolves: its built-ins, installed plugins and
    import paths (read as a string here; the key reference lists the built-ins)."""
    bounds = {"gt": gt, "ge": ge, "lt": lt, "le": le}
    if isinstance(default, (list, tuple)):
        default = tuple(default)  # a frozen dataclass's default must not be shared mutable
    return dataclasses.field(default=default, metadata={
        "doc": doc, "bounds": {k: v for k, v in bounds.items() if v is not None},
        "choices": tuple(choices) if choices is not None else None,
        "length": length, "min_length": min_length, "kinds": kinds})


def declared_keys(cls: type) -> dict[str, dataclasses.Field]:
    """The keys that ``cls`` (a dataclass) declares with :func:`setting`, in order."""
    return {f.name: f for f in dataclasses.fields(cls) if "doc" in f.metadata}


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    # Once per class: get_type_hints compiles every string annotation (``from __future__ import
    # annotations``) again at each call, ten times the cost of reading a table.
    return typing.get_type_hints(cls)


def _declared_type(cls: type, name: str) -> tuple[Any, bool]:
    """The annotated type of a declared key, and whether it is optional (``X | None``)."""
    kind = _type_hints(cls)[name]
    args = typing.get_args(kind)
    if type(None) in args and len(args) == 2:
        return next(a for a in args if a is not type(None)), True
    return kind, False


def read_setting(cls: type, s: Section, name: str, **adjust: Any) -> Any:
    """The key ``name`` of ``s`` as the dataclass ``cls`` declares it with :func:`setting`: by
    its annotated type (bool, int, float, str, an array of strings ``tuple[str, ...]`` or of
    numbers ``tuple[float, ...]``, any of them optional as ``X | None``), bounds, choices,
    length and default (none: required; ``None``: unset unless given).

    ``adjust`` replaces, for this read only, what depends on other keys: a ``default``, a bound
    (``lt=nyquist``), an array's ``length`` (the RAC's ``b`` has ``p`` elements). The
    declaration keeps the static form, which the key reference shows.
    """
    f = declared_keys(cls)[name]
    kind, optional = _declared_type(cls, name)
    meta = {**f.metadata, "bounds": dict(f.metadata["bounds"])}
    default = _MISSING if f.default is dataclasses.MISSING else f.default
    for key, value in adjust.items():
        if key == "default":
            default = value
        elif key in ("gt", "ge", "lt", "le"):
            meta["bounds"][key] = value
        elif key in ("length", "min_length", "choices"):
            meta[key] = value
        else:
            raise TypeError(f"read_setting: cannot adjust {key!r}")
    if optional and default is None:
        if not s.has(name):
            s.ignore(name)
            return None
        default = _MISSING
    bounds = meta["bounds"]
    if kind is bool:
        return s.boolean(name, default)
    if kind is int:
        return s.integer(name, default, ge=bounds.get("ge"), le=bounds.get("le"))
    if kind is float:
        return s.number(name, default, **bounds)
    if kind is str:
        return s.string(name, default, choices=meta["choices"])
    if kind == tuple[float, ...]:
        value = s.numbers(name, list(default) if isinstance(default, tuple) else default,
                          length=meta["length"], min_length=meta["min_length"], **bounds)
        return tuple(value)
    if kind == tuple[str, ...]:
        value = s.raw(name, default)
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise s.error(name, f"must be an array of strings (got {_type_name(value)})")
        return tuple(value)
    raise TypeError(f"{cls.__name__}.{name}: a declared key is a bool, int, float, str, "
                    "tuple[str, ...] or tuple[float, ...], or one of them | None")


def read_settings(cls: type[T], s: Section, /,
                  adjust: Mapping[str, Mapping[str, Any]] | None = None, **given: Any) -> T:
    """``cls`` read from ``s``: each key it declares with :func:`setting`
    (:func:`read_setting`, with ``adjust[name]`` for the keys whose default, bounds or length
    depend on others), and the fields in ``given`` (sub-tables, keys with checks of their
    own) as they are. Does not finish ``s``."""
    values = dict(given)
    for name in declared_keys(cls):
        if name not in values:
            values[name] = read_setting(cls, s, name, **(adjust or {}).get(name, {}))
    return cls(**values)


def _number_text(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def key_reference(table: str, cls: type) -> str:
    """The keys ``cls`` declares as a TOML block: each at its default, its doc, bounds and
    choices as a comment: what ``rtloop settings`` prints and the docs' key reference shows."""
    rows = []
    for name, f in declared_keys(cls).items():
        if f.default is dataclasses.MISSING:
            left = f"# {name} (required)"
        elif f.default is None:
            left = f"# {name} (unset)"
        else:
            left = f"{name} = {toml_value(f.default)}"
        note = f.metadata["doc"]
        bounds = f.metadata["bounds"]
        limits = [f"{word} {_number_text(bounds[key])}" for key, word in
                  (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")) if key in bounds]
        if f.metadata.get("length") is not None:
            limits.append(f"{f.metadata['length']} elements")
        elif f.metadata.get("min_length"):
            limits.append(f"at least {f.metadata['min_length']} elements")
        if f.metadata["choices"]:
            limits.append("one of " + ", ".join(map(toml_value, f.metadata["choices"])))
        if f.metadata.get("kinds") is not None:
            limits.append("one of " + ", ".join(map(toml_value, f.metadata["kinds"].builtins))
                          + ", an installed plugin's name, or \"package.module:Class\"")
        rows.append((left, f"{note} ({'; '.join(limits)})" if limits else note))
    width = max(len(left) for left, _ in rows)
    return "\n".join([f"[{table}]", *(f"{left.ljust(width)}  # {note}" for left, note in rows)])
