"""The reference itself as the command, kind ``forward``: for an actuator that closes its own
position loop (a servo drive in cyclic synchronous position, an ODrive in position control), as
ros2_control's forward command controllers do. ``output`` is ``"position"``: the command is
nu_d in rad (the envelope keeps it within the joint's ``actuator.max`` and position limit); the
drive's loops do the rest (emulated: :mod:`emulator.drive`).
"""

from __future__ import annotations

from dataclasses import dataclass

from rtloop.control.base import Controller, ParameterLayout, choice
from rtloop.settings.declare import Section, read_settings, setting

OUTPUTS = ("position",)


@dataclass(frozen=True)
class ForwardParams:
    """``[controller.forward]``: the command interface the reference is forwarded to."""

    output: str = setting("position", "the command interface: the reference is a position",
                          choices=OUTPUTS)


def parse(s: Section, period: float) -> ForwardParams:
    t = s.section("forward")
    params = read_settings(ForwardParams, t)
    t.finish()
    return params


class ForwardController(Controller):
    """``command = nu_d``; ``desired`` is the reference."""

    kind = "forward"
    keys = ForwardParams
    parse = staticmethod(parse)
    command_interface = "position"

    @classmethod
    def output_interface(cls, params: ForwardParams) -> str:
        return params.output

    @classmethod
    def layout(cls, params: ForwardParams) -> ParameterLayout:
        return ParameterLayout(("output", 1))

    @classmethod
    def encode(cls, params: ForwardParams, period: float) -> list[float]:
        return [float(OUTPUTS.index(params.output))]

    @classmethod
    def decode(cls, fields: dict[str, list[float]]) -> ForwardParams:
        return ForwardParams(OUTPUTS[int(fields["output"][0])])

    def _load(self, fields: dict[str, list[float]]) -> None:
        choice(OUTPUTS, fields["output"][0], "output")

    def reset(self) -> None:
        self.desired = 0.0

    def step(self, reference: float, position: float, velocity: float) -> float:
        self.desired = reference
        return reference
