"""``[run]``: how long, how fast, which clock, which seed, where the log goes; ``[run.realtime]``
and ``[run.overrun]`` for the ``realtime`` clock.

Below the schema (:mod:`rtloop.config`): the clock reads these settings, and the emulator reads
the run's period, clock and seed from the same table with the same checks and defaults.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rtloop.settings import Section

OVERRUN_POLICIES = ("skip", "catch_up", "trip")


@dataclass(frozen=True)
class RealtimeSettings:
    """``[run.realtime]``: what the ``realtime`` clock asks of the OS for the run (each step
    that is refused is reported once and the run goes on; all are undone at the end)."""

    priority: int = 80  # SCHED_FIFO priority of the loop thread, 1..99; 0: stay SCHED_OTHER
    cpu: int = -1  # pin the loop thread to this CPU; -1: leave the affinity as it is
    mlockall: bool = True  # lock all pages in RAM (no page faults at tick time)
    gc_freeze: bool = True  # gc.collect(); gc.freeze(); gc.disable() for the run
    cpu_dma_latency: bool = True  # hold /dev/cpu_dma_latency at 0 (no deep C-states)
    busy_wait_us: float = 250.0  # sleep to deadline - this, then spin; only under SCHED_FIFO


@dataclass(frozen=True)
class OverrunSettings:
    """``[run.overrun]``: what the ``realtime`` clock does when a tick ends after the next one
    was due. ``skip``: count the missed grid points and keep the phase; ``catch_up``: run the
    late ticks back to back; ``trip``: like skip, but stop safely (exit 7) after
    ``consecutive`` overruns in a row or ``total`` in all (0: no total limit)."""

    policy: str = "skip"
    consecutive: int = 3
    total: int = 0


@dataclass(frozen=True)
class RunSettings:
    """``[run]``: how long, how fast, which clock, which seed, where the log goes."""

    duration: float
    period: float
    clock: str
    seed: int
    out: str
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)
    overrun: OverrunSettings = field(default_factory=OverrunSettings)

    @property
    def ticks(self) -> int:
        """Number of control ticks: t = 0, T, ..., duration - T."""
        return int(round(self.duration / self.period))


CLOCKS = ("lockstep", "realtime")


def parse_run(s: Section) -> RunSettings:
    period = s.number("period", 0.005, gt=0.0, le=1.0)
    duration = s.number("duration", gt=0.0, le=7 * 24 * 3600.0)
    if duration < period:
        raise s.error("duration", f"must be at least one period ({period:g} s)")
    run = RunSettings(
        duration=duration,
        period=period,
        clock=s.string("clock", "lockstep", choices=CLOCKS),
        seed=s.integer("seed", 1, ge=0, le=2**63 - 1),
        out=s.string("out", "runs"),
        realtime=_parse_realtime(s.section("realtime"), period),
        overrun=_parse_overrun(s.section("overrun")),
    )
    s.finish()
    return run


def _parse_realtime(s: Section, period: float) -> RealtimeSettings:
    d = RealtimeSettings()
    busy_wait_us = s.number("busy_wait_us", d.busy_wait_us, ge=0.0)
    if busy_wait_us * 1e-6 >= period:
        raise s.error("busy_wait_us", f"must be less than run.period = {period * 1e6:g} us "
                                      f"(got {busy_wait_us:g})")
    settings = RealtimeSettings(
        priority=s.integer("priority", d.priority, ge=0, le=99),
        cpu=s.integer("cpu", d.cpu, ge=-1, le=4095),
        mlockall=s.boolean("mlockall", d.mlockall),
        gc_freeze=s.boolean("gc_freeze", d.gc_freeze),
        cpu_dma_latency=s.boolean("cpu_dma_latency", d.cpu_dma_latency),
        busy_wait_us=busy_wait_us,
    )
    s.finish()
    return settings


def _parse_overrun(s: Section) -> OverrunSettings:
    d = OverrunSettings()
    settings = OverrunSettings(
        policy=s.string("policy", d.policy, choices=OVERRUN_POLICIES),
        consecutive=s.integer("consecutive", d.consecutive, ge=1),
        total=s.integer("total", d.total, ge=0),
    )
    s.finish()
    return settings
