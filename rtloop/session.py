"""One run of ``rtloop run``: a session object that owns everything the run starts.

:class:`RunSession` composes the driver, the clock, the loop, the two rings and the companion
process (and, through the driver, the emulator child it spawns) on one
:class:`contextlib.ExitStack`, so that whatever fails at whatever step, everything started is
stopped in reverse order and ``cli.py`` is only argparse and printing.

The process split (issue 12): this process, after set-up, runs only the tick and the driver.
Everything else a run does (packing and writing the run log, telemetry, the progress line, the
control channel and its CURVE/ZAP authentication) lives in the companion
(:mod:`rtloop.companion`), a child process started and stopped with the run. Between them:

- the out-ring (:mod:`rtloop.ring`): each tick's row, with the tick's timing, as one fixed-size
  record; events (a change applied, the fault, the end summary) as records of the same ring;
- the in-ring, companion -> loop: stop requests, run-time changes (fixed-length float64
  records, ``rtloop.changes``), and the run log's failure; the loop looks at it at each tick
  boundary without waiting.

:class:`RingRecorder` is the loop's recorder on this transport. A full out-ring is a defined
outcome: in real time the run faults at once with exit 8 ("the run log's ring is full: the
recorder fell behind"), never a blocked tick or a lost row; in lockstep (virtual time, where
waiting costs nothing real) the tick waits for room, at most :data:`LOCKSTEP_FULL_WAIT` s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgpack

from rtloop import ring
from rtloop.changes import CHANGE_FLOATS
from rtloop.errors import ExitCode
from rtloop.process import on_stop_signals
from rtloop.runlog import plain, run_header

RING_FULL = "the run log's ring is full: the recorder fell behind"
LOCKSTEP_FULL_WAIT = 30.0  # s a lockstep tick waits for the companion before it is a fault
CLOSE_WAIT = 10.0  # s, after the safe stop, for room for the end record and the companion
READY_TIMEOUT = 60.0  # s for the companion's ready line
RING_SECONDS = 10.0  # default ring length: this many seconds of ticks
MIN_RECORDS = 16
# Before a row in its record: lateness, read, control, write, record (ns), overruns, missed.
TIMING_FIELDS = 7
LOG_FAILED = 7  # in-ring kind: the run log cannot be written (utf-8 message)


def shm_directory() -> Path:
    """A private directory (mode 700) for the rings: on /dev/shm when there is one."""
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    return Path(tempfile.mkdtemp(prefix="rtloop-run-", dir=base))


class RingRecorder:
    """The loop's recorder when the companion writes the log: rows and events into the
    out-ring, the companion's messages (stop, changes, the log's failure) from the in-ring.

    ``record(row)`` packs the row and the tick's timing into the next slot: memory stores
    only. ``error`` is set when the ring is full or the companion says the log failed; the
    loop checks it after every tick and faults with exit 8.
    """

    def __init__(self, out_path: Path, in_path: Path, columns: Sequence[str], timing: Any,
                 lockstep: bool, companion: Companion | None = None) -> None:
        self.out = ring.RingWriter(out_path)
        self.inbox = ring.RingReader(in_path)
        self.row = struct.Struct(f"<{TIMING_FIELDS + len(columns)}d")
        self.timing = timing
        self.lockstep = lockstep
        self.companion = companion
        self.error: str | None = None
        self.loop: Any = None  # for stop requests and changes
        self._packer = msgpack.Packer(use_bin_type=True)

    # -------------------------------------------------------------- out: rows and events

    def record(self, row: Sequence[float]) -> None:
        """Commit one tick's row; never blocks in real time (a full ring sets ``error``)."""
        if self._put_row(row):
            return
        if not (self.lockstep and self._wait_for_room(LOCKSTEP_FULL_WAIT) and self._put_row(row)):
            self._full()

    def _full(self) -> None:
        """The ring is full: the recorder fell behind, or its process is gone (one waitpid,
        on this failure path only)."""
        if self.error:
            return
        companion = self.companion
        if companion is not None and not companion.alive():
            self.error = companion.failure() or "the companion process ended"
        else:
            self.error = RING_FULL

    def _put_row(self, row: Sequence[float]) -> bool:
        timing = self.timing
        return self.out.try_put(ring.ROW, self.row, timing.last_lateness, timing.last_read,
                                timing.last_control, timing.last_write, timing.last_publish,
                                timing.overruns, timing.missed, *row)

    def event(self, kind: str, **fields: Any) -> None:
        """Commit an event (a change applied, the reason a run ended): rare, not per tick."""
        self._message(ring.EVENT, {"event": kind, **fields})

    def close(self, summary: dict[str, Any] | None) -> None:
        """Commit the end record (the run's summary), then wait for the companion to write
        it and exit; a failure it reports becomes ``error``."""
        self._message(ring.END, summary if summary is not None else {})
        if self.companion is not None:
            self._wait_for_companion()
            self.take_messages()
            failure = self.companion.failure()
            if failure and not self.error:
                self.error = failure

    def _wait_for_companion(self) -> None:
        """Until the companion has written everything and exited: as long as it makes
        progress through the ring (a lockstep run may leave it far behind), else at most
        CLOSE_WAIT s (1 s if it is already known to be stuck)."""
        patience = 1.0 if self.error == RING_FULL else CLOSE_WAIT
        consumed, since = self.out.consumed(), time.monotonic()
        while self.companion is not None and self.companion.alive():
            self.companion.wait(0.1)
            now, position = time.monotonic(), self.out.consumed()
            if position != consumed:
                consumed, since = position, now
            elif now - since > patience:
                return

    def _message(self, kind: int, value: dict[str, Any]) -> None:
        try:
            data = self._packer.pack(value)
        except (TypeError, ValueError, OverflowError):
            data = self._packer.pack(plain(value))
        if self.out.put_message(kind, data):
            return
        running = self.loop is not None and self.loop.state.value == "running"
        wait = (1.0 if self.error == RING_FULL else CLOSE_WAIT) if not running \
            else LOCKSTEP_FULL_WAIT if self.lockstep else 0.0
        if not (wait and self._wait_for_room(wait, len(data) // self.out.payload_bytes + 1)
                and self.out.put_message(kind, data)):
            self._full()

    def _wait_for_room(self, seconds: float, records: int = 1) -> bool:
        deadline = time.monotonic() + seconds
        while True:
            self.out._free_until = 0  # read the reader's index afresh
            if self.out.has_room() and self.out._free_until - self.out.position >= records:
                return True
            if time.monotonic() > deadline or (self.companion is not None
                                                and not self.companion.alive()):
                return False
            time.sleep(0.0005)

    # -------------------------------------------------------------- in: the companion's

    def pending(self) -> bool:
        """Whether the companion has sent something (one slot header read, no syscall)."""
        return self.inbox.pending()

    def take_messages(self, k: int = -1) -> None:
        """At a tick boundary: act on what the companion sent (stop, a change, a failure)."""
        while (record := self.inbox.get()) is not None:
            kind, payload = record
            if kind == ring.STOP and self.loop is not None:
                self.loop.request_stop(payload.decode("utf-8", "replace") or "the companion")
            elif kind == LOG_FAILED:
                self.error = self.error or payload.decode("utf-8", "replace")
            elif kind == ring.CHANGE and self.loop is not None:
                self._apply_change(payload, k)

    def _apply_change(self, payload: bytes, k: int) -> None:
        import numpy as np

        from rtloop.changes import apply

        apply(self.loop, np.frombuffer(payload, dtype="<f8"), k)  # plain numbers only

    def release(self) -> None:
        self.out.close()
        self.inbox.close()


class Companion:
    """The companion process of a run: ``python -m rtloop.companion``, a JSON ready line on
    stdout, stderr kept in a file for the error message (the pattern of emulator/launch.py)."""

    def __init__(self, argv: list[str], directory: Path, progress_fd: int | None) -> None:
        self.argv, self.directory, self.progress_fd = argv, directory, progress_fd
        self.process: subprocess.Popen | None = None
        self.ready: dict[str, Any] = {}
        self.stderr_path = directory / "companion.err"

    def start(self) -> None:
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"]
                                    if env.get("PYTHONPATH") else "")
        with open(self.stderr_path, "wb") as err:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "rtloop.companion", *self.argv], stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE, stderr=err, env=env,
                pass_fds=(self.progress_fd,) if self.progress_fd is not None else (),
                start_new_session=True)

    def wait_ready(self, timeout: float = READY_TIMEOUT) -> dict[str, Any]:
        """The ready line as a map; ``{"ready": False, "error": ...}`` if it failed."""
        import select

        assert self.process is not None and self.process.stdout is not None
        out, line = self.process.stdout, b""
        deadline = time.monotonic() + timeout
        while not line.endswith(b"\n") and len(line) < 65536:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            readable, _, _ = select.select([out], [], [], min(left, 0.1))
            if readable:
                chunk = os.read(out.fileno(), 4096)
                if not chunk:
                    break
                line += chunk
        try:
            ready = json.loads(line.decode("utf-8", "replace").splitlines()[0])
        except (ValueError, IndexError):
            ready = None
        if not isinstance(ready, dict):
            self.wait(2.0)
            ready = {"ready": False, "exit": int(ExitCode.INTERNAL),
                     "error": f"the companion process failed to start ({self.describe()})"
                              f"{self.tail()}"}
        self.ready = ready
        return ready

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def wait(self, timeout: float) -> None:
        if self.process is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=timeout)

    def failure(self) -> str | None:
        """What went wrong in the companion, once it ended (its last stderr line), or None."""
        if self.process is None or self.process.poll() in (None, 0):
            return None
        return f"the companion process ended ({self.describe()}){self.tail()}"

    def describe(self) -> str:
        code = None if self.process is None else self.process.poll()
        if code is None:
            return "still running"
        return f"killed by signal {-code}" if code < 0 else f"exit {code}"

    def notes(self) -> list[str]:
        """What the companion told its stderr for the operator (``rtloop: ...`` lines, e.g.
        telemetry messages that could not be sent), once it ended; not the log's failure,
        which the run reports itself."""
        try:
            text = self.stderr_path.read_text("utf-8", "replace")
        except OSError:
            return []
        return [line for line in text.splitlines() if line.startswith("rtloop: ")
                and "the run log" not in line and not line.startswith("rtloop: warning:")][:20]

    def tail(self, limit: int = 600) -> str:
        try:
            text = self.stderr_path.read_text("utf-8", "replace").strip()
        except OSError:
            return ""
        return f": {text.splitlines()[-1][-limit:]}" if text else ""

    def stop(self) -> None:
        """Wait a little for it to end by itself, then SIGTERM, then SIGKILL."""
        process = self.process
        if process is None:
            return
        if process.poll() is None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=2.0)
        if process.poll() is None:
            process.terminate()
            with contextlib.suppress(ProcessLookupError):
                os.kill(process.pid, signal.SIGCONT)  # a stopped companion handles SIGTERM
            try:
                process.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if process.stdout is not None:
            process.stdout.close()


@dataclasses.dataclass
class SessionOptions:
    """What ``rtloop run`` asks of a session beyond the config (its command-line flags)."""

    log_path: Path | None = None
    telemetry: str | None = None  # --telemetry ENDPOINT
    control: str | bool | None = None  # --control [ENDPOINT]
    progress: bool = False  # stdout is a terminal
    ring_seconds: float = RING_SECONDS
    # An `rtloop identify` config ([identify] sets the reference and duration): the companion
    # loads it as the command did; ``header`` goes into the run log's header as it is.
    identify: bool = False
    header: dict[str, Any] = dataclasses.field(default_factory=dict)


class StartError(Exception):
    """The run cannot start (the companion could not open the log, bind a socket, ...)."""

    def __init__(self, message: str, exit_code: ExitCode) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class RunSession:
    """Driver, clock, loop, rings and companion of one run, on one ExitStack.

    ``with RunSession(config, options) as session: result = session.run()``; ``notes`` are
    the lines to print before the run (endpoints), ``warnings`` those for stderr.
    """

    def __init__(self, config: Any, options: SessionOptions, config_file: str = "",
                 overrides: Sequence[str] = ()) -> None:
        self.config, self.options = config, options
        self.config_file, self.overrides = config_file or config.file, list(overrides)
        self.stack = contextlib.ExitStack()
        self.loop: Any = None
        self.recorder: RingRecorder | None = None
        self.companion: Companion | None = None
        self._state = "starting"  # then "started", or "cleaning up" after a failed start
        self.notes: list[str] = []
        self.warnings: list[str] = []

    def telemetry_settings(self) -> Any:
        settings = self.config.telemetry
        if self.options.telemetry:
            settings = dataclasses.replace(settings, enabled=True,
                                           endpoint=self.options.telemetry)
        return settings

    def control_endpoint(self) -> str | None:
        control = self.options.control
        if not (control or self.config.control.enabled):
            return None
        return control if isinstance(control, str) else self.config.control.endpoint

    def __enter__(self) -> RunSession:
        try:
            # From the start: a stop signal unwinds what was started (companion, rings), and
            # once started asks the loop to stop, instead of killing this process with its
            # companion left orphaned and its rings in /dev/shm.
            self.stack.enter_context(on_stop_signals(self._stop_signal))
            self._start()
        except BaseException:
            self._state = "cleaning up"  # a second signal does not cut the clean-up short
            self.stack.close()
            raise
        self._state = "started"
        return self

    def _stop_signal(self, name: str) -> None:
        if self._state == "started":
            self.loop.request_stop(name)  # the run stops at its next tick
        elif self._state == "starting":
            self._state = "cleaning up"
            raise StartError(f"stopped by {name} before the run started",
                             ExitCode.INTERRUPTED)

    def __exit__(self, *exc: object) -> None:
        self.stack.close()

    def _start(self) -> None:
        from drivers import make_driver
        from rtloop.clock import make_clock
        from rtloop.loop import Loop

        config, options = self.config, self.options
        telemetry, control = self.telemetry_settings(), self.control_endpoint()
        if telemetry.enabled:
            from rtloop.telemetry import loopback_warning

            warning = loopback_warning(telemetry.endpoint, telemetry.curve is not None)
            if warning:
                self.warnings.append(f"warning: {warning}")
        if control:
            from rtloop.security import is_loopback

            if not is_loopback(control) and config.control.curve is None:
                self.warnings.append(f"warning: the control channel listens on {control}, "
                                     "beyond this machine, without CURVE; anyone who reaches "
                                     "it can change the controller")
        driver = make_driver(config)
        clock = make_clock(config.run.clock, config.run.period, config.run.realtime,
                           config.run.overrun)
        self.loop = loop = Loop(config, driver, clock)
        if not (options.log_path or telemetry.enabled or control or options.progress):
            return  # nothing to do beside the tick: no companion, no ring
        records = max(MIN_RECORDS, math.ceil(options.ring_seconds / config.run.period))
        try:
            directory = shm_directory()
            self.stack.callback(shutil.rmtree, directory, True)
            out_path, in_path = directory / "out.ring", directory / "in.ring"
            ring.create(out_path, records, 8 * (TIMING_FIELDS + len(loop.columns)))
            ring.create(in_path, 64, 8 * CHANGE_FLOATS)
            header = {**run_header(config, loop.columns), **options.header}
            (directory / "header.msgpack").write_bytes(msgpack.packb(plain(header),
                                                                     use_bin_type=True))
        except (OSError, ValueError) as exc:
            raise StartError(f"cannot make the run's rings: {exc}", ExitCode.LOG) from None
        argv = ["--dir", str(directory), "--loop-pid", str(os.getpid()),
                "--duration", repr(config.run.duration), "--config", self.config_file]
        for o in self.overrides:
            argv += ["--set", o]
        if options.identify:
            argv.append("--identify")
        if options.log_path:
            argv += ["--log", str(options.log_path)]
        if telemetry.enabled:
            argv += ["--telemetry", telemetry.endpoint]
        if control:
            argv += ["--control", control]
        progress_fd = None
        if options.progress:
            progress_fd = os.dup(sys.stdout.fileno())
            self.stack.callback(os.close, progress_fd)
            argv += ["--progress-fd", str(progress_fd)]
        self.companion = companion = Companion(argv, directory, progress_fd)
        companion.start()
        self.stack.callback(companion.stop)
        self._keep_off_the_loops_cpu(companion)
        ready = companion.wait_ready()
        if not ready.get("ready"):
            raise StartError(str(ready.get("error", "the companion did not start")),
                             ExitCode(int(ready.get("exit", ExitCode.INTERNAL))))
        self.notes += [str(n) for n in ready.get("notes", [])]
        self.warnings += [str(w) for w in ready.get("warnings", [])]
        try:
            self.recorder = RingRecorder(out_path, in_path, loop.columns, loop.timing,
                                         config.run.clock == "lockstep", companion)
        except ring.RingError as exc:  # not private any more: someone else's
            raise StartError(str(exc), ExitCode.DRIVER) from None
        self.recorder.loop = loop
        self.stack.callback(self.recorder.release)
        loop.recorder = loop.inbox = self.recorder

    def _keep_off_the_loops_cpu(self, companion: Companion) -> None:
        """With ``[run.realtime] cpu`` set, the companion runs on the other CPUs (if any)."""
        cpu = self.config.run.realtime.cpu
        if self.config.run.clock != "realtime" or cpu < 0 or companion.process is None:
            return
        others = os.sched_getaffinity(0) - {cpu}
        if others:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(companion.process.pid, others)

    def run_and_tell(self, before: Callable[[RunSession], None] | None = None) -> Any:
        """Start, say the notes (stdout) and warnings (stderr), call ``before`` (e.g. to add a
        sink to the loop), run, say the companion's last words, stop: the RunResult. A start
        that fails raises :class:`StartError` after the warnings were said."""
        try:
            with self:
                for line in self.warnings:
                    print(f"rtloop: {line}", file=sys.stderr)
                for line in self.notes:
                    print(line, flush=True)
                told = len(self.warnings)
                if before is not None:
                    before(self)
                result = self.run()
                for line in self.warnings[told:]:  # the companion's, at its end
                    print(line, file=sys.stderr)
        except StartError:
            for line in self.warnings:
                print(f"rtloop: {line}", file=sys.stderr)
            raise
        return result

    def run(self) -> Any:
        """The run itself (signals ask for a safe stop); its :class:`RunResult`. After it,
        ``warnings`` holds what the companion said at its end."""
        from rtloop.loop import stop_on_signals

        with stop_on_signals(self.loop):
            result = self.loop.run()
        if self.companion is not None:
            self.warnings += self.companion.notes()
        return result
