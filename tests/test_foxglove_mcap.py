"""Foxglove after the run (``rtloop export --mcap``, read back with the ``mcap`` reader) and live
(``rtloop watch --foxglove``, received by a plain ``websockets`` client speaking the Foxglove
WebSocket protocol). The test extra installs both, so these never skip."""

from __future__ import annotations

import json
import math
import signal
import struct
import subprocess
import time

import pytest
from helpers_telemetry import CONFIGS, PYTHON, ROOT, run_cli
from mcap.reader import make_reader
from websockets.sync.client import connect

from rtloop.runner.runlog import read_log
from rtloop.tools.foxglove import parse_url
from rtloop.tools.mcap_export import EVENTS_TOPIC, nanoseconds
from runs import OFFLINE_ARGS

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk's server accepts (not the older .websocket.v1)


def _read_mcap(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(channel.topic, message.log_time, json.loads(message.data))
                    for _, channel, message in reader.iter_messages(log_time_order=False)]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return summary, messages, metadata


@pytest.mark.parametrize("config, duration", [("step.toml", "2"), ("two_link.toml", "0.5")])
def test_mcap_export_holds_every_tick_every_column_at_the_tick_s_time(tmp_path, config,
                                                                      duration):
    log_path, out = tmp_path / "run.rtlog", tmp_path / "run.mcap"
    assert run_cli("run", CONFIGS / config, "--duration", duration, "--log", log_path) == 0
    assert run_cli("export", log_path, "--mcap", out) == 0
    log = read_log(log_path)
    summary, messages, metadata = _read_mcap(out)
    joints = log.header["joints"]
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {f"/{j}" for j in joints} | {EVENTS_TOPIC}
    for channel in topics.values():
        assert channel.message_encoding == "json"
        assert summary.schemas[channel.schema_id].encoding == "jsonschema"
    for joint in joints:
        columns = [c for c in log.columns if c.startswith(f"{joint}.")]
        schema = json.loads(summary.schemas[topics[f"/{joint}"].schema_id].data)
        assert set(schema["properties"]) == {"t"} | {c.partition(".")[2] for c in columns}
        got = [(t, m) for topic, t, m in messages if topic == f"/{joint}"]
        assert len(got) == len(log.data)  # every tick
        for k, (log_time, message) in enumerate(got):
            t = log.data[k, 0]
            assert message["t"] == t and log_time == nanoseconds(t) == round(t * 1e9)
            for c in columns:  # every column, exactly (JSON keeps a float's repr)
                assert message[c.partition(".")[2]] == log.column(c)[k], (k, c)
    events = [m for topic, _, m in messages if topic == EVENTS_TOPIC]
    assert events[-1]["event"] == "end" and events[-1]["ticks"] == len(log.data)
    assert metadata["rtloop"]["period"] == "0.005"


def test_mcap_export_writes_null_for_values_json_cannot_hold(tmp_path):
    import msgpack

    path = tmp_path / "nan.rtlog"
    header = {"format": "rtloop-log", "version": 1, "columns": ["t", "j1.position"],
              "period": 0.005}
    path.write_bytes(b"".join(msgpack.packb(o) for o in (
        header, [0.0, 1.0], [0.005, math.nan], [0.01, math.inf], {"end": {"ticks": 3}})))
    assert run_cli("export", path, "--mcap", tmp_path / "nan.mcap") == 0
    _, messages, _ = _read_mcap(tmp_path / "nan.mcap")
    assert [m["position"] for topic, _, m in messages if topic == "/j1"] == [1.0, None, None]


def test_foxglove_url_is_checked():
    assert parse_url("ws://127.0.0.1:0") == ("127.0.0.1", 0)
    assert parse_url("ws://localhost") == ("localhost", 8765)
    for bad in ("http://127.0.0.1:8765", "ws://127.0.0.1:8765/path", "ws://:1", "ws://h:x"):
        with pytest.raises(ValueError):
            parse_url(bad)


def test_a_foxglove_port_in_use_is_one_line_exit_9(tmp_path):
    import socket

    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        done = subprocess.run([PYTHON, "-m", "rtloop", "watch", f"ipc://{tmp_path}/x.ipc",
                               "--foxglove", f"ws://127.0.0.1:{port}", "--count", "1"],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 9, done.stderr
    assert len(done.stderr.splitlines()) == 1 and "cannot serve Foxglove" in done.stderr
    assert "choose another port with --foxglove ws://127.0.0.1:PORT" in done.stderr
    bad = subprocess.run([PYTHON, "-m", "rtloop.tools.cli", "watch", "--foxglove", "http://x:1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "ws://HOST:PORT" in bad.stderr


def _handshake(port: int, subprotocol: str) -> bytes:
    """The server's first bytes in answer to a WebSocket upgrade offering ``subprotocol``."""
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(("GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                      "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                      f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {subprotocol}"
                      "\r\n\r\n").encode())
        return sock.recv(4096)


def test_a_client_of_the_old_subprotocol_is_told_which_one_the_bridge_speaks(capsys):
    """A client offering only foxglove.websocket.v1 (@foxglove/ws-protocol 0.8's) gets HTTP
    400 from the SDK, which said only "handshake failed": the bridge names the subprotocols it
    speaks (those the SDK accepts, asked here) and which clients speak them."""
    from rtloop.tools.foxglove import OLD_SUBPROTOCOL, SUBPROTOCOLS, FoxgloveBridge

    bridge = FoxgloveBridge("ws://127.0.0.1:0")
    try:
        for subprotocol in SUBPROTOCOLS:
            assert _handshake(bridge.server.port, subprotocol).startswith(b"HTTP/1.1 101")
        assert _handshake(bridge.server.port, OLD_SUBPROTOCOL).startswith(b"HTTP/1.1 400")
        deadline = time.monotonic() + 10
        while not bridge.log.refused and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        bridge.close()
    err = capsys.readouterr().err
    assert bridge.log.refused == 1 and err.count("\n") == 1, err
    assert "was refused at the WebSocket handshake (HTTP 400)" in err
    assert f"speaks the subprotocol {' or '.join(SUBPROTOCOLS)}" in err
    assert "the Foxglove app" in err and f"offers only {OLD_SUBPROTOCOL}" in err
    assert "@foxglove/ws-protocol" in err and "Dropping client" not in err


@pytest.mark.parametrize("host, warned", [("0.0.0.0", True), ("127.0.0.1", False)])
def test_foxglove_beyond_this_machine_warns_as_telemetry_and_control_do(tmp_path, host, warned):
    done = subprocess.run([PYTHON, "-m", "rtloop.tools.cli", "watch", f"ipc://{tmp_path}/x.ipc",
                           "--foxglove", f"ws://{host}:0", "--count", "0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    warning = (f"rtloop watch: warning: Foxglove on ws://{host}:0 is reachable from beyond this "
               "machine, without authentication")
    assert (warning in done.stderr) == warned, done.stderr


def _foxglove_url(watch: subprocess.Popen) -> str:
    for _ in range(20):
        line = watch.stdout.readline()
        if line.startswith("foxglove: "):
            return line.split()[1]
        assert line, "rtloop watch ended before serving Foxglove"
    raise AssertionError("no foxglove line")


@pytest.mark.realtime
def test_a_foxglove_client_receives_the_advertised_channels_and_messages_of_a_run(tmp_path):
    """`rtloop watch --foxglove` bridges a realtime run's telemetry: a Foxglove WebSocket
    client (the protocol spoken with the `websockets` package) sees /joint1 and /timing
    advertised with JSON schemas, subscribes, and receives the run's ticks, equal to the log's
    rows, with the wall-clock stamp as log time."""
    endpoint = f"ipc://{tmp_path}/t.ipc"
    log_path = tmp_path / "run.rtlog"
    watch = subprocess.Popen([PYTHON, "-m", "rtloop", "watch", endpoint,
                              "--foxglove", "ws://127.0.0.1:0"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run = None
    try:
        url = _foxglove_url(watch)
        with connect(url, subprotocols=[SUBPROTOCOL, "foxglove.websocket.v1"],
                     open_timeout=10) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
            run = subprocess.Popen([PYTHON, "-m", "rtloop", "run",
                                    str(CONFIGS / "step.toml"), *OFFLINE_ARGS,
                                    "--clock", "realtime", "--duration", "600",
                                    "--telemetry", endpoint, "--log", str(log_path),
                                    "--set", "run.realtime.mlockall=false"],
                                   cwd=ROOT, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL)
            channels, subscriptions, received = {}, {}, {}
            stopped = False
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and run.poll() is None:
                if len(received.get("/joint1", ())) >= 100 and received.get("/timing"):
                    run.send_signal(signal.SIGINT)  # enough: stop the run (safe stop, exit 130)
                    stopped = True
                    break
                try:
                    frame = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        subs = []
                        for channel in op["channels"]:
                            channels[channel["id"]] = channel
                            subscriptions[len(subscriptions) + 1] = channel["topic"]
                            subs.append({"id": len(subscriptions), "channelId": channel["id"]})
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    continue
                assert frame[0] == 0x01  # message data
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                received.setdefault(subscriptions[sub_id], []).append(
                    (log_time, json.loads(frame[13:])))
            assert stopped, (f"{ {t: len(v) for t, v in received.items()} } received on "
                             f"{[c['topic'] for c in channels.values()]}, run {run.poll()}")
            assert run.wait(timeout=30) == 130
    finally:
        for proc in (run, watch):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    topics = {c["topic"]: c for c in channels.values()}
    assert set(topics) == {"/joint1", "/timing"}
    log = read_log(log_path)
    signals = [c.partition(".")[2] for c in log.columns if c.startswith("joint1.")]
    for channel in topics.values():
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
    schema = json.loads(topics["/joint1"]["schema"])
    assert set(schema["properties"]) == {"t", "stamp", "seq", *signals}
    ticks = received["/joint1"]
    assert len(ticks) >= 100
    seqs = [m["seq"] for _, m in ticks]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost on the way
    for log_time, m in ticks:
        row = log.data[m["seq"]]
        assert m["t"] == row[0] and log_time == round(m["stamp"] * 1e9)
        assert [m[s] for s in signals] == [float(v) for v in row[1:len(signals) + 1]]
    assert received["/timing"] and all("tick_p99_us" in m for _, m in received["/timing"])
