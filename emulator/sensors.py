"""The sensor chain of the paper's rig, per joint, as analog voltages, plus an ideal A/D.

- Shaft potentiometer: ``v = pot_gain q + pot_offset + n``, n white with std ``pot_noise``
  (volts, drawn at every physics step, before the filter).
- First-order RC low-pass, ``filter_hz`` cut-off (the paper's 10 Hz), integrated exactly at the
  physics rate on the noisy potentiometer voltage: ``y += (1 - exp(-h / tau)) (v - y)``.
- Tacho-generator: ``v = tacho_gain q' (1 + ripple sin(ripple_cycles q)) + n``, n white with
  std ``tacho_noise``; not filtered.
- A/D (:class:`Adc`): ``bits`` over the bipolar range +-``adc_range``, comedi's convention
  ``phys = min + raw (max - min) / maxdata``, clipping at the rails.

Every imperfection switches off on its own (noise 0, ``filter_hz = 0``, ``ripple = 0``,
``bits = 0`` for no quantisation), and ``enabled = false`` turns the whole chain into ideal
sensors. The noise comes from numpy's PCG64 seeded with the run's seed, drawn in blocks
(:class:`GaussianNoise`): reproducible for a given seed, and cheap per sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtloop.settings import Section
from rtloop.wire.daq import comedi_from_phys, comedi_to_phys


class GaussianNoise:
    """Unit-variance white Gaussian samples from a seeded PCG64, drawn 4096 at a time."""

    BLOCK = 4096

    def __init__(self, seed: int) -> None:
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._block: list[float] = []
        self._next = 0

    def __call__(self) -> float:
        if self._next == len(self._block):
            self._block = self._rng.standard_normal(self.BLOCK).tolist()
            self._next = 0
        value = self._block[self._next]
        self._next += 1
        return value


@dataclass(frozen=True)
class SensorParams:
    """Calibration and imperfections of the potentiometer, filter, tacho and A/D."""

    enabled: bool = True
    pot_gain: float = 1.5  # V/rad
    pot_offset: float = 0.0  # V
    pot_noise: float = 0.02  # V, std, per physics step
    filter_hz: float = 10.0  # RC cut-off; 0 = no filter
    tacho_gain: float = 5.0  # V per rad/s
    tacho_noise: float = 0.005  # V, std
    tacho_ripple: float = 0.0  # fraction of the reading
    tacho_ripple_cycles: float = 12.0  # ripple periods per radian of the joint
    bits: int = 12  # 0 = no quantisation
    adc_range: float = 10.0  # V, bipolar +-range


def parse_sensors(s: Section) -> SensorParams:
    d = SensorParams()
    params = SensorParams(
        enabled=s.boolean("enabled", d.enabled),
        pot_gain=s.number("pot_gain", d.pot_gain, gt=0.0),
        pot_offset=s.number("pot_offset", d.pot_offset),
        pot_noise=s.number("pot_noise", d.pot_noise, ge=0.0),
        filter_hz=s.number("filter_hz", d.filter_hz, ge=0.0),
        tacho_gain=s.number("tacho_gain", d.tacho_gain, gt=0.0),
        tacho_noise=s.number("tacho_noise", d.tacho_noise, ge=0.0),
        tacho_ripple=s.number("tacho_ripple", d.tacho_ripple, ge=0.0, lt=1.0),
        tacho_ripple_cycles=s.number("tacho_ripple_cycles", d.tacho_ripple_cycles, ge=0.0),
        bits=s.integer("bits", d.bits, ge=0, le=24),
        adc_range=s.number("adc_range", d.adc_range, gt=0.0),
    )
    s.finish()
    return params


class Adc:
    """An ideal bipolar A/D of ``bits`` over +-``span`` volts (comedi's to_phys convention)."""

    def __init__(self, bits: int, span: float) -> None:
        self.bits, self.span = bits, span
        self.maxdata = (1 << bits) - 1 if bits else 0
        self.lsb = 2.0 * span / self.maxdata if bits else 0.0

    def to_raw(self, volts: float) -> int:
        """The code for ``volts``: nearest step, clipped to 0..maxdata (NaN reads as 0 V)."""
        return comedi_from_phys(volts, -self.span, self.span, self.maxdata)

    def to_phys(self, raw: int) -> float:
        return comedi_to_phys(raw, -self.span, self.span, self.maxdata)

    def sample(self, volts: float) -> float:
        """Quantise and clip ``volts`` (identity when bits = 0)."""
        if not self.bits:
            return volts
        return self.to_phys(self.to_raw(volts))


class SensorChain:
    """Analog sensor voltages of ``dof`` joints, advanced at the physics rate."""

    def __init__(self, params: SensorParams, dof: int, h: float, seed: int) -> None:
        self.params, self.dof, self.h, self.seed = params, dof, h, seed
        tau = 1.0 / (2.0 * math.pi * params.filter_hz) if params.filter_hz > 0 else 0.0
        self._alpha = 1.0 - math.exp(-h / tau) if tau > 0 else 1.0
        self.adc = Adc(params.bits, params.adc_range)
        self.reset()

    def reset(self, positions: list[float] | None = None) -> None:
        self._noise = GaussianNoise(self.seed)
        p = self.params
        q0 = positions or [0.0] * self.dof
        self.pot_filtered = [p.pot_gain * q + p.pot_offset for q in q0]
        self.tacho = [0.0] * self.dof

    def step(self, positions: list[float], velocities: list[float]) -> None:
        """One physics step: noisy potentiometer through the RC filter, noisy tacho."""
        p, noise = self.params, self._noise
        alpha = self._alpha
        for j in range(self.dof):
            pot = p.pot_gain * positions[j] + p.pot_offset
            if p.pot_noise:
                pot += p.pot_noise * noise()
            self.pot_filtered[j] += alpha * (pot - self.pot_filtered[j])
            tacho = p.tacho_gain * velocities[j]
            if p.tacho_ripple:
                tacho *= 1.0 + p.tacho_ripple * math.sin(p.tacho_ripple_cycles * positions[j])
            if p.tacho_noise:
                tacho += p.tacho_noise * noise()
            self.tacho[j] = tacho

    def measure(self) -> tuple[list[float], list[float]]:
        """Positions and velocities as the A/D and the calibration give them."""
        p, adc = self.params, self.adc
        positions = [(adc.sample(v) - p.pot_offset) / p.pot_gain for v in self.pot_filtered]
        velocities = [adc.sample(v) / p.tacho_gain for v in self.tacho]
        return positions, velocities
