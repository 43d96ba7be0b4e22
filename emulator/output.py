"""The output stage of one joint: the D/A channel and the PWM amplifier behind it.

The amplifier maps 0..da_range V at its input onto -supply..+supply (``motor = gain (v_dac -
offset)``, offset da_range / 2, gain supply / (da_range / 2)) and saturates at +-supply, 12 V: so
the saturation sits between the controller's output and the PWM stage, as in the paper.
Disabled, it outputs 0 V. Part of the rig's physics, with :mod:`emulator.plant` and
:mod:`emulator.sensors`: the emulated card (:mod:`emulator.daq_card`) and the in-process driver
both use it, so the two paths share the arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass

from rtloop.settings import Section
from rtloop.wire.daq import dac_code, dac_output

AO_RANGES = (10.0, 5.0)  # unipolar 0..10 V or 0..5 V (jumper)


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
