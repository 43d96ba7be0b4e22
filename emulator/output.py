"""The output stage of one joint: the D/A channel and the PWM amplifier behind it.

The amplifier maps 0..da_range V at its input onto -supply..+supply (``motor = gain (v_dac -
offset)``, offset da_range / 2, gain supply / (da_range / 2)) and saturates at +-supply, 12 V: so
the saturation sits between the controller's output and the PWM stage, as in the paper; a
``dead_band`` (0 by default) and a negative gain (a reversed motor) model a rig that is not as
calibrated. Disabled, it outputs 0 V. The values are the rig table's (``[rig]``,
:mod:`rtloop.settings.rig`; :func:`output_params`). Part of the rig's physics, with
:mod:`emulator.plant` and
:mod:`emulator.sensors`: the emulated card (:mod:`emulator.daq_card`) and the in-process driver
both use it, so the two paths share the arithmetic. It takes volts only, as the card does: a
joint commanded in current, torque, velocity or position is driven by an emulated drive
instead (:mod:`emulator.drive`), never through the card's D/A.
"""

from __future__ import annotations

from dataclasses import dataclass

from rtloop.settings.rig import AO_RANGES, JointKeys, JointRig, RigSettings
from rtloop.wire.daq import amplifier_output, dac_code, dac_output

__all__ = ["AO_RANGES", "Amplifier", "OutputParams", "OutputStage", "output_params"]
_RIG = JointKeys()  # the defaults are the rig table's (rtloop/settings/rig.py), not written again


class Amplifier:
    """The PWM amplifier behind one D/A channel: ``gain (v_dac - offset)``, saturated at
    +-``supply``, then a dead band (``|v| <= dead_band`` gives 0 V, beyond it ``v`` less the
    band: the motor's static friction, the PWM stage's minimum pulse); 0 V when disabled. A
    negative gain is a reversed motor."""

    def __init__(self, gain: float, offset: float, supply: float, dead_band: float = 0.0) -> None:
        self.gain, self.offset, self.supply, self.dead_band = gain, offset, supply, dead_band

    def output(self, v_dac: float) -> float:
        return amplifier_output(v_dac, self.gain, self.offset, self.supply, self.dead_band)


@dataclass(frozen=True)
class OutputParams:
    """The D/A and amplifier: bits, range (V), supply (V), gain (V/V), offset (V at the D/A),
    dead band (V at the motor)."""

    enabled: bool = True
    da_bits: int = RigSettings.da_bits
    da_range: float = RigSettings.da_range
    supply: float = _RIG.supply
    gain: float = _RIG.amplifier_gain
    offset: float = _RIG.amplifier_offset
    dead_band: float = _RIG.dead_band


def output_params(rig: RigSettings, joint: JointRig, enabled: bool = True) -> OutputParams:
    """One joint's D/A and amplifier from the rig table (:mod:`rtloop.settings.rig`)."""
    return OutputParams(enabled, rig.da_bits, rig.da_range, joint.supply, joint.amplifier_gain,
                        joint.amplifier_offset, joint.dead_band)


class OutputStage:
    """D/A + amplifier of one joint: :meth:`code` is the host's side (the DAQ driver's
    :func:`dac_code`), :meth:`motor_voltage` the card's; the card and the in-process driver
    both use this class, so the two paths share the arithmetic."""

    def __init__(self, params: OutputParams) -> None:
        self.params = params
        self.maxdata = (1 << params.da_bits) - 1
        self.amplifier = Amplifier(params.gain, params.offset, params.supply, params.dead_band)

    def code(self, volts: float) -> int:
        p = self.params
        return dac_code(volts, p.gain, p.offset, p.da_range, self.maxdata)

    def motor_voltage(self, code: int) -> float:
        return self.amplifier.output(dac_output(code, 0.0, self.params.da_range, self.maxdata))

    def apply(self, volts: float) -> float:
        return self.motor_voltage(self.code(volts))
