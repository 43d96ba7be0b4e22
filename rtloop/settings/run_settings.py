"""``[run]``: how long, how fast, which clock, which seed, where the log goes; ``[run.realtime]``
and ``[run.overrun]`` for the ``realtime`` clock; ``[run.companion]``, how long the loop waits on
its companion process.

Below the schema (:mod:`rtloop.config.schema`): the clock reads these settings, and the emulator
reads the run's period, clock and seed from the same table with the same checks and defaults.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field

from rtloop.settings.declare import Section, read_setting, read_settings, setting

OVERRUN_POLICIES = ("skip", "catch_up", "trip")
CLOCKS = ("lockstep", "realtime")
EMULATOR_CPUS = ("same", "other")


@dataclass(frozen=True)
class RealtimeSettings:
    """``[run.realtime]``: what the ``realtime`` clock asks of the OS for the run (each step
    that is refused is reported once and the run goes on; all are undone at the end)."""

    priority: int = setting(80, "SCHED_FIFO priority of the loop thread; 0: SCHED_OTHER",
                            ge=0, le=99)
    cpu: int = setting(-1, "pin the loop thread to this CPU; -1: leave it",
                       ge=-1, le=4095)
    mlockall: bool = setting(True, "lock all pages in RAM (no page faults at tick time)")
    gc_freeze: bool = setting(True, "gc.collect(); gc.freeze(); gc.disable() for the run")
    cpu_dma_latency: bool = setting(True, "hold /dev/cpu_dma_latency at 0 (no deep C-states)")
    busy_wait_us: float = setting(250.0, "spin before each deadline (SCHED_FIFO only); "
                                         "< the period", ge=0.0)
    # The process's other threads (a driver's ZeroMQ I/O thread, which every exchange with the
    # emulator goes through) on the loop's CPU at SCHED_FIFO one below the loop: they run while
    # the loop waits on them, never behind the other CPU's load.
    place_threads: bool = setting(True, "the other threads of the loop's process on cpu at "
                                        "SCHED_FIFO priority - 1")
    # The emulator child's SCHED_FIFO priority in a realtime run: with ``cpu`` set it runs on
    # the other CPUs, so the loop waits on a peer that stress on its own CPU cannot delay.
    emulator_priority: int = setting(-1, "the emulator child's SCHED_FIFO priority; -1: "
                                         "priority - 1, 0: SCHED_OTHER", ge=-1, le=99)
    # Where the emulator child runs when ``cpu`` is set: "same" (the loop's CPU: it runs while
    # the loop sleeps, and an exchange never waits on another vCPU, which on a VM the host may
    # deschedule for milliseconds, or on another CPU's kernel work that a non-preemptible
    # kernel finishes first) or "other" (the CPUs other than the loop's: its physics steps'
    # timer never interrupts the loop's CPU, but it shares that CPU's load). Measured with the
    # card's scans over shm (bench/README.md), "same" had the tighter tick.
    emulator_cpu: str = setting("same", "the emulator child's CPU when cpu is set: the loop's "
                                        "(same) or the others (other)",
                                choices=EMULATOR_CPUS)
    # As `tuna --isolate` or a cpuset shield would (no isolcpus on a VM one cannot boot): the
    # kernel here is preempt=none, so a task of another process inside a system call on the
    # loop's CPU keeps it until it leaves the kernel (the "preempted (kernel)" stalls of
    # bench/README.md). Per-CPU kernel threads cannot move; a task pinned to that CPU alone is
    # left; this process's descendants (the emulator, the companion) place themselves.
    isolate: bool = setting(False, "with cpu set: move the other processes' threads off it "
                                   "for the run (given back at the end)")
    stall_us: float = setting(0.0, "> 0: explain every tick later, or after a tick longer, "
                                   "than this (us); 0: off", ge=0.0, le=1e6)

    @property
    def emulator_fifo(self) -> int:
        """The emulator child's SCHED_FIFO priority; 0: SCHED_OTHER."""
        if self.emulator_priority >= 0:
            return self.emulator_priority
        return max(0, self.priority - 1)


@dataclass(frozen=True)
class OverrunSettings:
    """``[run.overrun]``: what the ``realtime`` clock does when a tick ends after the next one
    was due. ``skip``: count the missed grid points and keep the phase; ``catch_up``: run the
    late ticks back to back; ``trip``: like skip, but stop safely (exit 7) after
    ``consecutive`` overruns in a row or ``total`` in all (0: no total limit)."""

    policy: str = setting("skip", "what follows an overrun", choices=OVERRUN_POLICIES)
    consecutive: int = setting(3, "trip: stop after this many overruns in a row", ge=1)
    total: int = setting(0, "trip: ... or after this many in all; 0: no limit", ge=0)


@dataclass(frozen=True)
class CompanionSettings:
    """``[run.companion]``: how long the loop gives its companion process (the run log,
    telemetry, the control channel: :mod:`rtloop.runner.companion`) before its silence stops the run
    safely with exit 8."""

    # Each realtime tick reads the out-ring's reader index (memory only): records waiting and
    # the index still for this long of the loop's own running time is a companion killed,
    # stopped or stuck. In lockstep the tick waits for the companion instead.
    stale_ms: float = setting(100.0, "realtime: the companion taking no tick for this long "
                                     "stops the run (exit 8); at least two periods",
                              ge=1.0, le=60_000.0)
    end_wait: float = setting(5.0, "s the end of a run waits for the companion to finish the "
                                   "log while it makes no progress; then exit 8",
                              gt=0.0, le=600.0)


@dataclass(frozen=True)
class RunSettings:
    """``[run]``: how long, how fast, which clock, which seed, where the log goes."""

    duration: float = setting(MISSING, "s of trajectory, at least one period",
                              gt=0.0, le=7 * 24 * 3600.0)
    period: float = setting(0.005, "s, the control period", gt=0.0, le=1.0)
    clock: str = setting("lockstep", "lockstep (virtual time) or realtime", choices=CLOCKS)
    seed: int = setting(1, "the seed of every noise source", ge=0, le=2**63 - 1)
    out: str = setting("runs", "the directory of the run logs")
    table_dirs: tuple[str, ...] = setting((), "directories besides the config's own where its "
                                              "table files may be read")
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)
    overrun: OverrunSettings = field(default_factory=OverrunSettings)
    companion: CompanionSettings = field(default_factory=CompanionSettings)

    @property
    def ticks(self) -> int:
        """Number of control ticks: t = 0, T, ..., duration - T."""
        return int(round(self.duration / self.period))


def parse_run(s: Section) -> RunSettings:
    period = read_setting(RunSettings, s, "period")
    overrun = s.section("overrun")
    run = read_settings(RunSettings, s, period=period,
                        realtime=_parse_realtime(s.section("realtime"), period),
                        overrun=read_settings(OverrunSettings, overrun),
                        companion=_parse_companion(s.section("companion"), period))
    if run.duration < period:
        raise s.error("duration", f"must be at least one period ({period:g} s)")
    overrun.finish()
    s.finish()
    return run


def _parse_realtime(s: Section, period: float) -> RealtimeSettings:
    settings = read_settings(RealtimeSettings, s)
    if settings.busy_wait_us * 1e-6 >= period:
        raise s.error("busy_wait_us", f"must be less than run.period = {period * 1e6:g} us "
                                      f"(got {settings.busy_wait_us:g})")
    s.finish()
    return settings


def _parse_companion(s: Section, period: float) -> CompanionSettings:
    settings = read_settings(CompanionSettings, s)
    if settings.stale_ms * 1e-3 < 2 * period:
        raise s.error("stale_ms", f"must be at least two periods ({2e3 * period:g} ms; got "
                                  f"{settings.stale_ms:g})")
    s.finish()
    return settings
