"""TOML configuration: load, override with ``--set``, validate into typed settings.

Every value read from a config file goes through a :class:`Section`, which knows the file and the
dotted key it is reading, so that any error names both (exit code 2, no traceback). Each plant,
driver, controller and signal kind validates its own table (python-can style: each interface
owns its parameters); this module holds the mechanism and the top-level layout:

``[run]`` (:mod:`rtloop.settings.run_settings`), ``[plant]``, ``[driver]``, ``[rig]`` (the sensors,
calibration and amplifier of every joint, :mod:`rtloop.settings.rig`), ``[emulator]`` (the emulated
hardware, validated whatever the driver) and one ``[joints.<name>]`` table per joint, in the
plant's joint order.

A kind-specific table sits beside the ``kind`` key, named after the kind (``[plant.arm]``,
``[joints.j1.controller.rac]``), so that ``--set plant.kind=arm`` switches kinds without the other
kind's parameters turning into unknown keys.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtloop.errors import ConfigError
from rtloop.settings.declare import (
    MAX_POSITION,
    MAX_SPEED,
    MAX_VMAX,
    FileAccess,
    Section,
    apply_overrides,
    read_setting,
    read_settings,
    read_toml,
    setting,
)
from rtloop.settings.driver_settings import DriverSettings
from rtloop.settings.names import joint_name_problem
from rtloop.settings.registry import DRIVERS
from rtloop.settings.run_settings import RunSettings, parse_run
from rtloop.system import endpoints

# ---------------------------------------------------------------------------- top level


@dataclass(frozen=True)
class JointLimits:
    """``[joints.<name>.limits]``: what the safety envelope (:mod:`rtloop.core.envelope`) trips on,
    every tick."""

    position: float | None = setting(None, "rad: trip (exit 5) when |q| exceeds it; the "
                                           "reference stays within it; unset: off",
                                     gt=0.0, le=MAX_POSITION)
    speed: float | None = setting(None, "rad/s: trip (exit 5) when |q'| exceeds it; unset: off",
                                  gt=0.0, le=MAX_SPEED)
    plausibility: float = setting(0.05, "rad: trip (exit 4) when q moves unlike the integral of "
                                        "q' by more over the window (a frozen, noisy or "
                                        "disconnected sensor); 0: off",
                                  ge=0.0, le=MAX_POSITION)
    plausibility_window: int = setting(20, "ticks of that window", ge=2, le=100_000)


@dataclass(frozen=True, kw_only=True)
class JointSettings:
    """``[joints.<name>]``: one joint's limits, signals and controller (all validated).

    ``vmax`` (eq. (9)) and ``[limits]`` (:class:`JointLimits`, as read) are what the safety
    envelope (:mod:`rtloop.core.envelope`) enforces every tick; the reference's range over the run
    lies within ``position_limit``.
    """

    name: str
    vmax: float = setting(12.0, "V: the voltage space (9), |V| at most this; at most what the "
                                "hardware can apply (checked at open)", gt=0.0,
                          le=MAX_VMAX)
    reference: Any
    disturbance: Any
    controller_kind: str
    controller: Any
    position_limit: float | None
    speed_limit: float | None
    plausibility: float
    plausibility_window: int


@dataclass(frozen=True)
class TelemetrySettings:
    """``[telemetry]``: the ZeroMQ publisher of every tick (:mod:`rtloop.runner.telemetry`).

    ``sndhwm`` bounds the messages queued per subscriber (beyond it a slow subscriber misses
    messages, the loop never waits); ``wait_for_subscriber`` (s) holds the start of the run
    until a subscriber is connected, at most that long (0: start at once).
    """

    enabled: bool = setting(False, "publish every tick")
    endpoint: str = setting(endpoints.TELEMETRY, "tcp://HOST:PORT or ipc://PATH; a warning if "
                                                 "not loopback")
    topic: str = setting("rtloop", "the first frame of every message")
    decimation: int = setting(1, "publish every n-th tick", ge=1, le=100_000)
    sndhwm: int = setting(1000, "queued per subscriber; it misses what is beyond",
                          ge=1, le=10_000_000)
    wait_for_subscriber: float = setting(0.0, "s: hold the start until a subscriber is there",
                                         ge=0.0, le=3600.0)
    curve: Any = None  # rtloop.system.security.CurveServer: encrypt, admit only allowed subscribers


@dataclass(frozen=True)
class ControlSettings:
    """``[control]``: the run-time tuning channel (rtloop/runner/control_channel.py)."""

    enabled: bool = setting(False, "open the run-time tuning channel")
    endpoint: str = setting(endpoints.CONTROL, "tcp://HOST:PORT or ipc://PATH; a warning if "
                                               "not loopback")
    curve: Any = None  # rtloop.system.security.CurveServer, for an endpoint beyond loopback


@dataclass(frozen=True)
class Config:
    """A whole validated config, plus the raw table it came from (kept in the run log)."""

    file: str
    raw: dict[str, Any]
    run: RunSettings
    plant_kind: str
    plant: Any
    physics_substeps: int
    driver_kind: str
    driver: Any
    joints: list[JointSettings] = field(default_factory=list)
    control: ControlSettings = field(default_factory=ControlSettings)
    telemetry: TelemetrySettings = field(default_factory=TelemetrySettings)
    rig: Any = None  # rtloop.settings.rig.RigSettings
    emulator: Any = None  # emulator.server.EmulatorSettings


def _parse_control(s: Section) -> ControlSettings:
    from rtloop.system.security import parse_curve_server

    control = read_settings(ControlSettings, s, curve=parse_curve_server(s.section("curve")))
    s.finish()
    return control


def _parse_telemetry(s: Section) -> TelemetrySettings:
    from rtloop.system.security import parse_curve_server

    endpoint = read_setting(TelemetrySettings, s, "endpoint")
    if not endpoint.startswith(("tcp://", "ipc://")):
        raise s.error("endpoint", f"must be tcp://HOST:PORT or ipc://PATH (got {endpoint!r})")
    telemetry = read_settings(TelemetrySettings, s, endpoint=endpoint,
                              curve=parse_curve_server(s.section("curve")))
    s.finish()
    return telemetry


def parse_joint(name: str, s: Section, period: float, duration: float = math.inf,
                ) -> JointSettings:
    """Validate one ``[joints.<name>]`` table (also used for run-time changes, where ``s``
    carries no file access: a table file cannot be read there). The reference's range over
    ``0 <= t <= duration`` must lie within the position limit."""
    from rtloop import control
    from rtloop.control import signals

    vmax = read_setting(JointSettings, s, "vmax")
    reference = signals.parse_signal(s.section("reference", required=True))
    disturbance = signals.parse_signal(s.section("disturbance")) if s.has("disturbance") \
        else signals.parse_signal(Section({"kind": "hold", "value": 0.0}, s.file,
                                          s.key("disturbance")))
    c = s.section("controller", required=True)
    kind, params = control.parse_controller(c, period)
    limits_section = s.section("limits")
    limits = read_settings(JointLimits, limits_section)
    limits_section.finish()
    position_limit = limits.position
    if position_limit is not None:
        lo, hi = reference.bounds(duration)
        if lo < -position_limit or hi > position_limit:
            raise s.error("reference", f"ranges over [{lo:g}, {hi:g}] rad, beyond the position "
                                       f"limit +-{position_limit:g} rad "
                                       f"({s.key('limits.position')})")
    s.finish()
    return JointSettings(name=name, vmax=vmax, reference=reference, disturbance=disturbance,
                         controller_kind=kind, controller=params,
                         position_limit=limits.position, speed_limit=limits.speed,
                         plausibility=limits.plausibility,
                         plausibility_window=limits.plausibility_window)


def _check_emulator_tables(part: Any, driver: Any) -> None:
    """The tables an emulator will read, validated now with the emulator's parsers (so their
    errors are config errors at load): ``[emulator.can]``, the drives' emulation, whatever the
    driver (against ``[driver.can.joints]``); for a daq run without an ``endpoint`` (it starts
    its emulator), the rig's wiring on the emulated card (``[emulator]`` itself is validated
    whatever the driver). ``part``: the emulator's part of the config, as the run parsed it
    (an :class:`emulator.config.EmulatorConfig`)."""
    from emulator.config import check_can_tables
    from emulator.daq_card import check_card_wiring

    check_can_tables(part)
    if part.driver_kind == "daq" and driver.endpoint is None:
        check_card_wiring(part.rig, part.file)


def parse_config(data: dict[str, Any], file: str) -> Config:
    """Validate a whole config table (after overrides) into a :class:`Config`."""
    from drivers.registry import check_clock
    from emulator import plant as plants
    from emulator.config import EmulatorConfig, parse_emulator
    from rtloop.settings.rig import parse_rig, resolve_include

    data = resolve_include(data, file)
    top = Section(data, file)
    run = parse_run(top.section("run", required=True))
    # Files the config names (table CSVs): under its own directory, or those it allows.
    top.files = FileAccess.for_config(file, run.table_dirs)
    plant_table = plants.parse_plant_settings(top.section("plant", required=True), run.period)
    plant_kind, plant, substeps = plant_table.kind, plant_table.params, plant_table.substeps
    driver_section = top.section("driver")
    driver_kind, driver = driver_section.choose(DRIVERS, DriverSettings)
    driver_section.finish()
    check_clock(driver_kind, driver, run.clock, file)  # real hardware is never stepped
    joints_section = top.section("joints", required=True)
    joints = []
    for name, js in joints_section.tables():
        if problem := joint_name_problem(name):
            raise ConfigError(file, f"joints.{name}", f"the joint name {problem}")
        joints.append(parse_joint(name, js, run.period, run.duration))
    if not joints:
        raise joints_section.error("", "needs at least one [joints.<name>] table")
    dof = plant.dof
    if len(joints) != dof:
        raise ConfigError(file, "joints", f"the {plant_kind} plant has {dof} joint(s), "
                                          f"the config names {len(joints)}")
    control = _parse_control(top.section("control"))
    telemetry = _parse_telemetry(top.section("telemetry"))
    rig_table = parse_rig(top.section("rig"), [j.name for j in joints])
    emulator = parse_emulator(top.section("emulator"), rig_table)
    top.finish()
    # the emulator's part, from what was parsed above (not parsed a second time)
    part = EmulatorConfig(file, data, run, plant_table, driver_kind,
                          tuple(j.name for j in joints), rig_table)
    _check_emulator_tables(part, driver)
    return Config(file, data, run, plant_kind, plant, substeps, driver_kind, driver, joints,
                  control, telemetry, rig_table, emulator)


def load_config(path: str | Path, overrides: Sequence[str] = (),
                name: str | None = None) -> Config:
    """Read, override and validate a config file. Raises ConfigError naming file and key;
    ``name`` is the file to name in messages and to resolve relative paths from (a run's copy
    of a config gives the original's)."""
    file = name or str(path)
    data = apply_overrides(read_toml(path), overrides, file)
    return parse_config(data, file)
