"""The ``rtloop`` command: one subcommand per task (``rtloop --help`` lists them all).

Errors the user can fix (a bad config, an unreadable log) print one line and exit with the code
of :class:`rtloop.errors.ExitCode`; nothing prints a traceback except a bug.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

# Before numpy and scipy load: their OpenBLAS would start a worker thread each in the loop's
# process (idle, but threads beside the tick); the loop's matrices are 2x2 to 4x4, where BLAS
# threads only cost. A value set by the user is kept.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import rtloop  # noqa: E402
from rtloop.errors import ConfigError, ExitCode  # noqa: E402
from rtloop.runner import RING_SECONDS, RING_SECONDS_BOUNDS  # noqa: E402
from rtloop.system import endpoints, options  # noqa: E402

if TYPE_CHECKING:  # the schema (and the kinds it registers) only for the commands that load one
    from rtloop.config.schema import Config


def in_config_folder(config_file: str, path: str) -> Path:
    """A path written in a config file (or its ``--set``), resolved by the paths' one rule:
    relative to the config file's folder."""
    return Path(config_file).parent / path


def _log_path(config: Config, out: str | None, log: str | None) -> Path:
    """``--log`` or ``--out`` (relative to the current directory), else ``run.out`` written in
    the config (relative to its folder), else ``runs/`` of the current directory."""
    if log:
        return Path(log)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_table = config.raw.get("run")
    if out:
        directory = Path(out)
    elif isinstance(run_table, dict) and "out" in run_table:
        directory = in_config_folder(config.file, config.run.out)
    else:
        directory = Path("runs")
    base = directory / f"{Path(config.file).stem}-{stamp}"
    path, n = base.with_suffix(".rtlog"), 1
    while path.exists():
        path, n = Path(f"{base}-{n}.rtlog"), n + 1
    return path


def describe_run(config: Config, driver: Any = None) -> str:
    """One line naming the driver, the plant, the clock and the period of a run."""
    driver_text = config.driver_kind
    if config.driver_kind == "daq":
        endpoint = getattr(config.driver, "endpoint", None)
        child = getattr(getattr(driver, "child", None), "process", None)
        if endpoint:
            driver_text += f" (emulator at {endpoint})"
        else:
            driver_text += " (emulator process" + (f" pid {child.pid}" if child else "") \
                + " spawned for the run)"
    elif config.driver_kind == "inprocess":
        driver_text += " (the plant in this process)"
    elif config.driver_kind == "can":
        can = config.driver
        driver_text += f" ({getattr(can, 'interface', '?')} {getattr(can, 'channel', '?')})"
    clock = config.run.clock
    clock_text = clock + (" (virtual time, as fast as it computes)" if clock == "lockstep"
                          else " (paced at the period)")
    plant = config.plant_kind or "none (the device's own physics)"
    return (f"driver {driver_text}, plant {plant}, clock {clock_text}, "
            f"period {config.run.period * 1e3:g} ms")


def _print_summary(summary: dict[str, Any], log_path: Path | None, described: str = "") -> None:
    """The end of a run: what ran (``described``), how it ended, the figures per joint, the
    timing, the log and the next command."""
    wall = summary["wall_time"]
    sim = summary["simulated_time"]
    lockstep = summary["clock"] == "lockstep"
    ratio = f", {sim / wall:.0f}x real time" if wall > 0 and lockstep else ""
    if described:
        print(described)
    print(f"{summary['exit_reason']}: {summary['message']}")
    print(f"  {summary['ticks']} ticks, {sim:.3f} s simulated, {wall:.3f} s wall"
          f" ({summary['clock']}{ratio})")
    from rtloop.settings.interfaces import INTERFACES

    for name, m in summary["joints"].items():
        interface = INTERFACES[m.get("command_interface", "voltage")]
        label = "V" if interface.unit == "V" else interface.name
        print(f"  {name}: max|e| {m['max_abs_error']:.4f} rad, final |e| "
              f"{m['final_abs_error']:.4f} rad, IAE {m['iae']:.4f} rad s, "
              f"{label} [{m[f'min_{interface.name}']:+.2f}, {m[f'max_{interface.name}']:+.2f}] "
              f"{interface.unit}, saturated {100 * m['saturation_fraction']:.1f} %")
    timing = summary.get("timing")
    if timing and lockstep:
        # virtual time: no tick has a deadline, so no lateness, overruns or set-up; the
        # compute time is the machine's speed, not a deadline missed
        tick = timing["tick_us"]
        print(f"  compute per tick (wall clock; lockstep has no deadlines): p50 "
              f"{tick['p50']:.1f} / p99 {tick['p99']:.1f} us")
    elif timing:
        from rtloop.core.timing import format_summary

        for line in format_summary(timing, summary["clock"]):
            print(f"  {line}")
    driver = summary.get("driver") or {}
    if "scan_reads" in driver:
        print(f"  card: {driver['scan_reads']} reads from its scans, {driver['late_scans']} "
              "asked for (the newest scan was late)")
    if log_path is not None:
        print(f"  log: {log_path}")
        print(f"next: rtloop plot {log_path}")


def _endpoint_refused(config: Any, args: argparse.Namespace) -> str | None:
    """Why the run's telemetry or control endpoint cannot be bound, if its tcp:// port is held
    now; None otherwise."""
    from rtloop.system.endpoints import bind_error, control_refused, telemetry_refused

    for endpoint, refused in ((config.telemetry.endpoint_for(args.telemetry), telemetry_refused),
                              (config.control.endpoint_for(args.control), control_refused)):
        exc = bind_error(endpoint) if endpoint else None
        if endpoint and exc:
            return refused(endpoint, exc)
    return None


def cmd_run(args: argparse.Namespace) -> int:
    overrides = list(args.set or [])
    if args.clock:
        overrides.append(f"run.clock={json.dumps(args.clock)}")
    if args.duration is not None:
        overrides.append(f"run.duration={args.duration!r}")
    from rtloop.config.schema import check_designs, load_config
    from rtloop.control import without_design

    # The config is checked first (exit 2), then the run's ports (exit 9: its companion would
    # find a taken one only after the set-up), then the controllers' design (scipy), which a
    # run that cannot start has no use for.
    with without_design():
        config = load_config(args.config, overrides)
    refused = _endpoint_refused(config, args)
    if refused:
        print(f"rtloop: {refused}; not starting (exit {int(ExitCode.ENDPOINT)})",
              file=sys.stderr)
        return int(ExitCode.ENDPOINT)
    check_designs(config)
    from rtloop.runner.session import RunSession, SessionOptions, StartError

    log_path = None if args.no_log else _log_path(config, args.out, args.log)
    options = SessionOptions(log_path=log_path, telemetry=args.telemetry,
                             control=args.control, progress=sys.stdout.isatty(),
                             ring_seconds=args.ring_seconds)
    session = RunSession(config, options)
    try:
        result = session.run_and_tell()
    except StartError as exc:
        print(f"rtloop: {exc}; not starting (exit {int(exc.exit_code)})", file=sys.stderr)
        return int(exc.exit_code)
    if args.summary:
        Path(args.summary).write_text(json.dumps(result.summary, indent=2) + "\n")
    if result.ticks == 0 and result.exit_code != ExitCode.OK:
        # failed before its first tick (an emulator that cannot start, a link refused): one
        # line, and no log of nothing
        if log_path is not None:
            log_path.unlink(missing_ok=True)
        print(f"rtloop: {result.message}; nothing ran (exit {int(result.exit_code)})",
              file=sys.stderr)
        return int(result.exit_code)
    _print_summary(result.summary, log_path,
                   describe_run(config, getattr(session.loop, "driver", None)))
    if args.plot and log_path is None:
        print("rtloop: --plot needs the run log (not --no-log)", file=sys.stderr)
    elif args.plot and log_path is not None and result.ticks:
        from rtloop.tools.plots import plot_logs

        files = plot_logs([log_path])
        print(f"  plots: {len(files)} PNG files in {files[0].parent}")
    if result.exit_code != ExitCode.OK:
        print(f"rtloop: {result.message} (exit {int(result.exit_code)})", file=sys.stderr)
    return int(result.exit_code)


def cmd_export(args: argparse.Namespace) -> int:
    from rtloop.runner.runlog import LogError, export_csv, read_log

    try:
        log = read_log(args.log)
    except LogError as exc:
        print(f"rtloop: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    for problem in log.problems():  # every damaged or missing stretch: where, rows lost
        print(f"rtloop: {args.log}: {problem}", file=sys.stderr)
    unfinished = log.unfinished()  # killed, lost or cut: said with its last tick
    if unfinished:
        print(f"rtloop: {args.log}: the run did not end by itself: {unfinished}; exporting the "
              f"{len(log.data)} whole ticks", file=sys.stderr)
    if not args.csv and not args.mat and not args.mcap:
        print("rtloop export: give --csv FILE, --mat FILE and/or --mcap FILE", file=sys.stderr)
        return ExitCode.CONFIG
    try:
        if args.csv:
            export_csv(log, args.csv)
            print(f"{args.csv}: {len(log.data)} rows x {len(log.columns)} columns")
        if args.mat:
            from rtloop.runner.runlog import export_mat

            export_mat(log, args.mat)
            print(f"{args.mat}: {len(log.data)} rows x {len(log.columns)} columns (MATLAB)")
        if args.mcap:
            from rtloop.tools.mcap_export import export_mcap

            try:
                counts = export_mcap(log, args.mcap)
            except ImportError as exc:
                print(f"rtloop export: {exc}", file=sys.stderr)
                return ExitCode.CONFIG
            print(f"{args.mcap}: {len(log.data)} ticks on {len(counts) - 1} channels and "
                  f"{counts['/events']} events (MCAP, for Foxglove and PlotJuggler)")
    except OSError as exc:
        print(f"rtloop: cannot write {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return ExitCode.LOG
    if args.strict and (not log.intact or unfinished):
        print(f"rtloop: {args.log} is damaged, cut short or of a run that did not end by itself "
              "(--strict)", file=sys.stderr)
        return ExitCode.LOG
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    import zmq

    from rtloop.tools.foxglove import BridgeError  # the SDK itself only with --foxglove
    from rtloop.tools.watch import interactive_backend, watch

    if args.plot and not interactive_backend():
        print("rtloop watch: --plot needs a display (matplotlib has no window backend here); "
              "use --record FILE and rtloop plot FILE", file=sys.stderr)
        return ExitCode.CONFIG
    if args.record and Path(args.record).exists():
        print(f"rtloop watch: {args.record} exists; not overwriting it", file=sys.stderr)
        return ExitCode.CONFIG
    try:
        curve = _curve_client(args)
    except ValueError as exc:
        print(f"rtloop watch: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    if args.foxglove:
        from rtloop.tools.foxglove import parse_url

        try:
            parse_url(args.foxglove)
            import foxglove  # noqa: F401 - the optional extra, checked before anything starts
        except ValueError as exc:
            print(f"rtloop watch: {exc}", file=sys.stderr)
            return ExitCode.CONFIG
        except ImportError:
            print("rtloop watch: --foxglove needs the optional extra: "
                  "pip install -e '.[foxglove]'", file=sys.stderr)
            return ExitCode.CONFIG
    try:
        watch(args.endpoint, args.topic, args.record, args.plot, args.count, curve=curve,
              foxglove=args.foxglove)
    except BridgeError as exc:  # the WebSocket port is in use
        print(f"rtloop watch: {exc} (exit {int(ExitCode.ENDPOINT)})", file=sys.stderr)
        return ExitCode.ENDPOINT
    except OSError as exc:
        print(f"rtloop watch: cannot write {args.record}: {exc.strerror or exc}",
              file=sys.stderr)
        return ExitCode.LOG
    except zmq.ZMQError as exc:  # a malformed endpoint
        print(f"rtloop watch: cannot connect to {args.endpoint}: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from rtloop.runner.runlog import LogError
    from rtloop.tools.plots import plot_logs

    try:
        files = plot_logs(args.logs, args.out)
        files += _identification_plots(args.logs, files[0].parent if files else args.out)
    except LogError as exc:
        print(f"rtloop: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    except KeyError as exc:
        print(f"rtloop plot: {exc.args[0]}", file=sys.stderr)
        return ExitCode.CONFIG
    except ValueError as exc:  # identify.estimator.IdentificationError: a log it cannot replay
        print(f"rtloop plot: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    for f in files:
        print(f)
    return 0


def _identification_plots(logs: list[str], directory: Any) -> list[Path]:
    """For the log of an ``rtloop identify --log`` run: Figs. 4 and 5 (estimates over time,
    measured against simulated response), replayed from the log."""
    from rtloop.runner.runlog import read_log

    files: list[Path] = []
    for path in logs:
        if "identify" not in read_log(path).header:
            continue
        from rtloop.tools.ident_cli import result_from_log
        from rtloop.tools.ident_plots import plot_identification

        files += plot_identification(result_from_log(path), directory)
    return files


def cmd_compare(args: argparse.Namespace) -> int:
    import tempfile

    from rtloop.config.schema import load_config
    from rtloop.tools import compare

    cases = compare.expand_cases(args.configs, args.variant or [], args.sweep or [],
                                 list(args.set or []))
    for case in cases:  # validate every case before running any
        load_config(case.config, case.overrides)
    progress = None
    if sys.stdout.isatty():  # one line, rewritten as each case ends
        def progress(done: int, total: int, label: str, code: int) -> None:
            state = "ok" if code == 0 else f"exit {code}"
            print(f"\r\x1b[K[{done}/{total}] {label}: {state}", end="" if done < total
                  else "\n", flush=True)
    with tempfile.TemporaryDirectory(prefix="rtloop-compare-") as tmp:
        directory = Path(args.keep) if args.keep else Path(tmp)
        directory.mkdir(parents=True, exist_ok=True)
        try:
            results = compare.run_cases(cases, directory, args.jobs, args.cluster, args.band,
                                        progress)
        except compare.ClusterError as exc:
            print(f"rtloop compare: {exc}", file=sys.stderr)
            return ExitCode.DRIVER
        print(compare.format_table(results, args.band))
        if args.json:
            Path(args.json).write_text(compare.results_json(results) + "\n")
        if args.out:
            print(f"figure: {compare.comparison_figure(results, args.out)}")
    return 0 if all(r.exit_code == 0 for r in results) else 1


def cmd_control(args: argparse.Namespace) -> int:
    """``rtloop get KEY`` / ``set KEY VALUE`` / ``stop`` / ``status``: one request, one reply."""
    from rtloop.runner.control_channel import HandshakeRefused, request

    message: dict[str, Any] = {"op": args.command}
    if args.command in ("get", "set"):
        message["key"] = args.key
    if args.command == "set":
        message["value"] = args.value
    from rtloop.system.endpoints import WrongService

    try:
        curve = _curve_client(args)
        reply = request(args.endpoint, message, args.timeout, curve)
    except (TimeoutError, WrongService) as exc:  # nothing, or another service, answered
        # (a TimeoutError is an OSError too: caught first)
        print(f"rtloop: {exc}", file=sys.stderr)
        return ExitCode.DRIVER
    except (OSError, ValueError, HandshakeRefused) as exc:  # a key file, a key missing or
        # refused, a request too long
        print(f"rtloop: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    if not reply.get("ok"):
        print(f"rtloop: refused: {reply.get('error')}", file=sys.stderr)
        return ExitCode.CONFIG
    value = reply.get("value")
    print(json.dumps(value) if not isinstance(value, str) else value)
    return 0


def _curve_client(args: argparse.Namespace) -> Any:
    """``--curve-key`` and ``--server-key`` as a CurveClient (None without them)."""
    if not (args.curve_key or args.server_key):
        return None
    from rtloop.system.security import CurveClient

    if not (args.curve_key and args.server_key):
        raise ValueError("CURVE needs both --curve-key and --server-key")
    for path in (args.curve_key, args.server_key):
        if not Path(path).is_file():
            raise ValueError(f"{path}: no such key file")
    return CurveClient(args.curve_key, args.server_key)


def _add_curve_client_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--curve-key", metavar="NAME.key_secret", help="own CURVE secret key")
    parser.add_argument("--server-key", metavar="NAME.key", help="the server's CURVE public key")


def cmd_settings(args: argparse.Namespace) -> int:
    from rtloop.tools.key_tables import reference

    try:
        print(reference(args.table))
    except KeyError as exc:
        print(f"rtloop: {exc.args[0]}", file=sys.stderr)
        return ExitCode.CONFIG
    return 0


def cmd_keys(args: argparse.Namespace) -> int:
    from rtloop.system.security import generate_keys

    directory = Path(args.directory)
    existing = [p for p in (directory / f"{args.name}.key", directory / f"{args.name}.key_secret")
                if p.exists()]
    if existing and not args.force:
        print(f"rtloop keys: {existing[0]} exists; not overwriting a key pair (--force to "
              "replace it: whoever holds the old public key is then locked out)",
              file=sys.stderr)
        return ExitCode.CONFIG
    try:
        public, secret = generate_keys(directory, args.name)
    except OSError as exc:
        print(f"rtloop keys: cannot write into {directory}: {exc.strerror or exc}",
              file=sys.stderr)
        return ExitCode.CONFIG
    print(f"public key (give it to the other side): {public}")
    print(f"secret key (keep it, mode 600):        {secret}")
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    from rtloop.tools.ident_cli import cmd_identify as identify

    return identify(args)


def cmd_bench(args: argparse.Namespace) -> int:
    """Run ``bench/<name>.py`` of the checkout this package runs from, with its options."""
    import subprocess

    bench = Path(__file__).resolve().parents[2] / "bench"  # rtloop/tools/cli.py -> the checkout
    script = bench / f"{args.name}.py"
    if not script.is_file():
        found = sorted(p.stem for p in bench.glob("*.py")) if bench.is_dir() else []
        print(f"rtloop bench: no benchmark {args.name!r}"
              + (f" (there are: {', '.join(found)})" if found else
                 " (the benchmarks are in bench/ of a checkout of the repository)"),
              file=sys.stderr)
        return ExitCode.CONFIG
    return subprocess.call([sys.executable, str(script), *args.args])


def cmd_emulator(args: argparse.Namespace) -> int:
    from emulator.server import run
    from rtloop.config.schema import load_config

    # The whole file, with the run's schema, as rtloop run will read it: the emulator itself
    # reads only its tables, and a typo elsewhere should not wait for the run to be told.
    load_config(args.config, list(args.set or []))
    return run(args)


DESCRIPTION = """\
Real-time data-acquisition control loops with hardware-in-the-loop emulation.
Start with: rtloop run configs/step.toml (and rtloop watch in a second terminal)."""


def cmd_bringup(args: argparse.Namespace) -> int:
    from rtloop.tools.bringup import main as bringup

    return bringup(args)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``rtloop`` command line. ``command``: the one command given (``""``: none, as for
    ``rtloop --help``); the commands whose arguments other modules declare (``dbc``,
    ``bringup``: numpy, the wire's tables) get them only when they are the one given, so a
    command imports only what it uses. ``None``: every command in full (the docs, the tests)."""

    def full(name: str) -> bool:
        return command is None or command == name

    parser = argparse.ArgumentParser(prog="rtloop", description=DESCRIPTION,
                                     epilog="rtloop COMMAND --help: the options of a command.",
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"rtloop {rtloop.__version__}")
    sub = parser.add_subparsers(dest="command", required=True, title="commands",
                                metavar="COMMAND")

    run = sub.add_parser("run", help="run a config: the control loop, its driver, its log")
    run.add_argument("config", help="TOML config file, e.g. configs/step.toml")
    run.add_argument("--clock", choices=("lockstep", "realtime"), help="override run.clock")
    run.add_argument("--duration", type=float, help="override run.duration (s)")
    run.add_argument("--out", help="directory for the run log (default: the config's run.out, "
                     "relative to its folder, else runs/)")
    run.add_argument("--log", help="exact path of the run log")
    run.add_argument("--no-log", action="store_true", help="do not write a run log")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override any config key, e.g. --set plant.kind=arm (repeatable)")
    run.add_argument("--summary", metavar="FILE.json", help="write the JSON summary here")
    run.add_argument("--control", nargs="?", const=True, metavar="ENDPOINT",
                     type=options.endpoint,
                     help=f"open the run-time tuning channel (default {endpoints.CONTROL})")
    run.add_argument("--telemetry", nargs="?", const=endpoints.TELEMETRY, type=options.endpoint,
                     metavar="ENDPOINT", help="publish every tick on ZeroMQ (default "
                     f"{endpoints.TELEMETRY}; also [telemetry] in the config)")
    run.add_argument("--plot", action="store_true",
                     help="write the paper's figures of the run log at the end")
    run.add_argument("--ring-seconds", type=options.number(float, *RING_SECONDS_BOUNDS),
                     default=RING_SECONDS, metavar="S",
                     help="seconds of ticks the ring to the companion process (run log, "
                     "telemetry) holds before the run stops with exit 8 (default 10)")
    run.set_defaults(func=cmd_run)

    for name, text in (("get", "read a parameter or live signal of a running loop"),
                       ("set", "change a parameter or the reference of a running loop"),
                       ("stop", "stop a running loop (safe stop)"),
                       ("status", "tick, time and state of a running loop")):
        c = sub.add_parser(name, help=text)
        if name in ("get", "set"):
            c.add_argument("key", help="e.g. joints.joint1.controller.rac.mu_integral")
        if name == "set":
            c.add_argument("value", help="TOML, e.g. 1.5, '[64, 16]', '{kind=\"hold\"}'")
        c.add_argument("--endpoint", default=endpoints.CONTROL, type=options.endpoint,
                       help=f"the run's control channel (default {endpoints.CONTROL}, as "
                            "`rtloop run --control`)")
        c.add_argument("--timeout", type=options.number(int, 1, 3_600_000), default=2000,
                       help="ms to wait for the answer; exit 3 without one (default 2000)")
        _add_curve_client_options(c)
        c.set_defaults(func=cmd_control)

    settings = sub.add_parser("settings", help="every config table's keys: defaults, bounds, "
                                               "docs")
    settings.add_argument("table", nargs="*", help="e.g. run.realtime, driver.daq, "
                                                    "joints.NAME.controller.rac (default: all)")
    settings.set_defaults(func=cmd_settings)

    keys = sub.add_parser("keys", help="generate a CURVE key pair (NAME.key, NAME.key_secret)")
    keys.add_argument("directory", help="where to write the pair, e.g. keys (created if absent)")
    keys.add_argument("--name", default="rtloop",
                      help="file name of the pair: NAME.key, NAME.key_secret (default rtloop)")
    keys.add_argument("--force", action="store_true",
                      help="replace an existing pair of that name (default: refuse)")
    keys.set_defaults(func=cmd_keys)

    comp = sub.add_parser("compare", help="compare configs, variants or a gain sweep")
    comp.add_argument("configs", nargs="+", metavar="CONFIG")
    comp.add_argument("--set", action="append", metavar="KEY=VALUE",
                      help="override for every case (repeatable)")
    comp.add_argument("--variant", action="append", nargs="+", metavar="NAME KEY=VALUE",
                      help="a case: the first config with these overrides (repeatable)")
    comp.add_argument("--sweep", action="append", metavar="KEY=V1,V2,...",
                      help="sweep a key over values; several sweeps make a grid")
    comp.add_argument("--jobs", type=options.number(int, 1, 1024),
                      help="parallel runs (default: all cores)")
    comp.add_argument("--cluster", metavar="ADDRESS",
                      help="run the cases on a Dask cluster (optional extra 'cluster')")
    comp.add_argument("--band", type=options.number(float, 1e-9, 100.0), default=0.02,
                      help="settling band in rad (default 0.02)")
    comp.add_argument("--out", metavar="FIG.png", help="write the comparison figure")
    comp.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    comp.add_argument("--keep", metavar="DIR", help="keep the runs' logs in DIR")
    comp.set_defaults(func=cmd_compare)

    export = sub.add_parser("export", help="export a run log as CSV, MATLAB .mat or MCAP")
    export.add_argument("log", help="a .rtlog file")
    export.add_argument("--csv", metavar="FILE", help="write CSV with a header row")
    export.add_argument("--mat", metavar="FILE", help="write a MATLAB .mat file")
    export.add_argument("--mcap", metavar="FILE", help="write an MCAP file (Foxglove, "
                        "PlotJuggler; optional extra 'foxglove')")
    export.add_argument("--strict", action="store_true",
                        help="exit 8 if the log is damaged, cut short or misses rows, or its "
                             "run did not end by itself (killed, lost): each is reported either "
                             "way; the good rows are exported")
    export.set_defaults(func=cmd_export)

    identify = sub.add_parser("identify", help="identify the actuator in closed loop (RLS, "
                                               "Section 4)")
    identify.add_argument("config", help="TOML config with an [identify] table, e.g. "
                                         "configs/identify.toml")
    identify.add_argument("--set", action="append", metavar="KEY=VALUE",
                          help="override any config key (repeatable)")
    identify.add_argument("--out", metavar="MODEL.toml",
                          help="model file, relative to the current directory (default: the "
                               "config's [identify] out key, relative to the config's folder, "
                               "else models/<config name>.toml)")
    identify.add_argument("--plot", metavar="DIR", help="write the figures (PNG) here")
    identify.add_argument("--log", metavar="FILE", help="also write the run log here")
    identify.set_defaults(func=cmd_identify)
    watch = sub.add_parser("watch", help="live view of a run's telemetry (or serve it to "
                                         "Foxglove)")
    watch.add_argument("endpoint", nargs="?", default=endpoints.TELEMETRY, type=options.endpoint,
                       help=f"the publisher's endpoint (default {endpoints.TELEMETRY})")
    watch.add_argument("--topic", default="rtloop", help="topic (default rtloop)")
    watch.add_argument("--plot", action="store_true", help="open a live matplotlib window")
    watch.add_argument("--record", metavar="FILE", help="save what arrives as a run log")
    watch.add_argument("--count", type=options.number(int, 0, 10**12), metavar="N",
                       help="stop after N messages")
    watch.add_argument("--foxglove", nargs="?", const="ws://127.0.0.1:8765", metavar="URL",
                       help="also serve the run to Foxglove over its WebSocket protocol "
                            "(default ws://127.0.0.1:8765; optional extra 'foxglove')")
    _add_curve_client_options(watch)
    watch.set_defaults(func=cmd_watch)

    plot = sub.add_parser("plot", help="the paper's figures of run logs, as PNG")
    plot.add_argument("logs", nargs="+", metavar="LOG",
                      help="one .rtlog, or several to compare on one figure")
    plot.add_argument("--out", metavar="DIR", help="directory of the PNG files (default: "
                      "beside the log, named after it)")
    plot.set_defaults(func=cmd_plot)

    bench = sub.add_parser("bench", help="run a benchmark of bench/, e.g. rtloop bench jitter")
    bench.add_argument("name", help="the script bench/NAME.py, e.g. jitter")
    bench.add_argument("args", nargs=argparse.REMAINDER, help="its options, e.g. --seconds 5")
    bench.set_defaults(func=cmd_bench)

    dbc = sub.add_parser("dbc", help="write the DBC of the VESC frames for given controller ids")
    if full("dbc"):
        from rtloop.wire import vesc_dbc

        vesc_dbc.add_arguments(dbc)
        dbc.set_defaults(func=vesc_dbc.run)

    from emulator import add_arguments

    emu = sub.add_parser("emulator", help="serve the emulated card or CAN drive, and "
                                          "its plant")
    add_arguments(emu)
    emu.set_defaults(func=cmd_emulator)

    bring = sub.add_parser("bringup", help="measure a new rig with small pulses, write its "
                                           "corrected [rig]")
    if full("bringup"):
        from rtloop.tools.bringup import add_arguments as bringup_arguments

        bringup_arguments(bring)
        bring.set_defaults(func=cmd_bringup)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # the command is the first word that is not an option (rtloop's own are --help, --version)
    command = next((word for word in argv if not word.startswith("-")), "")
    args = build_parser(command).parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rtloop: config error: {exc}", file=sys.stderr)
        return ExitCode.CONFIG
    except BrokenPipeError:  # `rtloop run ... | head`: the reader left; the run itself ended
        devnull = os.open(os.devnull, os.O_WRONLY)  # so that the exit's flush stays quiet
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
