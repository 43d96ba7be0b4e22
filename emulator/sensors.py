"""The sensor chain of the paper's rig, per joint, as analog voltages, plus an ideal A/D.

- Shaft potentiometer: ``v = pot_gain q + pot_offset + n``, n white with std ``pot_noise``
  (volts, drawn at every physics step, before the filter).
- First-order RC low-pass, ``filter_hz`` cut-off (the paper's 10 Hz), integrated exactly at the
  physics rate on the noisy potentiometer voltage: ``y += (1 - exp(-h / tau)) (v - y)``.
- Tacho-generator: ``v = tacho_gain q' (1 + ripple sin(ripple_cycles q)) + n``, n white with
  std ``tacho_noise``; not filtered.
- A/D (:class:`Adc`): ``bits`` over the bipolar range +-``adc_range``, comedi's convention
  ``phys = min + raw (max - min) / maxdata``, clipping at the rails.

The values come from the rig table (``[rig]``, :mod:`rtloop.settings.rig`; :func:`sensor_params`),
one :class:`SensorParams` per joint. Every imperfection switches off on its own (noise 0,
``filter_hz = 0``, ``ripple = 0``, ``bits = 0`` for no quantisation), and ``enabled = false`` turns
the whole chain into ideal sensors. The noise comes from numpy's PCG64 seeded with the run's seed,
drawn in blocks (:class:`GaussianNoise`): reproducible for a given seed, and cheap per sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rtloop.errors import ConfigError
from rtloop.settings.rig import JointKeys, JointRig, RigSettings
from rtloop.wire.daq import comedi_from_phys, comedi_to_phys

# The A/D's bipolar ranges by gain code, as comedi's pcl818 driver gives them for the pcl818l
# board: the card's range jumper (comedi_config option [4]) selects the table and moves the
# D/A's range with it, so the rig's ``da_range`` names the jumper. 5 V (the card as shipped):
# range_pcl818l_l_ai; 10 V (option [4] = 1 or 10, the paper's rig, the rig's default):
# range_pcl818l_h_ai.
PCL818L_AI_RANGES = {
    5.0: ((-5.0, 5.0), (-2.5, 2.5), (-1.25, 1.25), (-0.625, 0.625)),
    10.0: ((-10.0, 10.0), (-5.0, 5.0), (-2.5, 2.5), (-1.25, 1.25)),
}
AI_RANGES = PCL818L_AI_RANGES[10.0]  # the rig's default jumper


def ai_ranges(da_range: float) -> tuple[tuple[float, float], ...]:
    """The A/D range table that goes with the D/A range ``da_range`` (the same jumper)."""
    return PCL818L_AI_RANGES[da_range]


def check_ranges(rig: RigSettings, file: str) -> None:
    """Every joint's range codes exist in :data:`AI_RANGES` (ConfigError naming the rig's key)."""
    for name, joint in zip(rig.names, rig.joints):
        for item in ("pot_range", "tacho_range"):
            if getattr(joint, item) >= len(AI_RANGES):
                raise ConfigError(file, f"rig.joints.{name}.{item}", f"the card has no A/D range "
                                  f"{getattr(joint, item)} (0..{len(AI_RANGES) - 1})")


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


_RIG = JointKeys()  # the defaults are the rig table's (rtloop/settings/rig.py), not written again


@dataclass(frozen=True)
class SensorParams:
    """Calibration and imperfections of the potentiometer, filter, tacho and A/D."""

    enabled: bool = True
    pot_gain: float = _RIG.pot_gain  # V/rad
    pot_offset: float = _RIG.pot_offset  # V
    pot_noise: float = _RIG.pot_noise  # V, std, per physics step
    filter_hz: float = _RIG.filter_hz  # RC cut-off; 0 = no filter
    tacho_gain: float = _RIG.tacho_gain  # V per rad/s
    tacho_noise: float = _RIG.tacho_noise  # V, std
    tacho_ripple: float = _RIG.tacho_ripple  # fraction of the reading
    tacho_ripple_cycles: float = _RIG.tacho_ripple_cycles  # ripple periods per radian
    bits: int = RigSettings.ad_bits  # 0 = no quantisation
    adc_range: float = 10.0  # V, bipolar +-range


def sensor_params(joint: JointRig, enabled: bool = True, bits: int = RigSettings.ad_bits,
                  adc_range: float = 10.0) -> SensorParams:
    """The sensor chain of one joint of the rig table (:mod:`rtloop.settings.rig`)."""
    return SensorParams(enabled, joint.pot_gain, joint.pot_offset, joint.pot_noise,
                        joint.filter_hz, joint.tacho_gain, joint.tacho_noise, joint.tacho_ripple,
                        joint.tacho_ripple_cycles, bits, adc_range)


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
    """Analog sensor voltages of ``dof`` joints, advanced at the physics rate; ``params`` is one
    :class:`SensorParams` for every joint, or one per joint."""

    def __init__(self, params: SensorParams | Sequence[SensorParams], dof: int, h: float,
                 seed: int) -> None:
        self.joints: list[SensorParams] = ([params] * dof if isinstance(params, SensorParams)
                                           else list(params))
        if len(self.joints) != dof:
            raise ValueError(f"{len(self.joints)} sensor tables for {dof} joints")
        self.params, self.dof, self.h, self.seed = self.joints[0], dof, h, seed
        self._alpha = []
        for p in self.joints:
            tau = 1.0 / (2.0 * math.pi * p.filter_hz) if p.filter_hz > 0 else 0.0
            self._alpha.append(1.0 - math.exp(-h / tau) if tau > 0 else 1.0)
        self.adc = Adc(self.params.bits, self.params.adc_range)
        # advance()'s numbers per joint, with where its draws sit among one physics step's
        # (the pot's, then the tacho's, each if noisy)
        self._stride, self._per_joint = 0, []
        for p, alpha in zip(self.joints, self._alpha):
            pot_draw = self._stride
            tacho_draw = pot_draw + (1 if p.pot_noise else 0)
            self._stride = tacho_draw + (1 if p.tacho_noise else 0)
            self._per_joint.append((p.pot_gain, p.pot_offset, p.pot_noise, alpha, pot_draw,
                                    p.tacho_gain, p.tacho_ripple, p.tacho_ripple_cycles,
                                    p.tacho_noise, tacho_draw))
        self.reset()

    def reset(self, positions: list[float] | None = None) -> None:
        self._noise = GaussianNoise(self.seed)
        q0 = positions or [0.0] * self.dof
        self.pot_filtered = [p.pot_gain * q + p.pot_offset for p, q in zip(self.joints, q0)]
        self.tacho = [0.0] * self.dof

    def step(self, positions: list[float], velocities: list[float]) -> None:
        """One physics step: noisy potentiometer through the RC filter, noisy tacho."""
        noise, alphas = self._noise, self._alpha
        for j, p in enumerate(self.joints):
            pot = p.pot_gain * positions[j] + p.pot_offset
            if p.pot_noise:
                pot += p.pot_noise * noise()
            self.pot_filtered[j] += alphas[j] * (pot - self.pot_filtered[j])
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
        steps = len(paths[0]) if paths else 0
        if not steps:
            return
        stride, pot_filtered, tacho_out = self._stride, self.pot_filtered, self.tacho
        draws = self._noise.take(stride * steps) if stride else []
        last = (steps - 1) * stride
        for j, path in enumerate(paths):
            (gain, offset, sigma, alpha, pot_draw, tacho_gain, ripple, ripple_cycles, tacho_sigma,
             tacho_draw) = self._per_joint[j]
            y = pot_filtered[j]
            if sigma:  # pot = gain q + offset + sigma n, then the RC filter: as step() does
                for q, n in zip(path, draws[pot_draw::stride]):
                    y += alpha * (gain * q + offset + sigma * n - y)
            else:
                for q in path:
                    y += alpha * (gain * q + offset - y)
            pot_filtered[j] = y
            tacho = tacho_gain * velocities[j]
            if ripple:
                tacho *= 1.0 + ripple * math.sin(ripple_cycles * path[-1])
            if tacho_sigma:
                tacho += tacho_sigma * draws[last + tacho_draw]
            tacho_out[j] = tacho

    def measure(self) -> tuple[list[float], list[float]]:
        """Positions and velocities as the A/D and each joint's own calibration give them."""
        adc = self.adc
        positions = [(adc.sample(v) - p.pot_offset) / p.pot_gain
                     for p, v in zip(self.joints, self.pot_filtered)]
        velocities = [adc.sample(v) / p.tacho_gain for p, v in zip(self.joints, self.tacho)]
        return positions, velocities
