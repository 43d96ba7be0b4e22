"""Where each service of rtloop listens by default, and the name each one gives in its replies.

One place, so that no two services share a port by default, the command line's defaults and the
docs say the same, and a client that reaches the wrong service can say which one answered
("tcp://127.0.0.1:9874 is an rtloop emulator, not a run's control channel").

Every default binds loopback; each one is a key of the config (named beside it) or an option.
"""

from __future__ import annotations

from typing import Any

TELEMETRY = "tcp://127.0.0.1:9872"  # [telemetry] endpoint: rtloop run's PUB of every tick
CONTROL = "tcp://127.0.0.1:9873"  # [control] endpoint: rtloop status / get / set / stop
DAQ_EMULATOR = "tcp://127.0.0.1:9874"  # [emulator] endpoint: rtloop emulator's card
CAN_EMULATOR_HOST = "127.0.0.1"  # [driver.can] host: the socketcand server of the CAN drives
CAN_EMULATOR_PORT = 29536  # [driver.can] port: socketcand's own default
CAN_EMULATOR = f"tcp://{CAN_EMULATOR_HOST}:{CAN_EMULATOR_PORT}"
CAN_CHANNEL = "can0"  # [driver.can] channel

# The "service" of every reply of a request/reply socket, and what to call it in a message.
CONTROL_SERVICE = "rtloop-control"
EMULATOR_SERVICE = "rtloop-emulator"
SERVICES = {CONTROL_SERVICE: "a run's control channel", EMULATOR_SERVICE: "an rtloop emulator"}


class WrongService(Exception):
    """Another service than the one a client expects answered at its endpoint."""


def wrong_service(endpoint: str, reply: Any, expected: str) -> str | None:
    """None when ``reply`` (a decoded reply) names the ``expected`` service; else the one line
    that says what answered at ``endpoint`` instead."""
    service = reply.get("service") if isinstance(reply, dict) else None
    if service == expected:
        return None
    what = SERVICES.get(service, "") if isinstance(service, str) else ""
    return f"{endpoint} is {what or 'no rtloop service'}, not {SERVICES[expected]}"


def holder(endpoint: str, timeout_ms: int = 300) -> str:
    """What holds ``endpoint`` (a bind refused: in use), as far as this machine can tell: a
    run's control channel or an emulator that answers a status request there, else the
    listening process found in /proc (a run's companion by its command line), else "another
    process"."""
    import msgpack
    import zmq

    sock: zmq.Socket = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.MAXMSGSIZE, 1 << 16)
    try:
        sock.connect(endpoint)
        sock.send(msgpack.packb({"op": "status"}))
        if sock.poll(timeout_ms):
            reply = msgpack.unpackb(sock.recv(), raw=False)
            if isinstance(reply, dict) and reply.get("service") == CONTROL_SERVICE:
                return "another rtloop run (its control channel answers there)"
            if isinstance(reply, dict) and reply.get("service") == EMULATOR_SERVICE:
                return "an rtloop emulator"
    except (zmq.ZMQError, ValueError, msgpack.UnpackException):
        pass
    finally:
        sock.close(0)
    pid = _listener(endpoint)
    if pid is None:
        return "another process"
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = f.read(4096).split(b"\0")
    except OSError:
        return f"another process (pid {pid})"
    if b"rtloop.runner.companion" in argv:
        return f"another rtloop run (its companion process, pid {pid})"
    command = " ".join(" ".join(a.decode("utf-8", "replace") for a in argv).split())[:80]
    return f"another process (pid {pid}: {command})"


def _listener(endpoint: str) -> int | None:
    """The pid of the process listening on a tcp:// port or an ipc:// path, from /proc (the
    sockets of /proc/net, then the process holding that socket); None if not found."""
    import os

    inodes: set[str] = set()
    if endpoint.startswith("tcp://"):
        port = endpoint.rsplit(":", 1)[-1]
        if not port.isdigit():
            return None
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            try:
                with open(table) as f:
                    rows = [line.split() for line in f.readlines()[1:]]
            except OSError:
                continue
            inodes |= {r[9] for r in rows if len(r) > 9 and r[3] == "0A"  # LISTEN
                       and int(r[1].rsplit(":", 1)[1], 16) == int(port)}
    elif endpoint.startswith("ipc://"):
        path = endpoint[len("ipc://"):]
        try:
            with open("/proc/net/unix") as f:
                inodes = {r[6] for r in (line.split() for line in f.readlines()[1:])
                          if len(r) > 7 and r[7] == path}
        except OSError:
            return None
    wanted = {f"socket:[{inode}]" for inode in inodes}
    if not wanted:
        return None
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") in wanted:
                    return int(pid)
            except OSError:
                continue
    return None


def taken(message: str, endpoint: str, option: str, key: str) -> str:
    """The one line of a bind refused (exit 9): ``message`` (the error), what holds
    ``endpoint`` when it is in use, and how to choose another."""
    if "in use" in message:
        message += f"; held by {holder(endpoint)}"
    return (f"{message}; choose another with {option} ENDPOINT or {key} in the config "
            "(another port, or an ipc:// path)")
