"""Shared pieces of the telemetry, watch, plot and export tests (not a conftest, to keep
other branches' test set-ups apart)."""

from __future__ import annotations

import os
import pty
import subprocess
import sys
from pathlib import Path

from runs import OFFLINE, OFFLINE_ARGS

from drivers import make_driver
from rtloop.config.schema import load_config
from rtloop.core.clock import make_clock
from rtloop.core.loop import Loop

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
    from rtloop.tools.cli import main

    argv = [str(a) for a in args]
    if argv[:1] == ["run"]:
        argv[2:2] = OFFLINE_ARGS
    return main(argv)


def read_terminal(master: int) -> str:
    """Everything written to a pseudo-terminal until its last writer closes it (then EIO),
    decoded; closes ``master``."""
    out = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:
            break
        if not chunk:
            break
        out += chunk
    os.close(master)
    return out.decode()


def start_on_a_terminal(argv: list[str], cwd: Path = ROOT) -> tuple[subprocess.Popen, int]:
    """``argv`` started with its stdout on a pseudo-terminal (stderr dropped): the process and
    the terminal's master side, for :func:`read_terminal`."""
    master, slave = pty.openpty()
    proc = subprocess.Popen(argv, cwd=cwd, stdout=slave, stderr=subprocess.DEVNULL)
    os.close(slave)
    return proc, master


def on_a_terminal(argv: list[str], cwd: Path = ROOT, timeout: float = 120) -> tuple[int, str]:
    """Run ``argv`` with its stdout on a pseudo-terminal: its exit code and what it showed."""
    proc, master = start_on_a_terminal(argv, cwd)
    text = read_terminal(master)
    return proc.wait(timeout=timeout), text
