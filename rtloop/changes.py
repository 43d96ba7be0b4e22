"""Run-time changes as validated plain numbers: prepared outside the loop, applied inside it.

A ``set`` of the control channel becomes one or more fixed-length float64 records:

- :func:`prepare` (outside the loop process, or at least off its thread): parses the TOML value
  (:func:`rtloop.settings.apply_overrides`, the ``--set`` path), validates it with the config's
  own parser (the same bounds, the same one-line errors), does the design work (scipy: the
  reference model's and the aleph chain's ZOH) and encodes the result as records, or refuses in
  one line (:class:`ChangeRefused`, :class:`rtloop.errors.ConfigError`);
- :func:`apply` (inside the loop, at a tick boundary): plain numbers only. A controller loads its
  new numeric form and keeps its state (:meth:`rtloop.control.base.Controller.load_parameters`);
  a reference or disturbance is rebuilt from its numbers. The loop logs a ``set`` event.

What can change while running: a joint's controller parameters (gains, adaptation, filters,
modes), its reference and its disturbance. What cannot, refused with the reason: ``vmax`` and
``limits.*`` (the safety envelope and the start-up checks), the controller's kind and the RAC's
order p (they size the logged signals), another kind's table or a key the running kind does not
read (no effect), anything outside ``joints.*``. A ``table`` signal goes by value (``points``,
at most :data:`MAX_TABLE_POINTS` of them), never by file.

A record (:data:`CHANGE_FLOATS` floats) is a header then a slice of the change's payload::

    [target, joint, change, part, parts, length, payload[part * PAYLOAD_FLOATS:...], 0...]

``target`` is :data:`CONTROLLER`, :data:`REFERENCE` or :data:`DISTURBANCE`; ``change`` numbers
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

from rtloop import signals
from rtloop.config import Config
from rtloop.control import CONTROLLERS, parse_controller
from rtloop.errors import ConfigError
from rtloop.settings import Section, apply_overrides

CHANGE_FLOATS = 128  # one record, float64
TARGET, JOINT, CHANGE, PART, PARTS, LENGTH = range(6)  # the header's fields
HEADER_FLOATS = 6
PAYLOAD_FLOATS = CHANGE_FLOATS - HEADER_FLOATS
MAX_TABLE_POINTS = 1024  # a table signal through the channel, by value
MAX_PAYLOAD = 2 * MAX_TABLE_POINTS + 8  # floats of one change (a RAC of p = 8 needs 132)
MAX_VALUE_TEXT = 64 * 1024
MAX_KEY_PARTS = 32

CONTROLLER, REFERENCE, DISTURBANCE = 1, 2, 3
TARGETS = {"controller": CONTROLLER, "reference": REFERENCE, "disturbance": DISTURBANCE}
TARGET_NAMES = {code: name for name, code in TARGETS.items()}
SOURCE = "control channel"  # the "file" of a change's ConfigError

_change_ids = itertools.count(1)
_KEY_PART = re.compile(r"[A-Za-z0-9_-]{1,64}")


class ChangeRefused(ValueError):
    """A run-time change that is refused; the message is one line and says why."""


# ---------------------------------------------------------------------------- outside the loop


def prepare(config: Config, key: str, value_text: str) -> tuple[list[np.ndarray], Config]:
    """Validate ``key = value_text`` against ``config`` and encode it as change records.

    Returns the records and the config with the change made (the next ``prepare`` builds on
    it). Raises :class:`ChangeRefused` or ConfigError (one line) for anything refused.
    """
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
    _refuse_fixed(key, rest, old.controller_kind)
    if target not in TARGETS:
        raise ConfigError(SOURCE, key, "unknown key (a joint's keys that change while running: "
                                       "controller.*, reference, disturbance)")
    table = tables["joints"][name]
    joint = Section(table, SOURCE, f"joints.{name}")
    period = config.run.period
    if target == "controller":
        kind, params = parse_controller(joint.section("controller", required=True), period)
        if kind != old.controller_kind:
            raise ChangeRefused(f"{key}: the controller kind cannot change while running")
        cls = CONTROLLERS[kind][1]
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
        try:
            decode_signal(payload)  # what the loop will check, checked here first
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


def _joint_key(config: Config, key: str) -> tuple[int, str, str]:
    names = [j.name for j in config.joints]
    parts = key.split(".", 2) if isinstance(key, str) else []
    if len(parts) < 3 or parts[0] != "joints" or parts[1] not in names:
        raise ChangeRefused(f"{_printable(key)}: cannot change while running, only a joint's "
                            f"keys can (keys look like joints.<name>.<key>, joints are "
                            f"{', '.join(names)}; the run, plant and driver are fixed at start)")
    if key.count(".") >= MAX_KEY_PARTS:
        raise ChangeRefused(f"{_printable(key)}: a key of more than {MAX_KEY_PARTS} parts")
    if not all(_KEY_PART.fullmatch(p) for p in key.split(".")):
        raise ChangeRefused(f"{_printable(key)}: a key is dotted names of letters, digits, "
                            "'_' and '-'")
    return names.index(parts[1]), parts[1], parts[2]


def _refuse_fixed(key: str, rest: str, kind: str) -> None:
    """Refuse the keys whose change would bypass the safety envelope or the start-up checks."""
    parts = rest.split(".")
    if parts[0] == "vmax":
        raise ChangeRefused(f"{key}: vmax cannot change while running (it is checked against "
                            "what the hardware can apply at start)")
    if parts[0] == "limits":
        raise ChangeRefused(f"{key}: limits cannot change while running")
    if parts[0] != "controller" or len(parts) < 2:
        return
    if parts[1] == "kind":
        raise ChangeRefused(f"{key}: the controller kind cannot change while running")
    if parts[1] in CONTROLLERS and parts[1] != kind:
        raise ChangeRefused(f"{key}: this joint runs the {kind} controller; the {parts[1]} "
                            "table would have no effect, it cannot change while running")
    if kind == "rac" and parts[1:] == ["rac", "p"]:
        raise ChangeRefused(f"{key}: p cannot change while running (the RAC's order sizes "
                            "its state and the logged signals)")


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


# The numeric form of a signal: its kind's code (index in signals.KINDS), then its numbers.
_SIGNAL_CODES = {kind: float(i) for i, kind in enumerate(signals.KINDS)}


def encode_signal(signal: signals.Signal) -> list[float]:
    """The numeric form of a reference or disturbance (see :func:`decode_signal`)."""
    if isinstance(signal, signals.Hold):
        return [_SIGNAL_CODES["hold"], signal.level]
    if isinstance(signal, signals.Step):
        return [_SIGNAL_CODES["step"], signal.time, signal.initial, signal.final]
    if isinstance(signal, signals.Steps):
        return [_SIGNAL_CODES["steps"], float(len(signal.times)), signal.initial,
                *signal.times, *signal.values]
    if isinstance(signal, signals.Ramp):
        stop = math.inf if signal.stop is None else signal.stop  # None: it rises for ever
        return [_SIGNAL_CODES["ramp"], signal.slope, signal.start, stop, signal.initial]
    if isinstance(signal, signals.Sine):
        return [_SIGNAL_CODES["sine"], signal.amplitude, signal.frequency, signal.phase,
                signal.offset, signal.start]
    if isinstance(signal, signals.Cycloid):
        return [_SIGNAL_CODES["cycloid"], signal.distance, signal.duration, signal.start,
                signal.initial]
    if isinstance(signal, signals.Table):
        return [_SIGNAL_CODES["table"], float(len(signal.times)),
                0.0 if signal.interpolation == "linear" else 1.0, *signal.times, *signal.values]
    raise TypeError(f"no numeric form for {type(signal).__name__}")


# ---------------------------------------------------------------------------- inside the loop


def decode_signal(values: Any) -> signals.Signal:
    """The signal of a numeric form (plain numbers; raises ValueError if they do not fit)."""
    numbers = np.asarray(values, dtype=np.float64)
    if not numbers.size:
        raise ValueError("a signal needs numbers")
    kind = signals.KINDS[_index(float(numbers[0]), len(signals.KINDS), "signal kind")]
    finite = np.isfinite(numbers)
    if kind == "ramp" and numbers.size > 3 and numbers[3] == math.inf:
        finite[3] = True  # a ramp may rise for ever (stop = inf)
    if not finite.all():
        raise ValueError(f"a {kind} signal's numbers must be finite")
    v = numbers.tolist()  # plain floats for the signal's per-tick arithmetic
    fixed = {"hold": 2, "step": 4, "ramp": 5, "sine": 6, "cycloid": 5}
    if kind in fixed:
        if len(v) != fixed[kind]:
            raise ValueError(f"a {kind} signal has {fixed[kind] - 1} numbers (got {len(v) - 1})")
        if kind == "hold":
            return signals.Hold(v[1])
        if kind == "step":
            return signals.Step(v[1], v[2], v[3])
        if kind == "ramp":
            return signals.Ramp(v[1], v[2], None if v[3] == math.inf else v[3], v[4])
        if kind == "sine":
            if not v[2] > 0.0:
                raise ValueError("a sine's frequency must be > 0")
            return signals.Sine(v[1], v[2], v[3], v[4], v[5])
        if not v[2] > 0.0:
            raise ValueError("a cycloid's duration must be > 0")
        return signals.Cycloid(v[1], v[2], v[3], v[4])
    n = _index(v[1], MAX_PAYLOAD, "point count")
    head = 3
    if len(v) != head + 2 * n or n < 1:
        raise ValueError(f"a {kind} signal of {n} points needs {head + 2 * n} numbers "
                         f"(got {len(v)})")
    times, levels = tuple(v[head:head + n]), tuple(v[head + n:])
    if kind == "steps":
        return signals.Steps(times, levels, v[2])
    if n > 1 and not (np.diff(numbers[head:head + n]) > 0.0).all():
        raise ValueError("a table's times must be strictly increasing")
    return signals.Table(times, levels, ("linear", "hold")[_index(v[2], 2, "interpolation")])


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
        if joint >= len(loop.controllers):
            raise ValueError(f"joint {joint}: the run has {len(loop.controllers)} joint(s)")
        if target == CONTROLLER:
            loop.controllers[joint].load_parameters(payload)
        elif target == REFERENCE:
            loop.references[joint] = decode_signal(payload)
        else:
            loop.disturbances[joint] = decode_signal(payload)
    except ValueError as exc:
        if loop.recorder is not None:
            number = header[2]  # the change's number, for whoever waits for its outcome
            known = {"change": int(number)} if number.is_integer() and 0 < number < 2**53 \
                else {}
            loop.recorder.event("change_refused", tick=k, t=t, message=str(exc), **known)
        return
    if loop.recorder is not None:
        loop.recorder.event("set", tick=k, t=t, change=change, joint=loop.joints[joint].name,
                            target=TARGET_NAMES[target])
