"""The ZeroMQ publisher: layout, PlotJuggler's rules, no loss when queues fit, loss only at the
subscriber when it is slow (never in the run log), a run log that survives kill -9."""

from __future__ import annotations

import json
import signal
import subprocess
import textwrap
import time

import msgpack
import numpy as np
import pytest
import zmq
from helpers_telemetry import CONFIGS, PYTHON, ROOT, make_loop, on_a_terminal, run_cli

from rtloop.config.schema import TelemetrySettings, load_config
from rtloop.errors import ConfigError
from rtloop.runner.runlog import read_log
from rtloop.runner.telemetry import LAYOUT_VERSION, Publisher, loopback_warning, numbers_only
from runs import OFFLINE, OFFLINE_ARGS

# A subscriber that knows nothing of rtloop: pyzmq and msgpack only. It reports, per message,
# the frames, the key and value types (for PlotJuggler's rules) and the map flattened with "/"
# the way PlotJuggler's msgpack parser names series.
CLIENT = textwrap.dedent("""
    import json, sys
    import msgpack, zmq
    endpoint, topic, count, out = sys.argv[1], sys.argv[2].encode(), int(sys.argv[3]), sys.argv[4]
    sub = zmq.Context().socket(zmq.SUB)
    sub.setsockopt(zmq.RCVHWM, 100000)
    sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(endpoint)
    def walk(m, prefix, keys, values, flat):
        for k, v in m.items():
            keys.add(type(k).__name__)
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}/", keys, values, flat)
            else:
                values.add(type(v).__name__)
                flat[f"{prefix}{k}"] = v
    with open(out, "w") as f:
        for _ in range(count):
            if not sub.poll(60000):
                break
            frames = sub.recv_multipart()
            m = msgpack.unpackb(frames[-1], raw=False, strict_map_key=False)
            keys, values, flat = set(), set(), {}
            walk(m, "", keys, values, flat)
            f.write(json.dumps({"nframes": len(frames), "topic": frames[0].decode(),
                                "top": list(m), "keys": sorted(keys),
                                "values": sorted(values), "flat": flat}) + "\\n")
""")


def test_a_plain_msgpack_client_receives_every_tick_in_order(tmp_path):
    """Every tick of a lockstep run reaches a separate process that uses only pyzmq and
    msgpack, in order, with PlotJuggler's rules (two frames, str keys, numbers only, top-level
    t) and the same values as the run log. No loss is possible: the queues hold the whole run
    (sndhwm and the client's rcvhwm >= ticks) and the publisher waits for the subscription."""
    loop = make_loop("step.toml", 1.0)
    ticks = loop.config.run.ticks
    rows = []

    class Keep:
        def record(self, row):
            rows.append(list(row))

    publisher = Publisher.for_loop(loop, TelemetrySettings(
        enabled=True, endpoint="tcp://127.0.0.1:*", topic="rig", sndhwm=10 * ticks))
    endpoint = publisher.bind()
    assert endpoint.startswith("tcp://127.0.0.1:")
    out = tmp_path / "received.jsonl"
    client = subprocess.Popen([PYTHON, "-c", CLIENT, endpoint, "rig", str(ticks), str(out)])
    try:
        assert publisher.wait_for_subscriber(30.0)
        loop.sinks += [Keep(), publisher]
        result = loop.run()
        assert result.ticks == ticks
        assert client.wait(timeout=60) == 0
    finally:
        client.kill()
        publisher.close()
    messages = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(messages) == ticks
    assert [m["flat"]["seq"] for m in messages] == list(range(ticks))
    for m, row in zip(messages, rows):
        assert m["nframes"] == 2 and m["topic"] == "rig"
        assert m["keys"] == ["str"]
        assert set(m["values"]) <= {"int", "float"}
        assert m["top"][:2] == ["t", "seq"]
        flat = m["flat"]
        assert flat["layout"] == LAYOUT_VERSION and flat["decimation"] == 1
        expected = {"t": row[0]}
        expected.update({c.replace(".", "/"): v for c, v in zip(loop.columns[1:], row[1:])})
        assert {k: flat[k] for k in expected} == expected
        timing = {k for k in flat if k.startswith("timing/")}  # the loop's live statistics
        assert set(flat) == set(expected) | {"seq", "layout", "decimation", "stamp",
                                             "run_start"} | timing
        assert flat["stamp"] == flat["run_start"] + flat["t"]  # on the wall clock, across runs
    assert "joint1/position" in messages[0]["flat"] and "joint1/mu0_2" in messages[0]["flat"]
    # about ten times a second: every 20th tick at 5 ms
    with_timing = [m["flat"]["seq"] for m in messages if "timing/overruns" in m["flat"]]
    assert with_timing[:3] == [0, 20, 40] and "timing/lateness_p99_us" in messages[0]["flat"]


def test_decimation_publishes_every_nth_tick():
    loop = make_loop("step.toml", 0.5)
    settings = TelemetrySettings(enabled=True, endpoint="tcp://127.0.0.1:*", decimation=7,
                                 sndhwm=1000)
    publisher = Publisher.for_loop(loop, settings)
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"rtloop")
    sub.connect(publisher.bind())
    try:
        assert publisher.wait_for_subscriber(30.0)
        loop.sinks.append(publisher)
        loop.run()
        expected = list(range(0, loop.config.run.ticks, 7))
        got = []
        while len(got) < len(expected) and sub.poll(30000):
            got.append(msgpack.unpackb(sub.recv_multipart()[1]))
    finally:
        publisher.close()
        sub.close(0)
    assert [m["seq"] for m in got] == expected
    assert [m["t"] for m in got] == [k * loop.period for k in expected]
    assert all(m["decimation"] == 7 for m in got)
    assert publisher.sent == len(expected) and publisher.ticks == loop.config.run.ticks


def test_a_slow_subscriber_loses_messages_the_run_log_keeps_every_tick(tmp_path):
    """A subscriber that reads nothing until the run is over gets only what the small queues
    held; the run log, fed by its own queue, has every tick. What the subscriber did get is in
    order and equal to the log's rows at those seq numbers."""
    endpoint = f"ipc://{tmp_path}/tl.ipc"
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.RCVHWM, 5)
    sub.setsockopt(zmq.RCVBUF, 4096)
    sub.setsockopt(zmq.SUBSCRIBE, b"rtloop")
    sub.connect(endpoint)
    log = tmp_path / "run.rtlog"
    try:
        code = run_cli("run", CONFIGS / "step.toml", "--log", log, "--telemetry", endpoint,
                       "--set", "telemetry.sndhwm=5", "--set", "telemetry.wait_for_subscriber=30")
        assert code == 0
        received = []
        while sub.poll(1000):
            received.append(msgpack.unpackb(sub.recv_multipart()[1]))
    finally:
        sub.close(0)
    run = read_log(log)
    ticks = 4000
    assert len(run.data) == ticks and not run.truncated
    assert 0 < len(received) < ticks // 4  # it lost messages, and a lot of them
    seqs = [m["seq"] for m in received]
    assert seqs == sorted(set(seqs))
    position = run.column("joint1.position")
    for m in received:
        assert m["joint1"]["position"] == position[m["seq"]]
        assert m["t"] == run.data[m["seq"], 0]


@pytest.mark.realtime
def test_kill_9_of_a_running_run_leaves_a_readable_log(tmp_path):
    """A realtime run (telemetry on) killed with SIGKILL mid-run: the log reads back to its
    last whole tick, with consecutive ticks from 0, closed by the companion (loop_lost)."""
    log = tmp_path / "killed.rtlog"
    proc = subprocess.Popen(
        [PYTHON, "-m", "rtloop", "run", str(CONFIGS / "step.toml"), *OFFLINE_ARGS,
         "--clock", "realtime", "--set", "run.overrun.policy=catch_up",  # no gaps in t
         "--duration", "60", "--log", str(log), "--telemetry", f"ipc://{tmp_path}/k.ipc"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        rows = 0
        while rows < 100 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
            if log.exists():
                try:
                    rows = len(read_log(log).data)
                except Exception:  # noqa: BLE001 - the header may not be there yet
                    rows = 0
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        proc.kill()
    # The loop's process wrote no summary; the companion, which outlives it, drains the ring
    # and closes the log saying so (before the process split the log was cut: truncated).
    deadline = time.monotonic() + 30
    while (run := read_log(log)).end is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert run.end is not None and run.end["exit_reason"] == "loop_lost"
    n = len(run.data)
    assert n >= 100
    np.testing.assert_array_equal(run.column("t"), np.arange(n) * 0.005)
    assert np.all(np.isfinite(run.data))


class CountingTiming:
    """The loop's real timing statistics, counting the calls of live() and adding values
    PlotJuggler cannot take (a nested map, a bool, a string), which must be cleaned."""

    def __init__(self, timing):
        self.timing, self.calls = timing, 0

    def __getattr__(self, name):
        return getattr(self.timing, name)

    def live(self):
        self.calls += 1
        return {**self.timing.live(), "late": {"p99_us": 12.5}, "tripped": False,
                "name": "not a number"}


def test_timing_statistics_ride_along_ten_times_a_second():
    loop = make_loop("step.toml", 1.0)
    loop.timing = CountingTiming(loop.timing)  # looked up when needed, as the loop's own
    publisher = Publisher.for_loop(loop, TelemetrySettings(
        enabled=True, endpoint="tcp://127.0.0.1:*", sndhwm=1000))
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"rtloop")
    sub.connect(publisher.bind())
    try:
        assert publisher.wait_for_subscriber(30.0)
        loop.sinks.append(publisher)
        loop.run()
        decoded = []
        while len(decoded) < 200 and sub.poll(30000):
            decoded.append(msgpack.unpackb(sub.recv_multipart()[1]))
    finally:
        publisher.close()
        sub.close(0)
    with_timing = [m["seq"] for m in decoded if "timing" in m]
    assert with_timing == list(range(0, 200, 20))  # 10 Hz at a 5 ms period
    first = decoded[0]["timing"]
    assert first["overruns"] == 0 and first["late"] == {"p99_us": 12.5} and first["tripped"] == 0
    assert "name" not in first and "lateness_p99_us" in first
    assert loop.timing.calls == 10


def test_numbers_only_keeps_plotjuggler_happy():
    assert numbers_only({1: 2.5, "a": True, "b": "x", "c": [1], "d": {"e": np.float64(1.5)},
                         "n": np.int64(7)}) == {"1": 2.5, "a": 1, "d": {"e": 1.5}, "n": 7}
    assert type(numbers_only({"e": np.float64(1.5)})["e"]) is float
    assert type(numbers_only({"n": np.int64(7)})["n"]) is int
    assert msgpack.unpackb(msgpack.packb(numbers_only({"n": np.uint8(3), "f": np.float32(2)})))\
        == {"n": 3, "f": 2.0}


def test_record_never_blocks_or_raises_without_subscribers():
    loop = make_loop("step.toml", 0.1)
    publisher = Publisher.for_loop(loop, TelemetrySettings(
        enabled=True, endpoint="tcp://127.0.0.1:*", sndhwm=1))
    publisher.bind()
    try:
        row = [0.0] * len(loop.columns)
        for _ in range(20000):
            publisher.record(row)
    finally:
        publisher.close()
    assert publisher.ticks == 20000 and publisher.sent + publisher.dropped == 20000
    publisher.bind()
    try:
        publisher.record([0.0, "not a number"] + row[2:])  # packs, but is counted as sent
        publisher.record([0.0, object()] + row[2:])  # cannot pack: counted, not raised
    finally:
        publisher.close()
    assert publisher.ticks == 20002 and publisher.dropped == 1
    Publisher.for_loop(loop, TelemetrySettings(enabled=True)).record(row)  # unbound: no-op


@pytest.mark.parametrize("endpoint, warns", [
    ("tcp://127.0.0.1:9872", False), ("tcp://127.0.0.2:1", False), ("tcp://localhost:1", False),
    ("tcp://[::1]:1", False), ("ipc:///tmp/x", False), ("tcp://0.0.0.0:9872", True),
    ("tcp://*:9872", True), ("tcp://192.168.1.2:9", True), ("tcp://eth0:9", True)])
def test_loopback_warning(endpoint, warns):
    assert (loopback_warning(endpoint) is not None) == warns


def test_non_loopback_endpoint_warns_on_the_command_line(tmp_path, capsys):
    code = run_cli("run", CONFIGS / "step.toml", "--duration", "0.05", "--no-log",
                   "--telemetry", "tcp://0.0.0.0:*")
    assert code == 0
    assert "reachable from beyond this machine" in capsys.readouterr().err


def test_telemetry_table_is_validated(tmp_path):
    cfg = load_config(CONFIGS / "step.toml", [*OFFLINE,
                                              "telemetry.enabled=true", "telemetry.decimation=4",
                                              'telemetry.endpoint="ipc:///tmp/a"'])
    assert cfg.telemetry == TelemetrySettings(True, "ipc:///tmp/a", "rtloop", 4, 1000, 0.0)
    assert load_config(CONFIGS / "step.toml").telemetry.enabled is True  # the mission
    assert load_config(CONFIGS / "step.toml", OFFLINE).telemetry.enabled is False
    for override, key in (('telemetry.endpoint="udp://x:1"', "telemetry.endpoint"),
                          ("telemetry.decimation=0", "telemetry.decimation"),
                          ("telemetry.sndhwm=1.5", "telemetry.sndhwm"),
                          ("telemetry.enabled=1", "telemetry.enabled"),
                          ("telemetry.endpiont=1", "telemetry.endpiont")):
        with pytest.raises(ConfigError) as err:
            load_config(CONFIGS / "step.toml", [*OFFLINE, override])
        assert err.value.key == key


def test_bad_telemetry_config_exits_2_and_a_busy_endpoint_exits_9(tmp_path, capsys):
    """A busy endpoint is not a config error: its own exit code (9), one line, before
    the run starts (no log)."""
    assert run_cli("run", CONFIGS / "step.toml", "--set", "telemetry.decimation=-1") == 2
    assert "telemetry.decimation" in capsys.readouterr().err
    busy = zmq.Context.instance().socket(zmq.PUB)
    busy.bind("tcp://127.0.0.1:*")
    try:
        endpoint = busy.getsockopt_string(zmq.LAST_ENDPOINT)
        log = tmp_path / "never.rtlog"
        assert run_cli("run", CONFIGS / "step.toml", "--log", log, "--telemetry", endpoint) == 9
        err = capsys.readouterr().err
        assert "cannot bind the telemetry endpoint" in err and len(err.splitlines()) == 1
        assert not log.exists()
    finally:
        busy.close(0)


def test_progress_line_on_a_terminal_only(tmp_path):
    """On a pseudo-terminal `rtloop run` shows the progress line (time, error, voltage with the
    saturation marker), ending with the last state; through a pipe it does not."""
    args = [PYTHON, "-m", "rtloop", "run", str(CONFIGS / "step.toml"), *OFFLINE_ARGS,
            "--no-log",
            "--duration", "2"]
    code, text = on_a_terminal(args, timeout=60)
    assert code == 0
    assert "\r" in text
    last = [line for line in text.replace("\r", "\n").splitlines() if line.startswith("t ")][-1]
    assert "t    1.995 / 2.000 s" in last and "joint1 e" in last and " V" in last
    piped = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert piped.returncode == 0 and "\r" not in piped.stdout
    assert piped.stdout.startswith("driver inprocess")  # the summary names what ran first
    assert piped.stdout.splitlines()[1].startswith("completed")


def test_progress_marks_saturation():
    from rtloop.runner.progress import Progress

    loop = make_loop("step.toml", 0.1)
    p = Progress(loop.columns, None, 20.0)
    row = dict.fromkeys(loop.columns, 0.0)
    row.update({"t": 1.5, "joint1.error": 0.25, "joint1.voltage_command": 40.0,
                "joint1.disturbance": 0.0, "joint1.voltage_applied": 12.0})
    line = p.line([row[c] for c in loop.columns])
    assert line.startswith("t    1.500 / 20.000 s") and "e +0.2500 rad V +12.00 V SAT" in line
    row["joint1.voltage_command"] = 3.0
    row["joint1.voltage_applied"] = 3.0
    assert "SAT" not in p.line([row[c] for c in loop.columns])
    for tick in (10, 20, 30):  # the loop's own statistics, told of three overruns
        loop.timing.overran(tick, 1)
    assert "overruns 3" in Progress(loop.columns, None, 20.0, loop.timing).line(
        [row[c] for c in loop.columns])


def test_curve_telemetry_reaches_only_allowed_subscribers(tmp_path):
    import zmq

    from rtloop.config.schema import TelemetrySettings
    from rtloop.system.security import CurveClient, CurveServer, generate_keys, secure_client

    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    server_public, server_secret = generate_keys(keys, "robot")
    viewer_public, viewer_secret = generate_keys(keys, "viewer")
    _, stranger_secret = generate_keys(keys, "stranger")
    allowed.mkdir()
    (allowed / "viewer.key").write_bytes(viewer_public.read_bytes())
    settings = TelemetrySettings(enabled=True, endpoint="tcp://127.0.0.1:0",
                                 curve=CurveServer(str(server_secret), str(allowed)))
    publisher = Publisher(["t", "j.position"], settings)
    endpoint = publisher.bind()
    assert loopback_warning("tcp://0.0.0.0:9872", curve=True) is None
    ctx = zmq.Context.instance()
    subs = {}
    for name, secret in (("viewer", viewer_secret), ("stranger", stranger_secret),
                         ("plain", None)):
        sock = ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        if secret is not None:
            secure_client(sock, CurveClient(str(secret), str(server_public)))
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        sock.connect(endpoint)
        subs[name] = sock
    try:
        assert publisher.wait_for_subscriber(5.0)  # the allowed viewer's subscription
        for k in range(50):
            publisher.record([k * 0.005, 0.1 * k])
        got = subs["viewer"].poll(2000)
        assert got and subs["viewer"].recv_multipart()[0] == b"rtloop"
        assert not subs["stranger"].poll(200) and not subs["plain"].poll(200)
    finally:
        for sock in subs.values():
            sock.close()
        publisher.close()
