"""Shared fixtures, the suite's hold on the default ports, and the realtime tests' group."""

from __future__ import annotations

import contextlib
import itertools
import selectors
import socket
import threading
import time
import uuid

import pytest
from runs import run_cli

from rtloop.system import endpoints
from rtloop.wire import shm

# The ports rtloop's services bind by default (rtloop/system/endpoints.py). A user's `rtloop run` or
# `rtloop emulator` on this machine holds them, so no test may bind or reach them: every
# endpoint a test opens is an ipc path under its tmp dir or an ephemeral port.
DEFAULT_PORTS = sorted({int(e.rsplit(":", 1)[1]) for e in (
    endpoints.TELEMETRY, endpoints.CONTROL, endpoints.DAQ_EMULATOR, endpoints.CAN_EMULATOR)})


class PortGuard:
    """Holds the default ports for the whole session, listening on loopback, so that a test
    (or a process it starts) that binds one fails with "Address already in use", and one that
    connects to one is noticed: the session then fails, naming the port. A port another process
    holds already (a user's run) stays unavailable to the tests all the same; its
    connections are that process's to see."""

    def __init__(self, ports: list[int]) -> None:
        self.held: dict[int, socket.socket] = {}
        self.taken: list[int] = []  # held by another process when the session started
        self.connections: list[tuple[int, str]] = []  # (port, when)
        for port in ports:
            s = socket.socket()
            try:
                s.bind(("127.0.0.1", port))
                s.listen(16)
            except OSError:
                s.close()
                self.taken.append(port)
                continue
            self.held[port] = s
        self._selector = selectors.DefaultSelector()
        for port, s in self.held.items():
            self._selector.register(s, selectors.EVENT_READ, port)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="port-guard", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._done.is_set():
            for key, _ in self._selector.select(timeout=0.2):
                with contextlib.suppress(OSError):
                    connection, _ = key.fileobj.accept()  # type: ignore[union-attr]
                    connection.close()
                    self.connections.append((key.data, time.strftime("%H:%M:%S")))

    def close(self) -> None:
        self._done.set()
        self._thread.join(5)
        self._selector.close()
        for s in self.held.values():
            s.close()


_guard = pytest.StashKey[PortGuard]()


def pytest_configure(config: pytest.Config) -> None:
    # One process holds the ports: the only one, or xdist's controller (its workers, and what
    # they start, find them taken).
    if not hasattr(config, "workerinput"):
        config.stash[_guard] = PortGuard(DEFAULT_PORTS)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # The realtime tests (SCHED_FIFO, a pinned CPU, a real deadline) run one after the other on
    # one xdist worker (`--dist loadgroup`), never two at once.
    for item in items:
        if item.get_closest_marker("realtime"):
            item.add_marker(pytest.mark.xdist_group("realtime"))


def pytest_sessionfinish(session: pytest.Session) -> None:
    guard = session.config.stash.get(_guard, None)
    if guard is None:
        return
    guard.close()
    if guard.connections:
        ports = sorted({port for port, _ in guard.connections})
        first = guard.connections[0][1]
        session.config.stash[_reached] = (f"a test reached the default port(s) {ports} "
                                          f"({len(guard.connections)} connections, the first at "
                                          f"{first}): tests must use their own endpoints")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


_reached = pytest.StashKey[str]()


def pytest_terminal_summary(terminalreporter, config: pytest.Config) -> None:
    guard = config.stash.get(_guard, None)
    if guard is not None and guard.taken:
        terminalreporter.write_line(f"default port(s) {guard.taken} were held by another "
                                    "process: the suite ran beside it")
    message = config.stash.get(_reached, None)
    if message:
        terminalreporter.write_line(f"FAILED: {message}", red=True, bold=True)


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
