"""Hardware abstraction: one protocol (:mod:`drivers.base`), one module per backend, chosen by
``[driver] kind`` (python-can style). Each backend's table is ``[driver.<kind>]``."""

from __future__ import annotations

from typing import Any

from drivers import can, comedi, daq, inprocess
from drivers.base import Driver, Sample

# kind -> (parse(section) -> params, class(params, config))
_BACKENDS: dict[str, tuple[Any, Any]] = {
    "inprocess": (inprocess.parse, inprocess.InProcessDriver),
    "can": (can.parse, can.CanDriver),
    "daq": (daq.parse, daq.DaqDriver),
    "comedi": (comedi.parse, comedi.ComediDriver),
}

DRIVERS = {kind: parse for kind, (parse, _) in _BACKENDS.items()}


def steppable(kind: str) -> bool:
    """Whether the driver of ``kind`` talks to something the ``lockstep`` clock can step (an
    emulator); real hardware runs on its own time and is never stepped."""
    return getattr(_BACKENDS[kind][1], "steppable", True)


def make_driver(config: Any) -> Driver:
    """The driver of ``config.driver_kind`` (a validated :class:`rtloop.config.Config`)."""
    return _BACKENDS[config.driver_kind][1](config.driver, config)


__all__ = ["DRIVERS", "Driver", "Sample", "make_driver", "steppable"]
