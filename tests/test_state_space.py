"""The ``state_space`` plant (a linear model of any order per joint, exact ZOH), the rig's sensor
chain sized for a faster joint, and a driver whose device brings its own physics (no [plant]).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.base import Driver, Sample
from emulator.plant import StateSpacePlant, parse_state_space
from rtloop.config.schema import load_config, parse_config
from rtloop.errors import ConfigError, ExitCode
from rtloop.settings.declare import Section, read_toml
from rtloop.tools.cli import main
from runs import CONFIGS, run_cli

MSD = "mass_spring_damper.toml"
# T(s) of (62), the identified plant of configs/step.toml
NUM, DEN = [-0.01216, 1.91], [1.0, 24.15, 1.201e-12]


def _state_space(num: Sequence[float] = NUM, den: Sequence[float] = DEN) -> list[str]:
    """Overrides that make step.toml's joint a state-space plant of T(s) = num / den."""
    return ['plant.kind="state_space"',
            f"plant.state_space.joints.joint1.num={list(num)}",
            f"plant.state_space.joints.joint1.den={list(den)}"]


def _logged(run) -> dict[str, np.ndarray]:
    """Every column of a joint1 run's log but the wall-clock ones, by name."""
    return {name: run.log.column(name) for name in run.log.columns
            if "wall" not in name and "compute" not in name}


# ---------------------------------------------------------------------------- T(s) in lockstep


def test_state_space_of_the_transfer_function_is_the_identified_plant_bit_for_bit(tmp_path):
    """The same T(s) as a state-space plant and as the identified one (without its gravity
    load, which a linear model has not): the whole log equal to the bit, sensors and RAC on."""
    identified = run_cli("step.toml", tmp_path, "plant.identified.gravity_voltage=0.0",
                         "run.duration=4.0", name="identified")
    state_space = run_cli("step.toml", tmp_path, *_state_space(), "run.duration=4.0",
                          name="state_space")
    assert identified.code == state_space.code == 0
    a, b = _logged(identified), _logged(state_space)
    assert a.keys() == b.keys() and len(a) > 3
    for name in a:
        assert np.array_equal(a[name], b[name]), name
    assert np.abs(a["joint1.position"]).max() > 0.5  # it moved: the step to 1 rad


def test_state_space_matrices_of_another_realisation_match_to_1e_12(tmp_path):
    """T(s) of (62) as A, B, C of a realisation other than scipy's canonical one (a similarity
    transform), with q' as C's second row and D's second element (the zero makes q' depend on
    u): the closed loop on the true state matches the identified plant's to 1e-12."""
    from scipy import signal

    a, b, c, _ = signal.tf2ss(NUM, DEN)
    t = np.array([[1.0, 0.3], [-0.2, 2.0]])
    ti = np.linalg.inv(t)
    a2, b2, c2 = t @ a @ ti, t @ b, c @ ti
    velocity_row, velocity_d = c2 @ a2, (c2 @ b2)[0, 0]
    rows = [list(map(float, c2[0])), list(map(float, velocity_row[0]))]
    overrides = ['plant.kind="state_space"',
                 f"plant.state_space.joints.joint1.A={[list(map(float, r)) for r in a2]}",
                 f"plant.state_space.joints.joint1.B={list(map(float, b2[:, 0]))}",
                 f"plant.state_space.joints.joint1.C={rows}",
                 f"plant.state_space.joints.joint1.D=[0.0, {float(velocity_d)!r}]"]
    ideal = ("driver.inprocess.sensors.enabled=false", "run.duration=4.0")
    identified = run_cli("step.toml", tmp_path, "plant.identified.gravity_voltage=0.0", *ideal,
                         name="identified")
    state_space = run_cli("step.toml", tmp_path, *overrides, *ideal, name="state_space")
    assert identified.code == state_space.code == 0
    x, y = _logged(identified), _logged(state_space)
    for name in ("joint1.position", "joint1.velocity"):
        assert np.max(np.abs(x[name] - y[name])) < 1e-12, name
    assert not np.array_equal(x["joint1.position"], y["joint1.position"])  # another realisation


# ---------------------------------------------------------------------------- the analytic MSD


def _msd_plant(h: float, rows: int = 2) -> StateSpacePlant:
    table: dict[str, Any] = {"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 1.0],
                             "C": [[1.0, 0.0], [0.0, 1.0]] if rows == 2 else [[1.0, 0.0]]}
    params = parse_state_space(Section({"input": "torque", "joints": {"mass": table}},
                                       "msd.toml", "plant.state_space"))
    return StateSpacePlant(params, h)


@pytest.mark.parametrize("rows", [2, 1])
def test_mass_spring_damper_step_response_is_the_analytic_one(rows):
    """m = 1, c = 0.5, k = 4 under a unit torque step: q and q' at every sample instant are the
    closed form (an exact ZOH step is exact for a held input), whether q' is C's second row or
    q's derivative."""
    m, c, k, force, h = 1.0, 0.5, 4.0, 1.0, 0.001
    wn = math.sqrt(k / m)
    zeta = c / (2.0 * math.sqrt(k * m))
    wd = wn * math.sqrt(1.0 - zeta**2)
    plant = _msd_plant(h, rows)
    worst_q = worst_v = 0.0
    for step in range(1, 8001):  # 8 s, four periods of the damped oscillation
        plant.step([force], h)
        t = step * h
        decay = math.exp(-zeta * wn * t)
        q = force / k * (1.0 - decay * (math.cos(wd * t) + zeta * wn / wd * math.sin(wd * t)))
        v = force / (m * wd) * decay * math.sin(wd * t)
        worst_q = max(worst_q, abs(plant.positions[0] - q))
        worst_v = max(worst_v, abs(plant.velocities[0] - v))
    assert worst_q < 1e-12 and worst_v < 1e-12, (worst_q, worst_v)
    assert max(abs(plant.positions[0]), 0.2) > 0.2  # it moved (settling near F/k = 0.25)


def test_a_state_space_plant_of_order_ten_runs(tmp_path):
    """Any order: a chain of ten first-order lags, through the CLI in lockstep."""
    n = 10
    a = [[-5.0 if i == j else (5.0 if j == i - 1 else 0.0) for j in range(n)] for i in range(n)]
    b = [5.0] + [0.0] * (n - 1)
    c = [[0.0] * (n - 1) + [1.0]]
    path = tmp_path / "lags.toml"
    data = read_toml(CONFIGS / MSD)
    data["plant"]["state_space"] = {"input": "voltage", "joints": {"mass": {"A": a, "B": b,
                                                                          "C": c}}}
    data["joints"]["mass"]["actuator"] = {"command": "voltage"}
    data["joints"]["mass"]["controller"]["pid"].update(output="voltage", kp=4.0, kd=0.5)
    data["run"]["duration"] = 2.0
    _write_toml(path, data)
    run = run_cli(path, tmp_path, name="lags")
    assert run.code == 0, run.summary
    assert abs(run.log.column("mass.position")[-1]) > 0.1


# ---------------------------------------------------------------------------- bad matrices


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f'"{k}" = {_value(x)}' for k, x in v.items()) + "}"
    return json.dumps(v)


def _write_toml(path: Path, data: dict[str, Any]) -> None:
    """``data`` as TOML: every leaf a dotted key at the top, in order."""
    lines = []

    def walk(prefix: str, table: dict[str, Any]) -> None:
        for key, value in table.items():
            dotted = f'{prefix}"{key}"'
            if isinstance(value, dict) and value:
                walk(dotted + ".", value)
            else:
                lines.append(f"{dotted} = {_value(value)}")
    walk("", data)
    path.write_text("\n".join(lines) + "\n")


BAD = [
    ({"A": [[0.0, 1.0], [-4.0]], "B": [0.0, 1.0], "C": [[1.0, 0.0]]}, "A[1]",
     "must have 2 elements"),
    ({"A": [[0.0, 1.0], [-4.0, float("nan")]], "B": [0.0, 1.0], "C": [[1.0, 0.0]]},
     "A[1][1]", "finite"),
    ({"A": [[0.0, 1.0], [-4.0, 1e13]], "B": [0.0, 1.0], "C": [[1.0, 0.0]]}, "A[1][1]",
     "<= 1e+12"),
    ({"A": [[0.0] * 21 for _ in range(21)], "B": [1.0] * 21, "C": [[1.0] * 21]}, "A",
     "at most 20 x 20"),
    ({"A": [0.0, 1.0], "B": [0.0, 1.0], "C": [[1.0, 0.0]]}, "A", "array of rows"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 1.0, 2.0], "C": [[1.0, 0.0]]}, "B",
     "must have 2 elements"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "C": [[1.0, 0.0]]}, "B", "missing"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 1.0]}, "C", "missing"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 1.0], "C": [[1.0, 0.0, 0.0]]}, "C[0]",
     "must have 2 elements"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 1.0], "C": [[1, 0], [0, 1], [1, 1]]}, "C",
     "one (q) or two"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 1.0], "C": [[1.0, 0.0]], "D": [0.5]}, "D",
     "must be 0"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 1.0], "C": [[1.0, 0.0]], "D": [0.0, 0.0]},
     "D", "must have 1 elements"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 0.0], "C": [[1.0, 0.0]]}, "C",
     "does not see the input"),
    ({"A": [[-1.0, 0.0], [0.0, -2.0]], "B": [1.0, 0.0], "C": [[0.0, 1.0]]}, "C",
     "does not see the input"),
    ({"num": [1.0, 0.0, 1.0], "den": [1.0, 2.0, 1.0]}, "num", "strictly proper"),
    ({"num": [1.0], "den": [0.0, 1.0]}, "den", "leading coefficient"),
    ({"num": [1.0]}, "den", "missing"),
    ({"num": [0.0], "den": [1.0, 1.0]}, "num", "is 0"),
    ({"num": [1.0], "den": [1.0] * 22}, "den", "at most 21"),
    ({"num": [1.0], "den": [1.0, 1.0], "A": [[1.0]]}, "A", "not both"),
    ({"B": [1.0]}, "A", "missing"),
    ({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [0.0, 1.0], "C": [[1.0, 0.0]], "E": 1}, "E",
     "unknown key"),
]


@pytest.mark.parametrize(("model", "key", "words"), BAD,
                         ids=[f"{key}:{words}" for _, key, words in BAD])
def test_bad_matrices_are_refused_with_file_and_key(tmp_path, model, key, words):
    data = read_toml(CONFIGS / MSD)
    data["plant"]["state_space"]["joints"]["mass"] = model
    path = tmp_path / "bad.toml"
    _write_toml(path, data)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert caught.value.file == str(path)
    assert caught.value.key == f"plant.state_space.joints.mass.{key}"
    assert words in str(caught.value)


def test_a_bad_matrix_through_the_cli_exits_2_naming_file_and_key(capsys):
    code = main(["run", str(CONFIGS / MSD), "--clock", "lockstep",
                 "--set", "plant.state_space.joints.mass.B=[0.0]"])
    assert code == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert "mass_spring_damper.toml" in err and "plant.state_space.joints.mass.B" in err
    assert "Traceback" not in err


def test_the_plant_joints_are_the_configs_in_its_order(tmp_path):
    data = read_toml(CONFIGS / MSD)
    joints = data["plant"]["state_space"]["joints"]
    joints["other"] = joints.pop("mass")
    with pytest.raises(ConfigError) as caught:
        parse_config(data, "msd.toml")
    assert caught.value.key == "plant.state_space.joints"
    assert "other" in str(caught.value) and "mass" in str(caught.value)


def test_a_torque_plant_refuses_a_voltage_actuator():
    data = read_toml(CONFIGS / MSD)
    data["joints"]["mass"]["actuator"] = {"command": "voltage"}
    data["joints"]["mass"]["controller"]["pid"]["output"] = "voltage"
    with pytest.raises(ConfigError) as caught:
        parse_config(data, "msd.toml")
    assert caught.value.key == "joints.mass.actuator.command"
    assert "torque only" in str(caught.value)


# ---------------------------------------------------------------------------- the sensor chain


def test_the_mass_spring_damper_moves_beyond_2_rad_s_within_the_tacho_range(tmp_path):
    """Sized by its keys (tacho_gain = 3 V per rad/s), the tacho reads 2.5 rad/s on the
    +-10 V A/D: the run ends OK, its logged speed beyond 2 rad/s."""
    run = run_cli(MSD, tmp_path, "run.duration=6.0")
    assert run.code == 0, run.summary
    assert np.abs(run.log.column("mass.velocity")).max() > 2.2


def test_the_paper_rigs_tacho_reads_the_rail_at_that_speed(tmp_path, capsys):
    """With the paper's 5 V per rad/s (and no speed limit for the load check to compare), the
    same motion reads the A/D rail: a sensor fault, exit 4, naming the tacho."""
    data = read_toml(CONFIGS / MSD)
    del data["joints"]["mass"]["limits"]["speed"]
    data["rig"]["tacho_gain"] = 5.0
    path = tmp_path / "paper_tacho.toml"
    _write_toml(path, data)
    run = run_cli(path, tmp_path, "run.duration=6.0")
    assert run.code == ExitCode.SENSOR
    err = capsys.readouterr().err
    assert "tacho reads the A/D rail" in err and "tacho_gain, tacho_range" in err


@pytest.mark.parametrize(("overrides", "key", "limit"), [
    (("rig.tacho_gain=5.0",), "rig.tacho_gain", "joints.mass.limits.speed"),
    (("rig.tacho_range=1",), "rig.tacho_gain", "rig.tacho_range = 1"),
    (("rig.joints.mass.tacho_gain=4.0",), "rig.joints.mass.tacho_gain",
     "joints.mass.limits.speed"),
    (("rig.pot_gain=6.0",), "rig.pot_gain", "joints.mass.limits.position"),
    (("rig.pot_offset=8.0",), "rig.pot_gain", "joints.mass.limits.position"),
])
def test_a_sensor_that_cannot_read_the_joints_limits_is_said_at_load(overrides, key, limit):
    """The tacho's gain times the speed limit (the pot's gain times the position limit, plus
    its offset) at or beyond the A/D range: the config says it, naming the gain's key and the
    limit, with a gain that fits."""
    config = load_config(CONFIGS / MSD, ['run.clock="lockstep"', *overrides])
    assert len(config.warnings) == 1
    line = config.warnings[0]
    assert f"mass_spring_damper.toml: {key}:" in line
    assert limit in line and "rail" in line and "fits" in line
    assert load_config(CONFIGS / MSD, ['run.clock="lockstep"']).warnings == ()


def test_the_run_says_the_sensor_warning_on_stderr(tmp_path, capsys):
    run = run_cli(MSD, tmp_path, "rig.tacho_gain=5.0", "run.duration=0.5")
    assert run.code == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "rig.tacho_gain: 5 V per rad/s reads the speed limit 3" in err


def test_a_driver_that_reports_si_is_not_warned_of_the_rig():
    """The in-process plant's true state (sensors off) is read in SI units: the rig's tacho
    gain sizes nothing, so it is not refused."""
    config = load_config(CONFIGS / MSD, ['run.clock="lockstep"', "rig.tacho_gain=5.0",
                                         "driver.inprocess.sensors.enabled=false"])
    assert config.rig.tacho_gain == 5.0 and config.warnings == ()


# ---------------------------------------------------------------------------- no plant


@dataclass(frozen=True)
class FlywheelParams:
    """``[driver.flywheel]``: the device's own flywheel, J q'' = tau."""

    inertia: float = 0.5


class FlywheelDriver(Driver):
    """A device that brings its own physics (a flywheel per joint, stepped exactly by its own
    clock) and reports SI positions and velocities: no [plant], no [rig]."""

    kind = "flywheel"
    command_interfaces = ("torque",)
    reports_si = True
    needs_plant = False

    def __init__(self, params: FlywheelParams, config: Any) -> None:
        self.inertia, self.period = params.inertia, config.run.period
        self.n = len(config.joints)
        self.q, self.w, self.t = [0.0] * self.n, [0.0] * self.n, 0.0
        self.stopped = False

    def read(self) -> Sample:
        return Sample(self.t, list(self.q), list(self.w))

    def write(self, torques: Sequence[float]) -> None:
        h = self.period
        for j, tau in enumerate(torques):
            acceleration = tau / self.inertia
            self.q[j] += h * self.w[j] + 0.5 * h * h * acceleration
            self.w[j] += h * acceleration
        self.t += h

    def safe_stop(self) -> str:
        self.stopped = True
        return "the flywheel's torque is 0"


def _parse_flywheel(s: Section) -> FlywheelParams:
    params = FlywheelParams(s.number("inertia", 0.5, gt=0.0))
    s.finish()
    return params


FlywheelDriver.parse = staticmethod(_parse_flywheel)  # type: ignore[method-assign]
# named by its import path, as a config names a driver of one's own (its table: its kind's)
FLYWHEEL_KIND = "test_state_space:FlywheelDriver"

FLYWHEEL = {
    "run": {"duration": 3.0, "period": 0.005, "clock": "lockstep", "seed": 1},
    "driver": {"kind": FLYWHEEL_KIND, "flywheel": {"inertia": 0.5}},
    "joints": {name: {
        "reference": {"kind": "step", "time": 0.2, "initial": 0.0, "final": final},
        "actuator": {"command": "torque", "max": 10.0},
        "limits": {"position": 2.0, "speed": 5.0},
        "controller": {"kind": "pid", "pid": {"output": "torque", "kp": 20.0, "kd": 6.0}},
    } for name, final in (("left", 1.0), ("right", -0.5))},
}


def test_a_driver_with_no_plant_runs_with_the_configs_joints(tmp_path):
    """Two joints, no [plant] and no [rig]: the joints are the config's, the loop closes on
    the device's own SI readings and tracks the steps."""
    path = tmp_path / "flywheel.toml"
    _write_toml(path, FLYWHEEL)
    config = load_config(path)
    assert config.plant_kind is None and [j.name for j in config.joints] == ["left", "right"]
    run = run_cli(path, tmp_path, f'driver.kind="{FLYWHEEL_KIND}"', name="flywheel")
    assert run.code == 0, run.summary
    assert abs(run.log.column("left.position")[-1] - 1.0) < 0.02
    assert abs(run.log.column("right.position")[-1] + 0.5) < 0.02


@pytest.mark.parametrize("table", ["plant", "rig", "emulator"])
def test_a_driver_with_no_plant_refuses_the_tables_it_would_not_read(table):
    data = {**FLYWHEEL, table: {"kind": "identified"} if table == "plant" else {}}
    with pytest.raises(ConfigError) as caught:
        parse_config(data, "flywheel.toml")
    assert caught.value.key == table and "its own physics" in str(caught.value)


def test_a_driver_that_steps_a_plant_still_needs_one():
    data = read_toml(CONFIGS / MSD)
    del data["plant"]
    with pytest.raises(ConfigError) as caught:
        parse_config(data, "msd.toml")
    assert caught.value.key == "plant" and "missing" in str(caught.value)
