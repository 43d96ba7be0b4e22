"""``rtloop bringup CONFIG``: the first thing to run on a new rig, guided and safe.

With every joint's position limit armed and small voltage pulses (``--volts``, default 1 V, at
most the joint's vmax), it drives one joint at a time through the config's driver (the
in-process model, the emulator process or, later, the real card: the driver interface, in the
config's clock) and measures:

- the sensor noise at rest (the potentiometer's and the tacho's, after a linear trend);
- the sign: positive volts should give positive velocity, else "motor or sensor reversed" (the
  motor when the potentiometer and the tacho agree, the sensor that disagrees otherwise);
- the potentiometer's gain against the integral of the tacho's velocity;
- the velocity per volt and the tacho's gain, against the config's plant model;
- the amplifier's offset (the command volts at which the motor sees 0 V) and its dead band.

Every figure is compared with the same experiment run on the config's own model of the rig
(the in-process plant with the rig table's sensors and amplifier, same seed): a correct rig gives
the model's figures exactly, so what differs is the rig. The velocity-per-volt ratio through the
tacho and through the potentiometer tell three suspects apart (the amplifier and motor, the
tacho, the potentiometer): the explanation with the fewest differences wins; when none has fewer
than two, the tacho's gain (a datasheet value) is trusted and the report says so. (Two ratios
for three suspects: several gains wrong at once can be put on the wrong key; a second bring-up
with the corrected file shows it.)

It prints a table of measured against configured and writes a corrected ``[rig]`` file (only the
keys that differ change) that a run uses in one step: ``--set rig.include=FILE``.
It refuses to start without position limits (``joints.<name>.limits.position``); a limit
reached stops the joint at 0 V (exit 5).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rtloop.errors import ConfigError, ExitCode, FaultError, RtloopError

LEVELS = (0.25, 0.5, 0.75, 1.0)  # fractions of --volts, each pulsed + then -
GAIN_TOLERANCE = 0.05  # relative: a gain closer than this to the model's is "the same"
VOLT_TOLERANCE = 0.05  # V: an offset or dead band within this of the model's is "the same"
NOISE_RATIO = 2.0  # noise within a factor of the model's is "the same"


@dataclass(frozen=True)
class Plan:
    """The experiment: ``rest`` s at 0 V, then each level's +volts and -volts for ``hold`` s."""

    volts: float = 1.0
    hold: float = 1.0
    rest: float = 1.0

    def segments(self, period: float) -> list[tuple[float, int]]:
        rest, hold = round(self.rest / period), round(self.hold / period)
        out = [(0.0, rest)]
        for level in LEVELS:
            out += [(level * self.volts, hold), (-level * self.volts, hold)]
        return out + [(0.0, rest // 2)]


@dataclass
class Record:
    """One joint's experiment: the command of each tick and the readings before it."""

    commands: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray


def run_experiment(driver: Any, clock: Any, plan: Plan, period: float, dof: int, joint: int,
                   limits: list[tuple[float, float | None]] | None = None) -> Record:
    """Drive ``joint`` through ``plan`` (the others at 0 V) with ``driver`` (opened here and
    stopped at 0 V whatever happens); ``limits`` (position, speed) per joint are checked on
    every reading."""
    commands = np.concatenate([np.full(n, v) for v, n in plan.segments(period)])
    n = len(commands)
    positions, velocities = np.zeros(n + 1), np.zeros(n + 1)
    voltages = [0.0] * dof
    with driver:
        clock.start()
        try:
            for k in range(n + 1):
                clock.wait(k)
                sample = driver.read()
                if limits is not None:
                    _check(sample, limits, k * period)
                positions[k] = sample.positions[joint]
                velocities[k] = sample.velocities[joint]
                if k < n:
                    voltages[joint] = float(commands[k])
                    driver.write(voltages)
        finally:
            clock.stop()
    return Record(np.append(commands, 0.0), positions, velocities)


def _check(sample: Any, limits: list[tuple[float, float | None]], t: float) -> None:
    for j, ((position, speed), q, v) in enumerate(zip(limits, sample.positions,
                                                      sample.velocities)):
        if not (math.isfinite(q) and math.isfinite(v)):
            raise FaultError(f"joint {j + 1}: a sensor reads {q!r} rad, {v!r} rad/s at "
                             f"t = {t:.3f} s", ExitCode.SENSOR)
        if abs(q) > position:
            raise FaultError(f"joint {j + 1}: position {q:.3f} rad beyond the limit "
                             f"+-{position:g} rad at t = {t:.3f} s: stopped at 0 V (lower "
                             "--volts or --hold, or widen the limit)", ExitCode.LIMIT)
        if speed is not None and abs(v) > speed:
            raise FaultError(f"joint {j + 1}: speed {v:.3f} rad/s beyond the limit "
                             f"+-{speed:g} rad/s at t = {t:.3f} s: stopped at 0 V", ExitCode.LIMIT)


# ---------------------------------------------------------------------------- the figures


@dataclass
class Figures:
    """What one experiment shows (in the driver's calibrated units)."""

    pot_noise: float  # rad rms at rest
    tacho_noise: float  # rad/s rms at rest
    commands: np.ndarray  # V of each segment (the rest, then the pulses)
    speeds: np.ndarray  # rad/s: its steady velocity through the tacho
    pot_per_tacho: float  # d(pot angle) / d(integral of the tacho's velocity)
    # From fit(): velocity = slope dead_zone(command + offset, dead_band) + load.
    slope: float = 0.0  # rad/s per V (signed): the velocity per volt
    offset: float = 0.0  # V: the motor sees command + offset
    dead_band: float | None = None  # V (command), None when one direction never moved

    def fit(self, load: float) -> Figures:
        """Fit slope, offset and dead band, given ``load``: the velocity (rad/s, as this rig's
        tacho reads it) with 0 V at the motor, which gravity gives."""
        u, w = self.commands, self.speeds - load
        threshold = max(4.0 * self.tacho_noise, 0.03 * float(np.max(np.abs(w))), 1e-9)
        moving = np.abs(w) > threshold
        if moving.sum() < 2:
            raise FaultError(f"the joint did not move with these pulses (steady speeds "
                             f"{np.round(self.speeds, 4).tolist()} rad/s): amplifier off, a dead "
                             "band beyond --volts, or a broken wire", ExitCode.SENSOR)
        slope, _ = np.polyfit(u[moving], w[moving], 1)
        side = np.sign(w / slope)  # +1: the motor sees positive volts
        plus, minus = moving & (side > 0), moving & (side < 0)
        if plus.sum() and minus.sum() and moving.sum() >= 3:
            a = np.column_stack([u, plus.astype(float), minus.astype(float)])[moving]
            k, c_plus, c_minus = np.linalg.lstsq(a, w[moving], rcond=None)[0]
            offset, band = (c_plus + c_minus) / (2.0 * k), (c_minus - c_plus) / (2.0 * k)
        else:
            k, c = np.polyfit(u[moving], w[moving], 1)
            offset, band = c / k, None
        return replace(self, slope=float(k), offset=float(offset),
                       dead_band=None if band is None else float(band))


def _detrended_std(y: np.ndarray) -> float:
    x = np.arange(len(y), dtype=float)
    residual = y - np.polyval(np.polyfit(x, y, 1), x)
    return float(np.std(residual))


def figures(record: Record, plan: Plan, period: float, filter_hz: float) -> Figures:
    """The figures of one experiment before the amplifier's fit (see the module docstring)."""
    segments = plan.segments(period)
    q, v = record.positions, record.velocities
    rest = segments[0][1]
    settle = min(rest // 3, rest - 10)
    pot_noise = _detrended_std(q[settle:rest + 1])
    tacho_noise = _detrended_std(v[settle:rest + 1])
    # Steady velocity of each segment: the mean over its second half (the readings after its
    # writes: reading k follows write k - 1).
    commands, speeds, start = [], [], 0
    for volts, n in segments[:-1]:
        commands.append(volts)
        speeds.append(float(np.mean(v[start + n // 2 + 1:start + n + 1])))
        start += n
    # The potentiometer against the integral of the tacho, through the same RC filter as the
    # potentiometer's (so that its lag does not bias the fit).
    integral = np.concatenate([[0.0], np.cumsum(v[:-1]) * period])
    if filter_hz > 0:
        alpha = 1.0 - math.exp(-period * 2.0 * math.pi * filter_hz)
        filtered = np.empty_like(integral)
        y = 0.0
        for i, x in enumerate(integral):
            y += alpha * (x - y)
            filtered[i] = y
        integral = filtered
    moved = slice(rest, None)
    pot_per_tacho = float(np.polyfit(integral[moved], q[moved] - q[rest], 1)[0])
    return Figures(pot_noise, tacho_noise, np.array(commands), np.array(speeds), pot_per_tacho)


# ---------------------------------------------------------------------------- the verdict


@dataclass
class JointReport:
    """Measured against configured for one joint, and its corrected calibration."""

    name: str
    rig: Figures
    model: Figures
    configured: dict[str, float]
    corrected: dict[str, float]
    reversed: str | None = None  # "motor", "tacho", "potentiometer"
    notes: list[str] = field(default_factory=list)
    rows: list[tuple[str, str, str, bool]] = field(default_factory=list)

    @property
    def differs(self) -> bool:
        return any(row[3] for row in self.rows)


def _off(ratio: float) -> bool:
    return abs(ratio - 1.0) > GAIN_TOLERANCE


def judge(name: str, rig: Figures, model: Figures, joint: Any) -> JointReport:
    """Explain the rig's figures against the model's; correct the calibration ``joint``."""
    configured = {"pot_gain": joint.pot_gain, "tacho_gain": joint.tacho_gain,
                  "amplifier_gain": joint.amplifier_gain,
                  "amplifier_offset": joint.amplifier_offset, "dead_band": joint.dead_band}
    # The model's load: its velocity at rest, 0 V at its (exact) motor. The rig's tacho reads
    # the same load scaled by its own gain: fitted once with the model's, then with the tacho's
    # ratio the first fit explains.
    load = float(model.speeds[0])
    model = model.fit(load)
    rig = rig.fit(load)
    rig = rig.fit(load * _explain(rig, model).tacho_signed)
    report = JointReport(name, rig, model, configured, dict(configured))
    x = _explain(rig, model)
    report.reversed = x.reversed
    through_tacho, motor, tacho, pot = x.through_tacho, x.motor, x.tacho, x.pot
    motor_sign, tacho_sign, pot_sign = x.signs
    if x.ambiguous:
        report.notes.append("the amplifier/motor, the tacho and the potentiometer cannot all be "
                            "told apart: the tacho's gain was trusted")
    c = report.corrected
    for key, ratio, sign in (("amplifier_gain", motor, motor_sign), ("tacho_gain", tacho,
                             tacho_sign), ("pot_gain", pot, pot_sign)):
        if _off(ratio) or sign < 0:  # within the tolerance only the sign changes
            c[key] = _round(configured[key] * (ratio if _off(ratio) else 1.0) * sign)
    offset = rig.offset - model.offset  # command volts (the model's: the D/A's rounding)
    if abs(offset) > VOLT_TOLERANCE:
        c["amplifier_offset"] = _round(joint.amplifier_offset - offset / joint.amplifier_gain)
    band = None
    if rig.dead_band is not None and model.dead_band is not None:
        band = rig.dead_band - model.dead_band
        if abs(band) > VOLT_TOLERANCE:
            c["dead_band"] = _round(max(0.0, joint.dead_band + band * motor))
    else:
        report.notes.append("the dead band was not measured (one direction never moved): "
                            "raise --volts")
    sign_text = "positive" if report.reversed is None else f"{report.reversed} reversed"
    report.rows = [
        ("sign (+V gives +velocity)", sign_text, "positive", report.reversed is not None),
        ("pot noise at rest (mrad)", f"{rig.pot_noise * 1e3:.3f}", f"{model.pot_noise * 1e3:.3f}",
         not _similar_noise(rig.pot_noise, model.pot_noise)),
        ("tacho noise at rest (rad/s)", f"{rig.tacho_noise:.5f}", f"{model.tacho_noise:.5f}",
         not _similar_noise(rig.tacho_noise, model.tacho_noise)),
        ("velocity per volt (rad/s/V)", f"{rig.slope:+.5f}", f"{model.slope:+.5f}",
         _off(through_tacho)),
        ("pot_gain (V/rad)", f"{abs(joint.pot_gain * pot):.4f}", f"{abs(joint.pot_gain):.4f}",
         _off(pot)),
        ("tacho_gain (V per rad/s)", f"{abs(joint.tacho_gain * tacho):.4f}",
         f"{abs(joint.tacho_gain):.4f}", _off(tacho)),
        ("amplifier_gain (V/V)", f"{abs(joint.amplifier_gain * motor):.4f}",
         f"{abs(joint.amplifier_gain):.4f}", _off(motor)),
        ("amplifier offset (V)", f"{offset:+.3f}", "+0.000", abs(offset) > VOLT_TOLERANCE),
        ("dead band (V)", "-" if band is None else f"{max(0.0, joint.dead_band + band):.3f}",
         f"{joint.dead_band:.3f}", band is not None and abs(band) > VOLT_TOLERANCE),
    ]
    return report


@dataclass(frozen=True)
class Explanation:
    """The simplest account of a rig's figures against the model's: what is reversed and the
    true/configured ratio of the amplifier-and-motor, the tacho and the potentiometer."""

    through_tacho: float  # velocity per volt through the tacho, rig / model (signed)
    reversed: str | None
    signs: tuple[float, float, float]  # motor, tacho, pot: -1 where reversed
    motor: float
    tacho: float
    pot: float
    ambiguous: bool

    @property
    def tacho_signed(self) -> float:
        return self.tacho * self.signs[1]


def _explain(rig: Figures, model: Figures) -> Explanation:
    """Velocity per volt through the tacho and through the potentiometer, against the model's,
    tell the three suspects apart: the explanation with the fewest differences wins; when none
    has fewer than two (all three tie), the tacho's gain is trusted."""
    through_tacho = rig.slope / model.slope
    through_pot = through_tacho * rig.pot_per_tacho / model.pot_per_tacho
    which = {(False, False): "motor", (False, True): "tacho",
             (True, False): "potentiometer"}.get((through_tacho > 0, through_pot > 0))
    motor_sign, tacho_sign, pot_sign = (-1.0 if which == s else 1.0
                                        for s in ("motor", "tacho", "potentiometer"))
    mt, mp = abs(through_tacho), abs(through_pot)
    # (motor/amplifier, tacho, pot) ratios under each explanation.
    explanations = [(mt, 1.0, mp / mt), (1.0, mt, mp), (mp, mt / mp, 1.0)]
    counts = [sum(_off(r) for r in e) for e in explanations]
    best = min(counts)
    ambiguous = best >= 2 and counts.count(best) == 3
    motor, tacho, pot = explanations[0 if ambiguous else counts.index(best)]
    return Explanation(through_tacho, which, (motor_sign, tacho_sign, pot_sign), motor, tacho,
                       pot, ambiguous)


def _similar_noise(rig: float, model: float) -> bool:
    if model == 0.0:
        return rig == 0.0
    return 1.0 / NOISE_RATIO <= rig / model <= NOISE_RATIO


def _round(value: float) -> float:
    return float(f"{value:.5g}")


# ---------------------------------------------------------------------------- the command


def model_config(config: Any) -> Any:
    """The config's own model of the rig: the in-process plant with the rig table's sensors and
    the card's output stage (an in-process config's own switches), without any
    ``[emulator.truth]``, in lockstep."""
    from drivers.inprocess import InProcessParams

    inprocess = config.driver_kind == "inprocess"  # its own switches; a card: both modelled
    params = config.driver if inprocess else InProcessParams(sensors=True, output=True)
    emulator = replace(config.emulator, hardware=None) if config.emulator is not None else None
    return replace(config, driver_kind="inprocess", driver=params,
                   emulator=emulator, run=replace(config.run, clock="lockstep"))


def check_config(config: Any, plan: Plan) -> list[tuple[float, float | None]]:
    """Refuse what bring-up cannot do safely (ConfigError, exit 2); the limits per joint."""
    if config.driver_kind not in ("inprocess", "daq", "comedi"):
        raise ConfigError(config.file, "driver.kind", f"bring-up measures a potentiometer and "
                          f"tacho rig (inprocess, daq, comedi), not {config.driver_kind!r}")
    limits = []
    for joint in config.joints:
        if joint.actuator.command != "voltage":  # its steps are volts at the amplifier
            raise ConfigError(config.file, f"joints.{joint.name}.actuator.command",
                              f"bring-up steps a voltage amplifier, and this actuator takes "
                              f"{joint.actuator.command}")
        if joint.position_limit is None:
            raise ConfigError(config.file, f"joints.{joint.name}.limits.position",
                              "bring-up refuses to move a joint without a position limit "
                              "(rad): set it first")
        if plan.volts > joint.vmax:
            raise ConfigError(config.file, f"joints.{joint.name}.vmax",
                              f"--volts {plan.volts:g} is beyond vmax = {joint.vmax:g} V")
        limits.append((joint.position_limit, joint.speed_limit))
    return limits


def bringup(config: Any, plan: Plan, joints: list[str] | None = None) -> list[JointReport]:
    """Measure each joint (all, or those named) on the rig and on the model; the reports."""
    from drivers import make_driver
    from rtloop.core.clock import make_clock

    limits = check_config(config, plan)
    names = [j.name for j in config.joints]
    for name in joints or []:
        if name not in names:
            raise ConfigError(config.file, "joints", f"no joint {name!r} (the config's: "
                                                     f"{', '.join(names)})")
    model = model_config(config)
    period, dof = config.run.period, len(names)
    reports = []
    for index, name in enumerate(names):
        if joints and name not in joints:
            continue
        rig_joint = config.rig.joints[index]
        clock = make_clock(config.run.clock, period, config.run.realtime, config.run.overrun)
        measured = run_experiment(make_driver(config), clock, plan, period, dof, index, limits)
        expected = run_experiment(make_driver(model), make_clock("lockstep", period), plan,
                                  period, dof, index)
        reports.append(judge(name, figures(measured, plan, period, rig_joint.filter_hz),
                             figures(expected, plan, period, rig_joint.filter_hz), rig_joint))
    return reports


def format_reports(reports: list[JointReport]) -> str:
    lines = []
    for report in reports:
        lines.append(f"{report.name}:{'':24}{'measured':>14}{'configured':>14}")
        for label, measured, configured, differs in report.rows:
            lines.append(f"  {label:<29}{measured:>14}{configured:>14}"
                         f"{'   DIFFERS' if differs else ''}")
        if report.reversed == "motor":
            lines.append("  motor or sensor reversed: the potentiometer and the tacho agree, "
                         "so the motor (its leads, or the amplifier's sign)")
        elif report.reversed is not None:
            lines.append(f"  motor or sensor reversed: the {report.reversed} disagrees with the "
                         "other sensor and the command")
        lines += [f"  note: {note}" for note in report.notes]
    return "\n".join(lines)


def calibration_toml(config: Any, reports: list[JointReport]) -> str:
    """The corrected ``[rig.joints.<name>]`` tables, each key commented with what was
    configured."""
    lines = [f"# rtloop bringup of {config.file}: the rig's calibration as measured (only the",
             "# keys that differed from the config changed). Use it with",
             f"#   rtloop run {config.file} --set rig.include=THIS_FILE"]
    for report in reports:
        lines += ["", f"[rig.joints.{report.name}]"]
        for key, value in report.corrected.items():
            was = report.configured[key]
            note = "" if value == was else f"  # configured {was!r}"
            lines.append(f"{key} = {value!r}{note}")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="the rig's TOML config (limits armed)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (repeatable)")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), help="override run.clock")
    parser.add_argument("--volts", type=float, default=Plan.volts,
                        help="the largest pulse, V (default 1; at most the joint's vmax)")
    parser.add_argument("--hold", type=float, default=Plan.hold,
                        help="seconds per pulse (default 1)")
    parser.add_argument("--joint", action="append", metavar="NAME",
                        help="measure only this joint (repeatable; default all)")
    parser.add_argument("--out", metavar="FILE",
                        help="the corrected calibration (default RUN_OUT/rig-calibrated.toml)")


def main(args: argparse.Namespace) -> int:
    """``rtloop bringup``: measure, print the table, write the corrected calibration."""
    from rtloop.config.schema import load_config

    overrides = list(args.set)
    if args.clock:
        overrides.append(f'run.clock="{args.clock}"')
    config = load_config(args.config, overrides)
    if not (0.0 < args.volts <= 1000.0) or not (0.05 <= args.hold <= 60.0):
        raise ConfigError("command line", "--volts/--hold", "--volts must be > 0 and --hold "
                                                            "0.05..60 s")
    plan = Plan(volts=args.volts, hold=args.hold)
    try:
        reports = bringup(config, plan, args.joint)
    except RtloopError as exc:
        if isinstance(exc, ConfigError):
            raise
        print(f"rtloop bringup: {exc}", file=sys.stderr)
        return int(exc.exit_code)
    print(format_reports(reports))
    out = Path(args.out) if args.out else Path(config.run.out) / "rig-calibrated.toml"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(calibration_toml(config, reports), encoding="utf-8")
    except OSError as exc:
        print(f"rtloop bringup: cannot write {out}: {exc}", file=sys.stderr)
        return int(ExitCode.LOG)
    differing = [r.name for r in reports if r.differs]
    if differing:
        print(f"the rig differs from the config's calibration ({', '.join(differing)}): "
              f"corrected calibration in {out}")
    else:
        print(f"no difference from the config's calibration; written unchanged to {out}")
    print(f"use it: rtloop run {args.config} --set rig.include={out.resolve()}")
    return int(ExitCode.OK)
