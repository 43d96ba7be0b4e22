"""Where a realtime run puts its threads and its emulator child. The loop's process's other
threads (a driver's ZeroMQ I/O thread) on the loop's CPU at SCHED_FIFO one below it, given back
at stop. The emulator child: SCHED_FIFO below the loop (or what
``[run.realtime] emulator_priority`` says) on the loop's CPU (or, ``emulator_cpu = "other"``,
on the others), every thread of
it (ZeroMQ's I/O threads start after the placement and inherit it). Read back from
/proc/PID/task/*/stat and sched_getaffinity; needs root for SCHED_FIFO."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest
from test_scheduler import ALL_ON, FakeSystem, FakeTime

from rtloop.config.schema import load_config
from rtloop.core.clock import RealtimeClock
from rtloop.settings.run_settings import OverrunSettings, RealtimeSettings
from rtloop.system.launch import EmulatorProcess
from rtloop.system.process import online_cpus

# real SCHED_FIFO placements of realtime emulator children and threads
pytestmark = pytest.mark.realtime

ROOT = Path(__file__).resolve().parent.parent
STEP = ROOT / "configs" / "step.toml"
CPUS = os.sched_getaffinity(0)

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root")


def policies(pid: int) -> set[tuple[int, int]]:
    """(policy, rt_priority) of every thread of ``pid`` (fields 41 and 40 of stat)."""
    out = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        out.add((int(fields[38]), int(fields[37])))
    return out


def zmq_threads(pid: int) -> list[int]:
    return [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()
            if (t / "comm").read_text().startswith("ZMQ")]


def start(*overrides: str) -> EmulatorProcess:
    """The emulator child (a context manager that starts it) of a realtime config."""
    raw = load_config(STEP, ['run.clock="realtime"', *overrides]).raw
    return EmulatorProcess(raw, args=["--endpoint", "tcp://127.0.0.1:*"])


def test_the_default_is_one_below_the_loop():
    assert RealtimeSettings(priority=80).emulator_fifo == 79
    assert RealtimeSettings(priority=0).emulator_fifo == 0
    assert RealtimeSettings(priority=80, emulator_priority=0).emulator_fifo == 0
    assert RealtimeSettings(priority=80, emulator_priority=30).emulator_fifo == 30


@needs_root
@pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs")
@pytest.mark.parametrize("where", ["same", "other", None])
def test_emulator_runs_fifo_below_the_loop_on_its_cpu_or_the_others(where):
    """By default (``emulator_cpu = "same"``) on the loop's CPU: while the loop waits in an
    exchange the emulator has that CPU, and no exchange waits on another vCPU (bench/README.md,
    the read stalls); ``"other"``: on the CPUs other than the loop's."""
    cpu = max(CPUS)
    choice = [] if where is None else [f'run.realtime.emulator_cpu="{where}"']
    expected = CPUS - {cpu} if where == "other" else {cpu}
    with start("run.realtime.priority=60", f"run.realtime.cpu={cpu}", *choice) as child:
        pid = child.process.pid
        assert os.sched_getaffinity(pid) == expected
        threads = zmq_threads(pid)
        assert threads, "ZeroMQ's I/O thread"
        for tid in [pid, *threads]:
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == 59
            assert os.sched_getaffinity(tid) == expected


@pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs")
def test_other_means_the_other_cpus_even_when_the_parent_pinned_itself_first():
    """The child inherits its parent's mask: a loop already pinned to its CPU once left the
    emulator nothing to move to ("the others" of {cpu} alone), and it stayed on the loop's."""
    cpu = max(CPUS)
    os.sched_setaffinity(0, {cpu})
    try:
        with start("run.realtime.emulator_priority=0", f"run.realtime.cpu={cpu}",
                   'run.realtime.emulator_cpu="other"') as child:
            assert os.sched_getaffinity(child.process.pid) == online_cpus() - {cpu}
    finally:
        os.sched_setaffinity(0, CPUS)


def test_the_online_cpus_are_read_as_the_kernel_writes_them(tmp_path):
    online = tmp_path / "online"
    online.write_text("0-3,6,8-9\n")
    assert online_cpus(str(online)) == {0, 1, 2, 3, 6, 8, 9}
    online.write_text("garbage")
    assert online_cpus(str(online)) == os.sched_getaffinity(0)  # unreadable: this mask
    assert online_cpus(str(tmp_path / "absent")) == os.sched_getaffinity(0)


@needs_root
def test_emulator_priority_zero_and_no_cpu_leave_it_as_it_was():
    with start("run.realtime.emulator_priority=0", "run.realtime.cpu=-1") as child:
        pid = child.process.pid
        assert policies(pid) == {(os.SCHED_OTHER, 0)}
        assert os.sched_getaffinity(pid) == CPUS


def test_lockstep_emulator_stays_at_normal_priority():
    raw = load_config(STEP, ['run.clock="lockstep"', "run.realtime.cpu=0"]).raw
    with EmulatorProcess(raw, args=["--endpoint", "tcp://127.0.0.1:*"]) as child:
        assert policies(child.process.pid) == {(os.SCHED_OTHER, 0)}


# ------------------------------------------------------------ the loop process's other threads


def test_the_loops_other_threads_are_placed_and_given_back():
    system = FakeSystem()
    system.state["threads"][4243] = (os.SCHED_OTHER, 0, frozenset({0, 1}))
    before = dict(system.state["threads"])
    clock = RealtimeClock(0.005, ALL_ON, system=system, now=FakeTime(step=1000).now,
                          sleep=FakeTime().sleep, report=lambda _: None)
    clock.start()
    assert set(system.state["threads"].values()) == {(os.SCHED_FIFO, 79, frozenset({1}))}
    real_set = system.set_thread

    def ended(tid, *state):  # thread 4243 ends during the run: giving it back finds nobody
        if tid == 4243:
            raise ProcessLookupError(3, "No such process")
        real_set(tid, *state)
    system.set_thread = ended
    messages: list[str] = []
    clock.report = messages.append
    clock.stop()
    assert messages == []
    del system.state["threads"][4243]
    assert system.state["threads"] == {4242: before[4242]}


def test_a_refused_thread_placement_gives_back_what_it_had_placed():
    system = FakeSystem()
    system.state["threads"][4243] = (os.SCHED_OTHER, 0, frozenset({0, 1}))
    before = dict(system.state["threads"])
    calls = []
    real_set = system.set_thread

    def second_refused(tid, *state):
        calls.append(tid)
        if len(calls) == 2:
            raise PermissionError(1, "Operation not permitted")
        real_set(tid, *state)
    system.set_thread = second_refused
    messages: list[str] = []
    clock = RealtimeClock(0.005, ALL_ON, system=system, now=FakeTime().now,
                          sleep=FakeTime().sleep, report=messages.append)
    clock.start()
    assert system.state["threads"] == before  # the first was put back at once
    assert any("other threads at SCHED_FIFO 79 refused" in m for m in messages)
    clock.stop()
    assert system.state["threads"] == before


@needs_root
def test_a_real_thread_runs_below_the_loop_on_its_cpu_and_is_given_back():
    cpu = min(CPUS)
    stop = threading.Event()
    thread = threading.Thread(target=stop.wait)
    thread.start()
    tid = thread.native_id
    try:
        before = os.sched_getscheduler(tid), os.sched_getaffinity(tid)
        clock = RealtimeClock(0.001, RealtimeSettings(priority=10, cpu=cpu, mlockall=False),
                              OverrunSettings("catch_up"), report=lambda _: None)
        clock.start()
        try:
            during = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority,
                      os.sched_getaffinity(tid))
        finally:
            clock.stop()
        assert during == (os.SCHED_FIFO, 9, {cpu})
        assert (os.sched_getscheduler(tid), os.sched_getaffinity(tid)) == before
    finally:
        stop.set()
        thread.join()
