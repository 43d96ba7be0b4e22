"""``rtloop export``: CSV and MATLAB .mat hold exactly the log's values; the reader stays
calm on damaged logs."""

from __future__ import annotations

import csv

import msgpack
import numpy as np
import pytest
import scipy.io
from helpers_telemetry import CONFIGS, run_cli

from rtloop.runner.runlog import LogError, export_csv, export_mat, matlab_name, read_log


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "run.rtlog"
    assert run_cli("run", CONFIGS / "step.toml", "--duration", "2", "--log", path) == 0
    return path


def test_csv_round_trip(log_path, tmp_path):
    log = read_log(log_path)
    out = tmp_path / "run.csv"
    export_csv(log, out)
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == log.columns
    data = np.array(rows[1:], dtype=float)
    np.testing.assert_array_equal(data, log.data)  # repr() round-trips a float exactly


def test_mat_round_trip(log_path, tmp_path):
    log = read_log(log_path)
    out = tmp_path / "run.mat"
    export_mat(log, out)
    mat = scipy.io.loadmat(out, squeeze_me=True, struct_as_record=False)
    np.testing.assert_array_equal(mat["t"], log.column("t"))
    joint = mat["joint1"]
    for name in log.columns[1:]:
        signal = name.partition(".")[2]
        np.testing.assert_array_equal(getattr(joint, signal), log.column(name), err_msg=name)
    np.testing.assert_array_equal(mat["data"], log.data)
    assert [str(c) for c in mat["column_names"]] == log.columns
    assert "columns" not in mat  # an Octave built-in
    assert mat["period"] == 0.005 and not mat["truncated"]
    assert str(mat["config_file"]).endswith("step.toml")
    assert mat["t"].shape == (len(log.data),)
    raw = scipy.io.loadmat(out)  # as MATLAB sees them: N x 1 columns
    assert raw["t"].shape == (len(log.data), 1)


def test_matlab_names():
    assert matlab_name("joint1") == "joint1"
    assert matlab_name("left-arm.q") == "left_arm_q"
    assert matlab_name("1st") == "x1st"
    assert matlab_name("_x") == "x_x"
    assert len(matlab_name("a" * 100)) == 63


def test_export_command(log_path, tmp_path, capsys):
    csv_out, mat_out = tmp_path / "a.csv", tmp_path / "a.mat"
    assert run_cli("export", log_path, "--csv", csv_out, "--mat", mat_out) == 0
    out = capsys.readouterr().out
    assert "400 rows" in out and "(MATLAB)" in out
    assert csv_out.exists() and mat_out.exists()
    assert run_cli("export", log_path) == 2
    assert run_cli("export", log_path, "--mat", tmp_path / "no" / "such" / "dir.mat") == 8
    assert "cannot write" in capsys.readouterr().err


def test_export_of_a_log_cut_short(log_path, tmp_path, capsys):
    cut = tmp_path / "cut.rtlog"
    data = log_path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    log = read_log(cut)
    assert log.truncated and 0 < len(log.data) < 400
    assert run_cli("export", cut, "--mat", tmp_path / "cut.mat") == 0
    assert "without its closing record" in capsys.readouterr().err
    assert scipy.io.loadmat(tmp_path / "cut.mat", squeeze_me=True)["truncated"]


def test_reader_drops_rows_that_are_not_numbers_and_rejects_bad_headers(tmp_path):
    good = {"format": "rtloop-log", "version": 1, "columns": ["t", "j.q"]}
    path = tmp_path / "odd.rtlog"
    path.write_bytes(b"".join(msgpack.packb(o) for o in (
        good, [0.0, 1.0], [0.005, "x"], [0.01], [0.01, 2.0], {"end": {}})))
    log = read_log(path)
    np.testing.assert_array_equal(log.data, [[0.0, 1.0], [0.01, 2.0]])
    for header in ({"format": "rtloop-log"}, {"format": "rtloop-log", "columns": [1, 2]},
                   {"format": "rtloop-log", "columns": "t"}):
        path.write_bytes(msgpack.packb(header))
        with pytest.raises(LogError, match="column names"):
            read_log(path)
