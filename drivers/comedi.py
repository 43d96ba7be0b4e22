"""The ``comedi`` driver: a real data-acquisition card through the Linux comedi drivers.

The paper's PCL-818L (comedi's ``pcl818`` kernel driver, board ``pcl818l``) or any card comedi
supports (NI PCI-6xxx through ``ni_pcimio``, Advantech PCI-17xx through ``adv_pci1710``, ...),
through the real comedilib (:mod:`drivers.comedilib`, Debian's ``libcomedi0``). Its table
(:class:`ComediParams`) says which device and subdevices; the wiring and calibration are the rig's,
written once in ``[rig]`` (per joint ``[rig.joints.<name>]``), as for the emulated card:

- each joint's potentiometer on A/D ``pot_channel`` at range code ``pot_range`` (the card's gain
  code: comedi's pcl818 takes the PCL-818L's own), its tacho on ``tacho_channel``, its amplifier
  on D/A ``ao_channel``;
- position ``q = (comedi_to_phys(raw) - pot_offset) / pot_gain``, velocity
  ``q' = comedi_to_phys(raw) / tacho_gain``, with the ranges the DEVICE reports
  (``comedi_get_range``) and its ``maxdata`` (``comedi_get_maxdata``), converted by comedilib's
  own ``comedi_to_phys``; a code at a rail (0 or maxdata, NaN in comedilib) is a sensor fault;
- the D/A code ``comedi_from_phys(V / amplifier_gain + amplifier_offset)`` on the D/A's range 0;
- the amplifier enabled by DO bit ``enable_bit`` with the run's first write, its ready signal read
  on DI bit ``ready_bit`` (``comedi_dio_bitfield2``; -1: not wired); the most it gives the
  motor is the D/A's range through the amplifier's gain and offset, within the joint's
  ``supply`` (``voltage_bounds``), and what it gives for a voltage (``motor_voltage``: the log's
  ``voltage_applied``) the code's through the same amplifier.

Subdevices are found by type (``comedi_find_subdevice_by_type``: the first AI, AO, DI and DO,
or a DIO subdevice for the digital lines) unless given. Real hardware is never stepped: a
``lockstep`` run with this driver is refused before anything is opened (exit 2). Without the
library or the device node, :meth:`ComediDriver.open` raises a DriverError whose one line says
which and how to get it (exit 3).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from drivers import comedilib
from drivers.base import Driver, Sample, check_rails
from rtloop.errors import DriverError
from rtloop.settings.declare import Section, read_setting, read_settings, setting
from rtloop.settings.rig import motor_bound, moved_to_rig
from rtloop.wire.daq import amplifier_output, dac_output


@dataclass(frozen=True)
class ComediParams:
    """``[driver.comedi]``: the device, its subdevices (-1: found by type) and the analog
    reference of the inputs. The wiring and calibration are ``[rig]``'s."""

    device: str = setting("/dev/comedi0", "the card's device node, under /dev/")
    library: str = setting("", "a path to libcomedi; \"\": found by name (libcomedi.so.0)")
    ai_subdevice: int = setting(-1, "the A/D subdevice; -1: found by type",
                                ge=-1, le=63)
    ao_subdevice: int = setting(-1, "the D/A subdevice; -1: found by type", ge=-1, le=63)
    di_subdevice: int = setting(-1, "the DI subdevice; -1: found by type (or a DIO one)",
                                ge=-1, le=63)
    do_subdevice: int = setting(-1, "the DO subdevice; -1: found by type (or a DIO one)",
                                ge=-1, le=63)
    aref: str = setting("ground", "the analog reference of the inputs",
                        choices=sorted(comedilib.AREFS))


# The keys this table held before the rig's calibration was written once.
MOVED_TO_RIG = ("supply", "pot_channels", "tacho_channels", "ao_channels", "pot_range",
                "tacho_range", "pot_gain", "pot_offset", "tacho_gain", "amplifier_gain",
                "amplifier_offset", "enable_bit", "ready_bit")


def parse(s: Section) -> ComediParams:
    for name in MOVED_TO_RIG:
        moved_to_rig(s, name)
    device = read_setting(ComediParams, s, "device")
    if not device.startswith("/dev/") or len(device) > 256:
        raise s.error("device", f"must be a device node under /dev/ (got {device[:80]!r})")
    params = read_settings(ComediParams, s, device=device)
    s.finish()
    return params


class ComediDriver(Driver):
    """See the module docstring."""

    kind = "comedi"
    parse = staticmethod(parse)
    keys = ComediParams
    command_interfaces = ("voltage",)  # the D/A's volts through the amplifier
    steppable = False  # a real card runs on its own time: never in lockstep

    def __init__(self, params: ComediParams, config: Any) -> None:
        self.params, self.config = params, config
        self.rig = config.rig
        self.joints = self.rig.joints  # each joint's wiring and calibration (rtloop.settings.rig)
        self.dof = config.plant.dof
        self.pot = [j.pot_channel for j in self.joints]
        self.tacho = [j.tacho_channel for j in self.joints]
        self.ao = [j.ao_channel for j in self.joints]
        self.aref = comedilib.AREFS[params.aref]
        self.lib: Any = None
        self.handle: int | None = None
        self.description = ""
        self._enabled = False
        self.last_written: list[float] = [0.0] * self.dof

    # ------------------------------------------------------------------ open

    def open(self) -> None:
        p = self.params
        try:
            self.lib = comedilib.load(p.library or None)
        except comedilib.ComedilibMissing as exc:
            raise DriverError(str(exc)) from None
        problem = comedilib.open_error(p.device)
        if problem:
            raise DriverError(problem)
        handle = self.lib.comedi_open(p.device.encode())
        if not handle:
            raise DriverError(f"comedi_open({p.device}) failed: "
                              f"{comedilib.last_error(self.lib)}")
        self.handle = handle
        try:
            self._describe()
        except DriverError:
            self.close()
            raise
        self._enabled = self.rig.enable_bit < 0  # enabled by the first write, as the daq driver

    def _subdevice(self, given: int, types: Sequence[int], what: str) -> int:
        lib, h = self.lib, self.handle
        if given >= 0:
            n = lib.comedi_get_n_subdevices(h)
            if given >= n:
                raise DriverError(f"{self.params.device} has no subdevice {given} for {what} "
                                  f"(it has {n})")
            kind = lib.comedi_get_subdevice_type(h, given)
            if kind not in types:
                raise DriverError(f"{self.params.device}: subdevice {given} is not {what} "
                                  f"(type {kind})")
            return given
        for kind in types:
            found = lib.comedi_find_subdevice_by_type(h, kind, 0)
            if found >= 0:
                return found
        raise DriverError(f"{self.params.device} ({self._board()}) has no {what} subdevice")

    def _board(self) -> str:
        board = self.lib.comedi_get_board_name(self.handle)
        driver = self.lib.comedi_get_driver_name(self.handle)
        return f"{(board or b'?').decode(errors='replace')} on " \
               f"{(driver or b'?').decode(errors='replace')}"

    def _range(self, subdevice: int, channel: int, code: int, what: str) -> comedilib.Range:
        lib, h = self.lib, self.handle
        n = lib.comedi_get_n_ranges(h, subdevice, channel)
        if code >= n:
            raise DriverError(f"{self.params.device} has no range {code} on subdevice "
                              f"{subdevice} channel {channel} for {what} (it has {n})")
        ptr = lib.comedi_get_range(h, subdevice, channel, code)
        if not ptr:
            raise DriverError(f"comedi_get_range({subdevice}, {channel}, {code}) failed: "
                              f"{comedilib.last_error(lib)}")
        r = ptr.contents
        return comedilib.Range(r.min, r.max, r.unit)

    def _describe(self) -> None:
        """Find the subdevices, check the wiring against them, read ranges and maxdata."""
        lib, h, p, rig = self.lib, self.handle, self.params, self.rig
        self.ai = self._subdevice(p.ai_subdevice, [comedilib.SUBD_AI], "analog input")
        self.aos = self._subdevice(p.ao_subdevice, [comedilib.SUBD_AO], "analog output")
        digital_in = [comedilib.SUBD_DI, comedilib.SUBD_DIO]
        digital_out = [comedilib.SUBD_DO, comedilib.SUBD_DIO]
        self.di = (self._subdevice(p.di_subdevice, digital_in, "digital input")
                   if rig.ready_bit >= 0 else -1)
        self.do = (self._subdevice(p.do_subdevice, digital_out, "digital output")
                   if rig.enable_bit >= 0 else -1)
        for name, subdevice, channels in (("pot_channel", self.ai, self.pot),
                                          ("tacho_channel", self.ai, self.tacho),
                                          ("ao_channel", self.aos, self.ao)):
            n = lib.comedi_get_n_channels(h, subdevice)
            for joint, c in zip(self.rig.names, channels):
                if c >= n:
                    raise DriverError(f"{p.device} has no channel {c} for rig.joints.{joint}."
                                      f"{name} (subdevice {subdevice} has {n})")
        for name, subdevice, bit in (("ready_bit", self.di, rig.ready_bit),
                                     ("enable_bit", self.do, rig.enable_bit)):
            if bit >= 0 and bit >= lib.comedi_get_n_channels(h, subdevice):
                raise DriverError(f"{p.device} has no digital line {bit} for rig.{name}")
        self.pot_ranges = [self._range(self.ai, j.pot_channel, j.pot_range, "rig pot_range")
                           for j in self.joints]
        self.tacho_ranges = [self._range(self.ai, j.tacho_channel, j.tacho_range,
                                         "rig tacho_range") for j in self.joints]
        self.ao_ranges = [self._range(self.aos, c, 0, "the D/A") for c in self.ao]
        self.pot_maxdata = [lib.comedi_get_maxdata(h, self.ai, c) for c in self.pot]
        self.tacho_maxdata = [lib.comedi_get_maxdata(h, self.ai, c) for c in self.tacho]
        self.ao_maxdata = [lib.comedi_get_maxdata(h, self.aos, c) for c in self.ao]
        self._pot_structs = [r.as_struct() for r in self.pot_ranges]
        self._tacho_structs = [r.as_struct() for r in self.tacho_ranges]
        self._ao_structs = [r.as_struct() for r in self.ao_ranges]
        self._code = comedilib.ctypes.c_uint(0)
        self._bits = comedilib.ctypes.c_uint(0)

        def span(r: comedilib.Range) -> str:
            return f"{r.min:g}..{r.max:g} {comedilib.UNITS.get(r.unit, '?')}"

        self.description = (f"comedi: {p.device} ({self._board()}): A/D subdevice {self.ai} "
                            f"pot {span(self.pot_ranges[0])}, tacho {span(self.tacho_ranges[0])}"
                            f", {self.pot_maxdata[0] + 1} codes; D/A subdevice {self.aos} "
                            f"{span(self.ao_ranges[0])}")

    def voltage_bounds(self) -> list[float]:
        """Per joint, what the amplifier can give the motor: the D/A's range (comedi's) through
        the rig's amplifier calibration, within its supply
        (:func:`rtloop.settings.rig.motor_bound`)."""
        return [motor_bound(self.rig, j, r.min, r.max)[0] for j, r in enumerate(self.ao_ranges)]

    def bound_reasons(self) -> list[str]:
        return [motor_bound(self.rig, j, r.min, r.max)[1] for j, r in enumerate(self.ao_ranges)]

    def motor_voltage(self, joint: int, volts: float) -> float:
        """The D/A code's voltage (linear over the channel's range) through the amplifier, as
        the rig table says them."""
        j, r = self.joints[joint], self.ao_ranges[joint]
        code = self.code(joint, volts)
        return amplifier_output(dac_output(code, r.min, r.max, self.ao_maxdata[joint]),
                                j.amplifier_gain, j.amplifier_offset, j.supply, j.dead_band)

    # ------------------------------------------------------------------ the tick

    def _read_code(self, subdevice: int, channel: int, range_code: int) -> int:
        if self.lib.comedi_data_read(self.handle, subdevice, channel, range_code, self.aref,
                                     comedilib.ctypes.byref(self._code)) < 0:
            raise DriverError(f"comedi_data_read(subdevice {subdevice}, channel {channel}) "
                              f"failed: {comedilib.last_error(self.lib)}")
        return self._code.value

    def read(self) -> Sample:
        lib, joints = self.lib, self.joints
        pot = [self._read_code(self.ai, j.pot_channel, j.pot_range) for j in joints]
        tacho = [self._read_code(self.ai, j.tacho_channel, j.tacho_range) for j in joints]
        for codes, maxdata, sensor in ((pot, self.pot_maxdata, "potentiometer"),
                                       (tacho, self.tacho_maxdata, "tacho")):
            for j, code in enumerate(codes):
                check_rails([code], maxdata[j], sensor)
        positions = [(lib.comedi_to_phys(raw, self._pot_structs[j], self.pot_maxdata[j])
                      - joints[j].pot_offset) / joints[j].pot_gain for j, raw in enumerate(pot)]
        velocities = [lib.comedi_to_phys(raw, self._tacho_structs[j], self.tacho_maxdata[j])
                      / joints[j].tacho_gain for j, raw in enumerate(tacho)]
        ready = self.rig.ready_bit
        if ready >= 0 and self._enabled and not self._digital_in(ready):
            raise DriverError("the amplifier is disabled (its ready line is low): no torque on "
                              "the joints")
        return Sample(time.monotonic(), positions, velocities, tuple(pot + tacho))

    def code(self, j: int, volts: float) -> int:
        """Joint ``j``'s D/A code for a motor voltage (comedilib's ``comedi_from_phys``);
        NaN -> 0 V."""
        joint = self.joints[j]
        return self.lib.comedi_from_phys((0.0 if volts != volts else volts)
                                         / joint.amplifier_gain + joint.amplifier_offset,
                                         self._ao_structs[j], self.ao_maxdata[j])

    def codes(self, voltages: Sequence[float]) -> list[int]:
        """The D/A codes of motor voltages, per joint (:meth:`code`)."""
        return [self.code(j, v) for j, v in enumerate(voltages)]

    def write(self, voltages: Sequence[float]) -> None:
        self.last_written = list(voltages)
        for channel, code in zip(self.ao, self.codes(voltages)):
            if self.lib.comedi_data_write(self.handle, self.aos, channel, 0, self.aref,
                                          code) < 0:
                raise DriverError(f"comedi_data_write(subdevice {self.aos}, channel {channel})"
                                  f" failed: {comedilib.last_error(self.lib)}")
        if not self._enabled:  # the run's first write: the codes, then the amplifier on
            self._digital_out(self.rig.enable_bit, True)
            self._enabled = True

    def _digital_in(self, bit: int) -> bool:
        self._bits.value = 0
        if self.lib.comedi_dio_bitfield2(self.handle, self.di, 0,
                                         comedilib.ctypes.byref(self._bits), 0) < 0:
            raise DriverError(f"comedi_dio_bitfield2(subdevice {self.di}) failed: "
                              f"{comedilib.last_error(self.lib)}")
        return bool(self._bits.value >> bit & 1)

    def _digital_out(self, bit: int, on: bool) -> None:
        bits = comedilib.ctypes.c_uint((1 << bit) if on else 0)
        if self.lib.comedi_dio_bitfield2(self.handle, self.do, 1 << bit,
                                         comedilib.ctypes.byref(bits), 0) < 0:
            raise DriverError(f"comedi_dio_bitfield2(subdevice {self.do}) failed: "
                              f"{comedilib.last_error(self.lib)}")

    def safe_stop(self) -> None:
        """0 V codes on every D/A channel and the amplifier disabled; never raises."""
        self.last_written = [0.0] * self.dof
        if self.handle is None or not hasattr(self, "_ao_structs"):
            return
        try:
            for channel, code in zip(self.ao, self.codes(self.last_written)):
                self.lib.comedi_data_write(self.handle, self.aos, channel, 0, self.aref, code)
            if self.rig.enable_bit >= 0:
                self._digital_out(self.rig.enable_bit, False)
        except Exception:  # noqa: BLE001 - a dead card must not hide the reason of the stop
            pass

    def close(self) -> None:
        if self.handle is not None:
            self.lib.comedi_close(self.handle)
            self.handle = None

