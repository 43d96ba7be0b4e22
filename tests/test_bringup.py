"""`rtloop bringup`: against an emulated rig whose [emulator.truth] differs from the config's
calibration it finds each difference and writes a calibration with which experiment 1 meets the
paper's claims; against a correct rig it reports no difference; it refuses without position
limits and stops at one. Lockstep, seed 1, unless said otherwise."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from runs import OFFLINE, OFFLINE_ARGS
from test_emulator_link import STEP, check_claims, run_rows

from rtloop.bringup import Plan, bringup
from rtloop.config import load_config
from rtloop.errors import ConfigError, ExitCode, FaultError
from rtloop.launch import EmulatorProcess

RTLOOP = [sys.executable, "-c", "import sys; from rtloop.cli import main; sys.exit(main())"]
LIMIT = "joints.joint1.limits.position=1.5"
# The drill of the issue: a reversed motor, a pot of 2.0 V/rad where 1.5 is believed, and an
# amplifier whose 0 V sits at 4.875 V of the D/A, not 5: +0.3 V at the motor for a 0 V command.
DRILL = ("emulator.truth.motor_reversed=true", "emulator.truth.pot_gain=2.0",
         "emulator.truth.amplifier_offset=4.875")


def _bringup_cli(tmp_path: Path, *overrides: str, config: str | Path = STEP,
                 ) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / "rig-calibrated.toml"
    args = [*RTLOOP, "bringup", str(config), "--out", str(out)]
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
    # paper's claims.
    include = f'rig.include="{tmp_path}/rig-calibrated.toml"'
    raw = load_config(STEP, [*OFFLINE, *DRILL, include]).raw
    with EmulatorProcess(raw, args=["--endpoint", "tcp://127.0.0.1:*"]) as child:
        link = ['driver.kind="daq"', f'driver.daq.endpoint="{child.ready["endpoint"]}"',
                "driver.daq.timeout=1.0"]
        _, columns, data = run_rows(STEP, *link, include)
    check_claims(STEP, columns, data)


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
    fewer than two differences, so bring-up says it cannot tell, and trusts the tacho."""
    (report,) = bringup(load_config(STEP, [*OFFLINE, "emulator.truth.tacho_gain=7.5",
                                           "emulator.truth.pot_gain=1.8"]), Plan())
    assert report.differs and report.corrected["tacho_gain"] == 5.0
    assert any("cannot all be told apart" in note for note in report.notes)
