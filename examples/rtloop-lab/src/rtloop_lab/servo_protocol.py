"""The smart servo's UDP protocol: one datagram each way per period, little-endian, fixed size,
a CRC-32 (zlib's) over everything before it.

Request (driver -> servo), 21 bytes::

    "RS"  u8 version (1)  u8 op  u32 seq  f64 torque  u8 flags  u32 crc

``op``: 1 = command (``torque``, N m, is applied for one period and the servo's physics advance
one period: its clock is the command stream), 2 = stop (torque 0, the servo holds it until a
command; the reply's status says it took it), 3 = hello (no motion). ``flags`` is 0.

Reply (servo -> driver), 37 bytes::

    "RS"  u8 version  u8 op (the request's)  u32 seq (the request's)  f64 t  f64 q  f64 dq
    u8 status  u32 crc

``t`` (s) is the servo's time, ``q`` (rad) and ``dq`` (rad/s) its position and velocity after
the request, in SI units. ``status`` bit 0: stopped (torque 0 held). A datagram of another
size, magic, version or CRC is dropped, as is a reply whose seq is not the one awaited.
"""

from __future__ import annotations

import struct
import zlib

MAGIC, VERSION = b"RS", 1
COMMAND, STOP, HELLO = 1, 2, 3
STOPPED = 1
_REQUEST = struct.Struct("<2sBBIdB")
_REPLY = struct.Struct("<2sBBIdddB")
_CRC = struct.Struct("<I")
REQUEST_SIZE = _REQUEST.size + _CRC.size
REPLY_SIZE = _REPLY.size + _CRC.size


def _seal(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def _open(datagram: bytes, size: int) -> bytes | None:
    if len(datagram) != size:
        return None
    body, (crc,) = datagram[:-_CRC.size], _CRC.unpack(datagram[-_CRC.size:])
    if zlib.crc32(body) != crc or body[:2] != MAGIC or body[2] != VERSION:
        return None
    return body


def request(op: int, seq: int, torque: float = 0.0) -> bytes:
    return _seal(_REQUEST.pack(MAGIC, VERSION, op, seq & 0xFFFFFFFF, torque, 0))


def parse_request(datagram: bytes) -> tuple[int, int, float] | None:
    """``(op, seq, torque)``, or None for a datagram to drop."""
    body = _open(datagram, REQUEST_SIZE)
    if body is None:
        return None
    _, _, op, seq, torque, _ = _REQUEST.unpack(body)
    return (op, seq, torque) if op in (COMMAND, STOP, HELLO) else None


def reply(op: int, seq: int, t: float, q: float, dq: float, status: int) -> bytes:
    return _seal(_REPLY.pack(MAGIC, VERSION, op, seq, t, q, dq, status))


def parse_reply(datagram: bytes) -> tuple[int, int, float, float, float, int] | None:
    """``(op, seq, t, q, dq, status)``, or None for a datagram to drop."""
    body = _open(datagram, REPLY_SIZE)
    if body is None:
        return None
    _, _, op, seq, t, q, dq, status = _REPLY.unpack(body)
    return op, seq, t, q, dq, status
