"""``[identify]``: the identification experiment's settings (:class:`IdentifySettings`, declared
once) and the config it implies (:func:`load_identify_config`: the set-point sequence as the
joint's reference, ``run.duration`` from it).

Below the commands: ``rtloop identify`` (:mod:`rtloop.tools.ident_cli`) and the run's companion
process, which loads the same effective config for its telemetry and control channel, read it
from here.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Any

from rtloop.config.schema import Config, parse_config
from rtloop.errors import ConfigError
from rtloop.identify.estimator import ArxStructure
from rtloop.settings.declare import Section, apply_overrides, read_setting, read_toml, setting

MAX_SET_POINTS = 10_000


@dataclass(frozen=True, kw_only=True)
class IdentifySettings:
    """``[identify]``: its keys, declared here, and validated."""

    # joint and out: None is "unset", their defaults come at the read (the first joint, the
    # config's name); the settings always hold a string.
    joint: str = setting(None, "the joint identified; unset: the first")
    sample_time: float = setting(0.05, "s, the model's sample time, a multiple of run.period",
                                 gt=0.0, le=10.0)
    na: int = setting(ArxStructure.na, "the ARX model's order of A (56)", ge=1, le=10)
    nb: int = setting(ArxStructure.nb, "... of B", ge=1, le=10)
    delay: int = setting(ArxStructure.delay, "... its delay, in samples", ge=0, le=10)
    c: float = setting(1000.0, "P(0) = c I of RLS (60)", gt=0.0, le=1e12)
    forgetting: float = setting(1.0, "RLS's forgetting factor", gt=0.0, le=1.0)
    dwell: float = setting(MISSING, "s per set point, a multiple of sample_time, "
                                    ">= 10 samples", gt=0.0, le=3600.0)
    steps: tuple[float, ...] = setting(MISSING, "rad, the set points of the estimation",
                                       min_length=2)
    validation_steps: tuple[float, ...] = setting(MISSING, "rad, then those of the validation",
                                                  min_length=1)
    out: str = setting(None, "the model file, relative to the config; unset: "
                                    "./models/<config name>.toml")

    @property
    def structure(self) -> ArxStructure:
        return ArxStructure(self.na, self.nb, self.delay)

    @property
    def duration(self) -> float:
        return self.dwell * (len(self.steps) + len(self.validation_steps))

    @property
    def estimation_samples(self) -> int:
        return round(self.dwell * len(self.steps) / self.sample_time)

    def reference_points(self) -> list[list[float]]:
        levels = self.steps + self.validation_steps
        return [[i * self.dwell, level] for i, level in enumerate(levels)]


def parse_identify(s: Section, first_joint: str, config_file: str) -> IdentifySettings:
    def read(name: str, **adjust: Any) -> Any:
        return read_setting(IdentifySettings, s, name, **adjust)

    na, nb, delay, sample_time, dwell = (read(name) for name in
                                         ("na", "nb", "delay", "sample_time", "dwell"))
    if dwell < 10 * sample_time:
        raise s.error("dwell", f"must hold each set point for at least 10 samples "
                               f"({10 * sample_time:g} s)")
    steps = read("steps")
    validation = read("validation_steps")
    if len(steps) + len(validation) > MAX_SET_POINTS:
        raise s.error("steps", f"at most {MAX_SET_POINTS} set points in all")
    if abs(round(dwell / sample_time) * sample_time - dwell) > 1e-9 * dwell:
        raise s.error("dwell", f"must be a multiple of sample_time = {sample_time:g} s")
    joint, c, forgetting = read("joint", default=first_joint), read("c"), read("forgetting")
    out = read("out") if s.has("out") else None
    settings = IdentifySettings(
        joint=joint, sample_time=sample_time, na=na, nb=nb, delay=delay, c=c,
        forgetting=forgetting, dwell=dwell, steps=steps, validation_steps=validation,
        # written here: relative to the config's folder (the paths' one rule); else the default
        # in the current directory
        out=str(Path(config_file).parent / out) if out is not None
        else str(Path("models") / f"{Path(config_file).stem}.toml"),
    )
    s.finish()
    return settings


def load_identify_config(path: str | Path, overrides: list[str] | tuple[str, ...] = (),
                         ) -> tuple[Config, IdentifySettings]:
    """Read the config, take out ``[identify]``, set the reference and duration it implies,
    validate the rest as a run config. Errors name the file and key (ConfigError)."""
    file = str(path)
    data = apply_overrides(read_toml(path), overrides, file)
    top = Section(data, file)
    joints = data.get("joints")
    first = next(iter(joints), "") if isinstance(joints, dict) else ""
    settings = parse_identify(top.section("identify", required=True), first, file)
    data = {k: v for k, v in data.items() if k != "identify"}
    run = data.get("run")
    if isinstance(run, dict):
        if "duration" in run:
            raise ConfigError(file, "run.duration", "is set by [identify]: dwell x number of "
                                                    "set points; remove it")
        run["duration"] = settings.duration
    if isinstance(joints, dict):
        joint = joints.get(settings.joint)
        if not isinstance(joint, dict):
            raise ConfigError(file, "identify.joint", f"no joint {settings.joint!r} "
                                                      f"(joints: {', '.join(joints)})")
        if "reference" in joint:
            raise ConfigError(file, f"joints.{settings.joint}.reference",
                              "is set by [identify] (steps, validation_steps); remove it")
        joint["reference"] = {"kind": "table", "interpolation": "hold",
                              "points": settings.reference_points()}
    config = parse_config(data, file)
    ratio = settings.sample_time / config.run.period
    if round(ratio) < 1 or abs(round(ratio) - ratio) > 1e-9 * ratio:
        raise ConfigError(file, "identify.sample_time", f"must be a multiple of run.period = "
                                                        f"{config.run.period:g} s")
    return config, settings
