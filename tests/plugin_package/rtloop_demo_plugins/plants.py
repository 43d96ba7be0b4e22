"""A plant of one's own: a mass-spring-damper driven by a voltage."""

from __future__ import annotations

from dataclasses import dataclass

import rtloop


@dataclass(frozen=True)
class MassSpringDamperKeys:
    """``[plant.msd]``: m q'' = force_per_volt V - damping q' - stiffness q."""

    mass: float = rtloop.setting(0.5, "kg", gt=0.0)
    stiffness: float = rtloop.setting(20.0, "N/m", ge=0.0)
    damping: float = rtloop.setting(1.0, "N s/m", ge=0.0)
    force_per_volt: float = rtloop.setting(2.0, "N/V", gt=0.0)

    @property
    def dof(self) -> int:
        return 1


class MassSpringDamper(rtloop.Plant):
    """One mass, semi-implicit Euler at the physics step (deterministic: a lockstep run is
    reproducible to the bit)."""

    kind = "msd"
    keys = MassSpringDamperKeys

    def __init__(self, params, h):
        self.params, self.h, self.dof = params, h, 1
        self.reset()

    def reset(self):
        self.positions, self.velocities = [0.0], [0.0]

    def step(self, voltages, h):
        p = self.params
        q, w = self.positions[0], self.velocities[0]
        w += h * (p.force_per_volt * voltages[0] - p.damping * w - p.stiffness * q) / p.mass
        self.positions, self.velocities = [q + h * w], [w]
