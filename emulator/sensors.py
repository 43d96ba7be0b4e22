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

    def take(self, count: int) -> list[float]:
        """The next ``count`` samples, the same as ``count`` calls."""
        values = self._block[self._next:self._next + count]
        self._next += len(values)
        while len(values) < count:
            self._block = self._rng.standard_normal(self.BLOCK).tolist()
            self._next = min(self.BLOCK, count - len(values))
            values += self._block[:self._next]
        return values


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


def comedi_to_phys(raw: int, lo: float, hi: float, maxdata: int) -> float:
    """comedilib's ``comedi_to_phys`` (``lib/range.c``), operation for operation:
    ``x = raw; x /= maxdata; x *= (hi - lo); x += lo``, and NaN for the out-of-range codes 0 and
    maxdata (``COMEDI_OOR_NAN``, comedilib's default).

    The A/D of the in-process path, the emulated card and the DAQ driver all convert with this
    one function, so the three agree to the last bit, and with comedilib (tests/test_comedi.py
    checks every code of every range against the real library).
    """
    if not maxdata or raw == 0 or raw == maxdata:
        return math.nan
    x = raw / maxdata
    x *= hi - lo
    return x + lo


def dac_output(code: int, lo: float, hi: float, maxdata: int) -> float:
    """The voltage a D/A puts out for ``code``: linear over its range, rails included (a D/A has
    no out-of-range codes; comedilib's NaN is for readings)."""
    x = code / maxdata
    x *= hi - lo
    return x + lo


def comedi_from_phys(volts: float, lo: float, hi: float, maxdata: int) -> int:
    """comedilib's ``comedi_from_phys``: the nearest code, clipped to 0..maxdata (NaN: 0 V)."""
    if volts != volts:
        volts = 0.0
    scaled = (volts - lo) / (hi - lo) * maxdata
    if scaled < 0.0:
        return 0
    if scaled > maxdata:
        return maxdata
    return math.floor(scaled + 0.5)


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

    def advance(self, paths: list[list[float]], velocities: list[float]) -> None:
        """The physics steps of one control period at once: the same as :meth:`step` after each
        step of ``paths`` (joint j's positions after each step, :meth:`Plant.advance`), with
        ``velocities`` the last step's. Only the last step's tacho reading survives, so only it
        is computed; the noise stream is drawn as :meth:`step` draws it (step by step, joint by
        joint, pot then tacho), in one slice."""
        p = self.params
        steps = len(paths[0]) if paths else 0
        if not steps:
            return
        per_joint = (1 if p.pot_noise else 0) + (1 if p.tacho_noise else 0)
        stride = per_joint * self.dof
        draws = self._noise.take(stride * steps) if stride else []
        gain, offset, sigma, alpha = p.pot_gain, p.pot_offset, p.pot_noise, self._alpha
        last = (steps - 1) * stride
        for j, path in enumerate(paths):
            y = self.pot_filtered[j]
            if sigma:
                for q, n in zip(path, draws[j * per_joint::stride]):
                    pot = gain * q + offset
                    pot += sigma * n
                    y += alpha * (pot - y)
            else:
                for q in path:
                    pot = gain * q + offset
                    y += alpha * (pot - y)
            self.pot_filtered[j] = y
            tacho = p.tacho_gain * velocities[j]
            if p.tacho_ripple:
                tacho *= 1.0 + p.tacho_ripple * math.sin(p.tacho_ripple_cycles * path[-1])
            if p.tacho_noise:
                tacho += p.tacho_noise * draws[last + j * per_joint + per_joint - 1]
            self.tacho[j] = tacho

    def measure(self) -> tuple[list[float], list[float]]:
        """Positions and velocities as the A/D and the calibration give them."""
        p, adc = self.params, self.adc
        positions = [(adc.sample(v) - p.pot_offset) / p.pot_gain for v in self.pot_filtered]
        velocities = [adc.sample(v) / p.tacho_gain for v in self.tacho]
        return positions, velocities
