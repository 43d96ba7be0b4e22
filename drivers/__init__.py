"""Hardware abstraction: one protocol (:mod:`drivers.base`), one module per backend, chosen by
``[driver] kind`` (python-can style). Each backend's table is ``[driver.<kind>]``; the registry
of them is :mod:`drivers.registry`, imported only when a driver is made, so that a real card's
backend imports without the emulator's physics (which the in-process backend steps)."""

from __future__ import annotations

from typing import Any

from drivers.base import Driver, Sample


def make_driver(config: Any) -> Driver:
    """The driver of ``config.driver_kind`` (a validated :class:`rtloop.config.schema.Config`)."""
    from drivers.registry import BACKENDS

    return BACKENDS[config.driver_kind][1](config.driver, config)


__all__ = ["Driver", "Sample", "make_driver"]
