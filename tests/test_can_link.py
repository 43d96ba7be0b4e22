"""The CAN driver (drivers/can.py) against the emulated drive: in-process on python-can's
virtual bus (the drive in a thread), and as two processes over the socketcand protocol with
python-can's stock client (emulator/can_server.py, emulator/socketcand_server.py). Lockstep
throughout, except one realtime smoke run."""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.socketcand.socketcand import (
    convert_ascii_message_to_can_message,
    convert_can_message_to_ascii_message,
)
from hypothesis import given
from hypothesis import strategies as st

from drivers import make_driver
from drivers.base import Driver
from emulator import can_server
from emulator.config import load_emulator_config, parse_emulator_config
from emulator.socketcand_server import format_frame, parse_send
from rtloop.config.schema import load_config
from rtloop.core.clock import make_clock
from rtloop.core.loop import Loop
from rtloop.errors import ConfigError, DriverError, ExitCode
from rtloop.runner.runlog import read_log
from rtloop.wire import vesc
from runs import logged_ticks

ROOT = Path(__file__).resolve().parents[1]
STEP = ROOT / "configs" / "can_step.toml"
_channels = itertools.count()


def virtual_config(*overrides: str):
    channel = f"test-link-{os.getpid()}-{next(_channels)}"
    return load_config(STEP, ['driver.can.interface="virtual"', f'driver.can.channel="{channel}"',
                              "driver.can.spawn_emulator=false", *overrides])


class Rows:
    """A loop sink that keeps every row."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def record(self, row) -> None:
        self.rows.append(list(row))


class Sniffer:
    """Another node on the virtual bus: keeps every frame it sees."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def frames(self) -> list[can.Message]:
        out = []
        msg = self.bus.recv(0.0)
        while msg is not None:
            out.append(msg)
            msg = self.bus.recv(0.0)
        self.bus.shutdown()
        return out


class VirtualDrive:
    """The emulated drive of ``config`` on its virtual bus, served by a thread.

    ``answer_ticks``: stop answering after that many control periods (a drive that dies).
    ``junk``: on each command, also put frames on the bus that the driver must ignore.
    """

    def __init__(self, config, answer_ticks: int | None = None, junk: bool = False) -> None:
        self.bus = can.Bus(interface="virtual", channel=config.driver.channel)
        self.emu = can_server.build_drives(parse_emulator_config(config.raw, config.file),
                                           self.bus)
        self.limit = None if answer_ticks is None else answer_ticks * config.physics_substeps
        self.junk = can.Bus(interface="virtual", channel=config.driver.channel) if junk else None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)

    def _serve(self) -> None:
        emu = self.emu
        while not self.stop.is_set() and (self.limit is None or emu.steps < self.limit):
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            if self.junk is not None and vesc.split_id(msg.arbitration_id)[0] == vesc.SET_DUTY:
                for bad in (
                    can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False),
                    can.Message(arbitration_id=vesc.frame_id(vesc.STATUS, 1), data=b"\x00" * 7,
                                is_extended_id=True),  # too short
                    can.Message(arbitration_id=vesc.frame_id(vesc.STATUS_4, 9), data=bytes(8),
                                is_extended_id=True),  # another drive
                    can.Message(arbitration_id=vesc.frame_id(vesc.PONG, 254), data=b"\x09\x00",
                                is_extended_id=True),  # a PONG from a drive we did not ping
                    can.Message(arbitration_id=vesc.frame_id(0x55, 1), data=bytes(3),
                                is_extended_id=True),  # no such packet
                ):
                    self.junk.send(bad)  # a third node: the driver and the drive see it
            emu.handle(msg)

    def __enter__(self) -> VirtualDrive:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.bus.shutdown()
        if self.junk is not None:
            self.junk.shutdown()


def run(config, drive: VirtualDrive | None = None):
    driver = make_driver(config)
    rows = Rows()
    loop = Loop(config, driver, make_clock(config.run.clock, config.run.period), sinks=[rows])
    if drive is None:
        result = loop.run()
    else:
        with drive:
            result = loop.run()
    return result, np.array(rows.rows), loop.columns, driver


def column(columns, data, name):
    return data[:, columns.index(name)]


# ---------------------------------------------------------------------------- in-process


def test_closed_loop_over_the_virtual_bus_tracks_the_in_process_plant():
    config = virtual_config("run.duration=3.0")
    result, data, columns, driver = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.OK, result.message
    assert len(data) == 600
    # The same run on the in-process plant with ideal sensors: the CAN path only quantises.
    ideal = load_config(STEP, ["run.duration=3.0", 'driver.kind="inprocess"',
                               "driver.inprocess.sensors.enabled=false"])
    ref, ref_data, _, _ = run(ideal)
    assert ref.exit_code == ExitCode.OK
    q = column(columns, data, "joint1.position")
    q_ref = column(columns, ref_data, "joint1.position")
    assert np.max(np.abs(q - q_ref)) < 5e-3
    assert np.max(q) > 0.9  # it did move: the step
    w = column(columns, data, "joint1.velocity")
    assert np.max(np.abs(w - column(columns, ref_data, "joint1.velocity"))) < 0.05
    assert driver.stats["foreign"] == 0 and driver.stats["malformed"] == 0


def test_a_bus_that_fails_under_the_driver_is_named_as_its_open_names_it():
    # A send or a receive that fails is a DriverError naming the bus as the odrive and
    # canopen drivers name theirs (drivers.bus): interface, channel (and a socketcand's host
    # and port). python-can's virtual bus refuses both once it is shut down.
    config = virtual_config()
    driver = make_driver(config)
    with VirtualDrive(config):
        try:
            driver.open()
            driver.bus.shutdown()
            with pytest.raises(DriverError) as sent:
                driver.write([0.0])
            with pytest.raises(DriverError) as received:
                driver.read()
        finally:
            driver.close()
    where = f"(virtual {config.driver.channel}): "
    assert str(sent.value).startswith("CAN send failed " + where), sent.value
    assert str(received.value).startswith("CAN receive failed " + where), received.value
    assert "\n" not in str(sent.value) + str(received.value)


def test_the_arm_plant_behind_the_drive():
    # The electrically driven arm of (1)-(8): a DC motor from its data (R, Km, Kb, Jm, Bm, gear).
    config = virtual_config("run.duration=2.0", 'plant.kind="arm"')
    result, data, columns, _ = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.OK, result.message
    assert np.max(column(columns, data, "joint1.position")) > 0.9


def test_two_drives_on_the_two_link_arm():
    joint2 = ['joints.joint2.reference={kind = "step", time = 0.0, initial = 0.0, final = 0.5}',
              'joints.joint2.controller.kind="without_rac"', "joints.joint2.controller.K=[64, 16]",
              "driver.can.joints.joint2.controller_id=2",
              "driver.can.joints.joint2.gear_ratio=120.0"]
    config = virtual_config("run.duration=2.0", 'plant.kind="arm"', "plant.arm.links=2", *joint2)
    sniffer = Sniffer(config.driver.channel)
    result, data, columns, _ = run(config, VirtualDrive(config))
    frames = sniffer.frames()
    assert result.exit_code == ExitCode.OK, result.message
    assert np.max(column(columns, data, "joint1.position")) > 0.9
    assert np.max(column(columns, data, "joint2.position")) > 0.4
    duty_ids = {m.arbitration_id for m in frames if vesc.split_id(m.arbitration_id)[0] == 0}
    assert duty_ids == {vesc.frame_id(vesc.SET_DUTY, 1), vesc.frame_id(vesc.SET_DUTY, 2)}


def test_a_reversed_drive_gives_the_same_joint_motion_with_negative_duty():
    plain = virtual_config("run.duration=1.0")
    _, data, columns, _ = run(plain, VirtualDrive(plain))
    config = virtual_config("run.duration=1.0", "driver.can.joints.joint1.sign=-1")
    sniffer = Sniffer(config.driver.channel)
    result, reversed_data, _, _ = run(config, VirtualDrive(config))
    frames = sniffer.frames()
    assert result.exit_code == ExitCode.OK
    # Within one tachometer count (6 x 7 pole pairs x 120 a joint turn): the counts of a
    # reversed motor fall on the other side of the same angle.
    count = 2 * np.pi / 5040
    assert np.max(np.abs(column(columns, data, "joint1.position")
                         - column(columns, reversed_data, "joint1.position"))) <= count + 1e-9
    duties = [vesc.decode_set_duty(m.data) for m in frames
              if m.arbitration_id == vesc.frame_id(vesc.SET_DUTY, 1)]
    volts = column(columns, reversed_data, "joint1.voltage_applied")
    assert volts[0] > 11.9 and duties[0] == pytest.approx(-volts[0] / 24.0, abs=1e-5)


def test_a_drive_that_stops_answering_ends_in_a_safe_stop():
    config = virtual_config("driver.can.lockstep_timeout_ms=500.0")
    sniffer = Sniffer(config.driver.channel)
    result, data, _, driver = run(config, VirtualDrive(config, answer_ticks=50))
    frames = sniffer.frames()
    assert result.exit_code == ExitCode.DRIVER
    assert "silent" in result.message and "joint1 (id 1)" in result.message
    # Ticks 0..50 ran (tick 50 read the answer to command 49); command 50 got no answer.
    assert result.ticks == 51 and len(data) == 51
    commands = [vesc.decode_set_duty(m.data) for m in frames
                if m.arbitration_id == vesc.frame_id(vesc.SET_DUTY, 1)]
    # 51 ticks, then the safe stop: duty 0 every period until the drive's command timeout
    # (1000 ms), since no status confirms it; the message says so.
    assert abs(commands[50]) > 0.1 and all(c == 0.0 for c in commands[51:])
    assert 100 <= len(commands) - 51 <= 201
    assert "safe stop not confirmed" in result.message and "1000 ms" in result.message


def test_no_drive_on_the_bus_fails_at_open():
    config = virtual_config("driver.can.ping_timeout_ms=100.0")
    result, data, _, _ = run(config)
    assert result.exit_code == ExitCode.DRIVER and len(data) == 0
    assert "no PONG" in result.message and "joint1 (id 1)" in result.message


def test_a_supply_too_low_for_vmax_fails_at_open():
    # A config error since the safety envelope checks vmax against every driver's hardware
    # (was a driver error, exit 3): the key to change is vmax, the drive is fine.
    config = virtual_config("emulator.can.v_in=12.0")
    result, _, _, _ = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.CONFIG
    assert "11.4 V" in result.message and "joints.joint1.vmax: 12 V" in result.message


def test_junk_on_the_bus_is_ignored_and_counted():
    clean = virtual_config("run.duration=1.0")
    _, clean_data, _, _ = run(clean, VirtualDrive(clean))
    config = virtual_config("run.duration=1.0")
    drive = VirtualDrive(config, junk=True)
    result, data, _, driver = run(config, drive)
    assert result.exit_code == ExitCode.OK
    assert np.array_equal(data, clean_data)  # bit for bit: the junk changed nothing
    assert driver.stats["malformed"] > 0 and driver.stats["foreign"] > 0
    assert drive.emu.stats["foreign"] > 0 and drive.emu.stats["unknown"] > 0


ENCODER = ['emulator.can.joints.joint1.position_sensor="encoder"',
           "driver.can.joints.joint1.encoder=true"]


@pytest.mark.parametrize("source", ["pid_pos", "both"])
def test_a_status_rate_too_low_to_unwrap_pid_pos_is_detected(source):
    # 5000 motor turns per joint turn: the motor turns more than a quarter turn between statuses.
    config = virtual_config("driver.can.joints.joint1.gear_ratio=5000.0", *ENCODER,
                            f'driver.can.joints.joint1.position_source="{source}"')
    result, _, _, _ = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.DRIVER
    assert "status rate is too low" in result.message and "pid_pos" in result.message


def test_the_tachometer_never_aliases():
    # The same shaft speed on the tachometer (counted by the drive, not sampled): the run is fine.
    config = virtual_config("driver.can.joints.joint1.gear_ratio=5000.0", "run.duration=2.0")
    result, data, columns, _ = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.OK, result.message
    assert np.max(column(columns, data, "joint1.position")) > 0.9


def test_both_sources_catch_a_drive_without_the_encoder_the_config_claims():
    # The driver believes in an encoder, the drive has none: its pid_pos is the electrical phase,
    # turning 7 times as fast as the shaft; the tachometer disagrees within a few ticks.
    config = virtual_config("driver.can.joints.joint1.encoder=true",
                            'driver.can.joints.joint1.position_source="both"')
    result, data, _, _ = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.DRIVER
    assert "disagree" in result.message and "no encoder" in result.message
    assert len(data) < 100


@pytest.mark.parametrize("override, key", [
    ('driver.can.interface="nosuchbus"', "driver.can.interface"),
    ("driver.can.joints.joint1.sign=0", "driver.can.joints.joint1.sign"),
    ("driver.can.joints.joint1.controller_id=300", "driver.can.joints.joint1.controller_id"),
    ("driver.can.joints.joint1.gear=2", "driver.can.joints.joint1.gear"),
    ("driver.can.host_id=1", "driver.can.host_id"),
    ("driver.can.emulator.min_duty=0.5", "driver.can.emulator"),  # moved to [emulator.can]
    ('driver.can.joints.joint1.position_source="pid_pos"',  # without encoder = true
     "driver.can.joints.joint1.position_source"),
    ('driver.can.joints.joint1.position_source="both"', "driver.can.joints.joint1.position_source"),
    ("driver.can.joints.joint1.p_pid_ang_div=0", "driver.can.joints.joint1.p_pid_ang_div"),
])
def test_config_errors_name_the_key(override, key):
    with pytest.raises(ConfigError) as err:
        load_config(STEP, [override])
    assert err.value.key == key


@pytest.mark.parametrize("override, key", [
    ("emulator.can.min_duty=0.99", "emulator.can.min_duty"),
    ("emulator.can.status_msgs_r1=64", "emulator.can.status_msgs_r1"),
    ("emulator.can.status_rate_1_hz=0", "emulator.can.status_rate_1_hz"),
    ('emulator.can.joints.joint1.position_sensor="resolver"',
     "emulator.can.joints.joint1.position_sensor"),
    ("emulator.can.joints.joint9.pole_pairs=7", "emulator.can.joints.joint9"),
    ("emulator.can.joints.joint1.colour=1", "emulator.can.joints.joint1.colour"),
])
def test_emulated_drive_errors_name_the_key_before_it_is_spawned(override, key):
    # The run's config reads [emulator.can] too: exit 2, no child started with a bad table.
    with pytest.raises(ConfigError) as err:
        load_config(STEP, [override])
    assert err.value.key == key


def test_a_real_bus_is_three_keys_away():
    # interface + channel + a realtime clock: the emulator is not spawned, the driver opens
    # SocketCAN's can0 (which this machine does not have: a clear driver error, exit 3, nothing
    # started). Lockstep is refused before that (next test).
    config = load_config(STEP, ['driver.can.interface="socketcan"', 'driver.can.channel="can0"',
                                'run.clock="realtime"'])
    assert config.driver.spawn_emulator is False
    result, data, _, driver = run(config)
    assert result.exit_code == ExitCode.DRIVER and len(data) == 0
    assert "cannot open the CAN bus (socketcan can0)" in result.message
    assert driver.server is None


REAL_BUSES = [['driver.can.interface="socketcan"'], ['driver.can.interface="pcan"'],
              ['driver.can.interface="kvaser"'], ['driver.can.interface="slcan"'],
              ['driver.can.host="192.0.2.7"']]  # a socketcand on another machine: a real bus


@pytest.mark.parametrize("real", REAL_BUSES)
def test_lockstep_on_a_real_bus_is_refused_before_anything_is_opened(real, monkeypatch):
    opened = []

    def refuse(*args, **kwargs):  # would open a bus or a socket: the test fails on it
        opened.append((args, kwargs))
        raise AssertionError("opened")

    monkeypatch.setattr(can, "Bus", refuse)
    monkeypatch.setattr(socket, "socket", refuse)
    monkeypatch.setattr(subprocess, "Popen", refuse)
    with pytest.raises(ConfigError) as err:
        load_config(STEP, real)  # [run] clock = "lockstep"
    assert err.value.key == "run.clock" and "cannot be stepped" in str(err.value)
    assert opened == []
    config = load_config(STEP, [*real, 'run.clock="realtime"'])  # realtime: it may be opened
    assert not make_driver(config).steppable and opened == []


class RealCard(Driver):
    """A driver kind of real hardware: it cannot be stepped."""

    kind = "realcard"
    steppable = False

    def read(self):
        raise AssertionError("never opened")

    def write(self, voltages):
        raise AssertionError("never opened")


def test_a_driver_class_that_cannot_be_stepped_is_refused_in_lockstep():
    # The general mechanism: a real card's driver sets Driver.steppable = False (no params rule).
    from drivers import registry

    card = f"{__name__}:RealCard"  # a kind by its import path
    assert not registry.steppable(card) and registry.steppable("inprocess")
    with pytest.raises(ConfigError) as err:
        registry.check_clock(card, None, "lockstep", "rig.toml")
    assert err.value.key == "run.clock" and f"the {card} driver's hardware" in str(err.value)
    registry.check_clock(card, None, "realtime", "rig.toml")  # realtime: fine
    with pytest.raises(ConfigError) as err:  # from a config, the same refusal
        load_config(STEP, [f'driver.kind="{card}"', "driver.realcard={}"])
    assert err.value.key == "run.clock"
    # The CAN driver's answer depends on its params: the class's property is not an answer.
    assert registry.steppable("can", load_config(STEP).driver)
    assert not registry.steppable("can", load_config(STEP, ['run.clock="realtime"',
                                                           'driver.can.interface="pcan"']).driver)


def test_lockstep_on_socketcan_exits_2_with_one_line():
    done = rtloop("run", str(STEP), "--no-log", "--set", 'driver.can.interface="socketcan"')
    assert done.returncode == ExitCode.CONFIG
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert "run.clock" in lines[0] and "socketcan can0" in lines[0] and "realtime" in lines[0]
    assert "can: position" not in done.stderr and done.stdout == ""


@pytest.mark.parametrize("override", ["driver.can.joints.other.controller_id=2",
                                      "driver.can.joints={}"])
def test_every_joint_needs_a_drive(override):
    with pytest.raises(ConfigError) as err:
        make_driver(load_config(STEP, [override]))
    assert err.value.key == "driver.can.joints"


# ---------------------------------------------------------------------------- two processes


def rtloop(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtloop", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


# The link-failure runs' drives release their motors after 200 ms without a command (both
# ends read it), so that the run's safe stop, which sends 0 until then, ends within 200 ms.
SHORT_COMMAND_TIMEOUT = "driver.can.command_timeout_ms=200.0"



def last_second(t, e, end):
    return np.max(np.abs(e[(t >= end - 1.0) & (t < end)]))


@pytest.mark.slow  # experiment 1 in full, twice, through the drive process over socketcand
def test_experiment_1_through_the_emulated_drive_process(tmp_path):
    logs = {}
    for kind in ("rac", "without_rac"):
        log = tmp_path / f"{kind}.rtlog"
        done = rtloop("run", str(STEP), "--log", str(log), "--summary", str(tmp_path / kind),
                      "--set", f'joints.joint1.controller.kind="{kind}"')
        assert done.returncode == 0, done.stderr
        summary = json.loads((tmp_path / kind).read_text())
        assert summary["ticks"] == 4000 and summary["clock"] == "lockstep"
        assert "0 malformed" in done.stderr and "4001 commands" in done.stderr  # + safe stop
        logs[kind] = read_log(log)
    rac, base = logs["rac"], logs["without_rac"]
    t = rac.data[:, rac.columns.index("t")]
    e = rac.data[:, rac.columns.index("joint1.error")]
    v = rac.data[:, rac.columns.index("joint1.voltage_applied")]
    for end in (10.0, 16.0, 20.0):  # the error vanishes between the disturbance jumps
        assert last_second(t, e, end) < 0.03, end
    e_base = base.data[:, base.columns.index("joint1.error")]
    between = (t >= 4.0) & (t <= 10.0)
    assert np.min(np.abs(e_base[between][200:])) > 0.2  # without the RAC it stays
    iae = np.sum(np.abs(e)) * 0.005
    assert iae < 0.5 * np.sum(np.abs(e_base)) * 0.005
    assert np.max(np.abs(v)) <= 12.0 and np.sum(np.abs(v) >= 12.0) > 10  # it saturates


@pytest.mark.realtime
def test_realtime_over_socketcand():
    done = rtloop("run", str(STEP), "--clock", "realtime", "--duration", "0.5", "--no-log",
                  "--set", "driver.can.status_timeout_ms=500.0")
    assert done.returncode == 0, done.stderr
    assert "100 ticks" in done.stdout


def test_the_emulator_process_dying_ends_the_run_in_a_safe_stop(tmp_path):
    server = subprocess.Popen([sys.executable, "-m", "emulator.can_server", str(STEP),
                               "--port", "0", "--set", SHORT_COMMAND_TIMEOUT], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        line = server.stdout.readline()
        ready = json.loads(line)
        assert ready["ready"] is True, line
        port = str(ready["port"])
        log = tmp_path / "killed.rtlog"
        run_ = subprocess.Popen([sys.executable, "-m", "rtloop", "run", str(STEP),
                                 "--duration", "600", "--log", str(log),
                                 "--set", "driver.can.spawn_emulator=false",
                                 "--set", f"driver.can.port={port}",
                                 "--set", "driver.can.lockstep_timeout_ms=500.0",
                                 "--set", SHORT_COMMAND_TIMEOUT,
                                 "--set", "telemetry.enabled=false"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        deadline = time.monotonic() + 60.0
        while logged_ticks(log) <= 200:  # it runs: ticks logged
            assert run_.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        server.send_signal(signal.SIGKILL)
        out, err = run_.communicate(timeout=30)
        assert run_.returncode == ExitCode.DRIVER, err
        assert "driver:" in out and ("silent" in err or "failed" in err)
        ticks = len(read_log(log).data)
        assert 200 < ticks < 120000  # ended mid-run, every tick up to the loss logged
    finally:
        server.kill()
        server.wait()


def _drive_process(port: str = "0") -> tuple[subprocess.Popen, str]:
    server = subprocess.Popen([sys.executable, "-m", "emulator.can_server", str(STEP),
                               "--port", port, "--set", SHORT_COMMAND_TIMEOUT], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    line = server.stdout.readline()
    ready = json.loads(line)
    assert ready["ready"] is True, line
    return server, str(ready["port"])


def _run_against(port: str, log: Path) -> subprocess.Popen:
    run_ = subprocess.Popen([sys.executable, "-m", "rtloop", "run", str(STEP),
                             "--duration", "600", "--log", str(log),
                             "--set", "driver.can.spawn_emulator=false",
                             "--set", f"driver.can.port={port}",
                             "--set", "driver.can.lockstep_timeout_ms=500.0",
                             "--set", SHORT_COMMAND_TIMEOUT, "--set", "telemetry.enabled=false"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60.0
    while logged_ticks(log) <= 200:  # it runs: ticks logged
        assert run_.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    return run_


def test_a_hung_drive_process_ends_the_run_in_a_safe_stop(tmp_path):
    """SIGSTOP: the TCP connection stays up, no frame comes."""
    server, port = _drive_process()
    try:
        log = tmp_path / "hung.rtlog"
        run_ = _run_against(port, log)
        server.send_signal(signal.SIGSTOP)
        hung = time.monotonic()
        out, err = run_.communicate(timeout=30)
        assert time.monotonic() - hung < 10.0
        assert run_.returncode == ExitCode.DRIVER, err
        assert "silent" in err
        assert 200 < len(read_log(log).data) < 120000
    finally:
        server.send_signal(signal.SIGCONT)
        server.kill()
        server.wait()


def test_a_drive_restarted_under_the_run_ends_it_in_a_safe_stop(tmp_path):
    """A new drive process on the same port: the run's link to the old one is gone, and the
    new drive's plant is not the run's; the run must stop, not carry on."""
    server, port = _drive_process()
    again = None
    try:
        log = tmp_path / "restarted.rtlog"
        run_ = _run_against(port, log)
        server.kill()
        server.wait()
        again, _ = _drive_process(port)
        out, err = run_.communicate(timeout=30)
        assert run_.returncode == ExitCode.DRIVER, err
        assert 200 < len(read_log(log).data) < 120000
    finally:
        for p in (server, again):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()


# ---------------------------------------------------------------------------- socketcand


@pytest.fixture
def served():
    """The emulated drive served by socketcand in a thread: yields (port, stats holder)."""
    config = load_emulator_config(STEP)
    stop = threading.Event()
    ready = threading.Event()
    box: dict = {}

    def target():
        box["stats"] = can_server.serve(config, ready=lambda h, p: (box.update(port=p),
                                                                     ready.set()), stop=stop)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    assert ready.wait(10)
    yield box
    stop.set()
    thread.join(5)


def test_the_stock_socketcand_client_pings_the_drive(served):
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=served["port"])
    try:
        # As the firmware: a PING gets its PONG and nothing else (lockstep: no time passes).
        bus.send(can.Message(arbitration_id=vesc.frame_id(vesc.PING, 1),
                             data=vesc.encode_ping(254), is_extended_id=True))
        pong = bus.recv(5.0)
        assert bus.recv(0.2) is None
        # The run's hello: the drive's clock, then the time-0 status set of a fresh run.
        bus.send(can.Message(arbitration_id=vesc.frame_id(vesc.RTLOOP_HELLO, 255),
                             data=vesc.encode_hello("lockstep", 0.005), is_extended_id=True))
        got = [bus.recv(5.0) for _ in range(4)]
    finally:
        bus.shutdown()
    assert vesc.split_id(pong.arbitration_id) == (vesc.PONG, 254) and pong.is_extended_id
    assert vesc.decode_pong(pong.data) == (1, 0)
    assert [vesc.split_id(m.arbitration_id) for m in got] == [
        (vesc.RTLOOP_HELLO_REPLY, 255), (vesc.STATUS, 1), (vesc.STATUS_4, 1), (vesc.STATUS_5, 1)]
    assert vesc.decode_hello_reply(got[0].data) == ("lockstep", 0.005, False)
    assert vesc.decode_status_5(got[3].data).v_in == 24.0


def _read_until(sock: socket.socket, text: str) -> str:
    got = ""
    sock.settimeout(5.0)
    while text not in got:
        chunk = sock.recv(4096).decode("ascii")
        assert chunk, f"connection closed, got {got!r}"
        got += chunk
    return got


def test_malformed_socketcand_input_is_counted_never_a_crash(served):
    sock = socket.create_connection(("127.0.0.1", served["port"]))
    try:
        assert _read_until(sock, "< hi >") == "< hi >"
        sock.sendall(b"hello world < send 00000001 4 0 0 0 0 >")  # text outside, send before open
        sock.sendall(b"<" + b"x" * 5000)  # a command that never ends
        sock.sendall(b"> \xff\xfe < open can9 >")
        assert "< error" in _read_until(sock, ">")
        sock.sendall(b"< open can0 >< rawmode >")
        _read_until(sock, "< ok >< ok >")
        for bad in (b"< send 1FFFFFFFF 1 0 >", b"< send 00000101 9 0 0 0 0 0 0 0 0 0 >",
                    b"< send zz 1 0 >", b"< send 00001101 2 fe >", b"< send 00001101 1 1fe >",
                    b"< send >", b"< frobnicate >", b"< send 800 0 >"):
            sock.sendall(bad)
        sock.sendall(b"< echo >")
        _read_until(sock, "< echo >")
        # Still serving: a PING to drive 1 gets its PONG.
        sock.sendall(b"< send 00001101 1 fe >")
        reply = _read_until(sock, "< frame 000012FE")
        while ">" not in reply[reply.index("< frame 000012FE"):]:
            reply += _read_until(sock, ">")
        pong = convert_ascii_message_to_can_message(reply[reply.index("< frame 000012FE"):]
                                                    .split(">")[0] + ">")
        assert pong.arbitration_id == 0x12FE and bytes(pong.data) == b"\x01\x00"
    finally:
        sock.close()
    # A second client after all that still gets a clean handshake from the stock client.
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=served["port"])
    bus.shutdown()


def test_socketcand_counters_after_malformed_input():
    config = load_emulator_config(STEP)
    stop = threading.Event()
    box: dict = {}
    ready = threading.Event()
    thread = threading.Thread(target=lambda: box.update(stats=can_server.serve(
        config, ready=lambda h, p: (box.update(port=p), ready.set()), stop=stop, once=True)))
    thread.start()
    assert ready.wait(10)
    sock = socket.create_connection(("127.0.0.1", box["port"]))
    _read_until(sock, "< hi >")
    sock.sendall(b"< open can0 >")
    _read_until(sock, "< ok >")
    sock.sendall(b"< rawmode >")
    _read_until(sock, "< ok >")
    sock.sendall(b"junk < send zz 1 0 > < send 00000001 3 0 0 0 > < send 00000007 4 0 0 0 0 >")
    sock.sendall(b"< echo >")
    _read_until(sock, "< echo >")
    sock.close()
    thread.join(10)
    assert not thread.is_alive()  # --once: the server ends when its client has gone
    socketcand, drives = box["stats"]["socketcand"], box["stats"]["drives"]
    assert socketcand["malformed"] == 2  # the text outside < > and the bad id
    assert socketcand["frames_in"] == 2
    assert drives["malformed"] == 1 and drives["foreign"] == 1  # 3-byte SET_DUTY; id 7


def test_frames_from_one_client_reach_the_others(served):
    a = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=served["port"])
    b = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=served["port"])
    try:
        b.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))  # b receives
        time.sleep(0.1)  # b's frame reaches the server first: b now receives
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(5.0)
        while got is not None and got.arbitration_id == 0x7FF:
            got = b.recv(5.0)
    finally:
        a.shutdown()
        b.shutdown()
    assert got.arbitration_id == 0x123 and not got.is_extended_id and bytes(got.data) == b"\x01\x02"


@given(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.booleans())
def test_our_frame_lines_are_the_stock_clients(arbitration_id, data, extended):
    if not extended:
        arbitration_id &= 0x7FF
    msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended,
                      timestamp=1234.5678)
    # What the stock client sends, we parse; what we send, the stock client parses.
    sent = convert_can_message_to_ascii_message(msg)
    assert sent.startswith("< send ") and sent.endswith(" >")
    parsed = parse_send(sent[1:-1].split()[1:])
    assert (parsed.arbitration_id, parsed.is_extended_id, bytes(parsed.data)) == (
        arbitration_id, extended, data)
    back = convert_ascii_message_to_can_message(format_frame(msg))
    assert (back.arbitration_id, back.is_extended_id, bytes(back.data)) == (
        arbitration_id, extended, data)
    assert back.timestamp == pytest.approx(1234.5678)


def test_a_drive_listening_beyond_loopback_says_so():
    server = subprocess.Popen([sys.executable, "-m", "emulator.can_server", str(STEP),
                               "--host", "0.0.0.0", "--port", "0"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert json.loads(server.stdout.readline())["ready"] is True
    finally:
        server.terminate()
        _, err = server.communicate(timeout=10)
    assert "beyond loopback, with no authentication" in err
