"""Plant kind ``lab_msd``: the mass-spring-damper of :mod:`rtloop_lab.model`, stepped by its
exact ZOH at the physics step (a lockstep run is reproducible to the bit)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import rtloop
from rtloop_lab.model import discrete


@dataclass(frozen=True)
class MassSpringDamperKeys:
    """``[plant.lab_msd]``: ``m q'' + c q' + k q = gain u``, u the joint's command."""

    mass: float = rtloop.setting(1.0, "kg m^2", gt=0.0, le=1e6)
    damping: float = rtloop.setting(0.5, "N m s/rad", ge=0.0, le=1e6)
    stiffness: float = rtloop.setting(4.0, "N m/rad", ge=0.0, le=1e6)
    gain: float = rtloop.setting(1.0, "N m per unit of the command (V)", gt=0.0, le=1e6)

    @property
    def dof(self) -> int:
        return 1


class MassSpringDamper(rtloop.Plant):
    """One mass on a spring and a damper; state ``[q, q']``."""

    kind = "lab_msd"
    keys = MassSpringDamperKeys

    def __init__(self, params: MassSpringDamperKeys, h: float) -> None:
        self.params, self.h, self.dof = params, h, 1
        ad, bd = discrete(params.mass, params.damping, params.stiffness, params.gain, h)
        self._a = [[float(v) for v in row] for row in ad]
        self._b = [float(v) for v in bd[:, 0]]
        self.reset()

    def reset(self) -> None:
        self.positions, self.velocities = [0.0], [0.0]

    def step(self, voltages: Sequence[float], h: float) -> None:
        (a11, a12), (a21, a22) = self._a
        b1, b2 = self._b
        q, w, u = self.positions[0], self.velocities[0], voltages[0]
        self.positions = [a11 * q + a12 * w + b1 * u]
        self.velocities = [a21 * q + a22 * w + b2 * u]
