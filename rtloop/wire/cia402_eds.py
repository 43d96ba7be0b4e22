"""The EDS of rtloop's emulated CiA 402 drive: ``rtloop/wire/cia402.eds`` is :func:`eds_text`
(a test keeps them equal), and the emulated drive (:mod:`emulator.cia402_drive`) takes its
object dictionary from that file, so what the file says is what the drive does.

An electronic data sheet (CiA 306) lists a CANopen device's objects: index, sub-index, type,
access, default, whether it may be mapped into a PDO, and limits. The drive's are CiA 301's
communication objects (the PDOs, SYNC, EMCY, heartbeat, the error history) and CiA 402-2's
drive objects for the cyclic synchronous modes 8, 9 and 10, with their defaults "out of the
box": PDOs unmapped and invalid, no heartbeat, mode 0, the rig's unit factors (0x608F, 0x6091,
0x6076) as a drive commissioned for the default arm would store them.
"""

from __future__ import annotations

from dataclasses import dataclass

from rtloop.wire import cia402 as co

BOOLEAN, INTEGER8, INTEGER16, INTEGER32, UNSIGNED8, UNSIGNED16, UNSIGNED32 = (
    0x1, 0x2, 0x3, 0x4, 0x5, 0x6, 0x7)
VISIBLE_STRING = 0x9
VAR, ARRAY, RECORD = 0x7, 0x8, 0x9

PRODUCT_NAME = "rtloop emulated CiA 402 drive"
VENDOR_NUMBER = 0x00000000  # none: an emulated device has no CiA vendor id
PRODUCT_NUMBER = 0x0402
REVISION_NUMBER = 0x00010000
SUPPORTED_MODES = sum(co.SUPPORTED_MODE_BITS.values())
DEVICE_TYPE = 0x00020000 | co.PROFILE_402  # additional information 0x0002: a servo drive


@dataclass(frozen=True)
class Entry:
    """One variable: a sub-index of a record or array, or an object of its own."""

    name: str
    data_type: int
    access: str  # ro, rw, wo, const
    default: str = "0"
    pdo: bool = False
    low: str | None = None
    high: str | None = None


@dataclass(frozen=True)
class Object:
    """An object: a VAR (one entry) or a RECORD / ARRAY (sub-index 0 and its entries)."""

    index: int
    name: str
    entries: tuple[tuple[int, Entry], ...]  # (sub-index, entry); a VAR: ((0, entry),)
    kind: int = VAR


def var(index: int, name: str, data_type: int, access: str, default: str = "0",
        pdo: bool = False, low: str | None = None, high: str | None = None) -> Object:
    return Object(index, name, ((0, Entry(name, data_type, access, default, pdo, low, high)),))


def record(index: int, name: str, *entries: tuple[int, Entry], kind: int = RECORD) -> Object:
    top = max(sub for sub, _ in entries)
    count = Entry("Highest sub-index supported", UNSIGNED8, "ro", str(top))
    return Object(index, name, ((0, count), *entries), kind)


def _rpdo(n: int) -> list[Object]:
    cob = f"$NODEID+0x{co.PDO_INVALID | (0x200 + 0x100 * (n - 1)):08X}"
    comm = record(0x1400 + n - 1, f"RPDO {n} communication parameter",
                  (1, Entry("COB-ID used by RPDO", UNSIGNED32, "rw", cob)),
                  (2, Entry("Transmission type", UNSIGNED8, "rw", "0xFF")),
                  (5, Entry("Event timer", UNSIGNED16, "rw", "0")))
    return [comm, _mapping(0x1600 + n - 1, f"RPDO {n} mapping parameter")]


def _tpdo(n: int) -> list[Object]:
    cob = f"$NODEID+0x{co.PDO_INVALID | (0x180 + 0x100 * (n - 1)):08X}"
    comm = record(0x1800 + n - 1, f"TPDO {n} communication parameter",
                  (1, Entry("COB-ID used by TPDO", UNSIGNED32, "rw", cob)),
                  (2, Entry("Transmission type", UNSIGNED8, "rw", "0xFF")),
                  (3, Entry("Inhibit time", UNSIGNED16, "rw", "0")),
                  (5, Entry("Event timer", UNSIGNED16, "rw", "0")),
                  (6, Entry("SYNC start value", UNSIGNED8, "rw", "0")))
    return [comm, _mapping(0x1A00 + n - 1, f"TPDO {n} mapping parameter")]


def _mapping(index: int, name: str) -> Object:
    count = Entry("Number of mapped objects", UNSIGNED8, "rw", "0", low="0", high="8")
    entries = [(i, Entry(f"Mapped object {i}", UNSIGNED32, "rw", "0")) for i in range(1, 9)]
    return Object(index, name, ((0, count), *entries), RECORD)


MANDATORY = (
    var(co.DEVICE_TYPE, "Device type", UNSIGNED32, "ro", f"0x{DEVICE_TYPE:08X}"),
    var(co.ERROR_REGISTER, "Error register", UNSIGNED8, "ro", "0", pdo=True),
    record(co.IDENTITY, "Identity object",
           (1, Entry("Vendor-ID", UNSIGNED32, "ro", f"0x{VENDOR_NUMBER:08X}")),
           (2, Entry("Product code", UNSIGNED32, "ro", f"0x{PRODUCT_NUMBER:08X}")),
           (3, Entry("Revision number", UNSIGNED32, "ro", f"0x{REVISION_NUMBER:08X}")),
           (4, Entry("Serial number", UNSIGNED32, "ro", "0"))),
)

OPTIONAL = (
    Object(co.ERROR_HISTORY, "Pre-defined error field", (
        (0, Entry("Number of errors", UNSIGNED8, "rw", "0", low="0", high="0")),
        *((i, Entry(f"Standard error field {i}", UNSIGNED32, "ro", "0")) for i in range(1, 9))),
        ARRAY),
    var(co.COB_ID_SYNC, "COB-ID SYNC message", UNSIGNED32, "rw", "0x00000080"),
    var(co.CYCLE_PERIOD, "Communication cycle period", UNSIGNED32, "rw", "0"),
    var(co.DEVICE_NAME, "Manufacturer device name", VISIBLE_STRING, "const", PRODUCT_NAME),
    var(0x1009, "Manufacturer hardware version", VISIBLE_STRING, "const", "emulated"),
    var(0x100A, "Manufacturer software version", VISIBLE_STRING, "const", "1.0"),
    var(co.COB_ID_EMCY, "COB-ID EMCY", UNSIGNED32, "ro", "$NODEID+0x80"),
    record(co.CONSUMER_HEARTBEAT, "Consumer heartbeat time",
           (1, Entry("Consumer heartbeat time 1", UNSIGNED32, "rw", "0")), kind=ARRAY),
    var(co.PRODUCER_HEARTBEAT, "Producer heartbeat time", UNSIGNED16, "rw", "0"),
    *(o for n in (1, 2, 3, 4) for o in _rpdo(n)),
    *(o for n in (1, 2, 3, 4) for o in _tpdo(n)),
    var(co.ABORT_CONNECTION_OPTION, "Abort connection option code", INTEGER16, "rw", "1",
        low="0", high="3"),
    var(co.ERROR_CODE, "Error code", UNSIGNED16, "ro", "0", pdo=True),
    var(co.CONTROLWORD, "Controlword", UNSIGNED16, "rw", "0", pdo=True),
    var(co.STATUSWORD, "Statusword", UNSIGNED16, "ro", "0", pdo=True),
    var(co.QUICK_STOP_OPTION, "Quick stop option code", INTEGER16, "rw", "2", low="0",
        high="6"),  # 0 off at once; 1, 2 ramp then off; 3, 4 brake at the limit; 5, 6 hold
    var(co.FAULT_REACTION_OPTION, "Fault reaction option code", INTEGER16, "rw", "2", low="0",
        high="2"),
    var(co.MODES_OF_OPERATION, "Modes of operation", INTEGER8, "rw", "0", pdo=True),
    var(co.MODES_DISPLAY, "Modes of operation display", INTEGER8, "ro", "0", pdo=True),
    var(co.POSITION_DEMAND, "Position demand value", INTEGER32, "ro", "0", pdo=True),
    var(co.POSITION_ACTUAL, "Position actual value", INTEGER32, "ro", "0", pdo=True),
    var(co.FOLLOWING_ERROR_WINDOW, "Following error window", UNSIGNED32, "rw", "20000"),
    var(co.FOLLOWING_ERROR_TIMEOUT, "Following error time out", UNSIGNED16, "rw", "10"),
    var(co.VELOCITY_DEMAND, "Velocity demand value", INTEGER32, "ro", "0", pdo=True),
    var(co.VELOCITY_ACTUAL, "Velocity actual value", INTEGER32, "ro", "0", pdo=True),
    var(co.TARGET_TORQUE, "Target torque", INTEGER16, "rw", "0", pdo=True),
    var(co.MAX_TORQUE, "Max torque", UNSIGNED16, "rw", "2000", pdo=True),
    var(co.MAX_CURRENT, "Max current", UNSIGNED16, "rw", "2000"),
    var(co.TORQUE_DEMAND, "Torque demand", INTEGER16, "ro", "0", pdo=True),
    var(co.RATED_CURRENT, "Motor rated current", UNSIGNED32, "rw", "2000", low="1"),
    var(co.RATED_TORQUE, "Motor rated torque", UNSIGNED32, "rw", "200", low="1"),
    var(co.TORQUE_ACTUAL, "Torque actual value", INTEGER16, "ro", "0", pdo=True),
    var(co.CURRENT_ACTUAL, "Current actual value", INTEGER16, "ro", "0", pdo=True),
    var(co.DC_LINK_VOLTAGE, "DC link circuit voltage", UNSIGNED32, "ro", "0", pdo=True),
    var(co.TARGET_POSITION, "Target position", INTEGER32, "rw", "0", pdo=True),
    record(co.SOFTWARE_POSITION_LIMIT, "Software position limit",
           (1, Entry("Min position limit", INTEGER32, "rw", "-2147483648")),
           (2, Entry("Max position limit", INTEGER32, "rw", "2147483647")), kind=ARRAY),
    var(co.MAX_PROFILE_VELOCITY, "Max profile velocity", UNSIGNED32, "rw", "2000000"),
    var(co.PROFILE_DECELERATION, "Profile deceleration", UNSIGNED32, "rw", "1000000",
        low="1"),
    var(co.QUICK_STOP_DECELERATION, "Quick stop deceleration", UNSIGNED32, "rw", "4000000",
        low="1"),
    record(co.ENCODER_RESOLUTION, "Position encoder resolution",
           (1, Entry("Encoder increments", UNSIGNED32, "rw", "4096", low="1")),
           (2, Entry("Motor revolutions", UNSIGNED32, "rw", "1", low="1")), kind=ARRAY),
    record(co.GEAR_RATIO, "Gear ratio",
           (1, Entry("Motor revolutions", UNSIGNED32, "rw", "120", low="1")),
           (2, Entry("Shaft revolutions", UNSIGNED32, "rw", "1", low="1")), kind=ARRAY),
    var(co.SI_UNIT_POSITION, "SI unit position", UNSIGNED32, "ro",
        f"0x{co.SI_INCREMENTS:08X}"),
    var(co.SI_UNIT_VELOCITY, "SI unit velocity", UNSIGNED32, "ro",
        f"0x{co.SI_INCREMENTS_PER_SECOND:08X}"),
    var(co.VELOCITY_OFFSET, "Velocity offset", INTEGER32, "rw", "0", pdo=True),
    var(co.TORQUE_OFFSET, "Torque offset", INTEGER16, "rw", "0", pdo=True),
    record(co.INTERPOLATION_PERIOD, "Interpolation time period",
           (1, Entry("Interpolation time period value", UNSIGNED8, "rw", "1", low="1")),
           (2, Entry("Interpolation time index", INTEGER8, "rw", "-3", low="-6", high="0"))),
    var(co.FOLLOWING_ERROR_ACTUAL, "Following error actual value", INTEGER32, "ro", "0",
        pdo=True),
    var(co.TARGET_VELOCITY, "Target velocity", INTEGER32, "rw", "0", pdo=True),
    var(co.SUPPORTED_MODES, "Supported drive modes", UNSIGNED32, "ro",
        f"0x{SUPPORTED_MODES:08X}"),
)


def _entry_lines(section: str, e: Entry) -> list[str]:
    lines = [f"[{section}]", f"ParameterName={e.name}", f"ObjectType=0x{VAR:X}",
             f"DataType=0x{e.data_type:04X}", f"AccessType={e.access}",
             f"DefaultValue={e.default}", f"PDOMapping={int(e.pdo)}"]
    if e.low is not None:
        lines.append(f"LowLimit={e.low}")
    if e.high is not None:
        lines.append(f"HighLimit={e.high}")
    return lines + [""]


def _object_lines(o: Object) -> list[str]:
    if o.kind == VAR:
        return _entry_lines(f"{o.index:04X}", o.entries[0][1])
    lines = [f"[{o.index:04X}]", f"ParameterName={o.name}", f"ObjectType=0x{o.kind:X}",
             f"SubNumber={len(o.entries)}", ""]
    for sub, e in o.entries:
        lines += _entry_lines(f"{o.index:04X}sub{sub:X}", e)
    return lines


def _list(name: str, objects: tuple[Object, ...]) -> list[str]:
    lines = [f"[{name}]", f"SupportedObjects={len(objects)}"]
    lines += [f"{i}=0x{o.index:04X}" for i, o in enumerate(objects, start=1)]
    return lines + [""]


def eds_text() -> str:
    """The EDS of the emulated drive (CiA 306, EDS version 4.0)."""
    out = ["[FileInfo]", "FileName=cia402.eds", "FileVersion=1", "FileRevision=0",
           "EDSVersion=4.0", f"Description={PRODUCT_NAME}: CiA 301 and CiA 402-2 cyclic "
           "synchronous position, velocity and torque", "CreatedBy=rtloop", "",
           "[DeviceInfo]", "VendorName=rtloop", f"VendorNumber=0x{VENDOR_NUMBER:08X}",
           f"ProductName={PRODUCT_NAME}", f"ProductNumber=0x{PRODUCT_NUMBER:08X}",
           f"RevisionNumber=0x{REVISION_NUMBER:08X}", "OrderCode=emulated",
           *(f"BaudRate_{rate}=1" for rate in (10, 20, 50, 125, 250, 500, 800, 1000)),
           "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8",
           "DynamicChannelsSupported=0", "GroupMessaging=0", "NrOfRXPDO=4", "NrOfTXPDO=4",
           "LSS_Supported=0", "", "[DummyUsage]",
           *(f"Dummy000{i}=0" for i in range(1, 8)), ""]
    out += _list("MandatoryObjects", MANDATORY)
    for o in MANDATORY:
        out += _object_lines(o)
    out += _list("OptionalObjects", OPTIONAL)
    for o in OPTIONAL:
        out += _object_lines(o)
    out += ["[ManufacturerObjects]", "SupportedObjects=0", ""]
    return "\n".join(out)
