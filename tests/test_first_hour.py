"""The mission's shape by default, and a first hour without surprises, point by point.

Each test is one thing a new user meets trying the README and the docs; each fails if its fix
is undone.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import threading
import time
import tomllib

import msgpack
import numpy as np
import pytest
import scipy.io
import zmq
from helpers_telemetry import on_a_terminal

from rtloop.config.schema import load_config
from rtloop.errors import ConfigError, ExitCode
from rtloop.runner.runlog import export_mat, read_log
from rtloop.tools import compare
from rtloop.tools.cli import build_parser, main
from runs import CONFIGS, OFFLINE, OFFLINE_ARGS, ROOT

PYTHON = sys.executable
README = (ROOT / "README.md").read_text()
DOCS = ROOT / "docs"
PAGES = {p.relative_to(DOCS).as_posix(): p.read_text() for p in sorted(DOCS.rglob("*.md"))}
MISSION_CONFIGS = ("step.toml", "step_without_rac.toml", "cycloid.toml", "two_link.toml")


def _rtloop(*args, cwd=ROOT, timeout=120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "rtloop", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, **kw)


# ------------------------------------------------------------------ 1. the default is the mission


@pytest.mark.parametrize("name", MISSION_CONFIGS)
def test_the_shipped_experiments_run_the_mission_by_default(name):
    config = load_config(CONFIGS / name)
    assert config.run.clock == "realtime" and config.run.period == 0.005
    assert config.driver_kind == "daq" and config.driver.endpoint is None  # a spawned child
    assert config.telemetry.enabled and config.telemetry.endpoint == "tcp://127.0.0.1:9872"
    offline = load_config(CONFIGS / name, OFFLINE)  # and the fast shape is one key away
    assert (offline.run.clock, offline.driver_kind, offline.telemetry.enabled) == \
        ("lockstep", "inprocess", False)


def test_rtloop_watch_listens_where_the_shipped_configs_publish():
    watch = build_parser()._subparsers._group_actions[0].choices["watch"]
    endpoint = next(a for a in watch._actions if a.dest == "endpoint").default
    assert endpoint == load_config(CONFIGS / "step.toml").telemetry.endpoint


def test_a_lockstep_summary_names_what_ran_and_prints_no_deadline_statistics(tmp_path, capsys):
    log = tmp_path / "run.rtlog"
    assert main(["run", str(CONFIGS / "step.toml"), *OFFLINE_ARGS, "--duration", "0.5",
                 "--log", str(log)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == ("driver inprocess (the plant in this process), plant identified, clock "
                      "lockstep (virtual time, as fast as it computes), period 5 ms")
    text = "\n".join(out)
    for deadline_words in ("lateness", "overruns", "missed", "tick compute", "real-time set-up"):
        assert deadline_words not in text
    assert "lockstep has no deadlines" in text
    assert out[-1] == f"next: rtloop plot {log}"


@pytest.mark.realtime
def test_a_realtime_summary_names_the_spawned_emulator_and_gives_its_timing(tmp_path, capsys):
    log = tmp_path / "run.rtlog"
    assert main(["run", str(CONFIGS / "step.toml"), "--duration", "0.1", "--log", str(log),
                 "--set", "telemetry.enabled=false", "--set", "run.realtime.mlockall=false"]) == 0
    out = capsys.readouterr().out.splitlines()
    first = re.fullmatch(r"driver daq \(emulator process pid (\d+) spawned for the run\), plant "
                         r"identified, clock realtime \(paced at the period\), period 5 ms",
                         out[0])
    assert first and int(first.group(1)) != os.getpid()
    assert any(line.strip().startswith("wake-up lateness") for line in out)
    assert out[-1] == f"next: rtloop plot {log}"
    assert read_log(log).header["clock"] == "realtime"


def test_a_telemetry_or_control_endpoint_in_use_is_one_line_exit_9_before_the_run(tmp_path):
    busy = zmq.Context.instance().socket(zmq.PUB)
    busy.bind("tcp://127.0.0.1:*")  # a free port, now taken (an ipc bind would steal the path)
    endpoint = busy.getsockopt_string(zmq.LAST_ENDPOINT)
    try:
        log = tmp_path / "never.rtlog"
        for option in (["--telemetry", endpoint], ["--control", endpoint]):
            done = _rtloop("run", CONFIGS / "step.toml", *OFFLINE_ARGS, *option, "--log", log)
            assert done.returncode == ExitCode.ENDPOINT == 9, done.stderr
            assert len(done.stderr.splitlines()) == 1 and "not starting" in done.stderr
            assert not log.exists()
    finally:
        busy.close(0)


# ------------------------------------------------------------ 3. PlotJuggler across reruns


@pytest.mark.realtime
def test_the_telemetry_time_goes_on_from_one_run_to_the_next(tmp_path):
    """Two realtime runs on one endpoint: each message's `stamp` is the run's wall-clock start
    + t (constant offset within a run), and the rerun's stamps all come after the first run's,
    while `t` restarts at 0 (so PlotJuggler's buffer, keyed on `stamp`, keeps both in order)."""
    endpoint = f"ipc://{tmp_path}/t.ipc"
    runs = []
    for _ in range(2):
        sub = zmq.Context.instance().socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, b"rtloop")
        sub.setsockopt(zmq.RCVHWM, 100_000)
        sub.connect(endpoint)
        try:
            assert main(["run", str(CONFIGS / "step.toml"), *OFFLINE_ARGS, "--clock",
                         "realtime", "--duration", "0.2", "--no-log", "--telemetry", endpoint,
                         "--set", "telemetry.wait_for_subscriber=10",
                         "--set", "run.overrun.policy=catch_up",  # a loaded machine: no skips
                         "--set", "run.realtime.mlockall=false"]) == 0
            messages = []
            while sub.poll(1000):
                messages.append(msgpack.unpackb(sub.recv_multipart()[1]))
        finally:
            sub.close(0)
        runs.append(messages)
    for messages in runs:
        seqs = [m["seq"] for m in messages]
        assert len(seqs) >= 30 and seqs == list(range(seqs[0], 40))
        starts = {m["run_start"] for m in messages}
        assert len(starts) == 1
        for m in messages:
            assert m["t"] == m["seq"] * 0.005 or m["t"] == pytest.approx(m["seq"] * 0.005)
            assert m["stamp"] == m["run_start"] + m["t"]
    first, second = runs
    assert second[0]["stamp"] > first[-1]["stamp"]
    assert abs(first[0]["run_start"] - time.time()) < 3600  # the wall clock, not a counter


# ----------------------------------------------------------------------------- 4. MATLAB names


@pytest.mark.parametrize("name", ["t", "data", "column_names", "stamp", "seq", "timing",
                                  "columns", "plot", "pi", "end", "2nd", "left-arm", "a b"])
def test_a_joint_name_that_would_clash_is_refused_with_file_and_key(name):
    with pytest.raises(ConfigError) as info:
        load_config(CONFIGS / "step.toml", [*OFFLINE, f'joints={{"{name}" = {{}}}}'])
    assert info.value.key == f"joints.{name}" and "joint name" in info.value.problem


def test_no_exported_mat_name_shadows_a_built_in_or_a_joint(tmp_path):
    # a log from before the check, with a joint called t: the time vector stays the time
    log_path = tmp_path / "old.rtlog"
    header = {"format": "rtloop-log", "version": 1, "columns": ["t", "t.position",
                                                                "data.position"]}
    log_path.write_bytes(b"".join(msgpack.packb(o) for o in (
        header, [0.0, 1.0, 2.0], [0.005, 3.0, 4.0], {"end": {}})))
    export_mat(read_log(log_path), tmp_path / "old.mat")
    mat = scipy.io.loadmat(tmp_path / "old.mat", squeeze_me=True, struct_as_record=False)
    assert list(mat["t"]) == [0.0, 0.005]
    assert list(mat["joint_t"].position) == [1.0, 3.0]
    assert list(mat["joint_data"].position) == [2.0, 4.0]
    assert mat["data"].shape == (2, 3)
    for builtin in ("columns", "rows", "size", "length"):
        assert builtin not in mat


# ----------------------------------------------------------- 5. the first hour, point by point


def test_keys_refuses_to_overwrite_a_pair_without_force(tmp_path, capsys):
    assert main(["keys", str(tmp_path / "keys"), "--name", "server"]) == 0
    public = (tmp_path / "keys" / "server.key").read_bytes()
    secret = (tmp_path / "keys" / "server.key_secret").read_bytes()
    assert main(["keys", str(tmp_path / "keys"), "--name", "server"]) == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err and len(err.splitlines()) == 1
    assert (tmp_path / "keys" / "server.key").read_bytes() == public
    assert (tmp_path / "keys" / "server.key_secret").read_bytes() == secret
    (tmp_path / "keys" / "server.key").unlink()  # half a pair is still a pair: refused
    assert main(["keys", str(tmp_path / "keys"), "--name", "server"]) == ExitCode.CONFIG
    assert main(["keys", str(tmp_path / "keys"), "--name", "server", "--force"]) == 0
    assert (tmp_path / "keys" / "server.key_secret").read_bytes() != secret


def test_gitignore_keeps_keys_runs_and_models_out_of_git():
    paths = ["keys/server.key_secret", "keys/lab-pc.key", "configs/keys/x.key_secret",
             "allowed/lab-pc.key", "runs/step-1.rtlog", "models/identified.toml",
             "run.mcap", ".venv/bin/python"]
    done = subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.stdout.split() == paths
    kept = subprocess.run(["git", "check-ignore", "--no-index", "configs/step.toml",
                           "rtloop/tools/cli.py"], cwd=ROOT, capture_output=True, text=True)
    assert kept.stdout == ""


def _code_lines(page: str) -> list[str]:
    """The lines of a page's fenced code blocks."""
    return [line.strip() for block in re.findall(r"^```\w*\n(.*?)^```$", page, re.M | re.S)
            for line in block.splitlines()]


def _docs_curve_example() -> tuple[list[str], str, list[str]]:
    """The CURVE how-to's example: its shell commands, the config's curve line and the
    client's key options."""
    page = PAGES["how-to/curve.md"]
    lines = _code_lines(page)
    commands = [line.split("#")[0].strip() for line in lines
                if line.startswith(("rtloop keys", "mkdir"))]
    curve = next(line for line in lines if line.startswith("curve = { secret_key"))
    client = re.search(r"(--curve-key \S+) (--server-key \S+)", page)
    return commands, curve, " ".join(client.groups()).split()


def test_the_docs_curve_example_works_as_written_from_the_repository_root(tmp_path):
    """In a copy of the repository's layout: the CURVE how-to's key commands, its [control]
    table in a config under configs/ (its paths relative to configs/), a run from the root, and
    `rtloop status` with the client's keys as the page gives them (relative to the root)."""
    commands, curve, client_keys = _docs_curve_example()
    assert len(commands) == 3
    (tmp_path / "configs").mkdir()
    for command in commands:  # as written, from the root
        argv = shlex.split(command.replace("rtloop ", f"{shlex.quote(PYTHON)} -m rtloop "))
        for part in " ".join(argv).split(" && "):
            subprocess.run(shlex.split(part), cwd=tmp_path, check=True, capture_output=True)
    port = _free_port()
    config = (CONFIGS / "step.toml").read_text() + (
        f'\n[control]\nenabled = true\nendpoint = "tcp://127.0.0.1:{port}"\n{curve}\n')
    (tmp_path / "configs" / "remote.toml").write_text(config)
    run = subprocess.Popen([PYTHON, "-m", "rtloop", "run", "configs/remote.toml",
                            "--set", 'driver.kind="inprocess"', "--set",
                            "telemetry.enabled=false", "--duration", "60", "--no-log",
                            "--set", "run.realtime.mlockall=false"],
                           cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        client = ["--endpoint", f"tcp://127.0.0.1:{port}", *client_keys]
        deadline = time.monotonic() + 60
        while True:
            status = _rtloop("status", *client, "--timeout", "500", cwd=tmp_path)
            if status.returncode == 0 or run.poll() is not None or time.monotonic() > deadline:
                break
        assert status.returncode == 0, (status.stderr, run.poll())
        assert json.loads(status.stdout)["state"] == "running"
        stranger = _rtloop("status", "--endpoint", f"tcp://127.0.0.1:{port}", "--timeout",
                           "300", cwd=tmp_path)  # no keys: told which it needs
        assert stranger.returncode == ExitCode.CONFIG
        assert "admits only CURVE clients" in stranger.stderr and "--curve-key" in stranger.stderr
        assert _rtloop("stop", *client, cwd=tmp_path).returncode == 0
        assert run.wait(timeout=30) == ExitCode.INTERRUPTED
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        run.stdout.close()
        run.stderr.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_identify_writes_where_its_help_and_the_docs_say(tmp_path):
    """No --out and no [identify] out: models/<config name>.toml of the current directory;
    [identify] out in the config: relative to the config's folder; --out: to the current
    directory; as `rtloop identify --help`, the README and the identify how-to say."""
    helptext = build_parser()._subparsers._group_actions[0].choices["identify"].format_help()
    helptext = " ".join(helptext.split())
    assert "[identify] out key, relative to the config's folder" in helptext
    for name, text in {"README.md": README, **PAGES}.items():
        assert "identify.out" not in text, name
    page = " ".join(PAGES["how-to/identify.md"].split())
    assert "else to the config's `[identify] out` key (relative to the config's folder)" in page
    short = ["--set", "identify.steps=[0.3, 0.6]", "--set", "identify.validation_steps=[0.4]"]
    done = _rtloop("identify", CONFIGS / "identify.toml", *short, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "models" / "identify.toml").is_file()
    assert "  model: models/identify.toml" in done.stdout.splitlines()
    (tmp_path / "configs").mkdir()
    shutil.copy(CONFIGS / "identify.toml", tmp_path / "configs" / "mine.toml")
    done = _rtloop("identify", "configs/mine.toml", *short, "--set", 'identify.out="m.toml"',
                   cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "configs" / "m.toml").is_file() and not (tmp_path / "m.toml").exists()
    done = _rtloop("identify", "configs/mine.toml", *short, "--set", 'identify.out="m.toml"',
                   "--out", "here.toml", cwd=tmp_path)
    assert done.returncode == 0 and (tmp_path / "here.toml").is_file()


def test_run_logs_follow_the_one_rule_for_relative_paths(tmp_path):
    (tmp_path / "configs").mkdir()
    shutil.copy(CONFIGS / "step.toml", tmp_path / "configs" / "s.toml")
    common = ["run", "configs/s.toml", *OFFLINE_ARGS, "--duration", "0.05"]
    assert _rtloop(*common, cwd=tmp_path).returncode == 0  # no run.out: runs/ here
    assert len(list((tmp_path / "runs").glob("s-*.rtlog"))) == 1
    assert _rtloop(*common, "--set", 'run.out="logs"', cwd=tmp_path).returncode == 0
    assert len(list((tmp_path / "configs" / "logs").glob("s-*.rtlog"))) == 1  # its folder
    assert _rtloop(*common, "--set", 'run.out="logs"', "--out", "mine",
                   cwd=tmp_path).returncode == 0
    assert len(list((tmp_path / "mine").glob("s-*.rtlog"))) == 1  # an option: here
    assert not (CONFIGS / "runs").exists()
    for name in ("step", "step_without_rac", "cycloid", "two_link", "identify", "can_step"):
        raw = tomllib.loads((CONFIGS / f"{name}.toml").read_text())
        assert "out" not in raw["run"] and "out" not in raw.get("identify", {})


def test_compare_with_no_cluster_listening_is_one_line_exit_3(tmp_path):
    assert compare.CLUSTER_TIMEOUT <= 5  # "within a few seconds"
    done = _rtloop("compare", CONFIGS / "step.toml", "--set", "run.duration=0.5", "--cluster",
                   f"tcp://127.0.0.1:{_free_port()}", timeout=60)
    assert done.returncode == ExitCode.DRIVER, done.stderr
    assert len(done.stderr.splitlines()) == 1 and "no Dask scheduler answers" in done.stderr
    assert "Traceback" not in done.stderr


def test_compare_shows_progress_names_logs_and_legends_after_the_variants(tmp_path):
    keep = tmp_path / "logs"
    code, text = on_a_terminal([PYTHON, "-m", "rtloop", "compare",
                                 str(CONFIGS / "step.toml"), "--set", "run.duration=1",
                                 "--variant", "pid", "joints.joint1.controller.kind=pid",
                                 "--keep", str(keep)])
    assert code == 0, text
    assert "[1/2]" in text and "[2/2]" in text  # progress, on a terminal
    assert sorted(p.name for p in keep.glob("*.rtlog")) == ["00-step.rtlog", "01-pid.rtlog"]
    piped = _rtloop("compare", CONFIGS / "step.toml", "--set", "run.duration=1")
    assert "[1/1]" not in piped.stdout  # not through a pipe
    cases = compare.expand_cases([str(CONFIGS / "step.toml")],
                                 [["pid", "joints.joint1.controller.kind=pid"]], [],
                                 ["run.duration=1"])
    results = compare.run_cases(cases, tmp_path)
    figure = compare.build_comparison_figure(results)
    response, error, voltage = figure.axes
    for ax in (response, error, voltage):
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert {"step", "pid"} <= set(labels)
    # the error line is rtloop plot's: xi = q - yd (sign and reference)
    log = results[0].log
    line = next(ln for ln in error.get_lines() if ln.get_label() == "step")
    np.testing.assert_array_equal(line.get_ydata(), log.column("joint1.position")
                                  - log.column("joint1.desired"))
    assert "xi = q - yd" in error.get_title()


def test_a_run_that_fails_before_its_first_tick_is_one_line_and_leaves_no_log(tmp_path):
    log = tmp_path / "never.rtlog"
    done = _rtloop("run", CONFIGS / "step.toml", *OFFLINE_ARGS, "--set", 'driver.kind="daq"',
                   "--set", f'driver.daq.endpoint="ipc://{tmp_path}/nobody.ipc"', "--log", log)
    assert done.returncode == ExitCode.DRIVER
    assert len(done.stderr.splitlines()) == 1 and "nothing ran" in done.stderr
    assert done.stdout == ""  # no block of zero statistics
    assert not log.exists()


def test_rtloop_help_lists_every_command_on_a_line_of_its_own():
    parser = build_parser()
    text = parser.format_help()
    assert "``" not in text
    commands = parser._subparsers._group_actions[0].choices
    assert len(commands) >= 13
    for name in commands:
        assert re.search(rf"^    {name} +\S.*$", text, re.M), name
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == "COMMAND")
    listed = [line for line in lines[start + 1:] if line.startswith("    ")]
    assert len(listed) == len(commands)  # one line each, none wrapped


@pytest.mark.parametrize("command", ["get", "set", "stop", "status", "keys"])
def test_the_small_commands_document_their_arguments_and_defaults(command):
    sub = build_parser()._subparsers._group_actions[0].choices[command]
    for action in sub._actions:
        if action.dest in ("help",):
            continue
        assert action.help, f"rtloop {command}: {action.dest} has no help"
    text = " ".join(sub.format_help().split())
    if command == "keys":
        assert "default rtloop" in text and "--force" in text
    else:
        assert "default tcp://127.0.0.1:9873" in text and "default 2000" in text


@pytest.mark.parametrize("command", [["get", "joints.joint1.position"],
                                     ["set", "joints.joint1.controller.K", "[64, 16]"],
                                     ["stop"], ["status"]])
def test_the_control_commands_exit_3_when_nothing_answers(tmp_path, command):
    done = _rtloop(*command, "--endpoint", f"ipc://{tmp_path}/nobody.ipc", "--timeout", "200")
    assert done.returncode == ExitCode.DRIVER, done.stderr
    assert "no rtloop run answers" in done.stderr and len(done.stderr.splitlines()) == 1


def test_the_readme_says_python_3_11_the_venv_line_and_the_tutorial_the_full_synopsis():
    assert "Python >= 3.11" in README
    assert "python3 -m venv .venv && . .venv/bin/activate" in README
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.11"
    tutorial = PAGES["tutorial.md"]
    assert "python3 -m venv .venv && . .venv/bin/activate" in tutorial
    synopsis = next(block for block in re.findall(r"^```\w*\n(.*?)^```$", tutorial,
                                                  re.M | re.S)
                    if block.startswith("rtloop run CONFIG"))
    for option in ("--control", "--telemetry", "--plot", "--clock", "--set", "--summary"):
        assert option in synopsis
    for text in (README, tutorial):
        assert "relative to the current directory" in text
    # no sentence ends in a colon with a heading right after it
    for name, text in {"README.md": README, **PAGES}.items():
        assert not re.search(r":\n#+ ", text), name
    vesc = PAGES["how-to/vesc.md"]
    speed = vesc.index("Speed figures of the link")
    assert re.search(r"\d+ us median", vesc[speed:speed + 400])


def test_pyproject_license_is_an_spdx_string():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert data["project"]["license"] == "MIT"
    requires = data["build-system"]["requires"]
    assert any(r.replace(" ", "").startswith("setuptools>=77") for r in requires)


# ------------------------------------------------------------------ the CAN drive's errors


class _ResettingSocketcand:
    """A socketcand server that does the handshake, then resets the connection at the first
    frame: python-can's client raises (and logs) its error with a traceback in the message."""

    def __init__(self) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        import struct

        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            with conn:
                try:
                    conn.sendall(b"< hi >")
                    data = b""
                    for reply_after in (b"open", b"rawmode"):
                        while reply_after not in data:
                            chunk = conn.recv(4096)
                            if not chunk:
                                raise ConnectionError
                            data += chunk
                        conn.sendall(b"< ok >")
                    conn.recv(4096)  # the first frame (the PING)
                    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER,
                                    struct.pack("ii", 1, 0))  # close with a RST
                except (ConnectionError, OSError):
                    continue

    def close(self) -> None:
        self.listener.close()


def test_a_can_error_is_one_line_without_python_can_s_traceback(tmp_path):
    server = _ResettingSocketcand()
    try:
        done = _rtloop("run", CONFIGS / "can_step.toml", "--duration", "0.5", "--no-log",
                       "--set", "driver.can.spawn_emulator=false",
                       "--set", f"driver.can.port={server.port}", timeout=60)
    finally:
        server.close()
    assert done.returncode == ExitCode.DRIVER, done.stderr
    assert len(done.stderr.splitlines()) == 1, done.stderr
    assert "Traceback" not in done.stderr and "Traceback" not in done.stdout
    assert "CAN" in done.stderr or "socketcand" in done.stderr

