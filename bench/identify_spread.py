"""How far `rtloop identify` lands from the truth, over sensor-noise seeds.

Runs configs/identify.toml (lockstep) for seeds 1..N on the `identified` plant (the paper's
T(s) (62): K = 1.91, a = 24.15 rad/s) and on the 1-link `arm`, and prints per seed the
identified K and a of T(s) ~ K / (s (s + a)), the validation fit, then the worst deviations.

    python bench/identify_spread.py [N] [--set key=value ...]
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np

from rtloop.identify.config import load_identify_config
from rtloop.tools.ident_cli import run_identification


def main(argv: list[str]) -> None:
    seeds = int(argv[0]) if argv and not argv[0].startswith("--") else 8
    extra = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    for plant in ("identified", "arm"):
        rows = []
        started = time.perf_counter()
        for seed in range(1, seeds + 1):
            config, settings = load_identify_config(
                "configs/identify.toml", [f"run.seed={seed}", f"plant.kind={plant}", *extra])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                run, result, why = run_identification(config, settings)
            if result is None:
                print(f"{plant} seed {seed}: no model ({why or run.message})")
                continue
            gain, pole = result.model.gain_and_pole()
            rows.append((seed, gain, pole, result.fit))
            print(f"{plant:10s} seed {seed}: K = {gain:.4f}, a = {pole:.3f} rad/s, "
                  f"fit {result.fit:.1f} %")
        data = np.array(rows)
        wall = time.perf_counter() - started
        print(f"{plant}: K {data[:, 1].min():.3f}..{data[:, 1].max():.3f} "
              f"(worst {100 * np.max(np.abs(data[:, 1] / 1.91 - 1)):.1f} % from 1.91), "
              f"a {data[:, 2].min():.2f}..{data[:, 2].max():.2f} "
              f"(worst {100 * np.max(np.abs(data[:, 2] / 24.15 - 1)):.1f} % from 24.15), "
              f"fit {data[:, 3].min():.1f}..{data[:, 3].max():.1f} %, "
              f"{wall / len(rows):.2f} s wall per identification")


if __name__ == "__main__":
    main(sys.argv[1:])
