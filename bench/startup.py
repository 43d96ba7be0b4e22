"""How fast rtloop starts, as a user feels it: each figure over repeated runs, min / median / max.

    python bench/startup.py               # 10 repetitions of each
    python bench/startup.py --repeat 3 --json out.json

- ``rtloop --help``: from the command to its exit;
- the first tick of ``rtloop run configs/step.toml`` (realtime, its own emulator process and
  companion, telemetry on): from the command to the wall time of tick 0, read off the first
  telemetry message a subscriber of this process receives (its ``run_start`` is when tick 0 was
  published; the run holds its start until the subscriber is there, which it is within ms of
  the publisher's bind), and the whole run of ``--duration 0.5``;
- ``rtloop status``, ``get`` and ``set`` against a live run (its control channel on an ipc path
  of its own): from the command to its exit;
- a taken telemetry port: from the command to its exit 9.

Every endpoint is an ipc path or an ephemeral port of this invocation: it never takes a user's
run's ports. `uptime` is printed before and after: the figures are the machine's as much as
rtloop's unless it was quiet.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import zmq

ROOT = Path(__file__).resolve().parents[1]
STEP = ROOT / "configs" / "step.toml"
RTLOOP = [sys.executable, "-m", "rtloop"]


def timed(argv: list[str], expect: int | None = 0) -> float:
    """Seconds from starting ``argv`` to its exit (its code checked against ``expect``)."""
    started = time.perf_counter()
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    elapsed = time.perf_counter() - started
    if expect is not None and done.returncode != expect:
        raise SystemExit(f"{' '.join(argv)}: exit {done.returncode}, not {expect}:\n"
                         f"{done.stderr[-2000:]}")
    return elapsed


def first_tick(directory: Path, n: int) -> tuple[float, float]:
    """Seconds from the command to tick 0 of a realtime run, and to the run's exit."""
    endpoint = f"ipc://{directory}/telemetry-{n}.ipc"
    context = zmq.Context.instance()
    sub = context.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RECONNECT_IVL, 5)  # the publisher binds after we connect
    sub.connect(endpoint)
    # the run holds its start until this subscriber is there (it connects within ms of the
    # bind), so that tick 0's message is not published before anyone listens
    argv = [*RTLOOP, "run", str(STEP), "--clock", "realtime", "--duration", "0.5", "--no-log",
            "--telemetry", endpoint, "--set", "telemetry.wait_for_subscriber=30"]
    wall_started = time.time()
    started = time.perf_counter()
    run = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           text=True)
    tick0 = None
    try:
        deadline = time.monotonic() + 60
        while tick0 is None and time.monotonic() < deadline and run.poll() is None:
            if sub.poll(50):
                _topic, payload = sub.recv_multipart()
                message = msgpack.unpackb(payload)
                tick0 = message["run_start"] - wall_started
        _, err = run.communicate(timeout=60)
    finally:
        sub.close(linger=0)
        if run.poll() is None:
            run.kill()
    if run.returncode != 0 or tick0 is None:
        raise SystemExit(f"the run: exit {run.returncode}, first tick seen: {tick0}\n{err}")
    return tick0, time.perf_counter() - started


def control_commands(directory: Path, repeat: int) -> dict[str, list[float]]:
    """``rtloop status`` / ``get`` / ``set`` against one live run, ``repeat`` times each."""
    control = f"ipc://{directory}/control.ipc"
    run = subprocess.Popen([*RTLOOP, "run", str(STEP), "--clock", "realtime", "--duration",
                            "3600", "--no-log", "--set", "telemetry.enabled=false",
                            "--control", control], cwd=ROOT, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    times: dict[str, list[float]] = {"status": [], "get": [], "set": []}
    try:
        deadline = time.monotonic() + 60
        while subprocess.run([*RTLOOP, "status", "--endpoint", control], cwd=ROOT,
                             capture_output=True).returncode != 0:
            if time.monotonic() > deadline or run.poll() is not None:
                raise SystemExit("the run's control channel never answered")
            time.sleep(0.2)
        key = "joints.joint1.controller.K"
        for n in range(repeat):
            times["status"].append(timed([*RTLOOP, "status", "--endpoint", control]))
            times["get"].append(timed([*RTLOOP, "get", key, "--endpoint", control]))
            # a value other than the one in use each time: an unchanged one is refused
            value = f"[{64 + (n + 1) % 2}, 16]"
            times["set"].append(timed([*RTLOOP, "set", key, value, "--endpoint", control]))
    finally:
        subprocess.run([*RTLOOP, "stop", "--endpoint", control], cwd=ROOT, capture_output=True)
        try:
            run.wait(timeout=30)
        except subprocess.TimeoutExpired:
            run.kill()
    return times


def refused_port(repeat: int) -> list[float]:
    """A run whose telemetry port another process holds: the command to its exit 9."""
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    port = holder.getsockname()[1]
    try:
        return [timed([*RTLOOP, "run", str(STEP), "--no-log", "--telemetry",
                       f"tcp://127.0.0.1:{port}"], expect=9) for _ in range(repeat)]
    finally:
        holder.close()


def uptime() -> str:
    """The machine's load, as ``uptime`` prints it (its load averages if it is missing)."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def figures(values: list[float]) -> dict[str, float]:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    print(f"before: {uptime()}")
    results: dict[str, dict[str, float]] = {}
    # the baseline, in the same invocation: the interpreter's own start-up and numpy's import
    results["baseline: python -c pass"] = figures([timed([sys.executable, "-c", "pass"])
                                                   for _ in range(args.repeat)])
    results["baseline: python -c 'import numpy'"] = figures(
        [timed([sys.executable, "-c", "import numpy"]) for _ in range(args.repeat)])
    results["rtloop --help"] = figures([timed([*RTLOOP, "--help"])
                                        for _ in range(args.repeat)])
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        ticks, runs = [], []
        for n in range(args.repeat):
            tick0, whole = first_tick(directory, n)
            ticks.append(tick0)
            runs.append(whole)
        results["first tick of rtloop run configs/step.toml"] = figures(ticks)
        results["rtloop run configs/step.toml --duration 0.5, whole"] = figures(runs)
        for name, values in control_commands(directory, args.repeat).items():
            results[f"rtloop {name} (a live run)"] = figures(values)
    results["a taken telemetry port, to exit 9"] = figures(refused_port(args.repeat))
    width = max(len(name) for name in results)
    print(f"{'':{width}}  {'min':>8} {'median':>8} {'max':>8}  (s, {args.repeat} runs each)")
    for name, f in results.items():
        print(f"{name:{width}}  {f['min']:8.3f} {f['median']:8.3f} {f['max']:8.3f}")
    print(f"after: {uptime()}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
