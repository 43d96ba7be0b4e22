"""The cost of a run-time change on each side: prepare (outside the loop) and apply (at a tick
boundary, inside it), for a gain of each controller kind and for the largest table by value.

    python bench/changes.py [--repeat N]

Prints, per change: the records it takes, prepare's median time (parsing, validation, scipy)
and apply's median and max time over N repeats (what the tick that takes the change pays on
top of its compute), in us.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers import make_driver  # noqa: E402
from rtloop.config.schema import load_config  # noqa: E402
from rtloop.core import changes  # noqa: E402
from rtloop.core.clock import LockstepClock  # noqa: E402
from rtloop.core.loop import Loop  # noqa: E402

STEP = ROOT / "configs" / "step.toml"
TABLE = "[" + ", ".join(f"[{i * 0.01:.2f}, {i * 1e-3:.4f}]"
                        for i in range(changes.MAX_TABLE_POINTS)) + "]"
CASES = [
    ("rac K", [], "joints.joint1.controller.K", "[80.0, 18.0]"),
    ("rac mu_integral", [], "joints.joint1.controller.rac.mu_integral", "[0.3]"),
    ("without_rac K", ["joints.joint1.controller.kind=without_rac"],
     "joints.joint1.controller.K", "[80.0, 18.0]"),
    ("pid kp", ["joints.joint1.controller.kind=pid"], "joints.joint1.controller.pid.kp", "70"),
    ("reference step", [], "joints.joint1.reference", '{kind = "step", final = 0.5}'),
    (f"reference table {changes.MAX_TABLE_POINTS} points", [], "joints.joint1.reference",
     f'{{kind = "table", points = {TABLE}}}'),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=200)
    args = parser.parse_args()
    print(f"{'change':34s} {'records':>7s} {'prepare us':>11s} {'apply us':>9s} {'max':>8s}")
    for label, overrides, key, value in CASES:
        config = load_config(STEP, overrides)
        loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
        loop.driver.open()
        loop.tick(0)
        prepare_s, apply_s = [], []
        for k in range(1, args.repeat + 1):
            started = time.perf_counter()
            records, _ = changes.prepare(config, key, value)
            prepared = time.perf_counter()
            for record in records:
                changes.apply(loop, record, k)
            applied = time.perf_counter()
            prepare_s.append(prepared - started)
            apply_s.append(applied - prepared)
        print(f"{label:34s} {len(records):7d} {statistics.median(prepare_s) * 1e6:11.1f} "
              f"{statistics.median(apply_s) * 1e6:9.1f} {max(apply_s) * 1e6:8.1f}")


if __name__ == "__main__":
    main()
