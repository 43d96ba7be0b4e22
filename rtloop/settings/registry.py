"""The registries of the kinds a config names: controllers, drivers, plants and signals.

A config chooses each part of a run by ``kind``: ``[joints.<name>.controller] kind``,
``[driver] kind``, ``[plant] kind``, and the ``kind`` of a joint's ``reference`` and
``disturbance``. One :class:`Registry` per family resolves that string to a class, in every
process of a run alike (the loop, its companion, an emulator, spawned or started by hand):

1. a built-in name (``"rac"``, ``"daq"``, ``"arm"``, ``"step"``, ...), listed below as
   ``"module:Class"`` and imported only when a config uses it;
2. the name of an installed plugin: an entry point of the family's group, ``rtloop.controllers``,
   ``rtloop.drivers``, ``rtloop.plants`` or ``rtloop.signals``, found with
   :mod:`importlib.metadata` as python-can finds its ``can.interface`` backends. A package
   declares it in its ``pyproject.toml``::

       [project.entry-points."rtloop.controllers"]
       lqr = "my_package.lqr:Lqr"

3. an import path, ``kind = "my_package.lqr:Lqr"``: the class, imported from ``sys.path``
   (installed, or on ``PYTHONPATH``), without an entry point.

A built-in name wins over a plugin of the same name. The class is checked once, when first
loaded: a subclass of its family's base class (:class:`rtloop.control.base.Controller`, or
another base the family lists; :class:`drivers.base.Driver`; :class:`emulator.plant.Plant`;
:class:`rtloop.control.signals.Signal`), its ``kind`` set to its name, every method the base
class lists in ``required`` written. What a kind provides (its settings dataclass ``keys``, its
``parse``, the base class's methods) is documented in each base class's docstring. Anything
that fails (a module that does not import, a missing class, a class that lacks a method, a
parser that raises) is a :class:`rtloop.errors.ConfigError` naming the file and the key
(exit 2), never a traceback.

Security: an import path or a plugin's name in a config is code. Loading the config imports
that module, which runs it, with the rights of whoever runs rtloop, in every process of the
run: a config is trusted like code. The control channel never loads one: a run-time change
cannot change a kind or name an import path (:func:`no_new_code`, used by
:mod:`rtloop.core.changes`).

This module is low in the layers (it imports only the settings helper and the errors), so the
schema, the drivers, the emulator and the tools all resolve kinds through it.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import difflib
import functools
import importlib
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rtloop.errors import ConfigError, RtloopError
from rtloop.settings.declare import Section, declared_keys, read_setting

NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*\Z")
IMPORT_PATH = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*\Z",
                         re.ASCII)
MAX_KIND = 200  # characters of a kind: a name or an import path

# Set while the control channel prepares a run-time change: only kinds already loaded (and the
# built-ins, rtloop's own code) resolve; a plugin or an import path is never imported then.
_NO_NEW_CODE: contextvars.ContextVar[bool] = contextvars.ContextVar("no_new_code", default=False)


@functools.cache
def _entry_points() -> Any:
    """Every installed distribution's entry points, scanned once for the four families (a
    scan reads every distribution's metadata on ``sys.path``: tens of milliseconds)."""
    from importlib.metadata import entry_points

    return entry_points()


class KindError(ValueError):
    """A kind that cannot be resolved or loaded; the message says why (no file or key: the
    caller names them)."""


@dataclass(frozen=True)
class Plugin:
    """An installed plugin: an entry point ``name = "module:Class"`` of a distribution."""

    name: str
    target: str
    distribution: str


def is_import_path(kind: str) -> bool:
    """Whether ``kind`` is an import path ``package.module:Class`` (not a name)."""
    return ":" in kind


def import_target(target: str) -> Any:
    """The object an import path ``module:attr.attr`` names; KindError saying what failed."""
    if len(target) > MAX_KIND or not IMPORT_PATH.match(target):
        raise KindError(f"{target[:MAX_KIND]!r} is not an import path such as "
                        "'package.module:Class'")
    module_name, _, attribute = target.partition(":")
    try:
        value: Any = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - a plugin's module may raise anything at import
        raise KindError(f"cannot import {module_name!r}: {type(exc).__name__}: {exc}"
                        + (" (is it installed, or on PYTHONPATH?)"
                           if isinstance(exc, ModuleNotFoundError) else "")) from None
    for part in attribute.split("."):
        try:
            value = getattr(value, part)
        except Exception as exc:  # noqa: BLE001 - an AttributeError, or a module's __getattr__
            raise KindError(f"{module_name!r} has no {attribute!r} "
                            f"({type(exc).__name__}: {exc})") from None
    return value


def _function(method: Any) -> Any:
    """The function behind a method as its class gives it (a classmethod's is bound anew at
    each look-up)."""
    return getattr(method, "__func__", method)


def keys_of(cls: type) -> type | None:
    """The dataclass declaring a kind's own keys: its ``keys``, else the class itself when it
    declares them (a signal is its own settings), else None."""
    keys = getattr(cls, "keys", None)
    if keys is not None:
        return keys
    if dataclasses.is_dataclass(cls) and declared_keys(cls):
        return cls
    return None


class Registry:
    """One family of kinds (see the module docstring): built-ins, plugins, import paths.

    ``bases`` are the base classes (``"module:Class"``) a kind of the family may derive from;
    one that does not exist (yet) is skipped. ``own_table``: the kind's parser is given the
    kind's own table ``[<table>.<kind>]`` (drivers, plants); else the table that holds ``kind``
    (a controller reads the joint's shared keys beside its own table; a signal's keys sit
    beside ``kind``).
    """

    def __init__(self, family: str, group: str, bases: Sequence[str],
                 builtins: Mapping[str, str], own_table: bool) -> None:
        self.family, self.group, self.bases = family, group, tuple(bases)
        self.builtins = dict(builtins)
        self.own_table = own_table
        self._classes: dict[str, type[Any]] = {}  # kind -> its checked class
        self._plugins: dict[str, tuple[Plugin, ...]] | None = None
        self._base_classes: tuple[type, ...] | None = None

    def __repr__(self) -> str:
        return f"<Registry of {self.family} kinds: {', '.join(self.names())}>"

    # ---------------------------------------------------------------- what there is

    def installed(self) -> dict[str, tuple[Plugin, ...]]:
        """The installed plugins of this family by name (once per process: scanning the
        installed distributions costs tens of milliseconds); a name two distributions claim
        with different classes has both."""
        if self._plugins is None:
            found: dict[str, list[Plugin]] = {}
            for point in _entry_points().select(group=self.group):
                dist = getattr(point, "dist", None)
                plugin = Plugin(point.name, point.value,
                                f"{dist.name} {dist.version}" if dist is not None else "?")
                same = found.setdefault(point.name, [])
                if all(p.target != plugin.target for p in same):  # a path seen twice: once
                    same.append(plugin)
            self._plugins = {name: tuple(sorted(p, key=lambda p: p.distribution))
                             for name, p in sorted(found.items())}
        return self._plugins

    def names(self) -> list[str]:
        """The built-in names, then the installed plugins' (without importing any)."""
        return list(self.builtins) + [n for n in self.installed() if n not in self.builtins]

    def refresh(self) -> None:
        """Forget the installed plugins and the loaded classes (after ``sys.path`` changed)."""
        self._plugins, self._classes = None, {}
        _entry_points.cache_clear()

    def loaded(self) -> dict[str, type[Any]]:
        """The kinds this process has loaded so far, by the name a config gave."""
        return dict(self._classes)

    def choices(self) -> str:
        """What a ``kind`` of this family may be, for a message."""
        plugins = [n for n in self.installed() if n not in self.builtins]
        text = ", ".join(map(repr, sorted(self.builtins))) + " (built in)"
        if plugins:
            text += ", " + ", ".join(map(repr, plugins)) + " (installed plugins)"
        return f"{text}, or a class as 'package.module:Class'"

    # ---------------------------------------------------------------- loading

    def base_classes(self) -> tuple[type, ...]:
        if self._base_classes is None:
            bases = []
            for target in self.bases:
                try:
                    bases.append(import_target(target))
                except KindError:
                    continue  # a base this version does not have
            self._base_classes = tuple(bases)
        return self._base_classes

    def canonical(self, kind: str) -> str:
        """``kind`` as the run names it: a built-in's import path is that built-in's name (so
        that ``"drivers.can:CanDriver"`` is ``"can"`` wherever the kind is compared, in a
        process that does not import it too); anything else as given."""
        for name, target in self.builtins.items():
            if kind == target:
                return name
        return kind

    def check_name(self, kind: str) -> None:
        """Refuse (KindError) what is neither a built-in's name, nor an installed plugin's,
        nor an import path, without importing anything (for a process that only reads the
        kind: the emulator, of the driver)."""
        if not isinstance(kind, str) or not kind or len(kind) > MAX_KIND:
            raise KindError(f"must be one of {self.choices()}")
        if kind in self.builtins or kind in self.installed():
            return
        if is_import_path(kind):
            if not IMPORT_PATH.match(kind):
                raise KindError(f"{kind!r} is not an import path such as "
                                "'package.module:Class'")
            return
        self._plugin(kind)  # the refusal, with its "did you mean"

    def load(self, kind: str) -> type[Any]:
        """The checked class of ``kind`` (a name or an import path); KindError if none."""
        cls = self._classes.get(kind)
        if cls is not None:
            return cls
        if not isinstance(kind, str) or not kind or len(kind) > MAX_KIND:
            raise KindError(f"must be one of {self.choices()}")
        builtin = kind in self.builtins
        if _NO_NEW_CODE.get() and not builtin:
            raise KindError(f"the {self.family} kind {kind!r} is not loaded in this run: the "
                            "control channel never loads code (a plugin's name or an import "
                            "path is set in the config file, before the run)")
        if builtin:
            target, origin = self.builtins[kind], f"the built-in {self.family} {kind!r}"
        elif is_import_path(kind):
            target, origin = kind, kind
        else:
            target, origin = self._plugin(kind)
        try:
            cls = import_target(target)
        except KindError as exc:
            raise KindError(f"{origin}: {exc}") from None
        self.check_class(cls, None if is_import_path(kind) else kind, origin)
        self._classes[kind] = cls
        return cls

    def _plugin(self, kind: str) -> tuple[str, str]:
        plugins = self.installed().get(kind, ())
        if not plugins:
            close = difflib.get_close_matches(kind, self.names(), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise KindError(f"must be one of {self.choices()} (got {kind!r}){hint}")
        if len(plugins) > 1:
            claims = "; ".join(f"{p.distribution}: {p.target}" for p in plugins)
            raise KindError(f"{kind!r} is the name of {len(plugins)} installed plugins "
                            f"({claims}): give the one meant as its 'package.module:Class'")
        plugin = plugins[0]
        return plugin.target, (f"the plugin {kind!r} ({plugin.target}, entry point of "
                               f"{plugin.distribution})")

    def check_class(self, cls: Any, name: str | None = None, origin: str = "") -> None:
        """Refuse (KindError) a class that is not a kind of this family: not a subclass of
        one of its bases, its ``kind`` not its name (``name``; None: any name that is not
        another kind's), a method its base requires not written, ``keys`` not a dataclass."""
        origin = origin or getattr(cls, "__qualname__", repr(cls))
        bases = self.base_classes()
        if not isinstance(cls, type):
            raise KindError(f"{origin}: is {type(cls).__name__} {cls!r:.60}, not a class")
        base = next((c for c in cls.__mro__ if c in bases), None)
        if base is None or base is cls:
            names = " or ".join(f"{b.__module__}.{b.__qualname__}" for b in bases)
            raise KindError(f"{origin}: {cls.__qualname__} is not a subclass of {names}")
        # what the base itself lists (a base that lists none, say a subclass of another, none)
        missing = [m for m in vars(base).get("required", ())
                   if _function(getattr(cls, m, None)) is _function(getattr(base, m, None))]
        if missing:
            raise KindError(f"{origin}: {cls.__qualname__} does not implement "
                            f"{', '.join(missing)} (required by {base.__qualname__})")
        keys = getattr(cls, "keys", None)
        if keys is not None and not (isinstance(keys, type) and dataclasses.is_dataclass(keys)):
            raise KindError(f"{origin}: {cls.__qualname__}.keys must be the dataclass that "
                            "declares its keys (rtloop.settings.declare.setting), or None")
        kind = cls.__dict__.get("kind")  # its own: a kind inherited is another kind's name
        if not isinstance(kind, str) or not NAME.match(kind):
            raise KindError(f"{origin}: {cls.__qualname__} must set kind = \"<its name>\" "
                            "(letters, digits, '_' and '-'), the name of its table")
        if name is not None and kind != name:
            raise KindError(f"{origin}: {cls.__qualname__}.kind is {kind!r}, not the name "
                            f"{name!r} it is registered under")
        if name is None and (kind in self.builtins or kind in self.installed()) \
                and not self._is_kind(kind, cls):
            raise KindError(f"{origin}: {cls.__qualname__}.kind {kind!r} is the name of "
                            "another kind (its table would be that kind's): choose another")

    def _is_kind(self, kind: str, cls: type) -> bool:
        """Whether the registered kind ``kind`` (a built-in, or one of the installed plugins
        of that name) is ``cls``: an import path to its class is that kind, by another name."""
        targets = [self.builtins[kind]] if kind in self.builtins else \
            [p.target for p in self.installed().get(kind, ())]
        for target in targets:
            try:
                if import_target(target) is cls:
                    return True
            except KindError:
                continue
        return False

    def is_builtin(self, cls: type) -> bool:
        """Whether ``cls`` is one of rtloop's own kinds (its bugs are not a config's)."""
        return f"{cls.__module__}:{cls.__qualname__}" in self.builtins.values()

    # ---------------------------------------------------------------- reading a config

    def resolve(self, s: Section, declared: type, name: str = "kind") -> tuple[str, type[Any]]:
        """Read the key ``name`` of ``s`` as ``declared`` declares it, and load its class;
        a ConfigError naming the file and key if it is not a kind of this family."""
        kind = self.canonical(read_setting(declared, s, name))
        try:
            return kind, self.load(kind)
        except KindError as exc:
            raise s.error(name, str(exc)) from None

    def table(self, s: Section, cls: type[Any]) -> Section:
        """The table a kind's parser reads (see the class docstring)."""
        return s.section(cls.kind) if self.own_table else s

    def parse(self, cls: type[Any], s: Section, *args: Any) -> Any:
        """``cls.parse`` on its table; whatever a plugin's parser raises is a ConfigError
        naming the table (a built-in's own bug is not hidden)."""
        with self.guard(cls, s, "", "its parser"):
            return cls.parse(self.table(s, cls), *args)

    @contextlib.contextmanager
    def guard(self, cls: type[Any], s: Section, key: str, what: str) -> Iterator[None]:
        """Inside, an exception a plugin's code raises (not a ConfigError) becomes one,
        naming the file and the key ``key`` of ``s``: ``what`` failed, and how."""
        try:
            yield
        except RtloopError:
            raise
        except Exception as exc:
            if self.is_builtin(cls):
                raise
            where = s.key(key) if key else s.key(cls.kind) if self.own_table else s.path
            raise ConfigError(s.file, where, f"{what} ({cls.__module__}.{cls.__qualname__}) "
                                             f"failed: {type(exc).__name__}: {exc}") from None

    def choose(self, s: Section, declared: type, *args: Any) -> tuple[str, Any]:
        """Read ``kind`` (declared by ``declared``), then let that kind parse its table; the
        tables of the other kinds present in ``s`` are validated too, so that a typo there
        does not wait for the day someone switches kinds. Returns the kind as written and
        the validated params."""
        kind, cls = self.resolve(s, declared)
        for other in self.names():
            if other not in (kind, cls.kind) and s.has(other):
                try:
                    other_cls = self.load(other)
                except KindError as exc:
                    raise s.error(other, str(exc)) from None
                self.parse(other_cls, s, *args)
        return kind, self.parse(cls, s, *args)

    def tables(self, prefix: str, kinds: Sequence[str] | None = None) -> dict[str, type]:
        """The declared tables of ``kinds`` (default: the built-ins) by their TOML name under
        ``prefix`` (``driver.daq``, ``driver.daq.curve``): what ``rtloop settings`` prints."""
        out: dict[str, type] = {}
        for kind in self.builtins if kinds is None else kinds:
            cls = self.load(kind)
            keys = keys_of(cls)
            if keys is not None and declared_keys(keys):
                out[f"{prefix}.{cls.kind}"] = keys
            for sub, table in getattr(cls, "tables", {}).items():
                out[f"{prefix}.{cls.kind}.{sub}"] = table
        return out


@contextlib.contextmanager
def no_new_code() -> Iterator[None]:
    """Inside (this thread), no registry imports a kind it has not loaded yet, but rtloop's
    own built-ins: what a run-time change may name."""
    token = _NO_NEW_CODE.set(True)
    try:
        yield
    finally:
        _NO_NEW_CODE.reset(token)


# ---------------------------------------------------------------------------- the four families

CONTROLLERS = Registry(
    "controller", "rtloop.controllers",
    # a per-joint law, or (where this version has it) a law across the joints
    bases=("rtloop.control.base:Controller", "rtloop.control.base:JointsController"),
    builtins={
        "rac": "rtloop.control.rac:RobustAdaptiveController",
        "without_rac": "rtloop.control.inner_loop:InnerLoopController",
        "pid": "rtloop.control.pid:PidController",
        "pd_gravity": "rtloop.control.pid:PdGravityController",
        "pd": "rtloop.control.pd:PdRegulator",  # the identification experiment's regulator
        "forward": "rtloop.control.forward:ForwardController",  # a drive's own position loop
        "computed_torque": "rtloop.control.computed_torque:ComputedTorqueController",
    },
    own_table=False)

DRIVERS = Registry(
    "driver", "rtloop.drivers", bases=("drivers.base:Driver",),
    builtins={
        "inprocess": "drivers.inprocess:InProcessDriver",
        "can": "drivers.can:CanDriver",
        "daq": "drivers.daq:DaqDriver",
        "comedi": "drivers.comedi:ComediDriver",
        "canopen": "drivers.canopen:CanopenDriver",  # CiA 402 drives
        "odrive": "drivers.odrive:OdriveDriver",  # ODrive axes, CAN Simple
    },
    own_table=True)

PLANTS = Registry(
    "plant", "rtloop.plants", bases=("emulator.plant:Plant",),
    builtins={
        "identified": "emulator.plant:IdentifiedPlant",
        "arm": "emulator.plant:ArmPlant",
        "state_space": "emulator.plant:StateSpacePlant",  # A, B, C, D (or num/den) per joint
    },
    own_table=True)

SIGNALS = Registry(
    "signal", "rtloop.signals", bases=("rtloop.control.signals:Signal",),
    builtins={
        "hold": "rtloop.control.signals:Hold",
        "step": "rtloop.control.signals:Step",
        "steps": "rtloop.control.signals:Steps",
        "ramp": "rtloop.control.signals:Ramp",
        "sine": "rtloop.control.signals:Sine",
        "cycloid": "rtloop.control.signals:Cycloid",
        "table": "rtloop.control.signals:Table",
    },
    own_table=False)

REGISTRIES = {"controller": CONTROLLERS, "driver": DRIVERS, "plant": PLANTS, "signal": SIGNALS}
