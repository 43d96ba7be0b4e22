"""What the emulator reads of a run's config: the file ``rtloop run`` reads, without the
controller's schema (like hardware, the emulator knows nothing of the controller).

- ``[run]``: period, clock and seed (:func:`rtloop.settings.run_settings.parse_run`, the same checks
  and defaults as the run's);
- ``[plant]`` (:func:`emulator.plant.parse_plant_settings`);
- ``[driver] kind`` (the card, or the CAN drives) and the joints' names, in order;
- ``[rig]``, the rig table (:func:`rtloop.settings.rig.parse_rig`: the same parser, hence the same
  rig, as the run's and its driver's);
- ``[emulator]`` for the card (:func:`parse_settings`; ``[emulator.truth]``: where the hardware
  differs from the rig on purpose); ``[driver.can]`` and ``[emulator.can]`` for the CAN drives
  (:func:`parse_can_settings`).

The tables it does not read (controllers, signals, telemetry) are the run's: ``rtloop emulator``
validates the whole file with :mod:`rtloop.config.schema` before it starts the emulator, and
:mod:`rtloop.config.schema` validates the emulator's tables with the parsers below.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from emulator.can_drive import DriveParams, DriveSetup, parse_drive, parse_emulator_can
from emulator.daq_card import CardSettings
from emulator.plant import PlantSettings, parse_plant_settings
from rtloop.errors import ConfigError
from rtloop.settings.declare import (
    Section,
    apply_overrides,
    read_setting,
    read_settings,
    read_toml,
    setting,
)
from rtloop.settings.driver_settings import DriverSettings
from rtloop.settings.registry import DRIVERS, KindError
from rtloop.settings.rig import (
    JointRig,
    RigSettings,
    moved_to_rig,
    parse_rig,
    parse_truth,
    resolve_include,
)
from rtloop.settings.run_settings import RunSettings, parse_run
from rtloop.system import endpoints
from rtloop.system.security import CurveServer, parse_curve_server
from rtloop.wire import vesc
from rtloop.wire.daq import endpoint_problem


@dataclass(frozen=True)
class EmulatorConfig:
    """The tables of a run's config that every emulator reads, plus the raw table."""

    file: str
    raw: dict[str, Any]
    run: RunSettings
    plant: PlantSettings
    driver_kind: str
    joints: tuple[str, ...]
    rig: RigSettings

    @property
    def physics_step(self) -> float:
        return self.run.period / self.plant.substeps


def parse_emulator_config(data: dict[str, Any], file: str) -> EmulatorConfig:
    """Validate the emulator's part of a config table (after overrides)."""
    data = resolve_include(data, file)
    top = Section(data, file)
    run = parse_run(top.section("run", required=True))
    plant = parse_plant_settings(top.section("plant", required=True), run.period)
    driver = top.section("driver")
    driver_kind = DRIVERS.canonical(read_setting(DriverSettings, driver, "kind"))
    try:  # a name the run knows (the emulator does not import the drivers)
        DRIVERS.check_name(driver_kind)
    except KindError as exc:
        raise driver.error("kind", str(exc)) from None
    joints = tuple(name for name, _ in top.section("joints", required=True).tables())
    rig = parse_rig(top.section("rig"), joints)
    return EmulatorConfig(file, data, run, plant, driver_kind, joints, rig)


def load_emulator_config(path: str | Path, overrides: Sequence[str] = (),
                         name: str | None = None) -> EmulatorConfig:
    """Read, override and validate a config file; ``name`` is the file to name in messages (a
    launcher's copy of a config gives the original's). Raises ConfigError."""
    file = name or str(path)
    return parse_emulator_config(apply_overrides(read_toml(path), overrides, file), file)


# ---------------------------------------------------------------------------- the card


def check_endpoint(s: Section, name: str, endpoint: str) -> str:
    """``endpoint``, the key ``name`` of ``s``, if it is one the card can listen on
    (:func:`rtloop.wire.daq.endpoint_problem`); else a ConfigError naming the key."""
    if (problem := endpoint_problem(endpoint)) is not None:
        raise s.error(name, problem)
    return endpoint


@dataclass(frozen=True, kw_only=True)
class EmulatorSettings:
    """``[emulator]``: where the card listens and whether it holds the CPUs awake,
    ``[emulator.card]``'s own keys, and the hardware's joints as they truly are
    (``[emulator.truth]`` over the rig table)."""

    endpoint: str = setting(endpoints.DAQ_EMULATOR, "where the card listens: ipc://, "
                                                    "tcp:// (port *: a free one), shm://")
    hold_cpu_dma_latency: bool = setting(True, "hold /dev/cpu_dma_latency at 0 while it serves")
    card: CardSettings = field(default_factory=CardSettings)
    hardware: tuple[JointRig, ...] | None = None  # None: exactly the rig ([rig]), no deviation
    curve: CurveServer | None = None  # encrypt, admit only the allowed drivers' keys


# Keys of the tables the rig table replaced: a config that still has them is told where they went.
MOVED_TO_RIG = ("pot_channels", "tacho_channels", "ad_bits", "da_bits", "da_range", "supply",
                "enable_bit", "ready_bit", "amplifier_gain", "amplifier_offset")


def parse_emulator(s: Section, rig: RigSettings) -> EmulatorSettings:
    """Validate ``[emulator]`` (the run validates it at load, whatever the driver; errors name
    the file and key). ``[emulator.can]`` is the CAN drives' table, read where it is used."""
    moved_to_rig(s, "sensors")
    card = s.section("card")
    for name in MOVED_TO_RIG:
        moved_to_rig(card, name)
    settings = read_settings(
        EmulatorSettings, s,
        endpoint=check_endpoint(s, "endpoint", read_setting(EmulatorSettings, s, "endpoint")),
        card=read_settings(CardSettings, card),
        hardware=parse_truth(s.section("truth"), rig),
        curve=parse_curve_server(s.section("curve")),
    )
    card.finish()
    s.ignore("can", "cia402", "odrive")  # the drive servers read their own tables
    s.finish()
    return settings


def parse_settings(config: EmulatorConfig) -> EmulatorSettings:
    """Validate ``[emulator]`` of the emulator's part of a config."""
    return parse_emulator(Section(config.raw, config.file).section("emulator"), config.rig)


# ---------------------------------------------------------------------------- the CAN drives


@dataclass(frozen=True)
class CanDrivesSettings:
    """What the emulated CAN drives read: ``[driver.can]``'s channel and where its socketcand
    server listens, ``[emulator.can]``'s app settings, and each joint's drive (in joint order)
    as ``[emulator.can.joints.<joint>]`` makes it over what ``[driver.can.joints.<joint>]``
    believes."""

    channel: str
    host: str
    port: int
    drive: DriveParams
    setups: tuple[DriveSetup, ...]


def _believed(driver_can: Section) -> dict[str, vesc.JointDrive]:
    """What ``[driver.can.joints]`` believes of each drive (the emulated ones' defaults)."""
    return {name: vesc.parse_joint_drive(j)
            for name, j in driver_can.section("joints", required=True).tables()}


def check_can_tables(config: EmulatorConfig) -> None:
    """Validate ``[emulator.can]`` whatever the driver, so that a typo there is reported the
    day it is written, not the day someone switches to ``kind = "can"``. Its joints describe
    the drives of ``[driver.can.joints]``, so without those they are refused."""
    if config.driver_kind == "can":
        parse_can_settings(config)
        return
    top = Section(config.raw, config.file)
    emulator = top.section("emulator")
    if not emulator.has("can"):
        return
    driver_can = top.section("driver").section("can")
    if driver_can.has("joints"):
        parse_emulator_can(config.raw, config.file, config.joints, _believed(driver_can))
        return
    s = emulator.section("can")
    parse_drive(s)
    joints = s.section("joints")
    if joints.data:
        raise joints.error(next(iter(joints.data)), "an emulated drive stands for one of "
                           "[driver.can.joints], and there are none")
    s.finish()


def parse_can_settings(config: EmulatorConfig) -> CanDrivesSettings:
    """Validate the drives' tables; the rest of ``[driver.can]`` is the driver's (its link keys
    are declared once, :class:`rtloop.wire.vesc.CanLink`, and read here as the driver reads
    them)."""
    if config.driver_kind != "can":
        raise ConfigError(config.file, "driver.kind",
                          f'the CAN drive emulator needs kind = "can" (got {config.driver_kind!r})')
    s = Section(config.raw, config.file).section("driver").section("can")
    drive, setups = parse_emulator_can(config.raw, config.file, config.joints, _believed(s))
    return CanDrivesSettings(
        channel=read_setting(vesc.CanLink, s, "channel"),
        host=read_setting(vesc.CanLink, s, "host"),
        port=read_setting(vesc.CanLink, s, "port"),
        drive=drive,
        setups=tuple(setups),
    )
