"""Command interfaces: what a joint's actuator takes, each with its unit, the largest bound a
config may give it, the run log's column names and its safe value.

In the manner of ros2_control's command interfaces (hardware_interface's ``position``,
``velocity``, ``effort``): a joint's actuator declares the one it takes
(``[joints.<name>.actuator] command``), a controller the one it outputs, a driver those each
joint of its hardware accepts; the three must agree, at load. ``voltage`` is the default
everywhere (the paper's rig: a voltage amplifier behind a D/A), with today's column names.

The safe value is what the actuator is told when nothing else may be: 0 for an effort or a
speed (0 V, 0 A, 0 N m, 0 rad/s), the present position for a position command (hold it).
"""

from __future__ import annotations

from dataclasses import dataclass

from rtloop.settings.declare import MAX_POSITION, MAX_SPEED, MAX_VMAX


@dataclass(frozen=True)
class CommandInterface:
    """One command interface: its name, unit, the largest bound a config may give it."""

    name: str
    unit: str
    largest: float
    holds_position: bool = False  # its safe value is the present position, not 0

    @property
    def command_column(self) -> str:
        """The run log's column of the controller's command (``voltage_command``, ...)."""
        return f"{self.name}_command"

    @property
    def applied_column(self) -> str:
        """The run log's column of what the actuator was told after the envelope."""
        return f"{self.name}_applied"


VOLTAGE = "voltage"
INTERFACES: dict[str, CommandInterface] = {
    "voltage": CommandInterface("voltage", "V", MAX_VMAX),
    "current": CommandInterface("current", "A", 1000.0),
    "torque": CommandInterface("torque", "N m", 1e5),
    "velocity": CommandInterface("velocity", "rad/s", MAX_SPEED),
    "position": CommandInterface("position", "rad", MAX_POSITION, holds_position=True),
}
NAMES = tuple(INTERFACES)


def units(interface: str) -> dict[str, str]:
    """The units of a joint's command columns (``voltage_command``, ``voltage_applied``, and
    ``disturbance``, which enters in the command's unit)."""
    i = INTERFACES[interface]
    return {i.command_column: i.unit, "disturbance": i.unit, i.applied_column: i.unit}
