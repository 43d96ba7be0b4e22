"""Hardware abstraction: one protocol (:mod:`drivers.base`), one module per backend, chosen by
``[driver] kind`` (python-can style). Each backend's table is ``[driver.<kind>]``."""

from __future__ import annotations

from typing import Any

from drivers import can, daq, inprocess
from drivers.base import Driver, Sample
from rtloop.errors import ConfigError

# kind -> (parse(section) -> params, class(params, config))
_BACKENDS: dict[str, tuple[Any, Any]] = {
    "inprocess": (inprocess.parse, inprocess.InProcessDriver),
    "can": (can.parse, can.CanDriver),
    "daq": (daq.parse, daq.DaqDriver),
}

DRIVERS = {kind: parse for kind, (parse, _) in _BACKENDS.items()}


def make_driver(config: Any) -> Driver:
    """The driver of ``config.driver_kind`` (a validated :class:`rtloop.config.Config`), not
    opened yet. Lockstep with real hardware (:attr:`Driver.steppable` false) is a config error
    here, before any bus, card or socket is opened."""
    driver = _BACKENDS[config.driver_kind][1](config.driver, config)
    if config.run.clock == "lockstep" and not driver.steppable:
        raise ConfigError(config.file, "run.clock",
                          f'"lockstep" steps an emulator, but {driver.link()} is real hardware, '
                          'which cannot be stepped: use clock = "realtime"')
    return driver


__all__ = ["DRIVERS", "Driver", "Sample", "make_driver"]
