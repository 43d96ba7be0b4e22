"""Run-time changes as validated plain numbers: prepared outside the loop, applied inside it.

A ``set`` of the control channel becomes one or more fixed-length float64 records:

- :func:`prepare` (outside the loop process, or at least off its thread): parses the TOML value
  (:func:`rtloop.settings.declare.apply_overrides`, the ``--set`` path), validates it with the
  config's own parser (the same bounds, the same one-line errors), does the design work (scipy: the
  reference model's and the aleph chain's ZOH) and encodes the result as records, or refuses in one
  line (:class:`ChangeRefused`, :class:`rtloop.errors.ConfigError`);
- :func:`apply` (inside the loop, at a tick boundary): plain numbers only. A controller loads its
  new numeric form and keeps its state (:meth:`rtloop.control.base.Controller.load_parameters`);
  a reference or disturbance is rebuilt from its numbers. The loop logs a ``set`` event.

What can change while running: a joint's controller parameters (gains, adaptation, filters,
modes), its reference and its disturbance; the parameters of a law across joints
(``controller.<kind>.*``: gains, its model of the arm), loaded at one tick boundary, the state
kept. What cannot, refused with the reason: ``vmax``, ``limits.*`` and ``actuator.*`` (the
safety envelope and the start-up checks), a controller's kind, its command interface and the
RAC's order p (they size the logged signals), another kind's table or a key the running kind
does not read (no effect), anything else outside ``joints.*``. A ``table`` signal goes by
value (``points``, at most :data:`MAX_TABLE_POINTS` of them), never by file. A change never
loads code: a reference or disturbance may become another built-in kind, but a plugin's kind or
an import path is set in the config file only (a plugin signal's own keys may change), and no
kind the run has not loaded is ever imported (:func:`rtloop.settings.registry.no_new_code`).

A record (:data:`CHANGE_FLOATS` floats) is a header then a slice of the change's payload::

    [target, joint, change, part, parts, length, payload[part * PAYLOAD_FLOATS:...], 0...]

``target`` is :data:`CONTROLLER`, :data:`REFERENCE`, :data:`DISTURBANCE` or
:data:`RIG_CONTROLLER` (the law across joints; its ``joint`` is 0); ``change`` numbers
the changes of the preparing process from 1; a change spans ``parts`` records in order and is
applied when its last part arrives, all at once (:class:`ChangeAssembly`). A record that does not
fit (a damaged or out-of-order one) changes nothing: the loop logs ``change_refused`` and runs on.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import replace
from typing import Any

import numpy as np

from rtloop.config.schema import Config
from rtloop.control import parse_controller, parse_rig_controller, signals
from rtloop.errors import ConfigError
from rtloop.settings.declare import Section, apply_overrides
from rtloop.settings.registry import CONTROLLERS, SIGNALS, no_new_code

CHANGE_FLOATS = 128  # one record, float64
TARGET, JOINT, CHANGE, PART, PARTS, LENGTH = range(6)  # the header's fields
HEADER_FLOATS = 6
PAYLOAD_FLOATS = CHANGE_FLOATS - HEADER_FLOATS
MAX_TABLE_POINTS = 1024  # a table signal through the channel, by value
MAX_PAYLOAD = 2 * MAX_TABLE_POINTS + 8  # floats of one change (a RAC of p = 8 needs 132)
MAX_VALUE_TEXT = 64 * 1024
MAX_KEY_PARTS = 32

CONTROLLER, REFERENCE, DISTURBANCE, RIG_CONTROLLER = 1, 2, 3, 4
TARGETS = {"controller": CONTROLLER, "reference": REFERENCE, "disturbance": DISTURBANCE}
TARGET_NAMES = {**{code: name for name, code in TARGETS.items()}, RIG_CONTROLLER: "controller"}
SOURCE = "control channel"  # the "file" of a change's ConfigError

_change_ids = itertools.count(1)
_KEY_PART = re.compile(r"[A-Za-z0-9_-]{1,64}")


class ChangeRefused(ValueError):
    """A run-time change that is refused; the message is one line and says why."""


# ---------------------------------------------------------------------------- outside the loop


def prepare(config: Config, key: str, value_text: str) -> tuple[list[np.ndarray], Config]:
    """Validate ``key = value_text`` against ``config`` and encode it as change records.

    Returns the records and the config with the change made (the next ``prepare`` builds on
    it). Raises :class:`ChangeRefused` or ConfigError (one line) for anything refused. No kind
    the run has not loaded is imported meanwhile.
    """
    with no_new_code():
        if isinstance(key, str) and key.split(".", 1)[0] == "controller":
            return _prepare_rig_controller(config, key, value_text)
        return _prepare(config, key, value_text)


def _prepare(config: Config, key: str, value_text: str) -> tuple[list[np.ndarray], Config]:
    j, name, rest = _joint_key(config, key)
    old = config.joints[j]
    target = rest.split(".", 1)[0]
    if not isinstance(value_text, str) or len(value_text) > MAX_VALUE_TEXT:
        raise ChangeRefused(f"{key}: the value must be TOML text of at most "
                            f"{MAX_VALUE_TEXT} characters")
    try:  # the value first (its nesting bounded), then what it may change
        tables = apply_overrides({"joints": {name: config.raw["joints"][name]}},
                                 [f"{key}={value_text}"], SOURCE)
    except RecursionError:
        raise ChangeRefused(f"{key}: the value is nested too deep") from None
    if target == "controller" and config.controller_kind is not None:
        raise ChangeRefused(f"{key}: the law across every joint ([controller], "
                            f"{config.controller_kind}) drives this joint: its keys are "
                            f"controller.{config.controller_kind}.*")
    _refuse_fixed(key, rest, old.controller_kind or "")
    if target not in TARGETS:
        raise ConfigError(SOURCE, key, "unknown key (a joint's keys that change while running: "
                                       "controller.*, reference, disturbance)")
    table = tables["joints"][name]
    _refuse_new_kind(key, target, table.get(target), config.raw["joints"][name].get(target),
                     old.controller_kind)
    joint = Section(table, SOURCE, f"joints.{name}")
    period = config.run.period
    if target == "controller":
        kind, params = parse_controller(joint.section("controller", required=True), period)
        cls = CONTROLLERS.load(kind)
        reason = cls.structure_change(old.controller, params)
        if reason:
            raise ChangeRefused(f"{key}: {reason}")
        if params == old.controller:  # e.g. K while a pd runs: read by the rac table's check
            raise ChangeRefused(f"{key}: no effect on the running {kind} controller (a key it "
                                "does not use, or the value already in use)")
        payload = cls.encode(params, period)
        new_joint = replace(old, controller=params)
    else:
        _refuse_signal_by_file(key, table.get(target), target)
        signal = signals.parse_signal(joint.section(target, required=True))
        if signal == getattr(old, target):
            raise ChangeRefused(f"{key}: no effect (the {target} already in use)")
        if target == "reference" and old.position_limit is not None:  # as at start (config.py)
            lo, hi = signal.bounds(config.run.duration)
            if lo < -old.position_limit or hi > old.position_limit:
                raise ChangeRefused(f"{key}: ranges over [{lo:g}, {hi:g}] rad, beyond the "
                                    f"position limit +-{old.position_limit:g} rad "
                                    f"(joints.{name}.limits.position)")
        payload = encode_signal(signal)
        try:  # what the loop will check, checked here first
            decode_signal(payload, getattr(old, target))
        except ValueError as exc:
            raise ChangeRefused(f"{key}: {exc}") from None
        new_joint = replace(old, reference=signal) if target == "reference" \
            else replace(old, disturbance=signal)
    if len(payload) > MAX_PAYLOAD:
        raise ChangeRefused(f"{key}: {len(payload)} numbers, at most {MAX_PAYLOAD} can change "
                            "at once")
    joints_raw = {**config.raw["joints"], name: table}
    joints = list(config.joints)
    joints[j] = new_joint
    updated = replace(config, raw={**config.raw, "joints": joints_raw}, joints=joints)
    return encode_records(TARGETS[target], j, payload), updated


def _prepare_rig_controller(config: Config, key: str,
                            value_text: str) -> tuple[list[np.ndarray], Config]:
    """:func:`prepare` for a key of the law across joints, ``controller.<kind>.*``."""
    kind = config.controller_kind
    if kind is None:
        raise ChangeRefused(f"{_printable(key)}: this run has no law across joints; a joint's "
                            "controller keys are joints.<name>.controller.*")
    _check_key(key)
    if not isinstance(value_text, str) or len(value_text) > MAX_VALUE_TEXT:
        raise ChangeRefused(f"{key}: the value must be TOML text of at most "
                            f"{MAX_VALUE_TEXT} characters")
    parts = key.split(".")
    if len(parts) < 3 or parts[1] != kind:
        what = "the controller kind" if parts[1:2] == ["kind"] else None
        raise ChangeRefused(f"{key}: {what} cannot change while running" if what else
                            f"{key}: the rig runs the {kind} controller; only its keys "
                            f"(controller.{kind}.*) change while running")
    try:
        tables = apply_overrides({"controller": config.raw["controller"]},
                                 [f"{key}={value_text}"], SOURCE)
    except RecursionError:
        raise ChangeRefused(f"{key}: the value is nested too deep") from None
    period = config.run.period
    new_kind, params = parse_rig_controller(Section(tables["controller"], SOURCE, "controller"),
                                            period)
    cls = CONTROLLERS.load(kind)
    reason = cls.structure_change(config.controller, params)
    if new_kind != kind or reason:
        raise ChangeRefused(f"{key}: {reason or 'the controller kind cannot change'}")
    if params == config.controller:
        raise ChangeRefused(f"{key}: no effect (the value already in use)")
    payload = cls.encode(params, period)
    if len(payload) > MAX_PAYLOAD:
        raise ChangeRefused(f"{key}: {len(payload)} numbers, at most {MAX_PAYLOAD} can change "
                            "at once")
    updated = replace(config, raw={**config.raw, "controller": tables["controller"]},
                      controller=params)
    return encode_records(RIG_CONTROLLER, 0, payload), updated


def _check_key(key: str) -> None:
    if key.count(".") >= MAX_KEY_PARTS:
        raise ChangeRefused(f"{_printable(key)}: a key of more than {MAX_KEY_PARTS} parts")
    if not all(_KEY_PART.fullmatch(p) for p in key.split(".")):
        raise ChangeRefused(f"{_printable(key)}: a key is dotted names of letters, digits, "
                            "'_' and '-'")


def _joint_key(config: Config, key: str) -> tuple[int, str, str]:
    names = [j.name for j in config.joints]
    parts = key.split(".", 2) if isinstance(key, str) else []
    if len(parts) < 3 or parts[0] != "joints" or parts[1] not in names:
        raise ChangeRefused(f"{_printable(key)}: cannot change while running, only a joint's "
                            f"keys can (keys look like joints.<name>.<key>, joints are "
                            f"{', '.join(names)}; the run, plant and driver are fixed at start)")
    _check_key(key)
    return names.index(parts[1]), parts[1], parts[2]


def _refuse_fixed(key: str, rest: str, kind: str) -> None:
    """Refuse the keys whose change would bypass the safety envelope or the start-up checks."""
    parts = rest.split(".")
    if parts[0] == "vmax":
        raise ChangeRefused(f"{key}: vmax cannot change while running (it is checked against "
                            "what the hardware can apply at start)")
    if parts[0] == "limits":
        raise ChangeRefused(f"{key}: limits cannot change while running")
    if parts[0] == "actuator":
        raise ChangeRefused(f"{key}: the actuator cannot change while running (its command "
                            "interface and bound are checked against the controller, the "
                            "driver and the hardware at start)")
    if parts[0] != "controller" or len(parts) < 2:
        return
    if parts[1] == "kind":
        raise ChangeRefused(f"{key}: the controller kind cannot change while running")
    own = CONTROLLERS.load(kind).kind  # the name of its table (an import path's too)
    if parts[1] != own and (parts[1] in CONTROLLERS.names() or ":" in parts[1]):
        raise ChangeRefused(f"{key}: this joint runs the {kind} controller; the {parts[1]} "
                            "table would have no effect, it cannot change while running")
    if kind == "rac" and parts[1:] == ["rac", "p"]:
        raise ChangeRefused(f"{key}: p cannot change while running (the RAC's order sizes "
                            "its state and the logged signals)")


def _refuse_new_kind(key: str, target: str, new: Any, old: Any,
                     controller_kind: str | None) -> None:
    """Refuse, before anything is parsed (and so imported), a table whose ``kind`` would load
    code: another controller kind, or a signal kind that is neither built in nor the one in
    use at ``target``."""
    kind = new.get("kind") if isinstance(new, dict) else None
    if target == "controller":
        if isinstance(kind, str) and kind != controller_kind:
            raise ChangeRefused(f"{key}: the controller kind cannot change while running")
        return
    running = old.get("kind", "hold") if isinstance(old, dict) else "hold"
    if not isinstance(kind, str) or kind == running or kind in SIGNALS.builtins:
        return  # (not a string: the parser refuses it)
    raise ChangeRefused(f"{_printable(key)}: a {target} of kind {_printable(kind)} is not a "
                        "built-in kind: the control channel never loads code (a plugin's kind "
                        "or an import path is set in the config file)")


def _refuse_signal_by_file(key: str, table: Any, target: str) -> None:
    if not isinstance(table, dict):
        return
    if "file" in table:
        raise ChangeRefused(f"{key}: a table {target} through the control channel goes by "
                            "value (points = [[t, v], ...]), never by file (files are read "
                            "only from a config file)")
    points = table.get("points")
    if isinstance(points, list) and len(points) > MAX_TABLE_POINTS:
        raise ChangeRefused(f"{key}: at most {MAX_TABLE_POINTS} points through the control "
                            f"channel (got {len(points)})")


def _printable(key: Any) -> str:
    text = key if isinstance(key, str) else repr(key)
    text = text if text.isprintable() else text.encode("unicode_escape").decode("ascii")
    return text if len(text) <= 80 else text[:77] + "..."


def encode_records(target: int, joint: int, payload: list[float]) -> list[np.ndarray]:
    """Split ``payload`` into records of :data:`CHANGE_FLOATS` floats (see the module doc)."""
    change = next(_change_ids)
    parts = max(1, math.ceil(len(payload) / PAYLOAD_FLOATS))
    data = np.asarray(payload, dtype=np.float64)
    records = []
    for part in range(parts):
        record = np.zeros(CHANGE_FLOATS)
        record[:HEADER_FLOATS] = (target, joint, change, part, parts, len(payload))
        chunk = data[part * PAYLOAD_FLOATS:(part + 1) * PAYLOAD_FLOATS]
        record[HEADER_FLOATS:HEADER_FLOATS + len(chunk)] = chunk
        records.append(record)
    return records


# The numeric form of a signal: its kind's code (a built-in's index in the registry's list, or
# PLUGIN_SIGNAL: the plugin kind running at that target), then the numbers of its encode().
PLUGIN_SIGNAL = -1.0


def encode_signal(signal: signals.Signal) -> list[float]:
    """The numeric form of a reference or disturbance (see :func:`decode_signal`)."""
    cls = type(signal)
    builtins = list(SIGNALS.builtins)
    code = float(builtins.index(cls.kind)) if cls.kind in builtins \
        and SIGNALS.load(cls.kind) is cls else PLUGIN_SIGNAL
    return [code, *(float(x) for x in signal.encode())]


# ---------------------------------------------------------------------------- inside the loop


def decode_signal(values: Any, current: signals.Signal | None = None) -> signals.Signal:
    """The signal of a numeric form (plain numbers; raises ValueError if they do not fit).
    ``current`` is the signal running at the target: a plugin's numbers are of its kind."""
    numbers = np.asarray(values, dtype=np.float64).tolist()  # plain floats for the tick
    if not numbers:
        raise ValueError("a signal needs numbers")
    if numbers[0] == PLUGIN_SIGNAL:
        cls = type(current) if current is not None else None
        if cls is None or SIGNALS.is_builtin(cls):
            raise ValueError("a plugin signal's numbers, but no plugin signal runs there")
    else:
        builtins = list(SIGNALS.builtins)
        cls = SIGNALS.load(builtins[_index(numbers[0], len(builtins), "signal kind")])
    if any(v != v for v in numbers):
        raise ValueError(f"a {cls.kind} signal's numbers must not be NaN")
    return cls.decode(numbers[1:])


def _index(value: float, count: int, what: str) -> int:
    if not (value == value and math.isfinite(value)) or value != int(value) \
            or not 0 <= value < count:
        raise ValueError(f"{what}: {value!r} is not an integer in 0..{count - 1}")
    return int(value)


class ChangeAssembly:
    """The loop's side of multi-record changes: a buffer sized once, filled part by part."""

    def __init__(self) -> None:
        self.buffer = np.zeros(MAX_PAYLOAD)
        self.header: tuple[int, int, int] | None = None  # target, joint, change being filled
        self.next_part = 0

    def add(self, record: np.ndarray) -> np.ndarray | None:
        """Take one record; the whole payload once its last part is in, else None.

        Raises ValueError for a record that does not fit (the partial change is dropped).
        """
        if len(record) != CHANGE_FLOATS:
            self.header = None
            raise ValueError(f"a change record has {CHANGE_FLOATS} floats (got {len(record)})")
        h = [float(x) for x in record[:HEADER_FLOATS]]  # plain floats: exact int checks
        try:
            target = _index(h[0], max(TARGET_NAMES) + 1, "target")
            if target not in TARGET_NAMES:
                raise ValueError(f"target {target} is not one of {sorted(TARGET_NAMES)}")
            joint = _index(h[1], 1 << 16, "joint")
            change = _index(h[2], 1 << 53, "change")
            parts = _index(h[4], MAX_PAYLOAD // PAYLOAD_FLOATS + 2, "parts")
            part = _index(h[3], parts, "part")
            length = _index(h[5], min(MAX_PAYLOAD, parts * PAYLOAD_FLOATS) + 1, "length")
            if part == 0:
                self.header, self.next_part = (target, joint, change), 0
            if self.header != (target, joint, change) or part != self.next_part:
                raise ValueError(f"change {change}: part {part} of {parts} out of order")
        except ValueError:
            self.header = None
            raise
        start = part * PAYLOAD_FLOATS
        n = max(0, min(PAYLOAD_FLOATS, length - start))
        self.buffer[start:start + n] = record[HEADER_FLOATS:HEADER_FLOATS + n]
        self.next_part = part + 1
        if self.next_part < parts:
            return None
        self.header = None
        return self.buffer[:length]


def apply(loop: Any, record: np.ndarray, k: int) -> None:
    """Apply one change record to ``loop`` at the boundary of tick ``k`` (plain numbers only).

    A controller keeps its state and takes its new parameters; a reference or disturbance is
    replaced by the one its numbers describe; the run log gets a ``set`` event (or
    ``change_refused`` for a record that does not fit: nothing changes, the run goes on).
    """
    header = [float(x) for x in record[:3]] if len(record) >= 3 else [0.0, 0.0, 0.0]
    t = k * loop.period
    try:
        payload = loop.change_assembly.add(record)
        if payload is None:
            return
        target, joint, change = int(header[0]), int(header[1]), int(header[2])
        if joint >= len(loop.joints):
            raise ValueError(f"joint {joint}: the run has {len(loop.joints)} joint(s)")
        if target == RIG_CONTROLLER:
            if loop.rig_controller is None:
                raise ValueError("the run has no law across joints")
            loop.rig_controller.load_parameters(payload)
        elif target == CONTROLLER:
            if joint >= len(loop.controllers):
                raise ValueError(f"joint {joint} has no controller of its own")
            loop.controllers[joint].load_parameters(payload)
        elif target == REFERENCE:
            loop.references[joint] = decode_signal(payload, loop.references[joint])
        else:
            loop.disturbances[joint] = decode_signal(payload, loop.disturbances[joint])
    except ValueError as exc:
        if loop.recorder is not None:
            number = header[2]  # the change's number, for whoever waits for its outcome
            known = {"change": int(number)} if number.is_integer() and 0 < number < 2**53 \
                else {}
            loop.recorder.event("change_refused", tick=k, t=t, message=str(exc), **known)
        return
    if loop.recorder is not None:
        loop.recorder.event("set", tick=k, t=t, change=change,
                            joint=None if target == RIG_CONTROLLER else loop.joints[joint].name,
                            target=TARGET_NAMES[target])
