"""What a plugin kind costs the tick: the built-in RAC against the same RAC loaded through an
entry point, in one invocation.

    python bench/plugin_tick.py [--repeat N]

Experiment 1 (configs/step.toml, 20 s = 4000 ticks) in lockstep with the in-process driver,
through ``rtloop.run`` (the real loop, no log): once with ``kind = "rac"`` (the built-in), once
with ``kind = "rac_plugin"``, a subclass of the built-in class that only renames it, installed
into a temporary directory as a package with its entry point (a ``*.dist-info`` with
``entry_points.txt``, found on ``sys.path`` as pip's installs are) and resolved by the
controllers' registry. The two alternate run by run, N times each, so that the machine's load
drifts over both alike; the figures are the tick's compute time (read + control + write) from
the run's timing summary, p50 and p99 (us), the best of the N runs and their median. The rows
of the two are checked equal to the bit: the same law, the same numbers.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MODULE = '''"""The built-in RAC under another name: as far as rtloop can tell, a plugin."""

from rtloop.control.rac import RobustAdaptiveController


class PluginRac(RobustAdaptiveController):
    kind = "rac_plugin"
'''


def install(directory: Path) -> None:
    """The plugin package and its entry point in ``directory``, on ``sys.path``."""
    (directory / "bench_rac_plugin.py").write_text(MODULE)
    info = directory / "bench_rac_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: bench_rac_plugin\n"
                                   "Version: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[rtloop.controllers]\nrac_plugin = bench_rac_plugin:PluginRac\n")
    sys.path.insert(0, str(directory))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    import rtloop
    from rtloop.settings.registry import CONTROLLERS

    overrides = ["driver.kind=inprocess", "telemetry.enabled=false"]
    with tempfile.TemporaryDirectory() as tmp:
        install(Path(tmp))
        CONTROLLERS.refresh()
        assert "rac_plugin" in CONTROLLERS.installed(), "the entry point is not found"
        figures: dict[str, list[tuple[float, float]]] = {"rac": [], "rac_plugin": []}
        rows = {}
        for _ in range(args.repeat):
            for kind in figures:
                result = rtloop.run(ROOT / "configs" / "step.toml",
                                    [*overrides, f"joints.joint1.controller.kind={kind}"],
                                    clock="lockstep")
                assert result.ok, result.message
                tick = result.summary["timing"]["tick_us"]
                figures[kind].append((tick["p50"], tick["p99"]))
                rows[kind] = result.rows
        assert CONTROLLERS.loaded()["rac_plugin"].__module__ == "bench_rac_plugin"
    same = rows["rac"].tobytes() == rows["rac_plugin"].tobytes()
    print(f"experiment 1, lockstep, in-process, {args.repeat} runs each, alternating; "
          f"rows equal to the bit: {same}")
    print(f"{'kind':<32} {'p50 best':>9} {'p50 med':>9} {'p99 best':>9} {'p99 med':>9}  (us)")
    for kind, label in (("rac", "built-in rac"), ("rac_plugin", "rac through an entry point")):
        p50 = [f[0] for f in figures[kind]]
        p99 = [f[1] for f in figures[kind]]
        print(f"{label:<32} {min(p50):9.2f} {statistics.median(p50):9.2f} {min(p99):9.2f} "
              f"{statistics.median(p99):9.2f}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
