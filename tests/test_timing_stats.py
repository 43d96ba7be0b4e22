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

from rtloop.timing import (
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
