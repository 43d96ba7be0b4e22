"""A socketcand-protocol server on loopback, bridging TCP clients to a python-can bus.

socketcand (linux-can/socketcand) puts a SocketCAN interface on a TCP socket with a small ASCII
protocol. This server implements the subset that python-can's stock ``socketcand`` client
(``can/interfaces/socketcand/socketcand.py``) speaks, in raw mode:

    server: < hi >
    client: < open CHANNEL >          server: < ok >   (another channel: < error ... >)
    client: < rawmode >               server: < ok >
    client: < send ID LEN B0 B1 ... > (ID hex, 3 digits standard / 8 extended; bytes hex)
    server: < frame ID SECS.USECS DATA >  (DATA: the bytes as one hex string)
    client: < echo >                  server: < echo >

A frame a client sends goes onto ``bus`` (where the emulated drive listens) and to the other
raw-mode clients, like a CAN bus; a frame on ``bus`` goes to every raw-mode client. The stock
client reads the ``< ok >`` of rawmode with one recv() and wants it alone, so a new client gets
frames only once it has sent its first frame or ``grace`` seconds after its ``< ok >``.

Input is bounded: a command longer than ``MAX_COMMAND`` characters, text outside ``< >``,
non-ASCII bytes, unknown commands and bad frames are dropped and counted in ``stats``; at most
``max_clients`` connections. Nothing a client sends can make the server raise.

Nothing a client sent is dropped: its input is read and put on the bus until its end of stream,
even after writing to it failed (a client that closed with frames in flight, or that stopped
reading), and a server that stops takes what its clients sent before it closes them. A client's
last frames are its safe stop.
"""

from __future__ import annotations

import selectors
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import can

MAX_COMMAND = 200  # characters between < and >; a full send line is under 60
RECV_SIZE = 4096


class _Client:
    def __init__(self, sock: socket.socket, address: tuple) -> None:
        self.sock = sock
        self.address = address
        self.buffer = ""
        self.state = "hello"  # -> "open" -> "raw"
        self.raw_since = 0.0
        self.sent_frame = False
        self.lock = threading.Lock()
        self.alive = True

    def write(self, text: str) -> bool:
        with self.lock:
            if not self.alive:
                return False
            try:
                self.sock.sendall(text.encode("ascii"))
                return True
            except OSError:
                self.alive = False
                return False


def format_frame(msg: can.Message) -> str:
    """``< frame ID SECS.USECS DATA >`` as socketcand sends it."""
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    return f"< frame {ident} {msg.timestamp:.6f} {bytes(msg.data).hex().upper()} >"


def parse_send(words: list[str]) -> can.Message | None:
    """The frame of ``send ID LEN B...`` (after ``send``), or None if it is not one."""
    if len(words) < 2:
        return None
    ident, length, *data = words
    try:
        if not 1 <= len(ident) <= 8 or len(length) != 1:
            return None
        arbitration_id, dlc = int(ident, 16), int(length, 16)
        extended = len(ident) > 3
        if arbitration_id > (0x1FFFFFFF if extended else 0x7FF) or dlc > 8 or len(data) != dlc:
            return None
        if any(not 1 <= len(b) <= 2 for b in data):
            return None
        payload = bytes(int(b, 16) for b in data)
    except ValueError:
        return None
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=payload)


class SocketcandServer:
    """Serve ``channel`` of ``bus`` on ``host:port`` (port 0: any free one, see ``port``)."""

    def __init__(self, bus: can.BusABC, channel: str, host: str = "127.0.0.1", port: int = 0,
                 max_clients: int = 8, grace: float = 0.05) -> None:
        self.bus = bus
        self.channel = channel
        self.max_clients = max_clients
        self.grace = grace
        self.listener = socket.create_server((host, port))
        self.listener.setblocking(False)
        self.host, self.port = self.listener.getsockname()[:2]
        self.clients: list[_Client] = []
        self._clients_lock = threading.Lock()
        self.stats = {"connections": 0, "refused": 0, "commands": 0, "frames_in": 0,
                      "frames_out": 0, "malformed": 0, "unsupported": 0}
        self.had_client = False

    # ------------------------------------------------------------------ serving

    def serve(self, stop: threading.Event, once: bool = False) -> None:
        """Until ``stop`` is set (or, with ``once``, the last client in raw mode has gone)."""
        forwarder = threading.Thread(target=self._forward, args=(stop,), daemon=True,
                                     name="socketcand-forward")
        forwarder.start()
        selector = selectors.DefaultSelector()
        selector.register(self.listener, selectors.EVENT_READ, None)
        try:
            while not stop.is_set():
                for key, _ in selector.select(0.1):
                    if key.data is None:
                        self._accept(selector)
                    else:
                        self._read(selector, key.data)
                if once and self.had_client and not self.clients:
                    break
        finally:
            stop.set()
            forwarder.join(1.0)
            for client in list(self.clients):
                self._drain(client)
                self._drop(selector, client)
            selector.close()
            self.listener.close()

    def _accept(self, selector: selectors.BaseSelector) -> None:
        try:
            sock, address = self.listener.accept()
        except OSError:
            return
        if len(self.clients) >= self.max_clients:
            self.stats["refused"] += 1
            sock.close()
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # A client that stops reading for 1 s is written to no more (write() fails); what it
        # sends is still taken until it closes.
        sock.settimeout(1.0)
        client = _Client(sock, address)
        self.stats["connections"] += 1
        if client.write("< hi >"):
            with self._clients_lock:
                self.clients.append(client)
            selector.register(sock, selectors.EVENT_READ, client)
        else:
            sock.close()

    def _drop(self, selector: selectors.BaseSelector, client: _Client) -> None:
        with client.lock:
            client.alive = False
        with self._clients_lock:
            if client in self.clients:
                self.clients.remove(client)
        try:
            selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()

    def _read(self, selector: selectors.BaseSelector, client: _Client) -> None:
        # What a client sent is taken even once writing to it has failed (it closed, or stopped
        # reading): its last frames are its safe stop. It is dropped at its end of stream.
        try:
            data = client.sock.recv(RECV_SIZE)
        except OSError:
            data = b""
        if not data:
            self._drop(selector, client)
            return
        self._take(client, data)

    def _drain(self, client: _Client) -> None:
        """Take what a client has sent and not yet been read (the server is stopping)."""
        for _ in range(64):  # bounded: a client still sending cannot hold the stop up
            try:
                data = client.sock.recv(RECV_SIZE, socket.MSG_DONTWAIT)
            except OSError:
                return
            if not data:
                return
            self._take(client, data)

    def _take(self, client: _Client, data: bytes) -> None:
        text = data.decode("ascii", errors="replace")
        if "\ufffd" in text:
            self.stats["malformed"] += 1
        client.buffer += text
        self._parse(client)

    def _parse(self, client: _Client) -> None:
        buffer = client.buffer
        while buffer:
            start = buffer.find("<")
            if start < 0:  # stray text: counted once its end (a "<") or its bound is reached
                if len(buffer) > MAX_COMMAND:
                    self.stats["malformed"] += 1
                    buffer = ""
                break
            if buffer[:start].strip():
                self.stats["malformed"] += 1
            end = buffer.find(">", start)
            if end < 0:
                if len(buffer) - start > MAX_COMMAND:
                    self.stats["malformed"] += 1
                    buffer = ""
                else:
                    buffer = buffer[start:]
                break
            command = buffer[start + 1:end]
            buffer = buffer[end + 1:]
            if len(command) > MAX_COMMAND or "<" in command:
                self.stats["malformed"] += 1
                continue
            self._command(client, command.split())
        client.buffer = buffer

    def _command(self, client: _Client, words: list[str]) -> None:
        self.stats["commands"] += 1
        verb = words[0] if words else ""
        if verb == "send" and client.state == "raw":
            msg = parse_send(words[1:])
            if msg is None:
                self.stats["malformed"] += 1
                return
            msg.timestamp = time.time()
            client.sent_frame = True
            self.stats["frames_in"] += 1
            try:
                self.bus.send(msg)
            except (can.CanError, OSError):
                self.stats["unsupported"] += 1
            self._broadcast(format_frame(msg), exclude=client)
        elif verb == "open" and client.state == "hello" and len(words) == 2:
            if words[1] == self.channel:
                client.state = "open"
                client.write("< ok >")
            else:
                client.write(f"< error could not open bus {words[1][:32]} >")
        elif verb == "rawmode" and client.state == "open" and len(words) == 1:
            client.state = "raw"
            client.raw_since = time.monotonic()
            self.had_client = True  # `once` waits for a client that got this far
            client.write("< ok >")
        elif verb == "echo" and len(words) == 1:
            client.write("< echo >")
        else:
            self.stats["unsupported"] += 1

    # ------------------------------------------------------------------ bus -> clients

    def _receiving(self, client: _Client, now: float) -> bool:
        return client.state == "raw" and (client.sent_frame or now - client.raw_since > self.grace)

    def _broadcast(self, text: str, exclude: _Client | None = None, frames: int = 1) -> None:
        now = time.monotonic()
        with self._clients_lock:
            clients = list(self.clients)
        for client in clients:
            if client is not exclude and self._receiving(client, now) and client.write(text):
                self.stats["frames_out"] += frames

    def _forward(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                msg = self.bus.recv(0.1)
                lines: list[str] = []
                while msg is not None and len(lines) < 64:  # what is there goes in one write
                    lines.append(format_frame(msg))
                    msg = self.bus.recv(0.0) if len(lines) < 64 else None
            except (can.CanError, OSError):
                continue
            if lines:
                self._broadcast("".join(lines), frames=len(lines))


class Drives(Protocol):
    """Emulated drives on the server's private bus: stepped by ``run`` until stopped."""

    def run(self, stop: threading.Event) -> None: ...

    def receive(self, timeout: float = 0.0) -> int: ...


def serve_drives(drives: Drives, server: SocketcandServer, buses: Sequence[can.BusABC],
                 stop: threading.Event, once: bool, ready: Callable[[str, int], None] | None,
                 name: str) -> None:
    """Run ``drives`` in a thread of their own (``name``) while ``server`` serves (``ready``
    told its address), until ``stop`` or, ``once``, the client's end; then the drives take the
    client's last frames (its safe stop) and ``buses`` are shut down."""
    runner = threading.Thread(target=drives.run, args=(stop,), daemon=True, name=name)
    runner.start()
    try:
        if ready is not None:
            ready(server.host, server.port)
        server.serve(stop, once=once)
    finally:
        stop.set()
        runner.join(2.0)
        drives.receive(0.05)  # the client's last frames (its safe stop) still reach the drives
        for bus in buses:
            bus.shutdown()
