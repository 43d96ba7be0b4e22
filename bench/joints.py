"""The cost of a joint: a tick's compute time against the number of joints.

    python bench/joints.py [--seconds S] [--realtime-seconds S] [--no-emulator] [--no-realtime]

Rigs: n identical independent joints (n = 1, 2, 4, 8, 16: ``[plant.identified] joints = n``,
configs/step.toml's joint and RAC copied n times, sensor chain on) and the arm of 1 and 2
links (configs/step.toml with ``plant.kind = "arm"``, configs/two_link.toml). Each runs
experiment 1's trajectory through the real loop, and the loop's own timing statistics give the
compute time of each phase of a tick: read (driver), control (envelope + controllers +
metrics), write (in-process: the plant and the sensor chain's physics steps; through the
emulator: the link and the card's steps), publish (no log, no sinks here: the bookkeeping).

1. Lockstep in-process and through the emulator process (the daq driver's own child over
   ipc; its 16 A/D channels wire at most 8 joints): median / p99 tick compute and the phases'
   medians, in us; the cost per added joint.
2. Realtime at 5 ms and at 1 ms (physics step 0.5 ms), in-process and through the emulator:
   the tick's p99 against 20 % of the period, overruns; the largest n that fits.
Without SCHED_FIFO (not root) the realtime figures are those of a normal-priority process.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from pathlib import Path

# As `rtloop run` (rtloop/tools/cli.py) before numpy loads: one OpenBLAS thread (its idle workers
# spin on the other CPU after scipy's set-up, beside the tick being measured).
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers import make_driver  # noqa: E402
from rtloop.config.schema import parse_config  # noqa: E402
from rtloop.core.clock import make_clock  # noqa: E402
from rtloop.core.loop import Loop  # noqa: E402
from rtloop.settings.declare import read_toml  # noqa: E402

COUNTS = (1, 2, 4, 8, 16)
REALTIME: dict = {}  # [run.realtime] keys for every rig (bench/goals.py: priority, cpu)
CARD_JOINTS = 8  # 16 A/D channels, a pot and a tacho per joint


def rig(n: int | str, driver: str, clock: str, period: float, seconds: float) -> dict:
    """The config of a rig: n copies of step.toml's joint, or "arm1"/"arm2"."""
    if n == "arm2":
        data = read_toml(ROOT / "configs" / "two_link.toml")
    else:
        data = read_toml(ROOT / "configs" / "step.toml")
        if n == "arm1":
            data["plant"]["kind"] = "arm"
        else:
            data["plant"]["identified"]["joints"] = n
            joint = data["joints"].pop("joint1")
            for j in range(n):
                data["joints"][f"joint{j + 1}"] = copy.deepcopy(joint)
    data["run"].update(clock=clock, period=period, duration=seconds)
    data["run"].setdefault("realtime", {}).update(REALTIME)
    data["driver"]["kind"] = driver
    return data


def run(data: dict) -> tuple[dict, str]:
    """The run's timing statistics, and why it stopped early ("" when it ran to its end: a
    realtime run that misses ticks may trip the envelope's plausibility check)."""
    config = parse_config(data, "bench-joints.toml")
    clock = make_clock(config.run.clock, config.run.period, config.run.realtime,
                       config.run.overrun)
    loop = Loop(config, make_driver(config), clock)
    result = loop.run()
    return result.summary["timing"], "" if result.exit_code == 0 else result.message


def row(label: str, timing: dict, period: float) -> str:
    tick = timing["tick_us"]
    phases = " ".join(f"{timing[f'{p}_us']['p50']:6.1f}" for p in ("read", "control", "write",
                                                                  "publish"))
    share = tick["p99"] / (period * 1e6) * 100
    return (f"  {label:6s} {tick['p50']:7.1f} {tick['p99']:7.1f} {share:5.1f} %   {phases}"
            f"   {timing['overruns']:3d}")


def table(title: str, driver: str, clock: str, period: float, seconds: float,
          rigs: list) -> dict:
    print(f"\n{title}")
    print("  rig    tick p50    p99  p99/period   read control  write publish  overruns")
    out = {}
    for n in rigs:
        if driver == "daq" and isinstance(n, int) and n > CARD_JOINTS:
            continue
        timing, failed = run(rig(n, driver, clock, period, seconds))
        print(row(str(n), timing, period) + (f"  stopped: {failed[:60]}" if failed else ""))
        if not failed:
            out[n] = timing
    counts = [n for n in out if isinstance(n, int)]
    if len(counts) > 1:
        a, b = counts[0], counts[-1]
        slope = (out[b]["tick_us"]["p50"] - out[a]["tick_us"]["p50"]) / (b - a)
        print(f"  per added joint (median, {a} -> {b}): {slope:.1f} us")
    if clock == "realtime":
        fits = [n for n in counts if out[n]["tick_us"]["p99"] <= 0.2 * period * 1e6]
        print(f"  joints within 20 % of {period * 1e3:g} ms at p99: "
              f"{max(fits) if fits else 0} (of {counts})")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="lockstep simulated s")
    parser.add_argument("--realtime-seconds", type=float, default=4.0)
    parser.add_argument("--no-emulator", action="store_true")
    parser.add_argument("--no-realtime", action="store_true")
    args = parser.parse_args()
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())} at the start")
    rigs = [*COUNTS, "arm1", "arm2"]
    drivers = ["inprocess"] + ([] if args.no_emulator else ["daq"])
    for driver in drivers:
        where = "in-process" if driver == "inprocess" else "through the emulator process"
        table(f"lockstep, 5 ms, {where}: compute per tick (us)", driver, "lockstep", 0.005,
              args.seconds, rigs)
    if args.no_realtime:
        return
    for period in (0.005, 0.001):
        for driver in drivers:
            where = "in-process" if driver == "inprocess" else "through the emulator process"
            table(f"realtime, {period * 1e3:g} ms, {where}: compute per tick (us)", driver,
                  "realtime", period, args.realtime_seconds, list(COUNTS))


if __name__ == "__main__":
    main()
