"""Hardware abstraction: one protocol (:mod:`drivers.base`), one module per backend, chosen by
``[driver] kind`` (python-can style). Each backend's table is ``[driver.<kind>]``."""

from __future__ import annotations

from typing import Any

from drivers import can, daq, inprocess
from drivers.base import Driver, Sample

# kind -> (parse(section) -> params, class(params, config))
_BACKENDS: dict[str, tuple[Any, Any]] = {
    "inprocess": (inprocess.parse, inprocess.InProcessDriver),
    "can": (can.parse, can.CanDriver),
    "daq": (daq.parse, daq.DaqDriver),
}

DRIVERS = {kind: parse for kind, (parse, _) in _BACKENDS.items()}


def make_driver(config: Any) -> Driver:
    """The driver of ``config.driver_kind`` (a validated :class:`rtloop.config.Config`)."""
    return _BACKENDS[config.driver_kind][1](config.driver, config)


__all__ = ["DRIVERS", "Driver", "Sample", "make_driver"]
