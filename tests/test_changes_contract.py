"""rtloop.core.changes, its contract to the letter: the exact one-line refusal of each key the
control channel refuses (and the boundaries where a refusal starts), the exact ``set`` and
``change_refused`` events the loop logs, the assembly of a change's records (its header's
bounds, parts out of order or of two changes), and the numeric form of a signal of one's own
(a plugin's, or a subclass of a built-in: never coded as the built-in)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest
from plugins import install, on_sys_path
from test_changes import make_loop

from rtloop.config.schema import load_config, parse_config
from rtloop.control import signals
from rtloop.core import changes
from rtloop.errors import ConfigError
from rtloop.settings.declare import setting
from rtloop.settings.registry import SIGNALS
from runs import CONFIGS, OFFLINE

STEP = load_config(CONFIGS / "step.toml", OFFLINE)
CT = load_config(CONFIGS / "two_link_computed_torque.toml", OFFLINE)  # a law across joints
RUNNING = "cannot change while running, only a joint's keys can (keys look like " \
          "joints.<name>.<key>, joints are {}; the run, plant and driver are fixed at start)"
NOT_BUILT_IN = "is not a built-in kind: the control channel never loads code (a plugin's " \
               "kind or an import path is set in the config file)"
BY_FILE = "through the control channel goes by value (points = [[t, v], ...]), never by " \
          "file (files are read only from a config file)"
KEY_CHARS = "a key is dotted names of letters, digits, '_' and '-'"
POINTS_1025 = ", ".join(f"[{i}, 0]" for i in range(1025))
LONG = "a" * 73  # "run." + LONG is 77 characters


def safe_id(text):
    """A test id that names the case and goes through a command line as is (mutmut's)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)[:40]


def refusal(config, key, value):
    with pytest.raises((changes.ChangeRefused, ConfigError)) as info:
        changes.prepare(config, key, value)
    return type(info.value), str(info.value)


REFUSED = changes.ChangeRefused
REFUSALS = [
    # the keys outside a joint, and their printing (escaped, cut at 80 characters)
    (STEP, "run.duration", "1", REFUSED, "run.duration: " + RUNNING.format("joint1")),
    (STEP, "joints", "1", REFUSED, "joints: " + RUNNING.format("joint1")),
    (STEP, "joints.joint1", "1", REFUSED, "joints.joint1: " + RUNNING.format("joint1")),
    (STEP, "joints.joint2.reference", "1", REFUSED,
     "joints.joint2.reference: " + RUNNING.format("joint1")),
    (STEP, "foo.joint1.reference", "1", REFUSED,
     "foo.joint1.reference: " + RUNNING.format("joint1")),
    (CT, "run.x", "1", REFUSED, "run.x: " + RUNNING.format("shoulder, elbow")),
    (STEP, 5, "1", REFUSED, "5: " + RUNNING.format("joint1")),
    (STEP, "run.é", "1", REFUSED, "run.é: " + RUNNING.format("joint1")),
    (STEP, "run.a\\b", "1", REFUSED, "run.a\\b: " + RUNNING.format("joint1")),
    (STEP, "run.a\x01", "1", REFUSED, "run.a\\x01: " + RUNNING.format("joint1")),
    (STEP, "run." + LONG + "bbb", "1", REFUSED,  # 80 characters: whole
     "run." + LONG + "bbb: " + RUNNING.format("joint1")),
    (STEP, "run." + LONG + "bbbb", "1", REFUSED,  # 81: cut to 77 and "..."
     "run." + LONG + "...: " + RUNNING.format("joint1")),
    # the key's own form
    (STEP, "joints.joint1.re ference", "1", REFUSED, f"joints.joint1.re ference: {KEY_CHARS}"),
    (STEP, "joints.joint1.a\x01", "1", REFUSED, f"joints.joint1.a\\x01: {KEY_CHARS}"),
    (STEP, "joints.joint1.controller.a:B.x", "3.0", REFUSED,
     f"joints.joint1.controller.a:B.x: {KEY_CHARS}"),
    (STEP, "joints.joint1." + "a." * 30 + "b", "1", REFUSED,  # 32 dots: 33 parts
     "joints.joint1." + "a." * 30 + "b: a key of more than 32 parts"),
    (STEP, "joints.joint1." + "a." * 29 + "b", "1", ConfigError,  # 32 parts: read, unknown
     "control channel: joints.joint1." + "a." * 29 + "b: unknown key (a joint's keys that "
     "change while running: controller.*, reference, disturbance)"),
    # the value's form
    (STEP, "joints.joint1.reference", 5, REFUSED,
     "joints.joint1.reference: the value must be TOML text of at most 65536 characters"),
    (STEP, "joints.joint1.reference", "x" * (64 * 1024 + 1), REFUSED,
     "joints.joint1.reference: the value must be TOML text of at most 65536 characters"),
    (STEP, "joints.joint1.reference", "[" * 5000 + "]" * 5000, ConfigError,
     "control channel (--set): joints.joint1.reference: nested deeper than 32 tables or "
     "arrays: not a config"),
    (STEP, "joints.joint1.reference.final", '"x"', ConfigError,
     "control channel: joints.joint1.reference.final: must be a number (got a string 'x')"),
    (STEP, "joints.joint1.controller", "{K = [64.0, 16.0]}", ConfigError,
     "control channel: joints.joint1.controller.kind: missing (required)"),
    # what is fixed at start
    (STEP, "joints.joint1.vmax", "10.0", REFUSED, "joints.joint1.vmax: vmax cannot change "
     "while running (it is checked against what the hardware can apply at start)"),
    (STEP, "joints.joint1.limits.position", "1.0", REFUSED,
     "joints.joint1.limits.position: limits cannot change while running"),
    (STEP, "joints.joint1.actuator.max", "1.0", REFUSED, "joints.joint1.actuator.max: the "
     "actuator cannot change while running (its command interface and bound are checked "
     "against the controller, the driver and the hardware at start)"),
    (STEP, "joints.joint1.plant", "1", ConfigError, "control channel: joints.joint1.plant: "
     "unknown key (a joint's keys that change while running: controller.*, reference, "
     "disturbance)"),
    # a joint's controller
    (STEP, "joints.joint1.controller.kind", '"pid"', REFUSED,
     "joints.joint1.controller.kind: the controller kind cannot change while running"),
    (STEP, "joints.joint1.controller.kind", '"rac"', REFUSED,  # even to the same kind
     "joints.joint1.controller.kind: the controller kind cannot change while running"),
    (STEP, "joints.joint1.controller", '{kind = "pid"}', REFUSED,
     "joints.joint1.controller: the controller kind cannot change while running"),
    (STEP, "joints.joint1.controller.pid.kp", "3.0", REFUSED,
     "joints.joint1.controller.pid.kp: this joint runs the rac controller; the pid table "
     "would have no effect, it cannot change while running"),
    (STEP, "joints.joint1.controller.pid", "{kp = 3.0}", REFUSED,
     "joints.joint1.controller.pid: this joint runs the rac controller; the pid table "
     "would have no effect, it cannot change while running"),
    (STEP, "joints.joint1.controller.rac.p", "2", REFUSED, "joints.joint1.controller.rac.p: "
     "p cannot change while running (the RAC's order sizes its state and the logged signals)"),
    (STEP, "joints.joint1.controller.K", "[64.0, 16.0]", REFUSED,
     "joints.joint1.controller.K: no effect on the running rac controller (a key it does not "
     "use, or the value already in use)"),
    # a joint's signals
    (STEP, "joints.joint1.reference", '{kind = "square"}', REFUSED,
     f"joints.joint1.reference: a reference of kind square {NOT_BUILT_IN}"),
    (STEP, "joints.joint1.reference.kind", '"a.b:C"', REFUSED,
     f"joints.joint1.reference.kind: a reference of kind a.b:C {NOT_BUILT_IN}"),
    (STEP, "joints.joint1.disturbance", '{kind = "sq\\u0001"}', REFUSED,
     f"joints.joint1.disturbance: a disturbance of kind sq\\x01 {NOT_BUILT_IN}"),
    (STEP, "joints.joint1.reference", '{kind = "table", file = "x.csv"}', REFUSED,
     f"joints.joint1.reference: a table reference {BY_FILE}"),
    (STEP, "joints.joint1.disturbance.file", '"x.csv"', REFUSED,
     f"joints.joint1.disturbance.file: a table disturbance {BY_FILE}"),
    (STEP, "joints.joint1.disturbance", f'{{kind = "table", points = [{POINTS_1025}]}}', REFUSED,
     "joints.joint1.disturbance: at most 1024 points through the control channel (got 1025)"),
    (STEP, "joints.joint1.reference", '{kind = "step", time = 0.0, initial = 0.0, final = 1.0}',
     REFUSED, "joints.joint1.reference: no effect (the reference already in use)"),
    (STEP, "joints.joint1.reference", '{kind = "hold", value = 2.5}', REFUSED,
     "joints.joint1.reference: ranges over [2.5, 2.5] rad, beyond the position limit +-2 rad "
     "(joints.joint1.limits.position)"),
    (STEP, "joints.joint1.reference", '{kind = "hold", value = -2.000001}', REFUSED,
     "joints.joint1.reference: ranges over [-2, -2] rad, beyond the position limit +-2 rad "
     "(joints.joint1.limits.position)"),
    # the law across joints
    (CT, "joints.elbow.controller.pid.kp", "3", REFUSED,
     "joints.elbow.controller.pid.kp: the law across every joint ([controller], "
     "computed_torque) drives this joint: its keys are controller.computed_torque.*"),
    (CT, "controller.kind", '"rac"', REFUSED,
     "controller.kind: the controller kind cannot change while running"),
    (CT, "controller.kind.x", "1", REFUSED,
     "controller.kind.x: the controller kind cannot change while running"),
    (CT, "controller.rac.p", "2", REFUSED, "controller.rac.p: the rig runs the computed_torque "
     "controller; only its keys (controller.computed_torque.*) change while running"),
    (CT, "controller", "1", REFUSED, "controller: the rig runs the computed_torque "
     "controller; only its keys (controller.computed_torque.*) change while running"),
    (CT, "controller.computed_torque", "1", REFUSED, "controller.computed_torque: the rig runs "
     "the computed_torque controller; only its keys (controller.computed_torque.*) change "
     "while running"),
    (CT, "controller.computed_torque.a b", "1", REFUSED,
     f"controller.computed_torque.a b: {KEY_CHARS}"),
    (CT, "controller." + "a." * 40 + "b", "1", REFUSED,
     ("controller." + "a." * 40)[:77] + "...: a key of more than 32 parts"),
    (CT, "controller.computed_torque.kp", 5, REFUSED, "controller.computed_torque.kp: the "
     "value must be TOML text of at most 65536 characters"),
    (CT, "controller.computed_torque.kp", "x" * (64 * 1024 + 1), REFUSED,
     "controller.computed_torque.kp: the value must be TOML text of at most 65536 characters"),
    (CT, "controller.computed_torque.kp", "[" * 5000, ConfigError,
     "control channel (--set): controller.computed_torque.kp: nested deeper than 32 tables or "
     "arrays: not a config"),
    (CT, "controller.computed_torque.kp", '"x"', ConfigError,
     "control channel: controller.computed_torque.kp: must be an array of numbers (got a "
     "string)"),
    (CT, "controller.computed_torque.output", '"torque"', REFUSED,
     "controller.computed_torque.output: its command interface cannot change while running"),
    (CT, "controller.computed_torque.kp", "[900.0, 900.0]", REFUSED,
     "controller.computed_torque.kp: no effect (the value already in use)"),
    (STEP, "controller.computed_torque.kp", "[1.0]", REFUSED, "controller.computed_torque.kp: "
     "this run has no law across joints; a joint's controller keys are "
     "joints.<name>.controller.*"),
    (STEP, "controller.\x01" + "a" * 80, "[1.0]", REFUSED, "controller.\\x01" + "a" * 62
     + "...: this run has no law across joints; a joint's controller keys are "
     "joints.<name>.controller.*"),
]


@pytest.mark.parametrize("config, key, value, error, message", REFUSALS,
                         ids=[safe_id(f"{i}-{r[1]}") for i, r in enumerate(REFUSALS)])
def test_each_refusal_is_its_own_exact_line(config, key, value, error, message):
    assert refusal(config, key, value) == (error, message)


def test_at_the_bounds_a_change_is_prepared():
    """The longest value text (a joint's, the law's), a reference at the position limit."""
    value = '{kind = "hold", value = -2.0}'
    records, config = changes.prepare(STEP, "joints.joint1.reference",
                                      value + " " * (64 * 1024 - len(value)))
    assert config.joints[0].reference == signals.Hold(-2.0)
    assert len(records) == 1 and records[0][changes.LENGTH] == 2.0
    value = "[1500.0, 1400.0]"
    records, config = changes.prepare(CT, "controller.computed_torque.kp",
                                      value + " " * (64 * 1024 - len(value)))
    assert config.controller.kp == (1500.0, 1400.0)
    assert int(records[0][changes.TARGET]) == changes.RIG_CONTROLLER


def _header(record):
    return [int(x) for x in record[:changes.HEADER_FLOATS]]


def test_a_joint_change_is_its_records_and_the_config_after_it():
    records, config = changes.prepare(CT, "joints.elbow.reference",
                                      '{kind = "hold", value = 0.1}')
    assert len(records) == 1
    hold = list(SIGNALS.builtins).index("hold")
    target, joint, change, part, parts, length = _header(records[0])
    assert (target, joint, part, parts, length) == (changes.REFERENCE, 1, 0, 1, 2)
    assert change >= 1
    assert records[0][6:8].tolist() == [float(hold), 0.1] and not records[0][8:].any()
    assert config.joints[1].reference == signals.Hold(0.1)
    assert config.joints[0].reference == CT.joints[0].reference
    assert config.raw["joints"]["elbow"]["reference"] == {"kind": "hold", "value": 0.1}
    again, _ = changes.prepare(config, "joints.elbow.reference", '{kind = "hold", value = 0.2}')
    assert int(again[0][changes.CHANGE]) == change + 1  # numbered from 1 in this process


def test_a_change_of_the_law_across_joints_is_applied_whole_with_its_state():
    loop = make_loop(CT)
    for k in range(3):
        loop.tick(k)
    records, config = changes.prepare(loop.config, "controller.computed_torque.kp",
                                      "[1500.0, 1400.0]")
    assert config.controller.kp == (1500.0, 1400.0)
    assert config.controller_kind == "computed_torque"
    assert config.raw["controller"]["computed_torque"]["kp"] == [1500.0, 1400.0]
    assert config.joints == CT.joints
    target, joint, change, part, parts, length = _header(records[0])
    assert (target, joint, part, parts) == (changes.RIG_CONTROLLER, 0, 0, len(records))
    assert length == len(loop.rig_controller.parameters())
    for record in records:
        changes.apply(loop, record, 3)
    assert loop.rig_controller.kp == [1500.0, 1400.0]
    assert loop.recorder.events == [{"event": "set", "tick": 3, "t": 3 * CT.run.period,
                                     "change": change, "joint": None, "target": "controller"}]
    # a reference of a joint under that law changes as any other
    records, config = changes.prepare(config, "joints.elbow.disturbance",
                                      '{kind = "hold", value = 0.5}')
    changes.apply(loop, records[0], 4)
    assert loop.disturbances[1] == signals.Hold(0.5)
    assert loop.recorder.events[-1] == {"event": "set", "tick": 4, "t": 4 * CT.run.period,
                                        "change": int(records[0][changes.CHANGE]),
                                        "joint": "elbow", "target": "disturbance"}


def test_each_set_logs_its_exact_event():
    loop = make_loop()
    loop.tick(0)
    config = loop.config
    for k, (key, value, target) in enumerate([
            ("joints.joint1.controller.K", "[80.0, 18.0]", "controller"),
            ("joints.joint1.reference", '{kind = "hold", value = 0.5}', "reference"),
            ("joints.joint1.disturbance", '{kind = "hold", value = 1.5}', "disturbance")], 7):
        records, config = changes.prepare(config, key, value)
        changes.apply(loop, records[0], k)
        assert loop.recorder.events[-1] == {
            "event": "set", "tick": k, "t": k * STEP.run.period,
            "change": int(records[0][changes.CHANGE]), "joint": "joint1", "target": target}
    assert loop.controllers[0].gains.k1 == 80.0
    assert (loop.references[0], loop.disturbances[0]) == (signals.Hold(0.5), signals.Hold(1.5))


def record(target=changes.REFERENCE, joint=0, change=5, part=0, parts=1, length=2,
           payload=(0.0, 0.25), floats=changes.CHANGE_FLOATS):
    r = np.zeros(floats)
    head = (target, joint, change, part, parts, length)[:floats]
    r[:len(head)] = head
    if floats > changes.HEADER_FLOATS:
        r[changes.HEADER_FLOATS:changes.HEADER_FLOATS + len(payload)] = payload
    return r


def refused_event(loop, r, k=3):
    """The one event of applying ``r``, a record refused, and that nothing changed."""
    before = (list(loop.references), list(loop.disturbances), loop.controllers[0].parameters()
              if loop.controllers else None)
    n = len(loop.recorder.events)
    changes.apply(loop, r, k)
    assert (list(loop.references), list(loop.disturbances), loop.controllers[0].parameters()
            if loop.controllers else None) == before
    (event,) = loop.recorder.events[n:]
    assert event.pop("event") == "change_refused"
    assert (event.pop("tick"), event.pop("t")) == (k, k * loop.period)
    return event


@pytest.mark.parametrize("r, message", [
    (record(floats=127), "a change record has 128 floats (got 127)"),
    (record(target=np.inf), "target: inf is not an integer in 0..4"),
    (record(target=np.nan), "target: nan is not an integer in 0..4"),
    (record(target=5), "target: 5.0 is not an integer in 0..4"),
    (record(target=0), "target 0 is not one of [1, 2, 3, 4]"),
    (record(target=1.5), "target: 1.5 is not an integer in 0..4"),
    (record(joint=65536), "joint: 65536.0 is not an integer in 0..65535"),
    (record(joint=-1), "joint: -1.0 is not an integer in 0..65535"),
    (record(change=2 ** 53), "change: 9007199254740992.0 is not an integer in 0..9007199254740991"),
    (record(parts=18), "parts: 18.0 is not an integer in 0..17"),
    (record(parts=0), "part: 0.0 is not an integer in 0..-1"),
    (record(part=1, parts=1), "part: 1.0 is not an integer in 0..0"),
    (record(length=123), "length: 123.0 is not an integer in 0..122"),
    (record(parts=17, length=2057), "length: 2057.0 is not an integer in 0..2056"),
    (record(part=1, parts=2), "change 5: part 1 of 2 out of order"),
    (record(joint=1), "joint 1: the run has 1 joint(s)"),
    (record(target=changes.RIG_CONTROLLER), "the run has no law across joints"),
    (record(payload=(99.0, 0.5)), "signal kind: 99.0 is not an integer in 0..6"),
    (record(payload=(0.0, np.nan)), "a hold signal's numbers must not be NaN"),
    (record(payload=(-1.0, 0.5)), "a plugin signal's numbers, but no plugin signal runs there"),
    (record(length=0), "a signal needs numbers"),
], ids=lambda x: safe_id(x) if isinstance(x, str) else None)
def test_a_record_that_does_not_fit_is_refused_with_its_reason(r, message):
    loop = make_loop()
    event = refused_event(loop, r)
    assert event["message"] == message
    assert loop.change_assembly.header is None  # nothing half-assembled is kept


@pytest.mark.parametrize("number, known", [
    (1, True), (200, True), (2 ** 53 - 1, True), (0, False), (-1, False), (0.5, False),
    (2 ** 53, False), (3.0 ** 40, False), (np.nan, False), (np.inf, False)])
def test_a_refused_change_is_named_when_its_number_can_be_one(number, known):
    loop = make_loop()
    event = refused_event(loop, record(target=9, change=number))
    assert event == ({"message": "target: 9.0 is not an integer in 0..4", "change": int(number)}
                     if known else {"message": "target: 9.0 is not an integer in 0..4"})


@pytest.mark.parametrize("floats", [0, 1, 2])
def test_a_record_too_short_for_a_number_is_refused_without_one(floats):
    loop = make_loop()
    event = refused_event(loop, record(change=7, floats=floats))
    assert event == {"message": f"a change record has 128 floats (got {floats})"}


def test_a_short_record_with_a_number_is_refused_naming_it():
    loop = make_loop()
    for floats in (3, 4):
        event = refused_event(loop, record(change=7, floats=floats))
        assert event == {"message": f"a change record has 128 floats (got {floats})",
                         "change": 7}


def test_a_joint_controller_change_on_a_rig_law_is_refused():
    loop = make_loop(CT)
    assert loop.controllers == []
    event = refused_event(loop, record(target=changes.CONTROLLER))
    assert event == {"message": "joint 0 has no controller of its own", "change": 5}
    event = refused_event(loop, record(target=changes.REFERENCE, joint=2))
    assert event == {"message": "joint 2: the run has 2 joint(s)", "change": 5}


def test_the_assembly_takes_parts_in_order_of_one_change_only():
    payload = np.arange(300, dtype=np.float64) + 0.5
    records = changes.encode_records(changes.REFERENCE, 3, payload.tolist())
    assert [_header(r)[3:] for r in records] == [[0, 3, 300], [1, 3, 300], [2, 3, 300]]
    assert {tuple(_header(r)[:3]) for r in records} == {(changes.REFERENCE, 3,
                                                          _header(records[0])[2])}
    a = changes.ChangeAssembly()
    assert (a.header, a.next_part) == (None, 0)
    assert a.add(records[0]) is None and a.add(records[1]) is None
    assert a.header == (changes.REFERENCE, 3, _header(records[0])[2]) and a.next_part == 2
    assert a.add(records[2]).tolist() == payload.tolist()
    assert a.header is None
    # a part again, or skipped, drops the change; its first part starts it anew
    for order in ([0, 2], [1], [0, 1, 1], [2]):
        a = changes.ChangeAssembly()
        with pytest.raises(ValueError, match=r"^change \d+: part \d of 3 out of order$"):
            for i in order:
                assert a.add(records[i]) is None
        assert a.header is None
    a = changes.ChangeAssembly()
    a.add(records[0])
    assert a.add(records[0]) is None  # a first part restarts the change
    assert a.add(records[1]) is None and len(a.add(records[2])) == 300
    # the next part of another change, another joint or another target does not continue it
    for field in (changes.TARGET, changes.JOINT, changes.CHANGE):
        a = changes.ChangeAssembly()
        a.add(records[0])
        other = records[1].copy()
        other[field] += 1  # the disturbance, joint 4, the next change
        with pytest.raises(ValueError, match="part 1 of 3 out of order"):
            a.add(other)
        assert a.header is None
        with pytest.raises(ValueError, match="part 2 of 3 out of order"):
            a.add(records[2])  # the dropped change does not resume


def test_a_record_of_the_most_numbers_its_parts_carry():
    a = changes.ChangeAssembly()
    full = record(length=changes.PAYLOAD_FLOATS, payload=[0.0] + [0.5] * 121)
    assert a.add(full).tolist() == [0.0] + [0.5] * 121
    last = changes.MAX_PAYLOAD // changes.PAYLOAD_FLOATS + 1  # 17 parts: 2074 >= 2056 numbers
    records = [record(part=i, parts=last, length=changes.MAX_PAYLOAD, payload=[float(i)] * 122)
               for i in range(last)]
    out = [a.add(r) for r in records]
    assert out[:-1] == [None] * (last - 1)
    assert len(out[-1]) == changes.MAX_PAYLOAD
    assert out[-1][-1] == float(last - 1)


def test_the_joint_and_change_of_a_part_are_their_own_fields():
    a = changes.ChangeAssembly()
    assert a.add(record(joint=3, change=9, parts=2, length=130)) is None
    assert a.header == (changes.REFERENCE, 3, 9)
    with pytest.raises(ValueError, match="out of order"):
        a.add(record(joint=4, change=9, part=1, parts=2, length=130))


class LabHold(signals.Hold):
    """A hold of one's own: a subclass of the built-in of the same kind name."""


def test_a_signal_of_one_own_is_coded_as_a_plugin_and_decoded_as_the_running_one():
    assert changes.encode_signal(LabHold(0.3)) == [changes.PLUGIN_SIGNAL, 0.3]
    assert changes.encode_signal(signals.Hold(0.3)) == [0.0, 0.3]
    hold = signals.Hold(0.0)
    assert changes.decode_signal([0.0, -1.0]) == signals.Hold(-1.0)  # -1 as a value is a value
    decoded = changes.decode_signal([changes.PLUGIN_SIGNAL, 0.4], LabHold(0.1))
    assert type(decoded) is LabHold and decoded == LabHold(0.4)
    for current in (None, hold):
        with pytest.raises(ValueError) as info:
            changes.decode_signal([changes.PLUGIN_SIGNAL, 0.4], current)
        assert str(info.value) == "a plugin signal's numbers, but no plugin signal runs there"
    with pytest.raises(ValueError) as info:
        changes.decode_signal([-1.0])
    assert str(info.value) == "a plugin signal's numbers, but no plugin signal runs there"
    with pytest.raises(ValueError) as info:
        changes.decode_signal([7.0, 1.0])
    assert str(info.value) == "signal kind: 7.0 is not an integer in 0..6"


@pytest.mark.parametrize("target", ["references", "disturbances"])
def test_the_loop_decodes_a_plugin_signal_as_the_one_running_there(target):
    loop = make_loop()
    getattr(loop, target)[0] = LabHold(0.1)
    code = changes.REFERENCE if target == "references" else changes.DISTURBANCE
    (r,) = changes.encode_records(code, 0, [changes.PLUGIN_SIGNAL, 0.4])
    changes.apply(loop, r, 2)
    assert getattr(loop, target)[0] == LabHold(0.4) and type(getattr(loop, target)[0]) is LabHold
    assert loop.recorder.events[-1]["event"] == "set"


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    return install(tmp_path_factory.mktemp("plugins"))


def test_a_plugin_signal_keeps_its_kind_and_changes_its_numbers(plugin_site):
    with on_sys_path(plugin_site):
        config = load_config(CONFIGS / "step.toml", [
            *OFFLINE, 'joints.joint1.reference={kind = "square", amplitude = 0.5}',
            'joints.joint1.disturbance={kind = "square", amplitude = 1.0, period = 2.0}'])
        loop = make_loop(config)
        loop.tick(0)
        square = type(loop.references[0])
        for k, (key, value, target) in enumerate([
                ("joints.joint1.reference.amplitude", "0.25", "references"),
                ("joints.joint1.disturbance", '{kind = "square", amplitude = 2.0}',
                 "disturbances")], 1):
            records, config = changes.prepare(config, key, value)
            assert records[0][changes.HEADER_FLOATS] == changes.PLUGIN_SIGNAL
            changes.apply(loop, records[0], k)
            assert type(getattr(loop, target)[0]) is square
        assert loop.references[0] == square(0.25, 1.0, 0.0)
        assert loop.disturbances[0] == square(2.0, 1.0, 0.0)
        assert [e["event"] for e in loop.recorder.events] == ["set", "set"]
        # a built-in may replace it; another plugin kind may not
        assert refusal(config, "joints.joint1.reference.kind", '"nope"') == (
            REFUSED, f"joints.joint1.reference.kind: a reference of kind nope {NOT_BUILT_IN}")
        records, _ = changes.prepare(config, "joints.joint1.reference",
                                     '{kind = "hold", value = 0.5}')
        assert records[0][changes.HEADER_FLOATS] == list(SIGNALS.builtins).index("hold")


def test_a_signal_a_joint_has_none_of_may_be_set():
    """A joint whose config file has no disturbance: one may be set while running."""
    config = load_config(CONFIGS / "step.toml", OFFLINE)
    raw = {**config.raw, "joints": {"joint1": {
        k: v for k, v in config.raw["joints"]["joint1"].items() if k != "disturbance"}}}
    bare = parse_config(raw, str(CONFIGS / "step.toml"))
    records, after = changes.prepare(bare, "joints.joint1.disturbance",
                                     '{kind = "hold", value = 0.5}')
    assert after.joints[0].disturbance == signals.Hold(0.5)


@dataclass(frozen=True)
class Strict(signals.Signal):
    """A signal of one's own whose numbers are checked more strictly than its keys."""

    level: float = setting(0.0, "the constant value")
    kind: ClassVar[str] = "strict"

    def value(self, t):
        return self.level

    def bounds(self, horizon=math.inf):
        return self.level, self.level

    def encode(self):
        return [self.level]

    @classmethod
    def decode(cls, numbers):
        if len(numbers) != 1 or not abs(numbers[0]) <= 1.0:
            raise ValueError("a strict signal's level is within +-1")
        return cls(numbers[0])


def test_numbers_the_loop_would_refuse_are_refused_when_prepared():
    config = load_config(CONFIGS / "step.toml", [
        *OFFLINE, f'joints.joint1.disturbance={{kind = "{__name__}:Strict", level = 0.5}}'])
    loop = make_loop(config)
    assert type(loop.disturbances[0]) is Strict
    assert refusal(config, "joints.joint1.disturbance.level", "2.0") == (
        REFUSED, "joints.joint1.disturbance.level: a strict signal's level is within +-1")
    records, config = changes.prepare(config, "joints.joint1.disturbance.level", "-1.0")
    assert records[0][changes.HEADER_FLOATS:changes.HEADER_FLOATS + 2].tolist() == [
        changes.PLUGIN_SIGNAL, -1.0]
    changes.apply(loop, records[0], 1)
    assert loop.disturbances[0] == Strict(-1.0) == config.joints[0].disturbance
