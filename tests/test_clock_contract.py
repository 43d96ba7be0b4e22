"""The clock module's contract, field by field (what mutation testing found unasserted):

- a :class:`StallProbe` driven through a scripted run on fake /proc files and rusage, every
  record compared whole (window, per-CPU busy/IRQ/steal, cause), the baseline each stall takes;
- :func:`classify` over a table at each boundary;
- the real :class:`System` wrappers on this machine, each on a thread the test starts (timer
  slack, scheduler, affinity, rusage, the /proc probes, libc errors), which ends with the test,
  so nothing of the test process is left changed;
- the realtime clock's set-up on a fake system, every call in order with its arguments, and its
  undoing; the overrun arithmetic at grid points; the isolate file round trip.

No wall-clock assertions: fake time everywhere but the System wrappers, which assert no times.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import subprocess
import threading
from dataclasses import replace
from pathlib import Path

import pytest
from test_scheduler import FakeSystem, FakeTime
from test_stalls import FakeProc

from rtloop.core import clock as clock_module
from rtloop.core.clock import (
    MAX_ISOLATED_BYTES,
    USER_HZ,
    LockstepClock,
    RealtimeClock,
    StallProbe,
    System,
    _cpu_times,
    classify,
    give_back,
    give_back_isolated,
    isolate_cpu,
    write_isolated,
)
from rtloop.core.timing import TimingStats
from rtloop.errors import FaultError
from rtloop.settings.run_settings import OverrunSettings, RealtimeSettings

QUIET = RealtimeSettings(priority=0, cpu=-1, mlockall=False, gc_freeze=False,
                         cpu_dma_latency=False)
P = 5_000_000  # ns
THRESHOLD = 1_000_000  # ns
T0 = 3_000_001  # tick 0 is due here; its before-sleep reads happen 3 ms earlier, at 1 ns


def ms(ticks: int) -> float:
    """``ticks`` USER_HZ ticks of /proc/stat in ms, as the probe reports them."""
    return ticks * 1e3 / USER_HZ


# ------------------------------------------------------------------ the stall probe


class ScriptedProc(System):
    """/proc/thread-self/schedstat, /proc/stat and getrusage from counters a script moves;
    ``empty`` names files whose next reads return nothing; a byte that is not ASCII in
    /proc/stat's last line (as a garbled line would be)."""

    def __init__(self) -> None:
        super().__init__()
        self.t = 0
        self.run_ns = self.wait_ns = 0
        self.usage = {"minflt": 0, "majflt": 0, "nvcsw": 0, "nivcsw": 0}
        cols = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
        self.cpus = {name: dict.fromkeys(cols, 0) for name in ("cpu0", "cpu1")}
        self.empty: set[str] = set()
        self.paths: dict[int, str] = {}
        self.closed: list[int] = []

    def now(self) -> int:
        return self.t

    def rusage_buffer(self):
        return [0] * 18

    def thread_rusage(self, out) -> None:
        u = self.usage
        out[8], out[9], out[16], out[17] = u["minflt"], u["majflt"], u["nvcsw"], u["nivcsw"]

    def open_probe(self, path: str) -> int:
        fd = 40 + len(self.paths)
        self.paths[fd] = path
        return fd

    def close_probe(self, fd: int) -> None:
        self.closed.append(fd)

    def read_probe(self, fd: int, buffer: bytearray) -> int:
        path = self.paths[fd]
        if path in self.empty:
            return 0
        if path.endswith("schedstat"):
            data = f"{self.run_ns} {self.wait_ns} 12\n".encode()
        else:
            lines = ["cpu  9 9 9 9 9 9 9 9 0 0"]
            lines += [f"{name} {' '.join(map(str, c.values()))} 0 0"
                      for name, c in self.cpus.items()]
            data = ("\n".join(lines) + "\nintr 5 6\n").encode() + b"btime \xe9\n"
        buffer[:len(data)] = data
        return len(data)


DEFAULT = (10_000, 20_000, 10_000, 1_000)


def scripted_run() -> tuple[StallProbe, ScriptedProc, dict[int, tuple[int, ...]]]:
    """47 ticks of a 5 ms loop, threshold 1 ms, a baseline every 20 ticks, 6 slots:

    - tick 5 wakes 2 ms late: the thread waited 1.5 ms on the run queue and was switched out;
      cpu1 was busy, took IRQs and had steal time meanwhile;
    - tick 7 wakes exactly 1 ms late, tick 7 computes exactly 1 ms: neither is a stall;
    - tick 9 computes 1.1 ms, most in publish, faulting 2 pages in (found at tick 10);
    - tick 19 computes 1.5 ms in control, one major fault (found at tick 20: the baseline of
      tick 20 is after it, that of tick 0 is taken); a CPU comes online (cpu2) after it;
    - tick 21 wakes 1.2 ms late, nothing else (the baseline of tick 20);
    - tick 41 wakes 3 ms late after 0.6 ms on the run queue, cpu1 stolen (baseline of 40);
    - tick 46, the last, wakes 5 ms late after a tick of 999.5 us: no after-reads follow it.
    Every sleep is a voluntary switch."""
    proc = ScriptedProc()
    probe = StallProbe(THRESHOLD, proc, proc.now, capacity=6)  # every: 20 (the default)
    timing = TimingStats(P)
    phases = {7: (250_000, 250_000, 250_000, 250_000), 9: (100_000, 200_000, 300_000, 500_000),
              19: (0, 1_500_000, 0, 0), 45: (0, 999_500, 0, 0)}
    late = {5: 2_000_000, 7: 1_000_000, 21: 1_200_000, 41: 3_000_000, 46: 5_000_000}
    probe.open()
    for k in range(47):
        proc.t = T0 + k * P - 3_000_000
        probe.before_sleep(k)
        if k:
            proc.usage["nvcsw"] += 1  # the sleep
        if k == 5:
            proc.wait_ns += 1_500_000
            proc.usage["nivcsw"] += 1
            c1 = proc.cpus["cpu1"]
            c1["user"] += 1
            c1["idle"] += 2
            c1["irq"] += 1
            c1["softirq"] += 1
            c1["steal"] += 1
            proc.cpus["cpu0"]["idle"] += 3
        if k == 41:
            proc.wait_ns += 600_000
            proc.cpus["cpu1"]["steal"] += 1
        proc.t = T0 + k * P + late.get(k, 0)
        timing.last_read, timing.last_control, timing.last_write, timing.last_publish = \
            phases.get(k - 1, DEFAULT)
        probe.after_wake(k, proc.t, late.get(k, 0), timing)
        mine = phases.get(k, DEFAULT)  # this tick's compute
        proc.run_ns += sum(mine)
        if k == 9:
            proc.usage["minflt"] += 2
        if k == 19:
            proc.usage["majflt"] += 1
            proc.cpus["cpu2"] = dict.fromkeys(proc.cpus["cpu0"], 0)
    return probe, proc, phases


def ran_us(phases: dict[int, tuple[int, ...]], first: int, last: int) -> float:
    """What the thread computed in ticks first..last (the schedstat run time), us."""
    return sum(sum(phases.get(k, DEFAULT)) for k in range(first, last + 1)) / 1e3


def record(tick: int, late: int, phases: tuple[int, ...], usage: tuple[int, ...], cause: str,
           **window) -> dict:
    r, c, w, p = phases
    out = {"tick": tick, "wake_ns": T0 + tick * P + late, "lateness_us": late / 1e3,
           "read_us": r / 1e3, "control_us": c / 1e3, "write_us": w / 1e3, "publish_us": p / 1e3,
           **dict(zip(("minflt", "majflt", "nvcsw", "nivcsw"), usage))}
    return {**out, **window, "cause": cause}


def cpu(busy: float = 0.0, irq: int = 0, steal: int = 0) -> dict:
    return {"busy_pct": busy, "irq_ms": ms(irq), "steal_ms": ms(steal)}


def test_a_scripted_run_records_each_stall_whole_with_the_baseline_before_it():
    probe, proc, phases = scripted_run()
    assert (probe.seen, probe.recorded) == (6, 6)
    assert [probe.base_tick, probe.base_ns] == [[40, 20], [T0 + 40 * P - 3_000_000,
                                                         T0 + 20 * P - 3_000_000]]
    idle = {"cpu0": cpu(), "cpu1": cpu(), "cpu2": cpu()}
    s1_cpus = {"cpu0": cpu(0.0), "cpu1": cpu(66.7, irq=2, steal=1)}
    expected = [
        record(5, 2_000_000, DEFAULT, (0, 0, 1, 1), "preempted (kernel)", window_ms=30.0,
               ran_us=ran_us(phases, 0, 5), runqueue_wait_us=1500.0, cpus=s1_cpus),
        record(10, 0, phases[9], (2, 0, 1, 0), "compute: publish (page faults)",
               window_ms=55.0, ran_us=ran_us(phases, 0, 10), runqueue_wait_us=1500.0,
               cpus=s1_cpus),
        record(20, 0, phases[19], (0, 1, 1, 0), "compute: control (page faults)",
               window_ms=105.0, ran_us=ran_us(phases, 0, 20), runqueue_wait_us=1500.0,
               cpus={**s1_cpus, "cpu2": cpu()}),
        record(21, 1_200_000, DEFAULT, (0, 0, 1, 0), "late wake-up (VM)", window_ms=10.0,
               ran_us=ran_us(phases, 20, 21), runqueue_wait_us=0.0, cpus=idle),
        record(41, 3_000_000, DEFAULT, (0, 0, 1, 0), "preempted (kernel)", window_ms=10.0,
               ran_us=ran_us(phases, 40, 41), runqueue_wait_us=600.0,
               cpus={**idle, "cpu1": cpu(100.0, steal=1)}),
        record(46, 5_000_000, phases[45], (0, 0, 1, 0), "late wake-up (VM)"),
    ]
    summary = probe.summary(cpu=0)  # the loop on cpu0: cpu1's steal is not its own
    assert summary == {"threshold_us": 1000.0, "stalls": 6, "recorded": 6,
                       "causes": {"preempted (kernel)": 2, "compute: publish (page faults)": 1,
                                  "compute: control (page faults)": 1,
                                  "late wake-up (VM)": 2},
                       "records": expected}
    # Not told the loop's CPU: steal on any CPU is the likeliest cause of a late wake-up.
    assert [probe.record(slot)["cause"] for slot in (0, 4)] == ["steal (VM)", "steal (VM)"]
    probe.close()
    assert proc.closed == [41, 40] and probe.fds == []


def test_an_empty_read_or_a_window_of_no_time_gives_a_record_without_a_window():
    """Tick 3 computed 2 ms; the reads around it return nothing, or no time passed."""
    for case in ("base empty", "after empty", "no time"):
        proc = ScriptedProc()
        probe = StallProbe(THRESHOLD, proc, proc.now, every=1)
        timing = TimingStats(P)
        probe.open()
        for k in range(6):
            proc.t = 100 + (k * P if case != "no time" else 0)
            if case == "base empty" and k == 3:
                proc.empty = {"/proc/thread-self/schedstat"}
            if case == "after empty" and k == 5:
                proc.empty = {"/proc/thread-self/schedstat"}
            probe.before_sleep(k)
            proc.empty = set()
            timing.last_control = 2_000_000 if k == 4 else 0
            probe.after_wake(k, proc.t, 0, timing)
        (r,) = probe.summary()["records"]
        assert r["tick"] == 4 and r["cause"] == "compute: control", case
        assert "window_ms" not in r and "cpus" not in r and "ran_us" not in r, case


def test_a_stall_is_above_the_threshold_and_counted_beyond_the_slots():
    proc = ScriptedProc()
    probe = StallProbe(THRESHOLD, proc, proc.now, capacity=1, every=1)
    timing = TimingStats(P)
    probe.open()
    for k, (late, compute) in enumerate([(THRESHOLD, 0), (0, THRESHOLD), (THRESHOLD + 1, 0),
                                         (0, THRESHOLD + 1)]):
        proc.t = 1000 + k * P
        probe.before_sleep(k)
        timing.last_read = compute
        probe.after_wake(k, proc.t, late, timing)
    assert (probe.seen, probe.recorded) == (2, 1)
    assert probe.record(0)["tick"] == 2


def test_cpu_times_parses_each_cpu_not_the_total_and_survives_a_garbled_line():
    data = b"cpu  1 2 3 4 5 6 7 8 9 10\ncpu0 1 0 0 5 0 2 3 4 0 0\nintr \xff\xfe 1\n"
    assert _cpu_times(data) == {"cpu0": {"user": 1, "nice": 0, "system": 0, "idle": 5,
                                         "iowait": 0, "irq": 2, "softirq": 3, "steal": 4}}


# ------------------------------------------------------------------ classify


def stall(**fields) -> dict:
    base = {"read_us": 0.0, "control_us": 0.0, "write_us": 0.0, "publish_us": 0.0}
    return {**base, **fields}


STEAL0 = {"cpu0": {"steal_ms": 1.0}, "cpu1": {"steal_ms": 0.0}}
STEAL1 = {"cpu0": {"steal_ms": 0.0}, "cpu1": {"steal_ms": 1.0}}


@pytest.mark.parametrize("record, threshold, cpu, cause", [
    (stall(control_us=1000.0), 1000.0, -1, "late wake-up (VM)"),  # exactly the threshold
    (stall(control_us=600.0, write_us=400.5), 1000.0, -1, "compute: control"),
    (stall(read_us=10.0, publish_us=995.0), 1000.0, -1, "compute: publish"),
    (stall(write_us=1500.0, minflt=3), 1000.0, -1, "compute: write (page faults)"),
    (stall(write_us=1500.0, majflt=1), 1000.0, -1, "compute: write (page faults)"),
    (stall(write_us=1500.0, minflt=0, majflt=0), 1000.0, -1, "compute: write"),
    (stall(minflt=0, majflt=2), 1000.0, -1, "page faults"),
    (stall(minflt=5), 1000.0, -1, "page faults"),
    (stall(), 1000.0, 1, "late wake-up (VM)"),  # no window (no cpus)
    (stall(cpus=STEAL0), 1000.0, 0, "steal (VM)"),  # on the loop's CPU (cpu 0)
    (stall(cpus=STEAL1), 1000.0, 1, "steal (VM)"),
    (stall(cpus=STEAL1), 1000.0, 0, "late wake-up (VM)"),  # on another CPU: not the loop's
    (stall(cpus=STEAL0), 1000.0, 1, "late wake-up (VM)"),
    (stall(cpus=STEAL1), 1000.0, -1, "steal (VM)"),  # the loop's CPU unknown: any
    (stall(cpus=STEAL0, nivcsw=1), 1000.0, 1, "preempted (kernel)"),
    (stall(nivcsw=1, runqueue_wait_us=0.0), 1000.0, -1, "preempted (kernel)"),
    (stall(nivcsw=0, runqueue_wait_us=500.0), 1000.0, -1, "late wake-up (VM)"),  # = half
    (stall(nivcsw=0, runqueue_wait_us=500.5), 1000.0, -1, "preempted (kernel)"),
    (stall(runqueue_wait_us=400.0), 1000.0, -1, "late wake-up (VM)"),  # above a third
    (stall(), 1.0, -1, "late wake-up (VM)"),  # no window, a tiny threshold
])
def test_classify_at_each_boundary(record, threshold, cpu, cause):
    assert classify(record, threshold, cpu) == cause


# ------------------------------------------------------------------ the real System


def in_thread(body) -> object:
    """Run ``body(tid)`` on a fresh thread (its scheduler, affinity and slack end with it);
    return what it returned, or raise what it raised."""
    out: dict[str, object] = {}

    def main() -> None:
        try:
            out["value"] = body(threading.get_native_id())
        except BaseException as exc:  # noqa: BLE001 - handed to the test's thread
            out["error"] = exc
    thread = threading.Thread(target=main)
    thread.start()
    thread.join()
    if "error" in out:
        raise out["error"]  # type: ignore[misc]
    return out.get("value")


needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root for SCHED_FIFO")
two_cpus = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")


def test_timer_slack_round_trips_on_the_calling_thread():
    def body(_tid):
        system = System()
        before = system.get_timer_slack()
        system.set_timer_slack(12_345)
        during = system.get_timer_slack()
        system.set_timer_slack(1)
        return before, during, system.get_timer_slack()
    before, during, one = in_thread(body)
    assert before > 0 and during == 12_345 and one == 1


def test_a_refused_libc_call_raises_oserror_with_its_errno():
    system = System()
    system._check(0)  # success: nothing
    ctypes.set_errno(0)  # what an earlier call left is not this call's errno
    with pytest.raises(OSError) as refused:
        system._check(system.libc().mlockall(0))  # no flags: EINVAL, nothing locked
    assert refused.value.errno == errno.EINVAL
    assert refused.value.strerror == os.strerror(errno.EINVAL)


@needs_root
@two_cpus
def test_scheduler_and_affinity_of_the_calling_thread():
    """The thread at SCHED_FIFO 7 on one CPU reads back as such, then takes the scheduler and
    mask of pid 1 (read only: given what it has, a call on pid 1 would change nothing)."""
    first = (os.sched_getscheduler(1), os.sched_getparam(1).sched_priority)
    everywhere = os.sched_getaffinity(1)
    cpu = max(os.sched_getaffinity(0))
    assert first != (os.SCHED_FIFO, 7) and everywhere != {cpu}

    def body(_tid):
        system = System()
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(7))
        os.sched_setaffinity(0, {cpu})
        got = system.get_scheduler(), system.get_affinity()
        system.set_scheduler(*first)
        system.set_affinity(everywhere)
        return got, (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
                     os.sched_getaffinity(0))
    got, after = in_thread(body)
    assert got == ((os.SCHED_FIFO, 7), {cpu})
    assert after == (*first, everywhere)


@needs_root
@two_cpus
def test_another_thread_is_listed_placed_and_read_back():
    cpu = max(os.sched_getaffinity(0))
    system = System()
    ready, done = threading.Event(), threading.Event()
    tids: list[int] = []

    def worker() -> None:
        tids.append(threading.get_native_id())
        ready.set()
        done.wait(10)
    thread = threading.Thread(target=worker)
    thread.start()
    try:
        ready.wait(10)
        (tid,) = tids
        others = system.other_threads()
        assert tid in others and threading.get_native_id() not in others
        assert sorted(others) == sorted(int(t) for t in os.listdir("/proc/self/task")
                                        if int(t) != threading.get_native_id())
        everywhere = os.sched_getaffinity(tid)
        assert system.get_thread(tid) == (os.SCHED_OTHER, 0, everywhere)
        system.set_thread(tid, os.SCHED_FIFO, 3, {cpu})
        assert (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority,
                os.sched_getaffinity(tid)) == (os.SCHED_FIFO, 3, {cpu})
        assert system.get_thread(tid) == (os.SCHED_FIFO, 3, {cpu})
        system.set_thread(tid, os.SCHED_OTHER, 0, everywhere)
        assert system.get_thread(tid) == (os.SCHED_OTHER, 0, everywhere)
        system.set_task_affinity(tid, {cpu})
        assert system.get_task_affinity(tid) == {cpu} == os.sched_getaffinity(tid)
    finally:
        done.set()
        thread.join()


def test_foreign_tasks_are_other_processes_threads_not_ours_nor_our_descendants():
    """A child of ours whose name has ``)`` and numbers in it (/proc/pid/stat is parsed from
    the last parenthesis), its own child, and a process that is not ours (double-forked)."""
    child = subprocess.Popen(
        ["sh", "-c", "printf 'x) 9 9' > /proc/self/comm; sleep 30 & echo $!; wait"],
        stdout=subprocess.PIPE, text=True)
    foreign = int(subprocess.run(
        ["sh", "-c", "sleep 30 >/dev/null 2>&1 </dev/null & echo $!"],
        capture_output=True, text=True, check=True).stdout)
    try:
        grandchild = int(child.stdout.readline())
        tasks = System().foreign_tasks()
        assert foreign in tasks
        assert not {child.pid, grandchild, os.getpid()} & set(tasks)
        assert not set(int(t) for t in os.listdir("/proc/self/task")) & set(tasks)
        assert len(set(tasks)) == len(tasks)
        assert 1 in tasks  # every other process's threads, not only the last one listed
    finally:
        os.kill(foreign, 9)
        child.kill()
        child.wait()
        with contextlib.suppress(OSError, NameError):
            os.kill(grandchild, 9)


def test_thread_rusage_is_the_calling_threads():
    import resource

    def body(_tid):
        system = System()
        out = system.rusage_buffer()
        assert len(out) == 18
        system.thread_rusage(out)
        mine = resource.getrusage(resource.RUSAGE_THREAD)
        process = resource.getrusage(resource.RUSAGE_SELF)
        return list(out), mine, process
    out, mine, process = in_thread(body)
    assert 0 < out[8] <= mine.ru_minflt < process.ru_minflt  # a fresh thread faulted less
    assert out[16] <= mine.ru_nvcsw and out[17] <= mine.ru_nivcsw


def test_the_probe_files_are_read_whole_from_their_start(tmp_path):
    system = System()
    path = tmp_path / "probe"
    path.write_bytes(b"123 456 7\n")
    fd = system.open_probe(str(path))
    try:
        buffer = bytearray(64)
        for _ in range(2):  # again from the start, not where the last read ended
            assert system.read_probe(fd, buffer) == 10 and buffer[:10] == b"123 456 7\n"
        with pytest.raises(OSError):
            os.write(fd, b"x")  # read only
    finally:
        system.close_probe(fd)
    with pytest.raises(OSError):
        os.fstat(fd)
    fd = system.open_probe("/proc/stat")
    try:
        buffer = bytearray(16384)
        n = system.read_probe(fd, buffer)
        assert f"cpu{min(os.sched_getaffinity(0))}" in _cpu_times(buffer[:n])
    finally:
        system.close_probe(fd)


def test_a_refusal_is_reported_on_stderr(capsys):
    clock_module._report("realtime: mlockall refused")
    assert capsys.readouterr() == ("", "rtloop: realtime: mlockall refused\n")


# ------------------------------------------------------------------ the isolate file


def test_what_isolate_moved_round_trips_through_its_file(tmp_path):
    far = int(Path("/proc/sys/kernel/pid_max").read_text()) + 7001  # no real thread has it
    system = FakeSystem()
    system.state["tasks"] = {far: frozenset({0}), far + 1: frozenset({0})}
    write_isolated(tmp_path, {far: {1, 0}, far + 1: {0, 1}})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["isolated.json"]
    assert json.loads((tmp_path / "isolated.json").read_text()) == {str(far): [0, 1],
                                                                    str(far + 1): [0, 1]}
    assert give_back_isolated(tmp_path, system) == 2
    assert system.state["tasks"] == {far: {0, 1}, far + 1: {0, 1}}


@two_cpus
def test_give_back_isolated_by_default_gives_back_for_real(tmp_path):
    everywhere = os.sched_getaffinity(0)
    cpu = max(everywhere)

    def body(tid):
        os.sched_setaffinity(0, {cpu})
        write_isolated(tmp_path, {tid: everywhere})
        return give_back_isolated(tmp_path), os.sched_getaffinity(0)
    assert in_thread(body) == (1, everywhere)


@pytest.mark.parametrize("content", [
    None, "not json", "[1, 2]", '{"x": [0]}', '{"7": 5}', '{"7": [0, "y"]}',
    '{"7": [0]}' + " " * MAX_ISOLATED_BYTES])
def test_a_missing_damaged_or_oversized_isolate_file_gives_nothing_back(tmp_path, content):
    system = FakeSystem()
    if content is not None:
        (tmp_path / "isolated.json").write_text(content)
    assert give_back_isolated(tmp_path, system) == 0
    assert system.state == FakeSystem().state


def test_an_isolate_file_of_the_largest_size_is_given_back(tmp_path):
    system = FakeSystem()
    text = '{"7001": [1]}'
    (tmp_path / "isolated.json").write_text(text + " " * (MAX_ISOLATED_BYTES - len(text)))
    assert give_back_isolated(tmp_path, system) == 1
    assert system.state["tasks"][7001] == {1}


def test_isolate_skips_a_thread_that_ended_and_goes_on():
    class Ended(FakeSystem):
        def foreign_tasks(self):
            return [7005, 7004, 7001, 7003]  # 7005 ended, 7004 a per-CPU kernel thread
    system = Ended()
    assert isolate_cpu(1, system) == {7001: {0, 1}}
    give_back({7004: {0, 1}, 7001: {0, 1}}, system)  # 7004 refuses (EINVAL): skipped
    assert system.state["tasks"][7001] == {0, 1}


# ------------------------------------------------------------------ the set-up, in order


class RecordingSystem(FakeSystem):
    """FakeSystem that records each call with its arguments (sets as sorted lists)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.calls: list[tuple] = []


def _recorded(name: str):
    def method(self, *args):
        self.calls.append((name, *(sorted(a) if isinstance(a, (set, frozenset)) else a
                                   for a in args)))
        return getattr(FakeSystem, name)(self, *args)
    return method


for _name in ("get_affinity", "set_affinity", "get_scheduler", "set_scheduler",
              "other_threads", "get_thread", "set_thread", "foreign_tasks",
              "get_task_affinity", "set_task_affinity", "mlockall", "munlockall",
              "get_timer_slack", "set_timer_slack", "hold_dma_latency"):
    setattr(RecordingSystem, _name, _recorded(_name))

EVERY_STEP = replace(QUIET, priority=80, cpu=1, mlockall=True, cpu_dma_latency=True,
                     isolate=True, busy_wait_us=250.0)
FIFO, OTHER = os.SCHED_FIFO, os.SCHED_OTHER


def test_set_up_makes_each_call_in_order_and_stop_undoes_them_last_first():
    system = RecordingSystem()
    told: list[dict] = []
    time_ = FakeTime()
    clock = RealtimeClock(0.005, EVERY_STEP, system=system, now=time_.now, sleep=time_.sleep,
                          report=pytest.fail)
    clock.on_isolated = told.append
    clock.start()
    assert system.calls == [
        ("get_affinity",), ("set_affinity", [1]),
        ("get_scheduler",), ("set_scheduler", FIFO, 80),
        ("other_threads",), ("get_thread", 4242), ("set_thread", 4242, FIFO, 79, [1]),
        ("foreign_tasks",), ("get_task_affinity", 7001), ("set_task_affinity", 7001, [0]),
        ("get_task_affinity", 7002), ("get_task_affinity", 7003),
        ("get_task_affinity", 7004), ("set_task_affinity", 7004, [0]),
        ("get_task_affinity", 7005),
        ("mlockall",), ("hold_dma_latency",), ("get_timer_slack",), ("set_timer_slack", 1)]
    assert told == [{7001: {0, 1}}]
    assert system.state["slack"] == 1 and clock.busy_wait_ns == 250_000
    assert clock.timing.setup == {
        "granted": ["cpu 1 affinity", "SCHED_FIFO 80", "other threads at SCHED_FIFO 79",
                    "other processes off cpu 1", "mlockall", "cpu_dma_latency 0",
                    "timer slack 1 ns"],
        "refused": {}, "busy_wait_us": 250.0, "cpu": 1}
    del system.calls[:]
    clock.stop()
    assert system.calls == [
        ("set_timer_slack", 50_000), ("munlockall",), ("set_task_affinity", 7001, [0, 1]),
        ("set_thread", 4242, OTHER, 0, [0, 1]), ("set_scheduler", OTHER, 0),
        ("set_affinity", [0, 1])]
    assert system.state == FakeSystem().state and system.dma.closed
    assert clock.stalls is None


def set_up(settings: RealtimeSettings, system: FakeSystem | None = None,
           ) -> tuple[RealtimeClock, FakeSystem, list[str]]:
    system = system or RecordingSystem()
    messages: list[str] = []
    time_ = FakeTime()
    clock = RealtimeClock(0.005, settings, system=system, now=time_.now, sleep=time_.sleep,
                          report=messages.append)
    clock.start()
    return clock, system, messages


def test_cpu_0_is_a_cpu():
    clock, system, _ = set_up(replace(EVERY_STEP, cpu=0, priority=0))
    assert clock.timing.setup["granted"] == ["cpu 0 affinity", "other processes off cpu 0",
                                             "mlockall", "cpu_dma_latency 0", "timer slack 1 ns"]
    assert system.state["affinity"] == {0} and system.state["tasks"][7001] == {1}
    assert clock.timing.setup["busy_wait_us"] == 0.0 and clock.busy_wait_ns == 0
    clock.stop()
    assert system.state == FakeSystem().state


@pytest.mark.parametrize("priority, placed", [(1, None), (2, (FIFO, 1))])
def test_priority_1_is_fifo_and_other_threads_go_one_below_from_2(priority, placed):
    clock, system, _ = set_up(replace(QUIET, priority=priority, busy_wait_us=10.0))
    assert system.state["scheduler"] == (FIFO, priority) and clock.busy_wait_ns == 10_000
    policy, prio, cpus = system.state["threads"][4242]
    assert (None if policy == OTHER else (policy, prio)) == placed
    assert cpus == {0, 1}  # no cpu asked: the threads stay where the process may run
    clock.stop()


@pytest.mark.parametrize("cpu", [0, 1])
def test_other_threads_go_on_the_loops_cpu_even_when_its_pinning_was_refused(cpu):
    clock, system, messages = set_up(replace(QUIET, priority=50, cpu=cpu),
                                     FakeSystem(refuse=("affinity",)))
    assert system.state["threads"][4242] == (FIFO, 49, {cpu})
    assert clock.timing.setup["refused"] == {f"cpu {cpu} affinity": "Operation not permitted"}
    assert messages == [f"realtime: cpu {cpu} affinity refused (Operation not permitted); "
                        "the run goes on without it"]
    clock.stop()


def test_placing_threads_is_all_or_nothing_and_an_ended_thread_is_skipped_at_stop():
    class Two(FakeSystem):
        def set_thread(self, tid, policy, priority, cpus):
            if tid == 4343 and policy == FIFO:
                raise PermissionError(errno.EPERM, "Operation not permitted")
            super().set_thread(tid, policy, priority, cpus)
    system = Two()
    system.state["threads"] = {**system.state["threads"], 4343: (OTHER, 0, frozenset({0, 1}))}
    clock, _, _ = set_up(replace(QUIET, priority=50, cpu=1), system)
    assert clock.timing.setup["refused"] == {"other threads at SCHED_FIFO 49":
                                             "Operation not permitted"}
    assert system.state["threads"][4242] == (OTHER, 0, {0, 1})  # put back
    clock.stop()

    class Ends(FakeSystem):
        def set_thread(self, tid, policy, priority, cpus):
            if policy == OTHER:
                raise ProcessLookupError(errno.ESRCH, "No such process")
            super().set_thread(tid, policy, priority, cpus)
    clock, system, messages = set_up(replace(QUIET, priority=50, cpu=1), Ends())
    clock.stop()  # the thread ended meanwhile: nothing to give back, nothing said
    assert messages == [] and system.state["scheduler"] == (OTHER, 0)


def test_a_refusal_says_why_from_oserror_or_valueerror():
    class Odd(FakeSystem):
        def hold_dma_latency(self):
            raise ValueError("no such device here")

        def mlockall(self):
            raise OSError("locked out")  # no errno, no strerror
    clock, _, messages = set_up(replace(QUIET, mlockall=True, cpu_dma_latency=True), Odd())
    assert clock.timing.setup["refused"] == {"mlockall": "locked out",
                                             "cpu_dma_latency 0": "no such device here"}
    assert clock.timing.setup["granted"] == ["timer slack 1 ns"]
    assert len(messages) == 2
    clock.stop()


def test_the_stall_probe_is_set_up_at_its_threshold_and_taken_down_at_stop():
    system = FakeProc()
    clock, _, _ = set_up(replace(QUIET, stall_us=0.5), system)
    assert clock.stalls is not None and clock.stalls.threshold_ns == 500
    clock.stop()
    assert clock.stalls is None and clock.timing.stalls is not None and not system.open_fds
    clock, _, _ = set_up(replace(QUIET, stall_us=1000.0), FakeProc())
    assert clock.stalls.threshold_ns == 1_000_000
    assert clock.timing.setup["granted"] == ["timer slack 1 ns", "stall probe 1000 us"]
    clock.stop()


# ------------------------------------------------------------------ the schedule


def test_lockstep_clock_periods_and_policy():
    clock = LockstepClock(1.0)
    assert clock.period_ns == 10**9 and clock.timing.policy == "none (virtual time)"
    clock.start()
    for k in range(3):
        assert clock.wait(k) == 0
    clock.stop()
    assert clock.timing.lateness.max == 0 and clock.timing.lateness.count == 3


def test_a_period_is_exact_to_a_millionth_of_a_ns():
    clock = RealtimeClock(1 / 9973, QUIET, now=FakeTime().now, system=FakeProc())
    clock.start()
    assert clock.deadline(9973) - clock.start_ns == 10**9  # one second, exactly
    clock.stop()
    assert RealtimeClock(1 / 1234567, QUIET)._den <= 10**6


def test_a_tick_due_now_is_not_slept_for():
    time_ = FakeTime()
    clock = RealtimeClock(0.005, QUIET, now=time_.now, sleep=time_.sleep, system=FakeProc())
    clock.start()
    assert clock.wait(0) == 0 and time_.sleeps == []
    clock.stop()


def test_the_grid_is_exact_past_2_to_the_53_ns_of_uptime():
    time_ = FakeTime(start=2**60)
    clock = RealtimeClock(0.005, QUIET, OverrunSettings("trip", consecutive=1),
                          now=time_.now, sleep=time_.sleep, system=FakeProc())
    clock.start()
    clock.wait(0)
    time_.advance(P)  # tick 0 ends exactly when tick 1 is due: not an overrun
    assert clock.next_tick(0) == 1 and clock.timing.overruns == 0
    clock.stop()


@pytest.mark.parametrize("ends, ahead", [(3 * P, 4), (3 * P - 1, 3), (3 * P + 1, 4)])
def test_skip_goes_to_the_first_grid_point_still_ahead(ends, ahead):
    time_ = FakeTime()
    clock = RealtimeClock(0.005, QUIET, OverrunSettings("skip"), now=time_.now,
                          sleep=time_.sleep, system=FakeProc())
    clock.start()
    clock.wait(0)
    time_.advance(ends)
    assert clock.next_tick(0) == ahead
    assert (clock.timing.overruns, clock.timing.missed) == (1, ahead - 1)
    clock.stop()


def trip_run(overrun: OverrunSettings, late: list[int]) -> tuple[RealtimeClock, str]:
    """Ticks 0, 1, ... that take ``P + late[k]`` each (overrunning by late[k] when > 0)."""
    time_ = FakeTime()
    clock = RealtimeClock(0.005, QUIET, overrun, now=time_.now, sleep=time_.sleep,
                          system=FakeProc())
    clock.start()
    k = 0
    try:
        for extra in late:
            clock.wait(k)
            time_.advance(clock.deadline(k + 1) - time_.t + extra)
            k = clock.next_tick(k)
    except FaultError as exc:
        return clock, str(exc)
    finally:
        clock.stop()
    return clock, ""


def test_trip_counts_overruns_from_the_first_tick_and_says_by_how_much():
    clock, message = trip_run(OverrunSettings("trip", consecutive=2), [1_234_567, 0, 700_000,
                                                                        2_600_000])
    assert message.startswith(
        "tick 5 overran: it ended 2600 us after tick 6 was due; 2 overruns in a row (limit 2)"
        ", 3 in all (limit none); run.overrun.policy = 'trip'")
    clock, message = trip_run(OverrunSettings("trip", consecutive=2), [1_000_000])
    assert message == ""  # one overrun, on the first tick: not two in a row


def test_trip_at_a_total_of_one():
    clock, message = trip_run(OverrunSettings("trip", consecutive=5, total=1), [0, 3_000])
    assert message.startswith("tick 1 overran: it ended 3 us after tick 2 was due; 1 overruns "
                              "in a row (limit 5), 1 in all (limit 1)")


def locked_kb() -> int:
    return int(Path("/proc/self/status").read_text().split("VmLck:")[1].split()[0])


@needs_root
def test_mlockall_locks_every_page_and_munlockall_unlocks_them():
    """This process's pages (~200 MB) for a moment, as the realtime set-up does for a run."""
    system = System()
    assert locked_kb() == 0
    try:
        system.mlockall()
        assert locked_kb() > 0
    finally:
        system.munlockall()
    assert locked_kb() == 0
