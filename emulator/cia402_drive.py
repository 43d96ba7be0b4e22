"""Emulated CiA 402 servo drives on a python-can bus, driving a plant, as such a drive behaves.

One CANopen node per joint, all on one bus and one plant from :mod:`emulator.plant`. Each node
speaks only the protocol, like hardware (CiA 301 and CiA 402-2; the vocabulary is
:mod:`rtloop.wire.cia402`); its object dictionary is the shipped EDS (``rtloop/wire/cia402.eds``,
read with ``canopen``): types, access, limits and defaults are the file's.

- NMT: boot-up message, then pre-operational; start, stop, pre-operational, reset node, reset
  communication (node id or 0 for all). SDO in pre-operational and operational (expedited and
  segmented; every refusal is the standard abort code: 0x06020000 no such object, 0x06090011
  no such sub-index, 0x06010002 read-only, 0x06070012/13 wrong length, 0x06090031/32 out of
  the EDS's limits, 0x06090030 an invalid value, 0x06010000 a mapping changed while its PDO is
  valid, 0x06040041 an object that cannot be mapped, 0x06040042 a mapping over 64 bits,
  0x05040001 an unknown or block command, 0x05030000 a toggle error). PDOs in operational.
- Out of the box (a reset node): Switch On Disabled, mode 0, every PDO unmapped and invalid, no
  heartbeat. The master maps the PDOs by SDO (CiA 301's procedure) and sets the heartbeat.
- SYNC (COB-ID 0x1005): a synchronous RPDO (transmission type 0..240) received since the last
  SYNC takes effect at the SYNC, an asynchronous one (254, 255) when it arrives; a TPDO of type
  n goes out at every n-th SYNC, sampled at the SYNC; type 254/255 every event timer (ms).
- The state machine of CiA 402-2 with its transitions 2..16 from the controlword (fault reset
  on the rising edge of bit 7), the statusword showing the state, voltage enabled, remote,
  internal limit, "follows the command value" and, in CSP, following error.
- Modes 8, 9, 10 (0x6502): the drive's own loops, as a servo drive's firmware runs them at the
  physics step: an ideal current loop (the motor torque asked, bounded by max torque 0x6072 and
  max current 0x6073, then by the DC link: :class:`emulator.plant.Motor` turns it into the
  armature voltage), a velocity PI loop tuned for ``velocity_loop_bandwidth_hz`` on the rig's
  inertia at the motor, a position P loop of ``position_loop_bandwidth_hz`` with the target
  interpolated linearly over the interpolation period 0x60C2 (CSP), velocity and torque
  offsets 0x60B1, 0x60B2, the software position limits 0x607D.
- Quick stop (0x605A: 0 off at once; 1, 2 the profile / quick-stop deceleration ramp, then
  Switch On Disabled; 3, 4 brake at the torque limit, then off; 5, 6 ramp and hold in Quick
  Stop Active) and fault reaction (0x605E: 0 off at once; 1, 2 the ramps, then Fault).
- Faults, each with its EMCY (COB-ID 0x80 + node id), 0x603F, the error register 0x1001 and the
  error history 0x1003: following error 0x8611 (CSP: |demand - actual| > 0x6065 for longer than
  0x6066 ms), continuous over-current 0x2310 (i2t: the motor current above its rated current
  0x6075 for longer than ``i2t_time`` at max current), DC link under-voltage 0x3220 (the supply
  below ``under_voltage_limit`` with the power stage on; with it below at Shutdown the drive
  stays in Switch On Disabled), a lost heartbeat 0x8130 of the node 0x1016 watches (then 0x6007:
  1 fault, 2 disable voltage, 3 quick stop). Fault reset sends EMCY 0x0000.
- Units: position in encoder increments (``encoder_increments`` a motor turn), velocity in
  increments/s, torque in per mille of the rated torque 0x6076; 0x608F and 0x6091 are the
  commissioned unit factors (by default the rig's).

Time is the drive's own (``time``, s, in fixed physics steps). Realtime: :meth:`advance_to` from
the wall clock (:meth:`Cia402Emulator.run`). Lockstep (``period`` given): each SYNC is one
control period: the RPDOs received before it take effect, the plant advances one period, and
the TPDOs report the state at its end (a real drive samples at the SYNC; in lockstep nothing
moves between SYNCs). Heartbeats, and the watch on the master's, run on the wall clock in both,
so a master that dies in lockstep still faults the drive.

A reset node while no drive of the rig has its power stage on restarts the rig from rest: the
plant at its initial state, drive time 0 (the emulator's convention for a run that starts from
rest, as a power cycle of the bench would; with a power stage on, only the drive reboots).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources

import can
import canopen
from canopen import objectdictionary as od_types

from emulator.bus_drives import BusDrives, check_joint_tables
from emulator.plant import Motor, Plant, motors
from rtloop.settings.declare import Section, read_settings, setting
from rtloop.wire import cia402 as co

EDS = "cia402.eds"  # package data of rtloop.wire

POWER_ON = (co.SWITCHED_ON, co.OPERATION_ENABLED, co.QUICK_STOP_ACTIVE, co.FAULT_REACTION_ACTIVE)
STANDSTILL = 0.1  # rad/s at the motor: a ramp to zero has stopped the motor


@dataclass(frozen=True)
class DriveParams:
    """``[emulator.cia402]``: what every emulated CiA 402 drive of the rig shares."""

    supply_voltage: float = setting(24.0, "V, the power stage's supply (0: logic supply only: "
                                          "the drive stays in Switch On Disabled)", ge=0.0,
                                    le=1000.0)
    under_voltage_limit: float = setting(10.0, "V: the DC link below it with the power stage "
                                               "on is fault 0x3220", ge=0.0, le=1000.0)
    # The identified T(s) of (62) has a zero at +157 rad/s (25 Hz), which bounds every loop
    # around it: its velocity loop is stable up to about 25 Hz (the arm's to hundreds).
    velocity_loop_bandwidth_hz: float = setting(20.0, "Hz, the velocity PI loop's crossover",
                                                gt=0.0, le=1000.0)
    position_loop_bandwidth_hz: float = setting(5.0, "Hz, the position P loop's (CSP)",
                                                gt=0.0, le=500.0)
    i2t_time: float = setting(2.0, "s at max current (0x6073) before continuous over-current",
                              gt=0.0, le=3600.0)


@dataclass(frozen=True)
class DriveSetup:
    """``[emulator.cia402.joints.<joint>]``: one drive as commissioned on its joint."""

    node_id: int = setting(1, "CANopen node id", ge=1, le=127)
    encoder_increments: int = setting(4096, "the motor encoder's increments a turn (what "
                                            "0x6064 counts)", ge=4, le=2**24)
    rated_torque_mnm: int = setting(200, "mN m, the motor's rated torque (0x6076)", ge=1,
                                    le=10**7)
    rated_current_ma: int = setting(2000, "mA, the motor's rated current (0x6075)", ge=1,
                                    le=10**7)
    gear_motor_revolutions: int | None = setting(None, "0x6091:1 as commissioned (default: "
                                                       "the rig's gear)", ge=1, le=2**31)
    gear_shaft_revolutions: int = setting(1, "0x6091:2 as commissioned", ge=1, le=2**31)


def parse_drives(s: Section, joints: Sequence[str]) -> tuple[DriveParams, list[DriveSetup]]:
    """``[emulator.cia402]`` and one drive per joint (node ids 1, 2, ... by default)."""
    js = s.section("joints")
    setups = []
    for i, name in enumerate(joints):
        j = js.section(name)
        setups.append(read_settings(DriveSetup, j, adjust={"node_id": {"default": i + 1}}))
        j.finish()
    check_joint_tables(js, joints, [d.node_id for d in setups], "two drives share a node id")
    params = read_settings(DriveParams, s)
    s.finish()
    return params, setups


class Abort(Exception):
    """An SDO abort: the standard code."""

    def __init__(self, code: int) -> None:
        super().__init__(co.abort_text(code))
        self.code = code


def load_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """The shipped EDS's object dictionary for ``node_id``."""
    with resources.as_file(resources.files("rtloop.wire").joinpath(EDS)) as path:
        return canopen.import_od(str(path), node_id)


# ---------------------------------------------------------------------------- one node


@dataclass
class _Pdo:
    """One PDO as configured: valid, COB-ID, transmission type, event timer, mapping."""

    receive: bool
    number: int
    pending: bytes | None = None  # a synchronous RPDO waiting for the SYNC
    syncs: int = 0  # SYNCs since the TPDO last went out
    next_event: float = 0.0  # wall time of the next event-timer TPDO
    mapping: list[tuple[int, int, int]] = field(default_factory=list)


class Cia402Drive:
    """One emulated drive: its object dictionary, NMT and 402 state, faults and loops.

    The emulator (:class:`Cia402Emulator`) owns time and the plant; it calls :meth:`handle`
    with each frame for this node, :meth:`control` each physics step for the torque, and
    :meth:`service` on the wall clock. ``send(can_id, data)`` puts a frame on the bus."""

    def __init__(self, setup: DriveSetup, params: DriveParams, motor: Motor,
                 send: Callable[[int, bytes], None], stats: dict[str, int]) -> None:
        self.setup = setup
        self.params = params
        self.motor = motor
        self.node_id = setup.node_id
        self.od = load_dictionary(setup.node_id)
        self._send = send
        self.stats = stats
        self.supply = params.supply_voltage  # V: the bench supply (tests turn it down)
        self.inc_per_rad = setup.encoder_increments * motor.gear_reduction / (2.0 * math.pi)
        self.inc_per_motor_rad = setup.encoder_increments / (2.0 * math.pi)
        wc = 2.0 * math.pi * params.velocity_loop_bandwidth_hz
        self.kp = motor.inertia * wc  # N m per motor rad/s
        self.ki = self.kp * wc / 4.0  # the PI's zero a quarter of the crossover below it
        self.kpos = 2.0 * math.pi * params.position_loop_bandwidth_hz  # 1/s
        # The joint's position and velocity as the drive measures them (set by the emulator
        # each physics step: the encoder's position, its velocity the position's difference).
        self.q = self.w = 0.0
        self.time = 0.0  # drive time, set by the emulator
        self.lockstep = False  # set by the emulator: time moves only with SYNCs
        self.boot(0.0)

    # ------------------------------------------------------------------ boot and NMT

    def boot(self, wall: float) -> None:
        """Power-on or reset node: the EDS's defaults with the commissioned values, Switch On
        Disabled, pre-operational, the boot-up message."""
        self.values: dict[tuple[int, int], int | str] = {}
        for obj in self.od.values():
            entries = [obj] if isinstance(obj, od_types.ODVariable) else list(obj.values())
            for v in entries:
                if v.default is not None:
                    self.values[(v.index, v.subindex)] = v.default
        s = self.setup
        gear = s.gear_motor_revolutions or max(1, round(self.motor.gear_reduction))
        self.values.update({
            (co.ENCODER_RESOLUTION, 1): s.encoder_increments, (co.ENCODER_RESOLUTION, 2): 1,
            (co.GEAR_RATIO, 1): gear, (co.GEAR_RATIO, 2): s.gear_shaft_revolutions,
            (co.RATED_TORQUE, 0): s.rated_torque_mnm, (co.RATED_CURRENT, 0): s.rated_current_ma,
            (co.IDENTITY, 4): s.node_id})
        self._refresh()
        self.reset_communication(wall)
        self.state = co.NOT_READY_TO_SWITCH_ON
        self.controlword = 0
        self.fault: int | None = None
        self.error_register = 0
        self.i2t = 0.0
        self._clear_control()
        self.state = co.SWITCH_ON_DISABLED  # transition 1: the self-test passed

    def reset_communication(self, wall: float) -> None:
        self.nmt = co.PRE_OPERATIONAL
        self.transfer: _Transfer | None = None
        self.pdos = ([_Pdo(True, n) for n in (1, 2, 3, 4)], [_Pdo(False, n) for n in (1, 2, 3, 4)])
        for pdo in (*self.pdos[0], *self.pdos[1]):
            self._load_mapping(pdo)
        self.next_heartbeat = wall
        self.consumer_seen: float | None = None  # wall time of the watched node's heartbeat
        self.consumer_lost = False
        self._send(co.HEARTBEAT + self.node_id, b"\x00")  # boot-up

    def _clear_control(self) -> None:
        self.integrator = 0.0
        self.ramp: float | None = None  # the ramp's velocity (motor rad/s) while stopping
        self.ramp_deceleration = 1.0  # motor rad/s^2
        self.stop_then: str | None = None  # the state a ramp ends in
        self.demand_from = 0.0  # CSP interpolation: from, to (increments), since (drive time)
        self.demand_to = 0.0
        self.demand_since = 0.0
        self.following_since: float | None = None
        self.position_demand = 0.0
        self.velocity_demand = 0.0  # motor rad/s
        self.torque_demand = 0.0  # N m
        self.torque_actual = 0.0
        self.limited = False
        self.following_error = 0.0

    def nmt_command(self, command: int, wall: float) -> str | None:
        """An NMT command for this node; returns "reset" for a reset node (the emulator
        decides whether the rig restarts)."""
        if command == co.NMT_START:
            self.nmt = co.OPERATIONAL
        elif command == co.NMT_STOP:
            self.nmt = co.STOPPED
        elif command == co.NMT_PRE_OPERATIONAL:
            self.nmt = co.PRE_OPERATIONAL
        elif command == co.NMT_RESET_NODE:
            return "reset"
        elif command == co.NMT_RESET_COMMUNICATION:
            self.reset_communication(wall)
        else:
            self.stats["malformed"] += 1
        return None

    # ------------------------------------------------------------------ the object dictionary

    def entry(self, index: int, subindex: int) -> od_types.ODVariable:
        if index not in self.od:
            raise Abort(0x06020000)
        obj = self.od[index]
        if isinstance(obj, od_types.ODVariable):
            if subindex != 0:
                raise Abort(0x06090011)
            return obj
        if subindex not in obj:
            raise Abort(0x06090011)
        return obj[subindex]

    def read(self, index: int, subindex: int) -> int | str:
        """An object's value now (the live ones computed)."""
        live = self._live(index)
        if live is not None:
            return live
        return self.values.get((index, subindex), 0)

    def _live(self, index: int) -> int | None:
        if index == co.STATUSWORD:
            return self.statusword()
        if index == co.ERROR_REGISTER:
            return self.error_register
        if index == co.ERROR_CODE:
            return self.fault or 0
        if index == co.MODES_DISPLAY:
            return int(self.values[(co.MODES_OF_OPERATION, 0)])
        if index == co.POSITION_ACTUAL:
            return self._clamp32(math.floor(self.q * self.inc_per_rad))
        if index == co.VELOCITY_ACTUAL:
            return self._clamp32(round(self.w * self.motor.gear_reduction
                                       * self.inc_per_motor_rad))
        if index == co.POSITION_DEMAND:
            return self._clamp32(round(self.position_demand))
        if index == co.VELOCITY_DEMAND:
            return self._clamp32(round(self.velocity_demand * self.inc_per_motor_rad))
        if index == co.FOLLOWING_ERROR_ACTUAL:
            return self._clamp32(round(self.following_error))
        if index in (co.TORQUE_DEMAND, co.TORQUE_ACTUAL):
            tau = self.torque_demand if index == co.TORQUE_DEMAND else self.torque_actual
            return max(-32768, min(32767, round(tau / self.rated_torque * 1e3)))
        if index == co.CURRENT_ACTUAL:
            current = self.torque_actual / self.motor.torque_constant
            return max(-32768, min(32767, round(current / self.rated_current * 1e3)))
        if index == co.DC_LINK_VOLTAGE:
            return round(self.supply * 1e3)
        return None

    @staticmethod
    def _clamp32(value: int) -> int:
        return max(-(2**31), min(2**31 - 1, value))

    def upload(self, index: int, subindex: int) -> bytes:
        var = self.entry(index, subindex)
        if var.access_type == "wo":
            raise Abort(0x06010001)
        return var.encode_raw(self.read(index, subindex))

    def download(self, index: int, subindex: int, data: bytes, size_known: bool = True) -> None:
        """An SDO write: checks, then the object's effect."""
        var = self.entry(index, subindex)
        if var.access_type in ("ro", "const"):
            raise Abort(0x06010002)
        if var.data_type in od_types.NUMBER_TYPES:
            width = len(var) // 8
            if not size_known:
                data = data[:width]
            if len(data) > width:
                raise Abort(0x06070012)
            if len(data) < width:
                raise Abort(0x06070013)
        value = var.decode_raw(bytes(data))
        if not isinstance(value, (int, str)):
            raise Abort(0x06090030)
        if isinstance(value, int):
            if var.min is not None and value < var.min:
                raise Abort(0x06090032)
            if var.max is not None and value > var.max:
                raise Abort(0x06090031)
        self.write(index, subindex, value)

    def write(self, index: int, subindex: int, value: int | str) -> None:
        """A value written by SDO or an RPDO, with its effect (an RPDO's invalid value is
        dropped, an SDO's is refused)."""
        if 0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803:
            self._write_communication(index, subindex, int(value))
            return
        if 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            self._write_mapping(index, subindex, int(value))
            return
        if index == co.ERROR_HISTORY:
            self.values[(co.ERROR_HISTORY, 0)] = 0  # only 0 is accepted (the EDS's limits)
            for sub in range(1, 9):
                self.values[(co.ERROR_HISTORY, sub)] = 0
            return
        if index == co.MODES_OF_OPERATION:
            if value != 0 and value not in co.MODES:
                raise Abort(0x06090030)
            changed = value != self.values.get((index, 0))
            self.values[(index, 0)] = value
            self._refresh()
            if changed and self.state == co.OPERATION_ENABLED:
                self._restart_loops()
            return
        if index == co.INTERPOLATION_PERIOD and subindex == 1 and int(value) == 0:
            raise Abort(0x06090030)
        self.values[(index, subindex)] = value
        self._refresh()
        if index == co.CONTROLWORD:
            self._controlword(int(value))
        elif index == co.TARGET_POSITION:
            self._new_position_target()
        elif index == co.CONSUMER_HEARTBEAT:
            self.consumer_seen, self.consumer_lost = None, False

    # ------------------------------------------------------------------ PDO configuration

    def _pdo_of(self, index: int) -> _Pdo:
        receive = index < 0x1800
        number = (index & 0xFF) + 1
        return self.pdos[0 if receive else 1][number - 1]

    def _comm_index(self, pdo: _Pdo) -> int:
        return (co.RPDO_COMMUNICATION if pdo.receive else co.TPDO_COMMUNICATION) + pdo.number - 1

    def cob_id(self, pdo: _Pdo) -> int:
        return int(self.values[(self._comm_index(pdo), 1)])

    def valid(self, pdo: _Pdo) -> bool:
        return not self.cob_id(pdo) & co.PDO_INVALID

    def _write_communication(self, index: int, subindex: int, value: int) -> None:
        pdo = self._pdo_of(index)
        if subindex == 1:
            if value & 0x20000000:  # a 29-bit COB-ID: this drive has 11-bit ids only
                raise Abort(0x06090030)
            old = self.cob_id(pdo)
            if (not old & co.PDO_INVALID and not value & co.PDO_INVALID
                    and (old & 0x7FF) != (value & 0x7FF)):
                raise Abort(0x06090030)  # a valid PDO's COB-ID changes only through invalid
        elif subindex == 2:
            if pdo.receive and 240 < value < 254:
                raise Abort(0x06090030)
            if not pdo.receive and not (1 <= value <= 240 or value >= 254):
                raise Abort(0x06090030)  # 0 (acyclic) and 252/253 (RTR only): not supported
        self.values[(index, subindex)] = value
        if subindex == 1 and not value & co.PDO_INVALID:
            pdo.next_event = 0.0
        pdo.pending = None

    def _write_mapping(self, index: int, subindex: int, value: int) -> None:
        pdo = self._pdo_of(index)
        if self.valid(pdo):
            raise Abort(0x06010000)  # CiA 301: invalidate the PDO before its mapping changes
        count = int(self.values.get((index, 0), 0))
        if subindex == 0:
            if value > 8:
                raise Abort(0x06090031)
            bits = 0
            for sub in range(1, value + 1):
                entry = int(self.values.get((index, sub), 0))
                self._check_mapped(pdo, entry)
                bits += entry & 0xFF
            if bits > 64:
                raise Abort(0x06040042)
            self.values[(index, 0)] = value
            self._load_mapping(pdo)
            return
        if count != 0:
            raise Abort(0x06010000)  # entries change while the count is 0
        if value:
            self._check_mapped(pdo, value)
        self.values[(index, subindex)] = value

    def _check_mapped(self, pdo: _Pdo, entry: int) -> None:
        index, subindex, bits = co.split_mapping_entry(entry)
        var = self.entry(index, subindex)
        if not var.pdo_mappable or len(var) != bits:
            raise Abort(0x06040041)
        if pdo.receive and var.access_type in ("ro", "const"):
            raise Abort(0x06040041)

    def _load_mapping(self, pdo: _Pdo) -> None:
        base = (co.RPDO_MAPPING if pdo.receive else co.TPDO_MAPPING) + pdo.number - 1
        count = int(self.values.get((base, 0), 0))
        pdo.mapping = [co.split_mapping_entry(int(self.values.get((base, sub), 0)))
                       for sub in range(1, count + 1)]

    # ------------------------------------------------------------------ PDOs on the bus

    def receive_pdo(self, pdo: _Pdo, data: bytes) -> None:
        size = sum(bits for _, _, bits in pdo.mapping) // 8
        if len(data) < size:
            self.stats["malformed"] += 1
            self.emcy(0x8210, co.ER_COMMUNICATION)  # PDO not processed due to length error
            return
        transmission = int(self.values[(self._comm_index(pdo), 2)])
        if transmission <= 240:
            pdo.pending = bytes(data[:size])
        else:
            self._apply_pdo(pdo, bytes(data[:size]))

    def _apply_pdo(self, pdo: _Pdo, data: bytes) -> None:
        offset = 0
        for index, subindex, bits in pdo.mapping:
            var = self.entry(index, subindex)
            raw = data[offset:offset + bits // 8]
            offset += bits // 8
            value = var.decode_raw(raw)
            try:
                if not isinstance(value, int):
                    raise Abort(0x06040041)
                self.write(index, subindex, value)
            except Abort:
                self.stats["rejected"] += 1

    def sync_received(self) -> None:
        """A SYNC: the pending synchronous RPDOs take effect."""
        if self.nmt != co.OPERATIONAL:
            return
        for pdo in self.pdos[0]:
            if pdo.pending is not None and self.valid(pdo):
                data, pdo.pending = pdo.pending, None
                self._apply_pdo(pdo, data)

    def sync_transmit(self) -> None:
        """A SYNC's TPDOs: each synchronous one at its n-th SYNC, sampled now."""
        if self.nmt != co.OPERATIONAL:
            return
        for pdo in self.pdos[1]:
            if not self.valid(pdo):
                continue
            transmission = int(self.values[(self._comm_index(pdo), 2)])
            if transmission > 240:
                continue
            pdo.syncs += 1
            if pdo.syncs >= transmission:
                pdo.syncs = 0
                self._transmit(pdo)

    def _transmit(self, pdo: _Pdo) -> None:
        data = b"".join(self.entry(i, s).encode_raw(self.read(i, s)) for i, s, _ in pdo.mapping)
        self._send(self.cob_id(pdo) & 0x7FF, data)
        self.stats["tpdos"] += 1

    # ------------------------------------------------------------------ the wall clock

    def service(self, wall: float) -> None:
        """Heartbeat, event-timer TPDOs and the watch on the consumed heartbeat."""
        period = int(self.values.get((co.PRODUCER_HEARTBEAT, 0), 0)) * 1e-3
        if period > 0 and wall >= self.next_heartbeat:
            self._send(co.HEARTBEAT + self.node_id, bytes((self.nmt,)))
            self.stats["heartbeats"] += 1
            self.next_heartbeat = max(self.next_heartbeat + period, wall)
        if self.nmt == co.OPERATIONAL:
            for pdo in self.pdos[1]:
                timer = int(self.values.get((self._comm_index(pdo), 5), 0)) * 1e-3
                transmission = int(self.values[(self._comm_index(pdo), 2)])
                if self.valid(pdo) and transmission >= 254 and timer > 0 \
                        and wall >= pdo.next_event:
                    self._transmit(pdo)
                    pdo.next_event = max(pdo.next_event + timer, wall)
        watched = int(self.values.get((co.CONSUMER_HEARTBEAT, 1), 0))
        limit = (watched & 0xFFFF) * 1e-3
        if (limit > 0 and self.consumer_seen is not None and not self.consumer_lost
                and wall - self.consumer_seen > limit):
            self.consumer_lost = True
            self._communication_lost()

    def heartbeat_seen(self, node_id: int, wall: float) -> None:
        watched = int(self.values.get((co.CONSUMER_HEARTBEAT, 1), 0))
        if watched & 0xFFFF and (watched >> 16) & 0x7F == node_id:
            self.consumer_seen = wall
            self.consumer_lost = False

    def _communication_lost(self) -> None:
        """The watched heartbeat is lost: EMCY 0x8130, then 0x6007's reaction. In lockstep,
        where nothing moves without a SYNC, a ramp could never end: the power stage goes off
        at once."""
        self.emcy(co.HEARTBEAT_ERROR, co.ER_COMMUNICATION)
        option = int(self.values.get((co.ABORT_CONNECTION_OPTION, 0), 1))
        if self.state not in POWER_ON:
            return
        if option == 1:
            self.raise_fault(co.HEARTBEAT_ERROR, co.ER_COMMUNICATION, emcy=False,
                             react=not self.lockstep)
        elif option == 2 or (option == 3 and self.lockstep):
            self._enter(co.SWITCH_ON_DISABLED)
        elif option == 3 and self.state == co.OPERATION_ENABLED:
            self._quick_stop()

    # ------------------------------------------------------------------ the state machine

    def statusword(self) -> int:
        sw = co.STATES[self.state][1] if self.state in co.STATES else 0
        if self.state in (co.READY_TO_SWITCH_ON, co.SWITCHED_ON, co.OPERATION_ENABLED):
            sw |= co.SW_QUICK_STOP  # bit 5 is 1 but in a quick stop
        if self.supply >= self.params.under_voltage_limit:
            sw |= co.SW_VOLTAGE_ENABLED
        sw |= co.SW_REMOTE
        if self.limited:
            sw |= co.SW_INTERNAL_LIMIT
        if self.state == co.OPERATION_ENABLED and self.mode in co.MODES:
            sw |= co.SW_FOLLOWS_COMMAND
        if self.state == co.QUICK_STOP_ACTIVE and self.ramp == 0.0:
            sw |= co.SW_TARGET_REACHED
        if self.mode == co.CYCLIC_SYNCHRONOUS_POSITION and self._following_error_exceeded():
            sw |= co.SW_FOLLOWING_ERROR
        return sw

    def _controlword(self, cw: int) -> None:
        previous, self.controlword = self.controlword, cw
        if self.state == co.FAULT:
            if cw & co.FAULT_RESET and not previous & co.FAULT_RESET:
                self.fault = None
                self.error_register = 0
                self.emcy(0x0000, 0)  # error reset
                self._enter(co.SWITCH_ON_DISABLED)  # transition 15
            return
        if self.state in (co.NOT_READY_TO_SWITCH_ON, co.FAULT_REACTION_ACTIVE):
            return
        command = co.command_of(cw)
        s = self.state
        if s == co.SWITCH_ON_DISABLED:
            if command in (co.SHUTDOWN,) and self.supply >= self.params.under_voltage_limit:
                self._enter(co.READY_TO_SWITCH_ON)  # 2
        elif s == co.READY_TO_SWITCH_ON:
            if command == co.SWITCH_ON:
                self._enter(co.SWITCHED_ON)  # 3
            elif command == co.ENABLE_OPERATION:
                self._enter(co.SWITCHED_ON)  # 3 + 4
                self._enter(co.OPERATION_ENABLED)
            elif command in (co.DISABLE_VOLTAGE, co.QUICK_STOP):
                self._enter(co.SWITCH_ON_DISABLED)  # 7
        elif s == co.SWITCHED_ON:
            if command == co.ENABLE_OPERATION:
                self._enter(co.OPERATION_ENABLED)  # 4
            elif command == co.SHUTDOWN:
                self._enter(co.READY_TO_SWITCH_ON)  # 6
            elif command in (co.DISABLE_VOLTAGE, co.QUICK_STOP):
                self._enter(co.SWITCH_ON_DISABLED)  # 10
        elif s == co.OPERATION_ENABLED:
            if command == co.SWITCH_ON:
                self._enter(co.SWITCHED_ON)  # 5
            elif command == co.SHUTDOWN:
                self._enter(co.READY_TO_SWITCH_ON)  # 8
            elif command == co.DISABLE_VOLTAGE:
                self._enter(co.SWITCH_ON_DISABLED)  # 9
            elif command == co.QUICK_STOP:
                self._quick_stop()  # 11
        elif s == co.QUICK_STOP_ACTIVE:
            if command == co.DISABLE_VOLTAGE:
                self._enter(co.SWITCH_ON_DISABLED)  # 12
            elif command == co.ENABLE_OPERATION and self._quick_stop_option() >= 5:
                self._enter(co.OPERATION_ENABLED)  # 16

    def _quick_stop_option(self) -> int:
        return int(self.values.get((co.QUICK_STOP_OPTION, 0), 2))

    def _enter(self, state: str) -> None:
        if state == co.OPERATION_ENABLED:
            self._restart_loops()
        elif state != co.QUICK_STOP_ACTIVE:
            self.ramp = None
            self.stop_then = None
        self.state = state

    def _restart_loops(self) -> None:
        self.integrator = 0.0
        self.ramp = None
        self.stop_then = None
        self.following_since = None
        position = self.q * self.inc_per_rad
        self.demand_from = self.position_demand = position
        self.demand_to = float(int(self.values.get((co.TARGET_POSITION, 0), 0)))
        self.demand_since = self.time

    def _new_position_target(self) -> None:
        """CSP: interpolate from where the demand is to the new target over one period."""
        self.demand_from = self.position_demand
        self.demand_to = float(int(self.values[(co.TARGET_POSITION, 0)]))
        self.demand_since = self.time

    def _quick_stop(self) -> None:
        option = self._quick_stop_option()
        if option == 0:
            self._enter(co.SWITCH_ON_DISABLED)
            return
        self.state = co.QUICK_STOP_ACTIVE
        self.ramp = self.w * self.motor.gear_reduction if option not in (3, 4) else 0.0
        self.stop_then = co.SWITCH_ON_DISABLED if option <= 4 else None
        self.ramp_deceleration = self._deceleration(
            co.PROFILE_DECELERATION if option in (1, 5) else co.QUICK_STOP_DECELERATION)

    def _deceleration(self, index: int) -> float:
        """A deceleration object (increments/s^2) in motor rad/s^2."""
        return int(self.values.get((index, 0), 1)) / self.inc_per_motor_rad

    def raise_fault(self, code: int, register: int, emcy: bool = True,
                    react: bool = True) -> None:
        """A fault: EMCY, 0x603F, the error register and history, the fault reaction."""
        if self.state == co.FAULT:
            return
        if self.state == co.FAULT_REACTION_ACTIVE:
            if not react:  # a fault that leaves no power to brake with ends the reaction
                self.state, self.ramp = co.FAULT, None
            return
        self.fault = code
        self.error_register |= co.ER_GENERIC | register
        history = [int(self.values.get((co.ERROR_HISTORY, sub), 0)) for sub in range(1, 9)]
        for sub, value in enumerate([code, *history[:7]], start=1):
            self.values[(co.ERROR_HISTORY, sub)] = value
        self.values[(co.ERROR_HISTORY, 0)] = min(8, int(self.values[(co.ERROR_HISTORY, 0)]) + 1)
        if emcy:
            self.emcy(code, self.error_register)
        option = int(self.values.get((co.FAULT_REACTION_OPTION, 0), 2))
        if not react or option == 0 or self.state not in (co.OPERATION_ENABLED,
                                                           co.QUICK_STOP_ACTIVE):
            self.state = co.FAULT  # 13 + 14: the power stage off at once
            self.ramp = None
            return
        self.state = co.FAULT_REACTION_ACTIVE  # 13: brake on the ramp, then 14
        self.ramp = self.w * self.motor.gear_reduction
        self.stop_then = co.FAULT
        self.ramp_deceleration = self._deceleration(
            co.PROFILE_DECELERATION if option == 1 else co.QUICK_STOP_DECELERATION)

    def emcy(self, code: int, register: int) -> None:
        self._send(co.EMCY + self.node_id, co.encode_emcy(code, register))
        self.stats["emcys"] += 1

    def _following_error_exceeded(self) -> bool:
        return self.fe_window is not None and abs(self.following_error) > self.fe_window

    def _refresh(self) -> None:
        """The objects the loops read every physics step, as plain numbers (after each write)."""
        v = self.values
        self.rated_torque = int(v[(co.RATED_TORQUE, 0)]) * 1e-3  # N m
        self.rated_current = int(v[(co.RATED_CURRENT, 0)]) * 1e-3  # A
        self.mode = int(v[(co.MODES_OF_OPERATION, 0)])
        self.target_torque = int(v[(co.TARGET_TORQUE, 0)]) * 1e-3 * self.rated_torque
        self.target_velocity = int(v[(co.TARGET_VELOCITY, 0)])
        self.torque_offset = int(v[(co.TORQUE_OFFSET, 0)]) * 1e-3 * self.rated_torque
        self.velocity_offset = int(v[(co.VELOCITY_OFFSET, 0)])
        self.max_velocity = int(v[(co.MAX_PROFILE_VELOCITY, 0)])
        self.position_limits = (int(v[(co.SOFTWARE_POSITION_LIMIT, 1)]),
                                int(v[(co.SOFTWARE_POSITION_LIMIT, 2)]))
        window = int(v[(co.FOLLOWING_ERROR_WINDOW, 0)])
        self.fe_window = None if window == 0xFFFFFFFF else window
        self.fe_timeout = int(v[(co.FOLLOWING_ERROR_TIMEOUT, 0)]) * 1e-3
        self.peak_current = int(v[(co.MAX_CURRENT, 0)]) * 1e-3 * self.rated_current
        self.torque_limit = min(int(v[(co.MAX_TORQUE, 0)]) * 1e-3 * self.rated_torque,
                                self.peak_current * self.motor.torque_constant)
        self.period = (int(v[(co.INTERPOLATION_PERIOD, 1)])
                       * 10.0 ** int(v[(co.INTERPOLATION_PERIOD, 2)]))

    # ------------------------------------------------------------------ the loops

    def control(self, h: float) -> float:
        """The armature voltage of this physics step, from the state, the mode and the loops
        (the power stage off: no current, the motor's own back-EMF); checks the faults the
        step reveals."""
        self.limited = False
        state = self.state
        if state in POWER_ON and self.supply < self.params.under_voltage_limit:
            self.raise_fault(co.UNDER_VOLTAGE, co.ER_VOLTAGE, react=False)
        if state == co.OPERATION_ENABLED:
            tau = self._mode_torque(h)
        elif state in (co.QUICK_STOP_ACTIVE, co.FAULT_REACTION_ACTIVE):
            tau = self._ramp_torque(h)
        else:
            tau = 0.0
            self.torque_demand = 0.0
        if self.state not in POWER_ON:
            self.torque_actual = 0.0
            return self.motor.voltage(0.0, self.w)
        return self._current_loop(tau, h)

    def _mode_torque(self, h: float) -> float:
        mode = self.mode
        if mode == co.CYCLIC_SYNCHRONOUS_TORQUE:
            self.torque_demand = self.target_torque + self.torque_offset
            return self.torque_demand
        demand: float
        if mode == co.CYCLIC_SYNCHRONOUS_VELOCITY:
            demand = self.target_velocity + self.velocity_offset
        elif mode == co.CYCLIC_SYNCHRONOUS_POSITION:
            demand = self._position_loop() + self.velocity_offset
            if self.state != co.OPERATION_ENABLED:
                return 0.0  # the following error faulted it
        else:
            self.torque_demand = 0.0
            return 0.0  # no mode: the power stage on, no torque
        limit = self.max_velocity
        demand = max(-limit, min(limit, demand))
        return self._velocity_loop(demand / self.inc_per_motor_rad, h, self.torque_offset)

    def _position_loop(self) -> float:
        """CSP: the interpolated demand (bounded by the software limits), the following error
        and its fault; the velocity demand (increments/s) of the P loop and feed-forward."""
        period = self.period
        progress = min(1.0, (self.time - self.demand_since) / period)
        demand = self.demand_from + (self.demand_to - self.demand_from) * progress
        low, high = self.position_limits
        if not low <= demand <= high:
            demand = max(low, min(high, demand))
            self.limited = True
        self.position_demand = demand
        self.following_error = demand - self.q * self.inc_per_rad
        if self._following_error_exceeded():
            if self.following_since is None:
                self.following_since = self.time
            if self.time - self.following_since >= self.fe_timeout:
                self.raise_fault(co.FOLLOWING_ERROR, co.ER_PROFILE)
                return 0.0
        else:
            self.following_since = None
        feed_forward = (self.demand_to - self.demand_from) / period if progress < 1.0 else 0.0
        return self.kpos * self.following_error + feed_forward

    def _velocity_loop(self, demand: float, h: float, offset: float = 0.0) -> float:
        """The PI velocity loop on the motor's velocity (rad/s): the torque it asks."""
        self.velocity_demand = demand
        error = demand - self.w * self.motor.gear_reduction
        tau = self.kp * error + self.integrator + offset
        if abs(tau) < self.torque_limit:
            self.integrator += self.ki * error * h  # no wind-up at the limit
        self.torque_demand = tau
        return tau

    def _ramp_torque(self, h: float) -> float:
        """Quick stop, fault reaction: the ramp to standstill, then the state it ends in."""
        ramp = self.ramp if self.ramp is not None else 0.0
        step = self.ramp_deceleration * h
        ramp = 0.0 if abs(ramp) <= step else ramp - math.copysign(step, ramp)
        self.ramp = ramp
        if (ramp == 0.0 and self.stop_then is not None
                and abs(self.w * self.motor.gear_reduction) < STANDSTILL):
            self.state = self.stop_then
            self.ramp = None
            self.torque_demand = 0.0
            return 0.0
        return self._velocity_loop(ramp, h)

    def _current_loop(self, tau: float, h: float) -> float:
        """The ideal current loop: the torque within its limits and the DC link's, the
        armature voltage that makes it; i2t."""
        limit = self.torque_limit
        if abs(tau) > limit:
            tau = math.copysign(limit, tau)
            self.limited = True
        motor = self.motor
        volts = motor.voltage(tau, self.w)
        if abs(volts) > self.supply:  # the bridge cannot put more than the DC link on it
            volts = math.copysign(self.supply, volts)
            tau = motor.torque(volts, self.w)
            self.limited = True
        self.torque_actual = tau
        current = tau / motor.torque_constant
        rated, peak = self.rated_current, self.peak_current
        self.i2t = max(0.0, self.i2t + (current * current - rated * rated) * h)
        if peak > rated and self.i2t >= (peak * peak - rated * rated) * self.params.i2t_time:
            self.raise_fault(co.OVER_CURRENT, co.ER_CURRENT, react=False)
            self.torque_actual = 0.0
            return motor.voltage(0.0, self.w)
        return volts


# ---------------------------------------------------------------------------- the rig


class Cia402Emulator(BusDrives):
    """The drives of ``setups`` on ``bus`` (one per plant joint, in order) driving ``plant``.

    ``period`` set: lockstep (each SYNC one period); ``None``: realtime, time moved by
    :meth:`advance_to` (:meth:`run` does it from the wall clock). ``stats`` counts the frames.
    """

    def __init__(self, bus: can.BusABC, plant: Plant, setups: Sequence[DriveSetup],
                 params: DriveParams, physics_step: float, period: float | None = None) -> None:
        super().__init__(bus, plant, len(setups), "drives", physics_step, period,
                         extended_id=False)
        self.params = params
        self.stats = {"frames_in": 0, "frames_out": 0, "sdo": 0, "aborts": 0, "syncs": 0,
                      "rpdos": 0, "tpdos": 0, "emcys": 0, "heartbeats": 0, "nmt": 0,
                      "foreign": 0, "malformed": 0, "rejected": 0, "send_errors": 0,
                      "restarts": 0, "slips": 0}
        self.drives = [Cia402Drive(s, params, m, self._send, self.stats)
                       for s, m in zip(setups, motors(plant))]
        self._by_id = {d.node_id: d for d in self.drives}
        for d in self.drives:
            d.lockstep = self.lockstep
        self._restart()

    def _restart(self) -> None:
        super()._restart()
        self._update_drives()

    def _update_drives(self, h: float | None = None) -> None:
        """The drives' measurements: the encoder's position and, after a step of ``h``, the
        velocity of its difference (a drive differentiates its encoder: the plant's own
        velocity output may feed its input through, as the identified T(s)'s zero does)."""
        for j, d in enumerate(self.drives):
            q = self.plant.positions[j]
            d.w = (q - d.q) / h if h else self.plant.velocities[j]
            d.q, d.time = q, self.time

    # ------------------------------------------------------------------ frames in

    def handle(self, msg: can.Message) -> None:
        """Take one frame off the bus at the drives' current time; never raises."""
        self.stats["frames_in"] += 1
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.stats["foreign"] += 1
            return
        can_id, data = msg.arbitration_id, bytes(msg.data)
        wall = self.wall_clock()
        if can_id == co.NMT:
            self._nmt(data, wall)
            return
        if any(can_id == int(d.values.get((co.COB_ID_SYNC, 0), co.SYNC)) & 0x7FF
               for d in self.drives):
            self._sync()
            return
        function, node_id = can_id & 0x780, can_id & 0x7F
        if function == co.HEARTBEAT:
            for d in self.drives:
                d.heartbeat_seen(node_id, wall)
            return
        drive = self._by_id.get(node_id)
        if drive is not None and can_id == co.SDO_RX + node_id:
            self._sdo(drive, data)
            return
        for d in self.drives:
            if d.nmt != co.OPERATIONAL:
                continue
            for pdo in d.pdos[0]:
                if d.valid(pdo) and d.cob_id(pdo) & 0x7FF == can_id:
                    self.stats["rpdos"] += 1
                    d.receive_pdo(pdo, data)
                    return
        self.stats["foreign"] += 1

    def _nmt(self, data: bytes, wall: float) -> None:
        if len(data) != 2:
            self.stats["malformed"] += 1
            return
        self.stats["nmt"] += 1
        command, node_id = data
        targets = self.drives if node_id == 0 else [d for d in self.drives
                                                    if d.node_id == node_id]
        resets = [d for d in targets if d.nmt_command(command, wall) == "reset"]
        if resets:
            if all(d.state not in POWER_ON for d in self.drives):
                self.stats["restarts"] += 1
                self._restart()
            for d in resets:
                d.boot(wall)
            self._update_drives()

    def _sync(self) -> None:
        self.stats["syncs"] += 1
        for d in self.drives:
            d.sync_received()
        if self.lockstep:
            self._step_period()
        for d in self.drives:
            d.sync_transmit()

    def _sdo(self, drive: Cia402Drive, data: bytes) -> None:
        if drive.nmt not in (co.PRE_OPERATIONAL, co.OPERATIONAL):
            return  # stopped: no SDO
        if len(data) != 8:
            self.stats["malformed"] += 1
            return
        self.stats["sdo"] += 1
        reply = SdoServer.request(drive, data)
        if reply is None:
            return
        if reply[0] == 0x80:
            self.stats["aborts"] += 1
        self._send(co.SDO_TX + drive.node_id, reply)

    # ------------------------------------------------------------------ time

    def _control(self, h: float) -> None:
        for j, d in enumerate(self.drives):
            self.voltages[j] = d.control(h)

    def _stepped(self, h: float) -> None:
        self._update_drives(h)

    def service(self) -> None:
        wall = self.wall_clock()
        for d in self.drives:
            d.service(wall)


# ---------------------------------------------------------------------------- SDO


@dataclass
class _Transfer:
    """A segmented SDO transfer under way."""

    upload: bool
    index: int
    subindex: int
    buffer: bytearray
    toggle: int = 0


MAX_SEGMENTED = 1024  # bytes of a segmented download: far beyond any object of the drive


class SdoServer:
    """The drive's SDO server (CiA 301): expedited and segmented upload and download, one
    transfer at a time per drive; anything else is answered with its abort code."""

    @staticmethod
    def request(drive: Cia402Drive, data: bytes) -> bytes | None:
        """The answer to one request (8 bytes), or None (a client's abort has none)."""
        command = data[0]
        ccs = command >> 5
        index = int.from_bytes(data[1:3], "little")
        subindex = data[3]
        transfer, drive.transfer = drive.transfer, None
        try:
            if ccs == 1:  # initiate download
                if command & 0x02:  # expedited
                    size = 4 - ((command >> 2) & 0x3) if command & 0x01 else 4
                    drive.download(index, subindex, data[4:4 + size],
                                   size_known=bool(command & 0x01))
                else:
                    if command & 0x01 and int.from_bytes(data[4:8], "little") > MAX_SEGMENTED:
                        raise Abort(0x05040005)  # out of memory
                    if drive.entry(index, subindex).access_type in ("ro", "const"):
                        raise Abort(0x06010002)
                    drive.transfer = _Transfer(False, index, subindex, bytearray())
                return bytes((0x60, *data[1:4], 0, 0, 0, 0))
            if ccs == 0:  # download segment
                if transfer is None or transfer.upload:
                    raise Abort(0x05040001)
                index, subindex = transfer.index, transfer.subindex
                toggle = (command >> 4) & 1
                if toggle != transfer.toggle:
                    raise Abort(0x05030000)
                transfer.buffer.extend(data[1:8 - ((command >> 1) & 0x7)])
                if len(transfer.buffer) > MAX_SEGMENTED:
                    raise Abort(0x05040005)
                if command & 0x01:  # the last segment
                    drive.download(index, subindex, bytes(transfer.buffer))
                else:
                    transfer.toggle ^= 1
                    drive.transfer = transfer
                return bytes((0x20 | toggle << 4, 0, 0, 0, 0, 0, 0, 0))
            if ccs == 2:  # initiate upload
                value = drive.upload(index, subindex)
                if len(value) <= 4:
                    return bytes((0x43 | (4 - len(value)) << 2, *data[1:4],
                                  *value.ljust(4, b"\x00")))
                drive.transfer = _Transfer(True, index, subindex, bytearray(value))
                return bytes((0x41, *data[1:4], *len(value).to_bytes(4, "little")))
            if ccs == 3:  # upload segment
                if transfer is None or not transfer.upload:
                    raise Abort(0x05040001)
                index, subindex = transfer.index, transfer.subindex
                toggle = (command >> 4) & 1
                if toggle != transfer.toggle:
                    raise Abort(0x05030000)
                chunk, rest = bytes(transfer.buffer[:7]), transfer.buffer[7:]
                if rest:
                    drive.transfer = _Transfer(True, index, subindex, rest, toggle ^ 1)
                return bytes((toggle << 4 | (7 - len(chunk)) << 1 | int(not rest),
                              *chunk.ljust(7, b"\x00")))
            if ccs == 4:  # the client aborts its transfer: no answer
                return None
            raise Abort(0x05040001)  # block transfers, reserved specifiers
        except Abort as exc:
            return bytes((0x80, *index.to_bytes(2, "little"), subindex,
                          *exc.code.to_bytes(4, "little")))
