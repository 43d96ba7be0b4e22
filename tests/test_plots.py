"""``rtloop plot``: the paper's figures (Figs. 7-16) as PNG files, checked by their axes, titles
and data, not by pixels; and the comparison of several runs on one figure."""

from __future__ import annotations

import numpy as np
import pytest
from helpers_telemetry import CONFIGS, run_cli
from matplotlib.image import imread

from rtloop.runner.runlog import read_log
from rtloop.tools.plots import compare_figure, joint_figures, label_of, plot_logs


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("plots")
    with_rac, without = d / "with.rtlog", d / "without.rtlog"
    assert run_cli("run", CONFIGS / "step.toml", "--duration", "5", "--log", with_rac,
                   "--set", "joints.joint1.vmax=10") == 0
    assert run_cli("run", CONFIGS / "step_without_rac.toml", "--duration", "5",
                   "--log", without) == 0
    return with_rac, without


def _titles(fig):
    return [ax.get_title() for ax in fig.axes]


def test_the_figures_of_a_rac_run(logs):
    log = read_log(logs[0])
    figures = joint_figures(log, "joint1")
    assert list(figures) == ["response", "error", "voltage", "nu_aleph", "adaptive"]
    assert _titles(figures["response"]) == ["Desired and actual response"]
    assert _titles(figures["error"]) == ["Tracking error"]
    assert _titles(figures["voltage"]) == ["Applied voltage (+-10 V)"]
    assert _titles(figures["nu_aleph"]) == ["Improved trajectory nu", "Auxiliary input aleph"]
    assert _titles(figures["adaptive"]) == [f"Adaptive parameter {m}"
                                            for m in ("mu1", "mu0_1", "mu0_2")]

    response = figures["response"].axes[0]
    lines = {line.get_label(): line for line in response.get_lines()}
    assert set(lines) == {"reference nu_d", "desired yd", "actual q"}
    np.testing.assert_array_equal(lines["actual q"].get_ydata(), log.column("joint1.position"))
    np.testing.assert_array_equal(lines["actual q"].get_xdata(), log.column("t"))
    error = figures["error"].axes[0].get_lines()[0].get_ydata()
    np.testing.assert_allclose(error, log.column("joint1.xi"), atol=1e-12)  # xi = q - yd
    voltage = figures["voltage"].axes[0]
    levels = sorted(line.get_ydata()[0] for line in voltage.get_lines()[1:])
    assert levels == [-10.0, 10.0]  # the +-Vmax lines, from the config in the log's header
    np.testing.assert_array_equal(voltage.get_lines()[0].get_ydata(),
                                  log.column("joint1.voltage_applied"))
    aleph = figures["nu_aleph"].axes[1].get_lines()[0].get_ydata()
    np.testing.assert_array_equal(aleph, log.column("joint1.aleph"))
    mu1 = figures["adaptive"].axes[0].get_lines()[0].get_ydata()
    np.testing.assert_array_equal(mu1, log.column("joint1.mu1"))


def test_without_rac_has_no_adaptive_figure(logs):
    figures = joint_figures(read_log(logs[1]), "joint1")
    assert "adaptive" not in figures and "nu_aleph" in figures


def test_plot_writes_readable_pngs(logs, tmp_path):
    files = plot_logs([logs[0]], tmp_path / "one")
    assert sorted(f.name for f in files) == sorted(
        f"joint1_{n}.png" for n in ("response", "error", "voltage", "nu_aleph", "adaptive"))
    for f in files:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        image = imread(f)
        assert image.shape[0] > 300 and image.shape[1] > 600
        assert image.std() > 0.01  # not a blank page


def test_compare_several_runs_on_one_figure(logs, tmp_path):
    runs = [read_log(p) for p in logs]
    labels = [label_of(r, p) for r, p in zip(runs, logs)]
    assert labels == ["step (rac)", "step_without_rac (without_rac)"]
    fig = compare_figure(runs, labels, "joint1")
    assert _titles(fig) == ["Desired and actual response", "Tracking error", "Applied voltage"]
    for ax in fig.axes:
        got = [line.get_label() for line in ax.get_lines()]
        assert [g for g in got if g in labels] == labels
    files = plot_logs(logs, tmp_path / "cmp")
    names = {f.name for f in files}
    assert "compare_joint1.png" in names and "with_joint1_response.png" in names
    assert "without_joint1_voltage.png" in names and "without_joint1_adaptive.png" not in names


def test_rtloop_plot_command(logs, tmp_path, capsys):
    assert run_cli("plot", logs[0], "--out", tmp_path / "cli") == 0
    out = capsys.readouterr().out.split()
    assert len(out) == 5 and all(p.endswith(".png") for p in out)
    bad = tmp_path / "bad.rtlog"
    bad.write_bytes(b"not a log")
    assert run_cli("plot", bad) == 2
    err = capsys.readouterr().err
    assert "not an rtloop run log" in err and len(err.splitlines()) == 1


def test_run_with_plot_writes_the_figures_beside_the_log(tmp_path, capsys):
    log = tmp_path / "r.rtlog"
    assert run_cli("run", CONFIGS / "cycloid.toml", "--duration", "2", "--log", log,
                   "--plot") == 0
    assert "plots: 5 PNG files" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "r").iterdir())[0] == "joint1_adaptive.png"
