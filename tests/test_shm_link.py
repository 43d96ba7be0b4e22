"""The shared-memory link (shm://NAME, rtloop/wire/shm.py): the same logs as ipc bit for bit in
lockstep, bad input dropped and counted, names that cannot leave /dev/shm. (A killed, stopped or
restarted emulator over shm: tests/test_emulator_link.py, for each transport.)"""

from __future__ import annotations

import os
import struct
import subprocess
import time

import msgpack
import numpy as np
import pytest
from test_emulator_link import (
    CYCLOID,
    RTLOOP,
    STEP,
    WITHOUT_RAC,
    ServerThread,
    check_claims,
    run_rows,
)

from rtloop.config.schema import load_config
from rtloop.errors import ConfigError, ExitCode
from rtloop.tools.cli import main
from rtloop.wire import shm
from runs import OFFLINE, OFFLINE_ARGS


@pytest.mark.parametrize("plant", ["identified", "arm"])
def test_the_experiments_over_shm_give_the_ipc_log_bit_for_bit(plant, tmp_path):
    """The three experiments in lockstep through the driver's own child over shm (the default)
    give the in-process log, to the bit, and the paper's claims hold; over ipc, the first
    experiment gives the same log too (a link carries the same messages whatever the
    experiment: one is enough to tell a link that alters them)."""
    kind = f'plant.kind="{plant}"'
    for path in (STEP, WITHOUT_RAC, CYCLOID):
        _, columns, local = run_rows(path, kind)
        links = ("shm", "ipc") if path == STEP else ("shm",)
        for link in links:
            _, link_columns, got = run_rows(path, kind, 'driver.kind="daq"',
                                            "driver.daq.timeout=1.0",
                                            f'driver.daq.child_link="{link}"')
            assert link_columns == columns and got.shape == (4000, len(columns))
            np.testing.assert_array_equal(got, local)
        check_claims(path, columns, local)


def test_a_hand_started_emulator_over_shm_serves_a_run(shm_name):
    server = ServerThread(f"shm://{shm_name}")
    try:
        _, columns, got = run_rows(STEP, "run.duration=1.0", 'driver.kind="daq"',
                                   f'driver.daq.endpoint="shm://{shm_name}"')
        _, _, want = run_rows(STEP, "run.duration=1.0", 'driver.kind="daq"',
                              'driver.daq.child_link="ipc"')
        np.testing.assert_array_equal(got, want)
        assert server.server.counters["errors"] == 0
    finally:
        server.close()
    assert not shm.path_of(shm_name).exists()  # the server removes its file


def test_a_retried_request_over_shm_is_answered_again_not_run_twice(shm_name):
    server = ServerThread(f"shm://{shm_name}")
    client = shm.ShmClient(f"shm://{shm_name}")
    try:
        request = msgpack.packb({"op": "io", "seq": 7, "write": [], "advance": 1,
                                 "read": [[0, 0, 0]]})
        first = msgpack.unpackb(client.exchange(request, 5.0))
        again = msgpack.unpackb(client.exchange(request, 5.0))  # a retry: a new message
        assert first == again and first["time_ns"] == 5_000_000
        status = msgpack.unpackb(client.exchange(msgpack.packb({"op": "status"}), 5.0))
        assert status["retried"] == 1 and status["time_ns"] == 5_000_000
    finally:
        client.close()
        server.close()


def test_malformed_requests_over_shm_are_dropped_or_refused_and_counted(shm_name):
    server = ServerThread(f"shm://{shm_name}")
    client = shm.ShmClient(f"shm://{shm_name}")
    try:
        refused = msgpack.unpackb(client.exchange(b"\xc1 not msgpack", 5.0))
        assert refused["ok"] is False
        boxes = client._boxes
        counters = server.server.counters
        # Written behind the client's back: a length beyond the mailbox, then a torn message
        # (its CRC never matches). Each is dropped (no reply) and counted.
        for message_id, length, crc in ((1 << 40, boxes.capacity + 1, 0),
                                        ((1 << 40) + 1, 4, 12345)):
            dropped = counters["dropped"]
            struct.pack_into("<QII", boxes._mm, shm.REQUEST_BOX + 8, message_id, length, crc)
            boxes._words[shm.REQUEST_BOX].value += 1
            deadline = time.monotonic() + 10.0
            while counters["dropped"] == dropped and time.monotonic() < deadline:
                time.sleep(0.001)
            assert counters["dropped"] == dropped + 1
        with pytest.raises(ValueError):
            boxes.post(99, b"x" * (boxes.capacity + 1))  # the writer checks its size too
        status = msgpack.unpackb(client.exchange(msgpack.packb({"op": "status"}), 5.0))
        assert status["dropped"] == 2 and status["errors"] == 3 and status["requests"] == 4
        assert msgpack.unpackb(client.exchange(msgpack.packb({"op": "hello"}), 5.0))["ok"]
    finally:
        client.close()
        server.close()


@pytest.mark.parametrize("bad", ["../etc/passwd", "a/b", "..", ".hidden", "", "x" * 101,
                                 "a..b", "-rf", "a b", "shm_name\x00", "/tmp/x"])
def test_a_shm_name_cannot_leave_dev_shm(bad):
    with pytest.raises(shm.LinkError):
        shm.path_of(f"shm://{bad}")
    if "\x00" not in bad:
        with pytest.raises(ConfigError, match="driver.daq.endpoint"):
            load_config(STEP, [*OFFLINE, 'driver.kind="daq"', f'driver.daq.endpoint="shm://{bad}"'])


NOBODY = 65534


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to give a file to another user")
def test_another_user_s_link_file_is_refused_not_served_as_the_card(shm_name, capsys):
    """The attack: the link file at the run's name is another user's (nobody, mode 0600), and
    that user serves it. A root run took its scans as sensors and wrote every D/A value to it,
    exit 0; now it refuses at once, one line naming the owner and the mode, exit 3. A file of
    ours that group or others may write is refused as well."""
    server = ServerThread(f"shm://{shm_name}")
    path = shm.path_of(shm_name)
    args = ["run", str(STEP), *OFFLINE_ARGS, "--no-log", "--duration", "0.1",
            "--set", 'driver.kind="daq"', "--set", f'driver.daq.endpoint="shm://{shm_name}"',
            "--set", "driver.daq.timeout=0.2"]
    try:
        os.chown(path, NOBODY, -1)
        assert main(args) == ExitCode.DRIVER
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"shm://{shm_name}: {path}: owned by nobody " \
            "(uid 65534) with mode 0600; shared memory is trusted only when it is this run's " \
            "user's (root (uid 0))" in err, err
        for mode in (0o620, 0o602):
            os.chown(path, 0, -1)
            os.chmod(path, mode)
            assert main(args) == ExitCode.DRIVER
            err = capsys.readouterr().err
            assert f"owned by root (uid 0) with mode {mode:04o}" in err, err
        os.chmod(path, 0o600)  # ours again: served
        assert main(args) == ExitCode.OK, capsys.readouterr().err
        assert server.server.counters["errors"] == 0
    finally:
        server.close()


def test_the_emulator_refuses_a_bad_shm_name_as_a_config_error():
    done = subprocess.run([*RTLOOP, "emulator", STEP, "--endpoint", "shm://../../etc/x"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == ExitCode.CONFIG, done.stderr
    assert "--endpoint" in done.stderr and "NAME" in done.stderr


def test_1_khz_through_the_emulator_over_shm_meets_the_paper_s_claims():
    """A 1 ms period (the 0.5 ms physics step divides it), the controller
    discretised for it (the reference model's ZOH, the RAC's aleph chain and the derivative
    filters all take the run's period), through the emulator process over shm in lockstep:
    the in-process log to the bit, and experiment 1's claims."""
    khz = ["run.period=0.001"]
    _, columns, local = run_rows(STEP, *khz)
    _, _, remote = run_rows(STEP, *khz, 'driver.kind="daq"', "driver.daq.timeout=1.0")
    assert remote.shape == (20000, len(columns))
    np.testing.assert_array_equal(remote, local)
    check_claims(STEP, columns, remote)
