"""The ``inprocess`` driver: the plant stepped in the controller's own process.

The fastest backend, for tuning and tests. Each ``write`` holds the voltages for one control
period and steps the plant (``emulator/plant.py``) ``physics_substeps`` times, the sensor chain
(``emulator/sensors.py``: potentiometer noise, 10 Hz RC filter, tacho) with it; ``read`` returns
what the A/D shows, converted with the rig table's calibration as the ``daq`` driver converts
(comedi's ``to_phys`` on each joint's range, then ``pot_gain``/``pot_offset``/``tacho_gain``).
The sensors, A/D, D/A and amplifier are the rig table's (``[rig]``, :mod:`rtloop.settings.rig`), so
this path and the emulator process model one rig; ``[emulator.truth]`` makes the modelled hardware
differ from the calibration on purpose here as there. With
``[driver.inprocess.sensors] enabled = false`` it reads the plant's true state. Time is the plant's
simulated time, in either clock.

With ``[driver.inprocess.output] enabled = true`` each voltage also goes through the 12-bit D/A
and the PWM amplifier of the emulated card (:class:`emulator.daq_card.OutputStage`: the D/A code
from the calibration, the motor's voltage from the true amplifier), so that a run matches the
same run through the emulator process to the bit. Off by default: the voltage reaches the plant
as computed (and ``[emulator.truth]`` may then not change the amplifier).

A joint whose actuator takes another command interface (``[joints.<name>.actuator]``: current,
torque, velocity, position) is driven through the emulated drive of :mod:`emulator.drive` (an
ideal current loop, the velocity and position loops of ``[plant]``), never through the card's
D/A; the plant must model the joint's motor (the arm: its ``plant_interfaces``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from drivers.base import Driver, Sample, check_rails
from emulator.drive import Drive
from emulator.output import OutputStage, output_params
from emulator.plant import make_plant
from emulator.sensors import Adc, SensorChain, ai_ranges, check_ranges, sensor_params
from rtloop.errors import ConfigError
from rtloop.settings.declare import Section, read_setting, setting
from rtloop.settings.interfaces import INTERFACES, NAMES, VOLTAGE
from rtloop.settings.rig import motor_bound
from rtloop.wire.daq import (
    amplifier_output,
    comedi_from_phys,
    comedi_to_phys,
    dac_code,
    dac_output,
)

# Keys of the rig table: refused here, with where they are read.
_MOVED = ("pot_gain", "pot_offset", "pot_noise", "filter_hz", "tacho_gain", "tacho_noise",
          "tacho_ripple", "tacho_ripple_cycles", "bits", "adc_range", "da_bits", "da_range",
          "supply", "amplifier_gain", "amplifier_offset")
_AMPLIFIER_KEYS = ("amplifier_gain", "amplifier_offset", "supply", "dead_band")


@dataclass(frozen=True)
class InProcessSensors:
    """``[driver.inprocess.sensors]``: the rig's sensor chain, or the plant's true state."""

    enabled: bool = setting(True, "the rig's sensors and A/D; false: the plant's true "
                                  "state")


@dataclass(frozen=True)
class InProcessOutput:
    """``[driver.inprocess.output]``: the card's output stage, or the voltage as computed."""

    enabled: bool = setting(False, "through the card's D/A and amplifier (the emulator's "
                                   "log to the bit)")


@dataclass(frozen=True)
class InProcessParams:
    """``[driver.inprocess]``: ideal sensors or the rig's, the card's output stage or not (the
    ``enabled`` keys of its two tables)."""

    sensors: bool = InProcessSensors.enabled
    output: bool = InProcessOutput.enabled

    @property
    def reports_si(self) -> bool:
        """Without the sensor chain it reads the plant's true state, in SI units."""
        return not self.sensors


def _moved(s: Section) -> None:
    for name in _MOVED:
        if s.has(name):
            raise s.error(name, "the sensors, calibration and amplifier are written once, in "
                                "[rig] (per joint: [rig.joints.<name>])")


def parse(s: Section) -> InProcessParams:
    sensors, output = s.section("sensors"), s.section("output")
    _moved(sensors)
    _moved(output)
    params = InProcessParams(read_setting(InProcessSensors, sensors, "enabled"),
                             read_setting(InProcessOutput, output, "enabled"))
    sensors.finish()
    output.finish()
    s.finish()
    return params


class InProcessDriver(Driver):
    """Plant + sensor chain in this process; see the module docstring."""

    kind = "inprocess"
    # Every interface: the plant's emulated drives (emulator.drive) take them, as far as the
    # plant allows (checked at load too: emulator.plant.plant_interfaces).
    command_interfaces = NAMES
    parse = staticmethod(parse)
    tables = {"sensors": InProcessSensors, "output": InProcessOutput}

    def __init__(self, params: InProcessParams, config) -> None:
        self.params = params
        self.period = config.run.period
        self.substeps = config.physics_substeps
        self.h = self.period / self.substeps
        self.plant = make_plant(config.plant_kind, config.plant, self.h)
        self.interfaces = [j.actuator.command for j in config.joints]
        loops = config.plant_settings
        self.drive = Drive(self.plant, self.interfaces, self.h, self.substeps,
                           *((loops.velocity_loop_hz, loops.position_loop_hz) if loops else ()))
        # A rig of voltage joints steps the plant itself (the drive would too, one call more).
        self._advance = self.drive.advance if not self.drive.voltage_only else None
        rig = config.rig
        check_ranges(rig, config.file)
        truth = config.emulator.hardware if config.emulator is not None else None
        hardware = truth or rig.joints
        if truth is not None and not params.output:
            for believed, true in zip(rig.joints, truth):
                for key in _AMPLIFIER_KEYS:
                    if getattr(believed, key) != getattr(true, key):
                        raise ConfigError(config.file, f"emulator.truth.{key}",
                                          "the amplifier is not modelled in-process without "
                                          "[driver.inprocess.output] enabled = true, and the "
                                          "hardware's (the truth's, or the config's own [rig] "
                                          "under a rig.include) differs from the calibration")
        self.calibration = rig.joints
        self.sensors = SensorChain([sensor_params(j, params.sensors) for j in hardware],
                                   self.plant.dof, self.h, config.run.seed)
        table = ai_ranges(rig.da_range)  # the card's range jumper: the A/D table with the D/A's
        self.pot_adcs = [Adc(rig.ad_bits, table[j.pot_range][1]) for j in rig.joints]
        self.tacho_adcs = [Adc(rig.ad_bits, table[j.tacho_range][1]) for j in rig.joints]
        self.maxdata = self.pot_adcs[0].maxdata
        self.ticks = 0
        self.last_written: list[float] = [0.0] * self.plant.dof
        # The host's side of the output stage (the calibration) and the card's (the truth).
        self.codes = [OutputStage(output_params(rig, j)) for j in rig.joints] \
            if params.output else None
        self.amplifiers = [OutputStage(output_params(rig, j)) for j in hardware] \
            if params.output else None
        # What the amplifier can give each voltage joint's motor, as the rig table says it (on
        # or off the stage): the D/A's range through its gain and offset, within the supply (the
        # true one, where [emulator.truth] gives it). A joint in another interface has a drive
        # with no bound of its own (the envelope's).
        bounds = [motor_bound(rig, j, 0.0, rig.da_range, true.supply,
                              f"the amplifier's true supply (emulator.truth) {true.supply:g} V")
                  if interface == VOLTAGE else (math.inf, "")
                  for j, (true, interface) in enumerate(zip(hardware, self.interfaces))]
        self._bounds = [bound for bound, _ in bounds]
        self._bound_reasons = [why for _, why in bounds]
        # What read() converts with, per joint, as plain numbers (the hot path of a lockstep
        # run): each A/D's range and the calibration that turns volts into q and q'.
        self._conversions = [(-pot.span, pot.span, -tacho.span, tacho.span, c.pot_offset,
                              c.pot_gain, c.tacho_gain)
                             for pot, tacho, c in zip(self.pot_adcs, self.tacho_adcs,
                                                      self.calibration)]
        # The output stage's numbers per joint: the host's calibration (the D/A code) and the
        # card's amplifier behind the D/A (the motor's voltage).
        self._stages: list[tuple[Any, ...]] | None = None
        # The whole stage as the calibration believes it (what the log says the motor got).
        self._believed: list[tuple[float, float, float, int, float, float]] | None = None
        if self.codes is not None and self.amplifiers is not None:
            self._believed = [(c.params.gain, c.params.offset, c.params.da_range, c.maxdata,
                               c.params.supply, c.params.dead_band) for c in self.codes]
            self._stages = [(c.params.gain, c.params.offset, c.params.da_range, c.maxdata,
                             a.params.da_range, a.maxdata, a.amplifier.output)
                            for c, a in zip(self.codes, self.amplifiers)]

    def open(self) -> None:
        self.plant.reset()
        self.drive.reset()
        self.sensors.reset(self.plant.positions)
        self.ticks = 0

    def read(self) -> Sample:
        if not self.params.sensors:
            return Sample(self.ticks * self.period, list(self.plant.positions),
                          list(self.plant.velocities))
        # Each A/D code as the card reads it (comedi's from_phys), then comedi's to_phys and the
        # calibration; a code at a rail is a SENSOR fault (_rail_fault: pots before tachos).
        maxdata, sensors = self.maxdata, self.sensors
        positions, velocities = [], []
        for (pot_lo, pot_hi, tacho_lo, tacho_hi, offset, pot_gain, tacho_gain), v, w in zip(
                self._conversions, sensors.pot_filtered, sensors.tacho):
            pot_code = comedi_from_phys(v, pot_lo, pot_hi, maxdata)
            tacho_code = comedi_from_phys(w, tacho_lo, tacho_hi, maxdata)
            if not (0 < pot_code < maxdata and 0 < tacho_code < maxdata):
                self._rail_fault()
            positions.append((comedi_to_phys(pot_code, pot_lo, pot_hi, maxdata) - offset)
                             / pot_gain)
            velocities.append(comedi_to_phys(tacho_code, tacho_lo, tacho_hi, maxdata)
                              / tacho_gain)
        return Sample(self.ticks * self.period, positions, velocities)

    def _rail_fault(self) -> None:
        """The SENSOR fault of a code at a rail: every joint's pot checked before the tachos."""
        sensors, maxdata = self.sensors, self.maxdata
        pot = [comedi_from_phys(v, c[0], c[1], maxdata)
               for c, v in zip(self._conversions, sensors.pot_filtered)]
        tacho = [comedi_from_phys(w, c[2], c[3], maxdata)
                 for c, w in zip(self._conversions, sensors.tacho)]
        check_rails(pot, maxdata, "potentiometer")
        check_rails(tacho, maxdata, "tacho")

    def voltage_bounds(self) -> list[float]:
        """Per joint, what the amplifier can give the motor
        (:func:`rtloop.settings.rig.motor_bound`)."""
        return self._bounds

    def bound_reasons(self) -> list[str]:
        return self._bound_reasons

    def motor_voltage(self, joint: int, volts: float) -> float:
        """Through the output stage: the rig table's D/A code and amplifier; off it, the plant
        gets ``volts``."""
        if self._believed is None or self.interfaces[joint] != VOLTAGE:
            return volts
        gain, offset, da_range, maxdata, supply, band = self._believed[joint]
        code = dac_code(volts, gain, offset, da_range, maxdata)
        return amplifier_output(dac_output(code, 0.0, da_range, maxdata), gain, offset, supply,
                                band)

    def write(self, voltages: Sequence[float]) -> None:
        """Each joint's command (volts, or its actuator's unit) held for one period."""
        self.last_written = list(voltages)
        if self._stages is not None:  # the D/A code, then what the amplifier makes of it
            motor = []
            for (gain, offset, da_range, maxdata, card_range, card_maxdata, output), v in zip(
                    self._stages, voltages):
                code = dac_code(v, gain, offset, da_range, maxdata)
                motor.append(output(dac_output(code, 0.0, card_range, card_maxdata)))
            if self._advance is not None:  # a drive's command, not the card's D/A
                motor = [m if i == VOLTAGE else v
                         for m, v, i in zip(motor, voltages, self.interfaces)]
            voltages = motor
        if self._advance is not None:
            paths = self._advance(voltages)
        else:
            paths = self.plant.advance(voltages, self.h, self.substeps)
        if self.params.sensors:  # the chain after each physics step, in one call
            self.sensors.advance(paths, self.plant.velocities)
        self.ticks += 1

    def safe_stop(self) -> None:
        """Each joint's safe value: 0, or the present position held (a position command)."""
        self.last_written = [q if INTERFACES[i].holds_position else 0.0
                             for q, i in zip(self.plant.positions, self.interfaces)]
