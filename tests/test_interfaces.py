"""Command interfaces beyond volts (rtloop/settings/interfaces.py): what each joint's actuator
takes, what its controller outputs and what its driver's joint accepts agree or the config is
refused naming both keys (exit 2); the envelope bounds every command in its own unit and trips
on speed and position whatever the interface; a NaN command is exit 6 with the interface's safe
value written; the emulated drives (emulator/drive.py) close torque and velocity loops that
settle a 1 rad step; the log and its header name the unit.
"""

from __future__ import annotations

import math

import pytest
from runs import CONFIGS, OFFLINE, OFFLINE_ARGS, run_cli

from drivers import make_driver
from drivers.base import Driver, Sample
from emulator.drive import Drive
from emulator.plant import ArmParams, ArmPlant, IdentifiedParams, IdentifiedPlant, parse_arm
from rtloop.config.schema import load_config, parse_config
from rtloop.control.pid import PidController
from rtloop.core.clock import LockstepClock
from rtloop.core.envelope import Envelope
from rtloop.core.loop import Loop
from rtloop.errors import ConfigError, ExitCode
from rtloop.settings.declare import Section, read_toml
from rtloop.tools.cli import main

TORQUE, VELOCITY, STEP = (CONFIGS / "step_torque.toml", CONFIGS / "step_velocity.toml",
                          CONFIGS / "step.toml")


def config_data(path=TORQUE, **joint):
    """A shipped config's table, joint1's keys replaced by ``joint`` (None: removed)."""
    data = read_toml(path)
    data["run"]["clock"], data["telemetry"]["enabled"] = "lockstep", False
    data["driver"]["kind"] = "inprocess"
    j = data["joints"]["joint1"]
    for key, value in joint.items():
        if value is None:
            j.pop(key, None)
        else:
            j[key] = value
    return data


def refused(data, path=TORQUE) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_config(data, str(path))
    return info.value


# ---------------------------------------------------------------------------- refused at load


def test_a_controller_whose_output_the_actuator_does_not_take_is_refused_naming_both_keys():
    data = config_data()
    data["joints"]["joint1"]["controller"]["pid"]["output"] = "velocity"
    error = refused(data)
    assert error.key == "joints.joint1.actuator.command"
    assert "joints.joint1.controller.pid.output" in str(error) and str(TORQUE) in str(error)
    # a law with no output key of its own (the inner loop (13) outputs volts): named by its kind
    data = config_data(controller={"kind": "without_rac", "K": [64.0, 16.0]})
    error = refused(data)
    assert error.key == "joints.joint1.actuator.command"
    assert "joints.joint1.controller.kind" in str(error) and "outputs voltage" in str(error)


def test_a_torque_controller_on_the_default_voltage_actuator_is_refused_through_the_cli(
        capsys, tmp_path):
    code = main(["run", str(STEP), *OFFLINE_ARGS, "--log", str(tmp_path / "run.rtlog"),
                 "--set", 'plant.kind="arm"',
                 "--set", 'joints.joint1.controller.kind="pid"',
                 "--set", 'joints.joint1.controller.pid.output="torque"'])
    err = capsys.readouterr().err
    assert code == ExitCode.CONFIG
    assert "joints.joint1.actuator.command" in err and "joints.joint1.controller.pid.output" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("driver", ["daq", "comedi", "can"])
def test_an_actuator_the_driver_does_not_take_is_refused_naming_both_keys(driver):
    data = config_data()
    data["driver"]["kind"] = driver
    if driver == "can":  # its own tables, from the shipped CAN config
        data["driver"]["can"] = read_toml(CONFIGS / "can_step.toml")["driver"]["can"]
    data["run"]["clock"] = "realtime"  # comedi is real hardware: lockstep is refused first
    error = refused(data)
    assert error.key == "joints.joint1.actuator.command"
    assert "driver.kind" in str(error) and f"the {driver} driver's joint joint1 takes voltage" \
        in str(error)


def test_an_interface_the_stepped_plant_cannot_be_driven_by_is_refused_naming_both_keys():
    data = config_data()
    data["plant"]["kind"] = "identified"  # T(s): volts in
    error = refused(data)
    assert error.key == "joints.joint1.actuator.command" and "plant.kind" in str(error)


def test_the_bounds_of_each_interface_are_its_own_keys():
    # a voltage's bound is vmax, any other command's is max; never both
    error = refused(config_data(vmax=12.0))
    assert error.key == "joints.joint1.vmax" and "joints.joint1.actuator.max" in str(error)
    error = refused(config_data(actuator={"command": "torque"}))
    assert error.key == "joints.joint1.actuator.max" and "N m" in str(error)
    error = refused(config_data(STEP, actuator={"command": "voltage", "max": 3.0}), STEP)
    assert error.key == "joints.joint1.actuator.max" and "joints.joint1.vmax" in str(error)
    error = refused(config_data(actuator={"command": "torque", "max": 1e6}))
    assert error.key == "joints.joint1.actuator.max" and "<= 100000" in str(error)
    error = refused(config_data(actuator={"command": "thrust", "max": 1.0}))
    assert error.key == "joints.joint1.actuator.command" and "must be one of" in str(error)


def test_every_shipped_voltage_config_keeps_its_columns_and_reads_as_voltage():
    for name in ("step.toml", "cycloid.toml", "two_link.toml", "step_without_rac.toml"):
        config = load_config(CONFIGS / name, OFFLINE)
        assert all(j.actuator.command == "voltage" and j.command_bound == j.vmax
                   for j in config.joints)


# ---------------------------------------------------------------------------- the envelope


class Servo(Driver):
    """A scripted joint of any command interface: it reports what the test scripts and keeps
    every command it is told (and the one its safe stop leaves)."""

    kind = "servo"
    command_interfaces = ("voltage", "current", "torque", "velocity", "position")

    def __init__(self, samples):
        self.samples = list(samples)
        self.written: list[list[float]] = []
        self.k = 0
        self.stopped_with: list[float] | None = None

    def read(self) -> Sample:
        q, qd = self.samples[min(self.k, len(self.samples) - 1)]
        return Sample(self.k * 0.005, [q], [qd])

    def write(self, commands):
        self.written.append(list(commands))
        self.k += 1


class Constant(PidController):
    """A PID whose output the test sets: what a broken or wild law would return."""

    value = 0.0

    def step(self, reference, position, velocity):
        super().step(reference, position, velocity)
        return self.value


INTERFACE_CASES = {  # interface -> (actuator table, the pid's output or None: forward)
    "voltage": ({"command": "voltage"}, "voltage"),
    "current": ({"command": "current", "max": 2.0}, "current"),
    "torque": ({"command": "torque", "max": 3.0}, "torque"),
    "velocity": ({"command": "velocity", "max": 0.5}, "velocity"),
    "position": ({"command": "position", "max": 1.5}, None),
}


def interface_config(interface, **joint):
    actuator, output = INTERFACE_CASES[interface]
    controller = {"kind": "pid", "pid": {"kp": 10.0, "output": output}} if output else \
        {"kind": "forward"}
    extra = {"vmax": 4.0} if interface == "voltage" else {"vmax": None}
    data = config_data(actuator=actuator, controller=controller, **extra, **joint)
    data["run"]["duration"] = 0.05
    return parse_config(data, str(TORQUE))


@pytest.mark.parametrize("interface", sorted(INTERFACE_CASES))
def test_the_envelope_clamps_each_command_in_its_own_unit(interface):
    config = interface_config(interface)
    bound = config.joints[0].command_bound
    for wild, expected in ((1e9, bound), (-1e9, -bound), (0.25 * bound, 0.25 * bound)):
        envelope = Envelope(config.joints, config.run.period)
        envelope.arm()
        assert envelope.command(0, wild, math.inf, 0.7) == expected
        assert envelope.command(0, wild, 0.5 * bound, 0.7) == max(-0.5 * bound,
                                                                  min(0.5 * bound, expected))
        assert envelope.command(0, math.nan, math.inf, 0.7) == (0.7 if interface == "position"
                                                               else 0.0)
        envelope.latch.trip("a fault")
        assert envelope.command(0, wild, math.inf, 0.7) == (0.7 if interface == "position"
                                                           else 0.0)


@pytest.mark.parametrize("interface", sorted(INTERFACE_CASES))
def test_a_run_clamps_each_command_and_logs_it_in_its_unit(interface):
    config = interface_config(interface)
    servo = Servo([(0.0, 0.0)])
    loop = Loop(config, servo, LockstepClock(config.run.period))
    if interface != "position":
        loop.controllers[0] = Constant(loop.controllers[0].params, config.run.period)
        loop.controllers[0].value = 1e6
    else:
        loop.references[0] = type("Wild", (), {"value": lambda self, t: 1e6})()
    result = loop.run()
    assert result.exit_code == ExitCode.OK, result.message
    bound = config.joints[0].command_bound
    assert servo.written and all(w == [bound] for w in servo.written)
    assert f"joint1.{interface}_command" in loop.columns
    assert f"joint1.{interface}_applied" in loop.columns
    assert f"min_{interface}" in result.summary["joints"]["joint1"]


@pytest.mark.parametrize("interface", sorted(INTERFACE_CASES))
@pytest.mark.parametrize("sample, code", [((0.0, 2.0), ExitCode.LIMIT),
                                          ((2.5, 0.0), ExitCode.LIMIT)])
def test_the_speed_and_position_limits_trip_whatever_the_interface(interface, sample, code):
    config = interface_config(interface, limits={"position": 2.0, "speed": 1.5,
                                                 "plausibility": 0.0})
    servo = Servo([(0.0, 0.0), (0.0, 0.0), sample])
    result = Loop(config, servo, LockstepClock(config.run.period)).run()
    assert result.exit_code == code and "beyond its limit" in result.message
    assert len(servo.written) == 2  # the tick that read it wrote nothing


@pytest.mark.parametrize("interface", sorted(INTERFACE_CASES))
def test_a_nan_command_is_exit_6_and_the_interface_safe_value_is_what_stays(interface):
    config = interface_config(interface)
    servo = Servo([(0.75, 0.0)])
    loop = Loop(config, servo, LockstepClock(config.run.period))
    if interface != "position":
        loop.controllers[0] = Constant(loop.controllers[0].params, config.run.period)
        loop.controllers[0].value = math.nan
    else:
        loop.references[0] = type("Nan", (), {"value": lambda self, t: math.nan})()
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER and "not finite" in result.message
    assert servo.written == []  # nothing but the safe stop
    safe = 0.75 if interface == "position" else 0.0
    assert loop.last_written == [safe]


@pytest.mark.parametrize("interface", ["torque", "velocity", "position"])
def test_the_in_process_driver_leaves_the_interface_safe_value_after_a_nan(interface):
    data = config_data(**({} if interface == "torque" else
                          {"actuator": INTERFACE_CASES[interface][0],
                           "controller": ({"kind": "pid", "pid": {"kp": 6.0,
                                                                 "output": "velocity"}}
                                          if interface == "velocity" else {"kind": "forward"})}))
    level = 0.05 if interface == "position" else 0.3  # the drive's P: 25 / s x 0.05 rad
    data["joints"]["joint1"]["reference"] = {"kind": "hold", "value": level}
    data["run"]["duration"] = 0.6
    config = parse_config(data, str(TORQUE))
    driver = make_driver(config)
    loop = Loop(config, driver, LockstepClock(config.run.period))

    class NanAfter:
        def value(self, t):
            return math.nan if t >= 0.5 else level

    loop.references[0] = NanAfter()
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER
    held = driver.plant.positions[0] if interface == "position" else 0.0
    assert driver.last_written == [held] and loop.last_written[0] == pytest.approx(held, abs=0.02)
    if interface == "position":
        assert abs(held) > 0.01  # it moved towards 0.3 rad: holding it is not writing 0


# ---------------------------------------------------------------------------- closed loops


@pytest.mark.parametrize("config", ["step_torque.toml", "step_velocity.toml"])
def test_a_torque_and_a_velocity_commanded_joint_settle_a_1_rad_step_within_0_02_rad(
        config, tmp_path):
    run = run_cli(config, tmp_path)
    assert run.code == 0, run.summary.get("message")
    interface = "torque" if "torque" in config else "velocity"
    t, error = run.log.column("t"), run.log.column("joint1.error")
    after = error[t >= 4.5]  # the step at 0.5 s; 4 s later
    assert after.size and abs(after).max() < 0.02
    assert abs(error[(t >= 0.5) & (t < 1.0)]).max() > 0.5  # it was a step
    units = run.log.header["units"]
    unit = {"torque": "N m", "velocity": "rad/s"}[interface]
    assert units[f"joint1.{interface}_applied"] == unit == units[f"joint1.{interface}_command"]
    assert units["joint1.disturbance"] == unit and "joint1.voltage_applied" not in units
    assert run.log.header["settings"]["joints"]["joint1"]["actuator"]["command"] == interface


def test_a_voltage_log_keeps_its_columns_and_its_header_names_volts(tmp_path):
    run = run_cli("step.toml", tmp_path, "run.duration=0.1")
    assert run.code == 0
    units = run.log.header["units"]
    assert units["joint1.voltage_applied"] == units["joint1.voltage_command"] == "V"
    assert units["joint1.position"] == "rad" and units["joint1.velocity"] == "rad/s"


def test_a_position_commanded_joint_follows_a_slow_reference_through_the_drive_loops():
    data = config_data(actuator={"command": "position", "max": 1.5},
                       controller={"kind": "forward"},
                       reference={"kind": "cycloid", "distance": 1.0, "duration": 3.0,
                                  "start": 0.5})
    data["run"]["duration"] = 5.0
    config = parse_config(data, str(TORQUE))
    result = Loop(config, make_driver(config), LockstepClock(config.run.period)).run()
    assert result.exit_code == ExitCode.OK, result.message
    assert result.summary["joints"]["joint1"]["final_abs_error"] < 0.02


# ---------------------------------------------------------------------------- the plant side


def two_link() -> ArmParams:
    return parse_arm(Section({"links": 2}, "t.toml", "plant.arm"))


def test_a_torque_command_is_the_motor_torque_of_an_ideal_current_loop():
    # On the 2-link arm at rest, a held joint torque gives D(q) q'' = tau - G(q) at once, the
    # back EMF none of it (the loop overcomes it), and the current is r tau / Km.
    params = two_link()
    h = 1e-4
    plant, reference = ArmPlant(params, h), ArmPlant(params, h)
    torque = [5.0, -2.0]
    plant.advance_torques(torque, [True, True], h, 1)
    km_r = [km * g for km, g in zip(params.torque_constant, params.gear_reduction)]
    assert plant.currents == pytest.approx([t / k for t, k in zip(torque, km_r)])
    q, w = reference.positions, reference.velocities
    acc = reference.accelerations(q, w, [t / k for t, k in zip(torque, km_r)])
    assert plant.velocities == pytest.approx([a * h for a in acc], rel=1e-3)
    # a volts joint beside a torque joint: the mixed step equals the full model's RK4
    mixed, full = ArmPlant(params, h), ArmPlant(params, h)
    mixed.advance_torques([3.0, -2.0], [False, True], h, 20)
    for _ in range(20):
        full._rk4([3.0, -2.0], [False, True], h)
    assert mixed.positions == pytest.approx(full.positions, rel=1e-9, abs=1e-15)
    assert mixed.velocities == pytest.approx(full.velocities, rel=1e-9, abs=1e-15)


def test_the_drive_velocity_loop_reaches_a_held_speed_with_its_bandwidth():
    params = ArmParams()  # the paper's joint: its gravity is a load the PI rejects
    h, substeps = 5e-4, 10
    plant = ArmPlant(params, h)
    drive = Drive(plant, ["velocity"], h, substeps, velocity_loop_hz=20.0)
    speeds = []
    for _ in range(100):  # 0.5 s
        drive.advance([0.5])
        speeds.append(plant.velocities[0])
    # a double pole at 2 pi 20 rad/s: within 2 % after about 6 / w = 48 ms, then held
    assert abs(speeds[10] - 0.5) < 0.01 and all(abs(s - 0.5) < 1e-3 for s in speeds[40:])
    slow = ArmPlant(params, h)
    slow_drive = Drive(slow, ["velocity"], h, substeps, velocity_loop_hz=2.0)
    for _ in range(5):  # 25 ms: w t = 0.31 (y = 1 - (1 - w t) e^-wt = 0.49); at 20 Hz, 3.1
        slow_drive.advance([0.5])
    assert slow.velocities[0] < 0.3 and speeds[4] > 0.45


def test_a_drive_of_volts_only_is_the_plant_unchanged_and_refuses_what_it_cannot_emulate():
    params = ArmParams()
    a, b = ArmPlant(params, 5e-4), ArmPlant(params, 5e-4)
    drive = Drive(a, ["voltage"], 5e-4, 10)
    for v in (3.0, -2.0, 12.0):
        assert drive.advance([v]) == b.advance([v], 5e-4, 10)
    assert a.positions == b.positions and a.currents == b.currents
    with pytest.raises(ValueError, match="not torque"):
        Drive(IdentifiedPlant(IdentifiedParams(), 5e-4), ["torque"], 5e-4, 10)


def test_the_velocity_loop_bandwidth_is_declared_with_bounds():
    data = config_data(TORQUE)
    data["plant"]["velocity_loop_hz"] = 200.0  # 0.05 / 0.5 ms = 100 Hz at most
    assert refused(data).key == "plant.velocity_loop_hz"
    data["plant"]["velocity_loop_hz"], data["plant"]["position_loop_hz"] = 8.0, 4.0
    assert refused(data).key == "plant.position_loop_hz"



def test_telemetry_names_a_joints_command_signals_after_its_interface():
    from rtloop.runner.telemetry import Publisher

    config = interface_config("torque")
    loop = Loop(config, Servo([(0.1, 0.0)]), LockstepClock(config.run.period))
    loop.run()
    message = Publisher(loop.columns).message(loop.last_row, 9)
    assert {"torque_command", "torque_applied", "disturbance"} <= set(message["joint1"])
    assert not any(k.startswith("voltage") for k in message["joint1"])


def test_bring_up_refuses_an_actuator_that_does_not_take_volts():
    from rtloop.tools.bringup import Plan, check_config

    with pytest.raises(ConfigError, match="bring-up steps a voltage amplifier") as info:
        check_config(interface_config("torque"), Plan())
    assert info.value.key == "joints.joint1.actuator.command"
