"""``python -m emulator.drive_server CONFIG --kind cia402|odrive [--port P]``: emulated
torque-commanded drives (CiA 402 servo drives, ODrives) as a process, on a socketcand link.

Reads ``[run]`` (the clock and the period), ``[plant]``, the joints' names (``[joints]``) and the
drives' table, ``[emulator.cia402]`` (:mod:`emulator.cia402_drive`) or ``[emulator.odrive]``
(:mod:`emulator.odrive`), puts one drive per joint on a private python-can ``virtual`` bus and
serves that bus with the socketcand protocol (:mod:`emulator.socketcand_server`) on 127.0.0.1,
as ``python -m emulator.can_server`` serves the VESC drives: python-can's stock ``socketcand``
interface connects to it, and the drives speak only their protocol, like hardware. Once it
accepts it prints one JSON line on stdout (``{"ready": true, "endpoint": "tcp://HOST:PORT",
"port": PORT, "channel": ..., ...}``, the ready line of :mod:`rtloop.system.launch`), and its
counters
on stderr when it ends (SIGINT / SIGTERM / SIGHUP, its parent's end with ``--exit-with-parent``,
or with ``--once`` when its client has gone).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import can

from emulator.plant import PlantSettings, make_plant, parse_plant_settings
from rtloop.errors import ConfigError, ExitCode
from rtloop.settings.declare import Section, apply_overrides, read_toml
from rtloop.settings.run_settings import RunSettings, parse_run
from rtloop.system import options
from rtloop.system.process import on_stop_signals, parent_watch
from rtloop.system.security import is_loopback

QUEUE_SIZE = 4096  # frames waiting at the drives, or for the TCP clients
KINDS = ("cia402", "odrive")


class Drives(Protocol):
    """What the server runs: the emulated drives of one bus."""

    stats: dict[str, int]

    def run(self, stop: threading.Event) -> None: ...

    def receive(self, timeout: float = 0.0) -> int: ...


@dataclass(frozen=True)
class DriveConfig:
    """The tables the drive server reads of a config."""

    file: str
    raw: dict[str, Any]
    run: RunSettings
    plant: PlantSettings
    joints: tuple[str, ...]

    @property
    def physics_step(self) -> float:
        return self.run.period / self.plant.substeps


def load_config(path: str | Path, overrides: Sequence[str] = (),
                name: str | None = None) -> DriveConfig:
    """Read, override and validate what the drive server needs of a config (ConfigError)."""
    file = name or str(path)
    data = apply_overrides(read_toml(path), overrides, file)
    top = Section(data, file)
    run = parse_run(top.section("run", required=True))
    plant = parse_plant_settings(top.section("plant", required=True), run.period)
    joints = tuple(n for n, _ in top.section("joints", required=True).tables())
    if not joints:
        raise ConfigError(file, "joints", "no joint tables")
    return DriveConfig(file, data, run, plant, joints)


def build_drives(config: DriveConfig, kind: str, bus: can.BusABC) -> Drives:
    """The emulated drives of ``kind`` for ``config`` on ``bus`` (lockstep if the run is)."""
    h = config.physics_step
    plant = make_plant(config.plant.kind, config.plant.params, h)
    period = config.run.period if config.run.clock == "lockstep" else None
    table = Section(config.raw, config.file).section("emulator").section(kind)
    if kind == "cia402":
        from emulator.cia402_drive import Cia402Emulator, parse_drives
        params, setups = parse_drives(table, config.joints)
        return Cia402Emulator(bus, plant, setups, params, h, period)
    if kind == "odrive":
        from emulator.odrive import OdriveEmulator, parse_axes
        odrive, axes = parse_axes(table, config.joints)
        return OdriveEmulator(bus, plant, axes, odrive, h, period)
    raise ConfigError(config.file, "--kind", f"no drive kind {kind!r} ({', '.join(KINDS)})")


def serve(config: DriveConfig, kind: str, channel: str = "can0", host: str = "127.0.0.1",
          port: int = 0, once: bool = False, ready: Callable[[str, int], None] | None = None,
          stop: threading.Event | None = None) -> dict[str, dict]:
    """Serve the emulated drives until ``stop`` (or the client left, ``once``); the counters."""
    from emulator.socketcand_server import SocketcandServer, serve_drives

    stop = stop or threading.Event()
    name = f"rtloop-drives-{uuid.uuid4().hex}"  # a private virtual bus: drives + server only
    drive_bus = can.Bus(interface="virtual", channel=name, rx_queue_size=QUEUE_SIZE)
    hub_bus = can.Bus(interface="virtual", channel=name, rx_queue_size=QUEUE_SIZE)
    try:
        drives = build_drives(config, kind, drive_bus)
        server = SocketcandServer(hub_bus, channel, host, port)
    except (OSError, ConfigError):
        drive_bus.shutdown()
        hub_bus.shutdown()
        raise
    serve_drives(drives, server, (drive_bus, hub_bus), stop, once, ready, "drives")
    return {"drives": dict(drives.stats), "socketcand": dict(server.stats)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m emulator.drive_server",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("config", help="the run's TOML config")
    parser.add_argument("--kind", choices=KINDS, required=True, help="the drives to emulate")
    parser.add_argument("--channel", default="can0", help="the bus the server offers")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (loopback)")
    parser.add_argument("--port", type=options.number(int, 0, 65535), default=0,
                        help="TCP port (0: any free port, told in the ready line)")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), help="override run.clock")
    parser.add_argument("--once", action="store_true", help="exit when the client has gone")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (repeatable)")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the process that started this one ends")
    parser.add_argument("--config-name", metavar="PATH",
                        help="the config's original path, for messages")
    args = parser.parse_args(argv)
    overrides = list(args.set)
    if args.clock:
        overrides.append(f"run.clock={json.dumps(args.clock)}")
    stop = threading.Event()
    if not is_loopback(f"tcp://{args.host}:{args.port}"):
        print(f"emulator: warning: the socketcand server listens on {args.host}, beyond "
              "loopback, with no authentication (socketcand has none: use an ssh tunnel)",
              file=sys.stderr)
    if args.exit_with_parent:
        parent_gone = parent_watch()

        def watch_parent() -> None:
            while not stop.wait(0.2):
                if parent_gone():
                    stop.set()
        threading.Thread(target=watch_parent, daemon=True, name="parent-watch").start()
    try:
        config = load_config(args.config, overrides, args.config_name)

        def ready(host: str, bound: int) -> None:
            print(json.dumps({"ready": True, "endpoint": f"tcp://{host}:{bound}", "host": host,
                              "port": bound, "channel": args.channel, "kind": args.kind,
                              "clock": config.run.clock, "pid": os.getpid()}), flush=True)

        with on_stop_signals(lambda _name: stop.set()):
            stats = serve(config, args.kind, args.channel, args.host, args.port, args.once,
                          ready, stop)
    except ConfigError as exc:
        print(f"emulator: config error: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    except OSError as exc:
        print(f"emulator: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return ExitCode.DRIVER
    counts = ", ".join(f"{k} {v}" for k, v in stats["drives"].items() if v)
    s = stats["socketcand"]
    print(f"emulator: {args.kind} drives: {counts}; socketcand: {s['connections']} connections, "
          f"{s['malformed']} malformed, {s['unsupported']} unsupported", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
