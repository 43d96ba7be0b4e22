"""rtloop.identify.estimator: ZOH d2c / c2d against the paper's (61)/(62), ARX, RLS (60),
validation, the
model file and the `identified` plant reading it, the PD regulator of the experiment."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from rtloop.errors import ConfigError
from rtloop.identify import estimator as ident
from rtloop.settings import model_file
from rtloop.settings.declare import Section

TS = 0.05
# The paper's (61) at Ts = 50 ms and (62), as printed.
NUM_61, DEN_61 = [0.001306, 0.001467], [1.0, -1.299, 0.299]
NUM_62, DEN_62 = [-0.01216, 1.91], [1.0, 24.15, 1.201e-12]


def printed(value: float, digits: int) -> float:
    """``value`` rounded to ``digits`` significant digits, as the paper prints it."""
    return float(f"{value:.{digits}g}")


# ---------------------------------------------------------------------------- d2c / c2d


def test_d2c_of_the_papers_61_gives_its_62_to_the_printed_digits():
    num, den = ident.d2c(NUM_61, DEN_61, TS)
    assert len(num) == 2 and len(den) == 3 and den[0] == 1.0
    assert printed(num[0], 4) == -0.01216
    assert printed(num[1], 3) == 1.91
    assert printed(den[1], 4) == 24.15
    # The constant of the denominator: the paper prints 1.201e-12, we get another number of that
    # kind (here 0: -1.299 + 0.299 = -1 puts a discrete pole exactly at z = 1). Both are
    # rounding residue, not a coefficient: the pole they make, -den[2] / den[1], is ~5e-14 rad/s
    # (a time constant of a million years) against the other pole's 24 rad/s. A careful
    # comparison is therefore relative to den[1]: both sit below 1e-9 of it, i.e. the model is
    # an exact integrator times a first-order lag, which is what the paper's (62) says.
    assert abs(den[2]) < 1e-9 * den[1]
    assert abs(DEN_62[2]) < 1e-9 * DEN_62[1]


def test_c2d_of_the_papers_62_gives_its_61_to_the_printed_digits():
    num, den = ident.c2d(NUM_62, DEN_62, TS)
    assert [printed(v, 4) for v in num] == NUM_61
    # The paper prints A to three decimals: -1.29894 -> -1.299, 0.29894 -> 0.299.
    assert [round(float(v), 3) for v in den] == [1.0, -1.299, 0.299]


@pytest.mark.parametrize("num, den", [
    ([2.0], [1.0, 3.0]),                      # first order
    ([1.0, 4.0], [1.0, 6.0, 25.0]),            # complex poles 3 +- 4j, below Nyquist (62.8)
    ([-0.01216, 1.91], [1.0, 24.15, 0.0]),     # the paper's integrator, exactly
    ([0.5, 1.0, 2.0], [1.0, 4.0, 9.0, 10.0]),  # third order
])
def test_d2c_inverts_c2d(num, den):
    numd, dend = ident.c2d(num, den, TS)
    numc, denc = ident.d2c(numd, dend, TS)
    np.testing.assert_allclose(denc, den, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(numc, num, rtol=1e-7, atol=1e-9)


def test_d2c_refuses_a_pole_on_the_negative_real_axis():
    with pytest.raises(ident.IdentificationError, match="negative real axis"):
        ident.d2c([1.0], [1.0, 0.5], TS)  # z = -0.5: flips sign each sample


def test_poles_and_zeros_flag_the_papers_non_minimum_phase_zero():
    pz = ident.poles_zeros(NUM_62, DEN_62)
    assert pz.nonminimum_phase
    assert pz.zeros[0].real == pytest.approx(1.91 / 0.01216)  # +157 rad/s
    assert sorted(pz.poles.real)[0] == pytest.approx(-24.15)
    # The discrete (61) has its sampling zero at -1.123, outside the unit circle.
    pzd = ident.poles_zeros(NUM_61, DEN_61, discrete=True)
    assert pzd.nonminimum_phase and pzd.zeros[0] == pytest.approx(-0.001467 / 0.001306)
    assert not ident.poles_zeros([1.0, 5.0], [1.0, 2.0, 1.0]).nonminimum_phase


def test_to_lti_gives_scipy_transfer_functions():
    discrete = ident.to_lti(NUM_61, DEN_61, TS)
    continuous = ident.to_lti(NUM_62, DEN_62)
    assert discrete.dt == TS and continuous.dt is None
    # Same step response at the sample instants (ZOH equivalence), to the printed digits.
    _, (yd,) = discrete.step(n=40)
    t = np.arange(40) * TS
    _, yc = continuous.step(T=t)
    np.testing.assert_allclose(yd[1:, 0], yc[1:], rtol=1e-3)


# ---------------------------------------------------------------------------- ARX and RLS

TRUE_THETA = np.array([1.0, 0.5, -1.5, 0.7])  # b0, b1, a1, a2: poles 0.75 +- 0.37j
STRUCTURE = ident.ArxStructure(2, 2, 1)


def arx_data(n: int, noise: float, seed: int = 3, theta: np.ndarray = TRUE_THETA,
             switch: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A PRBS-driven ARX system with white equation error (``switch``: new Theta halfway)."""
    rng = np.random.default_rng(seed)
    u = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    e = noise * rng.standard_normal(n)
    y = np.zeros(n)
    for t in range(2, n):
        th = switch if (switch is not None and t >= n // 2) else theta
        y[t] = (th[0] * u[t - 1] + th[1] * u[t - 2] - th[2] * y[t - 1] - th[3] * y[t - 2]
                + e[t])
    return u, y


def test_arx_structure_orders_theta_and_polynomials_as_the_paper():
    assert STRUCTURE.names() == ["b0", "b1", "a1", "a2"]
    num, den = STRUCTURE.polynomials([0.001306, 0.001467, -1.299, 0.299])
    np.testing.assert_array_equal(num, NUM_61)
    np.testing.assert_array_equal(den, DEN_61)
    u, y = [1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0]
    np.testing.assert_array_equal(STRUCTURE.regressor(u, y, 3), [3.0, 2.0, -30.0, -20.0])
    # A delay of 2 and nb = 1: B(z)/A(z) = b0 / (z^2 (z + a1)) -> z^-2 b0 / (1 + a1 z^-1).
    num, den = ident.ArxStructure(1, 1, 2).polynomials([0.5, -0.8])
    np.testing.assert_array_equal(num, [0.5])
    np.testing.assert_array_equal(den, [1.0, -0.8, 0.0])


def test_rls_converges_to_the_true_parameters_with_noise():
    u, y = arx_data(4000, noise=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no slow-convergence warning here
        rls, diag = ident.fit_rls(u, y, STRUCTURE, c=1000.0)
    # Stated tolerance: every parameter within 2 % of the truth (noise std 0.1 against an output
    # of std ~3: the estimate's own spread is ~0.3 %).
    np.testing.assert_allclose(rls.theta, TRUE_THETA, rtol=0.02)
    assert not diag.slow and diag.prior_bias < 1e-3
    assert len(rls.history) == 3998


def test_rls_is_exactly_regularised_least_squares():
    """(60) from P(0) = c I, Theta(0) = 0 minimises |Y - Phi Theta|^2 + |Theta|^2 / c."""
    u, y = arx_data(300, noise=0.1)
    phi, target = ident.arx_regression(u, y, STRUCTURE)
    c = 0.5
    rls = ident.RecursiveLeastSquares(4, c=c)
    for row, value in zip(phi, target):
        rls.update(row, value)
    exact = np.linalg.solve(phi.T @ phi + np.eye(4) / c, phi.T @ target)
    np.testing.assert_allclose(rls.theta, exact, rtol=1e-8)


@pytest.mark.parametrize("c", [1.0, 1e8])
def test_rls_outside_the_papers_range_still_converges(c):
    u, y = arx_data(4000, noise=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rls, diag = ident.fit_rls(u, y, STRUCTURE, c=c)
    np.testing.assert_allclose(rls.theta, TRUE_THETA, rtol=0.02)
    assert "outside" in diag.message


def test_rls_with_a_tiny_p0_warns_that_it_converges_slowly_and_still_gets_there():
    # c = 0.01: a prior of |Theta|^2 / c = 100 |Theta|^2 against the data's information of
    # ~0.6 per sample in its weakest direction.
    u, y = arx_data(400, noise=0.1)
    with pytest.warns(ident.SlowConvergenceWarning, match="converges slowly.*c = 0.01, outside"):
        rls, diag = ident.fit_rls(u, y, STRUCTURE, c=0.01)
    assert diag.slow and diag.prior_bias > 0.1
    assert np.max(np.abs(rls.theta / TRUE_THETA - 1.0)) > 0.1  # really not there yet
    # Given enough data the same c does get there (the prior's pull fades as 1/N), silently.
    u, y = arx_data(20000, noise=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rls, diag = ident.fit_rls(u, y, STRUCTURE, c=0.01)
    np.testing.assert_allclose(rls.theta, TRUE_THETA, rtol=0.02)


def test_forgetting_factor_tracks_a_change_that_plain_rls_averages():
    changed = np.array([0.5, 0.8, -1.2, 0.5])
    u, y = arx_data(4000, noise=0.05, switch=changed)
    forgetting, _ = ident.fit_rls(u, y, STRUCTURE, c=1000.0, forgetting=0.98)
    plain, _ = ident.fit_rls(u, y, STRUCTURE, c=1000.0)
    np.testing.assert_allclose(forgetting.theta, changed, rtol=0.05)
    assert np.max(np.abs(plain.theta - changed)) > 0.1


def test_rls_rejects_bad_settings():
    with pytest.raises(ValueError, match="c > 0"):
        ident.RecursiveLeastSquares(4, c=0.0)
    with pytest.raises(ValueError, match="forgetting"):
        ident.RecursiveLeastSquares(4, forgetting=1.5)


# ---------------------------------------------------------------------------- validation


def test_simulate_arx_reproduces_noise_free_data_and_fit_is_matlabs_nrmse():
    u, y = arx_data(500, noise=0.0)
    simulated = ident.simulate_arx(TRUE_THETA, STRUCTURE, u[100:], y[100:])
    np.testing.assert_allclose(simulated, y[100:], atol=1e-9)
    assert ident.fit_percent(y, y) == 100.0
    assert ident.fit_percent(y, np.full_like(y, y.mean())) == pytest.approx(0.0)
    # A model with a wrong gain simulates worse than the true one, on the input alone.
    wrong = TRUE_THETA * np.array([1.3, 1.3, 1.0, 1.0])
    worse = ident.simulate_arx(wrong, STRUCTURE, u[100:], y[100:])
    assert ident.fit_percent(y[100:], worse) < 90.0
    with pytest.raises(ident.IdentificationError, match="constant"):
        ident.fit_percent([1.0, 1.0], [1.0, 1.0])


def test_online_estimator_decimates_the_voltage_by_block_mean_and_the_angle_at_the_instant():
    columns = ["t", "j.position", "j.voltage_applied"]
    est = ident.OnlineArxEstimator(columns, "j", 4, STRUCTURE, 1000.0, 1.0,
                                   estimation_samples=100, capacity=10)
    for k in range(10):  # 2.5 blocks: only the whole ones count
        est.record([k * 0.005, float(k), float(k % 4)])
    assert est.samples == 2
    np.testing.assert_array_equal(est.y[:2], [0.0, 4.0])  # ticks 0 and 4
    np.testing.assert_array_equal(est.u[:2], [1.5, 1.5])  # mean of 0, 1, 2, 3
    with pytest.raises(ValueError, match="no joint"):
        ident.OnlineArxEstimator(columns, "k", 4, STRUCTURE, 1000.0, 1.0, 10, 10)


def test_online_estimator_equals_offline_rls_on_the_decimated_data():
    u, y = arx_data(300, noise=0.1)
    columns = ["t", "j.position", "j.voltage_applied"]
    est = ident.OnlineArxEstimator(columns, "j", 3, STRUCTURE, 1000.0, 1.0,
                                   estimation_samples=250, capacity=300)
    for j in range(300):
        for i in range(3):  # u held over the block; y read at its first tick
            est.record([0.0, y[j] if i == 0 else 99.0, u[j]])
    offline, _ = ident.fit_rls(u[:250], y[:250], STRUCTURE, c=1000.0)
    np.testing.assert_allclose(est.rls.theta, offline.theta, rtol=1e-12)
    assert est.update_samples[0] == 2 and est.update_samples[-1] == 249


# ---------------------------------------------------------------------------- model file


def model_from_paper() -> ident.IdentifiedModel:
    return ident.IdentifiedModel.from_theta([0.001306, 0.001467, -1.299, 0.299], STRUCTURE, TS)


def test_model_file_round_trip_and_gain_and_pole(tmp_path):
    model = model_from_paper()
    gain, pole = model.gain_and_pole()
    assert gain == pytest.approx(1.91, rel=1e-3) and pole == pytest.approx(24.15, rel=1e-3)
    assert model.discrete().dt == TS and model.continuous().dt is None
    np.testing.assert_allclose(model.continuous().den, model.den_c)
    path = tmp_path / "m.toml"
    ident.write_model(path, model, {"fit_percent": 93.5, "joint": "joint1", "theta": model.theta})
    read = model_file.read_model(path)
    np.testing.assert_array_equal(read.num, model.num_c)
    np.testing.assert_array_equal(read.den, model.den_c)
    assert read.sample_time == TS and read.num_d == tuple(NUM_61)
    assert read.info["fit_percent"] == 93.5 and read.info["joint"] == "joint1"


@pytest.mark.parametrize("text, key, problem", [
    ('format = "other"\nversion = 1\n[continuous]\nnum = [1.0]\nden = [1.0, 1.0]\n',
     "format", "must be 'rtloop-model'"),
    ('format = "rtloop-model"\nversion = 9\n[continuous]\nnum = [1.0]\nden = [1.0, 1.0]\n',
     "version", "version 1"),
    ('format = "rtloop-model"\nversion = 1\n[continuous]\nnum = [1.0, 2.0]\nden = [1.0, 1.0]\n',
     "continuous.num", "strictly proper"),
    ('format = "rtloop-model"\nversion = 1\n[continuous]\nnum = [1.0]\nden = [0.0, 1.0]\n',
     "continuous.den", "leading"),
    ('format = "rtloop-model"\nversion = 1\n[continuous]\nnum = [1.0]\nden = [1.0, "x"]\n',
     "continuous.den[1]", "must be a number"),
    ('format = "rtloop-model"\nversion = 1\n[continuous]\nnum = [1.0]\nden = ['
     + ", ".join(["1.0"] * 30) + "]\n", "continuous.den", "at most 21"),
    ('format = "rtloop-model"\nversion = 1\n[continuous]\nnum = [1.0]\nden = [1.0, 1.0]\n'
     "gain = 3\n", "continuous.gain", "unknown key"),
    ('format = "rtloop-model"\nversion = 1\n', "continuous", "missing"),
])
def test_bad_model_files_name_the_file_and_the_key(tmp_path, text, key, problem):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        model_file.read_model(path)
    assert info.value.file == str(path) and info.value.key == key
    assert problem in info.value.problem


def test_model_file_size_is_bounded(tmp_path):
    path = tmp_path / "huge.toml"
    path.write_text("# " + "x" * (model_file.MAX_MODEL_BYTES + 1))
    with pytest.raises(ConfigError, match="not a model file"):
        model_file.read_model(path)
    with pytest.raises(ConfigError, match="cannot read the model file"):
        model_file.read_model(tmp_path / "absent.toml")


def test_identified_plant_reads_a_model_file_relative_to_the_config(tmp_path):
    from emulator.plant import IdentifiedPlant, parse_identified

    (tmp_path / "models").mkdir()
    ident.write_model(tmp_path / "models" / "m.toml", model_from_paper(), {})
    config_file = str(tmp_path / "run.toml")
    # model replaces num/den (so --set plant.identified.model=... works on step.toml)
    params = parse_identified(Section({"model": "models/m.toml", "num": [9.0],
                                       "den": [1.0, 9.0]}, config_file, "plant.identified"))
    np.testing.assert_allclose(params.num, [-0.01216, 1.91], rtol=1e-3)
    np.testing.assert_allclose(params.den[:2], [1.0, 24.15], rtol=1e-3)
    # The plant simulates it: with no gravity, 1 V for 2 s moves it ~ (1.91 / 24.15) (2 - 1/24)
    plant = IdentifiedPlant(params.__class__(params.num, params.den, 0.0, 0.0), 0.0005)
    for _ in range(4000):
        plant.step([1.0], 0.0005)
    assert plant.positions[0] == pytest.approx(1.91 / 24.15 * (2.0 - 1 / 24.15), rel=0.01)
    with pytest.raises(ConfigError) as info:
        parse_identified(Section({"model": "models/none.toml"}, config_file, "plant.identified"))
    assert "none.toml" in info.value.file


# ---------------------------------------------------------------------------- PD regulator


def test_pd_regulator_holds_its_voltage_for_the_sample_time():
    from rtloop.control import make_controller, parse_controller

    s = Section({"kind": "pd", "pd": {"kp": 10.0, "kd": 1.0, "hold": 0.015}}, "c.toml",
                "joints.j.controller")
    kind, params = parse_controller(s, 0.005)
    pd = make_controller(kind, params, 0.005)
    volts = [pd.step(1.0, 0.1 * k, 2.0) for k in range(6)]
    assert volts == [pytest.approx(10.0 * 1.0 - 2.0)] * 3 + [pytest.approx(10 * 0.7 - 2.0)] * 3
    assert pd.desired == 1.0
    bad = Section({"kind": "pd", "pd": {"kp": 10.0, "hold": 0.012}}, "c.toml",
                  "joints.j.controller")
    with pytest.raises(ConfigError, match="hold: must be a multiple"):
        parse_controller(bad, 0.005)


def test_format_polynomial_reads_like_the_paper():
    assert ident.format_polynomial([1.0, -1.299, 0.299], "q") == "q^2 - 1.299 q + 0.299"
    assert ident.format_polynomial([0.001306, 0.001467], "q") == "0.001306 q + 0.001467"
    assert ident.format_polynomial([-0.01216, 1.91], "s") == "-0.01216 s + 1.91"
    assert not math.isnan(ident.fit_percent([0.0, 1.0], [0.0, 0.9]))
