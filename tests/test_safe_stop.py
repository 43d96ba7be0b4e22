"""A safe stop that arrives: the CAN driver's duty 0 reaches the drive
and is confirmed from its status, or repeated until the drive's command timeout, and the run
says which; the socketcand server never drops what a client sent; the emulated card's watchdog
and the emulated drive's command timeout act on wall-clock time in lockstep, so a controller
killed mid-run leaves the motor at 0 V."""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import msgpack
import pytest
import zmq

from drivers import make_driver
from emulator import can_server
from emulator.can_drive import CanDriveEmulator, DriveParams
from emulator.config import load_emulator_config
from emulator.plant import IdentifiedParams, make_plant
from emulator.socketcand_server import SocketcandServer
from rtloop.config.schema import load_config
from rtloop.core.clock import make_clock
from rtloop.core.loop import Loop
from rtloop.errors import ExitCode
from rtloop.runner.runlog import read_log
from rtloop.wire import vesc
from runs import logged_ticks, start_can_drives

ROOT = Path(__file__).resolve().parents[1]
CAN_STEP = ROOT / "configs" / "can_step.toml"
STEP = ROOT / "configs" / "step.toml"
H = 0.0005
_channels = itertools.count()


class FakeWallClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


# ---------------------------------------------------------------------------- watchdogs, unit


def test_the_drive_command_timeout_runs_on_wall_clock_time_in_lockstep():
    channel = f"test-safe-stop-{os.getpid()}-{next(_channels)}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    host = can.Bus(interface="virtual", channel=channel)
    try:
        emu = CanDriveEmulator(drive_bus, make_plant("identified", IdentifiedParams(), H),
                               [vesc.Mounting(1, 120.0)], DriveParams(timeout_ms=1000.0), H,
                               period=0.005)
        clock = FakeWallClock()
        emu.wall_clock = clock
        host.send(can.Message(arbitration_id=vesc.frame_id(vesc.SET_DUTY, 1),
                              data=vesc.encode_set_duty(0.5), is_extended_id=True))
        emu.receive(1.0)
        assert emu.applied_voltages() == [12.0]
        clock.now += 1.0
        emu.expire_commands()
        assert emu.applied_voltages() == [12.0]  # not yet: 1 s is the limit
        clock.now += 0.01
        emu.expire_commands()
        assert emu.applied_voltages() == [0.0] and emu.drives[0].duty_now == 0.0
        assert emu.stats["timeouts"] == 1 and emu.time == 0.005  # drive time did not move
    finally:
        drive_bus.shutdown()
        host.shutdown()


# ---------------------------------------------------------------------------- socketcand


def _raw_client(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    got = b""
    for line in (b"", b"< open can0 >", b"< rawmode >"):
        if line:
            sock.sendall(line)
        while not got.endswith(b">"):
            got += sock.recv(100)
        got = b""
    return sock


@pytest.fixture
def socketcand():
    """A SocketcandServer on a fresh virtual bus: yields (server, the bus's other end)."""
    channel = f"test-socketcand-{os.getpid()}-{next(_channels)}"
    hub = can.Bus(interface="virtual", channel=channel)
    drive = can.Bus(interface="virtual", channel=channel)
    server = SocketcandServer(hub, "can0")
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    thread.start()
    yield server, drive
    stop.set()
    thread.join(5)
    hub.shutdown()
    drive.shutdown()


def _frames(bus: can.BusABC, n: int, timeout: float = 5.0) -> list[can.Message]:
    out, deadline = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None:
            out.append(msg)
    return out


def test_frames_from_a_client_written_to_no_more_still_reach_the_bus(socketcand):
    server, drive = socketcand
    sock = _raw_client(server.port)
    try:
        deadline = time.monotonic() + 5.0
        while not server.clients and time.monotonic() < deadline:
            time.sleep(0.01)
        server.clients[0].alive = False  # a write to it failed (it stopped reading, or closed)
        sock.sendall(b"< send 00000001 4 0 0 0 0 >")  # its safe stop: duty 0
        [msg] = _frames(drive, 1)
        assert msg.arbitration_id == vesc.frame_id(vesc.SET_DUTY, 1) and bytes(msg.data) == bytes(4)
    finally:
        sock.close()


def test_frames_sent_just_before_a_reset_reach_the_bus(socketcand):
    server, drive = socketcand
    for _ in range(5):
        sock = _raw_client(server.port)
        sock.sendall(b"< send 00000001 4 0 0 0 0 >< send 00000002 4 0 0 0 0 >")
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()  # a reset, not a FIN: what a socket closed with unread data sends
        got = _frames(drive, 2)
        assert [m.arbitration_id for m in got] == [vesc.frame_id(vesc.SET_DUTY, 1),
                                                    vesc.frame_id(vesc.SET_DUTY, 2)]


# ---------------------------------------------------------------------------- runs


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
@pytest.mark.realtime
def test_every_run_delivers_its_final_duty_0_to_the_drive(clock):
    """Many short runs over socketcand: each ends with duty 0 received by the drive (the last
    command it took), after every tick's command. Realtime, the drive streams its status, so
    the client has unread frames whenever it closes."""
    for n in range(12):
        config = load_emulator_config(CAN_STEP, ["run.duration=0.05", f'run.clock="{clock}"'])
        stop, ready, box = threading.Event(), threading.Event(), {}

        def serve(config=config, stop=stop, ready=ready, box=box):
            box["stats"] = can_server.serve(config, once=True, stop=stop, ready=lambda h, p: (
                box.update(port=p), ready.set()))

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        assert ready.wait(10)
        run_config = load_config(CAN_STEP, [
            "run.duration=0.05", f'run.clock="{clock}"', "driver.can.spawn_emulator=false",
            f"driver.can.port={box['port']}", "driver.can.status_timeout_ms=500.0"])
        driver = make_driver(run_config)
        loop = Loop(run_config, driver, make_clock(clock, run_config.run.period))
        result = loop.run()
        thread.join(10)
        assert not thread.is_alive()
        assert result.exit_code == ExitCode.OK and driver.ticks >= 1, result.message
        stats = box["stats"]
        assert stats["duty_set"] == {1: 0.0}, n  # the last command the drive took: duty 0
        commands = stats["drives"]["commands"]
        if clock == "lockstep":  # every tick's, then the safe stop (sent again each period
            # until its status confirms it: once on a quiet machine, twice on a busy one)
            assert result.ticks == 10 and 10 + 1 <= commands <= 10 + 3, (n, commands)
            # the run's hello and the PING, the ticks, the stops: nothing else, nothing lost
            assert stats["socketcand"]["frames_in"] == 2 + commands, n
        else:  # (a late tick may be skipped: the driver counts the commands it wrote)
            assert commands >= driver.ticks + 1, n


class SpoofingNode:
    """A second node on the drive's bus: from the drive's ``after``-th command on, it answers
    every SET_DUTY to the drive with a STATUS_5 of its own in the drive's name, claiming
    ``v_in`` (the drive's supply is 24 V)."""

    def __init__(self, channel: str, v_in: float, after: int = 20) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.v_in, self.after, self.commands, self.spoofed = v_in, after, 0, 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)

    def _serve(self) -> None:
        tachometer = 0  # the drive's, as its own STATUS_5 said last: only V_in is a lie
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            if msg.arbitration_id == vesc.frame_id(vesc.STATUS_5, 1):
                tachometer = vesc.decode_status_5(msg.data).tachometer
            if msg.arbitration_id != vesc.frame_id(vesc.SET_DUTY, 1):
                continue
            self.commands += 1
            if self.commands > self.after:
                self.bus.send(can.Message(arbitration_id=vesc.frame_id(vesc.STATUS_5, 1),
                                          data=vesc.encode_status_5(tachometer, self.v_in),
                                          is_extended_id=True))
                self.spoofed += 1

    def __enter__(self) -> SpoofingNode:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.bus.shutdown()


def test_a_safe_stop_under_a_spoofed_v_in_is_confirmed_every_time():
    """The spoofed V_in trips the run (exit 3), and the safe stop goes on through the frames
    that keep failing the V_in check: duty 0 again each period, confirmed by the drive's own
    status, in 10 of 10 tries, and the drive's last command is duty 0."""
    from test_can_link import VirtualDrive, run, virtual_config

    for attempt in range(10):
        config = virtual_config("run.duration=1.0", "driver.can.command_timeout_ms=300.0",
                                "driver.can.lockstep_timeout_ms=500.0")
        drive = VirtualDrive(config)
        with SpoofingNode(config.driver.channel, 24.5) as spoofer:
            result, _, _, driver = run(config, drive)
        assert result.exit_code == ExitCode.DRIVER, (attempt, result.message)
        assert "V_in = 24.5 V" in result.message, attempt
        assert "safe stop confirmed" in result.message, (attempt, result.message)
        assert spoofer.spoofed > 0 and drive.emu.drives[0].duty_now == 0.0, attempt



def _run_against(port: str, log: Path, *overrides: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "rtloop", "run", str(CAN_STEP), "--duration", "600",
            "--log", str(log), "--set", "driver.can.spawn_emulator=false",
            "--set", f"driver.can.port={port}", "--set", "telemetry.enabled=false"]
    for o in overrides:
        args += ["--set", o]
    run_ = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 60.0
    while logged_ticks(log) <= 50:
        assert run_.poll() is None, run_.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    return run_


def _motors(stderr: str) -> list[float]:
    """The voltages the drive process applied when it ended (its last stderr line)."""
    volts = re.search(r"motors at ([-+0-9., ]+) V", stderr).group(1)
    return [float(v) for v in volts.split(",")]


def _commands(stderr: str) -> int:
    return int(re.search(r"(\d+) commands", stderr).group(1))


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
@pytest.mark.realtime
def test_a_stalled_drive_ends_the_run_with_exit_3_and_the_safe_stop_stated(tmp_path, clock):
    """SIGSTOP of the drive process: the TCP link stays up and nothing answers. The run ends
    as a driver fault (not as a frozen sensor), says that duty 0 went unconfirmed for the
    drive's command timeout, and every one of those frames reaches the drive once it runs
    again: it does not hold the old voltage."""
    server, port = start_can_drives("--clock", clock)
    log = tmp_path / "stalled.rtlog"
    try:
        overrides = [f'run.clock="{clock}"', "driver.can.lockstep_timeout_ms=500.0"]
        if clock == "realtime":  # a shared machine delays the drive's status now and then
            overrides.append("driver.can.status_timeout_ms=300.0")
        run_ = _run_against(port, log, *overrides)
        server.send_signal(signal.SIGSTOP)
        out, err = run_.communicate(timeout=30)
        assert run_.returncode == ExitCode.DRIVER, err
        assert "silent" in err and "safe stop not confirmed" in err and "1000 ms" in err
        run_log = read_log(log)
        [stop] = [e for e in run_log.events if e["event"] == "safe_stop"]
        assert stop["confirmed"] is False and "command timeout" in stop["message"]
        ticks = len(run_log.data)
        server.send_signal(signal.SIGCONT)
        time.sleep(0.5)  # it takes what queued up while it was stopped
    finally:
        server.send_signal(signal.SIGCONT)
        server.terminate()
        _, drive_err = server.communicate(timeout=10)
    # Every tick's command, then duty 0 every period for the timeout (1000 ms / 5 ms, less
    # what the repeat loop's own time costs): all of it reached the drive after SIGCONT, and
    # it does not hold the old voltage.
    assert _commands(drive_err) >= ticks + 100, (ticks, drive_err)
    assert _motors(drive_err) == [0.0], drive_err


def test_a_drive_that_answers_confirms_the_safe_stop_in_the_log(tmp_path):
    server, port = start_can_drives()
    log = tmp_path / "interrupted.rtlog"
    try:
        run_ = _run_against(port, log)
        run_.send_signal(signal.SIGINT)
        out, err = run_.communicate(timeout=30)
        assert run_.returncode == ExitCode.INTERRUPTED, err
        assert "safe stop confirmed: the drive of joint1 (id 1) reported duty 0" in err
        [stop] = [e for e in read_log(log).events if e["event"] == "safe_stop"]
        assert stop["confirmed"] is True
    finally:
        server.terminate()
        _, drive_err = server.communicate(timeout=10)
    assert _motors(drive_err) == [0.0] and "0 command timeouts" in drive_err, drive_err


def test_a_sigkilled_lockstep_run_leaves_the_can_drive_released_within_its_timeout(tmp_path):
    server, port = start_can_drives()
    try:
        run_ = _run_against(port, tmp_path / "killed.rtlog")
        run_.send_signal(signal.SIGKILL)  # no safe stop at all: the drive holds its duty
        run_.wait(10)
        time.sleep(1.3)  # the drive's command timeout is 1000 ms of wall time
    finally:
        server.terminate()
        _, err = server.communicate(timeout=10)
    # Released by its timeout on the wall clock (drive time stood still since the kill).
    assert "1 command timeouts" in err and _motors(err) == [0.0], err


def test_a_sigkilled_lockstep_run_leaves_the_card_at_0_v_within_its_wall_watchdog(tmp_path):
    endpoint = f"ipc://{tmp_path}/card.ipc"
    emulator = subprocess.Popen([sys.executable, "-m", "rtloop", "emulator", str(STEP),
                                 "--endpoint", endpoint, "--clock", "lockstep"], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "run.rtlog"
    run_ = None
    ctx = zmq.Context()
    try:
        assert json.loads(emulator.stdout.readline())["ready"]
        run_ = subprocess.Popen([sys.executable, "-m", "rtloop", "run", str(STEP),
                                 "--clock", "lockstep", "--duration", "3600", "--log", str(log),
                                 "--set", 'driver.kind="daq"',
                                 "--set", f'driver.daq.endpoint="{endpoint}"',
                                 "--set", "telemetry.enabled=false"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 60.0
        while logged_ticks(log) <= 50:
            assert run_.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        run_.send_signal(signal.SIGKILL)  # no safe stop: the amplifier is on at its last code
        run_.wait(10)
        killed = time.monotonic()

        def status() -> dict:
            sock = ctx.socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.RCVTIMEO, 5000)
            sock.connect(endpoint)
            sock.send(msgpack.packb({"op": "status"}))
            reply = msgpack.unpackb(sock.recv())
            sock.close()
            return reply

        reply = status()
        while reply["enabled"] and time.monotonic() - killed < 5.0:
            time.sleep(0.02)
            reply = status()
        tripped = time.monotonic() - killed
        assert not reply["enabled"] and reply["watchdog_tripped"] and reply["motor"] == [0.0]
        # The wall watchdog is 0.5 s; the card checks it every 100 ms at least. The bound is
        # loose (a shared machine); what matters is that it trips with card time stopped.
        assert tripped < 3.0
    finally:
        ctx.term()
        if run_ is not None and run_.poll() is None:
            run_.kill()
        emulator.terminate()
        emulator.communicate(timeout=10)
