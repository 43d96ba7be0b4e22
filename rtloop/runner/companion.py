"""The companion process of a run: everything but the tick and the driver.

``python -m rtloop.runner.companion --dir DIR --loop-pid PID --config FILE [--config-name NAME]
[--log PATH] [--telemetry ENDPOINT] [--control ENDPOINT] [--progress-fd FD] [--duration S]``,
started and stopped by :class:`rtloop.runner.session.RunSession`. It attaches to the run's two
rings in DIR (:mod:`rtloop.core.ring`), then:

- writes the run log (:class:`rtloop.runner.runlog.Recorder`, header from ``DIR/header.msgpack``);
- publishes telemetry (:class:`rtloop.runner.telemetry.Publisher`) with the loop's live timing
  figures, rebuilt here from the timing each row carries;
- drives the progress line (:mod:`rtloop.runner.progress`) on the terminal's fd it was given;
- serves the control channel (:mod:`rtloop.runner.control_channel`): status and live gets from the
  rows it reads, stop and changes into the in-ring; the config is parsed here (FILE: what the
  run's config was made of, from a file or a dict, after its overrides, with NAME for messages
  and relative paths), so parsing and scipy work for a change never run in the loop's process
  (without the control channel only its ``[telemetry]`` table is read: the loop's process
  validated the rest, and its controllers' design is not done again here);
- runs the one ZAP authenticator for both CURVE sockets
  (:func:`rtloop.system.security.secure_server`): a handshake flood costs this process, not the
  loop's.

It says it is ready with one JSON line on stdout (``{"ready": true, "notes": [...]}``, or
``{"ready": false, "error": ..., "exit": code}``), then reads the out-ring until the end record.
If the loop process dies (its parent changes: SIGKILL), it drains every committed record, writes
them, notes ``loop_lost`` in the log (an event, and a closing record with ``exit_reason =
"loop_lost"`` in place of the run's summary) and exits; a run log that fails to write is told
to the loop through the in-ring (exit 8 at its next tick) while the ring keeps being drained.
With a log, the out-ring's slots go back to the loop only once the log holds their records
(:meth:`Companion.release_logged`): if this process dies, the loop finds in the ring every
record it had not written yet, and finishes the log itself (:mod:`rtloop.runner.session`).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from rtloop.core import ring

POLL_SECONDS = 0.001  # idle sleep between looks at the ring
MARK_EVERY = 256  # records read between two markers to the log's writer (release_logged)
LOG_FAILED = 7  # in-ring kind (rtloop.runner.session.LOG_FAILED)
TIMING_FIELDS = 7  # rtloop.runner.session.TIMING_FIELDS
CHANGE = 2  # rtloop.core.changes.CHANGE: a change record's number (not imported: scipy with it)


class RemoteState:
    def __init__(self, value: str) -> None:
        self.value = value


class LoopView:
    """What the control channel reads of the loop, as this process sees it from the rows
    (``ticks_done``, ``last_row``, ``state``) and the config it parsed itself; ``changes`` and
    ``request_stop`` go to the loop through the in-ring; ``recorder`` is this process's."""

    def __init__(self, config: Any, columns: list[str], inbox: InRing) -> None:
        self.config = config
        self.columns = columns
        self.period = config.run.period
        self.ticks_done = 0
        self.last_row: list[float] | None = None
        self.state = RemoteState("armed")
        self.recorder: Any = None
        self.inbox = inbox
        self.changes = ChangeOutbox(inbox)

    def request_stop(self, reason: str) -> None:
        if not self.inbox.put([reason.encode("utf-8")], ring.STOP):
            raise ValueError("the loop has not taken the previous requests yet; try again")


class InRing:
    """The companion -> loop ring; its one producer is this process, whose control channel
    thread and main thread both put, hence the lock (never held by the loop: it only reads)."""

    def __init__(self, path: Path) -> None:
        import threading

        self.writer = ring.RingWriter(path)
        self.payload_bytes = self.writer.payload_bytes
        self._lock = threading.Lock()

    def put(self, payloads: list[bytes], kind: int) -> bool:
        """All of ``payloads`` as records of ``kind`` (each cut to a slot), or none if full."""
        with self._lock:
            writer = self.writer
            writer._free_until = 0  # look at the reader's index afresh
            if not writer.has_room() or writer._free_until - writer.position < len(payloads):
                return False
            for payload in payloads:
                writer.put_bytes(kind, payload[:self.payload_bytes])
            return True


class ChangeOutbox:
    """Run-time changes (records of :mod:`rtloop.core.changes`, float64) into the in-ring, all the
    records of one change or none; the loop applies them at its next tick boundary.

    :meth:`confirm` waits for the loop's word on a change: its ``set`` event (the tick it was
    applied at) or ``change_refused``, which this process's main thread reads from the
    out-ring and passes on (:meth:`settle`), or the end of the run (:meth:`end`): a change the
    loop never took is refused, so that the control channel answers ok only for a change
    applied and logged."""

    def __init__(self, inbox: InRing) -> None:
        import threading

        self.inbox = inbox
        self._settled = threading.Condition()
        self._outcomes: dict[int, int | str] = {}  # change -> tick applied, or why not
        self._pending: set[int] = set()
        self.ended: str | None = None  # why the run ended, once it has

    def extend(self, records: Any) -> None:
        change = int(records[0][CHANGE])
        payloads = [np.asarray(r, dtype="<f8").tobytes() for r in records]
        with self._settled:
            if self.ended is not None:
                raise ValueError(f"the run ended ({self.ended}); nothing was changed")
            if not self.inbox.put(payloads, ring.CHANGE):
                raise ValueError("the loop has not taken the previous changes yet; try again")
            self._pending.add(change)

    def confirm(self, change: int, timeout: float) -> int:
        """The tick at which the loop applied ``change``; ValueError saying why it was not, or
        that the loop has not taken it within ``timeout`` s (then it stays queued)."""
        with self._settled:
            self._settled.wait_for(lambda: change in self._outcomes, timeout)
            outcome = self._outcomes.pop(change, None)
        if isinstance(outcome, int):
            return outcome
        if outcome is None:
            raise ValueError(f"not confirmed: the loop has not taken the change within "
                             f"{timeout:g} s; it stays queued for its next tick boundary (the "
                             "run log says whether it was applied)")
        raise ValueError(outcome)

    def settle(self, change: int, outcome: int | str) -> None:
        """The loop's word on ``change``: the tick it was applied at, or why it was not."""
        with self._settled:
            if change in self._pending:
                self._pending.discard(change)
                self._outcomes[change] = outcome
                self._settled.notify_all()

    def end(self, why: str) -> list[int]:
        """The run has ended: every change the loop did not take is refused with ``why``;
        returns them (for the log)."""
        with self._settled:
            self.ended = why
            left = sorted(self._pending)
            for change in left:
                self._outcomes[change] = f"the run ended before the loop took it ({why}); " \
                                         "nothing was changed"
            self._pending.clear()
            self._settled.notify_all()
        return left

    def append(self, record: Any) -> None:
        self.extend([record])

    def clear(self) -> None:
        pass

    def __bool__(self) -> bool:
        return False


class TimingReplica:
    """The loop's timing statistics rebuilt from the figures each row carries (for the live
    map of telemetry and the progress line's overruns)."""

    def __init__(self, period: float) -> None:
        from rtloop.core.timing import TimingStats

        self.stats = TimingStats(round(period * 1e9))
        self.period_ns = self.stats.period_ns

    def add(self, k: int, lateness: float, read: float, control: float, write: float,
            publish: float, overruns: float, missed: float) -> None:
        s = self.stats
        s.woke(k * self.period_ns + int(lateness), int(lateness))
        s.phases(int(read), int(control), int(write), int(publish))
        s.overruns, s.missed = int(overruns), int(missed)

    def live(self) -> dict[str, float]:
        return self.stats.live()


class Companion:
    """One run's companion (see the module docstring)."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.directory = Path(args.dir)
        self.header = msgpack.unpackb((self.directory / "header.msgpack").read_bytes(),
                                      raw=False, strict_map_key=False)
        self.columns: list[str] = list(self.header["columns"])
        self.period = float(self.header["period"])
        # With a log, the out-ring's slots are given back once the log holds their records
        # (release_logged): a companion that dies leaves the rest in the ring for the loop.
        self.rows = ring.RingReader(self.directory / "out.ring", keep=bool(args.log))
        self._marked = 0
        self.inbox = InRing(self.directory / "in.ring")
        self.row = struct.Struct(f"<{TIMING_FIELDS + len(self.columns)}d")
        self.timing = TimingReplica(self.period)
        self.recorder: Any = None
        self.publisher: Any = None
        self.channel: Any = None
        self.progress: Any = None
        self.view: LoopView | None = None
        self.notes: list[str] = []
        self.warnings: list[str] = []
        self.log_failed = False
        self.terminated = False

    # -------------------------------------------------------------- start

    def start(self) -> None:
        """Open the log, bind the sockets; raises _NotReady with the message and exit code."""
        args = self.args
        if args.telemetry or args.control:
            self._start_channels()
        if args.log:
            from rtloop.runner.runlog import Recorder

            self.recorder = Recorder(args.log, self.header)
            try:
                self.recorder.open()
            except OSError as exc:
                self.recorder = None
                raise _NotReady(f"cannot write the run log {args.log}: "
                                f"{exc.strerror or exc}", 8) from None
        if self.view is not None:
            self.view.recorder = self.recorder  # the channel logs the requests it accepts
        if args.progress_fd is not None:
            from rtloop.runner.progress import Progress

            stream = os.fdopen(args.progress_fd, "w", buffering=1, closefd=False)
            self.progress = Progress(self.columns, stream, args.duration, self.timing)
            self.progress.start()

    def _start_channels(self) -> None:
        import dataclasses

        import zmq

        from rtloop.config.schema import load_config, load_telemetry
        from rtloop.errors import ConfigError

        args = self.args
        config: Any = None
        try:
            if args.control:  # the channel reads and changes the config: the whole of it
                config = load_config(args.config, name=args.config_name)
                telemetry = config.telemetry
            else:  # the loop's process validated it: only what this process uses
                telemetry = load_telemetry(args.config, name=args.config_name)
        except ConfigError as exc:
            raise _NotReady(f"config error: {exc}", 2) from None
        context: zmq.Context = zmq.Context.instance()
        if args.telemetry:
            from rtloop.runner.telemetry import Publisher, TelemetryError

            settings = dataclasses.replace(telemetry, enabled=True,
                                           endpoint=args.telemetry)
            self.publisher = Publisher(self.columns, settings, self.timing, self.period,
                                       context)
            try:
                endpoint = self.publisher.bind()
            except TelemetryError as exc:  # in use: its own exit code, not a config error
                raise _NotReady(str(exc), 9) from None
            self.notes.append(f"telemetry: {endpoint} topic {settings.topic!r}"
                              + (f", every {settings.decimation} ticks"
                                 if settings.decimation > 1 else ""))
            if settings.wait_for_subscriber > 0 and \
                    not self.publisher.wait_for_subscriber(settings.wait_for_subscriber):
                self.notes.append(f"telemetry: no subscriber within "
                                  f"{settings.wait_for_subscriber:g} s; starting anyway")
        if args.control:
            from rtloop.runner.control_channel import ControlChannel

            self.view = LoopView(config, self.columns, self.inbox)
            self.channel = ControlChannel(self.view, args.control, context,
                                          curve=config.control.curve)
            try:
                self.channel.start()
            except (zmq.ZMQError, ValueError) as exc:
                from rtloop.system.endpoints import control_refused

                raise _NotReady(control_refused(args.control, exc), 9) from None
            self.notes.append(f"control channel: {self.channel.endpoint}")

    # -------------------------------------------------------------- the run

    def serve(self) -> int:
        """Read the out-ring until the end record (or the loop's loss); the exit code."""
        loop_pid = self.args.loop_pid
        while True:
            record = self.rows.get_message()
            if record is None:
                self._check_log()
                self.release_logged()
                if os.getppid() != loop_pid or self.terminated:
                    return self._loop_lost()
                time.sleep(POLL_SECONDS)
                continue
            if self.rows.position - self._marked >= MARK_EVERY:
                self.release_logged()
            kind, payload = record
            if kind == ring.ROW:
                self._row(payload)
            elif kind == ring.EVENT:
                self._event(payload)
            elif kind == ring.END:
                return self._end(_unpack(payload))

    def _row(self, payload: bytes) -> None:
        values = self.row.unpack(payload)
        row = list(values[TIMING_FIELDS:])
        k = round(row[0] / self.period)
        self.timing.add(k, *values[:TIMING_FIELDS])
        if self.recorder is not None:
            self.recorder.record(row)
        if self.publisher is not None:
            self.publisher.record(row)
        if self.progress is not None:
            self.progress.record(row)
        view = self.view
        if view is not None:
            view.last_row, view.ticks_done = row, k + 1
            view.state.value = "running"

    def _event(self, payload: bytes) -> None:
        event = _unpack(payload)
        if not isinstance(event, dict) or "event" not in event:
            return
        name = str(event.pop("event"))
        if self.recorder is not None:
            self.recorder.event(name, **{str(k): v for k, v in event.items()})
        change = event.get("change")
        if self.view is not None and name in ("set", "change_refused") \
                and isinstance(change, int):  # logged first: an ok is in the log
            tick = event.get("tick")
            self.view.changes.settle(change, tick if name == "set" and isinstance(tick, int)
                                     else f"refused by the loop: {event.get('message')}")

    def release_logged(self) -> None:
        """Give the out-ring's slots back up to what the log holds: a marker after the records
        read so far goes to the log's writer, and the slots before its last written marker go
        back (all of them without a log, or once it failed)."""
        rows, recorder = self.rows, self.recorder
        if recorder is None or recorder.error:
            rows.release(rows.position)
            return
        if rows.position != self._marked:
            recorder.mark(rows.position)
            self._marked = rows.position
        rows.release(recorder.marked)

    def _check_log(self) -> None:
        recorder = self.recorder
        if recorder is not None and recorder.error and not self.log_failed:
            self.log_failed = True
            self.inbox.put([recorder.error.encode("utf-8")], LOG_FAILED)

    def _end(self, summary: Any) -> int:
        if self.view is not None:
            reason = summary.get("exit_reason") if isinstance(summary, dict) else None
            self.view.state.value = "stopped" if reason in ("completed", "interrupted") \
                else "fault"
            message = summary.get("message") if isinstance(summary, dict) else None
            self._refuse_pending(f"{reason}: {message}" if message else str(reason))
        self.close(summary if isinstance(summary, dict) else {})
        return 8 if self.recorder is not None and self.recorder.error else 0

    def _loop_lost(self) -> int:
        """The loop process is gone: drain what it committed, say so, close."""
        while (record := self.rows.get_message()) is not None:
            kind, payload = record
            if kind == ring.ROW:
                self._row(payload)
            elif kind == ring.EVENT:
                self._event(payload)
        why = "the companion was stopped" if self.terminated else \
            f"the loop process (pid {self.args.loop_pid}) ended without its end record"
        ticks = self.timing.stats.ticks
        self._refuse_pending(why)
        if self.recorder is not None:
            self.recorder.event("loop_lost", tick=ticks, message=why)
        # The loop wrote no summary; the closing record says why, and (run log v2) how many
        # rows came before it, so a reader knows the log is whole up to the loss.
        self.close({"exit_reason": "loop_lost", "message": why, "ticks": ticks})
        if not self.terminated:
            from rtloop.core.clock import give_back_isolated

            # the loop's undo of [run.realtime] isolate died with it: the other processes get
            # the loop's CPU back from here
            if moved := give_back_isolated(self.directory):
                print(f"rtloop companion: {moved} threads of other processes given back the "
                      "loop's CPU", file=sys.stderr)
        if not self.terminated and self.directory.name.startswith("rtloop-run-"):
            import shutil  # the loop's session cannot remove its rings any more

            shutil.rmtree(self.directory, ignore_errors=True)
        print(f"rtloop companion: {why}; {ticks} ticks written", file=sys.stderr)
        return 0

    def _refuse_pending(self, why: str) -> None:
        """The run has ended: the changes the loop did not take are refused (and logged)."""
        if self.view is None:
            return
        for change in self.view.changes.end(why):
            if self.recorder is not None:
                self.recorder.event("change_refused", tick=self.timing.stats.ticks,
                                    change=change, message=f"the run ended first ({why})")

    def close(self, summary: dict[str, Any] | None) -> None:
        if self.channel is not None:
            self.channel.close()
        if self.progress is not None:
            self.progress.stop()
        if self.publisher is not None:
            self.publisher.close()
            if self.publisher.dropped:
                print(f"rtloop: telemetry: {self.publisher.dropped} of {self.publisher.ticks} "
                      "messages could not be sent", file=sys.stderr)
        if self.recorder is not None:
            self.recorder.close(summary)
            if self.recorder.error:
                self._check_log()  # the loop, waiting for us, reads it from the in-ring
                print(f"rtloop: {self.recorder.error}", file=sys.stderr)


class _NotReady(Exception):
    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def _unpack(payload: bytes) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except (ValueError, msgpack.UnpackException):
        return None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m rtloop.runner.companion",
                                     description="the companion process of an rtloop run")
    parser.add_argument("--dir", required=True, help="the run's ring directory")
    parser.add_argument("--loop-pid", type=int, required=True)
    parser.add_argument("--config", required=True,
                        help="the run's config as it was made (overrides applied), as TOML")
    parser.add_argument("--config-name", help="the config's own name, for messages and "
                                              "relative paths")
    parser.add_argument("--log")
    parser.add_argument("--telemetry", metavar="ENDPOINT")
    parser.add_argument("--control", metavar="ENDPOINT")
    parser.add_argument("--progress-fd", type=int)
    parser.add_argument("--duration", type=float, default=0.0)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    import atexit
    import gc

    atexit.register(gc.freeze)  # a quick exit: the last collections skip numpy's objects
    args = parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the terminal's ^C is for the loop
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    # Until it is ready SIGTERM ends it at once (the session stopping a start that failed or
    # was interrupted): whatever it waits for (a subscriber, a file) cannot keep it alive.
    try:
        companion = Companion(args)
    except ring.RingError as exc:  # another user's ring, or one others may write
        print(json.dumps({"ready": False, "error": str(exc), "exit": 3}), flush=True)
        return 3
    try:
        companion.start()
    except _NotReady as exc:
        print(json.dumps({"ready": False, "error": str(exc), "exit": exc.exit_code}),
              flush=True)
        companion.close({"exit_reason": "not started"})
        return exc.exit_code

    def on_term(_signum: int, _frame: object) -> None:
        companion.terminated = True

    signal.signal(signal.SIGTERM, on_term)  # from here: drain the ring, close the log
    print(json.dumps({"ready": True, "pid": os.getpid(), "notes": companion.notes,
                      "warnings": companion.warnings}), flush=True)
    return companion.serve()


if __name__ == "__main__":
    sys.exit(main())
