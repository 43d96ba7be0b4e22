"""The ``comedi`` driver: a real data-acquisition card through the Linux comedi drivers.

The paper's PCL-818L (comedi's ``pcl818`` kernel driver, board ``pcl818l``) or any card comedi
supports (NI PCI-6xxx through ``ni_pcimio``, Advantech PCI-17xx through ``adv_pci1710``, ...),
through the real comedilib (:mod:`drivers.comedilib`, Debian's ``libcomedi0``). Its table
(:class:`ComediParams`) holds the wiring and calibration keys too:

- position ``q = (comedi_to_phys(raw) - pot_offset) / pot_gain``, velocity
  ``q' = comedi_to_phys(raw) / tacho_gain``, with the ranges the DEVICE reports
  (``comedi_get_range``) and its ``maxdata`` (``comedi_get_maxdata``), converted by comedilib's
  own ``comedi_to_phys``; a code at a rail (0 or maxdata, NaN in comedilib) is a sensor fault;
- the D/A code ``comedi_from_phys(V / amplifier_gain + amplifier_offset)`` on the D/A's range 0;
- the amplifier enabled by DO bit ``enable_bit`` with the run's first write, its ready signal read
  on DI bit ``ready_bit`` (``comedi_dio_bitfield2``; -1: not wired).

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
from rtloop.errors import ConfigError, DriverError
from rtloop.settings import Section, read_setting, read_settings, setting


@dataclass(frozen=True)
class ComediParams:
    """``[driver.comedi]``: the device, its subdevices (-1: found by type), the analog
    reference of the inputs; then which channels and ranges carry each joint and the
    calibration that turns codes into units (unset channels: joint j on A/D 2j and 2j + 1,
    D/A j)."""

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
    supply: float = setting(12.0, "V: the amplifier's supply, the most it applies to a motor",
                            gt=0.0, le=1000.0)
    pot_channels: tuple[int, ...] | None = setting(None, "each joint's potentiometer A/D "
                                                         "channel (0..255); unset: 2j")
    tacho_channels: tuple[int, ...] | None = setting(None, "each joint's tacho A/D channel; "
                                                           "unset: 2j + 1")
    ao_channels: tuple[int, ...] | None = setting(None, "each joint's D/A channel; unset: j")
    pot_range: int = setting(0, "the pots' range index in the device's own table", ge=0, le=63)
    tacho_range: int = setting(0, "the tachos' range index", ge=0, le=63)
    pot_gain: float = setting(1.5, "V/rad: q = (v - pot_offset) / pot_gain", gt=0.0, le=1e3)
    pot_offset: float = setting(0.0, "V", ge=-100.0, le=100.0)
    tacho_gain: float = setting(5.0, "V per rad/s", gt=0.0, le=1e3)
    amplifier_gain: float = setting(2.4, "V/V: the D/A gets V / gain + offset",
                                      gt=0.0, le=1e3)
    amplifier_offset: float = setting(5.0, "V", ge=-100.0, le=100.0)
    enable_bit: int = setting(0, "the DO bit that enables the amplifier; -1: not wired",
                              ge=-1, le=31)
    ready_bit: int = setting(0, "the DI bit of its ready signal; -1: not wired", ge=-1, le=31)


def _channel_numbers(s: Section, name: str) -> tuple[int, ...] | None:
    """An array of at most 64 channel numbers, or None if absent (integers: not read_setting's
    arrays of numbers)."""
    if not s.has(name):
        return None
    values = s.raw(name)
    if not isinstance(values, list) or len(values) > 64 or not all(
            isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 256 for v in values):
        raise s.error(name, "must be an array of channel numbers (integers 0..255)")
    return tuple(values)


def parse(s: Section) -> ComediParams:
    device = read_setting(ComediParams, s, "device")
    if not device.startswith("/dev/") or len(device) > 256:
        raise s.error("device", f"must be a device node under /dev/ (got {device[:80]!r})")
    params = read_settings(ComediParams, s, device=device,
                           pot_channels=_channel_numbers(s, "pot_channels"),
                           tacho_channels=_channel_numbers(s, "tacho_channels"),
                           ao_channels=_channel_numbers(s, "ao_channels"))
    s.finish()
    return params


class ComediDriver(Driver):
    """See the module docstring."""

    kind = "comedi"
    steppable = False  # a real card runs on its own time: never in lockstep

    def __init__(self, params: ComediParams, config: Any) -> None:
        self.params, self.config = params, config
        self.dof = config.plant.dof
        self.pot = self._channels(params.pot_channels, [2 * j for j in range(self.dof)],
                                  "pot_channels")
        self.tacho = self._channels(params.tacho_channels, [2 * j + 1 for j in range(self.dof)],
                                    "tacho_channels")
        self.ao = self._channels(params.ao_channels, list(range(self.dof)), "ao_channels")
        self.aref = comedilib.AREFS[params.aref]
        self.lib: Any = None
        self.handle: int | None = None
        self.description = ""
        self._enabled = False
        self.last_written: list[float] = [0.0] * self.dof

    def _channels(self, given: tuple[int, ...] | None, default: list[int], name: str,
                  ) -> list[int]:
        if given is None:
            return default
        if len(given) != self.dof:
            raise ConfigError(self.config.file, f"driver.comedi.{name}",
                              f"needs one channel per joint ({self.dof}, got {len(given)})")
        return list(given)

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
        self._enabled = p.enable_bit < 0  # enabled by the first write, as the daq driver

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
        lib, h, p = self.lib, self.handle, self.params
        self.ai = self._subdevice(p.ai_subdevice, [comedilib.SUBD_AI], "analog input")
        self.aos = self._subdevice(p.ao_subdevice, [comedilib.SUBD_AO], "analog output")
        digital_in = [comedilib.SUBD_DI, comedilib.SUBD_DIO]
        digital_out = [comedilib.SUBD_DO, comedilib.SUBD_DIO]
        self.di = (self._subdevice(p.di_subdevice, digital_in, "digital input")
                   if p.ready_bit >= 0 else -1)
        self.do = (self._subdevice(p.do_subdevice, digital_out, "digital output")
                   if p.enable_bit >= 0 else -1)
        for name, subdevice, channels in (("pot_channels", self.ai, self.pot),
                                          ("tacho_channels", self.ai, self.tacho),
                                          ("ao_channels", self.aos, self.ao)):
            n = lib.comedi_get_n_channels(h, subdevice)
            bad = [c for c in channels if c >= n]
            if bad:
                raise DriverError(f"{p.device} has no channel {bad[0]} for "
                                  f"driver.comedi.{name} (subdevice {subdevice} has {n})")
        for name, subdevice, bit in (("ready_bit", self.di, p.ready_bit),
                                     ("enable_bit", self.do, p.enable_bit)):
            if bit >= 0 and bit >= lib.comedi_get_n_channels(h, subdevice):
                raise DriverError(f"{p.device} has no digital line {bit} for "
                                  f"driver.comedi.{name}")
        self.pot_ranges = [self._range(self.ai, c, p.pot_range, "pot_range") for c in self.pot]
        self.tacho_ranges = [self._range(self.ai, c, p.tacho_range, "tacho_range")
                             for c in self.tacho]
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
        """Per joint, the most the hardware applies: the amplifier's ``supply``, or less where
        the D/A's range through the amplifier's calibration cannot command that much."""
        p = self.params
        return [min(p.supply, abs(p.amplifier_gain)
                    * max(r.max - p.amplifier_offset, p.amplifier_offset - r.min))
                for r in self.ao_ranges]

    # ------------------------------------------------------------------ the tick

    def _read_code(self, subdevice: int, channel: int, range_code: int) -> int:
        if self.lib.comedi_data_read(self.handle, subdevice, channel, range_code, self.aref,
                                     comedilib.ctypes.byref(self._code)) < 0:
            raise DriverError(f"comedi_data_read(subdevice {subdevice}, channel {channel}) "
                              f"failed: {comedilib.last_error(self.lib)}")
        return self._code.value

    def read(self) -> Sample:
        p, lib = self.params, self.lib
        pot = [self._read_code(self.ai, c, p.pot_range) for c in self.pot]
        tacho = [self._read_code(self.ai, c, p.tacho_range) for c in self.tacho]
        for codes, maxdata, sensor in ((pot, self.pot_maxdata, "potentiometer"),
                                       (tacho, self.tacho_maxdata, "tacho")):
            for j, code in enumerate(codes):
                check_rails([code], maxdata[j], sensor)
        positions = [(lib.comedi_to_phys(raw, self._pot_structs[j], self.pot_maxdata[j])
                      - p.pot_offset) / p.pot_gain for j, raw in enumerate(pot)]
        velocities = [lib.comedi_to_phys(raw, self._tacho_structs[j], self.tacho_maxdata[j])
                      / p.tacho_gain for j, raw in enumerate(tacho)]
        if p.ready_bit >= 0 and self._enabled and not self._digital_in(p.ready_bit):
            raise DriverError("the amplifier is disabled (its ready line is low): no torque on "
                              "the joints")
        return Sample(time.monotonic(), positions, velocities, tuple(pot + tacho))

    def codes(self, voltages: Sequence[float]) -> list[int]:
        """The D/A codes of motor voltages (comedilib's ``comedi_from_phys``); NaN -> 0 V."""
        p = self.params
        return [self.lib.comedi_from_phys((0.0 if v != v else v) / p.amplifier_gain
                                          + p.amplifier_offset, self._ao_structs[j],
                                          self.ao_maxdata[j])
                for j, v in enumerate(voltages)]

    def write(self, voltages: Sequence[float]) -> None:
        self.last_written = list(voltages)
        for channel, code in zip(self.ao, self.codes(voltages)):
            if self.lib.comedi_data_write(self.handle, self.aos, channel, 0, self.aref,
                                          code) < 0:
                raise DriverError(f"comedi_data_write(subdevice {self.aos}, channel {channel})"
                                  f" failed: {comedilib.last_error(self.lib)}")
        if not self._enabled:  # the run's first write: the codes, then the amplifier on
            self._digital_out(self.params.enable_bit, True)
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
            if self.params.enable_bit >= 0:
                self._digital_out(self.params.enable_bit, False)
        except Exception:  # noqa: BLE001 - a dead card must not hide the reason of the stop
            pass

    def close(self) -> None:
        if self.handle is not None:
            self.lib.comedi_close(self.handle)
            self.handle = None

