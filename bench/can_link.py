"""CAN link figures: the tick round trip and the frame rates over socketcand on loopback.

    python bench/can_link.py [--ticks 4000] [--seconds 2]

1. Tick round trip, lockstep: ``driver.write`` (SET_DUTY out) then ``driver.read`` (fresh
   STATUS, STATUS_4, STATUS_5 in) of drivers/can.py against the emulated drive in its own
   process (emulator/can_server.py, python-can's stock socketcand client): median, p99, max;
   the same against the drive in a thread on python-can's virtual bus, the baseline of the
   same invocation, and the ratio.
2. The whole of experiment 1 (configs/can_step.toml, 4000 ticks) through the Loop: wall time.
3. Frames per second, realtime drive: the controller's client sending SET_DUTY back to back
   (counted by the drive), and the drive's status frames the client receives when asked for
   ever higher status rates.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from drivers import make_driver  # noqa: E402
from emulator import can_server  # noqa: E402
from emulator.config import parse_emulator_config  # noqa: E402
from rtloop.config.schema import load_config  # noqa: E402
from rtloop.core.clock import make_clock  # noqa: E402
from rtloop.core.loop import Loop  # noqa: E402
from rtloop.system.launch import EmulatorProcess  # noqa: E402
from rtloop.wire import vesc  # noqa: E402

STEP = ROOT / "configs" / "can_step.toml"


def percentile(values: list[float], p: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(p / 100.0 * len(ordered)))]


def round_trips(driver, ticks: int) -> list[float]:
    """Microseconds from each command out to its fresh status in."""
    driver.open()
    try:
        driver.read()
        out = []
        for k in range(ticks):
            volts = 6.0 if (k // 200) % 2 else -6.0  # a square wave: the motor moves
            t0 = time.perf_counter_ns()
            driver.write([volts])
            driver.read()
            out.append((time.perf_counter_ns() - t0) * 1e-3)
        return out
    finally:
        driver.safe_stop()
        driver.close()


def socketcand_round_trips(ticks: int) -> list[float]:
    return round_trips(make_driver(load_config(STEP)), ticks)


def virtual_round_trips(ticks: int) -> list[float]:
    config = load_config(STEP, ['driver.can.interface="virtual"', 'driver.can.channel="bench"',
                                "driver.can.spawn_emulator=false"])
    bus = can.Bus(interface="virtual", channel="bench")
    drives = can_server.build_drives(parse_emulator_config(config.raw, config.file), bus)
    stop = threading.Event()
    thread = threading.Thread(target=drives.run, args=(stop,), daemon=True)
    thread.start()
    try:
        return round_trips(make_driver(config), ticks)
    finally:
        stop.set()
        thread.join()
        bus.shutdown()


def describe(name: str, us: list[float]) -> float:
    median = statistics.median(us)
    print(f"  {name:<34} median {median:7.0f} us   p99 {percentile(us, 99):7.0f} us   "
          f"max {max(us):7.0f} us   ({len(us)} ticks, {1e6 / statistics.mean(us):6.0f} ticks/s"
          f", {4e6 / statistics.mean(us):6.0f} frames/s)")
    return median


def experiment_1() -> None:
    config = load_config(STEP)
    loop = Loop(config, make_driver(config), make_clock("lockstep", config.run.period))
    result = loop.run()
    wall = result.wall_time
    print(f"  {result.ticks} ticks in {wall:.2f} s wall: {result.ticks / wall:.0f} ticks/s, "
          f"{config.run.duration / wall:.1f}x real time ({result.reason})")


def realtime_config(status_rate: float, physics_step: float = 0.0005):
    return load_config(STEP, ['run.clock="realtime"', f"plant.physics_step={physics_step}",
                              f"emulator.can.status_rate_1_hz={round(status_rate)}",
                              "emulator.can.timeout_ms=100000.0"])


def spawn(config) -> tuple[EmulatorProcess, int]:
    """The emulated drive of ``config`` as a child process, and the port it serves."""
    server = EmulatorProcess(config.raw, module="emulator.can_server", args=["--port", "0"],
                             config_name=str(STEP))
    return server, server.start()["port"]


def connect(port: int) -> can.BusABC:
    return can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port,
                   tcp_tune=True)


def command_flood(seconds: float) -> None:
    """SET_DUTY frames back to back from the stock client; the drive counts them."""
    server, port = spawn(realtime_config(50.0))
    bus = connect(port)
    try:
        duty = can.Message(arbitration_id=vesc.frame_id(vesc.SET_DUTY, 1),
                           data=vesc.encode_set_duty(0.1), is_extended_id=True)
        sent = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(100):
                bus.send(duty)
            sent += 100
        # A PING after them: its PONG comes once the drive has taken every frame before it.
        bus.send(can.Message(arbitration_id=vesc.frame_id(vesc.PING, 1),
                             data=vesc.encode_ping(254), is_extended_id=True))
        while True:
            msg = bus.recv(30.0)
            if msg is None or vesc.split_id(msg.arbitration_id)[0] == vesc.PONG:
                break
        elapsed = time.perf_counter() - t0
        print(f"  controller -> drive: {sent} SET_DUTY in {elapsed:.2f} s = "
              f"{sent / elapsed:8.0f} frames/s taken by the drive")
    finally:
        bus.shutdown()
        server.stop()


def status_flood(seconds: float) -> None:
    """Status frames the stock client receives, for rising status rates."""
    for rate, step in ((1000.0, 0.0005), (2000.0, 0.0005), (5000.0, 0.0001),
                       (10000.0, 0.0001)):
        server, port = spawn(realtime_config(rate, step))
        bus = connect(port)
        try:
            bus.send(can.Message(arbitration_id=vesc.frame_id(vesc.SET_DUTY, 1),
                                 data=vesc.encode_set_duty(0.1), is_extended_id=True))
            while bus.recv(0.5) is not None and bus.recv(0.0) is None:
                pass
            got = 0
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                if bus.recv(0.1) is not None:
                    got += 1
            elapsed = time.perf_counter() - t0
            print(f"  drive -> controller at {rate:6.0f} status sets/s "
                  f"(asked {3 * rate:6.0f} frames/s): {got / elapsed:8.0f} frames/s received")
        finally:
            bus.shutdown()
            server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=4000)
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args()
    print("tick round trip, lockstep (SET_DUTY out -> STATUS, STATUS_4, STATUS_5 in):")
    socketcand = describe("socketcand, drive in a process", socketcand_round_trips(args.ticks))
    virtual = describe("virtual bus, drive in a thread", virtual_round_trips(args.ticks))
    print(f"  ratio socketcand / virtual (median): {socketcand / virtual:.1f}")
    print("experiment 1 through the spawned drive (rtloop's Loop, lockstep):")
    experiment_1()
    print("frames per second over socketcand, realtime drive:")
    command_flood(args.seconds)
    status_flood(args.seconds)


if __name__ == "__main__":
    main()
