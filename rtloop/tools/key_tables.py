"""Every table of a config whose keys are declared once (:func:`rtloop.settings.declare.setting`),
by its TOML name: what ``rtloop settings [TABLE]`` prints, and what the docs' key reference is
generated from at build time (docs/gen_parts.py; tests/test_settings.py checks that no
declaration is missing here).

The tables of the kinds (``plant.<kind>``, ``driver.<kind>``, ``joints.NAME.controller.<kind>``,
``signal.<kind>``) come from the registries (:mod:`rtloop.settings.registry`): each kind's
``keys`` and ``tables``. :data:`TABLES` holds the built-ins' (the docs'); :func:`tables`
adds the installed plugins' and :func:`reference` prints any of them, or the tables of a kind
given by its import path (``rtloop settings my_package.lqr:Lqr``).

``NAME`` stands for a joint's name; a signal's keys (``[joints.NAME.reference]``,
``[joints.NAME.disturbance]``) are listed per kind as ``signal.<kind>``.
"""

from __future__ import annotations

from rtloop.config.schema import (
    ActuatorSettings,
    ControlSettings,
    JointLimits,
    JointSettings,
    TelemetrySettings,
)
from rtloop.control import ControllerSettings, RigControllerSettings, across_joints
from rtloop.control.signals import SignalSettings
from rtloop.errors import ConfigError
from rtloop.identify.config import IdentifySettings
from rtloop.settings.declare import key_reference
from rtloop.settings.driver_settings import DriverSettings
from rtloop.settings.registry import CONTROLLERS, DRIVERS, PLANTS, SIGNALS, KindError, Registry
from rtloop.settings.rig import JointWiring, RigSettings, TruthSettings
from rtloop.settings.run_settings import (
    CompanionSettings,
    OverrunSettings,
    RealtimeSettings,
    RunSettings,
)
from rtloop.system.security import CurveServer

# Where each family's kinds have their tables.
PREFIXES: tuple[tuple[Registry, str], ...] = (
    (PLANTS, "plant"), (DRIVERS, "driver"), (CONTROLLERS, "joints.NAME.controller"),
    (SIGNALS, "signal"))


def _builtin_tables() -> dict[str, type]:
    from emulator import cia402_drive, odrive
    from emulator.can_drive import DriveParams, DriveSetup
    from emulator.config import EmulatorSettings
    from emulator.daq_card import CardSettings
    from emulator.plant import PlantSettings

    plant, driver, controller, signal = (registry.tables(prefix) for registry, prefix in PREFIXES)
    across = {}  # a law across joints has its table in [controller], not in a joint's
    for name in list(controller):
        kind = name.split(".")[3]
        if across_joints(kind):
            across["controller." + name.split(".", 3)[3]] = controller.pop(name)
    return {
        "run": RunSettings, "run.realtime": RealtimeSettings, "run.overrun": OverrunSettings,
        "run.companion": CompanionSettings,
        "telemetry": TelemetrySettings, "control": ControlSettings,
        "control.curve": CurveServer,
        "plant": PlantSettings, **plant,
        "driver": DriverSettings, **driver,
        "rig": RigSettings, "rig.joints.NAME": JointWiring,
        "emulator": EmulatorSettings, "emulator.card": CardSettings,
        "emulator.truth": TruthSettings,
        "emulator.can": DriveParams, "emulator.can.joints.joint1": DriveSetup,
        "emulator.cia402": cia402_drive.DriveParams,
        "emulator.cia402.joints.NAME": cia402_drive.DriveSetup,
        "emulator.odrive": odrive.OdriveParams, "emulator.odrive.joints.NAME": odrive.AxisSetup,
        "controller": RigControllerSettings, **across,
        "joints.NAME": JointSettings, "joints.NAME.actuator": ActuatorSettings,
        "joints.NAME.limits": JointLimits,
        "joints.NAME.controller": ControllerSettings, **controller,
        "joints.NAME.reference": SignalSettings, **signal,
        "identify": IdentifySettings,
    }


TABLES: dict[str, type] = _builtin_tables()


def tables() -> tuple[dict[str, type], list[str]]:
    """The built-in tables and those of every installed plugin (loaded to read them), and a
    line for each plugin that could not be loaded."""
    found, problems = dict(TABLES), []
    for registry, prefix in PREFIXES:
        for name in registry.names():
            if name in registry.builtins:
                continue
            try:
                found.update(registry.tables(prefix, [name]))
            except KindError as exc:
                problems.append(f"the {registry.family} plugin {name!r} cannot be loaded: {exc}")
    return found, problems


def _kind_blocks(path: str) -> list[str]:
    """The key reference of the kind of import path ``path``, in whichever family it is one
    of; a ConfigError if it is a kind of none."""
    refusals = []
    for registry, prefix in PREFIXES:
        try:
            cls = registry.load(path)
        except KindError as exc:
            refusals.append(str(exc))
            continue
        found = registry.tables(prefix, [path])
        return [key_reference(n, c) for n, c in found.items()] or \
            [f"[{prefix}.{cls.kind}]\n# no keys"]
    raise ConfigError("rtloop settings", path, min(refusals, key=len))


def reference(names: list[str] | None = None) -> str:
    """The key reference of the tables ``names`` (all, the installed plugins' too, by default)
    as TOML, a blank line between them: each key at its default, its doc, bounds and choices
    as a comment. A name may be a kind's import path (``package.module:Class``): its tables.
    An unknown name raises KeyError with the known ones; so does a plugin named that cannot
    be loaded (all: it is said in a comment at the end)."""
    known, problems = tables()
    if not names:
        return "\n\n".join([key_reference(name, cls) for name, cls in known.items()]
                           + [f"# {problem}" for problem in problems])
    blocks = []
    for name in names:
        if ":" in name:
            blocks += _kind_blocks(name)
        elif name in known:
            blocks.append(key_reference(name, known[name]))
        else:
            raise KeyError(f"no declared table {name!r} (one of {', '.join(known)}"
                           + "".join(f"; {problem}" for problem in problems) + ")")
    return "\n\n".join(blocks)
