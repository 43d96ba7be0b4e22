"""The emulator's link and the DAQ driver: the protocol, bad input, silence and timeouts, the
equivalence with the in-process backend, the paper's claims through the emulator process, a
real kill of the emulator during a run, and a realtime run end to end."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from drivers import make_driver
from emulator.config import load_emulator_config, parse_settings
from emulator.server import DaqServer, make_card
from rtloop.config.schema import load_config
from rtloop.core.clock import make_clock
from rtloop.core.loop import Loop
from rtloop.errors import DriverError, ExitCode
from rtloop.runner.runlog import read_log
from rtloop.settings.declare import write_toml
from rtloop.system.launch import EmulatorProcess
from rtloop.wire import shm
from rtloop.wire.daq import MAX_MESSAGE
from runs import OFFLINE, OFFLINE_ARGS

ROOT = Path(__file__).resolve().parents[1]
STEP, WITHOUT_RAC, CYCLOID = (str(ROOT / "configs" / f"{n}.toml")
                              for n in ("step", "step_without_rac", "cycloid"))
RTLOOP = [sys.executable, "-c", "import sys; from rtloop.tools.cli import main; sys.exit(main())"]


class ServerThread:
    """A real DaqServer on an ipc path, served by a thread of this process."""

    def __init__(self, endpoint: str, clock: str = "lockstep", *overrides: str) -> None:
        cfg = load_emulator_config(STEP, [*OFFLINE, *overrides])
        self.card = make_card(cfg, parse_settings(cfg))
        self.server = DaqServer(self.card, clock, cfg.run.period, endpoint)
        self._stop = False
        self.thread = threading.Thread(target=self.server.serve, args=(lambda: self._stop,))
        self.thread.start()

    def close(self) -> None:
        self._stop = True
        self.thread.join()
        self.server.close()


@pytest.fixture
def server(tmp_path):
    s = ServerThread(f"ipc://{tmp_path}/daq.ipc")
    yield s
    s.close()


@pytest.fixture
def client(server):
    ctx = zmq.Context()

    def request(message, raw: bool = False):
        sock = ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, 5000)
        sock.connect(server.server.endpoint)
        sock.send(message if raw else msgpack.packb(message))
        reply = msgpack.unpackb(sock.recv())
        sock.close()
        return reply

    yield request
    ctx.term()


# ---------------------------------------------------------------------------- the protocol


def test_hello_describes_the_card_and_io_reads_writes_and_advances(client):
    hello = client({"op": "hello"})
    assert hello["ok"] and hello["protocol"] == 1 and hello["clock"] == "lockstep"
    assert hello["period_ns"] == 5_000_000 and hello["physics_step_ns"] == 500_000
    assert hello["ai"] == {"channels": 16, "maxdata": 4095,
                           "ranges": [[-10.0, 10.0], [-5.0, 5.0], [-2.5, 2.5], [-1.25, 1.25]]}
    assert hello["ao"]["ranges"] == [[0.0, 10.0]] and hello["do"] == 16
    # every reply names its service, so that a client that reached another one can tell
    assert client({"op": "reset"}) == {"ok": True, "time_ns": 0, "service": "rtloop-emulator"}
    reply = client({"op": "io", "seq": 1, "write": [[3, 0, 1], [1, 0, 4095]], "advance": 2,
                    "read": [[0, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0]]})
    assert reply["ok"] and reply["time_ns"] == 10_000_000 and reply["read"][2:] == [1, 1]
    assert reply["read"][1] > 2048  # +12 V for 10 ms: the tacho shows the joint turning
    status = client({"op": "status"})
    assert status["enabled"] and status["errors"] == 0


def test_a_retried_io_is_answered_again_without_running_twice(client):
    client({"op": "reset"})
    first = client({"op": "io", "seq": 7, "advance": 1, "read": [[0, 0, 0]]})
    again = client({"op": "io", "seq": 7, "advance": 1, "read": [[0, 0, 0]]})
    assert again == first and again["time_ns"] == 5_000_000
    assert client({"op": "io", "seq": 8, "advance": 1})["time_ns"] == 10_000_000
    assert client({"op": "status"})["retried"] == 1


@pytest.mark.parametrize("request_bytes", [
    b"\xc1garbage",  # not msgpack
    msgpack.packb([1, 2, 3]),  # not a map
    msgpack.packb({"op": 5}),
    msgpack.packb({"op": "explode"}),
    msgpack.packb({1: "int keys"}),
    msgpack.packb({"op": "io", "write": [[1, 0]]}),
    msgpack.packb({"op": "io", "write": [[1, 0, 99999]]}),  # a code beyond 4095
    msgpack.packb({"op": "io", "read": [[0, 99, 0]]}),  # no such channel
    msgpack.packb({"op": "io", "read": [[0, 0, 9]]}),  # no such range
    msgpack.packb({"op": "io", "advance": -1}),
    msgpack.packb({"op": "io", "advance": True}),
    msgpack.packb({"op": "io", "write": "x" * 2000}),  # longer than the bounded string
    msgpack.packb({"op": "io", "read": [[0, 0, 0]] * 600}),  # longer than the bounded array
    msgpack.packb({"op": "fault", "action": "melt"}),
    msgpack.packb({"op": "fault"}),
    msgpack.packb({"op": "fault", "action": "disconnect", "volts": math.nan}),
    msgpack.packb({"op": "fault", "action": "disconnect", "volts": -math.inf}),
    msgpack.packb({"op": "fault", "action": "noise", "std": math.inf}),
    msgpack.packb({"op": "fault", "action": "silence", "seconds": math.nan}),
    msgpack.packb({"op": "io"}) + b"trailing",
])
def test_a_malformed_request_gets_an_error_reply_and_is_counted(client, request_bytes):
    reply = client(request_bytes, raw=True)
    assert reply["ok"] is False and isinstance(reply["error"], str) and reply["error"]
    status = client({"op": "status"})
    assert status["errors"] == 1
    assert client({"op": "hello"})["ok"]  # and the card still answers


def test_a_fault_with_a_value_that_is_not_finite_is_refused_by_name(client):
    """``volts: NaN`` would make the channel read NaN (and so the run's sensor); refused, and
    nothing injected: the channel reads as before."""
    client({"op": "reset"})
    before = client({"op": "io", "read": [[0, 0, 0]]})["read"]
    for name, action in (("volts", "disconnect"), ("std", "noise")):
        reply = client({"op": "fault", "action": action, "subdevice": 0, "channel": 0,
                        name: math.nan})
        assert not reply["ok"] and f"{name} must be a finite number" in reply["error"]
    assert client({"op": "io", "read": [[0, 0, 0]]})["read"] == before


def test_a_multi_part_or_oversized_message_does_not_take_the_server_down(server, client):
    ctx = zmq.Context()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 5000)
    sock.connect(server.server.endpoint)
    sock.send_multipart([msgpack.packb({"op": "hello"}), b"extra"])
    assert msgpack.unpackb(sock.recv())["ok"] is False
    sock.send(b"\x00" * (MAX_MESSAGE + 1))  # ZeroMQ drops this connection for its size
    sock.setsockopt(zmq.RCVTIMEO, 300)
    with pytest.raises(zmq.Again):
        sock.recv()
    sock.close()
    ctx.term()
    assert client({"op": "hello"})["ok"]
    assert client({"op": "status"})["errors"] == 1


def test_advance_is_refused_by_a_realtime_emulator(tmp_path):
    s = ServerThread(f"ipc://{tmp_path}/rt.ipc", "realtime")
    try:
        ctx = zmq.Context()
        sock = ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.RCVTIMEO, 5000)
        sock.connect(s.server.endpoint)
        sock.send(msgpack.packb({"op": "io", "advance": 1}))
        reply = msgpack.unpackb(sock.recv())
        assert reply["ok"] is False and "realtime" in reply["error"]
        sock.send(msgpack.packb({"op": "hello"}))
        t0 = msgpack.unpackb(sock.recv())["time_ns"]
        time.sleep(0.05)
        sock.send(msgpack.packb({"op": "hello"}))
        assert msgpack.unpackb(sock.recv())["time_ns"] > t0  # its own clock moves it
        sock.close(0)
        ctx.term()
    finally:
        s.close()


# ---------------------------------------------------------------------------- the driver


def _daq_config(endpoint: str, *more: str):
    return load_config(STEP, [*OFFLINE,
                              'driver.kind="daq"', f'driver.daq.endpoint="{endpoint}"', *more])


def test_the_driver_reads_calibrated_units_and_a_silent_emulator_is_a_bounded_driver_error(
        server, client):
    driver = make_driver(_daq_config(server.server.endpoint, "driver.daq.timeout=0.05",
                                     "driver.daq.retries=3"))
    driver.open()
    sample = driver.read()
    assert sample.positions[0] == pytest.approx(0.0, abs=0.01) and sample.time == 0.0
    for _ in range(10):
        driver.write([12.0])
        sample = driver.read()
    assert sample.time == pytest.approx(0.05) and sample.velocities[0] > 0.5
    assert server.card.ao_codes == [4095] and server.card.motor == [12.0]
    client({"op": "fault", "action": "silence", "seconds": 1.0})
    started = time.monotonic()
    with pytest.raises(DriverError, match="did not answer the write request within 4 x 50 ms"):
        driver.write([1.0])
    assert time.monotonic() - started < 10.0  # bounded: 4 attempts of 50 ms, not a hang
    driver.safe_stop()  # the link is silent: one bounded attempt, no exception
    driver.close()
    time.sleep(1.2)  # the silence ends; what queued meanwhile was dropped
    assert client({"op": "status"})["time_ns"] == 50_000_000  # the lost write never ran


def test_faults_sent_over_the_link_act_on_the_driver_s_readings_and_survive_its_reset(
        server, client):
    client({"op": "fault", "action": "disconnect", "subdevice": 0, "channel": 0, "volts": 3.0})
    client({"op": "fault", "action": "freeze", "subdevice": 0, "channel": 1})
    driver = make_driver(_daq_config(server.server.endpoint))
    driver.open()  # resets the card: the faults stay
    for _ in range(20):
        driver.write([12.0])
        sample = driver.read()
    assert sample.positions[0] == pytest.approx(2.0, abs=1e-3)  # 3 V / 1.5 V/rad
    assert sample.velocities[0] == pytest.approx(0.0, abs=0.01)  # frozen at rest
    assert server.card.plant.velocities[0] > 0.5  # while the joint turns
    client({"op": "fault", "action": "clear"})
    driver.write([12.0])
    assert driver.read().velocities[0] > 0.5
    driver.safe_stop()
    assert server.card.motor == [0.0] and not server.card.enabled
    driver.close()


@pytest.mark.realtime
def test_the_amplifier_watchdog_ends_a_run_whose_controller_stalls(tmp_path):
    s = ServerThread(f"ipc://{tmp_path}/rt.ipc", "realtime", "emulator.card.watchdog=0.25")
    try:
        driver = make_driver(load_config(STEP, [*OFFLINE,
            'driver.kind="daq"', f'driver.daq.endpoint="{s.server.endpoint}"',
            'run.clock="realtime"']))
        driver.open()
        driver.read()
        driver.write([0.0])
        time.sleep(1.0)  # the controller stalls beyond the 0.25 s watchdog
        with pytest.raises(DriverError, match="amplifier is disabled"):
            driver.read()
        assert s.card.watchdog_tripped and s.card.motor == [0.0]
        driver.close()
    finally:
        s.close()


def test_a_driver_and_an_emulator_on_different_clocks_refuse_to_start(server):
    driver = make_driver(_daq_config(server.server.endpoint, 'run.clock="realtime"'))
    with pytest.raises(DriverError, match="runs the lockstep clock, this run the realtime"):
        driver.open()
    driver.close()


def test_the_effective_config_reaches_the_child_as_toml_unchanged(tmp_path):
    for path in (STEP, WITHOUT_RAC, CYCLOID):
        raw = load_config(path, ['plant.kind="arm"', 'joints.joint1.vmax=11.5']).raw
        write_toml(raw, tmp_path / "c.toml")
        assert tomllib.loads((tmp_path / "c.toml").read_text()) == raw
    tricky = {"a b": {"s": 'q"uote\\ and \u00e9\n', "f": [1e-300, -0.0, 1.5], "t": True}}
    write_toml(tricky, tmp_path / "t.toml")
    assert tomllib.loads((tmp_path / "t.toml").read_text()) == tricky


def test_the_child_resolves_the_config_s_relative_paths_as_the_parent_did(tmp_path):
    (tmp_path / "reference.csv").write_text("t,v\n0,0\n1,1\n")
    text = Path(STEP).read_text().replace(
        'reference = { kind = "step", time = 0.0, initial = 0.0, final = 1.0 }',
        'reference = { kind = "table", file = "reference.csv" }')
    (tmp_path / "table.toml").write_text(text)
    result, _, data = run_rows(str(tmp_path / "table.toml"), 'driver.kind="daq"',
                               "run.duration=0.5")
    assert result.ticks == 100 and data[-1, 1] == pytest.approx(0.495)


def _holds_cpu_dma_latency(pid: int) -> bool:
    fds = Path(f"/proc/{pid}/fd")
    return any(os.readlink(fd) == "/dev/cpu_dma_latency" for fd in fds.iterdir())


@pytest.mark.skipif(not os.access("/dev/cpu_dma_latency", os.W_OK),
                    reason="needs a writable /dev/cpu_dma_latency")
@pytest.mark.realtime
def test_the_emulator_holds_cpu_dma_latency_while_it_serves_unless_told_not_to():
    for hold in (True, False):
        raw = load_config(STEP, [*OFFLINE,
                                 f"emulator.hold_cpu_dma_latency={str(hold).lower()}"]).raw
        with EmulatorProcess(raw, args=["--endpoint", "tcp://127.0.0.1:*"]) as child:
            assert _holds_cpu_dma_latency(child.ready["pid"]) is hold


def test_a_child_that_cannot_start_is_a_driver_error_with_its_reason():
    raw = load_config(STEP, OFFLINE).raw
    raw["emulator"] = {"card": {"da_range": 3.0}}
    child = EmulatorProcess(raw)
    with pytest.raises(DriverError, match="da_range"):
        child.start()
    assert not child.directory.exists()


# ---------------------------------------------------------------------------- closed loop


class Rows:
    """A sink that keeps every row (the loop's publish step)."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def record(self, row) -> None:
        self.rows.append(row)


def run_rows(path: str, *overrides: str):
    config = load_config(path, [*OFFLINE, *overrides])
    rows = Rows()
    loop = Loop(config, make_driver(config), make_clock(config.run.clock, config.run.period),
                sinks=[rows])
    result = loop.run()
    assert result.exit_code == ExitCode.OK, result.message
    return result, loop.columns, np.array(rows.rows)


def _column(columns, data, name):
    return data[:, columns.index(name)]


def check_claims(path: str, columns, data, vmax: float = 12.0) -> None:
    """The paper's claims, as the foundation states them (``vmax``: a rig whose amplifier
    cannot give 12 V, within half a D/A step at the motor: the log holds the code's voltage)."""
    t = data[:, 0]
    error = np.abs(_column(columns, data, "joint1.error"))
    applied = _column(columns, data, "joint1.voltage_applied")
    half_step = 0.0 if vmax == 12.0 else 0.5 * 2.4 * 10.0 / 4095  # 12 V is the last code's
    assert np.max(np.abs(applied)) <= vmax + half_step
    if path == CYCLOID:
        assert error.max() < 0.1
        return
    assert np.max(np.abs(applied)) == pytest.approx(vmax, abs=half_step)  # it saturates
    if path == STEP:
        for end in (10.0, 16.0, 20.0):
            window = (t >= end - 1.0) & (t < end)
            assert error[window].max() < 0.03, f"RAC error before t = {end}"
    else:
        window = (t >= 4.5) & (t < 10.0)
        assert error[window].min() > 0.2


@pytest.mark.slow  # the paper's experiments in full, through the emulator process
@pytest.mark.parametrize("plant", ["identified", "arm"])
def test_the_experiments_through_the_emulator_process_match_the_in_process_log(plant):
    """Each paper experiment in lockstep through an emulator process gives the in-process
    backend's log, to the bit, and meets the paper's claims. (The three configs share their
    [run], [plant] and [emulator] tables, so one emulator serves the three runs; the driver
    resets it at the start of each. The driver's own child is the kill test's.)"""
    kind = f'plant.kind="{plant}"'
    iae = {}
    with EmulatorProcess(load_config(STEP, [*OFFLINE, kind]).raw,
                         args=["--endpoint", "tcp://127.0.0.1:*"]) as child:  # a free port
        for path in (STEP, WITHOUT_RAC, CYCLOID):
            local, columns, expected = run_rows(path, kind)
            remote, remote_columns, got = run_rows(
                path, kind, 'driver.kind="daq"', "driver.daq.timeout=1.0",
                f'driver.daq.endpoint="{child.ready["endpoint"]}"')
            assert remote_columns == columns
            assert got.shape == expected.shape == (4000, len(columns))
            np.testing.assert_array_equal(got, expected)
            check_claims(path, columns, got)
            iae[path] = remote.summary["joints"]["joint1"]["iae"]
    assert iae[STEP] < 0.5 * iae[WITHOUT_RAC]


def test_the_2_link_arm_gets_two_d_a_channels_and_the_same_log(tmp_path):
    """The default wiring for n joints (pot 2j, tacho 2j + 1, D/A j) on the coupled elbow arm."""
    text = Path(STEP).read_text()
    joint2 = text[text.index("[joints.joint1]"):].replace("joints.joint1", "joints.joint2")
    (tmp_path / "two.toml").write_text(text + "\n" + joint2.replace("final = 1.0", "final = 0.5"))
    two = ['plant.kind="arm"', "plant.arm.links=2", "run.duration=1.0"]
    _, columns, expected = run_rows(str(tmp_path / "two.toml"), *two)
    _, _, got = run_rows(str(tmp_path / "two.toml"), *two, 'driver.kind="daq"',
                         "driver.daq.timeout=1.0")
    np.testing.assert_array_equal(got, expected)
    assert np.abs(_column(columns, got, "joint2.position")).max() > 0.1  # both joints moved


def test_ideal_output_stage_off_still_close_to_the_card():
    """Without the modelled D/A the in-process run differs only by the D/A's quantisation."""
    _, columns, card = run_rows(CYCLOID)
    _, _, ideal = run_rows(CYCLOID, "driver.inprocess.output.enabled=false")
    position = columns.index("joint1.position")
    assert 0 < np.max(np.abs(card[:, position] - ideal[:, position])) < 0.01


# ---------------------------------------------------------------------------- processes


def _children(pid: int) -> list[int]:
    """The run's child processes but its companion (the run log's and telemetry's process,
    rtloop/runner/companion.py): the emulator it started."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    children = []
    for child in map(int, text.split()):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"rtloop.runner.companion" not in cmdline:
            children.append(child)
    return children


def _wait_for_rows(log: Path, rows: int, process: subprocess.Popen, limit: float = 60.0):
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()
        if log.exists():
            try:
                if len(read_log(log).data) >= rows:
                    return
            except Exception:  # noqa: BLE001 - the header may not be complete yet
                pass
        time.sleep(0.05)
    raise AssertionError("the run did not get going")


def _check_log_up_to_the_kill(log: Path, confirmed: bool = False) -> None:
    """Every tick up to the loss, the driver's error, the safe stop as it went: confirmed by a
    card that answers (``confirmed``: a new emulator at the endpoint), else said not to be."""
    run = read_log(log)
    t = run.column("t")
    assert len(t) >= 200
    np.testing.assert_allclose(t, np.arange(len(t)) * 0.005)  # every tick, none missing
    assert [e["event"] for e in run.events] == ["driver", "safe_stop"]
    said = "safe stop confirmed by the card" if confirmed else \
        "safe stop not confirmed: the card did not answer"
    assert run.events[1]["message"].startswith(said), run.events[1]["message"]
    assert run.end is not None and run.end["exit_code"] == ExitCode.DRIVER


@pytest.fixture(params=["ipc", "shm"])
def link(request, tmp_path):
    """An endpoint for an emulator started by hand, over each local transport."""
    if request.param == "ipc":
        yield f"ipc://{tmp_path}/hand.ipc"
        return
    name = f"test-{uuid.uuid4().hex[:12]}"
    yield f"shm://{name}"
    with contextlib.suppress(OSError):
        shm.path_of(name).unlink()


def _start_emulator(endpoint: str) -> subprocess.Popen:
    p = subprocess.Popen([*RTLOOP, "emulator", STEP, "--clock", "lockstep", "--endpoint", endpoint],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready = json.loads(p.stdout.readline())
    assert ready["ready"] and ready["endpoint"] == endpoint
    return p


def _run_against(endpoint: str, log: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*RTLOOP, "run", STEP, *OFFLINE_ARGS, "--set", 'driver.kind="daq"',
                             "--set", f'driver.daq.endpoint="{endpoint}"',
                             "--set", "driver.daq.timeout=0.2", *extra,
                             "--duration", "3600", "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("child_link", ["shm", "ipc"])
def test_killing_the_embedded_emulator_ends_the_run_in_a_safe_stop_with_exit_3(tmp_path,
                                                                                child_link):
    log = tmp_path / "run.rtlog"
    run = subprocess.Popen([*RTLOOP, "run", STEP, *OFFLINE_ARGS, "--set", 'driver.kind="daq"',
                            "--set", f'driver.daq.child_link="{child_link}"',
                            "--set", "driver.daq.timeout=0.2",
                            "--duration", "3600", "--log", str(log)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_rows(log, 200, run)
        (child,) = _children(run.pid)
        endpoints = [a for a in open(f"/proc/{child}/cmdline", "rb").read().decode().split("\0")
                     if a.startswith(f"{child_link}://")]
        assert len(endpoints) == 1  # the child serves the link asked for
        os.kill(child, signal.SIGKILL)
        killed = time.monotonic()
        out, err = run.communicate(timeout=20)
    finally:
        if run.poll() is None:
            run.kill()
    assert time.monotonic() - killed < 10.0
    assert run.returncode == ExitCode.DRIVER, err
    assert "the emulator process died" in err and "killed by SIGKILL" in err
    _check_log_up_to_the_kill(log)
    if child_link == "shm":
        assert not shm.path_of(endpoints[0]).exists()  # the driver removed the killed child's file


@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_killing_or_stopping_an_emulator_started_by_hand_ends_the_run_with_exit_3(tmp_path, link,
                                                                                  how):
    emulator = _start_emulator(link)
    log = tmp_path / "run.rtlog"
    run = None
    try:
        run = _run_against(link, log)
        _wait_for_rows(log, 200, run)
        os.kill(emulator.pid, getattr(signal, how))
        killed = time.monotonic()
        out, err = run.communicate(timeout=30)
    finally:
        for p in (run, emulator):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert time.monotonic() - killed < 10.0
    assert run.returncode == ExitCode.DRIVER, err
    assert f"the emulator at {link} did not answer" in err and "dead, stopped or silent" in err
    _check_log_up_to_the_kill(log)


def test_a_hung_emulator_ends_the_run_in_a_safe_stop_with_exit_3(tmp_path):
    """SIGSTOP: the process is there, its socket too, and nothing answers."""
    log = tmp_path / "run.rtlog"
    run = subprocess.Popen([*RTLOOP, "run", STEP, *OFFLINE_ARGS, "--set", 'driver.kind="daq"',
                            "--set", "driver.daq.timeout=0.2",
                            "--duration", "3600", "--log", str(log)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    child = None
    try:
        _wait_for_rows(log, 200, run)
        (child,) = _children(run.pid)
        os.kill(child, signal.SIGSTOP)
        hung = time.monotonic()
        out, err = run.communicate(timeout=30)
    finally:
        if child is not None:
            with contextlib.suppress(ProcessLookupError):  # the run's stop may have killed it
                os.kill(child, signal.SIGCONT)
        if run.poll() is None:
            run.kill()
    assert time.monotonic() - hung < 10.0
    assert run.returncode == ExitCode.DRIVER, err
    assert "did not answer" in err and "dead, stopped or silent" in err
    _check_log_up_to_the_kill(log)


def test_an_emulator_restarted_under_a_run_is_noticed_and_the_run_stops(tmp_path, link):
    """A new emulator process on the same endpoint answers the driver: its plant is not the
    run's (time 0, at rest), so the run must stop, not drive on."""
    first, second, run = _start_emulator(link), None, None
    log = tmp_path / "run.rtlog"
    try:
        run = _run_against(link, log, "--set", "driver.daq.timeout=0.5",
                           "--set", "driver.daq.retries=20")
        _wait_for_rows(log, 200, run)
        first.kill()
        first.wait()
        second = _start_emulator(link)
        out, err = run.communicate(timeout=60)
    finally:
        for p in (run, first, second):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert run.returncode == ExitCode.DRIVER, err
    assert "restarted during the run" in err
    _check_log_up_to_the_kill(log, confirmed=True)


@pytest.mark.realtime
def test_a_realtime_run_through_the_emulator_works_end_to_end(tmp_path):
    summary = tmp_path / "summary.json"
    done = subprocess.run([*RTLOOP, "run", STEP, *OFFLINE_ARGS, "--set", 'driver.kind="daq"',
                           "--set", "driver.daq.timeout=0.2",
                           "--set", "emulator.card.watchdog=0.5",  # a shared machine stalls
                           "--clock", "realtime", "--duration", "2", "--no-log",
                           "--summary", str(summary)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(summary.read_text())
    assert result["ticks"] == 400 and result["clock"] == "realtime"
    lockstep, _, _ = run_rows(STEP, "run.duration=2.0")
    got, want = result["joints"]["joint1"], lockstep.summary["joints"]["joint1"]
    # It tracks as in virtual time, within what a shared machine's stalls cost (the plant moves
    # on under a held voltage while the loop is off the CPU): equality is the lockstep tests'.
    assert got["final_abs_error"] == pytest.approx(want["final_abs_error"], abs=0.1)
    assert got["iae"] == pytest.approx(want["iae"], rel=0.25)


def test_config_errors_of_the_emulator_exit_2_naming_file_and_key(tmp_path):
    # The card's resolution and the wiring are the rig table's ([rig], read by both ends).
    bad = subprocess.run([*RTLOOP, "emulator", STEP, "--set", "rig.ad_bits=40"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == ExitCode.CONFIG
    assert bad.stderr.strip().endswith("step.toml: rig.ad_bits: must be <= 24 (got 40)")
    run = subprocess.run([*RTLOOP, "run", STEP, *OFFLINE_ARGS,
                          "--no-log", "--set", 'driver.kind="daq"',
                          "--set", "rig.joints.joint1.pot_channel=16"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == ExitCode.CONFIG
    assert "rig.joints.joint1.pot_channel: channel 16 does not exist on the card" in run.stderr
    module = subprocess.run([sys.executable, "-m", "emulator", STEP, "--endpoint", "udp://x"],
                            capture_output=True, text=True, timeout=60)
    assert module.returncode == ExitCode.CONFIG and "--endpoint" in module.stderr


def test_curve_on_the_emulator_link_admits_only_the_allowed_driver_keys(tmp_path):
    """For an emulator on another host: encrypted, and only allowed drivers get an answer."""
    from rtloop.system.security import CurveServer, generate_keys

    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    card_public, card_secret = generate_keys(keys, "card")
    pc_public, pc_secret = generate_keys(keys, "lab-pc")
    _, stranger_secret = generate_keys(keys, "stranger")
    allowed.mkdir()
    (allowed / "lab-pc.key").write_bytes(pc_public.read_bytes())
    cfg = load_emulator_config(STEP, OFFLINE)
    card = make_card(cfg, parse_settings(cfg))
    server = DaqServer(card, "lockstep", cfg.run.period, "tcp://127.0.0.1:0",
                       curve=CurveServer(str(card_secret), str(allowed)))
    stop = []
    thread = threading.Thread(target=server.serve, args=(lambda: bool(stop),))
    thread.start()
    try:
        curve = f'{{secret_key="{pc_secret}", server_key="{card_public}"}}'
        driver = make_driver(_daq_config(server.endpoint, f"driver.daq.curve={curve}"))
        driver.open()
        driver.write([3.0])
        assert driver.read().time == pytest.approx(0.005)
        driver.safe_stop()
        driver.close()
        for extra in ([f'driver.daq.curve={{secret_key="{stranger_secret}", '
                       f'server_key="{card_public}"}}'], []):
            stranger = make_driver(_daq_config(server.endpoint, "driver.daq.timeout=0.1",
                                               "driver.daq.retries=1", *extra))
            with pytest.raises(DriverError, match="did not answer the hello"):
                stranger.open()
            stranger.close()
        assert server.counters["requests"] >= 1
    finally:
        stop.append(True)
        thread.join()
        server.close()


def test_the_emulator_link_survives_fuzzed_requests(server):
    """Hypothesis: random bytes and random msgpack at the card's server: always an ok/error
    map back, and the card still answers a real request afterwards."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    leaves = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1),
                       st.floats(allow_nan=True), st.text(max_size=12), st.binary(max_size=12))
    values = st.recursive(leaves, lambda c: st.one_of(
        st.lists(c, max_size=4), st.dictionaries(st.text(max_size=8), c, max_size=4)),
        max_leaves=10)
    requests = st.one_of(
        st.binary(max_size=200), values.map(msgpack.packb),
        st.fixed_dictionaries({"op": st.sampled_from(["hello", "io", "fault", "status", "reset",
                                                      "x"]),
                               "write": values, "read": values, "advance": values,
                               "action": values, "seq": values}).map(msgpack.packb))

    @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
    @given(requests)
    def fuzz(body):
        reply = msgpack.unpackb(server.server.reply(body))
        assert isinstance(reply, dict) and reply.get("ok") in (True, False)

    fuzz()
    server.server.reply(msgpack.packb({"op": "fault", "action": "clear"}))
    assert msgpack.unpackb(server.server.reply(msgpack.packb({"op": "hello"})))["ok"] is True


class FaultAt:
    """A sink that injects a card fault over the link when the run reaches ``tick``."""

    def __init__(self, request, tick: int, fault: dict) -> None:
        self.request, self.tick, self.fault, self.k = request, tick, fault, 0

    def record(self, row) -> None:
        self.k += 1
        if self.k == self.tick:
            assert self.request({"op": "fault", **self.fault})["ok"]


@pytest.mark.parametrize("fault, words", [
    ({"action": "freeze", "subdevice": 0, "channel": 0}, "unlike the velocity"),
    ({"action": "noise", "subdevice": 0, "channel": 0, "std": 0.3}, "unlike the velocity"),
    ({"action": "disconnect", "subdevice": 0, "channel": 0, "volts": 10.0}, "A/D rail"),
    ({"action": "disconnect", "subdevice": 0, "channel": 1, "volts": -10.0}, "A/D rail"),
])
def test_a_sensor_fault_injected_mid_run_ends_in_a_safe_stop(server, client, tmp_path, fault,
                                                            words):
    """The card's fault injection while the joint moves: frozen or noisy potentiometer (the
    plausibility check), a wire pulled to a rail (out of range). Zero volts at the card, the
    amplifier off, exit 4, every tick before the fault in the log."""
    from rtloop.core.clock import LockstepClock
    from rtloop.core.loop import Loop
    from rtloop.runner.runlog import Recorder

    config = _daq_config(server.server.endpoint)
    driver = make_driver(config)
    loop = Loop(config, driver, LockstepClock(config.run.period))
    loop.recorder = Recorder(tmp_path / "fault.rtlog", {"format": "rtloop-log",
                                                        "columns": loop.columns})
    loop.recorder.open()
    loop.sinks.append(FaultAt(client, 100, fault))  # t = 0.5 s: the saturated first move
    result = loop.run()
    assert result.exit_code == ExitCode.SENSOR and words in result.message, result.message
    assert 100 <= result.ticks < 100 + 40  # caught within the check's window
    assert server.card.motor == [0.0] and not server.card.enabled  # the safe stop, at the card
    data = read_log(tmp_path / "fault.rtlog")
    assert len(data.data) == result.ticks and data.end["exit_code"] == ExitCode.SENSOR
    np.testing.assert_allclose(data.column("t"), np.arange(result.ticks) * 0.005)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_signal_to_the_run_leaves_the_card_at_zero_volts_amplifier_off(tmp_path, signum):
    endpoint = f"ipc://{tmp_path}/sig.ipc"
    emulator = subprocess.Popen([*RTLOOP, "emulator", STEP, "--clock", "lockstep",
                                 "--endpoint", endpoint],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log, run = tmp_path / "run.rtlog", None
    try:
        assert json.loads(emulator.stdout.readline())["ready"]
        run = subprocess.Popen([*RTLOOP, "run", STEP, *OFFLINE_ARGS, "--set", 'driver.kind="daq"',
                                "--set", f'driver.daq.endpoint="{endpoint}"',
                                "--duration", "3600", "--log", str(log)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_for_rows(log, 200, run)
        run.send_signal(signum)
        out, err = run.communicate(timeout=20)
        assert run.returncode == ExitCode.INTERRUPTED, err
        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.RCVTIMEO, 5000)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(endpoint)
        sock.send(msgpack.packb({"op": "status"}))
        status = msgpack.unpackb(sock.recv())
        sock.close()
        assert status["enabled"] is False  # the safe stop disabled the amplifier: 0 V out
    finally:
        for p in (run, emulator):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    data = read_log(log)
    assert data.end["exit_code"] == 130 and len(data.data) == data.end["ticks"] >= 200
    np.testing.assert_allclose(data.column("t"), np.arange(len(data.data)) * 0.005)
