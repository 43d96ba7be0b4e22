"""Every number and endpoint a command line takes has bounds: out of them (NaN, infinities,
negative, huge, another scheme) it is argparse's usage error, exit 2 naming the option, never a
traceback or a socket error further on. Checked over every option of every command, so an
option added without bounds fails here."""

from __future__ import annotations

import argparse

import pytest

from emulator import can_server, drive_server
from rtloop.system import options
from rtloop.tools.cli import build_parser, main
from rtloop.wire import cia402_dbc, odrive_dbc
from runs import CONFIGS, OFFLINE_ARGS

BAD_NUMBERS = ("nan", "inf", "-inf", "-1", "1e400", "1e300", "x", "")
BAD_ENDPOINTS = ("udp://127.0.0.1:1", "127.0.0.1:9872", "tcp:/x", "", "ipc:" + "x" * 5000)
# Options whose numbers the config validates (its key, bounds and file in the message).
CONFIG_CHECKED = {("run", "--duration")}


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command path, its parser) for ``parser`` and every subcommand under it."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))


def _typed_options():
    """(command path, option, its type) of every option with a type, of every command."""
    parsers = [((), build_parser())]
    for module in (can_server, drive_server, cia402_dbc, odrive_dbc):  # parsers built in main()
        parsers.append(((module.__name__,), _parser_of(module)))
    for top, parser in parsers:
        for path, command in _commands(parser, top):
            for action in command._actions:
                if action.type is not None and action.option_strings:
                    yield (*path,), action.option_strings[-1], action.type
                elif action.type is not None:
                    yield (*path,), action.dest, action.type


def _parser_of(module) -> argparse.ArgumentParser:
    built = []
    original = argparse.ArgumentParser.parse_args

    def capture(self, *args, **kwargs):
        built.append(self)
        raise SystemExit(0)
    argparse.ArgumentParser.parse_args = capture
    try:
        with pytest.raises(SystemExit):
            module.main([])
    finally:
        argparse.ArgumentParser.parse_args = original
    return built[0]


TYPED = list(_typed_options())


def test_every_typed_option_has_bounds():
    bare = [(path, option) for path, option, kind in TYPED
            if kind in (int, float) and (path[-1:] + (option,)) not in CONFIG_CHECKED]
    assert not bare, f"options without bounds (use rtloop.system.options): {bare}"
    assert len(TYPED) >= 12  # the walk found the commands' options


@pytest.mark.parametrize(("path", "option", "kind"), TYPED,
                         ids=[" ".join((*p, o)) for p, o, _ in TYPED])
def test_an_option_out_of_its_bounds_is_a_usage_error(path, option, kind):
    bad = BAD_ENDPOINTS if kind is options.endpoint else BAD_NUMBERS
    if kind in (int, float):
        return  # the config's own check, below
    for value in bad:
        with pytest.raises(argparse.ArgumentTypeError):
            kind(value)


@pytest.mark.parametrize("argv", [
    ["run", "CONFIG", "--ring-seconds", "nan"], ["run", "CONFIG", "--ring-seconds", "0"],
    ["run", "CONFIG", "--control", "udp://x"], ["run", "CONFIG", "--telemetry", "x"],
    ["status", "--timeout", "-5"], ["set", "k", "1", "--timeout", "1e9"],
    ["status", "--endpoint", "udp://127.0.0.1:1"], ["watch", "udp://x"],
    ["watch", "--count", "-1"], ["compare", "CONFIG", "--jobs", "0"],
    ["compare", "CONFIG", "--band", "nan"], ["bringup", "CONFIG", "--volts", "-1"],
    ["bringup", "CONFIG", "--hold", "inf"]])
def test_the_command_line_says_the_option_and_exits_2(argv, capsys):
    argv = [str(CONFIGS / "step.toml") if a == "CONFIG" else a for a in argv]
    with pytest.raises(SystemExit) as exited:
        main(argv)
    err = capsys.readouterr().err
    assert exited.value.code == 2 and "Traceback" not in err
    option = next((a for a in argv if a.startswith("--")), None)
    assert f"argument {option or 'endpoint'}" in err, err


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "1e300"])
def test_a_bad_duration_is_the_config_error_of_run_duration(value, capsys):
    code = main(["run", str(CONFIGS / "step.toml"), *OFFLINE_ARGS, "--duration", value,
                 "--no-log"])
    err = capsys.readouterr().err
    assert code == 2 and "run.duration" in err and "Traceback" not in err, err


def test_the_python_api_refuses_a_ring_out_of_its_bounds():
    from rtloop.runner.session import SessionOptions

    for seconds in (float("nan"), 0.0, -1.0, float("inf"), 1e9):
        with pytest.raises(ValueError, match="ring_seconds must be within"):
            SessionOptions(ring_seconds=seconds)
