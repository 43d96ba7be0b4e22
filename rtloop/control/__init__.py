"""Controllers, one instance per joint, chosen by ``kind`` in ``[joints.<name>.controller]``.

Every controller is pure computation (no I/O, no clock, no globals) with the same small interface:

- ``step(reference, position, velocity) -> voltage``: one tick; nu_d and the measured q, q' in,
  the voltage command out (before the loop's disturbance and clamp);
- ``desired``: the desired output yd of the tick just computed (its reference model's);
- ``signal_names`` and ``signals()``: every internal signal of that tick, for the run log;
- ``reset()``: back to the state before the first tick;
- ``adopt_state(old)``: take over the state of ``old`` (same kind), so a run can go on with
  new parameters built off the loop thread;
- optionally ``saturation(excess)``: told after the loop's clamp how many volts it cut off this
  tick's request (0 when none), for anti-windup.
"""

from __future__ import annotations

from typing import Any, Protocol

from rtloop.control import inner_loop, pd, pid, rac
from rtloop.settings import Section


class Controller(Protocol):
    kind: str
    signal_names: tuple[str, ...]
    desired: float

    def reset(self) -> None: ...

    def adopt_state(self, old: Controller) -> None: ...

    def step(self, reference: float, position: float, velocity: float) -> float: ...

    def signals(self) -> tuple[float, ...]: ...


# kind -> (parse(section, period) -> params, class(params, period))
CONTROLLERS: dict[str, tuple[Any, Any]] = {
    "rac": (rac.parse, rac.RobustAdaptiveController),
    "without_rac": (inner_loop.parse, inner_loop.InnerLoopController),
    "pid": (pid.parse_pid, pid.PidController),
    "pd_gravity": (pid.parse_pd_gravity, pid.PidController),
    "pd": (pd.parse, pd.PdRegulator),  # the identification experiment's regulator
}


def parse_controller(s: Section, period: float) -> tuple[str, Any]:
    """Validate a ``controller`` table: its ``kind``, shared keys and its own sub-table."""
    kind = s.string("kind", choices=sorted(CONTROLLERS))
    for other, (parse, _) in CONTROLLERS.items():  # validate the other kinds' tables too
        if other != kind and s.has(other):
            parse(s, period)
    params = CONTROLLERS[kind][0](s, period)
    s.finish()
    return kind, params


def make_controller(kind: str, params: Any, period: float) -> Controller:
    return CONTROLLERS[kind][1](params, period)
