"""The public Python API: ``rtloop.run`` (a path or a dict config, through the same session as
``rtloop run``), its RunResult, the lazy exports of ``import rtloop``."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import tomllib

import numpy as np
import pytest
from runs import CONFIGS, ROOT

import rtloop
from rtloop.tools.cli import main

STEP = CONFIGS / "step.toml"
# The brief's call, with telemetry off (step.toml publishes on the default port otherwise).
OVERRIDES = ["driver.kind=inprocess", "telemetry.enabled=false", "run.duration=2.0"]


def cli_log(tmp_path, config=STEP, *sets):
    log, summary = tmp_path / "cli.rtlog", tmp_path / "cli.json"
    args = ["run", str(config), "--clock", "lockstep", "--log", str(log),
            "--summary", str(summary)]
    for o in [*OVERRIDES, *sets]:
        args += ["--set", o]
    assert main(args) == 0
    return rtloop.read_log(log), json.loads(summary.read_text())


def test_the_rows_are_the_cli_logs_to_the_bit(tmp_path, monkeypatch):
    log, summary = cli_log(tmp_path)
    monkeypatch.chdir(ROOT)
    result = rtloop.run("configs/step.toml", overrides=OVERRIDES, clock="lockstep")
    assert result.exit_code == 0 and result.ok and result.log is None
    assert result.columns == log.columns and all(isinstance(c, str) for c in result.columns)
    assert result.rows.dtype == np.float64 and result.rows.shape == (400, len(log.columns))
    assert result.rows.tobytes() == log.data.tobytes()
    # the summary is the --summary JSON, as a dict (its wall-clock figures apart)
    assert result.summary.keys() == summary.keys()
    assert result.summary["joints"] == summary["joints"]
    assert result.summary["ticks"] == summary["ticks"] == 400


def test_a_dict_config_gives_the_same_rows(tmp_path):
    log, _ = cli_log(tmp_path)
    with open(STEP, "rb") as f:
        data = tomllib.load(f)
    result = rtloop.run(data, overrides=OVERRIDES, clock="lockstep")
    assert result.rows.tobytes() == log.data.tobytes()
    assert data == tomllib.loads(STEP.read_text())  # the caller's dict is left as it was


def test_a_dict_config_goes_through_the_companion_with_telemetry_and_control(tmp_path):
    """The companion process parses the dict (as TOML beside the run's rings) as this process
    did: the log it writes holds the rows the run returns, and the dict as its config."""
    with open(STEP, "rb") as f:
        data = tomllib.load(f)
    result = rtloop.run(data, overrides=OVERRIDES, clock="lockstep", log=tmp_path / "d.rtlog",
                        telemetry=f"ipc://{tmp_path}/telemetry",
                        control=f"ipc://{tmp_path}/control")
    assert result.exit_code == 0, result.message
    log = rtloop.read_log(result.log)
    assert log.intact and log.data.tobytes() == result.rows.tobytes()
    assert log.header["config_file"] == "<dict>"
    assert log.header["config"]["joints"] == data["joints"]


def test_relative_paths_of_a_dict_config_are_relative_to_the_current_directory(
        tmp_path, monkeypatch):
    (tmp_path / "reference.csv").write_text("t,value\n0.0,0.0\n0.5,0.4\n")
    data = tomllib.loads(STEP.read_text())
    data["joints"]["joint1"]["reference"] = {"kind": "table", "file": "reference.csv"}
    monkeypatch.chdir(tmp_path)
    result = rtloop.run(data, overrides=OVERRIDES, clock="lockstep",
                        control=f"ipc://{tmp_path}/control")  # the companion reads it too
    assert result.ok, result.message
    assert result.column("joint1.reference")[-1] == 0.4
    monkeypatch.chdir(ROOT)
    with pytest.raises(rtloop.ConfigError, match=r"^<dict>: joints\.joint1\.reference\.file: "
                                                 r"reference\.csv: no such file"):
        rtloop.run(data, overrides=OVERRIDES, clock="lockstep")


def test_a_bad_config_raises_config_error_naming_the_key():
    with pytest.raises(rtloop.ConfigError) as err:
        rtloop.run({"run": {"period": 0.005}}, clock="lockstep")
    assert (err.value.file, err.value.key) == ("<dict>", "run.duration")
    with pytest.raises(rtloop.ConfigError, match=r"run\.clock: must be one of"):
        rtloop.run(STEP, overrides=OVERRIDES, clock="sometimes")
    with pytest.raises(TypeError, match="a path or a dict"):
        rtloop.run(42)  # type: ignore[arg-type]


def test_a_fault_is_its_exit_code_with_the_rows_until_then():
    result = rtloop.run(STEP, [*OVERRIDES, "joints.joint1.limits.speed=0.1"], clock="lockstep")
    assert result.exit_code == rtloop.ExitCode.LIMIT and not result.ok
    assert "speed" in result.message
    assert 0 < len(result.rows) < 400 and result.summary["exit_code"] == 5


def test_to_pandas_or_a_clear_error():
    result = rtloop.run(STEP, [*OVERRIDES, "run.duration=0.1"], clock="lockstep")
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pip install pandas"):
            result.to_pandas()
    else:
        frame = result.to_pandas()
        assert list(frame.columns) == result.columns and len(frame) == len(result.rows)
    with pytest.raises(KeyError, match="no column 'joint1.nothing'"):
        result.column("joint1.nothing")


def test_a_run_from_another_thread():
    """No signal handler can be installed off the main thread: the run goes on without."""
    out = {}
    worker = threading.Thread(target=lambda: out.update(result=rtloop.run(
        STEP, [*OVERRIDES, "run.duration=0.1"], clock="lockstep")))
    worker.start()
    worker.join(120)
    assert out["result"].ok and len(out["result"].rows) == 20


def test_import_rtloop_is_light_and_its_names_are_there():
    probe = ("import sys, rtloop; print(sorted(m for m in sys.modules if m.split('.')[0] in "
             "('numpy', 'scipy', 'zmq', 'msgpack', 'drivers', 'emulator') "
             "or m.startswith('rtloop.')))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          cwd=ROOT, check=True)
    assert done.stdout.strip() == "[]"
    for name in rtloop.__all__:
        assert getattr(rtloop, name) is not None, name
        assert name in dir(rtloop)
    assert issubclass(rtloop.Controller, object) and rtloop.testing.check_signal
    with pytest.raises(AttributeError, match="has no attribute 'nothing'"):
        rtloop.nothing  # noqa: B018
