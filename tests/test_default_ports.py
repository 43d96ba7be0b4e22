"""The suite never takes a user's ports: while it runs, the default ports of rtloop's services
(rtloop/system/endpoints.py) are held, by the suite's own guard (tests/conftest.py) or by a user's
run
beside it, so a test that binds one fails at once, in this process or in one it starts; one
that connects to one fails the session. Every endpoint a test opens is an ipc path under its
tmp dir or an ephemeral port."""

from __future__ import annotations

import subprocess
import sys

import pytest
import zmq
from conftest import DEFAULT_PORTS

from rtloop.system import endpoints


def test_the_guarded_ports_are_every_service_s_default():
    assert DEFAULT_PORTS == sorted(int(e.rsplit(":", 1)[1]) for e in (
        endpoints.TELEMETRY, endpoints.CONTROL, endpoints.DAQ_EMULATOR, endpoints.CAN_EMULATOR))
    assert {9872, 9873, 9874} <= set(DEFAULT_PORTS)


@pytest.mark.parametrize("port", DEFAULT_PORTS)
def test_a_test_that_binds_a_default_port_fails(port):
    context = zmq.Context()
    sock = context.socket(zmq.PUB)
    try:
        with pytest.raises(zmq.ZMQError, match="Address already in use"):
            sock.bind(f"tcp://127.0.0.1:{port}")
    finally:
        sock.close(0)
        context.term()


def test_a_process_a_test_starts_cannot_bind_them_either():
    probe = ("import socket, sys\n"
             "taken = []\n"
             f"for port in {DEFAULT_PORTS}:\n"
             "    s = socket.socket()\n"
             "    try:\n"
             "        s.bind(('127.0.0.1', port))\n"
             "    except OSError:\n"
             "        taken.append(port)\n"
             "    s.close()\n"
             "print(taken)\n")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=60)
    assert done.stdout.strip() == str(DEFAULT_PORTS), done.stderr
