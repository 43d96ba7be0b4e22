"""How fast rtloop starts, as a user feels it: each figure over repeated runs, min / median / max.

    python bench/startup.py               # 10 repetitions of each
    python bench/startup.py --repeat 3 --json out.json
    python bench/startup.py --against /tmp/old  # and another checkout's, interleaved

With ``--against DIR`` every figure is measured for both checkouts in turn, run by run (this
one, then DIR's, with DIR first on PYTHONPATH and its own configs), so that both see the same
load: the before and after of a change in one invocation on a shared machine.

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
from dataclasses import dataclass
from pathlib import Path

import msgpack
import zmq

HERE = Path(__file__).resolve().parents[1]
RTLOOP = [sys.executable, "-m", "rtloop"]


@dataclass(frozen=True)
class Tree:
    """A checkout of rtloop to measure: its modules (first on PYTHONPATH) and its configs."""

    root: Path
    env: dict[str, str] | None = None  # None: this interpreter's own rtloop

    @classmethod
    def at(cls, root: Path) -> Tree:
        path = [str(root), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
        return cls(root, {**os.environ, "PYTHONPATH": os.pathsep.join(path)})

    @property
    def step(self) -> Path:
        return self.root / "configs" / "step.toml"

    def run(self, argv: list[str], **kw: object) -> subprocess.CompletedProcess:
        return subprocess.run(argv, cwd=self.root, env=self.env, **kw)  # type: ignore[call-overload]

    def popen(self, argv: list[str], **kw: object) -> subprocess.Popen:
        return subprocess.Popen(argv, cwd=self.root, env=self.env, **kw)  # type: ignore[call-overload]


def timed(tree: Tree, argv: list[str], expect: int | None = 0) -> float:
    """Seconds from starting ``argv`` to its exit (its code checked against ``expect``)."""
    started = time.perf_counter()
    done = tree.run(argv, capture_output=True, text=True, timeout=120)
    elapsed = time.perf_counter() - started
    if expect is not None and done.returncode != expect:
        raise SystemExit(f"{' '.join(argv)}: exit {done.returncode}, not {expect}:\n"
                         f"{done.stderr[-2000:]}")
    return elapsed


def first_tick(tree: Tree, directory: Path, n: int) -> tuple[float, float]:
    """Seconds from the command to tick 0 of a realtime run, and to the run's exit."""
    endpoint = f"ipc://{directory}/telemetry-{n}.ipc"
    context = zmq.Context.instance()
    sub = context.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RECONNECT_IVL, 5)  # the publisher binds after we connect
    sub.connect(endpoint)
    # the run holds its start until this subscriber is there (it connects within ms of the
    # bind), so that tick 0's message is not published before anyone listens; polled, so
    # that the first message is read as it arrives
    argv = [*RTLOOP, "run", str(tree.step), "--clock", "realtime", "--duration", "0.5",
            "--no-log", "--telemetry", endpoint, "--set", "telemetry.wait_for_subscriber=30"]
    wall_started = time.time()
    started = time.perf_counter()
    run = tree.popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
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


class LiveRun:
    """A realtime run of step.toml with its control channel on an ipc path, for the small
    commands (``with LiveRun(tree, directory) as run: run.status()``)."""

    key = "joints.joint1.controller.K"

    def __init__(self, tree: Tree, directory: Path) -> None:
        self.tree = tree
        self.control = f"ipc://{directory}/control-{abs(hash(tree.root))}.ipc"
        self.sets = 0

    def __enter__(self) -> LiveRun:
        self.run = self.tree.popen([*RTLOOP, "run", str(self.tree.step), "--clock", "realtime",
                                    "--duration", "3600", "--no-log", "--set",
                                    "telemetry.enabled=false", "--control", self.control],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while self.tree.run([*RTLOOP, "status", "--endpoint", self.control],
                            capture_output=True).returncode != 0:
            if time.monotonic() > deadline or self.run.poll() is not None:
                raise SystemExit("the run's control channel never answered")
            time.sleep(0.2)
        return self

    def command(self, name: str) -> float:
        argv = [*RTLOOP, name]
        if name in ("get", "set"):
            argv.append(self.key)
        if name == "set":  # a value other than the one in use each time: one unchanged is refused
            self.sets += 1
            argv.append(f"[{64 + self.sets % 2}, 16]")
        return timed(self.tree, [*argv, "--endpoint", self.control])

    def __exit__(self, *exc: object) -> None:
        self.tree.run([*RTLOOP, "stop", "--endpoint", self.control], capture_output=True)
        try:
            self.run.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.run.kill()


def refused_port(tree: Tree, port: int) -> float:
    """A run whose telemetry port another process holds: the command to its exit 9."""
    return timed(tree, [*RTLOOP, "run", str(tree.step), "--no-log", "--telemetry",
                        f"tcp://127.0.0.1:{port}"], expect=9)


def uptime() -> str:
    """The machine's load, as ``uptime`` prints it (its load averages if it is missing)."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def figures(values: list[float]) -> dict[str, float]:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def measure(trees: list[Tree], repeat: int) -> dict[str, list[dict[str, list[float]]]]:
    """Every figure, ``repeat`` times, for each tree in turn within each repetition."""
    times: list[dict[str, list[float]]] = [{} for _ in trees]

    def add(i: int, name: str, value: float) -> None:
        times[i].setdefault(name, []).append(value)

    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))  # an ephemeral port of this invocation, held
    holder.listen()
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        for n in range(repeat):
            for i, tree in enumerate(trees):
                add(i, "baseline: python -c pass", timed(tree, [sys.executable, "-c", "pass"]))
                add(i, "baseline: python -c 'import numpy'",
                    timed(tree, [sys.executable, "-c", "import numpy"]))
                add(i, "rtloop --help", timed(tree, [*RTLOOP, "--help"]))
                tick0, whole = first_tick(tree, directory, n)
                add(i, "first tick of rtloop run configs/step.toml", tick0)
                add(i, "rtloop run configs/step.toml --duration 0.5, whole", whole)
                add(i, "a taken telemetry port, to exit 9",
                    refused_port(tree, holder.getsockname()[1]))
        for i, tree in enumerate(trees):  # one live run at a time (two would share the CPUs)
            with LiveRun(tree, directory) as live:
                for _ in range(repeat):
                    for name in ("status", "get", "set"):
                        add(i, f"rtloop {name} (a live run)", live.command(name))
    holder.close()
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--against", type=Path, metavar="DIR",
                        help="also measure the rtloop of this checkout, interleaved (e.g. the "
                             "commit before a change)")
    args = parser.parse_args()
    trees = [Tree(HERE)] + ([Tree.at(args.against.resolve())] if args.against else [])
    print(f"before: {uptime()}")
    times = measure(trees, args.repeat)
    results: dict[str, dict[str, dict[str, float]]] = {}
    for tree, measured in zip(trees, times):
        print(f"\nrtloop of {tree.root}")
        table = results[str(tree.root)] = {name: figures(v) for name, v in measured.items()}
        width = max(len(name) for name in table)
        print(f"{'':{width}}  {'min':>8} {'median':>8} {'max':>8}  (s, {args.repeat} runs each)")
        for name, f in table.items():
            print(f"{name:{width}}  {f['min']:8.3f} {f['median']:8.3f} {f['max']:8.3f}")
    print(f"\nafter: {uptime()}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
