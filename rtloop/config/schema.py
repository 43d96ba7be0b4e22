"""TOML configuration: load, override with ``--set``, validate into typed settings.

Every value read from a config file goes through a :class:`Section`, which knows the file and the
dotted key it is reading, so that any error names both (exit code 2, no traceback). Each plant,
driver, controller and signal kind validates its own table (python-can style: each interface
owns its parameters); this module holds the mechanism and the top-level layout:

``[run]`` (:mod:`rtloop.settings.run_settings`), ``[plant]``, ``[driver]``, ``[rig]`` (the sensors,
calibration and amplifier of every joint, :mod:`rtloop.settings.rig`), ``[emulator]`` (the emulated
hardware, validated whatever the driver) and one ``[joints.<name>]`` table per joint, in the
plant's joint order.

A driver whose device brings its own physics and reports SI positions and velocities (its
class's ``needs_plant = False``, :mod:`drivers.base`) has no ``[plant]``, ``[rig]`` or
``[emulator]``: its joints are the config's ``[joints.<name>]``.

A kind-specific table sits beside the ``kind`` key, named after the kind (``[plant.arm]``,
``[joints.j1.controller.rac]``), so that ``--set plant.kind=arm`` switches kinds without the other
kind's parameters turning into unknown keys.
"""

from __future__ import annotations

import dataclasses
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
from rtloop.settings.interfaces import INTERFACES, NAMES, VOLTAGE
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


@dataclass(frozen=True)
class ActuatorSettings:
    """``[joints.<name>.actuator]``: what the joint's actuator takes, in the manner of
    ros2_control's command interfaces (:mod:`rtloop.settings.interfaces`): the controller's
    output and the driver's joint must agree with it (checked at load). A voltage is bounded by
    ``joints.<name>.vmax``; any other command by ``max``, in its own unit."""

    command: str = setting(VOLTAGE, "what it takes: voltage (V), current (A), torque (N m, "
                                    "joint side), velocity (rad/s) or position (rad)",
                           choices=NAMES)
    max: float | None = setting(None, "|command| at most this, in its unit; required but for "
                                      "a voltage (whose bound is joints.NAME.vmax)", gt=0.0)


@dataclass(frozen=True, kw_only=True)
class JointSettings:
    """``[joints.<name>]``: one joint's actuator, limits, signals and controller (all
    validated; no controller when a law across joints, ``[controller]``, drives the rig).

    ``vmax`` (eq. (9)), or the actuator's ``max`` for a command that is not a voltage, and
    ``[limits]`` (:class:`JointLimits`, as read) are what the safety envelope
    (:mod:`rtloop.core.envelope`) enforces every tick; the reference's range over the run lies
    within ``position_limit``.
    """

    name: str
    vmax: float = setting(12.0, "V: the voltage space (9), |V| at most this; at most what the "
                                "hardware can apply (checked at open)", gt=0.0,
                          le=MAX_VMAX)
    reference: Any
    disturbance: Any
    controller_kind: str | None
    controller: Any
    position_limit: float | None
    speed_limit: float | None
    plausibility: float
    plausibility_window: int
    actuator: ActuatorSettings = field(default_factory=ActuatorSettings)

    @property
    def command_bound(self) -> float:
        """|command| at most this, in the actuator's unit: vmax, or the actuator's max."""
        if self.actuator.command == VOLTAGE or self.actuator.max is None:
            return self.vmax
        return self.actuator.max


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

    def endpoint_for(self, option: str | None) -> str | None:
        """The run's endpoint with ``--telemetry`` (``option``, None if not given): it, else
        the table's when enabled, else None (no telemetry)."""
        return option or (self.endpoint if self.enabled else None)


@dataclass(frozen=True)
class ControlSettings:
    """``[control]``: the run-time tuning channel (rtloop/runner/control_channel.py)."""

    enabled: bool = setting(False, "open the run-time tuning channel")
    endpoint: str = setting(endpoints.CONTROL, "tcp://HOST:PORT or ipc://PATH; a warning if "
                                               "not loopback")
    curve: Any = None  # rtloop.system.security.CurveServer, for an endpoint beyond loopback

    def endpoint_for(self, option: str | bool | None) -> str | None:
        """The run's endpoint with ``--control [ENDPOINT]`` (``option``: the endpoint, True when
        given bare, None if not given): None when neither it nor the table enables the channel."""
        if not (option or self.enabled):
            return None
        return option if isinstance(option, str) else self.endpoint


@dataclass(frozen=True)
class Config:
    """A whole validated config, plus the raw table it came from (kept in the run log)."""

    file: str
    raw: dict[str, Any]
    run: RunSettings
    plant_kind: str | None  # None: the driver's device brings its own physics (no [plant])
    plant: Any
    physics_substeps: int
    driver_kind: str
    driver: Any
    joints: list[JointSettings] = field(default_factory=list)
    control: ControlSettings = field(default_factory=ControlSettings)
    telemetry: TelemetrySettings = field(default_factory=TelemetrySettings)
    rig: Any = None  # rtloop.settings.rig.RigSettings
    emulator: Any = None  # emulator.server.EmulatorSettings
    # A law across every joint ([controller]), or None: each joint has its own.
    controller_kind: str | None = None
    controller: Any = None
    plant_settings: Any = None  # emulator.plant.PlantSettings: [plant] whole (the drives' loops)
    warnings: tuple[str, ...] = ()  # what the run says on stderr before it starts


def _parse_endpoint(s: Section, declared: type) -> str:
    """A service's ``endpoint``: tcp://HOST:PORT or ipc://PATH (what its socket can bind)."""
    endpoint: str = read_setting(declared, s, "endpoint")
    if not endpoint.startswith(("tcp://", "ipc://")):
        raise s.error("endpoint", f"must be tcp://HOST:PORT or ipc://PATH (got {endpoint!r})")
    return endpoint


def _parse_control(s: Section) -> ControlSettings:
    from rtloop.system.security import parse_curve_server

    control = read_settings(ControlSettings, s, endpoint=_parse_endpoint(s, ControlSettings),
                            curve=parse_curve_server(s.section("curve")))
    s.finish()
    return control


def _parse_telemetry(s: Section) -> TelemetrySettings:
    from rtloop.system.security import parse_curve_server

    telemetry = read_settings(TelemetrySettings, s,
                              endpoint=_parse_endpoint(s, TelemetrySettings),
                              curve=parse_curve_server(s.section("curve")))
    s.finish()
    return telemetry


def parse_actuator(s: Section, joint: Section) -> ActuatorSettings:
    """``[joints.<name>.actuator]`` (``s``) of the joint table ``joint``: a voltage is bounded
    by the joint's ``vmax``, any other command by the actuator's ``max``, never both."""
    command = read_setting(ActuatorSettings, s, "command")
    interface = INTERFACES[command]
    if command == VOLTAGE:
        if s.has("max"):
            raise s.error("max", f"a voltage is bounded by {joint.key('vmax')}, not by "
                                 f"{s.key('max')}")
        actuator = ActuatorSettings(command)
    else:
        if joint.has("vmax"):
            raise joint.error("vmax", f"bounds a voltage, and {s.key('command')} = "
                                      f"{command!r}: its bound is {s.key('max')} "
                                      f"({interface.unit})")
        if not s.has("max"):
            raise s.error("max", f"missing (required for a {command} command: |command| at "
                                 f"most this, {interface.unit})")
        actuator = ActuatorSettings(command, read_setting(ActuatorSettings, s, "max",
                                                          le=interface.largest))
    s.finish()
    return actuator


def check_output(kind: str, params: Any, controller_key: str, joint: Section,
                 actuator: ActuatorSettings) -> None:
    """A ConfigError naming both keys if the controller's output is not what the joint's
    actuator takes."""
    from rtloop.control import CONTROLLERS

    output = CONTROLLERS.load(kind).output_interface(params)
    if output != actuator.command:
        key = f"{controller_key}.{kind}.output" if _has_output(kind) else f"{controller_key}.kind"
        raise joint.error("actuator.command", f"the actuator takes {actuator.command}, the "
                                              f"{kind} controller outputs {output} ({key})")


def _has_output(kind: str) -> bool:
    """Whether the controller ``kind``'s table declares an ``output`` key."""
    from rtloop.control import CONTROLLERS

    keys = CONTROLLERS.load(kind).keys
    return keys is not None and "output" in {f.name for f in dataclasses.fields(keys)}


def parse_joint(name: str, s: Section, period: float, duration: float = math.inf,
                rig_controller: str | None = None) -> JointSettings:
    """Validate one ``[joints.<name>]`` table (also used for run-time changes, where ``s``
    carries no file access: a table file cannot be read there). The reference's range over
    ``0 <= t <= duration`` must lie within the position limit. ``rig_controller``: the key of
    the law across joints that drives this joint (``"controller"``), or None: the joint has
    its own ``controller`` table."""
    from rtloop import control
    from rtloop.control import signals

    vmax = read_setting(JointSettings, s, "vmax")
    actuator = parse_actuator(s.section("actuator"), s)
    reference = signals.parse_signal(s.section("reference", required=True))
    disturbance = signals.parse_signal(s.section("disturbance")) if s.has("disturbance") \
        else signals.parse_signal(Section({"kind": "hold", "value": 0.0}, s.file,
                                          s.key("disturbance")))
    kind: str | None = None
    params: Any = None
    if rig_controller is not None:
        if s.has("controller"):
            raise s.error("controller", f"the law across every joint ([{rig_controller}]) "
                                        "drives this joint: a joint's own controller cannot be "
                                        f"beside it (keep {rig_controller} or "
                                        f"{s.key('controller')})")
    else:
        if not s.has("controller"):
            raise s.error("controller", "missing (required; or a [controller] table for a law "
                                        "across every joint)")
        c = s.section("controller", required=True)
        kind, params = control.parse_controller(c, period)
        check_output(kind, params, s.key("controller"), s, actuator)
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
    if actuator.command == "position" and position_limit is not None \
            and actuator.max is not None and actuator.max > position_limit:
        raise s.error("actuator.max", f"{actuator.max:g} rad is beyond the position limit "
                                      f"+-{position_limit:g} rad ({s.key('limits.position')})")
    s.finish()
    return JointSettings(name=name, vmax=vmax, reference=reference, disturbance=disturbance,
                         controller_kind=kind, controller=params,
                         position_limit=limits.position, speed_limit=limits.speed,
                         plausibility=limits.plausibility,
                         plausibility_window=limits.plausibility_window, actuator=actuator)


def _parse_rig_controller(top: Section, period: float) -> tuple[str | None, Any]:
    """``[controller]``, a law across every joint, or (None, None) without one."""
    from rtloop import control

    if not top.has("controller"):
        return None, None
    return control.parse_rig_controller(top.section("controller"), period)


def _check_rig_controller(top: Section, kind: str, params: Any,
                          joints: list[JointSettings]) -> None:
    """The law across joints drives every joint: its structure fits their count, its output
    is what each joint's actuator takes (a ConfigError naming both keys)."""
    from rtloop import control

    s = top.section("controller")
    cls = control.CONTROLLERS.load(kind)
    assert issubclass(cls, control.JointsController)  # parse_rig_controller chose it
    problem = cls.joints_problem(params, len(joints))
    if problem is not None:
        raise s.error(*problem)
    output = cls.output_interface(params)
    key = s.key(f"{kind}.output") if _has_output(kind) else s.key("kind")
    for joint in joints:
        if joint.actuator.command != output:
            raise ConfigError(s.file, f"joints.{joint.name}.actuator.command",
                              f"the actuator takes {joint.actuator.command}, the {kind} "
                              f"controller outputs {output} ({key})")


def _refuse_unused(top: Section, driver_kind: str) -> None:
    """A driver whose device brings its own physics reads no ``[plant]``, ``[rig]`` or
    ``[emulator]``: any of them in its config would seem to matter and would not, so it is
    refused, naming the key."""
    for name, what in (("plant", "a [plant]"), ("rig", "a [rig] sensor chain"),
                       ("emulator", "an [emulator]")):
        if top.has(name):
            raise top.error(name, f"the {driver_kind} driver's device brings its own physics "
                                  f"and reports SI positions and velocities: {what} would not "
                                  "be used (remove it)")


def _check_plant_joints(file: str, plant: Any, joints: list[JointSettings]) -> None:
    """The plant has the config's joints: as many, and where the plant names its joints (a
    state-space plant's tables), the same names in the same order."""
    dof = plant.dof
    if len(joints) != dof:
        raise ConfigError(file, "joints", f"the {plant.kind} plant has {dof} joint(s), "
                                          f"the config names {len(joints)}")
    names = getattr(plant.params, "names", ())
    config_names = tuple(j.name for j in joints)
    if names and tuple(names) != config_names:
        raise ConfigError(file, f"plant.{plant.kind}.joints",
                          f"names {', '.join(names)}; the config's joints are "
                          f"{', '.join(config_names)} (the same, in the same order)")


def sensor_span_warnings(file: str, rig: Any, joints: list[JointSettings]) -> list[str]:
    """Where a joint's sensor cannot read its own limits: the tacho's gain times the speed
    limit, the potentiometer's times the position limit plus its offset, at or beyond its A/D
    range. The joint would then read the rail (a sensor fault, exit 4) before the envelope
    trips: one line each, naming the gain's key and the limit's, with a gain that fits (the
    run's warnings)."""
    from emulator.sensors import ai_ranges
    from rtloop.settings.rig import rig_key

    table = ai_ranges(rig.da_range)
    lines = []
    for j, (joint, wiring) in enumerate(zip(joints, rig.joints)):
        checks = (("tacho", joint.speed_limit, wiring.tacho_gain, 0.0, wiring.tacho_range,
                   "speed", "rad/s", "V per rad/s"),
                  ("pot", joint.position_limit, wiring.pot_gain, wiring.pot_offset,
                   wiring.pot_range, "position", "rad", "V/rad"))
        for sensor, limit, gain, offset, code, what, unit, gain_unit in checks:
            if limit is None or code >= len(table):  # the driver refuses a code beyond it
                continue
            span = table[code][1]
            reach = abs(offset) + abs(gain) * limit
            if reach < span:
                continue
            fits = (f"|{sensor}_gain| below {(span - abs(offset)) / limit:.4g} {gain_unit} "
                    "fits") if span > abs(offset) else \
                f"{rig_key(rig, j, 'pot_offset')} is itself beyond the range"
            lines.append(f"{file}: {rig_key(rig, j, f'{sensor}_gain')}: {gain:g} {gain_unit} "
                         f"reads the {what} limit {limit:g} {unit} "
                         f"(joints.{joint.name}.limits.{what}) as {reach:g} V, at or beyond its "
                         f"A/D range +-{span:g} V ({rig_key(rig, j, f'{sensor}_range')} = "
                         f"{code}): the {sensor} reads the rail (a sensor fault) before the "
                         f"limit trips; {fits}")
    return lines


def _check_interfaces(file: str, joints: list[JointSettings], driver_kind: str, driver: Any,
                      plant: Any) -> None:
    """Each joint's actuator command is one its driver's joint accepts, and, for a run whose
    other end is stepped (an emulator, the in-process plant), one the plant can be driven by:
    else a ConfigError naming both keys."""
    from drivers.registry import command_interfaces, interface_key, steppable
    from emulator.plant import plant_interfaces

    names = [j.name for j in joints]
    accepted = command_interfaces(driver_kind, driver, names)
    for joint, takes in zip(joints, accepted):
        command = joint.actuator.command
        if command not in takes:
            raise ConfigError(file, f"joints.{joint.name}.actuator.command",
                              f"{command!r}: the {driver_kind} driver's joint {joint.name} "
                              f"takes {', '.join(takes)} "
                              f"({interface_key(driver_kind, joint.name)})")
    if plant is None or not steppable(driver_kind, driver):
        return
    driven_by = plant_interfaces(plant.kind, plant.params)
    for joint in joints:
        command = joint.actuator.command
        if command not in driven_by:
            raise ConfigError(file, f"joints.{joint.name}.actuator.command",
                              f"{command!r}: the {plant.kind} plant the run steps is driven by "
                              f"{', '.join(driven_by)} only (plant.kind)")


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
    from drivers.registry import check_clock, needs_plant, reports_si
    from emulator import plant as plants
    from emulator.config import EmulatorConfig, parse_emulator
    from rtloop.settings.rig import parse_rig, resolve_include

    data = resolve_include(data, file)
    top = Section(data, file)
    run = parse_run(top.section("run", required=True))
    # Files the config names (table CSVs): under its own directory, or those it allows.
    top.files = FileAccess.for_config(file, run.table_dirs)
    driver_section = top.section("driver")
    driver_kind, driver = driver_section.choose(DRIVERS, DriverSettings)
    driver_section.finish()
    check_clock(driver_kind, driver, run.clock, file)  # real hardware is never stepped
    plant_table: plants.PlantSettings | None = None
    plant_kind, plant, substeps = None, None, 1
    if needs_plant(driver_kind, driver):
        plant_table = plants.parse_plant_settings(top.section("plant", required=True),
                                                  run.period)
        plant_kind, plant, substeps = plant_table.kind, plant_table.params, plant_table.substeps
    else:
        _refuse_unused(top, driver_kind)
    rig_kind, rig_params = _parse_rig_controller(top, run.period)
    joints_section = top.section("joints", required=True)
    joints = []
    for name, js in joints_section.tables():
        if problem := joint_name_problem(name):
            raise ConfigError(file, f"joints.{name}", f"the joint name {problem}")
        joints.append(parse_joint(name, js, run.period, run.duration,
                                  "controller" if rig_kind is not None else None))
    if not joints:
        raise joints_section.error("", "needs at least one [joints.<name>] table")
    if plant_table is not None:
        _check_plant_joints(file, plant_table, joints)
    if rig_kind is not None:
        _check_rig_controller(top, rig_kind, rig_params, joints)
    _check_interfaces(file, joints, driver_kind, driver, plant_table)
    control = _parse_control(top.section("control"))
    telemetry = _parse_telemetry(top.section("telemetry"))
    rig_table = parse_rig(top.section("rig"), [j.name for j in joints])
    warnings = () if reports_si(driver_kind, driver) else \
        tuple(sensor_span_warnings(file, rig_table, joints))
    emulator = parse_emulator(top.section("emulator"), rig_table)
    top.finish()
    if plant_table is not None:
        # the emulator's part, from what was parsed above (not parsed a second time)
        part = EmulatorConfig(file, data, run, plant_table, driver_kind,
                              tuple(j.name for j in joints), rig_table)
        _check_emulator_tables(part, driver)
    return Config(file, data, run, plant_kind, plant, substeps, driver_kind, driver, joints,
                  control, telemetry, rig_table, emulator, rig_kind, rig_params, plant_table,
                  warnings)


def check_designs(config: Config) -> None:
    """The design of each controller of ``config`` (:func:`rtloop.control.check_design`), for a
    config loaded inside :func:`rtloop.control.without_design`; a ConfigError naming the
    controller's table as :func:`load_config` would."""
    from rtloop.control import check_design

    if config.controller_kind is not None:
        check_design(config.controller_kind, config.controller, config.run.period,
                     Section({}, config.file, "controller"), 0)
    for joint in config.joints:
        if joint.controller_kind is not None:
            check_design(joint.controller_kind, joint.controller, config.run.period,
                         Section({}, config.file, f"joints.{joint.name}.controller"))


def load_telemetry(path: str | Path, name: str | None = None,
                   overrides: Sequence[str] = ()) -> TelemetrySettings:
    """Only the ``[telemetry]`` table of a config file (after ``overrides``), validated as
    :func:`load_config` does: for the companion of a run without its control channel, whose
    config the run validated whole (the controllers' design is not done again there)."""
    file = name or str(path)
    data = apply_overrides(read_toml(path), overrides, file)
    return _parse_telemetry(Section(data, file).section("telemetry"))


def load_config(path: str | Path, overrides: Sequence[str] = (),
                name: str | None = None) -> Config:
    """Read, override and validate a config file. Raises ConfigError naming file and key;
    ``name`` is the file to name in messages and to resolve relative paths from (a run's copy
    of a config gives the original's)."""
    file = name or str(path)
    data = apply_overrides(read_toml(path), overrides, file)
    return parse_config(data, file)
