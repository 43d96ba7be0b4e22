"""The driver registry: ``[driver] kind`` -> the backend's parser and class (python-can style:
each backend owns its table ``[driver.<kind>]``). The schema (:mod:`rtloop.config.schema`) reads
:data:`DRIVERS` and :func:`check_clock`; :func:`drivers.make_driver` builds from
:data:`BACKENDS`. Importing this module imports every backend, the in-process one (and so the
emulator's physics) too, which is why the package itself does not import it: ``import
drivers.daq`` stays free of the emulator."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from drivers import can, comedi, daq, inprocess
from rtloop.errors import ConfigError

# kind -> (parse(section) -> params, class(params, config))
BACKENDS: dict[str, tuple[Any, Any]] = {
    "inprocess": (inprocess.parse, inprocess.InProcessDriver),
    "can": (can.parse, can.CanDriver),
    "daq": (daq.parse, daq.DaqDriver),
    "comedi": (comedi.parse, comedi.ComediDriver),
}

DRIVERS = {kind: parse for kind, (parse, _) in BACKENDS.items()}


def steppable(kind: str, params: Any = None) -> bool:
    """Whether the driver of ``kind`` with these parsed ``params`` talks to something the
    ``lockstep`` clock can step (an emulator, an in-process plant). The params answer where it
    depends on the config (``CanParams.steppable``: the bus's interface), else the driver class
    (``Driver.steppable``; a real card's driver sets it False)."""
    own = getattr(params, "steppable", None)
    if isinstance(own, bool):
        return own
    value = getattr(BACKENDS[kind][1], "steppable", True)
    return value if isinstance(value, bool) else True


def reports_si(kind: str, params: Any = None) -> bool:
    """Whether the driver of ``kind`` reads SI positions and velocities from its device, not
    through the rig's sensor chain (:attr:`drivers.base.Driver.reports_si`; the params answer
    where it depends on the config)."""
    own = getattr(params, "reports_si", None)
    if isinstance(own, bool):
        return own
    return bool(getattr(BACKENDS[kind][1], "reports_si", False))


def needs_plant(kind: str, params: Any = None) -> bool:
    """Whether a config with the driver of ``kind`` has a ``[plant]``
    (:attr:`drivers.base.Driver.needs_plant`; the params answer where it depends on the
    config)."""
    own = getattr(params, "needs_plant", None)
    if isinstance(own, bool):
        return own
    return bool(getattr(BACKENDS[kind][1], "needs_plant", True))


def command_interfaces(kind: str, params: Any, joints: Sequence[str]) -> list[tuple[str, ...]]:
    """Per joint, the command interfaces the driver of ``kind`` with these parsed ``params``
    accepts (:meth:`drivers.base.Driver.joint_interfaces`)."""
    return BACKENDS[kind][1].joint_interfaces(params, joints)


def check_clock(kind: str, params: Any, clock: str, file: str) -> None:
    """Lockstep with real hardware is a config error (``run.clock``, exit 2): checked where the
    config is built, before any bus, card or socket is opened."""
    if clock == "lockstep" and not steppable(kind, params):
        link = getattr(params, "link", None) or f"the {kind} driver's hardware"
        raise ConfigError(file, "run.clock", f'"lockstep" steps an emulator, but {link} is real '
                                             'hardware, which cannot be stepped: use clock = '
                                             '"realtime" (or --clock realtime)')
