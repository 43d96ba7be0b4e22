"""The loop watches its companion (rtloop/runner/session.py): killed, stopped, exited or stuck,
the run stops safely within the bound with exit 8 naming what became of it, and the loop writes the
rest of the log itself, so that the log holds every tick that reached the driver; the end of a
run never waits silently on a companion that does not finish; ``rtloop export`` says a run that
did not end by itself is such, and ``--strict`` refuses it.

The realtime runs use the in-process plant, observed from inside the loop's process by
tests/probe_run.py (the ticks whose ``driver.write`` returned, the safe stop, the last voltages).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
from test_isolation import MEMORY_SYSCALLS, companions_of, kill_companions, probe, probed

from rtloop.config.schema import load_config
from rtloop.core import ring
from rtloop.core.changes import CHANGE_FLOATS
from rtloop.core.timing import TimingStats
from rtloop.errors import ConfigError, ExitCode
from rtloop.runner.runlog import FORMAT, LogWriter, read_log
from rtloop.runner.session import TIMING_FIELDS, Companion, CompanionWatch, RingRecorder
from rtloop.tools.cli import main
from runs import OFFLINE_ARGS

ROOT = Path(__file__).resolve().parent.parent
STEP = ROOT / "configs" / "step.toml"
PYTHON = sys.executable
PERIOD = 0.005


# ------------------------------------------------------------------ the watch itself, fake time

# Times and bounds that binary floating point holds exactly, so that the tick a look trips at
# is exact: a period of 2**-7 s, a bound of 16 periods.
T = 2.0 ** -7
BOUND = 16 * T


def looks(watch: CompanionWatch, steps) -> list[bool]:
    """``watch.look`` for each (consumed, written, now) of ``steps``."""
    return [watch.look(consumed, written, now) for consumed, written, now in steps]


def test_a_companion_that_keeps_up_or_has_nothing_to_take_is_never_stale():
    watch = CompanionWatch(BOUND, 2 * T)
    # it takes each row within a tick: one behind at each look
    assert not any(looks(watch, [(k, k + 1, k * T) for k in range(100_000)]))
    # caught up and idle: the index still, nothing waiting
    assert not any(looks(watch, [(7, 7, (100_000 + k) * T) for k in range(1000)]))


def test_a_companion_that_stops_taking_is_stale_after_the_bound_exactly():
    watch = CompanionWatch(BOUND, 2 * T)
    steps = [(k, k, k * T) for k in range(50)]  # keeps up to tick 49, then nothing moves
    steps += [(49, k, k * T) for k in range(50, 100)]
    result = looks(watch, steps)
    first = result.index(True)
    # the index last moved at tick 49; 16 periods later the records have waited the bound,
    # one more period and they waited longer: tick 49 + 17
    assert first == 49 + 17 and all(result[first:])


def test_a_stall_of_the_whole_machine_is_not_held_against_the_companion():
    """The loop itself wakes a second late (the machine stalled): a look counts at most
    max_step, so the companion, which could not run either, is not stale; it is, only if it
    still does not move for the bound once the loop runs again."""
    watch = CompanionWatch(BOUND, 2 * T)
    assert not any(looks(watch, [(k, k + 1, k * T) for k in range(10)]))
    assert not watch.look(9, 11, 9 * T + 1.0)  # a second later, two rows waiting
    assert not watch.look(11, 12, 10 * T + 1.0)  # it moved: counting starts again
    # the ticks a catch-up policy runs back to back after a stall: little time, no trip
    assert not any(looks(watch, [(11, 12 + i, 10 * T + 1.0 + i * 1e-5) for i in range(200)]))
    # a companion that does not move once the machine runs again: the bound, then stale
    watch = CompanionWatch(BOUND, 2 * T)
    watch.look(5, 5, 0.0)
    result = looks(watch, [(5, 6, 1.0 + k * T) for k in range(30)])
    assert result.index(True) == 15  # the first look counts 2 T (its cap), then T each: 17 T


def test_the_loops_own_overruns_delay_the_trip_but_never_make_one():
    """Ticks that run every 3 periods (skip policy under load): each look counts at most 2
    periods, so the trip comes later in wall time than the bound, never sooner."""
    watch = CompanionWatch(BOUND, 2 * T)
    watch.look(0, 0, 0.0)
    result = looks(watch, [(0, 1, 3 * k * T) for k in range(1, 20)])
    assert result.index(True) == 8  # 9 looks x 2 T > 16 T, at 27 T of wall time


# ------------------------------------------------------------------ the settings


def test_the_companion_bounds_are_declared_settings_checked_with_their_key():
    config = load_config(STEP)
    assert config.run.companion.stale_ms == 100.0 and config.run.companion.end_wait == 5.0
    assert load_config(STEP, ["run.companion.stale_ms=250"]).run.companion.stale_ms == 250.0
    for override, problem in (("run.companion.stale_ms=5", "at least two periods (10 ms"),
                              ("run.companion.stale_ms=0", "must be >= 1"),
                              ("run.companion.stale_ms=1e9", "must be <= 60000"),
                              ('run.companion.stale_ms="x"', "must be a number"),
                              ("run.companion.end_wait=0", "must be > 0"),
                              ("run.companion.stale=100", "unknown key")):
        with pytest.raises(ConfigError) as info:
            load_config(STEP, [override])
        assert problem in str(info.value), (override, str(info.value))
        assert info.value.key.startswith("run.companion.")
    # a period of 0.1 s: 100 ms is less than two of them
    with pytest.raises(ConfigError, match="run.companion.stale_ms: must be at least two"):
        load_config(STEP, ["run.period=0.1"])


def test_a_bad_stale_bound_is_exit_2_naming_the_key(tmp_path, capsys):
    code = main(["run", str(STEP), *OFFLINE_ARGS, "--no-log",
                 "--set", "run.companion.stale_ms=-1"])
    assert code == ExitCode.CONFIG
    assert "run.companion.stale_ms" in capsys.readouterr().err


# ------------------------------------------------------------------ what became of it


def companion_running(tmp_path: Path, code: str) -> Companion:
    """A session's Companion whose process is ``python -c CODE`` (a real process)."""
    companion = Companion([], tmp_path, None)
    with open(companion.stderr_path, "wb") as err:
        companion.process = subprocess.Popen([PYTHON, "-c", code], stderr=err)
    return companion


def test_the_companions_state_is_read_off_its_wait_status_and_proc(tmp_path):
    exited = companion_running(tmp_path, "import sys; sys.exit('rtloop: no disk')")
    exited.process.wait()
    assert exited.state() == "ended (exited with 1: rtloop: no disk)"
    crashed = companion_running(tmp_path, "import sys; sys.exit(3)")
    crashed.process.wait()
    assert crashed.state().startswith("ended (exited with 3")
    sleeper = companion_running(tmp_path, "import time; time.sleep(60)")
    try:
        assert sleeper.state() == "is running" and not sleeper.stopped()
        os.kill(sleeper.process.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 10
        while not sleeper.stopped() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sleeper.state() == "is stopped (SIGSTOP)" and sleeper.stopped()
        sleeper.kill()  # a stopped process too: gone, reaped
        assert sleeper.state() == "ended (killed by signal 9)" and not sleeper.alive()
    finally:
        sleeper.process.kill()
        sleeper.process.wait()


def test_the_companion_gives_slots_back_only_once_the_log_holds_their_records(tmp_path):
    """A run's companion process on rings of our own (we are its loop): bursts of rows
    through the out-ring; whenever it has read them all, the slots it gave back are never
    more than the rows its log holds (the rest stays in the ring for the loop, should the
    companion die now)."""
    directory = tmp_path / "rtloop-run-test"
    directory.mkdir()
    (directory / "header.msgpack").write_bytes(msgpack.packb(HEADER))
    ring.create(directory / "out.ring", 1024, 8 * (TIMING_FIELDS + len(COLUMNS)))
    ring.create(directory / "in.ring", 64, 8 * CHANGE_FLOATS)
    log = tmp_path / "c.rtlog"
    companion = Companion(["--dir", str(directory), "--loop-pid", str(os.getpid()),
                           "--config", str(STEP), "--log", str(log)], directory, None)
    companion.start()
    writer = ring.RingWriter(directory / "out.ring")
    row = struct.Struct(f"<{TIMING_FIELDS + len(COLUMNS)}d")
    k = 0
    try:
        assert companion.wait_ready()["ready"]
        for _ in range(40):
            for _ in range(40):
                assert writer.try_put(ring.ROW, row, *([0.0] * TIMING_FIELDS), k * PERIOD, 0.0)
                k += 1
            deadline = time.monotonic() + 10
            while writer.consumed() < writer.position and time.monotonic() < deadline:
                time.sleep(0.0002)
            released = writer.released()
            assert released <= len(read_log(log).data), (released, k)
            time.sleep(0.002)  # (less than the log writer's batch: it is often asleep)
        assert writer.put_message(ring.END, msgpack.packb({"ticks": k}))
        companion.wait(30)
    finally:
        companion.stop()
        writer.close()
    assert companion.process.returncode == 0
    run = read_log(log)
    assert run.intact and len(run.data) == k == 1600


def test_a_companion_stopped_before_it_is_ready_is_said_at_once(tmp_path):
    """The wait for the companion's ready line (60 s) ends as soon as it is stopped."""
    companion = Companion([], tmp_path, None)
    with open(companion.stderr_path, "wb") as err:
        companion.process = subprocess.Popen([PYTHON, "-c", "import time; time.sleep(60)"],
                                             stdout=subprocess.PIPE, stderr=err)
    try:
        os.kill(companion.process.pid, signal.SIGSTOP)
        started = time.monotonic()
        ready = companion.wait_ready()
        assert time.monotonic() - started < 5.0
        assert ready["ready"] is False
        assert ready["error"] == "the companion process failed to start (stopped (SIGSTOP))"
    finally:
        companion.stop()
    assert companion.process.returncode is not None


# ------------------------------------------------------------------ the loop finishes the log


def test_a_keeping_reader_s_slots_are_not_written_over_until_it_gives_them_back(tmp_path):
    """The companion reads with ``keep``: what it read stays in the ring (the writer finds no
    room there) until it gives the slots back, once the log holds their records."""
    path = tmp_path / "r"
    ring.create(path, 4, 16)
    writer, reader = ring.RingWriter(path), ring.RingReader(path, keep=True)
    record = struct.Struct("<2d")
    assert all(writer.try_put(ring.ROW, record, k, k) for k in range(4))
    assert [record.unpack(reader.get()[1])[0] for _ in range(3)] == [0, 1, 2]
    assert writer.consumed() == 3 and writer.released() == 0
    assert not writer.try_put(ring.ROW, record, 4, 4)  # read, not given back: no room
    reader.release(2)
    assert writer.released() == 2
    assert writer.try_put(ring.ROW, record, 4, 4) and writer.try_put(ring.ROW, record, 5, 5)
    assert not writer.try_put(ring.ROW, record, 6, 6)
    assert not writer.put_message(ring.EVENT, b"x")  # a message counts the same room
    reader.release(99)  # never beyond what it read
    assert writer.released() == 3
    writer.close()
    reader.close()


COLUMNS = ["t", "joint1.position"]
HEADER = {"format": FORMAT, "version": 2, "columns": COLUMNS, "period": PERIOD}


class Rig:
    """A run's two rings and its log as the loop and the companion leave them: the loop put
    ``ticks`` rows (and events) into the out-ring, the companion took ``taken`` records and
    wrote ``written`` of them into the log (the last of them cut after ``torn`` bytes)."""

    def __init__(self, tmp_path: Path, capacity: int = 256) -> None:
        self.out, self.inbox = tmp_path / "out.ring", tmp_path / "in.ring"
        self.log = tmp_path / "run.rtlog"
        ring.create(self.out, capacity, 8 * (TIMING_FIELDS + len(COLUMNS)))
        ring.create(self.inbox, 4, 64)
        self.writer = ring.RingWriter(self.out)
        self.row = struct.Struct(f"<{TIMING_FIELDS + len(COLUMNS)}d")
        self.records: list = []  # what went into the ring, in order

    def put_row(self, k: int) -> None:
        row = [k * PERIOD, 0.5 * k]
        assert self.writer.try_put(ring.ROW, self.row, *([0.0] * TIMING_FIELDS), *row)
        self.records.append(row)

    def put_event(self, event: dict) -> None:
        import msgpack

        assert self.writer.put_message(ring.EVENT, msgpack.packb(event))
        self.records.append(event)

    def companion(self, taken: int, written: int, torn: int = 0, tail: list = (),
                  keep: bool = True, cut: dict | None = None) -> None:
        """The companion took ``taken`` records and wrote ``written`` of them (plus ``tail``,
        records of its own) to the log, the next one (or ``cut``, one of its own) cut after
        ``torn`` bytes; it gave back the slots of those it wrote (``keep``, as
        rtloop.runner.companion does), or of all it took."""
        reader = ring.RingReader(self.out, keep=keep)
        for _ in range(taken):
            assert reader.get() is not None
        reader.release(written)
        reader.close()
        with open(self.log, "wb") as f:
            log = LogWriter(f, HEADER)
            f.write(b"".join(log.pack(item) for item in [*self.records[:written], *tail]))
            if torn:
                f.write(log.pack(cut if cut is not None else self.records[written])[:torn])

    def recorder(self) -> RingRecorder:
        return RingRecorder(self.out, self.inbox, COLUMNS, TimingStats(5_000_000), False,
                            log_path=self.log)


def test_the_loop_finishes_a_log_cut_mid_record_with_every_row_once(tmp_path):
    rig = Rig(tmp_path)
    for k in range(100):
        rig.put_row(k)
        if k == 60:
            rig.put_event({"event": "set", "tick": 60, "change": 1})
    # The companion took 91 records (rows 0..89 and the event), wrote rows 0..69 and the
    # event, and died inside row 70's record: its slots still hold what it had taken.
    rig.companion(taken=91, written=71, torn=13)
    recorder = rig.recorder()
    recorder.finish_log({"exit_code": 8, "exit_reason": "log", "ticks": 100}, ticks_run=100)
    recorder.release()
    log = read_log(rig.log)
    assert log.intact and log.problems() == [], log.problems()
    assert [row[0] for row in log.data] == [k * PERIOD for k in range(100)]
    assert log.events == [{"event": "set", "tick": 60, "change": 1}]
    assert log.end == {"exit_code": 8, "exit_reason": "log", "ticks": 100}
    assert recorder.notes == ["rtloop: the loop process wrote the end of the run log: 30 ticks "
                              "the companion had not"]


def test_a_long_record_of_the_companions_own_cut_mid_write_is_cut_off(tmp_path):
    """What the loop appends is shorter than the companion's torn last record (a request of
    its own, not in the ring): the torn bytes are cut off, not left behind the end."""
    rig = Rig(tmp_path)
    for k in range(10):
        rig.put_row(k)
    request = {"event": "request", "key": "joints.joint1.controller.K", "value": "x" * 4000}
    rig.companion(taken=10, written=10, torn=3000, cut=request)
    recorder = rig.recorder()
    recorder.finish_log({"ticks": 10}, ticks_run=10)
    recorder.release()
    log = read_log(rig.log)
    assert log.intact and log.problems() == [] and len(log.data) == 10 and log.events == []


def test_events_the_log_holds_after_its_last_row_are_not_written_twice(tmp_path):
    rig = Rig(tmp_path)
    for k in range(20):
        rig.put_row(k)
    rig.put_event({"event": "fault", "tick": 20, "message": "a"})
    rig.put_event({"event": "safe_stop", "tick": 20, "message": "b"})
    # written: the rows, the first event, one of the companion's own (a request), then dead
    rig.companion(taken=22, written=21, tail=[{"event": "request", "key": "x"}])
    recorder = rig.recorder()
    recorder.finish_log({"ticks": 20}, ticks_run=20, failure=(20, "the companion ended"))
    recorder.release()
    log = read_log(rig.log)
    assert log.intact and len(log.data) == 20
    assert [e["event"] for e in log.events] == ["fault", "request", "safe_stop", "log"]
    assert log.events[-1] == {"event": "log", "tick": 20, "message": "the companion ended"}


def test_a_completed_run_whose_companion_failed_at_the_end_ends_as_exit_8(tmp_path):
    rig = Rig(tmp_path)
    for k in range(10):
        rig.put_row(k)
    rig.companion(taken=0, written=0)
    recorder = rig.recorder()
    recorder.finish_log({"exit_code": 0, "exit_reason": "completed", "message": "ran"},
                        ticks_run=10, failure=(10, "it is stopped (SIGSTOP)"))
    recorder.release()
    log = read_log(rig.log)
    assert log.intact and len(log.data) == 10
    assert log.end == {"exit_code": 8, "exit_reason": "log",
                       "message": "it is stopped (SIGSTOP)"}


def test_rows_the_ring_no_longer_holds_are_counted_missing_where_they_were(tmp_path):
    """Had the ring been written over before the log held its rows (a reader that gives the
    slots back as it reads): the rows the ring still holds are written, and the counters say
    exactly how many are not there."""
    rig = Rig(tmp_path, capacity=16)
    reader = ring.RingReader(rig.out)
    for k in range(100):
        rig.put_row(k)
        assert reader.get() is not None  # taken and given back at once, logged much later
    reader.close()
    rig.companion(taken=0, written=40, keep=False)  # the log: rows 0..39; the ring: 84..99
    recorder = rig.recorder()
    recorder.finish_log({"ticks": 100}, ticks_run=100)
    recorder.release()
    log = read_log(rig.log)
    assert [row[0] for row in log.data] == [k * PERIOD for k in [*range(40), *range(84, 100)]]
    assert log.rows_lost == 44 and not log.intact
    assert log.problems() == ["missing: 44 rows (ticks 40..83, between tick 39 (t = 0.195 s) "
                              "and tick 84 (t = 0.42 s))"]


def test_a_log_the_companion_closed_as_lost_is_continued_before_its_loss_note(tmp_path):
    """A companion asked to stop (SIGTERM) mid-run drains, notes the loop as lost and exits;
    the loop goes on for a moment, then finishes the log: its rows follow, the note is gone."""
    rig = Rig(tmp_path)
    for k in range(30):
        rig.put_row(k)
    lost = {"event": "loop_lost", "tick": 20, "message": "the companion was stopped"}
    rig.companion(taken=20, written=20, tail=[lost])
    with open(rig.log, "ab") as f:  # its closing record (after the header twice, 20 rows, a note)
        f.write(LogWriter(f, None, records=23, rows=20).end(
            {"exit_reason": "loop_lost", "message": "the companion was stopped"}))
    closed = read_log(rig.log)
    assert closed.intact and closed.events == [lost] and closed.end["exit_reason"] == "loop_lost"
    recorder = rig.recorder()
    recorder.finish_log({"exit_code": 8, "ticks": 30}, ticks_run=30)
    recorder.release()
    log = read_log(rig.log)
    assert log.intact and len(log.data) == 30 and log.events == []
    assert log.end == {"exit_code": 8, "ticks": 30}


def test_the_end_never_waits_silently_on_a_companion_that_makes_no_progress(tmp_path):
    """A companion that runs but takes nothing (a real process that never reads the ring): the
    end waits ``end_wait`` s without progress, then it is a failure (exit 8), the process is
    ended and the loop writes the log's rest."""
    rig = Rig(tmp_path)
    for k in range(10):
        rig.put_row(k)
    rig.companion(taken=0, written=0)
    companion = companion_running(tmp_path, "import time; time.sleep(60)")
    recorder = RingRecorder(rig.out, rig.inbox, COLUMNS, TimingStats(5_000_000), False,
                            companion, log_path=rig.log, end_wait=0.3)
    started = time.monotonic()
    try:
        recorder.close({"exit_code": 0, "exit_reason": "completed"})
    finally:
        companion.process.kill()
        companion.process.wait()
    took = time.monotonic() - started
    recorder.release()
    assert 0.3 <= took < 20.0, took  # its end_wait, not the companion's 60 s
    assert recorder.error == ("the companion process did not finish the run log: no progress "
                              "for 0.3 s after the run's end (it is running: stuck)")
    assert companion.process.returncode == -signal.SIGKILL
    log = read_log(rig.log)
    assert log.intact and len(log.data) == 10 and log.end["exit_code"] == 8


# ------------------------------------------------------------------ real runs, realtime


def start_run(tmp_path: Path, *args: str, duration: str = "30"):
    """A realtime ``rtloop run`` (in-process plant, the log on) under the probe, and the file
    of the ticks that reached its driver."""
    log, ticks = tmp_path / "run.rtlog", tmp_path / "ticks"
    fd = os.open(ticks, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        proc = probe(tmp_path, "run", STEP, *OFFLINE_ARGS, "--clock", "realtime",
                     "--duration", duration, "--log", log, "--summary", tmp_path / "s.json",
                     *args, ticks_fd=fd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                     text=True)
    finally:
        os.close(fd)
    return proc, log, ticks


def reached(ticks: Path) -> list[int]:
    """The ticks whose driver.write returned, in order (-1: the safe stop returned)."""
    data = ticks.read_bytes()
    return list(struct.unpack(f"<{len(data) // 8}q", data[:len(data) // 8 * 8]))


def wait_for_ticks(ticks: Path, n: int, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + 120
    while ticks.stat().st_size < 8 * n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.005)


@contextlib.contextmanager
def cleaned(proc: subprocess.Popen, log: Path):
    try:
        yield
    finally:
        for pid in companions_of(str(log)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        proc.kill()
        kill_companions(str(log))


def assert_every_tick_that_reached_the_driver_is_logged(tmp_path: Path, log: Path,
                                                        ticks: Path) -> dict:
    """The safe stop came after the last write and left 0 V; the log, intact, has one row
    for each tick that reached the driver and nothing else; the summary counts them."""
    went = reached(ticks)
    assert went[-1] == -1 and -1 not in went[:-1]  # the safe stop, after every write
    assert probed(tmp_path)["last_written"] == [0.0]
    run = read_log(log)
    assert run.intact and run.problems() == [], run.problems()
    assert [round(t / PERIOD) for t in run.column("t")] == went[:-1]
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["ticks_run"] == len(went) - 1 and run.end["ticks_run"] == len(went) - 1
    assert run.end["exit_code"] == ExitCode.LOG
    return summary


@pytest.mark.parametrize("signum, state", [(signal.SIGKILL, "ended (killed by signal 9)"),
                                           (signal.SIGSTOP, "is stopped (SIGSTOP)")])
def test_a_companion_killed_or_stopped_mid_run_stops_it_within_its_bound(
        tmp_path, signum, state):
    """The companion SIGKILLed or SIGSTOPped in a realtime run: the loop sees its ring index
    stand still, stops safely (0 V) with exit 8 naming the companion's state, ends a stopped
    one, and writes the ticks the companion had not; at most stale_ms (100 ms: 20 ticks) of
    the loop's own ticks after the signal, whatever the machine's load (the wall time it takes,
    0.34-0.56 s, is bench/companion_watch.py's to measure)."""
    proc, log, ticks = start_run(tmp_path)
    with cleaned(proc, log):
        wait_for_ticks(ticks, 100, proc)
        os.kill(companions_of(str(log))[0], signum)
        at_signal = len(reached(ticks))
        _, err = proc.communicate(timeout=60)
        assert not companions_of(str(log))  # none left behind, the stopped one included
    assert proc.returncode == ExitCode.LOG, err
    after = len(reached(ticks)) - 1 - at_signal  # (the last entry: the safe stop)
    assert after <= 100 / 5 + 2, (after, err)
    assert f"the companion process {state}; no tick reached the run log, telemetry or " \
           "control channel for 100 ms" in err, err
    assert "the loop process wrote the end of the run log" in err
    assert_every_tick_that_reached_the_driver_is_logged(tmp_path, log, ticks)
    events = read_log(log).events
    assert [e["event"] for e in events] == ["log"] and state in events[0]["message"]


def test_an_8_s_run_with_its_companion_stopped_throughout_is_exit_8_not_0(tmp_path):
    """SIGSTOP of the companion as the first tick reaches the driver: the run stops at once
    (it ran 8 s and then waited silently ~14 s to end with exit 0 "completed")."""
    proc, log, ticks = start_run(tmp_path, duration="8")
    with cleaned(proc, log):
        wait_for_ticks(ticks, 1, proc)
        os.kill(companions_of(str(log))[0], signal.SIGSTOP)
        at_signal = len(reached(ticks))
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == ExitCode.LOG, err
    assert "the companion process is stopped (SIGSTOP)" in err, err
    after = len(reached(ticks)) - 1 - at_signal
    assert after <= 100 / 5 + 2, (after, err)  # not the 8 s run to its end
    assert_every_tick_that_reached_the_driver_is_logged(tmp_path, log, ticks)


def test_the_end_of_a_run_does_not_hide_a_companion_stopped_during_it(tmp_path):
    """With the watch's bound longer than the run, the companion SIGSTOPped mid-run: the run
    completes its 2 s, its end finds the companion stopped at once (no wait), ends it, writes
    the log's rest, and the run is exit 8, not 0."""
    proc, log, ticks = start_run(tmp_path, "--set", "run.companion.stale_ms=60000",
                                 duration="2")
    with cleaned(proc, log):
        wait_for_ticks(ticks, 50, proc)
        os.kill(companions_of(str(log))[0], signal.SIGSTOP)
        sent = time.monotonic()
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - sent
    assert proc.returncode == ExitCode.LOG, err
    message = "the companion process did not finish the run log: it is stopped (SIGSTOP)"
    assert message in err, err
    # the rest of the 2 s, and no wait at the end (end_wait is 5 s: 7 s or more)
    assert took < 2 + 4, (took, err)
    summary = assert_every_tick_that_reached_the_driver_is_logged(tmp_path, log, ticks)
    assert summary["exit_reason"] == "log" and summary["message"] == message
    run = read_log(log)
    assert run.end["message"] == message and run.events[-1]["message"] == message


def test_a_companion_that_exits_mid_run_stops_it_and_is_named_with_its_code(tmp_path):
    """SIGTERM of the companion alone: it closes the log as if the loop were lost and exits
    with 0 while the loop still runs. The run stops (exit 8, "exited with 0"), and the loop
    continues the log before the companion's loss note: every tick, once, intact."""
    proc, log, ticks = start_run(tmp_path)
    with cleaned(proc, log):
        wait_for_ticks(ticks, 100, proc)
        os.kill(companions_of(str(log))[0], signal.SIGTERM)
        at_signal = len(reached(ticks))
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == ExitCode.LOG, err
    assert "the companion process ended (exited with 0" in err, err
    after = len(reached(ticks)) - 1 - at_signal
    assert after <= 100 / 5 + 2, (after, err)  # within the watch's 100 ms of ticks
    assert_every_tick_that_reached_the_driver_is_logged(tmp_path, log, ticks)
    assert "loop_lost" not in [e["event"] for e in read_log(log).events]


def test_in_lockstep_a_stopped_companion_ends_the_wait_for_room_at_once(tmp_path):
    """Lockstep (no watch: the tick waits for the companion): SIGSTOP of the companion fills
    the ring, and the wait for room sees it stopped instead of waiting its 30 s; exit 8 naming
    it, and the loop writes the log's rest: every tick that reached the driver."""
    log, ticks = tmp_path / "run.rtlog", tmp_path / "ticks"
    fd = os.open(ticks, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        proc = probe(tmp_path, "run", STEP, *OFFLINE_ARGS, "--duration", "3600", "--log", log,
                     "--summary", tmp_path / "s.json", ticks_fd=fd, stdout=subprocess.PIPE,
                     stderr=subprocess.PIPE, text=True)
    finally:
        os.close(fd)
    with cleaned(proc, log):
        wait_for_ticks(ticks, 3000, proc)
        os.kill(companions_of(str(log))[0], signal.SIGSTOP)
        sent = time.monotonic()
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - sent
        assert not companions_of(str(log))
    assert proc.returncode == ExitCode.LOG, err
    assert "the companion process is stopped (SIGSTOP); the run log's ring filled up without " \
           "it" in err and took < 20.0, (took, err)  # not the wait's 30 s
    assert_every_tick_that_reached_the_driver_is_logged(tmp_path, log, ticks)


# ------------------------------------------------------------------ export of a killed run


def test_export_strict_of_a_sigkilled_default_run_says_killed_and_its_last_tick(tmp_path,
                                                                                capsys):
    """A default run (the daq driver and its emulator child, realtime) SIGKILLed: the
    companion closes the log as the loop's loss, whole; export says the run did not end by
    itself, with its last tick, and --strict is exit 8 (it was 0)."""
    log = tmp_path / "killed.rtlog"
    proc = subprocess.Popen([PYTHON, "-m", "rtloop.tools.cli", "run", str(STEP), "--duration", "60",
                             "--log", str(log), "--set", "telemetry.enabled=false"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    children: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while not log.exists() or log.stat().st_size < 20_000:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        children = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
                    .read_text().split()]
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        while (run := read_log(log)).end is None and time.monotonic() < deadline:
            time.sleep(0.05)
        # the emulator child and the companion end by themselves (the companion removes the
        # run's rings as it goes)
        while any(Path(f"/proc/{pid}").exists() for pid in children) \
                and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        proc.kill()
        proc.wait()
        for pid in children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert run.end["exit_reason"] == "loop_lost" and run.intact  # whole, and yet not ended
    last = round(run.data[-1, 0] / run.header["period"])
    capsys.readouterr()
    assert main(["export", str(log), "--csv", str(tmp_path / "k.csv")]) == 0
    assert main(["export", str(log), "--csv", str(tmp_path / "k.csv"), "--strict"]) \
        == ExitCode.LOG
    err = capsys.readouterr().err
    assert "the run did not end by itself: its loop process was killed or lost" in err, err
    assert f"its last tick {last} (t = " in err and "(--strict)" in err, err
    # a run that ended by itself passes --strict, a faulted one (safe-stopped) too
    assert main(["run", str(STEP), *OFFLINE_ARGS, "--duration", "1", "--log",
                 str(tmp_path / "fault.rtlog"), "--set", "joints.joint1.limits.speed=0.5"]) \
        == ExitCode.LIMIT
    assert main(["export", str(tmp_path / "fault.rtlog"), "--csv", str(tmp_path / "f.csv"),
                 "--strict"]) == 0


@pytest.mark.skipif(shutil.which("strace") is None, reason="strace is not installed")
def test_the_realtime_tick_watches_its_companion_without_a_system_call(tmp_path):
    """strace of a realtime run with the log on (the companion watched each tick): between
    ticks 300 and 400 the loop's thread makes no system call but the clock's sleep (and the
    allocator's memory calls, if any): the watch is memory reads alone."""
    traces = tmp_path / "trace"
    traces.mkdir()
    proc = probe(tmp_path, "run", STEP, *OFFLINE_ARGS, "--clock", "realtime", "--duration", "2.5",
                 "--log", tmp_path / "a.rtlog", "--set", 'run.overrun.policy="catch_up"',
                 mark="300:400",
                 wrap=["strace", "-ff", "-qq", "-o", str(traces / "t")],
                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    pid = probed(tmp_path)["pid"]
    lines = (traces / f"t.{pid}").read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if "rtloop-probe-mark/300" in line)
    last = next(i for i, line in enumerate(lines) if "rtloop-probe-mark/399" in line)
    calls = [line.split("(", 1)[0] for line in lines[first:last + 1]
             if "rtloop-probe-mark/" not in line]
    assert set(calls) <= MEMORY_SYSCALLS | {"clock_nanosleep"}, calls
    assert calls.count("clock_nanosleep") <= 100  # (one sleep a tick, at most)
    assert len(read_log(tmp_path / "a.rtlog").data) == 500
