"""The driver registry: ``[driver] kind`` -> the backend's parser and class (python-can style:
each backend owns its table ``[driver.<kind>]``). The schema (:mod:`rtloop.config`) reads
:data:`DRIVERS`; :func:`drivers.make_driver` builds from :data:`BACKENDS`. Importing this module
imports every backend, the in-process one (and so the emulator's physics) too, which is why the
package itself does not import it: ``import drivers.daq`` stays free of the emulator."""

from __future__ import annotations

from typing import Any

from drivers import can, daq, inprocess

# kind -> (parse(section) -> params, class(params, config))
BACKENDS: dict[str, tuple[Any, Any]] = {
    "inprocess": (inprocess.parse, inprocess.InProcessDriver),
    "can": (can.parse, can.CanDriver),
    "daq": (daq.parse, daq.DaqDriver),
}

DRIVERS = {kind: parse for kind, (parse, _) in BACKENDS.items()}
