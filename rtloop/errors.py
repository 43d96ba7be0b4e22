"""Errors that end a run, and the exit code each reason maps to.

One table, so that the CLI, the loop and the docs agree. A run that ends for any reason other
than `OK` has written zero volts through the driver's `safe_stop()` first.
"""

from __future__ import annotations

import enum


class ExitCode(enum.IntEnum):
    """The process exit code of `rtloop run`, one per reason a run ends."""

    OK = 0  # the trajectory ran to its end
    INTERNAL = 1  # a bug: an exception nobody expected (reported, still safe-stopped)
    CONFIG = 2  # a bad config file, key, type or value; nothing was started
    DRIVER = 3  # the driver failed: link lost, emulator or drive dead or silent, or it raised;
    # or shared memory (a shm:// link, a ring) that is not private to the run's user
    SENSOR = 4  # a sensor value was not finite or out of its range
    LIMIT = 5  # a joint position or speed limit was exceeded
    CONTROLLER = 6  # a controller or signal failed: a non-finite output, or its code raised
    OVERRUN = 7  # the overrun policy tripped
    LOG = 8  # the run log could not be written
    ENDPOINT = 9  # a telemetry or control endpoint is in use (or cannot be bound); not started
    INTERRUPTED = 130  # SIGINT / SIGTERM / SIGHUP asked the run to stop


class RtloopError(Exception):
    """Base of the errors that end a run with a clear message and a distinct exit code."""

    exit_code: ExitCode = ExitCode.INTERNAL


class ConfigError(RtloopError):
    """A config value is missing, of the wrong type or out of range.

    The message names the file and the dotted key, e.g. ``configs/step.toml: run.period: must
    be > 0 (got -0.005)``.
    """

    exit_code = ExitCode.CONFIG

    def __init__(self, file: str, key: str, problem: str) -> None:
        self.file, self.key, self.problem = file, key, problem
        if not key.isprintable():  # a key from a fuzzed or hostile file: keep it one line
            key = key.encode("unicode_escape").decode("ascii")
        where = f"{file}: {key}" if key else file
        super().__init__(f"{where}: {problem}")


class DriverError(RtloopError):
    """The driver cannot read or write the hardware (or its emulator) any more."""

    exit_code = ExitCode.DRIVER


class FaultError(RtloopError):
    """A safety check tripped inside the loop; `exit_code` says which."""

    def __init__(self, message: str, exit_code: ExitCode) -> None:
        super().__init__(message)
        self.exit_code = exit_code
