"""The real comedilib (Debian's ``libcomedi0``), through ctypes: the calls a control loop makes.

Only what :mod:`drivers.comedi` needs, each with the signature of ``comedilib.h`` (0.11):
``comedi_open`` / ``comedi_close``, ``comedi_errno`` / ``comedi_strerror``, the queries
(``comedi_get_n_subdevices``, ``comedi_get_subdevice_type``, ``comedi_find_subdevice_by_type``,
``comedi_get_n_channels``, ``comedi_get_n_ranges``, ``comedi_get_maxdata``,
``comedi_get_range``, ``comedi_get_board_name``, ``comedi_get_driver_name``), the synchronous
I/O (``comedi_data_read``, ``comedi_data_write``, ``comedi_dio_bitfield2``) and comedilib's own
conversions ``comedi_to_phys`` / ``comedi_from_phys``, with ``comedi_set_global_oor_behavior``
(out-of-range codes, 0 and maxdata, read as NaN: comedilib's default).

:func:`load` finds the library or raises :class:`ComedilibMissing` with the line that says how
to install it. Nothing here needs a device: the conversions and ``comedi_open``'s refusal work on
any machine with the library, which is how the tests exercise this layer.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import math
from dataclasses import dataclass

# enum comedi_subdevice_type (comedi.h)
SUBD_UNUSED, SUBD_AI, SUBD_AO, SUBD_DI, SUBD_DO, SUBD_DIO = 0, 1, 2, 3, 4, 5
# analog references (comedi.h)
AREF_GROUND, AREF_COMMON, AREF_DIFF, AREF_OTHER = 0, 1, 2, 3
AREFS = {"ground": AREF_GROUND, "common": AREF_COMMON, "diff": AREF_DIFF, "other": AREF_OTHER}
# enum comedi_oor_behavior (comedilib.h)
OOR_NUMBER, OOR_NAN = 0, 1
# the unit of a comedi_range (comedi.h: UNIT_volt, UNIT_mA, UNIT_none)
UNITS = {0: "V", 1: "mA", 2: ""}

INSTALL_HINT = "install it with 'apt-get install libcomedi0' (Debian, Ubuntu)"


class ComedilibMissing(OSError):
    """libcomedi.so.0 is not on this machine."""


class ComediRange(ctypes.Structure):
    """``comedi_range``: ``double min, max; unsigned int unit``."""

    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


@dataclass(frozen=True)
class Range:
    """One range as the device reports it (``comedi_get_range``), in Python."""

    min: float
    max: float
    unit: int = 0

    def as_struct(self) -> ComediRange:
        return ComediRange(self.min, self.max, self.unit)


_u = ctypes.c_uint
_p = ctypes.c_void_p
# name -> (restype, argtypes), as declared in comedilib.h
_SIGNATURES = {
    "comedi_open": (_p, [ctypes.c_char_p]),
    "comedi_close": (ctypes.c_int, [_p]),
    "comedi_errno": (ctypes.c_int, []),
    "comedi_strerror": (ctypes.c_char_p, [ctypes.c_int]),
    "comedi_get_n_subdevices": (ctypes.c_int, [_p]),
    "comedi_get_subdevice_type": (ctypes.c_int, [_p, _u]),
    "comedi_find_subdevice_by_type": (ctypes.c_int, [_p, ctypes.c_int, _u]),
    "comedi_get_n_channels": (ctypes.c_int, [_p, _u]),
    "comedi_get_n_ranges": (ctypes.c_int, [_p, _u, _u]),
    "comedi_get_maxdata": (_u, [_p, _u, _u]),
    "comedi_get_range": (ctypes.POINTER(ComediRange), [_p, _u, _u, _u]),
    "comedi_get_board_name": (ctypes.c_char_p, [_p]),
    "comedi_get_driver_name": (ctypes.c_char_p, [_p]),
    "comedi_data_read": (ctypes.c_int, [_p, _u, _u, _u, _u, ctypes.POINTER(_u)]),
    "comedi_data_write": (ctypes.c_int, [_p, _u, _u, _u, _u, _u]),
    "comedi_dio_bitfield2": (ctypes.c_int, [_p, _u, _u, ctypes.POINTER(_u), _u]),
    "comedi_to_phys": (ctypes.c_double, [_u, ctypes.POINTER(ComediRange), _u]),
    "comedi_from_phys": (_u, [ctypes.c_double, ctypes.POINTER(ComediRange), _u]),
    "comedi_set_global_oor_behavior": (ctypes.c_int, [ctypes.c_int]),
}

_LIBRARIES: dict[str, ctypes.CDLL] = {}


def load(path: str | None = None) -> ctypes.CDLL:
    """libcomedi (or the library at ``path``), with every function of :data:`_SIGNATURES`
    declared; each loaded once.

    Raises :class:`ComedilibMissing` (one line: what is missing and how to install it)."""
    name = path or ctypes.util.find_library("comedi") or "libcomedi.so.0"
    if name in _LIBRARIES:
        return _LIBRARIES[name]
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        where = f" at {path}" if path else " (libcomedi.so.0)"
        raise ComedilibMissing(f"the comedi library{where} is not installed: "
                               f"{INSTALL_HINT}") from None
    missing = [f for f in _SIGNATURES if not hasattr(lib, f)]
    if missing:
        raise ComedilibMissing(f"{name} is not comedilib >= 0.10 (no {missing[0]}): "
                               f"{INSTALL_HINT}")
    for function, (restype, argtypes) in _SIGNATURES.items():
        f = getattr(lib, function)
        f.restype, f.argtypes = restype, argtypes
    lib.comedi_set_global_oor_behavior(OOR_NAN)  # comedilib's default, said explicitly
    _LIBRARIES[name] = lib
    return lib


def available() -> bool:
    """Whether libcomedi can be loaded here."""
    try:
        load()
    except ComedilibMissing:
        return False
    return True


def last_error(lib: ctypes.CDLL) -> str:
    """comedilib's message for its last error (``comedi_strerror(comedi_errno())``)."""
    code = lib.comedi_errno()
    text = lib.comedi_strerror(code)
    return text.decode(errors="replace") if text else f"error {code}"


def to_phys(data: int, rng: Range, maxdata: int) -> float:
    """``comedi_to_phys`` in Python, operation for operation (comedilib ``lib/range.c``):
    ``x = data; x /= maxdata; x *= (max - min); x += min``; NaN for the out-of-range codes 0 and
    maxdata (the ``COMEDI_OOR_NAN`` behaviour) and for maxdata 0."""
    if not maxdata or data == 0 or data == maxdata:
        return math.nan
    x = float(data)
    x /= maxdata
    x *= rng.max - rng.min
    x += rng.min
    return x


def from_phys(volts: float, rng: Range, maxdata: int) -> int:
    """``comedi_from_phys`` in Python (``lib/range.c``): ``s = (data - min) / (max - min) *
    maxdata``, clipped to 0..maxdata, then ``floor(s + 0.5)``. A NaN is refused (ValueError): in
    C it passes both clips and ``(lsampl_t) floor(NaN)`` is undefined (0 on x86, the D/A's
    bottom, which behind an offset amplifier is full negative voltage)."""
    if volts != volts:
        raise ValueError("comedi_from_phys of NaN is undefined")
    if not maxdata:
        return 0
    s = (volts - rng.min) / (rng.max - rng.min) * maxdata
    if s < 0:
        return 0
    if s > maxdata:
        return maxdata
    return math.floor(s + 0.5)


def open_error(path: str) -> str | None:
    """Why ``path`` cannot be a comedi device, before asking the library (None: it may be)."""
    import os
    import stat

    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return (f"no comedi device {path}: load the card's kernel driver and configure it "
                "(e.g. 'modprobe pcl818' then 'comedi_config /dev/comedi0 pcl818l 0x300'), "
                "or set driver.comedi.device")
    except OSError as exc:
        return f"cannot reach the comedi device {path}: {exc.strerror or exc}"
    if not stat.S_ISCHR(mode):
        return f"{path} is not a comedi device (not a character device)"
    if not os.access(path, os.R_OK | os.W_OK):
        return (f"no permission to use {path} (errno {errno.EACCES}): add this user to the "
                "device's group (e.g. 'iocard') or run as root")
    return None
