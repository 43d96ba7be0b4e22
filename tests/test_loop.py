"""The loop: the clamp, safe stops, exit codes, determinism, the run log and its export."""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest
from controller_cases import CASES
from hypothesis import given, settings
from hypothesis import strategies as st
from runs import CONFIGS, OFFLINE, OFFLINE_ARGS

from drivers import make_driver
from drivers.base import Driver, Sample
from rtloop.config.schema import load_config, parse_config
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import Loop, RunState, clamp
from rtloop.errors import ExitCode
from rtloop.runner.runlog import Recorder, read_log
from rtloop.tools.cli import main

STEP = CONFIGS / "step.toml"
any_float = st.floats(allow_nan=True, allow_infinity=True)


@given(any_float, st.floats(min_value=1e-3, max_value=1e3))
def test_clamp_is_always_finite_and_within_vmax(voltage, vmax):
    v = clamp(voltage, vmax)
    assert math.isfinite(v) and -vmax <= v <= vmax
    if math.isfinite(voltage) and abs(voltage) <= vmax:
        assert v == voltage


class ScriptedHardware(Driver):
    """Hardware that reports whatever the test scripts (a faulty sensor, a runaway joint) and
    keeps every voltage it is given."""

    kind = "scripted"

    def __init__(self, samples):
        self.samples = list(samples)
        self.written: list[list[float]] = []
        self.safe_stops = 0
        self.k = 0

    def read(self) -> Sample:
        q, qd = self.samples[min(self.k, len(self.samples) - 1)]
        return Sample(self.k * 0.005, [q], [qd])

    def write(self, voltages):
        self.written.append(list(voltages))
        self.k += 1

    def safe_stop(self):
        self.safe_stops += 1
        self.written.append([0.0])


def run_scripted(samples, *overrides, duration="0.1"):
    config = load_config(STEP, [*OFFLINE, "run.duration=" + duration, *overrides])
    hardware = ScriptedHardware(samples)
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    return loop, hardware, loop.run()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(any_float, any_float), min_size=1, max_size=20))
def test_the_voltage_written_is_always_finite_and_within_vmax(samples):
    loop, hardware, result = run_scripted(samples)
    for voltages in hardware.written:
        assert all(math.isfinite(v) and abs(v) <= 12.0 for v in voltages)
    assert hardware.written[-1] == [0.0]  # every run ends in a safe stop
    # (step.toml sets position and speed limits, so finite values beyond them trip: LIMIT)
    if all(math.isfinite(q) and math.isfinite(qd) for q, qd in samples):
        assert result.exit_code in (ExitCode.OK, ExitCode.CONTROLLER, ExitCode.LIMIT)
    else:
        assert result.exit_code in (ExitCode.SENSOR, ExitCode.CONTROLLER, ExitCode.LIMIT)


def test_a_nan_sensor_stops_safely_with_exit_4():
    loop, hardware, result = run_scripted([(0.0, 0.0)] * 5 + [(float("nan"), 0.0)])
    assert result.exit_code == ExitCode.SENSOR and "not finite" in result.message
    assert result.ticks == 5 and hardware.written[-1] == [0.0]
    assert loop.state is RunState.FAULT


def test_a_position_limit_stops_safely_with_exit_5():
    samples = [(0.1 * k, 0.0) for k in range(30)]
    loop, hardware, result = run_scripted(samples, "joints.joint1.limits.position=1.5")
    assert result.exit_code == ExitCode.LIMIT
    assert result.ticks == 16  # q = 1.6 at tick 16 trips before its control
    assert hardware.written[-1] == [0.0]


def test_a_speed_limit_stops_safely_with_exit_5():
    loop, hardware, result = run_scripted([(0.0, 0.0)] * 3 + [(0.0, 9.0)],
                                          "joints.joint1.limits.speed=5")
    assert result.exit_code == ExitCode.LIMIT and "speed" in result.message


def test_huge_sensor_values_are_clamped_or_stop_safely():
    loop, hardware, result = run_scripted([(1e300, -1e300)] * 3)
    assert all(abs(v[0]) <= 12.0 for v in hardware.written)
    # step.toml's limits (+-2 rad, +-1.5 rad/s) may trip first
    assert result.exit_code in (ExitCode.OK, ExitCode.CONTROLLER, ExitCode.LIMIT)


def test_request_stop_ends_at_a_tick_boundary_with_exit_130(tmp_path):
    config = load_config(STEP, OFFLINE)
    driver = make_driver(config)
    recorder = Recorder(tmp_path / "stop.rtlog", {"format": "rtloop-log", "columns": []})
    loop = Loop(config, driver, LockstepClock(config.run.period))
    recorder.header["columns"] = loop.columns
    recorder.open()
    loop.recorder = recorder
    original = loop.tick

    def tick(k):
        original(k)
        if k == 99:
            loop.request_stop("SIGTERM")

    loop.tick = tick
    result = loop.run()
    assert result.exit_code == ExitCode.INTERRUPTED and result.ticks == 100
    assert "SIGTERM" in result.message and driver.last_written == [0.0]
    log = read_log(tmp_path / "stop.rtlog")
    assert log.data.shape[0] == 100 and not log.truncated
    assert log.events[-1]["event"] == "interrupted"


def test_two_runs_with_the_same_seed_give_identical_logs(run_config):
    a = run_config("step.toml", "run.duration=5")
    b = run_config("step.toml", "run.duration=5")
    c = run_config("step.toml", "run.duration=5", "run.seed=2")
    assert a.log.columns == b.log.columns
    assert np.array_equal(a.log.data, b.log.data)
    assert not np.array_equal(a.log.data, c.log.data)


def test_summary_json_has_the_figures(run_config):
    run = run_config("step.toml", "run.duration=2")
    s = run.summary
    assert s["ticks"] == 400 and s["clock"] == "lockstep" and s["exit_reason"] == "completed"
    assert set(run.joint()) >= {"max_abs_error", "final_abs_error", "iae", "ise",
                                "max_abs_error_desired", "final_abs_error_desired",
                                "min_voltage", "max_voltage", "saturation_fraction"}
    e = run.log.column("joint1.error")
    assert run.joint()["max_abs_error"] == pytest.approx(np.abs(e).max())
    assert run.joint()["iae"] == pytest.approx(np.abs(e).sum() * 0.005)
    assert run.joint()["ise"] == pytest.approx((e**2).sum() * 0.005)
    assert run.log.end["ticks"] == 400  # the closing record holds the summary


def test_export_csv_round_trip(run_config, tmp_path, capsys):
    run = run_config("step.toml", "run.duration=1")
    log_path = tmp_path / "run0.rtlog"
    out = tmp_path / "run.csv"
    assert main(["export", str(log_path), "--csv", str(out)]) == 0
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    for name in ("t", "reference", "desired", "position", "velocity", "error",
                 "voltage_command", "disturbance", "voltage_applied", "nu", "aleph", "mu1",
                 "mu0_1", "mu0_2"):
        assert name == "t" or f"joint1.{name}" in header
    values = np.array(rows[1:], dtype=float)
    assert np.array_equal(values, run.log.data)


def test_a_log_cut_short_reads_up_to_the_last_whole_record(run_config, tmp_path):
    run_config("step.toml", "run.duration=1")
    data = (tmp_path / "run0.rtlog").read_bytes()
    full = read_log(tmp_path / "run0.rtlog")
    cut = tmp_path / "cut.rtlog"
    for fraction in (0.3, 0.77, 0.999):
        cut.write_bytes(data[: int(len(data) * fraction)])
        log = read_log(cut)
        assert log.truncated and log.end is None
        assert 0 < log.data.shape[0] <= full.data.shape[0]  # 0.999 cuts the closing map
        assert np.array_equal(log.data, full.data[: log.data.shape[0]])


def test_an_unwritable_log_directory_refuses_to_start(tmp_path, capsys):
    blocked = tmp_path / "blocked"
    blocked.write_text("a file, not a directory")
    code = main(["run", str(STEP), *OFFLINE_ARGS, "--log", str(blocked / "x.rtlog")])
    assert code == ExitCode.LOG
    assert "not starting" in capsys.readouterr().err


def test_export_of_a_non_log_says_so(tmp_path, capsys):
    junk = tmp_path / "junk.rtlog"
    junk.write_bytes(os.urandom(256))
    assert main(["export", str(junk), "--csv", str(tmp_path / "x.csv")]) == 2
    assert "run log" in capsys.readouterr().err


def test_cli_summary_file_and_print(tmp_path, capsys):
    summary = tmp_path / "s.json"
    assert main(["run", str(STEP), *OFFLINE_ARGS, "--duration", "0.5", "--out", str(tmp_path),
                 "--summary", str(summary)]) == 0
    out = capsys.readouterr().out
    assert "completed" in out and "joint1" in out and "log:" in out
    assert json.loads(summary.read_text())["ticks"] == 100
    assert len(list(tmp_path.glob("step-*.rtlog"))) == 1


def test_the_latch_boots_tripped_so_a_loop_not_armed_writes_zero_volts():
    config = load_config(STEP, OFFLINE)
    hardware = ScriptedHardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    loop.tick(0)  # never armed: the controller computes, nothing leaves the loop
    assert loop.last_row[loop.columns.index("joint1.voltage_command")] == pytest.approx(64.0)
    assert hardware.written == [[0.0]]


def test_a_fault_latches_until_an_explicit_reset():
    loop, hardware, result = run_scripted([(0.0, 0.0)] * 3 + [(float("nan"), 0.0)])
    assert result.exit_code == ExitCode.SENSOR and loop.latch.tripped
    assert "not finite" in loop.latch.reason
    with pytest.raises(RuntimeError, match="safety latch is tripped"):
        loop.run()
    loop.reset()
    hardware.k = 0
    hardware.samples = [(0.0, 0.0)] * 30
    assert loop.run().exit_code == ExitCode.OK


def test_a_frozen_position_while_the_tacho_says_moving_stops_safely():
    # 1 rad/s on the tacho, the potentiometer stuck from tick 10: 0.05 rad of mismatch
    # builds up in 50 ms, inside the check's 100 ms window
    samples = [(0.005 * k, 1.0) for k in range(10)] + [(0.045, 1.0)] * 40
    loop, hardware, result = run_scripted(samples, duration="0.25")
    assert result.exit_code == ExitCode.SENSOR and "unlike the velocity" in result.message
    assert 10 + 10 <= result.ticks <= 10 + 20 and hardware.written[-1] == [0.0]


def test_a_noisy_position_stops_safely_and_the_check_can_be_turned_off():
    import random

    rng = random.Random(1)
    samples = [(rng.gauss(0.0, 0.05), 0.0) for _ in range(100)]
    loop, hardware, result = run_scripted(samples, duration="0.5")
    assert result.exit_code == ExitCode.SENSOR
    loop, hardware, result = run_scripted(samples, "joints.joint1.limits.plausibility=0",
                                          duration="0.5")
    assert result.exit_code == ExitCode.OK


@pytest.mark.parametrize("driver", ["inprocess", "daq"])
def test_a_sensor_at_the_a_d_rail_is_out_of_range_and_stops_safely(run_config, driver):
    # 7 rad on a 1.5 V/rad potentiometer is 10.5 V: beyond the +-10 V range, the A/D's rail,
    # which is also what a broken wire pulled to the rail reads.
    run = run_config("step.toml", f'driver.kind="{driver}"', "plant.identified.initial_position=7")
    assert run.code == ExitCode.SENSOR
    assert "reads the A/D rail" in run.summary["message"]
    # it failed before its first tick: no empty log is left behind
    assert run.summary["ticks"] == 0 and run.log is None


# ---------------------------------------------------------------------------- anti-windup


def told_the_clamp(controller, told: list) -> None:
    """Record, in order, each step of a real controller and each excess the loop's clamp tells
    it (``clamp_feedback``); the controller still gets both."""
    step, feedback = controller.step, controller.clamp_feedback

    def recorded_step(reference, position, velocity):
        told.append("step")
        return step(reference, position, velocity)

    def recorded_feedback(excess):
        told.append(excess)
        feedback(excess)

    controller.step, controller.clamp_feedback = recorded_step, recorded_feedback


class Rows:
    """A sink that keeps every row (the loop's publish step)."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def record(self, row) -> None:
        self.rows.append(list(row))


def run_told(config, *ending: ExitCode):
    """Run ``config`` in lockstep with each controller's clamp feedback recorded (the run must
    end OK, or as ``ending`` allows): the loop, the rows, and per joint what its controller
    was told."""
    rows = Rows()
    driver = make_driver(config)
    written: list[list[float]] = []  # what the envelope let through, each tick
    write = driver.write
    driver.write = lambda voltages: (written.append(list(voltages)), write(voltages))[1]
    loop = Loop(config, driver, LockstepClock(config.run.period), sinks=[rows])
    told = [[] for _ in loop.controllers]
    for controller, record in zip(loop.controllers, told):
        told_the_clamp(controller, record)
    result = loop.run()
    assert result.exit_code in (ExitCode.OK, *ending), result.message
    data = np.array(rows.rows)
    loop.written = np.array(written[:len(data)])
    return loop, data, told


def cut_off(loop, data, joint: str):
    """Per tick, what the clamp cut off joint's request: command + disturbance - what the
    driver was told (the log's voltage_applied is what the motor got after the D/A)."""
    def column(name):
        return data[:, loop.columns.index(f"{joint}.{name}")]
    written = loop.written[:, [j.name for j in loop.joints].index(joint)]
    return column("voltage_command") + column("disturbance") - written


VOLTAGE_CASES = sorted(c for c in CASES if CASES[c]().joints[0].actuator.command == "voltage")


@pytest.mark.parametrize("case", VOLTAGE_CASES)
def test_every_controller_is_told_after_its_step_what_the_clamp_cut_off(case):
    """The anti-windup path of every voltage controller: each tick, after its step, exactly
    the volts the envelope cut off its request (0.0 when none), the sign kept."""
    raw = CASES[case]().raw  # 12 V, a 1 rad step at 0 s, 20 V of disturbance from 4 s
    raw["run"]["duration"] = 5.0
    config = parse_config(raw, str(STEP))
    # (the RAC of p = 2 with these weights overshoots the 2 rad limit in the end: exit 5)
    ending = (ExitCode.LIMIT,) if case == "rac_lyapunov_p2" else ()
    loop, data, (told,) = run_told(config, *ending)
    assert told[0::2] == ["step"] * len(data)  # one step, then its clamp feedback, each tick
    excess = np.array(told[1::2])
    np.testing.assert_array_equal(excess, cut_off(loop, data, "joint1"))
    saturated = excess != 0.0
    assert saturated.any()
    assert np.all(np.abs(loop.written[saturated, 0]) == 12.0)


def test_each_joint_s_controller_is_told_its_own_joint_s_cut():
    config = load_config(CONFIGS / "two_link.toml", [  # the elbow saturates, the shoulder not
        *OFFLINE, "run.duration=2",
        'joints.elbow.reference={kind = "step", time = 0.5, initial = 0.0, final = -0.5}'])
    loop, data, (shoulder, elbow) = run_told(config)
    for joint, told in (("shoulder", shoulder), ("elbow", elbow)):
        np.testing.assert_array_equal(np.array(told[1::2]), cut_off(loop, data, joint))
    assert np.array(shoulder[1::2]).tolist() != np.array(elbow[1::2]).tolist()


class BoundedHardware(ScriptedHardware):
    """Scripted hardware that can apply at most 5 V now (a drive's low V_in)."""

    def voltage_bounds(self):
        return [5.0]


def test_the_cut_told_includes_the_hardware_s_bound_and_the_tripped_latch():
    config = load_config(STEP, OFFLINE)
    loop = Loop(config, BoundedHardware([(0.0, 0.0)] * 3), LockstepClock(config.run.period))
    told = []
    told_the_clamp(loop.controllers[0], told)
    loop.tick(0)  # the latch boots tripped: the whole request is cut off
    command = loop.last_row[loop.columns.index("joint1.voltage_command")]
    assert command == pytest.approx(64.0) and told == ["step", command]
    loop.envelope.arm()
    loop.tick(1)  # vmax is 12 V, the hardware's bound 5 V now: 5 V goes out
    command = loop.last_row[loop.columns.index("joint1.voltage_command")]
    assert loop.driver.written[-1] == [5.0] and told[2:] == ["step", command - 5.0]
