"""Controllers, chosen by ``kind``: one instance per joint (``[joints.<name>.controller]``), or
one across every joint of the rig (``[controller]``, and then no joint has a controller table).

Every kind is a subclass of :class:`rtloop.control.base.Controller` (a joint's law) or of
:class:`rtloop.control.base.JointsController` (a law across joints): the interface, its
defaults and the numeric parameter form that run-time changes load (see there), registered
below with the parser of its table.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import MISSING, dataclass
from typing import Any

from rtloop.control import computed_torque, forward, inner_loop, pd, pid, rac
from rtloop.control.base import Controller, JointsController, Parameterised
from rtloop.control.reference_model import InnerLoopSettings
from rtloop.settings.declare import Section, read_setting, setting

__all__ = ["CONTROLLERS", "Controller", "ControllerSettings", "JointsController",
           "RigControllerSettings", "across_joints", "make_controller", "make_rig_controller",
           "parse_controller", "parse_rig_controller"]

# kind -> (parse(section, period) -> params, the class built from them: a Controller subclass,
# one per joint, or a JointsController subclass, one for the rig)
CONTROLLERS: dict[str, tuple[Callable[[Section, float], Any], type[Parameterised]]] = {
    "rac": (rac.parse, rac.RobustAdaptiveController),
    "without_rac": (inner_loop.parse, inner_loop.InnerLoopController),
    "pid": (pid.parse_pid, pid.PidController),
    "pd_gravity": (pid.parse_pd_gravity, pid.PdGravityController),
    "pd": (pd.parse, pd.PdRegulator),  # the identification experiment's regulator
    "forward": (forward.parse, forward.ForwardController),  # for a drive's own position loop
    "computed_torque": (computed_torque.parse, computed_torque.ComputedTorqueController),
}


def across_joints(kind: str) -> bool:
    """Whether ``kind`` is a law across every joint (declared in ``[controller]``)."""
    return issubclass(CONTROLLERS[kind][1], JointsController)


@dataclass(frozen=True, kw_only=True)
class ControllerSettings(InnerLoopSettings):
    """The ``[joints.<name>.controller]`` table's own keys: the inner loop's ``K``, ``K0``
    (:class:`rtloop.control.reference_model.InnerLoopSettings`) and the ``kind``, whose keys
    sit in the sub-table named after it (``[joints.<name>.controller.rac]``)."""

    kind: str = setting(MISSING, "the law; its keys: [joints.NAME.controller.<kind>]",
                        choices=sorted(k for k in CONTROLLERS if not across_joints(k)))


@dataclass(frozen=True, kw_only=True)
class RigControllerSettings:
    """``[controller]``: one law across every joint (then no ``[joints.<name>.controller]``);
    its keys sit in the sub-table named after its ``kind`` (``[controller.computed_torque]``)."""

    kind: str = setting(MISSING, "the law across joints; its keys: [controller.<kind>]",
                        choices=sorted(k for k in CONTROLLERS if across_joints(k)))


def _read_kind(s: Section, cls: type, across: bool) -> str:
    """The ``kind`` of a controller table; a law of the other sort is told where it belongs."""
    raw = s.raw("kind", None)
    if isinstance(raw, str) and raw in CONTROLLERS and across_joints(raw) != across:
        if across:
            raise s.error("kind", f"{raw!r} is one joint's law: [joints.NAME.controller] kind = "
                                  f"{raw!r} (a [controller] table is a law across every joint)")
        raise s.error("kind", f"{raw!r} is a law across every joint: declare it once for the "
                              f"rig, [controller] kind = {raw!r}")
    return read_setting(cls, s, "kind")


def _parse(s: Section, period: float, kind: str, across: bool) -> Any:
    for other, (parse, _) in CONTROLLERS.items():  # validate the other kinds' tables too
        if other != kind and across_joints(other) == across and s.has(other):
            parse(s, period)
    params = CONTROLLERS[kind][0](s, period)
    s.finish()
    # The design (ZOH, ...) of extreme but finite values can still overflow: refuse it here,
    # with the file and key, rather than when the loop builds the controller.
    if not all(math.isfinite(x) for x in CONTROLLERS[kind][1].encode(params, period)):
        raise s.error(kind, "the controller designed from these values has non-finite numbers "
                            "(a gain too large?)")
    return params


def parse_controller(s: Section, period: float) -> tuple[str, Any]:
    """Validate a joint's ``controller`` table: its ``kind``, shared keys and its sub-table."""
    kind = _read_kind(s, ControllerSettings, across=False)
    return kind, _parse(s, period, kind, across=False)


def parse_rig_controller(s: Section, period: float) -> tuple[str, Any]:
    """Validate the ``[controller]`` table of a law across joints: ``kind`` and its sub-table."""
    kind = _read_kind(s, RigControllerSettings, across=True)
    return kind, _parse(s, period, kind, across=True)


def make_controller(kind: str, params: Any, period: float) -> Controller:
    cls = CONTROLLERS[kind][1]
    assert issubclass(cls, Controller)
    return cls(params, period)


def make_rig_controller(kind: str, params: Any, period: float, joints: int) -> JointsController:
    cls = CONTROLLERS[kind][1]
    assert issubclass(cls, JointsController)
    return cls(params, period, joints)
