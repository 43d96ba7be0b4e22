"""The suite's check that no test binds or reaches a default port of rtloop's services (a
user's `rtloop run` or `rtloop emulator` on this machine holds them).

tests/conftest.py installs it in the test processes and puts this directory on PYTHONPATH, so
that every Python process a test starts loads it at start-up as ``sitecustomize``: there a
bind of, or a connect to, a guarded port (``socket`` and ZeroMQ alike) fails as a taken port
does (EADDRINUSE, ECONNREFUSED), saying why, and is written to the session's log, which fails
the session even when the test expected the failure. The ports themselves stay free: a user's
run started while the suite runs gets them.
"""

from __future__ import annotations

import errno
import importlib.abc
import importlib.util
import os
import socket
import sys
from typing import Any

PORTS_VARIABLE = "RTLOOP_TEST_GUARDED_PORTS"  # "9872,9873,..."
LOG_VARIABLE = "RTLOOP_TEST_PORT_LOG"  # the session's log of refused binds and connects


def guarded_ports() -> frozenset[int]:
    return frozenset(int(p) for p in os.environ.get(PORTS_VARIABLE, "").split(",") if p)


def _port(address: Any) -> int | None:
    """The TCP port of a socket address ``(host, port, ...)`` or a ZeroMQ ``tcp://`` endpoint."""
    if isinstance(address, tuple) and len(address) >= 2 and isinstance(address[1], int):
        return address[1]
    if isinstance(address, bytes):
        address = address.decode(errors="replace")
    if isinstance(address, str) and address.startswith("tcp://"):
        tail = address.rsplit(":", 1)[-1]
        return int(tail) if tail.isdigit() else None
    return None


def refused(what: str, address: Any) -> str | None:
    """None if ``address`` is not a guarded port; else the reason, written to the log."""
    port = _port(address)
    if port is None or port not in guarded_ports():
        return None
    test = os.environ.get("PYTEST_CURRENT_TEST", "(no test)").split(" ")[0]
    reason = (f"{test} (pid {os.getpid()}): {what} {address!r}: a default port of rtloop, "
              "a user's run's: tests use ipc paths under tmp_path or ephemeral ports")
    log = os.environ.get(LOG_VARIABLE)
    if log:
        with open(log, "a", encoding="utf-8") as f:
            f.write(reason + "\n")
    return reason


def install() -> None:
    """Refuse binds and connects to the guarded ports in this process (once)."""
    if not guarded_ports() or getattr(socket.socket.bind, "guarded", False):
        return
    bind, connect, connect_ex = socket.socket.bind, socket.socket.connect, socket.socket.connect_ex

    def guarded_bind(self: socket.socket, address: Any) -> None:
        if self.family in (socket.AF_INET, socket.AF_INET6) and (why := refused("bind", address)):
            raise OSError(errno.EADDRINUSE, why)
        bind(self, address)

    def guarded_connect(self: socket.socket, address: Any) -> None:
        if self.family in (socket.AF_INET, socket.AF_INET6) and (why := refused("connect",
                                                                                 address)):
            raise OSError(errno.ECONNREFUSED, why)
        connect(self, address)

    def guarded_connect_ex(self: socket.socket, address: Any) -> int:
        if self.family in (socket.AF_INET, socket.AF_INET6) and refused("connect", address):
            return errno.ECONNREFUSED
        return connect_ex(self, address)

    guarded_bind.guarded = True  # type: ignore[attr-defined]
    socket.socket.bind = guarded_bind  # type: ignore[method-assign]
    socket.socket.connect = guarded_connect  # type: ignore[method-assign]
    socket.socket.connect_ex = guarded_connect_ex  # type: ignore[method-assign]
    # ZeroMQ is guarded when it is imported, not imported here: a process that never uses it
    # (`import rtloop`, `rtloop --help`) must not load it because of the guard
    if "zmq" in sys.modules:
        _guard_zmq(sys.modules["zmq"])
    else:
        sys.meta_path.insert(0, _GuardZmqOnImport())


class _GuardZmqOnImport(importlib.abc.MetaPathFinder):
    """Finds ``zmq`` as the other finders do, and guards it once its module has run."""

    def find_spec(self, name: str, path: Any, target: Any = None) -> Any:
        if name != "zmq":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec("zmq")
        if spec is None or spec.loader is None:
            return spec
        run = spec.loader.exec_module

        def exec_module(module: Any) -> None:
            run(module)
            _guard_zmq(module)

        spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


def _guard_zmq(zmq: Any) -> None:
    """Refuse binds and connects of ZeroMQ sockets to the guarded ports."""
    zmq_bind, zmq_connect = zmq.Socket.bind, zmq.Socket.connect

    def guarded_zmq_bind(self: Any, addr: str) -> Any:
        if why := refused("bind", addr):
            raise zmq.ZMQError(errno.EADDRINUSE, why)
        return zmq_bind(self, addr)

    def guarded_zmq_connect(self: Any, addr: str) -> Any:
        if why := refused("connect", addr):
            raise zmq.ZMQError(errno.ECONNREFUSED, why)
        return zmq_connect(self, addr)

    zmq.Socket.bind = guarded_zmq_bind  # type: ignore[method-assign]
    zmq.Socket.connect = guarded_zmq_connect  # type: ignore[method-assign]


if __name__ == "sitecustomize":
    install()
