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
    service = _status_service(endpoint, timeout_ms)
    if service == CONTROL_SERVICE:
        return "another rtloop run (its control channel answers there)"
    if service == EMULATOR_SERVICE:
        return "an rtloop emulator"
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


# A ZeroMQ peer greets within a millisecond or so of the connection on this machine: a listener
# silent this long is not one, and is not waited for the whole timeout.
GREETING_MS = 100


def _status_service(endpoint: str, timeout_ms: int) -> Any:
    """The ``service`` of the reply to a status request at ``endpoint``, or None. Returns as soon
    as the ZeroMQ handshake fails (a PUB, a CURVE server) or no ZeroMQ peer greets (a plain
    socket), so that a refused bind is said at once."""
    import msgpack
    import zmq
    from zmq.utils.monitor import recv_monitor_message

    from rtloop.system.security import HANDSHAKE_EVENTS

    sock: zmq.Socket = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.MAXMSGSIZE, 1 << 16)
    monitor = sock.get_monitor_socket(HANDSHAKE_EVENTS | zmq.EVENT_HANDSHAKE_SUCCEEDED
                                      | zmq.EVENT_DISCONNECTED)
    try:
        sock.connect(endpoint)
        sock.send(msgpack.packb({"op": "status"}))
        if not monitor.poll(min(GREETING_MS, timeout_ms)):
            return None
        event = recv_monitor_message(monitor)["event"]
        if event != zmq.EVENT_HANDSHAKE_SUCCEEDED or not sock.poll(timeout_ms):
            return None
        reply = msgpack.unpackb(sock.recv(), raw=False)
        return reply.get("service") if isinstance(reply, dict) else None
    except (zmq.ZMQError, ValueError, msgpack.UnpackException):
        return None
    finally:
        sock.disable_monitor()
        monitor.close(0)
        sock.close(0)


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


def telemetry_refused(endpoint: str, exc: Exception) -> str:
    """The one line of a telemetry endpoint that cannot be bound (exit 9)."""
    return taken(f"cannot bind the telemetry endpoint {endpoint}: {exc}", endpoint,
                 "--telemetry", "[telemetry] endpoint")


def control_refused(endpoint: str, exc: Exception) -> str:
    """The one line of a control channel's endpoint that cannot be bound (exit 9)."""
    return taken(f"cannot open the control channel on {endpoint}: {exc}", endpoint,
                 "--control", "[control] endpoint")


def bind_error(endpoint: str) -> Exception | None:
    """The error a bind of the ``tcp://`` ``endpoint`` meets now (in use, no such address), or
    None: for a look before a run is set up, whose companion binds it for real. Other
    endpoints are left to that bind (an ipc path is checked for its owner there)."""
    if not endpoint.startswith("tcp://"):
        return None
    import zmq

    context = zmq.Context()
    try:
        sock = context.socket(zmq.XPUB)
        sock.setsockopt(zmq.LINGER, 0)
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            return exc
        finally:
            sock.close(0)
    finally:
        context.term()  # the listener is closed before the run binds
    return None
