"""The tick's cost of watching the companion, with and without the watch, in one invocation.

    python bench/companion_watch.py [--calls N]

``RingRecorder.record(row)`` (the tick's record phase: the row into the out-ring) of a
configs/step.toml row, timed call by call, in alternating blocks of 1000 calls with the watch
(:class:`rtloop.runner.session.CompanionWatch`, what a realtime run does) and without it (lockstep);
a reader empties the ring between calls, outside the timed region. Prints p50/p99/p99.9 of
each and their difference.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rtloop.core import ring  # noqa: E402
from rtloop.core.timing import TimingStats  # noqa: E402
from rtloop.runner.session import TIMING_FIELDS, CompanionWatch, RingRecorder  # noqa: E402

COLUMNS = 22  # a configs/step.toml row: t and the joint's 21 signals
PERIOD = 0.005


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=200_000, help="calls of each kind")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir="/dev/shm") as tmp:
        out, inbox = Path(tmp) / "out", Path(tmp) / "in"
        ring.create(out, 2000, 8 * (TIMING_FIELDS + COLUMNS))
        ring.create(inbox, 64, 64)
        columns = [f"c{i}" for i in range(COLUMNS)]
        recorders = {"without": RingRecorder(out, inbox, columns, TimingStats(5_000_000),
                                             True),
                     "with": RingRecorder(out, inbox, columns, TimingStats(5_000_000), False,
                                          watch=CompanionWatch(0.1, 2 * PERIOD))}
        reader = ring.RingReader(out)
        times: dict[str, list[int]] = {name: [] for name in recorders}
        clock = time.perf_counter_ns
        k = 0
        for _ in range(args.calls // 1000):
            for name, recorder in recorders.items():
                recorder.out.position = reader.position  # (two writers of one ring, in turn)
                recorder.out._free_until = 0
                spent = times[name]
                for _ in range(1000):
                    row = [k * PERIOD] + [0.5] * (COLUMNS - 1)
                    started = clock()
                    recorder.record(row)
                    spent.append(clock() - started)
                    reader.get()
                    k += 1
                assert recorder.error is None, recorder.error
        for recorder in recorders.values():
            recorder.release()
        reader.close()
    p = {name: np.percentile(np.array(t) / 1e3, [50, 99, 99.9]) for name, t in times.items()}
    for name, (p50, p99, p999) in p.items():
        print(f"record() {name:>7} the watch: p50 {p50:.2f} / p99 {p99:.2f} / p99.9 "
              f"{p999:.2f} us ({args.calls} calls)")
    d = p["with"] - p["without"]
    print(f"the watch costs: p50 {d[0]:+.2f} / p99 {d[1]:+.2f} / p99.9 {d[2]:+.2f} us a tick")


if __name__ == "__main__":
    main()
