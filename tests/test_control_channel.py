"""Run-time tuning: changes through the control channel show in the next tick and the log."""

from __future__ import annotations

import msgpack
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import make_driver
from rtloop.config.schema import load_config
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import Loop
from rtloop.runner.control_channel import ControlChannel, HandshakeRefused, request
from rtloop.runner.runlog import Recorder, read_log
from rtloop.tools.cli import main
from runs import CONFIGS, OFFLINE


@pytest.fixture
def tuned(tmp_path):
    """A loop ticked by hand, its recorder and a control channel on an ipc socket."""
    config = load_config(CONFIGS / "step.toml", OFFLINE)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    loop.recorder = Recorder(tmp_path / "tuned.rtlog",
                             {"format": "rtloop-log", "columns": loop.columns})
    loop.recorder.open()
    channel = ControlChannel(loop, f"ipc://{tmp_path}/control")
    channel.start()
    loop.driver.open()
    yield loop, channel, tmp_path / "tuned.rtlog"
    channel.close()
    loop.recorder.close({})


def column(loop, name):
    return loop.last_row[loop.columns.index(name)]


def test_a_gain_set_during_a_run_shows_in_the_next_tick_and_the_log(tuned):
    loop, channel, log_path = tuned
    for k in range(100):
        loop.tick(k)
    reply = request(channel.endpoint, {"op": "set", "key": "joints.joint1.controller.K",
                                       "value": "[80.0, 18.0]"})
    assert reply == {"ok": True, "value": [80.0, 18.0]}
    assert loop.controllers[0].gains.k1 == 64.0  # not yet: it waits for a tick boundary
    loop.tick(100)
    assert loop.controllers[0].gains.k1 == 80.0 and loop.controllers[0].gains.k0 == 80.0
    q, qd, nu = (column(loop, f"joint1.{n}") for n in ("position", "velocity", "nu"))
    assert column(loop, "joint1.voltage_command") == pytest.approx(-80 * q - 18 * qd + 80 * nu)
    loop.recorder.close({})
    log = read_log(log_path)
    # The channel logs the request it accepted (key, value), the loop the change it applied
    # (plain numbers cross to the loop, not text): the same change number joins them.
    request_event, set_event = log.events
    change = request_event["change"]
    assert request_event == {"event": "request", "change": change, "tick": 100,
                             "key": "joints.joint1.controller.K", "value": [80.0, 18.0]}
    assert set_event == {"event": "set", "tick": 100, "t": 0.5, "change": change,
                         "joint": "joint1", "target": "controller"}


def test_the_state_carries_over_a_change(tuned):
    # The controller loads its new numbers in place (no new object, no adopt_state): its state
    # is untouched by the change.
    loop, channel, _ = tuned
    for k in range(300):
        loop.tick(k)
    before = loop.controllers[0]
    aleph, integrals = list(before.aleph_state), list(before.mu_integrals)
    model = (before.reference_model.position, before.reference_model.velocity)
    request(channel.endpoint, {"op": "set", "key": "joints.joint1.controller.rac.mu_integral",
                               "value": "[0.5]"})
    loop._apply_changes(300)
    after = loop.controllers[0]
    assert after is before and after.params.mu_integral == (0.5,)
    assert after.aleph_state == aleph and after.mu_integrals == integrals
    assert (after.reference_model.position, after.reference_model.velocity) == model


def test_an_out_of_range_value_is_refused_and_the_loop_goes_on(tuned):
    loop, channel, _ = tuned
    loop.tick(0)
    for key, value, words in [
        ("joints.joint1.controller.rac.mu_integral", "[-1]", "must be >= 0"),
        # vmax and the order p are refused whatever the value (vmax is checked against the
        # hardware at start; p's refusal names p, not b)
        ("joints.joint1.vmax", "0", "vmax cannot change while running"),
        ("joints.joint1.controller.kind", '"pid"', "kind cannot change"),
        ("joints.joint1.controller.rac.p", "2", "p cannot change while running"),
        ("joints.nobody.vmax", "3", "joints are joint1"),
        ("run.period", "0.001", "keys look like joints"),
    ]:
        reply = request(channel.endpoint, {"op": "set", "key": key, "value": value})
        assert reply["ok"] is False and words in reply["error"], (key, reply)
    assert not loop.changes
    loop.tick(1)
    assert channel.rejected == 6


def test_reference_change_and_live_get(tuned):
    loop, channel, _ = tuned
    loop.tick(0)
    request(channel.endpoint, {"op": "set", "key": "joints.joint1.reference",
                               "value": '{kind = "hold", value = 0.25}'})
    loop.tick(1)
    assert column(loop, "joint1.reference") == 0.25
    got = request(channel.endpoint, {"op": "get", "key": "joints.joint1.reference"})
    assert got["value"] == {"kind": "hold", "value": 0.25}
    live = request(channel.endpoint, {"op": "get", "key": "joints.joint1.voltage_applied"})
    assert live["value"] == column(loop, "joint1.voltage_applied")
    status = request(channel.endpoint, {"op": "status"})["value"]
    assert status["tick"] == 2 and status["state"] == "configured"


def test_stop_request_stops_the_loop(tuned):
    loop, channel, _ = tuned
    assert request(channel.endpoint, {"op": "stop"})["ok"]
    assert loop._stop_reason == "the control channel"


@pytest.mark.parametrize("frames", [
    [b"\xc1"],  # never-used msgpack byte
    [msgpack.packb([1, 2, 3])],
    [msgpack.packb({"op": "fly"})],
    [msgpack.packb({"op": "get"})],
    [msgpack.packb({"op": "set", "key": "joints.joint1.vmax", "value": 3})],
    [msgpack.packb({1: 2})],
    [b"a", b"b"],
])
def test_malformed_requests_get_an_error_reply_and_are_counted(tuned, frames):
    loop, channel, _ = tuned
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.RCVTIMEO, 2000)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(channel.endpoint)
    sock.send_multipart(frames)
    reply = msgpack.unpackb(sock.recv(), raw=False)
    sock.close()
    assert reply["ok"] is False and reply["error"]
    assert channel.rejected == 1
    assert request(channel.endpoint, {"op": "status"})["ok"]  # still serving


def test_an_over_long_request_is_told_the_limit_and_the_channel_still_serves(tuned):
    """70 KB (a value of 70 000 characters) gets a reply naming the 64 KB limit, not silence
    (the client said "no rtloop run answers"); our own client does not even send it; only
    beyond the receive cap (1 MB) does ZeroMQ drop the connection."""
    from rtloop.runner.control_channel import MAX_MESSAGE, MAX_RECEIVE

    loop, channel, _ = tuned
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 2000)
    sock.connect(channel.endpoint)
    sock.send(msgpack.packb({"op": "set", "key": "joints.joint1.controller.K",
                             "value": "[" + " " * 70_000 + "1, 2]"}))
    reply = msgpack.unpackb(sock.recv(), raw=False)
    assert not reply["ok"] and f"a request is at most {MAX_MESSAGE} bytes" in reply["error"]
    sock.send(b"x" * (MAX_RECEIVE + 1))  # beyond MAXMSGSIZE: zmq drops the connection
    sock.close()
    with pytest.raises(ValueError, match=f"the control channel takes at most {MAX_MESSAGE}"):
        request(channel.endpoint, {"op": "set", "key": "joints.joint1.controller.K",
                                   "value": "x" * 70_000})
    assert request(channel.endpoint, {"op": "status"})["ok"]
    assert not loop.changes and channel.rejected == 1


def test_an_unknown_or_missing_op_is_named_as_such(tuned):
    _, channel, _ = tuned
    for message, words in [({"op": "fly", "key": "joints.joint1.vmax"}, "unknown op 'fly'"),
                           ({"op": ["x"] * 100}, "unknown op ['x', 'x',"),
                           ({"key": "joints.joint1.vmax"}, "a request needs an 'op'")]:
        reply = request(channel.endpoint, message)
        assert not reply["ok"] and words in reply["error"], reply
        assert "use get, set, stop or status" in reply["error"] or "needs an 'op'" in words


def test_client_times_out_cleanly_without_a_server(tmp_path):
    with pytest.raises(TimeoutError, match="no rtloop run answers"):
        request(f"ipc://{tmp_path}/nobody", {"op": "status"}, timeout_ms=100)


def test_loopback_detection():
    from rtloop.system.security import is_loopback

    assert is_loopback("tcp://127.0.0.1:9873") and is_loopback("ipc:///tmp/x")
    assert is_loopback("tcp://localhost:1") and is_loopback("tcp://[::1]:5")
    assert is_loopback("tcp://127.3.4.5:1")
    assert is_loopback("shm://rtloop-emulator-x")  # a file in /dev/shm: this machine only
    assert not is_loopback("tcp://0.0.0.0:9873") and not is_loopback("tcp://192.0.2.7:1")
    assert not is_loopback("tcp://*:9873") and not is_loopback("tcp://robot-pc:1")


def test_curve_admits_only_the_allowed_client_keys(tmp_path, capsys):
    from rtloop.system.security import CurveClient, CurveServer, generate_keys

    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    server_public, server_secret = generate_keys(keys, "server")
    client_public, client_secret = generate_keys(keys, "lab-pc")
    _, stranger_secret = generate_keys(keys, "stranger")
    allowed.mkdir()
    (allowed / "lab-pc.key").write_bytes(client_public.read_bytes())

    config = load_config(CONFIGS / "step.toml", OFFLINE)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    channel = ControlChannel(loop, "tcp://127.0.0.1:0",
                             curve=CurveServer(str(server_secret), str(allowed)))
    channel.start()
    try:
        good = CurveClient(str(client_secret), str(server_public))
        assert request(channel.endpoint, {"op": "status"}, 2000, good)["ok"]
        bad = CurveClient(str(stranger_secret), str(server_public))
        with pytest.raises(HandshakeRefused, match="not among the server's allowed_clients"):
            request(channel.endpoint, {"op": "status"}, 300, bad)
        with pytest.raises(HandshakeRefused, match=r"admits only CURVE clients.*--curve-key"):
            request(channel.endpoint, {"op": "status"}, 300)  # plaintext
        assert channel.requests == 1
        # `rtloop status` without a key: told the key is needed (exit 2), not "no rtloop run
        # answers"
        assert main(["status", "--endpoint", channel.endpoint, "--timeout", "300"]) == 2
        err = capsys.readouterr().err
        assert "admits only CURVE clients" in err and "--curve-key" in err
    finally:
        channel.close()
    plain = ControlChannel(loop, "tcp://127.0.0.1:0")
    plain.start()
    try:  # and a CURVE client of a plain channel is told it speaks no CURVE
        with pytest.raises(HandshakeRefused, match="does not speak CURVE"):
            request(plain.endpoint, {"op": "status"}, 300, good)
    finally:
        plain.close()


def test_config_curve_table_names_missing_files(tmp_path):
    from rtloop.errors import ConfigError

    with pytest.raises(ConfigError, match="control.curve.secret_key"):
        load_config(CONFIGS / "step.toml",
                    [f'control.curve={{secret_key="{tmp_path}/none", allowed_clients="."}}'])


msgpack_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1),
              st.floats(allow_nan=True),
              st.text(max_size=20), st.binary(max_size=20)),
    lambda children: st.one_of(st.lists(children, max_size=4),
                               st.dictionaries(st.text(max_size=8), children, max_size=4)),
    max_leaves=12)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(st.one_of(
    st.binary(max_size=300),
    msgpack_values.map(lambda v: msgpack.packb(v, use_bin_type=True)),
    st.fixed_dictionaries({"op": st.sampled_from(["get", "set", "stop", "status", "x"]),
                           "key": st.one_of(st.text(max_size=40),
                                            st.sampled_from(["joints.joint1.vmax",
                                                             "joints.joint1.controller.K"])),
                           "value": msgpack_values}).map(msgpack.packb)))
def test_fuzzed_requests_never_crash_the_channel(fuzz_channel, data):
    loop, channel = fuzz_channel
    reply = channel.handle_bytes([data])
    assert isinstance(reply, dict) and isinstance(reply["ok"], bool)
    msgpack.packb(reply)  # the reply itself can always be sent
    loop.changes.clear()


@pytest.fixture(scope="module")
def fuzz_channel():
    config = load_config(CONFIGS / "step.toml", OFFLINE)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    return loop, ControlChannel(loop, "inproc://unused")


@pytest.mark.parametrize("bad", ["fifo", "folder", "huge"])
@pytest.mark.parametrize("table", ["control", "telemetry"])
def test_an_allow_list_with_a_key_file_that_is_no_key_file_is_refused_at_load(tmp_path, bad,
                                                                              table):
    """ZeroMQ's authenticator reads every ``*.key`` of the allow-list folder whole: a FIFO
    there hung `rtloop run` for good, silently. It is refused at load, exit 2, naming the key
    and the file, before anything is opened."""
    import os

    from rtloop.errors import ConfigError
    from rtloop.system.security import generate_keys

    _, secret = generate_keys(tmp_path / "keys", "server")
    clients = tmp_path / "clients"
    generate_keys(clients, "alice")
    entry = clients / "x.key"
    if bad == "fifo":
        os.mkfifo(entry)
    elif bad == "folder":
        entry.mkdir()
    else:
        entry.write_text("#" * (1 << 17))
    with pytest.raises(ConfigError) as caught:
        load_config(CONFIGS / "step.toml", [*OFFLINE, f"{table}.enabled=true",
                                            f'{table}.curve.secret_key="{secret}"',
                                            f'{table}.curve.allowed_clients="{clients}"'])
    assert caught.value.key == f"{table}.curve.allowed_clients"
    assert str(entry) in str(caught.value)
