"""CURVE encryption and authentication for the sockets that leave the machine.

Every socket binds loopback or ipc by default. When one must listen beyond the machine (an
emulator on another host, a control channel reached from a lab PC), CURVE encrypts it and a ZAP
authenticator lets in only the clients whose public keys sit in an allow-list directory.

Keys (``rtloop keys DIR --name NAME``) are ZeroMQ certificate files made by
``zmq.auth.create_certificates``: ``NAME.key`` (public, give it away) and ``NAME.key_secret``
(keep it). A server needs its secret file and a directory of allowed clients' ``.key`` files; a
client needs its own secret file and the server's public ``.key``.
"""

from __future__ import annotations

import ipaddress
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import zmq

from rtloop.settings.declare import Section, read_setting, read_settings, setting

if TYPE_CHECKING:  # zmq.auth (its thread: asyncio, 40 ms) only where CURVE is used
    from zmq.auth.thread import ThreadAuthenticator


@dataclass(frozen=True)
class CurveServer:
    """A server's ``curve`` table (``[control]``, ``[telemetry]``, ``[emulator]``): its own
    secret certificate and the directory of allowed client public keys (paths relative to the
    config's directory)."""

    secret_key: str = setting(MISSING, "this server's NAME.key_secret (rtloop keys)")
    allowed_clients: str = setting(MISSING, "the directory of the allowed clients' .key files")


@dataclass(frozen=True)
class CurveClient:
    """A client's ``curve`` table (``[driver.daq]``): its own secret certificate and the
    server's public certificate."""

    secret_key: str = setting(MISSING, "this client's NAME.key_secret (rtloop keys)")
    server_key: str = setting(MISSING, "the server's public NAME.key")


def is_loopback(endpoint: str) -> bool:
    """True for ipc://, inproc://, shm:// (a file in /dev/shm) and tcp on a loopback address
    (or ``localhost``); False for anything that may be reached from beyond this machine
    (``*``, 0.0.0.0, a host name)."""
    if endpoint.startswith(("ipc://", "inproc://", "shm://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    host = endpoint[len("tcp://"):].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_curve_server(s: Section) -> CurveServer | None:
    """``curve = { secret_key = "...", allowed_clients = "dir" }`` or absent (None)."""
    if not s.data:
        return None
    curve = read_settings(CurveServer, s, secret_key=_existing(CurveServer, s, "secret_key"),
                          allowed_clients=_existing(CurveServer, s, "allowed_clients",
                                                    directory=True))
    _check_key_files(s, "allowed_clients", Path(curve.allowed_clients))
    s.finish()
    return curve


MAX_KEY_FILES, MAX_KEY_BYTES = 10_000, 64 * 1024


def _check_key_files(s: Section, name: str, folder: Path) -> None:
    """Every ``*.key`` in the allow-list ``folder`` (what ZeroMQ's authenticator reads) is a
    regular file of at most MAX_KEY_BYTES, and there are at most MAX_KEY_FILES: a FIFO there
    would block the authenticator's read for good (a run that never starts), a huge file or
    folder would be read whole."""
    import stat

    count = 0
    for path in folder.glob("*.key"):
        count += 1
        if count > MAX_KEY_FILES:
            raise s.error(name, f"{folder}: more than {MAX_KEY_FILES} .key files")
        status = path.lstat()
        if not stat.S_ISREG(status.st_mode):
            raise s.error(name, f"{path}: not a regular file (a key file is a small text file "
                                "that rtloop keys writes)")
        if status.st_size > MAX_KEY_BYTES:
            raise s.error(name, f"{path}: {status.st_size} bytes, more than a key file's "
                                f"{MAX_KEY_BYTES}")


def _existing(cls: type, s: Section, name: str, directory: bool = False) -> str:
    """The key ``name`` (declared by ``cls``): a file, or a directory, that exists; relative
    paths are the config's directory's."""
    path = Path(read_setting(cls, s, name))
    if not path.is_absolute():
        path = Path(s.file).parent / path
    if not (path.is_dir() if directory else path.is_file()):
        raise s.error(name, f"{path}: no such {'directory' if directory else 'file'}")
    return str(path)


def parse_curve_client(s: Section) -> CurveClient | None:
    """``curve = { secret_key = "...", server_key = "..." }`` or absent (None)."""
    if not s.data:
        return None
    client = read_settings(CurveClient, s, secret_key=_existing(CurveClient, s, "secret_key"),
                           server_key=_existing(CurveClient, s, "server_key"))
    s.finish()
    return client


def generate_keys(directory: str | Path, name: str) -> tuple[Path, Path]:
    """Write ``NAME.key`` and ``NAME.key_secret`` into ``directory``; returns both paths."""
    import zmq.auth

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    public, secret = zmq.auth.create_certificates(str(directory), name)
    Path(secret).chmod(0o600)
    return Path(public), Path(secret)


class SharedAuthenticator:
    """A hold on the one ZAP authenticator of a context (see :func:`secure_server`).

    ZeroMQ serves ZAP on a single ``inproc://zeromq.zap.01`` endpoint per context, so two
    ``ThreadAuthenticator`` on one context cannot both start ("Address already in use"): the
    control channel and telemetry with CURVE at once share this one, each socket in a ZAP
    domain of its own (its own allow-list). ``stop()`` gives the hold back; the last one stops
    the authenticator's thread.
    """

    def __init__(self, context: zmq.Context, auth: ThreadAuthenticator) -> None:
        self.context, self.auth = context, auth
        self.holds = 0
        self.domains: dict[str, str] = {}  # allow-list directory -> ZAP domain

    def domain(self, allowed_clients: str) -> str:
        domain = self.domains.get(allowed_clients)
        if domain is None:
            domain = self.domains[allowed_clients] = f"rtloop-{len(self.domains)}"
            self.auth.configure_curve(domain=domain, location=allowed_clients)
        return domain

    def stop(self) -> None:
        self.holds -= 1
        if self.holds <= 0 and _AUTHENTICATORS.get(id(self.context)) is self:
            del _AUTHENTICATORS[id(self.context)]
            self.auth.stop()


_AUTHENTICATORS: dict[int, SharedAuthenticator] = {}


def shared_authenticator(context: zmq.Context) -> SharedAuthenticator:
    """The running authenticator of ``context`` (started on first use), with one more hold."""
    shared = _AUTHENTICATORS.get(id(context))
    if shared is None:
        from zmq.auth.thread import ThreadAuthenticator

        auth = ThreadAuthenticator(context)
        auth.start()
        shared = _AUTHENTICATORS[id(context)] = SharedAuthenticator(context, auth)
    shared.holds += 1
    return shared


def secure_server(socket: zmq.Socket, curve: CurveServer,
                  context: zmq.Context) -> SharedAuthenticator:
    """Make ``socket`` (before bind) a CURVE server that admits only the allowed clients.

    Returns a hold on the context's one authenticator; ``stop()`` it when the socket closes.
    """
    shared = shared_authenticator(context)
    try:
        socket.zap_domain = shared.domain(curve.allowed_clients).encode()
        curve_server_socket(socket, curve)
    except ValueError:
        shared.stop()
        raise
    return shared


def start_authenticator(context: zmq.Context, curve: CurveServer) -> ThreadAuthenticator:
    """The ZAP authenticator of ``context``: CURVE clients whose public key is in the
    allow-list directory get in, no one else (every ZAP domain)."""
    from zmq.auth.thread import ThreadAuthenticator

    auth = ThreadAuthenticator(context)
    auth.start()
    auth.configure_curve(domain="*", location=curve.allowed_clients)
    return auth


def curve_server_socket(socket: zmq.Socket, curve: CurveServer) -> None:
    """The CURVE server options of ``socket`` (before bind), for a context whose
    authenticator already runs (a socket bound again)."""
    import zmq.auth

    public, secret = zmq.auth.load_certificate(curve.secret_key)
    if secret is None:
        raise ValueError(f"{curve.secret_key} holds no secret key")
    socket.curve_secretkey = secret
    socket.curve_publickey = public
    socket.curve_server = True


HANDSHAKE_EVENTS = (zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_AUTH
                    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)


def watch_handshakes(socket: zmq.Socket) -> zmq.Socket:
    """A monitor of ``socket`` (before connect) for its failed handshakes, for
    :func:`handshake_refusal` once an answer did not come."""
    return socket.get_monitor_socket(HANDSHAKE_EVENTS)


def handshake_refusal(monitor: zmq.Socket, endpoint: str, curve: CurveClient | None,
                      grace_ms: int = 200) -> str | None:
    """Why the server at ``endpoint`` never answered, if the monitor saw it refuse our
    handshake (one line; a CURVE server says nothing to a client it refuses); else None. The
    monitor's events may still be on their way (a busy machine): it is read for up to
    ``grace_ms`` more until a refusal is seen."""
    import time

    from zmq.utils.monitor import recv_monitor_message

    why = None
    deadline = time.monotonic() + grace_ms / 1e3
    while monitor.poll(0 if why is not None else
                       max(0, round((deadline - time.monotonic()) * 1e3))):
        event = recv_monitor_message(monitor)
        kind, value = event["event"], event["value"]
        # a keyless client's handshake that fails is a server that demands CURVE: libzmq says
        # so (mechanism mismatch) or, as often, the server closes first (no detail)
        mismatch = kind == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL \
            and value == zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH
        if mismatch or (curve is None and kind == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL):
            why = (f"{endpoint} admits only CURVE clients: give your secret key and the "
                   "server's public key (--curve-key NAME.key_secret --server-key SERVER.key; "
                   "rtloop keys makes a pair)") if curve is None else \
                  f"{endpoint} does not speak CURVE: leave out --curve-key and --server-key"
        elif kind == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
            why = (f"{endpoint} refused the CURVE key {curve.secret_key if curve else ''}: its "
                   "public key is not among the server's allowed_clients")
        elif curve is not None and value == zmq.PROTOCOL_ERROR_ZMTP_CRYPTOGRAPHIC:
            why = (f"the CURVE handshake with {endpoint} failed: is {curve.server_key} the "
                   "server's public key?")
    return why  # other failures (a server going away) say nothing for sure


def secure_client(socket: zmq.Socket, curve: CurveClient) -> None:
    """Make ``socket`` (before connect) a CURVE client of the server whose key is given."""
    import zmq.auth

    public, secret = zmq.auth.load_certificate(curve.secret_key)
    if secret is None:
        raise ValueError(f"{curve.secret_key} holds no secret key")
    server_public, _ = zmq.auth.load_certificate(curve.server_key)
    socket.curve_secretkey = secret
    socket.curve_publickey = public
    socket.curve_serverkey = server_public
