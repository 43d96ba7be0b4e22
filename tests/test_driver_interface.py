"""The driver interface, enforced with the plugin author's kit (rtloop.testing.check_driver)
on the built-in drivers that need no hardware: the in-process plant, the emulated card (its
emulator child), the emulated VESC drives and ODrive (theirs)."""

from __future__ import annotations

import pytest

from rtloop.settings.declare import read_toml
from rtloop.settings.registry import DRIVERS
from rtloop.testing import check_driver, minimal_config
from runs import CONFIGS


@pytest.mark.parametrize("table", [{}, {"sensors": {"enabled": False}},
                                   {"output": {"enabled": True}}],
                         ids=["rig sensors", "true state", "output stage"])
def test_the_in_process_driver(table):
    check_driver(DRIVERS.load("inprocess"), table)


def test_the_emulated_card():
    check_driver(DRIVERS.load("daq"), {"timeout": 1.0})


def test_the_emulated_vesc_drives():
    data = read_toml(CONFIGS / "can_step.toml")
    data["telemetry"] = {"enabled": False}
    data["run"]["duration"] = 1.0
    check_driver(DRIVERS.load("can"), data["driver"]["can"], config=data)


def test_the_emulated_odrive():
    data = read_toml(CONFIGS / "odrive_step.toml")
    data["telemetry"] = {"enabled": False}
    data["run"].update(duration=1.0, clock="lockstep")
    check_driver(DRIVERS.load("odrive"), data["driver"]["odrive"], config=data)


def test_a_realtime_config_is_run_as_given():
    """The kit runs the driver in the config it is given: in realtime it does not ask each
    write to advance the time by a period."""
    check_driver(DRIVERS.load("inprocess"), {},
                 config=minimal_config(run={"clock": "realtime", "duration": 1.0}))
