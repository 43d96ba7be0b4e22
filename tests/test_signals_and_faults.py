"""Faults survived by a real `rtloop run` process: signals, a full disk, an unwritable log."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from rtloop.errors import ExitCode
from rtloop.runner.runlog import LogError, read_log
from runs import CONFIGS, OFFLINE_ARGS


def wait_for_rows(path, rows: int, proc, timeout: float = 60.0) -> None:
    """Until the run log holds ``rows`` ticks (the run is well under way)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            if len(read_log(path).data) >= rows:
                return
        except (LogError, OSError):
            pass
        time.sleep(0.05)
    raise AssertionError("the run never got going")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
@pytest.mark.realtime
def test_a_signal_stops_the_run_safely_with_exit_130_and_a_complete_log(tmp_path, signum):
    log, summary = tmp_path / "sig.rtlog", tmp_path / "sig.json"
    proc = subprocess.Popen([sys.executable, "-m", "rtloop", "run",
                             str(CONFIGS / "step.toml"), *OFFLINE_ARGS,
    "--clock", "realtime", "--duration",
                             "60", "--log", str(log), "--summary", str(summary)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_rows(log, 40, proc)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == ExitCode.INTERRUPTED, err
    name = signal.Signals(signum).name
    assert f"stopped by {name}" in err and "Traceback" not in err
    result = json.loads(summary.read_text())
    data = read_log(log)
    assert not data.truncated and data.end["exit_code"] == 130
    # every tick that ran, up to the stop (on a loaded machine the skip policy may pass over
    # grid points: those never ran, and the summary counts them apart)
    assert len(data.data) == result["ticks_run"] >= 40
    assert result["ticks"] - result["ticks_run"] == result["timing"]["missed"]
    assert data.events[-1]["event"] == "interrupted" and name in data.events[-1]["message"]


@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB tmpfs: a disk that fills up a few hundred ticks into a run (needs root)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)], check=True)
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_mid_run_stops_safely_with_exit_8(small_disk):
    log, summary = small_disk / "full.rtlog", small_disk.parent / "full.json"
    proc = subprocess.run([sys.executable, "-m", "rtloop", "run", str(CONFIGS / "step.toml"),
                           *OFFLINE_ARGS,
                           "--log", str(log), "--summary", str(summary)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == ExitCode.LOG, proc.stderr
    assert "No space left on device" in proc.stderr and "Traceback" not in proc.stderr
    result = json.loads(summary.read_text())
    assert result["exit_reason"] == "log"
    data = read_log(log)  # what reached the disk reads back, whole ticks only
    assert 0 < len(data.data) < 4000 and data.truncated
    t = data.column("t")
    assert list(t) == [k * 0.005 for k in range(len(t))]


def test_an_unwritable_log_directory_refuses_to_start_and_says_why(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    target = locked / "sub" / "x.rtlog"
    proc = subprocess.run([sys.executable, "-m", "rtloop", "run", str(CONFIGS / "step.toml"),
                           *OFFLINE_ARGS,
                           "--log", str(target)], capture_output=True, text=True, timeout=60)
    locked.chmod(0o700)
    if proc.returncode == 0:  # root ignores directory permissions: use a path that cannot be
        (tmp_path / "file").write_text("x")
        proc = subprocess.run([sys.executable, "-m", "rtloop", "run",
                               str(CONFIGS / "step.toml"), *OFFLINE_ARGS, "--log",
                               str(tmp_path / "file" / "x.rtlog")],
                              capture_output=True, text=True, timeout=60)
    assert proc.returncode == ExitCode.LOG
    assert "not starting" in proc.stderr and proc.stderr.count("\n") == 1
