"""The suite never takes a user's ports: in every test process and every Python process a test
starts, a bind of, or a connect to, a default port of rtloop's services (rtloop/system/endpoints.py)
fails as a taken port does, saying why, and is logged, which fails the session
(tests/conftest.py, tests/guard/sitecustomize.py). The ports stay free for a user's run."""

from __future__ import annotations

import errno
import os
import socket
import subprocess
import sys

import pytest
import zmq
from conftest import DEFAULT_PORTS, port_guard

from rtloop.system import endpoints


@pytest.fixture
def own_log(tmp_path, monkeypatch):
    """What this test's refusals log, kept apart from the session's log (they are expected)."""
    log = tmp_path / "refused.log"
    monkeypatch.setenv(port_guard.LOG_VARIABLE, str(log))
    return log


def test_the_guarded_ports_are_every_service_s_default():
    assert DEFAULT_PORTS == sorted(int(e.rsplit(":", 1)[1]) for e in (
        endpoints.TELEMETRY, endpoints.CONTROL, endpoints.DAQ_EMULATOR, endpoints.CAN_EMULATOR))
    assert {9872, 9873, 9874} <= set(DEFAULT_PORTS)
    assert port_guard.guarded_ports() == set(DEFAULT_PORTS)


@pytest.mark.parametrize("port", DEFAULT_PORTS)
def test_a_bind_of_a_default_port_fails_and_is_logged(own_log, port):
    context = zmq.Context()
    sock = context.socket(zmq.PUB)
    try:
        with pytest.raises(zmq.ZMQError, match="a default port of rtloop") as raised:
            sock.bind(f"tcp://127.0.0.1:{port}")
        assert raised.value.errno == zmq.EADDRINUSE
    finally:
        sock.close(0)
        context.term()
    with socket.socket() as s, pytest.raises(OSError, match="a default port") as raised:
        s.bind(("0.0.0.0", port))
    assert raised.value.errno == zmq.EADDRINUSE
    logged = own_log.read_text().splitlines()
    assert len(logged) == 2 and all(line.startswith(
        "tests/test_default_ports.py::test_a_bind_of_a_default_port_fails_and_is_logged[")
        for line in logged)


def test_a_connect_to_a_default_port_fails_and_is_logged(own_log):
    context = zmq.Context()
    sock = context.socket(zmq.REQ)
    try:
        with pytest.raises(zmq.ZMQError, match="a default port of rtloop"):
            sock.connect(endpoints.CONTROL)
    finally:
        sock.close(0)
        context.term()
    with pytest.raises(ConnectionRefusedError, match="a default port of rtloop"):
        socket.create_connection(("127.0.0.1", endpoints.CAN_EMULATOR_PORT), timeout=5)
    assert len(own_log.read_text().splitlines()) == 2


def test_a_process_a_test_starts_cannot_bind_them_either(own_log):
    probe = ("import socket\n"
             f"for port in {DEFAULT_PORTS}:\n"
             "    s = socket.socket()\n"
             "    try:\n"
             "        s.bind(('127.0.0.1', port))\n"
             "    except OSError as e:\n"
             "        print(port, e.errno)\n"
             "    s.close()\n")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=60, env=os.environ)
    taken = [str(x) for p in DEFAULT_PORTS for x in (p, errno.EADDRINUSE)]
    assert done.stdout.split() == taken, done.stderr
    assert len(own_log.read_text().splitlines()) == len(DEFAULT_PORTS)


def test_other_ports_are_untouched():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))  # an ephemeral port
        assert s.getsockname()[1] not in DEFAULT_PORTS
    assert port_guard.refused("bind", "tcp://127.0.0.1:*") is None
    assert port_guard.refused("bind", "ipc:///tmp/x-9872") is None
