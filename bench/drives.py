"""The tick through each emulated bus drive, realtime, at 5 ms and at 1 kHz, in one invocation.

    python bench/drives.py [--seconds 3]

For each drive path, its driver against its emulated drive spawned as its own process on a
socketcand link on loopback (python-can's stock client), in the realtime clock (the drive on
the wall clock), a tick paced at the period: ``driver.read()`` then ``driver.write()`` of a
slow sine (0.2 V or 0.2 rad/s, so the motor moves), each timed:

- VESC (``configs/can_step.toml``, drivers/can.py: SET_DUTY out; read takes the newest STATUS,
  STATUS_4, STATUS_5, the drive sending them at the loop rate): the baseline;
- CiA 402 (``configs/canopen_step.toml``, drivers/canopen.py: RPDO + SYNC out; read waits for
  the two TPDOs of the last SYNC);
- ODrive (``configs/odrive_step.toml``, drivers/odrive.py: Set_Input_Vel + a
  Get_Encoder_Estimates request out; read waits for the answer, and reads the heartbeats).

Per path and period: median, p99, p99.9 and max of read, write and the tick (read + write), in
us, the first 50 ticks left out (the link warming up), and the ticks that overran the period.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers import make_driver  # noqa: E402
from rtloop.config.schema import load_config  # noqa: E402

WARMUP = 50
PATHS = (
    ("VESC (can)", "can_step.toml", lambda hz: [
        f"emulator.can.status_rate_1_hz={round(hz)}", "emulator.can.timeout_ms=100000.0",
        "driver.can.status_timeout_ms=200.0"]),
    ("CiA 402 (canopen)", "canopen_step.toml", lambda hz: [
        "driver.canopen.tpdo_timeout_ms=200.0"]),
    ("ODrive (odrive)", "odrive_step.toml", lambda hz: [
        "driver.odrive.estimates_timeout_ms=200.0",
        "emulator.odrive.joints.joint1.watchdog_timeout=2.0",
        "driver.odrive.watchdog_timeout_ms=2000.0"]),
)


def percentile(values: list[float], p: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(p / 100.0 * len(ordered)))]


def ticks(config_name: str, period: float, overrides: list[str],
          seconds: float) -> tuple[list[float], list[float], int]:
    """Read and write times (us) of each tick, paced at ``period``; the overruns."""
    config = load_config(ROOT / "configs" / config_name,
                         ['run.clock="realtime"', f"run.period={period}", *overrides])
    driver = make_driver(config)
    driver.open()
    reads, writes, overruns = [], [], 0
    try:
        n = round(seconds / period) + WARMUP
        start = time.perf_counter()
        for k in range(n):
            due = start + k * period
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            t0 = time.perf_counter_ns()
            driver.read()
            t1 = time.perf_counter_ns()
            driver.write([0.2 * math.sin(2.0 * math.pi * k * period)])
            t2 = time.perf_counter_ns()
            if k >= WARMUP:
                reads.append((t1 - t0) * 1e-3)
                writes.append((t2 - t1) * 1e-3)
                overruns += (t2 - t0) * 1e-9 > period
    finally:
        driver.safe_stop()
        driver.close()
    return reads, writes, overruns


def figures(us: list[float]) -> str:
    return (f"{statistics.median(us):7.0f} {percentile(us, 99):7.0f} "
            f"{percentile(us, 99.9):7.0f} {max(us):7.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="per path and period")
    args = parser.parse_args()
    print("tick through each emulated drive, realtime, socketcand on loopback "
          "(us: median p99 p99.9 max)")
    for period in (0.005, 0.001):
        print(f"period {period * 1e3:g} ms ({1 / period:.0f} Hz):")
        for name, config_name, overrides in PATHS:
            reads, writes, overruns = ticks(config_name, period, overrides(1 / period),
                                            args.seconds)
            total = [r + w for r, w in zip(reads, writes)]
            print(f"  {name:<18} read {figures(reads)} | write {figures(writes)} | "
                  f"tick {figures(total)} | {len(total)} ticks, {overruns} over the period",
                  flush=True)


if __name__ == "__main__":
    main()
