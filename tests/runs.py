"""Test helper: run a config through the real CLI in lockstep and read back its log."""

from __future__ import annotations

import json
from pathlib import Path

from rtloop.cli import main
from rtloop.runlog import RunLog, read_log

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


class Run:
    """A finished run: exit code, JSON summary and the run log."""

    def __init__(self, code: int, summary: dict, log: RunLog) -> None:
        self.code, self.summary, self.log = code, summary, log

    def joint(self, name: str = "joint1") -> dict:
        return self.summary["joints"][name]


def run_cli(config: str | Path, directory: Path, *overrides: str, name: str = "run") -> Run:
    """``rtloop run CONFIG --clock lockstep --set ...`` with its log and summary in directory."""
    log, summary = directory / f"{name}.rtlog", directory / f"{name}.json"
    args = ["run", str(CONFIGS / config), "--clock", "lockstep", "--log", str(log),
            "--summary", str(summary)]
    for o in overrides:
        args += ["--set", o]
    code = main(args)
    return Run(code, json.loads(summary.read_text()), read_log(log))
