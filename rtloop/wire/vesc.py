"""The VESC motor controller's CAN frames: pure encode / decode, no bus.

Read off the VESC firmware (vedderb/bldc, ``comm/comm_can.c`` and ``datatypes.h``). Every frame
is a 29-bit extended frame, ``id = packet << 8 | controller_id`` (controller id 255 addresses
every drive), payloads big-endian:

=========== ====== === ==========================================================================
frame       packet len payload
=========== ====== === ==========================================================================
SET_DUTY    0      4   int32 duty * 1e5 (the drive clamps to its max duty, default +-0.95)
SET_CURRENT 1      4   int32 motor current (A) * 1e3 (6 bytes: + int16 off delay * 1e3, ignored)
STATUS      9      8   int32 ERPM, int16 motor current (A) * 10, int16 duty * 1000
STATUS_4    16     8   int16 T_fet * 10, int16 T_motor * 10 (deg C), int16 input current * 10,
                       int16 pid_pos * 50 (motor shaft angle, 0..360 deg)
PING        17     1   uint8 id of the sender (the PONG goes to it)
PONG        18     2   uint8 own controller id, uint8 hardware type (0: a VESC)
STATUS_5    27     8   int32 tachometer (counts), int16 V_in * 10, int16 reserved (0)
=========== ====== === ==========================================================================

What the status values mean, in the firmware (read before trusting them as a position):

- ERPM is electrical: ``mc_interface_get_rpm`` is the motor's RPM times its pole pairs.
- The tachometer (``mcpwm_foc.c`` ``mcpwm_foc_adc_int_handler`` for FOC, ``mcpwm.c``
  ``update_rpm_tacho`` for BLDC) counts 60-degree steps of the electrical angle, 6 per electrical
  revolution, so ``6 * pole_pairs`` per motor turn, from the drive's boot (its first count jumps by
  the boot position's step, -2..3): its zero is the boot position, unrelated to pid_pos's. A
  brushed (``MOTOR_TYPE_DC``) motor has no commutation and its tachometer stays at 0.
- pid_pos (``mc_interface_get_pid_pos_now``, ``mcpwm_foc.c`` "Track position control angle") is,
  with an encoder, the encoder's angle; without one (hall sensors, sensorless), the rotor's
  *electrical* phase ``RAD2DEG_f(state_now->phase)``. Either is divided by ``p_pid_ang_div``
  (an accumulator across its wraps when it is not 1), minus ``p_pid_offset``, modulo 360.
- The status frames go out only if enabled: ``CAN Messages Rate 1/2`` (``can_status_msgs_r1/r2``,
  bit 0 STATUS, 1 STATUS_2, 2 STATUS_3, 3 STATUS_4, 4 STATUS_5, 5 STATUS_6) at ``CAN Status Rate
  1/2`` Hz (``comm_can.c`` ``cancom_status_thread``); both masks are 0 on a stock drive
  (``appconf_default.h``), which then sends nothing at all.
- A PING is answered with ``data[0]`` = the id the PING was addressed to: 255 for a broadcast
  PING, whichever drive answers (``comm_can.c`` ``decode_msg``, ``CAN_PACKET_PING``).

Scaling follows the firmware: a float is multiplied by its scale and cast to an integer, and the
C cast truncates toward zero, so ``encode`` truncates (``int()``), and ``decode`` divides. Where
the firmware's cast would overflow (undefined in C) ``encode`` saturates at the integer's range.
``rtloop/wire/vesc.dbc`` describes the same frames for cantools, SavvyCAN and candump users.
"""

from __future__ import annotations

import math
import struct
from dataclasses import MISSING, dataclass

from rtloop.settings.declare import Section, read_settings, setting
from rtloop.system import endpoints

SET_DUTY = 0
SET_CURRENT = 1
STATUS = 9
STATUS_4 = 16
PING = 17
PONG = 18
STATUS_5 = 27
STATUS_2, STATUS_3, STATUS_6 = 14, 15, 58  # energy counters and ADCs: not used here

# Status message bits of can_status_msgs_r1/r2 (comm_can.c send_can_status), in sending order.
STATUS_BITS = ((0, STATUS), (1, STATUS_2), (2, STATUS_3), (3, STATUS_4), (4, STATUS_5),
               (5, STATUS_6))
NEEDED_STATUS_MSGS = 0x19  # STATUS, STATUS_4, STATUS_5: what the driver reads

# The rtloop emulated drive's own handshake: packet ids far above the firmware's (<= 68), which
# a VESC ignores (decode_msg has no case for them). See :func:`encode_hello`.
RTLOOP_HELLO = 0xF0
RTLOOP_HELLO_REPLY = 0xF1

BROADCAST_ID = 255  # a command to controller id 255 reaches every drive
HW_TYPE_VESC = 0

NAMES = {SET_DUTY: "SET_DUTY", SET_CURRENT: "SET_CURRENT", STATUS: "STATUS",
         STATUS_4: "STATUS_4", PING: "PING", PONG: "PONG", STATUS_5: "STATUS_5",
         STATUS_2: "STATUS_2", STATUS_3: "STATUS_3", STATUS_6: "STATUS_6",
         RTLOOP_HELLO: "RTLOOP_HELLO", RTLOOP_HELLO_REPLY: "RTLOOP_HELLO_REPLY"}

# Scales of the firmware (value * scale -> integer on the wire).
DUTY_SCALE = 1e5
CURRENT_COMMAND_SCALE = 1e3
STATUS_CURRENT_SCALE = 10.0
STATUS_DUTY_SCALE = 1e3
TEMPERATURE_SCALE = 10.0
PID_POS_SCALE = 50.0
V_IN_SCALE = 10.0

_INT32 = (-(2**31), 2**31 - 1)
_INT16 = (-(2**15), 2**15 - 1)
_I32 = struct.Struct(">i")
_STATUS = struct.Struct(">ihh")
_STATUS_4 = struct.Struct(">hhhh")
_STATUS_5 = struct.Struct(">ihh")


class FrameError(ValueError):
    """A payload that does not have the layout of its packet (wrong length)."""


def frame_id(packet: int, controller_id: int) -> int:
    """The 29-bit extended id ``packet << 8 | controller_id``."""
    return (packet << 8) | (controller_id & 0xFF)


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(packet, controller_id)`` of an extended id."""
    return (arbitration_id >> 8) & 0x1FFFFF, arbitration_id & 0xFF


def to_int(value: float, scale: float, bits: int = 32) -> int:
    """``(intN_t)(value * scale)``: truncation toward zero, saturated at the range."""
    lo, hi = _INT32 if bits == 32 else _INT16
    scaled = value * scale
    if scaled != scaled:  # NaN: nothing sensible to send; a zero command is the safe one
        return 0
    if scaled >= hi:
        return hi
    if scaled <= lo:
        return lo
    return int(scaled)


def _check(data: bytes | bytearray, length: int, name: str, exact: bool = True) -> None:
    if len(data) < length or (exact and len(data) != length):
        raise FrameError(f"{name}: {len(data)} bytes, expected {length}")


# ---------------------------------------------------------------------------- commands


def encode_set_duty(duty: float) -> bytes:
    return _I32.pack(to_int(duty, DUTY_SCALE))


def decode_set_duty(data: bytes | bytearray) -> float:
    _check(data, 4, "SET_DUTY")
    return _I32.unpack(data)[0] / DUTY_SCALE


def encode_set_current(current: float) -> bytes:
    return _I32.pack(to_int(current, CURRENT_COMMAND_SCALE))


def decode_set_current(data: bytes | bytearray) -> float:
    """4 bytes, or 6 with the firmware's optional off-delay (ignored here)."""
    if len(data) not in (4, 6):
        raise FrameError(f"SET_CURRENT: {len(data)} bytes, expected 4 or 6")
    return _I32.unpack_from(data)[0] / CURRENT_COMMAND_SCALE


def encode_ping(sender_id: int) -> bytes:
    return bytes((sender_id & 0xFF,))


def decode_ping(data: bytes | bytearray) -> int:
    """The id the PONG must be addressed to."""
    _check(data, 1, "PING")
    return data[0]


def encode_pong(controller_id: int, hw_type: int = HW_TYPE_VESC) -> bytes:
    return bytes((controller_id & 0xFF, hw_type & 0xFF))


def decode_pong(data: bytes | bytearray) -> tuple[int, int]:
    """``(controller_id, hw_type)``; old firmware sends 1 byte (a VESC then)."""
    if len(data) not in (1, 2):
        raise FrameError(f"PONG: {len(data)} bytes, expected 2")
    return data[0], data[1] if len(data) == 2 else HW_TYPE_VESC


# ---------------------------------------------------------------------------- rtloop hello

CLOCKS = ("lockstep", "realtime")
_HELLO = struct.Struct(">BI")  # clock index, period (us)


def encode_hello(clock: str, period: float) -> bytes:
    """The driver's hello to the emulated drive (to the broadcast id, from the host id): the
    run's clock and period. Only the rtloop emulator answers; a VESC ignores the packet.

    The emulator compares them with its own (the DAQ emulator's ``hello`` does the same) and,
    when they agree, resets its plant and drives to rest for the new run."""
    return _HELLO.pack(CLOCKS.index(clock), round(period * 1e6))


def decode_hello(data: bytes | bytearray) -> tuple[str, float]:
    """``(clock, period)`` of a hello or of its reply."""
    _check(data, _HELLO.size, "RTLOOP_HELLO")
    index, period_us = _HELLO.unpack(data)
    if index >= len(CLOCKS):
        raise FrameError(f"RTLOOP_HELLO: clock {index}, expected 0 or 1")
    return CLOCKS[index], period_us * 1e-6


_HELLO_REPLY = struct.Struct(">BIB")  # clock index, period (us), busy (0/1)


def encode_hello_reply(clock: str, period: float, busy: bool = False) -> bytes:
    """The emulator's answer: its own clock and period, and whether it is serving another run
    (a command came within :data:`emulator.can_drive.BUSY_S` of wall time: it then keeps its
    state; the driver asks again, and refuses the run if it stays busy)."""
    return _HELLO_REPLY.pack(CLOCKS.index(clock), round(period * 1e6), int(busy))


def decode_hello_reply(data: bytes | bytearray) -> tuple[str, float, bool]:
    """``(clock, period, busy)`` of a hello's reply."""
    _check(data, _HELLO_REPLY.size, "RTLOOP_HELLO_REPLY")
    index, period_us, busy = _HELLO_REPLY.unpack(data)
    if index >= len(CLOCKS) or busy > 1:
        raise FrameError(f"RTLOOP_HELLO_REPLY: clock {index}, busy {busy}")
    return CLOCKS[index], period_us * 1e-6, bool(busy)


# ---------------------------------------------------------------------------- status


@dataclass(frozen=True)
class Status:
    """STATUS (packet 9): electrical RPM, motor current (A), duty now (-1..1)."""

    erpm: float
    current: float
    duty: float


@dataclass(frozen=True)
class Status4:
    """STATUS_4 (packet 16): temperatures (deg C), input current (A), pid_pos (deg, 0..360)."""

    temp_fet: float
    temp_motor: float
    current_in: float
    pid_pos: float


@dataclass(frozen=True)
class Status5:
    """STATUS_5 (packet 27): tachometer (counts, signed), input voltage V_in (V)."""

    tachometer: int
    v_in: float


def encode_status(erpm: float, current: float, duty: float) -> bytes:
    return _STATUS.pack(to_int(erpm, 1.0), to_int(current, STATUS_CURRENT_SCALE, 16),
                        to_int(duty, STATUS_DUTY_SCALE, 16))


def decode_status(data: bytes | bytearray) -> Status:
    _check(data, 8, "STATUS")
    erpm, current, duty = _STATUS.unpack(data)
    return Status(float(erpm), current / STATUS_CURRENT_SCALE, duty / STATUS_DUTY_SCALE)


def encode_status_4(temp_fet: float, temp_motor: float, current_in: float,
                    pid_pos: float) -> bytes:
    return _STATUS_4.pack(to_int(temp_fet, TEMPERATURE_SCALE, 16),
                          to_int(temp_motor, TEMPERATURE_SCALE, 16),
                          to_int(current_in, STATUS_CURRENT_SCALE, 16),
                          to_int(pid_pos, PID_POS_SCALE, 16))


def decode_status_4(data: bytes | bytearray) -> Status4:
    _check(data, 8, "STATUS_4")
    fet, motor, current_in, pos = _STATUS_4.unpack(data)
    return Status4(fet / TEMPERATURE_SCALE, motor / TEMPERATURE_SCALE,
                   current_in / STATUS_CURRENT_SCALE, pos / PID_POS_SCALE)


def encode_status_5(tachometer: int, v_in: float) -> bytes:
    return _STATUS_5.pack(to_int(tachometer, 1.0), to_int(v_in, V_IN_SCALE, 16), 0)


def decode_status_5(data: bytes | bytearray) -> Status5:
    _check(data, 8, "STATUS_5")
    tacho, v_in, _reserved = _STATUS_5.unpack(data)
    return Status5(tacho, v_in / V_IN_SCALE)


# ---------------------------------------------------------------------------- mounting


@dataclass(frozen=True)
class Mounting:
    """How one drive sits on one joint: its controller id, the gear between motor and joint
    (motor turns per joint turn), the sign (+1: positive duty turns the joint positive) and the
    motor's pole pairs (ERPM = pole_pairs * RPM).

    The driver and the emulated drive use the same conversions, so a test of them here covers
    both ends of the link. The fields are the keys of ``[driver.can.joints.<joint>]`` (what the
    driver believes), declared once: ``[emulator.can.joints.<joint>]`` reads the same keys for
    how the emulated drive really is, by default what the driver believes.
    """

    controller_id: int = setting(MISSING, "VESC Tool: App Settings > General > VESC ID",
                                 ge=0, le=254)
    gear_ratio: float = setting(1.0, "motor turns per joint turn", gt=0.0)
    sign: int = setting(1, "1, or -1 if positive duty turns the joint negative",
                        ge=-1, le=1)
    pole_pairs: int = setting(1, "the motor's poles / 2: ERPM = pole_pairs x RPM",
                              ge=1, le=1000)

    def motor_angle(self, position: float) -> float:
        """Motor shaft angle (rad) of a joint position (rad)."""
        return self.sign * self.gear_ratio * position

    def joint_position(self, motor_degrees: float) -> float:
        """Joint position (rad) of an unwrapped motor angle (deg)."""
        return self.sign * math.radians(motor_degrees) / self.gear_ratio

    def erpm(self, velocity: float) -> float:
        """Electrical RPM of a joint velocity (rad/s)."""
        return self.sign * self.gear_ratio * velocity * (30.0 / math.pi) * self.pole_pairs

    def joint_velocity(self, erpm: float) -> float:
        """Joint velocity (rad/s) of an electrical RPM."""
        return self.sign * erpm / self.pole_pairs * (math.pi / 30.0) / self.gear_ratio

    @property
    def tacho_step(self) -> float:
        """Motor degrees per tachometer count: 6 counts per electrical revolution (BLDC, FOC)."""
        return 60.0 / self.pole_pairs

    @property
    def counts_per_joint_turn(self) -> float:
        """Tachometer counts per joint turn: 6 x pole pairs x gear ratio."""
        return 6.0 * self.pole_pairs * self.gear_ratio


# ---------------------------------------------------------------------------- one joint's drive
# What [driver.can.joints.<joint>] says of its drive: read by the driver (what it believes) and
# by the emulated drive (the defaults of what it is), with the same checks.

SOURCES = ("tachometer", "pid_pos", "both")
MOTOR_TYPES = ("foc", "bldc", "dc")  # mc_configuration.motor_type: FOC, BLDC, DC (brushed)


@dataclass(frozen=True)
class JointDrive(Mounting):
    """``[driver.can.joints.<joint>]``: the drive's mounting and where the joint's position
    comes from (``position_source``, ``encoder``, ``p_pid_ang_div``, ``motor_type``: what the
    driver believes of the drive; see :mod:`drivers.can`)."""

    position_source: str = setting("tachometer", "pid_pos and both need an encoder",
                                   choices=SOURCES)
    encoder: bool = setting(False, "the drive has one: pid_pos is its angle, not the phase")
    p_pid_ang_div: float = setting(1.0, "pid_pos's divider, as set on the drive (FOC only)",
                                  gt=0.0, le=1e6)
    motor_type: str = setting("foc", "dc: a brushed motor (no tachometer)",
                              choices=MOTOR_TYPES)

    @property
    def uses_pid_pos(self) -> bool:
        return self.position_source != "tachometer"


def parse_joint_drive(j: Section) -> JointDrive:
    """One ``[driver.can.joints.<joint>]`` table, checked against what the firmware sends for
    that motor and sensor; finishes ``j``."""
    drive = read_settings(JointDrive, j)
    if drive.sign == 0:
        raise j.error("sign", "must be 1 or -1 (got 0)")
    if drive.motor_type == "dc" and drive.position_source != "pid_pos":
        raise j.error("position_source", "a DC (brushed) motor's tachometer never counts "
                      "(mcpwm.c update_rpm_tacho runs for BLDC commutation only): use "
                      "\"pid_pos\" with encoder = true")
    if drive.motor_type == "dc" and drive.pole_pairs != 1:
        raise j.error("pole_pairs", "a DC motor's RPM is its encoder's shaft RPM, no pole "
                      "pairs: leave it 1")
    if drive.motor_type != "foc" and drive.p_pid_ang_div != 1.0:
        raise j.error("p_pid_ang_div", f"only FOC divides pid_pos (mcpwm_foc.c); a "
                      f"{drive.motor_type} drive sends the encoder's angle: leave it 1")
    if drive.uses_pid_pos and not drive.encoder:
        raise j.error("position_source", f"{drive.position_source!r} needs encoder = true: "
                      "without an encoder the firmware's pid_pos is the rotor's electrical "
                      "phase (mcpwm_foc.c), not a shaft angle; use \"tachometer\"")
    j.finish()
    return drive


# ---------------------------------------------------------------------------- the link
# What both ends read of [driver.can]: the bus, and where the emulated drive's socketcand server
# listens (the driver declares the rest of the table over this, drivers.can.CanParams).


@dataclass(frozen=True, kw_only=True)
class CanLink:
    """The link keys of ``[driver.can]``: the python-can bus (``can.Bus(interface, channel,
    ...)``) and the host's id on it."""

    interface: str = setting("socketcand", "python-can's: socketcan, virtual, pcan, ...")
    channel: str = setting(endpoints.CAN_CHANNEL, "the bus (socketcand's or SocketCAN's)")
    bitrate: int | None = setting(None, "bit/s, if the interface sets it; unset: the bus's",
                                  ge=1000, le=8_000_000)
    host: str = setting(endpoints.CAN_EMULATOR_HOST, "socketcand: the server's host")
    port: int = setting(endpoints.CAN_EMULATOR_PORT, "socketcand: its port (a spawned one: any "
                                                     "free)", ge=0, le=65535)
    tcp_tune: bool = setting(True, "socketcand: TCP_NODELAY and quick ACKs")
    host_id: int = setting(254, "our id in PING frames, no drive's", ge=0, le=254)
