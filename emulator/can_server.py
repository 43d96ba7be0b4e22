"""``python -m emulator.can_server CONFIG [--port P]``: the emulated CAN drives as a process.

Reads the same config as ``rtloop run`` (``[plant]``, ``[run]`` for the clock and the period,
``[driver.can]`` for the drives' ids and mounting as the driver believes them, ``[emulator.can]``
for what the drives are: their app settings and, per joint, how they really are), puts the
drives (:mod:`emulator.can_drive`) on a private python-can ``virtual`` bus and serves that bus
with the socketcand protocol (:mod:`emulator.socketcand_server`) on 127.0.0.1, channel
``[driver.can] channel``. The controller connects with python-can's stock ``socketcand``
interface. It prints ``listening on HOST:PORT channel CHANNEL`` on stdout once
it accepts, its counters on stderr when it ends (SIGINT / SIGTERM, or with ``--once`` when its
client has gone).

:func:`spawn` starts it as a child of the controller (``spawn_emulator = true``).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from rtloop.config import Config, load_config, parse_config
from rtloop.errors import ConfigError, DriverError, ExitCode
from rtloop.security import is_loopback

READY = "listening on"
QUEUE_SIZE = 4096  # frames waiting at the drives, or for the TCP clients


def _mounts(config: Config) -> list:
    if config.driver_kind != "can":
        raise ConfigError(config.file, "driver.kind",
                          f'the CAN drive emulator needs kind = "can" (got {config.driver_kind!r})')
    return [config.driver.joints[j.name] for j in config.joints]


def build_drives(config: Config, bus: can.BusABC):
    """The emulated drives of ``config`` on ``bus``, with their plant (lockstep if the run is)."""
    from emulator.can_drive import CanDriveEmulator, parse_emulator_can
    from emulator.plant import make_plant

    _mounts(config)
    params, setups = parse_emulator_can(config.raw, config.file,
                                        [j.name for j in config.joints], config.driver)
    h = config.run.period / config.physics_substeps
    plant = make_plant(config.plant_kind, config.plant, h)
    period = config.run.period if config.run.clock == "lockstep" else None
    return CanDriveEmulator(bus, plant, setups, params, h, period)


def serve(config: Config, host: str = "127.0.0.1", port: int = 0, once: bool = False,
          ready: Callable[[str, int], None] | None = None,
          stop: threading.Event | None = None) -> dict[str, dict]:
    """Serve the emulated drives of ``config`` until ``stop`` (or the client left, ``once``).

    ``ready(host, port)`` is called once the server accepts. Returns the counters, each
    drive's last commanded duty (``duty_set``, by controller id) and the voltages the drives
    apply when it ends (``voltages``, plant side).
    """
    from emulator.socketcand_server import SocketcandServer

    _mounts(config)
    stop = stop or threading.Event()
    name = f"rtloop-can-{uuid.uuid4().hex}"  # a private virtual bus: drives + server only
    # Bounded queues: a client that floods the bus is slowed to what the drives take (the
    # server's send waits), it cannot grow the server's memory.
    drive_bus = can.Bus(interface="virtual", channel=name, rx_queue_size=QUEUE_SIZE)
    hub_bus = can.Bus(interface="virtual", channel=name, rx_queue_size=QUEUE_SIZE)
    drives = build_drives(config, drive_bus)
    try:
        server = SocketcandServer(hub_bus, config.driver.channel, host, port)
    except OSError:
        drive_bus.shutdown()
        hub_bus.shutdown()
        raise
    runner = threading.Thread(target=drives.run, args=(stop,), daemon=True, name="can-drives")
    runner.start()
    try:
        if ready is not None:
            ready(server.host, server.port)
        server.serve(stop, once=once)
    finally:
        stop.set()
        runner.join(2.0)
        drives.receive(0.05)  # the client's last frames (its safe stop) still reach the drives
        drive_bus.shutdown()
        hub_bus.shutdown()
    return {"drives": dict(drives.stats), "socketcand": dict(server.stats),
            "duty_set": {d.mount.controller_id: d.duty_set for d in drives.drives},
            "voltages": drives.applied_voltages()}


def _load(path: str, overrides: list[str]) -> Config:
    if path.endswith(".json"):  # what spawn() writes: the controller's config, overrides applied
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(path, "", f"cannot read: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(path, "", "not a JSON object")
        return parse_config(data, str(data.pop("_file", path)))
    return load_config(path, overrides)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m emulator.can_server",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("config", help="the run's TOML config (with [driver] kind = \"can\")")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (loopback)")
    parser.add_argument("--port", type=int, help="TCP port (default [driver.can] port; "
                                                 "0: any free port, printed)")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), help="override run.clock")
    parser.add_argument("--once", action="store_true", help="exit when the client has gone")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (repeatable)")
    args = parser.parse_args(argv)
    overrides = list(args.set)
    if args.clock:
        overrides.append(f"run.clock={json.dumps(args.clock)}")
    try:
        config = _load(args.config, overrides)
        _mounts(config)  # (rtloop.config has validated [emulator.can] too)
    except ConfigError as exc:
        print(f"emulator: config error: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    port = args.port if args.port is not None else config.driver.port
    if not is_loopback(f"tcp://{args.host}:{port}"):
        print(f"emulator: warning: the socketcand server listens on {args.host}, beyond "
              "loopback, with no authentication (socketcand has none: use an ssh tunnel)",
              file=sys.stderr)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())

    def ready(host: str, bound: int) -> None:
        print(f"{READY} {host}:{bound} channel {config.driver.channel} "
              f"({config.run.clock})", flush=True)

    try:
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


# ---------------------------------------------------------------------------- spawning


class SpawnedServer:
    """A ``python -m emulator.can_server`` child process and the port it serves."""

    def __init__(self, process: subprocess.Popen, port: int) -> None:
        self.process = process
        self.port = port

    def stop(self, grace: float = 2.0, timeout: float = 5.0) -> None:
        """Let it end by itself (``--once``: its client has gone, after its last frames), then
        SIGTERM, then SIGKILL."""
        for ask in (None, self.process.terminate, self.process.kill):
            if ask is not None:
                ask()
            try:
                self.process.wait(grace if ask is None else timeout)
                break
            except subprocess.TimeoutExpired:
                continue
        if self.process.stdout is not None:
            self.process.stdout.close()


def spawn(config: Config, timeout: float = 15.0) -> SpawnedServer:
    """Start the emulated drives of ``config`` on a free loopback port; wait until they accept.

    The child gets the controller's config as validated (``--set`` overrides applied) through a
    JSON file, so both sides see the same plant, clock and drives.
    """
    with tempfile.TemporaryDirectory(prefix="rtloop-can-") as tmp:
        path = Path(tmp) / "config.json"
        data: dict[str, Any] = dict(config.raw, _file=config.file)
        path.write_text(json.dumps(data, default=str), encoding="utf-8")
        command = [sys.executable, "-m", "emulator.can_server", str(path), "--port", "0",
                   "--once", "--host", config.driver.host]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        try:  # its own session: a Ctrl-C at the terminal stops the run, which then stops it
            process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True, env=env,
                                       start_new_session=True)
        except OSError as exc:
            raise DriverError(f"cannot start the emulated CAN drive: {exc}") from None
        deadline = time.monotonic() + timeout
        line = ""
        while time.monotonic() < deadline:
            ready, _, _ = select.select([process.stdout], [], [], 0.1)
            if ready:
                line = process.stdout.readline()
                if line.startswith(READY) or not line:
                    break
            elif process.poll() is not None:
                break
        if not line.startswith(READY):
            SpawnedServer(process, 0).stop(grace=0.0)
            raise DriverError(f"the emulated CAN drive did not start within {timeout:g} s "
                              f"(exit {process.returncode}): see its messages above")
    port = int(line.split()[2].rsplit(":", 1)[1])
    return SpawnedServer(process, port)


if __name__ == "__main__":
    sys.exit(main())
