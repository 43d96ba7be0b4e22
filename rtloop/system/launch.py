"""Start an emulator as a child process, wait until it is ready, stop it: for any emulator.

The child is ``python -m <module> CONFIG --exit-with-parent [args]`` where CONFIG is the run's
effective config (after ``--set`` overrides) written as TOML into a private temporary directory,
so the child sees exactly what the parent validated (given ``config_name``, the child also gets
``--config-name`` with the original path, for its messages and relative paths). The child says
it is ready by printing one JSON line with ``"ready": true`` (and whatever it wants to tell,
e.g. its ``endpoint``) on stdout, and nothing more there (the pipe is not read after that
line); its stderr goes to a file in the same directory, whose tail is quoted if it dies.
The child ends with its parent (``--exit-with-parent``), so a killed run leaves none behind.
Its ``PYTHONPATH`` is this process's ``sys.path`` (:func:`child_environment`), so it imports
what this one does: a plugin's kind, or a ``package.module:Class`` of a config, resolves in
the child as it did here, wherever this process found it.
``stop()`` waits ``stop_grace`` for the child to end by itself, then sends SIGTERM, then SIGKILL
after ``stop_timeout``, and removes the directory (with ``echo_stderr``, after printing what the
child said there: the CAN drives' counters).

Every emulator is started with it: the DAQ driver's with ``module = "emulator"`` and an
``ipc://`` endpoint in the directory (:meth:`EmulatorProcess.ipc_endpoint`), the CAN driver's
with ``module = "emulator.can_server"`` (``--once``: it ends when its client has gone, after
the client's last frames, hence a grace period). It lives here, not in :mod:`emulator`, so that
a driver starts an emulator without importing it.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rtloop.errors import DriverError
from rtloop.settings.declare import write_toml


def child_environment() -> dict[str, str]:
    """This process's environment for a child of the run (the companion, an emulator), with
    ``PYTHONPATH`` set to this process's ``sys.path`` in its order (the current directory for
    its empty entry): the child finds every module and installed plugin this process finds,
    those of directories added to ``sys.path`` at run time too (the kinds of a config resolve
    the same way in every process of a run)."""
    entries: list[str] = []
    for entry in sys.path:
        entry = entry or os.getcwd()
        if isinstance(entry, str) and entry not in entries:
            entries.append(entry)
    return {**os.environ, "PYTHONPATH": os.pathsep.join(entries)}


class EmulatorProcess:
    """A child emulator: :meth:`start` (returns its ready line), :meth:`stop`, context manager."""

    def __init__(self, config: dict[str, Any], module: str = "emulator",
                 args: Sequence[str] = (), config_name: str | None = None,
                 ready_timeout: float = 30.0, stop_timeout: float = 2.0,
                 stop_grace: float = 0.0, echo_stderr: bool = False) -> None:
        self.config, self.module, self.args = config, module, list(args)
        self.config_name = config_name
        self.ready_timeout, self.stop_timeout = ready_timeout, stop_timeout
        self.stop_grace = stop_grace
        self.echo_stderr = echo_stderr  # at stop, print what the child said on stderr
        self.directory = Path(tempfile.mkdtemp(prefix="rtloop-emulator-"))
        self.process: subprocess.Popen | None = None
        self._spawned = 0.0  # time.monotonic() at spawn()
        self.ready: dict[str, Any] = {}

    def ipc_endpoint(self, name: str = "link") -> str:
        """A private ``ipc://`` path in this process's directory."""
        return f"ipc://{self.directory / (name + '.ipc')}"

    @property
    def log_path(self) -> Path:
        return self.directory / "stderr.log"

    def spawn(self) -> None:
        """Start the child without waiting for it (:meth:`wait_ready` then waits): its start-up
        overlaps whatever this process does meanwhile (the rest of a run's set-up)."""
        config_path = self.directory / "config.toml"
        write_toml(self.config, config_path)
        argv = [sys.executable, "-m", self.module, str(config_path), "--exit-with-parent",
                *self.args]
        if self.config_name:
            argv += ["--config-name", self.config_name]
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(argv, stdin=subprocess.DEVNULL,
                                            stdout=subprocess.PIPE, stderr=log,
                                            env=child_environment(), start_new_session=True)
        self._spawned = time.monotonic()

    def start(self) -> dict[str, Any]:
        """Start the child and wait for its ready line; DriverError if it fails or is late."""
        self.spawn()
        return self.wait_ready()

    def wait_ready(self) -> dict[str, Any]:
        """The ready line of the child :meth:`spawn` started (``ready_timeout`` from its
        start); DriverError if it fails or is late."""
        assert self.process is not None, "spawn() first"
        deadline = self._spawned + self.ready_timeout
        line = b""
        out = self.process.stdout
        assert out is not None  # stdout=PIPE
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0:
                self._fail(f"did not say it was ready within {self.ready_timeout:g} s")
            readable, _, _ = select.select([out], [], [], min(left, 0.1))
            if readable:
                chunk = os.read(out.fileno(), 4096)
                if not chunk:
                    break  # its stdout closed: it ended
                line += chunk
                if len(line) > 65536:
                    break
        try:
            ready = json.loads(line.decode("utf-8", "replace").splitlines()[0])
        except (ValueError, IndexError):
            ready = None
        if not isinstance(ready, dict) or ready.get("ready") is not True:
            try:
                self.process.wait(timeout=self.stop_timeout)
            except subprocess.TimeoutExpired:
                pass
            self._fail("failed to start")
        self.ready = ready
        return ready

    def _fail(self, what: str) -> None:
        message = f"the {self.module} process {what} ({self.describe_exit()}){self._tail()}"
        self.stop()
        raise DriverError(message)

    def _tail(self, limit: int = 800) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace").strip()
        except OSError:
            return ""
        return f": {text[-limit:]}" if text else ""

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def describe_exit(self) -> str:
        """How the child ended (or that it is still running), for messages."""
        if self.process is None:
            return "not started"
        code = self.process.poll()
        if code is None:
            return f"pid {self.process.pid} still running"
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            return f"pid {self.process.pid} killed by {name}"
        return f"pid {self.process.pid} exited with code {code}"

    def stop(self) -> None:
        """Wait ``stop_grace``, then SIGTERM, then SIGKILL after ``stop_timeout``; remove the
        directory. Never raises."""
        process, self.process = self.process, None
        if process is not None:
            if process.poll() is None and self.stop_grace > 0:
                try:
                    process.wait(timeout=self.stop_grace)
                except subprocess.TimeoutExpired:
                    pass
            if process.poll() is None:
                process.terminate()
                try:
                    process.wait(timeout=self.stop_timeout)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
            if process.stdout is not None:
                process.stdout.close()
            self.process = process  # kept for describe_exit()
            if self.echo_stderr:
                said = self._tail(limit=8000).removeprefix(": ")
                if said:
                    print(said, file=sys.stderr)
        shutil.rmtree(self.directory, ignore_errors=True)

    def __enter__(self) -> EmulatorProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
