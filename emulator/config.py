"""What the emulator reads of a run's config: the file ``rtloop run`` reads, without the
controller's schema (like hardware, the emulator knows nothing of the controller).

- ``[run]``: period, clock and seed (:func:`rtloop.run_settings.parse_run`, the same checks and
  defaults as the run's);
- ``[plant]`` (:func:`emulator.plant.parse_plant_settings`);
- ``[driver] kind`` (the card, or the CAN drives) and the joints' names, in order;
- ``[emulator]`` for the card (:func:`parse_settings`); ``[driver.can]`` and
  ``[emulator.can]`` for the CAN drives (:func:`parse_can_settings`).

The tables it does not read (controllers, signals, telemetry) are the run's: ``rtloop emulator``
validates the whole file with :mod:`rtloop.config` before it starts the emulator, and
:mod:`rtloop.config` validates the emulator's tables with the parsers below.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from emulator.can_drive import DriveParams, DriveSetup, parse_emulator_can
from emulator.daq_card import CardParams, parse_card, parse_card_sensors
from emulator.plant import PlantSettings, parse_plant_settings
from emulator.sensors import SensorParams
from rtloop import endpoints
from rtloop.errors import ConfigError
from rtloop.run_settings import RunSettings, parse_run
from rtloop.security import CurveServer, parse_curve_server
from rtloop.settings import Section, apply_overrides, read_toml
from rtloop.wire import vesc


@dataclass(frozen=True)
class EmulatorConfig:
    """The tables of a run's config that every emulator reads, plus the raw table."""

    file: str
    raw: dict[str, Any]
    run: RunSettings
    plant: PlantSettings
    driver_kind: str
    joints: tuple[str, ...]

    @property
    def physics_step(self) -> float:
        return self.run.period / self.plant.substeps


def parse_emulator_config(data: dict[str, Any], file: str) -> EmulatorConfig:
    """Validate the emulator's part of a config table (after overrides)."""
    top = Section(data, file)
    run = parse_run(top.section("run", required=True))
    plant = parse_plant_settings(top.section("plant", required=True), run.period)
    driver_kind = top.section("driver").string("kind", "inprocess")
    joints = tuple(name for name, _ in top.section("joints", required=True).tables())
    return EmulatorConfig(file, data, run, plant, driver_kind, joints)


def load_emulator_config(path: str | Path, overrides: Sequence[str] = (),
                         name: str | None = None) -> EmulatorConfig:
    """Read, override and validate a config file; ``name`` is the file to name in messages (a
    launcher's copy of a config gives the original's). Raises ConfigError."""
    file = name or str(path)
    return parse_emulator_config(apply_overrides(read_toml(path), overrides, file), file)


# ---------------------------------------------------------------------------- the card


def check_endpoint(s: Section, name: str, endpoint: str) -> str:
    """An ``ipc://`` or ``tcp://host:port`` endpoint (``*`` as the port picks a free one)."""
    if not endpoint.startswith(("ipc://", "tcp://")) or len(endpoint) > 200:
        raise s.error(name, f"must be ipc://PATH or tcp://HOST:PORT (got {endpoint!r})")
    return endpoint


@dataclass(frozen=True)
class EmulatorSettings:
    """``[emulator]``: where the card listens, the card, the sensors wired to it."""

    endpoint: str
    card: CardParams
    sensors: SensorParams
    hold_cpu_dma_latency: bool = True
    curve: CurveServer | None = None  # encrypt, admit only the allowed drivers' keys


def parse_settings(config: EmulatorConfig) -> EmulatorSettings:
    """Validate ``[emulator]`` (errors name the file and key). Sub-tables other than ``card``
    and ``sensors`` are left to the other emulators."""
    data = config.raw.get("emulator", {})
    s = Section(data, config.file, "emulator")
    settings = EmulatorSettings(
        endpoint=check_endpoint(s, "endpoint", s.string("endpoint", endpoints.DAQ_EMULATOR)),
        card=parse_card(s.section("card"), config.plant.dof),
        sensors=parse_card_sensors(s.section("sensors")),
        hold_cpu_dma_latency=s.boolean("hold_cpu_dma_latency", True),
        curve=parse_curve_server(s.section("curve")),
    )
    s.ignore(*(k for k, v in data.items() if isinstance(v, dict)))
    s.finish()
    return settings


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


@dataclass(frozen=True)
class Believed:
    """The joints' drives as ``[driver.can.joints]`` describes them (the same parser as the
    driver's): the defaults of what the emulated drives are."""

    joints: dict[str, vesc.Mounting]
    sources: dict[str, vesc.PositionSource]


def parse_can_settings(config: EmulatorConfig) -> CanDrivesSettings:
    """Validate the drives' tables; the rest of ``[driver.can]`` is the driver's."""
    if config.driver_kind != "can":
        raise ConfigError(config.file, "driver.kind",
                          f'the CAN drive emulator needs kind = "can" (got {config.driver_kind!r})')
    s = Section(config.raw, config.file).section("driver").section("can")
    drives = {name: vesc.parse_joint_drive(j)
              for name, j in s.section("joints", required=True).tables()}
    believed = Believed({n: mount for n, (mount, _) in drives.items()},
                        {n: source for n, (_, source) in drives.items()})
    drive, setups = parse_emulator_can(config.raw, config.file, config.joints, believed)
    return CanDrivesSettings(
        channel=s.string("channel", endpoints.CAN_CHANNEL),
        host=s.string("host", endpoints.CAN_EMULATOR_HOST),
        port=s.integer("port", endpoints.CAN_EMULATOR_PORT, ge=0, le=65535),
        drive=drive,
        setups=tuple(setups),
    )
