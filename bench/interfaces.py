"""The per-joint tick's control phase before and after a change, in one invocation.

    python bench/interfaces.py --before REF [--repeat N] [--seconds S]

configs/step.toml (the RAC on T(s) of (62)) and configs/two_link.toml (a RAC per joint on the
2-link arm), lockstep, in process, no log: p50 and p99 of the control phase (the controllers
and the envelope, ``control_us`` of the run's timing) and of the whole tick, the process's CPU
time per tick (which another job on the machine inflates less than the phases' wall-clock
figures) and the control phase's mean; the best of N runs of S simulated seconds each, with
this tree's code and with REF's (``git archive`` into a temporary directory), each run in its
own child process, the two trees alternating run by run so that the machine's load drifts over
both alike. Also configs/two_link_computed_torque.toml (the law across joints) with this
tree's code, where it exists.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

HERE = Path(__file__).resolve().parents[1]
CASES = ("step.toml", "two_link.toml", "two_link_computed_torque.toml")


def measure(tree: Path, seconds: float) -> dict[str, list[float]]:
    """Control-phase and tick p50, p99 (us) per case, with ``tree``'s code."""
    sys.path.insert(0, str(tree))
    from drivers import make_driver
    from rtloop.config.schema import load_config
    from rtloop.core.clock import LockstepClock
    from rtloop.core.loop import Loop

    out = {}
    for name in CASES:
        if not (tree / "configs" / name).exists():
            continue
        config = load_config(tree / "configs" / name, [
            "run.clock=\"lockstep\"", "driver.kind=\"inprocess\"", "telemetry.enabled=false",
            f"run.duration={seconds}"])
        loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
        cpu = time.process_time()
        result = loop.run()
        cpu = time.process_time() - cpu
        assert result.exit_code == 0, result.message
        timing = result.summary["timing"]
        out[name] = [timing["control_us"]["p50"], timing["control_us"]["p99"],
                     timing["tick_us"]["p50"], timing["tick_us"]["p99"],
                     cpu / result.ticks_run * 1e6, timing["control_us"]["mean"]]
    return out


def child(tree: Path, seconds: float) -> dict[str, list[float]]:
    out = subprocess.run([sys.executable, __file__, "--tree", str(tree), "--seconds",
                          str(seconds), "--json"], check=True, capture_output=True, text=True,
                         cwd=tree)
    return json.loads(out.stdout)


def best(runs: list[dict[str, list[float]]]) -> dict[str, list[float]]:
    return {key: [min(r[key][i] for r in runs) for i in range(6)] for key in runs[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", metavar="REF", required=False)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--tree", type=Path, default=HERE, help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.json:
        print(json.dumps(measure(args.tree, args.seconds)))
        return
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"lockstep, in process, no log, {args.seconds:g} s a run, best of {args.repeat}; "
          f"load average {load} at the start")
    trees = {"after": HERE}
    with tempfile.TemporaryDirectory() as tmp:
        if args.before:
            archive = subprocess.run(["git", "-C", str(HERE), "archive", args.before],
                                     check=True, capture_output=True).stdout
            with tarfile.open(fileobj=BytesIO(archive)) as tar:
                tar.extractall(tmp, filter="data")
            trees = {"before": Path(tmp), "after": HERE}
        runs: dict[str, list] = {name: [] for name in trees}
        for _ in range(args.repeat):
            for name, tree in trees.items():
                runs[name].append(child(tree, args.seconds))
    figures = {name: best(r) for name, r in runs.items()}
    print("  case                            tree     control p50   p99 (us)   tick p50   p99"
          "   CPU/tick   control mean (us)")
    for case in CASES:
        for name in trees:
            if case in figures[name]:
                c50, c99, t50, t99, cpu, mean = figures[name][case]
                print(f"  {case:31s} {name:7s} {c50:10.2f} {c99:8.2f}   {t50:9.2f} {t99:7.2f}"
                      f"   {cpu:8.2f}   {mean:8.2f}")
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"load average {load} at the end")


if __name__ == "__main__":
    main()
