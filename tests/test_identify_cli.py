"""`rtloop identify` end to end, lockstep, fixed seeds: the closed-loop experiment through the
full Loop (sensor chain on), the model it writes, the RAC on that model, the arm, the errors."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
from runs import OFFLINE, OFFLINE_ARGS

from rtloop.config.schema import load_config
from rtloop.identify import estimator as ident
from rtloop.runner.runlog import read_log
from rtloop.settings import model_file
from rtloop.tools.cli import main

ROOT = Path(__file__).resolve().parent.parent
IDENTIFY = ROOT / "configs" / "identify.toml"


def run_cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """`rtloop identify configs/identify.toml` on the identified plant T(s) (62)."""
    from rtloop.identify.config import load_identify_config

    config, _ = load_identify_config(IDENTIFY)
    assert config.plant_kind == "identified" and config.driver.sensors  # the rig's sensor chain
    assert config.rig.joints[0].pot_noise > 0 and config.rig.joints[0].filter_hz == 10.0
    tmp = tmp_path_factory.mktemp("identify")
    model, figures, log = tmp / "model.toml", tmp / "figures", tmp / "identify.rtlog"
    code, out, err = run_cli("identify", str(IDENTIFY), "--out", str(model), "--plot",
                             str(figures), "--log", str(log))
    return code, out, err, model, figures, log


def test_identify_recovers_the_pole_and_gain_of_the_identified_plant(identified):
    code, out, err, model_path, _, _ = identified
    assert code == 0, err
    model = model_file.read_model(model_path)
    num, den = np.array(model.num), np.array(model.den)
    poles = np.roots(den)
    fast = -poles[np.argmax(np.abs(poles))].real
    slow = poles[np.argmin(np.abs(poles))]
    assert fast == pytest.approx(24.15, rel=0.10)  # the pole near 24 rad/s
    assert num[-1] == pytest.approx(1.91, rel=0.10)  # the gain of K / (s (s + a))
    assert abs(slow) < 0.01 * fast  # and the other pole is (nearly) the integrator
    # The discrete model kept beside it is its ZOH equivalent at 50 ms.
    numd, dend = ident.c2d(num, den, model.sample_time)
    np.testing.assert_allclose(dend, model.den_d, rtol=1e-8)
    np.testing.assert_allclose(numd, model.num_d, rtol=1e-6)
    assert model.sample_time == 0.05
    assert model.info["fit_percent"] > 85.0
    # What the user reads: (61)- and (62)-like lines, poles/zeros, the fit, the model path.
    for text in ("discrete (like (61)):   B/A = (", "continuous (like (62)): T(s) = (",
                 "poles s = ", "zeros s = ", "fit on the validation steps", "RLS converged",
                 "decimated 10:1", str(model_path)):
        assert text in out
    zeros = np.roots(num)
    assert ("NON-MINIMUM PHASE" in out) == bool(np.any(zeros.real > 0))


def test_identify_writes_the_figures(identified):
    import matplotlib.image

    code, _, _, _, figures, _ = identified
    assert code == 0
    for name in ("parameters.png", "validation.png"):
        image = matplotlib.image.imread(figures / name)
        assert image.shape[0] > 200 and image.shape[1] > 400
        assert image[..., :3].std() > 0.05  # not a blank canvas


def test_the_run_log_replayed_offline_gives_the_online_estimate(identified):
    """The estimator is a sink: replaying the logged rows (result_from_log, for `rtloop plot`)
    reproduces the online RLS exactly, and the log holds every tick of the experiment."""
    from rtloop.tools.ident_cli import result_from_log

    code, out, _, model_path, _, log_path = identified
    assert code == 0
    log = read_log(log_path)
    assert not log.truncated and len(log.data) == 11600
    assert log.header["identify"]["sample_time"] == 0.05
    replayed = result_from_log(log_path)
    info = model_file.read_model(model_path).info
    np.testing.assert_allclose(replayed.model.theta, info["theta"], rtol=1e-12)
    assert replayed.fit == pytest.approx(info["fit_percent"], rel=1e-12)
    assert len(replayed.history) == 958  # one update per estimation sample after the first 2
    # Excitation within +-Vmax (the loop's clamp), and it uses the whole range.
    volts = log.column("joint1.voltage_applied")
    assert np.max(np.abs(volts)) == 12.0


def test_rtloop_plot_of_an_identification_log_adds_figs_4_and_5(identified, tmp_path):
    log_path = identified[5]
    code, out, err = run_cli("plot", str(log_path), "--out", str(tmp_path / "plots"))
    assert code == 0, err
    names = {Path(line).name for line in out.split()}
    assert {"parameters.png", "validation.png", "joint1_response.png"} <= names
    for name in ("parameters.png", "validation.png"):
        assert (tmp_path / "plots" / name).read_bytes()[:4] == b"\x89PNG"


def test_result_from_log_refuses_a_log_of_another_run(tmp_path):
    from rtloop.runner.runlog import LogError
    from rtloop.tools.ident_cli import result_from_log

    log = tmp_path / "step.rtlog"
    code, _, _ = run_cli("run", str(ROOT / "configs" / "step.toml"), *OFFLINE_ARGS,
                         "--duration", "0.1",
                         "--log", str(log))
    assert code == 0
    with pytest.raises(LogError, match="not the log of an identification run"):
        result_from_log(log)


def run_step(config: Path, model: Path) -> tuple[dict, np.ndarray, list[str]]:
    from drivers import make_driver
    from rtloop.core.clock import make_clock
    from rtloop.core.loop import Loop

    cfg = load_config(config, [*OFFLINE, f"plant.identified.model={model}"])
    assert cfg.plant.num != (-0.01216, 1.91)  # really the identified model

    class Rows:
        def __init__(self) -> None:
            self.rows: list[list[float]] = []

        def record(self, row: list[float]) -> None:
            self.rows.append(list(row))

    rows = Rows()
    loop = Loop(cfg, make_driver(cfg), make_clock("lockstep", cfg.run.period), sinks=[rows])
    result = loop.run()
    assert result.exit_code == 0
    return result.summary, np.array(rows.rows), loop.columns


def test_the_rac_on_the_identified_model_meets_the_foundations_claims(identified):
    """The paper's "RAC (identified model)": experiment 1 (configs/step.toml) on the model
    rtloop identify wrote."""
    code, _, _, model_path, _, _ = identified
    assert code == 0
    summary, data, columns = run_step(ROOT / "configs" / "step.toml", model_path)
    t = data[:, 0]
    error = data[:, columns.index("joint1.error")]
    volts = data[:, columns.index("joint1.voltage_applied")]
    for end in (10.0, 16.0, 20.0):  # the last second before each disturbance jump and the end
        window = (t >= end - 1.0) & (t < end)
        assert np.max(np.abs(error[window])) < 0.03, end
    assert np.max(np.abs(volts)) <= 12.0
    assert np.sum(np.abs(volts) == 12.0) > 10  # it saturates
    without, _, _ = run_step(ROOT / "configs" / "step_without_rac.toml", model_path)
    rac_iae = summary["joints"]["joint1"]["iae"]
    assert rac_iae < 0.5 * without["joints"]["joint1"]["iae"]


def test_identify_the_arm_gives_a_usable_low_order_model(tmp_path):
    model_path = tmp_path / "arm.toml"
    code, out, err = run_cli("identify", str(IDENTIFY), "--set", "plant.kind=arm", "--out",
                             str(model_path))
    assert code == 0, err
    model = model_file.read_model(model_path)
    assert len(model.den) == 3  # second order
    assert model.info["fit_percent"] > 80.0
    assert model.info["plant"] == "arm"


def test_a_p0_in_the_papers_range_is_reported_as_slow_on_this_data(tmp_path):
    code, out, _ = run_cli("identify", str(IDENTIFY), "--set", "identify.c=1000", "--out",
                           str(tmp_path / "m.toml"))
    assert code == 0
    assert "RLS converges slowly" in out and "c = 1000, inside" in out


@pytest.mark.parametrize("overrides, key, problem", [
    (["run.duration=5.0"], "run.duration", "is set by [identify]"),
    (["joints.joint1.reference={kind='hold'}"], "joints.joint1.reference", "set by [identify]"),
    (["identify.sample_time=0.0525", "identify.dwell=2.1"], "identify.sample_time",
     "multiple of run.period"),
    (["identify.dwell=2.01"], "identify.dwell", "multiple of sample_time"),
    (["identify.joint='elbow'"], "identify.joint", "no joint 'elbow'"),
    (["identify.steps=[1.0]"], "identify.steps", "at least 2"),
    (["identify.dwel=2.0"], "identify.dwel", "unknown key"),
    (["identify.dwell=0.1"], "identify.dwell", "at least 10 samples"),
    (["joints.joint1.controller.pd.hold=0.012"], "joints.joint1.controller.pd.hold",
     "multiple of run.period"),
])
def test_identify_config_errors_name_the_key_and_exit_2(tmp_path, overrides, key, problem):
    sets = [arg for o in overrides for arg in ("--set", o)]
    code, out, err = run_cli("identify", str(IDENTIFY), *sets, "--out", str(tmp_path / "m.toml"))
    assert code == 2
    assert f"{IDENTIFY}: {key}: " in err and problem in err
    assert "Traceback" not in err
    assert not (tmp_path / "m.toml").exists()


def test_identify_needs_an_identify_table(tmp_path):
    code, _, err = run_cli("identify", str(ROOT / "configs" / "step.toml"))
    assert code == 2 and "identify: missing (required)" in err


def test_a_fault_during_the_experiment_safe_stops_and_writes_no_model(tmp_path):
    # A speed limit below the saturated steps' 0.95 rad/s (a position limit inside the set
    # points is refused at load: the reference would cross it).
    code, out, err = run_cli("identify", str(IDENTIFY), "--set",
                             "joints.joint1.limits.speed=0.5", "--out",
                             str(tmp_path / "m.toml"))
    assert code == 5  # ExitCode.LIMIT
    assert "did not complete" in err and "beyond its limit" in err
    assert not (tmp_path / "m.toml").exists()


def test_a_controller_that_does_not_hold_is_noted_and_an_unwritable_model_is_reported(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, out, err = run_cli("identify", str(IDENTIFY), "--set",
                             "joints.joint1.controller.pd.hold=0.0", "--out",
                             str(blocker / "m.toml"))
    assert "does not hold its voltage" in out
    assert "fit on the validation steps" in out  # it still identifies
    assert code == 2 and "cannot write" in err and "Traceback" not in err
