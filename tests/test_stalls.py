"""The stall probe (``[run.realtime] stall_us``): a stall injected on purpose is recorded with
the phase it was in and what the thread and the machine did meanwhile; nothing is recorded when
it is off or nothing stalls; what it opened is closed at stop. On a fake time source and fake
/proc files (the real one once, with a driver that sleeps), no wall-clock assertions."""

from __future__ import annotations

import time

import pytest
from test_scheduler import FakeTime as _FakeTime

from rtloop.core.clock import RealtimeClock, System, classify
from rtloop.settings.run_settings import OverrunSettings, RealtimeSettings

PERIOD = 0.005


class FakeTime(_FakeTime):
    """With ``oversleep``: the next sleep ends that much late (the thread was not running)."""

    oversleep = 0

    def sleep(self, seconds: float) -> None:
        super().sleep(seconds)
        self.t += self.oversleep
        self.oversleep = 0
QUIET = dict(priority=0, cpu=-1, mlockall=False, gc_freeze=False, cpu_dma_latency=False)


class FakeProc(System):
    """/proc/thread-self/schedstat, /proc/stat and getrusage as counters a test moves."""

    def __init__(self) -> None:
        super().__init__()
        self.run_ns = self.wait_ns = 0
        self.cpu1 = {"user": 0, "idle": 0, "steal": 0}
        self.minflt = self.nivcsw = 0
        self.open_fds: set[int] = set()
        self._next = 100

    def get_timer_slack(self) -> int:
        return 50_000

    def set_timer_slack(self, ns: int) -> None:
        pass

    def thread_rusage(self, out) -> None:
        out[8], out[17] = self.minflt, self.nivcsw

    def open_probe(self, path: str) -> int:
        self._next += 1
        self.open_fds.add(self._next)
        self.paths = getattr(self, "paths", {}) | {self._next: path}
        return self._next

    def read_probe(self, fd: int, buffer: bytearray) -> int:
        assert fd in self.open_fds
        if self.paths[fd].endswith("schedstat"):
            data = f"{self.run_ns} {self.wait_ns} 7\n".encode()
        else:
            c = self.cpu1
            data = (f"cpu  1 0 0 1 0 0 0 0 0 0\ncpu0 0 0 0 100 0 0 0 0 0 0\n"
                    f"cpu1 {c['user']} 0 0 {c['idle']} 0 0 0 {c['steal']} 0 0\nintr 5\n").encode()
        buffer[:len(data)] = data
        return len(data)

    def close_probe(self, fd: int) -> None:
        self.open_fds.remove(fd)


def run(ticks: int, stall_us: float, system: FakeProc, time_: FakeTime, stall_at: dict,
        ) -> RealtimeClock:
    """``ticks`` ticks; ``stall_at[k]`` is called during tick k (it moves time or counters)
    and returns the control phase's ns."""
    clock = RealtimeClock(PERIOD, RealtimeSettings(**QUIET, stall_us=stall_us),
                          OverrunSettings("skip"), now=time_.now, sleep=time_.sleep,
                          system=system, report=lambda _: None)
    clock.start()
    k = 0
    while k < ticks:
        clock.wait(k)
        control = stall_at[k]() if k in stall_at else 20_000
        clock.timing.phases(10_000, control, 10_000, 1_000)
        time_.advance(41_000 + control - 20_000)
        k = clock.next_tick(k)
    clock.stop()
    return clock


def test_a_long_compute_phase_is_recorded_with_its_phase_and_faults():
    system, time_ = FakeProc(), FakeTime()

    def slow_control() -> int:
        system.minflt += 3  # the tick faulted three pages in
        system.run_ns += 2_500_000
        return 2_500_000
    clock = run(100, 1000, system, time_, {42: slow_control})
    stalls = clock.timing.summary()["stalls"]
    assert stalls["stalls"] == stalls["recorded"] == 1
    (record,) = stalls["records"]
    assert record["tick"] == 43  # found at the wake-up after the slow tick
    assert record["control_us"] == 2500.0 and record["minflt"] == 3
    assert record["ran_us"] == 2500.0 and record["cause"] == "compute: control (page faults)"
    assert stalls["causes"] == {"compute: control (page faults)": 1}
    assert not system.open_fds  # stop closed the probe's files


def test_a_late_wake_up_is_attributed_to_steal_or_preemption():
    system, time_ = FakeProc(), FakeTime()

    def stolen() -> int:  # after this tick the CPU is taken away: the next wake-up is late
        time_.oversleep = 3_000_000
        system.cpu1["steal"] += 1
        return 20_000

    def preempted() -> int:
        time_.oversleep = 3_000_000
        system.wait_ns += 3_000_000
        system.nivcsw += 1
        return 20_000
    clock = run(200, 1000, system, time_, {30: stolen, 130: preempted})
    stalls = clock.timing.summary()["stalls"]
    causes = [r["cause"] for r in stalls["records"]]
    assert causes == ["steal (VM)", "preempted (kernel)"]
    steal = stalls["records"][0]
    assert steal["cpus"]["cpu1"]["steal_ms"] > 0 and steal["lateness_us"] > 1000
    assert stalls["records"][1]["runqueue_wait_us"] == 3000.0
    assert [r["tick"] for r in stalls["records"]] == [31, 131]


def test_off_by_default_and_quiet_when_nothing_stalls():
    system, time_ = FakeProc(), FakeTime()
    assert RealtimeSettings().stall_us == 0
    clock = run(50, 0, system, time_, {})
    assert "stalls" not in clock.timing.summary() and not system.open_fds
    clock = run(50, 1000, system, time_, {})
    assert clock.timing.summary()["stalls"]["stalls"] == 0
    assert "stall probe 1000 us" in clock.timing.setup["granted"]


def test_more_stalls_than_slots_are_counted_not_stored():
    system, time_ = FakeProc(), FakeTime()
    clock = run(600, 1000, system, time_, {k: lambda: 1_500_000 for k in range(0, 600, 2)})
    stalls = clock.timing.summary()["stalls"]
    assert stalls["stalls"] == 300 and stalls["recorded"] == 256


def test_unexplained_late_wake_up_is_the_vms():
    stall = {"read_us": 0, "control_us": 0, "write_us": 0, "publish_us": 0, "lateness_us": 3000,
             "cpus": {"cpu1": {"steal_ms": 0, "busy_pct": 5, "irq_ms": 0}}}
    assert classify(stall, 1000, 1) == "late wake-up (VM)"


@pytest.mark.realtime
def test_the_real_probe_records_a_driver_that_sleeps():
    """The real /proc files and getrusage, no privileges asked: a tick that sleeps 3 ms."""
    clock = RealtimeClock(PERIOD, RealtimeSettings(**QUIET, stall_us=1000),
                          OverrunSettings("skip"), report=lambda _: None)
    clock.start()
    try:
        for k in range(30):
            clock.wait(k)
            t0 = time.monotonic_ns()
            if k == 25:
                time.sleep(0.003)  # the driver stalls
            clock.timing.phases(time.monotonic_ns() - t0, 0, 0, 0)
            clock.next_tick(k)
    finally:
        clock.stop()
    records = clock.timing.summary()["stalls"]["records"]
    stalled = [r for r in records if r["tick"] == 26]
    assert stalled and stalled[0]["read_us"] >= 3000
    assert stalled[0]["cause"].startswith("compute: read")
    assert stalled[0]["nvcsw"] >= 1  # the sleep was a voluntary switch
    assert "cpus" in stalled[0] and stalled[0]["window_ms"] > 0
