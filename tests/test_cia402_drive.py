"""The emulated CiA 402 drive (emulator/cia402_drive.py) on python-can's virtual bus, talked to by
``canopen``'s own client (SDO, NMT, its PdoMap procedure) and by raw frames: the stock drive, the
SDO abort codes, the state machine's transitions, SYNC-triggered PDOs, the modes, each fault with
its EMCY and error code, the heartbeats, and frames it must ignore. Short timeouts throughout."""

from __future__ import annotations

import time

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError
from cia402_rig import EDS, NODE, PERIOD, Rig, cycle, emcys, map_cycle

from emulator.cia402_drive import DriveParams
from rtloop.wire import cia402 as co
from rtloop.wire.cia402_eds import DEVICE_TYPE, eds_text


@pytest.fixture
def rig():
    rigs: list[Rig] = []

    def make(**kw) -> Rig:
        rigs.append(Rig(**kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def test_the_shipped_eds_is_the_generators():
    assert EDS.read_text(encoding="ascii") == eds_text()
    od = canopen.import_od(str(EDS), NODE)
    assert od[0x1000].default == DEVICE_TYPE == 0x00020192
    assert od[0x1400][1].default == 0x80000200 + NODE  # RPDO1: invalid, predefined COB-ID
    assert od[0x1A00][0].default == 0  # nothing mapped


def test_a_stock_drive_out_of_the_box(rig):
    r = rig()
    assert r.read(co.DEVICE_TYPE) == 0x00020192
    assert r.node.sdo[co.DEVICE_NAME].raw == "rtloop emulated CiA 402 drive"  # segmented
    assert r.state() == co.SWITCH_ON_DISABLED
    assert r.read(co.MODES_OF_OPERATION) == 0 and r.read(co.MODES_DISPLAY) == 0
    assert r.read(co.PRODUCER_HEARTBEAT) == 0
    for n in range(4):
        for comm, mapping in ((0x1400, 0x1600), (0x1800, 0x1A00)):
            assert r.read(comm + n, 1) & co.PDO_INVALID
            assert r.read(mapping + n, 0) == 0
    assert r.read(co.SUPPORTED_MODES) == 0x380  # CSP, CSV, CST
    assert (r.read(co.ENCODER_RESOLUTION, 1), r.read(co.GEAR_RATIO, 1),
            r.read(co.RATED_TORQUE)) == (4096, 120, 200)
    # A reset node: its boot-up message, then pre-operational and still unmapped.
    r.frames()
    r.network.send_message(co.NMT, bytes((co.NMT_RESET_NODE, NODE)))
    boot = [m for m in r.frames(0.5) if m.arbitration_id == co.HEARTBEAT + NODE]
    assert boot and bytes(boot[0].data) == b"\x00"


@pytest.mark.parametrize("request_, code", [
    (bytes((0x40, 0x34, 0x12, 0, 0, 0, 0, 0)), 0x06020000),  # upload 0x1234: no object
    (bytes((0x40, 0x41, 0x60, 1, 0, 0, 0, 0)), 0x06090011),  # 0x6041:01: no sub-index
    (bytes((0x2B, 0x41, 0x60, 0, 1, 0, 0, 0)), 0x06010002),  # write the statusword
    (bytes((0x23, 0x40, 0x60, 0, 1, 0, 0, 0)), 0x06070012),  # 4 bytes to a 16-bit object
    (bytes((0x2F, 0x40, 0x60, 0, 1, 0, 0, 0)), 0x06070013),  # 1 byte to it
    (bytes((0x2B, 0x5A, 0x60, 0, 7, 0, 0, 0)), 0x06090031),  # quick stop option 7 > 6
    (bytes((0x2B, 0x5A, 0x60, 0, 0xFF, 0xFF, 0, 0)), 0x06090032),  # -1 < 0
    (bytes((0x2F, 0x60, 0x60, 0, 3, 0, 0, 0)), 0x06090030),  # mode 3: not supported
    (bytes((0x2F, 0x03, 0x10, 0, 1, 0, 0, 0)), 0x06090031),  # error history: only 0 clears
    (bytes((0x60, 0, 0, 0, 0, 0, 0, 0)), 0x05040001),  # an upload segment, no transfer
    (bytes((0xA0, 0x00, 0x10, 0, 0, 0, 0, 0)), 0x05040001),  # block upload: not supported
    (bytes((0xE0, 0x00, 0x10, 0, 0, 0, 0, 0)), 0x05040001),  # a reserved specifier
])
def test_sdo_refusals_are_the_standard_abort_codes(rig, request_, code):
    r = rig()
    answer = r.raw_sdo(request_)
    assert answer is not None and answer[0] == 0x80
    assert answer[1:4] == request_[1:4]  # the object it refuses
    assert int.from_bytes(answer[4:8], "little") == code


def test_canopen_raises_the_abort_of_a_missing_object(rig):
    r = rig()
    with pytest.raises(SdoAbortedError) as info:
        r.node.sdo.upload(0x2345, 0)
    assert info.value.code == 0x06020000
    with pytest.raises(co.Cia402Error, match="Object does not exist"):
        r.read(0x2345)
    assert r.raw_sdo(bytes((0x80, 0, 0x10, 0, 0, 0, 0, 0))) is None  # a client's abort: silence


def test_pdo_mapping_follows_cia_301s_procedure(rig):
    r = rig()
    entry = co.mapping_entry(co.TARGET_VELOCITY, 0, 32)
    r.write(0x1600, 1, entry, 32)  # the stock PDO is invalid and its count 0: taken
    r.write(0x1600, 0, 1, 8)
    r.write(0x1400, 1, 0x200 + NODE, 32)
    with pytest.raises(co.Cia402Error, match="Unsupported access"):
        r.write(0x1600, 0, 0, 8)  # a valid PDO's mapping does not change
    r.write(0x1400, 1, co.PDO_INVALID | (0x200 + NODE), 32)
    with pytest.raises(co.Cia402Error, match="Unsupported access"):
        r.write(0x1600, 2, entry, 32)  # entries change only while the count is 0
    r.write(0x1600, 0, 0, 8)
    with pytest.raises(co.Cia402Error, match="cannot be mapped"):
        r.write(0x1600, 1, co.mapping_entry(co.STATUSWORD, 0, 16), 32)  # read-only in an RPDO
    with pytest.raises(co.Cia402Error, match="cannot be mapped"):
        r.write(0x1A00, 1, co.mapping_entry(co.PRODUCER_HEARTBEAT, 0, 16), 32)  # not mappable
    with pytest.raises(co.Cia402Error, match="cannot be mapped"):
        r.write(0x1A00, 1, co.mapping_entry(co.POSITION_ACTUAL, 0, 16), 32)  # wrong length
    with pytest.raises(co.Cia402Error, match="Object does not exist"):
        r.write(0x1A00, 1, co.mapping_entry(0x2345, 0, 16), 32)
    for sub in (1, 2, 3):
        r.write(0x1A00, sub, co.mapping_entry(co.POSITION_ACTUAL, 0, 32), 32)
    with pytest.raises(co.Cia402Error, match="PDO length exceeded"):
        r.write(0x1A00, 0, 3, 8)  # 96 bits
    with pytest.raises(co.Cia402Error, match="Value range"):
        r.write(0x1800, 2, 252, 8)  # RTR-only TPDOs: not supported
    with pytest.raises(co.Cia402Error, match="Value range"):
        r.write(0x1800, 1, 0x20000000 | 0x181, 32)  # a 29-bit COB-ID


def test_sync_triggers_the_tpdos_and_applies_the_synchronous_rpdo(rig):
    r = rig()
    map_cycle(r.node)
    r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r.enable(co.CYCLIC_SYNCHRONOUS_VELOCITY)
    r.frames()
    r.sync()
    frames = r.frames(0.2)
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x180 + NODE) == 1 and ids.count(0x280 + NODE) == 1
    sw, position = co.STATUS_PDO.layout.unpack(bytes(frames[ids.index(0x180 + NODE)].data))
    assert co.state_of(sw) == co.OPERATION_ENABLED and sw & co.SW_FOLLOWS_COMMAND
    # An RPDO takes effect at the next SYNC, not when it arrives.
    r.network.send_message(0x200 + NODE, co.command_pdo(9).layout.pack(co.ENABLE_OPERATION,
                                                                       12345))
    deadline = time.monotonic() + 1.0
    while r.emu.stats["rpdos"] == 0 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert r.read(co.TARGET_VELOCITY, signed=True) == 0
    r.sync()
    assert r.read(co.TARGET_VELOCITY, signed=True) == 12345
    # Pre-operational: no PDO either way.
    r.network.send_message(co.NMT, bytes((co.NMT_PRE_OPERATIONAL, NODE)))
    r.frames()
    r.sync()
    assert not [m for m in r.frames(0.1) if m.arbitration_id in (0x180 + NODE, 0x280 + NODE)]


def test_an_asynchronous_rpdo_takes_effect_when_it_arrives(rig):
    r = rig()
    map_cycle(r.node, transmission=co.ASYNCHRONOUS)
    r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r.network.send_message(0x200 + NODE, co.command_pdo(9).layout.pack(co.SHUTDOWN, 77))
    deadline = time.monotonic() + 1.0
    while r.read(co.TARGET_VELOCITY) != 77 and time.monotonic() < deadline:
        time.sleep(0.002)
    assert r.read(co.TARGET_VELOCITY) == 77 and r.state() == co.READY_TO_SWITCH_ON


# (from, controlword, to, the transition's number in CiA 402-2)
TRANSITIONS = [
    (co.SWITCH_ON_DISABLED, co.SHUTDOWN, co.READY_TO_SWITCH_ON, 2),
    (co.READY_TO_SWITCH_ON, co.SWITCH_ON, co.SWITCHED_ON, 3),
    (co.SWITCHED_ON, co.ENABLE_OPERATION, co.OPERATION_ENABLED, 4),
    (co.OPERATION_ENABLED, co.DISABLE_OPERATION, co.SWITCHED_ON, 5),
    (co.SWITCHED_ON, co.SHUTDOWN, co.READY_TO_SWITCH_ON, 6),
    (co.READY_TO_SWITCH_ON, co.DISABLE_VOLTAGE, co.SWITCH_ON_DISABLED, 7),
    (co.READY_TO_SWITCH_ON, co.QUICK_STOP, co.SWITCH_ON_DISABLED, 7),
    (co.OPERATION_ENABLED, co.SHUTDOWN, co.READY_TO_SWITCH_ON, 8),
    (co.OPERATION_ENABLED, co.DISABLE_VOLTAGE, co.SWITCH_ON_DISABLED, 9),
    (co.SWITCHED_ON, co.DISABLE_VOLTAGE, co.SWITCH_ON_DISABLED, 10),
    (co.SWITCHED_ON, co.QUICK_STOP, co.SWITCH_ON_DISABLED, 10),
    (co.OPERATION_ENABLED, co.QUICK_STOP, co.QUICK_STOP_ACTIVE, 11),
    (co.QUICK_STOP_ACTIVE, co.DISABLE_VOLTAGE, co.SWITCH_ON_DISABLED, 12),
    (co.READY_TO_SWITCH_ON, co.ENABLE_OPERATION, co.OPERATION_ENABLED, 34),  # 3 + 4
    (co.SWITCH_ON_DISABLED, co.SWITCH_ON, co.SWITCH_ON_DISABLED, 0),  # no such transition
    (co.SWITCH_ON_DISABLED, co.ENABLE_OPERATION, co.SWITCH_ON_DISABLED, 0),
]
PATH = {co.SWITCH_ON_DISABLED: [], co.READY_TO_SWITCH_ON: [co.SHUTDOWN],
        co.SWITCHED_ON: [co.SHUTDOWN, co.SWITCH_ON],
        co.OPERATION_ENABLED: [co.SHUTDOWN, co.SWITCH_ON, co.ENABLE_OPERATION],
        co.QUICK_STOP_ACTIVE: [co.SHUTDOWN, co.SWITCH_ON, co.ENABLE_OPERATION, co.QUICK_STOP]}


@pytest.mark.parametrize("start, controlword, end, number", TRANSITIONS)
def test_each_transition_of_the_state_machine(rig, start, controlword, end, number):
    r = rig(params=DriveParams())
    r.write(co.QUICK_STOP_OPTION, 0, 6, 16, signed=True)  # hold in Quick Stop Active
    for cw in PATH[start]:
        r.controlword(cw)
    assert r.state() == start
    assert r.controlword(controlword) == end
    # The statusword's other bits: voltage enabled, remote; quick stop (bit 5) 0 only in QSA.
    sw = r.read(co.STATUSWORD)
    assert sw & co.SW_VOLTAGE_ENABLED and sw & co.SW_REMOTE
    if end in (co.READY_TO_SWITCH_ON, co.SWITCHED_ON, co.OPERATION_ENABLED):
        assert sw & co.SW_QUICK_STOP
    if end == co.QUICK_STOP_ACTIVE:
        assert not sw & co.SW_QUICK_STOP


def test_quick_stop_active_returns_to_operation_only_when_its_option_holds(rig):
    r = rig()
    for cw in PATH[co.QUICK_STOP_ACTIVE]:
        r.controlword(cw)
    assert r.state() == co.QUICK_STOP_ACTIVE  # option 2 (the default): it ramps, then SOD
    assert r.controlword(co.ENABLE_OPERATION) == co.QUICK_STOP_ACTIVE  # no transition 16
    r.sync(2)  # the motor is at rest: the ramp ends at once, in Switch On Disabled
    assert r.state() == co.SWITCH_ON_DISABLED
    r2 = rig()
    r2.write(co.QUICK_STOP_OPTION, 0, 6, 16, signed=True)
    for cw in PATH[co.QUICK_STOP_ACTIVE]:
        r2.controlword(cw)
    r2.sync(2)
    assert r2.state() == co.QUICK_STOP_ACTIVE and r2.read(co.STATUSWORD) & co.SW_TARGET_REACHED
    assert r2.controlword(co.ENABLE_OPERATION) == co.OPERATION_ENABLED  # transition 16


def test_cyclic_synchronous_velocity_moves_the_joint_at_the_target(rig):
    r = rig()
    map_cycle(r.node)
    r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r.enable(co.CYCLIC_SYNCHRONOUS_VELOCITY)
    units = co.read_units(r.node)
    cycle(r, 200, co.ENABLE_OPERATION, units.velocity_value(0.5))  # 1 s at 0.5 rad/s
    assert units.velocity(r.read(co.VELOCITY_ACTUAL, signed=True)) == pytest.approx(0.5,
                                                                                    abs=2e-3)
    assert units.position(r.read(co.POSITION_ACTUAL, signed=True)) == pytest.approx(0.49,
                                                                                    abs=0.02)
    assert r.emu.time == pytest.approx(200 * PERIOD)  # lockstep: a period a SYNC


def test_a_quick_stop_brakes_on_the_ramp_then_ends_disabled(rig):
    r = rig()
    map_cycle(r.node)
    r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r.enable(co.CYCLIC_SYNCHRONOUS_VELOCITY)
    units = co.read_units(r.node)
    cycle(r, 100, co.ENABLE_OPERATION, units.velocity_value(0.5))
    cycle(r, 1, co.QUICK_STOP, units.velocity_value(0.5))
    assert r.state() == co.QUICK_STOP_ACTIVE
    states, speeds = [], []
    for _ in range(100):
        cycle(r, 1, co.QUICK_STOP, units.velocity_value(0.5))
        states.append(r.state())
        speeds.append(units.velocity(r.read(co.VELOCITY_ACTUAL, signed=True)))
        if states[-1] == co.SWITCH_ON_DISABLED:
            break
    assert states[-1] == co.SWITCH_ON_DISABLED
    assert abs(speeds[-1]) < 0.01 and speeds[0] < 0.45  # it slowed on its own ramp


def test_cyclic_synchronous_torque_and_position(rig):
    r = rig(plant="arm")
    map_cycle(r.node, mode=co.CYCLIC_SYNCHRONOUS_TORQUE)
    r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r.enable(co.CYCLIC_SYNCHRONOUS_TORQUE)
    units = co.read_units(r.node)
    cycle(r, 100, co.ENABLE_OPERATION, units.per_mille(1.0), co.CYCLIC_SYNCHRONOUS_TORQUE)
    assert r.read(co.TORQUE_ACTUAL, signed=True) == units.per_mille(1.0)
    assert r.read(co.VELOCITY_ACTUAL, signed=True) > 0  # 1 N m lifts the 0.25 N m payload
    r2 = rig(plant="arm")
    r2.write(co.FOLLOWING_ERROR_WINDOW, 0, 0xFFFFFFFF, 32)  # the step below would trip it
    map_cycle(r2.node, mode=co.CYCLIC_SYNCHRONOUS_POSITION)
    r2.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r2.enable(co.CYCLIC_SYNCHRONOUS_POSITION)
    target = units.increments(0.5)
    cycle(r2, 400, co.ENABLE_OPERATION, target, co.CYCLIC_SYNCHRONOUS_POSITION)
    assert units.position(r2.read(co.POSITION_ACTUAL, signed=True)) == pytest.approx(0.5,
                                                                                     abs=0.01)


def test_a_following_error_faults_with_its_emcy_code_and_history(rig):
    r = rig()
    map_cycle(r.node, mode=co.CYCLIC_SYNCHRONOUS_POSITION)
    r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r.write(co.FOLLOWING_ERROR_WINDOW, 0, 1000, 32)
    r.write(co.FOLLOWING_ERROR_TIMEOUT, 0, 10, 16)
    r.enable(co.CYCLIC_SYNCHRONOUS_POSITION)
    r.frames()
    cycle(r, 3, co.ENABLE_OPERATION, 50_000, co.CYCLIC_SYNCHRONOUS_POSITION)  # a jump
    cycle(r, 20, co.ENABLE_OPERATION, 50_000, co.CYCLIC_SYNCHRONOUS_POSITION)
    assert r.state() == co.FAULT
    (emcy,) = emcys(r.frames(0.1))
    assert emcy.code == co.FOLLOWING_ERROR == 0x8611 and emcy.text == "following error"
    assert emcy.register & co.ER_GENERIC and emcy.register & co.ER_PROFILE
    assert r.read(co.ERROR_CODE) == 0x8611 and r.read(co.ERROR_REGISTER) == emcy.register
    assert r.read(co.ERROR_HISTORY, 0) == 1 and r.read(co.ERROR_HISTORY, 1) == 0x8611
    # A fault reset (the rising edge of bit 7): Switch On Disabled, EMCY 0x0000, 0x603F cleared.
    assert r.controlword(co.DISABLE_VOLTAGE) == co.FAULT
    assert r.controlword(co.FAULT_RESET) == co.SWITCH_ON_DISABLED
    assert emcys(r.frames(0.1))[-1].code == 0x0000
    assert r.read(co.ERROR_CODE) == 0 and r.read(co.ERROR_REGISTER) == 0
    r.write(co.ERROR_HISTORY, 0, 0, 8)  # writing 0 clears the history
    assert r.read(co.ERROR_HISTORY, 0) == 0 and r.read(co.ERROR_HISTORY, 1) == 0


def test_continuous_over_current_trips_on_i2t(rig):
    r = rig(params=DriveParams(i2t_time=0.05), plant="arm")
    map_cycle(r.node, mode=co.CYCLIC_SYNCHRONOUS_TORQUE)
    r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r.enable(co.CYCLIC_SYNCHRONOUS_TORQUE)
    r.frames()
    cycle(r, 4, co.ENABLE_OPERATION, 400, co.CYCLIC_SYNCHRONOUS_TORQUE)  # 0.4 x rated: fine
    assert r.state() == co.OPERATION_ENABLED
    cycle(r, 30, co.ENABLE_OPERATION, 2000, co.CYCLIC_SYNCHRONOUS_TORQUE)  # 2 x rated current
    assert r.state() == co.FAULT and r.read(co.ERROR_CODE) == 0x2310
    (emcy,) = emcys(r.frames(0.1))
    assert emcy.code == co.OVER_CURRENT and emcy.register & co.ER_CURRENT
    assert emcy.text == "continuous over-current"


def test_under_voltage_faults_a_running_drive_and_holds_a_stock_one_disabled(rig):
    r = rig()
    r.enable(co.CYCLIC_SYNCHRONOUS_VELOCITY)
    r.frames()
    r.drive.supply = 8.0  # the bench supply sags below the 10 V limit
    r.sync()
    assert r.state() == co.FAULT and r.read(co.ERROR_CODE) == 0x3220
    (emcy,) = emcys(r.frames(0.1))
    assert emcy.code == co.UNDER_VOLTAGE and emcy.register & co.ER_VOLTAGE
    assert r.controlword(co.DISABLE_VOLTAGE) == co.FAULT
    assert r.controlword(co.FAULT_RESET) == co.SWITCH_ON_DISABLED
    # Still no supply: Shutdown is refused, the drive stays in Switch On Disabled.
    assert not r.read(co.STATUSWORD) & co.SW_VOLTAGE_ENABLED
    assert r.controlword(co.SHUTDOWN) == co.SWITCH_ON_DISABLED
    assert r.read(co.DC_LINK_VOLTAGE) == 8000  # mV


def test_the_heartbeat_producer_and_the_watch_on_the_masters(rig):
    r = rig()
    r.write(co.PRODUCER_HEARTBEAT, 0, 20, 16)
    r.frames()
    time.sleep(0.2)
    beats = [m for m in r.frames() if m.arbitration_id == co.HEARTBEAT + NODE]
    assert 5 <= len(beats) <= 12 and all(bytes(m.data) == b"\x7f" for m in beats)  # pre-op
    # The drive watches node 0x7F's heartbeat (50 ms) once it has seen one; losing it faults
    # a running drive (0x6007 = 1) with EMCY 0x8130.
    r.enable(co.CYCLIC_SYNCHRONOUS_VELOCITY)
    r.write(co.CONSUMER_HEARTBEAT, 1, (0x7F << 16) | 50, 32)
    time.sleep(0.1)
    assert r.state() == co.OPERATION_ENABLED  # none seen yet: no watch
    r.network.send_message(co.HEARTBEAT + 0x7F, b"\x05")
    for _ in range(5):
        time.sleep(0.02)
        r.network.send_message(co.HEARTBEAT + 0x7F, b"\x05")
    assert r.state() == co.OPERATION_ENABLED
    r.frames()
    time.sleep(0.2)  # the master goes silent
    assert r.state() == co.FAULT and r.read(co.ERROR_CODE) == 0x8130
    assert [e.code for e in emcys(r.frames())] == [0x8130]


def test_stopped_answers_no_sdo_and_reset_restarts_the_rig_at_rest(rig):
    r = rig()
    map_cycle(r.node)
    r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
    r.enable(co.CYCLIC_SYNCHRONOUS_VELOCITY)
    units = co.read_units(r.node)
    cycle(r, 50, co.ENABLE_OPERATION, units.velocity_value(0.5))
    assert r.read(co.POSITION_ACTUAL, signed=True) > 1000
    r.network.send_message(co.NMT, bytes((co.NMT_STOP, NODE)))
    assert r.raw_sdo(bytes((0x40, 0x00, 0x10, 0, 0, 0, 0, 0))) is None
    # A reset with the power stage on reboots the drive (its power stage off) but not the rig;
    # one with every power stage off restarts the rig from rest.
    r.network.send_message(co.NMT, bytes((co.NMT_RESET_NODE, NODE)))
    time.sleep(0.1)
    assert r.emu.stats["restarts"] == 0 and r.state() == co.SWITCH_ON_DISABLED
    assert r.read(co.PRODUCER_HEARTBEAT) == 0 and r.read(0x1400, 1) & co.PDO_INVALID
    r.network.send_message(co.NMT, bytes((co.NMT_RESET_NODE, 0)))
    time.sleep(0.1)
    assert r.emu.stats["restarts"] == 1 and r.read(co.POSITION_ACTUAL, signed=True) == 0


def test_frames_not_for_it_are_ignored_and_counted(rig):
    r = rig()
    junk = [can.Message(arbitration_id=0x600 + NODE, data=b"\x40\x00", is_extended_id=False),
            can.Message(arbitration_id=0x600 + NODE, data=bytes(8), is_extended_id=True),
            can.Message(arbitration_id=0x000, data=b"\x01", is_extended_id=False),
            can.Message(arbitration_id=0x200 + NODE, data=bytes(8), is_extended_id=False),
            can.Message(arbitration_id=0x123, data=bytes(3), is_extended_id=False),
            can.Message(arbitration_id=0x600 + NODE, is_remote_frame=True, dlc=8,
                        is_extended_id=False)]
    for m in junk:
        r.network.bus.send(m)
    time.sleep(0.1)
    s = r.emu.stats
    assert s["malformed"] == 2 and s["foreign"] == 4 and s["sdo"] == 0
    assert r.state() == co.SWITCH_ON_DISABLED  # and it still answers


def test_lockstep_is_deterministic():
    def run() -> list[int]:
        r = Rig()
        try:
            map_cycle(r.node)
            r.network.send_message(co.NMT, bytes((co.NMT_START, NODE)))
            r.enable(co.CYCLIC_SYNCHRONOUS_VELOCITY)
            out = []
            for k in range(60):
                cycle(r, 1, co.ENABLE_OPERATION, 20_000 if k < 30 else -5_000)
                out.append(r.read(co.POSITION_ACTUAL, signed=True))
            return out
        finally:
            r.close()

    first = run()
    assert first == run() and len(set(first)) > 30
