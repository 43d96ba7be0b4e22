"""A control period of physics steps at once (``Plant.advance``, ``SensorChain.advance``) is the
step-by-step path it replaces, to the bit; and a rig of n identical independent joints
(``[plant.identified] joints = n``) behaves as n copies of the 1-joint rig.

The step-by-step references: the ZOH update of T(s) written out as the plant stepped it before
(one state, ``x <- Ad x + Bd u``), the arm's closed-form ``_step_one_link``/``_step_two_link``
(themselves compared with the generic RK4 in test_arm_closed_form.py), and
``SensorChain.step`` after every physics step.
"""

from __future__ import annotations

import copy
import math
import random

import pytest
from runs import CONFIGS

from drivers import make_driver
from emulator.plant import ArmPlant, IdentifiedParams, IdentifiedPlant, parse_arm, parse_identified
from emulator.sensors import GaussianNoise, SensorChain, SensorParams
from rtloop.config.schema import ConfigError, parse_config
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import Loop
from rtloop.settings.declare import Section, read_toml

H = 0.0005


def zoh_reference(plant: IdentifiedPlant, x: list[float], q: float, v: float
                  ) -> tuple[list[float], float, float]:
    """One ZOH step of T(s) as the plant took it step by step before ``advance``."""
    u = v - plant.params.gravity_voltage * math.cos(q)
    (a11, a12), (a21, a22) = plant._ad
    b1, b2 = plant._bd
    x0 = a11 * x[0] + a12 * x[1] + b1 * u
    x1 = a21 * x[0] + a22 * x[1] + b2 * u
    (c0, c1), (d0, d1) = plant._c_row, plant._ca
    return [x0, x1], c0 * x0 + c1 * x1, d0 * x0 + d1 * x1 + plant._cb * u


def test_identified_advance_is_the_zoh_step_by_step():
    plant = IdentifiedPlant(IdentifiedParams(initial_position=0.2), H)
    x, q = list(plant.state), plant.positions[0]
    rng = random.Random(3)
    moved = 0.0
    for _ in range(300):
        v = rng.uniform(-12.0, 12.0)
        expected = []
        for _ in range(10):
            x, q, w = zoh_reference(plant, x, q, v)
            expected.append(q)
        assert plant.advance([v], H, 10) == [expected]
        assert (plant.state, plant.positions, plant.velocities) == (x, [q], [w])
        moved = max(moved, abs(q - 0.2))
    assert moved > 0.005  # it moved


def test_identified_of_higher_order_advances_as_it_steps():
    params = parse_identified(Section({"num": [2.0], "den": [1.0, 3.0, 3.0, 1.0]}, "test"))
    batch, single = IdentifiedPlant(params, H), IdentifiedPlant(params, H)
    for v in (1.0, -3.0, 7.0):
        path = batch.advance([v], H, 10)
        steps = []
        for _ in range(10):
            single.step([v], H)
            steps.append(single.positions[0])
        assert path == [steps] and batch.velocities == single.velocities
    assert batch.positions[0] != 0.0


@pytest.mark.parametrize("links", [1, 2])
def test_arm_advance_is_the_closed_form_step_by_step(links):
    params = parse_arm(Section({"links": links, "initial_position": [0.3] * links}, "test"))
    batch, single = ArmPlant(params, H), ArmPlant(params, H)
    rng = random.Random(links)
    for _ in range(200):
        voltages = [rng.uniform(-12.0, 12.0) for _ in range(links)]
        paths = batch.advance(voltages, H, 10)
        steps = [[] for _ in range(links)]
        for _ in range(10):
            single.step(voltages, H)  # _step_one_link / _step_two_link
            for path, q in zip(steps, single.positions):
                path.append(q)
        assert paths == steps
        assert (batch.positions, batch.velocities, batch.currents) == \
            (single.positions, single.velocities, single.currents)
    assert max(map(abs, batch.velocities)) > 0.0


def test_noise_take_is_the_same_stream_across_blocks():
    one, many = GaussianNoise(5), GaussianNoise(5)
    for count in (3, 4000, 200, 9000, 1):  # spans several 4096-sample blocks
        assert many.take(count) == [one() for _ in range(count)]


@pytest.mark.parametrize("changes", [
    {},  # the rig's chain: pot noise, 10 Hz filter, tacho noise
    {"pot_noise": 0.0},
    {"tacho_noise": 0.0, "tacho_ripple": 0.1},
    {"pot_noise": 0.0, "tacho_noise": 0.0, "filter_hz": 0.0},
])
def test_sensor_advance_is_step_after_every_physics_step(changes):
    params = SensorParams(**changes)
    batch, single = SensorChain(params, 3, H, 7), SensorChain(params, 3, H, 7)
    rng = random.Random(1)
    for tick in range(500):  # 500 x 10 steps x 6 draws: across several noise blocks
        paths = [[rng.uniform(-1.0, 1.0) for _ in range(10)] for _ in range(3)]
        velocities = [rng.uniform(-1.0, 1.0) for _ in range(3)]
        for k in range(10):
            last = k == 9
            single.step([p[k] for p in paths],
                        velocities if last else [rng.uniform(-1, 1) for _ in range(3)])
        batch.advance(paths, velocities)
        assert (batch.pot_filtered, batch.tacho) == (single.pot_filtered, single.tacho), tick


def rig_of(n: int, sensors: bool) -> dict:
    """configs/step.toml with n copies of its joint on n copies of T(s)."""
    data = read_toml(CONFIGS / "step.toml")
    data["plant"]["identified"]["joints"] = n
    data["driver"]["inprocess"]["sensors"]["enabled"] = sensors
    joint = data["joints"].pop("joint1")
    for j in range(n):
        data["joints"][f"joint{j + 1}"] = copy.deepcopy(joint)
    data["run"].update(duration=6.0, clock="lockstep")  # past the first two disturbance steps
    data["driver"]["kind"] = "inprocess"
    return data


class Rows:
    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def record(self, row: list[float]) -> None:
        self.rows.append(row)


def lockstep_rows(data: dict) -> tuple[Loop, list[list[float]]]:
    config = parse_config(data, "rig.toml")
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    sink = Rows()
    loop.sinks.append(sink)
    assert loop.run().exit_code == 0
    return loop, sink.rows


def test_a_rig_of_n_joints_is_n_copies_of_one_joint():
    one_loop, one = lockstep_rows(rig_of(1, sensors=False))
    loop, rows = lockstep_rows(rig_of(4, sensors=False))
    width = len(one[0]) - 1  # a joint's columns, after t
    assert len(rows) == len(one) and len(rows[0]) == 1 + 4 * width
    for j in range(4):
        assert [r[1 + j * width:1 + (j + 1) * width] for r in rows] == [r[1:] for r in one]
    plant = loop.driver.plant
    assert plant.states == [one_loop.driver.plant.state] * 4
    assert abs(one[-1][3] - 1.0) < 0.2  # joint1.q reached the step: the run did something


def test_a_rig_of_n_joints_with_sensors_has_one_noise_stream():
    _, rows = lockstep_rows(rig_of(2, sensors=True))
    width = (len(rows[0]) - 1) // 2
    q1 = [r[3] for r in rows]
    q2 = [r[3 + width] for r in rows]
    assert q1 != q2  # each joint reads its own draws of the stream
    assert max(abs(a - b) for a, b in zip(q1, q2)) < 0.05  # the same plant under noise


@pytest.mark.parametrize("joints", [0, 17, 2.5, "4", True])
def test_identified_joints_is_bounded(joints):
    data = rig_of(1, sensors=False)
    data["plant"]["identified"]["joints"] = joints
    with pytest.raises(ConfigError, match="joints"):
        parse_config(data, "rig.toml")


def test_a_rig_needs_one_joint_section_per_plant_joint():
    data = rig_of(3, sensors=False)
    del data["joints"]["joint3"]
    with pytest.raises(ConfigError, match="3 joint"):
        parse_config(data, "rig.toml")


def test_histogram_record_bins_as_bin_index():
    from rtloop.core.timing import NBINS, LogHistogram, bin_index
    rng = random.Random(2)
    values = [0, -5, 1, 63, 64, 65, 127, 128, 10**6, 2**46, 2**60]
    values += [rng.randrange(0, 2 ** rng.randrange(1, 62)) for _ in range(3000)]
    for value in values:
        histogram = LogHistogram()
        histogram.record(value)
        assert histogram.counts[bin_index(value)] == 1 and sum(histogram.counts) == 1
    assert bin_index(2**60) == NBINS - 1


def test_inprocess_read_is_the_sensor_chains_measure():
    config = parse_config(rig_of(2, sensors=True), "rig.toml")
    driver = make_driver(config)
    driver.open()
    rng = random.Random(4)
    for _ in range(200):
        driver.write([rng.uniform(-12.0, 12.0), rng.uniform(-12.0, 12.0)])
        sample = driver.read()
        assert (sample.positions, sample.velocities) == driver.sensors.measure()
    assert sample.velocities[0] != 0.0
