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

from rtloop.runner.runlog import LogError, RunLog, read_log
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


def run_logged(config: Path, directory: Path, *args: str,
               name: str = "run") -> tuple[int, dict, list[dict], int]:
    """``rtloop run CONFIG ARGS`` in process with its log and summary in ``directory``: exit
    code, summary, the log's events and its row count (the log read whole: a damaged or cut
    one fails the test)."""
    log, summary = directory / f"{name}.rtlog", directory / f"{name}.json"
    code = main(["run", str(config), "--log", str(log), "--summary", str(summary), *args])
    data = json.loads(summary.read_text())
    if not log.exists():
        return code, data, [], 0
    runlog = read_log(log)
    assert not runlog.damage and not runlog.truncated
    return code, data, runlog.events, len(runlog.data)


def logged_ticks(path: Path) -> int:
    """The rows of a run log being written (0 while it has none readable yet)."""
    try:
        return len(read_log(path).data)
    except LogError:
        return 0


def stop_line(events: list[dict]) -> str:
    """The message of a run log's one ``safe_stop`` event."""
    (stop,) = [e for e in events if e["event"] == "safe_stop"]
    return stop["message"]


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
