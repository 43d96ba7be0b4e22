"""Trajectories and disturbance schedules."""

from __future__ import annotations

import math

import pytest

from rtloop.control.signals import parse_signal
from rtloop.errors import ConfigError
from rtloop.settings.declare import FileAccess, Section


def sig(**table):
    return parse_signal(Section(table, "t.toml", "joints.j.reference",
                                FileAccess.for_config("t.toml")))


def test_cycloid_is_eq_66():
    c = sig(kind="cycloid", distance=math.pi / 2, duration=10.0)
    for t in (0.0, 1.3, 5.0, 7.7, 10.0):
        assert c.value(t) == pytest.approx(0.25 * (0.2 * math.pi * t - math.sin(0.2 * math.pi * t)))
    assert c.value(12.0) == pytest.approx(math.pi / 2)
    assert c.value(-1.0) == 0.0


def test_steps_is_the_disturbance_65():
    w = sig(kind="steps", times=[4.0, 10.0, 16.0], values=[20.0, -10.0, 5.0])
    assert [w.value(t) for t in (0.0, 3.999, 4.0, 9.0, 10.0, 15.0, 16.0, 30.0)] == \
        [0.0, 0.0, 20.0, 20.0, 10.0, 10.0, 15.0, 15.0]


def test_step_hold_ramp_sine():
    assert sig(kind="step", time=1.0, final=2.0).value(0.5) == 0.0
    assert sig(kind="step", time=1.0, final=2.0).value(1.0) == 2.0
    assert sig(kind="hold", value=-3.0).value(100.0) == -3.0
    ramp = sig(kind="ramp", slope=2.0, start=1.0, stop=3.0)
    assert [ramp.value(t) for t in (0.0, 2.0, 5.0)] == [0.0, 2.0, 4.0]
    sine = sig(kind="sine", amplitude=2.0, frequency=0.5, offset=1.0)
    assert sine.value(0.5) == pytest.approx(1.0 + 2.0 * math.sin(math.pi / 2))


def test_table_inline_linear_and_hold():
    lin = sig(kind="table", points=[[0.0, 0.0], [1.0, 2.0], [3.0, 2.0]])
    assert [lin.value(t) for t in (-1.0, 0.5, 2.0, 9.0)] == [0.0, 1.0, 2.0, 2.0]
    held = sig(kind="table", points=[[0.0, 0.0], [1.0, 2.0]], interpolation="hold")
    assert held.value(0.99) == 0.0 and held.value(1.0) == 2.0


def test_table_from_csv_relative_to_the_config(tmp_path):
    (tmp_path / "traj.csv").write_text("time,angle\n0,0\n2,1\n")
    config = str(tmp_path / "cfg.toml")
    table = parse_signal(Section({"kind": "table", "file": "traj.csv"}, config, "x",
                                 FileAccess.for_config(config)))
    assert table.value(1.0) == pytest.approx(0.5)


@pytest.mark.parametrize("table, words", [
    ({"kind": "table", "points": [[1.0, 0.0], [0.5, 1.0]]}, "strictly increasing"),
    ({"kind": "table", "points": [[1.0]]}, "pair"),
    ({"kind": "table"}, "exactly one"),
    ({"kind": "cycloid", "distance": 1.0, "duration": 0.0}, "must be > 0"),
    ({"kind": "step", "time": 1.0, "level": 2.0}, "unknown key"),
    ({"kind": "table", "file": "missing.csv"}, "no such file"),
])
def test_bad_signals_are_config_errors(table, words):
    with pytest.raises(ConfigError, match=words):
        sig(**table)
