"""How time passes between ticks: the ``lockstep`` and ``realtime`` clocks (the periodic
executive). The whole timing policy lives here.

The loop drives a clock as ``start()``, then for each tick ``wait(k)`` (returns when tick k is
due, with its lateness in ns), the tick itself, ``next_tick(k)`` (the overrun policy: which tick
comes next), and ``stop()`` at the end. Each clock keeps the run's :class:`TimingStats`
(``clock.timing``): the clock records wake-ups and overruns, the loop the compute time of each
phase.

- ``lockstep``: virtual time. Tick k is due at once; the driver's ``write`` advances the
  (emulated) hardware by one period, so a run is as fast as the backend allows and bit-for-bit
  reproducible. Nothing can overrun.
- ``realtime``: an integer-nanosecond deadline grid ``t0 + k * period`` on CLOCK_MONOTONIC, so
  it cannot drift. It sleeps to ``deadline - busy_wait_us`` and spins the rest, the spin only
  when SCHED_FIFO was granted (under SCHED_OTHER a spinning thread is preempted at the worst
  moment). At start, as ``[run.realtime]`` asks: CPU affinity, SCHED_FIFO, mlockall,
  /dev/cpu_dma_latency held at 0, 1 ns timer slack, ``gc.collect(); gc.freeze();
  gc.disable()``. A step the OS refuses is reported once on stderr and the run goes on;
  ``stop()`` undoes every step that was granted. A tick that ends after the next deadline is an
  overrun, handled by ``[run.overrun] policy``: ``skip`` (the next tick is the next grid point
  still ahead: the phase is kept, the skipped points are counted as missed), ``catch_up`` (the
  late ticks run back to back) or ``trip`` (as skip, and a safe stop with exit code 7 after
  ``consecutive`` overruns in a row or ``total`` in all).
- With ``[run.realtime] stall_us`` > 0, a :class:`StallProbe` records each tick that woke later
  than that, or followed a tick that computed longer, with what the thread and the machine did
  meanwhile (page faults, context switches, run-queue wait, each CPU's busy, IRQ and steal time),
  into buffers allocated at start; ``timing.summary()["stalls"]`` parses and classifies them.

The time source, the sleep and the OS calls are injectable (``now``, ``sleep``, ``system``) so
that tests feed known times and refuse privileges without touching the wall clock.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import json
import os
import sys
import threading
import time
from array import array
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import Any

from rtloop.core.timing import BATCH_TICKS, TimingStats
from rtloop.errors import ExitCode, FaultError
from rtloop.settings.run_settings import OverrunSettings, RealtimeSettings
from rtloop.system.process import DMA_LATENCY_PATH, hold_dma_latency

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


class LockstepClock:
    """Virtual time: every tick is due immediately, the next tick is always k + 1."""

    name = "lockstep"

    def __init__(self, period: float) -> None:
        self.period_ns = round(period * 1e9)
        # the tick's phases entered a batch at a time: nothing waits for them in virtual time
        self.timing = TimingStats(self.period_ns, batch=BATCH_TICKS)
        self.timing.policy = "none (virtual time)"

    def start(self) -> None:
        pass

    def wait(self, tick: int) -> int:
        """Returns the lateness in ns (always 0)."""
        self.timing.woke(tick * self.period_ns, 0)
        return 0

    def next_tick(self, tick: int) -> int:
        return tick + 1

    def stop(self) -> None:
        self.timing.settle()  # the batch held back: within the run's wall time


class System:
    """The OS calls the realtime clock makes for the calling thread (Linux: pid 0 is the
    calling thread for the scheduler and affinity calls). Each raises OSError when refused;
    tests replace them to refuse without depending on who runs the tests."""

    def __init__(self) -> None:
        self._libc: Any = None

    def libc(self) -> Any:
        if self._libc is None:
            self._libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6",
                                     use_errno=True)
        return self._libc

    def _check(self, result: int) -> None:
        if result != 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))

    def get_scheduler(self) -> tuple[int, int]:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    def set_scheduler(self, policy: int, priority: int) -> None:
        os.sched_setscheduler(0, policy, os.sched_param(priority))

    def get_affinity(self) -> set[int]:
        return os.sched_getaffinity(0)

    def set_affinity(self, cpus: set[int]) -> None:
        os.sched_setaffinity(0, cpus)

    def other_threads(self) -> list[int]:
        """This process's threads but the calling one (e.g. a driver's ZeroMQ I/O thread)."""
        me = threading.get_native_id()
        return [int(t) for t in os.listdir("/proc/self/task") if int(t) != me]

    def get_thread(self, tid: int) -> tuple[int, int, set[int]]:
        return (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority,
                os.sched_getaffinity(tid))

    def set_thread(self, tid: int, policy: int, priority: int, cpus: set[int]) -> None:
        os.sched_setaffinity(tid, cpus)
        os.sched_setscheduler(tid, policy, os.sched_param(priority))

    def foreign_tasks(self) -> list[int]:
        """The threads of every other process on the machine: not this process's, nor its
        descendants' (the emulator child and the companion place themselves)."""
        parent: dict[int, int] = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat", "rb") as f:
                        parent[int(entry)] = int(f.read().rsplit(b")", 1)[1].split()[1])
                except (OSError, ValueError, IndexError):
                    continue  # ended meanwhile
        ours = {os.getpid()}
        grew = True  # to a fixed point: a descendant's pid may be lower than its parent's
        while grew:
            grew = False
            for pid, ppid in parent.items():
                if ppid in ours and pid not in ours:
                    ours.add(pid)
                    grew = True
        tasks = []
        for pid in parent.keys() - ours:
            with contextlib.suppress(OSError):
                tasks += [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        return tasks

    def get_task_affinity(self, tid: int) -> set[int]:
        return os.sched_getaffinity(tid)

    def set_task_affinity(self, tid: int, cpus: set[int]) -> None:
        os.sched_setaffinity(tid, cpus)

    def mlockall(self) -> None:
        self._check(self.libc().mlockall(_MCL_CURRENT | _MCL_FUTURE))

    def munlockall(self) -> None:
        self._check(self.libc().munlockall())

    def get_timer_slack(self) -> int:
        return int(self.libc().prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))

    def set_timer_slack(self, ns: int) -> None:
        self._check(self.libc().prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0))

    def rusage_buffer(self) -> Any:
        """A ``struct rusage`` (18 longs on Linux) for :meth:`thread_rusage` to fill."""
        return (ctypes.c_long * 18)()

    def thread_rusage(self, out: Any) -> None:
        """getrusage(RUSAGE_THREAD) into ``out`` (no Python object per call but the int)."""
        self.libc().getrusage(1, ctypes.byref(out))

    def open_probe(self, path: str) -> int:
        return os.open(path, os.O_RDONLY)

    def read_probe(self, fd: int, buffer: bytearray) -> int:
        """Read a /proc file from its start into a preallocated buffer; the length read."""
        return os.preadv(fd, [buffer], 0)

    def close_probe(self, fd: int) -> None:
        os.close(fd)

    def hold_dma_latency(self) -> Any:
        """Hold /dev/cpu_dma_latency at 0 us while the returned file is open."""
        return hold_dma_latency(DMA_LATENCY_PATH)


def _report(message: str) -> None:
    print(f"rtloop: {message}", file=sys.stderr)


# A row of StallProbe.rows: the tick, its lateness, the previous tick's phases (ns), the
# thread's rusage deltas from the previous wake-up to this one, and the window of the /proc reads.
STALL_FIELDS = ("tick", "wake_ns", "lateness", "read", "control", "write", "publish", "minflt",
                "majflt", "nvcsw", "nivcsw", "base_ns", "after_ns")
_RUSAGE = {"minflt": 8, "majflt": 9, "nvcsw": 16, "nivcsw": 17}  # struct rusage, in longs
USER_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
_CPU_COLUMNS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


class StallProbe:
    """Explains the stalls of a realtime run, at a tiny cost per tick, off by default.

    Per tick (after the wake-up): one getrusage(RUSAGE_THREAD) into one of two preallocated
    structs, so the deltas between two wake-ups (the previous tick's compute and this sleep)
    are at hand. Every ``every`` ticks, before the sleep (in the slack): the loop thread's
    ``/proc/thread-self/schedstat`` (run time, run-queue wait) and ``/proc/stat`` (each CPU's
    busy, IRQ and steal time) into a baseline buffer. A stall (lateness, or the previous tick's
    compute, above ``threshold_ns``) copies the baseline into its slot and, before the next
    sleep, reads the same files after it. Nothing is parsed, printed or grown during the run:
    ``capacity`` slots are allocated at start, further stalls are only counted; ``summary()``
    parses and classifies them at the end.
    """

    FILES = (("/proc/thread-self/schedstat", 256), ("/proc/stat", 16384))

    def __init__(self, threshold_ns: int, system: System, now: Callable[[], int],
                 capacity: int = 256, every: int = 20) -> None:
        self.threshold_ns, self.system, self.now = threshold_ns, system, now
        self.capacity, self.every = capacity, every
        width = len(STALL_FIELDS)
        self.rows = array("q", bytes(8 * width * capacity))
        self.lengths = array("q", bytes(8 * 4 * capacity))  # before/after length per file
        self.before = [[bytearray(n) for _, n in self.FILES] for _ in range(capacity)]
        self.after = [[bytearray(n) for _, n in self.FILES] for _ in range(capacity)]
        # Two baselines, so a stall in the compute before a fresh baseline has an older one.
        self.base = [[bytearray(n) for _, n in self.FILES] for _ in range(2)]
        self.base_lengths = [[0, 0], [0, 0]]
        self.base_tick, self.base_ns = [-1, -1], [0, 0]
        self.usage = [system.rusage_buffer(), system.rusage_buffer()]
        self.flip = 0
        self.recorded = 0  # stalls with a slot
        self.seen = 0  # all stalls
        self.pending = -1  # the slot whose after-reads are due before the next sleep
        self.fds: list[int] = []

    def open(self) -> None:
        self.fds = [self.system.open_probe(path) for path, _ in self.FILES]
        self.system.thread_rusage(self.usage[self.flip])

    def close(self) -> None:
        while self.fds:
            self.system.close_probe(self.fds.pop())

    def before_sleep(self, tick: int) -> None:
        """In the slack before the sleep: a pending stall's after-reads, a periodic baseline."""
        read, fds = self.system.read_probe, self.fds
        slot = self.pending
        if slot >= 0:
            after = self.after[slot]
            self.lengths[4 * slot + 2] = read(fds[0], after[0])
            self.lengths[4 * slot + 3] = read(fds[1], after[1])
            self.rows[len(STALL_FIELDS) * (slot + 1) - 1] = self.now()
            self.pending = -1
        if tick % self.every == 0:
            b = (tick // self.every) & 1
            base, lengths = self.base[b], self.base_lengths[b]
            self.base_ns[b] = self.now()
            lengths[0] = read(fds[0], base[0])
            lengths[1] = read(fds[1], base[1])
            self.base_tick[b] = tick

    def after_wake(self, tick: int, wake_ns: int, lateness_ns: int, timing: TimingStats,
                   ) -> None:
        """After the wake-up of ``tick``: the rusage deltas; a stall takes a slot."""
        self.flip ^= 1
        now_usage, last_usage = self.usage[self.flip], self.usage[self.flip ^ 1]
        self.system.thread_rusage(now_usage)
        compute = (timing.last_read + timing.last_control + timing.last_write
                   + timing.last_publish)
        if lateness_ns <= self.threshold_ns and compute <= self.threshold_ns:
            return
        self.seen += 1
        if self.recorded >= self.capacity:
            return
        slot = self.recorded
        self.recorded += 1
        # The newest baseline taken before the previous tick's compute (tick < this one).
        b = 0 if self.base_tick[0] > self.base_tick[1] else 1
        if self.base_tick[b] >= tick or self.base_tick[b] < 0:
            b ^= 1
        rows, i = self.rows, len(STALL_FIELDS) * slot
        rows[i], rows[i + 1], rows[i + 2] = tick, wake_ns, lateness_ns
        rows[i + 3], rows[i + 4] = timing.last_read, timing.last_control
        rows[i + 5], rows[i + 6] = timing.last_write, timing.last_publish
        for j, index in enumerate(_RUSAGE.values()):
            rows[i + 7 + j] = now_usage[index] - last_usage[index]
        if 0 <= self.base_tick[b] < tick + 1:
            before = self.before[slot]
            for f in range(len(self.FILES)):
                n = self.base_lengths[b][f]
                before[f][:n] = self.base[b][f][:n]
                self.lengths[4 * slot + f] = n
            rows[i + 11] = self.base_ns[b]
        self.pending = slot

    # ------------------------------------------------------------------ at the end

    def summary(self, cpu: int = -1) -> dict[str, Any]:
        """The stalls, parsed: counts per cause and one record each (the first ``capacity``)."""
        records = [self.record(slot, cpu) for slot in range(self.recorded)]
        causes: dict[str, int] = {}
        for r in records:
            causes[r["cause"]] = causes.get(r["cause"], 0) + 1
        return {"threshold_us": self.threshold_ns / 1e3, "stalls": self.seen,
                "recorded": self.recorded, "causes": causes, "records": records}

    def record(self, slot: int, cpu: int = -1) -> dict[str, Any]:
        width = len(STALL_FIELDS)
        row = dict(zip(STALL_FIELDS, self.rows[width * slot:width * (slot + 1)]))
        out: dict[str, Any] = {"tick": row["tick"], "wake_ns": row["wake_ns"],
                               "lateness_us": row["lateness"] / 1e3}
        out.update({f"{p}_us": row[p] / 1e3 for p in ("read", "control", "write", "publish")})
        out.update({k: row[k] for k in _RUSAGE})
        n = self.lengths[4 * slot:4 * slot + 4]
        before, after = self.before[slot], self.after[slot]
        if n[0] and n[2] and row["after_ns"] > row["base_ns"] > 0:
            window_ns = row["after_ns"] - row["base_ns"]
            out["window_ms"] = window_ns / 1e6
            run0, wait0 = _schedstat(before[0][:n[0]])
            run1, wait1 = _schedstat(after[0][:n[2]])
            out["ran_us"], out["runqueue_wait_us"] = (run1 - run0) / 1e3, (wait1 - wait0) / 1e3
            cpus0, cpus1 = _cpu_times(before[1][:n[1]]), _cpu_times(after[1][:n[3]])
            out["cpus"] = {}
            for name, t1 in cpus1.items():
                t0 = cpus0.get(name, t1)
                d = {c: (t1[c] - t0[c]) * 1e3 / USER_HZ for c in _CPU_COLUMNS}  # ms
                total = sum(d.values())  # 0: no tick of this CPU accounted in the window
                busy = round(100 * (total - d["idle"]) / total, 1) if total else 0.0
                out["cpus"][name] = {"busy_pct": busy,
                                     "irq_ms": d["irq"] + d["softirq"], "steal_ms": d["steal"]}
        out["cause"] = classify(out, self.threshold_ns / 1e3, cpu)
        return out


def _schedstat(data: bytes | bytearray) -> tuple[int, int]:
    run, wait, *_ = data.split()
    return int(run), int(wait)


def _cpu_times(data: bytes | bytearray) -> dict[str, dict[str, int]]:
    out = {}
    for line in bytes(data).decode("ascii", "replace").splitlines():
        name, *values = line.split()
        if not name.startswith("cpu") or name == "cpu":
            continue
        out[name] = dict(zip(_CPU_COLUMNS, map(int, values)))
    return out


def classify(stall: dict[str, Any], threshold_us: float, cpu: int = -1) -> str:
    """The likeliest cause of one stall record (see bench/README.md, "Stalls"):

    - ``compute: PHASE``: the previous tick computed longer than the threshold in PHASE (for
      read/write through a link, the peer's share is in it), `` (page faults)`` if it faulted;
    - ``page faults``: the thread faulted between the two wake-ups (ours: memory not prefaulted);
    - ``steal (VM)``: the hypervisor reported steal time on the loop's CPU in the window;
    - ``preempted (kernel)``: the thread was runnable and waited on the run queue (a higher
      priority task: a kernel thread, an IRQ thread) or was switched out involuntarily;
    - ``late wake-up (VM)``: none of these: the thread neither ran nor waited on the run queue,
      the timer fired late, which on this guest is the vCPU not running (steal is accounted in
      10 ms ticks and misses shorter episodes).
    """
    faults = stall.get("minflt", 0) or stall.get("majflt", 0)
    phases = {p: stall[f"{p}_us"] for p in ("read", "control", "write", "publish")}
    if sum(phases.values()) > threshold_us:
        cause = "compute: " + max(phases, key=lambda p: phases[p])
        return cause + " (page faults)" if faults else cause
    if faults:
        return "page faults"
    cpus = stall.get("cpus", {})
    mine = cpus.get(f"cpu{cpu}") if cpu >= 0 else None
    if (mine or {}).get("steal_ms", 0) > 0 or (cpu < 0 and any(
            c["steal_ms"] > 0 for c in cpus.values())):
        return "steal (VM)"
    if stall.get("nivcsw", 0) or stall.get("runqueue_wait_us", 0) > threshold_us / 2:
        return "preempted (kernel)"
    return "late wake-up (VM)"


def isolate_cpu(cpu: int, system: System) -> dict[int, set[int]]:
    """Move every thread of every other process off ``cpu`` (``[run.realtime] isolate``);
    returns what was moved, with the mask each had, for :func:`give_back`. A thread pinned to
    ``cpu`` alone is left; one that ended meanwhile, or a per-CPU kernel thread, is skipped."""
    moved: dict[int, set[int]] = {}
    for tid in system.foreign_tasks():
        try:
            cpus = system.get_task_affinity(tid)
            if cpu in cpus and cpus != {cpu}:
                system.set_task_affinity(tid, cpus - {cpu})
                moved[tid] = cpus
        except OSError:
            continue
    return moved


def give_back(moved: dict[int, set[int]], system: System) -> None:
    """Each moved thread its mask again (one that ended meanwhile is skipped)."""
    for tid, cpus in moved.items():
        with contextlib.suppress(OSError):
            system.set_task_affinity(tid, cpus)


ISOLATED_FILE = "isolated.json"  # in a run's shared-memory folder: what isolate moved
MAX_ISOLATED_BYTES = 1 << 20


def write_isolated(directory: Path, moved: dict[int, set[int]]) -> None:
    """Write what :func:`isolate_cpu` moved (thread id -> its mask) into ``directory`` (the
    run's folder), whole or not at all, for :func:`give_back_isolated`."""
    path = directory / ISOLATED_FILE
    part = path.with_suffix(".part")
    part.write_text(json.dumps({str(tid): sorted(cpus) for tid, cpus in moved.items()}))
    part.rename(path)


def give_back_isolated(directory: Path, system: System | None = None) -> int:
    """The masks :func:`write_isolated` recorded in ``directory``, given back (by the run's
    companion, when the loop's process died before its own undo); how many threads. A file
    that is missing, too large or not such a map gives nothing back."""
    path = directory / ISOLATED_FILE
    try:
        if path.stat().st_size > MAX_ISOLATED_BYTES:
            return 0
        data = json.loads(path.read_text())
        moved = {int(tid): {int(c) for c in cpus} for tid, cpus in data.items()}
    except (OSError, ValueError, TypeError, AttributeError):
        return 0
    give_back(moved, system or System())
    return len(moved)


class RealtimeClock:
    """Deadlines on an integer-ns grid from ``start()``; see the module docstring."""

    name = "realtime"

    def __init__(self, period: float, settings: RealtimeSettings | None = None,
                 overrun: OverrunSettings | None = None, *,
                 now: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep,
                 system: System | None = None,
                 report: Callable[[str], None] = _report) -> None:
        # The period as an exact rational number of ns (1/60 s stays 50000000/3 ns), so that
        # every deadline is exact integer arithmetic: no drift over any number of ticks.
        period_ns = (Fraction(period) * 10**9).limit_denominator(10**6)
        self._num, self._den = period_ns.numerator, period_ns.denominator
        self.period_ns = round(period_ns)
        self.settings = settings or RealtimeSettings()
        self.overrun = overrun or OverrunSettings()
        self.now, self.sleep = now, sleep
        self.system = system or System()
        self.report = report
        self.timing = TimingStats(self.period_ns)
        self.timing.policy = self.overrun.policy
        self.start_ns = 0
        self.busy_wait_ns = 0
        self.consecutive = 0
        self.stalls: StallProbe | None = None
        self._undo: list[tuple[str, Callable[[], None]]] = []
        #: Told what ``isolate`` moved (thread id -> its mask), as soon as it is moved: the
        #: run's companion gives the masks back if this process dies before its own undo.
        self.on_isolated: Callable[[dict[int, set[int]]], None] | None = None

    # ------------------------------------------------------------------ the schedule

    def start(self) -> None:
        """Ask the OS for what ``settings`` names, then put tick 0 due now."""
        self._set_up()
        self.consecutive = 0
        self.start_ns = self.now()

    def deadline(self, tick: int) -> int:
        """When tick ``tick`` is due (ns on the time source): ``t0 + floor(tick * period)``."""
        return self.start_ns + tick * self._num // self._den

    def wait(self, tick: int) -> int:
        """Return when tick ``tick`` is due; its lateness (ns) goes into ``timing``."""
        now, deadline = self.now, self.start_ns + tick * self._num // self._den
        stalls = self.stalls
        if stalls is not None:
            stalls.before_sleep(tick)
        t = now()
        wake = deadline - self.busy_wait_ns
        if t < wake:
            self.sleep((wake - t) * 1e-9)
            t = now()
        while t < deadline:  # the last busy_wait_ns (0 without SCHED_FIFO: at most a few ns)
            t = now()
        lateness = t - deadline
        self.timing.woke(t, lateness)
        if stalls is not None:
            stalls.after_wake(tick, t, lateness, self.timing)
        return lateness

    def next_tick(self, tick: int) -> int:
        """The overrun policy: the tick to run after ``tick``. An overrun is tick ``tick``
        ending after tick ``tick + 1`` was due. Raises FaultError (OVERRUN) when ``trip``
        reaches a limit."""
        following = tick + 1
        t = self.now()
        due = self.start_ns + following * self._num // self._den
        if t <= due:
            self.consecutive = 0
            return following
        self.consecutive += 1
        policy = self.overrun.policy
        if policy == "catch_up":
            self.timing.overran(tick, 0)
            return following
        # The first grid point still ahead: the least j with floor(j * period) > t - t0.
        ahead = -(-(t - self.start_ns + 1) * self._den // self._num)
        self.timing.overran(tick, ahead - following)
        if policy == "trip":
            self._check_trip(tick, t - due)
        return ahead

    def _check_trip(self, tick: int, late_ns: int) -> None:
        limits = self.overrun
        total = self.timing.overruns
        if self.consecutive >= limits.consecutive or 0 < limits.total <= total:
            raise FaultError(
                f"tick {tick} overran: it ended {late_ns / 1e3:.0f} us after tick {tick + 1} "
                f"was due; {self.consecutive} overruns in a row (limit {limits.consecutive}), "
                f"{total} in all (limit {limits.total or 'none'}); run.overrun.policy = 'trip'",
                ExitCode.OVERRUN)

    def stop(self) -> None:
        """Undo every set-up step that was granted, last first."""
        while self._undo:
            name, undo = self._undo.pop()
            try:
                undo()
            except (OSError, ValueError) as exc:
                self.report(f"realtime: could not undo {name}: {exc}")

    # ------------------------------------------------------------------ the set-up

    def _set_up(self) -> None:
        s, system = self.settings, self.system
        granted: list[str] = []
        refused: dict[str, str] = {}

        def attempt(name: str, do: Callable[[], Any], undo: Callable[[Any], None]) -> bool:
            try:
                state = do()
            except (OSError, ValueError) as exc:
                reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
                refused[name] = reason
                self.report(f"realtime: {name} refused ({reason}); the run goes on without it")
                return False
            granted.append(name)
            self._undo.append((name, lambda: undo(state)))
            return True

        if s.cpu >= 0:
            def pin() -> set[int]:
                before = system.get_affinity()
                system.set_affinity({s.cpu})
                return before
            attempt(f"cpu {s.cpu} affinity", pin, system.set_affinity)
        fifo = False
        if s.priority > 0:
            def raise_priority() -> tuple[int, int]:
                before = system.get_scheduler()
                system.set_scheduler(os.SCHED_FIFO, s.priority)
                return before
            fifo = attempt(f"SCHED_FIFO {s.priority}", raise_priority,
                           lambda before: system.set_scheduler(*before))
        if fifo and s.place_threads and s.priority > 1:
            def place() -> dict[int, tuple[int, int, set[int]]]:
                before = {tid: system.get_thread(tid) for tid in system.other_threads()}
                cpus = {s.cpu} if s.cpu >= 0 else system.get_affinity()
                placed: dict[int, tuple[int, int, set[int]]] = {}
                try:
                    for tid, state in before.items():
                        system.set_thread(tid, os.SCHED_FIFO, s.priority - 1, cpus)
                        placed[tid] = state
                except OSError:
                    restore(placed)
                    raise
                return placed

            def restore(placed: dict[int, tuple[int, int, set[int]]]) -> None:
                for tid, state in placed.items():
                    with contextlib.suppress(ProcessLookupError):  # the thread has ended
                        system.set_thread(tid, *state)
            attempt(f"other threads at SCHED_FIFO {s.priority - 1}", place, restore)
        if s.cpu >= 0 and s.isolate:
            def isolate() -> dict[int, set[int]]:
                moved = isolate_cpu(s.cpu, system)
                if self.on_isolated is not None:
                    self.on_isolated(moved)
                return moved
            attempt(f"other processes off cpu {s.cpu}", isolate,
                    lambda moved: give_back(moved, system))
        # Spinning only pays under SCHED_FIFO: a SCHED_OTHER thread is preempted mid-spin.
        self.busy_wait_ns = round(s.busy_wait_us * 1e3) if fifo else 0
        if s.mlockall:
            attempt("mlockall", system.mlockall, lambda _: system.munlockall())
        if s.cpu_dma_latency:
            attempt("cpu_dma_latency 0", system.hold_dma_latency, lambda f: f.close())

        def slack() -> int:
            before = system.get_timer_slack()
            system.set_timer_slack(1)
            return before
        attempt("timer slack 1 ns", slack, system.set_timer_slack)
        if s.gc_freeze:
            def freeze() -> bool:
                enabled = gc.isenabled()
                gc.collect()
                gc.freeze()
                gc.disable()
                return enabled

            def thaw(enabled: bool) -> None:
                gc.unfreeze()
                if enabled:
                    gc.enable()
            attempt("gc frozen", freeze, thaw)
        if s.stall_us > 0:
            def probe() -> StallProbe:
                stalls = StallProbe(round(s.stall_us * 1e3), system, self.now)
                stalls.open()
                self.stalls = self.timing.stalls = stalls
                return stalls

            def unprobe(stalls: StallProbe) -> None:
                stalls.close()  # its records stay for timing.summary()
                self.stalls = None
            attempt(f"stall probe {s.stall_us:g} us", probe, unprobe)
        self.timing.setup = {"granted": granted, "refused": refused,
                             "busy_wait_us": self.busy_wait_ns / 1e3, "cpu": s.cpu}


CLOCKS = {"lockstep": LockstepClock, "realtime": RealtimeClock}


def make_clock(name: str, period: float, realtime: RealtimeSettings | None = None,
               overrun: OverrunSettings | None = None, **options: Any,
               ) -> LockstepClock | RealtimeClock:
    """The clock called ``name``; ``realtime``/``overrun`` (and ``options``: ``now``, ``sleep``,
    ``system``, ``report``) apply to the realtime clock only."""
    if name == "lockstep":
        return LockstepClock(period)
    return CLOCKS[name](period, realtime, overrun, **options)
