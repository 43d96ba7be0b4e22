"""Config validation: every bad key, type or value names the key and the file, exit 2."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import numpy as np
import pytest
from runs import CONFIGS

from rtloop.config.schema import load_config, parse_config
from rtloop.control.rac import lyapunov_weights
from rtloop.errors import ConfigError
from rtloop.settings.declare import apply_overrides, parse_override
from rtloop.tools.cli import main

STEP = CONFIGS / "step.toml"


@pytest.mark.parametrize("override, key, words", [
    ("run.period=-0.005", "run.period", "must be > 0"),
    ("run.period=\"fast\"", "run.period", "must be a number"),
    ("run.duration=0", "run.duration", "must be > 0"),
    ("run.clock=\"wallclock\"", "run.clock", "must be one of"),
    ("run.speed=3", "run.speed", "unknown key"),
    ("joints.joint1.vmax=0", "joints.joint1.vmax", "must be > 0"),
    ("joints.joint1.controller.rac.p=0", "joints.joint1.controller.rac.p", "must be >= 1"),
    ("joints.joint1.controller.K=[64]", "joints.joint1.controller.K", "must have 2 elements"),
    ("joints.joint1.controller.K=[64, -1]", "joints.joint1.controller.K[1]", "must be > 0"),
    ("joints.joint1.controller.kind=\"lqr\"", "joints.joint1.controller.kind",
     "must be one of"),
    ("joints.joint1.controller.rac.theta_weights=[1, 2]",
     "joints.joint1.controller.rac.theta_weights", "must have 3 elements"),
    ("joints.joint1.controller.rac.mu_integral=[true]",
     "joints.joint1.controller.rac.mu_integral[0]", "must be a number"),
    ("joints.joint1.reference.kind=\"square\"", "joints.joint1.reference.kind",
     "must be one of"),
    ("joints.joint1.disturbance.values=[1, 2]", "joints.joint1.disturbance.values",
     "must have 3 elements"),
    ("plant.kind=\"spring\"", "plant.kind", "must be one of"),
    ("plant.physics_step=0.0007", "plant.physics_step", "must divide run.period"),
    ("plant.arm.links=3", "plant.arm.links", "must be <= 2"),
    ("plant.kind=\"arm\"", None, None),  # valid: the arm's table is there
    ("plant.identified.num=[1, 2, 3]", "plant.identified.num", "strictly proper"),
    # The sensor chain is the rig table's (written once for every driver and the emulator).
    ("rig.ad_bits=4", "rig.ad_bits", "must be >= 8"),
    ("rig.filter=10", "rig.filter", "did you mean 'filter_hz'"),
    ("driver.inprocess.sensors.bits=12", "driver.inprocess.sensors.bits", "written once, in [rig]"),
    ("driver.kind=\"ethercat\"", "driver.kind", "must be one of"),
    ("joints.joint1.controller.rac.lyapunov={alpha=[-1.0], alpha0=[1.0, 1.0]}",
     "joints.joint1.controller.rac.lyapunov", "give either theta_weights or lyapunov"),
])
def test_bad_values_name_key_and_file(override, key, words):
    if key is None:
        load_config(STEP, [override])
        return
    with pytest.raises(ConfigError) as info:
        load_config(STEP, [override])
    assert info.value.key == key
    assert info.value.file == str(STEP)
    assert words in str(info.value)


def test_lyapunov_route_computes_the_weights():
    raw = tomllib.loads(STEP.read_text())
    del raw["joints"]["joint1"]["controller"]["rac"]["theta_weights"]
    overrides = ["joints.joint1.controller.rac.lyapunov={alpha=[6.0], alpha0=[11.0, 6.0]}"]
    cfg = parse_config(apply_overrides(raw, overrides, str(STEP)), str(STEP))
    expected = lyapunov_weights([0.0], [6.0], [11.0, 6.0], np.eye(3))
    assert list(cfg.joints[0].controller.theta_weights) == pytest.approx(expected)


def test_non_hurwitz_lyapunov_model_is_a_config_error():
    raw = tomllib.loads(STEP.read_text())
    rac = raw["joints"]["joint1"]["controller"]["rac"]
    del rac["theta_weights"]
    rac["lyapunov"] = {"alpha": [-1.0], "alpha0": [1.0, 1.0]}
    with pytest.raises(ConfigError, match="not Hurwitz") as info:
        parse_config(raw, "x.toml")
    assert info.value.key == "joints.joint1.controller.rac.lyapunov.alpha"


def test_override_values_are_toml_or_bare_strings():
    assert parse_override("a.b=1.5") == (["a", "b"], 1.5)
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    assert parse_override("plant.kind=arm") == (["plant", "kind"], "arm")
    with pytest.raises(ConfigError):
        parse_override("no-equals-sign")


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nperiod = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_joint_count_must_match_the_plant():
    with pytest.raises(ConfigError, match="2 joint"):
        load_config(STEP, ["plant.kind=arm", "plant.arm.links=2"])


@pytest.mark.parametrize("args", [
    ["--set", "run.period=-1"],
    ["--set", "joints.joint1.controller.rac.p=0"],
    ["--set", "joints.joint1.vmax=0"],
    ["--set", "bogus=1"],
])
def test_cli_config_error_is_one_line_exit_2_no_traceback(args):
    proc = subprocess.run([sys.executable, "-m", "rtloop", "run", str(STEP), "--no-log",
                           *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert str(STEP) in lines[0] and "config error" in lines[0]


def test_cli_in_process_returns_2(capsys):
    assert main(["run", str(STEP), "--no-log", "--set", "run.seed=-3"]) == 2
    assert "run.seed" in capsys.readouterr().err
