"""Every input bounded: TOML nesting from files, --set and the control channel;
the files a config names (table CSVs, model files); physics_step. Each attack as a test: refused
in one line, exit 2, no traceback, never echoing a file's contents, never hanging, and the
control channel still answering after it."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from runs import CONFIGS, OFFLINE, OFFLINE_ARGS

from drivers import make_driver
from rtloop.config.schema import load_config
from rtloop.core.clock import LockstepClock
from rtloop.core.loop import Loop
from rtloop.errors import ConfigError, ExitCode
from rtloop.runner.control_channel import ControlChannel, request
from rtloop.settings.declare import MAX_DEPTH, parse_override, parse_toml, read_text_file
from rtloop.tools.cli import main

STEP = CONFIGS / "step.toml"
DEEP = 500


def one_line_config_error(capsys, *argv: str) -> str:
    code = main(list(argv))
    err = capsys.readouterr().err
    assert code == ExitCode.CONFIG, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


# ---------------------------------------------------------------------------- nesting


@pytest.mark.parametrize("nested", [
    "x = " + "[" * DEEP + "1" + "]" * DEEP,
    "x = " + "{a = " * DEEP + "1" + "}" * DEEP,
    ".".join(["a"] * DEEP) + " = 1",
    "[" + ".".join(["t"] * DEEP) + "]",
    "x = " + "[" * 100_000,  # unbalanced too: still one line, no RecursionError
])
def test_a_config_nested_500_deep_is_one_line_exit_2(tmp_path, capsys, nested):
    path = tmp_path / "deep.toml"
    path.write_text(STEP.read_text() + "\n[deep]\n" + nested + "\n")
    err = one_line_config_error(capsys, "run", str(path))
    assert str(path) in err and ("nested deeper" in err or "not valid TOML" in err)


@pytest.mark.parametrize("override", [
    "joints.joint1.vmax=" + "[" * DEEP + "1" + "]" * DEEP,
    "joints.joint1.vmax=" + "{a=" * DEEP + "1" + "}" * DEEP,
    "joints." + ".".join(["a"] * DEEP) + "=1",
])
def test_a_set_nested_500_deep_is_one_line_exit_2(capsys, override):
    err = one_line_config_error(capsys, "run", str(STEP), *OFFLINE_ARGS, "--set", override)
    assert "nested deeper" in err or "more than 32 parts" in err


@settings(max_examples=80, deadline=None)
@given(st.recursive(st.integers() | st.text(max_size=3),
                    lambda children: st.lists(children, max_size=3)
                    | st.dictionaries(st.text("abc", min_size=1, max_size=2), children,
                                      max_size=3), max_leaves=60),
       st.integers(0, 60))
def test_any_nesting_parses_within_the_depth_or_is_a_config_error(value, wrap):
    text = "[" * wrap + repr(value).replace("'", '"').replace(": ", " = ") + "]" * wrap
    try:
        data = parse_override(f"k={text}")[1]
    except ConfigError as exc:
        assert "nested deeper" in exc.problem
        return
    from rtloop.settings.declare import depth

    assert depth(data) <= MAX_DEPTH


@pytest.fixture
def channel(tmp_path):
    config = load_config(STEP, OFFLINE)
    loop = Loop(config, make_driver(config), LockstepClock(config.run.period))
    control = ControlChannel(loop, f"ipc://{tmp_path}/control")
    control.start()
    yield loop, control
    control.close()


@pytest.mark.parametrize("key, value, words", [
    ("joints.joint1.vmax", "[" * DEEP + "1" + "]" * DEEP, "nested deeper"),
    ("joints.joint1.reference", "{a=" * DEEP + "1" + "}" * DEEP, "nested deeper"),
    ("joints.joint1." + ".".join(["a"] * DEEP), "1", "more than 32 parts"),
    ("joints.joint1.reference", '{kind = "table", file = "/etc/shadow"}',
     "read only from a config file"),
    ("joints.joint1.reference", '{kind = "table", file = "step.toml"}',
     "read only from a config file"),
])
def test_the_control_channel_refuses_in_one_line_and_still_answers(channel, key, value, words):
    loop, control = channel
    reply = request(control.endpoint, {"op": "set", "key": key, "value": value})
    assert reply["ok"] is False and words in reply["error"]
    assert "\n" not in reply["error"] and len(reply["error"]) < 400
    assert not loop.changes
    status = request(control.endpoint, {"op": "status"})
    assert status["ok"] is True and status["value"]["rejected"] >= 1
    assert request(control.endpoint, {"op": "stop"})["ok"] is True


# ---------------------------------------------------------------------------- table files


@pytest.fixture
def tree(tmp_path):
    """A config in its own directory, with a good table beside it; ``outside`` beside that."""
    here = tmp_path / "config"
    here.mkdir()
    shutil.copy(STEP, here / "step.toml")
    (here / "traj.csv").write_text("t,q\n0,0\n1,0.5\n2,1\n")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "traj.csv").write_text("t,q\n0,0\n1,0.5\n")
    return here


def load_table(tree: Path, file: str, *overrides: str):
    return load_config(tree / "step.toml", [
        f'joints.joint1.reference={{kind = "table", file = "{file}"}}', *overrides])


def test_a_table_beside_the_config_is_read(tree):
    os.symlink(tree / "traj.csv", tree / "link.csv")  # a symlink within the tree is fine
    for name in ("traj.csv", "link.csv", str(tree / "traj.csv")):
        assert load_table(tree, name).joints[0].reference.value(1.5) == pytest.approx(0.75)


def refused(tree: Path, file: str, *overrides: str) -> str:
    """The one-line message of the ConfigError, within a bounded time (a FIFO must not hang)."""
    outcome: list = []

    def attempt() -> None:
        try:
            load_table(tree, file, *overrides)
            outcome.append(None)
        except ConfigError as exc:
            outcome.append(str(exc))

    thread = threading.Thread(target=attempt, daemon=True)
    thread.start()
    thread.join(10.0)
    assert not thread.is_alive(), f"reading {file} hangs"
    message = outcome[0]
    assert message is not None, f"{file} was read"
    assert "\n" not in message and "joints.joint1.reference.file" in message
    return message


def test_etc_shadow_is_refused_without_its_contents(tree):
    assert "outside the config's directory" in refused(tree, "/etc/shadow")
    if not os.access("/etc/shadow", os.R_OK):
        return
    # Even where the config allows /etc (and the run can read it), no line comes back.
    message = refused(tree, "/etc/shadow", 'run.table_dirs=["/etc"]')
    message = message.split("reference.file: ", 1)[1]  # past the config's path
    assert message == "row 2 is not two numbers"  # row 1 passed as a header
    for line in Path("/etc/shadow").read_text().splitlines():
        for field in line.split(":"):
            if len(field) > 3:
                assert field not in message


def test_dev_zero_is_refused_at_once(tree):
    assert "outside the config's directory" in refused(tree, "/dev/zero")
    assert "is a device" in refused(tree, "/dev/zero", 'run.table_dirs=["/dev"]')


def test_a_fifo_is_refused_without_blocking(tree):
    os.mkfifo(tree / "pipe.csv")
    assert "is a FIFO" in refused(tree, "pipe.csv")


def test_a_directory_is_refused(tree):
    (tree / "dir.csv").mkdir()
    assert "is a directory" in refused(tree, "dir.csv")


def test_a_symlink_out_of_the_tree_is_refused(tree):
    os.symlink(tree.parent / "outside" / "traj.csv", tree / "escape.csv")
    assert "outside the config's directory" in refused(tree, "escape.csv")
    assert "outside the config's directory" in refused(tree, "../outside/traj.csv")


def test_paths_the_config_allows_are_read(tree):
    config = load_table(tree, "../outside/traj.csv", 'run.table_dirs=["../outside"]')
    assert config.joints[0].reference.value(0.5) == pytest.approx(0.25)


def test_a_binary_file_is_refused_without_its_contents(tree):
    (tree / "image.csv").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    (tree / "latin.csv").write_bytes(b"t,q\n0,0\n1,caf\xe9\n")
    assert "binary file" in refused(tree, "image.csv")
    message = refused(tree, "latin.csv")
    assert "not UTF-8" in message and "caf" not in message


def test_a_malformed_row_is_named_not_echoed(tree):
    (tree / "secret.csv").write_text("t,q\n0,0\nsecret-token-4711,hunter2\n")
    message = refused(tree, "secret.csv")
    assert "row 3 is not two numbers" in message
    assert "secret-token" not in message and "hunter2" not in message


@pytest.mark.parametrize("rows, words", [
    ("0,0\n1,nan\n", "finite"), ("0,0\n1,inf\n", "finite"), ("0,0\n1e999,1\n", "finite"),
    ("0,0\n1\n", "not two numbers"), ("0,0\n1," + "9" * 200_000 + "\n", "not CSV"),
])
def test_table_values_are_finite_numbers(tree, rows, words):
    (tree / "bad.csv").write_text(rows)
    assert words in refused(tree, "bad.csv")


def test_a_table_larger_than_the_cap_is_refused_without_reading_it(tree):
    with open(tree / "huge.csv", "wb") as f:
        f.truncate(17 * 1024 * 1024)  # sparse: 17 MB of nothing on disk
    assert "larger than" in refused(tree, "huge.csv")


# ---------------------------------------------------------------------------- other files


def test_bounded_reading_refuses_what_is_not_a_regular_text_file(tmp_path):
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "big").write_text("x" * 101)
    for path, words in (("/dev/zero", "is a device"), (tmp_path, "is a directory"),
                        (tmp_path / "fifo", "is a FIFO"), (tmp_path / "big", "larger than 100"),
                        (tmp_path / "missing", "no such file")):
        with pytest.raises(ConfigError, match=words):
            read_text_file(path, 100)


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=200))
def test_any_bytes_read_as_toml_are_data_or_one_config_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("toml") / "any.toml"
    path.write_bytes(data)
    from rtloop.settings.declare import read_toml

    try:
        assert isinstance(read_toml(path), dict)
    except ConfigError as exc:  # never UnicodeDecodeError, RecursionError, ...
        assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc)


@pytest.mark.parametrize("model, words", [
    ("/dev/zero", "is a device"), ("fifo.toml", "is a FIFO"), ("deep.toml", "nested deeper"),
    ("binary.toml", "binary file"),
])
def test_a_model_file_that_is_not_one_is_refused_in_one_line(tmp_path, capsys, model, words):
    shutil.copy(STEP, tmp_path / "step.toml")
    os.mkfifo(tmp_path / "fifo.toml")
    (tmp_path / "deep.toml").write_text("x = " + "[" * DEEP + "]" * DEEP + "\n")
    (tmp_path / "binary.toml").write_bytes(b"format = 1\x00\x01")
    err = one_line_config_error(capsys, "run", str(tmp_path / "step.toml"), "--set",
                                f'plant.identified.model="{model}"')
    assert words in err


def test_parse_toml_names_the_file_and_key():
    with pytest.raises(ConfigError, match="^here: some.key: nested deeper than 32"):
        parse_toml("v = " + "[" * 40 + "]" * 40, "here", "some.key")


# ---------------------------------------------------------------------------- physics_step


@pytest.mark.parametrize("step, words", [
    ("1e-9", "must be >= 1e-06"), ("0.0", "must be >= 1e-06"),
    ("2e-6", "2500 physics steps per tick, at most 1000"),
])
def test_physics_step_is_bounded_below_and_in_steps_per_tick(step, words):
    with pytest.raises(ConfigError, match=words):
        load_config(STEP, [*OFFLINE, f"plant.physics_step={step}"])


def test_the_finest_physics_step_allowed_still_runs():
    config = load_config(STEP, [*OFFLINE, "plant.physics_step=5e-6", "run.duration=0.01"])
    assert config.physics_substeps == 1000


@pytest.mark.parametrize("override, words", [
    ("plant.identified.den=[" + ", ".join(["1.0"] * 5000) + "]", "at most 21"),
    ("plant.identified.A=[" + ", ".join(["[" + ", ".join(["0.0"] * 30) + "]"] * 30) + "]",
     "at most 20 x 20"),
])
def test_an_identified_plant_of_huge_order_is_refused(override, words):
    # (each would make every tick, or the start, as slow as the attacker likes)
    with pytest.raises(ConfigError, match=words):
        load_config(STEP, [*OFFLINE, override])


def test_a_steps_signal_of_a_million_steps_is_refused():
    steps = ", ".join(["1.0"] * 1001)
    with pytest.raises(ConfigError, match="at most 1000"):
        load_config(STEP, [*OFFLINE,
                           f"joints.joint1.disturbance={{kind = \"steps\", times = [{steps}], "
                           f"values = [{steps}]}}"])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.sampled_from(["0", "1.5", "-2", "nan", "1e999", "SECRET4711", "",
                                         '"', "#", " ", "\t", "x,y"]), max_size=4)
                .map(",".join), max_size=8))
def test_no_table_file_ever_echoes_its_contents(tmp_path_factory, lines):
    here = tmp_path_factory.mktemp("tree")
    shutil.copy(STEP, here / "step.toml")
    (here / "t.csv").write_text("\n".join(lines) + "\n")
    try:
        load_table(here, "t.csv")
    except ConfigError as exc:
        assert "SECRET" not in str(exc) and "\n" not in str(exc)
