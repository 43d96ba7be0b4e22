"""Controllers, one instance per joint, chosen by ``kind`` in ``[joints.<name>.controller]``.

Every kind is a subclass of :class:`rtloop.control.base.Controller` (the interface, its defaults
and the numeric parameter form that run-time changes load: see there), registered below with
the parser of its table.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import MISSING, dataclass
from typing import Any

from rtloop.control import inner_loop, pd, pid, rac
from rtloop.control.base import Controller
from rtloop.control.reference_model import InnerLoopSettings
from rtloop.settings.declare import Section, read_setting, setting

__all__ = ["CONTROLLERS", "Controller", "ControllerSettings", "make_controller",
           "parse_controller"]

# kind -> (parse(section, period) -> params, the Controller subclass built from them)
CONTROLLERS: dict[str, tuple[Callable[[Section, float], Any], type[Controller]]] = {
    "rac": (rac.parse, rac.RobustAdaptiveController),
    "without_rac": (inner_loop.parse, inner_loop.InnerLoopController),
    "pid": (pid.parse_pid, pid.PidController),
    "pd_gravity": (pid.parse_pd_gravity, pid.PdGravityController),
    "pd": (pd.parse, pd.PdRegulator),  # the identification experiment's regulator
}




@dataclass(frozen=True, kw_only=True)
class ControllerSettings(InnerLoopSettings):
    """The ``[joints.<name>.controller]`` table's own keys: the inner loop's ``K``, ``K0``
    (:class:`rtloop.control.reference_model.InnerLoopSettings`) and the ``kind``, whose keys
    sit in the sub-table named after it (``[joints.<name>.controller.rac]``)."""

    kind: str = setting(MISSING, "the law; its keys: [joints.NAME.controller.<kind>]",
                        choices=sorted(CONTROLLERS))


def parse_controller(s: Section, period: float) -> tuple[str, Any]:
    """Validate a ``controller`` table: its ``kind``, shared keys and its own sub-table."""
    kind = read_setting(ControllerSettings, s, "kind")
    for other, (parse, _) in CONTROLLERS.items():  # validate the other kinds' tables too
        if other != kind and s.has(other):
            parse(s, period)
    params = CONTROLLERS[kind][0](s, period)
    s.finish()
    # The design (ZOH, ...) of extreme but finite values can still overflow: refuse it here,
    # with the file and key, rather than when the loop builds the controller.
    if not all(math.isfinite(x) for x in CONTROLLERS[kind][1].encode(params, period)):
        raise s.error(kind, "the controller designed from these values has non-finite numbers "
                            "(a gain too large?)")
    return kind, params


def make_controller(kind: str, params: Any, period: float) -> Controller:
    return CONTROLLERS[kind][1](params, period)
