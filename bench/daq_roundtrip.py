"""The DAQ link's speed: one tick's exchange over ipc, tcp loopback and shared memory, and the
paper's 20 s experiment through the emulator process against the in-process backend, in one
invocation.

    python bench/daq_roundtrip.py [--ticks 5000] [--repeat 3] [--realtime 5] [--json FILE]

1. Round trip of one lockstep tick's exchange (D/A write + advance one period + read the pot,
   the tacho and the ready bit), as the driver does it, over ``ipc://``, ``tcp://127.0.0.1``
   and ``shm://`` (rtloop/wire/shm.py): median, p99, max in us. Also the same exchange without
   the advance (the link and the request handling alone, no physics).
2. ``configs/step.toml`` (20 s) in lockstep, in-process vs through the emulator process
   (``driver.kind = daq``, its own child): the loop's ticks alone (first to last tick), and the
   whole run including starting and stopping the child; each as a multiple of real time, best
   and median of ``--repeat``.
3. A realtime run of ``--realtime`` seconds through the emulator (its own child over ipc, then
   over shm), at 5 ms and at 1 ms: the full tick's p50/p99/p99.9/max, overruns and missed
   ticks, per-tick read and write exchange times, the tracking against the run in lockstep.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers import make_driver  # noqa: E402
from rtloop.config.schema import load_config  # noqa: E402
from rtloop.core.clock import make_clock  # noqa: E402
from rtloop.core.loop import Loop  # noqa: E402
from rtloop.system.launch import EmulatorProcess  # noqa: E402

STEP = str(ROOT / "configs" / "step.toml")


def percentiles(samples_ns: list[int]) -> dict[str, float]:
    s = sorted(samples_ns)
    n = len(s)
    return {"median_us": s[n // 2] / 1e3, "p99_us": s[min(n - 1, int(n * 0.99))] / 1e3,
            "max_us": s[-1] / 1e3, "n": n}


EXTRA: list[str] = []  # --set overrides for every run (e.g. --no-latency-hold)


def round_trips(transport: str, ticks: int) -> dict[str, dict[str, float]]:
    config = load_config(STEP, ['driver.kind="daq"', *EXTRA])
    child = EmulatorProcess(config.raw)
    endpoint = {"ipc": child.ipc_endpoint(), "tcp": "tcp://127.0.0.1:*",
                "shm": f"shm://{child.directory.name}"}[transport]
    child.args = ["--endpoint", endpoint]
    child.start()
    try:
        driver = make_driver(load_config(STEP, [
            'driver.kind="daq"', f'driver.daq.endpoint="{child.ready["endpoint"]}"',
            "driver.daq.timeout=2.0", *EXTRA]))
        driver.open()
        driver.read()
        tick, link = [], []
        for k in range(ticks + 200):
            voltage = [6.0 if (k // 400) % 2 else -6.0]  # keep the joint near the middle
            t0 = time.perf_counter_ns()
            driver.write(voltage)  # one exchange: D/A, advance, the next tick's reads
            driver.read()
            t1 = time.perf_counter_ns()
            driver._exchange({"op": "io", "seq": -k - 1, "read": driver._reads}, "read")
            t2 = time.perf_counter_ns()
            if k >= 200:  # warmed up
                tick.append(t1 - t0)
                link.append(t2 - t1)
        driver.safe_stop()
        driver.close()
    finally:
        child.stop()
    return {"tick_exchange": percentiles(tick), "without_physics": percentiles(link)}


class TickTimes:
    """A sink noting when each tick was published."""

    def __init__(self) -> None:
        self.first = self.last = 0
        self.intervals: list[int] = []

    def record(self, row: list[float]) -> None:
        now = time.perf_counter_ns()
        if self.first:
            self.intervals.append(now - self.last)
        else:
            self.first = now
        self.last = now


def experiment(kind: str, overrides: list[str] = ()) -> dict[str, float]:
    config = load_config(STEP, [f'driver.kind="{kind}"', *overrides, *EXTRA])
    times = TickTimes()
    loop = Loop(config, make_driver(config), make_clock("lockstep", config.run.period),
                sinks=[times])
    started = time.perf_counter()
    result = loop.run()
    whole = time.perf_counter() - started
    assert result.exit_code == 0, result.message
    ticks = (times.last - times.first) * 1e-9 * result.ticks / (result.ticks - 1)
    simulated = result.ticks * config.run.period
    median_tick = sorted(times.intervals)[len(times.intervals) // 2] * 1e-9
    return {"ticks_s": ticks, "whole_s": whole, "ticks_x_real_time": simulated / ticks,
            "median_tick_us": median_tick * 1e6,
            "median_tick_x_real_time": config.run.period / median_tick,
            "whole_x_real_time": simulated / whole,
            "iae": result.summary["joints"]["joint1"]["iae"]}


def realtime(seconds: float, link: str = "shm", period: float = 0.005) -> dict[str, object]:
    config = load_config(STEP, ['driver.kind="daq"', 'run.clock="realtime"',
                                f"run.duration={seconds}", f'driver.daq.child_link="{link}"',
                                f"run.period={period}", *EXTRA])
    driver = make_driver(config)
    reads, writes = [], []
    read, write = driver.read, driver.write

    def timed_read():
        t0 = time.perf_counter_ns()
        sample = read()
        reads.append(time.perf_counter_ns() - t0)
        return sample

    def timed_write(voltages):
        t0 = time.perf_counter_ns()
        write(voltages)
        writes.append(time.perf_counter_ns() - t0)

    driver.read, driver.write = timed_read, timed_write
    loop = Loop(config, driver, make_clock("realtime", config.run.period))
    result = loop.run()
    lockstep = experiment("inprocess", [f"run.duration={seconds}", f"run.period={period}"])
    timing = result.summary["timing"]
    return {"exit": result.reason, "ticks": result.ticks, "wall_s": result.wall_time,
            "tick_us": timing["tick_us"], "overruns": timing["overruns"],
            "missed": timing["missed"],
            "read": percentiles(reads), "write": percentiles(writes),
            "iae": result.summary["joints"]["joint1"]["iae"], "iae_lockstep": lockstep["iae"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=5000, help="round trips per transport")
    parser.add_argument("--repeat", type=int, default=3, help="runs of the 20 s experiment")
    parser.add_argument("--realtime", type=float, default=5.0, help="s of realtime run (0: no)")
    parser.add_argument("--json", help="write the figures here too")
    parser.add_argument("--no-latency-hold", action="store_true",
                        help="emulator.hold_cpu_dma_latency = false (for the comparison)")
    args = parser.parse_args()
    if args.no_latency_hold:
        EXTRA.append("emulator.hold_cpu_dma_latency=false")
    figures: dict[str, object] = {"loadavg_before": os.getloadavg()[0]}
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs (other work on the "
          "machine shows in the p99 and the ratios)")

    print("1. one lockstep tick's exchange (D/A + advance 5 ms + 3 reads), us")
    for transport in ("ipc", "tcp", "shm"):
        figures[transport] = r = round_trips(transport, args.ticks)
        for name, p in r.items():
            print(f"   {transport} {name:16s} median {p['median_us']:7.1f}  p99 "
                  f"{p['p99_us']:7.1f}  max {p['max_us']:8.1f}  (n = {p['n']})")

    print(f"2. configs/step.toml, 20 s in lockstep, {args.repeat} runs each")
    for kind in ("inprocess", "daq"):
        runs = [experiment(kind) for _ in range(args.repeat)]
        figures[kind] = runs
        ticks = [r["ticks_x_real_time"] for r in runs]
        whole = [r["whole_x_real_time"] for r in runs]
        tick = statistics.median(r["median_tick_us"] for r in runs)
        print(f"   {kind:9s} ticks: best {max(ticks):6.1f}x, median "
              f"{statistics.median(ticks):6.1f}x real time; whole run: best "
              f"{max(whole):6.1f}x, median {statistics.median(whole):6.1f}x; median tick "
              f"{tick:.1f} us ({5000 / tick:.0f}x)")
    best = {k: max(r["ticks_x_real_time"] for r in figures[k]) for k in ("inprocess", "daq")}
    print("   through the process / in-process (ticks, best): "
          f"{best['daq'] / best['inprocess']:.2f}")

    for period in (0.005, 0.001) if args.realtime > 0 else ():
        for link in ("ipc", "shm"):
            figures[f"realtime_{link}_{period * 1e3:g}ms"] = r = realtime(args.realtime, link,
                                                                            period)
            t = r["tick_us"]
            print(f"3. realtime, {args.realtime:g} s at {period * 1e3:g} ms through the "
                  f"emulator over {link}: {r['exit']}, {r['ticks']} ticks; full tick p50 "
                  f"{t['p50']:.1f} p99 {t['p99']:.1f} p99.9 {t['p999']:.1f} max {t['max']:.1f} "
                  f"us; {r['overruns']} overruns, {r['missed']} missed; load "
                  f"{os.getloadavg()[0]:.2f}")
            for name in ("read", "write"):
                p = r[name]
                print(f"   {name:5s} exchange median {p['median_us']:7.1f}  p99 "
                      f"{p['p99_us']:7.1f}  max {p['max_us']:8.1f} us")
            print(f"   IAE {r['iae']:.4f} rad s (lockstep in-process: {r['iae_lockstep']:.4f})")
    figures["loadavg_after"] = os.getloadavg()[0]
    print(f"load average {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
