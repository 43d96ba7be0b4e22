"""Telemetry figures: publish cost per tick, loop -> subscriber latency, sustained rate.

    python bench/telemetry.py [--quick]

1. Publish cost: ``Publisher.record(row)`` timed inside lockstep runs of configs/step.toml
   (4000 ticks each, hot caches) with one subscriber process draining; the whole tick (run
   wall time per tick) without a publisher (the baseline), with a publisher and nobody
   subscribed, and with one subscriber, in the same invocation. Then (1b) the compute time of
   each tick of a realtime run at the 5 ms period, without and with the publisher: the cost
   as a real loop pays it (cold caches after each sleep).
2. End-to-end latency on loopback (tcp and ipc): rows published at the loop's 5 ms period,
   time taken just before ``record()`` and when a separate subscriber process (pyzmq + msgpack,
   nothing of rtloop) has the decoded map; both on CLOCK_MONOTONIC.
3. Sustained rate: messages published at a fixed rate (busy-paced) for 2 s to one local
   subscriber that decodes each; the loss at each rate, and the highest rate without any.

Figures are median, p99 and max over all samples; nothing here is a pass/fail test.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers import make_driver  # noqa: E402
from rtloop.config.schema import TelemetrySettings, load_config  # noqa: E402
from rtloop.core.clock import make_clock  # noqa: E402
from rtloop.core.loop import Loop  # noqa: E402
from rtloop.runner.telemetry import Publisher  # noqa: E402

SUBSCRIBER = textwrap.dedent("""
    import json, sys, time
    import msgpack, zmq
    endpoint, count, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    sub = zmq.Context().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"rtloop")
    sub.connect(endpoint)
    seqs, stamps = [], []
    now = time.monotonic_ns
    while len(seqs) < count and sub.poll(2000):
        frames = sub.recv_multipart()
        m = msgpack.unpackb(frames[1], raw=False)
        stamps.append(now())
        seqs.append(m["seq"])
    json.dump({"seqs": seqs, "stamps": stamps}, open(out, "w"))
""")


def loop_of(duration: float = 20.0) -> Loop:
    cfg = load_config(ROOT / "configs" / "step.toml", [f"run.duration={duration}"])
    return Loop(cfg, make_driver(cfg), make_clock("lockstep", cfg.run.period))


def rows_of_a_run() -> tuple[list[str], list[list[float]]]:
    loop = loop_of()
    rows: list[list[float]] = []

    class Keep:
        def record(self, row):
            rows.append(list(row))

    loop.sinks.append(Keep())
    loop.run()
    return loop.columns, rows


def figures(ns: list[int] | np.ndarray, scale: float = 1e-3) -> str:
    a = np.asarray(ns, dtype=float) * scale
    return (f"median {np.median(a):7.2f}  p99 {np.percentile(a, 99):7.2f}  "
            f"max {a.max():8.2f}  (n = {len(a)})")


class Subscriber:
    """A subscriber process (pyzmq + msgpack only) that reports seq and receive time."""

    def __init__(self, endpoint: str, count: int, tmp: Path) -> None:
        self.out = tmp / f"sub-{time.monotonic_ns()}.json"
        self.proc = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, str(count),
                                      str(self.out)])

    def result(self) -> tuple[list[int], list[int]]:
        self.proc.wait(timeout=120)
        data = json.loads(self.out.read_text())
        return data["seqs"], data["stamps"]


def publisher(columns: list[str], endpoint: str, sndhwm: int = 1000,
              decimation: int = 1) -> Publisher:
    p = Publisher(columns, TelemetrySettings(enabled=True, endpoint=endpoint, sndhwm=sndhwm,
                                             decimation=decimation))
    p.bind()
    return p


def bench_publish_cost(tmp: Path, runs: int) -> None:
    print("1. publish cost per tick (lockstep configs/step.toml, 4000 ticks a run, "
          f"{runs} runs each)")
    ns = time.perf_counter_ns
    for label, decimation in (("every tick", 1), ("decimation 10", 10)):
        costs: list[int] = []
        for _ in range(runs):
            loop = loop_of()
            pub = publisher(loop.columns, f"ipc://{tmp}/cost.ipc", sndhwm=10_000,
                            decimation=decimation)
            sub = Subscriber(pub.endpoint, loop.config.run.ticks // decimation, tmp)
            assert pub.wait_for_subscriber(30)

            class Timed:
                def record(self, row, pub=pub, costs=costs):
                    t0 = ns()
                    pub.record(row)
                    costs.append(ns() - t0)

            loop.sinks.append(Timed())
            loop.run()
            seqs, _ = sub.result()
            pub.close()
            assert len(seqs) == loop.config.run.ticks // decimation, "lost messages"
        print(f"   record(row), {label:<14} us: {figures(costs)}")

    per_tick: dict[str, list[float]] = {}
    for _ in range(runs):
        for case in ("no publisher (baseline)", "publisher, no subscriber",
                     "publisher, one subscriber"):
            loop = loop_of()
            pub = sub = None
            if case != "no publisher (baseline)":
                pub = publisher(loop.columns, f"ipc://{tmp}/tick.ipc", sndhwm=10_000)
                loop.sinks.append(pub)
                if case.endswith("one subscriber"):
                    sub = Subscriber(pub.endpoint, loop.config.run.ticks, tmp)
                    assert pub.wait_for_subscriber(30)
            result = loop.run()
            if sub is not None:
                sub.result()
            if pub is not None:
                pub.close()
            per_tick.setdefault(case, []).append(result.wall_time / result.ticks * 1e6)
    base = statistics.median(per_tick["no publisher (baseline)"])
    for case, values in per_tick.items():
        m = statistics.median(values)
        print(f"   whole tick, {case:<26}: {m:6.2f} us/tick (x{m / base:.2f} the baseline)")


def bench_paced_tick(tmp: Path, seconds: float) -> None:
    print(f"1b. the whole tick at the 5 ms pace (realtime clock, {seconds:g} s each), "
          "compute time of Loop.tick")
    results = {}
    for case in ("no publisher (baseline)", "publisher, one subscriber"):
        loop = loop_of(seconds)
        loop.clock = make_clock("realtime", loop.period)
        pub = sub = None
        if case != "no publisher (baseline)":
            pub = publisher(loop.columns, f"ipc://{tmp}/paced.ipc")
            sub = Subscriber(pub.endpoint, loop.config.run.ticks, tmp)
            assert pub.wait_for_subscriber(30)
            loop.sinks.append(pub)
        costs: list[int] = []
        tick, ns = loop.tick, time.perf_counter_ns

        def timed(k: int, tick=tick, costs=costs, ns=ns) -> None:
            t0 = ns()
            tick(k)
            costs.append(ns() - t0)

        loop.tick = timed  # Loop.run calls self.tick
        loop.run()
        if sub is not None:
            seqs, _ = sub.result()
            pub.close()
            assert len(seqs) == loop.config.run.ticks, "lost messages"
        results[case] = costs
        print(f"   {case:<26} us: {figures(costs)}")
    base = np.median(results["no publisher (baseline)"])
    with_pub = np.median(results["publisher, one subscriber"])
    print(f"   median ratio x{with_pub / base:.2f}, difference {(with_pub - base) / 1e3:.1f} us")


def bench_latency(columns: list[str], rows: list[list[float]], tmp: Path, count: int) -> None:
    print(f"2. end-to-end latency, loop -> subscriber, one message every 5 ms ({count} each)")
    period_ns = 5_000_000
    for endpoint in ("tcp://127.0.0.1:*", f"ipc://{tmp}/lat.ipc"):
        pub = publisher(columns, endpoint)
        sub = Subscriber(pub.endpoint, count, tmp)
        assert pub.wait_for_subscriber(30)
        sent, costs = [], []
        clock = time.monotonic_ns
        start = clock() + period_ns
        for k in range(count):
            deadline = start + k * period_ns
            wait = deadline - clock()
            if wait > 0:
                time.sleep(wait * 1e-9)
            t0 = clock()
            sent.append(t0)
            pub.record(rows[k % len(rows)])
            costs.append(clock() - t0)
        seqs, stamps = sub.result()
        pub.close()
        latency = [stamp - sent[s] for s, stamp in zip(seqs, stamps)]
        kind = endpoint.partition(":")[0]
        print(f"   {kind:<3} latency       us: {figures(latency)}  lost {count - len(seqs)}")
        print(f"   {kind:<3} record(row)   us: {figures(costs)}  (at the 5 ms pace)")


def bench_rate(columns: list[str], rows: list[list[float]], tmp: Path, seconds: float,
               rates: list[int]) -> None:
    print(f"3. sustained rate to one subscriber (ipc, sndhwm 1000, {seconds:g} s at each rate)")
    best = 0
    for rate in rates + [0]:
        count = int(rate * seconds) if rate else 100_000
        pub = publisher(columns, f"ipc://{tmp}/rate.ipc")
        sub = Subscriber(pub.endpoint, count, tmp)
        assert pub.wait_for_subscriber(30)
        interval = 1e9 / rate if rate else 0.0
        now = time.perf_counter_ns
        start = now()
        for k in range(count):
            if rate:
                deadline = start + k * interval
                while now() < deadline:
                    pass
            pub.record(rows[k % len(rows)])
        elapsed = (now() - start) * 1e-9
        seqs, _ = sub.result()
        pub.close()
        lost = count - len(seqs)
        label = f"{rate:>6} msg/s" if rate else "unpaced    "
        print(f"   {label}: sent {count:>6} in {elapsed:5.2f} s ({count / elapsed:7.0f}/s), "
              f"received {len(seqs):>6}, lost {lost} ({100 * lost / count:.1f} %)")
        if rate and lost == 0:
            best = max(best, rate)
    print(f"   highest rate without loss: {best} msg/s "
          f"({best * 0.005:.0f}x the 200 messages/s of a 5 ms loop)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer samples")
    args = parser.parse_args()
    import os

    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} "
          f"({os.cpu_count()} CPUs)")
    columns, rows = rows_of_a_run()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bench_publish_cost(tmp, 1 if args.quick else 3)
        bench_paced_tick(tmp, 2.0 if args.quick else 10.0)
        bench_latency(columns, rows, tmp, 400 if args.quick else 2000)
        bench_rate(columns, rows, tmp, 0.5 if args.quick else 2.0,
                   [1000, 2000, 5000, 10_000, 20_000, 40_000])
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
