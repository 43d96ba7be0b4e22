"""The paper's comparison, "without RAC": the inner state feedback (13) alone on the reference.

``V = -K x + K0 nu_d`` (nu = nu_d, aleph = 0). The reference model (15)-(16) still runs, started
at the measured state, so that the error against the desired output yd is reported exactly as
for the RAC.
"""

from __future__ import annotations

from dataclasses import dataclass

from rtloop.control.base import Controller, ParameterLayout
from rtloop.control.reference_model import (
    InnerLoopGains,
    ReferenceModel,
    reference_model_coefficients,
)
from rtloop.settings.declare import Section


@dataclass(frozen=True)
class InnerLoopParams:
    """``K`` and ``K0``: nothing else."""

    gains: InnerLoopGains


def parse(s: Section, period: float) -> InnerLoopParams:
    params = InnerLoopParams(InnerLoopGains.parse(s))
    s.section("without_rac").finish()  # no parameters of its own
    return params


class InnerLoopController(Controller):
    """Eq. (13) with nu = nu_d."""

    kind = "without_rac"
    parse = staticmethod(parse)
    signal_names = ("desired_velocity", "xi", "xi_dot", "aleph", "nu")

    def __init__(self, params: InnerLoopParams, period: float) -> None:
        self.reference_model = ReferenceModel(params.gains, period)
        super().__init__(params, period)

    @classmethod
    def layout(cls, params: InnerLoopParams) -> ParameterLayout:
        return ParameterLayout(("K", 3), ("reference_model", 6))

    @classmethod
    def encode(cls, params: InnerLoopParams, period: float) -> list[float]:
        g = params.gains
        return [g.k1, g.k2, g.k0, *reference_model_coefficients(g, period)]

    @classmethod
    def decode(cls, fields: dict[str, list[float]]) -> InnerLoopParams:
        return InnerLoopParams(InnerLoopGains(*fields["K"]))

    def _load(self, fields: dict[str, list[float]]) -> None:
        self.gains = InnerLoopGains(*fields["K"])
        self.reference_model.load(self.gains, fields["reference_model"])

    def reset(self) -> None:
        self.reference_model.reset()
        self.desired = self.desired_velocity = 0.0
        self.xi = self.xi_dot = 0.0
        self.nu = self.voltage = 0.0

    def step(self, reference: float, position: float, velocity: float) -> float:
        model = self.reference_model
        if not model.started:
            model.start(position, velocity)
        self.desired, self.desired_velocity = model.position, model.velocity
        self.xi, self.xi_dot = position - model.position, velocity - model.velocity
        self.nu = reference
        self.voltage = self.gains.voltage(position, velocity, reference)
        model.advance(reference)
        return self.voltage

    def signals(self) -> tuple[float, ...]:
        return (self.desired_velocity, self.xi, self.xi_dot, 0.0, self.nu)
