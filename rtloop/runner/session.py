"""One run of ``rtloop run``: a session object that owns everything the run starts.

:class:`RunSession` composes the driver, the clock, the loop, the two rings and the companion
process (and, through the driver, the emulator child it spawns) on one
:class:`contextlib.ExitStack`, so that whatever fails at whatever step, everything started is
stopped in reverse order and ``cli.py`` is only argparse and printing.

The process split: this process, after set-up, runs only the tick and the driver.
Everything else a run does (packing and writing the run log, telemetry, the progress line, the
control channel and its CURVE/ZAP authentication) lives in the companion
(:mod:`rtloop.runner.companion`), a child process started and stopped with the run. Between them:

- the out-ring (:mod:`rtloop.core.ring`): each tick's row, with the tick's timing, as one fixed-size
  record; events (a change applied, the fault, the end summary) as records of the same ring;
- the in-ring, companion -> loop: stop requests, run-time changes (fixed-length float64
  records, ``rtloop.core.changes``), and the run log's failure; the loop looks at it at each tick
  boundary without waiting.

:class:`RingRecorder` is the loop's recorder on this transport. A full out-ring is a defined
outcome: in real time the run faults at once with exit 8 ("the run log's ring is full: the
recorder fell behind"), never a blocked tick or a lost row; in lockstep (virtual time, where
waiting costs nothing real) the tick waits for room, at most :data:`LOCKSTEP_FULL_WAIT` s.

The loop watches its companion (:class:`CompanionWatch`): in real time each tick reads the
out-ring's reader index, memory only, and a companion that takes no tick for ``[run.companion]
stale_ms`` (killed, stopped, stuck) stops the run safely with exit 8, its state named after the
stop (its wait status, /proc). The end of a run waits for the companion to finish the log only
while it makes progress (``end_wait``). A companion that did not finish is ended (SIGKILL) and
the loop process writes the rest of the log itself (:meth:`RingRecorder.finish_log`): the ring
is in shared memory and outlives the companion, and its slots keep the records the companion
read but had not written yet, so the log holds every tick that reached the driver.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import functools
import gc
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

from rtloop.core import ring
from rtloop.core.changes import CHANGE_FLOATS
from rtloop.errors import ExitCode
from rtloop.runner import RING_SECONDS, RING_SECONDS_BOUNDS
from rtloop.runner.runlog import plain, run_header
from rtloop.settings.declare import write_toml
from rtloop.system.launch import child_environment
from rtloop.system.process import on_stop_signals

RING_FULL = "the run log's ring is full: the recorder fell behind"
LOCKSTEP_FULL_WAIT = 30.0  # s a lockstep tick waits for the companion before it is a fault
KILL_WAIT = 5.0  # s for a companion to be gone after SIGKILL before the loop writes its log
ENDING_WAIT = 0.5  # s for a companion that stopped taking ticks but runs, to say if it ends
READY_TIMEOUT = 60.0  # s for the companion's ready line
MIN_RECORDS = 16
# Before a row in its record: lateness, read, control, write, record (ns), overruns, missed.
TIMING_FIELDS = 7
LOG_FAILED = 7  # in-ring kind: the run log cannot be written (utf-8 message)


@functools.cache
def freeze_at_exit() -> None:
    """Once per process: at its exit, every object into gc's permanent generation, so that the
    interpreter's last collections skip numpy's and scipy's (1.6-2 s of a run's exit on this
    machine under load, 0.2 s so): a run that stopped ends at once."""
    atexit.register(gc.freeze)


def shm_directory() -> Path:
    """A private directory (mode 700) for the rings: on /dev/shm when there is one."""
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    return Path(tempfile.mkdtemp(prefix="rtloop-run-", dir=base))


class CompanionWatch:
    """Whether the companion still takes the ticks, decided from memory reads alone.

    :meth:`look`, once a tick: the out-ring's reader index (``consumed``), the records written
    so far and the tick's time (s). The index must move whenever records wait for it; the time
    since it last moved is counted, each look adding at most ``max_step`` s, so that a stall of
    the whole machine (the loop itself woke late) is not held against the companion.
    """

    def __init__(self, bound: float, max_step: float) -> None:
        self.bound, self.max_step = bound, max_step
        self.consumed = -1
        self.waited = 0.0
        self.last = math.inf

    def look(self, consumed: int, written: int, now: float) -> bool:
        """True once records have waited with the index still for more than ``bound`` s."""
        step, self.last = now - self.last, now  # (the tick's wake-up times only increase)
        if consumed != self.consumed or consumed >= written:
            self.consumed, self.waited = consumed, 0.0
            return False
        self.waited += step if step < self.max_step else self.max_step
        return self.waited > self.bound


class RingRecorder:
    """The loop's recorder when the companion writes the log: rows and events into the
    out-ring, the companion's messages (stop, changes, the log's failure) from the in-ring.

    ``record(row)`` packs the row and the tick's timing into the next slot: memory stores
    only, and with ``watch`` a look at the companion (:class:`CompanionWatch`, memory reads
    only). ``error`` is set when the ring is full, the companion took no tick for the watch's
    bound or says the log failed; the loop checks it after every tick and faults with exit 8.
    ``log_path``: the run log the companion writes, which the loop finishes if the companion
    does not (:meth:`close`); ``end_wait``: s the end waits for a companion that makes no
    progress.
    """

    def __init__(self, out_path: Path, in_path: Path, columns: Sequence[str], timing: Any,
                 lockstep: bool, companion: Companion | None = None,
                 watch: CompanionWatch | None = None, log_path: Path | None = None,
                 end_wait: float = 5.0) -> None:
        self.out = ring.RingWriter(out_path)
        self.inbox = ring.RingReader(in_path)
        self.row = struct.Struct(f"<{TIMING_FIELDS + len(columns)}d")
        self.timing = timing
        self.lockstep = lockstep
        self.companion = companion
        self.watch = watch
        self.log_path = log_path
        self.end_wait = end_wait
        self.error: str | None = None
        self.log_failed = False  # the companion said the log cannot be written
        self.loop: Any = None  # for stop requests and changes
        # What did not fit the ring (the row of the tick that found it full, the events after
        # it), for the loop to write if it finishes the log; and what it says about that.
        self.unsent: list[Any] = []
        self.notes: list[str] = []
        self._packer = msgpack.Packer(use_bin_type=True)

    # -------------------------------------------------------------- out: rows and events

    def record(self, row: Sequence[float]) -> None:
        """Commit one tick's row; never blocks in real time (a full ring sets ``error``)."""
        watch = self.watch
        if watch is not None and watch.look(self.out.consumed(), self.out.position,
                                            row[0] + self.timing.last_lateness * 1e-9) \
                and self.error is None:  # (the tick's time: when it was due, and how late)
            self.error = f"no tick reached the companion process for {watch.bound * 1e3:g} ms"
        if self._put_row(row):
            return
        if not (self.lockstep and self._wait_for_room(LOCKSTEP_FULL_WAIT) and self._put_row(row)):
            self.unsent.append(row)
            self._full()

    def _full(self) -> None:
        """The ring is full: the recorder fell behind, or its process is gone (said after the
        stop: :meth:`explain`)."""
        if not self.error:
            self.error = RING_FULL

    def _put_row(self, row: Sequence[float]) -> bool:
        timing = self.timing
        return self.out.try_put(ring.ROW, self.row, timing.last_lateness, timing.last_read,
                                timing.last_control, timing.last_write, timing.last_publish,
                                timing.overruns, timing.missed, *row)

    def event(self, kind: str, **fields: Any) -> None:
        """Commit an event (a change applied, the reason a run ended): rare, not per tick."""
        self._message(ring.EVENT, {"event": kind, **fields})

    def explain(self, message: str) -> str:
        """After the safe stop: a failure of the companion's side said with its state (killed
        by signal N, exited with N, stopped), when that is what it is."""
        companion = self.companion
        if companion is None or self.log_failed or message != self.error:
            return message
        if companion.alive() and not companion.stopped():
            companion.wait(ENDING_WAIT)  # it may be on its way out (asked to stop, it closes)
        state = companion.state()
        if self.watch is not None and message.startswith("no tick reached"):
            ms = f"{self.watch.bound * 1e3:g} ms"
            self.error = f"the companion process is running but took no tick for {ms} " \
                "(starved of CPU, or stuck)" if state == "is running" else \
                f"the companion process {state}; no tick reached the run log, telemetry " \
                f"or control channel for {ms}"
        elif message == RING_FULL and state != "is running":
            self.error = f"the companion process {state}; the run log's ring filled up " \
                "without it"
        return self.error

    def close(self, summary: dict[str, Any] | None) -> None:
        """Commit the end record (the run's summary), then wait for the companion to write
        it and exit; a failure it reports becomes ``error``. A companion that does not finish
        (it ended before the end record, is stopped, or made no progress for ``end_wait`` s)
        is a failure too: it is ended and the loop writes the rest of the log itself."""
        summary = summary if summary is not None else {}
        self._message(ring.END, summary)
        companion = self.companion
        if companion is None:
            return
        self._wait_for_companion()
        self.take_messages()
        code = companion.process.poll() if companion.process is not None else 0
        if code is not None and (self.log_failed or code == 0 and not self.unsent
                                 and self.out.consumed() >= self.out.position):
            failure = companion.failure()  # it finished (or said why it could not)
            if failure and not self.error:
                self.error = failure
            return
        state = companion.state()
        companion.kill()
        loop, found = self.loop, None
        if self.error is None:  # found here, at the end: logged with the rest
            self.error = "the companion process did not finish the run log: " + (
                f"no progress for {self.end_wait:g} s after the run's end (it is running: "
                "stuck)" if state == "is running" else f"it {state}")
            found = (loop.ticks_done if loop is not None else 0, self.error)
        if self.log_path is not None and not self.log_failed and not companion.alive():
            self.finish_log(summary, loop.ticks_run if loop is not None else None, found)

    def _wait_for_companion(self) -> None:
        """Until the companion has written everything and exited: as long as it makes
        progress through the ring (a lockstep run may leave it far behind), else at most
        ``end_wait`` s; not at all once it is stopped (SIGSTOP)."""
        companion = self.companion
        consumed, since = self.out.consumed(), time.monotonic()
        while companion is not None and companion.alive() and not companion.stopped():
            companion.wait(0.05)
            now, position = time.monotonic(), self.out.consumed()
            if position != consumed:
                consumed, since = position, now
            elif now - since > self.end_wait:
                return

    def _message(self, kind: int, value: dict[str, Any]) -> None:
        try:
            data = self._packer.pack(value)
        except (TypeError, ValueError, OverflowError):
            data = self._packer.pack(plain(value))
        if not self.unsent and self.out.put_message(kind, data):
            return  # (once something did not fit, what follows waits behind it, in order)
        running = self.loop is not None and self.loop.state.value == "running"
        gone = self.companion is not None and (not self.companion.alive()
                                               or self.companion.stopped())
        wait = 0.0 if self.unsent or (gone and not running) else \
            self.end_wait if not running else LOCKSTEP_FULL_WAIT if self.lockstep else 0.0
        if not (wait and self._wait_for_room(wait, len(data) // self.out.payload_bytes + 1)
                and self.out.put_message(kind, data)):
            if kind != ring.END:  # (the loop writes its own end if it finishes the log)
                self.unsent.append(value)
            self._full()

    def finish_log(self, summary: dict[str, Any], ticks_run: int | None,
                   failure: tuple[int, str] | None = None) -> None:
        """The companion is gone before the end of the log: continue the log after its last
        whole record (a record it was writing when it died is cut off) with the records the
        ring still holds after the log's last row, what did not fit the ring, and the end
        (:func:`rtloop.runner.runlog.log_tail`; the reader's checksums and counters hold).

        ``ticks_run``: the rows the loop recorded, so that rows the ring no longer holds are
        counted as missing there; ``failure``: (tick, message) of a failure found at the end,
        logged as an event and, over a run that completed, in the end's summary (exit 8)."""
        from rtloop.runner.runlog import LogError, LogWriter, log_tail

        assert self.log_path is not None
        try:
            tail = log_tail(self.log_path)
        except LogError as exc:
            self.notes.append(f"rtloop: the loop process cannot finish the run log: {exc}")
            return
        if tail.closed:
            return  # the companion wrote the end before it went
        # What follows the log's last row in the ring; if the ring no longer holds that row,
        # what the log cannot hold yet: the slots not given back (the companion gives them back
        # once the log holds their records), later than that row.
        left = self._left_in_ring()
        found = next((i for i in range(len(left) - 1, -1, -1) if left[i][1] == ring.ROW
                      and left[i][2][0] == tail.last_t), None) if tail.last_t is not None else None
        if found is not None:
            left = left[found + 1:]
        else:
            released = self.out.released()
            left = [r for r in left if r[0] >= released and not (
                r[1] == ring.ROW and tail.last_t is not None and r[2][0] <= tail.last_t)]
        matched = 0  # events the log has after its last row (the companion wrote them)
        for event in tail.events:
            if matched < len(left) and left[matched][1:] == (ring.EVENT, event):
                matched += 1
        left = left[matched:]
        items = [item for _, kind, item in left if kind != ring.END] + self.unsent
        rows = sum(1 for item in items if isinstance(item, list))
        # (rows lost only if the ring was written over before the log caught up)
        lost = max(0, ticks_run - tail.rows - rows) if ticks_run is not None else 0
        end = plain(summary)
        if failure is not None:
            tick, message = failure
            items.append({"event": "log", "tick": tick, "message": message})
            if end.get("exit_code") == int(ExitCode.OK):
                end.update(exit_code=int(ExitCode.LOG), exit_reason="log", message=message)
        try:
            with open(self.log_path, "r+b") as f:
                f.truncate(tail.offset)
                f.seek(tail.offset)
                writer = LogWriter(f, None, records=tail.records + lost, rows=tail.rows + lost)
                f.write(b"".join([*(writer.pack(plain(item)) for item in items),
                                  writer.end(end)]))
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            self.notes.append(f"rtloop: the loop process cannot finish the run log "
                              f"{self.log_path}: {exc.strerror or exc}")
            return
        self.notes.append(f"rtloop: the loop process wrote the end of the run log: {rows} "
                          f"tick{'s' if rows != 1 else ''} the companion had not"
                          + (f" ({lost} lost)" if lost else ""))

    def _left_in_ring(self) -> list[tuple[int, int, Any]]:
        """Every record the out-ring's slots still hold, oldest first, as (position, kind, the
        row as a list | the event map): the records the companion read are there until the
        loop writes over them (at most until the companion gave their slots back)."""
        reader = ring.RingReader(self.out.path, keep=True)
        reader.position = max(0, self.out.position - self.out.capacity)  # (a reader of ours)
        left: list[tuple[int, int, Any]] = []
        parts: list[bytes] = []
        try:
            while (record := reader.get()) is not None:
                kind, payload = record
                if kind == ring.EVENT_PART:
                    parts.append(payload)
                    continue
                if parts:  # (the first parts of a message at the start may be overwritten)
                    payload, parts = b"".join(parts) + payload, []
                position = reader.position - 1
                if kind == ring.ROW and len(payload) == self.row.size:
                    left.append((position, kind, list(self.row.unpack(payload)[TIMING_FIELDS:])))
                elif kind in (ring.EVENT, ring.END):
                    try:
                        value = msgpack.unpackb(payload, raw=False, strict_map_key=False)
                    except (ValueError, msgpack.UnpackException):
                        continue
                    if isinstance(value, dict):
                        left.append((position, kind, value))
        finally:
            reader.close()
        return left

    def _wait_for_room(self, seconds: float, records: int = 1) -> bool:
        """Room for ``records`` within ``seconds``; False at once if the companion ended or
        is stopped (looked at every 50 ms)."""
        now = time.monotonic()
        deadline, look = now + seconds, now
        companion = self.companion
        while True:
            self.out._free_until = 0  # read the reader's index afresh
            if self.out.has_room() and self.out._free_until - self.out.position >= records:
                return True
            now = time.monotonic()
            if now > deadline or (companion is not None and not companion.alive()):
                return False
            if companion is not None and now >= look:
                if companion.stopped():
                    return False
                look = now + 0.05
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
                self.log_failed = True
                self.error = self.error or payload.decode("utf-8", "replace")
            elif kind == ring.CHANGE and self.loop is not None:
                self._apply_change(payload, k)

    def _apply_change(self, payload: bytes, k: int) -> None:
        import numpy as np

        from rtloop.core.changes import apply

        apply(self.loop, np.frombuffer(payload, dtype="<f8"), k)  # plain numbers only

    def release(self) -> None:
        self.out.close()
        self.inbox.close()


class Companion:
    """The companion process of a run: ``python -m rtloop.runner.companion``, a JSON ready line on
    stdout, stderr kept in a file for the error message (the pattern of emulator/launch.py)."""

    def __init__(self, argv: list[str], directory: Path, progress_fd: int | None) -> None:
        self.argv, self.directory, self.progress_fd = argv, directory, progress_fd
        self.process: subprocess.Popen | None = None
        self.ready: dict[str, Any] = {}
        self.stderr_path = directory / "companion.err"

    def start(self) -> None:
        with open(self.stderr_path, "wb") as err:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "rtloop.runner.companion", *self.argv],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE, stderr=err, env=child_environment(),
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
            elif self.stopped():  # (SIGSTOP: it will not say anything)
                break
        try:
            ready = json.loads(line.decode("utf-8", "replace").splitlines()[0])
        except (ValueError, IndexError):
            ready = None
        if not isinstance(ready, dict):
            stopped = self.stopped()
            if not stopped:
                self.wait(2.0)
            how = "stopped (SIGSTOP)" if stopped else self.describe()
            ready = {"ready": False, "exit": int(ExitCode.INTERNAL),
                     "error": f"the companion process failed to start ({how}){self.tail()}"}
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
        return f"killed by signal {-code}" if code < 0 else f"exited with {code}"

    def state(self) -> str:
        """What became of the process, for a message: "ended (killed by signal 9)", "ended
        (exited with 3: its last words)", "is stopped (SIGSTOP)", "is running", ... (a waitpid
        and /proc: not for the tick)."""
        if self.process is None:
            return "never started"
        code = self.process.poll()
        if code is not None:
            return f"ended ({self.describe()}{self.tail() if code > 0 else ''})"
        return {"T": "is stopped (SIGSTOP)", "t": "is stopped (traced)",
                "D": "is blocked in the kernel (uninterruptible sleep)"}.get(
                    _task_state(self.process.pid), "is running")

    def stopped(self) -> bool:
        """Whether the process is stopped (SIGSTOP): it will not move by itself. A tracer's
        stop ("t") is not: strace stops it at every system call and lets it go on; one that
        holds it is the watch's to see (no progress within ``stale_ms``)."""
        return self.process is not None and self.process.poll() is None \
            and _task_state(self.process.pid) == "T"

    def kill(self) -> None:
        """SIGKILL (a stopped process too) and reap it, at most KILL_WAIT s: gone, it writes
        nothing more."""
        process = self.process
        if process is not None and process.poll() is None:
            process.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=KILL_WAIT)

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


def _task_state(pid: int) -> str:
    """The state letter of /proc/PID/stat (R, S, D, T, t, Z, ...); "" if it cannot be read."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return ""
    fields = stat[stat.rfind(b")") + 1:].split()
    return fields[0].decode("ascii", "replace") if fields else ""


@dataclasses.dataclass
class SessionOptions:
    """What ``rtloop run`` asks of a session beyond the config (its command-line flags)."""

    log_path: Path | None = None
    telemetry: str | None = None  # --telemetry ENDPOINT
    control: str | bool | None = None  # --control [ENDPOINT]
    progress: bool = False  # stdout is a terminal
    ring_seconds: float = RING_SECONDS
    header: dict[str, Any] = dataclasses.field(default_factory=dict)  # into the log's header

    def __post_init__(self) -> None:
        low, high = RING_SECONDS_BOUNDS
        if not (low <= self.ring_seconds <= high):  # NaN too
            raise ValueError(f"ring_seconds must be within [{low:g}, {high:g}] s "
                             f"(got {self.ring_seconds!r})")


class StartError(Exception):
    """The run cannot start (the companion could not open the log, bind a socket, ...)."""

    def __init__(self, message: str, exit_code: ExitCode) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class RunSession:
    """Driver, clock, loop, rings and companion of one run, on one ExitStack.

    ``with RunSession(config, options) as session: result = session.run()``; ``notes`` are
    the lines to print before the run (endpoints), ``warnings`` those for stderr.

    ``config`` is validated (:class:`rtloop.config.schema.Config`), from a file or a dict; the
    companion gets what it was made of (``config.raw``, written as TOML beside the rings, with
    ``config.file`` as the name its messages and relative paths go by) and parses it with the
    same schema, so it resolves every kind as this process did.
    """

    def __init__(self, config: Any, options: SessionOptions) -> None:
        self.config, self.options = config, options
        self.stack = contextlib.ExitStack()
        self.loop: Any = None
        self.recorder: RingRecorder | None = None
        self.companion: Companion | None = None
        self._state = "starting"  # then "started", or "cleaning up" after a failed start
        self._ran = False  # run() called: the loop opens and closes the driver
        self.notes: list[str] = []
        self.warnings: list[str] = []

    def telemetry_settings(self) -> Any:
        settings = self.config.telemetry
        if self.options.telemetry:
            settings = dataclasses.replace(settings, enabled=True,
                                           endpoint=self.options.telemetry)
        return settings

    def control_endpoint(self) -> str | None:
        return self.config.control.endpoint_for(self.options.control)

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
        from rtloop.core.clock import RealtimeClock, make_clock, write_isolated
        from rtloop.core.loop import Loop

        config, options = self.config, self.options
        self.warnings += [f"warning: {line}" for line in config.warnings]
        telemetry, control = self.telemetry_settings(), self.control_endpoint()
        if telemetry.enabled:
            from rtloop.runner.telemetry import loopback_warning

            warning = loopback_warning(telemetry.endpoint, telemetry.curve is not None)
            if warning:
                self.warnings.append(f"warning: {warning}")
        if control:
            from rtloop.system.security import is_loopback

            if not is_loopback(control) and config.control.curve is None:
                self.warnings.append(f"warning: the control channel listens on {control}, "
                                     "beyond this machine, without CURVE; anyone who reaches "
                                     "it can change the controller")
        driver = make_driver(config)
        # Its emulator child (if it has one) starts now: the child's start-up overlaps the
        # loop's build and the companion's; the loop's open() waits for it. A start that fails
        # before the run stops it; a launch that fails is tried again by open(), which tells
        # the failure as the run's, as without the launch.
        launch = getattr(driver, "launch", None)
        if launch is not None:
            with contextlib.suppress(Exception):
                launch()
            self.stack.callback(self._close_unrun, driver)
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
            if isinstance(clock, RealtimeClock):
                clock.on_isolated = functools.partial(write_isolated, directory)
            ring.create(out_path, records, 8 * (TIMING_FIELDS + len(loop.columns)))
            ring.create(in_path, 64, 8 * CHANGE_FLOATS)
            header = {**run_header(config, loop.columns), **options.header}
            (directory / "header.msgpack").write_bytes(msgpack.packb(plain(header),
                                                                     use_bin_type=True))
            write_toml(config.raw, directory / "config.toml")
        except (OSError, ValueError, TypeError) as exc:
            raise StartError(f"cannot make the run's rings: {exc}", ExitCode.LOG) from None
        argv = ["--dir", str(directory), "--loop-pid", str(os.getpid()),
                "--duration", repr(config.run.duration),
                "--config", str(directory / "config.toml"), "--config-name", config.file]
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
        settings, lockstep = config.run.companion, config.run.clock == "lockstep"
        # in real time, a look at the companion each tick, each counting at most two periods
        # against it (a tick that woke later: the machine stalled, not only the companion)
        watch = None if lockstep else CompanionWatch(settings.stale_ms * 1e-3,
                                                     2 * config.run.period)
        try:
            self.recorder = RingRecorder(out_path, in_path, loop.columns, loop.timing,
                                         lockstep, companion, watch, options.log_path,
                                         settings.end_wait)
        except ring.RingError as exc:  # not private any more: someone else's
            raise StartError(str(exc), ExitCode.DRIVER) from None
        self.recorder.loop = loop
        self.stack.callback(self.recorder.release)
        loop.recorder = loop.inbox = self.recorder

    def _close_unrun(self, driver: Any) -> None:
        """The driver of a run that never ran (a failed start): what launch() started stops
        (a run closes its driver itself)."""
        if not self._ran:
            with contextlib.suppress(Exception):
                driver.close()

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
        from rtloop.core.loop import stop_on_signals

        freeze_at_exit()
        self._ran = True  # the loop's run closes its driver, whatever happens in it
        with stop_on_signals(self.loop):
            result = self.loop.run()
        if self.companion is not None:
            self.warnings += self.companion.notes()
        if self.recorder is not None:
            self.warnings += self.recorder.notes
        return result
