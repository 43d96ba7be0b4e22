"""The safety latch and the position/velocity plausibility check."""

from __future__ import annotations

import numpy as np
import pytest

from rtloop.core.safety import Plausibility, SafetyLatch


def test_latch_boots_tripped_keeps_the_first_reason_until_reset():
    latch = SafetyLatch()
    assert latch.tripped and "not reset" in latch.reason
    latch.reset()
    assert not latch.tripped and latch.reason is None
    latch.trip("sensor NaN")
    latch.trip("limit")
    assert latch.tripped and latch.reason == "sensor NaN"


@pytest.fixture(scope="module")
def step_run(tmp_path_factory):
    from runs import run_cli

    run = run_cli("step.toml", tmp_path_factory.mktemp("safety"), 'plant.kind="arm"')
    return run.log.column("joint1.position"), run.log.column("joint1.velocity")


def mismatches(positions, velocities, window=20):
    check = Plausibility(0.005, window)
    return np.array([check.update(q, v) for q, v in zip(positions, velocities)])


def test_real_sensors_pass_the_check_through_saturated_steps_and_disturbances(step_run):
    positions, velocities = step_run
    m = mismatches(positions, velocities)
    assert m.max() < 0.05  # 12-bit A/D, pot noise, the 10 Hz filter's lag, tacho noise


def test_a_frozen_potentiometer_while_moving_fails_the_check(step_run):
    positions, velocities = step_run
    frozen = positions.copy()
    frozen[50:] = frozen[50]  # stuck during the first, saturated, move
    m = mismatches(frozen, velocities)
    first = int(np.argmax(m > 0.05))
    assert m.max() > 0.05 and 50 < first < 50 + 40  # caught within a few windows


def test_a_dead_tacho_or_a_noisy_pot_fails_the_check(step_run):
    positions, velocities = step_run
    assert mismatches(positions, np.zeros_like(velocities)).max() > 0.05
    noisy = positions + np.random.default_rng(1).normal(0.0, 0.05, positions.shape)
    assert mismatches(noisy, velocities).max() > 0.05


def test_a_ramp_by_hand():
    check = Plausibility(0.01, window=4)
    out = [check.update(0.5 * k * 0.01, 0.5) for k in range(10)]
    assert out[:4] == [0.0] * 4 and max(out) < 1e-12
    with pytest.raises(ValueError):
        Plausibility(0.01, window=1)


def test_plausibility_integrates_over_the_hardware_s_time_across_a_stall():
    """A stalled loop (one sample 60 ms after the last, at 5 ms) sees the joint where its speed
    took it: not a sensor fault. With the period assumed instead, the same motion trips."""
    from rtloop.core.safety import Plausibility

    speed, period = 1.0, 0.005
    times = [k * period for k in range(30)] + [0.205 + k * period for k in range(30)]
    for use_time, should_trip in ((True, False), (False, True)):
        check, last, worst = Plausibility(period, 20), 0.0, 0.0
        for t in times:
            dt = t - last if use_time else 0.0
            last = t
            worst = max(worst, check.update(speed * t, speed, dt))
        assert (worst > 0.05) is should_trip, (use_time, worst)


def test_plausibility_over_the_hardware_s_time_still_catches_a_frozen_sensor():
    from rtloop.core.safety import Plausibility

    check, worst = Plausibility(0.005, 20), 0.0
    for _ in range(60):  # the pot frozen at 0.1 rad while the tacho says 1 rad/s
        worst = max(worst, check.update(0.1, 1.0, 0.005))
    assert worst > 0.05
