"""rtloop's CiA 402 master (rtloop/wire/cia402.py): its vocabulary against an independent one
(canopen's State402 tables), EMCY, units; the open, the cycle and the safe stop against the
emulated drive on the virtual bus, each way a drive ends a run (an EMCY, the fault bit, a lost
heartbeat, a drive that reset, the master's own heartbeat lost); and the frames on the bus
decoding with cantools and the DBC rtloop writes (rtloop/wire/cia402.dbc)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import cantools
import pytest
from canopen.profiles.p402 import State402
from cia402_rig import EDS, NODE, Rig, emcys

from emulator.cia402_drive import DriveParams
from rtloop.wire import cia402 as co
from rtloop.wire.cia402_dbc import dbc_text

DBC = Path(__file__).resolve().parents[1] / "rtloop" / "wire" / "cia402.dbc"


@pytest.fixture
def rig():
    rigs: list[Rig] = []

    def make(**kw) -> Rig:
        rigs.append(Rig(**kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


# ---------------------------------------------------------------------------- the vocabulary


def test_the_states_are_canopens_state402_masks():
    assert co.STATES == State402.SW_MASK
    for state, (mask, value) in State402.SW_MASK.items():
        assert co.state_of(value) == state
        assert co.state_of(value | (~mask & 0xFFFF & ~0x4F & ~0x20)) == state  # other bits
    assert co.state_of(0x0001) == "UNKNOWN"


def test_each_controlword_of_canopens_transition_table_decodes_to_its_command():
    commands = {State402.CW_SHUTDOWN: co.SHUTDOWN, State402.CW_SWITCH_ON: co.SWITCH_ON,
                State402.CW_OPERATION_ENABLED: co.ENABLE_OPERATION,
                State402.CW_DISABLE_VOLTAGE: co.DISABLE_VOLTAGE,
                State402.CW_QUICK_STOP: co.QUICK_STOP}
    for cw, command in commands.items():
        assert co.command_of(cw) == command
    # CiA 402-2's table: disable voltage is bit 1 low whatever else; quick stop bit 2 low.
    assert co.command_of(0x0D) == co.DISABLE_VOLTAGE
    assert co.command_of(0x0B) == co.QUICK_STOP
    assert co.command_of(0x0E) == co.SHUTDOWN
    assert co.command_of(0x8F) == co.ENABLE_OPERATION  # bit 7 is the caller's edge


def test_emcy_frames_and_error_texts():
    frame = co.encode_emcy(0x8611, 0x21, b"\x01\x02")
    assert frame == bytes.fromhex("1186210102000000")
    emcy = co.decode_emcy(frame)
    assert (emcy.code, emcy.register, emcy.data, emcy.text) == (
        0x8611, 0x21, b"\x01\x02\x00\x00\x00", "following error")
    assert co.error_text(0x2310) == "continuous over-current"
    assert co.error_text(0x3220) == "DC link under-voltage"
    assert co.error_text(0x2399) == "current error (0x2399)"  # its class's
    assert co.error_text(0xE123) == "device-specific error 0xE123"
    assert co.abort_text(0x06020000) == "Object does not exist"
    with pytest.raises(co.FrameError):
        co.decode_emcy(bytes(7))


def test_units_convert_both_ways():
    u = co.Units(4096, 120, 0.2)
    assert u.increments_per_rad == pytest.approx(4096 * 120 / (2 * math.pi))
    assert u.increments(1.0) == 78228 and u.position(78228) == pytest.approx(1.0, abs=2e-5)
    assert u.velocity(u.velocity_value(0.5)) == pytest.approx(0.5, abs=2e-5)
    assert u.per_mille(24.0) == 1000  # 24 N m at the joint: the rated 0.2 N m x 120
    assert u.torque(500) == pytest.approx(12.0)
    rpm = co.Units(4096, 120, 0.2, velocity_rpm=True)
    assert rpm.velocity_value(2 * math.pi / 120) == 60  # a joint turn in 2 min: 60 motor rpm
    assert co.interpolation_period(0.005) == (5, -3)
    assert co.interpolation_period(0.0005) == (5, -4)
    assert co.interpolation_period(0.25) == (25, -2)
    with pytest.raises(ValueError):
        co.interpolation_period(0.0001234567)


def test_the_cyclic_mapping_fits_a_frame():
    for mode in co.MODES:
        for pdo in co.cyclic_mapping(mode):
            assert pdo.layout.size <= 8
            assert pdo.layout.size == sum(bits for _, _, bits, _ in pdo.objects) // 8
    assert co.mapping_entry(0x6064, 0, 32) == 0x60640020
    assert co.split_mapping_entry(0x60640020) == (0x6064, 0, 32)
    assert co.command_pdo(9).cob_id(5) == 0x205 and co.MOTION_PDO.cob_id(5) == 0x285


# ---------------------------------------------------------------------------- the master


def open_rig(r: Rig, **config) -> co.OpenDrive:
    return co.open_drive(r.network, r.node, co.DriveConfig(**config))


def test_open_maps_configures_and_enables(rig):
    r = rig()
    drive = open_rig(r, mode=co.CYCLIC_SYNCHRONOUS_POSITION, cycle=0.005, heartbeat_ms=50,
                     following_error_window=5000, following_error_timeout_ms=20, max_torque=1500)
    assert r.state() == co.OPERATION_ENABLED and r.drive.nmt == co.OPERATIONAL
    assert (r.read(co.MODES_DISPLAY), r.read(co.PRODUCER_HEARTBEAT), r.read(co.MAX_TORQUE),
            r.read(co.FOLLOWING_ERROR_WINDOW), r.read(co.FOLLOWING_ERROR_TIMEOUT)) == (
        8, 50, 1500, 5000, 20)
    assert (r.read(co.INTERPOLATION_PERIOD, 1), r.read(co.INTERPOLATION_PERIOD, 2, True)) == (5,
                                                                                            -3)
    assert r.read(0x1600, 0) == 2 and r.read(0x1600, 2) == co.mapping_entry(0x607A, 0, 32)
    assert r.read(0x1A01, 1) == co.mapping_entry(co.VELOCITY_ACTUAL, 0, 32)
    assert r.read(0x1401, 1) & co.PDO_INVALID  # the PDOs the cycle does not use: invalid
    assert drive.units == co.Units(4096, 120, 0.2) and drive.position == 0


def test_open_resets_a_faulted_drive_and_refuses_a_mode_it_lacks(rig):
    r = rig()
    r.drive.raise_fault(co.FOLLOWING_ERROR, co.ER_PROFILE)  # a fault from before the run
    assert r.state() == co.FAULT
    co.open_drive(r.network, r.node, co.DriveConfig(timeout=1.0), reset=False)
    assert r.state() == co.OPERATION_ENABLED and r.read(co.ERROR_CODE) == 0
    r2 = rig()
    r2.drive.values[(co.SUPPORTED_MODES, 0)] = 0x200  # a drive of CST alone
    with pytest.raises(co.Cia402Error, match=r"node 5: does not support mode 9 \(CYCLIC "
                                             r"SYNCHRONOUS VELOCITY; 0x6502 = 0x00000200\)"):
        co.open_drive(r2.network, r2.node, co.DriveConfig(), reset=False)


def test_open_without_the_drive_names_the_node(rig):
    r = rig()
    node = r.network.add_node(9, str(EDS))
    with pytest.raises(co.Cia402Error, match="node 9: no boot-up within 0.2 s"):
        co.open_drive(r.network, node, co.DriveConfig(), boot_timeout=0.2)


def run_cycles(exchange, drive, n, target=0, cw=co.ENABLE_OPERATION):
    out = None
    for _ in range(n):
        (out,) = exchange.cycle_once([(cw, target)], 1.0)
    return out


def test_an_emcy_ends_the_cycle_with_the_drives_code_and_text(rig):
    r = rig()
    drive = open_rig(r, mode=co.CYCLIC_SYNCHRONOUS_POSITION, following_error_window=500,
                     following_error_timeout_ms=5)
    exchange = co.CyclicExchange(r.network, [drive], heartbeat_timeout=0)
    run_cycles(exchange, drive, 5, target=0)
    with pytest.raises(co.DriveFault) as info:
        run_cycles(exchange, drive, 20, target=100_000)  # a jump the joint cannot follow
    assert info.value.code == 0x8611 and info.value.node_id == NODE
    assert "EMCY 0x8611 (following error)" in str(info.value)
    (stop,) = co.safe_stop(exchange, 100, 1.0)
    assert stop.confirmed and co.state_of(stop.statusword) == co.FAULT


def test_the_fault_bit_without_an_emcy_is_read_from_0x603f(rig):
    r = rig()
    drive = open_rig(r)
    exchange = co.CyclicExchange(r.network, [drive], heartbeat_timeout=0)
    run_cycles(exchange, drive, 3)
    r.drive.raise_fault(co.UNDER_VOLTAGE, co.ER_VOLTAGE, emcy=False, react=False)
    with pytest.raises(co.DriveFault, match=r"FAULT: fault 0x3220 \(DC link under-voltage\)"):
        run_cycles(exchange, drive, 2)


def test_a_lost_heartbeat_and_a_drive_that_reset(rig):
    r = rig()
    drive = open_rig(r, heartbeat_ms=20)
    exchange = co.CyclicExchange(r.network, [drive])  # 3 periods: 60 ms
    time.sleep(0.05)
    run_cycles(exchange, drive, 3)
    r.network.send_message(co.NMT, bytes((co.NMT_PRE_OPERATIONAL, NODE)))
    time.sleep(0.1)
    with pytest.raises(co.DriveFault, match="heartbeat reports NMT PRE-OPERATIONAL"):
        exchange.check()
    r2 = rig()
    drive2 = open_rig(r2, heartbeat_ms=20)
    now = [0.0]
    exchange2 = co.CyclicExchange(r2.network, [drive2], clock=lambda: now[0])
    time.sleep(0.05)
    exchange2.check()
    now[0] = 0.5  # half a second without one
    with pytest.raises(co.DriveFault, match="no heartbeat for 0.500 s"):
        exchange2.check()


def test_the_drive_faults_when_the_masters_heartbeat_stops(rig):
    r = rig()
    task = co.produce_heartbeat(r.network, 0x7F, 0.01)
    drive = open_rig(r, master_id=0x7F, master_timeout_ms=100)
    exchange = co.CyclicExchange(r.network, [drive], heartbeat_timeout=0)
    time.sleep(0.05)
    run_cycles(exchange, drive, 5)
    task.stop()  # the master dies
    r.frames()
    time.sleep(0.3)
    assert r.drive.state == co.FAULT and r.drive.fault == co.HEARTBEAT_ERROR
    assert [e.code for e in emcys(r.frames())] == [0x8130]
    with pytest.raises(co.DriveFault, match="life guard error or heartbeat error"):
        exchange.check()


def test_the_safe_stop_quick_stops_then_disables_and_says_so(rig):
    r = rig(params=DriveParams())
    drive = open_rig(r)
    exchange = co.CyclicExchange(r.network, [drive], heartbeat_timeout=0)
    run_cycles(exchange, drive, 100, target=drive.units.velocity_value(0.5))
    r.frames()
    (stop,) = co.safe_stop(exchange, 200, 1.0)
    assert stop.confirmed and co.state_of(stop.statusword) == co.SWITCH_ON_DISABLED
    controlwords = [int.from_bytes(m.data[:2], "little") for m in r.frames()
                    if m.arbitration_id == 0x200 + NODE]
    assert controlwords[0] == co.QUICK_STOP and controlwords[-1] == co.DISABLE_VOLTAGE
    # Held in Quick Stop Active (option 6): the stop disables once the motor stands still.
    r2 = rig()
    drive2 = open_rig(r2)
    r2.write(co.QUICK_STOP_OPTION, 0, 6, 16, signed=True)
    exchange2 = co.CyclicExchange(r2.network, [drive2], heartbeat_timeout=0)
    run_cycles(exchange2, drive2, 100, target=drive2.units.velocity_value(0.5))
    (stop2,) = co.safe_stop(exchange2, 200, 1.0,
                            stopped_velocity=drive2.units.velocity_value(0.01))
    assert stop2.confirmed and r2.state() == co.SWITCH_ON_DISABLED


# ---------------------------------------------------------------------------- the DBC


def test_the_shipped_dbc_is_the_generators():
    assert DBC.read_text(encoding="ascii") == dbc_text([1])
    for mode in co.MODES:
        db = cantools.database.load_string(dbc_text([1, 2, 127], mode), "dbc")
        assert len(db.messages) == 2 + 3 * 5
    with pytest.raises(ValueError):
        dbc_text([0])


def test_the_frames_on_the_bus_decode_with_cantools_and_the_dbc(rig):
    r = rig()
    db = cantools.database.load_string(dbc_text([NODE]), "dbc")
    drive = open_rig(r, heartbeat_ms=20)
    exchange = co.CyclicExchange(r.network, [drive], heartbeat_timeout=0)
    r.frames()
    target = drive.units.velocity_value(0.3)
    feedback = [exchange.cycle_once([(co.ENABLE_OPERATION, target)], 1.0)[0] for _ in range(40)]
    r.drive.raise_fault(co.OVER_CURRENT, co.ER_CURRENT)
    time.sleep(0.05)
    frames = r.frames()
    decoded: dict[str, list[dict]] = {}
    for m in frames:
        try:
            message = db.get_message_by_frame_id(m.arbitration_id)
        except KeyError:
            continue  # SDO frames: not described
        decoded.setdefault(message.name, []).append(db.decode_message(m.arbitration_id,
                                                                      bytes(m.data)))
    assert len(decoded["SYNC"]) == 40
    assert [d["target_velocity"] for d in decoded[f"RPDO1_{NODE}"]] == [target] * 40
    assert [d["controlword"] for d in decoded[f"RPDO1_{NODE}"]] == [co.ENABLE_OPERATION] * 40
    assert [d["position_actual"] for d in decoded[f"TPDO1_{NODE}"]] == [f.position
                                                                         for f in feedback]
    assert [d["statusword"] for d in decoded[f"TPDO1_{NODE}"]] == [f.statusword
                                                                    for f in feedback]
    assert [d["velocity_actual"] for d in decoded[f"TPDO2_{NODE}"]] == [f.velocity
                                                                         for f in feedback]
    assert decoded[f"EMCY_{NODE}"][-1]["error_code"] == "continuous over-current"
    assert decoded[f"HEARTBEAT_{NODE}"][-1]["nmt_state"] == "OPERATIONAL"
