"""The paper's two experiments, lockstep, fixed seed, sensor chain on: the claims of Section 5.

Experiment 1 (step + disturbance (65)): with the RAC the error vanishes after each disturbance
jump, without it a steady error stays; the RAC's IAE is under half the baseline's; the applied
voltage saturates and never leaves +-12 V. Experiment 2 (cycloid (66)): max error < 0.1 rad.
Both on the identified model (62) and on the electrically driven arm (1)-(8).
"""

from __future__ import annotations

import numpy as np
import pytest
from runs import run_cli

PLANTS = ["identified", "arm"]


def window(run, start: float, end: float, column: str = "joint1.error") -> np.ndarray:
    t = run.log.column("t")
    return run.log.column(column)[(t >= start) & (t < end)]


@pytest.fixture(scope="module")
def experiment1(tmp_path_factory):
    base = tmp_path_factory.mktemp("exp1")
    return {(plant, config): run_cli(config, base, f'plant.kind="{plant}"',
                                     name=f"{plant}-{config}")
            for plant in PLANTS for config in ("step.toml", "step_without_rac.toml")}


@pytest.mark.parametrize("plant", PLANTS)
def test_rac_error_vanishes_after_each_disturbance_jump(experiment1, plant):
    run = experiment1[plant, "step.toml"]
    assert run.code == 0
    assert run.log.data.shape[0] == 4000
    for end in (10.0, 16.0, 20.0):
        assert np.abs(window(run, end - 1.0, end)).max() < 0.03, end


@pytest.mark.parametrize("plant", PLANTS)
def test_without_rac_keeps_a_steady_error_after_the_20V_jump(experiment1, plant):
    run = experiment1[plant, "step_without_rac.toml"]
    assert run.code == 0
    assert np.abs(window(run, 9.0, 10.0)).min() > 0.2


@pytest.mark.parametrize("plant", PLANTS)
def test_rac_iae_under_half_of_the_baseline(experiment1, plant):
    rac = experiment1[plant, "step.toml"].joint()["iae"]
    baseline = experiment1[plant, "step_without_rac.toml"].joint()["iae"]
    assert rac < 0.5 * baseline


@pytest.mark.parametrize("plant", PLANTS)
def test_voltage_saturates_and_stays_within_12V(experiment1, plant):
    run = experiment1[plant, "step.toml"]
    v = run.log.column("joint1.voltage_applied")
    assert np.all(np.abs(v) <= 12.0)
    assert np.isclose(np.abs(v).max(), 12.0)
    assert run.joint()["saturation_fraction"] > 0.0
    # The requested voltage (command + disturbance) really left the range: the clamp acted.
    requested = run.log.column("joint1.voltage_command") + run.log.column("joint1.disturbance")
    assert np.abs(requested).max() > 12.0


@pytest.mark.parametrize("plant", PLANTS)
def test_aleph_makes_up_most_of_nu_under_the_20V_disturbance(experiment1, plant):
    # Fig. 10: the corrective input carries the disturbance compensation.
    run = experiment1[plant, "step.toml"]
    aleph = window(run, 9.0, 10.0, "joint1.aleph")
    # 20 V / K0 = 0.3125 rad of nu is needed to cancel the disturbance.
    assert np.all(aleph < -0.25)


@pytest.mark.parametrize("plant", PLANTS)
def test_cycloid_max_tracking_error_below_0_1_rad(run_config, plant):
    run = run_config("cycloid.toml", f'plant.kind="{plant}"')
    assert run.code == 0
    assert run.joint()["max_abs_error"] < 0.1
    error = run.log.column("joint1.reference") - run.log.column("joint1.position")
    assert np.abs(error).max() < 0.1
    # The trajectory really moved: pi/2 at the end.
    assert abs(run.log.column("joint1.position")[-1] - np.pi / 2) < 0.02
