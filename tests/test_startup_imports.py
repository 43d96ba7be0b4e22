"""A command imports only what it uses: ``rtloop --help`` and the small commands of the control
channel start in a fraction of a second because they never import scipy or matplotlib (1-2 s
of imports on a loaded machine). Checked on the import list of ``python -X importtime``, not
on times: deterministic."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rtloop.errors import ExitCode

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy", "matplotlib")


def imported(argv: list[str], expect: int) -> set[str]:
    """The modules ``python -X importtime ARGV`` imports (its exit code checked)."""
    done = subprocess.run([sys.executable, "-X", "importtime", *argv], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == expect, done.stderr[-2000:]
    modules = {line.split("|")[2].strip() for line in done.stderr.splitlines()
               if line.startswith("import time:") and line.count("|") == 2}
    modules.discard("imported package")  # the table's header
    assert "rtloop.tools" in modules  # the list is the command's own (cli.py runs as __main__)
    return modules


def heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in HEAVY)


def test_rtloop_help_imports_neither_scipy_nor_matplotlib():
    modules = imported(["-m", "rtloop.tools.cli", "--help"], 0)
    assert heavy(modules) == []
    assert "numpy" not in modules  # not even numpy: --help only lists the commands


@pytest.mark.parametrize("command", [["status"], ["get", "joints.joint1.controller.K"],
                                     ["set", "joints.joint1.controller.K", "[64, 16]"],
                                     ["stop"]])
def test_the_control_commands_against_no_run_import_neither(command, tmp_path):
    endpoint = f"ipc://{tmp_path}/nobody.ipc"  # no run there: the command's own imports only
    modules = imported(["-m", "rtloop.tools.cli", *command, "--endpoint", endpoint,
                        "--timeout", "50"], ExitCode.DRIVER)
    assert heavy(modules) == []
    assert "zmq" in modules  # it did try the channel


@pytest.mark.parametrize("command", ["run", "bringup", "dbc", "emulator", "watch"])
def test_a_commands_help_imports_neither(command):
    assert heavy(imported(["-m", "rtloop.tools.cli", command, "--help"], 0)) == []


def test_a_taken_port_is_refused_without_designing_the_controllers():
    """The refusal of a taken telemetry port (exit 9) checks the config but designs nothing:
    no scipy (the RAC's ZOH), so it is said at once."""
    import socket

    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        taken = f"tcp://127.0.0.1:{listener.getsockname()[1]}"
        modules = imported(["-m", "rtloop.tools.cli", "run", "configs/step.toml", "--no-log",
                            "--telemetry", taken], ExitCode.ENDPOINT)
    assert heavy(modules) == []
    assert "rtloop.config.schema" in modules  # the config was checked all the same
