"""The ``inprocess`` driver: the plant stepped in the controller's own process.

The fastest backend, for tuning and tests. Each ``write`` holds the voltages for one control
period and steps the plant (``emulator/plant.py``) ``physics_substeps`` times, the sensor chain
(``emulator/sensors.py``: potentiometer noise, 10 Hz RC filter, tacho, 12-bit A/D) with it;
``read`` returns what the sensors show. With ``[driver.inprocess.sensors] enabled = false`` it
reads the plant's true state. Time is the plant's simulated time, in either clock.

With ``[driver.inprocess.output] enabled = true`` each voltage also goes through the 12-bit D/A
and the PWM amplifier of the emulated card (:class:`emulator.daq_card.OutputStage`, the same
arithmetic as the ``daq`` driver and the card), so that a run matches the same run through the
emulator process to the bit. Off by default: the voltage reaches the plant as computed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from drivers.base import Driver, Sample, check_rails
from emulator.daq_card import OutputParams, OutputStage, parse_output
from emulator.plant import make_plant
from emulator.sensors import SensorChain, SensorParams, parse_sensors
from rtloop.settings import Section


@dataclass(frozen=True)
class InProcessParams:
    sensors: SensorParams
    output: OutputParams = OutputParams(enabled=False)


def parse(s: Section) -> InProcessParams:
    output = s.section("output")
    params = InProcessParams(parse_sensors(s.section("sensors")), parse_output(output, False))
    output.finish()
    s.finish()
    return params


class InProcessDriver(Driver):
    """Plant + sensor chain in this process; see the module docstring."""

    kind = "inprocess"

    def __init__(self, params: InProcessParams, config) -> None:
        self.params = params
        self.period = config.run.period
        self.substeps = config.physics_substeps
        self.h = self.period / self.substeps
        self.plant = make_plant(config.plant_kind, config.plant, self.h)
        self.sensors = SensorChain(params.sensors, self.plant.dof, self.h, config.run.seed)
        self.ticks = 0
        self.last_written: list[float] = [0.0] * self.plant.dof
        self.output = OutputStage(params.output) if params.output.enabled else None
        # The card's amplifier this path models saturates at its supply (on or off the stage).
        self._supply = [params.output.supply] * self.plant.dof

    def open(self) -> None:
        self.plant.reset()
        self.sensors.reset(self.plant.positions)
        self.ticks = 0

    def read(self) -> Sample:
        if self.params.sensors.enabled:
            adc, p = self.sensors.adc, self.params.sensors
            if adc.bits:  # SensorChain.measure(), its A/D codes converted once
                pot = [adc.to_raw(v) for v in self.sensors.pot_filtered]
                tacho = [adc.to_raw(v) for v in self.sensors.tacho]
                check_rails(pot, adc.maxdata, "potentiometer")
                check_rails(tacho, adc.maxdata, "tacho")
                positions = [(adc.to_phys(c) - p.pot_offset) / p.pot_gain for c in pot]
                velocities = [adc.to_phys(c) / p.tacho_gain for c in tacho]
            else:
                positions, velocities = self.sensors.measure()
        else:
            positions, velocities = list(self.plant.positions), list(self.plant.velocities)
        return Sample(self.ticks * self.period, positions, velocities)

    def voltage_bounds(self) -> list[float]:
        """The amplifier's supply of the output stage (``[driver.inprocess.output] supply``)."""
        return self._supply

    def write(self, voltages: Sequence[float]) -> None:
        self.last_written = list(voltages)
        if self.output is not None:
            voltages = [self.output.apply(v) for v in voltages]
        paths = self.plant.advance(voltages, self.h, self.substeps)
        if self.params.sensors.enabled:  # the chain after each physics step, in one call
            self.sensors.advance(paths, self.plant.velocities)
        self.ticks += 1

    def safe_stop(self) -> None:
        self.last_written = [0.0] * self.plant.dof
