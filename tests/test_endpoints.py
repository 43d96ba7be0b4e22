"""Default endpoints: one per service, written once (rtloop/system/endpoints.py) and used by the
schema, the command line and the docs (their endpoints page is generated from the module:
tests/test_docs.py); every reply names its service and every client checks it, so a client
pointed at the wrong service says what answered (exit 3)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time

import msgpack
import pytest
import zmq

from drivers import make_driver
from emulator.config import load_emulator_config, parse_can_settings, parse_settings
from emulator.server import DaqServer, make_card
from rtloop.config.schema import ControlSettings, TelemetrySettings, load_config
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import Loop
from rtloop.errors import DriverError, ExitCode
from rtloop.runner.control_channel import ControlChannel, request
from rtloop.system import endpoints
from rtloop.system.endpoints import WrongService
from rtloop.tools.cli import build_parser, main
from runs import CONFIGS, OFFLINE_ARGS, ROOT

STEP = CONFIGS / "step.toml"
RTLOOP = [sys.executable, "-c", "import sys; from rtloop.tools.cli import main; sys.exit(main())"]
DEFAULTS = {"telemetry": endpoints.TELEMETRY, "control": endpoints.CONTROL,
            "DAQ emulator": endpoints.DAQ_EMULATOR, "CAN emulator": endpoints.CAN_EMULATOR}


def port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


# ---------------------------------------------------------------------------- one place


def test_each_service_has_its_own_default_port():
    assert len({port(e) for e in DEFAULTS.values()}) == len(DEFAULTS)
    assert all(e.startswith("tcp://127.0.0.1:") for e in DEFAULTS.values())


def test_the_schema_the_emulators_and_the_command_line_default_to_the_endpoints_module():
    assert TelemetrySettings().endpoint == endpoints.TELEMETRY
    assert ControlSettings().endpoint == endpoints.CONTROL
    assert parse_settings(load_emulator_config(STEP)).endpoint == endpoints.DAQ_EMULATOR
    can = parse_can_settings(load_emulator_config(CONFIGS / "can_step.toml",
                                                  ["driver.can.port=29536"]))
    assert f"tcp://{can.host}:{can.port}" == endpoints.CAN_EMULATOR
    parser = build_parser()
    for command in ("status", "stop", "get x", "set x 1"):
        assert parser.parse_args(command.split()).endpoint == endpoints.CONTROL
    assert parser.parse_args(["watch"]).endpoint == endpoints.TELEMETRY
    assert parser.parse_args(["run", "c.toml", "--telemetry"]).telemetry == endpoints.TELEMETRY


def test_every_loopback_endpoint_in_the_readme_docs_and_configs_is_its_service_default():
    """A line that names an emulator (or the daq driver's endpoint) uses an emulator's port,
    never the control channel's or the telemetry's: the clash this module ended."""
    emulators = {port(endpoints.DAQ_EMULATOR), port(endpoints.CAN_EMULATOR)}
    files = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")),
             *sorted(CONFIGS.glob("*.toml"))]
    seen = 0
    for path in files:
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for found in re.findall(r"tcp://127\.0\.0\.1:(\d+)", line):
                seen += 1
                where = f"{path.name}:{n}: {line.strip()}"
                assert int(found) in {port(e) for e in DEFAULTS.values()}, where
                if re.search(r"emulator|driver\.daq", line, re.I) and "rtloop status" not in line:
                    assert int(found) in emulators, where
    assert seen >= 8


# ---------------------------------------------------------------------------- the wrong service


@pytest.fixture
def emulator_endpoint():
    """A DAQ emulator (the real server) in a thread on a free loopback port."""
    config = load_emulator_config(STEP)
    server = DaqServer(make_card(config, parse_settings(config)), "lockstep", 0.005,
                       "tcp://127.0.0.1:*")
    done = threading.Event()
    thread = threading.Thread(target=server.serve, args=(done.is_set,), daemon=True)
    thread.start()
    yield server.endpoint
    done.set()
    thread.join(5)
    server.close()


@pytest.mark.parametrize("command", [["status"], ["stop"], ["get", "joints.joint1.vmax"],
                                     ["set", "joints.joint1.vmax", "10"]])
def test_rtloop_control_commands_pointed_at_an_emulator_say_so_and_exit_3(
        emulator_endpoint, command, capsys):
    code = main([*command, "--endpoint", emulator_endpoint])
    err = capsys.readouterr().err
    assert code == ExitCode.DRIVER == 3
    assert f"{emulator_endpoint} is an rtloop emulator, not a run's control channel" in err
    assert err.count("\n") == 1  # one line


@pytest.fixture
def control_endpoint(tmp_path):
    """A run's control channel (on a loop that is not ticking) on a free loopback port."""
    config = load_config(STEP)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    channel = ControlChannel(loop, "tcp://127.0.0.1:*")
    channel.start()
    yield channel.endpoint
    channel.close()


def test_the_daq_driver_pointed_at_a_control_channel_says_so(control_endpoint):
    config = load_config(STEP, ['driver.kind="daq"', f'driver.daq.endpoint="{control_endpoint}"'])
    driver = make_driver(config)
    with pytest.raises(DriverError) as raised:
        driver.open()
    driver.close()
    assert str(raised.value) == (f"{control_endpoint} is a run's control channel, "
                                 "not an rtloop emulator")
    assert raised.value.exit_code == ExitCode.DRIVER


def test_a_taken_port_says_what_holds_it_and_how_to_choose_another(control_endpoint, capsys):
    """Exit 9 names the holder when it can tell (a run's control channel answers a status
    request; any other listener by its pid, from /proc) and the option and key that choose
    another endpoint; one line."""
    code = main(["run", str(STEP), *OFFLINE_ARGS, "--no-log", "--control", control_endpoint])
    err = capsys.readouterr().err
    assert code == ExitCode.ENDPOINT and err.count("\n") == 1, err
    assert f"cannot open the control channel on {control_endpoint}: Address already in use" \
           in err and "; held by another rtloop run (its control channel answers there); " \
           "choose another with --control ENDPOINT or [control] endpoint in the config" in err
    with socket.socket() as listener:  # not ZeroMQ: found by its pid
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        taken = f"tcp://127.0.0.1:{listener.getsockname()[1]}"
        code = main(["run", str(STEP), *OFFLINE_ARGS, "--no-log", "--telemetry", taken])
    err = capsys.readouterr().err
    assert code == ExitCode.ENDPOINT and err.count("\n") == 1, err
    assert f"held by another process (pid {os.getpid()}: " in err
    assert "choose another with --telemetry ENDPOINT or [telemetry] endpoint" in err


def test_a_taken_port_is_said_after_the_config_check_without_the_design(capsys):
    """The run's endpoints are looked at first, from [telemetry], [control] and the options;
    a taken port is exit 9 once the config is checked (a bad config is exit 2 first, whatever
    the port), without the controllers' design (a plugin's design that fails is left for the
    run that can start to find)."""
    busy = zmq.Context.instance().socket(zmq.PUB)
    busy.setsockopt(zmq.LINGER, 0)
    busy.bind("tcp://127.0.0.1:*")
    taken = busy.getsockopt_string(zmq.LAST_ENDPOINT)
    ways = (["--telemetry", taken], ["--control", taken],
            ["--set", f"telemetry.endpoint={json.dumps(taken)}", "--set", "telemetry.enabled=true"],
            ["--set", f"control.endpoint={json.dumps(taken)}", "--set", "control.enabled=true"])
    try:
        for way in ways:
            code = main(["run", str(STEP), *OFFLINE_ARGS, "--no-log", *way])
            err = capsys.readouterr().err
            assert code == ExitCode.ENDPOINT, err
            assert f"{taken}: Address already in use" in err and "not starting" in err
        for key in ("joints.joint1.controller.rac.K=[1.0]", "telemetry.decimation=0",
                    'control.endpoint="udp://x"', "telemetry.nonsense=1", "run.period=-1"):
            for way in ways[:2]:
                code = main(["run", str(STEP), *OFFLINE_ARGS, "--no-log", *way, "--set", key])
                err = capsys.readouterr().err
                assert code == ExitCode.CONFIG and key.split("=")[0] in err, err
    finally:
        busy.close(0)


@pytest.mark.parametrize("holder", ["plain socket", "publisher", "curve server"])
def test_a_holder_that_cannot_answer_is_told_without_waiting_for_a_reply(holder):
    """What holds a port is asked with a status request; a listener that is no ZeroMQ peer, a
    socket that cannot reply (a PUB) or a CURVE server that refuses the handshake is told
    from /proc at once, not after the request's timeout (an hour here: a hang if waited)."""
    context = zmq.Context()
    with socket.socket() as listener:
        if holder == "plain socket":
            listener.bind(("127.0.0.1", 0))
            listener.listen()
            endpoint = f"tcp://127.0.0.1:{listener.getsockname()[1]}"
        else:
            sock = context.socket(zmq.PUB if holder == "publisher" else zmq.REP)
            sock.setsockopt(zmq.LINGER, 0)
            if holder == "curve server":
                public, secret = zmq.curve_keypair()
                sock.curve_server = True
                sock.curve_secretkey = secret
            sock.bind("tcp://127.0.0.1:*")
            endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        try:
            start = time.monotonic()
            said = endpoints.holder(endpoint, timeout_ms=3_600_000)
            assert time.monotonic() - start < 60  # a hang guard: it returns in milliseconds
            assert said.startswith(f"another process (pid {os.getpid()}: "), said
        finally:
            if holder != "plain socket":
                sock.close(0)
            context.term()


@pytest.fixture
def foreign_endpoint():
    """A REP socket that answers every request with a map that names no service."""
    context = zmq.Context()
    sock = context.socket(zmq.REP)
    sock.setsockopt(zmq.RCVTIMEO, 100)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind("tcp://127.0.0.1:*")
    endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    done = threading.Event()

    def serve() -> None:
        while not done.is_set():
            with contextlib.suppress(zmq.Again):
                sock.recv()
                sock.send(msgpack.packb({"ok": True, "value": None, "protocol": 1}))
    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    yield endpoint
    done.set()
    thread.join(5)
    sock.close(0)
    context.term()


def test_clients_refuse_a_server_that_names_no_service(foreign_endpoint):
    with pytest.raises(WrongService, match="is no rtloop service, not a run's control channel"):
        request(foreign_endpoint, {"op": "status"})
    config = load_config(STEP, ['driver.kind="daq"', f'driver.daq.endpoint="{foreign_endpoint}"'])
    driver = make_driver(config)
    with pytest.raises(DriverError, match="is no rtloop service, not an rtloop emulator"):
        driver.open()
    driver.close()


# ---------------------------------------------------------------------------- side by side


def ephemeral_endpoint() -> str:
    """A loopback endpoint on a port the kernel just gave out (and took back): free, and none
    of the defaults, which a user's run on this machine may hold."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def wait_for(what, check, seconds: float = 60.0):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what}: not within {seconds:g} s")


@pytest.mark.realtime
def test_the_emulator_and_a_run_with_its_control_channel_side_by_side(tmp_path):
    """`rtloop emulator configs/step.toml` and `rtloop run ... --set driver.kind=daq
    --set driver.daq.endpoint=<the emulator's> --control <endpoint>`, both on tcp, on ports of
    their own (the defaults are a user's; that they differ is the first test here); `rtloop
    status` reaches the run, and pointed at the emulator says what answered."""
    emulator = subprocess.Popen([*RTLOOP, "emulator", str(STEP), "--endpoint", "tcp://127.0.0.1:*"],
                                cwd=ROOT, text=True, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
    run = None
    control = ephemeral_endpoint()
    try:
        ready = json.loads(emulator.stdout.readline() or "{}")
        assert ready, emulator.stderr.read()
        daq = ready["endpoint"]
        assert daq.startswith("tcp://127.0.0.1:")
        run = subprocess.Popen([*RTLOOP, "run", str(STEP), "--set", 'driver.kind="daq"',
                                "--set", f'driver.daq.endpoint="{daq}"',
                                "--set", "telemetry.enabled=false",
                                "--control", control, "--duration", "3600", "--no-log"],
                               cwd=ROOT, text=True, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)

        def status() -> dict | None:
            assert run.poll() is None, run.communicate()[1]
            done = subprocess.run([*RTLOOP, "status", "--endpoint", control], cwd=ROOT,
                                  capture_output=True, text=True, timeout=30)
            return json.loads(done.stdout) if done.returncode == 0 else None
        state = wait_for("the run's control channel answers", status)
        assert state["state"] in ("armed", "running")
        wait_for("the run ticks through the emulator", lambda: status()["tick"] > 0)
        wrong = subprocess.run([*RTLOOP, "status", "--endpoint", daq],
                               cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert wrong.returncode == 3
        assert wrong.stderr.strip() == f"rtloop: {daq} is an rtloop emulator, not a run's " \
                                       "control channel"
        assert subprocess.run([*RTLOOP, "stop", "--endpoint", control], cwd=ROOT,
                              capture_output=True, timeout=30).returncode == 0
        out, err = run.communicate(timeout=60)
        assert run.returncode == ExitCode.INTERRUPTED, err
        assert emulator.poll() is None  # the emulator serves on, for the next run
    finally:
        for process in (run, emulator):
            if process is not None and process.poll() is None:
                process.terminate()
                process.wait(10)
        for process in (run, emulator):
            if process is not None:
                for pipe in (process.stdout, process.stderr):
                    if pipe is not None:
                        pipe.close()
