"""A single-producer, single-consumer ring of fixed-size records in shared memory.

Between the loop process and its companion (:mod:`rtloop.runner.companion`): the loop writes each
tick's row into the next free slot and goes on; the companion reads the slots in order. The models
are LinuxCNC's halsampler/halstreamer FIFO and ros2_control's RealtimePublisher: the real-time side
never blocks, never takes a lock, never makes a system call, never allocates a buffer (it packs into
a preallocated slot of a file mapped from /dev/shm); a full ring is reported to the caller
(:meth:`RingWriter.try_put` returns False), never waited on and never overwritten.

File layout (little-endian)::

    0    magic b"RTRING01", u32 version, u32 slot size, u64 capacity, u32 payload bytes
    64   u64 the writer's index (records committed; a hint: the slots' seq are the truth)
    128  u64 the reader's index (records consumed)
    136  u64 the reader's release index (slots given back: the writer's free space)
    192  capacity slots of ``slot size`` bytes, each:
         u64 seq, u32 kind, u32 length (payload bytes used), u32 crc32 of the payload area,
         u32 0,
         then the payload

A record is committed when its slot's ``seq`` equals its position + 1; the writer writes the
payload, its CRC and kind first and ``seq`` last, then its index. On x86 stores become visible
in program order; on weakly ordered CPUs (ARM) the reader may see ``seq`` before the payload, so
it also checks the CRC and retries a record whose payload does not match yet instead of reading
it torn. The reader gives a slot back (its index) only after the CRC check of its copy, a
control dependency that keeps the copy before that store on ARM too. A reader that attaches
after the writer died (SIGKILL) therefore drains exactly the records that were committed: a
record cut in the middle fails its seq or CRC and ends the drain.

A reader that keeps what it read (``keep``: the companion, until the run log holds it) gives
slots back later, with :meth:`RingReader.release`: until then the writer does not write over
them, so that whoever finishes its work after it died finds them in the ring.

Shared memory is trusted only when it is private to the run's user
(:mod:`rtloop.system.private`): a ring (and the folder it is in) owned by another user, or
writable by group or others, is refused at open, so that no one else's file becomes the loop's
log or its source of commands.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from pathlib import Path

from rtloop.system.private import open_private

MAGIC = b"RTRING01"
VERSION = 1
_HEADER = struct.Struct("<8sIIQI")
_INDEX = struct.Struct("<Q")
WRITER_OFFSET, READER_OFFSET, RELEASE_OFFSET, SLOTS_OFFSET = 64, 128, 136, 192
_SLOT = struct.Struct("<QIIII")  # seq, kind, length, crc, 0
_SLOT_TAIL = struct.Struct("<IIII")  # what follows seq
SLOT_HEADER = _SLOT.size  # 24
MAX_CAPACITY = 1 << 24
MAX_PAYLOAD = 1 << 16

# Record kinds (the payload's meaning is the caller's).
ROW, EVENT, EVENT_PART, END, CHANGE, STOP = 1, 2, 3, 4, 5, 6


class RingError(Exception):
    """A ring file that is missing, too small, not a ring, or not private to this user."""


def create(path: str | Path, capacity: int, payload_bytes: int) -> None:
    """Create the ring file (zero-filled: tmpfs allocates its pages now, not in a tick)."""
    if not 1 <= capacity <= MAX_CAPACITY or not 8 <= payload_bytes <= MAX_PAYLOAD:
        raise ValueError(f"ring capacity 1..{MAX_CAPACITY} and payload 8..{MAX_PAYLOAD} bytes")
    slot = SLOT_HEADER + (payload_bytes + 7) // 8 * 8
    size = SLOTS_OFFSET + capacity * slot
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, _HEADER.pack(MAGIC, VERSION, slot, capacity, payload_bytes))
        os.ftruncate(fd, size)
        os.pwrite(fd, bytes(size - _HEADER.size), _HEADER.size)
    finally:
        os.close(fd)


class _Ring:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        fd = open_private(self.path, RingError)
        try:
            size = os.fstat(fd).st_size
            if size < SLOTS_OFFSET:
                raise RingError(f"{path}: not a ring (too short)")
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        magic, version, slot, capacity, payload = _HEADER.unpack_from(self._mm, 0)
        if magic != MAGIC or version != VERSION or size != SLOTS_OFFSET + capacity * slot \
                or slot < SLOT_HEADER + payload:
            self._mm.close()
            raise RingError(f"{path}: not an rtloop ring (or another version)")
        self.slot_size, self.capacity, self.payload_bytes = slot, capacity, payload
        # One memoryview per slot's payload, made once: crc32 over it allocates nothing.
        self._payloads = [memoryview(self._mm)[SLOTS_OFFSET + i * slot + SLOT_HEADER:
                                               SLOTS_OFFSET + i * slot + SLOT_HEADER + payload]
                          for i in range(capacity)]

    def _offset(self, position: int) -> int:
        return SLOTS_OFFSET + (position % self.capacity) * self.slot_size

    def close(self) -> None:
        for view in self._payloads:
            view.release()
        self._payloads = []
        self._mm.close()


class RingWriter(_Ring):
    """The producer side: :meth:`try_put` packs one record into the next slot, or says full.

    Its writes are plain memory stores into the mapping: no system call, no lock, no buffer
    allocated per call (``pack`` is a precompiled :class:`struct.Struct`).
    """

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self.position = _INDEX.unpack_from(self._mm, WRITER_OFFSET)[0]
        self._free_until = self.position  # read the reader's index when we get there
        self.full = 0  # refused puts

    def consumed(self) -> int:
        """How many records the reader has taken so far (its index)."""
        return _INDEX.unpack_from(self._mm, READER_OFFSET)[0]

    def released(self) -> int:
        """How many slots the reader has given back (its release index)."""
        return _INDEX.unpack_from(self._mm, RELEASE_OFFSET)[0]

    def has_room(self) -> bool:
        if self.position < self._free_until:
            return True
        self._free_until = _INDEX.unpack_from(self._mm, RELEASE_OFFSET)[0] + self.capacity
        return self.position < self._free_until

    def try_put(self, kind: int, pack: struct.Struct, *values: object) -> bool:
        """Commit one record of ``kind`` whose payload is ``pack.pack(*values)``; False (and
        nothing written) if the ring is full."""
        position = self.position
        if position >= self._free_until and not self.has_room():
            self.full += 1
            return False
        slot = position % self.capacity
        offset = SLOTS_OFFSET + slot * self.slot_size  # _offset(position), once a tick
        mm = self._mm
        payload = self._payloads[slot]
        pack.pack_into(payload, 0, *values)
        _SLOT_TAIL.pack_into(mm, offset + 8, kind, pack.size, zlib.crc32(payload), 0)
        _INDEX.pack_into(mm, offset, position + 1)  # commit: seq last
        self.position = position + 1
        _INDEX.pack_into(mm, WRITER_OFFSET, self.position)
        return True

    def put_bytes(self, kind: int, data: bytes) -> bool:
        """Commit ``data`` (at most one payload) as one record."""
        if len(data) > self.payload_bytes:
            raise ValueError(f"{len(data)} bytes do not fit a {self.payload_bytes}-byte slot")
        return self.try_put(kind, struct.Struct(f"<{len(data)}s"), data)

    def put_message(self, kind: int, data: bytes) -> bool:
        """``data`` of any length as ``EVENT_PART`` records and a last one of ``kind``: all of
        them, or none if they do not fit now (not for the tick: events and the end)."""
        chunk = self.payload_bytes
        parts = [data[i:i + chunk] for i in range(0, len(data), chunk)] or [b""]
        released = _INDEX.unpack_from(self._mm, RELEASE_OFFSET)[0]
        if self.position + len(parts) > released + self.capacity:
            self.full += 1
            return False
        for i, part in enumerate(parts):
            self.put_bytes(kind if i == len(parts) - 1 else EVENT_PART, part)
        return True


class RingReader(_Ring):
    """The consumer side: :meth:`get` returns the next committed record or None; with
    ``keep``, the slots are given back only by :meth:`release`."""

    def __init__(self, path: str | Path, keep: bool = False) -> None:
        super().__init__(path)
        self.position = _INDEX.unpack_from(self._mm, READER_OFFSET)[0]
        self.keep = keep
        self._parts: list[bytes] = []

    def get(self) -> tuple[int, bytes] | None:
        """``(kind, payload bytes)`` of the next committed record, or None if there is none
        (yet). The slot is given back to the writer at once (unless ``keep``)."""
        position = self.position
        offset = self._offset(position)
        seq, kind, length, crc, _ = _SLOT.unpack_from(self._mm, offset)
        if seq != position + 1 or length > self.payload_bytes:
            return None
        view = self._payloads[position % self.capacity]
        payload = bytes(view)
        if zlib.crc32(payload) != crc:
            return None  # not all of it visible yet (or torn by a killed writer)
        payload = payload[:length]
        self.position = position + 1
        _INDEX.pack_into(self._mm, READER_OFFSET, self.position)
        if not self.keep:
            _INDEX.pack_into(self._mm, RELEASE_OFFSET, self.position)
        return kind, payload

    def release(self, position: int) -> None:
        """Give the slots before ``position`` (at most the records read) back to the writer."""
        _INDEX.pack_into(self._mm, RELEASE_OFFSET, min(position, self.position))

    def get_message(self) -> tuple[int, bytes] | None:
        """Like :meth:`get`, with ``EVENT_PART`` records joined to the record that ends them."""
        while (record := self.get()) is not None:
            kind, payload = record
            if kind == EVENT_PART:
                self._parts.append(payload)
                continue
            if self._parts:
                payload, self._parts = b"".join(self._parts) + payload, []
            return kind, payload
        return None

    def pending(self) -> bool:
        """Whether the next record is committed (one slot header read)."""
        position = self.position  # _offset(position) inline: called every tick
        offset = SLOTS_OFFSET + (position % self.capacity) * self.slot_size
        return _INDEX.unpack_from(self._mm, offset)[0] == position + 1
