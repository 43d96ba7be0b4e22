"""Wake-up jitter of rtloop's realtime clock against cyclictest, in one invocation, idle and
with the other core(s) loaded; and the full tick of the RAC against the in-process plant.

    python bench/jitter.py                  # 60 s per measurement (the figures of bench/README.md)
    python bench/jitter.py --seconds 5      # a short trial
    python bench/jitter.py --json out.json  # also write every figure as JSON

For each condition (``idle``, ``loaded``: stress-ng on the CPUs other than the measured one)
it runs, one after the other, on the same CPU at the same SCHED_FIFO priority and period:

1. ``cyclictest -m -p PRIO -i PERIOD -a CPU -t 1 -h ...`` (rt-tests): the C baseline, a
   clock_nanosleep to each deadline (it also holds /dev/cpu_dma_latency at 0 while it runs);
2. the rtloop ``realtime`` clock with a trivial tick: sleep to deadline - busy_wait_us, spin;
3. the same with ``busy_wait_us = 0`` (sleep only, like cyclictest), to show what the spin buys;
4. ``rtloop run CONFIG --clock realtime`` (default configs/step.toml: the RAC against the
   in-process plant), with its run log and without (``--no-log``): the full tick's compute
   time per phase, as % of the period, and its lateness;
5. with ``--telemetry``: the same run with the log and telemetry on and one subscriber process
   draining it, then the same under a subscription flood from another process (10
   subscriptions with 1 MB topics, then 20 000 small distinct ones, repeated while the run
   lasts): the attack that froze ticks when the loop and the telemetry shared a process.

It prints the lateness percentiles (p50 / p99 / p99.9 / max, us) of 1-3 and their ratios
rtloop / cyclictest, and the RAC tick's figures. Needs root (or CAP_SYS_NICE + CAP_IPC_LOCK) for
SCHED_FIFO and mlockall, and cyclictest and stress-ng:

    apt-get update && apt-get install -y rt-tests stress-ng
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run from a checkout without installing, too

from rtloop.core.clock import RealtimeClock, System, give_back, isolate_cpu  # noqa: E402
from rtloop.core.timing import PERCENTILES  # noqa: E402
from rtloop.settings.run_settings import OverrunSettings, RealtimeSettings  # noqa: E402

INSTALL = "apt-get update && apt-get install -y rt-tests stress-ng"


def histogram_percentiles(histogram: dict[int, int], cycles: int, maximum: float,
                          ) -> dict[str, float]:
    """p50/p99/p99.9/max from cyclictest's 1-us histogram (values beyond it: its maximum)."""
    out = {}
    for name, q in PERCENTILES:
        rank, seen, value = max(1, math.ceil(q * cycles)), 0, maximum
        for us in sorted(histogram):
            seen += histogram[us]
            if seen >= rank:
                value = float(us)
                break
        out[name] = value
    out["max"] = float(maximum)
    return out


def run_cyclictest(seconds: float, period_us: int, priority: int, cpu: int,
                   isolate: bool = False) -> dict[str, Any]:
    """cyclictest on ``cpu``; ``isolate``: with the other processes' threads moved off that CPU
    while it runs, as rtloop's ``[run.realtime] isolate`` does for a run (the same code)."""
    with tempfile.TemporaryDirectory() as tmp, isolated(cpu, isolate):
        report = Path(tmp) / "cyclictest.json"
        histogram_us = max(10 * period_us, 20_000)
        cmd = ["cyclictest", "-m", "-p", str(priority), "-i", str(period_us), "-a", str(cpu),
               "-t", "1", "-q", "-D", f"{max(1, round(seconds))}", "-h", str(histogram_us),
               f"--json={report}"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0 or not report.exists():
            raise SystemExit(f"jitter: cyclictest failed ({proc.returncode}): "
                             f"{proc.stderr.strip() or proc.stdout.strip()}")
        thread = json.loads(report.read_text())["thread"]["0"]
    histogram = {int(us): n for us, n in thread["histogram"].items()}
    figures = histogram_percentiles(histogram, thread["cycles"], thread["max"])
    figures["ticks"] = thread["cycles"]
    figures["command"] = " ".join(cmd[:-1])
    figures["histogram"] = {us: n for us, n in histogram.items() if n}  # for late_beyond
    figures["overflows"] = max(0, thread["cycles"] - sum(histogram.values()))
    return figures


@contextlib.contextmanager
def isolated(cpu: int, enabled: bool = True) -> Iterator[None]:
    """The other processes' threads off ``cpu`` for the block, by the same code as the
    realtime clock's ``[run.realtime] isolate`` step."""
    moved = isolate_cpu(cpu, System()) if enabled else {}
    try:
        yield
    finally:
        give_back(moved, System())


def late_beyond(cyclictest: dict[str, Any], budget_us: float) -> int:
    """How many of cyclictest's wake-ups came more than ``budget_us`` late: were its cycle to
    compute for (period - budget), each of these would have been an overrun, so this is the
    count a C loop on the same CPU in the same invocation shows against rtloop's overruns."""
    late = sum(n for us, n in cyclictest["histogram"].items() if us > budget_us)
    return late + cyclictest.get("overflows", 0)


class SchedTrace:
    """``perf record -e sched:sched_switch`` (and the wake-ups and the local timer interrupt)
    on the measured CPU on CLOCK_MONOTONIC (the clock's time source) while a run lasts: what
    ran on the loop's CPU during each stall, and where the CPU was silent. The emulator child
    runs on that CPU too (``[run.realtime] emulator_cpu = "same"``), so an exchange with it
    shows there whole: a stall in the read with no event at all for a millisecond or more (no
    switch, no wake-up, not even the 250 Hz scheduler tick of a busy CPU) is the vCPU not
    running, the VM's; one where a task held the CPU while the loop or the emulator had been
    woken is that task's (the kernel runs ``preempt=none`` here: a task inside a system call
    keeps the CPU until it leaves it)."""

    EVENTS = ("sched:sched_switch", "sched:sched_wakeup", "irq_vectors:local_timer_entry")

    def __init__(self, cpu: int, enabled: bool) -> None:
        self.cpu, self.enabled = cpu, enabled and shutil.which("perf") is not None
        self.switches: list[tuple[int, str, int]] = []  # (ns, next comm, next pid)
        self.events: list[int] = []  # ns of every event on the CPU
        self._dir = tempfile.TemporaryDirectory(prefix="rtloop-jitter-perf-")
        self._path = Path(self._dir.name) / "sched.data"
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> SchedTrace:
        if self.enabled:
            events = [arg for event in self.EVENTS for arg in ("-e", event)]
            self._proc = subprocess.Popen(
                ["perf", "record", "-q", "-k", "CLOCK_MONOTONIC", *events,
                 "-C", str(self.cpu), "-o", str(self._path)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(0.5)
            if self._proc.poll() is not None:
                self.enabled, self._proc = False, None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._proc is None:
            self._dir.cleanup()
            return
        self._proc.send_signal(signal.SIGINT)
        self._proc.wait(timeout=30)
        out = subprocess.run(["perf", "script", "-i", str(self._path), "--ns", "-F",
                              "time,event,trace"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            stamp, _, trace = line.partition(":")
            with contextlib.suppress(ValueError):
                ns = round(float(stamp) * 1e9)
                self.events.append(ns)
            if "sched_switch" not in trace:
                continue
            fields = dict(f.split("=", 1) for f in trace.split("==>")[-1].split()
                          if "=" in f)
            with contextlib.suppress(ValueError, KeyError):
                self.switches.append((ns, fields["next_comm"], int(fields["next_pid"])))
        self._dir.cleanup()

    def silent(self, start_ns: int, end_ns: int) -> float:
        """The longest interval (us) in [start, end) with no event on the CPU."""
        inside = [t for t in self.events if start_ns <= t < end_ns]
        edges = [start_ns, *inside, end_ns]
        return max(b - a for a, b in zip(edges, edges[1:])) / 1e3

    def who_ran(self, start_ns: int, end_ns: int) -> dict[str, float]:
        """us per task (comm) on the CPU in [start, end), the loop's own thread left out."""
        out: dict[str, float] = {}
        me = os.getpid()
        for (t0, comm, pid), (t1, _, _) in zip(self.switches, self.switches[1:]):
            overlap = min(t1, end_ns) - max(t0, start_ns)
            if overlap > 0 and pid != me:
                name = "idle" if pid == 0 else comm
                out[name] = out.get(name, 0.0) + overlap / 1e3
        return out

    def explain(self, stalls: dict[str, Any] | None, period_ns: int) -> None:
        """Each stall record gets ``on_cpu`` (who ran from the previous deadline to the wake)
        and, where another task held the CPU for most of it, that as its cause."""
        if not stalls or not self.switches:
            return
        causes: dict[str, int] = {}
        threshold = stalls["threshold_us"]
        for r in stalls["records"]:
            deadline = r["wake_ns"] - round(r["lateness_us"] * 1e3)
            on_cpu = self.who_ran(deadline - period_ns, r["wake_ns"])
            # A compute stall is the previous tick's: from its deadline, for its compute time.
            computed = sum(r[f"{p}_us"] for p in ("read", "control", "write", "publish"))
            if r["cause"].startswith("compute"):
                start = deadline - period_ns
                r["silent_us"] = round(self.silent(start, start + round(computed * 1e3)), 1)
            else:
                r["silent_us"] = round(self.silent(deadline, r["wake_ns"]), 1)
            if r["cause"].startswith("compute") and r["silent_us"] > threshold:
                r["cause"] += " (CPU silent: VM)"
            r["on_cpu"] = {k: round(v, 1) for k, v in sorted(on_cpu.items(),
                                                             key=lambda kv: -kv[1])}
            others = {k: v for k, v in on_cpu.items() if k != "idle"}
            late = r["lateness_us"]
            # Runnable and waiting while another task ran (for most of the wait): that task
            # preempted the loop. Not runnable (no run-queue wait) while "another task ran", the
            # CPU idle while the loop was runnable, or the CPU silent for most of the wait (no
            # switch, no wake-up, no timer tick: the task "ran" only in the guest's books): the
            # vCPU was gone and the guest charged the lost time to the task that was current;
            # the VM's.
            holder = max(others, key=lambda k: others[k]) if others else ""
            if (holder and r["cause"] in ("preempted (kernel)", "late wake-up (VM)")
                    and r.get("runqueue_wait_us", 0) > late / 2
                    and r["silent_us"] < late / 2 and others[holder] > late / 2):
                r["cause"] = f"preempted by {holder}"
            causes[r["cause"]] = causes.get(r["cause"], 0) + 1
        stalls["causes"] = causes


def run_rtloop_clock(seconds: float, period: float, settings: RealtimeSettings,
                     ) -> dict[str, Any]:
    """The realtime clock with a trivial tick (a float update)."""
    messages: list[str] = []
    clock = RealtimeClock(period, settings, OverrunSettings("skip"), report=messages.append)
    ticks = round(seconds / period)
    x = 0.0
    clock.start()
    try:
        k = 0
        while k < ticks:
            clock.wait(k)
            x = x * 0.5 + 1.0  # the trivial tick
            k = clock.next_tick(k)
    finally:
        clock.stop()
    summary = clock.timing.summary()
    figures = {name: summary["lateness_us"][name]
               for name in ("p50", "p99", "p999", "p9999", "max")}
    figures.update(ticks=summary["ticks"], overruns=summary["overruns"],
                   missed=summary["missed"], refused=list(summary["realtime"]["refused"]))
    if "stalls" in summary:
        figures["stalls"] = summary["stalls"]
    return figures


# A subscriber that drains the telemetry (pyzmq only), and the subscription flood.
SUBSCRIBER = """
import sys, zmq
sub = zmq.Context().socket(zmq.SUB)
sub.setsockopt(zmq.SUBSCRIBE, b"")
sub.connect(sys.argv[1])
while True:
    sub.recv_multipart()
"""
FLOOD = """
import os, sys, time, zmq
ctx = zmq.Context()
while True:
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(sys.argv[1])
    for _ in range(10):
        sub.setsockopt(zmq.SUBSCRIBE, os.urandom(1 << 20))
    for i in range(20_000):
        sub.setsockopt(zmq.SUBSCRIBE, f"flood-{i}".encode())
    time.sleep(0.5)
    sub.close()  # its subscriptions go; the next round makes them again
"""


def run_rac(seconds: float, config: str, overrides: list[str], log: bool = True,
            telemetry: str = "") -> dict[str, Any]:
    """``rtloop run CONFIG --clock realtime`` in this process, with its run log or without;
    ``telemetry``: "subscriber" (one subscriber process) or "flood" (and the adversary)."""
    from rtloop.tools.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        summary_path = Path(tmp) / "summary.json"
        argv = ["run", config, "--clock", "realtime", "--duration", str(seconds),
                *(["--log", str(Path(tmp) / "run.rtlog")] if log else ["--no-log"]),
                "--summary", str(summary_path)]
        for override in overrides:
            argv += ["--set", override]
        children = []
        if telemetry:
            endpoint = f"ipc://{tmp}/telemetry"
            argv += ["--telemetry", endpoint, "--set", "telemetry.wait_for_subscriber=30"]
            scripts = [SUBSCRIBER] + ([FLOOD] if telemetry == "flood" else [])
            children = [subprocess.Popen([sys.executable, "-c", script, endpoint],
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                        for script in scripts]
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                code = main(argv)
        finally:
            for child in children:
                child.kill()
                child.wait()
        if not summary_path.exists():
            raise SystemExit(f"jitter: rtloop run {config} ended with exit code {code}")
        summary = json.loads(summary_path.read_text())
        if code != 0:  # a fault (e.g. a stall tripped a check): its figures up to the fault
            print(f"  note: rtloop run {config} {' '.join(overrides[-3:])} ended with exit "
                  f"code {code} after {summary['timing']['ticks']} ticks")
            summary["timing"]["exit_code"] = code
        return summary


def start_load(args: argparse.Namespace, cpu: int) -> subprocess.Popen | None:
    others = sorted(os.sched_getaffinity(0) - {cpu}) or [cpu]
    cmd = ["stress-ng", *args.stress.split(), "--taskset", ",".join(map(str, others)),
           "--timeout", "24h", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    time.sleep(2.0)  # let the workers spin up
    if proc.poll() is not None:
        raise SystemExit(f"jitter: stress-ng exited at once: {' '.join(cmd)}")
    print(f"  load: {' '.join(cmd)}")
    return proc


def stop_group(proc: subprocess.Popen | None) -> None:
    """End a child we started in its own session: its whole process group, by its id."""
    if proc is None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)  # stress-ng and its workers, the group we started
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def row(name: str, figures: dict[str, float]) -> str:
    cells = "".join(f"{figures[k]:>10.1f}" for k in ("p50", "p99", "p999", "max"))
    return f"    {name:<26}{cells}"


def ratio_row(name: str, a: dict[str, float], b: dict[str, float]) -> str:
    cells = "".join(f"{a[k] / b[k] if b[k] else float('nan'):>10.3f}"
                    for k in ("p50", "p99", "p999", "max"))
    return f"    {name:<26}{cells}"


def condition(name: str, args: argparse.Namespace, cpu: int) -> dict[str, Any]:
    period = args.period_us * 1e-6
    print(f"\n{name}: {args.seconds:g} s per measurement at {args.period_us} us, "
          f"SCHED_FIFO {args.priority}, cpu {cpu}")
    load = start_load(args, cpu) if name == "loaded" else None
    try:
        settings = RealtimeSettings(priority=args.priority, cpu=cpu,
                                    busy_wait_us=args.busy_wait_us, stall_us=args.stall_us)
        sleep_only = RealtimeSettings(priority=args.priority, cpu=cpu, busy_wait_us=0.0,
                                      stall_us=args.stall_us)
        period_ns = round(period * 1e9)

        def traced(run: Any, *run_args: Any, timing: bool = False) -> dict[str, Any]:
            with SchedTrace(cpu, args.perf) as trace:
                figures = run(*run_args)
            out = figures["timing"] if timing else figures
            trace.explain(out.get("stalls"), period_ns)
            return out

        results = {
            "cyclictest": run_cyclictest(args.seconds, args.period_us, args.priority, cpu),
            "rtloop": traced(run_rtloop_clock, args.seconds, period, settings),
        }
        if not args.no_sleep_only:
            results["rtloop_sleep_only"] = traced(run_rtloop_clock, args.seconds, period,
                                                  sleep_only)
        rac_overrides = [f"run.period={period!r}", f"run.realtime.priority={args.priority}",
                         f"run.realtime.cpu={cpu}",
                         f"run.realtime.busy_wait_us={args.busy_wait_us!r}",
                         f"run.realtime.stall_us={args.stall_us!r}", *args.rac_set]
        results["rac_inprocess"] = traced(run_rac, args.seconds, args.config, rac_overrides,
                                          timing=True)
        # The same without the recorder thread: what the log writer costs the tick in the GIL.
        if not args.no_log_run:
            results["rac_inprocess_no_log"] = traced(run_rac, args.seconds, args.config,
                                                     rac_overrides, False, timing=True)
        if args.telemetry:
            results["rac_telemetry"] = run_rac(args.seconds, args.config, rac_overrides,
                                               telemetry="subscriber")["timing"]
            results["rac_telemetry_flood"] = run_rac(args.seconds, args.config, rac_overrides,
                                                     telemetry="flood")["timing"]
        # The same RAC tick through the DAQ driver against the emulator process, which the
        # run starts as its own child (realtime: the card integrates on its own clock).
        if not args.no_emulator:
            results["rac_emulator"] = traced(run_rac, args.seconds, args.config,
                                             rac_overrides + ["driver.kind=daq"], timing=True)
            if args.emulator_other_cpu:  # as in session 2: FIFO below, on the other CPU
                results["rac_emulator_other_cpu"] = traced(
                    run_rac, args.seconds, args.config,
                    rac_overrides + ["driver.kind=daq", 'run.realtime.emulator_cpu="other"'],
                    timing=True)
            if args.emulator_before:  # the emulator child as it was: SCHED_OTHER, any CPU
                results["rac_emulator_other"] = traced(
                    run_rac, args.seconds, args.config,
                    rac_overrides + ["driver.kind=daq", "run.realtime.emulator_priority=0",
                                     "run.realtime.place_threads=false"],
                    timing=True)
    finally:
        stop_group(load)
    ct, rt = results["cyclictest"], results["rtloop"]
    so = results.get("rtloop_sleep_only")  # None with --no-sleep-only: no row, not the spin's
    print(f"    {'lateness (us)':<26}{'p50':>10}{'p99':>10}{'p99.9':>10}{'max':>10}")
    print(row("cyclictest", ct))
    print(row(f"rtloop (spin {args.busy_wait_us:g} us)", rt))
    if so is not None:
        print(row("rtloop (sleep only)", so))
    print(ratio_row("rtloop / cyclictest", rt, ct))
    if so is not None:
        print(ratio_row("sleep only / cyclictest", so, ct))
    for label, r in (("rtloop", rt), ("sleep only", so)):
        if r is None:
            continue
        refused = f"; refused: {', '.join(r['refused'])}" if r["refused"] else ""
        print(f"    {label}: {r['ticks']} ticks, {r['overruns']} overruns, "
              f"{r['missed']} missed{refused}")
        print_stalls(r.get("stalls"))
    for key, label in (("rac_inprocess", "RAC + in-process plant"),
                       ("rac_inprocess_no_log", "the same, no run log"),
                       ("rac_telemetry", "RAC + log + telemetry, 1 subscriber"),
                       ("rac_telemetry_flood", "the same under a subscription flood"),
                       ("rac_emulator", "RAC + emulator process (FIFO below, the loop's CPU)"),
                       ("rac_emulator_other_cpu", "the same, emulator on the other CPU"),
                       ("rac_emulator_other", "the same, emulator and I/O thread at SCHED_OTHER")):
        if key in results:
            print_rac(label, results[key], args.period_us)
    return results


def print_rac(label: str, timing: dict[str, Any], period_us: float) -> None:
    tick = timing["tick_us"]
    phases = ", ".join(f"{p} {timing[f'{p}_us']['p99']:.1f}"
                       for p in ("read", "control", "write", "publish"))
    print(f"    {label}: tick p50 {tick['p50']:.1f} / p99 {tick['p99']:.1f} / p99.9 "
          f"{tick['p999']:.1f} / max {tick['max']:.1f} us; p99 = "
          f"{100 * tick['p99'] / period_us:.2f} % of the period (p99: {phases} us)")
    late = timing["lateness_us"]
    ended = f"; EXIT {timing['exit_code']}" if timing.get("exit_code") else ""
    print(f"      lateness p99 {late['p99']:.1f} / max {late['max']:.1f} us; "
          f"{timing['ticks']} ticks, {timing['overruns']} overruns, {timing['missed']} "
          f"missed{ended}")
    print_stalls(timing.get("stalls"))


def print_stalls(stalls: dict[str, Any] | None) -> None:
    """The stall probe's count per cause, and the three worst stalls with their evidence."""
    if not stalls:
        return
    causes = ", ".join(f"{n} {cause}" for cause, n in sorted(stalls["causes"].items(),
                                                             key=lambda item: -item[1]))
    print(f"      stalls over {stalls['threshold_us']:g} us: {stalls['stalls']}"
          f"{' (' + causes + ')' if causes else ''}")
    worst = sorted(stalls["records"], key=lambda r: -(r["lateness_us"] + r["read_us"]
                                                      + r["control_us"] + r["write_us"]))
    for r in worst[:3]:
        cpus = " ".join(f"{name} busy {c['busy_pct']:.0f} % steal {c['steal_ms']:.0f} ms"
                        for name, c in r.get("cpus", {}).items())
        print(f"        tick {r['tick']}: late {r['lateness_us']:.0f} us, read/control/write "
              f"{r['read_us']:.0f}/{r['control_us']:.0f}/{r['write_us']:.0f} us, "
              f"faults {r['minflt']}+{r['majflt']}, switches {r['nvcsw']}+{r['nivcsw']} invol., "
              f"run-queue wait {r.get('runqueue_wait_us', float('nan')):.0f} us; {cpus}: "
              f"{r['cause']}")
        if "on_cpu" in r:
            ran = ", ".join(f"{k} {v:.0f}" for k, v in list(r["on_cpu"].items())[:4])
            print(f"          on the CPU from the previous deadline to the wake-up (us): {ran}; "
                  f"longest silence {r['silent_us']:.0f} us")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="per measurement (60)")
    parser.add_argument("--period-us", type=int, default=5000, help="period (5000 us)")
    parser.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (80)")
    parser.add_argument("--cpu", type=int, help="CPU to measure on (default: the last one)")
    parser.add_argument("--busy-wait-us", type=float, default=250.0,
                        help="rtloop's spin before each deadline (250)")
    parser.add_argument("--stall-us", type=float, default=1000.0,
                        help="record and explain every tick later or longer than this "
                        "([run.realtime] stall_us; 0: off; 1000)")
    parser.add_argument("--perf", action="store_true",
                        help="trace the CPU's context switches (perf record sched:sched_switch)"
                        " to name what ran during each stall")
    parser.add_argument("--conditions", default="idle,loaded", help="idle,loaded")
    parser.add_argument("--stress", default="--cpu 1 --vm 1 --vm-bytes 128M",
                        help="stress-ng workers for 'loaded' (pinned to the other CPUs)")
    parser.add_argument("--config", default=str(ROOT / "configs" / "step.toml"),
                        help="config of the full-tick run (configs/step.toml)")
    parser.add_argument("--rac-set", action="append", default=[], metavar="KEY=VALUE",
                        help="override for the full-tick run (repeatable)")
    parser.add_argument("--no-emulator", action="store_true",
                        help="skip the full tick against the emulator process (driver daq)")
    parser.add_argument("--emulator-before", action="store_true",
                        help="also the emulator run with the child at SCHED_OTHER on any CPU "
                        "and the loop's other threads unplaced (the placement's baseline)")
    parser.add_argument("--emulator-other-cpu", action="store_true",
                        help="also the emulator run with the child on the other CPU "
                        "(run.realtime.emulator_cpu = other)")
    parser.add_argument("--no-sleep-only", action="store_true",
                        help="skip the clock run without the spin (its rows repeat the spin's)")
    parser.add_argument("--no-log-run", action="store_true",
                        help="skip the in-process run without its log")
    parser.add_argument("--telemetry", action="store_true",
                        help="also the full tick with telemetry and one subscriber, and under "
                        "a subscription flood")
    parser.add_argument("--json", metavar="FILE", help="write every figure here")
    args = parser.parse_args(argv)
    conditions = args.conditions.split(",")
    for name in conditions:
        if name not in ("idle", "loaded"):
            parser.error(f"unknown condition {name!r} (idle, loaded)")

    missing = [tool for tool, package in (("cyclictest", "rt-tests"), ("stress-ng", "stress-ng"))
               if shutil.which(tool) is None]
    if missing:
        print(f"jitter: {' and '.join(missing)} not found; install them with:\n    {INSTALL}",
              file=sys.stderr)
        return 2
    if os.geteuid() != 0:
        print("jitter: not root: SCHED_FIFO, mlockall and /dev/cpu_dma_latency will be "
              "refused and the figures will not compare", file=sys.stderr)
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    results = {"seconds": args.seconds, "period_us": args.period_us,
               "priority": args.priority, "cpu": cpu, "busy_wait_us": args.busy_wait_us,
               "uname": " ".join(os.uname()), "conditions": {}}
    for name in conditions:
        results["conditions"][name] = condition(name, args, cpu)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
        print(f"\nfigures: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
