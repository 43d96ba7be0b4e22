"""examples/rtloop-lab, a package of one's own installed beside rtloop (as ``pip install
--no-deps -e examples/rtloop-lab`` does, here into a folder of the test's:
:func:`plugins.lab_installed`), no file of rtloop edited: its LQR controller and
mass-spring-damper plant found by their entry points, run through the CLI in lockstep and in
real time through the emulator process with telemetry and the control channel on, a live
``set`` of the LQR's Q weight re-designing its gains.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from plugins import lab_installed

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / "examples" / "rtloop-lab"
CONFIG = LAB / "configs" / "lqr_msd.toml"


@pytest.fixture(scope="module", autouse=True)
def lab(tmp_path_factory):
    with lab_installed(tmp_path_factory.mktemp("lab")):
        yield


def rtloop(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtloop", *args], cwd=ROOT, text=True,
                          capture_output=True, timeout=timeout, env=os.environ.copy())


def designed(q_position: float, period: float = 0.005) -> tuple[float, float]:
    """The LQR's gains for the config's model and weights with this Q weight, designed here
    from scratch (scipy's Riccati solver on the model's exact ZOH)."""
    from scipy.linalg import expm, solve_discrete_are

    a = np.array([[0.0, 1.0], [-4.0, -0.5]])
    b = np.array([[0.0], [1.0]])
    block = expm(np.block([[a, b], [np.zeros((1, 3))]]) * period)
    ad, bd = block[:2, :2], block[:2, 2:]
    q, r = np.diag([q_position, 1.0]), np.array([[0.1]])
    p = solve_discrete_are(ad, bd, q, r)
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
    return float(k[0, 0]), float(k[0, 1])


def test_the_lab_kinds_run_in_lockstep_by_their_entry_points(tmp_path):
    from rtloop.runner.runlog import read_log

    log = tmp_path / "lockstep.rtlog"
    done = rtloop("run", str(CONFIG), "--clock", "lockstep", "--set", 'driver.kind="inprocess"',
                  "--log", str(log))
    assert done.returncode == 0, done.stderr
    data = read_log(log)
    assert data.header["settings"]["plant_kind"] == "lab_msd"
    k1, k2 = data.column("mass.k1"), data.column("mass.k2")
    expected = designed(100.0)
    assert abs(k1[0] - expected[0]) < 1e-9 * expected[0]
    assert abs(k2[0] - expected[1]) < 1e-9 * abs(expected[1])
    error = data.column("mass.reference") - data.column("mass.position")
    assert abs(error[-1]) < 0.01  # it tracks the last step
    assert np.abs(data.column("mass.velocity")).max() > 1.0  # it moved


def test_the_lab_kinds_in_real_time_through_the_emulator_with_a_live_set(tmp_path):
    """Realtime, the emulated card in an emulator process (which resolves lab_msd by its entry
    point), telemetry and the control channel on: `set` of the LQR's Q weight reaches the loop
    at a tick boundary as the gains designed for it."""
    from rtloop.runner.control_channel import request
    from rtloop.runner.runlog import read_log

    control, log = f"ipc://{tmp_path}/control", tmp_path / "live.rtlog"
    process = subprocess.Popen(
        [sys.executable, "-m", "rtloop", "run", str(CONFIG), "--clock", "realtime",
         "--set", "run.duration=3.0", "--telemetry", f"ipc://{tmp_path}/telemetry",
         "--control", control, "--log", str(log)],
        cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and process.poll() is None:
            try:
                if request(control, {"op": "status"}, 500)["value"]["tick"] > 40:
                    break
            except (TimeoutError, OSError):
                pass
            time.sleep(0.1)
        reply = request(control, {"op": "set", "key": "joints.mass.controller.lqr.q_position",
                                  "value": "400.0"}, 5000)
        assert reply["ok"], reply
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, err
    assert "Traceback" not in err
    data = read_log(log)
    assert data.intact
    sets = [e for e in data.events if e.get("event") == "set"]
    assert len(sets) == 1
    t, k1, k2 = data.column("t"), data.column("mass.k1"), data.column("mass.k2")
    before, after = t < sets[0]["t"], t >= sets[0]["t"]
    assert before.any() and after.any()
    old, new = designed(100.0), designed(400.0)
    assert np.allclose(k1[before], old[0], rtol=1e-9) and np.allclose(k2[before], old[1],
                                                                       rtol=1e-9)
    assert np.allclose(k1[after], new[0], rtol=1e-9) and np.allclose(k2[after], new[1],
                                                                     rtol=1e-9)
    assert new[0] > old[0]


def test_rtloop_settings_prints_the_lab_tables():
    done = rtloop("settings", "joints.NAME.controller.lqr")
    assert done.returncode == 0, done.stderr
    assert "q_position = 100.0" in done.stdout and "Q's weight" in done.stdout


def test_a_bad_key_of_a_lab_table_is_refused_with_file_and_key(tmp_path):
    done = rtloop("run", str(CONFIG), "--clock", "lockstep", "--set", 'driver.kind="inprocess"',
                  "--set", "joints.mass.controller.lqr.r=-1.0")
    assert done.returncode == 2
    assert "lqr_msd.toml" in done.stderr and "joints.mass.controller.lqr.r" in done.stderr
    assert "Traceback" not in done.stderr
    done = rtloop("run", str(CONFIG), "--clock", "lockstep", "--set", 'driver.kind="inprocess"',
                  "--set", "plant.lab_msd.stifness=1.0")
    assert done.returncode == 2 and "plant.lab_msd.stifness" in done.stderr


def test_the_config_names_the_kinds_by_import_path_too(tmp_path):
    log = tmp_path / "paths.rtlog"
    done = rtloop("run", str(CONFIG), "--clock", "lockstep", "--set", 'driver.kind="inprocess"',
                  "--set", 'plant.kind="rtloop_lab.plant:MassSpringDamper"',
                  "--set", 'joints.mass.controller.kind="rtloop_lab.lqr:Lqr"',
                  "--set", "run.duration=1.0", "--log", str(log))
    assert done.returncode == 0, done.stderr
    json.dumps(done.stdout)  # ran; the entry-point run's numbers are checked above
