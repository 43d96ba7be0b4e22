"""A law across joints (rtloop/control/base.py's JointsController, declared once in
``[controller]``): computed torque for the two-link arm (rtloop/control/computed_torque.py).

Declared once for the rig, never beside a joint's own controller; its model of the arm is the
config's, and its inverse dynamics are the arm's (1)-(8) exactly; its numeric parameter form
round-trips and loads keeping the state, so a live ``set`` of a gain is bumpless at a tick
boundary; and in lockstep on configs/two_link.toml's arm, moves and disturbance it tracks the
reference model within 0.01 rad on both joints, where the per-joint RAC does not.
"""

from __future__ import annotations

import copy
import math

import pytest
from runs import CONFIGS, OFFLINE, run_cli

from drivers import make_driver
from emulator.plant import ArmPlant
from rtloop.config.schema import load_config, parse_config
from rtloop.control import CONTROLLERS, make_rig_controller
from rtloop.control.computed_torque import ArmModel, ComputedTorqueController
from rtloop.core import changes
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import Loop
from rtloop.errors import ConfigError, ExitCode
from rtloop.settings.declare import read_toml

CT = CONFIGS / "two_link_computed_torque.toml"
PERIOD = 0.005


def data(**top):
    d = read_toml(CT)
    d["run"]["clock"], d["driver"]["kind"], d["telemetry"]["enabled"] = \
        "lockstep", "inprocess", False
    d.update(top)
    return d


def refused(d) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_config(d, str(CT))
    return info.value


class Rows:
    def __init__(self):
        self.rows = []

    def record(self, row):
        self.rows.append(list(row))


# ---------------------------------------------------------------------------- declared once


def test_a_joint_controller_beside_the_law_across_joints_is_refused_naming_both():
    d = data()
    d["joints"]["elbow"]["controller"] = {"kind": "pid", "pid": {"kp": 10.0}}
    error = refused(d)
    assert error.key == "joints.elbow.controller" and "[controller]" in str(error)
    assert str(CT) in str(error)


def test_each_law_is_refused_where_it_does_not_belong():
    d = data()
    d["controller"] = {"kind": "rac"}
    error = refused(d)
    assert error.key == "controller.kind" and "joints.NAME.controller" in str(error)
    two_link = read_toml(CONFIGS / "two_link.toml")
    two_link["joints"]["elbow"]["controller"]["kind"] = "computed_torque"
    with pytest.raises(ConfigError) as info:
        parse_config(two_link, str(CONFIGS / "two_link.toml"))
    assert info.value.key == "joints.elbow.controller.kind"
    assert "[controller] kind" in str(info.value)
    del two_link["joints"]["elbow"]["controller"]
    with pytest.raises(ConfigError, match=r"joints\.elbow\.controller: missing \(required; or "):
        parse_config(two_link, str(CONFIGS / "two_link.toml"))


def test_its_model_fits_the_rig_and_its_output_the_actuators():
    d = data()
    d["controller"]["computed_torque"]["model"] = {"links": 1}
    d["controller"]["computed_torque"]["kp"] = [900.0]
    d["controller"]["computed_torque"]["kd"] = [60.0]
    d["controller"]["computed_torque"]["ki"] = [0.0]
    error = refused(d)
    assert error.key == "controller.computed_torque.model.links"
    d = data()
    d["controller"]["computed_torque"]["kp"] = [900.0]  # one per link
    assert refused(d).key == "controller.computed_torque.kp"
    d = data()
    d["controller"]["computed_torque"]["output"] = "torque"  # the actuators take volts
    error = refused(d)
    assert error.key == "joints.shoulder.actuator.command"
    assert "controller.computed_torque.output" in str(error)
    d = data()
    del d["controller"]["computed_torque"]["model"]  # the law's model is the config's
    assert refused(d).key == "controller.computed_torque.model"


# ---------------------------------------------------------------------------- the law


def built(output="voltage"):
    """The shipped config, its law outputting ``output`` to actuators that take it."""
    d = data()
    d["controller"]["computed_torque"]["output"] = output
    if output != "voltage":
        for name in ("shoulder", "elbow"):
            d["joints"][name].pop("vmax")
            d["joints"][name]["actuator"] = {"command": output, "max": 60.0}
    return parse_config(d, str(CT))


def test_its_inverse_dynamics_are_the_arms_and_its_volts_the_motors_model():
    config = built()
    law = make_rig_controller(config.controller_kind, config.controller, PERIOD, 2)
    plant = ArmPlant(config.plant, 5e-4)  # the law's model is written as the plant's params
    assert config.controller.model == config.plant
    model = ArmModel(config.controller.model)
    for q, qd, v in [((0.3, -0.8), (0.4, -0.2), (2.0, -1.0)), ((1.2, 0.5), (-0.3, 0.6),
                                                                (-4.0, 3.0))]:
        tau = model.torques(q, qd, v)
        currents = [t / kt for t, kt in zip(tau, plant.torque_constants())]
        assert plant.accelerations(q, qd, currents) == pytest.approx(v, rel=1e-12)
        volts = [vt * t + be * w for vt, t, be, w in
                 zip(model.volts_per_torque, tau, model.back_emf, qd)]
        assert plant.currents_static(volts, qd) == pytest.approx(currents, rel=1e-12)
    commands = law.update(0.0, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    assert len(commands) == 2 and all(math.isfinite(c) for c in commands)


def drive(law, n, start=0):
    out = []
    for k in range(start, start + n):
        refs = [0.5 * math.sin(0.01 * k), -0.3 * math.sin(0.013 * k)]
        q = [0.4 * math.sin(0.009 * k), -0.2 * math.sin(0.011 * k)]
        qd = [0.3 * math.cos(0.02 * k), 0.1 * math.cos(0.03 * k)]
        out.append((tuple(law.update(k * PERIOD, refs, q, qd)), tuple(law.desired),
                    law.joint_signals(0), law.joint_signals(1)))
        law.clamp_feedback([max(0.0, abs(c) - 12.0) for c in out[-1][0]])
    return out


@pytest.mark.parametrize("output", ["voltage", "torque"])
def test_its_parameter_form_round_trips_and_a_load_keeps_the_state(output):
    config = built(output)
    law = make_rig_controller(config.controller_kind, config.controller, PERIOD, 2)
    assert isinstance(law, ComputedTorqueController) and law.kind == "computed_torque"
    assert CONTROLLERS.load("computed_torque") is ComputedTorqueController
    assert law.command_interface == output
    assert law.params == config.controller  # the numeric form decodes to the params
    assert law.parameters() == tuple(ComputedTorqueController.encode(config.controller, PERIOD))
    drive(law, 200)
    twin = copy.deepcopy(law)
    twin.load_parameters(twin.parameters())
    assert drive(law, 100, 200) == drive(twin, 100, 200)  # the same numbers: to the bit
    state = (copy.deepcopy(law.integral), [(m.position, m.velocity, m.started)
                                           for m in law.models])
    fields = law.parameter_layout.unpack(law.parameters())
    fields["kp"] = [1200.0, 1100.0]
    new = [v for name, _ in law.parameter_layout.fields for v in fields[name]]
    law.load_parameters(new)
    assert law.kp == [1200.0, 1100.0] and law.params.kp == (1200.0, 1100.0)
    assert (law.integral, [(m.position, m.velocity, m.started) for m in law.models]) == state
    law.reset()
    assert drive(law, 50) != drive(twin, 50, 300)


@pytest.mark.parametrize("damage", ["short", "nan", "kp", "output", "links"])
def test_numbers_that_do_not_fit_are_refused_and_change_nothing(damage):
    config = built()
    law = make_rig_controller(config.controller_kind, config.controller, PERIOD, 2)
    drive(law, 50)
    fields = law.parameter_layout.unpack(law.parameters())
    if damage == "kp":
        fields["kp"] = [-1.0, 900.0]  # below its declared bound
    elif damage == "output":
        fields["output"] = [2.0]  # torque: the interface cannot change while running
    elif damage == "links":
        fields["model.links"] = [1.0]
    values = [v for name, _ in law.parameter_layout.fields for v in fields[name]]
    values = {"short": values[:-1], "nan": [math.nan] + values[1:]}.get(damage, values)
    twin = copy.deepcopy(law)
    with pytest.raises(ValueError):
        law.load_parameters(values)
    assert law.parameters() == twin.parameters()
    assert drive(law, 20, 50) == drive(twin, 20, 50)


# ---------------------------------------------------------------------------- in a run


def test_a_live_set_of_a_gain_is_bumpless_at_the_tick_boundary():
    config = load_config(CT, [*OFFLINE, "run.duration=3"])
    runs = []
    for change in (False, True):
        rows = Rows()
        loop = Loop(config, make_driver(config), LockstepClock(PERIOD), sinks=[rows])
        loop.driver.open()
        loop.envelope.arm()
        for k in range(300):
            if change and k == 150:
                records, _ = changes.prepare(config, "controller.computed_torque.kp",
                                             "[1500.0, 1400.0]")
                before = copy.deepcopy(loop.rig_controller)
                loop.changes.extend(records)
            loop.tick(k)
        runs.append((loop, rows.rows))
    (plain, plain_rows), (changed, changed_rows) = runs
    assert changed_rows[:150] == plain_rows[:150]  # nothing moved before the boundary
    assert changed_rows[150] != plain_rows[150]  # the new gain from that tick on
    assert changed.rig_controller.kp == [1500.0, 1400.0]
    # Bumpless: tick 150 is what the law with its state kept and the new gains computes
    # from that tick's inputs, to the bit; a law started afresh with them would differ.
    columns = changed.columns
    row = changed_rows[150]
    refs, q, qd = ([row[columns.index(f"{j}.{c}")] for j in ("shoulder", "elbow")]
                   for c in ("reference", "position", "velocity"))
    before.load_parameters(changed.rig_controller.parameters())
    commands = before.update(150 * PERIOD, refs, q, qd)
    logged = [row[columns.index(f"{j}.voltage_command")] for j in ("shoulder", "elbow")]
    assert commands == logged
    fresh = make_rig_controller("computed_torque", changed.rig_controller.params, PERIOD, 2)
    assert fresh.update(150 * PERIOD, refs, q, qd) != logged


def test_a_rig_controller_key_is_refused_when_it_cannot_change():
    config = load_config(CT, OFFLINE)
    for key, value, words in [
        ("controller.kind", '"rac"', "kind cannot change"),
        ("controller.rac.p", "2", "only its keys"),
        ("controller.computed_torque.output", '"torque"', "command interface cannot change"),
        ("controller.computed_torque.kp", "[900.0, 900.0]", "no effect"),
        ("joints.elbow.controller.pid.kp", "3", "the law across every joint"),
    ]:
        with pytest.raises(changes.ChangeRefused, match=words):
            changes.prepare(config, key, value)
    step = load_config(CONFIGS / "step.toml", OFFLINE)
    with pytest.raises(changes.ChangeRefused, match="no law across joints"):
        changes.prepare(step, "controller.computed_torque.kp", "[1.0]")


TRACKING = 0.01  # rad: max |q - yd| over the whole run, on both joints


def test_computed_torque_tracks_the_two_link_moves_within_0_01_rad_where_the_rac_does_not(
        tmp_path):
    """configs/two_link.toml's arm, cycloids and 1 V step, in lockstep with the rig's sensors:
    against the same reference model (15), the per-joint RAC's error is 0.02 rad (the coupling
    and gravity are its lumped perturbation), computed torque's under 0.01 rad."""
    ct = run_cli("two_link_computed_torque.toml", tmp_path, name="ct")
    rac = run_cli("two_link.toml", tmp_path, name="rac")
    assert ct.code == rac.code == ExitCode.OK
    for joint in ("shoulder", "elbow"):
        assert ct.joint(joint)["max_abs_error_desired"] < TRACKING
        assert rac.joint(joint)["max_abs_error_desired"] > 1.5 * TRACKING
        assert ct.joint(joint)["iae_desired"] < 0.5 * rac.joint(joint)["iae_desired"]
        assert ct.joint(joint)["saturation_fraction"] == 0.0
    assert ct.log.header["settings"]["controller_kind"] == "computed_torque"
    assert "shoulder.torque" in ct.log.columns and "shoulder.voltage_applied" in ct.log.columns


def test_computed_torque_in_torque_on_a_current_loop_with_ideal_sensors_tracks_tightly():
    config = built("torque")
    config = parse_config({**config.raw, "driver": {"kind": "inprocess",
                                                    "inprocess": {"sensors": {"enabled": False}}},
                           "run": {**config.raw["run"], "duration": 12.0}}, str(CT))
    result = Loop(config, make_driver(config), LockstepClock(PERIOD)).run()
    assert result.exit_code == ExitCode.OK, result.message
    for joint in ("shoulder", "elbow"):
        figures = result.summary["joints"][joint]
        assert figures["max_abs_error_desired"] < 2e-3 and "min_torque" in figures
