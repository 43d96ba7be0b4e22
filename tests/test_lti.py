"""rtloop.lti: scipy.signal's tf2ss and zoh cont2discrete, bit for bit, without importing it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from rtloop import lti

# (62) of the paper, the paper's reference model (15) with K = [64, 16], a third order, a
# numerator needing normalisation, a pure integrator chain
SYSTEMS = [
    ([-0.01216, 1.91], [1.0, 24.15, 1.201e-12]),
    ([64.0], [1.0, 16.0, 64.0]),
    ([2.0, 3.0, 5.0], [2.0, 7.0, 11.0, 13.0]),
    ([0.5], [4.0, 0.0]),
    ([1.0], [1.0, 0.0, 0.0]),
    ([2.0], [4.0]),  # a gain alone: scipy's null-state form
]


def random_systems(n: int) -> list[tuple[list[float], list[float]]]:
    rng = np.random.default_rng(25)
    out = []
    for _ in range(n):
        order = int(rng.integers(1, 7))
        den = [float(rng.uniform(0.5, 3.0))] + [float(v) for v in rng.normal(0, 20, order)]
        num = [float(v) for v in rng.normal(0, 5, int(rng.integers(1, order + 1)))]
        out.append((num, den))
    return out


@pytest.mark.parametrize(("num", "den"), SYSTEMS + random_systems(40))
def test_tf2ss_is_scipys(num: list[float], den: list[float]) -> None:
    ours, theirs = lti.tf2ss(num, den), signal.tf2ss(num, den)
    for mine, scipys in zip(ours, theirs):
        assert mine.shape == scipys.shape
        assert mine.dtype == scipys.dtype
        assert np.array_equal(mine, scipys)


@pytest.mark.parametrize(("num", "den"), SYSTEMS + random_systems(40))
@pytest.mark.parametrize("dt", [0.0005, 0.005, 0.001, 0.1])
def test_zoh_is_scipys_cont2discrete(num: list[float], den: list[float], dt: float) -> None:
    a, b, c, d = signal.tf2ss(num, den)
    ad, bd = lti.zoh(a, b, dt)
    sad, sbd, scd, sdd, sdt = signal.cont2discrete((a, b, c, d), dt, method="zoh")
    assert np.array_equal(ad, sad, equal_nan=True)
    assert np.array_equal(bd, sbd, equal_nan=True)


def test_zoh_of_a_state_space_with_two_inputs_and_outputs() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(4, 4)), rng.normal(size=(4, 2))
    c, d = rng.normal(size=(2, 4)), np.zeros((2, 2))
    ad, bd = lti.zoh(a, b, 0.01)
    sad, sbd, *_ = signal.cont2discrete((a, b, c, d), 0.01, method="zoh")
    assert np.array_equal(ad, sad) and np.array_equal(bd, sbd)


def test_tf2ss_refuses_what_scipy_refuses() -> None:
    with pytest.raises(ValueError, match="Improper"):
        lti.tf2ss([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="nonzero"):
        lti.tf2ss([1.0], [0.0, 0.0])


def test_tf2ss_trims_a_badly_conditioned_numerator_as_scipy_does() -> None:
    num, den = [1e-16, 2.0], [1.0, 3.0, 2.0]
    with pytest.warns(RuntimeWarning, match="Badly conditioned"):
        ours = lti.tf2ss(num, den)
    with pytest.warns(signal.BadCoefficients):
        theirs = signal.tf2ss(num, den)
    for mine, scipys in zip(ours, theirs):
        assert np.array_equal(mine, scipys)
