"""rtloop.core.changes: run-time changes as fixed-length plain-number records, prepared outside the
loop and applied at a tick boundary; the control channel survives any request."""

from __future__ import annotations

import os
import time

import msgpack
import numpy as np
import pytest
import zmq
from controller_cases import step_config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from runs import CONFIGS, OFFLINE

from drivers import make_driver
from rtloop.config.schema import load_config, parse_config
from rtloop.control import signals
from rtloop.core import changes
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import Loop
from rtloop.errors import ConfigError
from rtloop.runner.control_channel import ControlChannel, request
from rtloop.settings.declare import Section, read_toml
from rtloop.settings.registry import SIGNALS


class Events:
    """A recorder that keeps its events (the loop logs through ``event``)."""

    def __init__(self):
        self.events = []

    def event(self, kind, **fields):
        self.events.append({"event": kind, **fields})

    def record(self, row):
        pass


def make_loop(config=None):
    config = config or load_config(CONFIGS / "step.toml", OFFLINE)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    loop.recorder = Events()
    loop.driver.open()
    return loop


SIGNAL_TABLES = [
    {"kind": "hold", "value": -0.3},
    {"kind": "step", "time": 0.5, "initial": 0.1, "final": 0.4},
    {"kind": "steps", "times": [1.0, 2.0, 3.0], "values": [0.1, -0.2, 0.3], "initial": 0.05},
    {"kind": "ramp", "slope": 0.1, "start": 1.0, "stop": 3.0, "initial": 0.1},
    {"kind": "ramp", "slope": -0.1},  # stop = inf: the one non-finite number a signal may carry
    {"kind": "sine", "amplitude": 0.2, "frequency": 0.5, "phase": 0.1, "offset": 0.1,
     "start": 1.0},
    {"kind": "cycloid", "distance": 0.5, "duration": 2.0, "start": 1.0, "initial": 0.1},
    {"kind": "table", "points": [[0.0, 0.1], [1.0, 0.3], [2.5, -0.2]]},
    {"kind": "table", "points": [[0.0, 0.1], [1.0, 0.3]], "interpolation": "hold"},
]


@pytest.mark.parametrize("table", SIGNAL_TABLES, ids=lambda t: t["kind"])
def test_every_signal_kind_round_trips_through_records(table):
    signal = signals.parse_signal(Section(dict(table), "t.toml", "reference"))
    records = changes.encode_records(changes.REFERENCE, 0, changes.encode_signal(signal))
    assert all(r.shape == (changes.CHANGE_FLOATS,) and r.dtype == np.float64 for r in records)
    assembly = changes.ChangeAssembly()
    payloads = [assembly.add(r) for r in records]
    assert payloads[:-1] == [None] * (len(records) - 1)
    decoded = changes.decode_signal(payloads[-1])
    assert decoded == signal and type(decoded) is type(signal)


def test_kinds_are_all_encoded():
    assert set(SIGNALS.builtins) == {t["kind"] for t in SIGNAL_TABLES}


def points(n, scale=0.001):
    return "[" + ", ".join(f"[{i * 0.01:.2f}, {scale * i:.4f}]" for i in range(n)) + "]"


def test_a_table_of_the_most_points_spans_records_and_is_applied_whole():
    loop = make_loop()
    loop.tick(0)
    n = changes.MAX_TABLE_POINTS
    records, config = changes.prepare(loop.config, "joints.joint1.reference",
                                      f'{{kind = "table", points = {points(n)}}}')
    assert len(records) == -(-(3 + 2 * n) // changes.PAYLOAD_FLOATS) > 1
    old = loop.references[0]
    for k, record in enumerate(records[:-1], 1):
        changes.apply(loop, record, k)
        assert loop.references[0] is old  # nothing until the last part: never half a table
    changes.apply(loop, records[-1], len(records))
    assert loop.references[0] == config.joints[0].reference
    assert loop.references[0].value(20.0) == pytest.approx(0.001 * (n - 1))
    assert [e["event"] for e in loop.recorder.events] == ["set"]


def test_a_table_beyond_the_bound_or_by_file_is_refused_without_reading_it(tmp_path):
    config = load_config(CONFIGS / "step.toml", OFFLINE)
    too_many = changes.MAX_TABLE_POINTS + 1
    with pytest.raises(changes.ChangeRefused, match=f"at most {too_many - 1} points"):
        changes.prepare(config, "joints.joint1.reference",
                        f'{{kind = "table", points = {points(too_many)}}}')
    secret = tmp_path / "secret.csv"
    secret.write_text("0, 1\nthe-secret-line, 2\n")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opening it would block the channel thread for ever
    for path in (secret, fifo, "/dev/zero", "/etc/shadow"):
        for key, value in (("joints.joint1.reference", f'{{kind = "table", file = "{path}"}}'),
                           ("joints.joint1.disturbance.file", f'"{path}"')):
            started = time.monotonic()
            with pytest.raises(changes.ChangeRefused, match="never by file") as info:
                changes.prepare(config, key, value)
            assert time.monotonic() - started < 5.0
            assert "the-secret-line" not in str(info.value)


def test_a_high_order_rac_spans_records_and_loads_in_one_piece():
    p = 8
    table = {"p": p, "b": [0.0] * p, "theta_weights": [1.0] * (p + 2),
             "mu_initial": [0.0] * p, "mu_integral": [0.0] * p}
    loop = make_loop(step_config("rac", table))
    for k in range(5):
        loop.tick(k)
    records, config = changes.prepare(loop.config, "joints.joint1.controller.rac.mu_integral",
                                      str([0.1] * p))
    assert len(records) == 2  # 132 numbers: p^2 + 6 p + 20
    state = list(loop.controllers[0].aleph_state)
    for record in records:
        changes.apply(loop, record, 5)
    assert loop.controllers[0].params.mu_integral == (0.1,) * p
    assert loop.controllers[0].aleph_state == state
    loop.tick(5)


def test_apply_neither_parses_nor_calls_scipy(monkeypatch):
    """Whatever needs scipy or parsing is done in prepare: apply works with both disabled."""
    import tomllib

    import scipy.linalg
    import scipy.signal

    loop = make_loop(step_config("rac", {
        "p": 1, "b": [0.0], "lyapunov": {"alpha": [6.0], "alpha0": [11.0, 6.0]}}))
    loop.tick(0)
    prepared, config = [], loop.config
    for key, value in [
        ("joints.joint1.controller.K", "[80.0, 18.0]"),  # the reference model's ZOH
        ("joints.joint1.controller.rac.lyapunov.alpha", "[7.0]"),  # the Lyapunov weights
        ("joints.joint1.controller.rac.b", "[0.5]"),  # the aleph chain's ZOH
        ("joints.joint1.reference", '{kind = "table", points = [[0, 0.2], [1, 0.4]]}'),
    ]:
        records, config = changes.prepare(config, key, value)  # each builds on the last
        prepared.append(records)

    def forbidden(*args, **kwargs):
        raise AssertionError("called inside the loop")

    for module, name in ((scipy.signal, "cont2discrete"), (scipy.linalg,
                         "solve_continuous_lyapunov"), (tomllib, "loads"),
                         (signals, "parse_signal"), (changes, "parse_controller")):
        monkeypatch.setattr(module, name, forbidden)
    monkeypatch.setattr(Section, "__init__", forbidden)
    for k, records in enumerate(prepared, 1):
        for record in records:
            changes.apply(loop, record, k)
        loop.tick(k)
    assert [e["event"] for e in loop.recorder.events] == ["set"] * 4
    c = loop.controllers[0]
    assert c.gains.k1 == 80.0 and c.params.b == (0.5,)
    assert c.params == config.joints[0].controller  # the Lyapunov weights of alpha = 7 too
    assert loop.references[0].value(0.5) == pytest.approx(0.3)


def _damaged(loop):
    """Records that do not fit, each with what it breaks."""
    good = changes.prepare(loop.config, "joints.joint1.controller.K", "[80.0, 18.0]")[0][0]
    table = changes.prepare(loop.config, "joints.joint1.reference",
                            f'{{kind = "table", points = {points(200)}}}')[0]
    assert len(table) > 1

    def edit(record, i, value):
        r = record.copy()
        r[i] = value
        return [r]

    c, h = changes, changes.HEADER_FLOATS
    controller = loop.controllers[0]
    names = [name for name, _ in controller.parameter_layout.fields]
    offset = sum(n for _, n in controller.parameter_layout.fields[:names.index("saturation")])
    return {
        "short": [good[:-1]],
        "nan target": edit(good, c.TARGET, np.nan),
        "unknown target": edit(good, c.TARGET, 9.0),
        "joint beyond the run": edit(good, c.JOINT, 3.0),
        "fractional part": edit(good, c.PART, 0.5),
        "length beyond parts": edit(good, c.LENGTH, 10_000.0),
        "nan gain": edit(good, h, np.nan),
        "infinite gain": edit(good, h + 1, np.inf),
        "mode code out of range": edit(good, h + offset, 7.0),
        "second part first": [table[1]],
        "parts of two changes": [table[0], table[1].copy()],
        "table times not increasing": edit(table[0], h + 3 + 1, -5.0) + table[1:],
    }


@pytest.mark.parametrize("case", list(_damaged(make_loop())))
def test_a_record_that_does_not_fit_changes_nothing_and_the_run_goes_on(case):
    loop = make_loop()
    loop.tick(0)
    records = _damaged(loop)[case]
    if case == "parts of two changes":
        records[1][changes.CHANGE] += 1  # a part of another change
    before = (loop.controllers[0].parameters(), loop.references[0])
    for k, record in enumerate(records, 1):
        changes.apply(loop, record, k)
        loop.tick(k)
    assert (loop.controllers[0].parameters(), loop.references[0]) == before
    kinds = [e["event"] for e in loop.recorder.events]
    assert "change_refused" in kinds and "set" not in kinds
    good = changes.prepare(loop.config, "joints.joint1.controller.K", "[80.0, 18.0]")[0]
    changes.apply(loop, good[0], 99)  # the next good change goes through
    assert loop.controllers[0].gains.k1 == 80.0


def test_the_loop_applies_queued_records_at_its_next_tick():
    loop = make_loop()
    loop.tick(0)
    records, _ = changes.prepare(loop.config, "joints.joint1.disturbance",
                                 '{kind = "hold", value = 2.5}')
    loop.changes.extend(records)
    loop.tick(1)
    assert loop.last_row[loop.columns.index("joint1.disturbance")] == 2.5
    assert not loop.changes


# ---------------------------------------------------------------------------- the channel


@pytest.fixture
def channel(tmp_path):
    loop = make_loop()
    ch = ControlChannel(loop, f"ipc://{tmp_path}/control")
    ch.start()
    yield loop, ch
    ch.close()


NESTED = 500


@pytest.mark.parametrize("value", [
    "[" * NESTED + "]" * NESTED,
    "{a = " * NESTED + "1" + "}" * NESTED,
    '{kind = "table", points = ' + "[" * NESTED + "]" * NESTED + "}",
    "\x00\xff\ufffe binary \x1b[31m junk",
    '{kind = "table", points = ' + points(2000) + "}",  # within MAXMSGSIZE, beyond the bound
    '{kind = "table", file = "/etc/shadow"}',
    '{kind = "table", file = "/dev/zero"}',
], ids=["array", "table", "points", "binary", "huge", "shadow", "zero"])
def test_no_request_kills_the_channel_and_errors_are_one_line(channel, value):
    loop, ch = channel
    for key in ("joints.joint1.reference", "joints.joint1.controller.K",
                "joints.joint1.controller.rac.mu0_initial", "joints.joint1.limits.position"):
        reply = request(ch.endpoint, {"op": "set", "key": key, "value": value}, timeout_ms=5000)
        assert reply["ok"] is False, (key, reply)
        error = reply["error"]
        assert "\n" not in error and len(error) <= 400 and "root:" not in error
        assert request(ch.endpoint, {"op": "status"})["ok"]
    assert not loop.changes
    assert request(ch.endpoint, {"op": "stop"})["ok"] and loop._stop_reason


def test_deep_or_binary_frames_get_an_answer_and_the_channel_serves_on(channel):
    loop, ch = channel
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.RCVTIMEO, 5000)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(ch.endpoint)
    try:
        for frame in (b"\x91" * 60_000 + b"\x01",  # an array nested 60000 deep
                      b"\x81\xa2op" + b"\x91" * 50_000 + b"\xc0",
                      bytes(range(256)) * 200,
                      msgpack.packb({"op": "set", "key": "joints.joint1.reference",
                                     "value": b"\xff\xfe"})):
            sock.send(frame)
            reply = msgpack.unpackb(sock.recv(), raw=False)
            assert reply["ok"] is False and "\n" not in reply["error"]
    finally:
        sock.close()
    assert request(ch.endpoint, {"op": "status"})["ok"]
    assert request(ch.endpoint, {"op": "stop"})["ok"] and loop._stop_reason


def test_a_set_reads_no_file_even_when_the_run_started_from_one(tmp_path):
    """A controller change parses the controller table only: a reference read from a CSV file at
    start is not read again (the file may be gone, or have become a FIFO), and a change of that
    reference's keys is refused (by value only through the channel)."""
    data = read_toml(CONFIGS / "step.toml")
    csv = tmp_path / "reference.csv"
    csv.write_text("t,v\n0,0\n1,0.5\n")
    data["joints"]["joint1"]["reference"] = {"kind": "table", "file": str(csv)}
    config = parse_config(data, str(tmp_path / "step.toml"))
    csv.unlink()
    os.mkfifo(csv)  # reading it now would block for ever
    records, config = changes.prepare(config, "joints.joint1.controller.K", "[80.0, 18.0]")
    assert records
    with pytest.raises(changes.ChangeRefused, match="never by file"):
        changes.prepare(config, "joints.joint1.reference.interpolation", '"hold"')


def test_a_change_reaches_its_own_joint_only():
    loop = make_loop(load_config(CONFIGS / "two_link.toml", OFFLINE))
    loop.tick(0)
    shoulder = loop.controllers[0].parameters()
    records, _ = changes.prepare(loop.config, "joints.elbow.controller.K", "[150.0, 15.0]")
    for record in records:
        changes.apply(loop, record, 1)
    assert loop.controllers[0].parameters() == shoulder
    assert loop.controllers[1].gains.k1 == 150.0
    assert loop.recorder.events[-1]["joint"] == "elbow"


JOINT_KEYS = ["joints.joint1." + k for k in (
    "vmax", "limits.position", "reference", "reference.final", "reference.kind", "disturbance",
    "disturbance.values", "controller", "controller.K", "controller.K0", "controller.kind",
    "controller.rac", "controller.rac.p", "controller.rac.b", "controller.rac.theta_weights",
    "controller.rac.lyapunov", "controller.rac.lyapunov.alpha", "controller.rac.saturation",
    "controller.rac.mu_integral", "controller.pid.kp", "controller.nothing", "reference.file")]

toml_values = st.recursive(
    st.one_of(st.integers(-10**20, 10**20).map(str),
              st.floats(allow_nan=True, allow_infinity=True).map(
                  lambda f: {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(f), repr(f))),
              st.sampled_from(['"paper"', '"freeze"', '"hold"', '"table"', "true", '"x"']),
              st.text(max_size=12)),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4).map(lambda xs: "[" + ", ".join(xs) + "]"),
        st.dictionaries(st.sampled_from(["kind", "value", "points", "p", "b", "K", "time",
                                         "final", "rac", "file", "alpha", "times", "values"]),
                        inner, max_size=4).map(
            lambda d: "{" + ", ".join(f"{k} = {v}" for k, v in d.items()) + "}")),
    max_leaves=10)


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(key=st.one_of(st.sampled_from(JOINT_KEYS), st.text(max_size=30)), value=toml_values)
def test_fuzzed_sets_are_prepared_or_refused_in_one_line_and_apply_cleanly(fuzz_loop, key,
                                                                          value):
    _prepare_and_apply(fuzz_loop, key, value)


number = st.floats(-1e3, 1e3).map(repr)
numbers = st.lists(number, min_size=0, max_size=4).map(lambda xs: "[" + ", ".join(xs) + "]")
near_valid = st.one_of(  # keys with values of the right shape, right or wrong in range
    st.tuples(st.just("joints.joint1.controller.K"), numbers),
    st.tuples(st.just("joints.joint1.controller.K0"), number),
    st.tuples(st.sampled_from([f"joints.joint1.controller.rac.{k}" for k in (
        "b", "mu_initial", "mu_proportional", "mu_integral", "mu0_initial", "mu0_integral",
        "theta_weights", "derivative_cutoff_hz", "antiwindup_gain")]), st.one_of(numbers, number)),
    st.tuples(st.just("joints.joint1.controller.rac.saturation"),
              st.sampled_from(['"paper"', '"freeze"', '"back_calculation"', '"other"'])),
    st.tuples(st.sampled_from(["joints.joint1.reference", "joints.joint1.disturbance"]),
              st.tuples(st.sampled_from(list(SIGNALS.builtins)), number, number).map(
                  lambda t: f'{{kind = "{t[0]}", value = {t[1]}, time = {t[2]}, '
                            f'final = {t[1]}}}' if t[0] in ("hold", "step") else
                  f'{{kind = "{t[0]}", slope = {t[1]}, amplitude = {t[1]}, frequency = {t[2]}}}'
                  if t[0] in ("ramp", "sine") else
                  f'{{kind = "{t[0]}", points = [[0, {t[1]}], [{t[2]}, 1]]}}')),
)


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(near_valid)
def test_near_valid_sets_are_prepared_or_refused_in_one_line_and_apply_cleanly(fuzz_loop, kv):
    _prepare_and_apply(fuzz_loop, *kv)


def _prepare_and_apply(loop, key, value):
    from rtloop.errors import ConfigError

    try:
        records, config = changes.prepare(loop.config, key, value)
    except (changes.ChangeRefused, ConfigError) as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    events = len(loop.recorder.events)
    for record in records:
        changes.apply(loop, record, 1)
    assert [e["event"] for e in loop.recorder.events[events:]] == ["set"]
    joint = config.joints[0]
    assert loop.controllers[0].params == joint.controller
    assert (loop.references[0], loop.disturbances[0]) == (joint.reference, joint.disturbance)
    loop.controllers[0].load_parameters(  # back to the start, for the next example
        type(loop.controllers[0]).encode(loop.config.joints[0].controller, 0.005))
    loop.references[0], loop.disturbances[0] = (loop.config.joints[0].reference,
                                                loop.config.joints[0].disturbance)


@pytest.fixture(scope="module")
def fuzz_loop():
    return make_loop()


@pytest.mark.parametrize("key, value, words", [
    ("joints.joint1.controller", '{kind = "pid", pid = {kp = 10.0}}', "kind cannot change"),
    ("joints.joint1.controller.rac", "{p = 2, b = [0.0, 0.0], theta_weights = [1, 1, 1, 1]}",
     "order p cannot change"),
    ("joints.joint1.controller.rac.p", "1", "p cannot change"),  # even to its own value
    ("joints.joint1.controller.K", "[64.0, 16.0]", "no effect"),  # the value in use
    ("joints.joint1.limits", "{position = 100.0}", "limits cannot change"),
    ("joints.joint1.limits.plausibility", "0", "limits cannot change"),
    ("joints.joint1.vmax", "12.0", "vmax cannot change"),
    ("joints.joint1.reference", '{kind = "step", time = 0.0, initial = 0.0, final = 1.0}',
     "no effect"),
    ("joints.joint1.nothing", "1", "unknown key"),
    ("joints.joint1.controller.rac.nothing", "1", "unknown key"),
    ("joints.joint1.controller.K", '"[80, 18]"', "must be an array"),
    ("joints.joint1..K", "1", "a key is dotted names"),
    ("joints.joint1.controller.K\n", "1", "a key is dotted names"),
])
def test_whole_tables_and_odd_keys_are_refused_with_their_reason(key, value, words):
    from rtloop.errors import ConfigError

    config = load_config(CONFIGS / "step.toml", OFFLINE)
    with pytest.raises((changes.ChangeRefused, ConfigError)) as info:
        changes.prepare(config, key, value)
    assert words in str(info.value) and "\n" not in str(info.value)


def test_a_whole_controller_table_of_the_same_kind_and_order_is_applied():
    loop = make_loop()
    loop.tick(0)
    rac = dict(loop.config.raw["joints"]["joint1"]["controller"]["rac"], mu_integral=[0.4],
               saturation="freeze")
    records, config = changes.prepare(
        loop.config, "joints.joint1.controller",
        "{kind = \"rac\", K = [70.0, 17.0], rac = {"
        + ", ".join(f"{k} = {v!r}".replace("'", '"') for k, v in rac.items()) + "}}")
    for record in records:
        changes.apply(loop, record, 1)
    params = loop.controllers[0].params
    assert params == config.joints[0].controller
    assert params.gains.k1 == 70.0 and params.mu_integral == (0.4,)
    assert params.saturation == "freeze"


def test_a_value_whose_design_is_not_finite_is_refused_before_the_loop_sees_it():
    """Found by the fuzz: K = [1, 6.8e40] passed the parser and made a reference model of
    non-finite numbers, which the loop then refused; the parser refuses it now, in one line."""
    from rtloop.errors import ConfigError

    config = load_config(CONFIGS / "step.toml", OFFLINE)
    with pytest.raises((changes.ChangeRefused, ConfigError)) as info:
        changes.prepare(config, "joints.joint1.controller.K", "[1, 6.805647338418769e+40]")
    assert "\n" not in str(info.value)
    # In the file it is a config error naming the key (it was a traceback from the loop's
    # constructor, exit 1).
    with pytest.raises(ConfigError, match="joints.joint1.controller"):
        load_config(CONFIGS / "step.toml",
                    ["joints.joint1.controller.K=[1, 6.805647338418769e+40]"])


@pytest.mark.parametrize("value", [
    '{kind = "hold", value = 1e9}',  # far beyond any limit
    '{kind = "step", final = 2.5}',
    '{kind = "sine", amplitude = 1.5, frequency = 0.1, offset = 1.0}',
    '{kind = "ramp", slope = 0.2}',  # beyond the limit within the run's 20 s
    '{kind = "table", points = [[0.0, 0.0], [5.0, -2.1]]}',
])
def test_a_reference_beyond_the_position_limit_is_refused_as_at_start(value):
    config = load_config(CONFIGS / "step.toml", OFFLINE)
    limit = config.joints[0].position_limit
    assert limit is not None
    with pytest.raises(changes.ChangeRefused, match="beyond the position limit"):
        changes.prepare(config, "joints.joint1.reference", value)
    with pytest.raises(ConfigError, match="beyond the position limit"):
        load_config(CONFIGS / "step.toml", [*OFFLINE, f"joints.joint1.reference={value}"])
    records, _ = changes.prepare(config, "joints.joint1.reference",
                                 f'{{kind = "hold", value = {limit}}}')  # at the limit: fine
    assert records
