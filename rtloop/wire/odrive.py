"""ODrive's CAN Simple protocol: pure encode / decode, no bus, and the names of its states, modes
and errors.

Read off the firmware (odriverobotics/ODrive, fw-v0.5.6: ``Firmware/communication/can/
can_simple.cpp`` and ``can_simple.hpp``, ``can_helpers.hpp``, the enums of
``Firmware/odrive-interface.yaml``, ``MotorControl/axis.cpp`` and ``controller.cpp``), not off its
DBC: the v0.5.6 ``tools/odrive-cansimple.dbc`` labels Set_Input_Vel's Input_Vel in "rev" and
Input_Torque_FF in "rev/s", where ``set_input_vel_callback`` takes ``input_vel_`` (turn/s) and
``input_torque_`` (N m); rtloop's own DBC (``rtloop/wire/odrive.dbc``, :mod:`rtloop.wire.
odrive_dbc`) has the firmware's units.

Frames: each axis is a node, an 11-bit id ``node_id << 5 | cmd_id`` (node 0..63, command 0..31;
``get_node_id`` / ``get_cmd_id``), every payload little-endian (``can_getSignal(..., isIntel =
true)``), floats IEEE 754. The firmware reads an 8-byte buffer whatever the frame's length (a
shorter frame's missing bytes are 0); a "Get_" command is answered when the request is a remote
frame or has no data (``if (msg.rtr || msg.len == 0)``), and the cyclic ones also go out on
their own (heartbeat every ``heartbeat_rate_ms``, 100 by default; encoder estimates every
``encoder_rate_ms``, 10).

The watchdog (``Axis::watchdog_feed``, ``watchdog_check``, ``main.cpp``'s control loop): **every**
frame addressed to the axis feeds it (``do_command`` feeds before it looks at the command, a
request for the encoder estimates as well as a setpoint), and so does entering closed loop
control. With ``axis.config.enable_watchdog`` (off on a stock ODrive) and no frame for
``watchdog_timeout`` s, the axis error WATCHDOG_TIMER_EXPIRED is set, the motor disarmed and the
axis goes to IDLE; it stays there until the error is cleared (Clear_Errors) and closed loop is
requested again. A master that feeds it with setpoints each tick stops the motor by dying.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

NMT = 0x00
HEARTBEAT = 0x01
ESTOP = 0x02
GET_MOTOR_ERROR = 0x03
GET_ENCODER_ERROR = 0x04
GET_SENSORLESS_ERROR = 0x05
SET_AXIS_NODE_ID = 0x06
SET_AXIS_STATE = 0x07
SET_AXIS_STARTUP_CONFIG = 0x08
GET_ENCODER_ESTIMATES = 0x09
GET_ENCODER_COUNT = 0x0A
SET_CONTROLLER_MODE = 0x0B
SET_INPUT_POS = 0x0C
SET_INPUT_VEL = 0x0D
SET_INPUT_TORQUE = 0x0E
SET_LIMITS = 0x0F
START_ANTICOGGING = 0x10
SET_TRAJ_VEL_LIMIT = 0x11
SET_TRAJ_ACCEL_LIMITS = 0x12
SET_TRAJ_INERTIA = 0x13
GET_IQ = 0x14
GET_SENSORLESS_ESTIMATES = 0x15
REBOOT = 0x16
GET_BUS_VOLTAGE_CURRENT = 0x17
CLEAR_ERRORS = 0x18
SET_LINEAR_COUNT = 0x19
SET_POS_GAIN = 0x1A
SET_VEL_GAINS = 0x1B
GET_ADC_VOLTAGE = 0x1C
GET_CONTROLLER_ERROR = 0x1D

COMMANDS = {
    NMT: "NMT", HEARTBEAT: "Heartbeat", ESTOP: "Estop", GET_MOTOR_ERROR: "Get_Motor_Error",
    GET_ENCODER_ERROR: "Get_Encoder_Error", GET_SENSORLESS_ERROR: "Get_Sensorless_Error",
    SET_AXIS_NODE_ID: "Set_Axis_Node_ID", SET_AXIS_STATE: "Set_Axis_State",
    SET_AXIS_STARTUP_CONFIG: "Set_Axis_Startup_Config",
    GET_ENCODER_ESTIMATES: "Get_Encoder_Estimates", GET_ENCODER_COUNT: "Get_Encoder_Count",
    SET_CONTROLLER_MODE: "Set_Controller_Mode", SET_INPUT_POS: "Set_Input_Pos",
    SET_INPUT_VEL: "Set_Input_Vel", SET_INPUT_TORQUE: "Set_Input_Torque",
    SET_LIMITS: "Set_Limits", START_ANTICOGGING: "Start_Anticogging",
    SET_TRAJ_VEL_LIMIT: "Set_Traj_Vel_Limit", SET_TRAJ_ACCEL_LIMITS: "Set_Traj_Accel_Limits",
    SET_TRAJ_INERTIA: "Set_Traj_Inertia", GET_IQ: "Get_Iq",
    GET_SENSORLESS_ESTIMATES: "Get_Sensorless_Estimates", REBOOT: "Reboot",
    GET_BUS_VOLTAGE_CURRENT: "Get_Bus_Voltage_Current", CLEAR_ERRORS: "Clear_Errors",
    SET_LINEAR_COUNT: "Set_Linear_Count", SET_POS_GAIN: "Set_Pos_Gain",
    SET_VEL_GAINS: "Set_Vel_Gains", GET_ADC_VOLTAGE: "Get_ADC_Voltage",
    GET_CONTROLLER_ERROR: "Get_Controller_Error",
}
MAX_NODE_ID = 0x3F

# ---------------------------------------------------------------------------- names

AXIS_STATES = {0: "UNDEFINED", 1: "IDLE", 2: "STARTUP_SEQUENCE", 3: "FULL_CALIBRATION_SEQUENCE",
               4: "MOTOR_CALIBRATION", 6: "ENCODER_INDEX_SEARCH",
               7: "ENCODER_OFFSET_CALIBRATION", 8: "CLOSED_LOOP_CONTROL", 9: "LOCKIN_SPIN",
               10: "ENCODER_DIR_FIND", 11: "HOMING", 12: "ENCODER_HALL_POLARITY_CALIBRATION",
               13: "ENCODER_HALL_PHASE_CALIBRATION"}
UNDEFINED, IDLE, STARTUP_SEQUENCE, FULL_CALIBRATION_SEQUENCE, MOTOR_CALIBRATION = 0, 1, 2, 3, 4
ENCODER_OFFSET_CALIBRATION, CLOSED_LOOP_CONTROL = 7, 8

CONTROL_MODES = {0: "VOLTAGE_CONTROL", 1: "TORQUE_CONTROL", 2: "VELOCITY_CONTROL",
                 3: "POSITION_CONTROL"}
VOLTAGE_CONTROL, TORQUE_CONTROL, VELOCITY_CONTROL, POSITION_CONTROL = 0, 1, 2, 3
INPUT_MODES = {0: "INACTIVE", 1: "PASSTHROUGH", 2: "VEL_RAMP", 3: "POS_FILTER",
               4: "MIX_CHANNELS", 5: "TRAP_TRAJ", 6: "TORQUE_RAMP", 7: "MIRROR", 8: "TUNING"}
INACTIVE, PASSTHROUGH, VEL_RAMP, TORQUE_RAMP = 0, 1, 2, 6

AXIS_ERRORS = {0x00000001: "INVALID_STATE", 0x00000040: "MOTOR_FAILED",
               0x00000080: "SENSORLESS_ESTIMATOR_FAILED", 0x00000100: "ENCODER_FAILED",
               0x00000200: "CONTROLLER_FAILED", 0x00000800: "WATCHDOG_TIMER_EXPIRED",
               0x00001000: "MIN_ENDSTOP_PRESSED", 0x00002000: "MAX_ENDSTOP_PRESSED",
               0x00004000: "ESTOP_REQUESTED", 0x00020000: "HOMING_WITHOUT_ENDSTOP",
               0x00040000: "OVER_TEMP", 0x00080000: "UNKNOWN_POSITION"}
ERROR_INVALID_STATE, ERROR_MOTOR_FAILED, ERROR_CONTROLLER_FAILED = 0x1, 0x40, 0x200
ERROR_WATCHDOG_TIMER_EXPIRED, ERROR_ESTOP_REQUESTED = 0x800, 0x4000

MOTOR_ERRORS = {0x00000001: "PHASE_RESISTANCE_OUT_OF_RANGE",
                0x00000002: "PHASE_INDUCTANCE_OUT_OF_RANGE", 0x00000008: "DRV_FAULT",
                0x00000010: "CONTROL_DEADLINE_MISSED", 0x00000080: "MODULATION_MAGNITUDE",
                0x00000400: "CURRENT_SENSE_SATURATION", 0x00001000: "CURRENT_LIMIT_VIOLATION",
                0x00010000: "MODULATION_IS_NAN", 0x00020000: "MOTOR_THERMISTOR_OVER_TEMP",
                0x00040000: "FET_THERMISTOR_OVER_TEMP", 0x00080000: "TIMER_UPDATE_MISSED",
                0x00100000: "CURRENT_MEASUREMENT_UNAVAILABLE",
                0x00200000: "CONTROLLER_FAILED", 0x00400000: "I_BUS_OUT_OF_RANGE",
                0x00800000: "BRAKE_RESISTOR_DISARMED", 0x01000000: "SYSTEM_LEVEL",
                0x02000000: "BAD_TIMING", 0x04000000: "UNKNOWN_PHASE_ESTIMATE",
                0x08000000: "UNKNOWN_PHASE_VEL", 0x10000000: "UNKNOWN_TORQUE",
                0x20000000: "UNKNOWN_CURRENT_COMMAND",
                0x40000000: "UNKNOWN_CURRENT_MEASUREMENT",
                0x80000000: "UNKNOWN_VBUS_VOLTAGE", 0x100000000: "UNKNOWN_VOLTAGE_COMMAND",
                0x200000000: "UNKNOWN_GAINS", 0x400000000: "CONTROLLER_INITIALIZING",
                0x800000000: "UNBALANCED_PHASES"}
CONTROLLER_ERRORS = {0x01: "OVERSPEED", 0x02: "INVALID_INPUT_MODE", 0x04: "UNSTABLE_GAIN",
                     0x08: "INVALID_MIRROR_AXIS", 0x10: "INVALID_LOAD_ENCODER",
                     0x20: "INVALID_ESTIMATE", 0x40: "INVALID_CIRCULAR_RANGE",
                     0x80: "SPINOUT_DETECTED"}
CONTROLLER_OVERSPEED, CONTROLLER_INVALID_INPUT_MODE = 0x01, 0x02
ENCODER_ERRORS = {0x001: "UNSTABLE_GAIN", 0x002: "CPR_POLEPAIRS_MISMATCH", 0x004: "NO_RESPONSE",
                  0x008: "UNSUPPORTED_ENCODER_MODE", 0x010: "ILLEGAL_HALL_STATE",
                  0x020: "INDEX_NOT_FOUND_YET", 0x040: "ABS_SPI_TIMEOUT",
                  0x080: "ABS_SPI_COM_FAIL", 0x100: "ABS_SPI_NOT_READY",
                  0x200: "HALL_NOT_CALIBRATED_YET"}


def error_names(code: int, table: dict[int, str]) -> list[str]:
    """The names of the bits of an error word (an unknown bit: its hex value)."""
    names = [name for bit, name in table.items() if code & bit]
    rest = code & ~sum(table)
    if rest:
        names.append(f"0x{rest:X}")
    return names


def describe_errors(axis: int, motor: int = 0, encoder: int = 0, controller: int = 0) -> str:
    """``"WATCHDOG_TIMER_EXPIRED"``, ``"CONTROLLER_FAILED (controller: OVERSPEED)"``, ...:
    the axis error by name, with its components' where known; ``"none"`` for none."""
    parts = error_names(axis, AXIS_ERRORS)
    for word, table, what in ((motor, MOTOR_ERRORS, "motor"), (encoder, ENCODER_ERRORS,
                                                                "encoder"),
                              (controller, CONTROLLER_ERRORS, "controller")):
        if word:
            parts.append(f"({what}: {', '.join(error_names(word, table))})")
    return " ".join(parts) if parts else "none"


# ---------------------------------------------------------------------------- frames


class FrameError(ValueError):
    """A payload that does not have its command's layout."""


def frame_id(node_id: int, cmd: int) -> int:
    """``node_id << 5 | cmd_id``."""
    if not 0 <= node_id <= MAX_NODE_ID or not 0 <= cmd <= 0x1F:
        raise ValueError(f"node {node_id}, command {cmd}: node 0..63, command 0..31")
    return (node_id << 5) | cmd


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(node_id, cmd_id)``."""
    return arbitration_id >> 5, arbitration_id & 0x1F


def padded(data: bytes | bytearray) -> bytes:
    """The firmware's 8-byte buffer: a shorter frame's missing bytes are 0."""
    if len(data) > 8:
        raise FrameError(f"{len(data)} bytes: a CAN frame has at most 8")
    return bytes(data).ljust(8, b"\x00")


_HEARTBEAT = struct.Struct("<IBBBB")
_I32, _I32x2, _F32, _F32x2 = struct.Struct("<i"), struct.Struct("<ii"), struct.Struct("<f"), \
    struct.Struct("<ff")
_INPUT_POS = struct.Struct("<fhh")
FF_SCALE = 1000.0  # Set_Input_Pos: Vel_FF and Torque_FF are int16 in 0.001 turn/s and N m


@dataclass(frozen=True)
class Heartbeat:
    """Heartbeat (0x01): the axis error, its state, the motor / encoder / controller error
    flags and trajectory done (``send_heartbeat``)."""

    axis_error: int
    axis_state: int
    motor_error: bool = False
    encoder_error: bool = False
    controller_error: bool = False
    trajectory_done: bool = False

    @property
    def state_name(self) -> str:
        return AXIS_STATES.get(self.axis_state, f"state {self.axis_state}")

    @property
    def errors(self) -> str:
        return describe_errors(self.axis_error)


def encode_heartbeat(hb: Heartbeat) -> bytes:
    return _HEARTBEAT.pack(hb.axis_error, hb.axis_state, int(hb.motor_error),
                           int(hb.encoder_error),
                           int(hb.controller_error) | (int(hb.trajectory_done) << 7))


def decode_heartbeat(data: bytes | bytearray) -> Heartbeat:
    if len(data) != 8:
        raise FrameError(f"Heartbeat: {len(data)} bytes, expected 8")
    error, state, motor, encoder, controller = _HEARTBEAT.unpack(bytes(data))
    return Heartbeat(error, state, bool(motor & 1), bool(encoder & 1), bool(controller & 1),
                     bool(controller & 0x80))


def encode_set_axis_state(state: int) -> bytes:
    return _I32.pack(state)


def decode_set_axis_state(data: bytes | bytearray) -> int:
    return _I32.unpack_from(padded(data))[0]


def encode_set_controller_mode(control_mode: int, input_mode: int) -> bytes:
    return _I32x2.pack(control_mode, input_mode)


def decode_set_controller_mode(data: bytes | bytearray) -> tuple[int, int]:
    control, inp = _I32x2.unpack_from(padded(data))
    return control, inp


def encode_set_input_torque(torque: float) -> bytes:
    """Set_Input_Torque: ``input_torque_`` (N m at the motor)."""
    return _F32.pack(torque)


def decode_set_input_torque(data: bytes | bytearray) -> float:
    return _F32.unpack_from(padded(data))[0]


def encode_set_input_vel(velocity: float, torque_ff: float = 0.0) -> bytes:
    """Set_Input_Vel: ``input_vel_`` (turn/s) then ``input_torque_`` (N m): the firmware's
    units (``set_input_vel_callback``), not the v0.5.6 DBC's "rev" and "rev/s"."""
    return _F32x2.pack(velocity, torque_ff)


def decode_set_input_vel(data: bytes | bytearray) -> tuple[float, float]:
    velocity, torque = _F32x2.unpack_from(padded(data))
    return velocity, torque


def _int16(value: float) -> int:
    """``static_cast<int16_t>(value / 0.001)`` where it fits; saturated beyond (C's is
    undefined there)."""
    scaled = value * FF_SCALE
    if scaled != scaled:
        return 0
    return max(-32768, min(32767, int(scaled)))


def encode_set_input_pos(position: float, vel_ff: float = 0.0, torque_ff: float = 0.0) -> bytes:
    """Set_Input_Pos: ``input_pos`` (turns, float), the velocity and torque feed-forwards as
    int16 in 0.001 turn/s and 0.001 N m."""
    return _INPUT_POS.pack(position, _int16(vel_ff), _int16(torque_ff))


def decode_set_input_pos(data: bytes | bytearray) -> tuple[float, float, float]:
    position, vel, torque = _INPUT_POS.unpack_from(padded(data))
    return position, vel / FF_SCALE, torque / FF_SCALE


def encode_floats(a: float, b: float) -> bytes:
    """Two floats: Get_Encoder_Estimates (turns, turn/s), Set_Limits (turn/s, A),
    Set_Vel_Gains, Get_Iq, Get_Bus_Voltage_Current."""
    return _F32x2.pack(a, b)


def decode_floats(data: bytes | bytearray) -> tuple[float, float]:
    a, b = _F32x2.unpack_from(padded(data))
    return a, b


def decode_encoder_estimates(data: bytes | bytearray) -> tuple[float, float]:
    """Get_Encoder_Estimates' answer: (position in turns, velocity in turn/s)."""
    if len(data) != 8:
        raise FrameError(f"Get_Encoder_Estimates: {len(data)} bytes, expected 8")
    return decode_floats(data)


def encode_ints(a: int, b: int) -> bytes:
    """Two int32: Set_Controller_Mode, Get_Encoder_Count (shadow count, count in CPR)."""
    return _I32x2.pack(a, b)


def decode_ints(data: bytes | bytearray) -> tuple[int, int]:
    a, b = _I32x2.unpack_from(padded(data))
    return a, b


def encode_float(value: float) -> bytes:
    return _F32.pack(value)


def decode_float(data: bytes | bytearray) -> float:
    return _F32.unpack_from(padded(data))[0]


def is_request(data: bytes | bytearray, remote: bool) -> bool:
    """A Get_ command asks for its answer: a remote frame, or one without data."""
    return remote or len(data) == 0
