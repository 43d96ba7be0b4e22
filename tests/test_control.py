"""Each equation of the controller against small hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import linalg, signal

from rtloop.control.derivative import FilteredDerivative
from rtloop.control.inner_loop import InnerLoopController, InnerLoopParams
from rtloop.control.rac import (
    RacParams,
    RobustAdaptiveController,
    aleph_chain_matrices,
    error_model_matrix,
    lyapunov_weights,
)
from rtloop.control.reference_model import (
    InnerLoopGains,
    ReferenceModel,
    discretise_zoh,
    reference_model_matrices,
)

T = 0.005
GAINS = InnerLoopGains(64.0, 16.0, 64.0)


def rac_params(**changes) -> RacParams:
    base = dict(gains=GAINS, b=(0.0,), theta_weights=(17.0, 1.0, 1e-3), mu_initial=(1.0,),
                mu_proportional=(0.03,), mu_integral=(0.1,), mu0_initial=(1.34, 1e-3),
                mu0_proportional=(0.05, 1e-4), mu0_integral=(0.05, 1e-4),
                derivative_cutoff_hz=20.0)
    base.update(changes)
    return RacParams(**base)


# --------------------------------------------------------------------- reference model (15)


def test_inner_loop_voltage_is_eq_13():
    assert GAINS.voltage(0.5, -2.0, 1.0) == pytest.approx(-64 * 0.5 + 16 * 2.0 + 64 * 1.0)


def test_reference_model_zoh_matches_scipy_and_the_matrix_exponential():
    a, b = reference_model_matrices(GAINS)
    assert a.tolist() == [[0.0, 1.0], [-64.0, -16.0]]
    assert b.ravel().tolist() == [0.0, 64.0]
    ad, bd = discretise_zoh(a, b, T)
    ad_ref, bd_ref, *_ = signal.cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), T, "zoh")
    np.testing.assert_allclose(ad, ad_ref, rtol=0, atol=1e-15)
    # Independent check: exp([[A, B], [0, 0]] T) holds (Ad, Bd) in its top rows.
    block = np.zeros((3, 3))
    block[:2, :2], block[:2, 2:] = a, b
    e = linalg.expm(block * T)
    np.testing.assert_allclose(ad, e[:2, :2], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bd, e[:2, 2:], rtol=1e-12, atol=1e-14)
    # The plain-float update of ReferenceModel is that same map.
    model = ReferenceModel(GAINS, T)
    model.start(0.3, -0.7)
    model.advance(1.0)
    expected = ad @ np.array([0.3, -0.7]) + bd[:, 0] * 1.0
    assert [model.position, model.velocity] == pytest.approx(expected.tolist(), abs=1e-15)


def test_reference_model_tracks_a_constant_with_zero_steady_error():
    model = ReferenceModel(GAINS, T)
    model.start(-0.4, 0.0)
    for _ in range(4000):  # 20 s, the slowest pole is at -8 rad/s
        model.advance(1.25)
    assert model.position == pytest.approx(1.25, abs=1e-12)
    assert model.velocity == pytest.approx(0.0, abs=1e-12)
    assert model.acceleration(1.25) == pytest.approx(0.0, abs=1e-9)


def test_reference_model_starts_at_the_measured_state():
    controller = RobustAdaptiveController(rac_params(), T)
    controller.step(1.0, 0.2, -0.1)
    assert (controller.desired, controller.desired_velocity) == (0.2, -0.1)
    assert controller.error_derivatives[:2] == [0.0, 0.0]  # Remark 3.2: z_m(0) = 0


# --------------------------------------------------------------------- error model (36), (37)


def test_error_model_matrix_p1_and_p2_by_hand():
    am = error_model_matrix([0.5], [2.0], [3.0, 4.0])
    # z = [xi, delta_1, delta_2]: xi' = b1 xi + delta_1; delta' = [delta_2, -a1 xi - a0 delta]
    assert am.tolist() == [[0.5, 1.0, 0.0], [0.0, 0.0, 1.0], [-2.0, -3.0, -4.0]]
    am2 = error_model_matrix([0.1, 0.2], [5.0, 6.0], [7.0, 8.0])
    # z = [xi, xi', delta_1, delta_2], row p-1 = [b2, b1, C]
    assert am2.tolist() == [[0.0, 1.0, 0.0, 0.0], [0.2, 0.1, 1.0, 0.0],
                            [0.0, 0.0, 0.0, 1.0], [-6.0, -5.0, -7.0, -8.0]]


def test_lyapunov_weights_solve_eq_37():
    b, alpha, alpha0 = [0.0], [6.0], [11.0, 6.0]  # (s + 1)(s + 2)(s + 3)
    q = np.diag([1.0, 2.0, 3.0])
    w = lyapunov_weights(b, alpha, alpha0, q)
    am = error_model_matrix(b, alpha, alpha0)
    p = linalg.solve_continuous_lyapunov(am.T, -q)
    np.testing.assert_allclose(am.T @ p + p @ am + q, 0.0, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(p) > 0.0)
    assert w == pytest.approx(p[-1].tolist())


def test_lyapunov_weights_refuse_a_non_hurwitz_model():
    with pytest.raises(ValueError, match="not Hurwitz"):
        lyapunov_weights([0.0], [-1.0], [1.0, 1.0], np.eye(3))


def test_aleph_chain_is_an_integrator_for_p1_and_a_double_integrator_for_p2():
    ad, bd = aleph_chain_matrices([0.0], T)
    assert ad.tolist() == [[1.0]] and bd[:, 0].tolist() == pytest.approx([T])
    ad, bd = aleph_chain_matrices([0.0, 0.0], T)
    np.testing.assert_allclose(ad, [[1.0, T], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(bd[:, 0], [T * T / 2, T], atol=1e-15)
    # b1 > 0: aleph' = Lambda + b1 aleph, exact ZOH = e^(b1 T)
    ad, bd = aleph_chain_matrices([2.0], T)
    assert ad[0, 0] == pytest.approx(math.exp(2.0 * T))
    assert bd[0, 0] == pytest.approx((math.exp(2.0 * T) - 1.0) / 2.0)


# --------------------------------------------------------------------- filtered derivative


def test_filtered_derivative_of_a_ramp_converges_to_its_slope_without_a_kick():
    d = FilteredDerivative(20.0, T)
    assert d.update(5.0) == 0.0  # the first sample only primes it
    for k in range(1, 400):
        out = d.update(5.0 + 3.0 * k * T)
    assert out == pytest.approx(3.0, rel=1e-9)
    tau = 1.0 / (2 * math.pi * 20.0)
    d.reset()
    d.update(0.0)
    assert d.update(1.0) == pytest.approx(1.0 / (tau + T))  # backward Euler of s/(tau s + 1)


# --------------------------------------------------------------------- the RAC, tick by tick


def test_rac_three_ticks_by_hand():
    prm = rac_params()
    c = RobustAdaptiveController(prm, T)
    tau = 1.0 / (2 * math.pi * 20.0)

    # Tick 1: the model starts at the measured state, all errors zero, V = -K x + K0 nu_d.
    v1 = c.step(1.0, 0.0, 0.0)
    assert v1 == pytest.approx(64.0)
    assert c.corrective_rate == 0.0 and c.aleph == 0.0 and c.nu == 1.0
    assert c.mu == [1.0] and c.mu0 == [1.34, 1e-3]

    # The reference model moved by its ZOH from [0, 0] with nu_d = 1.
    ad, bd = discretise_zoh(*reference_model_matrices(GAINS), T)
    yd, yd_dot = (bd[:, 0] * 1.0).tolist()
    assert (c.reference_model.position, c.reference_model.velocity) == pytest.approx(
        (yd, yd_dot), abs=1e-15)

    # Tick 2, by hand.
    q, qd = 0.001, 0.2
    v2 = c.step(1.0, q, qd)
    xi, xi_dot = q - yd, qd - yd_dot
    xi_ddot = (xi_dot - 0.0) / (tau + T)
    theta = 17.0 * xi + 1.0 * xi_dot + 1e-3 * xi_ddot  # delta = [xi', xi''] for p = 1, b1 = 0
    mu1 = 1.0 + 0.03 * xi * theta + 0.1 * (T * xi * theta)
    mu0_1 = 1.34 + 0.05 * xi_dot * theta + 0.05 * (T * xi_dot * theta)
    mu0_2 = 1e-3 + 1e-4 * xi_ddot * theta + 1e-4 * (T * xi_ddot * theta)
    lam = -(mu0_1 * xi_dot + mu0_2 * xi_ddot) - mu1 * xi
    assert c.error_derivatives == pytest.approx([xi, xi_dot, xi_ddot], rel=1e-12)
    assert c.theta == pytest.approx(theta, rel=1e-12)
    assert c.mu == pytest.approx([mu1], rel=1e-12)
    assert c.mu0 == pytest.approx([mu0_1, mu0_2], rel=1e-12)
    assert c.corrective_rate == pytest.approx(lam, rel=1e-12)
    assert c.aleph == 0.0  # aleph(t2) = aleph(t1) + T Lambda(t1) = 0
    assert v2 == pytest.approx(-64 * q - 16 * qd + 64 * 1.0, rel=1e-12)

    # Tick 3: aleph integrated Lambda of tick 2 (eq. (21), p = 1): nu = nu_d + T Lambda.
    c.step(1.0, 0.002, 0.3)
    assert c.aleph == pytest.approx(T * lam, rel=1e-12)
    assert c.nu == pytest.approx(1.0 + T * lam, rel=1e-12)
    assert c.voltage == pytest.approx(-64 * 0.002 - 16 * 0.3 + 64 * c.nu, rel=1e-12)


def test_rac_with_b_nonzero_uses_delta_of_eq_20():
    c = RobustAdaptiveController(rac_params(b=(0.5,)), T)
    c.step(0.0, 0.0, 0.0)
    c.step(0.0, 0.01, 0.1)
    xi, xi_dot, xi_ddot = c.error_derivatives
    assert c.delta == pytest.approx([xi_dot - 0.5 * xi, xi_ddot - 0.5 * xi_dot], rel=1e-12)


def test_rac_order_two_runs_and_exposes_every_signal():
    prm = rac_params(b=(0.0, 0.0), theta_weights=(10.0, 5.0, 1.0, 1e-3), mu_initial=(1.0, 1.0),
                     mu_proportional=(0.0, 0.0), mu_integral=(0.1, 0.1))
    c = RobustAdaptiveController(prm, T)
    assert c.signal_names[-4:] == ("mu1", "mu2", "mu0_1", "mu0_2")
    for k in range(5):
        c.step(1.0, 0.001 * k, 0.05 * k)
        assert len(c.signals()) == len(c.signal_names)
    assert len(c.error_derivatives) == 4  # xi, xi', xi'', xi'''


def test_rac_reset_restores_the_initial_state():
    c = RobustAdaptiveController(rac_params(), T)
    first = [c.step(1.0, 0.01 * k, 0.1) for k in range(50)]
    c.reset()
    again = [c.step(1.0, 0.01 * k, 0.1) for k in range(50)]
    assert first == again


def test_without_rac_is_the_inner_loop_on_the_reference():
    c = InnerLoopController(InnerLoopParams(GAINS), T)
    assert c.step(1.0, 0.25, 0.5) == pytest.approx(-64 * 0.25 - 16 * 0.5 + 64 * 1.0)
    assert c.nu == 1.0 and c.signals()[3] == 0.0  # aleph = 0, nu = nu_d
    assert c.desired == 0.25  # the reference model still starts at the measured state
