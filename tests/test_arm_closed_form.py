"""The arm's closed-form L = 0 step is the generic RK4 of eqs. (1)-(8) it replaces, unrolled.

The generic path (``accelerations`` with D(q), C(q, q') and G(q) built per call) stays for
L > 0 and as the reference here: over random held voltages, with and without Coulomb friction,
1 and 2 links, both stay within rounding of each other for seconds of simulated motion.
"""

from __future__ import annotations

import random

import pytest

from emulator.plant import ArmPlant, parse_arm
from rtloop.settings.declare import Section


@pytest.mark.parametrize("links", [1, 2])
@pytest.mark.parametrize("coulomb", [0.0, 0.05])
def test_closed_form_step_follows_the_generic_rk4(links, coulomb):
    params = parse_arm(Section({"links": links, "coulomb_friction": [coulomb] * links,
                                "initial_position": [0.3] * links}, "test"))
    fast, generic = ArmPlant(params, 5e-4), ArmPlant(params, 5e-4)
    assert fast._fast is not None
    generic._fast = None  # the reference: eqs. (1)-(8) through accelerations()
    rng = random.Random(links * 10 + int(coulomb * 100))
    worst = peak = 0.0
    for k in range(6000):  # 3 s, the voltage changing every 5 ms
        if k % 10 == 0:
            voltages = [rng.uniform(-12.0, 12.0) for _ in range(links)]
        fast.step(voltages, 5e-4)
        generic.step(voltages, 5e-4)
        for a, b in zip(fast.positions + fast.velocities + fast.currents,
                        generic.positions + generic.velocities + generic.currents):
            worst = max(worst, abs(a - b))
        peak = max(peak, *map(abs, fast.velocities))
    assert worst < 1e-9
    assert peak > 0.2  # it moved: the comparison means something


def test_an_inductance_keeps_the_generic_path():
    params = parse_arm(Section({"links": 1, "inductance": [0.01]}, "test"))
    assert ArmPlant(params, 5e-4)._fast is None
