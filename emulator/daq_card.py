"""An emulated PCL-818L-style data-acquisition card, the sensors wired to it and the amplifier
behind its D/A (DESIGN.md, "The PCL-818L-style card"; Advantech data sheet; comedi ``pcl818``).

Subdevices, numbered as comedi's ``pcl818`` driver numbers them:

- 0, A/D: 16 single-ended channels, ``ad_bits`` (12) bits, raw codes 0..maxdata, bipolar ranges
  only, chosen per read by a gain code: 0 = +-10 V, 1 = +-5 V, 2 = +-2.5 V, 3 = +-1.25 V (the
  +-10 V jumper setting). Conversion is comedi's (:func:`rtloop.wire.daq.comedi_from_phys`):
  nearest code, clipped at the rails.
- 1, D/A: one 12-bit unipolar channel per joint (the PCL-818L has one; a 2-link arm gets two, as
  a PCL-718 has), 0..``da_range`` V (10, or 5 with the jumper).
- 2, DI and 3, DO: 16 bits each. DO bit ``enable_bit`` enables the amplifier; DI bit
  ``ready_bit`` reads back whether the amplifier is enabled (its watchdog has not tripped).

Behind each D/A channel sits a PWM amplifier (:class:`emulator.output.Amplifier`): its input
maps 0..da_range V to -supply..+supply (``motor = gain (v_dac - offset)``, offset da_range / 2,
gain supply / (da_range / 2)) and it saturates at +-supply, 12 V: so the saturation sits between
the controller's output and the PWM stage, as in the paper; a ``dead_band`` (0 by default) and a
negative gain (a reversed motor) model a rig that is not as calibrated. Disabled, it outputs 0 V.
Its watchdog disables it when no D/A write arrives within ``watchdog`` seconds of card time (the
controller went silent), or within ``wall_watchdog`` seconds of wall-clock time: in lockstep card
time stops when the controller does, so only the wall clock sees a controller that died (the server
checks it, :meth:`DaqCard.check_wall_watchdog`); writing the enable bit again re-enables it.

The sensors are :class:`emulator.sensors.SensorChain` (potentiometer with noise, the 10 Hz RC
filter at the physics rate, tacho with ripple and noise). Everything above (wiring, resolution,
sensors, amplifiers, DIO bits) is the rig table's (``[rig]``, :mod:`rtloop.settings.rig`), the very
table the drivers convert with; ``[emulator.truth]`` gives the hardware's true values where it
should differ, and :meth:`DaqCard.info` reports the rig's calibration in the hello.
``[emulator.card]`` keeps the card's own keys (:class:`CardSettings`: the watchdogs,
``ideal_sensors``). :class:`emulator.output.OutputStage` is one joint's D/A + amplifier (the host's
code for a voltage, the motor's voltage for a code), used by the card and by the in-process driver
alike.

Faults (for tests and drills): freeze an A/D channel at its present voltage, add white noise to
it, disconnect it (it reads a fixed voltage) or disconnect a D/A channel (the motor sees 0 V).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from emulator.output import OutputParams, OutputStage, output_params
from emulator.plant import Plant
from emulator.sensors import (
    AI_RANGES,
    Adc,
    GaussianNoise,
    SensorChain,
    SensorParams,
    ai_ranges,
    check_ranges,
)
from rtloop.errors import ConfigError
from rtloop.settings.declare import Section, read_settings, setting
from rtloop.settings.rig import JointRig, RigSettings
from rtloop.wire.daq import (
    SUBDEV_AI,
    SUBDEV_AO,
    SUBDEV_DI,
    SUBDEV_DO,
)

AI_CHANNELS = 16
DIO_BITS = 16
__all__ = ["AI_RANGES", "CardError", "CardParams", "CardSettings", "DaqCard", "card_params",
           "check_card_wiring", "parse_card"]


@dataclass(frozen=True)
class CardSettings:
    """``[emulator.card]``: the card's own keys (its wiring and sensors are the rig table's)."""

    watchdog: float = setting(0.1, "s of card time without a D/A write: the amplifier "
                                   "disables itself; 0: none", ge=0.0)
    # Longer than the card-time watchdog, so that a loaded machine pausing a lockstep run
    # between two requests does not trip it.
    wall_watchdog: float = setting(0.5, "s of wall-clock time without one (lockstep too); "
                                        "0: none",
                                   ge=0.0, le=3600.0)
    ideal_sensors: bool = setting(False, "the true angle and speed through the calibration "
                                         "(no noise, no filter)")


@dataclass(frozen=True)
class CardParams:
    """The card as wired: channels per joint, resolution, each joint's output stage (its true
    amplifier), DIO bits (-1: none; an amplifier without an enable bit is always on), and
    ``[emulator.card]``'s watchdog."""

    pot_channels: tuple[int, ...]
    tacho_channels: tuple[int, ...]
    ad_bits: int
    output: OutputParams | tuple[OutputParams, ...]
    enable_bit: int
    ready_bit: int
    watchdog: float  # s of card time (CardSettings); 0: none
    wall_watchdog: float  # s of wall-clock time (lockstep too); 0: none
    ao_channels: tuple[int, ...] | None = None  # None: joint j on D/A channel j

    def outputs(self, dof: int) -> tuple[OutputParams, ...]:
        return self.output if isinstance(self.output, tuple) else (self.output,) * dof


def parse_card(s: Section, rig: RigSettings, hardware: Sequence[JointRig] | None = None,
               ) -> CardParams:
    """``[emulator.card]`` (:class:`CardSettings`) and the rig table's wiring: see
    :func:`card_params`. The caller finishes ``s``."""
    return card_params(read_settings(CardSettings, s), rig, hardware, s.file)


def card_params(card: CardSettings, rig: RigSettings,
                hardware: Sequence[JointRig] | None = None, file: str = "") -> CardParams:
    """The card of ``[emulator.card]`` with the rig table's wiring, checked against what this
    card has (errors name ``file`` and the rig's keys); ``hardware``: the joints as they truly
    are (``[emulator.truth]``), the rig's by default."""
    check_card_wiring(rig, file)
    joints = tuple(hardware) if hardware is not None else rig.joints
    return CardParams(
        pot_channels=tuple(j.pot_channel for j in rig.joints),
        tacho_channels=tuple(j.tacho_channel for j in rig.joints),
        ad_bits=rig.ad_bits,
        output=tuple(output_params(rig, j) for j in joints),
        enable_bit=rig.enable_bit,
        ready_bit=rig.ready_bit,
        watchdog=card.watchdog,
        wall_watchdog=card.wall_watchdog,
        ao_channels=tuple(j.ao_channel for j in rig.joints),
    )


def check_card_wiring(rig: RigSettings, file: str) -> None:
    """The rig's channels, range codes and DIO bits exist on this card (ConfigError naming the
    rig's key otherwise): the in-process driver, which models the same card, checks them too."""
    check_ranges(rig, file)
    dof = len(rig.joints)
    for name, joint in zip(rig.names, rig.joints):
        key = f"rig.joints.{name}"
        for item in ("pot_channel", "tacho_channel"):
            if getattr(joint, item) >= AI_CHANNELS:
                raise ConfigError(file, f"{key}.{item}", f"channel {getattr(joint, item)} does "
                                  f"not exist on the card (0..{AI_CHANNELS - 1})")
        if joint.ao_channel >= dof:
            raise ConfigError(file, f"{key}.ao_channel", f"the card has one D/A channel per "
                              f"joint (0..{dof - 1}; got {joint.ao_channel})")
    for item in ("enable_bit", "ready_bit"):
        if getattr(rig, item) >= DIO_BITS:
            raise ConfigError(file, f"rig.{item}", f"the card has DIO bits 0..{DIO_BITS - 1} "
                                                   f"(got {getattr(rig, item)})")


class CardError(ValueError):
    """A request the card cannot carry out (no such channel, code out of range, ...)."""


class DaqCard:
    """The card, its sensors and amplifiers around ``plant``; time moves by :meth:`step`.

    ``substeps`` physics steps of ``h`` make one control period (:meth:`advance`).
    """

    def __init__(self, params: CardParams, sensors: SensorParams | Sequence[SensorParams],
                 plant: Plant, h: float, substeps: int, seed: int,
                 calibration: dict[str, Any] | None = None) -> None:
        self.params, self.plant, self.h, self.substeps = params, plant, h, substeps
        self.dof = plant.dof
        self.sensors = SensorChain(sensors, self.dof, h, seed)
        # off: ideal sensor voltages (still through the A/D)
        self._sensing = self.sensors.params.enabled
        self.maxdata = (1 << params.ad_bits) - 1
        # the range jumper sets the A/D table and the D/A's range together
        self.ai_ranges = ai_ranges(params.outputs(self.dof)[0].da_range)
        self.adcs = [Adc(params.ad_bits, hi) for _, hi in self.ai_ranges]
        self.outputs = [OutputStage(p) for p in params.outputs(self.dof)]
        self.output = self.outputs[0]
        self.ao_maxdata = self.output.maxdata
        self.ao = list(params.ao_channels or range(self.dof))  # joint j's D/A channel
        self.calibration = calibration  # what the hello reports (the rig as calibrated)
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
        self.ao_codes = [0] * self.dof
        for j, channel in enumerate(self.ao):
            self.ao_codes[channel] = self.outputs[j].code(0.0)
        self.do_bits = 0
        self.enabled = self.params.enable_bit < 0  # no enable bit: always on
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
        codes, off = self.ao_codes, self.ao_disconnected
        self.motor = [0.0 if c in off else stage.motor_voltage(codes[c])
                      for stage, c in zip(self.outputs, self.ao)]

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
        for _ in range(periods):
            self.run(self.substeps)

    def run(self, steps: int) -> None:
        """``steps`` physics steps with the amplifiers' outputs held: the same as as many
        :meth:`step` calls, bit for bit, on the plant's and the sensors' batch paths
        (Plant/SensorChain.advance) unless the watchdog trips on the way. A control period
        in lockstep, and a realtime card's catching up to the present before a request (at
        about a third of the cost of stepping one by one)."""
        if (self._watchdog_steps and self.enabled
                and self.steps + steps - self._last_write > self._watchdog_steps):
            for _ in range(steps):  # the watchdog trips on the way: step by step
                self.step()
            return
        if steps <= 0:
            return
        paths = self.plant.advance(self.motor, self.h, steps)
        if self._sensing:
            self.sensors.advance(paths, self.plant.velocities)
        self.steps += steps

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
                j = wired[1]
                p = self.sensors.joints[j]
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
            if not 0 <= range_code < len(self.ai_ranges):
                raise CardError(f"no A/D range {range_code} (0..{len(self.ai_ranges) - 1})")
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
                   "ranges": [list(r) for r in self.ai_ranges]},
            "ao": {"channels": self.dof, "maxdata": self.ao_maxdata,
                   "ranges": [[0.0, self.output.params.da_range]],
                   # the amplifiers' +-V at the motor (the least of them)
                   "supply": min(stage.params.supply for stage in self.outputs)},
            "di": DIO_BITS, "do": DIO_BITS,
            "enable_bit": self.params.enable_bit, "ready_bit": self.params.ready_bit,
            **({"calibration": self.calibration} if self.calibration is not None else {}),
        }
