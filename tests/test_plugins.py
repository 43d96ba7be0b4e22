"""Kinds of one's own as plugins: a controller, a driver, a plant and a signal of a package
outside rtloop (tests/plugin_package), installed into a directory of its own with its entry
points (or not: then named by import path), resolved the same way in every process of a run:
the loop, its companion (telemetry and the control channel on), a hand-started emulator; their
tables in ``rtloop settings``; their errors config errors naming file and key; their faults a
safe stop with the documented exit, never a traceback."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from plugins import NAME, PATHS, environment, install, on_sys_path

from rtloop.errors import ConfigError, ExitCode
from rtloop.runner.runlog import read_log
from rtloop.settings.declare import key_reference
from runs import CONFIGS, ROOT

STEP = CONFIGS / "step.toml"
FAST = ["--clock", "lockstep", "--set", "run.duration=1.0", "--set", "telemetry.enabled=false"]
# The demo kinds, each with its table; a kind's name is that of its entry point.
NAMES = {"controller": "state_feedback", "driver": "loopback_servo", "plant": "msd",
         "signal": "square"}
K1, K2 = 5.0, 1.0
SQUARE = {"amplitude": 0.3, "period": 0.4}
MSD = {"mass": 0.5, "stiffness": 20.0, "damping": 1.0, "force_per_volt": 2.0}
SERVO = {"gain": 5.0, "damping": 2.0}


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    """The demo package installed twice: with its entry points, and without (import paths)."""
    directory = tmp_path_factory.mktemp("plugins")
    return {"entry point": install(directory), "import path": install(directory, False)}


def kinds(how: str) -> dict[str, str]:
    return NAMES if how == "entry point" else PATHS


def toml(table: dict) -> str:
    return "{" + ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items()) + "}"


def plugin_overrides(how: str, driver: str = "inprocess") -> list[str]:
    """step.toml with the demo controller, reference and plant (and driver, if asked)."""
    k = kinds(how)
    sets = [f'joints.joint1.controller.kind="{k["controller"]}"',
            f"joints.joint1.controller.state_feedback={toml({'k1': K1, 'k2': K2})}",
            f'joints.joint1.reference={toml({"kind": k["signal"], **SQUARE})}',
            'joints.joint1.disturbance={kind = "hold", value = 0.0}',
            "joints.joint1.limits.speed=20.0",
            f'plant.kind="{k["plant"]}"', f"plant.msd={toml(MSD)}"]
    if driver == "servo":
        sets += [f'driver.kind="{k["driver"]}"', f"driver.loopback_servo={toml(SERVO)}"]
    else:
        sets += [f'driver.kind="{driver}"', "driver.inprocess.sensors.enabled=false",
                 "driver.inprocess.output.enabled=false"]
    return sets


def rtloop(site: Path, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtloop", *args], cwd=ROOT, text=True,
                          capture_output=True, env=environment(site), timeout=timeout)


def run(site: Path, tmp_path: Path, *args: str, name: str = "run") -> tuple[int, str, object]:
    log = tmp_path / f"{name}.rtlog"
    done = rtloop(site, "run", str(STEP), *args, "--log", str(log))
    assert "Traceback" not in done.stderr, done.stderr
    return done.returncode, done.stderr, read_log(log) if log.exists() else None


def columns(log, *names: str) -> list[np.ndarray]:
    return [log.column(f"joint1.{n}") for n in names]


def square(t: float) -> float:
    return SQUARE["amplitude"] if (t / SQUARE["period"]) % 1.0 < 0.5 else -SQUARE["amplitude"]


def check_the_plugins_ran(log, driver: str = "inprocess") -> None:
    """The log is what the demo kinds compute, to the bit: the square reference, the state
    feedback's voltage and signal, and the plant's (or the servo's) own physics."""
    t = log.column("t")
    reference, q, qd, command, applied, proportional = columns(
        log, "reference", "position", "velocity", "voltage_command", "voltage_applied",
        "proportional")
    assert [square(x) for x in t] == reference.tolist()
    error = reference - q
    assert (K1 * error - K2 * qd).tolist() == command.tolist()
    assert (K1 * error).tolist() == proportional.tolist()
    assert np.ptp(q) > 0.01 and not log.truncated
    for k in range(len(t) - 1):  # each tick's state from the last one and the voltage held
        position, velocity, v = q[k], qd[k], applied[k]
        if driver == "servo":
            h = 0.005
            velocity += h * (SERVO["gain"] * v - SERVO["damping"] * velocity)
            position += h * velocity
        else:
            h = 0.005 / 10
            for _ in range(10):
                velocity += h * (MSD["force_per_volt"] * v - MSD["damping"] * velocity
                                 - MSD["stiffness"] * position) / MSD["mass"]
                position += h * velocity
        assert (position, velocity) == (q[k + 1], qd[k + 1]), k


# ---------------------------------------------------------------------------- in the loop


@pytest.mark.parametrize("how", ["entry point", "import path"])
@pytest.mark.parametrize("driver", ["inprocess", "servo"])
def test_the_kinds_of_a_package_run_in_the_loop(sites, tmp_path, how, driver):
    code, err, log = run(sites[how], tmp_path, *FAST,
                         *(f"--set={o}" for o in plugin_overrides(how, driver)))
    assert code == 0, err
    check_the_plugins_ran(log, driver)
    settings = log.header["settings"]
    assert settings["joints"]["joint1"]["controller_kind"] == kinds(how)["controller"]
    assert settings["plant_kind"] == kinds(how)["plant"]


def test_entry_point_and_import_path_give_the_same_log(sites, tmp_path):
    logs = [run(sites[how], tmp_path, *FAST, *(f"--set={o}" for o in plugin_overrides(how)),
                name=how.replace(" ", "_"))[2] for how in ("entry point", "import path")]
    assert logs[0].data.tobytes() == logs[1].data.tobytes()


# ---------------------------------------------------------------------------- the companion


@pytest.mark.parametrize("how", ["entry point", "import path"])
def test_the_companion_resolves_them_and_a_live_set_changes_a_plugins_numbers(sites, tmp_path,
                                                                              how):
    """Telemetry and the control channel on: the companion parses the config (a copy of what
    the run was made of) with the same registries; a `set` of the plugin controller's gain
    and of the plugin signal's amplitude reaches the loop as numbers, at a tick boundary."""
    site = sites[how]
    control, log = f"ipc://{tmp_path}/control", tmp_path / "live.rtlog"
    overrides = [*(f"--set={o}" for o in plugin_overrides(how)), "--set", "run.duration=3.0"]
    process = subprocess.Popen(
        [sys.executable, "-m", "rtloop", "run", str(STEP), "--clock", "realtime",
         *overrides, "--telemetry", f"ipc://{tmp_path}/telemetry", "--control", control,
         "--log", str(log)], cwd=ROOT, env=environment(site), text=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    from rtloop.runner.control_channel import request

    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and process.poll() is None:
            try:
                if request(control, {"op": "status"}, 500)["value"]["tick"] > 20:
                    break
            except (TimeoutError, OSError):
                pass
            time.sleep(0.1)
        for key, value in (("joints.joint1.controller.state_feedback.k1", "30.0"),
                           ("joints.joint1.reference.amplitude", "0.1")):
            reply = request(control, {"op": "set", "key": key, "value": value}, 5000)
            assert reply["ok"], reply
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, err
    assert "Traceback" not in err
    data = read_log(log)
    sets = [e for e in data.events if e.get("event") == "set"]
    assert [e["target"] for e in sets] == ["controller", "reference"]
    t, reference, q, qd, command = (data.column(c) for c in (
        "t", "joint1.reference", "joint1.position", "joint1.velocity",
        "joint1.voltage_command"))
    after = t >= sets[-1]["t"]
    assert after.any() and not after.all()
    assert np.abs(reference[after]).max() == 0.1  # the plugin signal's new numbers
    assert (30.0 * (reference - q) - K2 * qd)[after].tolist() == command[after].tolist()


# ---------------------------------------------------------------------------- the emulator


@pytest.mark.parametrize("how", ["entry point", "import path"])
def test_a_hand_started_emulator_runs_the_plugin_plant(sites, tmp_path, how):
    """`rtloop emulator` started by hand resolves the plant as the run does: the run through
    it gives the in-process run's log to the bit (the rig's sensors and output stage)."""
    site = sites[how]
    sets = [o for o in plugin_overrides(how) if not o.startswith("driver.")]
    sets += ["driver.inprocess.output.enabled=true", "run.duration=1.0", 'run.clock="lockstep"',
             "telemetry.enabled=false"]
    endpoint = f"ipc://{tmp_path}/card.ipc"
    emulator = subprocess.Popen(
        [sys.executable, "-m", "rtloop", "emulator", str(STEP), "--endpoint", endpoint,
         *(f"--set={o}" for o in sets)], cwd=ROOT, env=environment(site), text=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        ready = json.loads(emulator.stdout.readline() or "{}")
        assert ready.get("ready"), emulator.stderr.read() if emulator.poll() is not None else ""
        code, err, remote = run(site, tmp_path, *(f"--set={o}" for o in sets),
                                '--set=driver.kind="daq"', "--set=driver.daq.timeout=1.0",
                                f'--set=driver.daq.endpoint="{endpoint}"', name="remote")
        assert code == 0, err
    finally:
        emulator.terminate()
        emulator.communicate(timeout=30)
    code, err, local = run(site, tmp_path, *(f"--set={o}" for o in sets),
                           '--set=driver.kind="inprocess"', name="local")
    assert code == 0, err
    np.testing.assert_array_equal(remote.data, local.data)
    assert np.ptp(remote.column("joint1.position")) > 0.01


# ---------------------------------------------------------------------------- rtloop settings


def test_rtloop_settings_prints_the_plugins_tables(sites):
    site = sites["entry point"]
    done = rtloop(site, "settings")
    assert done.returncode == 0, done.stderr
    with on_sys_path(site):
        from rtloop_demo_plugins import controllers, drivers, plants, signals

        blocks = [key_reference("joints.NAME.controller.state_feedback",
                                controllers.StateFeedbackKeys),
                  key_reference("driver.loopback_servo", drivers.LoopbackServoKeys),
                  key_reference("plant.msd", plants.MassSpringDamperKeys),
                  key_reference("signal.square", signals.Square)]
    for block in blocks:
        assert block in done.stdout
    # an installed plugin that cannot be loaded is said, not a traceback
    assert "the controller plugin 'ghost' cannot be loaded" in done.stdout
    one = rtloop(site, "settings", "plant.msd")
    assert one.returncode == 0 and one.stdout == blocks[2] + "\n"
    # without entry points, a kind's tables by its import path
    by_path = rtloop(sites["import path"], "settings", PATHS["signal"])
    assert by_path.returncode == 0 and by_path.stdout == blocks[3] + "\n", by_path.stderr


# ---------------------------------------------------------------------------- config errors


@pytest.mark.parametrize("how", ["entry point", "import path"])
@pytest.mark.parametrize("override, key, problem", [
    ("joints.joint1.controller.state_feedback.k11=1",
     "joints.joint1.controller.state_feedback.k11", "unknown key (did you mean 'k1'?)"),
    ("joints.joint1.controller.state_feedback.k1=-1",
     "joints.joint1.controller.state_feedback.k1", "must be >= 0"),
    ("plant.msd.mass=0", "plant.msd.mass", "must be > 0"),
    ("plant.msd.spring=1", "plant.msd.spring", "unknown key"),
    ('joints.joint1.reference.amplitude="high"', "joints.joint1.reference.amplitude",
     "must be a number"),
    ("joints.joint1.reference.period=0", "joints.joint1.reference.period", "must be > 0"),
    ("driver.loopback_servo.gain=0", "driver.loopback_servo.gain", "must be > 0"),
])
def test_a_bad_key_in_a_plugins_table_is_refused_with_file_and_key(sites, tmp_path, how,
                                                                    override, key, problem):
    code, err, log = run(sites[how], tmp_path, *FAST,
                         *(f"--set={o}" for o in plugin_overrides(how, "servo")),
                         f"--set={override}")
    assert code == ExitCode.CONFIG and log is None
    assert err.strip().splitlines() == [f"rtloop: config error: {STEP}: {key}: {problem}"] \
        or (len(err.strip().splitlines()) == 1 and f"{STEP}: {key}: {problem}" in err), err


@pytest.mark.parametrize("kind, key, problem", [
    (f"{NAME}.nothing:Lqr", "joints.joint1.controller.kind",
     f"cannot import '{NAME}.nothing': ModuleNotFoundError"),
    (f"{NAME}.explodes:Lqr", "joints.joint1.controller.kind",
     "the demo module cannot be imported on purpose"),
    (f"{NAME}.controllers:Lqr", "joints.joint1.controller.kind", "has no 'Lqr'"),
    (f"{NAME}.broken:NotAController", "joints.joint1.controller.kind",
     "NotAController is not a subclass of rtloop.control.base.Controller"),
    (f"{NAME}.broken:NoStep", "joints.joint1.controller.kind",
     "NoStep does not implement layout, encode, decode, _load, reset, step"),
    ("nostep", "joints.joint1.controller.kind", "entry point of rtloop_demo_plugins 0.1"),
    (f"{NAME}.broken:Unnamed", "joints.joint1.controller.kind", "must set kind"),
    ("ghost", "joints.joint1.controller.kind", f"cannot import '{NAME}.ghost'"),
    (f"{NAME}.broken:ParseFails", "joints.joint1.controller",
     "its parser (rtloop_demo_plugins.broken.ParseFails) failed: ZeroDivisionError"),
    (f"{NAME}.broken:BuildFails", "joints.joint1.controller.kind",
     "its constructor (rtloop_demo_plugins.broken.BuildFails) failed: RuntimeError: the demo "
     "controller cannot be built"),
    (f"{NAME}.broken:DesignFails", "joints.joint1.controller.design_fails",
     "its design (encode) (rtloop_demo_plugins.broken.DesignFails) failed: ValueError: the "
     "demo design does not converge"),
    ("lqr", "joints.joint1.controller.kind", "'nostep', 'state_feedback' (installed plugins)"),
    ("os:system", "joints.joint1.controller.kind", "is builtin_function_or_method"),
])
def test_a_plugin_that_does_not_load_or_lacks_what_its_base_requires_is_a_config_error(
        sites, tmp_path, kind, key, problem):
    table = "{k1 = 1.0, k2 = 0.1}"
    code, err, log = run(sites["entry point"], tmp_path, *FAST,
                         f'--set=joints.joint1.controller.kind="{kind}"',
                         f"--set=joints.joint1.controller.state_feedback={table}",
                         *([f"--set=joints.joint1.controller.build_fails={table}"]
                           if kind.endswith("BuildFails") else []),
                         *([f"--set=joints.joint1.controller.design_fails={table}"]
                           if kind.endswith("DesignFails") else []),
                         '--set=driver.kind="inprocess"')
    assert code == ExitCode.CONFIG and log is None, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"rtloop: config error: {STEP}: {key}: "), err
    assert problem in lines[0], err


def test_a_driver_that_cannot_be_built_is_a_config_error(sites, tmp_path):
    code, err, log = run(sites["entry point"], tmp_path, *FAST,
                         f'--set=driver.kind="{NAME}.broken:DriverBuildFails"')
    assert code == ExitCode.CONFIG and log is None, err
    assert err.strip() == (f"rtloop: config error: {STEP}: driver.kind: its constructor "
                           f"({NAME}.broken.DriverBuildFails) failed: OSError: the demo servo "
                           "is not plugged in")


# ---------------------------------------------------------------------------- faults


@pytest.mark.parametrize("fault", ["raise", "nan", "exit"])
def test_a_plugin_controller_that_raises_or_returns_nan_is_exit_6_with_a_whole_log(
        sites, tmp_path, fault):
    code, err, log = run(sites["entry point"], tmp_path, *FAST,
                         *(f"--set={o}" for o in plugin_overrides("entry point")),
                         '--set=joints.joint1.controller.kind="faulty"',
                         f'--set=joints.joint1.controller.faulty={{fault = "{fault}", at = 0.5}}')
    assert code == ExitCode.CONTROLLER, err
    assert "Traceback" not in err and err.strip().endswith("(exit 6)")
    assert log.intact and not log.truncated and len(log.data) == 100  # the ticks before it
    assert log.end["exit_code"] == 6 and log.end["exit_reason"] == "controller"
    words = {"raise": "the faulty controller failed at t = 0.500 s: RuntimeError: the demo "
                      "controller failed on purpose",
             "nan": "the controller's voltage is not finite (nan) at t = 0.500 s",
             "exit": "the faulty controller failed at t = 0.500 s: SystemExit: 3"}[fault]
    assert words in log.end["message"], log.end["message"]


@pytest.mark.parametrize("fault", ["raise", "nan"])
def test_the_motor_is_told_0_v_last(sites, fault):
    """In-process, through the real loop: the last voltage the (plugin) driver is told is the
    safe stop's 0 V, after the faulty tick wrote nothing."""
    from rtloop.core.clock import LockstepClock
    from rtloop.core.loop import Loop
    from rtloop.runner.api import load_config

    with on_sys_path(sites["entry point"]):
        config = load_config(STEP, [*plugin_overrides("entry point", "servo"),
                                    'joints.joint1.controller.kind="faulty"',
                                    f'joints.joint1.controller.faulty={{fault = "{fault}", '
                                    'at = 0.05}', 'run.clock="lockstep"'])
        from drivers import make_driver

        driver = make_driver(config)
        result = Loop(config, driver, LockstepClock(config.run.period)).run()
    assert result.exit_code == ExitCode.CONTROLLER and result.ticks_run == 10
    assert len(driver.written) == 11 and driver.written[-1] == [0.0]
    assert any(v != [0.0] for v in driver.written[:-1])


def test_a_driver_that_raises_is_exit_3_and_safe_stopped(sites):
    from rtloop.core.clock import LockstepClock
    from rtloop.core.loop import Loop
    from rtloop.runner.api import load_config

    with on_sys_path(sites["entry point"]):
        config = load_config(STEP, [*plugin_overrides("entry point"),
                                    f'driver.kind="{NAME}.broken:ReadFails"',
                                    'run.clock="lockstep"'])
        from drivers import make_driver

        driver = make_driver(config)
        result = Loop(config, driver, LockstepClock(config.run.period)).run()
    assert result.exit_code == ExitCode.DRIVER and result.ticks_run == 2
    assert "ConnectionResetError: the demo servo went away" in result.message
    assert driver.written[-1] == [0.0]


@pytest.mark.parametrize("policy, code", [("trip", ExitCode.OVERRUN), ("skip", ExitCode.OK)])
def test_a_plugin_controller_that_sleeps_20_ms_is_an_overrun_under_the_runs_policy(
        sites, tmp_path, policy, code):
    exit_code, err, log = run(
        sites["entry point"], tmp_path, "--clock", "realtime", "--set", "run.duration=0.5",
        "--set", "telemetry.enabled=false",
        *(f"--set={o}" for o in plugin_overrides("entry point")),
        '--set=joints.joint1.controller.kind="faulty"',
        '--set=joints.joint1.controller.faulty={fault = "sleep", at = 0.25, sleep = 0.02}',
        f'--set=run.overrun.policy="{policy}"')
    assert exit_code == code, err
    assert log.intact and not log.truncated
    timing = log.end["timing"]
    assert timing["overruns"] >= (3 if policy == "trip" else 10), timing
    if policy == "trip":
        assert log.end["exit_reason"] == "overrun"
        assert len(log.data) < 100
    else:
        assert timing["missed"] >= 2 * 10  # each 20 ms tick skips three 5 ms grid points
        # the grid went on past the skipped points; fewer ticks ran than it reached
        assert log.end["exit_reason"] == "completed"
        assert log.end["ticks_run"] == len(log.data) < log.end["ticks"] <= 100


# ---------------------------------------------------------------------------- the control channel


def test_the_control_channel_never_changes_a_kind_nor_loads_code(sites):
    """A run-time change that names a kind the run has not loaded (a plugin's name, an
    import path, in a key or a table's sub-table) is refused with the reason, and nothing is
    imported; a built-in signal kind may still replace another, a plugin's numbers change."""
    from rtloop.core import changes
    from rtloop.runner.api import load_config
    from rtloop.settings.registry import SIGNALS, KindError, no_new_code

    with on_sys_path(sites["entry point"]):
        config = load_config(STEP, ['driver.kind="inprocess"', 'run.clock="lockstep"',
                                    'joints.joint1.controller.kind="state_feedback"',
                                    "joints.joint1.controller.state_feedback={k1=5.0, k2=1.0}"])
        refusals = [
            ("joints.joint1.controller.kind", f'"{PATHS["controller"]}"',
             "the controller kind cannot change while running"),
            ("joints.joint1.controller", '{kind = "rac", K = [64.0, 16.0]}',
             "the controller kind cannot change while running"),
            ("joints.joint1.reference", f'{{kind = "{PATHS["signal"]}", amplitude = 0.1}}',
             f'a reference of kind {PATHS["signal"]} is not a built-in kind: the control '
             "channel never loads code"),
            ("joints.joint1.disturbance", '{kind = "square", amplitude = 0.1}',
             "a disturbance of kind square is not a built-in kind"),
            ("joints.joint1.reference.kind", '"square"', "is not a built-in kind"),
            ("joints.joint1.controller.faulty", "{k1 = 1.0}",
             "this joint runs the state_feedback controller; the faulty table would have no "
             "effect"),
            ("joints.joint1.controller.msd", "{mass = 1.0}", "unknown key"),
            ("joints.joint1.controller", '{kind = "state_feedback", state_feedback = {k1 = 6.0, '
                                         'k2 = 1.0}, faulty = {}}',
             "the controller kind 'faulty' is not loaded in this run: the control channel "
             "never loads code"),
            ("joints.joint1.controller.kind", '"os:system"', "kind cannot change"),
        ]
        for key, value, words in refusals:
            with pytest.raises((changes.ChangeRefused, ConfigError)) as err:
                changes.prepare(config, key, value)
            assert words in str(err.value), (key, str(err.value))
        loaded = {m for m in sys.modules if m.startswith(NAME)}
        assert loaded == {NAME, f"{NAME}.controllers"}  # the signals' module was never imported
        with no_new_code(), pytest.raises(KindError, match="never loads code"):
            SIGNALS.load(PATHS["signal"])
        # what may change: the plugin's numbers, a built-in signal for another
        records, config = changes.prepare(config, "joints.joint1.controller.state_feedback.k1",
                                          "7.5")
        assert records and config.joints[0].controller.k1 == 7.5
        changes.prepare(config, "joints.joint1.reference", '{kind = "sine", amplitude = 0.1, '
                                                           'frequency = 1.0}')


def test_rtloop_run_from_python_takes_its_sys_path_to_the_runs_children(sites, tmp_path):
    """A notebook that put the package's directory on ``sys.path`` (not on PYTHONPATH): the
    companion (control on) and the card's emulator child resolve the kinds as this process."""
    import rtloop

    with on_sys_path(sites["import path"]):
        sets = [*(o for o in plugin_overrides("import path") if not o.startswith("driver.")),
                'driver.kind="daq"', "driver.daq.timeout=1.0", "run.duration=0.5",
                "telemetry.enabled=false"]
        result = rtloop.run(STEP, sets, clock="lockstep", control=f"ipc://{tmp_path}/control",
                            log=tmp_path / "child.rtlog")
    assert result.ok, result.message
    assert read_log(result.log).data.tobytes() == result.rows.tobytes()
    assert np.ptp(result.column("joint1.position")) > 0.01
