"""`rtloop bringup`: against an emulated rig whose [emulator.truth] differs from the config's
calibration it finds each difference and writes a calibration with which experiment 1 meets the
paper's claims; against a correct rig it reports no difference; it refuses without position
limits and stops at one. Lockstep, seed 1, unless said otherwise."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from test_emulator_link import STEP, check_claims, run_rows

from rtloop.config.schema import load_config
from rtloop.errors import ConfigError, ExitCode, FaultError
from rtloop.system.launch import EmulatorProcess
from rtloop.tools.bringup import Plan, bringup
from runs import OFFLINE, OFFLINE_ARGS

RTLOOP = [sys.executable, "-c", "import sys; from rtloop.tools.cli import main; sys.exit(main())"]
LIMIT = "joints.joint1.limits.position=1.5"
# The drill: a reversed motor, a pot of 2.0 V/rad where 1.5 is believed, and an
# amplifier whose 0 V sits at 4.875 V of the D/A, not 5: +0.3 V at the motor for a 0 V command.
DRILL = ("emulator.truth.motor_reversed=true", "emulator.truth.pot_gain=2.0",
         "emulator.truth.amplifier_offset=4.875")


def _bringup_cli(tmp_path: Path, *overrides: str, config: str | Path = STEP,
                 known: tuple[str, ...] | list[str] = ()) -> tuple[subprocess.CompletedProcess,
                                                                  dict]:
    out = tmp_path / "rig-calibrated.toml"
    args = [*RTLOOP, "bringup", str(config), "--out", str(out)]
    for item in known:
        args += ["--known", item]
    for override in (*OFFLINE, *overrides):  # lockstep, unless the test says otherwise
        args += ["--set", override]
    done = subprocess.run(args, capture_output=True, text=True, timeout=120)
    table = tomllib.loads(out.read_text()) if out.exists() else {}
    return done, table


def test_bringup_finds_a_reversed_motor_a_pot_gain_of_2_and_a_0_3_volt_offset(tmp_path):
    raw = load_config(STEP, [*OFFLINE, *DRILL]).raw
    with EmulatorProcess(raw, args=["--endpoint", "tcp://127.0.0.1:*"]) as child:  # by hand
        link = ['driver.kind="daq"', f'driver.daq.endpoint="{child.ready["endpoint"]}"',
                "driver.daq.timeout=1.0"]
        done, table = _bringup_cli(tmp_path, *link, LIMIT)
        assert done.returncode == 0, done.stderr
        assert "motor reversed" in done.stdout and "DIFFERS" in done.stdout
        joint = table["rig"]["joints"]["joint1"]
        assert joint["amplifier_gain"] < 0  # the sign, corrected where the driver converts
        assert joint["pot_gain"] == pytest.approx(2.0, rel=0.1)
        motor_offset = (5.0 - joint["amplifier_offset"]) * 2.4  # V at the motor for 0 V
        assert motor_offset == pytest.approx(0.3, rel=0.1)
        assert joint["tacho_gain"] == 5.0 and joint["dead_band"] == 0.0  # right: unchanged
        assert f"--set rig.include={tmp_path / 'rig-calibrated.toml'}" in done.stdout
        # With the believed calibration experiment 1 runs away (the reversed motor: positive
        # feedback) into the position limit.
        wrong = subprocess.run([*RTLOOP, "run", STEP, *OFFLINE_ARGS, "--no-log",
                                *[a for o in link for a in ("--set", o)]],
                               capture_output=True, text=True, timeout=120)
        assert wrong.returncode == ExitCode.LIMIT, wrong.stderr
    # The same hardware (the truth is absolute) started with the corrected config, as the
    # emulator must be (its hello serves the calibration it was given): experiment 1 meets the
    # paper's claims, within the 11.7 V the amplifier's offset leaves for the negative side.
    include = f'rig.include="{tmp_path}/rig-calibrated.toml"'
    raw = load_config(STEP, [*OFFLINE, *DRILL, include]).raw
    with EmulatorProcess(raw, args=["--endpoint", "tcp://127.0.0.1:*"]) as child:
        link = ['driver.kind="daq"', f'driver.daq.endpoint="{child.ready["endpoint"]}"',
                "driver.daq.timeout=1.0"]
        _, columns, data = run_rows(STEP, *link, include, "joints.joint1.vmax=11.6")
    check_claims(STEP, columns, data, vmax=11.6)


def test_bringup_against_a_correct_rig_reports_no_difference(tmp_path):
    """Through the daq driver's own emulator child: the rig is the config's model exactly."""
    done, table = _bringup_cli(tmp_path, 'driver.kind="daq"', LIMIT)
    assert done.returncode == 0, done.stderr
    assert "DIFFERS" not in done.stdout and "no difference" in done.stdout
    assert table["rig"]["joints"]["joint1"] == {"pot_gain": 1.5, "tacho_gain": 5.0,
                                                "amplifier_gain": 2.4,
                                                "amplifier_offset": 5.0, "dead_band": 0.0}


@pytest.mark.parametrize("truth, reversed_, key, value", [
    ("emulator.truth.tacho_gain=-5.0", "tacho", "tacho_gain", -5.0),
    ("emulator.truth.pot_gain=-1.5", "potentiometer", "pot_gain", -1.5),
    ("emulator.truth.motor_reversed=true", "motor", "amplifier_gain", -2.4),
])
def test_bringup_tells_a_reversed_motor_from_a_reversed_sensor(truth, reversed_, key, value):
    config = load_config(STEP, [*OFFLINE, truth, LIMIT])
    (report,) = bringup(config, Plan())
    assert report.reversed == reversed_
    assert report.corrected[key] == value
    changed = {k for k in report.corrected if report.corrected[k] != report.configured[k]}
    assert changed == {key}


def test_bringup_measures_a_dead_band_and_a_tacho_gain():
    config = load_config(STEP, [*OFFLINE, "emulator.truth.dead_band=0.3",
                                "emulator.truth.tacho_gain=6.0",
                                LIMIT])
    (report,) = bringup(config, Plan())
    assert report.reversed is None
    assert report.corrected["dead_band"] == pytest.approx(0.3, rel=0.1)
    assert report.corrected["tacho_gain"] == pytest.approx(6.0, rel=0.05)
    assert report.corrected["pot_gain"] == 1.5 and report.corrected["amplifier_gain"] == 2.4


def test_bringup_refuses_to_start_without_position_limits(tmp_path):
    text = Path(STEP).read_text()
    start = text.index("[joints.joint1.limits]")
    end = text.index("[joints.joint1.controller]")
    unlimited = tmp_path / "unlimited.toml"  # the shipped configs have limits: take them out
    unlimited.write_text(text[:start] + text[end:])
    done, table = _bringup_cli(tmp_path, config=unlimited)
    assert done.returncode == ExitCode.CONFIG and not table
    assert "joints.joint1.limits.position: bring-up refuses to move a joint" in done.stderr
    with pytest.raises(ConfigError, match="vmax"):  # and pulses beyond vmax
        bringup(load_config(STEP, [*OFFLINE, LIMIT, "joints.joint1.vmax=0.5"]), Plan())
    with pytest.raises(ConfigError, match="driver.kind"):  # a CAN drive has no pot or tacho
        bringup(load_config(str(Path(STEP).parent / "can_step.toml"), [LIMIT]), Plan())


def test_bringup_stops_the_joint_at_its_position_limit():
    config = load_config(STEP, [*OFFLINE, "joints.joint1.limits.position=0.05",
                                'joints.joint1.reference={kind="hold", value=0.0}'])
    with pytest.raises(FaultError, match="beyond the limit") as info:
        bringup(config, Plan())
    assert info.value.exit_code == ExitCode.LIMIT


@pytest.mark.realtime
def test_bringup_in_the_realtime_clock_gives_the_model_s_figures():
    """Realtime against the in-process rig: time is the plant's, so the figures are exact."""
    config = load_config(STEP, [*OFFLINE, LIMIT, 'run.clock="realtime"', "run.realtime.priority=0",
                                "run.realtime.mlockall=false"])
    (report,) = bringup(config, Plan(hold=0.2, rest=0.5))
    assert not report.differs
    assert report.rig.slope == report.model.slope and report.rig.offset == report.model.offset


def test_bringup_measures_each_joint_of_the_2_link_arm_on_its_own():
    """Each joint with the other at 0 V; a per-joint truth shows on that joint only. (The
    in-process config's own switches, no D/A here, are the model's too: exact figures.)"""
    two_link = str(Path(STEP).parent / "two_link.toml")
    plain = bringup(load_config(two_link, OFFLINE), Plan())
    assert [r.name for r in plain] == ["shoulder", "elbow"]
    assert not any(r.differs for r in plain)
    shoulder, elbow = bringup(load_config(two_link, [
        *OFFLINE, "emulator.truth.joints.elbow.pot_gain=1.2"]),
                              Plan())
    assert not shoulder.differs
    assert elbow.corrected["pot_gain"] == pytest.approx(1.2, rel=0.05)
    assert {k for k, v in elbow.corrected.items() if v != elbow.configured[k]} == {"pot_gain"}
    (only,) = bringup(load_config(two_link, OFFLINE), Plan(hold=0.3), ["elbow"])  # --joint elbow
    assert only.name == "elbow"
    with pytest.raises(ConfigError, match="no joint 'wrist'"):
        bringup(load_config(two_link, OFFLINE), Plan(), ["wrist"])


@pytest.mark.parametrize("truth, key, value", [
    ("emulator.truth.amplifier_gain=3.0", "amplifier_gain", 3.0),  # both sensors see it
    ("emulator.truth.pot_gain=1.2", "pot_gain", 1.2),  # only the pot disagrees
    ("emulator.truth.tacho_gain=4.0", "tacho_gain", 4.0),  # only the tacho disagrees
])
def test_one_wrong_gain_is_put_on_its_own_key(truth, key, value):
    (report,) = bringup(load_config(STEP, [*OFFLINE, truth]), Plan())
    changed = {k for k in report.corrected if report.corrected[k] != report.configured[k]}
    assert changed == {key} and not report.notes
    assert report.corrected[key] == pytest.approx(value, rel=0.03)


def test_figures_no_single_explanation_fits_are_said_to_be_ambiguous():
    """Two sensors against the model: a tacho 1.5x and a pot 1.2x off fit no explanation with
    fewer than two differences, so bring-up writes none of the three gains and says which
    independent measurement tells them apart; given one, it finds the other two."""
    truth = [*OFFLINE, "emulator.truth.tacho_gain=7.5", "emulator.truth.pot_gain=1.8"]
    (report,) = bringup(load_config(STEP, truth), Plan())
    assert report.differs
    assert set(report.unmeasured) == {"amplifier_gain", "tacho_gain", "pot_gain"}
    assert not set(report.unmeasured) & set(report.corrected)
    assert any("not each gain" in note for note in report.notes)
    assert any("--known joint1.tacho_gain=VALUE" in note for note in report.notes)
    (known,) = bringup(load_config(STEP, truth), Plan(), known={"joint1": {"tacho_gain": 7.5}})
    assert not known.unmeasured
    assert known.corrected["pot_gain"] == pytest.approx(1.8, rel=0.02)
    assert known.corrected["tacho_gain"] == 7.5 and known.corrected["amplifier_gain"] == 2.4


# ------------------------------------------ what a bring-up writes, and experiment 1 with it

# An amplifier 20 % low and a tacho 10 % high: the pulses see the amplifier x the tacho (0.88)
# and the pot against the tacho (1 / 1.1), which no single wrong gain explains.
LOW_AMPLIFIER = ("emulator.truth.amplifier_gain=1.92", "emulator.truth.tacho_gain=5.5")
TRUE_GAINS = {"amplifier_gain": 1.92, "tacho_gain": 5.5, "pot_gain": 1.5}
NOISY_POT = ("emulator.truth.pot_noise=0.1",)  # 5x the model's


def _written(table: dict) -> dict:
    return table["rig"]["joints"]["joint1"]


class _Rows:
    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def record(self, row) -> None:
        self.rows.append(list(row))


def experiment_1(*overrides: str):
    """Experiment 1 in lockstep, in process, on the emulated hardware: the result, and per tick
    the time, the reference and the plant's true angle when the driver read the sensors."""
    from drivers import make_driver
    from rtloop.core.clock import LockstepClock
    from rtloop.core.loop import Loop

    config = load_config(STEP, [*OFFLINE, *overrides])
    driver = make_driver(config)
    true: list[float] = []
    read = driver.read

    def reading():
        true.append(driver.plant.positions[0])
        return read()

    driver.read = reading
    rows = _Rows()
    loop = Loop(config, driver, LockstepClock(config.run.period), sinks=[rows])
    result = loop.run()
    data = np.array(rows.rows)
    reference = data[:, loop.columns.index("joint1.reference")]
    return result, data[:, 0], reference, np.array(true[:len(data)])


def meets_the_claims_on_the_true_position(t, reference, true) -> bool:
    """The paper's claims for experiment 1 (tests/test_emulator_link.check_claims), on the
    plant's true angle, not the log's measured one."""
    error = np.abs(reference - true)
    return all(error[(t >= end - 1.0) & (t < end)].max() < 0.03 for end in (10.0, 16.0, 20.0))


def test_experiment_1_with_the_file_bring_up_used_to_write_misses_the_claims_on_the_truth(
        tmp_path):
    # What bring-up wrote for the drill before it stopped guessing: the log met the claims,
    # the joint stood at 0.912 rad.
    guessed = tmp_path / "guessed.toml"
    guessed.write_text("[rig.joints.joint1]\npot_gain = 1.3653\namplifier_gain = 2.1135\n")
    result, t, reference, true = experiment_1(*LOW_AMPLIFIER, f'rig.include="{guessed}"',
                                              "joints.joint1.vmax=10.5")
    assert result.exit_code == ExitCode.OK, result.message
    assert true[-1] == pytest.approx(0.912, abs=0.01)
    assert not meets_the_claims_on_the_true_position(t, reference, true)


def test_an_amplifier_20_low_and_a_tacho_10_high_write_no_wrong_value(tmp_path):
    """The two cannot be told apart by the pulses: nothing is written for the three gains, the
    notes say which measurement tells them, every value written is the hardware's, and
    experiment 1 with the file meets the claims on the true position. A second bring-up with
    the file still sees the difference (the hardware does not match it)."""
    done, table = _bringup_cli(tmp_path, *LOW_AMPLIFIER, LIMIT)
    assert done.returncode == 0, done.stderr
    written = _written(table)
    assert not {"amplifier_gain", "tacho_gain", "pot_gain"} & set(written), written
    assert written["amplifier_offset"] == 5.0 and written["dead_band"] == 0.0  # as true
    assert "not each gain" in done.stdout and "not measured, not written" in done.stdout
    for key in ("amplifier_gain", "tacho_gain", "pot_gain"):
        assert f"--known joint1.{key}=VALUE" in done.stdout
    include = f'rig.include="{tmp_path / "rig-calibrated.toml"}"'
    result, t, reference, true = experiment_1(*LOW_AMPLIFIER, include)
    assert result.exit_code == ExitCode.OK, result.message
    assert meets_the_claims_on_the_true_position(t, reference, true)
    (again,) = bringup(load_config(STEP, [*OFFLINE, *LOW_AMPLIFIER, LIMIT, include]), Plan())
    assert again.differs and again.unmeasured


def test_a_gain_measured_on_its_own_tells_the_other_two_and_experiment_1_meets_the_claims(
        tmp_path):
    """With the amplifier's gain from a voltmeter (--known), the pulses give the tacho's and the
    pot's: the file holds the hardware's gains, says the vmax the amplifier allows, experiment
    1 with it meets the claims on the true position, and a second bring-up with the file
    reports no difference."""
    out = tmp_path / "rig-calibrated.toml"
    done, table = _bringup_cli(tmp_path, *LOW_AMPLIFIER, LIMIT,
                               known=["joint1.amplifier_gain=1.92"])  # the voltmeter's
    assert done.returncode == 0, done.stderr
    written = _written(table)
    for key, value in TRUE_GAINS.items():
        assert written[key] == pytest.approx(value, rel=0.01), (key, written)
    assert "set joints.joint1.vmax <= 9.6" in done.stdout
    include = f'rig.include="{out}"'
    result, t, reference, true = experiment_1(*LOW_AMPLIFIER, include, "joints.joint1.vmax=9.6")
    assert result.exit_code == ExitCode.OK, result.message
    assert meets_the_claims_on_the_true_position(t, reference, true)
    second, _ = _bringup_cli(tmp_path / "again", *LOW_AMPLIFIER, LIMIT, include)
    assert second.returncode == 0, second.stderr
    assert "DIFFERS" not in second.stdout and "no difference" in second.stdout


def _table_values(stdout: str) -> dict[str, tuple[str, bool]]:
    """The table's measured column for each rig key's row, and whether it DIFFERS."""
    out = {}
    for line in stdout.splitlines():
        words = line.split()
        if words and "_" in words[0] and "(" in line and not words[0].startswith("--"):
            differs = words[-1] == "DIFFERS"
            measured = words[-3] if differs else words[-2]
            out[words[0]] = (measured, differs)
    return out


@pytest.mark.parametrize("truth", [
    ("emulator.truth.dead_band=0.5", "emulator.truth.amplifier_gain=2.3"),
    ("emulator.truth.pot_gain=1.2", "emulator.truth.amplifier_offset=4.9"),
    NOISY_POT,
], ids=["dead band", "pot and offset", "noisy pot"])
def test_the_table_and_the_file_agree_to_the_digit(tmp_path, truth):
    done, table = _bringup_cli(tmp_path, *truth, LIMIT)
    assert done.returncode == 0, done.stderr
    text = (tmp_path / "rig-calibrated.toml").read_text()
    rows = _table_values(done.stdout)
    written = _written(table)
    assert any(differs for _, differs in rows.values())
    for key, value in written.items():
        measured, differs = rows[key]
        if differs:  # what the table says was measured is what the file writes
            assert measured == repr(value), (key, measured, value)
        elif measured != repr(value):  # within the tolerance: the file says what was measured
            assert f"{key} = {value!r}  # measured {measured}: the same" in text, (key, text)
    for key, (_, differs) in rows.items():
        if differs:
            assert key in written, key  # a difference found is a difference written


def test_a_noisy_pot_gets_the_plausibility_to_use_and_experiment_1_runs_with_it(tmp_path):
    """A pot 5x noisier than the model's: experiment 1 trips the plausibility check on noise;
    bring-up finds it, writes the pot's noise and the limits.plausibility value to use, with
    which experiment 1 runs to the end and meets the claims on the true position; a second
    bring-up with the file reports no difference."""
    out = tmp_path / "rig-calibrated.toml"
    tripped, _, _, _ = experiment_1(*NOISY_POT)
    assert tripped.exit_code == ExitCode.SENSOR and "unlike the velocity" in tripped.message
    done, table = _bringup_cli(tmp_path, *NOISY_POT, LIMIT)
    assert done.returncode == 0, done.stderr
    use = done.stdout.splitlines()[-1]  # the line to use it
    (setting,) = [w for w in use.split() if w.startswith("joints.joint1.limits.plausibility=")]
    plausibility = float(setting.split("=")[1])
    assert 0.05 < plausibility <= 0.2
    assert f"joints.joint1.limits.plausibility = {plausibility:g} rad" in done.stdout  # why
    assert _written(table)["pot_noise"] == pytest.approx(0.1, rel=0.25)
    include = f'rig.include="{out}"'
    result, t, reference, true = experiment_1(*NOISY_POT, include, setting)
    assert result.exit_code == ExitCode.OK, result.message
    assert meets_the_claims_on_the_true_position(t, reference, true)
    second, _ = _bringup_cli(tmp_path / "again", *NOISY_POT, LIMIT, include)
    assert "DIFFERS" not in second.stdout and "no difference" in second.stdout


def test_a_known_gain_is_checked_as_a_setting():
    from rtloop.tools.bringup import parse_known

    assert parse_known(["joint1.amplifier_gain=-1.92", "pot_gain=1.5"], ["joint1"]) == {
        "joint1": {"amplifier_gain": 1.92, "pot_gain": 1.5}}
    for bad in ("joint1.supply=12", "joint1.tacho_gain=0", "joint1.tacho_gain=nan",
                "joint1.tacho_gain=1e9", "tacho_gain"):
        with pytest.raises(ConfigError, match="--known"):
            parse_known([bad], ["joint1"])
    with pytest.raises(ConfigError, match="no joint 'wrist'"):
        bringup(load_config(STEP, [*OFFLINE, LIMIT]), Plan(), known={"wrist": {"pot_gain": 1.5}})
