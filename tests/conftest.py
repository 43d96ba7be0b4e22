"""Shared fixtures, the check that no test takes a default port, the realtime tests' group."""

from __future__ import annotations

import contextlib
import importlib.util
import itertools
import os
import shutil
import tempfile
import uuid
from pathlib import Path

import pytest
from hypothesis import settings

from rtloop.system import endpoints
from rtloop.wire import shm
from runs import run_cli

# The ports rtloop's services bind by default (rtloop/system/endpoints.py). A user's `rtloop run` or
# `rtloop emulator` on this machine holds them, so no test may bind or reach them: every
# endpoint a test opens is an ipc path under its tmp dir or an ephemeral port. The check
# (tests/guard/sitecustomize.py) runs in the test processes and in every Python process they
# start; what it refused fails the session.
DEFAULT_PORTS = sorted({int(e.rsplit(":", 1)[1]) for e in (
    endpoints.TELEMETRY, endpoints.CONTROL, endpoints.DAQ_EMULATOR, endpoints.CAN_EMULATOR)})
GUARD = Path(__file__).resolve().parent / "guard"

# No wall-clock assertions: an example is never failed for its duration on a loaded machine or
# beside xdist's other worker. The mutation runs (.ci/mutation.sh) take fewer, fixed examples.
# derandomize: the examples are the same on every run (a deterministic suite; a failure repeats)
settings.register_profile("rtloop", deadline=None, derandomize=True)
settings.register_profile("mutation", deadline=None, max_examples=20, derandomize=True)
settings.load_profile("rtloop")
_spec = importlib.util.spec_from_file_location("port_guard", GUARD / "sitecustomize.py")
port_guard = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(port_guard)


def pytest_configure(config: pytest.Config) -> None:
    # The only process, or xdist's controller, sets the check up for the session; its workers
    # (and what they start) inherit it through the environment.
    if not hasattr(config, "workerinput"):
        log = Path(tempfile.mkdtemp(prefix="rtloop-ports-")) / "refused.log"
        log.touch()
        os.environ[port_guard.LOG_VARIABLE] = str(log)
        os.environ[port_guard.PORTS_VARIABLE] = ",".join(map(str, DEFAULT_PORTS))
        os.environ["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(GUARD), os.environ.get("PYTHONPATH")) if p)
    port_guard.install()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # The realtime tests (SCHED_FIFO, a pinned CPU, a real deadline) run one after the other on
    # one xdist worker (`--dist loadgroup`), never two at once.
    for item in items:
        if item.get_closest_marker("realtime"):
            item.add_marker(pytest.mark.xdist_group("realtime"))


def pytest_sessionfinish(session: pytest.Session) -> None:
    log = os.environ.get(port_guard.LOG_VARIABLE)
    if hasattr(session.config, "workerinput") or not log or not os.path.exists(log):
        return
    refused = Path(log).read_text(encoding="utf-8").splitlines()
    shutil.rmtree(Path(log).parent, ignore_errors=True)
    if refused:
        session.config.stash[_refused] = refused
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


_refused = pytest.StashKey[list]()


def pytest_terminal_summary(terminalreporter, config: pytest.Config) -> None:
    refused = config.stash.get(_refused, [])
    if refused:
        terminalreporter.write_line(f"FAILED: {len(refused)} bind(s) or connect(s) to the "
                                    f"default ports {DEFAULT_PORTS}:", red=True, bold=True)
        for line in sorted(set(refused)):
            terminalreporter.write_line(f"  {line}")


@pytest.fixture
def run_config(tmp_path):
    """``run_config("step.toml", 'plant.kind="arm"', ...)`` -> runs.Run, in lockstep."""
    counter = itertools.count()

    def _run(config: str, *overrides: str):
        return run_cli(config, tmp_path, *overrides, name=f"run{next(counter)}")

    return _run


@pytest.fixture
def shm_name():
    """A fresh ``shm://`` link name; its file is removed after the test."""
    name = f"test-{uuid.uuid4().hex[:12]}"
    yield name
    with contextlib.suppress(OSError):
        shm.path_of(name).unlink()
