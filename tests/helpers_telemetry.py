"""Shared pieces of the telemetry, watch, plot and export tests (not a conftest, to keep
other branches' test set-ups apart)."""

from __future__ import annotations

import sys
from pathlib import Path

from drivers import make_driver
from rtloop.clock import make_clock
from rtloop.config import load_config
from rtloop.loop import Loop

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
PYTHON = sys.executable


def make_loop(config: str = "step.toml", duration: float = 1.0, *overrides: str) -> Loop:
    """A lockstep loop of a shipped config, ``duration`` seconds long."""
    cfg = load_config(CONFIGS / config, [f"run.duration={duration!r}", *overrides])
    return Loop(cfg, make_driver(cfg), make_clock("lockstep", cfg.run.period))


def run_cli(*args: str) -> int:
    """``rtloop ARGS`` in this process; returns the exit code."""
    from rtloop.cli import main

    return main([str(a) for a in args])
