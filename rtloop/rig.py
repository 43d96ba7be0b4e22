"""The rig table: each joint's sensor chain, calibration and amplifier, written once.

``[rig]`` describes the rig as built and calibrated. Its top-level keys hold the card-wide
settings and the defaults of every joint; ``[rig.joints.<name>]`` overrides any per-joint key for
one joint (and is the only place for its channels). The same table is read by everyone:

- the drivers (``inprocess``, ``daq``, later ``comedi``) convert codes and volts with its
  calibration (:data:`CALIBRATION_KEYS`);
- the emulated hardware (the in-process plant and the emulator's card) *is* this rig: its
  sensors, A/D, D/A and amplifier are built from the same values, so the two agree by
  construction, and the emulator's hello reports the calibration it serves (a driver whose
  belief differs refuses at open, naming the key).

Where the emulated hardware should deliberately differ from what the operator believes (how
``rtloop bringup`` is tested), ``[emulator.truth]`` (and ``[emulator.truth.joints.<name>]``) give
the hardware's true value of any physical key of the rig, plus ``motor_reversed``: absolute
values, never offsets from the rig, so that a corrected calibration meets the same hardware.

The per-joint keys (defaults for the paper's rig):

===================== ======= ===========================================================
key                   default meaning
===================== ======= ===========================================================
pot_gain              1.5     V/rad of the shaft potentiometer (negative: reads reversed)
pot_offset            0.0     V at q = 0
pot_noise             0.02    V std of the potentiometer's white noise, per physics step
filter_hz             10.0    cut-off of the potentiometer's RC filter; 0 = none
tacho_gain            5.0     V per rad/s of the tacho-generator (negative: reversed)
tacho_noise           0.005   V std
tacho_ripple          0.0     fraction of the reading
tacho_ripple_cycles   12.0    ripple periods per radian of the joint
pot_range             0       A/D range (gain) code of the potentiometer's channel
tacho_range           0       A/D range code of the tacho's channel
amplifier_gain        2.4     motor V per D/A V: supply / (da_range / 2); negative: the motor
                              turns the joint negative for positive volts (reversed)
amplifier_offset      5.0     D/A volts that give 0 V at the motor: da_range / 2
supply                12.0    V: the amplifier saturates at +-supply
dead_band             0.0     V at the motor: |output| below it gives 0 V (friction, PWM)
pot_channel           2j      A/D channel of joint j's potentiometer (joint tables only)
tacho_channel         2j + 1  A/D channel of its tacho (joint tables only)
ao_channel            j       D/A channel of its amplifier (joint tables only)
===================== ======= ===========================================================

Card-wide keys: ``ad_bits`` (12), ``da_bits`` (12), ``da_range`` (10 V, or 5 with the jumper),
``enable_bit`` (DO bit enabling the amplifiers, 0; -1: none) and ``ready_bit`` (DI bit reading
back "enabled", 0; -1: none).

``include = "FILE"``: lay the ``[rig]`` table of FILE (``rtloop bringup``'s corrected
calibration) over this one; a relative path is read from this config's directory.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from rtloop.errors import ConfigError
from rtloop.settings import Section, read_toml

AO_RANGES = (10.0, 5.0)  # the D/A's jumper settings: 0..10 V or 0..5 V


@dataclass(frozen=True)
class JointRig:
    """One joint's sensors, calibration and amplifier (see the module's table)."""

    pot_channel: int
    tacho_channel: int
    ao_channel: int
    pot_gain: float = 1.5
    pot_offset: float = 0.0
    pot_noise: float = 0.02
    filter_hz: float = 10.0
    tacho_gain: float = 5.0
    tacho_noise: float = 0.005
    tacho_ripple: float = 0.0
    tacho_ripple_cycles: float = 12.0
    pot_range: int = 0
    tacho_range: int = 0
    amplifier_gain: float = 2.4
    amplifier_offset: float = 5.0
    supply: float = 12.0
    dead_band: float = 0.0


@dataclass(frozen=True)
class RigSettings:
    """``[rig]``: the joints (in the config's joint order) and the card-wide settings."""

    names: tuple[str, ...]
    joints: tuple[JointRig, ...]
    ad_bits: int = 12
    da_bits: int = 12
    da_range: float = 10.0
    enable_bit: int = 0
    ready_bit: int = 0


# What a driver converts with: reported by the emulator's hello and compared by the driver.
CALIBRATION_KEYS = ("pot_channel", "tacho_channel", "ao_channel", "pot_range", "tacho_range",
                    "pot_gain", "pot_offset", "tacho_gain", "amplifier_gain", "amplifier_offset")
CARD_CALIBRATION_KEYS = ("da_range", "enable_bit", "ready_bit")
WIRING_KEYS = ("pot_channel", "tacho_channel", "ao_channel")
# The hardware's physical keys: what [emulator.truth] may give a true value of.
PHYSICAL_KEYS = ("pot_gain", "pot_offset", "pot_noise", "filter_hz", "tacho_gain", "tacho_noise",
                 "tacho_ripple", "tacho_ripple_cycles", "amplifier_gain", "amplifier_offset",
                 "supply", "dead_band")
JOINT_KEYS = PHYSICAL_KEYS + ("pot_range", "tacho_range")


MAX_GAIN = 1e3  # |V/rad|, |V per rad/s|, |V/V|: beyond any pot, tacho or amplifier
MAX_VOLTS = 100.0  # an offset or a noise level, V


def _nonzero(s: Section, name: str, default: float) -> float:
    value = s.number(name, default, ge=-MAX_GAIN, le=MAX_GAIN)
    if value == 0.0:
        raise s.error(name, "must not be 0 (a negative gain: the sensor or motor is reversed)")
    return value


def _read_joint_keys(s: Section, values: dict[str, Any], keys: Sequence[str],
                     da_range: float) -> dict[str, Any]:
    """Read the ``keys`` present in ``s`` over ``values`` (the defaults), with their bounds."""
    out = dict(values)
    for name in keys:
        if not s.has(name):
            continue
        d = out[name]
        if name in ("pot_gain", "tacho_gain", "amplifier_gain"):
            out[name] = _nonzero(s, name, d)
        elif name in ("pot_noise", "tacho_noise", "dead_band"):
            out[name] = s.number(name, d, ge=0.0, le=MAX_VOLTS)
        elif name in ("filter_hz", "tacho_ripple_cycles"):
            out[name] = s.number(name, d, ge=0.0, le=1e6)
        elif name == "tacho_ripple":
            out[name] = s.number(name, d, ge=0.0, lt=1.0)
        elif name == "amplifier_offset":
            out[name] = s.number(name, d, ge=0.0, le=da_range)
        elif name == "supply":
            out[name] = s.number(name, d, gt=0.0, le=1000.0)
        elif name == "pot_offset":
            out[name] = s.number(name, d, ge=-MAX_VOLTS, le=MAX_VOLTS)
        elif name in ("pot_range", "tacho_range"):  # comedi's range numbers
            out[name] = s.integer(name, d, ge=0, le=63)
        elif name in WIRING_KEYS:  # comedi's channel numbers
            out[name] = s.integer(name, d, ge=0, le=255)
        else:  # pragma: no cover - a key of the tables above without a reader
            raise AssertionError(name)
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
    return data


def parse_rig(s: Section, names: Sequence[str]) -> RigSettings:
    """Validate ``[rig]`` for the joints ``names`` (in order); ``include`` is already laid
    over (:func:`resolve_include`)."""
    s.ignore("include")
    da_range = s.number("da_range", 10.0)
    if da_range not in AO_RANGES:
        raise s.error("da_range", f"must be 10 or 5 (the D/A's jumper settings; got {da_range:g})")
    ad_bits = s.integer("ad_bits", 12, ge=8, le=24)
    da_bits = s.integer("da_bits", 12, ge=1, le=16)
    enable_bit = s.integer("enable_bit", 0, ge=-1, le=31)
    ready_bit = s.integer("ready_bit", 0, ge=-1, le=31)
    for name in WIRING_KEYS:
        if s.has(name):
            raise s.error(name, "a channel is one joint's: set it in [rig.joints.<name>]")
    supply = s.number("supply", 12.0, gt=0.0, le=1000.0) if s.has("supply") else 12.0
    defaults = {k: v for k, v in asdict(JointRig(0, 0, 0)).items() if k not in WIRING_KEYS}
    defaults["supply"] = supply
    defaults["amplifier_gain"] = supply / (da_range / 2.0)
    defaults["amplifier_offset"] = da_range / 2.0
    common = _read_joint_keys(s, defaults, [k for k in JOINT_KEYS if k != "supply"], da_range)
    per_joint = s.section("joints")
    unknown = [n for n in per_joint.data if n not in names]
    if unknown:
        raise per_joint.error(unknown[0], f"no such joint (the config's joints: "
                                          f"{', '.join(names)})")
    joints = []
    for j, name in enumerate(names):
        js = per_joint.section(name)
        values = {"pot_channel": 2 * j, "tacho_channel": 2 * j + 1, "ao_channel": j, **common}
        values = _read_joint_keys(js, values, JOINT_KEYS + WIRING_KEYS, da_range)
        js.ignore(*JOINT_KEYS, *WIRING_KEYS)
        js.finish()
        joints.append(JointRig(**values))
    per_joint.finish()
    _check_wiring(per_joint, names, joints)
    s.ignore(*JOINT_KEYS)  # known keys, for "did you mean" on a typo
    s.finish()
    return RigSettings(tuple(names), tuple(joints), ad_bits, da_bits, da_range, enable_bit,
                       ready_bit)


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
    the true value (top level: every joint; ``[emulator.truth.joints.<name>]``: one).
    ``motor_reversed = true``: the motor turns the joint negative for a positive amplifier
    output whatever the rig's gain says (false: positive). None when the table is empty."""
    if not s.data:
        return None
    keys = PHYSICAL_KEYS
    common = {k: s.raw(k) for k in keys if s.has(k)}  # checked per joint below
    reversed_all = s.boolean("motor_reversed", None) if s.has("motor_reversed") else None
    per_joint = s.section("joints")
    unknown = [n for n in per_joint.data if n not in rig.names]
    if unknown:
        raise per_joint.error(unknown[0], f"no such joint (the config's joints: "
                                          f"{', '.join(rig.names)})")
    hardware = []
    for name, joint in zip(rig.names, rig.joints):
        values = _read_joint_keys(Section(common, s.file, s.path), asdict(joint), keys,
                                  rig.da_range)
        js = per_joint.section(name)
        values = _read_joint_keys(js, values, keys, rig.da_range)
        reverse = js.boolean("motor_reversed", None) if js.has("motor_reversed") \
            else reversed_all
        js.ignore(*keys, "motor_reversed")
        js.finish()
        if reverse is not None:
            gain = abs(values["amplifier_gain"])
            values["amplifier_gain"] = -gain if reverse else gain
        hardware.append(JointRig(**values))
    per_joint.finish()
    s.ignore(*keys, "motor_reversed")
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
