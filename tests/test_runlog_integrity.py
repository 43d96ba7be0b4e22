"""The run log proves its integrity (rtloop/runner/runlog.py): every record framed
with a marker, a length, counters and a CRC-32; a damaged record costs that record alone, the
reader finds the next good one, and ``rtloop export`` names every damaged or missing stretch
(rows lost, ticks, times) and exits 8 under ``--strict``. A log cut short (a crash, SIGKILL) is
read up to its last whole record and said to be cut."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from helpers_telemetry import CONFIGS, ROOT, run_cli
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtloop.errors import ExitCode
from rtloop.runner.runlog import SYNC, LogError, Recorder, read_log


@pytest.fixture(scope="module")
def run_log(tmp_path_factory) -> tuple[bytes, np.ndarray]:
    """A real run's log (0.5 s of step.toml in lockstep: 100 ticks) and its rows."""
    path = tmp_path_factory.mktemp("integrity") / "run.rtlog"
    assert run_cli("run", CONFIGS / "step.toml", "--duration", "0.5", "--log", path) == 0
    log = read_log(path)
    assert log.intact and log.problems() == [] and len(log.data) == 100
    assert log.end["ticks"] == 100
    return path.read_bytes(), log.data


def record_offsets(data: bytes) -> list[int]:
    """Where each record starts (the file as written: marker, u32 length, 3 x u32, payload)."""
    offsets, pos = [], 0
    while pos < len(data):
        assert data[pos:pos + 4] == SYNC
        offsets.append(pos)
        pos += 20 + struct.unpack_from("<I", data, pos + 4)[0]
    return offsets


def read_bytes(data: bytes):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.rtlog"
        path.write_bytes(data)
        return read_log(path)


def export_code(data: bytes, *flags: str) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.rtlog"
        path.write_bytes(data)
        return run_cli("export", path, "--csv", Path(tmp) / "x.csv", *flags)


def rows_minus(rows: np.ndarray, lost: list[int]) -> np.ndarray:
    return np.delete(rows, lost, axis=0)


def test_the_closing_record_states_the_rows_and_the_header_is_written_twice(run_log):
    data, rows = run_log
    offsets = record_offsets(data)
    assert len(offsets) == 2 + 100 + 1  # two headers, the ticks, the closing map
    first, second = (data[offsets[i] + 20:offsets[i + 1]] for i in (0, 1))
    assert first == second
    end = msgpack.unpackb(data[offsets[-1] + 20:])
    assert end["rows"] == 100 and end["end"]["ticks"] == 100
    assert export_code(data, "--strict") == 0


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_one_flipped_bit_anywhere_is_reported_and_costs_one_record_at_most(run_log, draw):
    data, rows = run_log
    bit = draw.draw(st.integers(0, len(data) * 8 - 1), label="bit")
    damaged = bytearray(data)
    damaged[bit // 8] ^= 1 << (bit % 8)
    log = read_bytes(bytes(damaged))
    assert log.problems(), "a flipped bit went unnoticed"
    offsets = record_offsets(data)
    record = max(i for i, o in enumerate(offsets) if o <= bit // 8)
    if 2 <= record < 102:  # a tick's row: exactly that row is lost, and the report names it
        tick = record - 2
        np.testing.assert_array_equal(log.data, rows_minus(rows, [tick]))
        assert log.rows_lost == 1 and not log.truncated
        named = f"tick {tick}" if tick < 99 else "after tick 98"  # the last row: no row after
        assert named in log.problems()[0] and "1 row lost" in log.problems()[0]
    else:  # a header copy or the closing record: every row is back
        np.testing.assert_array_equal(log.data, rows)
        assert (log.end is None) == (record == 102)
        assert record == 102 or "copies of the header" in log.problems()[0]
    assert export_code(bytes(damaged), "--strict") == ExitCode.LOG  # (without: 0, below)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_any_stretch_overwritten_never_fabricates_a_row_and_counts_what_it_lost(run_log, draw):
    """Garbage over any stretch (a bad sector, a torn write): the reader never raises past the
    header, gives back only rows that were written, in order, and the counters account for
    every row (when the closing record survives)."""
    data, rows = run_log
    offsets = record_offsets(data)
    start = draw.draw(st.integers(offsets[2], len(data) - 1), label="start")
    junk = draw.draw(st.binary(min_size=1, max_size=2000), label="junk")
    damaged = data[:start] + junk + data[start + len(junk):]
    if damaged == data:  # the junk happened to be what was there
        return
    log = read_bytes(damaged)
    assert log.problems()
    got = {tuple(r) for r in log.data.tolist()}
    assert got <= {tuple(r) for r in rows.tolist()}  # nothing made up
    t = log.column("t")
    assert np.all(np.diff(t) > 0)  # in order
    if log.end is not None:
        assert len(log.data) + log.rows_lost == 100


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_a_log_cut_anywhere_gives_back_its_whole_records_and_says_it_was_cut(run_log, draw):
    data, rows = run_log
    cut = draw.draw(st.integers(1, len(data) - 1), label="cut")
    offsets = record_offsets(data)
    whole = sum(1 for i, o in enumerate(offsets)
                if (offsets[i + 1] if i + 1 < len(offsets) else len(data)) <= cut)
    if whole == 0:  # not even the first header: nothing to read, said so
        with pytest.raises(LogError):
            read_bytes(data[:cut])
        return
    log = read_bytes(data[:cut])
    kept = min(max(whole - 2, 0), 100)
    np.testing.assert_array_equal(log.data, rows[:kept])
    assert log.truncated and log.end is None
    assert any("cut short" in p for p in log.problems()), log.problems()
    assert export_code(data[:cut], "--strict") == ExitCode.LOG


def test_a_stretch_lost_in_the_middle_is_counted_exactly(run_log, capsys):
    data, rows = run_log
    offsets = record_offsets(data)
    # Rows 40..49 gone as if the disk lost those blocks (records 42..51), and junk instead.
    spliced = data[:offsets[42]] + b"\x00" * 77 + data[offsets[52]:]
    log = read_bytes(spliced)
    np.testing.assert_array_equal(log.data, rows_minus(rows, list(range(40, 50))))
    [problem] = log.problems()
    assert "10 rows lost" in problem and "ticks 40..49" in problem
    # Removed without a trace (no junk): the counters of the next record still tell.
    log = read_bytes(data[:offsets[42]] + data[offsets[52]:])
    assert log.rows_lost == 10 and "missing: 10 rows" in log.problems()[0]
    assert export_code(spliced) == 0  # the good rows are exported, the loss reported
    assert "10 rows lost" in capsys.readouterr().err
    flipped = bytearray(data)
    flipped[offsets[30] + 40] ^= 1
    assert export_code(bytes(flipped)) == 0
    assert "1 row lost (tick 28" in capsys.readouterr().err


def test_rows_lost_at_the_end_are_told_by_the_closing_record(run_log):
    data, rows = run_log
    offsets = record_offsets(data)
    # The last 5 rows gone, the closing record kept: the counters say 5 rows are missing.
    log = read_bytes(data[:offsets[97]] + data[offsets[102]:])
    assert log.end is not None and log.rows_lost == 5
    np.testing.assert_array_equal(log.data, rows[:95])
    assert export_code(data[:offsets[97]] + data[offsets[102]:], "--strict") == ExitCode.LOG


def test_events_lost_are_counted_apart_from_rows(tmp_path):
    path = tmp_path / "events.rtlog"
    rec = Recorder(path, {"format": "rtloop-log", "version": 2, "columns": ["t", "q"],
                          "period": 0.01})
    rec.open()
    for k in range(10):
        rec.record([k * 0.01, float(k)])
        if k == 4:
            rec.event("set", tick=k, key="joints.joint1.vmax", value=6.0)
    rec.close({"ticks": 10})
    data = path.read_bytes()
    offsets = record_offsets(data)
    event = offsets[2 + 5]  # after the rows of ticks 0..4
    assert msgpack.unpackb(data[event + 20:offsets[8]])["event"] == "set"
    damaged = bytearray(data)
    damaged[event + 25] ^= 0x10
    log = read_bytes(bytes(damaged))
    assert len(log.data) == 10 and log.events == [] and log.rows_lost == 0
    assert "0 rows and 1 event lost" in log.problems()[0]


def test_a_sigkilled_run_is_readable_to_its_last_whole_record(tmp_path):
    log_path = tmp_path / "killed.rtlog"
    shm = Path("/dev/shm")
    shm_before = set(os.listdir(shm)) if shm.is_dir() else None
    run_ = subprocess.Popen([sys.executable, "-m", "rtloop", "run", str(CONFIGS / "step.toml"),
                             "--clock", "lockstep", "--duration", "3600", "--log", str(log_path),
                             "--set", "telemetry.enabled=false"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        while not log_path.exists() or log_path.stat().st_size < 80_000:
            assert run_.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        # Everything at once, as a power cut: the run and its companion (which writes the log
        # and, were it alone to survive, would close it after the loop's death).
        children = Path(f"/proc/{run_.pid}/task/{run_.pid}/children").read_text().split()
        for pid in [*map(int, children), run_.pid]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        run_.wait(10)
    finally:
        run_.kill()
        run_.wait()
        # What a power cut would have taken with it (/dev/shm is memory): the run's ring and
        # its emulator's link, which no process was left to remove.
        left = set(os.listdir(shm)) - shm_before if shm_before is not None else set()
        for path in (shm / name for name in left if name.startswith("rtloop-")):
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
    log = read_log(log_path)
    assert len(log.data) > 200 and log.truncated and log.end is None
    t = log.column("t")
    np.testing.assert_allclose(np.diff(t), 0.005)  # every tick up to the cut, in order
    assert any("no closing record" in p or "partial record" in p for p in log.problems())
    assert run_cli("export", log_path, "--csv", tmp_path / "k.csv") == 0
    assert run_cli("export", log_path, "--csv", tmp_path / "k.csv", "--strict") == ExitCode.LOG


def test_a_version_1_log_still_reads(tmp_path):
    path = tmp_path / "v1.rtlog"
    header = {"format": "rtloop-log", "version": 1, "columns": ["t", "q"]}
    path.write_bytes(b"".join(msgpack.packb(o) for o in (header, [0.0, 1.0], [0.005, 2.0],
                                                          {"end": {"ticks": 2}})))
    log = read_log(path)
    assert log.intact and len(log.data) == 2 and log.end == {"ticks": 2}
