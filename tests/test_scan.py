"""The realtime card's scans over shm (``scan`` request, the link's scan mailbox, the driver's
read without a request), and how each way a scan can be missing, late, torn or false ends.

- the mailbox: the newest scan at or after a time, nothing older; a torn or over-long one is
  never taken; a reader waiting for one is woken by it; a link of another version is refused;
- the card: ``scan`` is for a realtime card over shm only, its channel list is checked like an
  ``io`` read's, a reset and the ``silence`` fault stop the publishing;
- the driver: a read is the newest scan (no request), one acquired after the last write took
  effect; a card that stops publishing but answers is asked by an exchange (counted in
  ``late_scans``); one that answers nothing ends the read as an exchange does; a malformed scan
  is a malformed reply (exit 3); a server that refuses ``scan``, or ``scan = false``, is read
  by exchange every tick.
"""

from __future__ import annotations

import struct
import threading
import time

import msgpack
import pytest
from test_emulator_link import ServerThread
from test_posted_write import PausableServer
from test_shm_wakeup import record_futex

from drivers import make_driver
from rtloop.errors import DriverError
from rtloop.wire import shm
from rtloop.wire.daq import SUBDEV_AI

# realtime cards served in a thread, on the wall clock
pytestmark = pytest.mark.realtime

# ---------------------------------------------------------------------------- the mailbox


def test_a_reader_gets_the_newest_scan_at_or_after_a_time_and_nothing_older(shm_name):
    server, client = shm.ShmServer(f"shm://{shm_name}", 1024), shm.ShmClient(f"shm://{shm_name}")
    try:
        assert client.scan(0, 0.0) is None  # none published yet
        server.publish_scan(1_000, b"first")
        assert client.scan(0, 0.0) == (1_000, b"first")
        assert client.scan(1_000, 0.0) == (1_000, b"first")  # at the time: taken
        assert client.scan(1_001, 0.0) is None  # older than asked: not taken
        server.publish_scan(2_000, b"second")
        assert client.scan(1_001, 0.0) == (2_000, b"second")
        assert client.scan(0, 0.0) == (2_000, b"second")  # always the newest, read again
        assert client.post(b"request") and server.receive(1.0) == b"request"  # its own box
    finally:
        client.close()
        server.close()


def test_a_reader_waiting_for_a_scan_is_woken_by_it(shm_name):
    server, client = shm.ShmServer(f"shm://{shm_name}", 1024), shm.ShmClient(f"shm://{shm_name}")
    publisher = threading.Timer(0.05, server.publish_scan, (5_000, b"late"))
    publisher.start()
    try:
        assert client.scan(5_000, 30.0) == (5_000, b"late")
    finally:
        publisher.join()
        client.close()
        server.close()


@pytest.mark.parametrize("damage", ["crc", "length"])
def test_a_torn_or_over_long_scan_is_never_taken(shm_name, damage):
    server, client = shm.ShmServer(f"shm://{shm_name}", 64), shm.ShmClient(f"shm://{shm_name}")
    try:
        server.publish_scan(7_000, b"whole")
        mm = server._boxes._mm
        length, crc = struct.unpack_from("<II", mm, shm.SCAN_BOX + 16)
        if damage == "crc":
            struct.pack_into("<II", mm, shm.SCAN_BOX + 16, length, crc ^ 1)
        else:
            struct.pack_into("<II", mm, shm.SCAN_BOX + 16, 65, crc)  # beyond the capacity
        assert client.scan(0, 0.0) is None
        assert client.scan(0, 0.02) is None  # waited: still never taken
        server.publish_scan(8_000, b"again")
        assert client.scan(0, 0.0) == (8_000, b"again")
    finally:
        client.close()
        server.close()


def test_a_link_file_of_the_first_version_is_not_mapped(shm_name):
    path = shm.path_of(shm_name)
    path.write_bytes(struct.pack("<8sII", shm.MAGIC, 1, 64).ljust(shm.PAYLOAD + 3 * 64, b"\0"))
    client = shm.ShmClient(f"shm://{shm_name}")
    assert not client.post(b"x") and client.scan(0, 0.0) is None


# ---------------------------------------------------------------------------- the card


@pytest.fixture
def served(shm_name):
    s = PausableServer(f"shm://{shm_name}", "realtime")
    yield s
    s.close()


def _request(server, message):
    return msgpack.unpackb(server.reply(msgpack.packb(message)))


@pytest.mark.parametrize("read, error", [
    ("all", "read must be an array"),
    ([[0, 0]], "each item must be [3 integers]"),
    ([[0, 0, True]], "each item must be [3 integers]"),
    ([[0, 99, 0]], "no A/D channel 99"),
    ([[0, 0, 9]], "no A/D range 9"),
    ([[1, 0, 0]], "subdevice 1 cannot be read"),
    ([[0, 0, 0]] * 65, "at most 64 channels"),
])
def test_a_scan_list_is_checked_as_an_io_read_is(served, read, error):
    served.pause()
    reply = _request(served.server, {"op": "scan", "read": read})
    assert reply["ok"] is False and error in reply["error"]
    assert served.server._scan == []  # nothing scanned


def test_scan_is_for_a_realtime_card_over_shm_only(tmp_path, shm_name):
    for endpoint, clock in ((f"shm://{shm_name}-l", "lockstep"),
                            (f"ipc://{tmp_path}/rt", "realtime")):
        s = ServerThread(endpoint, clock)
        try:
            reply = _request(s.server, {"op": "scan", "read": [[SUBDEV_AI, 0, 0]]})
            assert reply["ok"] is False and "realtime card over the shm:// link" in reply["error"]
        finally:
            s.close()


def test_a_reset_or_the_silence_fault_stops_the_publishing(served):
    client = shm.ShmClient(served.server.endpoint)
    served.pause()
    assert _request(served.server, {"op": "scan", "read": [[SUBDEV_AI, 0, 0]]})["ok"] is True
    acquired, data = client.scan(0, 0.0)  # the first one at once
    scan = msgpack.unpackb(data)
    assert scan["boot"] == served.server.boot and scan["read"] == [served.card.read(0, 0, 0)]
    served.resume()
    assert client.scan(acquired + 1, 30.0) is not None  # acquired on its own clock
    served.pause()
    _request(served.server, {"op": "reset"})
    served.resume()
    time.sleep(0.02)  # several physics steps of serving
    assert client.scan(time.monotonic_ns(), 0.05) is None  # after a reset: none
    served.pause()
    _request(served.server, {"op": "scan", "read": [[SUBDEV_AI, 0, 0]]})
    _request(served.server, {"op": "fault", "action": "silence"})
    served.resume()
    time.sleep(0.02)
    assert client.scan(time.monotonic_ns(), 0.05) is None  # silenced: none
    client.close()


# ---------------------------------------------------------------------------- the driver


def test_a_read_is_the_newest_scan_and_no_request(served):
    driver = served.open_driver()
    try:
        assert driver._scanning
        counters = served.server.counters
        before = counters["requests"]
        served.pause()
        served.card.inject("freeze", SUBDEV_AI, 0)  # the pot's code now fixed: the scan's too
        frozen = served.card.read(SUBDEV_AI, 0, 0)
        served.resume()
        driver.write([0.0])  # the amplifier on; the next read sees it
        samples = [driver.read() for _ in range(5)]
        assert counters["requests"] == before + 1  # the write; the five reads were scans
        assert all(s.raw[0] == frozen and s.raw[-1] == 1 for s in samples)
        assert driver.counters() == {"scan_reads": 5, "late_scans": 0}
    finally:
        driver.safe_stop()
        driver.close()


def test_a_card_that_stops_publishing_but_answers_is_asked(served):
    driver = served.open_driver()
    try:
        served.server._scan = []  # as if its acquisition stopped: requests are still answered
        before = served.server.counters["requests"]
        time.sleep(0.01)  # the newest scan is now older than scan_age
        sample = driver.read()
        assert driver.counters() == {"scan_reads": 0, "late_scans": 1}
        assert served.server.counters["requests"] == before + 1
        assert len(sample.raw) == 3
    finally:
        driver.safe_stop()
        driver.close()


def test_a_card_that_answers_nothing_ends_the_read_as_an_exchange_does(served):
    # 0.2 s per attempt: see test_posted_write
    driver = served.open_driver("driver.daq.timeout=0.2", "driver.daq.retries=1")
    served.pause()
    time.sleep(0.01)  # the newest scan is now older than scan_age
    with pytest.raises(DriverError, match="did not answer the read request within 2 x 200 ms"):
        driver.read()
    assert driver.late_scans == 1
    served.resume()
    driver.safe_stop()
    assert served.card.motor == [0.0]
    driver.close()


def test_a_malformed_scan_is_a_malformed_reply(served):
    driver = served.open_driver()
    served.pause()
    served.server.link.server.publish_scan(time.monotonic_ns(), b"\xc1")  # never valid msgpack
    with pytest.raises(DriverError, match="malformed reply"):
        driver.read()
    served.resume()
    driver.close()


def test_a_scan_of_another_process_is_refused_as_a_restart(served):
    driver = served.open_driver()
    served.pause()
    false = {"ok": True, "boot": served.server.boot + 1, "seq": 10**6, "time_ns": 10**12,
             "read": [1, 1, 1], "service": "rtloop-emulator"}
    served.server.link.server.publish_scan(time.monotonic_ns(), msgpack.packb(false))
    with pytest.raises(DriverError, match="restarted during the run"):
        driver.read()
    served.resume()
    driver.close()


@pytest.mark.parametrize("how", ["scan = false", "refused"])
def test_without_scans_every_read_is_an_exchange(served, how):
    if how == "refused":  # a server of the protocol that has no scans
        del served.server._ops["scan"]
    driver = served.open_driver(*(["driver.daq.scan=false"] if how == "scan = false" else []))
    try:
        assert not driver._scanning and driver.counters() == {}
        before = served.server.counters["requests"]
        for _ in range(3):
            driver.read()
        assert served.server.counters["requests"] == before + 3
    finally:
        driver.safe_stop()
        driver.close()


def test_a_write_publishes_a_scan_that_shows_it_at_once(served):
    client = shm.ShmClient(served.server.endpoint)
    served.pause()
    scan = [[SUBDEV_AI, 0, 0], [2, served.card.params.ready_bit, 0]]
    assert _request(served.server, {"op": "scan", "read": scan})["ok"] is True
    before = msgpack.unpackb(client.scan(0, 0.0)[1])
    assert before["read"][1] == 0 and before["seq"] == 0  # the amplifier off
    reply = _request(served.server, {"op": "io", "seq": 41, "write": [
        [3, served.card.params.enable_bit, 1]]})
    assert reply["ok"] is True
    after = msgpack.unpackb(client.scan(0, 0.0)[1])  # no physics step has passed: the write's
    assert after["seq"] == 41 and after["read"][1] == 1 and after["time_ns"] == before["time_ns"]
    client.close()


def test_a_scanning_drivers_write_wakes_nobody(served, monkeypatch):
    """The card polls at every physics step: the write rings no futex (on another CPU, an
    interrupt there and back), and is still carried out and answered."""
    driver = served.open_driver()
    try:
        wakes = record_futex(monkeypatch, shm._FUTEX_WAKE)
        driver.write([3.0])
        assert wakes == []
        sample = driver.read()  # the write's reply, then a scan after it
        assert served.card.motor == [pytest.approx(3.0, abs=0.01)] and sample.raw[-1] == 1
    finally:
        driver.safe_stop()
        driver.close()


def test_a_realtime_run_s_summary_counts_its_reads_from_scans(served, capsys):
    """Every tick's read is counted once: from a scan, or asked for; both in the summary's
    ``driver`` map and in its line at the end of the run."""
    from rtloop.core.clock import make_clock
    from rtloop.core.loop import Loop
    from rtloop.tools.cli import _print_summary

    config = served.config("run.duration=0.1", "run.realtime.priority=0",
                           "run.realtime.mlockall=false")
    loop = Loop(config, make_driver(config), make_clock("realtime", config.run.period,
                                                        config.run.realtime))
    result = loop.run()
    counts = result.summary["driver"]
    assert counts["scan_reads"] + counts["late_scans"] == result.ticks_run > 0
    _print_summary(result.summary, None)
    assert f"card: {counts['scan_reads']} reads from its scans" in capsys.readouterr().out
