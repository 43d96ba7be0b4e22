"""examples/rtloop-lab's smart servo: its simulator, a process of its own speaking the UDP
protocol of rtloop_lab.servo_protocol (sequence numbers, CRC-32), and the driver against it:
SI readings that are the servo's exact physics, timeouts, dropped datagrams, a confirmed safe
stop, a lost servo."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time

import pytest
from plugins import lab_installed

from rtloop.errors import DriverError


@pytest.fixture(scope="module", autouse=True)
def lab(tmp_path_factory):
    """rtloop-lab installed for this module (:func:`plugins.lab_installed`); its servo's
    modules as this module's names."""
    global wire, ServoParams, SmartServo
    with lab_installed(tmp_path_factory.mktemp("lab")):
        from rtloop_lab import servo_protocol as wire
        from rtloop_lab.servo import ServoParams, SmartServo
        yield


@pytest.fixture
def simulator():
    process = subprocess.Popen([sys.executable, "-m", "rtloop_lab.servo_sim", "--port", "0",
                                "--period", "0.005"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        ready = json.loads(process.stdout.readline())
        assert ready["ready"] is True
        yield process, ready["port"]
    finally:
        process.kill()
        process.communicate(timeout=10)


def servo(port: int, timeout: float = 0.5, retries: int = 2) -> SmartServo:
    return SmartServo(ServoParams(port=port, timeout=timeout, retries=retries), None)


def test_the_servo_reports_its_exact_physics_in_si_units(simulator):
    """A unit torque step on m = 1, c = 0.5, k = 4: each reading is the closed form at that
    instant (the servo's exact ZOH), and the stop is confirmed."""
    _, port = simulator
    driver = servo(port)
    driver.open()
    wn, zeta = 2.0, 0.125
    wd = wn * math.sqrt(1.0 - zeta**2)
    for k in range(1, 401):
        driver.write([1.0])
        sample = driver.read()
        t = k * 0.005
        decay = math.exp(-zeta * wn * t)
        q = 0.25 * (1.0 - decay * (math.cos(wd * t) + zeta * wn / wd * math.sin(wd * t)))
        assert abs(sample.time - t) < 1e-9
        assert abs(sample.positions[0] - q) < 1e-9
        assert abs(sample.velocities[0] - decay * math.sin(wd * t) / wd) < 1e-9
    assert driver.safe_stop() == "the servo confirmed its stop (torque 0 held)"
    driver.close()


def test_a_silent_servo_is_a_driver_error_within_its_timeouts():
    quiet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    quiet.bind(("127.0.0.1", 0))
    try:
        driver = servo(quiet.getsockname()[1], timeout=0.02, retries=1)
        start = time.monotonic()
        with pytest.raises(DriverError, match="did not answer within 0.02 s, 2 times"):
            driver.open()
        assert time.monotonic() - start < 5.0  # its timeouts, not a blocking read
        assert driver.safe_stop().startswith("the servo's stop was not confirmed")
        driver.close()
    finally:
        quiet.close()


def test_corrupt_and_stale_replies_are_dropped():
    """A server that answers each request first with a corrupt datagram, then with a reply of
    the previous sequence number, then with the right one: the driver takes the right one."""
    fake = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fake.bind(("127.0.0.1", 0))

    def serve() -> None:
        for _ in range(2):
            datagram, peer = fake.recvfrom(64)
            op, seq, _ = wire.parse_request(datagram)
            good = wire.reply(op, seq, 0.5, 0.25, -1.0, 0)
            fake.sendto(good[:-1] + bytes([good[-1] ^ 0xFF]), peer)  # a bad CRC
            fake.sendto(wire.reply(op, seq - 1, 9.0, 9.0, 9.0, 0), peer)  # stale
            fake.sendto(good, peer)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        driver = servo(fake.getsockname()[1])
        driver.open()
        driver.write([0.3])
        sample = driver.read()
        assert (sample.time, sample.positions, sample.velocities) == (0.5, [0.25], [-1.0])
        assert driver.counters() == {"dropped": 4}
        driver.close()
    finally:
        thread.join(timeout=5)
        fake.close()


def test_the_simulator_drops_a_request_whose_crc_is_wrong(simulator):
    _, port = simulator
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
        client.settimeout(0.2)
        client.connect(("127.0.0.1", port))
        bad = bytearray(wire.request(wire.COMMAND, 1, 5.0))
        bad[10] ^= 0x01
        client.send(bytes(bad))
        with pytest.raises(TimeoutError):
            client.recv(64)
        client.send(wire.request(wire.HELLO, 2))
        assert wire.parse_reply(client.recv(64))[:2] == (wire.HELLO, 2)


def test_a_servo_lost_mid_run_is_a_driver_error_and_the_stop_says_so(simulator):
    process, port = simulator
    driver = servo(port, timeout=0.05, retries=1)
    driver.open()
    driver.write([0.5])
    process.kill()
    process.wait(timeout=10)
    with pytest.raises(DriverError):
        driver.write([0.5])
    assert "not confirmed" in driver.safe_stop()
    driver.close()


def test_the_servo_closes_the_loop_with_no_plant_through_the_cli(simulator, tmp_path):
    """The servo as a run's driver, found by its entry point: no [plant], no [rig], the joint
    the config's own; lockstep (each command advances the servo one period), the stop
    confirmed."""
    from runs import run_cli

    _, port = simulator
    config = tmp_path / "servo.toml"
    config.write_text(f"""
[run]
duration = 3.0
period = 0.005
clock = "lockstep"
seed = 1
[driver]
kind = "lab_servo"
[driver.lab_servo]
port = {port}
timeout = 0.5
[joints.mass]
reference = {{ kind = "step", time = 0.2, initial = 0.0, final = 0.5 }}
[joints.mass.limits]
position = 2.0
speed = 4.5
[joints.mass.controller]
kind = "pid"
[joints.mass.controller.pid]
kp = 40.0
ki = 20.0
kd = 8.0
""")
    run = run_cli(config, tmp_path, 'driver.kind="lab_servo"')
    assert run.code == 0, run.summary
    assert abs(run.log.column("mass.position")[-1] - 0.5) < 0.02
    assert "confirmed its stop" in json.dumps([e for e in run.log.events])
