"""Beyond the paper: baselines, the saturation-aware RAC, two coupled joints, rtloop compare."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from runs import CONFIGS

from rtloop.control.pid import PidController, parse_pd_gravity, parse_pid
from rtloop.errors import ConfigError
from rtloop.settings.declare import Section
from rtloop.tools import compare
from rtloop.tools.cli import main

STEP = str(CONFIGS / "step.toml")
T = 0.005


def pid(**table) -> PidController:
    params = parse_pid(Section({"pid": table}, "t.toml", "controller"), T)
    return PidController(params, T)


def test_pid_law_by_hand():
    c = pid(kp=10.0, ki=4.0, kd=2.0, antiwindup="none")
    assert c.step(1.0, 0.25, 0.5) == pytest.approx(10 * 0.75 + 0.0 - 2 * 0.5)
    # the integral enters from the next tick: I = T ki e
    assert c.step(1.0, 0.25, 0.5) == pytest.approx(10 * 0.75 + T * 4 * 0.75 - 2 * 0.5)


def test_pid_back_calculation_bleeds_the_integral_while_saturated():
    wound, guarded = pid(kp=10.0, ki=50.0, antiwindup="none"), \
        pid(kp=10.0, ki=50.0, antiwindup="back_calculation", tracking_gain=20.0)
    for c in (wound, guarded):
        for _ in range(200):
            v = c.step(1.0, 0.0, 0.0)
            c.clamp_feedback(v - 12.0)  # the clamp cut everything above 12 V
    assert wound.integral == pytest.approx(200 * T * 50.0)
    assert guarded.integral < 0.5 * wound.integral


def test_pid_conditional_integration_holds_only_when_pushing_further():
    c = pid(kp=10.0, ki=50.0, antiwindup="conditional")
    c.step(1.0, 0.0, 0.0)
    c.clamp_feedback(5.0)  # saturated high, error positive: hold
    assert c.integral == 0.0
    c.step(-1.0, 0.0, 0.0)
    c.clamp_feedback(5.0)  # saturated high, error negative: integrating brings it back: allowed
    assert c.integral == pytest.approx(-T * 50.0)


def test_pd_gravity_compensates_the_payload():
    c = PidController(parse_pd_gravity(Section({"pd_gravity": {
        "kp": 64.0, "kd": 16.0, "gravity_voltage": 0.5}}, "t", "c"), T), T)
    assert c.step(0.3, 0.3, 0.0) == pytest.approx(0.5 * math.cos(0.3))
    with pytest.raises(ConfigError, match="gravity_voltage"):
        parse_pd_gravity(Section({"pd_gravity": {"kp": 1.0}}, "t", "c"), T)


@pytest.fixture(scope="module")
def experiment1_table(tmp_path_factory):
    cases = compare.expand_cases(
        [STEP, str(CONFIGS / "step_without_rac.toml")],
        [["rac_saturation_aware", "joints.joint1.controller.rac.saturation=back_calculation"],
         ["pid_antiwindup", "joints.joint1.controller.kind=pid"]], [], [])
    return {r.case.label: r for r in compare.run_cases(cases, tmp_path_factory.mktemp("cmp"))}


def test_comparison_table_of_experiment_1(experiment1_table):
    results = experiment1_table
    assert set(results) == {"step", "step_without_rac", "rac_saturation_aware",
                            "pid_antiwindup"}
    assert all(r.exit_code == 0 for r in results.values())
    table = compare.format_table(list(results.values()))
    for label in results:
        assert label in table
    m = results["step"].metrics["joint1"]
    assert m["jumps"] == [0.0, 4.0, 10.0, 16.0]
    assert m["time_in_saturation"] > 0.0 and m["energy"] > 0.0
    # The summary's IAE and compare's agree: both measure the same log.
    assert m["iae"] == pytest.approx(results["step"].log.column("joint1.error").__abs__().sum()
                                     * T)


def test_saturation_aware_rac_cuts_the_overshoot_and_keeps_the_rejection(experiment1_table):
    paper = experiment1_table["step"]
    aware = experiment1_table["rac_saturation_aware"]
    assert paper.metrics["joint1"]["overshoot"] > 0.15  # the wind-up the paper's law shows
    assert aware.metrics["joint1"]["overshoot"] < 0.5 * paper.metrics["joint1"]["overshoot"]
    t = aware.log.column("t")
    error = aware.log.column("joint1.error")
    for end in (10.0, 16.0, 20.0):  # the disturbance rejection of the paper's claim holds
        assert np.abs(error[(t >= end - 1) & (t < end)]).max() < 0.03
    assert aware.metrics["joint1"]["iae"] < paper.metrics["joint1"]["iae"]


def test_pid_with_antiwindup_rejects_the_disturbance(experiment1_table):
    m = experiment1_table["pid_antiwindup"].metrics["joint1"]
    baseline = experiment1_table["step_without_rac"].metrics["joint1"]
    assert m["iae"] < 0.5 * baseline["iae"]
    assert all(s is not None for s in m["settling_times"][1:])  # integral action settles


def test_two_coupled_joints_track_within_0_1_rad(run_config):
    run = run_config("two_link.toml")
    assert run.code == 0
    for joint in ("shoulder", "elbow"):
        assert run.joint(joint)["max_abs_error"] < 0.1
        v = run.log.column(f"{joint}.voltage_applied")
        assert np.all(np.abs(v) <= 12.0)
    # The elbow's move really disturbs the shoulder: the coupling is there.
    assert abs(run.log.column("elbow.position")[-1] + math.pi / 3) < 0.02
    assert abs(run.log.column("shoulder.position")[-1] - math.pi / 2) < 0.02


def test_sweep_values_split_outside_brackets():
    assert compare.split_values("1,2.5, 3") == ["1", "2.5", "3"]
    assert compare.split_values("[64,16],[80, 18]") == ["[64,16]", "[80, 18]"]
    assert compare.split_values('"a,b",c') == ['"a,b"', "c"]
    cases = compare.expand_cases([STEP], [], ["a.b=1,2", "c=x,y,z"], [])
    assert len(cases) == 6 and cases[0].overrides == ["a.b=1", "c=x"]


def test_cli_compare_sweep_writes_table_json_and_figure(tmp_path, capsys):
    out, js = tmp_path / "cmp.png", tmp_path / "cmp.json"
    code = main(["compare", STEP, "--set", "run.duration=4", "--sweep",
                 "joints.joint1.controller.K=[64,16],[100,20]", "--out", str(out),
                 "--json", str(js)])
    assert code == 0
    text = capsys.readouterr().out
    assert "K=[64,16]" in text and "K=[100,20]" in text
    data = json.loads(js.read_text())
    assert len(data) == 2 and data[0]["joints"]["joint1"]["iae"] != \
        data[1]["joints"]["joint1"]["iae"]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_compare_refuses_a_bad_case_before_running(tmp_path, capsys):
    assert main(["compare", STEP, "--variant", "bad", "run.period=-1"]) == 2
    assert "run.period" in capsys.readouterr().err


def test_sweep_on_a_dask_cluster_gives_the_local_results(tmp_path):
    import distributed  # the test extra has it: a missing install fails, it does not skip

    cases = compare.expand_cases([STEP], [], ["joints.joint1.controller.rac.mu_integral="
                                              "[0.1],[0.3]"], ["run.duration=3"])
    (tmp_path / "remote").mkdir()
    (tmp_path / "local").mkdir()
    with distributed.LocalCluster(n_workers=2, processes=False, dashboard_address=":0") as c:
        remote = compare.run_cases(cases, tmp_path / "remote", cluster=c.scheduler_address)
    local = compare.run_cases(cases, tmp_path / "local")
    for r, lo in zip(remote, local):
        assert np.array_equal(r.log.data, lo.log.data)
        assert r.metrics == lo.metrics
