"""The clocks: the deadline grid, the overrun policies under an injected slow tick, the
real-time set-up and its undoing (granted, refused, for real), lockstep reproducibility.

No wall-clock assertions: the realtime clock runs on a fake monotonic time source that moves
only when the clock sleeps or a test says a tick took long. The few tests that run the real
clock (as root) check what was granted, reported and given back, never how late a tick was.
"""

from __future__ import annotations

import errno
import gc
import io
import json
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from drivers.inprocess import InProcessDriver
from rtloop.config.schema import load_config
from rtloop.core.clock import LockstepClock, RealtimeClock, System, make_clock
from rtloop.core.loop import Loop
from rtloop.errors import ConfigError, ExitCode
from rtloop.runner.runlog import Recorder, read_log
from rtloop.settings.run_settings import OverrunSettings, RealtimeSettings
from rtloop.tools.cli import main
from runs import OFFLINE, OFFLINE_ARGS

ROOT = Path(__file__).resolve().parent.parent
STEP = ROOT / "configs" / "step.toml"
PERIOD_NS = 5_000_000
QUIET = RealtimeSettings(priority=0, cpu=-1, mlockall=False, gc_freeze=False,
                         cpu_dma_latency=False)


class FakeTime:
    """A monotonic ns time source that moves only by ``sleep`` (exactly as asked), by
    ``advance`` (a slow tick) and by ``step`` per read (a spin)."""

    def __init__(self, start: int = 7_000_000_000_123, step: int = 0) -> None:
        self.t, self.step = start, step
        self.sleeps: list[int] = []
        self.reads = 0

    def now(self) -> int:
        self.reads += 1
        if self.reads > 20_000_000:
            raise RuntimeError("the clock keeps reading a time that does not move")
        self.t += self.step
        return self.t

    def sleep(self, seconds: float) -> None:
        ns = round(seconds * 1e9)
        self.sleeps.append(ns)
        self.t += ns

    def advance(self, ns: int) -> None:
        self.t += ns


class FakeSystem(System):
    """The OS calls on a dict: each is granted unless its name is in ``refuse``."""

    def __init__(self, refuse: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.refuse = set(refuse)
        self.state = {"scheduler": (os.SCHED_OTHER, 0), "affinity": {0, 1},
                      "slack": 50_000, "mlocked": False,
                      "threads": {4242: (os.SCHED_OTHER, 0, frozenset({0, 1}))},
                      # other processes' threads: movable, pinned to cpu 1 alone, on cpu 0
                      "tasks": {7001: frozenset({0, 1}), 7002: frozenset({1}),
                                7003: frozenset({0})}}
        self.per_cpu_kthread = 7004  # sched_setaffinity: EINVAL
        self.dma: io.BytesIO | None = None

    def _gate(self, name: str) -> None:
        if name in self.refuse:
            if name == "dma":
                raise FileNotFoundError(errno.ENOENT, "No such file or directory")
            raise PermissionError(errno.EPERM, "Operation not permitted")

    def get_scheduler(self):
        return self.state["scheduler"]

    def set_scheduler(self, policy, priority):
        self._gate("scheduler")
        self.state["scheduler"] = (policy, priority)

    def get_affinity(self):
        return set(self.state["affinity"])

    def set_affinity(self, cpus):
        self._gate("affinity")
        self.state["affinity"] = set(cpus)

    def other_threads(self):
        return sorted(self.state["threads"])

    def get_thread(self, tid):
        policy, priority, cpus = self.state["threads"][tid]
        return policy, priority, set(cpus)

    def set_thread(self, tid, policy, priority, cpus):
        self._gate("threads")
        self.state["threads"] = {**self.state["threads"], tid: (policy, priority,
                                                                frozenset(cpus))}

    def foreign_tasks(self):
        return [*sorted(self.state["tasks"]), self.per_cpu_kthread, 7005]  # 7005: ended

    def get_task_affinity(self, tid):
        if tid == self.per_cpu_kthread:
            return {0, 1}
        if tid not in self.state["tasks"]:
            raise ProcessLookupError(errno.ESRCH, "No such process")
        return set(self.state["tasks"][tid])

    def set_task_affinity(self, tid, cpus):
        if tid == self.per_cpu_kthread:
            raise OSError(errno.EINVAL, "Invalid argument")
        self._gate("tasks")
        self.state["tasks"] = {**self.state["tasks"], tid: frozenset(cpus)}

    def mlockall(self):
        self._gate("mlockall")
        self.state["mlocked"] = True

    def munlockall(self):
        self.state["mlocked"] = False

    def get_timer_slack(self):
        return self.state["slack"]

    def set_timer_slack(self, ns):
        self._gate("slack")
        self.state["slack"] = ns

    def hold_dma_latency(self):
        self._gate("dma")
        self.dma = io.BytesIO()
        self.dma.write(b"\0\0\0\0")
        return self.dma


class SlowDriver(InProcessDriver):
    """The in-process plant, whose n-th ``write`` (from 0) takes ``slow[n]`` ns of fake time
    (the n-th write is tick n until a tick is skipped)."""

    def __init__(self, config, fake: FakeTime, slow: dict[int, int]) -> None:
        super().__init__(config.driver, config)
        self.fake, self.slow = fake, slow
        self.safe_stops = 0

    def write(self, voltages):
        tick = self.ticks
        super().write(voltages)
        self.fake.advance(self.slow.get(tick, 0))

    def safe_stop(self):
        super().safe_stop()
        self.safe_stops += 1


def realtime_run(tmp_path, policy="skip", slow=None, duration=1.0, consecutive=3, total=0,
                 settings=QUIET, system=None, step=0):
    """A realtime run of configs/step.toml on fake time; returns (result, loop, log, fake)."""
    config = load_config(STEP, [*OFFLINE, f"run.duration={duration}"])
    fake = FakeTime(step=step)
    messages: list[str] = []
    clock = make_clock("realtime", config.run.period, settings,
                       OverrunSettings(policy, consecutive, total), now=fake.now,
                       sleep=fake.sleep, system=system or FakeSystem(),
                       report=messages.append)
    driver = SlowDriver(config, fake, slow or {})
    loop = Loop(config, driver, clock)
    log_path = tmp_path / f"{policy}.rtlog"
    loop.recorder = Recorder(log_path, {"format": "rtloop-log", "version": 1,
                                        "columns": loop.columns})
    loop.recorder.open()
    result = loop.run()
    loop.messages = messages
    return result, loop, read_log(log_path), fake


def ticks_run(log) -> list[int]:
    return [round(t / 0.005) for t in log.column("t")]


# ---------------------------------------------------------------------------- the grid


@pytest.mark.parametrize("intended", [Fraction(1, 200), Fraction(1, 3000), Fraction(1, 60),
                                      Fraction(1, 7), Fraction("0.0049999"),
                                      Fraction("0.0070001")])
def test_deadline_grid_does_not_drift(intended):
    period = float(intended)  # what the config holds
    clock = RealtimeClock(period, QUIET, system=FakeSystem(), now=FakeTime(start=0).now)
    clock.start()
    exact = intended * 10**9  # ns
    for k in (1, 2, 3, 999_999, 10**6, 10**8, 10**10, 10**12):
        assert clock.deadline(k) == int(k * exact), k  # the floor of the exact grid, always
    deadlines = np.array([clock.deadline(k) for k in range(10**6 + 1)], dtype=np.int64)
    steps = np.diff(deadlines)
    assert set(steps.tolist()) <= {int(exact), int(exact) + 1}  # never a longer gap
    assert deadlines[-1] == int(10**6 * exact)


def test_clock_wakes_exactly_on_the_grid_for_a_hundred_thousand_ticks():
    fake = FakeTime()
    clock = RealtimeClock(1 / 60, QUIET, system=FakeSystem(), now=fake.now, sleep=fake.sleep)
    clock.start()
    k = 0
    while k < 100_000:
        assert clock.wait(k) == 0
        assert fake.t == clock.deadline(k)
        k = clock.next_tick(k)
    assert fake.t - clock.start_ns == 99_999 * 50_000_000 // 3  # 1/60 s is 50000000/3 ns
    assert clock.timing.overruns == 0 and clock.timing.lateness.max == 0
    assert abs(clock.timing.period.mean - 1e9 / 60) < 1e-3


def test_busy_wait_only_under_sched_fifo():
    fake = FakeTime(step=1_000)  # each read of the clock takes 1 us
    spin = RealtimeSettings(priority=80, cpu=-1, mlockall=False, gc_freeze=False,
                            cpu_dma_latency=False, busy_wait_us=250.0)
    clock = RealtimeClock(0.005, spin, system=FakeSystem(), now=fake.now, sleep=fake.sleep)
    clock.start()
    fake.sleeps.clear()
    before = fake.reads
    for k in range(1, 4):
        lateness = clock.wait(k)
        assert 0 <= lateness < 1_000
    assert clock.busy_wait_ns == 250_000
    assert all(4_740_000 < s <= 4_750_000 for s in fake.sleeps)  # sleeps to deadline - 250 us
    assert fake.reads - before > 3 * 240  # and spins the rest, one read per us

    refused = RealtimeClock(0.005, spin, system=FakeSystem(refuse=("scheduler",)),
                            now=fake.now, sleep=fake.sleep, report=lambda m: None)
    refused.start()
    assert refused.busy_wait_ns == 0
    fake.sleeps.clear()
    refused.wait(1)
    assert fake.sleeps and fake.sleeps[0] > 4_990_000  # sleeps all the way


# ---------------------------------------------------------------------------- overrun policies


def test_on_time_run_has_every_tick_and_no_overrun(tmp_path):
    result, loop, log, _ = realtime_run(tmp_path)
    assert result.exit_code == ExitCode.OK
    assert ticks_run(log) == list(range(200))
    timing = loop.timing
    assert (timing.overruns, timing.missed, timing.lateness.max) == (0, 0, 0)
    assert timing.period.mean == PERIOD_NS and timing.period.std == 0.0
    assert log.end["timing"]["ticks"] == 200  # kept in the run log's closing map


def test_skip_keeps_the_phase_and_counts_the_missed_ticks(tmp_path):
    # Tick 10 starts at 50 ms and ends at 62.5 ms: 55 and 60 ms have passed.
    result, loop, log, _ = realtime_run(tmp_path, "skip", {10: 12_500_000})
    assert result.exit_code == ExitCode.OK
    assert ticks_run(log) == [k for k in range(200) if k not in (11, 12)]
    timing = loop.timing
    assert (timing.overruns, timing.missed, timing.first_overrun_tick) == (1, 2, 10)
    assert timing.lateness.max == 0  # tick 13 is on its grid point: the phase is kept
    assert result.summary["timing"]["missed"] == 2


def test_catch_up_runs_the_late_ticks_back_to_back(tmp_path):
    result, loop, log, _ = realtime_run(tmp_path, "catch_up", {10: 12_500_000})
    assert result.exit_code == ExitCode.OK
    assert ticks_run(log) == list(range(200))
    timing = loop.timing
    # tick 11 starts at 62.5 ms (7.5 ms late) and ends after 60 ms: a second overrun; tick 12
    # (2.5 ms late) ends before 65 ms, and tick 13 is on time again.
    assert (timing.overruns, timing.missed) == (2, 0)
    assert timing.lateness.max == 7_500_000
    assert timing.lateness.count == 200 and timing.lateness.percentiles((0.98,)) == [0]


def test_trip_stops_safely_after_consecutive_overruns(tmp_path):
    slow = {k: 6_000_000 for k in range(10, 200)}  # every tick from 10 on takes 6 ms
    result, loop, log, _ = realtime_run(tmp_path, "trip", slow, consecutive=3)
    assert result.exit_code == ExitCode.OVERRUN == 7
    assert "overrun" in result.message and "3 overruns in a row" in result.message
    assert ticks_run(log) == list(range(11)) + [12, 14]  # skips while it counts
    assert loop.driver.safe_stops == 1 and loop.last_written == [0.0]
    assert any(e.get("event") == "overrun" for e in log.events)
    assert log.end["exit_code"] == 7


def test_trip_stops_after_a_total_of_scattered_overruns(tmp_path):
    # the 50th write is tick 51: tick 11 was skipped
    result, loop, _, _ = realtime_run(tmp_path, "trip", {10: 7_000_000, 50: 7_000_000},
                                      consecutive=3, total=2)
    assert result.exit_code == ExitCode.OVERRUN
    assert "2 in all (limit 2)" in result.message
    assert (loop.timing.first_overrun_tick, loop.timing.last_overrun_tick) == (10, 51)


def test_skip_never_trips_however_slow(tmp_path):
    slow = {k: 6_000_000 for k in range(10, 200)}
    result, loop, log, _ = realtime_run(tmp_path, "skip", slow)
    assert result.exit_code == ExitCode.OK
    ran = ticks_run(log)
    assert ran == list(range(11)) + list(range(12, 200, 2))
    assert loop.timing.overruns == len(ran) - 10 and loop.timing.missed == loop.timing.overruns


def test_a_tick_ending_on_the_next_deadline_is_not_an_overrun(tmp_path):
    result, loop, log, _ = realtime_run(tmp_path, "trip", {10: PERIOD_NS}, consecutive=1)
    assert result.exit_code == ExitCode.OK
    assert loop.timing.overruns == 0 and len(log.data) == 200


# ---------------------------------------------------------------------------- set-up


ALL_ON = RealtimeSettings(priority=80, cpu=1, mlockall=True, gc_freeze=True,
                          cpu_dma_latency=True, busy_wait_us=250.0)


def test_refused_privileges_are_reported_once_and_the_run_goes_on(tmp_path):
    system = FakeSystem(refuse=("scheduler", "affinity", "mlockall", "slack", "dma"))
    was_enabled = gc.isenabled()
    result, loop, log, _ = realtime_run(tmp_path, settings=ALL_ON, system=system)
    assert result.exit_code == ExitCode.OK and len(log.data) == 200
    refused = ["cpu 1 affinity", "SCHED_FIFO 80", "mlockall", "cpu_dma_latency 0",
               "timer slack 1 ns"]
    assert len(loop.messages) == len(refused)  # once each, not once a tick
    for name, message in zip(refused, loop.messages):
        assert message.startswith(f"realtime: {name} refused")
    assert "Operation not permitted" in loop.messages[1]
    assert "No such file or directory" in loop.messages[3]
    setup = result.summary["timing"]["realtime"]
    assert list(setup["refused"]) == refused and setup["granted"] == ["gc frozen"]
    assert loop.clock.busy_wait_ns == 0 and setup["busy_wait_us"] == 0.0
    assert system.state == FakeSystem().state  # nothing changed, nothing to undo
    assert gc.isenabled() == was_enabled and gc.get_freeze_count() == 0


def test_everything_granted_is_undone_at_stop(tmp_path):
    system = FakeSystem()
    was_enabled = gc.isenabled()
    result, loop, _, _ = realtime_run(tmp_path, settings=ALL_ON, system=system,
                                      duration=0.05, step=1_000)  # spins: time must move
    assert result.exit_code == ExitCode.OK and loop.messages == []
    assert result.summary["timing"]["realtime"]["granted"] == [
        "cpu 1 affinity", "SCHED_FIFO 80", "other threads at SCHED_FIFO 79", "mlockall",
        "cpu_dma_latency 0", "timer slack 1 ns", "gc frozen"]
    assert system.state == FakeSystem().state
    assert system.dma is not None and system.dma.closed
    assert gc.isenabled() == was_enabled and gc.get_freeze_count() == 0


def test_a_failing_undo_is_reported_not_raised():
    system = FakeSystem()
    messages: list[str] = []
    clock = RealtimeClock(0.005, ALL_ON, system=system, now=FakeTime().now,
                          sleep=FakeTime().sleep, report=messages.append)
    clock.start()
    system.refuse.add("scheduler")  # giving SCHED_FIFO back fails
    clock.stop()
    assert len(messages) == 1 and "could not undo SCHED_FIFO 80" in messages[0]
    assert system.state["mlocked"] is False and system.state["affinity"] == {0, 1}
    assert gc.get_freeze_count() == 0


def test_isolate_moves_the_other_processes_threads_off_the_cpu_and_gives_them_back():
    system = FakeSystem()
    clock = RealtimeClock(0.005, replace(ALL_ON, isolate=True), system=system,
                          now=FakeTime().now, sleep=FakeTime().sleep)
    clock.start()
    assert "other processes off cpu 1" in clock.timing.setup["granted"]
    assert system.state["tasks"] == {7001: {0}, 7002: {1}, 7003: {0}}  # 7002: pinned there
    clock.stop()
    assert system.state == FakeSystem().state
    for settings in (replace(ALL_ON, isolate=True, cpu=-1), ALL_ON):  # no cpu; not asked
        clock = RealtimeClock(0.005, settings, system=system, now=FakeTime().now,
                              sleep=FakeTime().sleep)
        clock.start()
        assert system.state["tasks"] == FakeSystem().state["tasks"]
        clock.stop()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
@pytest.mark.realtime
def test_isolate_moves_a_real_other_process_and_leaves_this_ones_children():
    """A process of someone else (double-forked: its parent is not this process) leaves the
    loop's CPU for the run and gets it back; this process's own child (as the emulator child
    is) is left where it placed itself."""
    cpu = max(os.sched_getaffinity(0))
    sleep = [sys.executable, "-c", "import time; time.sleep(60)"]
    child = subprocess.Popen(sleep)
    launcher = subprocess.run(
        [sys.executable, "-c", "import subprocess, sys; "
         f"print(subprocess.Popen({sleep!r}, start_new_session=True, stdin=subprocess.DEVNULL, "
         "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).pid)"],  # else run() waits 60 s
        capture_output=True, text=True, check=True)
    foreign = int(launcher.stdout)
    try:
        before, ours = os.sched_getaffinity(foreign), os.sched_getaffinity(child.pid)
        assert cpu in before and cpu in ours
        clock = RealtimeClock(0.005, RealtimeSettings(priority=0, cpu=cpu, mlockall=False,
                                                      cpu_dma_latency=False, gc_freeze=False,
                                                      isolate=True))
        clock.start()
        try:
            assert os.sched_getaffinity(foreign) == before - {cpu}
            assert os.sched_getaffinity(child.pid) == ours
        finally:
            clock.stop()
        assert os.sched_getaffinity(foreign) == before
    finally:
        os.kill(foreign, signal.SIGKILL)
        child.kill()
        child.wait()


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to ask for SCHED_FIFO for real")
@pytest.mark.realtime
def test_real_set_up_is_granted_and_undone():
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
              os.sched_getaffinity(0), System().get_timer_slack(), gc.isenabled())
    cpu = min(os.sched_getaffinity(0))
    settings = RealtimeSettings(priority=10, cpu=cpu, busy_wait_us=100.0)
    messages: list[str] = []
    # catch_up: all 10 ticks run whatever the machine does (skip could skip one)
    clock = RealtimeClock(0.001, settings, OverrunSettings("catch_up"), report=messages.append)
    clock.start()
    try:
        during = os.sched_getscheduler(0), gc.isenabled(), os.sched_getaffinity(0)
        k = 0
        while k < 10:
            clock.wait(k)
            k = clock.next_tick(k)
    finally:
        clock.stop()
    setup = clock.timing.setup
    steps = {f"cpu {cpu} affinity", "SCHED_FIFO 10", "mlockall", "cpu_dma_latency 0",
             "timer slack 1 ns", "gc frozen"}
    if "SCHED_FIFO 10" in setup["granted"]:  # then pytest's other threads go below it
        steps.add("other threads at SCHED_FIFO 9")
    assert set(setup["granted"]) | set(setup["refused"]) == steps
    if "SCHED_FIFO 10" in setup["granted"]:
        assert during[0] == os.SCHED_FIFO and clock.busy_wait_ns == 100_000
    assert during[1] is False and during[2] == {cpu}
    after = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
             os.sched_getaffinity(0), System().get_timer_slack(), gc.isenabled())
    assert after == before and gc.get_freeze_count() == 0
    assert clock.timing.ticks == 10


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root and setpriv (util-linux) to drop the capabilities")
@pytest.mark.realtime
def test_cli_without_capabilities_degrades_gracefully(tmp_path):
    summary = tmp_path / "summary.json"
    proc = subprocess.run(
        ["setpriv", "--bounding-set", "-all", "--inh-caps", "-all", sys.executable, "-m",
         "rtloop", "run", str(STEP), *OFFLINE_ARGS, "--clock", "realtime", "--duration", "0.05",
         "--no-log", "--summary", str(summary), "--set", "run.realtime.cpu=0",
         "--set", "run.overrun.policy=catch_up"],  # all 10 ticks run, however loaded
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    refused = json.loads(summary.read_text())["timing"]["realtime"]["refused"]
    # root without CAP_SYS_NICE (RLIMIT_RTPRIO 0) and CAP_IPC_LOCK (RLIMIT_MEMLOCK ~8 MB)
    assert "SCHED_FIFO 80" in refused
    for name in refused:
        assert proc.stderr.count(f"realtime: {name} refused") == 1
    assert proc.stdout.count("real-time set-up:") == 1 and "refused: SCHED_FIFO 80" in proc.stdout
    assert "10 ticks" in proc.stdout


# ---------------------------------------------------------------------------- lockstep, CLI


def lockstep_log(tmp_path, name, seed):
    log = tmp_path / f"{name}.rtlog"
    code = main(["run", str(STEP), *OFFLINE_ARGS, "--duration", "2", "--log", str(log),
                 "--set", f"run.seed={seed}"])
    assert code == 0
    return read_log(log)


def test_lockstep_is_bit_for_bit_reproducible(tmp_path):
    first, again = lockstep_log(tmp_path, "a", 3), lockstep_log(tmp_path, "b", 3)
    other = lockstep_log(tmp_path, "c", 4)
    assert first.data.shape == (400, len(first.columns))
    assert first.data.tobytes() == again.data.tobytes() and first.events == again.events
    assert first.data.tobytes() != other.data.tobytes()  # the seed reaches the sensors
    assert np.array_equal(first.column("t"), np.arange(400) * 0.005)


def test_lockstep_clock_is_virtual_time():
    clock = make_clock("lockstep", 0.005, ALL_ON)
    assert isinstance(clock, LockstepClock)
    clock.start()
    for k in range(3):
        assert clock.wait(k) == 0 and clock.next_tick(k) == k + 1
    clock.stop()
    assert clock.timing.period.mean == PERIOD_NS and clock.timing.setup == {}
    assert gc.isenabled()  # the realtime settings do not touch a lockstep run


@pytest.mark.realtime
def test_cli_prints_and_keeps_the_timing(tmp_path, capsys):
    log, summary = tmp_path / "run.rtlog", tmp_path / "summary.json"
    assert main(["run", str(STEP), *OFFLINE_ARGS, "--duration", "0.5", "--log", str(log),
                 "--summary", str(summary)]) == 0
    out = capsys.readouterr().out
    # virtual time: no lateness, and the compute time is not shown as a deadline
    assert "compute per tick (wall clock; lockstep has no deadlines): p50" in out
    assert "lateness" not in out
    timing = json.loads(summary.read_text())["timing"]
    assert timing["ticks"] == 100 and timing["tick_us"]["max"] > 0
    assert read_log(log).end["timing"]["ticks"] == 100


@pytest.mark.skipif(os.geteuid() != 0, reason="a realtime run as root asks for SCHED_FIFO")
def test_cli_realtime_run_prints_lateness_and_overruns(tmp_path, capsys):
    summary = tmp_path / "summary.json"
    assert main(["run", str(STEP), *OFFLINE_ARGS,
                 "--clock", "realtime", "--duration", "0.05", "--no-log",
                 "--summary", str(summary), "--set", "run.realtime.mlockall=false",
                 "--set", "run.overrun.policy=catch_up"]) == 0  # all 10 ticks run
    out = capsys.readouterr().out
    assert "wake-up lateness p50" in out and "overruns" in out and "real-time set-up" in out
    timing = json.loads(summary.read_text())["timing"]
    assert timing["ticks"] == 10 and timing["overrun_policy"] == "catch_up"
    assert os.sched_getscheduler(0) == os.SCHED_OTHER and gc.isenabled()


def test_loop_exposes_live_timing_for_telemetry():
    config = load_config(STEP, [*OFFLINE, "run.duration=0.1"])
    from drivers import make_driver

    loop = Loop(config, make_driver(config), make_clock("lockstep", config.run.period))
    loop.run()
    live = loop.timing.live()
    assert live["ticks"] == 20 and live["overruns"] == 0 and live["tick_p99_us"] > 0


# ---------------------------------------------------------------------------- config


def test_realtime_and_overrun_settings_from_the_config():
    run = load_config(STEP, OFFLINE).run
    assert run.realtime == RealtimeSettings() and run.overrun == OverrunSettings()
    run = load_config(STEP, [*OFFLINE, "run.realtime.priority=50", "run.realtime.cpu=1",
                             "run.overrun.policy=trip", "run.overrun.total=5"]).run
    assert (run.realtime.priority, run.realtime.cpu) == (50, 1)
    assert run.overrun == OverrunSettings("trip", 3, 5)


@pytest.mark.parametrize("override, key, problem", [
    ("run.realtime.prio=50", "run.realtime.prio", "unknown key (did you mean 'priority'?)"),
    ("run.realtime.priority=100", "run.realtime.priority", "must be <= 99"),
    ("run.realtime.busy_wait_us=5000", "run.realtime.busy_wait_us", "must be less than"),
    ("run.overrun.policy=drop", "run.overrun.policy", "must be one of"),
    ("run.overrun.consecutive=0", "run.overrun.consecutive", "must be >= 1"),
])
def test_bad_timing_settings_name_the_key(override, key, problem):
    with pytest.raises(ConfigError) as info:
        load_config(STEP, [*OFFLINE, override])
    assert info.value.key == key and problem in info.value.problem


# ---------------------------------------------------------------------------- bench/jitter.py


def load_bench():
    import importlib.util

    spec = importlib.util.spec_from_file_location("jitter", ROOT / "bench" / "jitter.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cyclictest_histogram_percentiles():
    jitter = load_bench()
    histogram = {20: 500, 30: 490, 90: 9}  # and one cycle beyond the histogram
    figures = jitter.histogram_percentiles(histogram, cycles=1000, maximum=2500)
    assert figures == {"p50": 20.0, "p99": 30.0, "p999": 90.0, "p9999": 2500.0, "max": 2500.0}
    assert jitter.histogram_percentiles({5: 1}, 2, 700)["p99"] == 700.0  # rank in the overflow


def test_bench_says_what_to_install_when_the_tools_are_missing(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "jitter.py"), "--seconds", "1"],
                          capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PATH": str(tmp_path)})
    assert proc.returncode == 2
    assert "apt-get install -y rt-tests stress-ng" in proc.stderr


def test_rtloop_bench_runs_the_checkout_script(capfd):
    assert main(["bench", "jitter", "--help"]) == 0
    assert "cyclictest" in capfd.readouterr().out
    assert main(["bench", "no_such_bench"]) == ExitCode.CONFIG
    assert "there are: " in capfd.readouterr().err
