"""One rig table: [rig] (with per-joint overrides) is the one place of the sensor chain, wiring,
calibration and amplifier, read by the in-process driver, the daq driver and the emulated card;
the emulator's hello reports the calibration it serves and a driver that believes another one
refuses at open naming the key; [emulator.truth] is the explicit way for the emulated hardware
to differ; every table is validated at load whatever the driver; [rig] include."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_emulator_link import ServerThread, run_rows

from drivers import make_driver
from emulator.output import Amplifier
from rtloop.config.schema import load_config, parse_config
from rtloop.errors import ConfigError, DriverError, ExitCode
from rtloop.system.launch import EmulatorProcess
from runs import OFFLINE, OFFLINE_ARGS

ROOT = Path(__file__).resolve().parents[1]
STEP = str(ROOT / "configs" / "step.toml")
TWO_LINK = str(ROOT / "configs" / "two_link.toml")
RTLOOP = [sys.executable, "-c", "import sys; from rtloop.tools.cli import main; sys.exit(main())"]


def test_each_joint_takes_the_top_level_keys_and_its_own_overrides():
    config = load_config(TWO_LINK, [*OFFLINE, "rig.pot_gain=2.0", "rig.joints.elbow.pot_gain=3.0",
                                    "rig.joints.elbow.tacho_range=1",
                                    "rig.joints.shoulder.amplifier_gain=-2.4"])
    shoulder, elbow = config.rig.joints
    assert (shoulder.pot_gain, elbow.pot_gain) == (2.0, 3.0)
    assert (shoulder.tacho_range, elbow.tacho_range) == (0, 1)
    assert (shoulder.amplifier_gain, elbow.amplifier_gain) == (-2.4, 2.4)
    assert [(j.pot_channel, j.tacho_channel, j.ao_channel) for j in config.rig.joints] == \
        [(0, 1, 0), (2, 3, 1)]


@pytest.mark.parametrize("override, key, words", [
    # The old three tables: the emulator's sensors could silently differ from the driver's.
    ("emulator.sensors.pot_gain=2.0", "emulator.sensors", "written once, in [rig]"),
    ("driver.daq.pot_gain=2.0", "driver.daq.pot_gain", "written once, in [rig]"),
    ("driver.inprocess.sensors.tacho_gain=5.0", "driver.inprocess.sensors.tacho_gain",
     "written once, in [rig]"),
    ("emulator.card.da_range=5.0", "emulator.card.da_range", "written once, in [rig]"),
    # Typos in [emulator] were never reported with the in-process driver.
    ("emulator.card.wachdog=0.1", "emulator.card.wachdog", "did you mean 'watchdog'"),
    ("emulator.sensor.pot_gain=1.0", "emulator.sensor", "unknown key"),
    ("emulator.endpoint=\"udp://x\"", "emulator.endpoint", "must be ipc://PATH"),
    ("emulator.truth.pot_gian=2.0", "emulator.truth.pot_gian", "did you mean 'pot_gain'"),
    ("emulator.truth.pot_gain=0", "emulator.truth.pot_gain", "must not be 0"),
    ("emulator.truth.motor_reversed=1", "emulator.truth.motor_reversed", "true or false"),
    ("emulator.truth.joints.joint2.pot_gain=2.0", "emulator.truth.joints.joint2",
     "no such joint"),
    ("emulator.truth.joints.joint1.dead_band=-1", "emulator.truth.joints.joint1.dead_band",
     "must be >= 0"),
    ("rig.joints.jiont1.pot_gain=1.0", "rig.joints.jiont1", "no such joint"),
    ("rig.joints.joint1.amplifier_offset=11", "rig.joints.joint1.amplifier_offset",
     "must be <= 10"),
    ("rig.tacho_ripple=1.0", "rig.tacho_ripple", "must be < 1"),
    ("rig.joints.joint1.tacho_channel=0", "rig.joints.joint1.tacho_channel", "wired twice"),
    ("emulator.can.v_inn=24.0", "emulator.can.v_inn", "did you mean 'v_in'"),
    ("emulator.can.min_duty=0.99", "emulator.can.min_duty", "must be < max_duty"),
    ("emulator.can.joints.joint1.sign=-1", "emulator.can.joints.joint1",
     "stands for one of [driver.can.joints]"),
])
@pytest.mark.parametrize("driver", ["inprocess", "daq"])
def test_every_rig_and_emulator_key_is_validated_at_load_whatever_the_driver(override, key,
                                                                              words, driver):
    with pytest.raises(ConfigError) as info:
        load_config(STEP, [*OFFLINE, override, f'driver.kind="{driver}"'])
    assert info.value.key == key and info.value.file == STEP
    assert words in str(info.value)


def test_the_old_silent_mismatch_is_now_a_config_error_exit_2():
    """`--set driver.kind=daq --set emulator.sensors.pot_gain=2.0` names a table the rig table
    replaced: a config error, exit 2 (a run would measure the angle 0.75 x the true one)."""
    done = subprocess.run([*RTLOOP, "run", STEP, *OFFLINE_ARGS, "--no-log",
                           "--set", 'driver.kind="daq"',
                           "--set", "emulator.sensors.pot_gain=2.0"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == ExitCode.CONFIG
    assert "emulator.sensors: the sensors, calibration and amplifier are written once" \
        in done.stderr


@pytest.mark.parametrize("served, key", [
    ("rig.pot_gain=2.0", "rig.joints.joint1.pot_gain = 2.0, this run's config says 1.5"),
    ("rig.joints.joint1.pot_offset=0.1", "rig.joints.joint1.pot_offset = 0.1"),
    ("rig.tacho_gain=4.0", "rig.joints.joint1.tacho_gain = 4.0"),
    ("rig.joints.joint1.amplifier_offset=4.9", "rig.joints.joint1.amplifier_offset = 4.9"),
    ("rig.amplifier_gain=-2.4", "rig.joints.joint1.amplifier_gain = -2.4"),
    ("rig.tacho_range=1", "rig.joints.joint1.tacho_range = 1"),
    ("rig.joints.joint1.pot_channel=5", "rig.joints.joint1.pot_channel = 5"),
    ("rig.ready_bit=3", "rig.ready_bit = 3"),
    ("rig.da_range=5.0", "rig.da_range = 5.0"),
])
def test_a_driver_refuses_an_emulator_serving_another_calibration_naming_the_key(
        tmp_path, served, key):
    server = ServerThread(f"ipc://{tmp_path}/daq.ipc", "lockstep", served)
    try:
        driver = make_driver(load_config(STEP, [*OFFLINE,
            'driver.kind="daq"', f'driver.daq.endpoint="{server.server.endpoint}"']))
        with pytest.raises(DriverError, match=f"serves {key}") as info:
            driver.open()
        assert "\n" not in str(info.value)
        driver.close()
        assert server.card.steps == 0 and not server.card.enabled  # nothing moved
        # The same emulator and a driver that believes what it serves: no complaint.
        same = make_driver(load_config(STEP, [*OFFLINE, served, 'driver.kind="daq"',
                                              f'driver.daq.endpoint="{server.server.endpoint}"']))
        same.open()
        same.close()
    finally:
        server.close()


def test_a_hand_started_emulator_with_another_calibration_ends_the_run_at_open_exit_3(tmp_path):
    raw = load_config(STEP, [*OFFLINE, "rig.joints.joint1.pot_gain=2.0"]).raw
    with EmulatorProcess(raw, args=["--endpoint", f"ipc://{tmp_path}/hand.ipc"]) as child:
        done = subprocess.run([*RTLOOP, "run", STEP, *OFFLINE_ARGS, "--no-log",
                               "--set", 'driver.kind="daq"',
                               "--set", f'driver.daq.endpoint="{child.ready["endpoint"]}"'],
                              capture_output=True, text=True, timeout=60)
    assert done.returncode == ExitCode.DRIVER
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "serves rig.joints.joint1.pot_gain = 2.0" in lines[0]
    assert "nothing ran" in lines[0]  # refused at open: not a single write


TRUTH = ("emulator.truth.pot_gain=1.6", "emulator.truth.tacho_gain=5.3",
         "emulator.truth.joints.joint1.amplifier_offset=4.95", "emulator.truth.dead_band=0.2",
         "emulator.truth.pot_noise=0.03", "run.duration=3.0")


def test_the_truth_is_the_same_hardware_in_process_and_through_the_emulator():
    """[emulator.truth] changes the modelled hardware, not the calibration: the in-process and
    the emulator-process logs stay equal to the bit, and differ from the rig without it."""
    _, columns, local = run_rows(STEP, *TRUTH)
    _, _, remote = run_rows(STEP, *TRUTH, 'driver.kind="daq"', "driver.daq.timeout=1.0")
    np.testing.assert_array_equal(local, remote)
    _, _, plain = run_rows(STEP, "run.duration=3.0")
    assert not np.array_equal(plain, local)


def test_a_true_pot_gain_scales_what_the_calibrated_driver_reads():
    config = load_config(STEP, [*OFFLINE, "emulator.truth.pot_gain=2.0",
                                "emulator.truth.pot_noise=0",
                                "emulator.truth.filter_hz=0"])
    driver = make_driver(config)
    with driver:
        for _ in range(100):
            driver.write([3.0])
        sample = driver.read()
    true = driver.plant.positions[0]
    assert sample.positions[0] == pytest.approx(true * 2.0 / 1.5, abs=0.004)


def test_a_truth_on_the_amplifier_needs_the_modelled_output_stage_in_process():
    config = load_config(STEP, [*OFFLINE, "driver.inprocess.output.enabled=false",
                                "emulator.truth.motor_reversed=true"])
    with pytest.raises(ConfigError) as info:
        make_driver(config)
    assert info.value.key == "emulator.truth.amplifier_gain"


def test_the_amplifier_s_dead_band_and_a_reversed_motor():
    amp = Amplifier(2.4, 5.0, 12.0, dead_band=0.5)
    assert amp.output(5.1) == 0.0 and amp.output(4.9) == 0.0  # +-0.24 V: inside the band
    assert amp.output(6.0) == pytest.approx(1.9) and amp.output(4.0) == pytest.approx(-1.9)
    assert amp.output(10.0) == pytest.approx(11.5)  # saturated at 12 V, less the band
    assert Amplifier(-2.4, 5.0, 12.0).output(6.0) == pytest.approx(-2.4)  # reversed


def _rig_file(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("what", ["system file", "fifo", "folder", "huge", "deep", "binary"])
def test_a_rig_include_that_is_no_calibration_file_is_refused_unread(tmp_path, what):
    """An include is read only if it is a .toml file, regular, small, text and shallow: a
    system file (/etc/shadow) is refused before it is opened, so the error cannot tell of its
    contents (it gave the line and column of its first bad byte); a FIFO does not block."""
    target = {"system file": "../../../../../../etc/shadow", "fifo": tmp_path / "x.toml",
              "folder": tmp_path / "d.toml", "huge": tmp_path / "big.toml",
              "deep": tmp_path / "deep.toml", "binary": tmp_path / "bin.toml"}[what]
    if what == "fifo":
        os.mkfifo(target)
    elif what == "folder":
        os.mkdir(target)
    elif what == "huge":
        target.write_text("[rig]\n" + "# pad\n" * 400_000)
    elif what == "deep":
        target.write_text("[rig]\nx = " + "[" * 64 + "]" * 64 + "\n")
    elif what == "binary":
        target.write_bytes(b"[rig]\n\xff\xfe\x00")
    with pytest.raises(ConfigError) as caught:
        load_config(STEP, [*OFFLINE, f'rig.include="{target}"'])
    message = str(caught.value)
    assert "line" not in message and "column" not in message, message
    if what == "system file":
        assert caught.value.key == "rig.include" and "not a .toml" in message


def test_rig_include_lays_a_calibration_file_over_the_rig_table(tmp_path):
    cal = _rig_file(tmp_path / "cal.toml", "[rig.joints.joint1]\npot_gain = 2.0\n"
                                           "amplifier_offset = 4.875\n")
    config = load_config(STEP, [*OFFLINE, f'rig.include="{cal}"'])
    joint = config.rig.joints[0]
    assert (joint.pot_gain, joint.amplifier_offset, joint.tacho_gain) == (2.0, 4.875, 5.0)
    assert config.raw["rig"]["joints"]["joint1"]["pot_gain"] == 2.0  # the run log records it
    # A relative path is read from the config's directory (as the emulator's child reads it).
    copy = tmp_path / "copy.toml"
    copy.write_text(Path(STEP).read_text().replace("[rig]\n", '[rig]\ninclude = "cal.toml"\n'))
    assert load_config(copy).rig.joints[0].pot_gain == 2.0
    # Through the daq driver's own child: the child sees the same calibration, no mismatch
    # (the offset leaves the D/A's 0 V at -11.7 V on the motor: vmax within it).
    result, _, _ = run_rows(str(copy), 'driver.kind="daq"', "run.duration=0.5",
                            "joints.joint1.vmax=11.7")
    assert result.ticks == 100


# The drill of the bring-up: an amplifier 20 % low and a tacho 10 % high, the rest as believed.
LOW_AMPLIFIER = ("emulator.truth.amplifier_gain=1.92", "emulator.truth.tacho_gain=5.5")


def hardware_of(config) -> list[dict]:
    """The emulated hardware's joints as the run builds them (in-process), and as the
    emulator process does from the run's effective config (what its child is given)."""
    from dataclasses import asdict

    from emulator.config import parse_emulator_config, parse_settings

    mine = config.emulator.hardware or config.rig.joints
    part = parse_emulator_config(config.raw, config.file)
    child = parse_settings(part).hardware or part.rig.joints
    assert [asdict(j) for j in mine] == [asdict(j) for j in child]
    return [asdict(j) for j in mine]


@pytest.mark.parametrize("config, truth, text", [
    (STEP, LOW_AMPLIFIER,  # what bring-up wrote for that drill: wrong, and it must not matter
     "[rig.joints.joint1]\npot_gain = 1.3653\namplifier_gain = 2.1135\n"),
    (STEP, LOW_AMPLIFIER, "[rig]\npot_gain = 1.3653\ntacho_gain = 5.5\nsupply = 10.0\n"
                          "amplifier_offset = 4.9\npot_noise = 0.1\ndead_band = 0.5\n"),
    (STEP, (), "[rig]\namplifier_gain = 2.0\nfilter_hz = 5.0\n"),
    (TWO_LINK, ("emulator.truth.joints.elbow.pot_gain=1.2",),
     "[rig]\npot_gain = 1.4\n[rig.joints.elbow]\npot_gain = 1.1\ntacho_gain = 4.0\n"),
], ids=["bring-up's file", "top level", "no truth", "2-link"])
def test_a_rig_include_never_changes_the_emulated_hardware(tmp_path, config, truth, text):
    """The hardware is the config's own [rig] and [emulator.truth]: an include changes what the
    drivers believe (the rig), in this process and in the emulator's child alike, never the
    hardware, whatever keys it lays over (top level, per joint, ones the truth names too)."""
    cal = _rig_file(tmp_path / "cal.toml", text)
    without = load_config(config, [*OFFLINE, *truth])
    included = load_config(config, [*OFFLINE, *truth, f'rig.include="{cal}"'])
    assert included.rig != without.rig  # the belief moved
    assert hardware_of(included) == hardware_of(without)  # the hardware did not
    # and resolving the effective config again (the emulator's child does) changes nothing
    assert parse_config(copy.deepcopy(included.raw), included.file).raw == included.raw


def test_the_emulated_hardware_under_a_corrected_include_is_the_truth_s(tmp_path):
    cal = _rig_file(tmp_path / "cal.toml", "[rig.joints.joint1]\npot_gain = 1.3653\n"
                                           "amplifier_gain = 2.1135\n")
    config = load_config(STEP, [*OFFLINE, *LOW_AMPLIFIER, f'rig.include="{cal}"'])
    (joint,) = hardware_of(config)
    assert (joint["pot_gain"], joint["amplifier_gain"], joint["tacho_gain"]) == (1.5, 1.92, 5.5)
    assert (config.rig.joints[0].pot_gain, config.rig.joints[0].amplifier_gain) == \
        (1.3653, 2.1135)
    # The in-process plant's sensors and amplifier are that hardware's.
    driver = make_driver(config)
    assert driver.sensors.joints[0].pot_gain == 1.5
    assert driver.amplifiers[0].params.gain == 1.92


@pytest.mark.parametrize("text, key", [
    ("[run]\nduration = 1.0\n", "run"),
    ('[rig]\ninclude = "other.toml"\n', "rig.include"),
    ("[rig.joints.joint1]\npot_gain = 0.0\n", "rig.joints.joint1.pot_gain"),
])
def test_a_bad_calibration_file_is_a_config_error_naming_its_key(tmp_path, text, key):
    cal = _rig_file(tmp_path / "cal.toml", text)
    with pytest.raises(ConfigError) as info:
        load_config(STEP, [*OFFLINE, f'rig.include="{cal}"'])
    assert info.value.key == key
    with pytest.raises(ConfigError, match="no such file"):
        load_config(STEP, [*OFFLINE, f'rig.include="{tmp_path / "missing.toml"}"'])


def test_a_malformed_or_foreign_calibration_in_a_hello_is_one_line_never_a_crash():
    from rtloop.settings.rig import calibration, calibration_mismatch

    mine = calibration(load_config(TWO_LINK, OFFLINE).rig)
    assert calibration_mismatch(mine, calibration(load_config(TWO_LINK, OFFLINE).rig)) is None
    joints = mine["joints"]
    for served, words in [
        ("x", "malformed"),
        ({**mine, "joints": 5}, "serves no rig.joints.shoulder.pot_channel"),
        ({**mine, "joints": {**joints, "shoulder": [1]}}, "serves no rig.joints.shoulder."),
        ({**mine, "joints": {"shoulder": joints["shoulder"]}}, "serves no rig.joints.elbow."),
        ({**mine, "joints": {**joints, "wrist": joints["elbow"]}},
         "'rig.joints.wrist.pot_channel'"),
        ({**mine, "enable_bit": "a\nb" * 100}, "serves rig.enable_bit = 'a\\nba"),
    ]:
        problem = calibration_mismatch(mine, served)
        assert problem is not None and words in problem and "\n" not in problem
        assert len(problem) < 200


@pytest.mark.parametrize("override, key, words", [
    ("rig.pot_gain=1e6", "rig.pot_gain", "must be <= 1000"),
    ("rig.joints.joint1.amplifier_gain=-2000", "rig.joints.joint1.amplifier_gain", ">= -1000"),
    ("rig.pot_noise=1e9", "rig.pot_noise", "must be <= 100"),
    ("rig.joints.joint1.pot_channel=256", "rig.joints.joint1.pot_channel", "must be <= 255"),
    ("rig.tacho_range=64", "rig.tacho_range", "must be <= 63"),
    ("rig.enable_bit=32", "rig.enable_bit", "must be <= 31"),
    ("emulator.truth.tacho_gain=1e9", "emulator.truth.tacho_gain", "must be <= 1000"),
])
def test_every_rig_value_is_bounded(override, key, words):
    with pytest.raises(ConfigError) as info:
        load_config(STEP, [*OFFLINE, override])
    assert info.value.key == key and words in str(info.value)
