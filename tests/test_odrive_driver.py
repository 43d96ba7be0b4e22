"""The ``odrive`` driver (drivers/odrive.py) through the emulated ODrive process on a socketcand
link (emulator/drive_server.py --kind odrive): a step of 1 rad settles in lockstep and in real
time, experiment 1's disturbance (as a load torque) is rejected; each way a run ends on an
axis's fault (its watchdog fired by a stalled loop, an estop from another node, a lost
heartbeat, an axis that never enters closed loop) exits 3 with the firmware's names, the safe
stop confirmed or its failure said, the log whole; the frames on the bus decode with cantools
and rtloop/wire/odrive.dbc; bad keys exit 2 naming the key. Ephemeral ports, short timeouts."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from rtloop.errors import ExitCode
from rtloop.runner.runlog import read_log
from rtloop.tools.cli import main
from rtloop.wire import odrive as od
from runs import logged_ticks, run_logged, stop_line

ROOT = Path(__file__).resolve().parents[1]
STEP = ROOT / "configs" / "odrive_step.toml"
DBC = ROOT / "rtloop" / "wire" / "odrive.dbc"
GEAR = 120.0
TORQUE = ["--set", 'driver.odrive.joints.joint1.control_mode="torque"',
          "--set", 'joints.joint1.actuator.command="torque"',
          "--set", "joints.joint1.actuator.max=40.0",
          "--set", 'joints.joint1.controller.pid.output="torque"',
          "--set", "joints.joint1.controller.pid.kp=100.0",
          "--set", "joints.joint1.controller.pid.kd=60.0",
          "--set", "joints.joint1.controller.pid.gravity_voltage=0.25"]


def run(tmp_path: Path, *args: str, name: str = "run") -> tuple[int, dict, list[dict], int]:
    """``rtloop run configs/odrive_step.toml ARGS`` in process (:func:`runs.run_logged`)."""
    return run_logged(STEP, tmp_path, *args, name=name)


def test_a_step_settles_through_the_odrive_in_lockstep(tmp_path, capsys):
    code, summary, events, rows = run(tmp_path, "--clock", "lockstep", "--duration", "3")
    assert code == 0, summary["message"]
    assert summary["ticks"] == rows == 600
    assert summary["joints"]["joint1"]["command_interface"] == "velocity"
    assert summary["joints"]["joint1"]["final_abs_error"] < 0.02
    assert summary["joints"]["joint1"]["max_abs_error"] > 0.9  # it did step
    assert stop_line(events).startswith("safe stop confirmed: Set_Axis_State IDLE")
    assert "joint joint1 (node 0) IDLE" in stop_line(events)
    assert "in closed loop after" in capsys.readouterr().err


@pytest.mark.parametrize("mode, sets", [
    ("torque", TORQUE),  # configs/step_torque.toml's gains; the drive's torque at the motor
    ("position", ["--set", 'driver.odrive.joints.joint1.control_mode="position"',
                  "--set", 'joints.joint1.actuator.command="position"',
                  "--set", "joints.joint1.actuator.max=2.0",
                  "--set", "driver.odrive.joints.joint1.vel_limit=25.0",  # 1.3 rad/s
                  "--set", 'joints.joint1.controller.kind="forward"']),  # the drive's loop
])
def test_a_step_settles_in_each_control_mode(tmp_path, mode, sets):
    code, summary, events, _ = run(tmp_path, "--clock", "lockstep", "--duration", "3", *sets)
    assert code == 0, summary["message"]
    assert summary["joints"]["joint1"]["command_interface"] == mode
    assert summary["joints"]["joint1"]["final_abs_error"] < 0.02
    assert stop_line(events).startswith("safe stop confirmed")


@pytest.mark.realtime
@pytest.mark.parametrize("estimates", ["request", "cyclic"])
def test_a_step_settles_through_the_odrive_in_real_time(tmp_path, estimates):
    """Asked each tick, or the axis's own every 5 ms (encoder_rate_ms), the newest taken."""
    code, summary, events, rows = run(tmp_path, "--duration", "2.5",
                                      "--set", f'driver.odrive.estimates="{estimates}"',
                                      "--set", "emulator.odrive.encoder_rate_ms="
                                               f"{5 if estimates == 'cyclic' else 0}",
                                      "--set", "driver.odrive.estimates_timeout_ms=300.0",
                                      "--set", "emulator.odrive.joints.joint1.watchdog_timeout=2.0",
                                      "--set", "driver.odrive.watchdog_timeout_ms=2000.0")
    assert code == 0, summary["message"]
    assert summary["clock"] == "realtime" and summary["ticks_run"] == rows > 0
    assert summary["joints"]["joint1"]["final_abs_error"] < 0.02
    requests = summary["driver"]["requests"]  # at open, and one a tick when asked
    assert requests > rows if estimates == "request" else requests < 100
    assert stop_line(events).startswith("safe stop confirmed")


def test_experiment_1s_disturbance_is_rejected_in_torque_control(tmp_path):
    """(65)'s steps at 4, 10, 16 s as a load torque: 4 N m a volt of the paper's (the arm's
    motor at stall, Km / r / R), 80, -40, 20 N m; the PID's integral takes it out."""
    log = tmp_path / "dist.rtlog"
    code = main(["run", str(STEP), "--clock", "lockstep", "--duration", "20", "--log", str(log),
                 "--summary", str(tmp_path / "s.json"), *TORQUE,
                 "--set", "joints.joint1.controller.pid.ki=200.0",
                 "--set", "joints.joint1.limits.speed=3.0",
                 "--set", 'joints.joint1.disturbance={kind="steps", times=[4.0, 10.0, 16.0], '
                          'values=[80.0, -40.0, 20.0]}'])
    assert code == 0
    data = read_log(log)
    t = data.data[:, data.columns.index("t")]
    e = np.abs(data.data[:, data.columns.index("joint1.error")])
    for start, end in ((4.0, 10.0), (10.0, 16.0), (16.0, 20.0)):
        assert np.max(e[(t >= start) & (t < end)]) > 0.1  # the disturbance moved the joint
        assert np.max(e[(t >= end - 1.0) & (t < end)]) < 0.03  # and was rejected


def test_a_mode_that_is_not_the_actuators_command_is_refused_naming_both_keys(capsys):
    code = main(["run", str(STEP), "--clock", "lockstep", "--no-log",
                 "--set", 'driver.odrive.joints.joint1.control_mode="torque"'])
    assert code == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert "joints.joint1.actuator.command" in err
    assert "driver.odrive.joints.joint1.control_mode" in err


@pytest.mark.parametrize("override, key", [
    ("driver.odrive.joints.joint1.gear=120.0", "driver.odrive.joints.joint1.gear"),
    ('driver.odrive.joints.joint1.control_mode="current"',
     "driver.odrive.joints.joint1.control_mode"),
    ("driver.odrive.joints.joint1.node_id=64", "driver.odrive.joints.joint1.node_id"),
    ("driver.odrive.joints.joint1.current_lim=-1.0", "driver.odrive.joints.joint1.current_lim"),
    ("driver.odrive.joints.joint1.vel_gain=0.2",
     "driver.odrive.joints.joint1.vel_integrator_gain"),
    ("driver.odrive.watchdog_timeout_ms=5.0", "driver.odrive.watchdog_timeout_ms"),
    ('driver.odrive.estimates="cyclic"', "driver.odrive.estimates"),  # lockstep
    ("driver.odrive.heartbeat_timeout=1.0", "driver.odrive.heartbeat_timeout"),
    ('driver.odrive.interface="socketcan"', "run.clock"),  # a real bus cannot be stepped
    ("driver.odrive.remote_requests=true", "driver.odrive.remote_requests"),  # socketcand
])
def test_a_bad_key_exits_2_naming_it(capsys, override, key):
    code = main(["run", str(STEP), "--clock", "lockstep", "--no-log", "--set", override])
    assert code == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert f"odrive_step.toml: {key}:" in err and "Traceback" not in err


def test_an_odrive_never_in_closed_loop_fails_the_open_by_name(tmp_path):
    """A stock axis (motor and encoder not calibrated) refuses closed loop: INVALID_STATE."""
    code, summary, _, rows = run(tmp_path, "--clock", "lockstep",
                                 "--set", "emulator.odrive.joints.joint1.calibrated=false")
    assert code == ExitCode.DRIVER
    message = summary["message"]
    assert "joint joint1 (node 0)" in message and "stays in IDLE" in message
    assert "INVALID_STATE" in message and "FULL_CALIBRATION_SEQUENCE" in message
    assert rows == 0


def test_no_heartbeat_at_open_names_the_node(tmp_path):
    code, summary, _, rows = run(tmp_path, "--clock", "lockstep",
                                 "--set", "driver.odrive.open_timeout_ms=300.0",
                                 "--set", "driver.odrive.joints.joint1.node_id=5")
    assert code == ExitCode.DRIVER
    assert "no heartbeat within 300 ms from joint joint1 (node 5)" in summary["message"]
    assert "axis.config.can.node_id" in summary["message"] and rows == 0


# ---------------------------------------------------------------- processes


def start_drive(clock: str, *sets: str) -> tuple[subprocess.Popen, int]:
    args = [a for s in sets for a in ("--set", s)]
    proc = subprocess.Popen([sys.executable, "-m", "emulator.drive_server", str(STEP),
                             "--kind", "odrive", "--port", "0", "--clock", clock, *args],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    ready = json.loads(proc.stdout.readline())
    assert ready["ready"] is True
    return proc, int(ready["port"])


def stop_drive(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGCONT)
    proc.kill()
    proc.wait()



def rtloop(tmp_path: Path, clock: str, *sets: str) -> tuple[subprocess.Popen, Path, Path]:
    log, summary = tmp_path / "run.rtlog", tmp_path / "run.json"
    args = [a for s in sets for a in ("--set", s)]
    proc = subprocess.Popen([sys.executable, "-m", "rtloop", "run", str(STEP), "--clock", clock,
                             "--duration", "600", "--log", str(log), "--summary", str(summary),
                             *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    return proc, log, summary


def wait_ticks(proc: subprocess.Popen, log: Path, ticks: int = 100) -> None:
    deadline = time.monotonic() + 60.0
    while logged_ticks(log) <= ticks:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)


def ended(proc: subprocess.Popen, summary: Path, log: Path) -> tuple[str, str]:
    """The run's message and its safe stop's, once it exited 3 with its log whole."""
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == ExitCode.DRIVER, err
    data = json.loads(summary.read_text())
    runlog = read_log(log)
    assert not runlog.damage and len(runlog.data) == data["ticks_run"] > 100
    return data["message"], stop_line(runlog.events)


def test_the_watchdog_idles_the_axis_of_a_stalled_loop(tmp_path):
    """The loop stops feeding the axis (its process stopped for longer than the watchdog's
    250 ms): WATCHDOG_TIMER_EXPIRED, the axis IDLE; resumed, the run ends on it."""
    proc, log, summary = rtloop(tmp_path, "lockstep")
    try:
        wait_ticks(proc, log)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.8)
        proc.send_signal(signal.SIGCONT)
        message, stop = ended(proc, summary, log)
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
        proc.wait()
    assert "joint joint1 (node 0) left closed loop: IDLE, WATCHDOG_TIMER_EXPIRED" in message
    assert "no frame reached the axis within its 250 ms" in message
    assert stop.startswith("safe stop confirmed")
    assert "IDLE (WATCHDOG_TIMER_EXPIRED)" in stop


def test_an_estop_from_another_node_ends_the_run_by_name(tmp_path):
    drive, port = start_drive("lockstep")
    other = None
    try:
        proc, log, summary = rtloop(tmp_path, "lockstep", "driver.odrive.spawn_emulator=false",
                                    f"driver.odrive.port={port}")
        try:
            wait_ticks(proc, log)
            other = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1",
                            port=port, tcp_tune=True)
            other.send(can.Message(arbitration_id=od.frame_id(0, od.ESTOP), data=b"",
                                   is_extended_id=False))
            message, stop = ended(proc, summary, log)
        finally:
            proc.kill()
            proc.wait()
    finally:
        if other is not None:
            other.shutdown()
        stop_drive(drive)
    assert "joint joint1 (node 0) left closed loop: IDLE, ESTOP_REQUESTED" in message
    assert stop.startswith("safe stop confirmed") and "IDLE (ESTOP_REQUESTED)" in stop


@pytest.mark.parametrize("clock, heartbeat, lost", [
    ("realtime", 1000.0, "no answer to Get_Encoder_Estimates within 300 ms"),
    ("lockstep", 300.0, "no heartbeat for 300 ms"),  # the lockstep wait (2 s) outlasts it
])
def test_a_stalled_odrive_ends_the_run(tmp_path, clock, heartbeat, lost):
    drive, port = start_drive(clock, "emulator.odrive.joints.joint1.watchdog_timeout=2.0")
    try:
        proc, log, summary = rtloop(tmp_path, clock, "driver.odrive.spawn_emulator=false",
                                    f"driver.odrive.port={port}",
                                    "driver.odrive.estimates_timeout_ms=300.0",
                                    f"driver.odrive.heartbeat_timeout_ms={heartbeat}",
                                    "driver.odrive.watchdog_timeout_ms=2000.0",
                                    "driver.odrive.stop_timeout_ms=200.0")
        try:
            wait_ticks(proc, log)
            drive.send_signal(signal.SIGSTOP)
            message, stop = ended(proc, summary, log)
        finally:
            proc.kill()
            proc.wait()
    finally:
        stop_drive(drive)
    assert "joint joint1 (node 0)" in message and lost in message
    assert stop.startswith("safe stop not confirmed within 200 ms")
    assert "no heartbeat, silent" in stop


# ---------------------------------------------------------------- the frames on the bus


def test_the_frames_on_the_bus_decode_with_the_dbc(tmp_path):
    """A second client on the link sees every frame of a lockstep run; rtloop's DBC decodes
    each (a request, without data, shares its answer's id): the setpoints are the log's
    velocity commands in motor turn/s through the gear, the answers the log's positions."""
    db = cantools.database.load_file(str(DBC))
    drive, port = start_drive("lockstep")
    frames: list[can.Message] = []
    stop = threading.Event()
    sniffer = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port,
                      tcp_tune=True)

    def sniff() -> None:
        while not stop.is_set():
            msg = sniffer.recv(0.05)
            if msg is not None:
                frames.append(msg)

    thread = threading.Thread(target=sniff, daemon=True)
    thread.start()
    try:
        time.sleep(0.2)  # the server's grace before a silent client gets frames
        log = tmp_path / "bus.rtlog"
        code = main(["run", str(STEP), "--clock", "lockstep", "--duration", "1.0", "--log",
                     str(log), "--summary", str(tmp_path / "s.json"),
                     "--set", "driver.odrive.spawn_emulator=false",
                     "--set", f"driver.odrive.port={port}"])
        assert code == 0
        time.sleep(0.3)
    finally:
        stop.set()
        thread.join(2.0)
        sniffer.shutdown()
        stop_drive(drive)
    decoded: dict[str, list[dict]] = {}
    requests = 0
    for m in frames:
        assert not m.is_extended_id and od.split_id(m.arbitration_id)[0] == 0
        if not m.data and od.split_id(m.arbitration_id)[1] != od.CLEAR_ERRORS:
            requests += 1
            continue
        message = db.get_message_by_frame_id(m.arbitration_id)
        decoded.setdefault(message.name, []).append(
            db.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False))
    runlog = read_log(log)
    applied = runlog.data[:, runlog.columns.index("joint1.velocity_applied")]
    position = runlog.data[:, runlog.columns.index("joint1.position")]
    setpoints = [d["Input_Vel"] for d in decoded["Axis0_Set_Input_Vel"]]
    assert len(setpoints) == len(applied) + 1  # and the hold at open
    assert setpoints[0] == 0.0
    assert np.allclose(setpoints[1:], applied * GEAR / (2 * math.pi), rtol=1e-6, atol=1e-6)
    assert all(d["Input_Torque_FF"] == 0.0 for d in decoded["Axis0_Set_Input_Vel"])
    # Every request answered: at open the zero, the feeds while closed loop is confirmed and
    # the hold; then one a tick, whose answer the next tick reads.
    answers = decoded["Axis0_Get_Encoder_Estimates"]
    assert len(answers) == requests >= len(applied) + 2
    turns = np.array([d["Pos_Estimate"] for d in answers])
    read = turns[-len(applied) - 1:-1]
    assert np.allclose((read - turns[0]) * 2 * math.pi / GEAR, position, atol=1e-5)
    assert decoded["Axis0_Set_Controller_Mode"] == [{"Control_Mode": od.VELOCITY_CONTROL,
                                                     "Input_Mode": od.PASSTHROUGH}]
    assert decoded["Axis0_Set_Limits"] == [{"Velocity_Limit": 30.0, "Current_Limit": 10.0}]
    states = [d["Axis_Requested_State"] for d in decoded["Axis0_Set_Axis_State"]]
    assert states[0] == od.CLOSED_LOOP_CONTROL and set(states[1:]) == {od.IDLE}
    heartbeats = [d["Axis_State"] for d in decoded["Axis0_Heartbeat"]]
    assert od.CLOSED_LOOP_CONTROL in heartbeats and heartbeats[-1] == od.IDLE


# ---------------------------------------------------------------- in process, a virtual bus


@contextmanager
def virtual_axis(channel: str, *sets: str) -> Iterator[tuple[Any, Any]]:
    """The emulated axis of the step config with ``sets`` on python-can's virtual bus
    ``channel``, served by a thread, and the driver of that config (not opened yet): the axis
    and the driver, closed and stopped after."""
    from drivers import make_driver
    from emulator import drive_server
    from rtloop.config.schema import load_config

    overrides = ['run.clock="lockstep"', 'driver.odrive.interface="virtual"',
                 f'driver.odrive.channel="{channel}"', "driver.odrive.spawn_emulator=false",
                 *sets]
    bus = can.Bus(interface="virtual", channel=channel)
    emu = drive_server.build_drives(drive_server.load_config(STEP, overrides), "odrive", bus)
    stop = threading.Event()
    thread = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    thread.start()
    driver = make_driver(load_config(STEP, overrides))
    try:
        yield emu, driver
    finally:
        driver.close()
        stop.set()
        thread.join(2.0)
        bus.shutdown()


@pytest.mark.parametrize("remote", [False, True])
def test_the_components_errors_are_asked_for_and_named(tmp_path, remote):
    """The heartbeat flags the motor's and the controller's errors: the driver asks for both
    words (Get_Motor_Error, Get_Controller_Error) and names their bits as the firmware does.
    The emulated axis on python-can's virtual bus, in a thread; its errors set on it. The
    requests as frames without data, or as remote frames (``remote_requests``)."""
    from rtloop.errors import DriverError

    channel = f"test-odrive-driver-{tmp_path.name}"
    sniffer = can.Bus(interface="virtual", channel=channel, rx_queue_size=100_000)
    try:
        with virtual_axis(channel, "emulator.odrive.heartbeat_rate_ms=10",
                          "driver.odrive.remote_requests="
                          + ("true" if remote else "false")) as (emu, driver):
            driver.open()
            for _ in range(20):
                driver.read()
                driver.write([0.1])
            axis = emu.axes[0]
            axis.motor_error |= 0x1000  # CURRENT_LIMIT_VIOLATION
            axis.controller_error |= od.CONTROLLER_OVERSPEED
            axis.fail(od.ERROR_MOTOR_FAILED | od.ERROR_CONTROLLER_FAILED)
            with pytest.raises(DriverError) as raised:
                for _ in range(10_000):  # until a heartbeat tells (every 10 ms of wall time)
                    driver.read()
                    driver.write([0.1])
            assert str(raised.value) == (
                "joint joint1 (node 0) left closed loop: IDLE, MOTOR_FAILED CONTROLLER_FAILED "
                "(motor: CURRENT_LIMIT_VIOLATION) (controller: OVERSPEED)")
            assert driver.safe_stop().startswith("safe stop confirmed")
            assert emu.stats["requests"] > 20  # each tick's, answered
        requests = []
        while (m := sniffer.recv(0.0)) is not None:
            if od.split_id(m.arbitration_id)[1] == od.GET_ENCODER_ESTIMATES and (
                    m.is_remote_frame or not m.data):
                requests.append(m.is_remote_frame)
        assert len(requests) > 20 and set(requests) == {remote}
    finally:
        sniffer.shutdown()


def test_a_failing_send_names_the_bus_as_the_other_bus_drivers_do(tmp_path):
    """A send that fails is a DriverError naming the bus by interface and channel (and a
    socketcand's host and the port it was opened on), the words of the can and canopen
    drivers (drivers.bus). The emulated axis on python-can's virtual bus, in a thread."""
    from rtloop.errors import DriverError

    channel = f"test-odrive-send-{tmp_path.name}"
    with virtual_axis(channel) as (_, driver):
        driver.open()
        driver.bus.shutdown()  # the virtual bus refuses to send once shut down
        with pytest.raises(DriverError) as raised:
            driver.write([0.0])
    assert str(raised.value).startswith(f"CAN send failed (virtual {channel}): "), raised.value
