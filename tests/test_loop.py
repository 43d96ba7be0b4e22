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

from drivers import make_driver
from drivers.base import Driver, Sample
from rtloop.config.schema import load_config, parse_config
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import JointMetrics, Loop, RunState, clamp
from rtloop.errors import ExitCode
from rtloop.runner.runlog import Recorder, read_log
from rtloop.tools.cli import main
from runs import CONFIGS, OFFLINE, OFFLINE_ARGS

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
    again = loop.run()
    assert again.exit_code == ExitCode.OK
    # the second run counts its own ticks (it counted the first run's too)
    assert again.ticks == again.ticks_run == loop.config.run.ticks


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


# ---------------------------------------------------------------------------- figures of merit


def test_joint_metrics_accumulate_the_errors_and_the_commands_of_each_tick():
    metrics = JointMetrics(0.5, "torque")
    assert metrics.summary()["min_torque"] == 0.0 and metrics.summary()["max_torque"] == 0.0
    assert metrics.summary()["saturation_fraction"] == 0.0
    one = JointMetrics(0.5)
    one.update(0.1, 0.1, 12.0, True)
    assert one.summary()["saturation_fraction"] == 1.0  # one tick, cut: all of them
    for error, desired, command, saturated in ((1.0, -2.0, 3.0, False), (-3.0, 0.5, -4.0, True),
                                               (2.0, 1.0, 1.0, False), (0.5, -0.25, 2.0, True)):
        metrics.update(error, desired, command, saturated)
    assert metrics.summary() == {
        "max_abs_error": 3.0, "final_abs_error": 0.5,
        "iae": (1.0 + 3.0 + 2.0 + 0.5) * 0.5, "ise": (1.0 + 9.0 + 4.0 + 0.25) * 0.5,
        "max_abs_error_desired": 2.0, "final_abs_error_desired": 0.25,
        "iae_desired": (2.0 + 0.5 + 1.0 + 0.25) * 0.5,
        "ise_desired": (4.0 + 0.25 + 1.0 + 0.0625) * 0.5,
        "command_interface": "torque", "min_torque": -4.0, "max_torque": 3.0,
        "saturation_fraction": 0.5}


def test_a_run_s_summary_says_how_far_it_went_on_which_clock_and_why_it_ended():
    loop, hardware, result = run_scripted([(0.0, 0.0)] * 3 + [(float("nan"), 0.0)])
    summary = result.summary
    assert (result.ticks, result.ticks_run, summary["ticks"], summary["ticks_run"]) == (3, 3, 3, 3)
    assert summary["clock"] == "lockstep" and summary["period"] == 0.005
    assert summary["simulated_time"] == pytest.approx(0.015)
    assert summary["exit_reason"] == "sensor" and summary["exit_code"] == 4
    assert summary["message"] == result.message and "not finite" in result.message
    assert summary["joints"]["joint1"]["command_interface"] == "voltage"
    assert summary["joints"]["joint1"]["max_voltage"] == 12.0  # the step saturates at once
    assert summary["driver"] == {} and summary["timing"] == loop.timing.summary()
    assert 0.0 <= summary["wall_time"] == result.wall_time


def test_every_tick_is_logged_read_control_envelope_write_in_that_order():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.015",
                                "joints.joint1.limits.plausibility=0"])
    hardware, rows = ScriptedHardware([(0.25, 0.5)] * 3), Rows()
    loop = Loop(config, hardware, LockstepClock(config.run.period), sinks=[rows])
    result = loop.run()
    assert result.exit_code == ExitCode.OK and result.reason == "completed"
    assert result.message == "the trajectory ran to its end" and loop.state is RunState.STOPPED
    assert [r[0] for r in rows.rows] == [0.0, 0.005, 0.01]
    row = dict(zip(loop.columns, rows.rows[-1]))
    assert (row["joint1.reference"], row["joint1.position"], row["joint1.velocity"]) == \
           (1.0, 0.25, 0.5)
    assert row["joint1.error"] == 0.75 and row["joint1.disturbance"] == 0.0
    assert row["joint1.voltage_applied"] == 12.0 == hardware.written[-2][0]
    assert row["joint1.voltage_command"] > 12.0
    assert loop.ticks_done == loop.ticks_run == 3 and loop.last_row == rows.rows[-1]


# ---------------------------------------------------------------------------- whose failure


class Raises:
    """A reference, disturbance or controller step that raises at t >= 0.01 s."""

    kind = "raising"

    def value(self, t):
        if t >= 0.01:
            raise ZeroDivisionError("by zero")
        return 0.0


def test_a_signal_that_raises_is_exit_6_naming_the_joint_and_the_signal():
    for attribute, what in (("references", "reference"), ("disturbances", "disturbance")):
        config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
        hardware = ScriptedHardware([(0.0, 0.0)])
        loop = Loop(config, hardware, LockstepClock(config.run.period))
        getattr(loop, attribute)[0] = Raises()
        result = loop.run()
        assert result.exit_code == ExitCode.CONTROLLER and result.reason == "controller"
        assert result.message == f"joint joint1: the raising {what} failed at t = 0.010 s: " \
                                 "ZeroDivisionError: by zero"
        assert hardware.written[-1] == [0.0] and loop.state is RunState.FAULT


def test_a_controller_that_raises_is_exit_6_naming_the_joint_and_its_kind():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    loop = Loop(config, ScriptedHardware([(0.0, 0.0)]), LockstepClock(config.run.period))
    steps = []

    class Failing(type(loop.controllers[0])):  # the run's RAC, failing in its third step
        def step(self, reference, position, velocity):
            steps.append(reference)
            if len(steps) > 2:
                raise ZeroDivisionError("in the law")
            return super().step(reference, position, velocity)

    loop.controllers[0].__class__ = Failing
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER
    assert result.message.startswith("joint joint1: the rac controller failed at t = 0.010 s: "
                                     "ZeroDivisionError")


# The envelope's method that could not compare a value names the part that gave it; mutmut's
# trampolines rename those methods, so these two run outside the mutation runs only.
under_mutmut = pytest.mark.skipif(bool(os.environ.get("MUTANT_UNDER_TEST")),
                                  reason="mutmut renames the envelope's methods")


@under_mutmut
def test_a_controller_that_returns_a_non_number_is_exit_6():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    loop = Loop(config, ScriptedHardware([(0.0, 0.0)]), LockstepClock(config.run.period))
    loop.controllers[0].step = lambda r, q, qd: "12 V"
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER
    assert result.message.startswith("the controller gave a value that is not a number at "
                                     "t = 0.000 s: TypeError")


class Unreadable(ScriptedHardware):
    """Hardware whose read raises from tick ``k``, or gives a position that is not a number."""

    def __init__(self, k, position=None):
        super().__init__([(0.0, 0.0)])
        self.fail_at, self.position = k, position

    def read(self) -> Sample:
        if self.k >= self.fail_at:
            if self.position is None:
                raise OSError("the card is gone")
            return Sample(self.k * 0.005, [self.position], [0.0])
        return super().read()


def test_a_driver_that_raises_is_exit_3():
    driver_fails(Unreadable(2), "the inprocess driver failed: OSError: the card is gone")


@under_mutmut
def test_a_driver_that_reads_a_non_number_is_exit_3():
    driver_fails(Unreadable(2, "0.5"), "the driver gave a value that is not a number at "
                                       "t = 0.010 s: TypeError")


def driver_fails(hardware, message):
    """A run on ``hardware`` ends with exit 3, ``message``, and the hardware safe-stopped."""
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    result = Loop(config, hardware, LockstepClock(config.run.period)).run()
    assert result.exit_code == ExitCode.DRIVER and result.reason == "driver"
    assert result.message.startswith(message), result.message
    assert hardware.safe_stops == 1 and result.ticks == 2


def test_a_failure_of_none_of_the_run_s_parts_is_an_internal_error_still_safe_stopped():
    class Sink:
        def record(self, row):
            raise KeyError("column")

    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    hardware = ScriptedHardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period), sinks=[Sink()])
    result = loop.run()
    assert result.exit_code == ExitCode.INTERNAL and result.reason == "internal"
    assert result.message == "internal error: KeyError: 'column'"
    assert hardware.safe_stops == 1 and loop.state is RunState.FAULT


def test_ctrl_c_in_a_tick_is_a_safe_stop_with_exit_130():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    hardware = ScriptedHardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    step, steps = loop.controllers[0].step, []

    def interrupted(r, q, qd):
        steps.append(r)
        if len(steps) == 4:
            raise KeyboardInterrupt
        return step(r, q, qd)

    loop.controllers[0].step = interrupted
    result = loop.run()
    assert (result.exit_code, result.reason, result.message) == \
           (ExitCode.INTERRUPTED, "interrupted", "stopped by SIGINT")
    assert result.ticks == 3 and hardware.safe_stops == 1 and loop.state is RunState.STOPPED
    assert loop.run().exit_code == ExitCode.OK  # a stop, not a fault: no reset needed


# ---------------------------------------------------------------------------- the end of a run


class Book:
    """A run log's writer that keeps what it is told, and fails when told to."""

    def __init__(self, fail_at=None):
        self.rows, self.events, self.end = [], [], None
        self.error, self.fail_at = None, fail_at

    def record(self, row):
        self.rows.append(row)
        if len(self.rows) == self.fail_at:
            self.error = "the disk is full"

    def event(self, kind, **fields):
        self.events.append((kind, fields))

    def close(self, end):
        self.end = end

    def explain(self, message):
        return f"{message} (explained)"


class Confirming(ScriptedHardware):
    """Hardware whose safe stop says the hardware confirmed it, and that counts frames."""

    def safe_stop(self):
        super().safe_stop()
        return "safe stop confirmed by the drive"

    def counters(self):
        return {"frames": self.k}


def test_the_log_gets_the_end_the_reason_and_the_safe_stop_s_account():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    book = Book()
    loop = Loop(config, Confirming([(0.0, 0.0)] * 3 + [(9.0, 0.0)]),
                LockstepClock(config.run.period), recorder=book)
    result = loop.run()
    assert result.exit_code == ExitCode.LIMIT and len(book.rows) == 3
    assert result.message.endswith("; safe stop confirmed by the drive")
    assert [kind for kind, _ in book.events] == ["limit", "safe_stop"]
    assert book.events[0][1] == {"tick": 3, "message": result.message}
    assert book.events[1][1] == {"tick": 3, "message": "safe stop confirmed by the drive",
                                 "confirmed": True}
    assert book.end is result.summary and book.end["driver"] == {"frames": 3}
    # a run that ends well: no reason event, the account not in its message, still logged
    book = Book()
    loop = Loop(config, Confirming([(0.0, 0.0)]), LockstepClock(config.run.period),
                recorder=book)
    result = loop.run()
    assert result.exit_code == ExitCode.OK and result.message == "the trajectory ran to its end"
    assert [kind for kind, _ in book.events] == ["safe_stop"] and len(book.rows) == 10


def test_a_log_that_fails_mid_run_is_exit_8_at_once_explained_after_the_safe_stop():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    book = Book(fail_at=4)
    hardware = ScriptedHardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period), recorder=book)
    result = loop.run()
    assert (result.exit_code, result.reason) == (ExitCode.LOG, "log")
    assert result.message == "the disk is full (explained)" and result.ticks == 4
    assert hardware.safe_stops == 1 and loop.state is RunState.FAULT


def test_a_log_that_fails_while_closing_turns_a_good_run_into_exit_8():
    class FailsAtClose(Book):
        def close(self, end):
            super().close(end)
            self.error = "could not sync"

    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    book = FailsAtClose()
    result = Loop(config, ScriptedHardware([(0.0, 0.0)]), LockstepClock(config.run.period),
                  recorder=book).run()
    assert (result.exit_code, result.reason, result.message) == \
           (ExitCode.LOG, "log", "could not sync")
    assert result.summary["exit_code"] == 8 and result.summary["exit_reason"] == "log"
    assert result.summary["message"] == "could not sync"


def test_the_safe_stop_closes_the_driver_even_when_closing_fails():
    class BadClose(ScriptedHardware):
        closed = 0

        def close(self):
            self.closed += 1
            raise OSError("already gone")

    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    hardware = BadClose([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    assert loop.run().exit_code == ExitCode.OK and hardware.closed == 1
    assert loop.last_written == [0.0]


# ---------------------------------------------------------------------------- a law across joints


CT = CONFIGS / "two_link_computed_torque.toml"


class TwoJoints(Driver):
    """Two scripted joints behind hardware that can apply ``bound`` volts on each."""

    kind = "scripted"

    def __init__(self, samples, bound=(math.inf, math.inf)):
        self.samples, self.bound = list(samples), list(bound)
        self.written: list[list[float]] = []
        self.k, self.step = 0, 0.005

    def read(self) -> Sample:
        q, qd = self.samples[min(self.k, len(self.samples) - 1)]
        return Sample(self.k * self.step, list(q), list(qd))

    def voltage_bounds(self):
        return self.bound

    def write(self, voltages):
        self.written.append(list(voltages))
        self.k += 1


def across(samples, *overrides, bound=(math.inf, math.inf)):
    config = load_config(CT, [*OFFLINE, "run.duration=0.05",
                              "joints.shoulder.limits.plausibility=0",
                              "joints.elbow.limits.plausibility=0", *overrides])
    hardware = TwoJoints(samples, bound)
    return Loop(config, hardware, LockstepClock(config.run.period), sinks=[Rows()]), hardware


def test_a_law_across_joints_gets_every_joint_through_the_envelope_and_is_told_each_cut():
    loop, hardware = across([((0.1, -0.2), (0.3, -0.4))],
                            'joints.elbow.disturbance={kind="step", time=0.0, final=0.5}',
                            bound=(5.0, 12.0))
    law = loop.rig_controller
    told = []
    feedback = law.clamp_feedback
    law.clamp_feedback = lambda excesses: (told.append(list(excesses)), feedback(excesses))
    update = law.update
    law.update = lambda t, r, q, qd: [20.0, -3.0] if t > 0 else update(t, r, q, qd)
    loop.envelope.arm()
    loop.tick(0)
    loop.tick(1)
    # the shoulder cut to its hardware's bound; the elbow's disturbance added before the clamp
    assert hardware.written[-1] == [5.0, -2.5]
    assert told[-1] == [15.0, 0.0]
    row = dict(zip(loop.columns, loop.last_row))
    assert row["elbow.disturbance"] == 0.5
    for name, q, qd, command, applied in (("shoulder", 0.1, 0.3, 20.0, 5.0),
                                          ("elbow", -0.2, -0.4, -3.0, -2.5)):
        assert (row[f"{name}.position"], row[f"{name}.velocity"]) == (q, qd)
        assert row[f"{name}.error"] == row[f"{name}.reference"] - q
        assert (row[f"{name}.voltage_command"], row[f"{name}.voltage_applied"]) == \
               (command, applied)
        assert row[f"{name}.desired"] == law.desired[["shoulder", "elbow"].index(name)]
    assert row["shoulder.disturbance"] == 0.0  # the shoulder's step comes at 4 s
    metrics = [m.summary() for m in loop.metrics]
    assert metrics[0]["max_voltage"] == 5.0 and metrics[1]["min_voltage"] == -2.5
    for j, name in enumerate(("shoulder", "elbow")):
        assert metrics[j]["final_abs_error_desired"] == \
               abs(row[f"{name}.desired"] - row[f"{name}.position"])
    assert metrics[0]["saturation_fraction"] > metrics[1]["saturation_fraction"]
    assert len(loop.last_row) == len(loop.columns)


def test_a_law_across_joints_checks_each_joint_s_sensors_before_it_runs():
    loop, hardware = across([((0.0, 0.0), (0.0, 0.0))] * 2 + [((0.0, 2.5), (0.0, 0.0))])
    result = loop.run()
    assert result.exit_code == ExitCode.LIMIT and "joint elbow: position 2.5000" in result.message
    assert result.ticks == 2 and len(hardware.written) == 2 and loop.last_written == [0.0, 0.0]


def test_a_law_across_joints_that_gives_too_few_or_non_finite_commands_is_exit_6():
    loop, hardware = across([((0.0, 0.0), (0.0, 0.0))])
    loop.rig_controller.update = lambda t, r, q, qd: [1.0]
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER
    assert result.message == "the computed_torque controller gave 1 commands for 2 joint(s)"
    loop, hardware = across([((0.0, 0.0), (0.0, 0.0))])
    loop.rig_controller.update = lambda t, r, q, qd: [1.0, math.nan]
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER and "joint elbow" in result.message


def test_a_law_across_joints_gets_the_references_clipped_to_each_joint_s_limit():
    loop, hardware = across([((0.0, 0.0), (0.0, 0.0))],
                            'joints.elbow.reference={kind = "hold", value = -1.0}')
    seen = []
    update = loop.rig_controller.update
    loop.rig_controller.update = lambda t, r, q, qd: (seen.append(list(r)), update(t, r, q, qd))[1]
    loop.references[1] = type("Far", (), {"value": lambda self, t: -9.0})()
    loop.envelope.arm()
    loop.tick(0)
    assert seen == [[0.0, -2.0]]


def test_a_law_across_joints_integrates_each_velocity_over_the_hardware_s_sample_time():
    # both joints at 1 rad/s, sampled every 10 ms (a stalled loop): the plausibility check
    # integrates q' over the hardware's time between samples, not over one period
    samples = [((0.01 * k, -0.01 * k), (1.0, -1.0)) for k in range(40)]
    loop, hardware = across(samples, "run.duration=0.15",
                            "joints.shoulder.limits.plausibility=0.05",
                            "joints.elbow.limits.plausibility=0.05")
    hardware.step = 0.01
    assert loop.run().exit_code == ExitCode.OK and loop.ticks_run == 30  # past the 20-tick window


def test_a_non_finite_reference_of_a_law_across_joints_says_when():
    loop, hardware = across([((0.0, 0.0), (0.0, 0.0))])
    loop.references[1] = type("Lost", (), {"value": lambda self, t: math.nan if t > 0 else 0.0})()
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER
    assert result.message == "joint elbow: the reference is not finite (nan) at t = 0.005 s"


class Nameless:
    """A signal without a kind, whose value is a class method: it raises from t = 0.01 s."""

    @classmethod
    def value(cls, t):
        if t >= 0.01:
            raise ValueError("no value")
        return 0.0


def test_a_part_without_a_kind_is_named_by_its_class_and_a_class_method_is_its_own():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    loop = Loop(config, ScriptedHardware([(0.0, 0.0)]), LockstepClock(config.run.period))
    loop.references[0] = Nameless()
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER
    assert result.message == "joint joint1: the Nameless reference failed at t = 0.010 s: " \
                             "ValueError: no value"


def test_a_position_joint_is_told_the_position_it_read_while_latched_and_its_max_after():
    config = CASES["forward"]()  # the drive closes its own position loop; max 1.5 rad
    hardware = ScriptedHardware([(0.25, 0.0)] * 3)
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    loop.tick(0)  # never armed: the position held, whatever the law asked
    assert hardware.written == [[0.25]]
    loop.envelope.arm()
    loop.references[0] = type("Far", (), {"value": lambda self, t: 2.5})()
    loop.tick(1)  # 2.5 rad within the 3 rad limit; the command cut to the 1.5 rad max
    assert hardware.written[-1] == [1.5]


# ------------------------------------------------------- the tick's wiring, each path alone


def test_a_non_finite_command_names_the_joint_its_interface_and_the_time():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    loop = Loop(config, ScriptedHardware([(0.0, 0.0)]), LockstepClock(config.run.period))
    step = loop.controllers[0].step
    loop.controllers[0].step = lambda r, q, qd: step(r, q, qd) if loop.ticks_run < 2 else math.nan
    result = loop.run()
    assert (result.exit_code, result.ticks) == (ExitCode.CONTROLLER, 2)
    assert result.message == "joint joint1: the controller's voltage is not finite (nan) at " \
                             "t = 0.010 s"


class Sparse(ScriptedHardware):
    """Hardware that samples every 10 ms (twice the period: a slow card) while moving at a
    steady 1 rad/s: its position is consistent with its velocity over its own sample time."""

    def read(self) -> Sample:
        t = self.k * 0.010
        return Sample(t, [1.0 * t], [1.0])


def test_the_plausibility_check_uses_the_hardware_s_own_sample_time():
    """Over the card's 10 ms the position moved 10 mrad as the velocity says; over the period
    (5 ms) it would be twice the velocity's travel, and the check would trip (exit 4)."""
    config = load_config(STEP, [*OFFLINE, "run.duration=0.3",
                                "joints.joint1.limits.plausibility=0.05"])
    result = Loop(config, Sparse([]), LockstepClock(config.run.period)).run()
    assert result.exit_code == ExitCode.OK, result.message
    class Undated(Sparse):  # the same motion, without the hardware's time
        def read(self) -> Sample:
            sample = super().read()
            return Sample(0.0, sample.positions, sample.velocities)

    result = Loop(config, Undated([]), LockstepClock(config.run.period)).run()
    assert result.exit_code == ExitCode.SENSOR and "unlike the velocity" in result.message


def test_the_figures_of_merit_are_each_tick_s_error_against_the_desired_and_the_clamp():
    """The summary's desired-trajectory figures are |desired - q| of the logged rows, and the
    saturation fraction counts the ticks whose command the envelope cut."""
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05",
                                "joints.joint1.limits.plausibility=0"])
    rows = Rows()
    loop = Loop(config, ScriptedHardware([(0.25, 0.0)]), LockstepClock(config.run.period),
                sinks=[rows])
    result = loop.run()
    column = loop.columns.index
    desired = [r[column("joint1.desired")] - r[column("joint1.position")] for r in rows.rows]
    cut = [r[column("joint1.voltage_command")] + r[column("joint1.disturbance")]
           != r[column("joint1.voltage_applied")] for r in rows.rows]
    figures = result.summary["joints"]["joint1"]
    assert figures["max_abs_error_desired"] == max(abs(d) for d in desired) < 1.0
    assert figures["final_abs_error_desired"] == abs(desired[-1])
    assert figures["saturation_fraction"] == sum(cut) / len(cut) == 1.0  # 64 V asked of 12
    assert loop.last_written == loop.driver.written[-1] == [0.0]  # the safe stop's


def test_each_tick_leaves_what_it_wrote_and_the_state_of_the_run():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.02"])
    hardware = ScriptedHardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    seen = []

    class Looking(Rows):
        def record(self, row) -> None:
            seen.append((loop.state, list(loop.last_written), list(hardware.written[-1])))

    loop.sinks.append(Looking())
    assert loop.run().exit_code == ExitCode.OK
    assert [s for s, _, _ in seen] == [RunState.RUNNING] * 4
    assert all(mine == written for _, mine, written in seen)
    assert loop.state is RunState.STOPPED


def test_a_tick_hands_its_own_index_to_the_inbox_and_times_each_phase(monkeypatch):
    """The inbox acts at the tick boundary with the tick's index (a change is logged at it);
    each phase's compute time is the difference of the clock readings around it."""
    import time as time_module

    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    loop = Loop(config, ScriptedHardware([(0.0, 0.0)]), LockstepClock(config.run.period))
    taken = []

    class Inbox:
        def pending(self) -> bool:
            return True

        def take_messages(self, k) -> None:
            taken.append(k)

    loop.inbox = Inbox()
    readings = iter([1_000, 3_000, 7_000, 15_000, 31_000])
    monkeypatch.setattr(time_module, "perf_counter_ns", lambda: next(readings))
    loop.tick(7)
    monkeypatch.undo()
    assert taken == [7]
    timing = loop.timing
    assert (timing.last_read, timing.last_control, timing.last_write, timing.last_publish) \
        == (2_000, 4_000, 8_000, 16_000)


def test_a_fault_latches_until_reset_and_a_safe_stop_account_is_only_words():
    class Odd(ScriptedHardware):
        def safe_stop(self):
            super().safe_stop()
            return 1  # not an account: never appended to the message

    loop, hardware, result = run_scripted([(0.0, 0.0), (float("nan"), 0.0)])
    assert loop.state is RunState.FAULT
    with pytest.raises(RuntimeError, match=r"^the safety latch is tripped \(.+\): reset\(\) "
                                           r"before running again$"):
        loop.run()
    loop.reset()
    assert loop.state is RunState.CONFIGURED
    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    odd = Loop(config, Odd([(0.0, 0.0), (float("nan"), 0.0)]), LockstepClock(config.run.period))
    result = odd.run()
    assert result.exit_code == ExitCode.SENSOR and not result.message.endswith("; 1")
    assert 0.0 <= result.wall_time < 3600.0  # the run's own wall time, not the clock's reading


def test_a_stop_signal_during_a_run_is_a_safe_stop_at_the_next_tick():
    import signal

    from rtloop.core.loop import stop_on_signals

    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    hardware = ScriptedHardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    step = loop.controllers[0].step

    def signalled(r, q, qd):
        if loop.ticks_run == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return step(r, q, qd)

    loop.controllers[0].step = signalled
    with stop_on_signals(loop):
        result = loop.run()
    assert (result.exit_code, result.message) == (ExitCode.INTERRUPTED, "stopped by SIGTERM")
    assert result.ticks == 3 and hardware.safe_stops == 1


def test_a_fresh_loop_has_run_nothing_and_each_joint_s_figures_are_in_its_unit():
    config = load_config(CONFIGS / "step_torque.toml", [*OFFLINE, "run.duration=0.02"])
    hardware = ScriptedHardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    assert (loop.ticks_done, loop.ticks_run, loop.last_row) == (0, 0, None)
    assert loop.last_written == [0.0] and loop.state is RunState.CONFIGURED
    assert JointMetrics(0.005).summary()["command_interface"] == "voltage"  # the default
    states = []
    hardware.open = lambda: states.append(loop.state)  # armed while the driver opens
    result = loop.run()
    assert states == [RunState.ARMED]
    figures = result.summary["joints"]["joint1"]
    assert figures["command_interface"] == "torque" and "max_torque" in figures
