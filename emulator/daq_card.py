"""An emulated PCL-818L-style data-acquisition card, the sensors wired to it and the amplifier
behind its D/A (DESIGN.md, "The PCL-818L-style card"; Advantech data sheet; comedi ``pcl818``).

Subdevices, numbered as comedi's ``pcl818`` driver numbers them:

- 0, A/D: 16 single-ended channels, ``ad_bits`` (12) bits, raw codes 0..maxdata, bipolar ranges
  only, chosen per read by a gain code: 0 = +-10 V, 1 = +-5 V, 2 = +-2.5 V, 3 = +-1.25 V (the
  +-10 V jumper setting). Conversion is comedi's (:func:`emulator.sensors.comedi_from_phys`):
  nearest code, clipped at the rails.
- 1, D/A: one 12-bit unipolar channel per joint (the PCL-818L has one; a 2-link arm gets two, as
  a PCL-718 has), 0..``da_range`` V (10, or 5 with the jumper).
- 2, DI and 3, DO: 16 bits each. DO bit ``enable_bit`` enables the amplifier; DI bit
  ``ready_bit`` reads back whether the amplifier is enabled (its watchdog has not tripped).

Behind each D/A channel sits a PWM amplifier (:class:`Amplifier`): its input maps 0..da_range V to
-supply..+supply (``motor = gain (v_dac - offset)``, offset da_range / 2, gain supply /
(da_range / 2)) and it saturates at +-supply, 12 V: so the saturation sits between the
controller's output and the PWM stage, as in the paper. Disabled, it outputs 0 V. Its watchdog
disables it when no D/A write arrives within ``watchdog`` seconds of card time (the controller
went silent), or within ``wall_watchdog`` seconds of wall-clock time: in lockstep card time stops
when the controller does, so only the wall clock sees a controller that died (the server checks
it, :meth:`DaqCard.check_wall_watchdog`); writing the enable bit again re-enables it.

The sensors are :class:`emulator.sensors.SensorChain` (potentiometer with noise, the 10 Hz RC
filter at the physics rate, tacho with ripple and noise), wired to A/D channels by
``pot_channels`` / ``tacho_channels``. :class:`OutputStage` is one joint's D/A + amplifier (the
host's code for a voltage, the motor's voltage for a code), used by the card and by the
in-process driver alike.

Faults (for tests and drills): freeze an A/D channel at its present voltage, add white noise to
it, disconnect it (it reads a fixed voltage) or disconnect a D/A channel (the motor sees 0 V).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from emulator.plant import Plant
from emulator.sensors import (
    Adc,
    GaussianNoise,
    SensorChain,
    SensorParams,
    comedi_from_phys,
    dac_output,
    parse_sensors,
)
from rtloop.settings import Section

SUBDEV_AI, SUBDEV_AO, SUBDEV_DI, SUBDEV_DO = 0, 1, 2, 3
AI_CHANNELS = 16
DIO_BITS = 16
AI_RANGES = ((-10.0, 10.0), (-5.0, 5.0), (-2.5, 2.5), (-1.25, 1.25))  # gain codes 0-3
AO_RANGES = (10.0, 5.0)  # unipolar 0..10 V or 0..5 V (jumper)


def dac_code(volts: float, gain: float, offset: float, da_range: float, maxdata: int) -> int:
    """The host side of the output stage: the D/A code for a motor voltage, with the amplifier's
    calibration (``v_dac = volts / gain + offset``) and comedi's ``from_phys``."""
    return comedi_from_phys(volts / gain + offset, 0.0, da_range, maxdata)


class Amplifier:
    """The PWM amplifier behind one D/A channel: ``gain (v_dac - offset)``, saturated at
    +-``supply``; 0 V when disabled."""

    def __init__(self, gain: float, offset: float, supply: float) -> None:
        self.gain, self.offset, self.supply = gain, offset, supply

    def output(self, v_dac: float) -> float:
        v = self.gain * (v_dac - self.offset)
        supply = self.supply
        return supply if v > supply else -supply if v < -supply else v


@dataclass(frozen=True)
class OutputParams:
    """The D/A and amplifier: bits, range (V), supply (V), gain (V/V), offset (V at the D/A)."""

    enabled: bool = True
    da_bits: int = 12
    da_range: float = 10.0
    supply: float = 12.0
    gain: float = 2.4
    offset: float = 5.0


def parse_output(s: Section, enabled: bool | None = None) -> OutputParams:
    """``da_bits``, ``da_range`` (10 or 5), ``supply``, and ``amplifier_gain`` /
    ``amplifier_offset`` (default: the range's full scale onto +-supply); with ``enabled`` a
    default, also the ``enabled`` switch. The caller finishes ``s``."""
    on = s.boolean("enabled", enabled) if enabled is not None else True
    da_bits = s.integer("da_bits", 12, ge=1, le=16)
    da_range = s.number("da_range", 10.0)
    if da_range not in AO_RANGES:
        raise s.error("da_range", f"must be 10 or 5 (the D/A's jumper settings; got {da_range:g})")
    supply = s.number("supply", 12.0, gt=0.0, le=1000.0)
    return OutputParams(on, da_bits, da_range, supply,
                        s.number("amplifier_gain", supply / (da_range / 2.0), gt=0.0),
                        s.number("amplifier_offset", da_range / 2.0, ge=0.0, le=da_range))


class OutputStage:
    """D/A + amplifier of one joint: :meth:`code` is the host's side (the DAQ driver's
    :func:`dac_code`), :meth:`motor_voltage` the card's; the card and the in-process driver
    both use this class, so the two paths share the arithmetic."""

    def __init__(self, params: OutputParams) -> None:
        self.params = params
        self.maxdata = (1 << params.da_bits) - 1
        self.amplifier = Amplifier(params.gain, params.offset, params.supply)

    def code(self, volts: float) -> int:
        p = self.params
        return dac_code(volts, p.gain, p.offset, p.da_range, self.maxdata)

    def motor_voltage(self, code: int) -> float:
        return self.amplifier.output(dac_output(code, 0.0, self.params.da_range, self.maxdata))

    def apply(self, volts: float) -> float:
        return self.motor_voltage(self.code(volts))


@dataclass(frozen=True)
class CardParams:
    """``[emulator.card]``: wiring, resolution, output stage, DIO bits, watchdog."""

    pot_channels: tuple[int, ...]
    tacho_channels: tuple[int, ...]
    ad_bits: int
    output: OutputParams
    enable_bit: int
    ready_bit: int
    watchdog: float
    wall_watchdog: float


def parse_card(s: Section, dof: int) -> CardParams:
    """Validate ``[emulator.card]`` for a plant of ``dof`` joints."""
    pot = s.raw("pot_channels", [2 * j for j in range(dof)])
    tacho = s.raw("tacho_channels", [2 * j + 1 for j in range(dof)])
    wiring = {}
    for name, channels in (("pot_channels", pot), ("tacho_channels", tacho)):
        if not (isinstance(channels, list) and len(channels) == dof
                and all(isinstance(c, int) and not isinstance(c, bool) for c in channels)):
            raise s.error(name, f"must be an array of {dof} integer channel numbers")
        for c in channels:
            if not 0 <= c < AI_CHANNELS:
                raise s.error(name, f"channel {c} does not exist (0..{AI_CHANNELS - 1})")
            if c in wiring:
                raise s.error(name, f"channel {c} is wired twice")
            wiring[c] = name
    params = CardParams(
        pot_channels=tuple(pot), tacho_channels=tuple(tacho),
        ad_bits=s.integer("ad_bits", 12, ge=8, le=24),
        output=parse_output(s),
        enable_bit=s.integer("enable_bit", 0, ge=0, le=DIO_BITS - 1),
        ready_bit=s.integer("ready_bit", 0, ge=0, le=DIO_BITS - 1),
        watchdog=s.number("watchdog", 0.1, ge=0.0),
        # Wall-clock seconds (lockstep too): longer than the card-time watchdog so that a loaded
        # machine pausing a lockstep run between two requests does not trip it.
        wall_watchdog=s.number("wall_watchdog", 0.5, ge=0.0, le=3600.0),
    )
    s.finish()
    return params


def parse_card_sensors(s: Section) -> SensorParams:
    """``[emulator.sensors]``: :func:`emulator.sensors.parse_sensors` without ``bits`` and
    ``adc_range``, which on the card are ``ad_bits`` and the driver's range codes."""
    for name in ("bits", "adc_range"):
        if s.has(name):
            raise s.error(name, "not a sensor setting on the card: the A/D resolution is "
                                "[emulator.card] ad_bits, its range the driver's range code")
    return parse_sensors(s)


class CardError(ValueError):
    """A request the card cannot carry out (no such channel, code out of range, ...)."""


class DaqCard:
    """The card, its sensors and amplifiers around ``plant``; time moves by :meth:`step`.

    ``substeps`` physics steps of ``h`` make one control period (:meth:`advance`).
    """

    def __init__(self, params: CardParams, sensors: SensorParams, plant: Plant, h: float,
                 substeps: int, seed: int) -> None:
        self.params, self.plant, self.h, self.substeps = params, plant, h, substeps
        self.dof = plant.dof
        self.sensors = SensorChain(sensors, self.dof, h, seed)
        self._sensing = sensors.enabled  # off: ideal sensor voltages (still through the A/D)
        self.maxdata = (1 << params.ad_bits) - 1
        self.adcs = [Adc(params.ad_bits, hi) for _, hi in AI_RANGES]
        self.output = OutputStage(params.output)
        self.ao_maxdata = self.output.maxdata
        # A/D channel -> (reads the pot?, joint)
        self.wiring = {c: (True, j) for j, c in enumerate(params.pot_channels)}
        self.wiring.update({c: (False, j) for j, c in enumerate(params.tacho_channels)})
        self._watchdog_steps = round(params.watchdog / h) if params.watchdog > 0 else 0
        self.wall_clock = time.monotonic  # injectable: the wall-clock watchdog's time
        self._fault_seed = seed + 1  # its own stream: a fault never shifts the sensors' draws
        # Faults model the wiring, not the card's state: a reset keeps them (``clear`` ends them).
        self.frozen: dict[int, float] = {}
        self.disconnected: dict[int, float] = {}
        self.noisy: dict[int, float] = {}
        self.ao_disconnected: set[int] = set()
        self.reset()

    def reset(self) -> None:
        """Power-on: plant at rest, sensors settled, amplifier off, D/A at its 0 V code."""
        self.plant.reset()
        self.sensors.reset(self.plant.positions)
        self.ao_codes = [self.output.code(0.0)] * self.dof
        self.do_bits = 0
        self.enabled = False
        self.watchdog_tripped = False
        self.steps = 0
        self._last_write = 0
        self._last_write_wall = self.wall_clock()
        self.motor = [0.0] * self.dof
        self._fault_noise = GaussianNoise(self._fault_seed)

    @property
    def time(self) -> float:
        return self.steps * self.h

    # ----------------------------------------------------------------- outputs

    def _update_motor(self) -> None:
        """The amplifiers' outputs, recomputed only when a D/A code or the enable changes."""
        if not self.enabled:
            self.motor = [0.0] * self.dof
            return
        motor_voltage = self.output.motor_voltage
        self.motor = [0.0 if j in self.ao_disconnected else motor_voltage(code)
                      for j, code in enumerate(self.ao_codes)]

    def write(self, subdevice: int, channel: int, value: int) -> None:
        """A D/A code (subdevice 1) or a DO bit (subdevice 3)."""
        if subdevice == SUBDEV_AO:
            if not 0 <= channel < self.dof:
                raise CardError(f"no D/A channel {channel} (0..{self.dof - 1})")
            if not 0 <= value <= self.ao_maxdata:
                raise CardError(f"D/A code {value} out of 0..{self.ao_maxdata}")
            self.ao_codes[channel] = value
            self._last_write = self.steps
            self._last_write_wall = self.wall_clock()
        elif subdevice == SUBDEV_DO:
            if not 0 <= channel < DIO_BITS or value not in (0, 1):
                raise CardError(f"DO bit {channel} = {value}: bits are 0..{DIO_BITS - 1}, "
                                "values 0 or 1")
            self.do_bits = (self.do_bits & ~(1 << channel)) | (value << channel)
            if channel == self.params.enable_bit:
                self.enabled = bool(value)
                self.watchdog_tripped = False
                self._last_write = self.steps
                self._last_write_wall = self.wall_clock()
        else:
            raise CardError(f"subdevice {subdevice} cannot be written (1 = D/A, 3 = DO)")
        self._update_motor()

    # ----------------------------------------------------------------- time

    def step(self) -> None:
        """One physics step: amplifiers -> plant -> sensors; the watchdog counts."""
        plant = self.plant
        plant.step(self.motor, self.h)
        if self._sensing:
            self.sensors.step(plant.positions, plant.velocities)
        self.steps += 1
        if (self._watchdog_steps and self.enabled
                and self.steps - self._last_write > self._watchdog_steps):
            self.enabled = False
            self.watchdog_tripped = True
            self._update_motor()

    def check_wall_watchdog(self) -> bool:
        """Disable the amplifier if no D/A write came for ``wall_watchdog`` s of wall-clock
        time; True if it tripped now. Called by the server between requests."""
        limit = self.params.wall_watchdog
        if limit > 0 and self.enabled and self.wall_clock() - self._last_write_wall > limit:
            self.enabled = False
            self.watchdog_tripped = True
            self._update_motor()
            return True
        return False

    def advance(self, periods: int = 1) -> None:
        """Lockstep: ``periods`` control periods of physics steps."""
        n = periods * self.substeps
        if (self._watchdog_steps and self.enabled
                and self.steps + n - self._last_write > self._watchdog_steps):
            for _ in range(n):  # the watchdog trips on the way: step by step
                self.step()
            return
        plant, motor, h = self.plant, self.motor, self.h  # the same steps as step(), inlined
        plant_step = plant.step
        sense = self.sensors.step if self._sensing else None
        for _ in range(n):
            plant_step(motor, h)
            if sense is not None:
                sense(plant.positions, plant.velocities)
        self.steps += n

    # ----------------------------------------------------------------- inputs

    def voltage(self, channel: int) -> float:
        """The analog voltage at A/D channel ``channel`` (faults applied; unwired: 0 V)."""
        if channel in self.disconnected:
            return self.disconnected[channel]
        if channel in self.frozen:
            v = self.frozen[channel]
        else:
            wired = self.wiring.get(channel)
            if wired is None:
                v = 0.0
            elif not self._sensing:
                p, j = self.sensors.params, wired[1]
                v = (p.pot_gain * self.plant.positions[j] + p.pot_offset if wired[0]
                     else p.tacho_gain * self.plant.velocities[j])
            elif wired[0]:
                v = self.sensors.pot_filtered[wired[1]]
            else:
                v = self.sensors.tacho[wired[1]]
        if channel in self.noisy:
            v += self.noisy[channel] * self._fault_noise()
        return v

    def read(self, subdevice: int, channel: int, range_code: int = 0) -> int:
        """An A/D code (subdevice 0, with a gain code), a DI or a DO bit (2, 3)."""
        if subdevice == SUBDEV_AI:
            if not 0 <= channel < AI_CHANNELS:
                raise CardError(f"no A/D channel {channel} (0..{AI_CHANNELS - 1})")
            if not 0 <= range_code < len(AI_RANGES):
                raise CardError(f"no A/D range {range_code} (0..{len(AI_RANGES) - 1})")
            return self.adcs[range_code].to_raw(self.voltage(channel))
        if not 0 <= channel < DIO_BITS:
            raise CardError(f"no DIO bit {channel} (0..{DIO_BITS - 1})")
        if subdevice == SUBDEV_DI:
            return int(channel == self.params.ready_bit and self.enabled)
        if subdevice == SUBDEV_DO:
            return (self.do_bits >> channel) & 1
        raise CardError(f"subdevice {subdevice} cannot be read (0 = A/D, 2 = DI, 3 = DO)")

    # ----------------------------------------------------------------- faults

    def inject(self, action: str, subdevice: int = SUBDEV_AI, channel: int = 0,
               std: float = 0.0, volts: float = 0.0) -> None:
        """``freeze``, ``noise`` (std volts), ``disconnect`` (an A/D channel reads ``volts``;
        a D/A channel leaves the motor at 0 V), or ``clear`` (all faults)."""
        if action == "clear":
            self.frozen.clear()
            self.disconnected.clear()
            self.noisy.clear()
            self.ao_disconnected.clear()
            self._update_motor()
            return
        if subdevice == SUBDEV_AO and action == "disconnect":
            if not 0 <= channel < self.dof:
                raise CardError(f"no D/A channel {channel}")
            self.ao_disconnected.add(channel)
            self._update_motor()
            return
        if subdevice != SUBDEV_AI or not 0 <= channel < AI_CHANNELS:
            raise CardError(f"{action}: no such A/D channel {subdevice}/{channel}")
        if action == "freeze":
            self.frozen[channel] = self.voltage(channel)
        elif action == "noise":
            if not std >= 0.0:
                raise CardError("noise: std must be >= 0")
            self.noisy[channel] = float(std)
        elif action == "disconnect":
            self.disconnected[channel] = float(volts)
        else:
            raise CardError(f"unknown fault {action!r} (freeze, noise, disconnect, silence, "
                            "clear)")

    def info(self) -> dict[str, Any]:
        """The card's description for the hello reply (comedi_get_range and friends)."""
        return {
            "board": "pcl818l-emulator",
            "ai": {"channels": AI_CHANNELS, "maxdata": self.maxdata,
                   "ranges": [list(r) for r in AI_RANGES]},
            "ao": {"channels": self.dof, "maxdata": self.ao_maxdata,
                   "ranges": [[0.0, self.params.output.da_range]],
                   "supply": self.params.output.supply},  # the amplifier's +-V at the motor
            "di": DIO_BITS, "do": DIO_BITS,
            "enable_bit": self.params.enable_bit, "ready_bit": self.params.ready_bit,
        }
