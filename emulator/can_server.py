"""``python -m emulator.can_server CONFIG [--port P]``: the emulated CAN drives as a process.

Reads the same config as ``rtloop run`` (``[plant]``, ``[run]`` for the clock and the period,
``[driver.can]`` for the drives' ids and mounting as the driver believes them, ``[emulator.can]``
for what the drives are: their app settings and, per joint, how they really are;
:func:`emulator.config.parse_can_settings`), puts the drives (:mod:`emulator.can_drive`) on a
private python-can ``virtual`` bus and serves that bus with the socketcand protocol
(:mod:`emulator.socketcand_server`) on 127.0.0.1, channel ``[driver.can] channel``. The
controller connects with python-can's stock ``socketcand`` interface. Once it accepts it prints
one JSON line on stdout, ``{"ready": true, "endpoint": "tcp://HOST:PORT", "port": PORT,
"channel": ..., ...}`` (the ready line of :mod:`rtloop.system.launch`, which starts it as the CAN
driver's child), and its counters on stderr when it ends (SIGINT / SIGTERM / SIGHUP, the end of
its parent with ``--exit-with-parent``, or with ``--once`` when its client has gone).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import uuid
from collections.abc import Callable

import can

from emulator.config import (
    CanDrivesSettings,
    EmulatorConfig,
    load_emulator_config,
    parse_can_settings,
)
from rtloop.errors import ConfigError, ExitCode
from rtloop.system import options
from rtloop.system.process import on_stop_signals, parent_watch
from rtloop.system.security import is_loopback

QUEUE_SIZE = 4096  # frames waiting at the drives, or for the TCP clients


def build_drives(config: EmulatorConfig, bus: can.BusABC,
                 drives: CanDrivesSettings | None = None):
    """The emulated drives of ``config`` on ``bus``, with their plant (lockstep if the run is)."""
    from emulator.can_drive import CanDriveEmulator
    from emulator.plant import make_plant

    drives = drives or parse_can_settings(config)
    h = config.physics_step
    plant = make_plant(config.plant.kind, config.plant.params, h)
    period = config.run.period if config.run.clock == "lockstep" else None
    return CanDriveEmulator(bus, plant, list(drives.setups), drives.drive, h, period)


def serve(config: EmulatorConfig, host: str = "127.0.0.1", port: int = 0, once: bool = False,
          ready: Callable[[str, int], None] | None = None,
          stop: threading.Event | None = None) -> dict[str, dict]:
    """Serve the emulated drives of ``config`` until ``stop`` (or the client left, ``once``).

    ``ready(host, port)`` is called once the server accepts. Returns the counters, each
    drive's last commanded duty (``duty_set``, by controller id) and the voltages the drives
    apply when it ends (``voltages``, plant side).
    """
    from emulator.socketcand_server import SocketcandServer, serve_drives

    settings = parse_can_settings(config)
    stop = stop or threading.Event()
    name = f"rtloop-can-{uuid.uuid4().hex}"  # a private virtual bus: drives + server only
    # Bounded queues: a client that floods the bus is slowed to what the drives take (the
    # server's send waits), it cannot grow the server's memory.
    drive_bus = can.Bus(interface="virtual", channel=name, rx_queue_size=QUEUE_SIZE)
    hub_bus = can.Bus(interface="virtual", channel=name, rx_queue_size=QUEUE_SIZE)
    drives = build_drives(config, drive_bus, settings)
    try:
        server = SocketcandServer(hub_bus, settings.channel, host, port)
    except OSError:
        drive_bus.shutdown()
        hub_bus.shutdown()
        raise
    serve_drives(drives, server, (drive_bus, hub_bus), stop, once, ready, "can-drives")
    return {"drives": dict(drives.stats), "socketcand": dict(server.stats),
            "duty_set": {d.mount.controller_id: d.duty_set for d in drives.drives},
            "voltages": drives.applied_voltages()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m emulator.can_server",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("config", help="the run's TOML config (with [driver] kind = \"can\")")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (loopback)")
    parser.add_argument("--port", type=options.number(int, 0, 65535),
                        help="TCP port (default [driver.can] port; 0: any free port, told in "
                             "the ready line)")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), help="override run.clock")
    parser.add_argument("--once", action="store_true", help="exit when the client has gone")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (repeatable)")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the process that started this one ends")
    parser.add_argument("--config-name", metavar="PATH",
                        help="the config's original path, for messages and relative paths "
                             "(when CONFIG is a launcher's copy of it)")
    args = parser.parse_args(argv)
    overrides = list(args.set)
    if args.clock:
        overrides.append(f"run.clock={json.dumps(args.clock)}")
    try:
        config = load_emulator_config(args.config, overrides, args.config_name)
        settings = parse_can_settings(config)
    except ConfigError as exc:
        print(f"emulator: config error: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    port = args.port if args.port is not None else settings.port
    if not is_loopback(f"tcp://{args.host}:{port}"):
        print(f"emulator: warning: the socketcand server listens on {args.host}, beyond "
              "loopback, with no authentication (socketcand has none: use an ssh tunnel)",
              file=sys.stderr)
    stop = threading.Event()
    if args.exit_with_parent:
        parent_gone = parent_watch()

        def watch_parent() -> None:
            while not stop.wait(0.2):
                if parent_gone():
                    stop.set()
        threading.Thread(target=watch_parent, daemon=True, name="parent-watch").start()

    def ready(host: str, bound: int) -> None:
        print(json.dumps({"ready": True, "endpoint": f"tcp://{host}:{bound}", "host": host,
                          "port": bound, "channel": settings.channel,
                          "clock": config.run.clock, "pid": os.getpid()}), flush=True)

    try:
        with on_stop_signals(lambda _name: stop.set()):
            stats = serve(config, args.host, port, args.once, ready, stop)
    except OSError as exc:
        print(f"emulator: cannot serve on {args.host}:{port}: {exc}", file=sys.stderr)
        return ExitCode.DRIVER
    d, s = stats["drives"], stats["socketcand"]
    print(f"emulator: {d['runs']} runs ({d['refused_runs']} refused: another clock), "
          f"{d['commands']} commands, {d['frames_out']} frames out, ignored "
          f"{d['foreign']} foreign / {d['unknown']} unknown / {d['malformed']} malformed, "
          f"{d['timeouts']} command timeouts; socketcand: {s['connections']} connections, "
          f"{s['malformed']} malformed, {s['unsupported']} unsupported; motors at "
          f"{', '.join(f'{v:+.2f}' for v in stats['voltages'])} V", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
