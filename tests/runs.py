"""Test helper: run a config through the real CLI in lockstep and read back its log.

The shipped configs run the mission by default (the ``realtime`` clock, the emulator process,
telemetry on the default endpoint). Tests name the fast, deterministic shape explicitly
(:data:`OFFLINE`: lockstep, the in-process plant, no telemetry), so that no test waits on the
wall clock or binds a fixed port that other test processes on the machine may hold.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from rtloop.runner.runlog import RunLog, read_log
from rtloop.tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"

# overrides for load_config(...) (a test's own overrides go after: the last one wins)
OFFLINE = ('run.clock="lockstep"', 'driver.kind="inprocess"', "telemetry.enabled=false")
# the same as `rtloop run` options, before the test's own
OFFLINE_ARGS = ["--clock", "lockstep", "--set", 'driver.kind="inprocess"',
                "--set", "telemetry.enabled=false"]


class Run:
    """A finished run: exit code, JSON summary and the run log (None: nothing ran)."""

    def __init__(self, code: int, summary: dict, log: RunLog | None) -> None:
        self.code, self.summary, self.log = code, summary, log

    def joint(self, name: str = "joint1") -> dict:
        return self.summary["joints"][name]


def run_cli(config: str | Path, directory: Path, *overrides: str, name: str = "run") -> Run:
    """``rtloop run CONFIG --clock lockstep --set ...`` with its log and summary in directory
    (in-process, no telemetry, unless ``overrides`` say otherwise)."""
    log, summary = directory / f"{name}.rtlog", directory / f"{name}.json"
    args = ["run", str(CONFIGS / config), *OFFLINE_ARGS, "--log", str(log),
            "--summary", str(summary)]
    for o in overrides:
        args += ["--set", o]
    code = main(args)
    # a run that fails before its first tick leaves no log (nothing ran)
    return Run(code, json.loads(summary.read_text()), read_log(log) if log.exists() else None)


def start_can_drives(*args: str, config: Path = CONFIGS / "can_step.toml",
                     ) -> tuple[subprocess.Popen, str]:
    """The CAN drives' emulator started by hand (``python -m emulator.can_server CONFIG --port 0
    ARGS``), as an operator would: the process and the port its ready line names."""
    server = subprocess.Popen([sys.executable, "-m", "emulator.can_server", str(config),
                               "--port", "0", *args], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    line = server.stdout.readline()
    ready = json.loads(line)
    assert ready["ready"] is True, line
    return server, str(ready["port"])
