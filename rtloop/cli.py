"""The ``rtloop`` command: ``run`` a config, ``export`` a run log.

Errors the user can fix (a bad config, an unreadable log) print one line and exit with the code
of :class:`rtloop.errors.ExitCode`; nothing prints a traceback except a bug.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import signal
import sys
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import scipy

import rtloop
from rtloop.config import Config, load_config
from rtloop.errors import ConfigError, ExitCode


def _log_path(config: Config, out: str | None, log: str | None) -> Path:
    if log:
        return Path(log)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(out or config.run.out) / f"{Path(config.file).stem}-{stamp}"
    path, n = base.with_suffix(".rtlog"), 1
    while path.exists():
        path, n = Path(f"{base}-{n}.rtlog"), n + 1
    return path


def _header(config: Config, columns: list[str]) -> dict[str, Any]:
    from rtloop.runlog import FORMAT, VERSION

    return {
        "format": FORMAT, "version": VERSION, "columns": columns,
        "config_file": config.file, "config": config.raw,
        "started": _dt.datetime.now(_dt.UTC).isoformat(),
        "period": config.run.period, "clock": config.run.clock, "seed": config.run.seed,
        "joints": [j.name for j in config.joints],
        "versions": {"rtloop": rtloop.__version__, "python": platform.python_version(),
                     "numpy": np.__version__, "scipy": scipy.__version__,
                     "msgpack": ".".join(map(str, msgpack.version))},
    }


def _print_summary(summary: dict[str, Any], log_path: Path | None) -> None:
    wall = summary["wall_time"]
    sim = summary["simulated_time"]
    ratio = f", {sim / wall:.0f}x real time" if wall > 0 and summary["clock"] == "lockstep" else ""
    print(f"{summary['exit_reason']}: {summary['message']}")
    print(f"  {summary['ticks']} ticks, {sim:.3f} s simulated, {wall:.3f} s wall"
          f" ({summary['clock']}{ratio})")
    for name, m in summary["joints"].items():
        print(f"  {name}: max|e| {m['max_abs_error']:.4f} rad, final |e| "
              f"{m['final_abs_error']:.4f} rad, IAE {m['iae']:.4f} rad s, "
              f"V [{m['min_voltage']:+.2f}, {m['max_voltage']:+.2f}] V, "
              f"saturated {100 * m['saturation_fraction']:.1f} %")
    if log_path is not None:
        print(f"  log: {log_path}")


def cmd_run(args: argparse.Namespace) -> int:
    from drivers import make_driver
    from rtloop.clock import make_clock
    from rtloop.loop import Loop
    from rtloop.runlog import Recorder

    overrides = list(args.set or [])
    if args.clock:
        overrides.append(f"run.clock={json.dumps(args.clock)}")
    if args.duration is not None:
        overrides.append(f"run.duration={args.duration!r}")
    config = load_config(args.config, overrides)
    driver = make_driver(config)
    clock = make_clock(config.run.clock, config.run.period)
    loop = Loop(config, driver, clock)
    log_path = None
    if not args.no_log:
        log_path = _log_path(config, args.out, args.log)
        recorder = Recorder(log_path, _header(config, loop.columns))
        try:
            recorder.open()
        except OSError as exc:
            print(f"rtloop: cannot write the run log {log_path}: {exc.strerror or exc}; "
                  "not starting", file=sys.stderr)
            return ExitCode.LOG
        loop.recorder = recorder

    def on_signal(signum: int, _frame: Any) -> None:
        loop.request_stop(signal.Signals(signum).name)

    previous = {s: signal.signal(s, on_signal)
                for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        result = loop.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if args.summary:
        Path(args.summary).write_text(json.dumps(result.summary, indent=2) + "\n")
    _print_summary(result.summary, log_path)
    if result.exit_code != ExitCode.OK:
        print(f"rtloop: {result.message} (exit {int(result.exit_code)})", file=sys.stderr)
    return int(result.exit_code)


def cmd_export(args: argparse.Namespace) -> int:
    from rtloop.runlog import LogError, export_csv, read_log

    try:
        log = read_log(args.log)
    except LogError as exc:
        print(f"rtloop: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    if log.truncated:
        print(f"rtloop: note: {args.log} ends without its closing record (the run did not "
              f"end cleanly); exporting the {len(log.data)} whole ticks", file=sys.stderr)
    if not args.csv:
        print("rtloop export: give --csv FILE", file=sys.stderr)
        return ExitCode.CONFIG
    export_csv(log, args.csv)
    print(f"{args.csv}: {len(log.data)} rows x {len(log.columns)} columns")
    return 0


def cmd_emulator(args: argparse.Namespace) -> int:
    from emulator.server import run

    return run(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rtloop", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"rtloop {rtloop.__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a controller config")
    run.add_argument("config", help="TOML config file, e.g. configs/step.toml")
    run.add_argument("--clock", choices=("lockstep", "realtime"), help="override run.clock")
    run.add_argument("--duration", type=float, help="override run.duration (s)")
    run.add_argument("--out", help="directory for the run log (default: run.out)")
    run.add_argument("--log", help="exact path of the run log")
    run.add_argument("--no-log", action="store_true", help="do not write a run log")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override any config key, e.g. --set plant.kind=arm (repeatable)")
    run.add_argument("--summary", metavar="FILE.json", help="write the JSON summary here")
    run.set_defaults(func=cmd_run)

    export = sub.add_parser("export", help="export a run log")
    export.add_argument("log", help="a .rtlog file")
    export.add_argument("--csv", metavar="FILE", help="write CSV with a header row")
    export.set_defaults(func=cmd_export)

    from emulator.server import add_arguments

    emu = sub.add_parser("emulator", help="run the hardware-in-the-loop emulator (the "
                                          "PCL-818L-style card and the config's plant)")
    add_arguments(emu)
    emu.set_defaults(func=cmd_emulator)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rtloop: config error: {exc}", file=sys.stderr)
        return ExitCode.CONFIG


if __name__ == "__main__":
    sys.exit(main())
