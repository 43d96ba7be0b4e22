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
the model's figures exactly, so what differs is the rig. The pulses measure two ratios against
the model, the velocity per volt through the tacho (the amplifier-and-motor's ratio times the
tacho's) and the pot against the tacho (the pot's over the tacho's), not the three gains on
their own: the explanation with a single wrong gain is taken when there is one; when every
explanation needs two (an amplifier 20 % low and a tacho 10 % high, say), none of the three is
written and the report says which independent measurement tells them apart (``--known``: the
amplifier's gain from a voltmeter on the motor leads, the tacho's from a known speed, the pot's
from two known angles); given one, the other two follow from the ratios.

It prints a table of measured against configured and writes a corrected ``[rig]`` file (only
the keys that differ change; the table's figure of a key is the file's value, to the digit)
that a run uses in one step: ``--set rig.include=FILE``. A sensor noisier than the model's gets
its noise key corrected and the ``limits.plausibility`` its run needs (the configured tolerance
plus :data:`PLAUSIBILITY_MARGIN` standard deviations of the extra mismatch the noise makes at
rest); an amplifier that cannot give the joint's ``vmax`` gets the vmax to set. It refuses to
start without position limits (``joints.<name>.limits.position``); a limit reached stops the
joint at 0 V (exit 5).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rtloop.core.safety import Plausibility
from rtloop.errors import ConfigError, ExitCode, FaultError, RtloopError
from rtloop.system import options

LEVELS = (0.25, 0.5, 0.75, 1.0)  # fractions of --volts, each pulsed + then -
GAIN_TOLERANCE = 0.05  # relative: a gain closer than this to the model's is "the same"
VOLT_TOLERANCE = 0.05  # V: an offset or dead band within this of the model's is "the same"
NOISE_RATIO = 2.0  # noise within a factor of the model's is "the same"
MAX_KNOWN_GAIN = 1e3  # |V/V|, |V per rad/s|, |V/rad|: as the rig table bounds them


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
    plausibility_noise: float  # rad rms at rest of the run's plausibility mismatch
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


def _mismatch_at_rest(q: np.ndarray, v: np.ndarray, period: float, window: int, settle: int,
                      rest: int) -> float:
    """The rms of what a run's plausibility check (:class:`rtloop.core.safety.Plausibility`, its
    ``window``) sees at rest: the sensors' noise as that check meets it."""
    check = Plausibility(period, window)
    seen = [check.update(float(position), float(velocity))
            for position, velocity in zip(q[:rest + 1], v[:rest + 1])]
    quiet = seen[max(settle, window + 1):]
    return float(np.sqrt(np.mean(np.square(quiet)))) if quiet else 0.0


def figures(record: Record, plan: Plan, period: float, filter_hz: float,
            window: int = 20) -> Figures:
    """The figures of one experiment before the amplifier's fit (see the module docstring);
    ``window``: the ticks of the joint's plausibility check."""
    segments = plan.segments(period)
    q, v = record.positions, record.velocities
    rest = segments[0][1]
    settle = min(rest // 3, rest - 10)
    pot_noise = _detrended_std(q[settle:rest + 1])
    tacho_noise = _detrended_std(v[settle:rest + 1])
    plausibility_noise = _mismatch_at_rest(q, v, period, window, settle, rest)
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
    return Figures(pot_noise, tacho_noise, np.array(commands), np.array(speeds), pot_per_tacho,
                   plausibility_noise)


# ---------------------------------------------------------------------------- the verdict

CALIBRATION_KEYS = ("pot_gain", "tacho_gain", "amplifier_gain", "amplifier_offset", "dead_band")
NOISE_KEYS = ("pot_noise", "tacho_noise")
# The three suspects, in the order an independent measurement of one is taken (--known).
GAINS = ("amplifier_gain", "tacho_gain", "pot_gain")
# How far beyond the configured tolerance the plausibility check must reach for a sensor
# noisier than the model's: this many standard deviations of the extra mismatch (the largest
# of a long run's ticks stays below it).
PLAUSIBILITY_MARGIN = 6.0
# How each gain is measured on its own, for the note that asks for it.
HOW_TO_MEASURE = {
    "amplifier_gain": "a voltmeter on the motor leads at a known D/A voltage: V at the motor "
                      "/ (V at the D/A - amplifier_offset)",
    "tacho_gain": "the tacho's volts at a known speed (an optical tachometer on the shaft)",
    "pot_gain": "the pot's volts at two known angles (a protractor, or two end stops): their "
                "difference / the angle's",
}


@dataclass
class JointReport:
    """Measured against configured for one joint, and its corrected calibration:
    ``corrected`` holds what the file writes (the calibration keys the pulses measured, the
    noise keys that differ), ``measured`` the table's text of each key (the file's value, to
    the digit, where it writes the measurement), ``unmeasured`` the keys the pulses cannot tell
    apart (not written: ``notes`` says which measurement tells them), ``plausibility`` the
    ``limits.plausibility`` a noisier sensor needs (None: the configured one does)."""

    name: str
    rig: Figures
    model: Figures
    configured: dict[str, float]
    corrected: dict[str, float]
    reversed: str | None = None  # "motor", "tacho", "potentiometer"
    notes: list[str] = field(default_factory=list)
    rows: list[tuple[str, str, str, bool]] = field(default_factory=list)
    measured: dict[str, str] = field(default_factory=dict)
    unmeasured: list[str] = field(default_factory=list)
    plausibility: float | None = None

    @property
    def differs(self) -> bool:
        return any(row[3] for row in self.rows)


def _off(ratio: float) -> bool:
    return abs(ratio - 1.0) > GAIN_TOLERANCE


VOLT_KEYS = ("amplifier_offset", "dead_band")  # written to 0.1 mV; the others to 5 digits


def _rounded(key: str, value: float) -> float:
    """A measured value as the file writes it (and the table shows it)."""
    return round(value, 4) + 0.0 if key in VOLT_KEYS else _round(value)


def _text(key: str, value: float) -> str:
    return repr(_rounded(key, value))


def judge(name: str, rig: Figures, model: Figures, joint: Any,
          known: dict[str, float] | None = None, plausibility: float = 0.0) -> JointReport:
    """Explain the rig's figures against the model's; correct the calibration ``joint``.
    ``known``: gains measured independently (true values, V/V, V per rad/s, V/rad);
    ``plausibility``: the joint's configured ``limits.plausibility`` (rad)."""
    configured = {key: getattr(joint, key) for key in (*CALIBRATION_KEYS, *NOISE_KEYS)}
    ratios = {key: abs(value) / abs(configured[key]) for key, value in (known or {}).items()}
    # The model's load: its velocity at rest, 0 V at its (exact) motor. The rig's tacho reads
    # the same load scaled by its own gain: fitted once with the model's, then with the tacho's
    # ratio the first fit explains.
    load = float(model.speeds[0])
    model = model.fit(load)
    rig = rig.fit(load)
    rig = rig.fit(load * _explain(rig, model, ratios).tacho_signed)
    x = _explain(rig, model, ratios)
    report = JointReport(name, rig, model, configured, {}, x.reversed)
    report.notes += x.notes
    c, text = report.corrected, report.measured
    flags: dict[str, bool] = {}
    for key, ratio, sign in zip(GAINS, (x.motor, x.tacho, x.pot), x.signs):
        if x.ambiguous:  # only the sign is measured
            report.unmeasured.append(key)
            flags[key] = sign < 0
            if sign < 0:
                c[key] = -configured[key]
            text[key] = f"{_text(key, -configured[key])} (sign)" if sign < 0 else "?"
            continue
        value = _rounded(key, configured[key] * ratio * sign)
        flags[key] = _off(ratio) or sign < 0
        c[key] = value if _off(ratio) else configured[key] * sign  # within the tolerance
        text[key] = _text(key, c[key] if flags[key] else value)  # only the sign changes
    # The offset: the motor sees (command + offset) x its gain's ratio, in the calibration's
    # command volts, so the D/A's 0 V point moves by offset / amplifier_gain (whatever the
    # amplifier's true gain; the model's offset is the D/A's rounding).
    offset = rig.offset - model.offset
    value = _rounded("amplifier_offset", joint.amplifier_offset - offset / joint.amplifier_gain)
    flags["amplifier_offset"] = abs(offset) > VOLT_TOLERANCE
    c["amplifier_offset"] = value if flags["amplifier_offset"] else joint.amplifier_offset
    text["amplifier_offset"] = _text("amplifier_offset", value)
    # The dead band, in command volts, is the motor's through the amplifier's gain ratio.
    band = None if rig.dead_band is None or model.dead_band is None \
        else rig.dead_band - model.dead_band
    flags["dead_band"] = band is not None and abs(band) > VOLT_TOLERANCE
    if band is None:
        report.unmeasured.append("dead_band")
        text["dead_band"] = "-"
        report.notes.append("the dead band was not measured (one direction never moved): "
                            "raise --volts")
    elif flags["dead_band"] and x.ambiguous:
        report.unmeasured.append("dead_band")
        text["dead_band"] = "?"
    else:
        value = _rounded("dead_band", max(0.0, joint.dead_band + band * x.motor))
        c["dead_band"] = value if flags["dead_band"] else joint.dead_band
        text["dead_band"] = _text("dead_band", value)
    # The noise, scaled by what was seen at rest against the model's (the A/D's own
    # quantization in both: a slight underestimate of a much noisier sensor's).
    beyond = False
    for key, seen, expected in (("pot_noise", rig.pot_noise, model.pot_noise),
                                ("tacho_noise", rig.tacho_noise, model.tacho_noise)):
        flags[key] = not _similar_noise(seen, expected)
        beyond = beyond or (flags[key] and seen > expected)
        if expected > 0.0 and configured[key] > 0.0:
            text[key] = _text(key, configured[key] * seen / expected)
            if flags[key]:
                c[key] = _rounded(key, configured[key] * seen / expected)
        else:
            text[key] = "-"
    if beyond:
        extra = math.sqrt(max(0.0, rig.plausibility_noise ** 2 - model.plausibility_noise ** 2))
        needed = _round_up(plausibility + PLAUSIBILITY_MARGIN * extra)
        if needed > plausibility:
            report.plausibility = needed
            report.notes.append(
                f"the sensors are noisier than the model: the plausibility check needs "
                f"joints.{name}.limits.plausibility = {needed:g} rad (configured "
                f"{plausibility:g}; --set joints.{name}.limits.plausibility={needed:g}), or "
                "find the noise (a worn pot track, a ground loop, an unshielded cable)")
    if x.ambiguous:
        missing = [k for k in report.unmeasured if k != "dead_band" or flags["dead_band"]]
        report.notes.append(
            f"the pulses measure the amplifier x the tacho ({abs(x.through_tacho):.4g} of the "
            f"model's) and the pot against the tacho ({abs(x.pot_per_tacho):.4g}), not each "
            f"gain: {', '.join(missing)} not written. Measure one gain on its own and give it:")
        report.notes += [f"  --known {name}.{k}=VALUE: {HOW_TO_MEASURE[k]}" for k in GAINS]
    sign_text = "positive" if report.reversed is None else f"{report.reversed} reversed"

    def row(label: str, key: str) -> tuple[str, str, str, bool]:
        return label, text[key], repr(configured[key]), flags[key]

    report.rows = [
        ("sign (+V gives +velocity)", sign_text, "positive", report.reversed is not None),
        ("pot noise at rest (mrad)", f"{rig.pot_noise * 1e3:.3f}", f"{model.pot_noise * 1e3:.3f}",
         False),
        ("tacho noise at rest (rad/s)", f"{rig.tacho_noise:.5f}", f"{model.tacho_noise:.5f}",
         False),
        ("velocity per volt (rad/s/V)", f"{rig.slope:+.5f}", f"{model.slope:+.5f}",
         _off(x.through_tacho)),
        row("pot_gain (V/rad)", "pot_gain"),
        row("tacho_gain (V per rad/s)", "tacho_gain"),
        row("amplifier_gain (V/V)", "amplifier_gain"),
        row("amplifier_offset (V at the D/A)", "amplifier_offset"),
        row("dead_band (V at the motor)", "dead_band"),
        row("pot_noise (V)", "pot_noise"),
        row("tacho_noise (V)", "tacho_noise"),
    ]
    return report


@dataclass(frozen=True)
class Explanation:
    """The simplest account of a rig's figures against the model's: what is reversed and the
    true/configured ratio of the amplifier-and-motor, the tacho and the potentiometer
    (``ambiguous``: the pulses cannot tell them apart, and nothing measured one on its own;
    the ratios are then the tacho-trusting account, for the load's fit only)."""

    through_tacho: float  # velocity per volt through the tacho, rig / model (signed)
    pot_per_tacho: float  # the pot against the tacho's integral, rig / model (signed)
    reversed: str | None
    signs: tuple[float, float, float]  # motor, tacho, pot: -1 where reversed
    motor: float
    tacho: float
    pot: float
    ambiguous: bool
    notes: tuple[str, ...] = ()

    @property
    def tacho_signed(self) -> float:
        return self.tacho * self.signs[1]


def _explain(rig: Figures, model: Figures, known: dict[str, float] | None = None,
             ) -> Explanation:
    """Velocity per volt through the tacho (the amplifier's ratio times the tacho's) and the
    pot against the tacho (the pot's ratio over the tacho's) are all the pulses measure: with
    one gain's ratio ``known`` (measured on its own) the other two follow; without, the
    explanation with the fewest differences wins, and when none has fewer than two the three
    cannot be told apart (``ambiguous``)."""
    through_tacho = rig.slope / model.slope
    pot_per_tacho = rig.pot_per_tacho / model.pot_per_tacho
    through_pot = through_tacho * pot_per_tacho
    which = {(False, False): "motor", (False, True): "tacho",
             (True, False): "potentiometer"}.get((through_tacho > 0, through_pot > 0))
    signs = (-1.0 if which == "motor" else 1.0, -1.0 if which == "tacho" else 1.0,
             -1.0 if which == "potentiometer" else 1.0)
    mt, mp = abs(through_tacho), abs(through_pot)
    known = known or {}
    given = [key for key in GAINS if key in known]
    if given:  # (motor/amplifier, tacho, pot) from the one measured on its own
        r = known[given[0]]
        motor = {"amplifier_gain": r, "tacho_gain": mt / r, "pot_gain": mp / r}[given[0]]
        ratios = dict(zip(GAINS, (motor, mt / motor, mp / motor)))
        notes = tuple(f"the --known {key} disagrees with the pulses and the --known "
                      f"{given[0]}: {known[key]:.4g} of the configured gain, they say "
                      f"{ratios[key]:.4g}" for key in given[1:] if _off(known[key] / ratios[key]))
        return Explanation(through_tacho, pot_per_tacho, which, signs, motor,
                           ratios["tacho_gain"], ratios["pot_gain"], False, notes)
    # (motor/amplifier, tacho, pot) ratios under each explanation.
    explanations = [(mt, 1.0, mp / mt), (1.0, mt, mp), (mp, mt / mp, 1.0)]
    counts = [sum(_off(r) for r in e) for e in explanations]
    best = min(counts)
    ambiguous = best >= 2  # then every explanation needs two: a one-parameter family
    motor, tacho, pot = explanations[0 if ambiguous else counts.index(best)]
    return Explanation(through_tacho, pot_per_tacho, which, signs, motor, tacho, pot, ambiguous)


def _similar_noise(rig: float, model: float) -> bool:
    if model == 0.0:
        return rig == 0.0
    return 1.0 / NOISE_RATIO <= rig / model <= NOISE_RATIO


def _round(value: float) -> float:
    return float(f"{value:.5g}")


def _round_up(value: float) -> float:
    """Up to two significant digits (a tolerance to set: never below what was asked)."""
    if value <= 0.0:
        return value
    step = 10.0 ** (math.floor(math.log10(value)) - 1)
    return float(f"{math.ceil(value / step - 1e-9) * step:.2g}")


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


def bringup(config: Any, plan: Plan, joints: list[str] | None = None,
            known: dict[str, dict[str, float]] | None = None) -> list[JointReport]:
    """Measure each joint (all, or those named) on the rig and on the model; the reports.
    ``known``: per joint, gains measured on their own (``--known``)."""
    from drivers import make_driver
    from rtloop.core.clock import make_clock

    limits = check_config(config, plan)
    names = [j.name for j in config.joints]
    for name in [*(joints or []), *(known or {})]:
        if name not in names:
            raise ConfigError(config.file, "joints", f"no joint {name!r} (the config's: "
                                                     f"{', '.join(names)})")
    model = model_config(config)
    period, dof = config.run.period, len(names)
    reports = []
    for index, (name, settings) in enumerate(zip(names, config.joints)):
        if joints and name not in joints:
            continue
        rig_joint = config.rig.joints[index]
        clock = make_clock(config.run.clock, period, config.run.realtime, config.run.overrun)
        measured = run_experiment(make_driver(config), clock, plan, period, dof, index, limits)
        expected = run_experiment(make_driver(model), make_clock("lockstep", period), plan,
                                  period, dof, index)
        window = settings.plausibility_window
        report = judge(name, figures(measured, plan, period, rig_joint.filter_hz, window),
                       figures(expected, plan, period, rig_joint.filter_hz, window), rig_joint,
                       (known or {}).get(name), settings.plausibility)
        _check_vmax(config, index, report)
        reports.append(report)
    return reports


def _check_vmax(config: Any, index: int, report: JointReport) -> None:
    """A note when the corrected amplifier cannot give the motor the joint's vmax (a run with
    the file refuses it): the vmax to set."""
    from rtloop.settings.rig import motor_bound, with_joint

    amplifier = {k: report.corrected[k] for k in ("amplifier_gain", "amplifier_offset")
                 if k in report.corrected}
    rig = with_joint(config.rig, index, **amplifier)
    bound, why = motor_bound(rig, index, 0.0, rig.da_range)
    vmax = config.joints[index].vmax
    if bound < vmax:
        most = math.floor(bound * 100.0) / 100.0
        report.notes.append(f"with this calibration the amplifier gives the motor at most "
                            f"{bound:.4g} V ({why}): set joints.{report.name}.vmax <= {most:g} "
                            f"(configured {vmax:g}; a run refuses more)")


def format_reports(reports: list[JointReport]) -> str:
    lines = []
    for report in reports:
        lines.append(f"{report.name}:{'':30}{'measured':>14}{'configured':>14}")
        for label, measured, configured, differs in report.rows:
            lines.append(f"  {label:<35}{measured:>14}{configured:>14}"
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
    """The corrected ``[rig.joints.<name>]`` tables: each key the pulses measured (changed
    where it differs, commented with what was configured, or with what was measured where the
    difference is within the tolerance), the noise keys that differ, and a comment for each
    key that was not measured."""
    lines = [f"# rtloop bringup of {config.file}: the rig's calibration as measured (only the",
             "# keys that differed from the config changed). Use it with",
             f"#   rtloop run {config.file} --set rig.include=THIS_FILE"]
    for report in reports:
        lines += ["", f"[rig.joints.{report.name}]"]
        for key in (*CALIBRATION_KEYS, *NOISE_KEYS):
            if key in report.unmeasured and key not in report.corrected:
                lines.append(f"# {key}: not measured, configured {report.configured[key]!r} "
                             "(see the notes of rtloop bringup)")
                continue
            if key not in report.corrected:
                continue
            value, was = report.corrected[key], report.configured[key]
            seen = report.measured[key]
            if value != was:
                note = f"  # configured {was!r}"
            elif seen != repr(value):
                note = f"  # measured {seen}: the same within the tolerance"
            else:
                note = ""
            lines.append(f"{key} = {value!r}{note}")
    return "\n".join(lines) + "\n"


def parse_known(items: list[str], names: list[str]) -> dict[str, dict[str, float]]:
    """``--known JOINT.KEY=VALUE`` (``KEY=VALUE``: every joint): gains measured on their own,
    per joint. ConfigError naming the option."""
    known: dict[str, dict[str, float]] = {}
    for item in items:
        where, _, text = item.partition("=")
        joint, _, key = where.rpartition(".")
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if key not in GAINS or not 0.0 < abs(value) <= MAX_KNOWN_GAIN:
            raise ConfigError("command line", "--known",
                              f"{item!r}: give JOINT.KEY=VALUE, KEY one of {', '.join(GAINS)}, "
                              f"VALUE the gain measured on its own (0 < |VALUE| <= "
                              f"{MAX_KNOWN_GAIN:g})")
        for name in [joint] if joint else names:
            known.setdefault(name, {})[key] = abs(value)
    return known


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="the rig's TOML config (limits armed)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (repeatable)")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), help="override run.clock")
    parser.add_argument("--volts", type=options.number(float, 0.001, 1000.0), default=Plan.volts,
                        help="the largest pulse, V (default 1; at most the joint's vmax)")
    parser.add_argument("--hold", type=options.number(float, 0.05, 60.0), default=Plan.hold,
                        help="seconds per pulse (default 1)")
    parser.add_argument("--joint", action="append", metavar="NAME",
                        help="measure only this joint (repeatable; default all)")
    parser.add_argument("--out", metavar="FILE",
                        help="the corrected calibration (default RUN_OUT/rig-calibrated.toml)")
    parser.add_argument("--known", action="append", default=[], metavar="JOINT.KEY=VALUE",
                        help="a gain measured on its own (amplifier_gain: a voltmeter on the "
                             "motor; tacho_gain: a known speed; pot_gain: known angles), which "
                             "tells the three gains apart where the pulses cannot "
                             "(repeatable; KEY=VALUE: every joint)")


def main(args: argparse.Namespace) -> int:
    """``rtloop bringup``: measure, print the table, write the corrected calibration."""
    from rtloop.config.schema import load_config

    overrides = list(args.set)
    if args.clock:
        overrides.append(f'run.clock="{args.clock}"')
    config = load_config(args.config, overrides)
    plan = Plan(volts=args.volts, hold=args.hold)
    known = parse_known(args.known, [j.name for j in config.joints])
    try:
        reports = bringup(config, plan, args.joint, known)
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
    unmeasured = [f"{r.name}.{k}" for r in reports for k in r.unmeasured]
    if differing:
        print(f"the rig differs from the config's calibration ({', '.join(differing)}): "
              f"corrected calibration in {out}")
    else:
        print(f"no difference from the config's calibration; written unchanged to {out}")
    if unmeasured:
        print(f"not measured, not written: {', '.join(unmeasured)} (see the notes)")
    settings = [f" --set joints.{r.name}.limits.plausibility={r.plausibility:g}"
                for r in reports if r.plausibility is not None]
    print(f"use it: rtloop run {args.config} --set rig.include={out.resolve()}"
          + "".join(settings))
    return int(ExitCode.OK)
