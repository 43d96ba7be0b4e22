"""The actuator model file (TOML) that ``rtloop identify`` writes
(:func:`rtloop.identify.estimator.write_model`)
and the ``identified`` plant reads (:func:`read_model`): ``[continuous] num, den`` (used),
``[discrete] sample_time, num, den`` (kept for reference) and ``[identification]`` (how it was
made). Below both the identification and the emulator's plant, so neither imports the other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np

from rtloop.errors import ConfigError
from rtloop.settings.declare import Section, read_setting, read_toml, setting

Numbers: TypeAlias = Sequence[float] | np.ndarray  # coefficients or samples: a list, an array

MODEL_FORMAT = "rtloop-model"
MODEL_VERSION = 1
MAX_MODEL_BYTES = 64 * 1024
MAX_COEFFICIENTS = 21  # order 20: far beyond any actuator model, bounds the plant's state


def trim_polynomial(poly: Numbers, rel: float = 1e-12) -> np.ndarray:
    """Drop leading coefficients that are rounding residue (relative to the largest)."""
    array = np.atleast_1d(np.asarray(poly, dtype=float))
    big = float(np.max(np.abs(array))) if array.size else 0.0
    i = 0
    while i < len(array) - 1 and abs(array[i]) <= rel * big:
        i += 1
    return array[i:]


@dataclass(frozen=True)
class ModelFile:
    """A model file read back and validated: continuous num/den (strictly proper), and the
    discrete model it came from, if it is there."""

    num: tuple[float, ...]
    den: tuple[float, ...]
    sample_time: float | None = None
    num_d: tuple[float, ...] = ()
    den_d: tuple[float, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Header:
    """The top level of a model file."""

    format: str = setting(MISSING, f"{MODEL_FORMAT!r}: an rtloop model file")
    version: int = setting(MISSING, f"the format's version, {MODEL_VERSION}")


@dataclass(frozen=True)
class _Polynomials:
    """``[continuous]`` (T(s)) and ``[discrete]`` (T(z)): highest power first."""

    num: tuple[float, ...] = setting(MISSING, "the numerator", min_length=1)
    den: tuple[float, ...] = setting(MISSING, "the denominator", min_length=2)


@dataclass(frozen=True)
class _Discrete(_Polynomials):
    """``[discrete]``: T(z) and its sample time."""

    sample_time: float = setting(MISSING, "s", gt=0.0, le=60.0)


def _polynomial(s: Section, name: str) -> list[float]:
    values = list(read_setting(_Polynomials, s, name))
    if len(values) > MAX_COEFFICIENTS:
        raise s.error(name, f"has {len(values)} coefficients; at most {MAX_COEFFICIENTS}")
    return values


def read_model(path: str | Path) -> ModelFile:
    """Read and validate a model file; errors are :class:`ConfigError` naming it and the key."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read the model file: "
                                         f"{exc.strerror or exc}") from None
    if size > MAX_MODEL_BYTES:
        raise ConfigError(str(path), "", f"larger than {MAX_MODEL_BYTES // 1024} KB: "
                                         "not a model file")
    top = Section(read_toml(path), str(path))
    if read_setting(_Header, top, "format") != MODEL_FORMAT:
        raise top.error("format", f"must be {MODEL_FORMAT!r} (not an rtloop model file)")
    version = read_setting(_Header, top, "version")
    if version != MODEL_VERSION:
        raise top.error("version", f"this rtloop reads version {MODEL_VERSION} (got {version})")
    cont = top.section("continuous", required=True)
    num, den = _polynomial(cont, "num"), _polynomial(cont, "den")
    cont.finish()
    if den[0] == 0.0:
        raise cont.error("den", "leading coefficient must not be 0")
    num = list(trim_polynomial(num)) if any(num) else [0.0]
    if len(num) >= len(den):
        raise cont.error("num", "the transfer function must be strictly proper "
                                "(fewer numerator than denominator coefficients)")
    sample_time, num_d, den_d = None, [], []
    if top.has("discrete"):
        disc = top.section("discrete")
        sample_time = read_setting(_Discrete, disc, "sample_time")
        num_d, den_d = _polynomial(disc, "num"), _polynomial(disc, "den")
        disc.ignore("na", "nb", "delay")
        disc.finish()
    info = top.section("identification").data if top.has("identification") else {}
    top.finish()
    return ModelFile(tuple(float(v) for v in num), tuple(den), sample_time, tuple(num_d),
                     tuple(den_d), dict(info))
