"""rtloop.settings.registry: how a ``kind`` resolves (a built-in, an installed plugin, an import
path), and what it refuses, in one message that lists the choices."""

from __future__ import annotations

import sys

import pytest
from plugins import NAME, install, on_sys_path
from runs import CONFIGS, OFFLINE

from rtloop.config.schema import load_config
from rtloop.errors import ConfigError
from rtloop.settings.registry import (
    CONTROLLERS,
    DRIVERS,
    PLANTS,
    REGISTRIES,
    SIGNALS,
    KindError,
    no_new_code,
)

STEP = CONFIGS / "step.toml"


def dist(site, name, points):
    """Another installed distribution in ``site``, with ``points`` in the controllers' group."""
    info = site / f"{name}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[rtloop.controllers]\n" + "".join(f"{k} = {v}\n" for k, v in points.items()))


def test_the_built_ins_load_lazily_and_are_named_by_their_kind():
    for registry in REGISTRIES.values():
        for name, target in registry.builtins.items():
            cls = registry.load(name)
            assert cls.kind == name and f"{cls.__module__}:{cls.__qualname__}" == target
            assert registry.is_builtin(cls)
    assert CONTROLLERS.group == "rtloop.controllers" and DRIVERS.group == "rtloop.drivers"
    assert PLANTS.group == "rtloop.plants" and SIGNALS.group == "rtloop.signals"


def test_an_unknown_kind_lists_the_built_ins_the_plugins_and_the_import_path(tmp_path):
    with on_sys_path(install(tmp_path)):
        with pytest.raises(KindError) as err:
            CONTROLLERS.load("state_fedback")
    assert str(err.value) == (
        "must be one of 'computed_torque', 'forward', 'pd', 'pd_gravity', 'pid', 'rac', "
        "'without_rac' (built in), "
        "'faulty', 'ghost', 'nostep', 'state_feedback' (installed plugins), or a class as "
        "'package.module:Class' (got 'state_fedback') (did you mean 'state_feedback'?)")


def test_a_name_two_distributions_claim_is_refused_naming_both(tmp_path):
    site = install(tmp_path)
    dist(site, "other_plugins", {"state_feedback": "other_plugins.lqr:Lqr"})
    with on_sys_path(site), pytest.raises(ConfigError) as err:
        load_config(STEP, [*OFFLINE, 'joints.joint1.controller.kind="state_feedback"'])
    assert err.value.key == "joints.joint1.controller.kind"
    assert ("'state_feedback' is the name of 2 installed plugins (other_plugins 1.0: "
            "other_plugins.lqr:Lqr; rtloop_demo_plugins 0.1: "
            f"{NAME}.controllers:StateFeedback): give the one meant as its "
            "'package.module:Class'") in err.value.problem
    with on_sys_path(site):  # by its import path, the one meant
        config = load_config(STEP, [*OFFLINE, f'joints.joint1.controller.kind='
                                              f'"{NAME}.controllers:StateFeedback"',
                                    "joints.joint1.controller.state_feedback={k1=1.0, k2=0.1}"])
    assert config.joints[0].controller.k1 == 1.0


def test_a_built_in_name_wins_over_a_plugin_of_that_name(tmp_path):
    site = install(tmp_path)
    dist(site, "shadowing", {"rac": f"{NAME}.controllers:StateFeedback"})
    with on_sys_path(site):
        assert CONTROLLERS.load("rac").__module__ == "rtloop.control.rac"
        assert CONTROLLERS.names().count("rac") == 1
        # and a class may not take a built-in's name, by its import path either
        with pytest.raises(KindError, match="is the name of another kind"):
            CONTROLLERS.check_class(type("Rac", (CONTROLLERS.load("state_feedback"),),
                                         {"kind": "rac"}))


def test_a_built_ins_import_path_is_that_built_in(tmp_path):
    config = load_config(STEP, [*OFFLINE, 'driver.kind="drivers.inprocess:InProcessDriver"',
                                'plant.kind="emulator.plant:ArmPlant"',
                                'joints.joint1.reference.kind="rtloop.control.signals:Step"',
                                'joints.joint1.controller.kind='
                                '"rtloop.control.rac:RobustAdaptiveController"'])
    assert (config.driver_kind, config.plant_kind, config.joints[0].controller_kind) == \
        ("inprocess", "arm", "rac")
    assert DRIVERS.canonical("drivers.can:CanDriver") == "can"


def test_the_emulator_checks_a_driver_kind_by_name_without_importing_it(tmp_path):
    with on_sys_path(install(tmp_path)):
        DRIVERS.check_name("loopback_servo")
        DRIVERS.check_name(f"{NAME}.nothing:Servo")  # an import path: the run's to check
        with pytest.raises(KindError, match=r"\(did you mean 'loopback_servo'\?\)"):
            DRIVERS.check_name("loopback_serv")
        with pytest.raises(KindError, match="is not an import path"):
            DRIVERS.check_name("a b:c")
        assert not [m for m in sys.modules if m.startswith(NAME)]


@pytest.mark.parametrize("kind", ["", "x" * 201, ":Class", "module:", "os.path:join:x",
                                  ".relative:Class", "a-b:C", "module:Class()"])
def test_what_is_neither_a_name_nor_an_import_path_is_refused_without_importing(kind):
    with pytest.raises(KindError):
        CONTROLLERS.load(kind)


def test_no_new_code_lets_only_the_loaded_and_the_built_ins_resolve(tmp_path):
    with on_sys_path(install(tmp_path)):
        CONTROLLERS.load("state_feedback")
        with no_new_code():
            assert CONTROLLERS.load("state_feedback").kind == "state_feedback"  # loaded
            assert SIGNALS.load("sine").kind == "sine"  # rtloop's own
            for kind in ("faulty", f"{NAME}.signals:Square"):
                with pytest.raises(KindError, match="never loads code"):
                    (SIGNALS if ":" in kind else CONTROLLERS).load(kind)
        assert f"{NAME}.signals" not in sys.modules
        assert CONTROLLERS.load("faulty").kind == "faulty"  # outside: as a config loads it
