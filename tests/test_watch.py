"""``rtloop watch``: checks every message, counts drops from seq, survives a publisher that
starts later, stops and restarts, records what it receives as a run log."""

from __future__ import annotations

import os
import subprocess
import time

import msgpack
import pytest
import zmq
from helpers_telemetry import PYTHON, ROOT, make_loop, read_terminal, start_on_a_terminal
from hypothesis import given, settings
from hypothesis import strategies as st

from rtloop.config.schema import TelemetrySettings
from rtloop.runner.runlog import read_log
from rtloop.runner.telemetry import Publisher
from rtloop.tools.watch import MAX_MESSAGE_BYTES, LivePlot, Watcher, WatchState, decode, render

TOPIC = b"rtloop"


def frames(msg, topic=TOPIC):
    return [topic, msgpack.packb(msg)]


def message(seq, decimation=1, **joint):
    j = {"reference": 1.0, "position": 0.5, "error": 0.5, "voltage_command": 3.0,
         "disturbance": 0.0, "voltage_applied": 3.0, "mu1": 1.25, "mu0_1": 1.34}
    j.update(joint)
    return {"t": seq * 0.005, "seq": seq, "layout": 1, "decimation": decimation, "joint1": j}


def test_gaps_in_seq_count_as_dropped_restarts_do_not():
    state = WatchState()
    for seq in (0, 1, 2, 5, 6):
        assert state.feed(frames(message(seq)), TOPIC, 0.0) is not None
    assert (state.received, state.dropped, state.restarts) == (5, 2, 0)
    for seq in (0, 1, 3):  # the publisher restarted: seq went back
        state.feed(frames(message(seq)), TOPIC, 0.0)
    assert (state.received, state.dropped, state.restarts) == (8, 3, 1)
    decimated = WatchState()
    for seq in (0, 10, 20, 40):
        decimated.feed(frames(message(seq, decimation=10)), TOPIC, 0.0)
    assert decimated.dropped == 1
    assert state.feed(frames(message(4), b"rtloop2"), TOPIC, 0.0) is None
    assert (state.other_topics, state.malformed, state.received) == (1, 0, 8)


@pytest.mark.parametrize("bad", [
    [TOPIC],
    [TOPIC, msgpack.packb(message(0)), b"1.0"],
    [b"other", msgpack.packb(message(0))],
    [TOPIC, b"\xc1\xff not msgpack"],
    [TOPIC, msgpack.packb([1, 2, 3])],
    [TOPIC, msgpack.packb({"seq": 1})],
    [TOPIC, msgpack.packb({"t": "1.0", "seq": 1})],
    [TOPIC, msgpack.packb({"t": True, "seq": 1})],
    [TOPIC, msgpack.packb({"t": float("nan"), "seq": 1})],
    [TOPIC, msgpack.packb({"t": 1.0, "seq": -1})],
    [TOPIC, msgpack.packb({"t": 1.0, "seq": 1.5})],
    [TOPIC, msgpack.packb({"t": 1.0, "seq": 1, "decimation": 0})],
    [TOPIC, msgpack.packb({"t": 1.0, "seq": 1, "joint1": {"position": "x"}})],
    [TOPIC, msgpack.packb({"t": 1.0, "seq": 1, "joint1": 3.0})],
    [TOPIC, msgpack.packb({"t": 1.0, "seq": 1, 7: {"a": 1}})],
    [TOPIC, msgpack.packb({"t": 1.0, "seq": 1, "timing": 5})],
    [TOPIC, msgpack.packb(message(0))[:-3]],
])
def test_malformed_messages_are_dropped_and_counted(bad):
    state = WatchState()
    assert state.feed(bad, TOPIC, 0.0) is None
    assert (state.malformed, state.received) == (1, 0)
    assert state.last is None
    assert decode(frames(message(0)), TOPIC) is not None


SCALARS = (st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats()
           | st.text(max_size=8))
DOCUMENTS = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
    st.text(max_size=8) | st.integers(-9, 9), inner, max_size=4), max_leaves=20)
NEAR_MESSAGES = st.fixed_dictionaries(
    {"t": SCALARS, "seq": SCALARS},
    optional={"decimation": SCALARS, "layout": SCALARS, "timing": DOCUMENTS,
              "joint1": st.dictionaries(st.text(max_size=8), SCALARS, max_size=4)})


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=200), max_size=4), DOCUMENTS | NEAR_MESSAGES)
def test_no_input_crashes_the_watcher(raw_frames, obj):
    """Random frames and random msgpack documents: each is counted, valid or malformed, and
    whatever is accepted has the documented shape."""
    state = WatchState()
    for f in (raw_frames, [TOPIC, msgpack.packb(obj)]):
        msg = state.feed(f, TOPIC, 0.0)
        if msg is not None:
            assert isinstance(msg["t"], (int, float)) and isinstance(msg["seq"], int)
            render(state, "x", "rtloop", 0.0)
    assert state.received + state.malformed + state.other_topics == 2


def test_render_shows_joints_saturation_gains_timing_and_status():
    state = WatchState()
    screen = render(state, "ipc://x", "rtloop", now=10.0)
    assert "waiting for a publisher" in screen
    msg = message(42, voltage_command=40.0, voltage_applied=12.0, position=0.75, error=0.25)
    msg["timing"] = {"overruns": 2, "late": {"p99_us": 12.5}}
    state.feed(frames(msg), TOPIC, 10.0)
    screen = render(state, "ipc://x", "rtloop", now=10.1, rate=199.6)
    assert "live" in screen and "seq 42" in screen and "200 msg/s" in screen
    row = next(line for line in screen.splitlines() if line.startswith("joint1"))
    assert row.split() == ["joint1", "+1.0000", "+0.7500", "+0.2500", "+12.00", "SAT"]
    assert "mu1 1.25" in screen and "mu0_1 1.34" in screen
    assert "timing: overruns 2  late/p99_us 12.5" in screen
    state.feed(frames(message(43)), TOPIC, 10.2)
    row = next(line for line in render(state, "x", "t", 10.3).splitlines()
               if line.startswith("joint1"))
    assert "SAT" not in row
    assert "silent for 5 s" in render(state, "x", "t", now=15.2)


def _receive(watcher, count, timeout=30.0):
    deadline = time.monotonic() + timeout
    while watcher.state.received < count and time.monotonic() < deadline:
        watcher.poll(0.1)


def _publish_run(endpoint, duration, context, watcher=None):
    """A lockstep run publishing on ``endpoint`` once a subscriber is there; returns the
    publisher (still open, so nothing queued is lost) and the rows it published. A SUB in
    this thread (``watcher``) is polled meanwhile: ZeroMQ sends its subscription again after
    a reconnection only when the owning thread calls into the socket."""
    loop = make_loop("step.toml", duration)
    rows = []

    class Keep:
        def record(self, row):
            rows.append(list(row))

    publisher = Publisher.for_loop(loop, TelemetrySettings(enabled=True, endpoint=endpoint,
                                                           sndhwm=10_000))
    publisher.bind()
    deadline = time.monotonic() + 30
    while not publisher.wait_for_subscriber(0.01):
        assert time.monotonic() < deadline, "no subscriber"
        if watcher is not None:
            watcher.poll(0.01)
    loop.sinks += [Keep(), publisher]
    loop.run()
    return publisher, rows


def test_publisher_starting_later_stopping_and_restarting(tmp_path):
    """The watcher connects before any publisher exists; a first run publishes, stops; a second
    run on the same endpoint starts from seq 0 (a restart, not drops); a raw socket then sends
    junk (counted) and a valid message. The recording holds exactly what was valid."""
    endpoint = f"ipc://{tmp_path}/w.ipc"
    context = zmq.Context.instance()
    record = tmp_path / "watched.rtlog"
    watcher = Watcher(endpoint, "rtloop", record, context)
    try:
        watcher.poll(0.05)
        assert watcher.state.received == 0  # nobody publishing yet

        first, rows1 = _publish_run(endpoint, 0.25, context, watcher)  # 50 ticks
        _receive(watcher, 50)
        first.close()
        second, rows2 = _publish_run(endpoint, 0.15, context, watcher)  # 30 ticks
        _receive(watcher, 80)
        second.close()
        assert (watcher.state.received, watcher.state.dropped,
                watcher.state.restarts) == (80, 0, 1)

        raw = context.socket(zmq.XPUB)
        raw.bind(endpoint)
        deadline = time.monotonic() + 30
        while not (raw.poll(10) and raw.recv()[:1] == b"\x01"):  # the watcher re-subscribes
            assert time.monotonic() < deadline
            watcher.poll(0.01)
        for junk in ([TOPIC, b"\x92\x01"], [TOPIC], [TOPIC, b"", b""]):
            raw.send_multipart(junk)
        raw.send_multipart(frames(message(30)))
        _receive(watcher, 81)
        raw.close(500)
        assert watcher.state.malformed == 3 and watcher.state.received == 81
    finally:
        watcher.close()
    log = read_log(record)
    assert log.columns[:3] == ["t", "seq", "joint1.reference"]
    assert len(log.data) == 80  # the raw message lacks most columns: not recorded
    published = rows1 + rows2
    for recorded, row in zip(log.data, published):
        assert recorded[0] == row[0]
        assert list(recorded[2:]) == row[1:]
    assert [e["event"] for e in log.events] == ["publisher_restart"]
    assert log.end == {"received": 81, "dropped": 0, "malformed": 3, "restarts": 1,
                       "not_recorded": 1}


def test_oversized_message_is_never_delivered(tmp_path):
    """Beyond MAXMSGSIZE ZeroMQ drops the connection (for good: a protocol error) instead of
    handing the message over; the watcher, silent for a while, connects again and goes on."""
    endpoint = f"ipc://{tmp_path}/big.ipc"
    context = zmq.Context.instance()
    watcher = Watcher(endpoint, "rtloop", None, context)
    watcher.reconnect_after = 1.0  # short for the test, long enough to finish a handshake
    raw = context.socket(zmq.XPUB)
    raw.bind(endpoint)
    try:
        assert watcher._socket.getsockopt(zmq.MAXMSGSIZE) == MAX_MESSAGE_BYTES
        assert raw.poll(30000) and raw.recv()[:1] == b"\x01"
        big = message(0)
        big["joint1"]["padding"] = 0.0
        big["pad"] = {f"k{i}": 1.0 for i in range(MAX_MESSAGE_BYTES // 8)}
        raw.send_multipart(frames(big))
        # the connection is dropped and made again: the subscription arrives once more
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            watcher.poll(0.05)
            if raw.poll(0) and raw.recv()[:1] == b"\x01":
                break
        else:
            pytest.fail("the watcher did not reconnect")
        raw.send_multipart(frames(message(1)))
        _receive(watcher, 1)
        assert watcher.state.received == 1 and watcher.state.last["seq"] == 1
        assert watcher.state.malformed == 0 and watcher.reconnects >= 1
    finally:
        raw.close(0)
        watcher.close()


def test_live_plot_follows_the_messages():
    import matplotlib

    matplotlib.use("Agg")
    plot = LivePlot(window=10.0)
    for seq in range(100):
        plot.add(message(seq, position=seq * 0.01))
    assert plot.draw()
    top, bottom = plot.axes["joint1"]
    assert top.get_title() == "joint1: position (rad)"
    assert bottom.get_title() == "joint1: applied voltage (V)"
    x, y = plot.lines["joint1", "position"].get_data()
    assert len(x) == 100 and y[-1] == pytest.approx(0.99)
    plot.add(message(0))  # a new run: the window starts again
    plot.draw()
    assert len(plot.lines["joint1", "position"].get_data()[0]) == 1
    plot.plt.close(plot.figure)
    assert not plot.draw()  # the window was closed


def test_rtloop_watch_command_records_and_exits(tmp_path):
    endpoint = f"ipc://{tmp_path}/cli.ipc"
    record = tmp_path / "cli.rtlog"
    proc = subprocess.Popen([PYTHON, "-m", "rtloop", "watch", endpoint, "--count", "40",
                             "--record", str(record)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        publisher, rows = _publish_run(endpoint, 0.2, zmq.Context.instance())  # 40 ticks
        out, err = proc.communicate(timeout=60)
        publisher.close()
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "rtloop watch: received 40, dropped 0, malformed 0, restarts 0" in out
    assert "\x1b[" not in out  # not a terminal: plain lines
    log = read_log(record)
    assert len(log.data) == 40 and list(log.column("seq")) == list(range(40))


def test_watch_plot_without_a_display_exits_2(tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")
    done = subprocess.run([PYTHON, "-m", "rtloop", "watch", f"ipc://{tmp_path}/p.ipc",
                           "--plot"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2
    assert "--plot needs a display" in done.stderr and "Traceback" not in done.stderr


def test_watch_bad_endpoint_and_existing_record_exit_2(tmp_path):
    done = subprocess.run([PYTHON, "-m", "rtloop", "watch", "nonsense://x"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "argument endpoint: must be tcp://HOST:PORT or ipc://PATH " \
        "(got 'nonsense://x')" in done.stderr and "Traceback" not in done.stderr
    existing = tmp_path / "x.rtlog"
    existing.write_text("keep me")
    done = subprocess.run([PYTHON, "-m", "rtloop", "watch", "--record", str(existing)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and existing.read_text() == "keep me"


def test_on_a_terminal_the_view_is_redrawn_in_place(tmp_path):
    endpoint = f"ipc://{tmp_path}/tty.ipc"
    proc, master = start_on_a_terminal([PYTHON, "-m", "rtloop", "watch", endpoint,
                                        "--count", "40"])
    try:
        publisher, _ = _publish_run(endpoint, 0.2, zmq.Context.instance())
        text = read_terminal(master)
        assert proc.wait(timeout=60) == 0
        publisher.close()
    finally:
        proc.kill()
    assert "\x1b[H\x1b[J" in text  # cleared and redrawn, not scrolled
    assert "rtloop watch  " + endpoint in text and "joint1" in text
    assert "received 40, dropped 0, malformed 0, restarts 0" in text
