"""Controllers, chosen by ``kind``: one instance per joint in ``[joints.<name>.controller]``, or
one law across every joint in ``[controller]``.

Every kind is a subclass of :class:`rtloop.control.base.Controller` (a joint's law) or of
:class:`rtloop.control.base.JointsController` (a law across joints): the interface, its
defaults and the numeric parameter form that run-time changes load (see there), resolved by
the controllers' registry, :data:`rtloop.settings.registry.CONTROLLERS`: the built-ins,
installed plugins (entry-point group ``rtloop.controllers``) and import paths
``package.module:Class``.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator
from dataclasses import MISSING, dataclass
from typing import Any

from rtloop.control.base import Controller, JointsController
from rtloop.control.reference_model import InnerLoopSettings
from rtloop.settings.declare import Section, setting
from rtloop.settings.registry import CONTROLLERS, KindError

__all__ = ["Controller", "ControllerSettings", "JointsController", "RigControllerSettings",
           "across_joints", "make_controller", "make_rig_controller", "parse_controller",
           "parse_rig_controller", "check_design", "without_design"]

_designing = contextvars.ContextVar("designing", default=True)


@contextlib.contextmanager
def without_design() -> Iterator[None]:
    """Inside, a config is validated without the controllers' design (``encode``: the ZOH of
    the RAC's models, scipy), which :func:`rtloop.config.schema.check_designs` does after: so
    that ``rtloop run`` tries its ports on a checked config before the design work."""
    token = _designing.set(False)
    try:
        yield
    finally:
        _designing.reset(token)


def across_joints(kind: str) -> bool:
    """Whether ``kind`` is a law across every joint (declared in ``[controller]``)."""
    return issubclass(CONTROLLERS.load(kind), JointsController)


@dataclass(frozen=True, kw_only=True)
class ControllerSettings(InnerLoopSettings):
    """The ``[joints.<name>.controller]`` table's own keys: the inner loop's ``K``, ``K0``
    (:class:`rtloop.control.reference_model.InnerLoopSettings`) and the ``kind``, whose keys
    sit in the sub-table named after it (``[joints.<name>.controller.rac]``)."""

    kind: str = setting(MISSING, "the law; its keys: [joints.NAME.controller.<kind>]",
                        kinds=CONTROLLERS)


@dataclass(frozen=True, kw_only=True)
class RigControllerSettings:
    """``[controller]``: one law across every joint (then no ``[joints.<name>.controller]``);
    its keys sit in the sub-table named after its ``kind`` (``[controller.computed_torque]``)."""

    kind: str = setting(MISSING, "the law across joints; its keys: [controller.<kind>]",
                        kinds=CONTROLLERS)


def _check_sort(s: Section, across: bool) -> None:
    """A law of the other sort is told where it belongs."""
    raw = s.raw("kind", None)
    if not isinstance(raw, str):
        return
    try:
        other_sort = across_joints(raw) != across
    except KindError:
        return  # the registry's own message, when the kind is read
    if other_sort and across:
        raise s.error("kind", f"{raw!r} is one joint's law: [joints.NAME.controller] kind = "
                              f"{raw!r} (a [controller] table is a law across every joint)")
    if other_sort:
        raise s.error("kind", f"{raw!r} is a law across every joint: declare it once for the "
                              f"rig, [controller] kind = {raw!r}")


def _parse(s: Section, period: float, declared: type, joints: int | None) -> tuple[str, Any]:
    """A controller table of either sort: its kind, its params (the other kinds' sub-tables
    present are validated too), and its design checked (:func:`check_design`) unless inside
    :func:`without_design`."""
    _check_sort(s, across=joints is not None)
    kind, params = CONTROLLERS.choose(s, declared, period)
    s.finish()
    if _designing.get():
        check_design(kind, params, period, s, joints)
    return kind, params


def check_design(kind: str, params: Any, period: float, s: Section,
                 joints: int | None = None) -> None:
    """The design of controller ``kind`` from its validated ``params`` (``encode``: the ZOH,
    scipy), and a plugin's constructor (for ``joints`` joints of a law across joints; None:
    one joint's law; 0: not yet known): what raises is a ConfigError naming the table ``s``,
    and so is a design whose numbers are not finite."""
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
            if joints is None:
                cls(params, period)
            elif joints:
                cls(params, period, joints)


def parse_controller(s: Section, period: float) -> tuple[str, Any]:
    """Validate a joint's ``controller`` table: its ``kind``, shared keys and its sub-table."""
    return _parse(s, period, ControllerSettings, None)


def parse_rig_controller(s: Section, period: float, joints: int = 0) -> tuple[str, Any]:
    """Validate the ``[controller]`` table of a law across ``joints`` joints."""
    return _parse(s, period, RigControllerSettings, joints)


def make_controller(kind: str, params: Any, period: float) -> Controller:
    """The controller ``kind`` (as the config names it) built from its validated params."""
    cls = CONTROLLERS.load(kind)
    assert issubclass(cls, Controller)
    return cls(params, period)


def make_rig_controller(kind: str, params: Any, period: float, joints: int) -> JointsController:
    """The law across joints ``kind`` built from its validated params for ``joints`` joints."""
    cls = CONTROLLERS.load(kind)
    assert issubclass(cls, JointsController)
    return cls(params, period, joints)
