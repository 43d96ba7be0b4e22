"""Shared pieces of the telemetry, watch, plot and export tests (not a conftest, to keep
other branches' test set-ups apart)."""

from __future__ import annotations

import sys
from pathlib import Path

from runs import OFFLINE, OFFLINE_ARGS

from drivers import make_driver
from rtloop.clock import make_clock
from rtloop.config import load_config
from rtloop.loop import Loop

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
PYTHON = sys.executable


def make_loop(config: str = "step.toml", duration: float = 1.0, *overrides: str) -> Loop:
    """A lockstep loop of a shipped config, ``duration`` seconds long."""
    cfg = load_config(CONFIGS / config, [*OFFLINE, f"run.duration={duration!r}", *overrides])
    return Loop(cfg, make_driver(cfg), make_clock("lockstep", cfg.run.period))


def run_cli(*args: str) -> int:
    """``rtloop ARGS`` in this process; returns the exit code. ``rtloop run CONFIG ...`` runs
    in lockstep, in-process, without telemetry (:data:`runs.OFFLINE_ARGS`) unless the
    test's own options say otherwise (they come after)."""
    from rtloop.cli import main

    argv = [str(a) for a in args]
    if argv[:1] == ["run"]:
        argv[2:2] = OFFLINE_ARGS
    return main(argv)
