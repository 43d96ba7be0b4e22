"""Foundation figures: the cost of one RAC step, and lockstep speed of the paper's experiment.

    python bench/foundation.py [--repeat N]

1. One joint's controller step (plain floats): median / p99 / max in us over many ticks of
   experiment 1's signals, for the RAC and, as the baseline in the same invocation, the
   "without RAC" inner loop (13); their ratio.
2. The 20 s experiment (4000 ticks) in lockstep in-process through the real loop (run log
   written by its thread), on the identified plant and on the arm: wall time and the ratio to
   real time; the same without the run log as a baseline.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers import make_driver  # noqa: E402
from rtloop.config.schema import load_config  # noqa: E402
from rtloop.control import make_controller  # noqa: E402
from rtloop.core.clock import LockstepClock  # noqa: E402
from rtloop.core.loop import Loop  # noqa: E402
from rtloop.runner.runlog import Recorder  # noqa: E402


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def controller_step_cost(config_name: str, kind: str, ticks: int = 20000) -> list[float]:
    config = load_config(ROOT / "configs" / config_name,
                         [f"joints.joint1.controller.kind={kind}"])
    joint = config.joints[0]
    controller = make_controller(joint.controller_kind, joint.controller, config.run.period)
    clock = time.perf_counter_ns
    costs = []
    q = qd = 0.0
    for k in range(ticks):
        t = k * 0.005
        reference = joint.reference.value(t)
        start = clock()
        v = controller.step(reference, q, qd)
        costs.append((clock() - start) / 1000.0)
        # a crude plant so the signals move like a run's
        qd += 0.005 * (1.91 * max(-12.0, min(12.0, v)) - 24.15 * qd)
        q += 0.005 * qd
    return costs[100:]


def lockstep_run(config_name: str, plant: str, with_log: bool) -> float:
    config = load_config(ROOT / "configs" / config_name, [f"plant.kind={plant}"])
    driver = make_driver(config)
    loop = Loop(config, driver, LockstepClock(config.run.period))
    if with_log:
        with tempfile.TemporaryDirectory() as tmp:
            loop.recorder = Recorder(Path(tmp) / "bench.rtlog",
                                     {"format": "rtloop-log", "columns": loop.columns})
            loop.recorder.open()
            result = loop.run()
    else:
        result = loop.run()
    assert result.exit_code == 0, result.message
    return result.wall_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="lockstep runs per case")
    args = parser.parse_args()

    print("controller step, one joint (us): median / p99 / max")
    medians = {}
    for kind in ("rac", "without_rac"):
        costs = controller_step_cost("step.toml", kind)
        medians[kind] = statistics.median(costs)
        print(f"  {kind:12s} {medians[kind]:6.2f} / {percentile(costs, 0.99):6.2f} / "
              f"{max(costs):8.2f}")
    print(f"  ratio rac / without_rac (median): {medians['rac'] / medians['without_rac']:.2f}")

    print(f"\nexperiment 1, 20 s = 4000 ticks, lockstep in-process, best of {args.repeat}")
    for plant in ("identified", "arm"):
        for with_log in (True, False):
            wall = min(lockstep_run("step.toml", plant, with_log) for _ in range(args.repeat))
            print(f"  {plant:10s} {'run log' if with_log else 'no log ':8s} {wall * 1000:7.1f} ms"
                  f"  {20.0 / wall:6.0f}x real time  ({wall / 4000 * 1e6:5.1f} us/tick)")


if __name__ == "__main__":
    main()
