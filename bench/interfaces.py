"""The per-joint tick's control phase against an earlier commit's, in one process.

    python bench/interfaces.py --before REF [--blocks N] [--ticks T]

configs/step.toml (the RAC on T(s) of (62)) and configs/two_link.toml (a RAC per joint on the
2-link arm), lockstep, in process, no log. One loop per config; its ticks alternate, block by
block (T ticks a block, 2 N blocks), between this tree's ``Loop.tick`` and REF's (its source,
``git show REF:rtloop/core/loop.py``, compiled in this tree's module), so that both tick the same
objects and the machine's load drifts over both alike: the control phase (the controllers and the
envelope, ``timing.last_control``) of each tick, the median of each block, then the median and
the best of those per tree. The same code against itself (``--before HEAD``) shows the noise.
configs/two_link_computed_torque.toml (the law across joints) with this tree's tick alone.
"""

from __future__ import annotations

import argparse
import ast
import os
import statistics
import subprocess
import types
from pathlib import Path

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

HERE = Path(__file__).resolve().parents[1]
OFFLINE = ['run.clock="lockstep"', 'driver.kind="inprocess"', "telemetry.enabled=false",
           "run.duration=1000"]


def tick_of(ref: str) -> types.FunctionType:
    """``Loop.tick`` as REF wrote it, compiled with this tree's module globals."""
    import rtloop.core.loop as module

    source = subprocess.run(["git", "-C", str(HERE), "show", f"{ref}:rtloop/core/loop.py"],
                            check=True, capture_output=True, text=True).stdout
    loop = next(n for n in ast.parse(source).body
                if isinstance(n, ast.ClassDef) and n.name == "Loop")
    tick = next(n for n in loop.body if isinstance(n, ast.FunctionDef) and n.name == "tick")
    namespace = dict(vars(module))
    exec(compile(ast.Module(body=[tick], type_ignores=[]), f"{ref}:loop.py", "exec"),
         namespace)
    return namespace["tick"]


def blocks(name: str, ticks: dict[str, object], count: int, size: int) -> dict[str, list]:
    """Each tick function's block medians of the control phase (ns), alternating."""
    from drivers import make_driver
    from rtloop.config.schema import load_config
    from rtloop.core.clock import LockstepClock
    from rtloop.core.loop import Loop

    config = load_config(HERE / "configs" / name, OFFLINE)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    loop.driver.open()
    loop.envelope.arm()
    bound = {label: types.MethodType(f, loop) if f is not None else loop.tick
             for label, f in ticks.items()}
    out: dict[str, list] = {label: [] for label in bound}
    k = 0
    for i in range(count):
        order = list(bound.items()) if i % 2 else list(reversed(bound.items()))
        for label, tick in order:
            phases = []
            for _ in range(size):
                tick(k)
                phases.append(loop.timing.last_control)
                k += 1
            out[label].append(statistics.median(phases))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", metavar="REF", required=True)
    parser.add_argument("--blocks", type=int, default=40, help="blocks per tree")
    parser.add_argument("--ticks", type=int, default=200, help="ticks per block")
    args = parser.parse_args()
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"control phase per tick (ns), {args.blocks} blocks of {args.ticks} ticks per tree, "
          f"alternating; load average {load} at the start")
    before = tick_of(args.before)
    print("  case                            tree      median of blocks   best block")
    for name in ("step.toml", "two_link.toml"):
        for label, medians in blocks(name, {"before": before, "after": None}, args.blocks,
                                     args.ticks).items():
            print(f"  {name:31s} {label:8s} {statistics.median(medians):12.0f} "
                  f"{min(medians):12.0f}")
    name = "two_link_computed_torque.toml"
    if (HERE / "configs" / name).exists():
        (medians,) = blocks(name, {"after": None}, args.blocks, args.ticks).values()
        print(f"  {name:31s} {'after':8s} {statistics.median(medians):12.0f} "
              f"{min(medians):12.0f}")
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"load average {load} at the end")


if __name__ == "__main__":
    main()
