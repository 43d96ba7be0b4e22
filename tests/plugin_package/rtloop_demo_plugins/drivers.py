"""A driver of one's own: a servo that simulates itself (no plant of rtloop's)."""

from __future__ import annotations

from dataclasses import dataclass

import rtloop


@dataclass(frozen=True)
class LoopbackServoKeys:
    """``[driver.loopback_servo]``: the servo's own physics, q'' = gain V - damping q'."""

    gain: float = rtloop.setting(5.0, "rad/s^2 per V", gt=0.0)
    damping: float = rtloop.setting(2.0, "1/s", ge=0.0)
    max_volts: float = rtloop.setting(24.0, "V: what its supply can apply", gt=0.0)


class LoopbackServo(rtloop.Driver):
    """Each write holds the voltages for one period and steps the servo's model (exact for
    the damping, semi-implicit); read returns its state."""

    kind = "loopback_servo"
    keys = LoopbackServoKeys

    def __init__(self, params, config):
        self.params = params
        self.period = config.run.period
        self.dof = len(config.joints)
        self.opened = False
        self.written: list[list[float]] = []

    def open(self):
        self.time = 0.0
        self.positions = [0.0] * self.dof
        self.velocities = [0.0] * self.dof
        self.opened = True

    def read(self):
        return rtloop.Sample(self.time, list(self.positions), list(self.velocities))

    def write(self, voltages):
        p, h = self.params, self.period
        self.written.append(list(voltages))
        for j, v in enumerate(voltages):
            self.velocities[j] += h * (p.gain * v - p.damping * self.velocities[j])
            self.positions[j] += h * self.velocities[j]
        self.time += h

    def voltage_bounds(self):
        return [self.params.max_volts] * self.dof

    def safe_stop(self):
        self.written.append([0.0] * self.dof)
        return None
