"""TOML configuration: load, override with ``--set``, validate into typed settings.

Every value read from a config file goes through a :class:`Section`, which knows the file and the
dotted key it is reading, so that any error names both (exit code 2, no traceback). Each plant,
driver, controller and signal kind validates its own table (python-can style: each interface
owns its parameters); this module holds the mechanism and the top-level layout:

``[run]`` (duration, period, clock, seed, out; ``[run.realtime]`` and ``[run.overrun]`` for the
``realtime`` clock), ``[plant]``, ``[driver]`` and one
``[joints.<name>]`` table per joint, in the plant's joint order.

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
from rtloop.settings import (
    FileAccess,
    Section,
    apply_overrides,
    read_toml,
)

# ---------------------------------------------------------------------------- top level


OVERRUN_POLICIES = ("skip", "catch_up", "trip")


@dataclass(frozen=True)
class RealtimeSettings:
    """``[run.realtime]``: what the ``realtime`` clock asks of the OS for the run (each step
    that is refused is reported once and the run goes on; all are undone at the end)."""

    priority: int = 80  # SCHED_FIFO priority of the loop thread, 1..99; 0: stay SCHED_OTHER
    cpu: int = -1  # pin the loop thread to this CPU; -1: leave the affinity as it is
    mlockall: bool = True  # lock all pages in RAM (no page faults at tick time)
    gc_freeze: bool = True  # gc.collect(); gc.freeze(); gc.disable() for the run
    cpu_dma_latency: bool = True  # hold /dev/cpu_dma_latency at 0 (no deep C-states)
    busy_wait_us: float = 250.0  # sleep to deadline - this, then spin; only under SCHED_FIFO
    # The process's other threads (a driver's ZeroMQ I/O thread, which every exchange with
    # the emulator goes through) on the loop's CPU at SCHED_FIFO one below the loop: they run
    # while the loop waits on them and never behind the other CPU's load.
    place_threads: bool = True
    # The emulator child's SCHED_FIFO priority in a realtime run (emulator.server): -1 one
    # below the loop's (SCHED_OTHER if the loop is), 0 SCHED_OTHER; with ``cpu`` set it runs
    # on the other CPUs, so the loop waits on a peer that stress on its CPU cannot delay.
    emulator_priority: int = -1
    # Record every tick later, or whose previous tick computed longer, than this (us), with
    # what the thread and the machine did meanwhile (rtloop.clock.StallProbe); 0: off.
    stall_us: float = 0.0

    @property
    def emulator_fifo(self) -> int:
        """The emulator child's SCHED_FIFO priority; 0: SCHED_OTHER."""
        if self.emulator_priority >= 0:
            return self.emulator_priority
        return max(0, self.priority - 1)


@dataclass(frozen=True)
class OverrunSettings:
    """``[run.overrun]``: what the ``realtime`` clock does when a tick ends after the next one
    was due. ``skip``: count the missed grid points and keep the phase; ``catch_up``: run the
    late ticks back to back; ``trip``: like skip, but stop safely (exit 7) after
    ``consecutive`` overruns in a row or ``total`` in all (0: no total limit)."""

    policy: str = "skip"
    consecutive: int = 3
    total: int = 0


@dataclass(frozen=True)
class RunSettings:
    """``[run]``: how long, how fast, which clock, which seed, where the log goes."""

    duration: float
    period: float
    clock: str
    seed: int
    out: str
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)
    overrun: OverrunSettings = field(default_factory=OverrunSettings)

    @property
    def ticks(self) -> int:
        """Number of control ticks: t = 0, T, ..., duration - T."""
        return int(round(self.duration / self.period))


@dataclass(frozen=True)
class JointSettings:
    """``[joints.<name>]``: one joint's limits, signals and controller (all validated).

    ``vmax`` (eq. (9)) and ``[limits]`` are what the safety envelope (:mod:`rtloop.envelope`)
    enforces every tick; the reference's range over the run lies within ``position_limit``.
    """

    name: str
    vmax: float
    reference: Any
    disturbance: Any
    controller_kind: str
    controller: Any
    position_limit: float | None = None
    speed_limit: float | None = None
    plausibility: float = 0.05  # rad over plausibility_window ticks; 0 = off
    plausibility_window: int = 20


@dataclass(frozen=True)
class TelemetrySettings:
    """``[telemetry]``: the ZeroMQ publisher of every tick (:mod:`rtloop.telemetry`).

    ``sndhwm`` bounds the messages queued per subscriber (beyond it a slow subscriber misses
    messages, the loop never waits); ``wait_for_subscriber`` (s) holds the start of the run
    until a subscriber is connected, at most that long (0: start at once).
    """

    enabled: bool = False
    endpoint: str = "tcp://127.0.0.1:9872"
    topic: str = "rtloop"
    decimation: int = 1
    sndhwm: int = 1000
    wait_for_subscriber: float = 0.0
    curve: Any = None  # rtloop.security.CurveServer: encrypt, admit only allowed subscribers


@dataclass(frozen=True)
class ControlSettings:
    """``[control]``: the run-time tuning channel (rtloop/control_channel.py)."""

    enabled: bool = False
    endpoint: str = "tcp://127.0.0.1:9873"
    curve: Any = None  # rtloop.security.CurveServer, for an endpoint beyond loopback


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


def _parse_control(s: Section) -> ControlSettings:
    from rtloop.security import parse_curve_server

    d = ControlSettings()
    control = ControlSettings(s.boolean("enabled", d.enabled), s.string("endpoint", d.endpoint),
                              parse_curve_server(s.section("curve")))
    s.finish()
    return control


def _parse_telemetry(s: Section) -> TelemetrySettings:
    from rtloop.security import parse_curve_server

    endpoint = s.string("endpoint", TelemetrySettings.endpoint)
    if not endpoint.startswith(("tcp://", "ipc://")):
        raise s.error("endpoint", f"must be tcp://HOST:PORT or ipc://PATH (got {endpoint!r})")
    telemetry = TelemetrySettings(
        enabled=s.boolean("enabled", False),
        endpoint=endpoint,
        topic=s.string("topic", TelemetrySettings.topic),
        decimation=s.integer("decimation", 1, ge=1, le=100_000),
        sndhwm=s.integer("sndhwm", 1000, ge=1, le=10_000_000),
        wait_for_subscriber=s.number("wait_for_subscriber", 0.0, ge=0.0, le=3600.0),
        curve=parse_curve_server(s.section("curve")),
    )
    s.finish()
    return telemetry


CLOCKS = ("lockstep", "realtime")


def _parse_run(s: Section) -> RunSettings:
    period = s.number("period", 0.005, gt=0.0, le=1.0)
    duration = s.number("duration", gt=0.0, le=7 * 24 * 3600.0)
    if duration < period:
        raise s.error("duration", f"must be at least one period ({period:g} s)")
    run = RunSettings(
        duration=duration,
        period=period,
        clock=s.string("clock", "lockstep", choices=CLOCKS),
        seed=s.integer("seed", 1, ge=0, le=2**63 - 1),
        out=s.string("out", "runs"),
        realtime=_parse_realtime(s.section("realtime"), period),
        overrun=_parse_overrun(s.section("overrun")),
    )
    s.finish()
    return run


def _parse_realtime(s: Section, period: float) -> RealtimeSettings:
    d = RealtimeSettings()
    busy_wait_us = s.number("busy_wait_us", d.busy_wait_us, ge=0.0)
    if busy_wait_us * 1e-6 >= period:
        raise s.error("busy_wait_us", f"must be less than run.period = {period * 1e6:g} us "
                                      f"(got {busy_wait_us:g})")
    settings = RealtimeSettings(
        priority=s.integer("priority", d.priority, ge=0, le=99),
        cpu=s.integer("cpu", d.cpu, ge=-1, le=4095),
        mlockall=s.boolean("mlockall", d.mlockall),
        gc_freeze=s.boolean("gc_freeze", d.gc_freeze),
        cpu_dma_latency=s.boolean("cpu_dma_latency", d.cpu_dma_latency),
        busy_wait_us=busy_wait_us,
        place_threads=s.boolean("place_threads", d.place_threads),
        emulator_priority=s.integer("emulator_priority", d.emulator_priority, ge=-1, le=99),
        stall_us=s.number("stall_us", d.stall_us, ge=0.0, le=1e6),
    )
    s.finish()
    return settings


def _parse_overrun(s: Section) -> OverrunSettings:
    d = OverrunSettings()
    settings = OverrunSettings(
        policy=s.string("policy", d.policy, choices=OVERRUN_POLICIES),
        consecutive=s.integer("consecutive", d.consecutive, ge=1),
        total=s.integer("total", d.total, ge=0),
    )
    s.finish()
    return settings


MIN_PHYSICS_STEP = 1e-6  # s
MAX_PHYSICS_SUBSTEPS = 1000  # physics steps per control tick


def parse_joint(name: str, s: Section, period: float, duration: float = math.inf,
                ) -> JointSettings:
    """Validate one ``[joints.<name>]`` table (also used for run-time changes, where ``s``
    carries no file access: a table file cannot be read there). The reference's range over
    ``0 <= t <= duration`` must lie within the position limit."""
    from rtloop import control, envelope, signals

    vmax = s.number("vmax", 12.0, gt=0.0, le=envelope.MAX_VMAX)
    reference = signals.parse_signal(s.section("reference", required=True))
    disturbance = signals.parse_signal(s.section("disturbance")) if s.has("disturbance") \
        else signals.parse_signal(Section({"kind": "hold", "value": 0.0}, s.file,
                                          s.key("disturbance")))
    c = s.section("controller", required=True)
    kind, params = control.parse_controller(c, period)
    limits = s.section("limits")
    position_limit = limits.number("position", None, gt=0.0, le=envelope.MAX_POSITION) \
        if limits.has("position") else None
    speed_limit = limits.number("speed", None, gt=0.0, le=envelope.MAX_SPEED) \
        if limits.has("speed") else None
    plausibility = limits.number("plausibility", 0.05, ge=0.0, le=envelope.MAX_POSITION)
    plausibility_window = limits.integer("plausibility_window", 20, ge=2, le=100_000)
    limits.finish()
    if position_limit is not None:
        lo, hi = reference.bounds(duration)
        if lo < -position_limit or hi > position_limit:
            raise s.error("reference", f"ranges over [{lo:g}, {hi:g}] rad, beyond the position "
                                       f"limit +-{position_limit:g} rad "
                                       f"({s.key('limits.position')})")
    s.finish()
    return JointSettings(name, vmax, reference, disturbance, kind, params, position_limit,
                         speed_limit, plausibility, plausibility_window)


def parse_config(data: dict[str, Any], file: str) -> Config:
    """Validate a whole config table (after overrides) into a :class:`Config`."""
    import drivers
    from emulator import plant as plants

    top = Section(data, file)
    run_section = top.section("run", required=True)
    # Files the config names (table CSVs): under its own directory, or those it allows.
    table_dirs = run_section.raw("table_dirs", [])
    if not isinstance(table_dirs, list) or not all(isinstance(d, str) for d in table_dirs):
        raise run_section.error("table_dirs", "must be an array of directory names")
    top.files = FileAccess.for_config(file, table_dirs)
    run = _parse_run(run_section)
    ps = top.section("plant", required=True)
    plant_kind, plant = ps.choose(plants.PLANTS)
    # Bounded below, and in steps per tick, so that no config makes one tick take forever.
    physics_step = ps.number("physics_step", 0.0005, ge=MIN_PHYSICS_STEP, le=run.period)
    substeps = round(run.period / physics_step)
    if substeps > MAX_PHYSICS_SUBSTEPS:
        raise ps.error("physics_step", f"gives {substeps} physics steps per tick, at most "
                                       f"{MAX_PHYSICS_SUBSTEPS} (run.period / {physics_step:g} s)")
    if abs(substeps * physics_step - run.period) > 1e-9 * run.period:
        raise ps.error("physics_step", f"must divide run.period = {run.period:g} s "
                                       f"(got {physics_step:g} s)")
    ps.finish()
    driver_section = top.section("driver")
    driver_kind, driver = driver_section.choose(drivers.DRIVERS, default="inprocess")
    driver_section.finish()
    drivers.check_clock(driver_kind, driver, run.clock, file)  # real hardware is never stepped
    top.ignore("emulator")  # the hardware side's table: validated by emulator/ where it is used

    joints_section = top.section("joints", required=True)
    joints = [parse_joint(name, js, run.period, run.duration)
              for name, js in joints_section.tables()]
    if not joints:
        raise joints_section.error("", "needs at least one [joints.<name>] table")
    dof = plant.dof
    if len(joints) != dof:
        raise ConfigError(file, "joints", f"the {plant_kind} plant has {dof} joint(s), "
                                          f"the config names {len(joints)}")
    if driver_kind == "can":  # the emulated drives' table, now (exit 2) rather than in a child
        from emulator.can_drive import parse_emulator_can

        parse_emulator_can(data, file, [j.name for j in joints], driver)
    control = _parse_control(top.section("control"))
    telemetry = _parse_telemetry(top.section("telemetry"))
    top.finish()
    return Config(file, data, run, plant_kind, plant, substeps, driver_kind, driver, joints,
                  control, telemetry)


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Read, override and validate a config file. Raises ConfigError naming file and key."""
    file = str(path)
    data = apply_overrides(read_toml(path), overrides, file)
    return parse_config(data, file)
