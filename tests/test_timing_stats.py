"""Timing statistics against known input: log-scale bins, percentiles within one bin, Welford,
the period from wake-up times, the flat live map and the printed summary."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtloop.core.timing import (
    NBINS,
    LogHistogram,
    TimingStats,
    Welford,
    bin_index,
    bin_range,
    format_summary,
)


def test_bins_tile_the_line_without_gaps_and_are_at_most_one_32nd_wide():
    previous_high = 0
    for index in range(NBINS):
        low, high = bin_range(index)
        assert low == previous_high, index
        assert bin_index(low) == index and bin_index(high - 1) == index
        if low >= 64:
            assert (high - low) / low <= 1 / 32
        previous_high = high


def test_values_beyond_the_last_bin_keep_an_exact_maximum():
    h = LogHistogram()
    h.record(10**16)  # 116 days in ns: into the last bin
    h.record(-5)  # a negative value counts as 0
    assert h.counts[NBINS - 1] == 1 and h.counts[0] == 1
    assert h.max == 10**16 and h.min == 0
    assert h.percentiles((1.0,)) == [10**16]


def test_known_latencies_give_known_percentiles():
    h = LogHistogram()
    for value, n in ((1_000, 990), (50_000, 9), (2_000_000, 1)):
        for _ in range(n):
            h.record(value)
    p50, p99, p999, p100 = h.percentiles((0.5, 0.99, 0.999, 1.0))
    assert bin_index(p50) == bin_index(1_000) and bin_index(p99) == bin_index(1_000)
    assert bin_index(p999) == bin_index(50_000)  # rank 999 is the last 50 us value
    assert p100 == 2_000_000 == h.max
    assert h.count == 1000 and h.min == 1_000
    assert h.mean() == (990 * 1_000 + 9 * 50_000 + 2_000_000) / 1000
    summary = h.summary_us()
    assert summary["max"] == 2000.0 and summary["min"] == 1.0


def test_an_empty_histogram_reads_zero():
    assert LogHistogram().percentiles((0.5, 0.99)) == [0, 0]
    assert LogHistogram().summary_us()["p99"] == 0.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=10**10), min_size=1, max_size=300),
       st.sampled_from([0.01, 0.5, 0.9, 0.99, 0.999, 1.0]))
def test_percentiles_fall_in_the_bin_of_the_exact_percentile(values, q):
    h = LogHistogram()
    for v in values:
        h.record(v)
    exact = int(np.percentile(values, 100 * q, method="inverted_cdf"))
    (got,) = h.percentiles((q,))
    assert bin_index(got) == bin_index(exact)
    assert min(values) <= got <= max(values)


def test_percentiles_of_a_large_lognormal_sample():
    rng = np.random.default_rng(4)
    values = rng.lognormal(mean=math.log(3_000), sigma=1.5, size=100_000).astype(np.int64)
    h = LogHistogram()
    for v in values.tolist():
        h.record(v)
    for q in (0.5, 0.99, 0.999):
        exact = int(np.percentile(values, 100 * q, method="inverted_cdf"))
        (got,) = h.percentiles((q,))
        low, high = bin_range(bin_index(exact))
        assert low <= got < high
    assert h.max == int(values.max()) and h.count == len(values)
    assert len(h.counts) == NBINS  # constant memory, whatever the number of samples


def test_welford_matches_numpy():
    rng = np.random.default_rng(7)
    xs = 5e6 + rng.normal(0.0, 300.0, size=10_000)
    w = Welford()
    for x in xs.tolist():
        w.add(x)
    assert w.count == len(xs)
    assert w.mean == pytest.approx(xs.mean(), rel=1e-12)
    assert w.std == pytest.approx(xs.std(ddof=1), rel=1e-9)
    assert Welford().std == 0.0


def test_period_comes_from_successive_wake_ups():
    stats = TimingStats(5_000_000)
    wakes = [0, 5_000_010, 10_000_000, 20_000_500]  # the third tick was missed
    for wake in wakes:
        stats.woke(wake, wake % 5_000_000)
    intervals = np.diff(wakes)
    assert stats.ticks == 4
    assert stats.period.mean == pytest.approx(intervals.mean())
    assert stats.period.std == pytest.approx(intervals.std(ddof=1))
    assert stats.lateness.max == 500


def test_phases_and_overruns_are_counted():
    stats = TimingStats(5_000_000)
    stats.phases(1_000, 2_000, 3_000, 500)
    stats.phases(1_000, 2_000, 3_000, 500)
    stats.overran(7, 2)
    stats.overran(9, 0)
    assert stats.tick.max == 6_500 and stats.phase["write"].count == 2
    assert (stats.overruns, stats.missed) == (2, 2)
    assert (stats.first_overrun_tick, stats.last_overrun_tick) == (7, 9)


def test_live_is_flat_plain_numbers_and_summary_serialises():
    stats = TimingStats(5_000_000)
    for k in range(100):
        stats.woke(k * 5_000_000 + k, k)
        stats.phases(10_000 + k, 20_000, 30_000, 1_000)
    live = stats.live()
    assert all(isinstance(k, str) and type(v) in (int, float) for k, v in live.items())
    assert live["ticks"] == 100 and live["lateness_max_us"] == 0.099
    assert live["write_p99_us"] == 30.0 and live["read_p99_us"] == 10.099
    for key in ("lateness_p99_us", "overruns", "missed", "period_mean_us", "tick_p99_us",
                "control_p99_us", "publish_p99_us"):
        assert key in live
    summary = stats.summary()
    assert json.loads(json.dumps(summary)) == summary
    assert msgpack.unpackb(msgpack.packb(summary), raw=False) == summary
    for key in ("lateness_us", "tick_us", "read_us", "control_us", "write_us", "publish_us"):
        assert set(summary[key]) >= {"p50", "p99", "p999", "max"}


def test_format_summary_says_less_in_virtual_time():
    stats = TimingStats(5_000_000)
    stats.woke(0, 0)
    stats.phases(1, 2, 3, 4)
    stats.setup = {"granted": ["SCHED_FIFO 80"], "refused": {"mlockall": "not permitted"}}
    lockstep = format_summary(stats.summary(), "lockstep")
    realtime = format_summary(stats.summary(), "realtime")
    assert len(lockstep) == 1 and lockstep[0].startswith("tick compute")
    assert len(realtime) == 4
    assert "refused: mlockall" in realtime[-1]


# ------------------------------------------------------------------ phases entered in batches


def histogram_figures(h: LogHistogram) -> tuple:
    return (list(h.counts), h.count, h.total, h.min, h.max, h.summary_us())


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.integers(min_value=-100, max_value=200),
                          st.integers(min_value=0, max_value=2**62)), max_size=300))
def test_record_many_gives_what_a_record_per_value_gives(values):
    one_by_one, batch = LogHistogram(), LogHistogram()
    one_by_one.record(777)  # on top of what is already there
    batch.record(777)
    for v in values:
        one_by_one.record(v)
    batch.record_many(list(values))
    assert histogram_figures(batch) == histogram_figures(one_by_one)


def phase_figures(stats: TimingStats) -> tuple:
    return (tuple(histogram_figures(h) for h in stats.phase.values()),
            histogram_figures(stats.tick),
            (stats.last_read, stats.last_control, stats.last_write, stats.last_publish))


@pytest.mark.parametrize("batch", [1, 3, 64])
def test_phases_entered_in_batches_give_one_records_figures(batch):
    """The lockstep clock's batched TimingStats: whenever read (the summary, live(), phase,
    tick), mid-batch or after many full ones, the same figures as a record per phase per tick;
    the last tick's phases (the ring's) at once."""
    rng = np.random.default_rng(batch)
    at_once, batched = TimingStats(5_000_000), TimingStats(5_000_000, batch=batch)
    for k in range(1000):
        phases = [int(v) for v in rng.lognormal(math.log(3_000), 1.5, size=4)]
        if k % 97 == 0:  # the extremes: nothing, a negative, beyond the last bin
            phases[k % 4] = [0, -3, 10**15, 63][k % 4]
        at_once.phases(*phases)
        batched.phases(*phases)
        assert (batched.last_read, batched.last_publish) == (phases[0], phases[3])
        assert len(batched._pending) < 4 * batch  # never more than a batch held
        if rng.random() < 0.02:
            assert phase_figures(batched) == phase_figures(at_once), k
        if rng.random() < 0.01:
            assert batched.live() == at_once.live() and batched.summary() == at_once.summary()
    assert phase_figures(batched) == phase_figures(at_once)
    assert batched.summary() == at_once.summary()


def test_the_realtime_clock_records_each_ticks_phases_as_it_ends():
    """No tick of a paced run pays for entering a batch: the realtime clock's TimingStats
    holds nothing back (the lockstep clock's does)."""
    from rtloop.core.clock import LockstepClock, RealtimeClock
    from rtloop.settings.run_settings import RealtimeSettings

    realtime = RealtimeClock(0.005, RealtimeSettings()).timing
    realtime.phases(1_000, 2_000, 3_000, 500)
    assert realtime._pending is None and realtime._tick.count == 1
    lockstep = LockstepClock(0.005).timing
    lockstep.phases(1_000, 2_000, 3_000, 500)
    assert lockstep._pending == [1_000, 2_000, 3_000, 500] and lockstep._tick.count == 0
    assert lockstep.tick.max == 6_500 and lockstep._pending == []


def test_the_lockstep_clock_enters_what_it_held_back_when_it_stops():
    """A run's wall time ends after the clock's stop(): entering the last batch is in it."""
    from rtloop.core.clock import LockstepClock

    clock = LockstepClock(0.005)
    for k in range(10):
        clock.wait(k)
        clock.timing.phases(1_000, 2_000, 3_000, 500 + k)
    clock.stop()
    assert clock.timing._pending == [] and clock.timing._on_grid == 0
    assert clock.timing._tick.count == 10 and clock.timing._lateness.count == 10
