"""Soak: a long realtime run, the other core loaded, and what it did to time, memory and the log.

    python bench/soak.py [--minutes 10] [--config configs/step.toml] [--set KEY=VALUE ...]
                         [--no-load]

Runs ``rtloop run CONFIG --clock realtime`` for the given time (the trajectory's signals repeat:
the run's duration is set to the soak's), with ``stress-ng --cpu 1`` on the other core unless
``--no-load``, and samples the run's resident memory (``/proc/PID/status`` VmRSS) every second.
At the end it prints: ticks expected and done, overruns and missed ticks, lateness percentiles
and maximum (from the run's timing statistics, if the scheduler keeps them), RSS at start (after
10 s of warm-up), at the end and its growth, and whether the run log holds every tick (rows ==
ticks, t consecutive, a closing record).

The default config runs the emulator process behind the DAQ driver when that backend is there
(``--set driver.kind=daq``); pass ``--set`` to choose.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rtloop.runner.runlog import read_log  # noqa: E402


def rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--config", default=str(ROOT / "configs" / "step.toml"))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--no-load", action="store_true", help="do not load the other core")
    parser.add_argument("--cpu", type=int, help="the loop's CPU (default: the last one)")
    parser.add_argument("--stall-us", type=float, default=1000.0,
                        help="explain every tick later or longer than this (0: off; 1000)")
    args = parser.parse_args()

    seconds = args.minutes * 60.0
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    load = None
    if not args.no_load:
        if shutil.which("stress-ng") is None:
            print("stress-ng not found: apt-get install -y stress-ng (or pass --no-load)")
            return 2
        others = sorted(os.sched_getaffinity(0) - {cpu}) or [cpu]
        load = subprocess.Popen(["stress-ng", "--cpu", "1", "--taskset",
                                 ",".join(map(str, others)), "--timeout",
                                 f"{int(seconds) + 60}s", "--quiet"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with tempfile.TemporaryDirectory(prefix="rtloop-soak-") as tmp:
        log, summary = Path(tmp) / "soak.rtlog", Path(tmp) / "soak.json"
        command = [sys.executable, "-m", "rtloop", "run", args.config, "--clock", "realtime",
                   "--duration", str(seconds), "--log", str(log), "--summary", str(summary)]
        # The loop on its own CPU (the companion and the emulator then run on the others),
        # and the stall probe on: each stall is explained in the summary.
        for s in [f"run.realtime.cpu={cpu}", f"run.realtime.stall_us={args.stall_us!r}",
                  *args.set]:
            command += ["--set", s]
        print("running:", " ".join(command[2:]), f"({args.minutes:g} min, other core "
              f"{'idle' if load is None else 'loaded by stress-ng'})", flush=True)
        started = time.monotonic()
        run = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
        samples: list[tuple[float, int]] = []
        while run.poll() is None:
            time.sleep(1.0)
            kib = rss_kib(run.pid)
            if kib is not None:
                samples.append((time.monotonic() - started, kib))
        output = run.stdout.read() if run.stdout else ""
        if load is not None:
            load.terminate()
            load.wait()
        print(output.strip())
        if not summary.exists():
            print(f"the run wrote no summary (exit {run.returncode})")
            return 1
        result = json.loads(summary.read_text())
        data = read_log(log)
    expected = round(seconds / result["period"])
    warm = [kib for t, kib in samples if t >= 10.0] or [kib for _, kib in samples]
    timing = result.get("timing", {})
    missed = int(timing.get("missed", 0))
    run = result["ticks"] - missed  # the skip policy leaves grid points out: not run, not logged
    t = data.column("t")
    steps = (t[1:] - t[:-1]) / result["period"] if len(t) > 1 else t[:0]
    # t goes up one period a tick, or more where the overrun policy skipped grid points
    on_grid = bool(len(steps) == 0 or (abs(steps - steps.round()).max() < 1e-6
                                        and steps.min() > 0.5))
    skipped = int((steps.round() - 1).sum()) if len(steps) else 0
    print("\nsoak figures")
    print(f"  exit: {result['exit_reason']} (code {result['exit_code']})")
    print(f"  grid ticks: {result['ticks']} of {expected}; run: {run}; skipped by the overrun "
          f"policy: {missed}")
    if timing:
        late, tick = timing["lateness_us"], timing["tick_us"]
        print(f"  overruns: {timing['overruns']}; lateness p50 {late['p50']:.1f} / p99 "
              f"{late['p99']:.1f} / p99.9 {late['p999']:.1f} / max {late['max']:.1f} us; "
              f"tick p99 {tick['p99']:.1f} us, max {tick['max']:.1f} us")
        stalls = timing.get("stalls")
        if stalls:
            causes = ", ".join(f"{n} {c}" for c, n in sorted(stalls["causes"].items(),
                                                             key=lambda item: -item[1]))
            print(f"  stalls over {stalls['threshold_us']:g} us: {stalls['stalls']} "
                  f"({causes or 'none'})")
    else:
        print("  (no timing statistics in the summary)")
    if warm:
        print(f"  RSS: {warm[0] / 1024:.1f} MiB after warm-up, {warm[-1] / 1024:.1f} MiB at the "
              f"end, growth {(warm[-1] - warm[0]) / 1024:+.2f} MiB (peak "
              f"{max(warm) / 1024:.1f} MiB)")
    complete = len(data.data) == run and on_grid and skipped == missed
    print(f"  log: {len(data.data)} rows for {run} ticks run, t on the grid: {on_grid}, gaps = "
          f"skipped ticks: {skipped == missed}, closing record: {data.end is not None}, "
          f"complete: {complete}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
