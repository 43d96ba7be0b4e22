"""Controllers, one instance per joint, chosen by ``kind`` in ``[joints.<name>.controller]``.

Every kind is a subclass of :class:`rtloop.control.base.Controller` (the interface, its defaults
and the numeric parameter form that run-time changes load: see there), resolved by the
controllers' registry, :data:`rtloop.settings.registry.CONTROLLERS`: the built-ins, installed
plugins (entry-point group ``rtloop.controllers``) and import paths ``package.module:Class``.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass
from typing import Any

from rtloop.control.base import Controller
from rtloop.control.reference_model import InnerLoopSettings
from rtloop.settings.declare import Section, setting
from rtloop.settings.registry import CONTROLLERS

__all__ = ["Controller", "ControllerSettings", "make_controller", "parse_controller"]


@dataclass(frozen=True, kw_only=True)
class ControllerSettings(InnerLoopSettings):
    """The ``[joints.<name>.controller]`` table's own keys: the inner loop's ``K``, ``K0``
    (:class:`rtloop.control.reference_model.InnerLoopSettings`) and the ``kind``, whose keys
    sit in the sub-table named after it (``[joints.<name>.controller.rac]``)."""

    kind: str = setting(MISSING, "the law; its keys: [joints.NAME.controller.<kind>]",
                        kinds=CONTROLLERS)


def parse_controller(s: Section, period: float) -> tuple[str, Any]:
    """Validate a ``controller`` table: its ``kind``, shared keys and its own sub-table (the
    other kinds' sub-tables present are validated too). A plugin's parser, design work or
    constructor that raises is a ConfigError naming the table."""
    kind, params = CONTROLLERS.choose(s, ControllerSettings, period)
    s.finish()
    cls = CONTROLLERS.load(kind)
    with CONTROLLERS.guard(cls, s, cls.kind, "its design (encode)"):
        numbers = [float(x) for x in cls.encode(params, period)]
    # The design (ZOH, ...) of extreme but finite values can still overflow: refuse it here,
    # with the file and key, rather than when the loop builds the controller.
    if not all(math.isfinite(x) for x in numbers):
        raise s.error(cls.kind, "the controller designed from these values has non-finite "
                                "numbers (a gain too large?)")
    if not CONTROLLERS.is_builtin(cls):  # a plugin's constructor fails here, not in the loop
        with CONTROLLERS.guard(cls, s, "kind", "its constructor"):
            cls(params, period)
    return kind, params


def make_controller(kind: str, params: Any, period: float) -> Controller:
    """The controller ``kind`` (as the config names it) built from its validated params."""
    return CONTROLLERS.load(kind)(params, period)
