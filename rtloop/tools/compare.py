"""``rtloop compare``: several controllers, gains or plants on the same scenario, as numbers.

Each case is a config plus ``--set`` overrides. Cases run as real ``rtloop run`` processes in
lockstep (so a sweep uses every core, and nothing but files crosses between processes: the JSON
summary and the msgpack run log, never pickle), then the logs are read back and measured:

- IAE, ISE and max |error| against the reference nu_d;
- overshoot after each reference jump (beyond the new reference, in its direction);
- settling time after each jump of the reference or the disturbance: the time until |error|
  stays within ``band`` up to the next jump (``None`` if it never does);
- time in saturation (the clamp cut the request) and the energy ``sum V^2 dt`` of the applied
  voltage.

Forms: ``rtloop compare A.toml B.toml`` (configs side by side), ``--variant NAME KEY=VALUE ...``
(the first config with overrides), ``--sweep KEY=V1,V2,...`` (the grid of every sweep, on the
first config and every variant), ``--cluster ADDRESS`` (the same grid on a Dask cluster).
"""

from __future__ import annotations

import concurrent.futures
import itertools
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtloop.config.schema import Config, parse_config
from rtloop.errors import ConfigError
from rtloop.runner.runlog import RunLog, read_log
from rtloop.settings.declare import MAX_CONFIG_BYTES, read_text_file
from rtloop.settings.interfaces import INTERFACES


@dataclass
class Case:
    """One run to compare: a label, a config file and its overrides."""

    label: str
    config: str
    overrides: list[str] = field(default_factory=list)


@dataclass
class CaseResult:
    case: Case
    exit_code: int
    message: str
    log: RunLog | None
    config: Config | None
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)


def split_values(text: str) -> list[str]:
    """Split ``v1,v2,...`` on the commas outside brackets and quotes (``[64,16],[80,18]``)."""
    values: list[str] = []
    current: list[str] = []
    depth, quote = 0, ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            values.append("".join(current).strip())
            current = []
            continue
        current.append(ch)
    values.append("".join(current).strip())
    return [v for v in values if v]


def expand_cases(configs: list[str], variants: list[list[str]], sweeps: list[str],
                 common: list[str]) -> list[Case]:
    """The cases of a comparison: every config, every variant, times the sweep grid."""
    if not configs:
        raise ConfigError("rtloop compare", "CONFIG", "give at least one config")
    base = [Case(Path(c).stem, c, list(common)) for c in configs]
    for variant in variants:
        if len(variant) < 2:
            raise ConfigError("rtloop compare", "--variant", "needs NAME KEY=VALUE [KEY=VALUE...]")
        base.append(Case(variant[0], configs[0], list(common) + variant[1:]))
    if not sweeps:
        return base
    axes = []
    for sweep in sweeps:
        key, sep, values = sweep.partition("=")
        if not sep or not split_values(values):
            raise ConfigError("rtloop compare", "--sweep", f"{sweep!r}: use KEY=V1,V2,...")
        axes.append([(key.strip(), v) for v in split_values(values)])
    cases = []
    for case in base:
        for point in itertools.product(*axes):
            label = case.label + " " + " ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in point)
            cases.append(Case(label, case.config,
                              case.overrides + [f"{k}={v}" for k, v in point]))
    return cases


# Every case runs fast and reproducibly, whatever the config's own run shape (the shipped
# configs run the mission: realtime, the emulator process, telemetry): lockstep, the plant in
# process, no telemetry (parallel cases would fight over one endpoint). A case's own overrides
# come after, so a variant may still say driver.kind=daq.
CASE_OPTIONS = ("--clock", "lockstep", "--set", 'driver.kind="inprocess"',
                "--set", "telemetry.enabled=false", "--set", "control.enabled=false")
CLUSTER_TIMEOUT = 3  # s to reach a Dask scheduler before giving up


class ClusterError(Exception):
    """The Dask cluster cannot be reached (exit 3, like a lost driver link)."""


def case_name(index: int, label: str) -> str:
    """A file name for case ``index``, after its label: ``03-pid_ki_60``."""
    slug = "".join(c if c.isalnum() or c in "-_." else "_" for c in label.strip())
    return f"{index:02d}-{slug.strip('_')[:60] or 'case'}"


def run_command(case: Case, log: Path, summary: Path) -> list[str]:
    command = [sys.executable, "-m", "rtloop.tools.cli", "run", case.config, *CASE_OPTIONS,
               "--log", str(log), "--summary", str(summary)]
    for o in case.overrides:
        command += ["--set", o]
    return command


def run_case(case: Case, directory: Path, index: int) -> tuple[int, str, Path]:
    """Run one case as ``rtloop run``; returns (exit code, last stderr line, log path)."""
    name = case_name(index, case.label)
    log, summary = directory / f"{name}.rtlog", directory / f"{name}.json"
    proc = subprocess.run(run_command(case, log, summary), capture_output=True, text=True)
    message = (proc.stderr.strip().splitlines() or [""])[-1]
    return proc.returncode, message, log


def run_cases(cases: list[Case], directory: Path, jobs: int | None = None,
              cluster: str | None = None, band: float = 0.02,
              progress: Any = None) -> list[CaseResult]:
    """Run every case (a local pool of processes, or a Dask cluster) and measure the logs.
    ``progress(done, total, label, code)`` is called as each local case ends."""
    outcomes: list[Any]
    if cluster:
        outcomes = _run_on_cluster(cases, directory, cluster)
    else:
        workers = jobs or os.cpu_count() or 1
        outcomes = [None] * len(cases)
        with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(run_case, case, directory, i): i
                       for i, case in enumerate(cases)}
            for done, future in enumerate(concurrent.futures.as_completed(futures), 1):
                i = futures[future]
                outcomes[i] = future.result()
                if progress is not None:
                    progress(done, len(cases), cases[i].label, outcomes[i][0])
    return [measure(case, code, message, log, band) for case, (code, message, log)
            in zip(cases, outcomes)]


def _run_on_cluster(cases: list[Case], directory: Path, address: str
                    ) -> list[tuple[int, str, Path]]:
    """The same runs on the workers of a Dask cluster; each returns its log's bytes."""
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError("rtloop compare", "--cluster",
                          "needs the optional extra: pip install 'rtloop[cluster]'") from None
    try:
        client = Client(address, timeout=CLUSTER_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as exc:  # nothing listening, a bad address
        raise ClusterError(f"no Dask scheduler answers at {address} within "
                           f"{CLUSTER_TIMEOUT} s ({type(exc).__name__})") from None
    with client:
        futures = [client.submit(_remote_run, Path(case.config).name,
                                 read_text_file(case.config, MAX_CONFIG_BYTES, "config"),
                                 case.overrides, pure=False)
                   for case in cases]
        results = client.gather(futures)
    outcomes = []
    for index, (code, message, data) in enumerate(results):
        log = directory / f"{case_name(index, cases[index].label)}.rtlog"
        log.write_bytes(data)
        outcomes.append((code, message, log))
    return outcomes


def _remote_run(name: str, text: str, overrides: list[str]) -> tuple[int, str, bytes]:
    """On a cluster worker: write the config's text to a scratch directory, run the case
    there, return the log's bytes (the worker needs rtloop installed, not our files).

    Dask moves this function and its plain arguments with its own serialisation (pickle-based,
    between the nodes of the user's own cluster); rtloop's data stays msgpack and JSON.
    """
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / name
        config.write_text(text)
        code, message, log = run_case(Case("remote", str(config), overrides), Path(tmp), 0)
        return code, message, log.read_bytes() if log.exists() else b""


def measure(case: Case, code: int, message: str, log_path: Path,
            band: float = 0.02) -> CaseResult:
    if not log_path.exists() or log_path.stat().st_size == 0:
        return CaseResult(case, code, message or "no run log", None, None)
    log = read_log(log_path)
    config = parse_config(log.header["config"], log.header.get("config_file", case.config))
    result = CaseResult(case, code, message, log, config)
    result.metrics = {j.name: joint_metrics(log, config, j.name, band) for j in config.joints}
    return result


def joint_metrics(log: RunLog, config: Config, joint: str, band: float = 0.02
                  ) -> dict[str, Any]:
    """The figures of one joint of one run (see the module docstring)."""
    settings = next(j for j in config.joints if j.name == joint)
    dt = config.run.period
    t = log.column("t")
    reference = log.column(f"{joint}.reference")
    position = log.column(f"{joint}.position")
    error = log.column(f"{joint}.error")
    interface = INTERFACES[settings.actuator.command]  # the command columns are named after it
    applied = log.column(f"{joint}.{interface.applied_column}")
    requested = (log.column(f"{joint}.{interface.command_column}")
                 + log.column(f"{joint}.disturbance"))
    end = t[-1] + dt if len(t) else 0.0
    jumps = sorted(set(settings.reference.jumps()) | set(settings.disturbance.jumps()))
    edges = [j for j in jumps if j < end] + [end]
    settling: list[float | None] = []
    overshoot: list[float] = []
    for start, stop in zip(edges, edges[1:]):
        window = (t >= start) & (t < stop)
        outside = np.flatnonzero(np.abs(error[window]) > band)
        if not outside.size:
            settling.append(0.0)
        elif outside[-1] == window.sum() - 1:
            settling.append(None)  # still outside the band when the next jump comes
        else:
            settling.append(float(t[window][outside[-1] + 1] - start))
        if start in settings.reference.jumps():
            before = settings.reference.value(start - dt)
            direction = np.sign(settings.reference.value(start) - before)
            overshoot.append(float(max(0.0, np.max(direction * (position[window]
                                                               - reference[window])))))
    return {
        "iae": float(np.abs(error).sum() * dt),
        "ise": float((error**2).sum() * dt),
        "max_abs_error": float(np.abs(error).max()) if len(error) else 0.0,
        "overshoot": max(overshoot) if overshoot else 0.0,
        "jumps": [float(j) for j in edges[:-1]],
        "settling_times": settling,
        "time_in_saturation": float(np.count_nonzero(np.abs(requested) > settings.command_bound)
                                    * dt),
        "energy": float((applied**2).sum() * dt),
    }


def format_table(results: list[CaseResult], band: float = 0.02) -> str:
    """A plain-text table, one row per case and joint."""
    w = max([4] + [len(r.case.label) for r in results])
    head = (f"{'case':{w}s} {'joint':8s} {'IAE':>8s} {'ISE':>8s} {'max|e|':>7s} {'oversh':>7s} "
            f"{'t_sat':>6s} {'energy':>8s}  settling after each jump (s, band {band:g} rad)")
    lines = [head, "-" * len(head)]
    for r in results:
        if r.log is None or r.exit_code != 0:
            lines.append(f"{r.case.label:{w}s} failed (exit {r.exit_code}): {r.message}")
            if r.log is None:
                continue
        for joint, m in r.metrics.items():
            settle = " ".join(f"{j:g}:{'-' if s is None else f'{s:.2f}'}"
                              for j, s in zip(m["jumps"], m["settling_times"]))
            lines.append(f"{r.case.label:{w}s} {joint[:8]:8s} {m['iae']:8.4f} "
                         f"{m['ise']:8.4f} {m['max_abs_error']:7.4f} {m['overshoot']:7.4f} "
                         f"{m['time_in_saturation']:6.2f} {m['energy']:8.1f}  {settle}")
    return "\n".join(lines)


def comparison_figure(results: list[CaseResult], path: str | Path) -> Path:
    """Write :func:`build_comparison_figure` as a PNG."""
    from rtloop.tools.plots import save_figure

    return save_figure(build_comparison_figure(results), path, dpi=100)


def build_comparison_figure(results: list[CaseResult]) -> Any:
    """One PNG: per joint, position against the reference, the tracking error, the applied
    voltage; one line per case, its legend the case's label. The error is the paper's
    xi = q - yd, against the reference model's yd, as in ``rtloop plot`` (the table's figures
    are against the reference nu_d, as the run summary's)."""
    from matplotlib.figure import Figure

    shown = [(r.case.label, r.log, r.config) for r in results
             if r.log is not None and r.config is not None]
    joints = [j.name for j in shown[0][2].joints] if shown else []
    fig = Figure(figsize=(7 * max(len(joints), 1), 9))
    axes = fig.subplots(3, max(len(joints), 1), sharex=True, squeeze=False)
    for col, joint in enumerate(joints):
        top, mid, bottom = axes[0][col], axes[1][col], axes[2][col]
        _, first, config = shown[0]
        settings = next(j for j in config.joints if j.name == joint)
        interface = INTERFACES[settings.actuator.command]
        top.plot(first.column("t"), first.column(f"{joint}.reference"), "k--", lw=1,
                 label="reference")
        for label, log, case_config in shown:
            t = log.column("t")
            top.plot(t, log.column(f"{joint}.position"), lw=1, label=label)
            mid.plot(t, log.column(f"{joint}.position") - log.column(f"{joint}.desired"), lw=1,
                     label=label)
            command = next(j for j in case_config.joints if j.name == joint).actuator.command
            bottom.plot(t, log.column(f"{joint}.{INTERFACES[command].applied_column}"), lw=1,
                        label=label)
        for v in (settings.command_bound, -settings.command_bound):
            bottom.axhline(v, color="r", ls=":", lw=1)
        top.set_title(f"{joint}: response")
        top.set_ylabel("position (rad)")
        mid.set_title(f"{joint}: tracking error xi = q - yd")
        mid.set_ylabel("xi (rad)")
        bottom.set_title(f"{joint}: applied {interface.name}")
        bottom.set_ylabel(interface.unit)
        bottom.set_xlabel("t (s)")
        for ax in (top, mid, bottom):
            ax.legend(fontsize=8)
        for ax in (top, mid, bottom):
            ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


def results_json(results: list[CaseResult]) -> str:
    return json.dumps([{"label": r.case.label, "config": r.case.config,
                        "overrides": r.case.overrides, "exit_code": r.exit_code,
                        "message": r.message, "joints": r.metrics} for r in results], indent=2)
