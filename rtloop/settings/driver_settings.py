"""``[driver] kind``: which backend talks to the rig, declared once.

Below the schema and the emulator alike: the schema (:mod:`rtloop.config.schema`) chooses the
backend of this kind from the registry (:mod:`drivers.registry`, whose kinds a test holds equal to
:data:`DRIVER_KINDS`), and the emulator, which may not import the drivers, reads the same key to
serve the card or the CAN drives.
"""

from __future__ import annotations

from dataclasses import dataclass

from rtloop.settings.declare import setting

# The registry's kinds, sorted as Section.choose lists them in its message.
DRIVER_KINDS = ("can", "canopen", "comedi", "daq", "inprocess")


@dataclass(frozen=True)
class DriverSettings:
    """``[driver]``: the backend's kind; its own keys are in ``[driver.<kind>]``."""

    kind: str = setting("inprocess", "the plant in this process, a card (daq: emulated, "
                                     "comedi: real), VESC drives (can), CiA 402 drives "
                                     "(canopen)",
                        choices=DRIVER_KINDS)
