"""Controller kind ``lqr``: a discrete linear-quadratic regulator designed from the plant
model, tracking the reference.

On the error state ``x = [q - r, q']`` of the model of :mod:`rtloop_lab.model` at the control
period, the gain ``K`` minimises ``sum x' Q x + R u^2`` with ``Q = diag(q_position,
q_velocity)``: ``P`` from the discrete algebraic Riccati equation
(``scipy.linalg.solve_discrete_are``), ``K = (R + B' P B)^-1 B' P A``. The command is
``u = -K x + (stiffness / gain) r``, the feedforward that holds the spring at r.

The weights are settings: ``rtloop set joints.NAME.controller.lqr.q_position=...`` re-designs
K outside the loop (``encode``) and the loop takes the new gains at a tick boundary, the state
kept (there is none but the last error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

import rtloop
from rtloop_lab.model import discrete

_MODEL = ("mass", "damping", "stiffness", "gain")
_WEIGHTS = ("q_position", "q_velocity", "r")


@dataclass(frozen=True)
class LqrKeys:
    """``[joints.NAME.controller.lqr]``: the model it is designed on, and the weights."""

    mass: float = rtloop.setting(1.0, "kg m^2, the model's", gt=0.0, le=1e6)
    damping: float = rtloop.setting(0.5, "N m s/rad, the model's", ge=0.0, le=1e6)
    stiffness: float = rtloop.setting(4.0, "N m/rad, the model's", ge=0.0, le=1e6)
    gain: float = rtloop.setting(1.0, "N m per V of the command, the model's", gt=0.0, le=1e6)
    q_position: float = rtloop.setting(100.0, "Q's weight on the position error (1/rad^2)",
                                       gt=0.0, le=1e9)
    q_velocity: float = rtloop.setting(1.0, "Q's weight on the velocity (s^2/rad^2)",
                                       ge=0.0, le=1e9)
    r: float = rtloop.setting(1.0, "R, the command's weight (1/V^2)", gt=0.0, le=1e9)


def design(params: LqrKeys, period: float) -> tuple[float, float]:
    """``K = [k1, k2]`` of the discrete LQR on the model at ``period``."""
    a, b = discrete(params.mass, params.damping, params.stiffness, params.gain, period)
    q = np.diag([params.q_position, params.q_velocity])
    r = np.array([[params.r]])
    p = solve_discrete_are(a, b, q, r)
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    return float(k[0, 0]), float(k[0, 1])


class Lqr(rtloop.Controller):
    """``u = -k1 (q - r) - k2 q' + (stiffness / gain) r``; see the module docstring."""

    kind = "lqr"
    keys = LqrKeys
    signal_names = ("k1", "k2")

    @classmethod
    def layout(cls, params: LqrKeys) -> rtloop.ParameterLayout:
        return rtloop.ParameterLayout(*((name, 1) for name in _MODEL + _WEIGHTS),
                                      ("k1", 1), ("k2", 1))

    @classmethod
    def encode(cls, params: LqrKeys, period: float) -> list[float]:
        return [*(getattr(params, n) for n in _MODEL + _WEIGHTS), *design(params, period)]

    @classmethod
    def decode(cls, fields: dict[str, list[float]]) -> LqrKeys:
        return LqrKeys(**{n: fields[n][0] for n in _MODEL + _WEIGHTS})

    def _load(self, fields: dict[str, list[float]]) -> None:
        self.k1, self.k2 = fields["k1"][0], fields["k2"][0]
        self.feedforward = fields["stiffness"][0] / fields["gain"][0]

    def reset(self) -> None:
        self.desired = 0.0

    def step(self, reference: float, position: float, velocity: float) -> float:
        self.desired = reference
        return (-self.k1 * (position - reference) - self.k2 * velocity
                + self.feedforward * reference)

    def signals(self) -> tuple[float, ...]:
        return (self.k1, self.k2)
