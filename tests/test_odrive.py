"""ODrive CAN Simple: the frames of rtloop/wire/odrive.py against the firmware's layouts
(fw-v0.5.6 can_simple.cpp: ``node_id << 5 | cmd_id``, little-endian ``can_getSignal``), rtloop's
DBC (rtloop/wire/odrive.dbc) decoding the frames on the bus with cantools, with the firmware's
units where the v0.5.6 DBC has them wrong; and the emulated ODrive (emulator/odrive.py): stock,
calibration, closed loop in velocity / position / torque control, the watchdog, the errors by
name, frames it ignores; over the socketcand link as a process."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import cantools
import pytest

from emulator.odrive import AxisSetup, OdriveEmulator, OdriveParams
from emulator.plant import ArmParams, IdentifiedParams, make_plant
from rtloop.wire import odrive as od
from rtloop.wire.odrive_dbc import dbc_text

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "rtloop" / "wire" / "odrive.dbc"
H = 0.0005
PERIOD = 0.005
NODE = 3
_channels = itertools.count()

# The firmware's CANSimple enum, in order from MSG_CO_NMT_CTRL = 0 (can_simple.hpp).
FIRMWARE_ENUM = ["NMT", "Heartbeat", "Estop", "Get_Motor_Error", "Get_Encoder_Error",
                 "Get_Sensorless_Error", "Set_Axis_Node_ID", "Set_Axis_State",
                 "Set_Axis_Startup_Config", "Get_Encoder_Estimates", "Get_Encoder_Count",
                 "Set_Controller_Mode", "Set_Input_Pos", "Set_Input_Vel", "Set_Input_Torque",
                 "Set_Limits", "Start_Anticogging", "Set_Traj_Vel_Limit",
                 "Set_Traj_Accel_Limits", "Set_Traj_Inertia", "Get_Iq",
                 "Get_Sensorless_Estimates", "Reboot", "Get_Bus_Voltage_Current", "Clear_Errors",
                 "Set_Linear_Count", "Set_Pos_Gain", "Set_Vel_Gains", "Get_ADC_Voltage",
                 "Get_Controller_Error"]


# ---------------------------------------------------------------------------- frames


def test_ids_are_node_shifted_by_five_or_command():
    assert [od.COMMANDS[i] for i in range(len(FIRMWARE_ENUM))] == FIRMWARE_ENUM
    assert od.frame_id(1, od.SET_CONTROLLER_MODE) == 0x2B  # the docs' example: 1 << 5 | 0x0C
    assert od.frame_id(1, od.SET_INPUT_POS) == 0x2C
    assert od.frame_id(63, od.GET_CONTROLLER_ERROR) == 0x7FD
    assert od.split_id(0x2C) == (1, od.SET_INPUT_POS)
    with pytest.raises(ValueError):
        od.frame_id(64, 0)


def test_payloads_byte_for_byte_as_the_firmware_reads_and_writes_them():
    # send_heartbeat: error u32 at bit 0, state u8 at 32, motor / encoder / controller flags at
    # 40 / 48 / 56, trajectory done at 63.
    hb = od.Heartbeat(0x800, 8, True, False, True, True)
    assert od.encode_heartbeat(hb) == bytes.fromhex("0008000008" "01" "00" "81")
    assert od.decode_heartbeat(od.encode_heartbeat(hb)) == hb
    assert od.encode_set_axis_state(8) == struct.pack("<i", 8)
    assert od.encode_set_controller_mode(2, 1) == struct.pack("<ii", 2, 1)
    assert od.encode_set_input_vel(2.5, 0.125) == struct.pack("<ff", 2.5, 0.125)
    assert od.encode_set_input_torque(-0.5) == struct.pack("<f", -0.5)
    # Set_Input_Pos: float turns, int16 vel_ff and torque_ff in 0.001 (truncated like the C
    # cast, saturated where the cast is undefined).
    assert od.encode_set_input_pos(1.5, 0.25, -0.0125) == struct.pack("<fhh", 1.5, 250, -12)
    assert od.encode_set_input_pos(0.0, 1e3, -1e3) == struct.pack("<fhh", 0.0, 32767, -32768)
    assert od.decode_set_input_pos(struct.pack("<fhh", 2.0, -500, 40)) == (2.0, -0.5, 0.04)
    # A short frame reads as the firmware's zeroed 8-byte buffer.
    assert od.decode_set_input_vel(struct.pack("<f", 3.0)) == (3.0, 0.0)
    assert od.decode_set_axis_state(b"") == 0
    with pytest.raises(od.FrameError):
        od.decode_heartbeat(bytes(7))
    with pytest.raises(od.FrameError):
        od.decode_encoder_estimates(b"")  # a request, not an answer
    assert od.is_request(b"", False) and od.is_request(bytes(8), True)
    assert not od.is_request(bytes(8), False)


def test_errors_by_name():
    assert od.describe_errors(0) == "none"
    assert od.describe_errors(0x800) == "WATCHDOG_TIMER_EXPIRED"
    assert od.describe_errors(0x201, controller=0x01) == \
        "INVALID_STATE CONTROLLER_FAILED (controller: OVERSPEED)"
    assert od.describe_errors(0x4000 | 0x10000000) == "ESTOP_REQUESTED 0x10000000"
    assert od.describe_errors(0x40, motor=0x1000) == \
        "MOTOR_FAILED (motor: CURRENT_LIMIT_VIOLATION)"
    assert od.Heartbeat(0x800, 1).errors == "WATCHDOG_TIMER_EXPIRED"
    assert od.Heartbeat(0x800, 1).state_name == "IDLE"


def test_the_shipped_dbc_has_the_firmwares_units_for_set_input_vel():
    assert DBC.read_text(encoding="ascii") == dbc_text([0])
    db = cantools.database.load_file(str(DBC))
    vel = db.get_message_by_frame_id(od.frame_id(0, od.SET_INPUT_VEL))
    units = {s.name: (s.start, s.length, s.is_float, s.unit) for s in vel.signals}
    # set_input_vel_callback: input_vel_ = float at bit 0 (turn/s), input_torque_ = float at 32
    # (N m); the v0.5.6 DBC says "rev" and "rev/s".
    assert units == {"Input_Vel": (0, 32, True, "rev/s"),
                     "Input_Torque_FF": (32, 32, True, "Nm")}
    pos = db.get_message_by_frame_id(od.frame_id(0, od.SET_INPUT_POS))
    assert {s.name: (s.scale, s.unit) for s in pos.signals} == {
        "Input_Pos": (1, "rev"), "Vel_FF": (0.001, "rev/s"), "Torque_FF": (0.001, "Nm")}
    assert db.encode_message(vel.frame_id, {"Input_Vel": 2.5, "Input_Torque_FF": 0.125}) == \
        od.encode_set_input_vel(2.5, 0.125)
    assert len(cantools.database.load_string(dbc_text([0, 1, 63]), "dbc").messages) == 60


# ---------------------------------------------------------------------------- the emulator


class Rig:
    """One emulated ODrive axis served by a thread, a master and a sniffer on one bus."""

    def __init__(self, lockstep: bool = False, plant: str = "arm", setup: AxisSetup | None = None,
                 params: OdriveParams | None = None) -> None:
        channel = f"test-odrive-{os.getpid()}-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.master = can.Bus(interface="virtual", channel=channel)
        self.sniffer = can.Bus(interface="virtual", channel=channel)
        model = make_plant(plant, ArmParams() if plant == "arm" else IdentifiedParams(), H)
        self.emu = OdriveEmulator(self.bus, model, [setup or AxisSetup(node_id=NODE)],
                                  params or OdriveParams(heartbeat_rate_ms=10), H,
                                  PERIOD if lockstep else None)
        self.axis = self.emu.axes[0]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.emu.run, args=(self.stop,), daemon=True)
        self.thread.start()

    def send(self, cmd: int, data: bytes = b"", node: int = NODE, **kw) -> None:
        self.master.send(can.Message(arbitration_id=od.frame_id(node, cmd), data=data,
                                     is_extended_id=False, **kw))

    def frames(self, wait: float = 0.0) -> list[can.Message]:
        out: list[can.Message] = []
        deadline = time.monotonic() + wait
        while (left := deadline - time.monotonic()) > 0:
            msg = self.sniffer.recv(left)
            if msg is not None:
                out.append(msg)
        msg = self.sniffer.recv(0.0)
        while msg is not None:
            out.append(msg)
            msg = self.sniffer.recv(0.0)
        return out

    def heartbeat(self, wait: float = 0.5) -> od.Heartbeat:
        """The next heartbeat the axis sends."""
        self.frames()
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            msg = self.sniffer.recv(deadline - time.monotonic())
            if msg is not None and msg.arbitration_id == od.frame_id(NODE, od.HEARTBEAT):
                return od.decode_heartbeat(msg.data)
        raise AssertionError("no heartbeat")

    def ask(self, cmd: int, wait: float = 0.5) -> bytes:
        """A Get_ request (no data) and its answer."""
        self.frames()
        self.send(cmd)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            msg = self.sniffer.recv(deadline - time.monotonic())
            if (msg is not None and msg.arbitration_id == od.frame_id(NODE, cmd)
                    and len(msg.data) == 8):
                return bytes(msg.data)
        raise AssertionError(f"no answer to {od.COMMANDS[cmd]}")

    def estimates(self) -> tuple[float, float]:
        return od.decode_encoder_estimates(self.ask(od.GET_ENCODER_ESTIMATES))

    def closed_loop(self, control_mode: int, vel_limit: float = 20.0) -> None:
        self.send(od.SET_LIMITS, od.encode_floats(vel_limit, 10.0))
        self.send(od.SET_CONTROLLER_MODE, od.encode_set_controller_mode(control_mode,
                                                                        od.PASSTHROUGH))
        self.send(od.SET_AXIS_STATE, od.encode_set_axis_state(od.CLOSED_LOOP_CONTROL))
        deadline = time.monotonic() + 1.0
        while self.axis.state != od.CLOSED_LOOP_CONTROL and time.monotonic() < deadline:
            time.sleep(0.002)

    def settle(self, setpoints: int, timeout: float = 20.0) -> None:
        """Wait until the axis has taken ``setpoints`` setpoints (lockstep: as many periods)."""
        deadline = time.monotonic() + timeout
        while self.emu.stats["setpoints"] < setpoints and time.monotonic() < deadline:
            time.sleep(0.005)
        assert self.emu.stats["setpoints"] == setpoints

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        for b in (self.master, self.sniffer, self.bus):
            b.shutdown()


@pytest.fixture
def rig():
    rigs: list[Rig] = []

    def make(**kw) -> Rig:
        rigs.append(Rig(**kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


CALIBRATED = AxisSetup(node_id=NODE, calibrated=True)


def test_a_stock_odrive_is_idle_and_refuses_closed_loop_until_calibrated(rig):
    r = rig(setup=AxisSetup(node_id=NODE), params=OdriveParams(heartbeat_rate_ms=10,
                                                               calibration_time=0.05))
    hb = r.heartbeat()
    assert (hb.axis_state, hb.axis_error, hb.state_name) == (od.IDLE, 0, "IDLE")
    r.send(od.SET_AXIS_STATE, od.encode_set_axis_state(od.CLOSED_LOOP_CONTROL))
    time.sleep(0.05)
    hb = r.heartbeat()
    assert hb.axis_state == od.IDLE and hb.errors == "INVALID_STATE"
    # FULL_CALIBRATION_SEQUENCE: motor, then encoder offset, then IDLE, calibrated.
    r.send(od.SET_AXIS_STATE, od.encode_set_axis_state(od.FULL_CALIBRATION_SEQUENCE))
    seen = set()
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        seen.add(r.heartbeat().axis_state)
        if od.IDLE in seen and len(seen) == 3:
            break
    assert seen == {od.MOTOR_CALIBRATION, od.ENCODER_OFFSET_CALIBRATION, od.IDLE}
    assert r.heartbeat().axis_error == 0  # a new request cleared INVALID_STATE
    r.closed_loop(od.VELOCITY_CONTROL)
    assert r.heartbeat().axis_state == od.CLOSED_LOOP_CONTROL


def test_velocity_control_reaches_the_set_velocity(rig):
    r = rig(setup=CALIBRATED)
    r.closed_loop(od.VELOCITY_CONTROL)
    r.send(od.SET_INPUT_VEL, od.encode_set_input_vel(5.0))  # motor turn/s
    time.sleep(1.0)
    pos, vel = r.estimates()
    assert vel == pytest.approx(5.0, abs=0.05) and pos > 2.0
    assert r.axis.q == pytest.approx(pos * 2 * math.pi / 120.0, abs=0.02)  # through the gear
    # The cyclic encoder estimates come without asking, every encoder_rate_ms (10).
    cyclic = [m for m in r.frames(0.1) if m.arbitration_id == od.frame_id(NODE, 9)]
    assert 5 <= len(cyclic) <= 14


def test_position_and_torque_control(rig):
    r = rig(setup=CALIBRATED, lockstep=True)
    r.closed_loop(od.POSITION_CONTROL)
    for _ in range(300):  # 1.5 s of setpoints, each one period in lockstep
        r.send(od.SET_INPUT_POS, od.encode_set_input_pos(3.0))
    r.settle(300)
    pos, vel = r.estimates()
    assert pos == pytest.approx(3.0, abs=0.01) and abs(vel) < 0.05
    assert r.emu.time == pytest.approx(300 * PERIOD)
    r2 = rig(setup=CALIBRATED, lockstep=True)
    r2.closed_loop(od.TORQUE_CONTROL, vel_limit=4.0)
    for _ in range(400):
        r2.send(od.SET_INPUT_TORQUE, od.encode_set_input_torque(0.2))
    r2.settle(400)
    _, vel = r2.estimates()
    assert 3.5 < vel <= 4.0 + 1e-3  # the torque-mode velocity limit (limitVel)
    assert r2.heartbeat().axis_state == od.CLOSED_LOOP_CONTROL


def test_the_watchdog_idles_the_axis_when_frames_stop(rig):
    r = rig(setup=AxisSetup(node_id=NODE, calibrated=True, enable_watchdog=True,
                            watchdog_timeout=0.1))
    r.closed_loop(od.VELOCITY_CONTROL)
    for _ in range(20):  # setpoints every 20 ms: fed
        r.send(od.SET_INPUT_VEL, od.encode_set_input_vel(2.0))
        time.sleep(0.02)
    assert r.heartbeat().axis_state == od.CLOSED_LOOP_CONTROL
    for _ in range(10):  # requests alone feed it too (every frame to the axis does)
        r.send(od.GET_ENCODER_ESTIMATES)
        time.sleep(0.02)
    assert r.heartbeat().axis_state == od.CLOSED_LOOP_CONTROL
    time.sleep(0.2)  # silence
    hb = r.heartbeat()
    assert hb.axis_state == od.IDLE and hb.errors == "WATCHDOG_TIMER_EXPIRED"
    assert r.emu.stats["watchdog"] == 1
    # The error stays: closed loop ends at once until it is cleared.
    r.send(od.SET_AXIS_STATE, od.encode_set_axis_state(od.CLOSED_LOOP_CONTROL))
    time.sleep(0.05)
    assert r.heartbeat().axis_state == od.IDLE
    r.send(od.CLEAR_ERRORS)
    r.closed_loop(od.VELOCITY_CONTROL)
    hb = r.heartbeat()
    assert hb.axis_state == od.CLOSED_LOOP_CONTROL and hb.axis_error == 0


def test_overspeed_and_estop_are_errors_by_name(rig):
    r = rig(setup=CALIBRATED)
    r.closed_loop(od.VELOCITY_CONTROL)
    r.send(od.SET_INPUT_VEL, od.encode_set_input_vel(5.0))
    time.sleep(0.5)
    r.send(od.SET_LIMITS, od.encode_floats(1.0, 10.0))  # 5 turn/s > 1.2 x 1
    time.sleep(0.05)
    hb = r.heartbeat()
    assert hb.axis_state == od.IDLE and hb.controller_error
    controller = int.from_bytes(r.ask(od.GET_CONTROLLER_ERROR)[:4], "little")
    assert od.describe_errors(hb.axis_error, controller=controller) == \
        "CONTROLLER_FAILED (controller: OVERSPEED)"
    r.send(od.CLEAR_ERRORS)
    r.send(od.SET_LIMITS, od.encode_floats(20.0, 10.0))
    r.closed_loop(od.VELOCITY_CONTROL)
    r.send(od.ESTOP)
    time.sleep(0.05)
    hb = r.heartbeat()
    assert hb.axis_state == od.IDLE and hb.errors == "ESTOP_REQUESTED"


def test_frames_not_for_it_are_ignored_and_counted(rig):
    r = rig(setup=CALIBRATED)
    r.send(od.SET_AXIS_STATE, od.encode_set_axis_state(od.CLOSED_LOOP_CONTROL), node=NODE + 1)
    r.master.send(can.Message(arbitration_id=od.frame_id(NODE, od.SET_AXIS_STATE),
                              data=od.encode_set_axis_state(8), is_extended_id=True))
    r.send(od.START_ANTICOGGING)
    r.send(od.GET_ENCODER_ESTIMATES, bytes(8))  # data: not a request, no answer
    time.sleep(0.1)
    assert r.axis.state == od.IDLE
    assert r.emu.stats["foreign"] == 2 and r.emu.stats["unknown"] == 1
    assert r.emu.stats["requests"] == 0


def test_the_frames_on_the_bus_decode_with_cantools_and_the_dbc(rig):
    r = rig(setup=CALIBRATED, lockstep=True)
    db = cantools.database.load_string(dbc_text([NODE]), "dbc")
    r.closed_loop(od.VELOCITY_CONTROL)
    r.frames()
    for k in range(100):
        r.send(od.SET_INPUT_VEL, od.encode_set_input_vel(1.0 + 0.01 * k, 0.001 * k))
    r.settle(100)
    r.send(od.GET_ENCODER_ESTIMATES)  # and a request: answered with the state now
    time.sleep(0.1)
    decoded: dict[str, list[dict]] = {}
    for m in r.frames():
        if not m.data and od.split_id(m.arbitration_id)[1] != od.ESTOP:
            continue  # a request
        message = db.get_message_by_frame_id(m.arbitration_id)
        decoded.setdefault(message.name, []).append(db.decode_message(m.arbitration_id,
                                                                      bytes(m.data)))
    sent = decoded[f"Axis{NODE}_Set_Input_Vel"]
    assert [round(d["Input_Vel"], 5) for d in sent] == [round(1.0 + 0.01 * k, 5)
                                                         for k in range(100)]
    assert sent[-1]["Input_Torque_FF"] == pytest.approx(0.099)
    # What the axis took (set_input_vel_callback's order) is what the DBC reads.
    assert (r.axis.input_vel, r.axis.input_torque) == pytest.approx(
        (sent[-1]["Input_Vel"], sent[-1]["Input_Torque_FF"]))
    estimates = decoded[f"Axis{NODE}_Get_Encoder_Estimates"]
    assert len(estimates) == 50 + 1  # every 10 ms of drive time (100 periods), the answer
    assert (estimates[-1]["Pos_Estimate"], estimates[-1]["Vel_Estimate"]) == pytest.approx(
        (r.axis.pos_estimate, r.axis.vel_estimate), rel=1e-6)  # float32
    assert 1.5 < estimates[-1]["Vel_Estimate"] < 3.0  # the axis took the setpoints in turn/s
    assert decoded[f"Axis{NODE}_Heartbeat"][-1]["Axis_State"] == "CLOSED_LOOP_CONTROL"


def test_reboot_restarts_the_rig_at_rest_when_idle(rig):
    r = rig(setup=CALIBRATED, lockstep=True)
    r.closed_loop(od.VELOCITY_CONTROL)
    for _ in range(100):
        r.send(od.SET_INPUT_VEL, od.encode_set_input_vel(4.0))
    r.settle(100)
    assert r.estimates()[0] > 1.0
    r.send(od.SET_AXIS_STATE, od.encode_set_axis_state(od.IDLE))
    r.send(od.REBOOT)
    time.sleep(0.1)
    assert r.emu.stats["restarts"] == 1 and r.estimates() == (0.0, 0.0)


# ---------------------------------------------------------------------------- a process


def test_an_odrive_over_the_socketcand_link(tmp_path):
    config = tmp_path / "odrive.toml"
    config.write_text('[run]\nperiod = 0.005\nduration = 10.0\nclock = "realtime"\n'
                      '[plant]\nkind = "arm"\n[joints.joint1]\n'
                      f'[emulator.odrive]\nheartbeat_rate_ms = 20\n'
                      f'[emulator.odrive.joints.joint1]\nnode_id = {NODE}\ncalibrated = true\n'
                      'enable_watchdog = true\nwatchdog_timeout = 0.2\n')
    proc = subprocess.Popen([sys.executable, "-m", "emulator.drive_server", str(config),
                             "--kind", "odrive", "--port", "0", "--exit-with-parent"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = json.loads(proc.stdout.readline())
        bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1",
                      port=ready["port"], tcp_tune=True)
        try:
            def send(cmd, data=b""):
                bus.send(can.Message(arbitration_id=od.frame_id(NODE, cmd), data=data,
                                     is_extended_id=False))

            def heartbeat() -> od.Heartbeat:
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline:
                    m = bus.recv(0.5)
                    if m is not None and m.arbitration_id == od.frame_id(NODE, od.HEARTBEAT):
                        return od.decode_heartbeat(m.data)
                raise AssertionError("no heartbeat")

            send(od.SET_LIMITS, od.encode_floats(20.0, 10.0))
            send(od.SET_CONTROLLER_MODE, od.encode_set_controller_mode(od.VELOCITY_CONTROL,
                                                                       od.PASSTHROUGH))
            send(od.SET_AXIS_STATE, od.encode_set_axis_state(od.CLOSED_LOOP_CONTROL))
            for _ in range(40):
                send(od.SET_INPUT_VEL, od.encode_set_input_vel(3.0))
                time.sleep(0.02)
            while bus.recv(0.0) is not None:
                pass
            assert heartbeat().axis_state == od.CLOSED_LOOP_CONTROL
            time.sleep(0.5)  # no setpoints: the watchdog fires
            while bus.recv(0.0) is not None:  # the heartbeats of the silence
                pass
            hb = heartbeat()
            assert hb.axis_state == od.IDLE and hb.errors == "WATCHDOG_TIMER_EXPIRED"
        finally:
            bus.shutdown()
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert "odrive drives" in err and "watchdog 1" in err
