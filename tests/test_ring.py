"""The ring between the loop and its companion (rtloop/core/ring.py), in one process: its file and
what is refused at creation and at attach, the records in order through many wraps, the
writer's free space as the reader gives slots back, messages of any length all or nothing,
and a record that is not committed, or not whole, never read. (A writer killed mid-stream, in
another process: tests/test_isolation.py.)"""

from __future__ import annotations

import os
import struct

import pytest

from rtloop.core import ring

PAIR = struct.Struct("<2d")


@pytest.fixture
def pair(tmp_path):
    """A writer and a reader of a ring of 4 slots of 16 bytes; both closed afterwards."""
    path = tmp_path / "r"
    ring.create(path, 4, 16)
    writer, reader = ring.RingWriter(path), ring.RingReader(path)
    yield writer, reader
    writer.close()
    reader.close()


@pytest.mark.parametrize(("capacity", "payload"), [
    (0, 16), (ring.MAX_CAPACITY + 1, 16), (4, 7), (4, ring.MAX_PAYLOAD + 1)])
def test_a_ring_beyond_the_bounds_is_refused_and_no_file_is_made(tmp_path, capacity, payload):
    with pytest.raises(ValueError, match="ring capacity"):
        ring.create(tmp_path / "r", capacity, payload)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(("capacity", "payload"), [(1, 8), (3, 13), (5, ring.MAX_PAYLOAD)])
def test_the_file_is_its_header_and_whole_8_byte_aligned_slots(tmp_path, capacity, payload):
    path = tmp_path / "r"
    ring.create(path, capacity, payload)
    slot = ring.SLOT_HEADER + -(-payload // 8) * 8
    assert path.stat().st_size == ring.SLOTS_OFFSET + capacity * slot
    assert path.stat().st_mode & 0o777 == 0o600  # the run's, no one else's
    writer = ring.RingWriter(path)
    assert (writer.slot_size, writer.capacity, writer.payload_bytes) == (slot, capacity, payload)
    assert writer.position == 0 and writer.consumed() == 0
    writer.close()
    with pytest.raises(FileExistsError):  # never two runs on one file
        ring.create(path, capacity, payload)


def test_a_file_that_is_not_a_ring_is_refused_in_one_line(tmp_path):
    path = tmp_path / "r"
    with pytest.raises(ring.RingError, match="r: No such file"):
        ring.RingReader(path)
    path.write_bytes(bytes(ring.SLOTS_OFFSET - 1))
    with pytest.raises(ring.RingError, match="too short"):
        ring.RingReader(path)
    ring.create(tmp_path / "good", 4, 16)
    good = (tmp_path / "good").read_bytes()
    header = ring._HEADER
    damaged = {
        "magic": header.pack(b"RTRING02", ring.VERSION, 40, 4, 16),
        "version": header.pack(ring.MAGIC, ring.VERSION + 1, 40, 4, 16),
        "capacity": header.pack(ring.MAGIC, ring.VERSION, 40, 5, 16),  # the size says 4
        "slot": header.pack(ring.MAGIC, ring.VERSION, 40, 4, 17),  # a payload over its slot
    }
    for head in damaged.values():
        path.write_bytes(head + good[header.size:])
        with pytest.raises(ring.RingError, match="not an rtloop ring"):
            ring.RingWriter(path)
    path.write_bytes(good + bytes(8))  # one slot's worth of bytes too many
    with pytest.raises(ring.RingError, match="not an rtloop ring"):
        ring.RingReader(path)


def test_records_come_out_in_order_through_many_wraps_and_the_reader_frees_slots(pair):
    writer, reader = pair
    assert reader.get() is None and not reader.pending()
    sent = 0
    for round_ in range(10):  # 10 x (fill, drain) of a ring of 4: every slot reused
        while writer.try_put(ring.ROW, PAIR, sent, -sent):
            sent += 1
        assert sent == 4 * (round_ + 1) and writer.full == round_ + 1
        assert reader.pending()
        got = []
        while (record := reader.get()) is not None:
            kind, payload = record
            assert kind == ring.ROW and len(payload) == PAIR.size
            got.append(PAIR.unpack(payload))
        assert got == [(k, -k) for k in range(sent - 4, sent)]
        assert writer.consumed() == reader.position == sent
        assert not reader.pending()


def test_the_writer_sees_room_only_when_the_reader_has_given_a_slot_back(pair):
    writer, reader = pair
    assert all(writer.try_put(ring.ROW, PAIR, k, k) for k in range(4))
    assert not writer.has_room() and not writer.try_put(ring.ROW, PAIR, 9, 9)
    assert reader.get() is not None  # one slot back
    assert writer.has_room() and writer.try_put(ring.ROW, PAIR, 4, 4)
    assert not writer.try_put(ring.ROW, PAIR, 5, 5) and writer.full == 2
    assert [PAIR.unpack(r[1])[0] for r in iter(reader.get, None)] == [1, 2, 3, 4]


def test_a_refused_put_writes_nothing(pair):
    writer, reader = pair
    for k in range(4):
        writer.try_put(ring.ROW, PAIR, k, k)
    before = bytes(writer._mm)
    assert not writer.try_put(ring.EVENT, PAIR, 99, 99)
    assert not writer.put_message(ring.EVENT, b"x")
    assert bytes(writer._mm) == before and writer.position == 4 and writer.full == 2


def test_a_reopened_writer_and_reader_go_on_where_they_were(tmp_path):
    path = tmp_path / "r"
    ring.create(path, 4, 16)
    writer, reader = ring.RingWriter(path), ring.RingReader(path)
    for k in range(3):
        writer.try_put(ring.ROW, PAIR, k, k)
    assert reader.get()[1] == PAIR.pack(0, 0)
    writer.close()
    reader.close()
    writer, reader = ring.RingWriter(path), ring.RingReader(path)
    assert (writer.position, reader.position) == (3, 1)
    assert writer.try_put(ring.ROW, PAIR, 3, 3) and writer.try_put(ring.ROW, PAIR, 4, 4)
    assert not writer.try_put(ring.ROW, PAIR, 5, 5)  # 1..4 unread fill the 4 slots
    assert [PAIR.unpack(r[1])[0] for r in iter(reader.get, None)] == [1, 2, 3, 4]
    writer.close()
    reader.close()


def test_bytes_keep_their_length_and_more_than_a_slot_is_refused(pair):
    writer, reader = pair
    assert writer.put_bytes(ring.EVENT, b"abc") and writer.put_bytes(ring.END, b"")
    assert writer.put_bytes(ring.CHANGE, b"s" * 16)
    assert reader.get() == (ring.EVENT, b"abc")
    assert reader.get() == (ring.END, b"")
    assert reader.get() == (ring.CHANGE, b"s" * 16)
    with pytest.raises(ValueError, match="17 bytes do not fit a 16-byte slot"):
        writer.put_bytes(ring.EVENT, b"s" * 17)
    assert writer.position == 3


@pytest.mark.parametrize("size", [0, 1, 16, 17, 48])
def test_a_message_of_any_length_that_fits_comes_out_whole(pair, size):
    writer, reader = pair
    data = os.urandom(size)
    parts = max(1, -(-size // 16))
    assert writer.put_message(ring.STOP, data) and writer.position == parts
    assert reader.get_message() == (ring.STOP, data)
    assert reader.get_message() is None


def test_a_message_goes_in_all_at_once_or_not_at_all(pair):
    writer, reader = pair
    writer.try_put(ring.ROW, PAIR, 0, 0)
    assert not writer.put_message(ring.EVENT, b"e" * 49)  # 4 parts, 3 slots free
    assert writer.position == 1 and writer.full == 1
    assert writer.put_message(ring.EVENT, b"e" * 48)  # 3 parts: they fit exactly
    assert reader.get_message() == (ring.ROW, PAIR.pack(0, 0))
    assert reader.get_message() == (ring.EVENT, b"e" * 48)


def test_a_message_whose_last_part_is_not_committed_yet_is_not_returned(pair):
    writer, reader = pair
    writer.put_bytes(ring.EVENT_PART, b"a" * 16)
    assert reader.get_message() is None  # the part is taken and kept, the end is missing
    writer.put_bytes(ring.EVENT_PART, b"b" * 16)
    writer.put_bytes(ring.EVENT, b"c")
    assert reader.get_message() == (ring.EVENT, b"a" * 16 + b"b" * 16 + b"c")
    writer.put_bytes(ring.END, b"d")  # the parts kept were used once
    assert reader.get_message() == (ring.END, b"d")


def test_a_slot_whose_seq_length_or_payload_does_not_match_is_not_read(pair):
    writer, reader = pair
    writer.try_put(ring.ROW, PAIR, 1.0, 2.0)
    offset = ring.SLOTS_OFFSET
    slot = bytes(writer._mm[offset:offset + writer.slot_size])
    seq, kind, length, crc, _ = ring._SLOT.unpack_from(slot)
    for damaged in (ring._SLOT.pack(seq + 1, kind, length, crc, 0),  # not this position's
                    ring._SLOT.pack(seq, kind, 17, crc, 0),  # longer than the payload area
                    ring._SLOT.pack(seq, kind, length, crc ^ 1, 0)):  # torn or not yet seen
        writer._mm[offset:offset + ring.SLOT_HEADER] = damaged
        assert reader.get() is None and reader.position == 0 and writer.consumed() == 0
    writer._mm[offset:offset + writer.slot_size] = slot
    assert reader.get() == (ring.ROW, PAIR.pack(1.0, 2.0))


def test_a_keeping_reader_gives_slots_back_only_when_it_releases_them(tmp_path):
    path = tmp_path / "r"
    ring.create(path, 4, 16)
    writer, reader = ring.RingWriter(path), ring.RingReader(path, keep=True)
    try:
        assert all(writer.try_put(ring.ROW, PAIR, k, k) for k in range(4))
        assert [PAIR.unpack(r[1])[0] for r in iter(reader.get, None)] == [0, 1, 2, 3]
        assert writer.consumed() == 4 and writer.released() == 0  # read, still kept
        assert not writer.try_put(ring.ROW, PAIR, 4, 4)
        reader.release(2)  # the first two are in the run log now
        assert writer.released() == 2
        assert writer.try_put(ring.ROW, PAIR, 4, 4) and writer.try_put(ring.ROW, PAIR, 5, 5)
        assert not writer.try_put(ring.ROW, PAIR, 6, 6)
        reader.release(9)  # at most what was read
        assert writer.released() == 4
    finally:
        writer.close()
        reader.close()


def test_pending_tells_a_committed_record_at_any_slot(pair):
    writer, reader = pair
    for k in range(3):
        writer.try_put(ring.ROW, PAIR, k, k)
        assert reader.pending()
        assert reader.get() is not None and not reader.pending()  # slot k + 1 not written yet


def test_closing_twice_is_harmless(tmp_path):
    path = tmp_path / "r"
    ring.create(path, 4, 16)
    reader = ring.RingReader(path)
    reader.close()
    reader.close()
