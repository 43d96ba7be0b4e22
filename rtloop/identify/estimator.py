"""System identification of the actuator, the paper's Section 4: ARX, RLS, ZOH d2c / c2d.

- ARX(na, nb, delay), eqs. (56)-(57): ``A(q^-1) y(t) = B(q^-1) u(t - delay) + e(t)`` with
  ``A = 1 + a1 q^-1 + ... + a_na q^-na`` and ``B = b0 + b1 q^-1 + ... + b_(nb-1) q^-(nb-1)``; the
  parameter vector and regressor are ordered as the paper's ``Theta = [b0, b1, a1, a2]``,
  ``phi(t-1) = [u(t-1), u(t-2), -y(t-1), -y(t-2)]`` (na = nb = 2, delay = 1).
- Recursive least squares, eq. (60): ``eps = y - phi^T Theta``,
  ``alpha = P phi / (lambda + phi^T P phi)``, ``Theta += alpha eps``,
  ``P = (I - alpha phi^T) P / lambda`` from ``P(0) = c I`` (the paper: 100 < c < 10000), with an
  optional forgetting factor lambda (1: none, the paper's form). :func:`rls_diagnostics` says
  when the estimate has not converged (a P(0) far too small leaves it stuck near Theta(0)).
- ZOH conversions. :func:`c2d` is ``scipy.signal.cont2discrete(method="zoh")``. :func:`d2c` is
  its exact inverse: the ZOH discretisation of ``x' = A x + B u`` is
  ``expm([[A, B], [0, 0]] Ts) = [[Ad, Bd], [0, I]]``, so the principal matrix logarithm
  (``scipy.linalg.logm``) of ``[[Ad, Bd], [0, I]]`` divided by Ts gives back A and B (MATLAB's
  ``d2c(..., 'zoh')`` does the same). It exists when no discrete pole lies on the closed
  negative real axis (there a real continuous equivalent does not exist) and is unique when the
  poles' angles are below pi, i.e. the continuous poles lie under the Nyquist frequency.
- :func:`poles_zeros` flags a non-minimum-phase zero; :func:`fit_percent` is the NRMSE fit of
  MATLAB's ``compare``; :func:`simulate_arx` runs the model on the measured input alone.
- :class:`OnlineArxEstimator` is a loop sink (``record(row)``, constant work per tick) that
  decimates one joint's applied voltage and measured angle to the model's sample time and runs
  the RLS online, keeping the parameter history (the paper's Fig. 4).
- The model file (TOML, :func:`write_model` / :func:`rtloop.settings.model_file.read_model`) is what
  the ``identified`` plant reads: ``[continuous] num, den`` (used),
  ``[discrete] sample_time, num, den`` (kept for reference) and ``[identification]`` (how it was
  made).

numpy / scipy throughout: this is design-time work, off the per-tick path except for the
estimator's one small update per model sample.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import linalg, signal

from rtloop.settings.model_file import (
    MODEL_FORMAT,
    MODEL_VERSION,
    Numbers,
)
from rtloop.settings.model_file import trim_polynomial as _trim

# The paper's advice for P(0) = c I (Section 4).
PAPER_C_RANGE = (100.0, 10000.0)


class SlowConvergenceWarning(UserWarning):
    """P(0) still pulls the RLS estimate away from least squares (see :func:`rls_diagnostics`)."""


class IdentificationError(ValueError):
    """The data or the model do not allow the requested step (too few samples, no d2c)."""


# ---------------------------------------------------------------------------- ARX


@dataclass(frozen=True)
class ArxStructure:
    """Orders of the ARX model (56): ``na`` poles, ``nb`` numerator terms, ``delay`` samples."""

    na: int = 2
    nb: int = 2
    delay: int = 1

    def __post_init__(self) -> None:
        if self.na < 1 or self.nb < 1 or self.delay < 0 or self.na + self.nb > 20:
            raise ValueError(f"ARX orders out of range: na={self.na}, nb={self.nb}, "
                             f"delay={self.delay}")

    @property
    def n_params(self) -> int:
        return self.nb + self.na

    @property
    def lag(self) -> int:
        """The oldest sample a regressor uses: the first predictable index."""
        return max(self.na, self.delay + self.nb - 1)

    def names(self) -> list[str]:
        """``b0 .. b_(nb-1), a1 .. a_na``, the order of Theta."""
        return [f"b{i}" for i in range(self.nb)] + [f"a{i + 1}" for i in range(self.na)]

    def regressor(self, u: Numbers, y: Numbers, t: int) -> np.ndarray:
        """``phi(t-1)`` of (57): ``[u(t-d) .. u(t-d-nb+1), -y(t-1) .. -y(t-na)]``."""
        return np.array([u[t - self.delay - i] for i in range(self.nb)]
                        + [-y[t - 1 - i] for i in range(self.na)], dtype=float)

    def polynomials(self, theta: Numbers) -> tuple[np.ndarray, np.ndarray]:
        """Theta as a discrete transfer function in z, highest power first.

        ``B(z)/A(z)`` times ``z^m / z^m`` with ``m = lag``: for (61) ``(b0 z + b1) / (z^2 + a1 z
        + a2)``.
        """
        theta = np.asarray(theta, dtype=float)
        b, a = theta[: self.nb], theta[self.nb:]
        m = self.lag
        den = np.concatenate([[1.0], a, np.zeros(m - self.na)])
        num = np.concatenate([np.zeros(self.delay), b, np.zeros(m - self.delay - self.nb + 1)])
        return _trim(num), den


def arx_regression(u: Numbers, y: Numbers,
                   structure: ArxStructure) -> tuple[np.ndarray, np.ndarray]:
    """The regression ``Y = Phi Theta + e`` over every predictable sample of (u, y)."""
    if len(u) != len(y):
        raise ValueError(f"u and y differ in length ({len(u)} vs {len(y)})")
    rows = range(structure.lag, len(y))
    phi = np.array([structure.regressor(u, y, t) for t in rows], dtype=float)
    return phi.reshape(len(rows), structure.n_params), np.asarray(y, dtype=float)[structure.lag:]


def least_squares(phi: np.ndarray, target: np.ndarray, forgetting: float = 1.0) -> np.ndarray:
    """Batch (exponentially weighted) least squares: what RLS tends to with no prior."""
    n = len(target)
    if n < phi.shape[1]:
        raise IdentificationError(f"{n} samples cannot fix {phi.shape[1]} parameters")
    weights = np.sqrt(forgetting ** np.arange(n - 1, -1, -1, dtype=float))
    theta, *_ = np.linalg.lstsq(phi * weights[:, None], target * weights, rcond=None)
    return theta


# ---------------------------------------------------------------------------- RLS (60)


class RecursiveLeastSquares:
    """Eq. (60) with ``P(0) = c I`` and forgetting factor ``forgetting`` (lambda, 1 = none).

    ``history`` holds Theta after every update (a list of arrays, one per sample).
    """

    def __init__(self, n_params: int, c: float = 1000.0, forgetting: float = 1.0,
                 theta0: Numbers | None = None, keep_history: bool = True) -> None:
        if not (c > 0.0 and math.isfinite(c)):
            raise ValueError(f"P(0) = c I needs a finite c > 0 (got {c})")
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"the forgetting factor must be in (0, 1] (got {forgetting})")
        self.n_params, self.c, self.forgetting = n_params, c, forgetting
        self.theta = np.zeros(n_params) if theta0 is None else np.array(theta0, dtype=float)
        self.P = c * np.eye(n_params)
        self.keep_history = keep_history
        self.history: list[np.ndarray] = []
        self.updates = 0

    def update(self, phi: np.ndarray, y: float) -> float:
        """One step of (60) on regressor ``phi`` and measurement ``y``; returns eps."""
        eps = float(y - phi @ self.theta)
        p_phi = self.P @ phi
        alpha = p_phi / (self.forgetting + float(phi @ p_phi))
        self.theta = self.theta + alpha * eps
        # (I - alpha phi^T) P / lambda, symmetrised: rounding must not make P indefinite.
        p = (self.P - np.outer(alpha, p_phi)) / self.forgetting
        self.P = 0.5 * (p + p.T)
        self.updates += 1
        if self.keep_history:
            self.history.append(self.theta.copy())
        return eps


@dataclass(frozen=True)
class RlsDiagnostics:
    """How far the RLS estimate is from the batch LS one, and when it settled.

    ``prior_bias``: the largest relative difference, parameter by parameter, between the RLS
    estimate and the (weighted) batch least-squares solution on the same data. RLS from
    ``P(0) = c I, Theta(0) = 0`` minimises the LS cost plus ``|Theta|^2 / c``, so this is the
    pull of the prior; it vanishes as the data outweigh ``1/c``.
    ``settling_fraction``: the fraction of the samples after which every parameter stayed
    within ``tolerance`` (relative) of its final value (with noisy data a small parameter such
    as b0 wanders for ever, so this is information, not the test).
    ``slow``: the prior still pulls by more than ``tolerance``: the data have not yet
    outweighed ``P(0)``, the RLS estimate is not the least-squares one.
    """

    prior_bias: float
    settling_fraction: float
    tolerance: float
    c: float
    slow: bool
    message: str


def _relative_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    scale = np.maximum(np.abs(b), 1e-6 * max(float(np.max(np.abs(b))), 1e-300))
    return np.abs(a - b) / scale


def rls_diagnostics(rls: RecursiveLeastSquares, phi: np.ndarray, target: np.ndarray,
                    tolerance: float = 0.02) -> RlsDiagnostics:
    """Check an RLS run against batch LS on the same ``phi``, ``target``; see the class."""
    batch = least_squares(phi, target, rls.forgetting)
    bias = float(np.max(_relative_difference(rls.theta, batch)))
    history = np.array(rls.history) if rls.history else rls.theta[None, :]
    outside = np.any(_relative_difference(history, rls.theta[None, :]) > tolerance, axis=1)
    last_outside = int(np.nonzero(outside)[0][-1]) + 1 if outside.any() else 0
    settling = last_outside / len(history)
    slow = bias > tolerance
    low, high = PAPER_C_RANGE
    where = "inside" if low <= rls.c <= high else "outside"
    if slow:
        message = (f"RLS converges slowly: after {len(history)} samples the estimate is "
                   f"still {100 * bias:.1f} % from the batch least-squares solution (the pull "
                   f"of P(0) = c I with c = {rls.c:g}, {where} the paper's {low:g} < c < "
                   f"{high:g}): a larger c, more data or richer excitation is needed")
    else:
        message = (f"RLS converged: {100 * bias:.2g} % from batch least squares (c = "
                   f"{rls.c:g}, {where} {low:g}..{high:g}); every parameter within "
                   f"{100 * tolerance:g} % of its final value from {100 * settling:.0f} % of "
                   "the data on")
    return RlsDiagnostics(bias, settling, tolerance, rls.c, slow, message)


def fit_rls(u: Numbers, y: Numbers, structure: ArxStructure, c: float = 1000.0,
            forgetting: float = 1.0, tolerance: float = 0.02,
            ) -> tuple[RecursiveLeastSquares, RlsDiagnostics]:
    """RLS (60) over a whole record; warns (:class:`SlowConvergenceWarning`) if it is slow."""
    phi, target = arx_regression(u, y, structure)
    rls = RecursiveLeastSquares(structure.n_params, c, forgetting)
    for row, value in zip(phi, target):
        rls.update(row, value)
    diagnostics = rls_diagnostics(rls, phi, target, tolerance)
    if diagnostics.slow:
        warnings.warn(diagnostics.message, SlowConvergenceWarning, stacklevel=2)
    return rls, diagnostics


# ---------------------------------------------------------------------------- ZOH d2c / c2d


def _normalise(num: Numbers, den: Numbers) -> tuple[np.ndarray, np.ndarray]:
    num, den = _trim(num), _trim(den)
    if den[0] == 0.0:
        raise ValueError("the denominator is zero")
    return num / den[0], den / den[0]


def c2d(num: Numbers, den: Numbers, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation of ``num(s)/den(s)`` at ``ts`` (scipy.signal.cont2discrete)."""
    numd, dend, _ = signal.cont2discrete((np.asarray(num, float), np.asarray(den, float)), ts,
                                         method="zoh")
    return _normalise(np.atleast_2d(numd)[0], dend)


def d2c(num: Numbers, den: Numbers, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """The continuous ``num(s)/den(s)`` whose ZOH discretisation at ``ts`` is ``num(z)/den(z)``.

    Through the matrix logarithm of the ZOH augmented matrix (module docstring). Raises
    :class:`IdentificationError` when a discrete pole is at 0 or on the negative real axis.
    """
    num, den = _normalise(num, den)
    if len(num) > len(den):
        raise IdentificationError("the discrete model is not proper")
    poles = np.roots(den)
    bad = [p for p in poles if abs(p) < 1e-9 or (abs(p.imag) < 1e-9 and p.real < 0.0)]
    if bad:
        raise IdentificationError(
            f"no continuous ZOH equivalent: discrete pole(s) {', '.join(f'{p:.4g}' for p in bad)}"
            " at 0 or on the negative real axis (the model alternates sign each sample)")
    a, b, c, d = signal.tf2ss(num, den)
    n = a.shape[0]
    augmented = np.zeros((n + 1, n + 1))
    augmented[:n, :n], augmented[:n, n:], augmented[n, n] = a, b, 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # logm's own accuracy estimate: checked below instead
        log = linalg.logm(augmented) / ts
    if np.max(np.abs(np.imag(log))) > 1e-8 * max(1.0, float(np.max(np.abs(log)))):
        raise IdentificationError("no real continuous ZOH equivalent (complex logarithm)")
    log = np.real(log)
    # The check that matters: discretising the result again gives the model back.
    if not np.allclose(linalg.expm(log * ts), augmented, rtol=1e-8, atol=1e-10):
        raise IdentificationError("the matrix logarithm is inaccurate for this model (poles "
                                  "too close together or too near z = 0)")
    numc, denc = signal.ss2tf(log[:n, :n], log[:n, n:], c, d)
    return _normalise(numc[0], denc)


def to_lti(num: Numbers, den: Numbers,
           ts: float | None = None) -> signal.TransferFunction:
    """A scipy.signal transfer function: continuous, or discrete with ``dt = ts``."""
    if ts is None:
        return signal.TransferFunction(num, den)
    return signal.TransferFunction(num, den, dt=ts)


@dataclass(frozen=True)
class PolesZeros:
    """Poles and zeros of a model; ``nonminimum_phase`` if a zero is in the right half plane
    (continuous) or outside the unit circle (discrete)."""

    poles: np.ndarray
    zeros: np.ndarray
    discrete: bool
    nonminimum_phase: bool


def poles_zeros(num: Numbers, den: Numbers, discrete: bool = False,
                ) -> PolesZeros:
    num, den = _normalise(num, den)
    poles, zeros = np.roots(den), np.roots(num)
    unstable_zero = (np.abs(zeros) > 1.0) if discrete else (zeros.real > 0.0)
    return PolesZeros(poles, zeros, discrete, bool(np.any(unstable_zero)))


# ---------------------------------------------------------------------------- validation


def simulate_arx(theta: Numbers, structure: ArxStructure, u: Numbers,
                 y: Numbers) -> np.ndarray:
    """The model's own output on the input ``u`` (a simulation, not a one-step prediction).

    The first ``lag`` samples of the measured ``y`` (and of ``u``) give the initial
    conditions, as MATLAB's ``compare`` estimates them; after that only ``u`` drives it.
    """
    u, y = np.asarray(u, float), np.asarray(y, float)
    lag = structure.lag
    if len(u) <= lag:
        raise IdentificationError(f"{len(u)} samples: none left after the {lag} initial ones")
    theta = np.asarray(theta, float)
    b = np.concatenate([np.zeros(structure.delay), theta[: structure.nb]])
    a = np.concatenate([[1.0], theta[structure.nb:]])
    zi = signal.lfiltic(b, a, y[lag - 1::-1], u[lag - 1::-1])
    out, _ = signal.lfilter(b, a, u[lag:], zi=zi)
    return np.concatenate([y[:lag], out])


def fit_percent(measured: Numbers, simulated: Numbers) -> float:
    """NRMSE fit, as MATLAB's ``compare``: ``100 (1 - |y - yhat| / |y - mean(y)|)``."""
    y, yhat = np.asarray(measured, float), np.asarray(simulated, float)
    spread = float(np.linalg.norm(y - y.mean()))
    if spread == 0.0:
        raise IdentificationError("the measured output is constant: no fit can be computed")
    return 100.0 * (1.0 - float(np.linalg.norm(y - yhat)) / spread)


# ---------------------------------------------------------------------------- the model


@dataclass
class IdentifiedModel:
    """A discrete ARX estimate, its continuous ZOH equivalent and how good it is."""

    structure: ArxStructure
    theta: np.ndarray
    sample_time: float
    num_d: np.ndarray
    den_d: np.ndarray
    num_c: np.ndarray | None
    den_c: np.ndarray | None
    continuous_error: str = ""

    @classmethod
    def from_theta(cls, theta: Numbers, structure: ArxStructure,
                   sample_time: float) -> IdentifiedModel:
        num_d, den_d = structure.polynomials(theta)
        num_c: np.ndarray | None
        den_c: np.ndarray | None
        try:
            num_c, den_c = d2c(num_d, den_d, sample_time)
            error = ""
        except IdentificationError as exc:
            num_c = den_c = None
            error = str(exc)
        return cls(structure, np.asarray(theta, float), sample_time, num_d, den_d, num_c,
                   den_c, error)

    def discrete(self) -> signal.TransferFunction:
        return to_lti(self.num_d, self.den_d, self.sample_time)

    def continuous(self) -> signal.TransferFunction:
        if self.num_c is None or self.den_c is None:
            raise IdentificationError(self.continuous_error)
        return to_lti(self.num_c, self.den_c)

    def gain_and_pole(self) -> tuple[float, float]:
        """``(K, a)`` of ``T(s) ~ K / (s (s + a))``: the numerator's constant (den monic) and
        the fastest real pole's magnitude. The paper's (62): K = 1.91, a = 24.15 rad/s."""
        if self.num_c is None or self.den_c is None:
            raise IdentificationError(self.continuous_error)
        poles = np.roots(self.den_c)
        fastest = poles[np.argmax(np.abs(poles))]
        return float(self.num_c[-1]), float(-fastest.real)


def format_polynomial(coefficients: Numbers, var: str, digits: int = 4) -> str:
    """``[1, -1.299, 0.299]`` -> ``q^2 - 1.299 q + 0.299``."""
    coefficients = list(coefficients)
    n = len(coefficients) - 1
    terms = []
    for i, c in enumerate(coefficients):
        power = n - i
        if c == 0.0 and len(coefficients) > 1:
            continue
        mag = f"{abs(c):.{digits}g}"
        base = var if power == 1 else f"{var}^{power}" if power > 1 else ""
        if base and mag == "1":
            body = base
        else:
            body = f"{mag} {base}".strip()
        sign = "-" if c < 0 else "+"
        terms.append((sign, body))
    if not terms:
        return "0"
    first_sign, first = terms[0]
    text = ("-" if first_sign == "-" else "") + first
    for sign, body in terms[1:]:
        text += f" {sign} {body}"
    return text


def format_roots(roots: np.ndarray, unit: str = "") -> str:
    if len(roots) == 0:
        return "none"
    out = []
    for r in sorted(roots, key=lambda r: (abs(r), r.imag)):
        if abs(r.imag) < 1e-9 * max(1.0, abs(r)):
            out.append(f"{r.real:+.4g}")
        else:
            out.append(f"{r.real:+.4g}{r.imag:+.4g}j")
    return ", ".join(out) + (f" {unit}" if unit else "")


# ---------------------------------------------------------------------------- online estimator


class OnlineArxEstimator:
    """A loop sink: one joint's applied voltage u and measured angle y, decimated to the model's
    sample time, RLS (60) updated online on the estimation part of the run.

    Decimation by ``factor`` (model sample time / loop period): the model sample j is the
    measured angle at tick ``j factor`` (the sample instant; the potentiometer's RC filter is
    the anti-alias filter, as on the rig) and the mean of the applied voltage over ticks
    ``j factor .. (j + 1) factor - 1`` (exactly the held value when the controller holds its
    output for the model's sample time, which is what a ZOH model assumes). Samples from
    ``estimation_samples`` on are kept for validation and not used by the RLS.
    """

    def __init__(self, columns: Sequence[str], joint: str, factor: int,
                 structure: ArxStructure, c: float, forgetting: float,
                 estimation_samples: int, capacity: int) -> None:
        try:
            self._iu = list(columns).index(f"{joint}.voltage_applied")
            self._iy = list(columns).index(f"{joint}.position")
        except ValueError:
            raise ValueError(f"the loop has no joint {joint!r}") from None
        self.factor, self.structure = factor, structure
        self.estimation_samples = estimation_samples
        self.rls = RecursiveLeastSquares(structure.n_params, c, forgetting)
        self.u = np.zeros(capacity)
        self.y = np.zeros(capacity)
        self.samples = 0  # complete (u, y) pairs
        self._tick = 0
        self._u_sum = 0.0
        self._y_pending = 0.0
        self.update_samples: list[int] = []  # sample index of each RLS update

    def record(self, row: Sequence[float]) -> None:
        k = self._tick
        self._tick += 1
        if k % self.factor == 0:
            self._y_pending = row[self._iy]
        self._u_sum += row[self._iu]
        if (k + 1) % self.factor == 0:  # block complete: sample j = k // factor
            j = self.samples
            if j >= len(self.u):
                return
            self.u[j] = self._u_sum / self.factor
            self.y[j] = self._y_pending
            self._u_sum = 0.0
            self.samples = j + 1
            # y[j] is now known with u[j - delay ..]: one RLS step if it is an estimation sample.
            if self.structure.lag <= j < self.estimation_samples:
                self.rls.update(self.structure.regressor(self.u, self.y, j), self.y[j])
                self.update_samples.append(j)


# ---------------------------------------------------------------------------- model file

def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to the model file")


def write_model(path: str | Path, model: IdentifiedModel, info: dict[str, Any]) -> None:
    """Write ``model`` (and the flat table ``info``) as a TOML model file."""
    if model.num_c is None:
        raise IdentificationError(f"no continuous model to write: {model.continuous_error}")
    lines = [
        "# An actuator model written by `rtloop identify`; the `identified` plant reads it:",
        '#   [plant.identified] model = "<this file>"',
        f'format = "{MODEL_FORMAT}"',
        f"version = {MODEL_VERSION}",
        "",
        "[continuous]  # T(s) = num(s) / den(s), volts -> rad, highest power first (used)",
        f"num = {_toml_value(model.num_c)}",
        f"den = {_toml_value(model.den_c)}",
        "",
        "[discrete]  # the ARX estimate B(q)/A(q) at the sample time (kept for reference)",
        f"sample_time = {_toml_value(model.sample_time)}",
        f"num = {_toml_value(model.num_d)}",
        f"den = {_toml_value(model.den_d)}",
        f"na = {model.structure.na}",
        f"nb = {model.structure.nb}",
        f"delay = {model.structure.delay}",
        "",
        "[identification]",
    ]
    lines += [f"{key} = {_toml_value(value)}" for key, value in info.items()]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
