"""An emulated drive between each joint's command and the plant: a command of any interface
(:mod:`rtloop.settings.interfaces`) in, one control period of the rig's physics out.

Per joint, as a servo drive closes its loops (CiA 402's cyclic synchronous modes, an ODrive's
controller modes), each at the physics step:

- ``voltage``: the volts reach the motor as they are (the plant's own input);
- ``torque``, ``current``: an ideal current loop, ``tau = Kt i`` on the joint side
  (``Kt = Km / r``): the motor has the current the command asks, whatever its winding's voltage
  (:meth:`emulator.plant.Plant.advance_torques`);
- ``velocity``: a PI on the velocity error makes the torque, ``tau = kp e + ki int(e)``, its gains
  placing the loop's double pole at ``2 pi velocity_loop_hz`` on the joint's inertia at rest:
  ``kp = 2 w J - b``, ``ki = w^2 J`` (the loop ``J s^2 + (kp + b) s + ki``);
- ``position``: a P around that velocity loop, ``velocity = 2 pi position_loop_hz (q* - q)``.

:class:`Drive` is the whole of it for one plant: the in-process driver steps it, and an emulated
drive on a bus (CiA 402, ODrive) can step it the same way with the command its protocol brings
(its ``torques`` after each period: the torque each joint's current loop made, for a drive's
current limit or its following-error check); a drive that changes its mode of operation builds a
new :class:`Drive` over the same plant (its loops start afresh, as a real drive's do). A rig of
voltage joints only is the plant's own :meth:`~emulator.plant.Plant.advance`, unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from emulator.plant import Plant


class Drive:
    """The emulated drives of every joint of ``plant`` (see the module docstring).

    ``interfaces``: each joint's command interface, in joint order; ``h``: the physics step,
    ``substeps`` of them a control period. Raises ValueError for an interface the plant cannot
    be driven by."""

    def __init__(self, plant: Plant, interfaces: Sequence[str], h: float, substeps: int,
                 velocity_loop_hz: float = 20.0, position_loop_hz: float = 4.0) -> None:
        if len(interfaces) != plant.dof:
            raise ValueError(f"{len(interfaces)} command interfaces for {plant.dof} joint(s)")
        for interface in interfaces:
            if interface not in plant.command_interfaces:
                raise ValueError(f"the {type(plant).__name__} is driven by "
                                 f"{', '.join(plant.command_interfaces)}, not {interface}")
        self.plant, self.interfaces = plant, tuple(interfaces)
        self.h, self.substeps = h, substeps
        self.voltage_only = all(i == "voltage" for i in interfaces)
        self.torque = [i != "voltage" for i in interfaces]
        n = plant.dof
        # N m per unit of command, for the joints the current loop drives directly
        self.scale = [1.0] * n
        if "current" in interfaces:
            kt = plant.torque_constants()
            self.scale = [k if i == "current" else 1.0 for k, i in zip(kt, interfaces)]
        self.looped = [j for j, i in enumerate(interfaces) if i in ("velocity", "position")]
        self.kp = [0.0] * n
        self.ki = [0.0] * n
        self.position_gain = 2.0 * math.pi * position_loop_hz
        if self.looped:
            w = 2.0 * math.pi * velocity_loop_hz
            inertia, damping = plant.rest_inertias(), plant.mechanical_damping()
            for j in self.looped:
                self.kp[j] = max(0.0, 2.0 * w * inertia[j] - damping[j])
                self.ki[j] = w * w * inertia[j]
        self.reset()

    def reset(self) -> None:
        """The loops' integrators at 0 (with the plant's reset)."""
        self.integrals = [0.0] * self.plant.dof
        self.torques = [0.0] * self.plant.dof

    def advance(self, commands: Sequence[float]) -> list[list[float]]:
        """One control period with each joint's command held; each joint's positions after
        each physics step (as :meth:`emulator.plant.Plant.advance`)."""
        plant, h, substeps = self.plant, self.h, self.substeps
        if self.voltage_only:
            return plant.advance(commands, h, substeps)
        inputs = [c * s for c, s in zip(commands, self.scale)]
        if not self.looped:
            self.torques = [u if t else 0.0 for u, t in zip(inputs, self.torque)]
            return plant.advance_torques(inputs, self.torque, h, substeps)
        paths: list[list[float]] = [[] for _ in range(plant.dof)]
        kp, ki, integrals, gain = self.kp, self.ki, self.integrals, self.position_gain
        for _ in range(substeps):
            for j in self.looped:
                target = commands[j] if self.interfaces[j] == "velocity" \
                    else gain * (commands[j] - plant.positions[j])
                e = target - plant.velocities[j]
                inputs[j] = kp[j] * e + integrals[j]
                integrals[j] += h * ki[j] * e
            for path, step in zip(paths, plant.advance_torques(inputs, self.torque, h, 1)):
                path += step
        self.torques = [u if t else 0.0 for u, t in zip(inputs, self.torque)]
        return paths
