"""``[driver] kind``: which backend talks to the rig, declared once.

Below the schema and the emulator alike: the schema (:mod:`rtloop.config.schema`) resolves the
kind through the drivers' registry (:data:`rtloop.settings.registry.DRIVERS`: the built-ins,
installed plugins, an import path), and the emulator, which may not import the drivers, reads
the same key as a string to serve the card or the CAN drives.
"""

from __future__ import annotations

from dataclasses import dataclass

from rtloop.settings.declare import setting
from rtloop.settings.registry import DRIVERS


@dataclass(frozen=True)
class DriverSettings:
    """``[driver]``: the backend's kind; its own keys are in ``[driver.<kind>]``."""

    kind: str = setting("inprocess", "the plant in this process, a card (daq: emulated, "
                                     "comedi: real), VESC drives (can), CiA 402 drives "
                                     "(canopen), ODrive axes (odrive)",
                        kinds=DRIVERS)
