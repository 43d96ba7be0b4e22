"""The VESC as its firmware is: the emulated drive's tachometer and pid_pos against a
line-by-line port of the firmware's interrupt, its status defaults (none) and rates, the
broadcast PING, the run's hello (the clock check, a fresh rig per run); and through the CAN
path: experiment 1 on a sensorless 7-pole-pair drive and on an encoder zeroed 90 degrees away,
a stock drive refused at open naming the VESC Tool setting, a hand-started drive's second run
from rest, a drive in another clock refused."""

from __future__ import annotations

import itertools
import math
import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import can
import numpy as np
import pytest
from test_can_link import ENCODER, VirtualDrive, column, run, virtual_config

from emulator import can_server
from emulator.can_drive import CanDriveEmulator, DriveParams, DriveSetup, FirmwarePosition
from emulator.config import parse_emulator_config
from emulator.plant import IdentifiedParams, make_plant
from rtloop.errors import ExitCode
from rtloop.runner.runlog import read_log
from rtloop.wire import vesc
from runs import start_can_drives

ROOT = Path(__file__).resolve().parents[1]
STEP = ROOT / "configs" / "can_step.toml"
H = 0.0005
_channels = itertools.count()
ONE = vesc.Mounting(1, 120.0)


# ---------------------------------------------------------------------------- the firmware


class InterruptPort:
    """``mcpwm_foc_adc_int_handler``'s "Update tachometer" and "Track position control angle",
    then ``mc_interface_get_pid_pos_now``, line by line (vedderb/bldc motor/mcpwm_foc.c,
    motor/mc_interface.c), the state as at power-on (zeroed statics)."""

    def __init__(self, setup: DriveSetup) -> None:
        self.s = setup
        self.tachometer = 0
        self.tacho_step_last = 0
        self.acc = 0.0  # m_pid_div_angle_accumulator
        self.last = 0.0  # m_pid_div_angle_last
        self.pos_now = 0.0

    def interrupt(self, phase: float, encoder_deg: float) -> None:
        ph = phase
        while ph < -math.pi:  # utils_norm_angle_rad
            ph += 2 * math.pi
        while ph >= math.pi:
            ph -= 2 * math.pi
        step = int(math.floor((ph + math.pi) / (2.0 * math.pi) * 6.0))
        step = min(max(step, 0), 5)
        diff = step - self.tacho_step_last
        self.tacho_step_last = step
        if diff > 3:
            diff -= 6
        elif diff < -2:
            diff += 6
        self.tachometer += diff
        angle_now = encoder_deg if self.s.position_sensor == "encoder" else math.degrees(phase)
        angle_now = math.fmod(angle_now, 360.0) % 360.0
        div = self.s.p_pid_ang_div
        if 0.98 < div < 1.02:
            self.pos_now = angle_now
        else:
            inv = 1.0 / div
            if angle_now < 90.0 and self.last > 270.0:
                self.acc = (self.acc + 360.0 * inv) % 360.0
            elif angle_now > 270.0 and self.last < 90.0:
                self.acc = (self.acc - 360.0 * inv) % 360.0
            self.last = angle_now
            self.pos_now = (self.acc + angle_now * inv) % 360.0

    def pid_pos(self) -> float:
        return (self.pos_now - self.s.p_pid_offset) % 360.0


def angle_close(a: float, b: float, tol: float = 1e-6) -> bool:
    return abs((a - b + 180.0) % 360.0 - 180.0) < tol


@pytest.mark.parametrize("setup", [
    DriveSetup(vesc.Mounting(1, 120.0, pole_pairs=7), "sensorless"),
    DriveSetup(vesc.Mounting(1, 120.0, sign=-1, pole_pairs=7), "hall", electrical_offset_deg=200.0),
    DriveSetup(vesc.Mounting(1, 50.0, pole_pairs=4), "encoder", encoder_offset_deg=90.0,
               electrical_offset_deg=-75.0, p_pid_offset=37.0),
    DriveSetup(vesc.Mounting(1, 50.0, pole_pairs=1), "encoder", encoder_offset_deg=300.0,
               p_pid_ang_div=50.0),
    DriveSetup(vesc.Mounting(1, 10.0, pole_pairs=3), "sensorless", electrical_offset_deg=100.0,
               p_pid_ang_div=3.0, p_pid_offset=-20.0),
], ids=["sensorless", "hall-reversed", "encoder-90", "encoder-div", "sensorless-div"])
def test_tachometer_and_pid_pos_are_the_firmware_interrupts(setup):
    rng = np.random.default_rng(13)
    model = FirmwarePosition(setup)
    port = InterruptPort(setup)
    # A trajectory with turns both ways, sampled finely enough for the interrupt (< 60 electrical
    # degrees a sample), as the drive's 20 kHz interrupt samples any real shaft.
    t = np.linspace(0.0, 4.0, 40_001)  # 0.1 ms: < 10 electrical degrees a sample here
    q = 0.3 * np.sin(2.1 * t) - 0.5 * t + 0.01 * rng.standard_normal(t.size).cumsum() / 50
    model.boot(float(q[0]))
    for k, position in enumerate(q):
        position = float(position)
        phase = math.radians(model.electrical_deg(position))
        port.interrupt(phase, model.tracked_deg(position))
        if k % 197 == 0 or k == len(q) - 1:
            assert model.tachometer(position) == port.tachometer, k
            assert angle_close(model.pid_pos(position), port.pid_pos()), k
    turns = abs(port.tachometer) / (6 * setup.mount.pole_pairs)
    assert turns > 1.0  # the trajectory did turn the motor


def test_without_an_encoder_pid_pos_is_the_electrical_phase_not_the_shaft():
    # Sensorless, 7 pole pairs. 30 motor degrees are 210 electrical degrees.
    position = FirmwarePosition(DriveSetup(vesc.Mounting(1, 1.0, pole_pairs=7), "sensorless"))
    q = math.radians(30.0)
    assert position.pid_pos(q) == pytest.approx(210.0)
    # The tachometer at boot reads the step of phase 0 (3), not 0: its zero is not pid_pos's.
    assert position.tachometer(0.0) == 3 and position.tachometer(q) == 3 + 3


class Rig:
    """An emulated drive and a test node on a fresh virtual bus."""

    def __init__(self, params: DriveParams, setups=(ONE,), period=None):
        channel = f"test-fw-{os.getpid()}-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.drive_bus = can.Bus(interface="virtual", channel=channel)
        plant = make_plant("identified", IdentifiedParams(), H)
        self.emu = CanDriveEmulator(self.drive_bus, plant, list(setups), params, H, period)

    def send(self, packet: int, controller_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=vesc.frame_id(packet, controller_id), data=data,
                                  is_extended_id=True))
        self.emu.receive()

    def frames(self) -> list[tuple[int, int, bytes]]:
        out = []
        msg = self.bus.recv(0.0)
        while msg is not None:
            out.append((*vesc.split_id(msg.arbitration_id), bytes(msg.data)))
            msg = self.bus.recv(0.0)
        return out

    def close(self) -> None:
        self.bus.shutdown()
        self.drive_bus.shutdown()


@pytest.fixture
def rig():
    made = []

    def make(*args, **kwargs) -> Rig:
        made.append(Rig(*args, **kwargs))
        return made[-1]

    yield make
    for r in made:
        r.close()


def test_a_stock_drive_sends_no_status_at_all(rig):
    r = rig(DriveParams())  # appconf_default.h: APPCONF_CAN_STATUS_MSGS_R1/R2 = 0
    r.send(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.3))
    r.emu.advance_to(2.0)
    assert r.frames() == []
    assert r.emu.plant.positions[0] > 0.1  # it drove the motor all the same


def test_two_status_groups_at_their_rates_on_the_firmware_tick(rig):
    # Rate 1: STATUS, STATUS_4 at 300 Hz = every 33 ticks of 0.1 ms; rate 2: STATUS_5 at 5 Hz.
    r = rig(DriveParams(status_msgs_r1=0x09, status_rate_1_hz=300, status_msgs_r2=0x10,
                        status_rate_2_hz=5), period=None)
    r.emu.advance_to(1.0)
    frames = [(p, i) for p, i, _ in r.frames()]
    # 0, 3.3 ms, ..., 999.9 ms: 304 sets, each STATUS then STATUS_4; STATUS_5 at 0, 0.2, ... 1.0.
    # (The physics step is 0.5 ms: a set due inside a step goes out at its end.)
    assert frames.count((vesc.STATUS, 1)) == frames.count((vesc.STATUS_4, 1)) == 304
    assert frames.count((vesc.STATUS_5, 1)) == 6
    assert frames[:3] == [(vesc.STATUS, 1), (vesc.STATUS_4, 1), (vesc.STATUS_5, 1)]
    # Every bit of the mask, in send_can_status's order.
    r2 = rig(DriveParams(status_msgs_r1=0x3F, status_rate_1_hz=50))
    assert [p for p, _, _ in r2.frames()] == [vesc.STATUS, vesc.STATUS_2, vesc.STATUS_3,
                                             vesc.STATUS_4, vesc.STATUS_5, vesc.STATUS_6]


def test_the_realtime_drive_sleeps_until_its_next_status_set(rig):
    # Rate 2 sends nothing: it must not make the serving loop spin (a due time of 0 forever).
    r = rig(DriveParams(status_msgs_r1=0x19, status_rate_1_hz=200))
    r.emu.advance_to(0.0123)
    assert r.emu.next_status_due() == pytest.approx(0.015)
    stock = rig(DriveParams())
    stock.emu.advance_to(0.0123)
    assert stock.emu.next_status_due() == pytest.approx(stock.emu.time + 0.01)  # 0.012 + 0.01


def test_a_broadcast_ping_is_answered_by_every_drive_with_255(rig):
    from emulator.plant import parse_arm
    from rtloop.settings.declare import Section

    r = rig(DriveParams())
    arm = make_plant("arm", parse_arm(Section({"links": 2}, "t")), H)
    r.emu = CanDriveEmulator(r.drive_bus, arm, [vesc.Mounting(3), vesc.Mounting(4)],
                             DriveParams(), H)
    r.send(vesc.PING, vesc.BROADCAST_ID, vesc.encode_ping(254))
    assert r.frames() == [(vesc.PONG, 254, bytes((255, 0)))] * 2  # comm_can.c: buffer[0] = id
    r.send(vesc.PING, 4, vesc.encode_ping(200))
    assert r.frames() == [(vesc.PONG, 200, bytes((4, 0)))]


def test_the_hello_restarts_the_rig_from_rest_or_refuses_another_clock(rig):
    params = DriveParams(status_msgs_r1=0x19, status_rate_1_hz=200)
    r = rig(params, period=0.005)
    now = [100.0]
    r.emu.wall_clock = lambda: now[0]
    for _ in range(200):
        r.send(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.4))
    now[0] += 1.0  # that run has ended
    assert r.emu.plant.positions[0] > 0.2 and r.emu.time == pytest.approx(1.0)
    r.frames()
    r.send(vesc.RTLOOP_HELLO, 255, vesc.encode_hello("realtime", 0.005))  # another clock
    (reply,) = r.frames()
    assert reply[:2] == (vesc.RTLOOP_HELLO_REPLY, 255)
    assert vesc.decode_hello_reply(reply[2]) == ("lockstep", 0.005, False)
    assert r.emu.plant.positions[0] > 0.2 and r.emu.stats["refused_runs"] == 1  # untouched
    r.send(vesc.RTLOOP_HELLO, 255, vesc.encode_hello("lockstep", 0.010))  # another period
    assert r.emu.stats["refused_runs"] == 2 and r.emu.time > 0.9
    r.frames()
    r.send(vesc.RTLOOP_HELLO, 255, vesc.encode_hello("lockstep", 0.005))
    frames = r.frames()
    assert [p for p, _, _ in frames] == [vesc.RTLOOP_HELLO_REPLY, vesc.STATUS, vesc.STATUS_4,
                                        vesc.STATUS_5]
    assert r.emu.plant.positions[0] == 0.0 and r.emu.time == 0.0 and r.emu.stats["runs"] == 1
    assert vesc.decode_status(frames[1][2]).erpm == 0.0
    assert vesc.decode_status_5(frames[3][2]).tachometer == 3  # as at power-on
    assert r.emu.drives[0].mode == "off"  # the old command does not drive the new run


# ---------------------------------------------------------------------------- the CAN path


def last_second(t, e, end):
    return np.max(np.abs(e[(t >= end - 1.0) & (t < end)]))


def experiment_1(*overrides: str) -> dict[str, tuple]:
    """Experiment 1 with and without the RAC through the driver and the emulated drive."""
    out = {}
    for kind in ("rac", "without_rac"):
        config = virtual_config(f'joints.joint1.controller.kind="{kind}"', *overrides)
        result, data, columns, driver = run(config, VirtualDrive(config))
        assert result.exit_code == ExitCode.OK, result.message
        out[kind] = (data, columns, driver)
    return out


def assert_the_claims(runs) -> None:
    data, columns, _ = runs["rac"]
    base, _, _ = runs["without_rac"]
    t = column(columns, data, "t")
    e = column(columns, data, "joint1.error")
    v = column(columns, data, "joint1.voltage_applied")
    assert len(t) == 4000
    for end in (10.0, 16.0, 20.0):  # the error vanishes after each disturbance jump
        assert last_second(t, e, end) < 0.03, end
    e_base = column(columns, base, "joint1.error")
    assert np.min(np.abs(e_base[(t >= 9.0) & (t < 10.0)])) > 0.2  # without the RAC it stays
    assert np.sum(np.abs(e)) < 0.5 * np.sum(np.abs(e_base))  # IAE under half
    assert np.max(np.abs(v)) <= 12.0 and np.sum(np.abs(v) >= 12.0) > 10  # it saturates


def test_experiment_1_on_a_sensorless_7_pole_pair_drive(capfd):
    runs = experiment_1('emulator.can.joints.joint1.position_sensor="sensorless"',
                        "emulator.can.joints.joint1.electrical_offset_deg=123.0",
                        "driver.can.joints.joint1.pole_pairs=7")
    assert_the_claims(runs)
    err = capfd.readouterr().err
    assert "joint1 (id 1) from the tachometer, 6 x 7 pole pairs x gear 120 = 5040" in err


@pytest.mark.parametrize("source", ["pid_pos", "both"])
def test_experiment_1_on_an_encoder_zeroed_90_degrees_away(source, capfd):
    runs = experiment_1(*ENCODER, "emulator.can.joints.joint1.encoder_offset_deg=90.0",
                        "emulator.can.joints.joint1.p_pid_offset=37.0",
                        f'driver.can.joints.joint1.position_source="{source}"')
    assert_the_claims(runs)
    data, columns, _ = runs["rac"]
    assert column(columns, data, "joint1.position")[0] == 0.0  # no 90-degree offset at open
    assert "from the encoder's pid_pos" in capfd.readouterr().err


STOCK = ("status_msgs_r1 = 0x19", "status_rate_1_hz = 200")


def stock_config(tmp_path: Path) -> Path:
    """configs/can_step.toml with the drive's status settings as a stock VESC has them."""
    text = STEP.read_text()
    for line in STOCK:
        assert line in text
        text = text.replace(line, "")
    path = tmp_path / "stock.toml"
    path.write_text(text)
    return path


def test_a_stock_drive_is_refused_at_open_naming_the_vesc_tool_setting(tmp_path):
    done = subprocess.run([sys.executable, "-m", "rtloop", "run", str(stock_config(tmp_path)),
                           "--no-log", "--set", "driver.can.ping_timeout_ms=300.0",
                           "--set", "telemetry.enabled=false"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == ExitCode.DRIVER, done.stderr
    assert "is silent: no STATUS, STATUS_4, STATUS_5" in done.stderr
    assert "a stock VESC sends no status at all" in done.stderr
    assert "VESC Tool, App Settings > General: CAN Messages Rate 1 = STATUS 1, 4 and 5" in \
        done.stderr and "0x19" in done.stderr and ">= 200 Hz" in done.stderr
    assert "1 commands" in done.stderr  # the only one: the safe stop's duty 0


def test_a_status_rate_below_the_loop_rate_is_named(tmp_path):
    # Lockstep: 50 Hz (the firmware's default rate) leaves the second tick without status.
    config = virtual_config("emulator.can.status_rate_1_hz=50",
                            "driver.can.lockstep_timeout_ms=300")
    result, data, _, _ = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.DRIVER and len(data) == 1
    assert "CAN Status Rate 1 >= 200 Hz" in result.message


@pytest.mark.realtime
def test_a_realtime_drive_streaming_too_slowly_is_refused_at_open():
    config = virtual_config('run.clock="realtime"', "emulator.can.status_rate_1_hz=50")
    bus = can.Bus(interface="virtual", channel=config.driver.channel)
    emu = can_server.build_drives(parse_emulator_config(config.raw, config.file), bus)
    stop = threading.Event()
    thread = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    thread.start()
    try:
        result, data, _, _ = run(config)
    finally:
        stop.set()
        thread.join(2.0)
        bus.shutdown()
    assert result.exit_code == ExitCode.DRIVER and len(data) == 0
    # The mean interval of the first sets: 20 ms, or more on a loaded machine, never less.
    every = re.search(r"sends its status every ([0-9.]+) ms", result.message)
    assert every and float(every.group(1)) >= 19.9, result.message
    assert "CAN Status Rate 1 >= 200 Hz" in result.message


def _run_on(port: str, log: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtloop", "run", str(STEP), "--duration",
                           "1.0", "--log", str(log), "--set", "driver.can.spawn_emulator=false",
                           "--set", f"driver.can.port={port}",
                           "--set", "telemetry.enabled=false", *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_a_second_run_on_a_hand_started_drive_starts_from_rest(tmp_path):
    server, port = start_can_drives()
    try:
        first = _run_on(port, tmp_path / "first.rtlog")
        second = _run_on(port, tmp_path / "second.rtlog")
    finally:
        server.terminate()
        _, err = server.communicate(timeout=10)
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    a, b = read_log(tmp_path / "first.rtlog"), read_log(tmp_path / "second.rtlog")
    q = a.columns.index("joint1.position")
    assert a.data[-1, q] > 0.5  # the first run moved the joint away
    assert b.data[0, q] == 0.0  # the second starts at rest, not where the first left it
    assert np.array_equal(a.data, b.data)  # and is the same run
    assert "2 runs" in err


@pytest.mark.parametrize("drive_clock, run_clock", [("realtime", "lockstep"),
                                                   ("lockstep", "realtime")])
def test_a_hand_started_drive_in_another_clock_is_refused(drive_clock, run_clock, tmp_path):
    server, port = start_can_drives("--clock", drive_clock)
    try:
        done = _run_on(port, tmp_path / "refused.rtlog", "--clock", run_clock)
    finally:
        server.terminate()
        _, err = server.communicate(timeout=10)
    assert done.returncode == ExitCode.DRIVER, done.stderr
    assert f"runs the {drive_clock} clock" in done.stderr
    assert f"this run the {run_clock} clock" in done.stderr
    assert f"start it with --clock {run_clock}" in done.stderr
    assert "0 runs (1 refused" in err and "1 commands" in err  # only the safe stop's duty 0


def test_a_stray_hello_reply_mid_run_changes_nothing():
    # A node that answers hellos during the run: ignored after open, the run is bit for bit.
    clean = virtual_config("run.duration=0.5")
    _, clean_data, _, _ = run(clean, VirtualDrive(clean))
    config = virtual_config("run.duration=0.5")
    drive = VirtualDrive(config)
    stray = can.Bus(interface="virtual", channel=config.driver.channel)
    original = drive.emu.handle

    def handle(msg):  # after each command, a reply nobody asked for
        original(msg)
        if vesc.split_id(msg.arbitration_id)[0] == vesc.SET_DUTY:
            stray.send(can.Message(arbitration_id=vesc.frame_id(vesc.RTLOOP_HELLO_REPLY, 255),
                                   data=vesc.encode_hello_reply("lockstep", 0.005),
                                   is_extended_id=True))

    drive.emu.handle = handle
    try:
        result, data, _, driver = run(config, drive)
    finally:
        stray.shutdown()
    assert result.exit_code == ExitCode.OK, result.message
    assert np.array_equal(data, clean_data)
    assert driver.stats["foreign"] >= 90


# ---------------------------------------------------------------------------- brushed (DC) motors


def test_a_dc_drive_has_no_tachometer_and_its_rpm_is_the_encoders_reversed():
    setup = DriveSetup(vesc.Mounting(1, 120.0), "encoder", motor_type="dc",
                       encoder_offset_deg=90.0, p_pid_offset=10.0)
    position = FirmwarePosition(setup)
    q = 0.1  # 12 rad = 687.5 motor degrees
    assert position.tachometer(q) == 0 and position.tachometer(-q) == 0  # mcpwm.c: never counts
    assert position.pid_pos(q) == pytest.approx((687.549 + 90.0 - 10.0) % 360.0, abs=1e-3)
    # mcpwm.c: pll_run(-DEG2RAD_f(pos), ...), mcpwm_get_rpm = RADPS2RPM_f(m_pll_speed)
    assert position.rpm(1.0) == pytest.approx(-120.0 * 30.0 / math.pi)
    blind = FirmwarePosition(DriveSetup(vesc.Mounting(1, 120.0), "sensorless", motor_type="dc"))
    assert (blind.pid_pos(q), blind.rpm(1.0)) == (0.0, 0.0)  # encoder_read_deg(): 0 without one
    bldc = FirmwarePosition(DriveSetup(vesc.Mounting(1, 1.0, pole_pairs=7), "sensorless",
                                       motor_type="bldc"))
    assert bldc.tachometer(0.0) == 0 and bldc.tachometer(math.radians(30.0)) == 3
    assert bldc.pid_pos(1.0) == 0.0


J = "driver.can.joints.joint1."


@pytest.mark.parametrize("overrides, key", [
    ([J + 'motor_type="dc"'], J + "position_source"),  # the tachometer: never counts
    ([J + 'motor_type="brushless"'], J + "motor_type"),
    ([J + 'motor_type="dc"', J + 'position_source="pid_pos"', J + "encoder=true"],
     J + "pole_pairs"),  # 7 in can_step.toml: a DC motor's RPM has none
    ([J + 'motor_type="bldc"', J + "p_pid_ang_div=2.0"], J + "p_pid_ang_div"),  # FOC only
])
def test_a_dc_drive_needs_pid_pos_with_an_encoder(overrides, key):
    from rtloop.config.schema import load_config
    from rtloop.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        load_config(STEP, overrides)
    assert err.value.key == key


DC = ['driver.can.joints.joint1.motor_type="dc"', "driver.can.joints.joint1.pole_pairs=1",
      'driver.can.joints.joint1.position_source="pid_pos"', "driver.can.joints.joint1.encoder=true",
      'emulator.can.joints.joint1.position_sensor="encoder"',
      "emulator.can.joints.joint1.encoder_offset_deg=250.0"]


def test_experiment_1_on_a_brushed_dc_motor_with_an_encoder(capfd):
    # The paper's motor is a brushed DC motor: on a VESC in DC mode, with an encoder.
    assert_the_claims(experiment_1(*DC))
    assert "a DC motor" in capfd.readouterr().err


def test_a_drive_with_another_controller_id_names_the_vesc_id_setting():
    # A stock drive derives its id from its UUID (hw_id_from_uuid): it is not the config's.
    config = virtual_config("emulator.can.joints.joint1.controller_id=77",
                            "driver.can.ping_timeout_ms=200.0")
    result, data, _, _ = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.DRIVER and len(data) == 0
    assert "no PONG" in result.message and "joint1 (id 1)" in result.message
    assert "App Settings > General > VESC ID" in result.message


def test_lockstep_with_drives_that_ignore_the_hello_is_refused():
    # A socketcand on this machine bridging a real bus: its drives PONG, but nothing answers the
    # rtloop hello (a VESC ignores the packet), so they cannot be the emulator: exit 3 at open.
    config = virtual_config()
    drive = VirtualDrive(config)
    original = drive.emu.handle

    def like_a_vesc(msg):
        if vesc.split_id(msg.arbitration_id)[0] != vesc.RTLOOP_HELLO:
            original(msg)

    drive.emu.handle = like_a_vesc
    result, data, _, _ = run(config, drive)
    assert result.exit_code == ExitCode.DRIVER and len(data) == 0
    assert "no answer to the rtloop hello" in result.message and "realtime" in result.message
    assert drive.emu.stats["commands"] <= 1  # at most the safe stop's duty 0


def test_a_hello_while_another_run_commands_the_drive_is_busy(rig):
    r = rig(DriveParams(status_msgs_r1=0x19, status_rate_1_hz=200), period=0.005)
    now = [100.0]
    r.emu.wall_clock = lambda: now[0]
    for _ in range(40):
        r.send(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.4))
    r.frames()
    now[0] += 0.1  # the other run's last command was 100 ms ago: it is still going
    r.send(vesc.RTLOOP_HELLO, 255, vesc.encode_hello("lockstep", 0.005))
    (reply,) = r.frames()
    assert vesc.decode_hello_reply(reply[2]) == ("lockstep", 0.005, True)
    assert r.emu.time == pytest.approx(0.2) and r.emu.stats["busy"] == 1  # untouched
    now[0] += 0.2  # 300 ms without a command: that run has ended
    r.send(vesc.RTLOOP_HELLO, 255, vesc.encode_hello("lockstep", 0.005))
    reply = r.frames()[0]
    assert vesc.decode_hello_reply(reply[2]) == ("lockstep", 0.005, False)
    assert r.emu.time == 0.0 and r.emu.stats["runs"] == 1


def test_a_second_run_while_the_first_commands_the_drive_is_refused():
    config = virtual_config("driver.can.ping_timeout_ms=400.0")
    drive = VirtualDrive(config)
    other = can.Bus(interface="virtual", channel=config.driver.channel)
    stop = threading.Event()

    def first_run():  # another controller commanding drive 1 every 10 ms
        while not stop.is_set():
            other.send(can.Message(arbitration_id=vesc.frame_id(vesc.SET_DUTY, 1),
                                   data=vesc.encode_set_duty(0.2), is_extended_id=True))
            stop.wait(0.01)

    thread = threading.Thread(target=first_run, daemon=True)
    thread.start()
    try:
        result, data, _, _ = run(config, drive)
    finally:
        stop.set()
        thread.join(2.0)
        other.shutdown()
    assert result.exit_code == ExitCode.DRIVER and len(data) == 0
    assert "is serving another run" in result.message
    assert drive.emu.stats["busy"] >= 2 and drive.emu.stats["runs"] == 0


def test_a_run_right_after_another_waits_for_the_drive_and_starts_from_rest():
    config = virtual_config("run.duration=0.2")
    drive = VirtualDrive(config)
    for _ in range(20):  # the run before: its last commands, just now
        drive.emu.handle(can.Message(arbitration_id=vesc.frame_id(vesc.SET_DUTY, 1),
                                     data=vesc.encode_set_duty(0.5), is_extended_id=True))
    assert drive.emu.plant.positions[0] != 0.0
    result, data, columns, _ = run(config, drive)
    assert result.exit_code == ExitCode.OK, result.message
    assert column(columns, data, "joint1.position")[0] == 0.0
    assert drive.emu.stats["busy"] >= 1 and drive.emu.stats["runs"] == 1
