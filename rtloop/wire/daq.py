"""The DAQ card link: what the ``daq`` driver and the emulated card (or any server of the same
protocol) both speak, so neither end imports the other.

- Subdevices, numbered as comedi's ``pcl818`` driver numbers them: 0 A/D, 1 D/A, 2 DI, 3 DO.
- comedi's conversions between raw codes and volts (:func:`comedi_to_phys`,
  :func:`comedi_from_phys`), a D/A's output for a code (:func:`dac_output`), the host side of
  the output stage (:func:`dac_code`) and the amplifier behind it (:func:`amplifier_output`):
  the in-process path, the emulated card and the driver convert with these very functions (the
  driver, to log the voltage its rig table says the motor gets).
- Where the card listens (:func:`endpoint_problem`: one check for ``[emulator] endpoint`` and
  ``[driver.daq] endpoint``).
- The exchange: small msgpack maps with str keys over ZeroMQ REQ/REP, at most
  :data:`MAX_MESSAGE` bytes, read back with bounded lengths (:func:`unpack`); the request and
  reply fields are described in :mod:`emulator.server`.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack

from rtloop.wire import shm

PROTOCOL = 1
SUBDEV_AI, SUBDEV_AO, SUBDEV_DI, SUBDEV_DO = 0, 1, 2, 3
MAX_MESSAGE = 64 * 1024  # bytes: zmq.MAXMSGSIZE on both ends of the link
UNPACK_LIMITS: dict[str, Any] = {"max_str_len": 1024, "max_bin_len": 0, "max_ext_len": 0,
                 "max_array_len": 512, "max_map_len": 32}


MAX_ENDPOINT = 200  # characters of an endpoint (an ipc:// path, a host name)


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with ``endpoint`` as the card link's address, or None: an ``ipc://PATH``,
    ``tcp://HOST:PORT`` (``*`` as the port: a free one, for the emulator) or ``shm://NAME``
    (:mod:`rtloop.wire.shm`, this machine only) of at most :data:`MAX_ENDPOINT` characters."""
    if not endpoint.startswith(("ipc://", "tcp://", shm.SCHEME)) or len(endpoint) > MAX_ENDPOINT:
        return f"must be ipc://PATH, tcp://HOST:PORT or shm://NAME (got {endpoint!r})"
    if endpoint.startswith(shm.SCHEME):
        try:
            shm.path_of(endpoint)
        except shm.LinkError as exc:
            return str(exc)
    return None


def unpack(data: bytes) -> Any:
    """msgpack with bounded lengths, str keys only; raises ValueError on anything else."""
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True, **UNPACK_LIMITS)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError) as exc:
        raise ValueError(f"not a msgpack message ({type(exc).__name__}: {exc})") from None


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


def dac_code(volts: float, gain: float, offset: float, da_range: float, maxdata: int) -> int:
    """The host side of the output stage: the D/A code for a motor voltage, with the amplifier's
    calibration (``v_dac = volts / gain + offset``) and comedi's ``from_phys``."""
    return comedi_from_phys(volts / gain + offset, 0.0, da_range, maxdata)


def amplifier_output(v_dac: float, gain: float, offset: float, supply: float,
                     dead_band: float) -> float:
    """The card side of the output stage: the motor's voltage for ``v_dac`` at the amplifier's
    input, ``gain (v_dac - offset)`` saturated at +-``supply``, then the dead band (``|v| <=
    dead_band`` gives 0 V, beyond it ``v`` less the band)."""
    v = gain * (v_dac - offset)
    v = supply if v > supply else -supply if v < -supply else v
    if dead_band:
        v = 0.0 if -dead_band <= v <= dead_band else v - dead_band if v > 0 else v + dead_band
    return v
