"""CANopen CiA 402, the device profile of servo drives (Maxon EPOS4, Elmo, Copley, Nanotec, ...),
as rtloop's master speaks it: both ends' vocabulary, and the master's sequences over a
:class:`canopen.RemoteNode`.

The vocabulary (read off CiA 301, the application layer, and CiA 402-2, the drive profile):

- the objects (0x6040 controlword, 0x6041 statusword, 0x6060 modes of operation, ...), the
  controlword commands and the statusword's states (:data:`STATES`: the masks of CiA 402-2's
  state table, the state names of ``canopen``'s ``BaseNode402``), :func:`command_of` the command
  a controlword carries (the drive's side of the same table);
- the modes this layer drives: cyclic synchronous position, velocity and torque (8, 9, 10);
- EMCY frames (:func:`encode_emcy`, :func:`decode_emcy`) and the standard error codes with their
  texts (:func:`error_text`), the SDO abort codes (:func:`abort_text`);
- the PDO mapping of a cyclic mode (:func:`cyclic_mapping`): RPDO1 the controlword and the
  mode's target, TPDO1 the statusword and the position actual value, TPDO2 the velocity and
  torque actual values (the three values the cycle reads are 10 bytes: two TPDOs), all of
  transmission type 1 (a synchronous RPDO takes effect at the next SYNC, a synchronous TPDO is
  sampled at each SYNC);
- the units (:class:`Units`): position in encoder increments (0x608F increments per motor turn,
  0x6091 motor turns per shaft turn), velocity in increments per second or motor rpm (0x60A9),
  torque in per mille of the motor's rated torque (0x6076, mN m), read over SDO, never assumed.

The master (:func:`open_drive`, :class:`CyclicExchange`, :func:`safe_stop`): NMT
pre-operational, the configuration by SDO (the mode, the cycle, the heartbeat producer time, the
following-error and torque limits, the mapping by CiA 301's procedure: PDO invalid, mapping
count 0, the entries, the count, PDO valid), NMT operational, then the state machine to
Operation Enabled, each transition confirmed by the statusword; each cycle one RPDO per drive
and one SYNC, then both TPDOs of each drive; the safe stop is the quick stop, the drive braking
on its own ramp, then disable voltage, confirmed by the statusword.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

# ---------------------------------------------------------------------------- objects

DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
ERROR_HISTORY = 0x1003
COB_ID_SYNC = 0x1005
CYCLE_PERIOD = 0x1006  # us: the SYNC period, for the drive's own SYNC monitoring
DEVICE_NAME = 0x1008
COB_ID_EMCY = 0x1014
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017  # ms; 0: no heartbeat
IDENTITY = 0x1018
RPDO_COMMUNICATION, RPDO_MAPPING = 0x1400, 0x1600  # + n - 1 for RPDO n
TPDO_COMMUNICATION, TPDO_MAPPING = 0x1800, 0x1A00

ABORT_CONNECTION_OPTION = 0x6007  # what the drive does when it loses its master's heartbeat
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
FAULT_REACTION_OPTION = 0x605E
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_DEMAND = 0x6062
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065  # increments; 0xFFFFFFFF: no following-error check
FOLLOWING_ERROR_TIMEOUT = 0x6066  # ms
VELOCITY_DEMAND = 0x606B
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071  # per mille of the rated torque
MAX_TORQUE = 0x6072
MAX_CURRENT = 0x6073
TORQUE_DEMAND = 0x6074
RATED_CURRENT = 0x6075  # mA
RATED_TORQUE = 0x6076  # mN m at the motor
TORQUE_ACTUAL = 0x6077
CURRENT_ACTUAL = 0x6078
DC_LINK_VOLTAGE = 0x6079  # mV
TARGET_POSITION = 0x607A
SOFTWARE_POSITION_LIMIT = 0x607D
MAX_PROFILE_VELOCITY = 0x607F
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
ENCODER_RESOLUTION = 0x608F  # :1 increments per :2 motor revolutions
GEAR_RATIO = 0x6091  # :1 motor revolutions per :2 shaft revolutions
SI_UNIT_POSITION = 0x60A8
SI_UNIT_VELOCITY = 0x60A9
VELOCITY_OFFSET = 0x60B1
TORQUE_OFFSET = 0x60B2
INTERPOLATION_PERIOD = 0x60C2  # :1 value, :2 index: value x 10^index s
FOLLOWING_ERROR_ACTUAL = 0x60F4
TARGET_VELOCITY = 0x60FF
SUPPORTED_MODES = 0x6502

PROFILE_402 = 0x0192  # the low 16 bits of the device type of every CiA 402 device

# SI units (0x60A8, 0x60A9: prefix, unit, denominator, 0): what this layer converts.
SI_INCREMENTS = 0x00B50000
SI_INCREMENTS_PER_SECOND = 0x00B50300
SI_RPM = 0x00B44700

# ---------------------------------------------------------------------------- COB-IDs

NMT = 0x000
SYNC = 0x080
EMCY = 0x080  # + node id
TPDO1, RPDO1, TPDO2, RPDO2 = 0x180, 0x200, 0x280, 0x300  # + node id
SDO_TX, SDO_RX = 0x580, 0x600  # + node id: the drive's answers, the master's requests
HEARTBEAT = 0x700  # + node id
PDO_INVALID = 0x80000000  # bit 31 of a PDO's COB-ID: the PDO does not exist
RTR_NOT_ALLOWED = 0x40000000

NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = (
    0x01, 0x02, 0x80, 0x81, 0x82)
# The NMT state a heartbeat reports.
BOOT_UP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
NMT_STATES = {BOOT_UP: "BOOT-UP", STOPPED: "STOPPED", OPERATIONAL: "OPERATIONAL",
              PRE_OPERATIONAL: "PRE-OPERATIONAL"}

SYNCHRONOUS = 1  # a PDO's transmission type: every SYNC
ASYNCHRONOUS = 0xFF

# ---------------------------------------------------------------------------- the state machine

NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

# state: (mask, value) of the statusword (CiA 402-2, the statusword's state table)
STATES = {
    NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    SWITCH_ON_DISABLED: (0x4F, 0x40),
    READY_TO_SWITCH_ON: (0x6F, 0x21),
    SWITCHED_ON: (0x6F, 0x23),
    OPERATION_ENABLED: (0x6F, 0x27),
    QUICK_STOP_ACTIVE: (0x6F, 0x07),
    FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    FAULT: (0x4F, 0x08),
}

# Statusword bits beside the state's.
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # 0: a quick stop is going on
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9  # the controlword is obeyed
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12  # cyclic synchronous modes: the drive follows the target
SW_FOLLOWING_ERROR = 1 << 13  # cyclic synchronous position mode

# The controlword's commands (bits 0 switch on, 1 enable voltage, 2 quick stop (0: active),
# 3 enable operation, 7 fault reset on its rising edge).
SHUTDOWN = 0x06
SWITCH_ON = 0x07
DISABLE_OPERATION = 0x07  # the same bits as switch on, from Operation Enabled
ENABLE_OPERATION = 0x0F
DISABLE_VOLTAGE = 0x00
QUICK_STOP = 0x02
FAULT_RESET = 0x80
COMMAND_NAMES = {SHUTDOWN: "Shutdown", SWITCH_ON: "Switch On", ENABLE_OPERATION: "Enable Operation",
                 DISABLE_VOLTAGE: "Disable Voltage", QUICK_STOP: "Quick Stop",
                 FAULT_RESET: "Fault Reset"}


def state_of(statusword: int) -> str:
    """The state the statusword shows (``"UNKNOWN"`` for a pattern of no state)."""
    for state, (mask, value) in STATES.items():
        if statusword & mask == value:
            return state
    return "UNKNOWN"


def command_of(controlword: int) -> int:
    """The device-control command of a controlword, the bits a drive decodes (bit 7, fault
    reset, is an edge and is the caller's): disable voltage, quick stop, shutdown, switch on
    (disable operation), or enable operation (switch on + enable operation)."""
    if not controlword & 0x02:
        return DISABLE_VOLTAGE
    if not controlword & 0x04:
        return QUICK_STOP
    if not controlword & 0x01:
        return SHUTDOWN
    if not controlword & 0x08:
        return SWITCH_ON
    return ENABLE_OPERATION


# ---------------------------------------------------------------------------- modes

CYCLIC_SYNCHRONOUS_POSITION = 8
CYCLIC_SYNCHRONOUS_VELOCITY = 9
CYCLIC_SYNCHRONOUS_TORQUE = 10
MODES = {CYCLIC_SYNCHRONOUS_POSITION: "CYCLIC SYNCHRONOUS POSITION",
         CYCLIC_SYNCHRONOUS_VELOCITY: "CYCLIC SYNCHRONOUS VELOCITY",
         CYCLIC_SYNCHRONOUS_TORQUE: "CYCLIC SYNCHRONOUS TORQUE"}
SUPPORTED_MODE_BITS = {CYCLIC_SYNCHRONOUS_POSITION: 1 << 7, CYCLIC_SYNCHRONOUS_VELOCITY: 1 << 8,
                       CYCLIC_SYNCHRONOUS_TORQUE: 1 << 9}  # of 0x6502
TARGETS = {CYCLIC_SYNCHRONOUS_POSITION: (TARGET_POSITION, 32, True),
           CYCLIC_SYNCHRONOUS_VELOCITY: (TARGET_VELOCITY, 32, True),
           CYCLIC_SYNCHRONOUS_TORQUE: (TARGET_TORQUE, 16, True)}  # index, bits, signed

# ---------------------------------------------------------------------------- errors

ERROR_CODES = {  # CiA 301 and CiA 402-2
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit or earth leakage",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4310: "excess drive temperature",
    0x5530: "EEPROM fault",
    0x6100: "internal software error",
    0x7121: "motor blocked",
    0x7305: "incremental sensor 1 fault",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0x8612: "reference limit",
}
ERROR_CLASSES = {0x1: "generic error", 0x2: "current", 0x3: "voltage", 0x4: "temperature",
                 0x5: "device hardware", 0x6: "device software", 0x7: "additional modules",
                 0x8: "monitoring", 0x9: "external error", 0xF: "additional functions"}
FOLLOWING_ERROR, OVER_CURRENT, UNDER_VOLTAGE, HEARTBEAT_ERROR, RPDO_TIMEOUT = (
    0x8611, 0x2310, 0x3220, 0x8130, 0x8250)

# The error register (0x1001) bits.
ER_GENERIC, ER_CURRENT, ER_VOLTAGE, ER_TEMPERATURE, ER_COMMUNICATION, ER_PROFILE = (
    1 << 0, 1 << 1, 1 << 2, 1 << 3, 1 << 4, 1 << 5)


def error_text(code: int) -> str:
    """The standard text of an error code (0x603F, EMCY): its own, else its class's."""
    if code in ERROR_CODES:
        return ERROR_CODES[code]
    cls = ERROR_CLASSES.get(code >> 12)
    return f"{cls} error (0x{code:04X})" if cls else f"device-specific error 0x{code:04X}"


def abort_text(code: int) -> str:
    """The text of an SDO abort code (CiA 301)."""
    return SdoAbortedError.CODES.get(code, f"abort code 0x{code:08X}")


@dataclass(frozen=True)
class Emcy:
    """An EMCY frame: the error code, the error register, five manufacturer-specific bytes."""

    code: int
    register: int
    data: bytes = b"\x00" * 5

    @property
    def text(self) -> str:
        return error_text(self.code)


_EMCY = struct.Struct("<HB5s")


def encode_emcy(code: int, register: int, data: bytes = b"") -> bytes:
    return _EMCY.pack(code, register, data[:5].ljust(5, b"\x00"))


class FrameError(ValueError):
    """A frame that is not what its COB-ID says."""


def decode_emcy(data: bytes | bytearray) -> Emcy:
    if len(data) != 8:
        raise FrameError(f"EMCY: {len(data)} bytes, expected 8")
    code, register, extra = _EMCY.unpack(data)
    return Emcy(code, register, extra)


# ---------------------------------------------------------------------------- PDOs


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    """A PDO mapping entry: ``index << 16 | subindex << 8 | bits``."""
    return (index << 16) | (subindex << 8) | bits


def split_mapping_entry(entry: int) -> tuple[int, int, int]:
    return entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF


@dataclass(frozen=True)
class Pdo:
    """One PDO of the cyclic mapping: its number (1..4), direction, objects (index, subindex,
    bits, signed) and struct layout."""

    number: int
    receive: bool  # an RPDO (master to drive)
    objects: tuple[tuple[int, int, int, bool], ...]

    def cob_id(self, node_id: int) -> int:
        return (0x200 if self.receive else 0x180) + 0x100 * (self.number - 1) + node_id

    @property
    def communication(self) -> int:
        return (RPDO_COMMUNICATION if self.receive else TPDO_COMMUNICATION) + self.number - 1

    @property
    def mapping(self) -> int:
        return (RPDO_MAPPING if self.receive else TPDO_MAPPING) + self.number - 1

    @property
    def layout(self) -> struct.Struct:
        codes = {(8, True): "b", (8, False): "B", (16, True): "h", (16, False): "H",
                 (32, True): "i", (32, False): "I"}
        return struct.Struct("<" + "".join(codes[(bits, signed)]
                                           for _, _, bits, signed in self.objects))


STATUS_PDO = Pdo(1, False, ((STATUSWORD, 0, 16, False), (POSITION_ACTUAL, 0, 32, True)))
MOTION_PDO = Pdo(2, False, ((VELOCITY_ACTUAL, 0, 32, True), (TORQUE_ACTUAL, 0, 16, True)))


def command_pdo(mode: int) -> Pdo:
    """RPDO1 of a cyclic mode: the controlword and the mode's target."""
    index, bits, signed = TARGETS[mode]
    return Pdo(1, True, ((CONTROLWORD, 0, 16, False), (index, 0, bits, signed)))


def cyclic_mapping(mode: int) -> tuple[Pdo, ...]:
    """The PDOs this layer maps for a cyclic synchronous mode: RPDO1, TPDO1, TPDO2."""
    return command_pdo(mode), STATUS_PDO, MOTION_PDO


# ---------------------------------------------------------------------------- units


@dataclass(frozen=True)
class Units:
    """A drive's units: encoder increments per motor turn (0x608F), motor turns per joint turn
    (0x6091), its velocity unit (0x60A9: increments/s or motor rpm), the motor's rated torque
    (0x6076, N m at the motor). Converts to and from the joint's rad, rad/s and N m."""

    increments_per_turn: float
    gear_ratio: float
    rated_torque: float  # N m
    velocity_rpm: bool = False

    @property
    def increments_per_rad(self) -> float:
        return self.increments_per_turn * self.gear_ratio / (2.0 * math.pi)

    def position(self, increments: int) -> float:
        return increments / self.increments_per_rad

    def increments(self, position: float) -> int:
        return round(position * self.increments_per_rad)

    def velocity(self, value: int) -> float:
        if self.velocity_rpm:  # motor rpm
            return value * (2.0 * math.pi / 60.0) / self.gear_ratio
        return value / self.increments_per_rad

    def velocity_value(self, velocity: float) -> int:
        if self.velocity_rpm:
            return round(velocity * self.gear_ratio * 60.0 / (2.0 * math.pi))
        return round(velocity * self.increments_per_rad)

    def torque(self, per_mille: int) -> float:
        """Joint torque (N m) of a torque value in per mille of the rated torque."""
        return per_mille * 1e-3 * self.rated_torque * self.gear_ratio

    def per_mille(self, torque: float) -> int:
        return round(torque / (self.gear_ratio * self.rated_torque) * 1e3)


# ---------------------------------------------------------------------------- the master


class Cia402Error(Exception):
    """A drive that cannot be opened or driven: ``code`` is its error code (0x603F, EMCY) when
    it gave one."""

    def __init__(self, node_id: int, message: str, code: int | None = None) -> None:
        super().__init__(f"node {node_id}: {message}")
        self.node_id = node_id
        self.code = code


def _id(node: canopen.RemoteNode) -> int:
    return int(node.id or 0)


def upload(node: canopen.RemoteNode, index: int, subindex: int = 0, signed: bool = False) -> int:
    """An integer object read by SDO (little-endian, of the size the drive sends)."""
    try:
        data = node.sdo.upload(index, subindex)
    except SdoAbortedError as exc:
        raise Cia402Error(_id(node), f"reading 0x{index:04X}:{subindex:02X}: "
                                   f"{abort_text(exc.code)} (0x{exc.code:08X})") from exc
    except SdoCommunicationError as exc:
        raise Cia402Error(_id(node), f"reading 0x{index:04X}:{subindex:02X}: {exc}") from exc
    return int.from_bytes(data, "little", signed=signed)


def download(node: canopen.RemoteNode, index: int, subindex: int, value: int, bits: int,
             signed: bool = False) -> None:
    """Write an integer object by SDO (``bits`` wide)."""
    data = value.to_bytes(bits // 8, "little", signed=signed)
    try:
        node.sdo.download(index, subindex, data)
    except SdoAbortedError as exc:
        raise Cia402Error(_id(node), f"writing {value} to 0x{index:04X}:{subindex:02X}: "
                                   f"{abort_text(exc.code)} (0x{exc.code:08X})") from exc
    except SdoCommunicationError as exc:
        raise Cia402Error(_id(node), f"writing 0x{index:04X}:{subindex:02X}: {exc}") from exc


def read_units(node: canopen.RemoteNode) -> Units:
    """The drive's unit factors, read over SDO."""
    increments = upload(node, ENCODER_RESOLUTION, 1)
    motor_turns = upload(node, ENCODER_RESOLUTION, 2)
    gear_motor = upload(node, GEAR_RATIO, 1)
    gear_shaft = upload(node, GEAR_RATIO, 2)
    rated = upload(node, RATED_TORQUE)
    if not (increments and motor_turns and gear_motor and gear_shaft and rated):
        raise Cia402Error(_id(node), f"unit factors with a zero: 0x608F = {increments}/"
                          f"{motor_turns}, 0x6091 = {gear_motor}/{gear_shaft}, 0x6076 = {rated}")
    rpm = False
    try:
        unit = upload(node, SI_UNIT_VELOCITY)
    except Cia402Error:
        unit = SI_INCREMENTS_PER_SECOND  # no 0x60A9: velocity units are position units / s
    if unit == SI_RPM:
        rpm = True
    elif unit != SI_INCREMENTS_PER_SECOND:
        raise Cia402Error(_id(node), f"velocity unit 0x60A9 = 0x{unit:08X}: neither "
                                   "increments/s (0x00B50300) nor rpm (0x00B44700)")
    return Units(increments / motor_turns, gear_motor / gear_shaft, rated * 1e-3, rpm)


@dataclass(frozen=True)
class DriveConfig:
    """What the master sets on a drive at open."""

    mode: int = CYCLIC_SYNCHRONOUS_VELOCITY
    cycle: float = 0.005  # s, the SYNC period
    heartbeat_ms: int = 100  # the drive's heartbeat producer time
    following_error_window: int | None = None  # increments (0x6065)
    following_error_timeout_ms: int | None = None  # 0x6066
    max_torque: int | None = None  # per mille (0x6072)
    timeout: float = 0.5  # s: each SDO-confirmed state transition
    # The drive watches the master's heartbeat (0x1016) and faults without it (0x6007 = 1):
    # the master's node id and the time it may be silent (ms); None: no watch.
    master_id: int | None = None
    master_timeout_ms: int = 0


@dataclass(frozen=True)
class OpenDrive:
    """A drive after :func:`open_drive`: its node, configuration, units and mapping."""

    node: canopen.RemoteNode
    config: DriveConfig
    units: Units
    pdos: tuple[Pdo, ...]
    position: int  # increments, at open

    @property
    def node_id(self) -> int:
        return _id(self.node)


def configure_pdo(node: canopen.RemoteNode, pdo: Pdo, transmission: int = SYNCHRONOUS) -> None:
    """Map ``pdo`` by CiA 301's procedure: invalid, count 0, the entries, the count, valid."""
    cob_id = pdo.cob_id(_id(node))
    download(node, pdo.communication, 1, cob_id | PDO_INVALID, 32)
    download(node, pdo.communication, 2, transmission, 8)
    download(node, pdo.mapping, 0, 0, 8)
    for sub, (index, subindex, bits, _) in enumerate(pdo.objects, start=1):
        download(node, pdo.mapping, sub, mapping_entry(index, subindex, bits), 32)
    download(node, pdo.mapping, 0, len(pdo.objects), 8)
    download(node, pdo.communication, 1, cob_id, 32)


def disable_pdo(node: canopen.RemoteNode, communication: int, number: int,
                receive: bool) -> None:
    """Set a PDO the cycle does not use invalid (a vendor's default mapping would otherwise
    flood the bus); a drive without it is fine."""
    base = 0x200 if receive else 0x180
    try:
        download(node, communication, 1, (base + 0x100 * (number - 1) + _id(node)) | PDO_INVALID,
                 32)
    except Cia402Error as exc:
        if "does not exist" not in str(exc):
            raise


def _optional(node: canopen.RemoteNode, index: int, subindex: int, value: int, bits: int,
              signed: bool = False) -> bool:
    """Write an object the drive may not have; False if it has not."""
    try:
        download(node, index, subindex, value, bits, signed)
    except Cia402Error as exc:
        if "does not exist" in str(exc):
            return False
        raise
    return True


def interpolation_period(cycle: float) -> tuple[int, int]:
    """0x60C2 of a cycle: (value, index), value x 10^index s, value 1..255."""
    for index in (0, -1, -2, -3, -4, -5, -6):  # the coarsest exact one
        value = round(cycle / 10.0**index)
        if 1 <= value <= 255 and abs(value * 10.0**index - cycle) <= 1e-9 + 1e-6 * cycle:
            return value, index
    raise ValueError(f"a cycle of {cycle:g} s is no 0x60C2 value x 10^index s")


def reset_node(network: canopen.Network, node_id: int, timeout: float) -> None:
    """NMT reset node, and wait for the drive's boot-up message (listened for before the
    reset is sent, so that a quick drive's is not missed)."""
    booted = threading.Event()

    def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
        if bytes(data) == b"\x00":
            booted.set()

    network.subscribe(HEARTBEAT + node_id, on_heartbeat)
    try:
        network.send_message(NMT, bytes((NMT_RESET_NODE, node_id)))
        if not booted.wait(timeout):
            raise Cia402Error(node_id, f"no boot-up within {timeout:g} s of NMT reset node (is "
                                       "it on the bus, with this node id?)")
    finally:
        network.unsubscribe(HEARTBEAT + node_id, on_heartbeat)


def open_drive(network: canopen.Network, node: canopen.RemoteNode, config: DriveConfig,
               reset: bool = True, boot_timeout: float = 2.0) -> OpenDrive:
    """Bring one drive to Operation Enabled in ``config.mode``, its cyclic PDOs mapped.

    ``reset``: NMT reset node first and wait for its boot-up (a drive in a known state: its
    stored mapping, Switch On Disabled). Raises :class:`Cia402Error` naming what failed."""
    node_id = _id(node)
    if reset:
        reset_node(network, node_id, boot_timeout)
    network.send_message(NMT, bytes((NMT_PRE_OPERATIONAL, node_id)))
    device_type = upload(node, DEVICE_TYPE)
    if device_type & 0xFFFF != PROFILE_402:
        raise Cia402Error(node_id, f"device type 0x{device_type:08X} is not a CiA 402 drive "
                                   f"(profile 0x{device_type & 0xFFFF:04X}, expected 0x0192)")
    supported = upload(node, SUPPORTED_MODES)
    if not supported & SUPPORTED_MODE_BITS[config.mode]:
        raise Cia402Error(node_id, f"does not support mode {config.mode} "
                                   f"({MODES[config.mode]}; 0x6502 = 0x{supported:08X})")
    units = read_units(node)
    download(node, MODES_OF_OPERATION, 0, config.mode, 8, signed=True)
    value, exponent = interpolation_period(config.cycle)
    _optional(node, INTERPOLATION_PERIOD, 1, value, 8)
    _optional(node, INTERPOLATION_PERIOD, 2, exponent, 8, signed=True)
    _optional(node, CYCLE_PERIOD, 0, round(config.cycle * 1e6), 32)
    download(node, PRODUCER_HEARTBEAT, 0, config.heartbeat_ms, 16)
    if config.following_error_window is not None:
        download(node, FOLLOWING_ERROR_WINDOW, 0, config.following_error_window, 32)
    if config.following_error_timeout_ms is not None:
        download(node, FOLLOWING_ERROR_TIMEOUT, 0, config.following_error_timeout_ms, 16)
    if config.max_torque is not None:
        download(node, MAX_TORQUE, 0, config.max_torque, 16)
    if config.master_id is not None:
        download(node, CONSUMER_HEARTBEAT, 1,
                 (config.master_id << 16) | config.master_timeout_ms, 32)
        download(node, ABORT_CONNECTION_OPTION, 0, 1, 16, signed=True)  # a fault
    pdos = cyclic_mapping(config.mode)
    for pdo in pdos:
        configure_pdo(node, pdo)
    for number in (2, 3, 4):
        disable_pdo(node, RPDO_COMMUNICATION + number - 1, number, True)
    for number in (3, 4):
        disable_pdo(node, TPDO_COMMUNICATION + number - 1, number, False)
    # The first target is where the joint is: no jump when the operation is enabled.
    position = upload(node, POSITION_ACTUAL, signed=True)
    index, bits, _ = TARGETS[config.mode]
    download(node, index, 0, position if config.mode == CYCLIC_SYNCHRONOUS_POSITION else 0,
             bits, signed=True)
    network.send_message(NMT, bytes((NMT_START, node_id)))
    enable_operation(node, config.timeout)
    display = upload(node, MODES_DISPLAY, signed=True)
    if display != config.mode:
        raise Cia402Error(node_id, f"modes of operation display 0x6061 = {display}, not the "
                                   f"mode set ({config.mode})")
    return OpenDrive(node, config, units, pdos, position)


def produce_heartbeat(network: canopen.Network, master_id: int, period: float) -> object:
    """The master's own heartbeat (operational, every ``period`` s), which a drive opened with
    ``master_id`` watches; a python-can periodic task (``.stop()`` ends it)."""
    return network.send_periodic(HEARTBEAT + master_id, bytes((OPERATIONAL,)), period)


# Why a drive stays where it is, by state.
_STUCK = {
    SWITCH_ON_DISABLED: "a drive stays in Switch On Disabled while its power stage has no "
                        "supply (the DC link below its under-voltage limit), its safe torque "
                        "off input is open, or its enable input is low",
    READY_TO_SWITCH_ON: "the power stage did not switch on",
    SWITCHED_ON: "the drive refused to enable the operation (mode of operation not set?)",
}


def statusword(node: canopen.RemoteNode) -> int:
    return upload(node, STATUSWORD)


def wait_for_state(node: canopen.RemoteNode, states: Sequence[str], timeout: float,
                   poll: float = 0.005) -> int:
    """Poll the statusword by SDO until it shows one of ``states``; its last value."""
    deadline = time.monotonic() + timeout
    while True:
        sw = statusword(node)
        if state_of(sw) in states or time.monotonic() >= deadline:
            return sw
        time.sleep(poll)


def fault_code(node: canopen.RemoteNode) -> int:
    try:
        return upload(node, ERROR_CODE)
    except Cia402Error:
        return 0


def enable_operation(node: canopen.RemoteNode, timeout: float = 0.5) -> None:
    """Walk the state machine to Operation Enabled by SDO, each step confirmed by the
    statusword within ``timeout``: a fault is reset once (and is an error if it stays)."""
    node_id = _id(node)
    reset_done = False
    for _ in range(8):  # the longest walk: fault, reset, shutdown, switch on, enable
        sw = statusword(node)
        state = state_of(sw)
        if state == OPERATION_ENABLED:
            return
        if state in (NOT_READY_TO_SWITCH_ON, FAULT_REACTION_ACTIVE):
            sw = wait_for_state(node, (SWITCH_ON_DISABLED, FAULT), timeout)
            if state_of(sw) == state:
                raise Cia402Error(node_id, f"stays in {state} (statusword 0x{sw:04X})")
            continue
        if state == FAULT:
            code = fault_code(node)
            if reset_done:
                raise Cia402Error(node_id, f"fault 0x{code:04X} ({error_text(code)}) stays "
                                           "after a fault reset", code)
            download(node, CONTROLWORD, 0, DISABLE_VOLTAGE, 16)
            download(node, CONTROLWORD, 0, FAULT_RESET, 16)  # the rising edge of bit 7
            reset_done = True
            target, command = (SWITCH_ON_DISABLED,), FAULT_RESET
        elif state == SWITCH_ON_DISABLED:
            target, command = (READY_TO_SWITCH_ON,), SHUTDOWN
        elif state == READY_TO_SWITCH_ON:
            target, command = (SWITCHED_ON,), SWITCH_ON
        elif state == SWITCHED_ON:
            target, command = (OPERATION_ENABLED,), ENABLE_OPERATION
        elif state == QUICK_STOP_ACTIVE:
            target, command = (SWITCH_ON_DISABLED,), DISABLE_VOLTAGE
        else:
            raise Cia402Error(node_id, f"statusword 0x{sw:04X} shows no state")
        if command != FAULT_RESET:
            download(node, CONTROLWORD, 0, command, 16)
        sw = wait_for_state(node, (*target, FAULT), timeout)
        now = state_of(sw)
        if now == FAULT and command != FAULT_RESET:
            continue  # the next round names the fault
        if now not in target:
            why = _STUCK.get(now, "")
            raise Cia402Error(node_id, f"stays in {now} after {COMMAND_NAMES[command]} "
                                       f"(statusword 0x{sw:04X}) within {timeout:g} s"
                                       + (f": {why}" if why else ""))
    raise Cia402Error(node_id, "did not reach Operation Enabled")


# ---------------------------------------------------------------------------- the cycle


@dataclass(frozen=True)
class Feedback:
    """One drive's TPDO1 and TPDO2 of one cycle, raw (the units are the caller's)."""

    statusword: int
    position: int  # increments
    velocity: int  # velocity units
    torque: int  # per mille

    @property
    def state(self) -> str:
        return state_of(self.statusword)


class DriveFault(Cia402Error):
    """A drive reported a fault (EMCY, the statusword's fault bit), went silent (a missing
    TPDO, a lost heartbeat) or left NMT operational."""


class _Watch:
    """What one drive sent: its latest TPDOs (the cycle they answer), EMCY, heartbeat."""

    def __init__(self) -> None:
        self.status: tuple[int, int] | None = None
        self.motion: tuple[int, int] | None = None
        self.status_cycle = -1
        self.motion_cycle = -1
        self.emcy: Emcy | None = None
        self.heartbeat_at: float | None = None
        self.nmt_state: int | None = None
        self.malformed = 0


class CyclicExchange:
    """The per-cycle exchange with the open drives of one network.

    :meth:`send` puts one drive's RPDO1 (controlword and target) on the bus; :meth:`sync` the
    SYNC that applies them and asks the TPDOs; :meth:`wait` returns each drive's
    :class:`Feedback` of that SYNC, or raises :class:`DriveFault`: an EMCY with an error code,
    the statusword's fault bit (with the drive's 0x603F code), a drive whose TPDOs did not come
    within the timeout, a heartbeat older than ``heartbeat_timeout`` (s; default three of the
    drive's periods) or one that reports another NMT state than operational. Frames come from
    canopen's notifier thread; the clock is injectable (``clock``) for tests."""

    def __init__(self, network: canopen.Network, drives: Sequence[OpenDrive],
                 heartbeat_timeout: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.network = network
        self.drives = list(drives)
        self.clock = clock
        self.cycle = 0
        self._lock = threading.Condition()
        self._watch = {d.node_id: _Watch() for d in self.drives}
        self._layouts = {d.node_id: {p.cob_id(d.node_id): p for p in d.pdos}
                         for d in self.drives}
        self.heartbeat_timeout = {
            d.node_id: heartbeat_timeout if heartbeat_timeout is not None
            else 3e-3 * d.config.heartbeat_ms for d in self.drives}
        self._started = clock()
        for d in self.drives:
            nid = d.node_id
            for pdo in d.pdos:
                if not pdo.receive:
                    network.subscribe(pdo.cob_id(nid), self._on_tpdo)
            network.subscribe(EMCY + nid, self._on_emcy)
            network.subscribe(HEARTBEAT + nid, self._on_heartbeat)

    def close(self) -> None:
        for d in self.drives:
            nid = d.node_id
            for pdo in d.pdos:
                if not pdo.receive:
                    self.network.unsubscribe(pdo.cob_id(nid), self._on_tpdo)
            self.network.unsubscribe(EMCY + nid, self._on_emcy)
            self.network.unsubscribe(HEARTBEAT + nid, self._on_heartbeat)

    # -------------------------------------------------------------- frames in (notifier thread)

    def _on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        nid = can_id & 0x7F
        pdo = self._layouts[nid][can_id]
        with self._lock:
            w = self._watch[nid]
            if len(data) != pdo.layout.size:
                w.malformed += 1
                return
            values = pdo.layout.unpack(bytes(data))
            if pdo is STATUS_PDO or pdo.number == 1:
                w.status, w.status_cycle = (values[0], values[1]), self.cycle
            else:
                w.motion, w.motion_cycle = (values[0], values[1]), self.cycle
            self._lock.notify_all()

    def _on_emcy(self, can_id: int, data: bytearray, timestamp: float) -> None:
        try:
            emcy = decode_emcy(data)
        except FrameError:
            return
        with self._lock:
            w = self._watch[can_id - EMCY]
            if emcy.code != 0:
                w.emcy = emcy
            self._lock.notify_all()

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 1:
            return
        with self._lock:
            w = self._watch[can_id - HEARTBEAT]
            w.heartbeat_at = self.clock()
            w.nmt_state = data[0] & 0x7F
            self._lock.notify_all()

    # -------------------------------------------------------------- the master's side

    def send(self, drive: OpenDrive, controlword: int, target: int) -> None:
        """RPDO1 of ``drive``: the controlword and the mode's target (raw units)."""
        pdo = drive.pdos[0]
        self.network.send_message(pdo.cob_id(drive.node_id), pdo.layout.pack(controlword, target))

    def sync(self) -> None:
        with self._lock:
            self.cycle += 1
        self.network.send_message(SYNC, b"")

    def check(self) -> None:
        """Raise :class:`DriveFault` for an EMCY or a heartbeat lost or not operational."""
        with self._lock:
            self._check()

    def _check(self) -> None:
        now = self.clock()
        for d in self.drives:
            w = self._watch[d.node_id]
            if w.emcy is not None:
                raise DriveFault(d.node_id, f"EMCY 0x{w.emcy.code:04X} ({w.emcy.text}), "
                                            f"error register 0x{w.emcy.register:02X}",
                                 w.emcy.code)
            since = w.heartbeat_at if w.heartbeat_at is not None else self._started
            limit = self.heartbeat_timeout[d.node_id]
            if limit > 0 and now - since > limit:
                raise DriveFault(d.node_id, f"no heartbeat for {now - since:.3f} s (its period "
                                            f"is {d.config.heartbeat_ms} ms)")
            if w.nmt_state is not None and w.nmt_state != OPERATIONAL:
                raise DriveFault(d.node_id, "heartbeat reports NMT "
                                 f"{NMT_STATES.get(w.nmt_state, hex(w.nmt_state))}, not "
                                 "OPERATIONAL (the drive reset or was stopped)")

    def wait(self, timeout: float) -> list[Feedback]:
        """Each drive's TPDO1 and TPDO2 of the last SYNC, within ``timeout`` s (wall)."""
        out = self.collect(timeout, checked=True)
        for d, fb in zip(self.drives, out):
            if fb.statusword & 0x08:  # the fault bit: fault, fault reaction active
                code = fault_code(d.node)
                raise DriveFault(d.node_id, f"{fb.state}: fault 0x{code:04X} "
                                            f"({error_text(code)})", code)
        return out

    def collect(self, timeout: float, checked: bool = False,
                during: str = "") -> list[Feedback]:
        """The TPDOs of the last SYNC as they are; :meth:`check` while waiting if ``checked``
        (a safe stop does not: a fault is where a stop may end; only silence stops it)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                if checked:
                    self._check()
                missing = [d for d in self.drives
                           if self._watch[d.node_id].status_cycle < self.cycle
                           or self._watch[d.node_id].motion_cycle < self.cycle]
                if not missing:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DriveFault(missing[0].node_id, f"no TPDO within {timeout * 1e3:g} ms "
                                     f"of SYNC {self.cycle}{during} (the drive is silent)")
                self._lock.wait(left)
            out = []
            for d in self.drives:
                w = self._watch[d.node_id]
                assert w.status is not None and w.motion is not None
                out.append(Feedback(w.status[0], w.status[1], w.motion[0], w.motion[1]))
            return out

    def cycle_once(self, commands: Sequence[tuple[int, int]], timeout: float) -> list[Feedback]:
        """One cycle: each drive's (controlword, target), the SYNC, the feedback."""
        for d, (cw, target) in zip(self.drives, commands):
            self.send(d, cw, target)
        self.sync()
        return self.wait(timeout)


@dataclass(frozen=True)
class StopResult:
    """How the safe stop ended for one drive: confirmed (Switch On Disabled seen) or not, the
    last statusword, and why not."""

    node_id: int
    confirmed: bool
    statusword: int | None
    reason: str = ""


def hold_target(drive: OpenDrive, feedback: Feedback | None) -> int:
    """The target that holds the joint where it is: its position (CSP), zero (CSV, CST)."""
    if drive.config.mode == CYCLIC_SYNCHRONOUS_POSITION:
        return feedback.position if feedback is not None else drive.position
    return 0


def safe_stop(exchange: CyclicExchange, cycles: int, timeout: float,
              stopped_velocity: int = 0) -> list[StopResult]:
    """Quick stop every drive, let it brake on its own quick-stop ramp, then disable voltage;
    confirmed when each drive's statusword shows Switch On Disabled, within ``cycles`` cycles
    (each waits ``timeout`` s for the TPDOs). A drive that does not answer is not confirmed,
    and the reason says so. ``stopped_velocity``: |velocity| (raw units) at or under which a
    drive holding in Quick Stop Active has stopped."""
    drives = exchange.drives
    last: list[Feedback | None] = [None] * len(drives)
    command = [QUICK_STOP] * len(drives)
    disabled = [False] * len(drives)  # disable voltage sent (a drive may get there alone)
    reason = ""
    for _ in range(max(cycles, 1)):
        try:
            for i, d in enumerate(drives):
                exchange.send(d, command[i], hold_target(d, last[i]))
                disabled[i] = command[i] == DISABLE_VOLTAGE
            exchange.sync()
            feedback = exchange.collect(timeout, during=", during the safe stop")
        except DriveFault as exc:
            reason = str(exc)
            break
        last = list(feedback)
        for i, fb in enumerate(feedback):
            if fb.state in (SWITCH_ON_DISABLED, FAULT) or (
                    fb.state == QUICK_STOP_ACTIVE and abs(fb.velocity) <= stopped_velocity):
                command[i] = DISABLE_VOLTAGE  # the quick stop is done: the power stage off
        if all(fb.state in (SWITCH_ON_DISABLED, FAULT) for fb in feedback) and all(disabled):
            break
    results = []
    for d, seen in zip(drives, last):
        done = seen is not None and seen.state in (SWITCH_ON_DISABLED, FAULT)
        why = "" if done else (reason or (f"still {seen.state} after {cycles} cycles"
                                          if seen is not None else "no answer"))
        results.append(StopResult(d.node_id, done, seen.statusword if seen else None, why))
    return results
