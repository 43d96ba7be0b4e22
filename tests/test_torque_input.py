"""A plant driven in motor torque, as a torque-commanded drive's ideal current loop drives it
(emulator/plant.py Motor, motors): the armature voltage that makes a torque at the present speed,
the arm's own motor data, and the identified T(s)'s motor (the default arm's)."""

from __future__ import annotations

import math

import pytest

from emulator.plant import ArmParams, IdentifiedParams, Motor, make_plant, motors, parse_arm
from rtloop.settings.declare import Section

H = 0.0005


def test_voltage_and_torque_are_each_others_inverse():
    m = Motor(resistance=3.0, torque_constant=0.1, back_emf_constant=0.1, gear_reduction=120.0,
              inertia=1e-4)
    assert m.voltage(0.0, 0.0) == 0.0
    assert m.voltage(0.1, 0.0) == pytest.approx(3.0)  # 1 A through 3 ohm
    assert m.voltage(0.0, 1.0) == pytest.approx(12.0)  # Kb x 120 rad/s at the motor
    for torque, velocity in ((0.05, 0.3), (-0.2, -1.0), (0.0, 0.7)):
        assert m.torque(m.voltage(torque, velocity), velocity) == pytest.approx(torque)


def test_the_arm_motor_reflects_the_joint_inertia_through_the_gear():
    arm = make_plant("arm", ArmParams(), H)
    (m,) = motors(arm)
    p = arm.params
    assert (m.resistance, m.torque_constant, m.back_emf_constant, m.gear_reduction) == (
        p.resistance[0], p.torque_constant[0], p.back_emf_constant[0], p.gear_reduction[0])
    # At rest and without gravity the joint's acceleration is gear x torque / (gear^2 inertia).
    torque = 0.01
    current = torque / m.torque_constant
    (acc,) = arm.accelerations([math.pi / 2], [0.0], [current])  # cos(q) = 0: no gravity torque
    assert acc == pytest.approx(torque * m.gear_reduction / (m.inertia * m.gear_reduction**2),
                                rel=1e-9)
    two = make_plant("arm", parse_arm(Section({"links": 2}, "test")), H)
    assert len(motors(two)) == 2 and all(mo.inertia > 0.0 for mo in motors(two))


def test_the_arm_holds_still_on_its_gravity_torque():
    arm = make_plant("arm", ArmParams(), H)
    (m,) = motors(arm)
    p = arm.params
    mass = p.link_mass[0] + p.payload_mass
    # The payload at the link's end (link mass 0): m g l cos(0) at the joint, / gear at the motor.
    gravity = mass * p.gravity * p.link_length[0] / m.gear_reduction
    for _ in range(400):
        arm.step([m.voltage(gravity, arm.velocities[0])], H)
    assert abs(arm.positions[0]) < 1e-9 and abs(arm.velocities[0]) < 1e-9


@pytest.mark.parametrize("kind", ["identified", "arm"])
def test_a_torque_accelerates_either_plant_alike(kind):
    # The identified T(s) of (62) is the default arm linearised: its motor is the default arm's,
    # and the same torque program moves both alike (T(s)'s zero at 157 rad/s, which the arm
    # has not, takes 7 per cent off).
    plant = make_plant(kind, IdentifiedParams(gravity_voltage=0.0) if kind == "identified"
                       else ArmParams(payload_mass=0.0, link_inertia=(0.0022,)), H)
    (m,) = motors(plant)
    if kind == "identified":
        assert m == motors(make_plant("arm", ArmParams(), H))[0]
    for _ in range(2000):  # 1 s of 5 mN m at the motor
        plant.step([m.voltage(0.005, plant.velocities[0])], H)
    # Joint side: 0.6 N m on 2.09 kg m^2 with 2.58 N m s/rad of rotor damping reflected:
    # v -> 0.6 / 2.58 = 0.233 rad/s with a time constant of 0.81 s.
    expected = 0.6 / 2.576 * (1.0 - math.exp(-1.0 / 0.813))
    assert plant.velocities[0] == pytest.approx(expected, rel=0.01 if kind == "arm" else 0.1)
