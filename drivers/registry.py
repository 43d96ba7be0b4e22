"""What the schema asks of a driver kind before anything is opened: whether its hardware can be
stepped (:func:`steppable`), and the refusal of the ``lockstep`` clock with real hardware
(:func:`check_clock`). The kinds themselves are resolved by the drivers' registry,
:data:`rtloop.settings.registry.DRIVERS` (built-ins, installed plugins, import paths), which
imports a backend only when a config names it: ``import drivers.daq`` stays free of the
emulator's physics, which the in-process backend steps."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from rtloop.errors import ConfigError
from rtloop.settings.registry import DRIVERS


def steppable(kind: str, params: Any = None) -> bool:
    """Whether the driver of ``kind`` with these parsed ``params`` talks to something the
    ``lockstep`` clock can step (an emulator, an in-process plant). The params answer where it
    depends on the config (``CanParams.steppable``: the bus's interface), else the driver class
    (``Driver.steppable``; a real card's driver sets it False)."""
    own = getattr(params, "steppable", None)
    if isinstance(own, bool):
        return own
    value = getattr(DRIVERS.load(kind), "steppable", True)
    return value if isinstance(value, bool) else True


def reports_si(kind: str, params: Any = None) -> bool:
    """Whether the driver of ``kind`` reads SI positions and velocities from its device, not
    through the rig's sensor chain (:attr:`drivers.base.Driver.reports_si`; the params answer
    where it depends on the config)."""
    own = getattr(params, "reports_si", None)
    if isinstance(own, bool):
        return own
    return bool(DRIVERS.load(kind).reports_si)


def needs_plant(kind: str, params: Any = None) -> bool:
    """Whether a config with the driver of ``kind`` has a ``[plant]``
    (:attr:`drivers.base.Driver.needs_plant`; the params answer where it depends on the
    config)."""
    own = getattr(params, "needs_plant", None)
    if isinstance(own, bool):
        return own
    return bool(DRIVERS.load(kind).needs_plant)


def command_interfaces(kind: str, params: Any, joints: Sequence[str]) -> list[tuple[str, ...]]:
    """Per joint, the command interfaces the driver of ``kind`` with these parsed ``params``
    accepts (:meth:`drivers.base.Driver.joint_interfaces`)."""
    return DRIVERS.load(kind).joint_interfaces(params, joints)


def interface_key(kind: str, joint: str) -> str:
    """The key that decides joint ``joint``'s command interfaces under the driver ``kind``."""
    return DRIVERS.load(kind).interface_key(joint)


def check_clock(kind: str, params: Any, clock: str, file: str) -> None:
    """Lockstep with real hardware is a config error (``run.clock``, exit 2): checked where the
    config is built, before any bus, card or socket is opened."""
    if clock == "lockstep" and not steppable(kind, params):
        link = getattr(params, "link", None) or f"the {kind} driver's hardware"
        raise ConfigError(file, "run.clock", f'"lockstep" steps an emulator, but {link} is real '
                                             'hardware, which cannot be stepped: use clock = '
                                             '"realtime" (or --clock realtime)')
