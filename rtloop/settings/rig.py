"""The rig table: each joint's sensor chain, calibration and amplifier, written once.

``[rig]`` describes the rig as built and calibrated. Its top-level keys hold the card-wide
settings and the defaults of every joint; ``[rig.joints.<name>]`` overrides any per-joint key for
one joint (and is the only place for its channels). The same table is read by everyone:

- the drivers (``inprocess``, ``daq``, ``comedi``) convert codes and volts with its
  calibration (:data:`CALIBRATION_KEYS`);
- the emulated hardware (the in-process plant and the emulator's card) *is* this rig: its
  sensors, A/D, D/A and amplifier are built from the same values, so the two agree by
  construction, and the emulator's hello reports the calibration it serves (a driver whose
  belief differs refuses at open, naming the key).

Where the emulated hardware should deliberately differ from what the operator believes (how
``rtloop bringup`` is tested), ``[emulator.truth]`` (and ``[emulator.truth.joints.<name>]``) give
the hardware's true value of any physical key of the rig, plus ``motor_reversed``: absolute
values, never offsets from the rig, so that a corrected calibration meets the same hardware.

The keys are declared once, with their defaults, bounds and docs: :class:`JointKeys` (every
joint's, at the top of ``[rig]``; one joint's, in ``[rig.joints.<name>]``; the hardware's, in
``[emulator.truth]``), the card-wide keys of :class:`RigSettings` and the channels of
:class:`JointWiring`. The docs' key reference is generated from them.

The sensor chain is sized by its keys: a sensor reads ``gain x`` its quantity (plus the pot's
offset) on an A/D range of the card's table (``pot_range``, ``tacho_range``: code 0 is
``+-da_range``, +-10 V by default; each next code half the span), and a reading at a rail is a
sensor fault. The defaults are the paper's rig (a tacho of 5 V per rad/s reads up to 2 rad/s);
a faster joint wants a smaller gain. A run warns, naming both keys, where a sensor reaches the
rail within the joint's own limits (``joints.<name>.limits.speed``, ``position``): it would
read the rail, a sensor fault, before the limit trips.

``include = "FILE"``: lay the ``[rig]`` table of FILE (``rtloop bringup``'s corrected
calibration) over this one; a relative path is read from this config's directory. The include
changes what the drivers believe, never the emulated hardware: that is fixed by the config's own
``[rig]`` and ``[emulator.truth]`` (:func:`pin_hardware` writes the own table's value of every
physical key the include changes into ``[emulator.truth]``), so a corrected calibration meets the
same hardware. (The wiring and the card-wide keys are the card's as the rig says them, for both.)
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from rtloop.errors import ConfigError
from rtloop.settings.declare import (
    Section,
    declared_keys,
    read_setting,
    read_settings,
    read_toml,
    setting,
)

AO_RANGES = (10.0, 5.0)  # the D/A's jumper settings: 0..10 V or 0..5 V
MAX_GAIN = 1e3  # |V/rad|, |V per rad/s|, |V/V|: beyond any pot, tacho or amplifier
MAX_VOLTS = 100.0  # an offset or a noise level, V


@dataclass(frozen=True)
class JointKeys:
    """The keys of one joint's sensors, calibration and amplifier, at the defaults of the
    paper's rig. ``amplifier_gain`` and ``amplifier_offset`` default to what the card-wide
    ``da_range`` and ``supply`` give (``supply / (da_range / 2)``, ``da_range / 2``); the offset
    is at most ``da_range``."""

    pot_gain: float = setting(1.5, "V/rad of the shaft potentiometer; negative: it reads "
                                   "reversed; not 0", ge=-MAX_GAIN, le=MAX_GAIN)
    pot_offset: float = setting(0.0, "V at q = 0", ge=-MAX_VOLTS, le=MAX_VOLTS)
    pot_noise: float = setting(0.02, "V std of the potentiometer's white noise, per physics "
                                     "step", ge=0.0, le=MAX_VOLTS)
    filter_hz: float = setting(10.0, "Hz, cut-off of the potentiometer's RC filter; 0: none",
                               ge=0.0, le=1e6)
    tacho_gain: float = setting(5.0, "V per rad/s of the tacho-generator; negative: reversed; "
                                     "not 0; |gain| x the fastest q' within the tacho's A/D "
                                     "range (5: up to 2 rad/s on +-10 V)",
                                ge=-MAX_GAIN, le=MAX_GAIN)
    tacho_noise: float = setting(0.005, "V std of the tacho's white noise", ge=0.0,
                                 le=MAX_VOLTS)
    tacho_ripple: float = setting(0.0, "the tacho's ripple, a fraction of the reading",
                                  ge=0.0, lt=1.0)
    tacho_ripple_cycles: float = setting(12.0, "ripple periods per radian of the joint",
                                         ge=0.0, le=1e6)
    amplifier_gain: float = setting(2.4, "motor V per D/A V; unset: supply / (da_range / 2); "
                                         "negative: a reversed motor; not 0",
                                    ge=-MAX_GAIN, le=MAX_GAIN)
    amplifier_offset: float = setting(5.0, "D/A V that give 0 V at the motor, at most da_range; "
                                           "unset: da_range / 2", ge=0.0, le=max(AO_RANGES))
    supply: float = setting(12.0, "V: the amplifier saturates at +-supply", gt=0.0, le=1000.0)
    dead_band: float = setting(0.0, "V at the motor: |output| below it gives 0 V (friction, "
                                    "PWM)", ge=0.0, le=MAX_VOLTS)
    pot_range: int = setting(0, "A/D range (gain) code of the potentiometer's channel (the "
                                "card's table: 0 is +-da_range, each next one half)",
                             ge=0, le=63)
    tacho_range: int = setting(0, "A/D range code of the tacho's channel", ge=0, le=63)


@dataclass(frozen=True, kw_only=True)
class JointRig(JointKeys):
    """One joint of the rig: its keys (:class:`JointKeys`) and its channels
    (:class:`JointWiring`, resolved)."""

    pot_channel: int
    tacho_channel: int
    ao_channel: int


@dataclass(frozen=True)
class JointWiring:
    """``[rig.joints.<name>]``'s own keys, besides any key of :class:`JointKeys` for this joint:
    the channels of the j-th joint (from 0)."""

    pot_channel: int | None = setting(None, "A/D channel of the potentiometer; unset: 2j",
                                      ge=0, le=255)
    tacho_channel: int | None = setting(None, "A/D channel of the tacho; unset: 2j + 1",
                                        ge=0, le=255)
    ao_channel: int | None = setting(None, "D/A channel of the amplifier; unset: j",
                                     ge=0, le=255)


@dataclass(frozen=True, kw_only=True)
class RigSettings(JointKeys):
    """``[rig]``: its top-level joint keys (:class:`JointKeys`: every joint's default, as read;
    a joint's own values are in ``joints``), the card-wide keys, and the joints (in the
    config's joint order)."""

    ad_bits: int = setting(12, "bits of the A/D", ge=8, le=24)
    da_bits: int = setting(12, "bits of the D/A", ge=1, le=16)
    da_range: float = setting(10.0, "V: the D/A's range, its jumper: 10 or 5")
    enable_bit: int = setting(0, "DO bit enabling the amplifiers; -1: none", ge=-1, le=31)
    ready_bit: int = setting(0, "DI bit reading back \"enabled\"; -1: none", ge=-1, le=31)
    include: str | None = setting(None, "a [rig] file laid over this table (rtloop bringup's "
                                        "corrected calibration); relative: to the config's "
                                        "directory")
    names: tuple[str, ...]
    joints: tuple[JointRig, ...]


@dataclass(frozen=True)
class TruthSettings:
    """``[emulator.truth]``'s own key (and ``[emulator.truth.joints.<name>]``'s), besides the
    true value of any of the rig's :data:`PHYSICAL_KEYS`."""

    motor_reversed: bool | None = setting(None, "the motor turns the joint negative (true) or "
                                                "positive (false) for a positive amplifier "
                                                "output, whatever the rig's gain says; unset: "
                                                "as the gain says")


# What a driver converts with: reported by the emulator's hello and compared by the driver.
CALIBRATION_KEYS = ("pot_channel", "tacho_channel", "ao_channel", "pot_range", "tacho_range",
                    "pot_gain", "pot_offset", "tacho_gain", "amplifier_gain", "amplifier_offset")
CARD_CALIBRATION_KEYS = ("da_range", "enable_bit", "ready_bit")
WIRING_KEYS = tuple(declared_keys(JointWiring))
JOINT_KEYS = tuple(declared_keys(JointKeys))
# The hardware's physical keys: what [emulator.truth] may give a true value of.
PHYSICAL_KEYS = tuple(k for k in JOINT_KEYS if k not in ("pot_range", "tacho_range"))
CARD_KEYS = tuple(k for k in declared_keys(RigSettings) if k not in JOINT_KEYS)
NONZERO_KEYS = ("pot_gain", "tacho_gain", "amplifier_gain")


def _read_joint_keys(s: Section, defaults: Mapping[str, Any], keys: Sequence[str],
                     da_range: float) -> dict[str, Any]:
    """The joint keys ``keys`` of ``s`` as :class:`JointKeys` declares them, each absent one
    ``defaults[key]``; the amplifier's offset within ``da_range``, no gain 0."""
    out = {}
    for name in keys:
        adjust = {"le": da_range} if name == "amplifier_offset" else {}
        if name in defaults:
            adjust["default"] = defaults[name]
        value = read_setting(JointKeys, s, name, **adjust)
        if name in NONZERO_KEYS and value == 0.0:
            raise s.error(name, "must not be 0 (a negative gain: the sensor or motor is "
                                "reversed)")
        out[name] = value
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def resolve_include(data: dict[str, Any], file: str) -> dict[str, Any]:
    """``[rig] include = FILE``: FILE's ``[rig]`` laid over this one (kept, with the key, in
    the returned table so the run log records both). Errors name FILE and its key."""
    rig = data.get("rig")
    if not isinstance(rig, dict) or "include" not in rig:
        return data
    name = rig["include"]
    if not isinstance(name, str) or not name:
        raise ConfigError(file, "rig.include", "must be the path of a [rig] TOML file")
    path = Path(name)
    if path.suffix != ".toml":
        # only a calibration file is read: a path to anything else (a system file) is refused
        # before it is opened, so no error can tell of its contents
        raise ConfigError(file, "rig.include", f"{name}: not a .toml rig calibration file "
                                               "(rtloop bringup writes one)")
    if not path.is_absolute():
        path = Path(file).parent / path
    included = read_toml(path)
    extra = [k for k in included if k != "rig"]
    if extra:
        raise ConfigError(str(path), extra[0], "a rig calibration file holds only [rig]")
    table = included.get("rig", {})
    if not isinstance(table, dict):
        raise ConfigError(str(path), "rig", "must be a table")
    if "include" in table:
        raise ConfigError(str(path), "rig.include", "an included rig file cannot include "
                                                    "another")
    data = dict(data)
    data["rig"] = _merge(rig, table)
    return pin_hardware(data, rig, file)


def pin_hardware(data: dict[str, Any], own: dict[str, Any], file: str) -> dict[str, Any]:
    """The emulated hardware stays what the config's own ``[rig]`` (``own``) and
    ``[emulator.truth]`` say, whatever an include lays over the rig: each physical key whose
    value the include changes, on a joint whose truth does not name it, is written into
    ``[emulator.truth.joints.<name>]`` with the own table's value. The returned table says the
    hardware itself (the run log, the emulator's child read it), and resolving it again
    changes nothing."""
    joints = data.get("joints")
    emulator = data.get("emulator", {})
    if not isinstance(joints, dict) or not isinstance(emulator, dict):
        return data  # the config's own parse says what is wrong
    truth = emulator.get("truth", {})
    truth_joints = truth.get("joints", {}) if isinstance(truth, dict) else None
    if not isinstance(truth, dict) or not isinstance(truth_joints, dict):
        return data
    names = list(joints)
    built = parse_rig(Section({"rig": own}, file).section("rig"), names)
    laid = parse_rig(Section(data, file).section("rig"), names)
    pins: dict[str, dict[str, Any]] = {}
    for name, mine, theirs in zip(names, built.joints, laid.joints):
        named = truth_joints.get(name, {})
        if not isinstance(named, dict):
            return data
        for key in PHYSICAL_KEYS:
            if key in truth or key in named or getattr(mine, key) == getattr(theirs, key):
                continue
            pins.setdefault(name, {})[key] = getattr(mine, key)
    if not pins:
        return data
    data = dict(data)
    data["emulator"] = _merge(emulator, {"truth": {"joints": pins}})
    return data


def parse_rig(s: Section, names: Sequence[str]) -> RigSettings:
    """Validate ``[rig]`` for the joints ``names`` (in order); ``include`` is already laid
    over (:func:`resolve_include`)."""
    da_range = read_setting(RigSettings, s, "da_range")
    if da_range not in AO_RANGES:
        raise s.error("da_range", f"must be 10 or 5 (the D/A's jumper settings; got {da_range:g})")
    card = {name: read_setting(RigSettings, s, name) for name in CARD_KEYS if name != "da_range"}
    for name in WIRING_KEYS:
        if s.has(name):
            raise s.error(name, "a channel is one joint's: set it in [rig.joints.<name>]")
    supply = read_setting(RigSettings, s, "supply")
    defaults = {name: f.default for name, f in declared_keys(JointKeys).items()}
    defaults.update(supply=supply, amplifier_gain=supply / (da_range / 2.0),
                    amplifier_offset=da_range / 2.0)
    common = _read_joint_keys(s, defaults, JOINT_KEYS, da_range)
    per_joint = s.section("joints")
    unknown = [n for n in per_joint.data if n not in names]
    if unknown:
        raise per_joint.error(unknown[0], f"no such joint (the config's joints: "
                                          f"{', '.join(names)})")
    joints = []
    for j, name in enumerate(names):
        js = per_joint.section(name)
        values = _read_joint_keys(js, common, JOINT_KEYS, da_range)
        wiring = read_settings(JointWiring, js, adjust={
            "pot_channel": {"default": 2 * j}, "tacho_channel": {"default": 2 * j + 1},
            "ao_channel": {"default": j}})
        js.finish()
        joints.append(JointRig(**values, **asdict(wiring)))
    per_joint.finish()
    _check_wiring(per_joint, names, joints)
    s.finish()
    return RigSettings(**common, **card, da_range=da_range, names=tuple(names),
                       joints=tuple(joints))


def _check_wiring(s: Section, names: Sequence[str], joints: Sequence[JointRig]) -> None:
    used: dict[tuple[str, int], str] = {}
    for name, joint in zip(names, joints):
        for key in WIRING_KEYS:
            bus = "ao" if key == "ao_channel" else "ai"
            channel = getattr(joint, key)
            where = used.get((bus, channel))
            if where is not None:
                raise ConfigError(s.file, f"{s.key(name)}.{key}",
                                  f"channel {channel} is wired twice (also {where})")
            used[(bus, channel)] = f"{s.key(name)}.{key}"


def parse_truth(s: Section, rig: RigSettings) -> tuple[JointRig, ...] | None:
    """``[emulator.truth]``: the emulated hardware's joints, the rig's unless a key here gives
    the true value (top level: every joint; ``[emulator.truth.joints.<name>]``: one), and
    ``motor_reversed`` (:class:`TruthSettings`). None when the table is empty."""
    if not s.data:
        return None
    top = read_settings(TruthSettings, s)
    common = _read_joint_keys(s, {}, [k for k in PHYSICAL_KEYS if s.has(k)], rig.da_range)
    per_joint = s.section("joints")
    unknown = [n for n in per_joint.data if n not in rig.names]
    if unknown:
        raise per_joint.error(unknown[0], f"no such joint (the config's joints: "
                                          f"{', '.join(rig.names)})")
    hardware = []
    for name, joint in zip(rig.names, rig.joints):
        js = per_joint.section(name)
        values = _read_joint_keys(js, {**asdict(joint), **common}, PHYSICAL_KEYS, rig.da_range)
        reverse = read_setting(TruthSettings, js, "motor_reversed")
        reverse = top.motor_reversed if reverse is None else reverse
        js.finish()
        if reverse is not None:
            gain = abs(values["amplifier_gain"])
            values["amplifier_gain"] = -gain if reverse else gain
        hardware.append(replace(joint, **values))
    per_joint.finish()
    s.ignore(*PHYSICAL_KEYS)  # known keys, for "did you mean" on a typo
    s.finish()
    return tuple(hardware)


def calibration(rig: RigSettings) -> dict[str, Any]:
    """The calibration a driver converts with, as the emulator's hello reports it (the driver
    compares it with its own): the card-wide keys and ``joints: {name: {key: value}}`` (small
    maps, within the link's bounded unpacking for any number of joints)."""
    out: dict[str, Any] = {k: getattr(rig, k) for k in CARD_CALIBRATION_KEYS}
    out["joints"] = {name: {key: getattr(joint, key) for key in CALIBRATION_KEYS}
                     for name, joint in zip(rig.names, rig.joints)}
    return out


def rig_key(rig: RigSettings, index: int, key: str) -> str:
    """The dotted key that sets joint ``index``'s ``key``: ``rig.joints.<name>.key`` where the
    joint has its own value, else the top of ``[rig]``'s."""
    if getattr(rig.joints[index], key) == getattr(rig, key):
        return f"rig.{key}"
    return f"rig.joints.{rig.names[index]}.{key}"


def motor_bound(rig: RigSettings, index: int, lo: float, hi: float,
                supply: float = math.inf, supply_is: str = "") -> tuple[float, str]:
    """The largest ``|V|`` joint ``index``'s amplifier gives its motor in both directions, as
    the rig table says it: the D/A's ``lo..hi`` V through ``amplifier_gain`` about
    ``amplifier_offset``, within ``+-supply`` (the rig's, and ``supply``, what the hardware
    reports, ``supply_is``); with the words naming what sets it (the keys), for a message."""
    joint = rig.joints[index]
    gain, offset = abs(joint.amplifier_gain), joint.amplifier_offset
    through = min(gain * (offset - lo), gain * (hi - offset))
    bound = min(through, joint.supply, supply)
    if bound == joint.supply:
        why = f"{rig_key(rig, index, 'supply')} = {joint.supply:g} V"
    elif bound == through:
        why = (f"{rig_key(rig, index, 'amplifier_gain')} = {joint.amplifier_gain:g} V/V on the "
               f"D/A's {lo:g}..{hi:g} V about {rig_key(rig, index, 'amplifier_offset')} = "
               f"{offset:g} V")
    else:
        why = supply_is
    return bound, why


def _dotted(table: dict[str, Any]) -> dict[str, Any]:
    out = {f"rig.{k}": v for k, v in table.items() if k != "joints"}
    joints = table.get("joints")
    if isinstance(joints, dict):
        for name, keys in joints.items():
            if isinstance(keys, dict):
                out.update({f"rig.joints.{name}.{k}": v for k, v in keys.items()})
            else:
                out[f"rig.joints.{name}"] = keys
    elif "joints" in table:
        out["rig.joints"] = joints
    return out


def calibration_mismatch(mine: dict[str, Any], served: Any) -> str | None:
    """The first key (dotted, as in the config) whose served value differs from ``mine``, as
    one line; None if equal."""
    if not isinstance(served, dict):
        return "sent a malformed calibration table"
    mine, served = _dotted(mine), _dotted(served)
    for key, value in mine.items():
        if key not in served:
            return f"serves no {key} (this run's config: {value!r})"
        if served[key] != value:
            return (f"serves {key} = {served[key]!r:.40}, this run's config says {value!r}: start "
                    "it with this run's config (a deliberate difference goes in [emulator.truth])")
    extra = [k for k in served if k not in mine]
    if extra:
        return f"serves {extra[0]!r:.80}, which this run's config does not have"
    return None


def with_joint(rig: RigSettings, index: int, **changes: Any) -> RigSettings:
    """``rig`` with joint ``index``'s keys changed (a corrected calibration)."""
    joints = list(rig.joints)
    joints[index] = replace(joints[index], **changes)
    return replace(rig, joints=tuple(joints))


def moved_to_rig(s: Section, name: str) -> None:
    """A key of the sensor or calibration tables that ``[rig]`` replaced: say where it went."""
    if s.has(name):
        raise s.error(name, "the sensors, calibration and amplifier are written once, in [rig] "
                            "(per joint: [rig.joints.<name>]); a deliberate difference of the "
                            "emulated hardware goes in [emulator.truth]")
