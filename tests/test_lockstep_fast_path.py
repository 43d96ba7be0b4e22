"""The lockstep tick's fast path computes what the straightforward one computes, to the bit:
every shipped config's rows and figures of merit, run through the real loop, equal those of the
tick written step by step (the plant one physics step at a time, the
sensor chain after each, the A/D and the output stage through their classes, the RAC as its
equations read, for p = 1 as for any p), compared as bytes (the sign of a zero too), and the
paper's experiment 1 whole as its run log holds it; and the timing statistics' bulk entry of
on-grid wake-ups gives the figures of one record a wake-up.

The straightforward formulation is written out here (``reference_*``), independent of the code
it checks; each piece of the fast path that it replaces has its own comparison in
tests/test_advance.py (plant and sensor advance, the histogram's bins) and
tests/test_timing_stats.py (the tick's phases entered in batches).
"""

from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest
from runs import CONFIGS, OFFLINE, run_cli
from test_advance import zoh_reference

from drivers import make_driver
from drivers.base import Sample, check_rails
from emulator.plant import IdentifiedPlant
from rtloop.config.schema import load_config
from rtloop.control import make_controller
from rtloop.control.rac import RobustAdaptiveController
from rtloop.control.signals import Steps
from rtloop.core.clock import LockstepClock
from rtloop.core.envelope import Envelope
from rtloop.core.loop import JointMetrics, Loop
from rtloop.core.timing import LogHistogram, TimingStats, Welford
from rtloop.errors import FaultError

TICKS = 300  # 1.5 s: the reference step (0.5 s) and the disturbance's first step are in it
CASES = [("step.toml", ()), ("step.toml", ('plant.kind="arm"',)), ("cycloid.toml", ()),
         ("two_link.toml", ()), ("step_without_rac.toml", ())]


def config_of(name: str, extra: tuple[str, ...], ticks: int = TICKS):
    return load_config(CONFIGS / name, [*OFFLINE, *extra, f"run.duration={ticks * 0.005}"])


# ------------------------------------------------------------------ the straightforward tick


def reference_rac_step(c: RobustAdaptiveController, reference: float, position: float,
                       velocity: float) -> float:
    """The RAC's tick as its equations read (17), (20), (30), (41), (33), (50), (13), (21)."""
    p, dt, model = c.p, c.period, c.reference_model
    if not model.started:
        model.start(position, velocity)
    c.desired, c.desired_velocity = model.position, model.velocity
    xi = [position - model.position, velocity - model.velocity]
    for d in c._derivatives:
        xi.append(d.update(xi[-1]))
    c.error_derivatives = xi
    delta = [xi[p], xi[p + 1]]
    for j in range(1, p + 1):
        delta[0] -= c._b[j - 1] * xi[p - j]
        delta[1] -= c._b[j - 1] * xi[p - j + 1]
    c.delta = delta
    theta = c._w[p] * delta[0] + c._w[p + 1] * delta[1]
    for i in range(p):
        theta += c._w[i] * xi[i]
    c.theta = theta
    lam = 0.0
    for j in range(1, p + 1):
        regressor = xi[p - j] * theta
        c.mu_integrals[j - 1] += dt * regressor
        c.mu[j - 1] = (c._mu_initial[j - 1] + c._mu_proportional[j - 1] * regressor
                       + c._mu_integral[j - 1] * c.mu_integrals[j - 1])
        lam -= c.mu[j - 1] * xi[p - j]
    for i in range(2):
        regressor = delta[i] * theta
        c.mu0_integrals[i] += dt * regressor
        c.mu0[i] = (c._mu0_initial[i] + c._mu0_proportional[i] * regressor
                    + c._mu0_integral[i] * c.mu0_integrals[i])
    lam -= c.mu0[0] * delta[0] + c.mu0[1] * delta[1]
    c.corrective_rate = lam
    c.aleph = c.aleph_state[0]
    c.nu = reference + c.aleph
    c.voltage = c.gains.voltage(position, velocity, c.nu)
    state = c.aleph_state
    if c._saturation == "freeze":
        c._held = (state, list(c.mu_integrals), list(c.mu0_integrals))
    c.aleph_state = [sum(a * s for a, s in zip(row, state)) + bk * lam
                     for row, bk in zip(c._aleph_a, c._aleph_b)]
    model.advance(reference)
    return c.voltage


def reference_read(driver) -> Sample:
    """The in-process read through the Adc class: codes, the rails, then the calibration."""
    sensors = driver.sensors
    pot = [adc.to_raw(v) for adc, v in zip(driver.pot_adcs, sensors.pot_filtered)]
    tacho = [adc.to_raw(v) for adc, v in zip(driver.tacho_adcs, sensors.tacho)]
    check_rails(pot, driver.maxdata, "potentiometer")
    check_rails(tacho, driver.maxdata, "tacho")
    positions = [(adc.to_phys(raw) - c.pot_offset) / c.pot_gain
                 for adc, raw, c in zip(driver.pot_adcs, pot, driver.calibration)]
    velocities = [adc.to_phys(raw) / c.tacho_gain
                  for adc, raw, c in zip(driver.tacho_adcs, tacho, driver.calibration)]
    return Sample(driver.ticks * driver.period, positions, velocities)


def reference_write(driver, voltages: list[float]) -> None:
    """The output stage through its class, then one physics step at a time, each followed by
    the sensor chain's step."""
    if driver.codes is not None:
        voltages = [amplifier.motor_voltage(stage.code(v))
                    for stage, amplifier, v in zip(driver.codes, driver.amplifiers, voltages)]
    plant = driver.plant
    for _ in range(driver.substeps):
        if isinstance(plant, IdentifiedPlant):
            for j in range(plant.dof):
                x, q, w = zoh_reference(plant, plant.states[j], plant.positions[j], voltages[j])
                plant.states[j], plant.positions[j], plant.velocities[j] = x, q, w
        else:
            plant.step(voltages, driver.h)  # the arm's closed-form RK4 step (test_arm_closed_form)
        driver.sensors.step(plant.positions, plant.velocities)
    driver.ticks += 1


def hidden_state(driver) -> tuple:
    """What the rows see only through the A/D's 12 bits: the plant's and sensors' own floats."""
    plant, sensors = driver.plant, driver.sensors
    return (plant.positions, plant.velocities, getattr(plant, "states", None),
            sensors.pot_filtered, sensors.tacho)


def reference_run(name: str, extra: tuple[str, ...], ticks: int = TICKS,
                  ) -> tuple[list[list[float]], list[dict], tuple]:
    """The rows, each joint's figures of merit and the plant's and sensors' state at the end,
    of the tick written step by step (the straightforward formulation)."""
    config = config_of(name, extra, ticks)
    driver = make_driver(config)
    period = config.run.period
    controllers = [make_controller(j.controller_kind, j.controller, period)
                   for j in config.joints]
    envelope = Envelope(config.joints, period)
    metrics = [JointMetrics(period) for _ in config.joints]
    envelope.arm()
    driver.open()
    envelope.admit(driver.voltage_bounds(), config.file)
    rows, last_time = [], 0.0
    for k in range(config.run.ticks):
        t = k * period
        sample = reference_read(driver)
        hardware = driver.voltage_bounds()
        dt, last_time = sample.time - last_time, sample.time
        row, voltages = [t], []
        for j, (joint, controller) in enumerate(zip(config.joints, controllers)):
            q, qd = sample.positions[j], sample.velocities[j]
            envelope.check_sensor(j, q, qd, dt)
            reference = envelope.reference(j, joint.reference.value(t), t)
            if isinstance(controller, RobustAdaptiveController):
                command = reference_rac_step(controller, reference, q, qd)
            else:
                command = controller.step(reference, q, qd)
            envelope.check_command(j, command, t)
            disturbance = joint.disturbance.value(t)
            requested = command + disturbance
            applied = envelope.voltage(j, requested, hardware[j])
            controller.clamp_feedback(requested - applied)
            voltages.append(applied)
            # the log holds what the motor gets as the rig table says it: the calibration's
            # D/A code through the calibration's amplifier (the plant's input, off the stage)
            stage = driver.codes[j] if driver.codes is not None else None
            motor = applied if stage is None else stage.motor_voltage(stage.code(applied))
            error = reference - q
            metrics[j].update(error, controller.desired - q, motor, applied != requested)
            row += (reference, controller.desired, q, qd, error, command, disturbance, motor)
            row += controller.signals()
        reference_write(driver, voltages)
        rows.append(row)
    return rows, [m.summary() for m in metrics], hidden_state(driver)


def bits(rows: list[list[float]]) -> bytes:
    """The rows' float64s as a log holds them: == on floats takes -0.0 for 0.0, a log not."""
    return np.asarray(rows, dtype=np.float64).tobytes()


class Rows:
    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def record(self, row: list[float]) -> None:
        self.rows.append(row)


@pytest.mark.parametrize(("name", "extra"), CASES)
def test_the_fast_tick_gives_the_straightforward_ticks_rows_to_the_bit(name, extra):
    config = config_of(name, extra)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    sink = Rows()
    loop.sinks.append(sink)
    result = loop.run()
    assert result.exit_code == 0, result.message
    rows, metrics, state = reference_run(name, extra)
    assert len(sink.rows) == len(rows) == TICKS
    assert sink.rows == rows  # every float (== on floats; no NaN in a row)
    assert bits(sink.rows) == bits(rows)  # to the bit, the sign of a zero too
    assert [m.summary() for m in loop.metrics] == metrics
    assert hidden_state(loop.driver) == state  # below the A/D's resolution too
    assert max(abs(r[3]) for r in rows) > 0.01  # joint 1 moved: the run did something


@pytest.mark.parametrize("plant", ["identified", "arm"])
def test_experiment_1_whole_logs_the_straightforward_ticks_rows_to_the_bit(tmp_path, plant):
    """The paper's experiment 1 whole (20 s, 4000 ticks: the disturbance's three steps, the
    saturated stretches, 2048-tick timing batches and the noise's blocks), as `rtloop run
    --log` writes it (the ring, the companion's log file), read back: every float of every
    row is the straightforward tick's, bit for bit, and so are the figures of merit."""
    extra = (f'plant.kind="{plant}"',)
    run = run_cli("step.toml", tmp_path, *extra)
    assert run.code == 0, run.summary.get("message")
    rows, metrics, _ = reference_run("step.toml", extra, ticks=4000)
    assert run.log.intact and run.log.data.shape == (4000, len(rows[0]))
    assert run.log.data.tobytes() == bits(rows)
    assert {key: run.joint()[key] for key in metrics[0]} == metrics[0]  # JSON: exact
    assert run.summary["timing"]["tick_us"]["max"] > 0.0  # the batched phases were entered
    assert run.summary["joints"]["joint1"]["saturation_fraction"] > 0.0  # it saturated


# p = 1 as shipped (b1 = 0, the paper's) and with every gain nonzero (the p = 1 step's own code
# sees b1 too); p = 2, 3 (the general step)
@pytest.mark.parametrize(("order", "own_gains"), [(1, False), (1, True), (2, True), (3, True)])
@pytest.mark.parametrize("saturation", ["paper", "freeze", "back_calculation"])
def test_the_rac_step_is_its_equations_as_they_read(order, own_gains, saturation):
    config = config_of("step.toml", (f"joints.joint1.controller.rac.saturation=\"{saturation}\"",))
    params = config.joints[0].controller
    if own_gains:
        import dataclasses
        params = dataclasses.replace(
            params, b=tuple([0.5] * order), theta_weights=tuple([1.0] * (order + 2)),
            mu_initial=tuple([0.1] * order), mu_proportional=tuple([0.01] * order),
            mu_integral=tuple([0.02] * order))
    fast = RobustAdaptiveController(params, 0.005)
    straightforward = RobustAdaptiveController(params, 0.005)
    rng = random.Random(order)
    for tick in range(400):
        reference, q, qd = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-2, 2)
        excess = rng.choice([0.0, rng.uniform(-3, 3)])
        assert fast.step(reference, q, qd) == reference_rac_step(straightforward, reference,
                                                                 q, qd), tick
        fast.clamp_feedback(excess)
        straightforward.clamp_feedback(excess)
        assert fast.signals() == straightforward.signals(), tick
        assert fast.aleph_state == straightforward.aleph_state, tick


def reference_steps_value(signal: Steps, t: float) -> float:
    """Steps.value as it was: every step summed at every tick, in the list's order."""
    total = signal.initial
    for time, jump in zip(signal.times, signal.values):
        if t >= time:
            total += jump
    return total


@pytest.mark.parametrize("seed", range(20))
def test_steps_looked_up_by_stretch_are_the_sum_at_every_tick_to_the_bit(seed):
    """Times unsorted and repeated (0.0 and -0.0 too), jumps whose sum depends on their order;
    asked in any order of t, on and between the step times, before, after, inf, NaN."""
    rng = random.Random(seed)
    times = [rng.choice([0.0, -0.0, 1.0, 2.5]) if rng.random() < 0.3 else rng.uniform(-5, 5)
             for _ in range(rng.randint(1, 12))]
    values = [rng.choice([1e16, -1e16, 1.0, 0.1, -0.0]) * rng.uniform(0.5, 2.0)
              for _ in times]
    signal = Steps(tuple(times), tuple(values), rng.choice([0.0, -0.0, 3.3]))
    asked = [*times, *(rng.uniform(-6, 6) for _ in range(200)), -math.inf, math.inf,
             math.nan, -0.0, 0.0]
    rng.shuffle(asked)
    for t in asked * 2:  # the second time from the stretches' stored values
        got, want = signal.value(t), reference_steps_value(signal, t)
        assert struct.pack("d", got) == struct.pack("d", want), t


def test_a_rail_fault_names_the_pots_before_the_tachos():
    config = config_of("two_link.toml", ())
    driver = make_driver(config)
    driver.open()
    driver.sensors.tacho[0] = 50.0  # joint 1's tacho beyond the A/D's range
    driver.sensors.pot_filtered[1] = -50.0  # and joint 2's pot
    with pytest.raises(FaultError, match="joint 2: the potentiometer reads the A/D rail"):
        driver.read()
    driver.sensors.pot_filtered[1] = 0.0
    with pytest.raises(FaultError, match="joint 1: the tacho reads the A/D rail"):
        driver.read()


# ------------------------------------------------------------------ timing statistics


class StraightforwardTiming:
    """TimingStats.woke as it was: one histogram record and one Welford add a wake-up."""

    def __init__(self) -> None:
        self.lateness, self.period, self.last = LogHistogram(), Welford(), -1

    def woke(self, wake_ns: int, lateness_ns: int) -> None:
        self.lateness.record(lateness_ns)
        if self.last >= 0:
            self.period.add(wake_ns - self.last)
        self.last = wake_ns


def figures(lateness: LogHistogram, period: Welford) -> tuple:
    return (lateness.counts, lateness.count, lateness.total, lateness.min, lateness.max,
            lateness.summary_us(), period.count, period.mean, period.std)


@pytest.mark.parametrize("seed", range(6))
def test_on_grid_wake_ups_entered_in_bulk_give_one_records_figures(seed):
    period = 5_000_000
    rng = random.Random(seed)
    stats, reference = TimingStats(period), StraightforwardTiming()
    wake = rng.choice([0, 123])
    for i in range(3000):
        kind = rng.random()
        if kind < 0.8:  # on the grid: lateness 0, one period on (every lockstep wake-up)
            wake, lateness = wake + period, 0
        elif kind < 0.9:  # late
            lateness = rng.randrange(1, 3_000_000)
            wake += period + lateness
        else:  # on time but not one period on (a restart, a skipped tick)
            wake, lateness = wake + rng.choice([0, 2 * period, -period]), 0
        stats.woke(wake, lateness)
        reference.woke(wake, lateness)
        if rng.random() < 0.01:  # read in the middle: what is pending is entered then
            assert figures(stats.lateness, stats.period) == figures(reference.lateness,
                                                                    reference.period), i
    assert stats.ticks == 3000
    assert figures(stats.lateness, stats.period) == figures(reference.lateness, reference.period)


def test_a_lockstep_runs_timing_is_one_record_a_tick():
    clock = LockstepClock(0.005)
    reference = StraightforwardTiming()
    for k in range(1000):
        clock.wait(k)
        reference.woke(k * clock.period_ns, 0)
    assert clock.timing._on_grid == 999  # entered in bulk: nothing recorded yet
    assert figures(clock.timing.lateness, clock.timing.period) == figures(reference.lateness,
                                                                          reference.period)
    assert clock.timing.period.mean == clock.period_ns and clock.timing.period.std == 0.0
    assert math.isfinite(clock.timing.summary()["period_mean_us"])
