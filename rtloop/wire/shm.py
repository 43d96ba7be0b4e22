"""A request/reply link in shared memory for an emulator on the same machine: ``shm://NAME``.

Beside ZeroMQ (which stays for the network), the same messages (the card's msgpack maps) go
through seqlock'd mailboxes in one file, ``/dev/shm/rtloop-link-NAME``, that the server
creates and the client maps. One request is outstanding at a time (the driver is a REQ client),
so a mailbox per direction is enough, plus one for the card's newest scan; no queue, no lock,
no allocation in the file.

File layout (little-endian)::

    0    magic b"RTLINK01", u32 version, u32 capacity (payload bytes of each mailbox)
    64   the request mailbox:  u32 doorbell, u32 0, u64 id, u32 length, u32 crc32
    128  the reply mailbox:    u32 doorbell, u32 0, u64 id, u32 length, u32 crc32
    192  the scan mailbox:     u32 doorbell, u32 0, u64 id, u32 length, u32 crc32
    256  the request's payload (capacity bytes), then the reply's, then the scan's

The third mailbox is the server's alone to write: its newest *scan* (a realtime card's A/D
channels acquired on its own clock, :mod:`emulator.server`), read by the client without a
request (:meth:`ShmClient.scan`), so that a tick's read costs no round trip, no process switch.
Its id is the scan's acquisition time on CLOCK_MONOTONIC in ns (system-wide, so both ends
compare it with their own clock): a reader asks for the newest scan acquired at or after a time.

A mailbox is written as a seqlock: ``id`` = 0 (being written), the payload, its length and
CRC, then ``id`` = the message's number, last; a reader copies the payload between two reads of
``id`` and takes it only if both equal, are new, and the CRC matches (so a copy torn by the
writer, or by a weakly ordered CPU, is read again, never used). A reply carries the id of the
request it answers, so a late reply to an earlier attempt is never taken for this one's.

The wake-up: the writer then increments the mailbox's doorbell and wakes its waiter with a
futex (``FUTEX_WAKE`` through ctypes' ``syscall``, on the shared page: it works between
processes); the reader spins for a bounded time (a reply through the emulator is back in tens of
microseconds) and then sleeps in ``FUTEX_WAIT`` on the doorbell, up to its timeout. Where the
futex is not available (not Linux on x86_64/aarch64) the sleep is a 50 us ``time.sleep`` poll.

Robustness, as the ZeroMQ path: a client's attempt that times out is retried as a new message
(the request's own ``seq`` makes the server answer it from its cache, not run it twice), after
mapping the file again by name, so an emulator restarted on the same NAME (it replaces the file
atomically) answers the retry, with its new boot id. A dead or stopped server is a timeout. The
server drops and counts a message whose length is beyond the capacity or whose CRC never
matches. NAME is one path component of letters, digits, ``_ . -`` (no ``/``, no ``..``).

Trust: either end maps the file only if it is private to its user (:func:`rtloop.system.private.
not_private`: this user's, writable by no one else, no symlink followed); another user's file
at the name is refused (:class:`LinkNotTrusted`, a driver error: exit 3), never served as the
card, since whoever owns it reads every D/A write and writes every sensor.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import platform
import re
import struct
import time
import zlib
from pathlib import Path
from typing import Any, Literal

from rtloop.errors import DriverError
from rtloop.system.private import open_private

MAGIC = b"RTLINK01"
VERSION = 2  # 2: the scan mailbox
SCHEME = "shm://"
DIRECTORY = Path("/dev/shm")
PREFIX = "rtloop-link-"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
_HEADER = struct.Struct("<8sII")
_BOX = struct.Struct("<IIQII")  # doorbell, 0, id, length, crc
_ID = struct.Struct("<Q")
_DOORBELL = struct.Struct("<I")
REQUEST_BOX, REPLY_BOX, SCAN_BOX, PAYLOAD = 64, 128, 192, 256
DEFAULT_SPIN = 0.0  # s: a reader's busy wait before it sleeps (measured: on 2 shared cores a
# spin steals the CPU the other end needs; bench/daq_roundtrip.py --spin measures it)

_FUTEX_SYSCALL = {"x86_64": 202, "aarch64": 98}.get(platform.machine())
_FUTEX_WAIT, _FUTEX_WAKE = 0, 1


class LinkError(Exception):
    """A name that is not valid, or a file that is not a link."""


class LinkNotTrusted(LinkError, DriverError):
    """The file at the link's name is another user's, or others may write it."""


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc_syscall() -> Any:
    if _FUTEX_SYSCALL is None:
        return None
    try:
        syscall = ctypes.CDLL(None, use_errno=True).syscall
    except (OSError, AttributeError):
        return None
    syscall.restype = ctypes.c_long
    return syscall


_SYSCALL = _libc_syscall()


def path_of(endpoint: str) -> Path:
    """The file of ``shm://NAME``; LinkError if NAME is not one plain path component."""
    name = endpoint[len(SCHEME):] if endpoint.startswith(SCHEME) else endpoint
    if not _NAME.fullmatch(name) or ".." in name:
        raise LinkError(f"shm://NAME: NAME must be 1-100 letters, digits, '_', '.', '-', "
                        f"not starting with '.' or '-' and without '..' (got {name!r:.120})")
    return DIRECTORY / (PREFIX + name)


class _Mailboxes:
    """The mapped file, its two mailboxes and their futex words."""

    def __init__(self, path: Path, mine: int, theirs: int) -> None:
        fd = open_private(path, LinkNotTrusted)
        try:
            size = os.fstat(fd).st_size
            self.inode = os.fstat(fd).st_ino
            if size < PAYLOAD:
                raise LinkError(f"{path}: not a link (too short)")
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        magic, version, capacity = _HEADER.unpack_from(self._mm, 0)
        if magic != MAGIC or version != VERSION or size != PAYLOAD + 3 * capacity:
            self._mm.close()
            raise LinkError(f"{path}: not an rtloop link (or another version)")
        self.path, self.capacity = path, capacity
        self._out, self._in = mine, theirs  # the mailbox this end writes, the one it reads
        self._out_data = PAYLOAD if mine == REQUEST_BOX else PAYLOAD + capacity
        self._in_data = PAYLOAD + capacity if mine == REQUEST_BOX else PAYLOAD
        self._scan_data = PAYLOAD + 2 * capacity
        self._words = {box: ctypes.c_uint32.from_buffer(self._mm, box)
                       for box in (REQUEST_BOX, REPLY_BOX, SCAN_BOX)}
        self._addresses = {box: ctypes.addressof(word) for box, word in self._words.items()}
        self.seen = _ID.unpack_from(self._mm, theirs + 8)[0]  # what was there is not for us
        self.torn = 0  # copies read again because the writer was in the middle of it

    def post(self, message_id: int, data: bytes, scan: bool = False, wake: bool = True) -> None:
        """Write ``data`` as message ``message_id`` into this end's mailbox (``scan``: the
        scan mailbox) and ring (``wake``: and wake the other end if it sleeps)."""
        if len(data) > self.capacity:
            raise ValueError(f"{len(data)} bytes exceed the link's {self.capacity}")
        mm = self._mm
        box, at = (SCAN_BOX, self._scan_data) if scan else (self._out, self._out_data)
        _ID.pack_into(mm, box + 8, 0)  # being written
        mm[at:at + len(data)] = data
        struct.pack_into("<II", mm, box + 16, len(data), zlib.crc32(data))
        _ID.pack_into(mm, box + 8, message_id)  # committed
        word = self._words[box]
        word.value = (word.value + 1) & 0xFFFFFFFF
        if wake and _SYSCALL is not None:
            _SYSCALL(_FUTEX_SYSCALL, ctypes.c_void_p(self._addresses[box]), _FUTEX_WAKE, 1,
                     None, None, 0)

    def take(self) -> tuple[int, bytes] | None | Literal[False]:
        """The other end's message if a new, whole one is there: ``(id, data)``; None if there
        is none; False if its length is beyond the capacity (malformed)."""
        got = self._copy(self._in, self._in_data, self.seen)
        if got is not None:
            self.seen = got[0] if got is not False else _ID.unpack_from(self._mm, self._in + 8)[0]
        return got

    def newest_scan(self, since: int) -> tuple[int, bytes] | None | Literal[False]:
        """The scan mailbox's message if it is whole and its id is at least ``since``."""
        return self._copy(SCAN_BOX, self._scan_data, 0, since)

    def _copy(self, box: int, at: int, seen: int, since: int = 0,
              ) -> tuple[int, bytes] | None | Literal[False]:
        """The seqlock read of mailbox ``box`` (payload at ``at``): ``(id, data)``, None if it
        holds nothing new (id 0, ``seen`` or below ``since``), False if malformed."""
        mm = self._mm
        for _ in range(100):
            _, _, first, length, crc = _BOX.unpack_from(mm, box)
            if first == 0 or first == seen or first < since:
                return None
            if length > self.capacity:
                return False
            data = mm[at:at + length]
            if _ID.unpack_from(mm, box + 8)[0] == first and zlib.crc32(data) == crc:
                return first, data
            self.torn += 1
        return False  # never whole: a writer that died in the middle, or garbage

    def wait(self, deadline: float, spin: float, since: int | None = None,
             ) -> tuple[int, bytes] | None | Literal[False]:
        """:meth:`take` once something arrives, or None at ``deadline`` (time.monotonic);
        with ``since``: :meth:`newest_scan` instead."""
        box = self._in if since is None else SCAN_BOX
        word = self._words[box]
        spin_until = min(time.monotonic() + spin, deadline)
        while True:
            ring = word.value
            got = self.take() if since is None else self.newest_scan(since)
            if got is not None:
                return got
            now = time.monotonic()
            if now >= deadline:
                return None
            if now < spin_until:
                continue
            left = min(deadline - now, 0.1)
            if _SYSCALL is None:
                time.sleep(min(left, 50e-6))
                continue
            timeout = _Timespec(int(left), int((left % 1.0) * 1e9))
            _SYSCALL(_FUTEX_SYSCALL, ctypes.c_void_p(self._addresses[box]), _FUTEX_WAIT,
                     ring, ctypes.byref(timeout), None, 0)

    def skip(self) -> None:
        """Whatever is in the other end's mailbox now is not answered (the silence fault)."""
        self.seen = _ID.unpack_from(self._mm, self._in + 8)[0]

    def close(self) -> None:
        self._words.clear()
        self._mm.close()


class ShmServer:
    """The server's end: creates the file (replacing any earlier one atomically), waits for
    requests (:meth:`receive`), answers the last one (:meth:`send`)."""

    def __init__(self, endpoint: str, capacity: int = 64 * 1024) -> None:
        path = path_of(endpoint)
        self.endpoint = SCHEME + path.name[len(PREFIX):]
        temporary = path.with_name(f".{path.name}.{os.getpid()}")
        fd = os.open(temporary, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, _HEADER.pack(MAGIC, VERSION, capacity))
            os.ftruncate(fd, PAYLOAD + 3 * capacity)
            os.pwrite(fd, bytes(PAYLOAD + 3 * capacity - _HEADER.size), _HEADER.size)
        finally:
            os.close(fd)
        os.rename(temporary, path)  # a client retrying maps this one, never a half-made file
        self.path = path
        self._boxes = _Mailboxes(path, REPLY_BOX, REQUEST_BOX)
        self._answering = 0
        self.malformed = 0  # requests dropped: too long, or never whole

    def receive(self, timeout: float, spin: float = 0.0) -> bytes | None:
        """The next request's bytes, or None after ``timeout`` s (or a malformed one, counted
        in :attr:`malformed` and not answered)."""
        got = self._boxes.wait(time.monotonic() + timeout, spin)
        if got is None:
            return None
        if got is False:
            self.malformed += 1
            return None
        self._answering, data = got
        return data

    def send(self, data: bytes) -> None:
        """The reply to the request :meth:`receive` returned last."""
        self._boxes.post(self._answering, data)

    def publish_scan(self, acquired_ns: int, data: bytes) -> None:
        """``data`` as the newest scan, acquired at ``acquired_ns`` (CLOCK_MONOTONIC, ns;
        increasing): the client's :meth:`ShmClient.scan` reads it without a request."""
        self._boxes.post(acquired_ns, data, scan=True)

    def drop_pending(self) -> None:
        self._boxes.skip()

    def close(self) -> None:
        inode = self._boxes.inode
        self._boxes.close()
        try:
            if os.stat(self.path).st_ino == inode:  # not a newer server's file
                os.unlink(self.path)
        except OSError:
            pass


class ShmClient:
    """The client's end: :meth:`exchange` one request for its reply, or None at the timeout."""

    def __init__(self, endpoint: str, spin: float = DEFAULT_SPIN) -> None:
        self.path = path_of(endpoint)
        self.spin = spin
        self._boxes: _Mailboxes | None = None
        self._next_id = int.from_bytes(os.urandom(4), "big") << 24  # not a previous client's

    def _map(self) -> _Mailboxes | None:
        """The file as it is now (a restarted server's new one), or None if there is none."""
        if self._boxes is not None:
            try:
                if os.stat(self.path).st_ino == self._boxes.inode:
                    return self._boxes
            except OSError:
                return self._boxes  # gone: keep waiting on the old one (it may come back)
            self._boxes.close()
            self._boxes = None
        if not self.path.exists():
            return None  # no server (yet)
        try:
            self._boxes = _Mailboxes(self.path, REQUEST_BOX, REPLY_BOX)
        except LinkNotTrusted as exc:
            if not self.path.exists():
                return None  # removed meanwhile (a server restarting)
            raise LinkNotTrusted(f"{SCHEME}{self.path.name[len(PREFIX):]}: {exc}") from None
        except (OSError, LinkError):
            return None
        return self._boxes

    def post(self, data: bytes, wake: bool = True) -> bool:
        """Post ``data`` as a new request (its reply: :meth:`collect`); False if there is no
        server (yet). ``wake=False``: no futex wake-up, for a server that polls anyway."""
        boxes = self._boxes or self._map()
        if boxes is None:
            return False
        self._next_id += 1
        boxes.post(self._next_id, data, wake=wake)
        return True

    def collect(self, timeout: float) -> bytes | None:
        """The reply to the request posted last; None if none came within ``timeout`` s (the
        next post maps the file again, so a restarted server is reached)."""
        deadline = time.monotonic() + timeout
        boxes = self._boxes
        if boxes is None:
            return None
        while True:
            got = boxes.wait(deadline, self.spin)
            if got is None or got is False:
                self._map()
                return None
            reply_id, reply = got
            if reply_id == self._next_id:
                return reply
            # a late reply to an earlier attempt: wait on for this one's

    def scan(self, since_ns: int, timeout: float) -> tuple[int, bytes] | None:
        """The server's newest scan acquired at or after ``since_ns`` (CLOCK_MONOTONIC, ns) as
        ``(acquired_ns, data)``, waiting up to ``timeout`` s for one; None if none came (or the
        link is not mapped, or the scan is malformed: the caller asks by a request instead)."""
        boxes = self._boxes or self._map()
        if boxes is None:
            return None
        got = boxes.newest_scan(since_ns)
        if got is None and timeout > 0:
            got = boxes.wait(time.monotonic() + timeout, self.spin, since=since_ns)
        return got or None

    def exchange(self, data: bytes, timeout: float) -> bytes | None:
        """Post ``data``, return the reply to it; None if none came within ``timeout`` s."""
        if not self.post(data):
            time.sleep(timeout)  # no server (yet): an attempt's worth of waiting, as a socket
            return None
        return self.collect(timeout)

    def close(self) -> None:
        if self._boxes is not None:
            self._boxes.close()
            self._boxes = None
