"""A live ``set`` on every key of every controller kind's table, and on every other joint key:
applied (the controller's numbers and the log show it from the next tick) or refused in one
line, and the run goes on.

The keys are not listed by hand: a recording Section sees every key the config's own parser
reads (defaults included), with its type and bounds, so a key added to a parser is walked too.
"""

from __future__ import annotations

import copy
import math
import threading

import pytest
from controller_cases import CASES, step_config

from drivers import make_driver
from rtloop.config.schema import load_config, parse_config, parse_joint
from rtloop.control import across_joints
from rtloop.core import changes
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import Loop
from rtloop.errors import ExitCode
from rtloop.runner.control_channel import ControlChannel, request
from rtloop.runner.runlog import Recorder, read_log
from rtloop.settings.declare import Section
from rtloop.settings.registry import CONTROLLERS
from rtloop.settings.registry import SIGNALS as SIGNAL_KINDS
from runs import CONFIGS, OFFLINE

PERIOD = 0.005


class RecordingSection(Section):
    """A Section that notes every key read: dotted key -> (reader, bounds/choices, value)."""

    def __init__(self, data, file, path="", log=None):
        super().__init__(data, file, path)
        self.log = {} if log is None else log

    def section(self, name, required=False):
        s = super().section(name, required)
        self.log[self.key(name)] = ("section", {}, s.data)
        return RecordingSection(s.data, s.file, s.path, log=self.log)

    def _note(self, how, name, default, value, **extra):
        self.log[self.key(name)] = (how, extra, self.data.get(name, default))
        return value

    def number(self, name, default=None, **bounds):
        value = super().number(name, *([] if default is None else [default]), **bounds)
        return self._note("number", name, default, value, **bounds)

    def integer(self, name, default=None, **bounds):
        value = super().integer(name, *([] if default is None else [default]), **bounds)
        return self._note("integer", name, default, value, **bounds)

    def string(self, name, default=None, choices=None):
        value = super().string(name, *([] if default is None else [default]), choices=choices)
        return self._note("string", name, default, value, choices=choices)

    def numbers(self, name, default=None, **bounds):
        value = super().numbers(name, *([] if default is None else [default]), **bounds)
        return self._note("numbers", name, default, value, **bounds)

    def boolean(self, name, default=None):
        value = super().boolean(name, *([] if default is None else [default]))
        return self._note("boolean", name, default, value)


def keys_read(parse, table, path):
    """Every key ``parse(section)`` reads in ``table``: {dotted key: (reader, bounds, value)}."""
    s = RecordingSection(copy.deepcopy(table), "walk", path)
    parse(s)
    return {k: v for k, v in s.log.items() if v[0] != "section"}


def _bump(x, bounds):
    """A value other than x within the parser's bounds."""
    new = x * 1.5 if x else 0.5
    for name, ok in (("lt", lambda v, b: v < b), ("le", lambda v, b: v <= b)):
        b = bounds.get(name)
        if b is not None and not ok(new, b):
            new = (x + b) / 2.0
    return new


def new_value(how, bounds, value):
    """TOML text of a valid value other than ``value`` for a key read with ``how``."""
    if how == "number":
        return repr(_bump(float(value), bounds))
    if how == "numbers":
        return repr([_bump(float(v), bounds) for v in value])
    if how == "integer":
        return str(value + 1)
    if how == "string":
        # a kind (no frozen choices: its registry's built-ins), or one of the key's choices
        choices = bounds["choices"] or [
            *(CONTROLLERS.builtins if value in CONTROLLERS.builtins else SIGNAL_KINDS.builtins)]
        return f'"{choices[(choices.index(value) + 1) % len(choices)]}"'
    if how == "boolean":
        return "false" if value else "true"
    raise AssertionError(how)


def test_the_cases_cover_every_registered_kind():
    assert {c().joints[0].controller_kind for c in CASES.values()} == \
        {k for k in CONTROLLERS.builtins if not across_joints(k)}  # across joints: its own test


@pytest.fixture
def live(tmp_path):
    """Make a hand-ticked loop with its log and a control channel on an ipc socket."""
    opened = []

    def start(config):
        loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
        loop.recorder = Recorder(tmp_path / "walk.rtlog",
                                 {"format": "rtloop-log", "columns": loop.columns})
        loop.recorder.open()
        channel = ControlChannel(loop, f"ipc://{tmp_path}/control")
        channel.start()
        loop.driver.open()
        opened.append((loop, channel))
        return loop, channel

    yield start
    for loop, channel in opened:
        channel.close()
        loop.recorder.close({})
        loop.driver.close()  # a daq driver's emulator child (realtime, SCHED_FIFO) ends here


def expected_refusal(rest, kind):
    """The words of the refusal a joint key must get, or None if it must be applied."""
    parts = rest.split(".")
    if parts[0] == "vmax":
        return "vmax cannot change while running"
    if parts[0] == "limits":
        return "limits cannot change while running"
    if parts[0] == "actuator":
        return "actuator cannot change while running"
    if parts[:2] == ["controller", "kind"]:
        return "kind cannot change while running"
    if parts[0] == "controller" and parts[1] in CONTROLLERS.builtins and parts[1] != kind:
        return f"runs the {kind} controller"
    if parts[:3] == ["controller", "rac", "p"]:
        return "p cannot change while running"
    if parts[0] == "controller" and parts[-1] == "output":  # the command interface
        return "no effect" if kind == "forward" else "command interface cannot change"
    if parts[0] in ("reference", "disturbance") and parts[1] == "kind":
        # the parser's own one-line error (the other kind's keys remain, or its own are
        # missing): a kind is changed with the whole table
        return "control channel: joints.joint1."
    return None


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_joint_key_is_applied_or_refused_in_one_line(live, case, tmp_path):
    config = CASES[case]()
    loop, channel = live(config)
    kind = config.joints[0].controller_kind
    joint_table = config.raw["joints"]["joint1"]
    walked = keys_read(lambda s: parse_joint("joint1", s, PERIOD), joint_table, "joints.joint1")
    # The running kind's own keys, read by its parser alone: each must take effect.
    own = keys_read(lambda s: CONTROLLERS.load(kind).parse(s, PERIOD), joint_table["controller"],
                    "joints.joint1.controller")
    assert own and set(own) <= set(walked)
    k, applied, refused = 0, [], []
    loop.tick(k)
    for key in sorted(walked):
        rest = key.removeprefix("joints.joint1.")
        # the value in use now (an earlier set may have moved a default, e.g. K0 = k1)
        now = keys_read(lambda s: parse_joint("joint1", s, PERIOD),
                        channel.config.raw["joints"]["joint1"], "joints.joint1")
        text = new_value(*now[key])
        before = loop.controllers[0].parameters()
        reply = request(channel.endpoint, {"op": "set", "key": key, "value": text})
        k += 1
        loop.tick(k)  # the run goes on, whatever the reply
        words = expected_refusal(rest, kind)
        if key.startswith("joints.joint1.controller.") and key not in own and words is None:
            words = "no effect on the running"  # e.g. K while pd runs: only rac's check reads it
        if words is not None:
            assert reply["ok"] is False and words in reply["error"], (key, text, reply)
            assert "\n" not in reply["error"] and len(reply["error"]) <= 400
            refused.append(key)
            continue
        assert reply["ok"] is True, (key, text, reply)
        applied.append(key)
        controller, settings = loop.controllers[0], channel.config.joints[0]
        if rest.startswith("controller."):
            cls = CONTROLLERS.load(kind)
            assert controller.parameters() != before, key
            assert controller.parameters() == tuple(cls.encode(settings.controller, PERIOD))
            assert controller.params == settings.controller
        else:
            target = rest.split(".")[0]
            signal = getattr(settings, target)
            assert (loop.references if target == "reference" else loop.disturbances)[0] \
                == signal
            t = k * PERIOD
            column = loop.columns.index(f"joint1.{target}")
            assert loop.last_row[column] == signal.value(t), key
        assert all(math.isfinite(v) for v in loop.last_row)
    assert request(channel.endpoint, {"op": "status"})["value"]["tick"] == k + 1
    assert channel.rejected == len(refused)
    assert not loop.changes
    loop.recorder.close({})
    events = read_log(tmp_path / "walk.rtlog").events
    sets = [e for e in events if e["event"] == "set"]
    requests = [e for e in events if e["event"] == "request"]
    assert [e["key"] for e in requests] == applied  # every applied key is in the log ...
    assert [e["change"] for e in sets] == [e["change"] for e in requests]  # ... and applied
    assert all(e["tick"] == r["tick"] for e, r in zip(sets, requests))  # at the next tick
    # The walk covered the joint's keys of every family.
    assert any(k.endswith(".vmax") for k in refused)
    assert any(".limits." in k for k in refused)
    assert any(k.startswith(f"joints.joint1.controller.{kind}.") or k in own for k in applied) \
        or kind == "forward"  # it has no parameter but its command interface
    assert any(".reference." in k for k in applied) and any(".disturbance." in k for k in applied)


SIGNALS = {
    "hold": '{kind = "hold", value = 0.3}',
    "step": '{kind = "step", time = 0.1, initial = 0.05, final = 0.4}',
    "steps": '{kind = "steps", times = [0.0, 0.2], values = [0.1, 0.2], initial = 0.05}',
    "ramp": '{kind = "ramp", slope = 0.1, start = 0.0, stop = 3.0, initial = 0.1}',
    "ramp_for_ever": '{kind = "ramp", slope = 0.1}',
    "sine": ('{kind = "sine", amplitude = 0.2, frequency = 0.5, phase = 0.1, offset = 0.1, '
             'start = 0.0}'),
    "cycloid": '{kind = "cycloid", distance = 0.5, duration = 2.0, start = 0.0, initial = 0.1}',
    "table": '{kind = "table", points = [[0.0, 0.1], [1.0, 0.3]], interpolation = "linear"}',
    "table_hold": '{kind = "table", points = [[0.0, 0.1], [1.0, 0.3]], interpolation = "hold"}',
}


@pytest.mark.parametrize("target", ["reference", "disturbance"])
def test_every_signal_kind_takes_over_at_the_next_tick(live, target):
    loop, channel = live(load_config(CONFIGS / "step.toml", OFFLINE))
    assert {s.split("_")[0] for s in SIGNALS} == {"hold", "step", "steps", "ramp", "sine",
                                                  "cycloid", "table"}
    column = loop.columns.index(f"joint1.{target}")
    for k, (name, text) in enumerate(SIGNALS.items()):
        loop.tick(2 * k)
        reply = request(channel.endpoint, {"op": "set", "key": f"joints.joint1.{target}",
                                           "value": text})
        assert reply["ok"], (name, reply)
        loop.tick(2 * k + 1)
        signal = getattr(channel.config.joints[0], target)
        assert loop.last_row[column] == signal.value((2 * k + 1) * PERIOD), name


def test_a_pd_gain_set_in_a_running_loop_changes_the_voltage_and_the_run_ends_normally(tmp_path):
    """``rtloop set joints.joint1.controller.pd.kp 20`` in a real run(): the PD regulator takes
    the new gain at a tick boundary, the voltage changes and the run ends normally."""
    # no disturbance: with kp 20 its 20 V step at 4 s would hold the joint 1 rad off, at its
    # limit, if the loop (in lockstep, as fast as it goes) got there before the stop
    config = step_config("pd", {"kp": 120.0, "kd": 0.5}, {"disturbance": None})
    config = parse_config({**config.raw, "run": {**config.raw["run"], "duration": 3600.0}},
                          config.file)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    loop.recorder = Recorder(tmp_path / "pd.rtlog", {"format": "rtloop-log",
                                                     "columns": loop.columns})
    loop.recorder.open()
    channel = ControlChannel(loop, f"ipc://{tmp_path}/control")
    channel.start()
    results = []
    runner = threading.Thread(target=lambda: results.append(loop.run()))
    runner.start()
    try:
        while loop.ticks_done < 5 and runner.is_alive():  # a change mid-run, not before tick 0
            runner.join(0.01)
        reply = request(channel.endpoint, {"op": "set", "key": "joints.joint1.controller.pd.kp",
                                           "value": "20"}, timeout_ms=5000)
        assert reply == {"ok": True, "value": 20}
        while not loop.controllers[0].kp == 20.0 and runner.is_alive():
            runner.join(0.01)
        applied_at = loop.ticks_done
        while loop.ticks_done < applied_at + 8 and runner.is_alive():  # rows after the change
            runner.join(0.01)
        assert request(channel.endpoint, {"op": "status"})["ok"]
    finally:
        request(channel.endpoint, {"op": "stop"})
        runner.join()
        channel.close()
    (result,) = results
    assert result.exit_code == ExitCode.INTERRUPTED, result.message
    log = read_log(tmp_path / "pd.rtlog")
    (applied,) = [e for e in log.events if e["event"] == "set"]
    assert applied["tick"] >= 5
    # From the tick of the change on, V = 20 (nu_d - q) - 0.5 q'.
    c = {n: log.columns.index(f"joint1.{n}") for n in ("reference", "position", "velocity",
                                                       "voltage_command")}
    rows = log.data[applied["tick"]:applied["tick"] + 5]
    assert len(rows) == 5
    for row in rows:
        expected = 20.0 * (row[c["reference"]] - row[c["position"]]) - 0.5 * row[c["velocity"]]
        assert row[c["voltage_command"]] == pytest.approx(expected)
    before = log.data[applied["tick"] - 1]
    assert before[c["voltage_command"]] == pytest.approx(
        120.0 * (before[c["reference"]] - before[c["position"]]) - 0.5 * before[c["velocity"]])


def test_keys_outside_joints_are_refused_with_the_reason():
    config = load_config(CONFIGS / "step.toml", OFFLINE)
    for key in ("run.period", "plant.kind", "driver.kind", "control.endpoint",
                "telemetry.enabled", "joints", "joints.joint1"):
        with pytest.raises(changes.ChangeRefused, match="only a joint.s keys can"):
            changes.prepare(config, key, "1")
