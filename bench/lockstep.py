"""Lockstep throughput of the paper's experiment, before and after, in one invocation.

    python bench/lockstep.py [--repeat N] [--before REF]

Experiment 1 (20 s = 4000 ticks, configs/step.toml) in lockstep in-process through the real
loop, on the identified plant (T(s) of (62)) and the 1-link arm, and the 2-link arm of
configs/two_link.toml: best wall time of N runs, and the ratio to real time; also by the
process's CPU time (``time.process_time``), which another job on the machine inflates less
than the wall time. Three ways with the log: none; the in-process recorder thread
(``rtloop.runner.runlog.Recorder``, what ``rtloop identify`` uses: its thread's CPU time counts);
and
as ``rtloop run --log`` does it (``rtloop.runner.session.RunSession``: each row into the ring, the
companion process writes the log: this process's CPU time is the loop's, the companion's is
its own, on the other CPU; the wall time waits for the companion whenever the ring is full). With
``--before REF`` (a git ref, e.g. the commit a change started from) the same runs of that
commit's code (``git archive`` into a temporary directory) run too, each tree in its own child
processes, the two alternating run by run so that the machine's load drifts over both alike;
then the speed-up of each case.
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

# As `rtloop run` (rtloop/tools/cli.py) before numpy loads: one OpenBLAS thread. Otherwise the
# worker
# threads it starts for the plant's and controllers' set-up (scipy) spin after it, and the
# process's CPU time counts their spinning as the loop's. Children inherit it.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

HERE = Path(__file__).resolve().parents[1]
CASES = (("identified", "step.toml", "identified"), ("arm, 1 link", "step.toml", "arm"),
         ("arm, 2 links", "two_link.toml", "arm"))


MODES = ("no log", "run log", "ring log")


def measure(tree: Path, repeat: int) -> dict[str, list[float]]:
    """Best wall and CPU time (s) per case and log setting, with ``tree``'s code."""
    sys.path.insert(0, str(tree))
    from drivers import make_driver
    from rtloop.config.schema import load_config
    from rtloop.core.clock import LockstepClock
    from rtloop.core.loop import Loop
    from rtloop.runner.runlog import Recorder
    from rtloop.runner.session import RunSession, SessionOptions

    def once(config_name: str, plant: str, mode: str) -> tuple[float, float]:
        overrides = [f"plant.kind={plant}", "run.clock=lockstep", "driver.kind=inprocess",
                     "telemetry.enabled=false"]
        config = load_config(tree / "configs" / config_name, overrides)
        with tempfile.TemporaryDirectory() as tmp:
            if mode == "ring log":  # as `rtloop run --log`: the ring, the companion writes
                with RunSession(config,
                                SessionOptions(log_path=Path(tmp) / "bench.rtlog")) as session:
                    cpu = time.process_time()  # this process: the loop (the companion apart)
                    result = session.run()
                    cpu = time.process_time() - cpu
            else:
                loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
                if mode == "run log":  # the in-process recorder thread (the companion's writer)
                    loop.recorder = Recorder(Path(tmp) / "bench.rtlog",
                                             {"format": "rtloop-log", "columns": loop.columns})
                    loop.recorder.open()
                cpu = time.process_time()
                result = loop.run()
                cpu = time.process_time() - cpu
        assert result.exit_code == 0, result.message
        return result.wall_time, cpu

    out = {}
    for name, config_name, plant in CASES:
        for mode in MODES:
            runs = [once(config_name, plant, mode) for _ in range(repeat)]
            out[f"{name}|{mode}"] = [min(w for w, _ in runs), min(c for _, c in runs)]
    return out


def child(tree: Path) -> dict[str, list[float]]:
    """One :func:`measure` run of each case with ``tree``'s code, in a child process."""
    out = subprocess.run([sys.executable, __file__, "--tree", str(tree), "--repeat", "1",
                          "--json"], check=True, capture_output=True, text=True, cwd=tree)
    return json.loads(out.stdout)


def best(runs: list[dict[str, list[float]]]) -> dict[str, list[float]]:
    return {key: [min(r[key][0] for r in runs), min(r[key][1] for r in runs)]
            for key in runs[0]}


def show(label: str, times: dict[str, list[float]],
         reference: dict[str, list[float]] | None) -> None:
    print(label)
    print("  case          log        wall ms  x real time   CPU ms  x real time (CPU)")
    for key, (wall, cpu) in times.items():
        name, mode = key.split("|")
        line = (f"  {name:13s} {mode:9s}"
                f"{wall * 1000:8.1f} {20.0 / wall:8.0f}x   {cpu * 1000:8.1f} {20.0 / cpu:8.0f}x")
        if reference:
            line += (f"   {reference[key][0] / wall:4.2f}x faster (wall), "
                     f"{reference[key][1] / cpu:4.2f}x (CPU)")
        print(line)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per case (best taken)")
    parser.add_argument("--before", metavar="REF", help="also measure this git ref, first")
    parser.add_argument("--tree", type=Path, default=HERE, help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.json:
        print(json.dumps(measure(args.tree, args.repeat)))
        return
    print(f"experiment 1, 20 s = 4000 ticks, lockstep in-process, best of {args.repeat}; "
          f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())} at the start")
    if not args.before:
        show("this tree", measure(args.tree, args.repeat), None)
        print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())} at the end")
        return
    archive = subprocess.run(["git", "-C", str(HERE), "archive", args.before], check=True,
                             capture_output=True).stdout
    with tempfile.TemporaryDirectory() as tmp:
        with tarfile.open(fileobj=BytesIO(archive)) as tar:
            tar.extractall(tmp, filter="data")
        runs: dict[str, list] = {"before": [], "after": []}
        for _ in range(args.repeat):  # alternating: the load drifts over both alike
            runs["before"].append(child(Path(tmp)))
            runs["after"].append(child(args.tree))
    reference = best(runs["before"])
    show(f"before ({args.before})", reference, None)
    show("this tree", best(runs["after"]), reference)
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())} at the end")


if __name__ == "__main__":
    main()
