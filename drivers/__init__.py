"""Hardware abstraction: one protocol (:mod:`drivers.base`), one module per backend, chosen by
``[driver] kind`` (python-can style). Each backend's table is ``[driver.<kind>]``; the kinds
are resolved by the drivers' registry (:data:`rtloop.settings.registry.DRIVERS`: the built-ins,
installed plugins, import paths), which imports a backend only when a config names it, so that
a real card's backend imports without the emulator's physics (which the in-process backend
steps)."""

from __future__ import annotations

from typing import Any

from drivers.base import Driver, Sample


def make_driver(config: Any) -> Driver:
    """The driver of ``config.driver_kind`` (a validated :class:`rtloop.config.schema.Config`).
    A plugin's constructor that raises is a ConfigError naming ``driver.kind``."""
    from rtloop.settings.declare import Section
    from rtloop.settings.registry import DRIVERS

    cls = DRIVERS.load(config.driver_kind)
    with DRIVERS.guard(cls, Section({}, config.file, "driver"), "kind", "its constructor"):
        return cls(config.driver, config)


__all__ = ["Driver", "Sample", "make_driver"]
