"""``rtloop identify CONFIG``: the closed-loop identification experiment of the paper's Section 4.

A normal run config (plant, driver, joints, a stabilising controller such as ``pd``) plus an
``[identify]`` table. The command

1. builds the set-point sequence: ``steps`` (estimation) then ``validation_steps``, each held for
   ``dwell`` seconds, as the identified joint's reference (a held table), and sets
   ``run.duration`` to its length (so neither may be in the config);
2. runs it as ``rtloop run`` runs a config (a :class:`rtloop.runner.session.RunSession`: the loop
   alone in its process, the log and telemetry in the companion; any driver, lockstep by
   default), the loop's clamp keeping the excitation within +-Vmax, with an
   :class:`rtloop.identify.estimator.OnlineArxEstimator` as a sink: applied voltage in, measured
   angle out, decimated to ``sample_time``, RLS (60) online on the estimation part;
3. converts the final estimate to continuous time (ZOH d2c), simulates it on the validation
   part and reports the fit; prints the models, poles and zeros; writes the model file that the
   ``identified`` plant reads, and with ``--plot DIR`` the figures of
   :mod:`rtloop.tools.ident_plots`.

``[identify]``'s keys, their defaults and bounds are declared once, in
:class:`rtloop.identify.config.IdentifySettings` (the docs' key reference is generated
from it).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import rtloop
from drivers import make_driver
from rtloop.config.schema import Config
from rtloop.core.clock import make_clock
from rtloop.core.loop import Loop, RunResult
from rtloop.errors import ExitCode
from rtloop.identify.config import IdentifySettings, load_identify_config
from rtloop.identify.estimator import (
    IdentificationError,
    IdentifiedModel,
    OnlineArxEstimator,
    RlsDiagnostics,
    arx_regression,
    fit_percent,
    format_polynomial,
    format_roots,
    poles_zeros,
    rls_diagnostics,
    simulate_arx,
    write_model,
)


@dataclass
class IdentificationResult:
    """What an identification experiment found, with the data behind it (for plots)."""

    settings: IdentifySettings
    model: IdentifiedModel
    diagnostics: RlsDiagnostics
    history: np.ndarray  # Theta after each RLS update, one row per update
    history_times: np.ndarray  # s, the time of each update's sample
    validation_times: np.ndarray
    validation_measured: np.ndarray
    validation_simulated: np.ndarray
    fit: float
    decimation: int = 1  # loop ticks per model sample
    unsettled: list[str] = field(default_factory=list)


def analyse(estimator: OnlineArxEstimator, settings: IdentifySettings) -> IdentificationResult:
    """The final RLS estimate as a model, its diagnostics, and its fit on the validation part."""
    structure, ts = settings.structure, settings.sample_time
    n, n_est = estimator.samples, settings.estimation_samples
    u, y = estimator.u[:n], estimator.y[:n]
    if estimator.rls.updates < 5 * structure.n_params:
        raise IdentificationError(f"only {estimator.rls.updates} RLS updates: the run ended "
                                  "too early for an estimate")
    if n - n_est <= structure.lag + 1:
        raise IdentificationError("the run ended before the validation steps")
    phi, target = arx_regression(u[:n_est], y[:n_est], structure)
    diagnostics = rls_diagnostics(estimator.rls, phi, target)
    theta = estimator.rls.theta
    model = IdentifiedModel.from_theta(theta, structure, ts)
    # Validation: the model's simulation over the validation steps, started from the measured
    # samples just before them (initial conditions), compared after those.
    lag = structure.lag
    start = n_est - lag
    simulated = simulate_arx(theta, structure, u[start:], y[start:])[lag:]
    measured = y[n_est:]
    unsettled = []
    levels = settings.steps + settings.validation_steps
    per_level = round(settings.dwell / ts)
    previous = 0.0
    for i, level in enumerate(levels):
        j = (i + 1) * per_level - 1
        if j < n:
            error = abs(y[j] - level)
            if error > max(0.02, 0.05 * abs(level - previous)):
                unsettled.append(f"set point {i + 1} ({level:g} rad at t = "
                                 f"{i * settings.dwell:g} s): still {error:.3f} rad away at the "
                                 "end of its dwell")
        previous = level
    history = np.array(estimator.rls.history)
    return IdentificationResult(
        settings, model, diagnostics, history,
        np.array(estimator.update_samples, dtype=float) * ts,
        np.arange(n_est, n) * ts, measured, simulated, fit_percent(measured, simulated),
        estimator.factor, unsettled)


def add_estimator(loop: Loop, config: Config, settings: IdentifySettings) -> OnlineArxEstimator:
    """The experiment's estimator, a sink of ``loop``: applied voltage in, measured angle out,
    decimated to the sample time."""
    factor = round(settings.sample_time / config.run.period)
    estimator = OnlineArxEstimator(loop.columns, settings.joint, factor, settings.structure,
                                   settings.c, settings.forgetting,
                                   settings.estimation_samples, config.run.ticks // factor)
    loop.sinks.append(estimator)
    return estimator


def make_experiment(config: Config, settings: IdentifySettings,
                    ) -> tuple[Loop, OnlineArxEstimator]:
    """The ordinary loop of ``config`` (driver registry, clock) with the estimator as a sink,
    without a companion (a sweep's, a test's)."""
    loop = Loop(config, make_driver(config), make_clock(config.run.clock, config.run.period,
                                                        config.run.realtime, config.run.overrun))
    return loop, add_estimator(loop, config, settings)


def run_identification(config: Config, settings: IdentifySettings,
                       ) -> tuple[RunResult, IdentificationResult | None, str]:
    """Run the experiment; returns (how the run ended, the result or None, why there is none)."""
    loop, estimator = make_experiment(config, settings)
    run = loop.run()
    result, why = _analyse_or_why(estimator, settings)
    return run, result, why


def _analyse_or_why(estimator: OnlineArxEstimator, settings: IdentifySettings,
                    ) -> tuple[IdentificationResult | None, str]:
    try:
        return analyse(estimator, settings), ""
    except IdentificationError as exc:
        return None, str(exc)


def settings_record(settings: IdentifySettings) -> dict[str, Any]:
    """``settings`` as plain values, for the run log's header."""
    return asdict(settings)


def result_from_log(path: str | Path) -> IdentificationResult:
    """Replay the run log of ``rtloop identify --log`` through a fresh estimator: the same
    samples, RLS history and model as online (for ``rtloop plot``). Raises LogError or
    IdentificationError."""
    from rtloop.runner.runlog import LogError, read_log

    log = read_log(path)
    record = log.header.get("identify")
    if not isinstance(record, dict):
        raise LogError(f"{path}: not the log of an identification run (no 'identify' header)")
    try:
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                                  for k, v in record.items()}
        settings = IdentifySettings(**values)
        settings.structure  # noqa: B018 - checks the orders as ArxStructure does
    except (TypeError, KeyError, ValueError) as exc:
        raise LogError(f"{path}: unreadable 'identify' header ({exc})") from None
    factor = round(settings.sample_time / log.header["period"])
    estimator = OnlineArxEstimator(log.columns, settings.joint, factor, settings.structure,
                                   settings.c, settings.forgetting,
                                   settings.estimation_samples, len(log.data) // factor)
    for row in log.data.tolist():
        estimator.record(row)
    return analyse(estimator, settings)


def model_info(config: Config, result: IdentificationResult) -> dict[str, Any]:
    s = result.settings
    return {
        "config": config.file, "joint": s.joint, "plant": config.plant_kind,
        "driver": config.driver_kind, "seed": config.run.seed,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "rtloop": rtloop.__version__, "loop_period": config.run.period,
        "estimation_samples": s.estimation_samples,
        "validation_samples": len(result.validation_measured),
        "rls_c": s.c, "forgetting": s.forgetting,
        "theta_names": s.structure.names(), "theta": result.model.theta,
        "fit_percent": result.fit,
    }


def report(result: IdentificationResult) -> list[str]:
    """The printed summary: discrete model (61), continuous (62), poles/zeros, fit."""
    s, m = result.settings, result.model
    lines = [f"identified {s.joint}: ARX(na={s.structure.na}, nb={s.structure.nb}, "
             f"delay={s.structure.delay}) at Ts = {s.sample_time:g} s, RLS (60) with P(0) = "
             f"{s.c:g} I, lambda = {s.forgetting:g}, {len(result.history)} updates",
             f"  decimated {result.decimation}:1 from the loop: the angle sampled at each model "
             "instant, the applied voltage averaged over each sample",
             ("  warning: " if result.diagnostics.slow else "  ") + result.diagnostics.message]
    lines.append("  Theta = [" + ", ".join(f"{n} = {v:.6g}" for n, v in
                                         zip(s.structure.names(), m.theta)) + "]")
    lines.append(f"  discrete (like (61)):   B/A = ({format_polynomial(m.num_d, 'q')}) / "
                 f"({format_polynomial(m.den_d, 'q')})")
    pz_d = poles_zeros(m.num_d, m.den_d, discrete=True)
    lines.append(f"    poles z = {format_roots(pz_d.poles)}; zeros z = "
                 f"{format_roots(pz_d.zeros)}"
                 + ("  (a zero outside the unit circle)" if pz_d.nonminimum_phase else ""))
    if m.num_c is None or m.den_c is None:
        lines.append(f"  continuous: none ({m.continuous_error})")
    else:
        lines.append(f"  continuous (like (62)): T(s) = ({format_polynomial(m.num_c, 's')}) / "
                     f"({format_polynomial(m.den_c, 's')})")
        pz = poles_zeros(m.num_c, m.den_c)
        lines.append(f"    poles s = {format_roots(pz.poles, 'rad/s')}; zeros s = "
                     f"{format_roots(pz.zeros, 'rad/s')}")
        if pz.nonminimum_phase:
            lines.append("    NON-MINIMUM PHASE: a zero in the right half plane")
        gain, pole = m.gain_and_pole()
        lines.append(f"    T(s) ~ K / (s (s + a)) with K = {gain:.4g}, a = {pole:.4g} rad/s")
    lines.append(f"  fit on the validation steps (t = {result.validation_times[0]:g} .. "
                 f"{result.validation_times[-1]:g} s): {result.fit:.1f} %")
    lines += [f"  warning: {text}" for text in result.unsettled]
    return lines


def cmd_identify(args: argparse.Namespace) -> int:
    """The experiment as ``rtloop run`` runs a config: its own session (the log, telemetry and
    progress in the companion process, the loop alone in this one), the estimator a sink."""
    from rtloop.runner.session import RunSession, SessionOptions, StartError

    overrides = list(args.set or [])
    config, settings = load_identify_config(args.config, overrides)
    if note := _hold_note(config, settings):
        print(note)
    options = SessionOptions(log_path=Path(args.log) if args.log else None,
                             progress=sys.stdout.isatty(),
                             header={"identify": settings_record(settings)})
    session = RunSession(config, options)
    experiment: dict[str, OnlineArxEstimator] = {}

    def attach(started: RunSession) -> None:
        experiment["estimator"] = add_estimator(started.loop, config, settings)

    try:
        run = session.run_and_tell(attach)
    except StartError as exc:
        print(f"rtloop: {exc}; not starting (exit {int(exc.exit_code)})", file=sys.stderr)
        return int(exc.exit_code)
    estimator = experiment["estimator"]
    print(f"{run.reason}: {run.message} ({run.ticks} ticks, {run.ticks * config.run.period:g} s)")
    if run.exit_code != ExitCode.OK:
        print(f"rtloop: the experiment did not complete: {run.message} "
              f"(exit {int(run.exit_code)})", file=sys.stderr)
        return int(run.exit_code)
    result, why = _analyse_or_why(estimator, settings)
    if result is None:
        print(f"rtloop: identification failed: {why}", file=sys.stderr)
        return ExitCode.CONFIG
    for line in report(result):
        print(line)
    if result.model.num_c is None:
        print("rtloop: no continuous model, so no model file for the identified plant",
              file=sys.stderr)
        return ExitCode.CONFIG
    out = Path(args.out or settings.out)
    try:
        write_model(out, result.model, model_info(config, result))
        print(f"  model: {out}")
        print(f"  simulate on it: rtloop run configs/step.toml "
              f"--set plant.identified.model={out.resolve()}")
        if args.plot:
            from rtloop.tools.ident_plots import plot_identification

            for path in plot_identification(result, args.plot):
                print(f"  plot: {path}")
    except OSError as exc:
        print(f"rtloop: cannot write {exc.filename or out}: {exc.strerror or exc}",
              file=sys.stderr)
        return ExitCode.CONFIG
    return 0


def _hold_note(config: Config, settings: IdentifySettings) -> str:
    """A note when the identified joint's controller does not hold its voltage for Ts."""
    joint = next(j for j in config.joints if j.name == settings.joint)
    ticks = round(settings.sample_time / config.run.period)
    if joint.controller_kind == "pd" and joint.controller.hold_ticks == ticks:
        return ""
    return (f"note: the {joint.controller_kind!r} controller of {joint.name} does not hold its "
            f"voltage for the sample time ({settings.sample_time:g} s): the model input is the "
            "mean voltage over each sample, which a ZOH model only approximates")
