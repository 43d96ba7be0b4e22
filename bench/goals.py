"""Every performance goal in one invocation, one table: each goal, the figure
measured, the baseline of the same invocation (cyclictest, or the goal's own target where no
C program compares), the ratio, met or not.

    sudo python bench/goals.py                 # 60 s per realtime measurement, ~10 min
    sudo python bench/goals.py --seconds 5     # a short trial (~2 min)
    sudo python bench/goals.py --json out.json
    sudo python bench/goals.py --install       # apt-get install rt-tests stress-ng if missing
    sudo python bench/goals.py --seconds 600 --long --only loaded   # the long loaded run, 30 min

In order, on one CPU (the last one; ``--cpu``) at SCHED_FIFO 80, with the other processes'
threads moved off that CPU while each measurement runs (``[run.realtime] isolate`` for rtloop,
the same code around cyclictest, so both see the same machine; ``--no-isolate``: left there):

1. idle, 5 ms: cyclictest, then the rtloop realtime clock with a trivial tick
   (``bench/jitter.py``): p99.9 and max lateness against cyclictest's, overruns;
2. the same with stress-ng on the other CPU(s) (``--stress``, jitter.py's default);
3. the full RAC tick (configs/step.toml) through the local emulator process (the daq
   driver's own child over shm, on the loop's CPU one priority below): tick p99 < 250 us;
4. the same at 1 kHz (period 1 ms, after cyclictest at 1 ms): p99 < 200 us, 0 overruns;
   at 2 kHz (period 0.5 ms, after cyclictest at 0.5 ms): p99 < 250 us, overruns at or below
   cyclictest's late wake-ups beyond the same budget; and the 7-joint arm of
   configs/arm7.toml at 1 kHz: p99 < 300 us, overruns at or below cyclictest's;
5. the cost of a joint (``bench/joints.py``): n = 1..16 joints realtime at 5 ms in-process and
   1..8 through the emulator (``--joint-seconds`` each): the most whose tick p99 fits 20 %;
6. lockstep throughput (``bench/lockstep.py``): experiment 1 on the identified plant and the 1-
   and 2-link arm, best of 3, no log, as x real time (wall; CPU in the notes).

With ``--stress`` given (or ``--long``), the loaded measurements also take the full RAC tick
through the emulator under the load, and the rows add p99.99 and max of the clock and of the
tick against cyclictest's p99.99 and max under the same load (``--seconds 600 --long --only
loaded``: the long loaded run, 30 min; LinuxCNC's latency test asks for hours). ``--only PART``
measures only that part of the table (repeatable).

Every realtime run has the stall probe on (``[run.realtime] stall_us`` 1000 us): each stall's
cause is counted under the table (the VM's, the kernel's, another process's, ours). `uptime`
is printed before and after: the figures are the machine's as much as rtloop's unless it was
quiet. Needs root (SCHED_FIFO, mlockall), cyclictest and stress-ng::

    apt-get update && apt-get install -y rt-tests stress-ng
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

INSTALL = "apt-get update && apt-get install -y rt-tests stress-ng"
TOOLS = (("cyclictest", "rt-tests"), ("stress-ng", "stress-ng"), ("uptime", "procps"))


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


class Table:
    """The rows: goal, measured, baseline, ratio, met (True / False / None: no goal)."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []
        self.notes: list[str] = []

    def add(self, goal: str, measured: float, unit: str, baseline: float | None = None,
            baseline_label: str = "", met: bool | None = None) -> None:
        ratio = measured / baseline if baseline else None
        self.rows.append({"goal": goal, "measured": measured, "unit": unit,
                          "baseline": baseline, "baseline_label": baseline_label,
                          "ratio": ratio, "met": met})

    def print(self) -> None:
        print(f"\n{'goal':<72}{'measured':>14}  {'baseline':<30}{'ratio':>7}  met")
        for r in self.rows:
            value = r["measured"]
            measured = (f"{value:.0f}" if not r["unit"] else f"{value:.1f} {r['unit']}")
            base = ("" if r["baseline"] is None
                    else f"{r['baseline_label']} {r['baseline']:.1f}".strip())
            ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}"
            met = {True: "MET", False: "not met", None: "-"}[r["met"]]
            print(f"{r['goal']:<72}{measured:>14}  {base:<30}{ratio:>7}  {met}")
        for note in self.notes:
            print(f"  {note}")


def causes(label: str, figures: dict[str, Any]) -> str:
    """One line: the stall probe's count per cause of a run."""
    stalls = figures.get("stalls")
    if not stalls:
        return f"{label}: no stall over the threshold"
    counted = ", ".join(f"{n} {cause}" for cause, n in sorted(stalls["causes"].items(),
                                                            key=lambda item: -item[1]))
    return f"{label}: {stalls['stalls']} stalls over {stalls['threshold_us']:g} us ({counted})"


def clock_rows(table: Table, condition: str, ct: dict, rt: dict, seconds: float) -> None:
    where = f"{condition}, 5 ms, {seconds:g} s"
    table.add(f"{where}: rtloop clock p99.9 <= cyclictest's", rt["p999"], "us", ct["p999"],
              "cyclictest", rt["p999"] <= ct["p999"])
    table.add(f"{where}: rtloop clock p99.99 <= cyclictest's", rt["p9999"], "us",
              ct["p9999"], "cyclictest", rt["p9999"] <= ct["p9999"])
    table.add(f"{where}: rtloop clock max <= cyclictest's", rt["max"], "us", ct["max"],
              "cyclictest", rt["max"] <= ct["max"])
    table.add(f"{where}: 0 overruns", rt["overruns"], "", None, "", rt["overruns"] == 0)
    table.notes.append(causes(f"{condition} clock", rt))


def rac(jitter: Any, seconds: float, overrides: list[str]) -> dict[str, Any]:
    """The full RAC tick through the emulator child (jitter.run_rac), its timing."""
    return jitter.run_rac(seconds, str(ROOT / "configs" / "step.toml"),
                          [*overrides, "driver.kind=daq", "telemetry.enabled=false"])["timing"]


def arm7(jitter: Any, seconds: float, overrides: list[str]) -> dict[str, Any]:
    """configs/arm7.toml (7 RAC joints at 1 kHz) through the emulator child, its timing."""
    return jitter.run_rac(seconds, str(ROOT / "configs" / "arm7.toml"),
                          [*overrides, "telemetry.enabled=false"])["timing"]


def joints_rows(table: Table, seconds: float, priority: int, cpu: int, isolate: bool) -> None:
    import joints

    joints.REALTIME.update(priority=priority, cpu=cpu, stall_us=0.0, isolate=isolate)
    with contextlib.redirect_stdout(io.StringIO()) as out:
        fits = {}
        for driver in ("inprocess", "daq"):
            timing = joints.table(driver, driver, "realtime", 0.005, seconds,
                                  list(joints.COUNTS))
            fits[driver] = max([n for n, t in timing.items()
                                if t["tick_us"]["p99"] <= 0.2 * 5000] or [0])
    table.add(f"joints within 20 % of 5 ms at p99, in-process: >= 16 ({seconds:g} s each)",
              fits["inprocess"], "", 16, "the goal", fits["inprocess"] >= 16)
    table.add("joints within 20 % of 5 ms at p99, through the emulator (of 8)",
              fits["daq"], "", None, "", None)
    table.notes.append("joints (bench/joints.py, tick p50 / p99 us):"
                       + "".join(f"\n    {line}" for line in out.getvalue().splitlines()
                                 if line.strip()))


def lockstep_rows(table: Table, repeat: int) -> None:
    import lockstep

    with contextlib.redirect_stdout(io.StringIO()):
        best = lockstep.measure(ROOT, repeat)
    for name, goal in (("identified", 600), ("arm, 1 link", 200), ("arm, 2 links", 200)):
        wall, cpu = best[f"{name}|no log"]
        table.add(f"lockstep, {name}: >= {goal}x real time (best of {repeat}, no log)",
                  20.0 / wall, "x", goal, "the goal", 20.0 / wall >= goal)
        table.notes.append(f"lockstep {name}: {20.0 / wall:.0f}x on wall time, "
                           f"{20.0 / cpu:.0f}x on the process's CPU time")


# The parts of the table, in order: 1, 2, 3-4c, 5 and 6 of the module's docstring.
PARTS = ("idle", "loaded", "rates", "joints", "lockstep")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="per realtime measurement (60; the goals are stated for 60 s)")
    parser.add_argument("--joint-seconds", type=float, default=4.0,
                        help="per joint count in the joints' realtime runs (4)")
    parser.add_argument("--cpu", type=int, help="the measured CPU (default: the last one)")
    parser.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (80)")
    parser.add_argument("--stress", default="--cpu 1 --vm 1 --vm-bytes 128M",
                        help="stress-ng workers on the other CPUs for the loaded condition")
    parser.add_argument("--perf", action="store_true",
                        help="trace the CPU (perf record, bench/jitter.py's SchedTrace) during "
                        "each realtime run to name what ran, or that the CPU was silent, in "
                        "each stall")
    parser.add_argument("--install", action="store_true",
                        help=f"if cyclictest or stress-ng is missing, run: {INSTALL}")
    parser.add_argument("--no-isolate", dest="isolate", action="store_false",
                        help="leave the other processes on the measured CPU (default: moved "
                             "off it, for rtloop by [run.realtime] isolate and for cyclictest "
                             "by the same code)")
    parser.add_argument("--long", action="store_true",
                        help="the loaded measurements take the full RAC tick too (p99.99, max)")
    parser.add_argument("--only", action="append", choices=PARTS, metavar="PART",
                        help=f"measure only this part (repeatable; {', '.join(PARTS)}; "
                             "default all)")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = parser.parse_args(argv)
    parts = set(args.only or PARTS)
    sys.stdout.reconfigure(line_buffering=True)  # the progress lines as they happen, piped too

    missing = [f"{tool} (package {package})" for tool, package in TOOLS
               if shutil.which(tool) is None]
    if missing and args.install:
        print(f"goals: missing {', '.join(missing)}: {INSTALL}", flush=True)
        subprocess.run(INSTALL, shell=True)
        missing = [f"{tool} (package {package})" for tool, package in TOOLS
                   if shutil.which(tool) is None]
    if missing:
        print(f"goals: missing {', '.join(missing)}; install with:\n    {INSTALL}\n"
              "(or run this with --install)", file=sys.stderr)
        return 2
    try:
        import jitter
    except ImportError as exc:
        print(f"goals: cannot import the project ({exc}); from the checkout: "
              "pip install -e .", file=sys.stderr)
        return 2
    if os.geteuid() != 0:
        print("goals: not root: SCHED_FIFO, mlockall and /dev/cpu_dma_latency will be refused "
              "and the figures will not be the goals'", file=sys.stderr)
    os.chdir(ROOT)  # the emulator and companion children run `python -m` from the checkout
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    started = time.monotonic()
    print(f"before: {uptime()}")
    print(f"{args.seconds:g} s per realtime measurement, cpu {cpu}, SCHED_FIFO {args.priority}")
    table = Table()
    realtime = jitter.RealtimeSettings(priority=args.priority, cpu=cpu, busy_wait_us=250.0,
                                       stall_us=1000.0, isolate=args.isolate)
    base = [f"run.realtime.priority={args.priority}", f"run.realtime.cpu={cpu}",
            "run.realtime.stall_us=1000.0", f"run.realtime.isolate={str(args.isolate).lower()}"]
    print(f"the other processes {'moved off' if args.isolate else 'left on'} cpu {cpu} while "
          "rtloop and cyclictest run (--no-isolate)")
    s = args.seconds
    figures: dict[str, Any] = {}
    ct: dict[str, Any] = {}

    def cyclictest(period_us: int) -> dict[str, Any]:
        return jitter.run_cyclictest(s, period_us, args.priority, cpu, args.isolate)

    def traced(period: float, run: Any, *run_args: Any) -> dict[str, Any]:
        with jitter.SchedTrace(cpu, args.perf) as trace:
            out = run(*run_args)
        trace.explain(out.get("stalls"), round(period * 1e9))
        return out

    if "idle" in parts or "rates" in parts:  # the rates' baseline too
        print("1. idle, 5 ms: cyclictest, the rtloop clock")
        figures["idle_cyclictest"] = ct = cyclictest(5000)
    if "idle" in parts:
        figures["idle_clock"] = rt = traced(0.005, jitter.run_rtloop_clock, s, 0.005, realtime)
        clock_rows(table, "idle", ct, rt, s)
    if "loaded" in parts:
        loaded_rows(table, figures, args, jitter, cyclictest, traced, realtime, base)
    if "rates" in parts:
        rates_rows(table, figures, ct, jitter, cyclictest, traced, base, s)
    try:  # the figures so far are printed whatever happens to the last two
        if "joints" in parts:
            print("5. the cost of a joint (bench/joints.py, realtime 5 ms)")
            joints_rows(table, args.joint_seconds, args.priority, cpu, args.isolate)
        if "lockstep" in parts:
            print("6. lockstep throughput (bench/lockstep.py)")
            lockstep_rows(table, 3)
    finally:
        table.print()
    print(f"\nafter: {uptime()}  ({(time.monotonic() - started) / 60:.1f} min)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": table.rows, "notes": table.notes,
                                               "figures": figures}, indent=2, default=str))
    return 0


def loaded_rows(table: Table, figures: dict[str, Any], args: argparse.Namespace, jitter: Any,
                cyclictest: Any, traced: Any, realtime: Any, base: list[str]) -> None:
    """2: the clock (and with --long the RAC tick) under stress-ng, against cyclictest's."""
    s = args.seconds
    print("2. loaded (stress-ng on the other CPUs), 5 ms: cyclictest, the rtloop clock")
    load = jitter.start_load(argparse.Namespace(stress=args.stress), realtime.cpu)
    try:
        figures["loaded_cyclictest"] = lct = cyclictest(5000)
        figures["loaded_clock"] = lrt = traced(0.005, jitter.run_rtloop_clock, s, 0.005,
                                               realtime)
        if args.long:
            figures["loaded_rac"] = ltick = traced(0.005, rac, jitter, s,
                                                   [*base, "run.period=0.005"])
    finally:
        jitter.stop_group(load)
    clock_rows(table, "loaded", lct, lrt, s)
    if args.long:
        # the tick's wake-up lateness plus its compute is what a C loop's lateness compares to
        tick = ltick["tick_us"]
        table.add(f"loaded, 5 ms, {s:g} s: RAC tick through the emulator p99.99 (baseline: "
                  "cyclictest's lateness)", tick["p9999"], "us", lct["p9999"], "cyclictest",
                  None)
        table.add(f"loaded, 5 ms, {s:g} s: RAC tick max", tick["max"], "us", lct["max"],
                  "cyclictest", None)
        table.add(f"loaded, 5 ms, {s:g} s: RAC wake-up lateness p99.99 <= cyclictest's",
                  ltick["lateness_us"]["p9999"], "us", lct["p9999"], "cyclictest",
                  ltick["lateness_us"]["p9999"] <= lct["p9999"])
        table.add(f"loaded, 5 ms, {s:g} s: RAC wake-up lateness max <= cyclictest's",
                  ltick["lateness_us"]["max"], "us", lct["max"], "cyclictest",
                  ltick["lateness_us"]["max"] <= lct["max"])
        table.add(f"loaded, 5 ms, {s:g} s: RAC overruns", ltick["overruns"], "",
                  jitter.late_beyond(lct, 5000 - tick["p50"]), "cyclictest", None)
        table.notes.append(causes("loaded RAC through the emulator, 5 ms", ltick))


def rates_rows(table: Table, figures: dict[str, Any], ct: dict[str, Any], jitter: Any,
               cyclictest: Any, traced: Any, base: list[str], s: float) -> None:
    """3-4c: the RAC tick through the emulator at 5 ms, 1 kHz, 2 kHz; 7 joints at 1 kHz."""
    print("3. the RAC tick through the emulator process, 5 ms")
    figures["rac_emulator_5ms"] = t5 = traced(0.005, rac, jitter, s, [*base, "run.period=0.005"])
    table.add(f"RAC tick through the emulator, 5 ms, {s:g} s: p99 < 250 us",
              t5["tick_us"]["p99"], "us", ct["p99"], "cyclictest p99", t5["tick_us"]["p99"] < 250)
    table.add("  the same: overruns (baseline: cyclictest late by > period - tick p50)",
              t5["overruns"], "",
              jitter.late_beyond(ct, 5000 - t5["tick_us"]["p50"]), "cyclictest", None)
    table.notes.append(causes("RAC through the emulator, 5 ms", t5))

    print("4. 1 kHz: cyclictest at 1 ms, the RAC tick through the emulator process")
    figures["cyclictest_1ms"] = ct1 = cyclictest(1000)
    figures["rac_emulator_1ms"] = t1 = traced(0.001, rac, jitter, s, [*base, "run.period=0.001"])
    table.add(f"1 kHz through the emulator, {s:g} s: tick p99 < 200 us", t1["tick_us"]["p99"],
              "us", ct1["p99"], "cyclictest 1 ms p99", t1["tick_us"]["p99"] < 200)
    table.add(f"1 kHz through the emulator, {s:g} s: 0 overruns (baseline: the same)",
              t1["overruns"], "",
              jitter.late_beyond(ct1, 1000 - t1["tick_us"]["p50"]), "cyclictest",
              t1["overruns"] == 0)
    table.notes.append(causes("RAC through the emulator, 1 ms", t1))

    print("4b. 2 kHz: cyclictest at 0.5 ms, the RAC tick through the emulator process")
    figures["cyclictest_05ms"] = ct05 = cyclictest(500)
    figures["rac_emulator_05ms"] = t05 = traced(0.0005, rac, jitter, s,
                                                [*base, "run.period=0.0005"])
    table.add(f"2 kHz through the emulator, {s:g} s: tick p99 < 250 us", t05["tick_us"]["p99"],
              "us", ct05["p99"], "cyclictest 0.5 ms p99", t05["tick_us"]["p99"] < 250)
    late05 = jitter.late_beyond(ct05, 500 - t05["tick_us"]["p50"])
    table.add(f"2 kHz through the emulator, {s:g} s: overruns <= cyclictest's late wake-ups",
              t05["overruns"], "", late05, "cyclictest", t05["overruns"] <= late05)
    table.notes.append(causes("RAC through the emulator, 0.5 ms", t05))

    print("4c. the 7-joint arm (configs/arm7.toml) at 1 kHz through the emulator process")
    figures["arm7_1ms"] = t7 = traced(0.001, arm7, jitter, s, base)
    table.add(f"7 joints at 1 kHz through the emulator, {s:g} s: tick p99 < 300 us",
              t7["tick_us"]["p99"], "us", ct1["p99"], "cyclictest 1 ms p99",
              t7["tick_us"]["p99"] < 300)
    late7 = jitter.late_beyond(ct1, 1000 - t7["tick_us"]["p50"])
    table.add(f"7 joints at 1 kHz, {s:g} s: overruns <= cyclictest's late wake-ups",
              t7["overruns"], "", late7, "cyclictest", t7["overruns"] <= late7)
    table.notes.append(causes("7 joints through the emulator, 1 ms", t7))
    for label, t in (("5 ms", t5), ("1 ms", t1), ("0.5 ms", t05), ("7 joints, 1 ms", t7)):
        phases = ", ".join(f"{p} {t[f'{p}_us']['p99']:.0f}" for p in ("read", "control",
                                                                     "write", "publish"))
        table.notes.append(f"RAC through the emulator, {label}: tick p50 {t['tick_us']['p50']:.0f}"
                           f" / p99.9 {t['tick_us']['p999']:.0f} / max {t['tick_us']['max']:.0f}"
                           f" us, p99 per phase {phases} us; {t['ticks']} ticks, "
                           f"{t['missed']} missed" + (f", EXIT {t['exit_code']}"
                                                      if t.get("exit_code") else ""))


if __name__ == "__main__":
    sys.exit(main())
