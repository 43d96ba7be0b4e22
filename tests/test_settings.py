"""Defaults written once: the tables whose keys are declared as dataclass fields (default,
bounds, doc) are read from that declaration, the docs' key reference is generated from it
(tests/test_docs.py), and where a parser still spells a default, it is the dataclass's."""

from __future__ import annotations

import copy
import dataclasses
import json
import tomllib

import pytest

from drivers.comedi import ComediParams
from drivers.daq import DaqParams
from drivers.inprocess import InProcessOutput, InProcessSensors
from emulator.can_drive import DriveParams
from emulator.config import EmulatorSettings
from emulator.daq_card import CardSettings
from emulator.plant import ArmParams
from rtloop.config.schema import (
    ControlSettings,
    JointLimits,
    TelemetrySettings,
    load_config,
)
from rtloop.control import rac, signals
from rtloop.errors import ConfigError
from rtloop.settings.declare import Section, declared_keys, key_reference, read_settings, setting
from rtloop.settings.driver_settings import DriverSettings
from rtloop.settings.rig import JointWiring, TruthSettings
from rtloop.settings.run_settings import OverrunSettings, RealtimeSettings, RunSettings, parse_run
from rtloop.tools.key_tables import TABLES
from rtloop.wire import vesc
from runs import CONFIGS


@pytest.mark.parametrize("table", TABLES)
def test_the_key_reference_reads_back_as_the_defaults(table):
    cls = TABLES[table]
    data = tomllib.loads(key_reference(table, cls))
    for part in table.split("."):
        data = data[part]
    defaults = {name: f.default for name, f in declared_keys(cls).items()
                if f.default is not dataclasses.MISSING and f.default is not None}  # None: unset
    data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    assert data == defaults  # every declared default, nothing else
    block = key_reference(table, cls)  # and every key, a required or unset one as a comment
    assert [line.split()[1 if line.startswith("#") else 0] for line in block.splitlines()[1:]] \
        == list(declared_keys(cls))


@pytest.mark.parametrize("cls", [RealtimeSettings, OverrunSettings, TelemetrySettings,
                                 ControlSettings, DriverSettings, InProcessSensors,
                                 InProcessOutput, DaqParams, ComediParams, EmulatorSettings,
                                 CardSettings, DriveParams, JointLimits, JointWiring,
                                 TruthSettings])
def test_an_empty_table_reads_as_the_dataclass_defaults(cls):
    assert read_settings(cls, Section({}, "t.toml", "t")) == cls()


def test_run_reads_its_declared_defaults_and_bounds():
    run = parse_run(Section({"duration": 1.0}, "t.toml", "run"))
    assert run == RunSettings(duration=1.0)
    assert run.period == 0.005 and run.realtime == RealtimeSettings()
    with pytest.raises(ConfigError, match=r"run\.duration: missing \(required\)"):
        parse_run(Section({}, "t.toml", "run"))
    with pytest.raises(ConfigError, match=r"run\.realtime\.priority: must be <= 99 \(got 100\)"):
        parse_run(Section({"duration": 1.0, "realtime": {"priority": 100}}, "t.toml", "run"))
    with pytest.raises(ConfigError, match=r"run\.overrun\.policy: must be one of"):
        parse_run(Section({"duration": 1.0, "overrun": {"policy": "ignore"}}, "t.toml", "run"))
    with pytest.raises(ConfigError, match=r"run\.overrun\.typo"):
        parse_run(Section({"duration": 1.0, "overrun": {"typo": 1}}, "t.toml", "run"))


def test_a_declared_key_keeps_its_type_and_bounds():
    @dataclasses.dataclass(frozen=True)
    class Table:
        rate: float = setting(1.0, "Hz", gt=0.0, le=10.0)
        count: int = setting(2, "n", ge=1)
        name: str = setting("a", "one", choices=("a", "b"))
        on: bool = setting(True, "switch")

    assert read_settings(Table, Section({"rate": 3}, "t.toml")) == Table(rate=3.0)
    for data, problem in (({"rate": 0.0}, "rate: must be > 0"), ({"rate": 11}, "rate: must be <="),
                          ({"count": 0}, "count: must be >= 1"), ({"count": 1.5}, "an integer"),
                          ({"name": "c"}, "name: must be one of"), ({"on": 1}, "true or false")):
        with pytest.raises(ConfigError, match=problem):
            read_settings(Table, Section(data, "t.toml"))


def test_arrays_optional_keys_and_adjusted_reads():
    @dataclasses.dataclass(frozen=True, kw_only=True)  # a required key may follow defaults
    class Table:
        gains: tuple[float, ...] = setting((1.0, 2.0), "V/rad", ge=0.0, length=2)
        points: tuple[float, ...] = setting(dataclasses.MISSING, "s", min_length=1)
        stop: float | None = setting(None, "s; unset: never", gt=0.0)
        cutoff: float = setting(20.0, "Hz, < Nyquist", gt=0.0)

    t = read_settings(Table, Section({"points": [0, 1]}, "t.toml"))
    assert t == Table(points=(0.0, 1.0)) and t.gains == (1.0, 2.0) and t.stop is None
    assert read_settings(Table, Section({"points": [1], "stop": 2}, "t.toml")).stop == 2.0
    for data, problem in (({"points": []}, "at least 1 elements"),
                          ({"points": [1], "gains": [1.0]}, "must have 2 elements"),
                          ({"points": [1], "gains": [1.0, -1.0]}, r"gains\[1\]: must be >= 0"),
                          ({"points": [1], "stop": 0}, "stop: must be > 0"),
                          ({}, "points: missing")):
        with pytest.raises(ConfigError, match=problem):
            read_settings(Table, Section(data, "t.toml"))
    # what depends on another key is adjusted at the read, the declaration keeps its static form
    adjusted = read_settings(Table, Section({"points": [1], "gains": [1, 2, 3]}, "t.toml"),
                             adjust={"gains": {"length": 3}, "cutoff": {"default": 5.0}})
    assert adjusted.gains == (1.0, 2.0, 3.0) and adjusted.cutoff == 5.0
    with pytest.raises(ConfigError, match=r"cutoff: must be < 10"):
        read_settings(Table, Section({"points": [1], "cutoff": 15}, "t.toml"),
                      adjust={"cutoff": {"lt": 10.0}})
    block = key_reference("t", Table)
    assert "# stop (unset)" in block and "# points (required)" in block
    assert "gains = [1.0, 2.0]" in block and "2 elements" in block
    assert tomllib.loads(block)["t"] == {"gains": [1.0, 2.0], "cutoff": 20.0}


def test_the_rac_parser_defaults_are_the_dataclass_defaults():
    """RacParams once said antiwindup_gain = 0.0 while the parser said 20.0."""
    config = load_config(CONFIGS / "step.toml")
    table = copy.deepcopy(config.raw["joints"]["joint1"]["controller"])
    for name in ("saturation", "antiwindup_gain"):
        table["rac"].pop(name, None)
    params = rac.parse(Section(table, "t.toml", "controller"), config.run.period)
    defaults = {f.name: f.default for f in dataclasses.fields(rac.RacParams)}
    for name in ("saturation", "antiwindup_gain"):
        assert getattr(params, name) == defaults[name]


# --------------------------------------------------------------- every key read is declared

READERS = ("number", "integer", "boolean", "string", "numbers")


def _keys_read_by_hand(monkeypatch, load) -> set[str]:
    """The dotted keys that ``load()`` reads with a typed :class:`Section` method called from
    anywhere but :func:`settings.read_setting` (a declared key) or :meth:`Section.choose` (the
    ``kind`` of a registry): the keys whose default and bounds are written in a parser."""
    import sys

    from rtloop.settings import declare as settings

    # FileAccess.read_text reads a declared file key (signals.TableSettings.file) by its own
    # rules: a path under the config's directory.
    declared = {settings.read_setting.__code__, Section.choose.__code__,
                settings.FileAccess.read_text.__code__}
    by_hand: set[str] = set()
    for reader in READERS:
        original = getattr(Section, reader)

        def wrapper(self, name, *args, _original=original, **kwargs):
            if sys._getframe(1).f_code not in declared:
                by_hand.add(self.key(name))
            return _original(self, name, *args, **kwargs)

        monkeypatch.setattr(Section, reader, wrapper)
    load()
    return by_hand


# The signal kinds the shipped configs do not reach (they have step, steps, cycloid and the
# default hold), as a reference and as a disturbance.
SIGNALS = {
    "reference hold": '{kind = "hold", value = 0.5}',
    "reference ramp": '{kind = "ramp", slope = 0.1, start = 1.0, stop = 5.0, initial = 0.0}',
    "reference sine": '{kind = "sine", amplitude = 0.5, frequency = 0.5, phase = 0.1, '
                      'offset = 0.2, start = 1.0}',
    "reference table": '{kind = "table", points = [[0.0, 0.0], [1.0, 0.5]], '
                       'interpolation = "hold"}',
    "disturbance sine": '{kind = "sine", amplitude = 1.0, frequency = 2.0}',
    "disturbance ramp": '{kind = "ramp", slope = -0.1}',
}


def _load_table_file():
    """A table reference read from a CSV file (a directory run.table_dirs allows)."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as folder:
        csv = Path(folder) / "reference.csv"
        csv.write_text("t,value\n0.0,0.0\n1.0,0.5\n", encoding="utf-8")
        return load_config(CONFIGS / "step.toml", [
            f'run.table_dirs=["{folder}"]',
            f'joints.joint1.reference={{kind = "table", file = "{csv}"}}'])


def _loads():
    """Every shipped config, with each driver kind, every controller kind and signal kind."""
    from controller_cases import CASES

    from emulator.config import load_emulator_config, parse_settings
    from rtloop.config.schema import load_config
    from rtloop.identify.config import load_identify_config
    loads = {}
    for path in sorted(CONFIGS.glob("*.toml")):
        load = load_identify_config if path.name == "identify.toml" else load_config
        loads[path.name] = lambda path=path, load=load: load(path)
    for kind in ("inprocess", "daq", "comedi"):
        loads[f"step.toml driver {kind}"] = lambda kind=kind: load_config(
            CONFIGS / "step.toml", [f'driver.kind="{kind}"'])
    for case, make in CASES.items():
        loads[f"controller {case}"] = make
    step = CONFIGS / "step.toml"
    # The plant forms and rig tables the shipped configs skip (two_link.toml: the 2-link arm).
    for name, overrides in {
        "plant arm 1 link": ['plant.kind="arm"', "plant.arm.links=1"],
        "plant identified state space": ["plant.identified.A=[[0.0, 1.0], [0.0, -24.15]]",
                                         "plant.identified.B=[0.0, 1.91]",
                                         "plant.identified.C=[1.0, 0.0]"],
        "rig per joint and truth": ["rig.joints.joint1.pot_gain=2.0",
                                    "rig.joints.joint1.pot_channel=4",
                                    "emulator.truth.pot_gain=2.0",
                                    "emulator.truth.motor_reversed=true",
                                    "emulator.truth.joints.joint1.dead_band=0.1",
                                    "emulator.truth.joints.joint1.motor_reversed=false"],
    }.items():
        loads[name] = lambda overrides=overrides: load_config(step, overrides)
    loads["plant identified model file, rig include"] = _load_with_model_and_rig_files
    for case, value in SIGNALS.items():
        target = case.split()[0]
        loads[case] = lambda target=target, value=value: load_config(
            CONFIGS / "step.toml", [f"joints.joint1.{target}={value}"])
    loads["reference table file"] = _load_table_file
    # The emulator process's own reading of a config (python -m emulator): [driver] kind, the card.
    loads["step.toml as the emulator reads it"] = lambda: parse_settings(
        load_emulator_config(CONFIGS / "step.toml"))
    # The curve tables are read only when given (their files need only exist to load).
    key, keys = json.dumps(str(CONFIGS / "step.toml")), json.dumps(str(CONFIGS))
    server = f"{{secret_key = {key}, allowed_clients = {keys}}}"
    loads["step.toml daq to a running emulator, CURVE"] = lambda: load_config(
        CONFIGS / "step.toml", ['driver.kind="daq"', 'driver.daq.endpoint="tcp://10.0.0.2:9874"',
                                f"driver.daq.curve={{secret_key = {key}, server_key = {key}}}",
                                f"emulator.curve={server}", f"control.curve={server}",
                                f"telemetry.curve={server}"])
    for case, overrides in CAN_VARIANTS.items():
        loads[f"can_step.toml {case}"] = lambda overrides=overrides: load_config(
            CONFIGS / "can_step.toml", overrides)
    return loads


# The CAN paths configs/can_step.toml (socketcand on loopback, the tachometer) does not reach.
_J, _E = "driver.can.joints.joint1", "emulator.can.joints.joint1"
CAN_VARIANTS = {
    "encoder pid_pos": [f"{_J}.encoder=true", f'{_J}.position_source="pid_pos"',
                        f"{_J}.p_pid_ang_div=2.0", f"{_E}.encoder_offset_deg=90.0",
                        f"{_E}.p_pid_offset=10.0", f"{_E}.p_pid_ang_div=2.0"],
    "both sources, bldc": [f"{_J}.encoder=true", f'{_J}.position_source="both"',
                           f'{_J}.motor_type="bldc"'],
    "dc motor": [f"{_J}.encoder=true", f'{_J}.position_source="pid_pos"', f"{_J}.pole_pairs=1",
                 f'{_J}.motor_type="dc"', f'{_E}.position_sensor="encoder"'],
    "emulated drive unlike the belief": [f"{_E}.controller_id=3", f"{_E}.gear_ratio=100.0",
                                         f"{_E}.sign=-1", f"{_E}.pole_pairs=4",
                                         "emulator.can.status_msgs_r2=2",
                                         "emulator.can.temperature=40.0"],
    "socketcan with a bitrate": ['driver.can.interface="socketcan"', "driver.can.bitrate=500000",
                                 'run.clock="realtime"'],
    "socketcand elsewhere": ['driver.can.host="192.0.2.7"', "driver.can.spawn_emulator=false",
                             "driver.can.tcp_tune=false", 'run.clock="realtime"'],
    "virtual": ['driver.can.interface="virtual"', "driver.can.host_id=200"],
}


def _load_with_model_and_rig_files():
    """step.toml with ``[plant.identified] model`` (a model file with its [discrete] table)
    and ``[rig] include`` (a rig file), both written to a temporary directory."""
    import tempfile
    from pathlib import Path

    from rtloop.config.schema import load_config
    with tempfile.TemporaryDirectory() as tmp:
        model, rig = Path(tmp) / "m.toml", Path(tmp) / "rig.toml"
        model.write_text('format = "rtloop-model"\nversion = 1\n'
                         "[continuous]\nnum = [1.91]\nden = [1.0, 24.15, 0.0]\n"
                         "[discrete]\nsample_time = 0.005\nnum = [0.0, 1e-5]\n"
                         "den = [1.0, -1.9, 0.9]\n", encoding="utf-8")
        rig.write_text("[rig]\npot_gain = 1.6\n[rig.joints.joint1]\ntacho_gain = 4.9\n",
                       encoding="utf-8")
        return load_config(CONFIGS / "step.toml", [f'plant.identified.model="{model}"',
                                                   f'rig.include="{rig}"'])


@pytest.mark.parametrize("case", list(_loads()))
def test_every_key_a_config_reads_is_declared_once(case, monkeypatch):
    """A key read with its default and bounds spelled in a parser is a
    second source of truth; every key must come from a declaration (``settings.setting``)."""
    by_hand = _keys_read_by_hand(monkeypatch, _loads()[case])
    assert not sorted(by_hand), "declare these keys"


# ------------------------------------------ what depends on another key: the rig and the plant


def test_the_arm_defaults_and_lengths_follow_links():
    """``[plant.arm]`` declares the 1-link arm; with 2 links each per-link default is repeated
    but the elbow arm's links and payload, and every array has one value per link."""
    from emulator.plant import TWO_LINK_DEFAULTS, parse_arm

    one = parse_arm(Section({}, "t.toml", "plant.arm"))
    assert one == ArmParams() and one.payload_mass == 0.2953
    two = parse_arm(Section({"links": 2}, "t.toml", "plant.arm"))
    assert two.link_length == (0.3, 0.25) and two.payload_mass == 0.1
    assert two.resistance == (3.0, 3.0) and two.rotor_inertia == (1.452807e-4,) * 2
    for name, f in declared_keys(ArmParams).items():
        if isinstance(f.default, tuple):
            assert len(getattr(two, name)) == 2
            expected = TWO_LINK_DEFAULTS.get(name, f.default * 2)
            assert getattr(two, name) == expected, name
    with pytest.raises(ConfigError, match=r"plant\.arm\.resistance: must have 2 elements"):
        parse_arm(Section({"links": 2, "resistance": [3.0]}, "t.toml", "plant.arm"))
    with pytest.raises(ConfigError, match=r"plant\.arm\.link_length\[1\]: must be > 0"):
        parse_arm(Section({"links": 2, "link_length": [0.3, 0.0]}, "t.toml", "plant.arm"))


def test_the_rig_defaults_and_bounds_follow_da_range_and_supply():
    from rtloop.settings.rig import parse_rig

    def rig(**keys):
        return parse_rig(Section(keys, "t.toml", "rig"), ["a", "b"])

    five = rig(da_range=5.0, supply=24.0, joints={"b": {"supply": 6.0}})
    assert [(j.amplifier_gain, j.amplifier_offset) for j in five.joints] == [(9.6, 2.5)] * 2
    assert [j.supply for j in five.joints] == [24.0, 6.0]
    assert [(j.pot_channel, j.tacho_channel, j.ao_channel) for j in five.joints] == \
        [(0, 1, 0), (2, 3, 1)]
    with pytest.raises(ConfigError, match=r"rig\.amplifier_offset: must be <= 5 \(got 6\)"):
        rig(da_range=5.0, amplifier_offset=6.0)
    with pytest.raises(ConfigError, match=r"rig\.joints\.b\.amplifier_offset: must be <= 5"):
        rig(da_range=5.0, joints={"b": {"amplifier_offset": 6.0}})
    with pytest.raises(ConfigError, match=r"rig\.joints\.a\.tacho_gain: must not be 0"):
        rig(joints={"a": {"tacho_gain": 0.0}})
    with pytest.raises(ConfigError, match=r"rig\.da_range: must be 10 or 5"):
        rig(da_range=7.5)


def test_the_truth_defaults_are_the_rig_and_its_bounds_the_rig_table():
    from rtloop.settings.rig import parse_rig, parse_truth

    rig = parse_rig(Section({"da_range": 5.0, "pot_gain": 1.2}, "t.toml", "rig"), ["a", "b"])
    truth = parse_truth(Section({"pot_gain": 2.0, "motor_reversed": True,
                                 "joints": {"b": {"motor_reversed": False, "pot_noise": 0.0}}},
                                "t.toml", "emulator.truth"), rig)
    assert [j.pot_gain for j in truth] == [2.0, 2.0]
    assert [j.amplifier_gain for j in truth] == [-4.8, 4.8]
    assert [j.pot_noise for j in truth] == [0.02, 0.0]
    assert truth[0].pot_channel == 0 and truth[1].ao_channel == 1  # the rig's wiring
    assert parse_truth(Section({}, "t.toml", "emulator.truth"), rig) is None
    with pytest.raises(ConfigError, match=r"emulator\.truth\.amplifier_offset: must be <= 5"):
        parse_truth(Section({"amplifier_offset": 5.5}, "t.toml", "emulator.truth"), rig)
    with pytest.raises(ConfigError, match=r"emulator\.truth\.joints\.a\.pot_range"):
        parse_truth(Section({"joints": {"a": {"pot_range": 1}}}, "t.toml", "emulator.truth"),
                    rig)  # a range code is the card's, not the hardware's truth


def test_the_physics_step_is_bounded_by_the_period_and_the_state_space_needs_b_and_c():
    from emulator.plant import parse_identified, parse_plant_settings

    plant = parse_plant_settings(Section({"kind": "identified"}, "t.toml", "plant"), 0.005)
    assert plant.physics_step == 0.0005 and plant.substeps == 10
    with pytest.raises(ConfigError, match=r"plant\.physics_step: must be <= 0\.001 \(got 0\.002"):
        parse_plant_settings(Section({"kind": "arm", "physics_step": 0.002}, "t.toml", "plant"),
                             0.001)
    for missing in ("B", "C"):
        keys = {"A": [[0.0, 1.0], [0.0, -1.0]], "B": [0.0, 1.0], "C": [1.0, 0.0]}
        del keys[missing]
        with pytest.raises(ConfigError, match=rf"p\.{missing}: missing \(required\)"):
            parse_identified(Section(keys, "t.toml", "p"))
    with pytest.raises(ConfigError, match=r"p\.B: unknown key"):  # B without A: not read
        parse_identified(Section({"B": [1.0]}, "t.toml", "p"))


# ------------------------------------------------ the controllers, the signals, [identify]

def _controller(table, period=0.005):
    from rtloop.control import parse_controller

    return parse_controller(Section(copy.deepcopy(table), "t.toml", "controller"), period)[1]


def test_what_depends_on_another_key_is_read_as_before():
    """The defaults, lengths and bounds that depend on another key (adjusted at the read)."""
    rac2 = {"kind": "rac", "K": [64.0, 16.0], "rac": {"p": 2, "theta_weights": [1, 2, 3, 4]}}
    params = _controller(rac2)
    assert params.gains.k0 == 64.0  # K0: k1
    assert params.b == params.mu_initial == params.mu_integral == (0.0, 0.0)  # p zeros
    for change, problem in (
            ({"b": [0.0]}, r"controller\.rac\.b: must have 2 elements"),
            ({"theta_weights": [1, 2, 3]}, r"rac\.theta_weights: must have 4 elements"),
            ({"theta_weights": None}, r"controller\.rac\.theta_weights: missing \(required\)"),
            ({"derivative_cutoff_hz": 100.0}, r"derivative_cutoff_hz: must be < 100")):
        table = copy.deepcopy(rac2)
        table["rac"].update(change)
        table["rac"] = {k: v for k, v in table["rac"].items() if v is not None}
        with pytest.raises(ConfigError, match=problem):
            _controller(table)
    lyapunov = {"kind": "rac", "K": [64.0, 16.0],
                "rac": {"p": 2, "lyapunov": {"alpha": [50.0, 24.0], "alpha0": [35.0, 10.0],
                                             "Q_diagonal": [1.0, 1.0, 1.0]}}}
    with pytest.raises(ConfigError, match=r"lyapunov\.Q_diagonal: must have 4 elements"):
        _controller(lyapunov)
    pid_table = {"kind": "pid", "pid": {"kp": 64.0, "ki": 128.0}}
    assert _controller(pid_table).tracking_gain == 2.0  # ki / kp
    gravity = {"kind": "pd_gravity", "pd_gravity": {"kp": 64.0}}
    with pytest.raises(ConfigError, match=r"pd_gravity\.gravity_voltage: missing \(required\)"):
        _controller(gravity)
    gravity["pd_gravity"].update(gravity_voltage=0.5, ki=1.0)  # no integrator: not a key
    with pytest.raises(ConfigError, match=r"pd_gravity\.ki: unknown key"):
        _controller(gravity)


def test_an_unset_ramp_stop_rises_for_ever_and_an_identify_default_is_the_configs():
    from rtloop.identify.config import parse_identify

    ramp = signals.parse_signal(Section({"kind": "ramp", "slope": 0.5}, "t.toml", "r"))
    assert ramp.stop is None and ramp.value(1e6) == 5e5 and ramp.bounds(10.0) == (0.0, 5.0)
    table = {"dwell": 1.0, "steps": [0.1, 0.2], "validation_steps": [0.3]}
    settings = parse_identify(Section(dict(table), "cfg/x.toml", "identify"), "j1", "cfg/x.toml")
    assert settings.joint == "j1" and settings.out == "models/x.toml"
    assert (settings.na, settings.nb, settings.delay) == (2, 2, 1) and settings.c == 1000.0
    settings = parse_identify(Section({**table, "out": "m.toml", "joint": "j2"}, "cfg/x.toml",
                                      "identify"), "j1", "cfg/x.toml")
    assert settings.joint == "j2" and settings.out == "cfg/m.toml"


# ------------------------------------------------------- the driver and emulator tables


def test_the_declared_driver_kinds_are_the_registrys():
    """[driver] kind is declared where the emulator can read it (it may not import the
    drivers): the declaration's kinds are the drivers' registry, its default a built-in."""
    from rtloop.settings.registry import DRIVERS

    kind = declared_keys(DriverSettings)["kind"]
    assert kind.metadata["kinds"] is DRIVERS and kind.default in DRIVERS.builtins
    assert kind.metadata["choices"] is None  # no frozen list: plugins and import paths too


@pytest.mark.parametrize("loader", ["run", "emulator"])
def test_the_run_and_the_emulator_read_driver_kind_and_emulator_from_one_declaration(loader):
    """The emulator process (python -m emulator) reads [driver] kind and [emulator] with the
    run's declarations: the same refusals, naming the same file and key. It once took any
    kind."""
    from emulator.config import load_emulator_config, parse_settings

    def load(*overrides):
        if loader == "run":
            return load_config(CONFIGS / "step.toml", list(overrides)).emulator
        return parse_settings(load_emulator_config(CONFIGS / "step.toml", list(overrides)))

    with pytest.raises(ConfigError, match=r"step\.toml: driver\.kind: must be one of 'can', "
                                          r"'canopen', 'comedi', 'daq', 'inprocess', "
                                          r"'odrive' \(built in\), or a class as "
                                          r"'package.module:Class' "
                                          r"\(got 'dac'\) \(did you mean 'daq'\?\)"):
        load('driver.kind="dac"')
    for override, problem in (
            ("emulator.card.wall_watchdog=3601", r"emulator\.card\.wall_watchdog: must be <= 3600"),
            ("emulator.card.watchdog=-0.1", r"emulator\.card\.watchdog: must be >= 0"),
            ("emulator.card.ideal_sensors=1", r"emulator\.card\.ideal_sensors: must be true or"),
            ("emulator.hold_cpu_dma_latency=0", r"emulator\.hold_cpu_dma_latency: must be true"),
            ('emulator.endpoint="udp://x"', r"emulator\.endpoint: must be ipc://PATH")):
        with pytest.raises(ConfigError, match=problem):
            load(override)
    settings = load("emulator.card.watchdog=0.25", "emulator.card.ideal_sensors=true")
    assert settings.card == CardSettings(watchdog=0.25, ideal_sensors=True)
    assert load().card == CardSettings() and load().endpoint == "tcp://127.0.0.1:9874"


@pytest.mark.parametrize("override, problem", [
    # one endpoint check for both ends of the card link: the driver's copy had no length cap
    ('driver.daq.endpoint="tcp://' + "h" * 300 + ':9874"', r"driver\.daq\.endpoint: must be ipc"),
    ('emulator.endpoint="tcp://' + "h" * 300 + ':9874"', r"emulator\.endpoint: must be ipc"),
    ('driver.daq.endpoint="udp://x"', r"driver\.daq\.endpoint: must be ipc://PATH"),
    ('driver.daq.endpoint="shm://../x"', r"driver\.daq\.endpoint: shm://NAME: NAME must"),
    ('driver.daq.child_link="tcp"', r"driver\.daq\.child_link: must be one of 'shm', 'ipc'"),
    ("driver.daq.timeout=0", r"driver\.daq\.timeout: must be > 0"),
    ("driver.daq.timeout=61", r"driver\.daq\.timeout: must be <= 60"),
    ("driver.daq.retries=101", r"driver\.daq\.retries: must be <= 100"),
    ("driver.daq.reset=1", r"driver\.daq\.reset: must be true or false"),
    ("driver.inprocess.sensors.enabled=0", r"driver\.inprocess\.sensors\.enabled: must be true"),
    ("driver.inprocess.output.enabled=0", r"driver\.inprocess\.output\.enabled: must be true"),
    # the calibration the comedi table once held is the rig's (one table)
    ("driver.comedi.pot_range=1", r"driver\.comedi\.pot_range: the sensors, calibration and "
                                  r"amplifier are written once, in \[rig\]"),
    ("driver.comedi.ai_subdevice=64", r"driver\.comedi\.ai_subdevice: must be <= 63"),
    ('driver.comedi.aref="floating"', r"driver\.comedi\.aref: must be one of 'common', 'diff'"),
    ('driver.comedi.device="/etc/passwd"', r"driver\.comedi\.device: must be a device node"),
])
def test_the_driver_tables_keep_their_bounds_and_messages(override, problem):
    with pytest.raises(ConfigError, match=r"step\.toml: " + problem):
        load_config(CONFIGS / "step.toml", [override])


def test_the_driver_tables_read_their_declared_defaults():
    from drivers.comedi import parse as parse_comedi
    from drivers.daq import parse as parse_daq
    from drivers.inprocess import InProcessParams
    from drivers.inprocess import parse as parse_inprocess

    assert parse_daq(Section({}, "t.toml", "driver.daq")) == DaqParams()
    assert parse_daq(Section({"endpoint": ""}, "t.toml", "driver.daq")).endpoint is None
    assert parse_comedi(Section({}, "t.toml", "driver.comedi")) == ComediParams()
    assert parse_inprocess(Section({}, "t.toml", "driver.inprocess")) == InProcessParams()
    assert InProcessParams() == InProcessParams(sensors=True, output=False)


# --------------------------------------------------------------- the CAN tables


def _can_settings(*overrides):
    from emulator.config import load_emulator_config, parse_can_settings
    return parse_can_settings(load_emulator_config(CONFIGS / "can_step.toml", overrides))


def test_the_emulated_drive_is_by_default_what_the_driver_believes():
    believed = [f"{_J}.controller_id=5", f"{_J}.gear_ratio=50.0", f"{_J}.sign=-1",
                f"{_J}.pole_pairs=4", f"{_J}.encoder=true", f'{_J}.position_source="pid_pos"',
                f'{_J}.motor_type="bldc"']
    setup = _can_settings(*believed, "emulator.can.joints.joint1={}").setups[0]
    assert setup.mount == vesc.Mounting(5, 50.0, -1, 4)
    assert (setup.position_sensor, setup.motor_type) == ("encoder", "bldc")
    assert setup.p_pid_ang_div == 1.0  # the drive's own divider, not the driver's belief
    # what the emulated table says wins, with the same bounds as the driver's table
    setup = _can_settings(*believed, f"{_E}.gear_ratio=60.0", f'{_E}.position_sensor="hall"',
                          f"{_E}.sign=1").setups[0]
    assert setup.mount == vesc.Mounting(5, 60.0, 1, 4) and setup.position_sensor == "hall"
    for override, problem in ((f"{_E}.gear_ratio=0", "must be > 0"),
                              (f"{_E}.sign=0", "must be 1 or -1"),
                              (f"{_E}.controller_id=255", "must be <= 254")):
        with pytest.raises(ConfigError) as err:
            load_config(CONFIGS / "can_step.toml", [override])
        assert err.value.key == override.split("=")[0] and problem in err.value.problem


def test_the_driver_reads_ms_as_written_and_keeps_its_own_max_duty():
    config = load_config(CONFIGS / "can_step.toml", ["driver.can.ping_timeout_ms=250",
                                                     "emulator.can.max_duty=0.5"])
    can = config.driver
    assert can.ping_timeout_ms == 250.0 and can.ping_timeout == 0.25
    assert (can.status_timeout, can.lockstep_timeout, can.command_timeout) == (0.1, 2.0, 1.0)
    assert can.bitrate is None and can.v_in_range == (8.0, 57.0)
    # two keys of one name, two things: the host's bound and the firmware's clamp
    assert can.max_duty == 0.95 and _can_settings("emulator.can.max_duty=0.5").drive.max_duty == 0.5
    assert load_config(CONFIGS / "can_step.toml", ["driver.can.bitrate=500000"]
                       ).driver.bitrate == 500_000
    for override, problem in (("driver.can.bitrate=999", "must be >= 1000"),
                              ("driver.can.bitrate=1.5", "an integer"),
                              ("driver.can.v_in_range=[8.0]", "must have 2 elements"),
                              ("driver.can.ping_timeout_ms=0", "must be > 0")):
        with pytest.raises(ConfigError) as err:
            load_config(CONFIGS / "can_step.toml", [override])
        assert err.value.key == override.split("=")[0] and problem in err.value.problem


def test_every_declaration_is_a_listed_table():
    """rtloop.tools.key_tables is the one list of the declared tables (`rtloop settings`, the
    docs):
    a class of the three packages that declares keys is a table there, or a part of one (a
    base class it extends), or a table's keys resolved (rig.JointRig: a joint's keys and its
    channels), or private to a file format (model files)."""
    import importlib
    import inspect
    import pkgutil

    listed = set(TABLES.values())
    parts = {base for cls in listed for base in cls.__mro__}
    missing = []
    for package in ("rtloop", "drivers", "emulator"):
        root = importlib.import_module(package)
        for info in pkgutil.walk_packages(root.__path__, f"{package}."):
            if info.name.endswith("__main__"):
                continue
            module = importlib.import_module(info.name)
            for name, cls in inspect.getmembers(module, inspect.isclass):
                if cls.__module__ != module.__name__ or name.startswith("_"):
                    continue
                keys = set(declared_keys(cls)) if dataclasses.is_dataclass(cls) else set()
                resolved = any(base in parts and dataclasses.is_dataclass(base)
                               and keys <= set(declared_keys(base))
                               for base in cls.__mro__[1:])  # a table's keys, resolved
                if keys and cls not in parts and not resolved:
                    missing.append(f"{module.__name__}.{name}")
    assert not missing, "add these to rtloop.tools.key_tables.TABLES"


def test_rtloop_settings_prints_the_reference_of_a_table_or_all(capsys):
    from rtloop.tools.cli import main

    assert main(["settings", "run.realtime", "driver.daq"]) == 0
    out = capsys.readouterr().out
    assert out == key_reference("run.realtime", RealtimeSettings) + "\n\n" + \
        key_reference("driver.daq", DaqParams) + "\n"
    assert main(["settings"]) == 0
    everything = tomllib.loads(capsys.readouterr().out)  # the whole reference is TOML
    assert everything["run"]["period"] == RunSettings.period and "identify" in everything
    assert main(["settings", "run.realtim"]) == 2
    assert "no declared table 'run.realtim'" in capsys.readouterr().err
