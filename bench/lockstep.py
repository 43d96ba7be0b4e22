"""Lockstep throughput of the paper's experiment, before and after, in one invocation.

    python bench/lockstep.py [--repeat N] [--before REF]

Experiment 1 (20 s = 4000 ticks, configs/step.toml) in lockstep in-process through the real
loop, on the identified plant (T(s) of (62)) and the 1-link arm, and the 2-link arm of
configs/two_link.toml: best wall time of N runs, with and without the run log, and the ratio
to real time. With ``--before REF`` (a git ref, e.g. the commit a change started from) the
same runs of that commit's code (``git archive`` into a temporary directory, run there in a
child process) come first, then this tree's, and the speed-up of each case.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
CASES = (("identified", "step.toml", "identified"), ("arm, 1 link", "step.toml", "arm"),
         ("arm, 2 links", "two_link.toml", "arm"))


def measure(tree: Path, repeat: int) -> dict[str, float]:
    """Best wall time (s) per case and log setting, with ``tree``'s code."""
    sys.path.insert(0, str(tree))
    from drivers import make_driver
    from rtloop.clock import LockstepClock
    from rtloop.config import load_config
    from rtloop.loop import Loop
    from rtloop.runlog import Recorder

    def once(config_name: str, plant: str, with_log: bool) -> float:
        config = load_config(tree / "configs" / config_name, [f"plant.kind={plant}"])
        loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
        with tempfile.TemporaryDirectory() as tmp:
            if with_log:
                loop.recorder = Recorder(Path(tmp) / "bench.rtlog",
                                         {"format": "rtloop-log", "columns": loop.columns})
                loop.recorder.open()
            result = loop.run()
        assert result.exit_code == 0, result.message
        return result.wall_time

    out = {}
    for name, config_name, plant in CASES:
        for with_log in (False, True):
            out[f"{name}|{with_log}"] = min(once(config_name, plant, with_log)
                                            for _ in range(repeat))
    return out


def before(ref: str, repeat: int) -> dict[str, float]:
    """:func:`measure` of commit ``ref``'s tree, in a child process."""
    archive = subprocess.run(["git", "-C", str(HERE), "archive", ref], check=True,
                             capture_output=True).stdout
    with tempfile.TemporaryDirectory() as tmp:
        with tarfile.open(fileobj=BytesIO(archive)) as tar:
            tar.extractall(tmp, filter="data")
        child = subprocess.run([sys.executable, __file__, "--tree", tmp, "--repeat",
                                str(repeat), "--json"], check=True, capture_output=True,
                               text=True, cwd=tmp)
    return json.loads(child.stdout)


def show(label: str, walls: dict[str, float], reference: dict[str, float] | None) -> None:
    print(label)
    for key, wall in walls.items():
        name, with_log = key.split("|")
        line = (f"  {name:13s} {'run log' if with_log == 'True' else 'no log ':8s}"
                f"{wall * 1000:7.1f} ms {20.0 / wall:6.0f}x real time ({wall / 4000 * 1e6:5.1f}"
                " us/tick)")
        if reference:
            line += f"  {reference[key] / wall:4.2f}x faster"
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
    print(f"experiment 1, 20 s = 4000 ticks, lockstep in-process, best of {args.repeat}")
    reference = before(args.before, args.repeat) if args.before else None
    if reference:
        show(f"before ({args.before})", reference, None)
    show("this tree", measure(args.tree, args.repeat), reference)


if __name__ == "__main__":
    main()
