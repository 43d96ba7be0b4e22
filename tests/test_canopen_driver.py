"""The ``canopen`` driver (drivers/canopen.py) through the emulated CiA 402 drive process on a
socketcand link (emulator/drive_server.py): a step of 1 rad settles in lockstep and in real
time; each way a run ends on a drive's fault (following error, an EMCY, a stalled drive whose
TPDOs stop, a lost heartbeat, a drive that never leaves Switch On Disabled) exits 3 with the
drive's code and text, the safe stop confirmed or not said, the log whole; a mode that is not
the actuator's command is refused at load naming both keys. Ephemeral ports, short timeouts."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rtloop.errors import ExitCode
from rtloop.runner.runlog import read_log
from rtloop.tools.cli import main
from runs import logged_ticks, run_logged, stop_line

ROOT = Path(__file__).resolve().parents[1]
STEP = ROOT / "configs" / "canopen_step.toml"


def run(tmp_path: Path, *args: str, name: str = "run") -> tuple[int, dict, list[dict], int]:
    """``rtloop run configs/canopen_step.toml ARGS`` in process (:func:`runs.run_logged`)."""
    return run_logged(STEP, tmp_path, *args, name=name)


def test_a_step_settles_through_the_drive_in_lockstep(tmp_path):
    code, summary, events, rows = run(tmp_path, "--clock", "lockstep", "--duration", "3")
    assert code == 0, summary["message"]
    assert summary["ticks"] == rows == 600
    assert summary["joints"]["joint1"]["final_abs_error"] < 0.02
    assert summary["joints"]["joint1"]["max_abs_error"] > 0.9  # it did step
    assert stop_line(events).startswith("safe stop confirmed")
    assert "SWITCH ON DISABLED" in stop_line(events)


def test_a_step_settles_through_the_drive_in_real_time(tmp_path):
    code, summary, events, rows = run(tmp_path, "--duration", "2.5",
                                      "--set", "driver.canopen.tpdo_timeout_ms=200.0")
    assert code == 0, summary["message"]
    assert summary["clock"] == "realtime" and summary["ticks_run"] == rows > 0
    assert summary["joints"]["joint1"]["final_abs_error"] < 0.02
    assert stop_line(events).startswith("safe stop confirmed")


def test_the_torque_mode_takes_a_torque_from_the_pid(tmp_path):
    code, summary, events, _ = run(
        tmp_path, "--clock", "lockstep", "--duration", "3",
        "--set", "driver.canopen.joints.joint1.mode=10",
        "--set", 'joints.joint1.actuator.command="torque"',
        "--set", "joints.joint1.actuator.max=20.0",
        "--set", 'joints.joint1.controller.pid.output="torque"',  # configs/step_torque.toml's
        "--set", "joints.joint1.controller.pid.kp=100.0",
        "--set", "joints.joint1.controller.pid.kd=60.0",
        "--set", "joints.joint1.controller.pid.gravity_voltage=0.25")
    assert code == 0, summary["message"]
    assert summary["joints"]["joint1"]["command_interface"] == "torque"
    assert summary["joints"]["joint1"]["final_abs_error"] < 0.02


def test_a_mode_that_is_not_the_actuators_command_is_refused_naming_both_keys(tmp_path, capsys):
    code = main(["run", str(STEP), "--clock", "lockstep", "--no-log",
                 "--set", "driver.canopen.joints.joint1.mode=10"])
    assert code == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert "joints.joint1.actuator.command" in err
    assert "driver.canopen.joints.joint1.mode" in err and "takes torque" in err


def test_a_following_error_ends_the_run_with_the_drives_code(tmp_path):
    """CSP with a window of 5 mrad: the drive's position loop lags a 1 rad step."""
    code, summary, events, rows = run(
        tmp_path, "--clock", "lockstep",
        "--set", "driver.canopen.joints.joint1.mode=8",
        "--set", "driver.canopen.joints.joint1.following_error_window=0.005",
        "--set", "driver.canopen.joints.joint1.following_error_timeout_ms=10",
        "--set", 'joints.joint1.actuator.command="position"',
        "--set", "joints.joint1.actuator.max=2.0",
        "--set", 'joints.joint1.controller.kind="forward"')
    assert code == ExitCode.DRIVER, summary["message"]
    assert "0x8611" in summary["message"] and "following error" in summary["message"]
    assert "joint joint1 (node 1)" in summary["message"]
    assert rows == summary["ticks_run"]
    assert stop_line(events).startswith("safe stop confirmed")  # a drive in Fault is stopped


def test_an_emcy_ends_the_run_with_its_code_and_text(tmp_path):
    """Over-current: the drive's i2t trips on a torque far above the motor's rated one."""
    code, summary, events, rows = run(
        tmp_path, "--clock", "lockstep",
        "--set", "driver.canopen.joints.joint1.mode=10",
        "--set", 'joints.joint1.actuator.command="torque"',
        "--set", "joints.joint1.actuator.max=20.0",
        "--set", 'joints.joint1.controller.pid.output="torque"',
        "--set", "joints.joint1.controller.pid.kp=200.0",
        "--set", "emulator.cia402.joints.joint1.rated_current_ma=100",
        "--set", "emulator.cia402.i2t_time=0.02")
    assert code == ExitCode.DRIVER, summary["message"]
    assert "EMCY 0x2310 (continuous over-current)" in summary["message"]
    assert rows == summary["ticks_run"] > 0
    assert stop_line(events).startswith("safe stop")


def test_a_drive_without_its_power_supply_stays_in_switch_on_disabled(tmp_path):
    code, summary, _, rows = run(tmp_path, "--clock", "lockstep",
                                 "--set", "emulator.cia402.supply_voltage=0.0")
    assert code == ExitCode.DRIVER
    message = summary["message"]
    assert "joint joint1 (node 1)" in message and "stays in SWITCH ON DISABLED" in message
    assert "under-voltage" in message or "supply" in message
    assert rows == 0


# ---------------------------------------------------------------- a stalled drive process


def start_drive(tmp_path: Path, clock: str) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-m", "emulator.drive_server", str(STEP),
                             "--kind", "cia402", "--port", "0", "--clock", clock],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    ready = json.loads(proc.stdout.readline())
    assert ready["ready"] is True
    return proc, int(ready["port"])



@pytest.mark.parametrize("clock, heartbeat, lost", [
    ("realtime", 1000.0, "no TPDO within 300 ms"),  # the TPDOs are missed first
    ("lockstep", 300.0, "no heartbeat for"),  # the lockstep wait (2 s) outlasts the heartbeat's
])
def test_a_stalled_drive_ends_the_run(tmp_path, clock, heartbeat, lost):
    proc, port = start_drive(tmp_path, clock)
    log, summary = tmp_path / "stalled.rtlog", tmp_path / "stalled.json"
    try:
        rtloop = subprocess.Popen(
            [sys.executable, "-m", "rtloop", "run", str(STEP), "--clock", clock,
             "--duration", "600", "--log", str(log), "--summary", str(summary),
             "--set", "driver.canopen.spawn_emulator=false",
             "--set", f"driver.canopen.port={port}",
             "--set", "driver.canopen.tpdo_timeout_ms=300.0",  # a loaded machine's
             "--set", f"driver.canopen.heartbeat_timeout_ms={heartbeat}",
             "--set", "driver.canopen.stop_timeout_ms=200.0"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60.0
        while logged_ticks(log) <= 100:
            assert rtloop.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        proc.send_signal(signal.SIGSTOP)
        _, err = rtloop.communicate(timeout=30)
        assert rtloop.returncode == ExitCode.DRIVER, err
        data = json.loads(summary.read_text())
        assert "joint joint1 (node 1)" in data["message"] and lost in data["message"]
        runlog = read_log(log)
        assert not runlog.damage and len(runlog.data) == data["ticks_run"] > 100
        (stop,) = [e for e in runlog.events if e["event"] == "safe_stop"]
        assert stop["message"].startswith("safe stop not confirmed")
        assert "silent" in stop["message"]
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
        proc.wait()


def test_the_units_are_the_drives_read_at_open(tmp_path, capsys):
    """Another encoder and gear on the drive's side (0x608F, 0x6091): the driver reads them over
    SDO and the step is the same 1 rad; a driver assuming 4096 increments would step 4x."""
    code, summary, _, _ = run(tmp_path, "--clock", "lockstep", "--duration", "3",
                              "--set", "emulator.cia402.joints.joint1.encoder_increments=1000",
                              "--set", "emulator.cia402.joints.joint1.gear_motor_revolutions=240",
                              "--set", "emulator.cia402.joints.joint1.gear_shaft_revolutions=2")
    assert code == 0, summary["message"]
    assert summary["joints"]["joint1"]["final_abs_error"] < 0.02
    assert "1000 increments a motor turn, gear 120" in capsys.readouterr().err
