"""Plants (identified T(s), the arm of (1)-(8)) and the sensor chain."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from emulator.plant import (
    ArmPlant,
    IdentifiedParams,
    IdentifiedPlant,
    linearise_one_link,
    parse_arm,
)
from emulator.sensors import Adc, SensorChain, SensorParams
from rtloop.settings.declare import Section

H = 0.0005


def arm_params(**keys):
    return parse_arm(Section(dict(keys), "test.toml", "plant.arm"))


def test_identified_plant_follows_scipy_step_response():
    params = IdentifiedParams(gravity_voltage=0.0)
    plant = IdentifiedPlant(params, H)
    n = 2000
    for _ in range(n):
        plant.step([1.0], H)
    t = np.arange(n + 1) * H
    _, y = signal.step(signal.lti(params.num, params.den), T=t)
    assert plant.positions[0] == pytest.approx(y[-1], rel=1e-9)
    # Close to the integrator-plus-pole asymptote 1.91/24.15 rad/s.
    assert plant.velocities[0] == pytest.approx(1.91 / 24.15, rel=0.01)


def test_identified_plant_initial_position_is_a_rest_state():
    plant = IdentifiedPlant(IdentifiedParams(gravity_voltage=0.0, initial_position=0.7), H)
    assert plant.positions[0] == pytest.approx(0.7)
    for _ in range(100):
        plant.step([0.0], H)
    assert plant.positions[0] == pytest.approx(0.7, abs=1e-9)
    assert plant.velocities[0] == pytest.approx(0.0, abs=1e-9)


def test_arm_defaults_linearise_to_the_identified_T_of_62():
    gain, pole = linearise_one_link(arm_params())
    assert gain == pytest.approx(1.91, rel=1e-5)
    assert pole == pytest.approx(24.15, rel=1e-5)


def test_arm_payload_is_section_4_4():
    # 0.25 N m of gravity and 0.0022 kg m^2 at the arm's end.
    p = arm_params()
    assert p.payload_mass * 9.81 * p.link_length[0] == pytest.approx(0.25, rel=1e-3)
    assert p.payload_mass * p.link_length[0] ** 2 == pytest.approx(0.0022, rel=1e-3)


def test_arm_one_link_without_gravity_matches_the_linear_model():
    arm = ArmPlant(arm_params(gravity=0.0), H)
    lin = IdentifiedPlant(IdentifiedParams(num=(1.91,), den=(1.0, 24.15, 0.0),
                                           gravity_voltage=0.0), H)
    for k in range(4000):
        v = [6.0 * math.sin(2 * math.pi * k * H)]
        arm.step(v, H)
        lin.step(v, H)
    assert arm.positions[0] == pytest.approx(lin.positions[0], rel=1e-6, abs=1e-9)


def test_arm_holds_still_when_the_voltage_balances_gravity():
    p = arm_params()
    arm = ArmPlant(p, H)
    r = 1.0 / p.gear_reduction[0]
    hold = p.payload_mass * p.gravity * p.link_length[0] * p.resistance[0] * r \
        / p.torque_constant[0]
    for _ in range(1000):
        arm.step([hold], H)
    assert abs(arm.positions[0]) < 1e-9
    arm.reset()
    for _ in range(1000):
        arm.step([0.0], H)
    assert arm.positions[0] < -1e-4  # unpowered, it falls


def test_arm_with_inductance_tends_to_the_singular_limit():
    lumped = ArmPlant(arm_params(), H)
    electric = ArmPlant(arm_params(inductance=[1e-3]), H)  # L/R = 0.33 ms
    for _ in range(2000):
        lumped.step([5.0], H)
        electric.step([5.0], H)
    assert electric.positions[0] == pytest.approx(lumped.positions[0], rel=0.01)
    assert electric.currents[0] == pytest.approx(lumped.currents[0], rel=0.01)


def test_two_link_arm_couples_the_joints():
    arm = ArmPlant(arm_params(links=2), H)
    assert arm.dof == 2
    for _ in range(400):
        arm.step([8.0, 0.0], H)  # drive joint 1 only
    assert arm.positions[0] > 0.05
    assert abs(arm.positions[1]) > 1e-4  # joint 2 moved through D(q), C(q, q') and G(q)


# --------------------------------------------------------------------- sensors


def ideal(**changes) -> SensorParams:
    base = dict(pot_noise=0.0, tacho_noise=0.0, filter_hz=0.0, bits=0)
    base.update(changes)
    return SensorParams(**base)


def test_adc_quantises_to_one_lsb_and_clips_at_the_rails():
    adc = Adc(12, 10.0)
    assert adc.maxdata == 4095 and adc.lsb == pytest.approx(20.0 / 4095)
    assert adc.to_raw(-10.0) == 0 and adc.to_raw(10.0) == 4095
    assert adc.to_raw(50.0) == 4095 and adc.to_raw(-50.0) == 0
    for v in np.linspace(-9.9, 9.9, 101):
        assert abs(adc.sample(v) - v) <= adc.lsb / 2 + 1e-12


def test_sensor_chain_disabled_imperfections_read_the_truth():
    chain = SensorChain(ideal(), 1, H, seed=1)
    chain.step([0.3], [-0.2])
    positions, velocities = chain.measure()
    assert positions[0] == pytest.approx(0.3) and velocities[0] == pytest.approx(-0.2)


def test_pot_noise_has_the_configured_standard_deviation():
    chain = SensorChain(ideal(pot_noise=0.05), 1, H, seed=3)
    samples = []
    for _ in range(20000):
        chain.step([0.0], [0.0])
        samples.append(chain.pot_filtered[0])
    assert np.std(samples) == pytest.approx(0.05, rel=0.03)


@pytest.mark.parametrize("freq, attenuation_db", [(10.0, 3.0), (50.0, 14.2)])
def test_rc_filter_attenuates_a_potentiometer_tone(freq, attenuation_db):
    chain = SensorChain(ideal(filter_hz=10.0), 1, H, seed=1)
    out = []
    n = int(2.0 / H)
    for k in range(n):
        chain.step([math.sin(2 * math.pi * freq * k * H) / 1.5], [0.0])
        out.append(chain.pot_filtered[0])
    amplitude = np.abs(np.array(out[n // 2:])).max()
    assert -20 * math.log10(amplitude) == pytest.approx(attenuation_db, abs=0.5)


def test_sensor_noise_is_reproducible_for_a_seed():
    def draw(seed):
        chain = SensorChain(SensorParams(), 1, H, seed)
        for _ in range(50):
            chain.step([0.1], [0.0])
        return chain.measure()

    assert draw(7) == draw(7)
    assert draw(7) != draw(8)


def test_identified_plant_from_state_space_equals_its_transfer_function():
    from emulator.plant import parse_identified
    from rtloop.errors import ConfigError

    ss = parse_identified(Section({"A": [[0.0, 1.0], [0.0, -24.15]], "B": [0.0, 1.91],
                                   "C": [1.0, 0.0], "gravity_voltage": 0.0}, "t.toml", "p"))
    assert ss.den == pytest.approx((1.0, 24.15, 0.0)) and ss.num == pytest.approx((1.91,))
    with pytest.raises(ConfigError, match="p.A"):
        parse_identified(Section({"A": [1.0], "B": [1.0], "C": [1.0]}, "t.toml", "p"))
    with pytest.raises(ConfigError, match=r"p.A\[1\]"):
        parse_identified(Section({"A": [[0.0, 1.0], [0.0]], "B": [0.0, 1.0], "C": [1.0, 0.0]},
                                 "t.toml", "p"))
