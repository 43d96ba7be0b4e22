"""The robust adaptive controller (RAC) of Section 3, one joint, any order p >= 1.

Per tick, with measured ``x = [q, q']`` and reference nu_d:

- reference model (15)-(16) gives ``xd = [yd, yd']``; errors (17) ``e = x - xd = [xi, xi']``;
- the derivatives xi'', ..., xi^(p+1) come from cascaded filtered derivatives of xi'
  (:mod:`rtloop.control.derivative`);
- eq. (20): ``delta = e^(p) - sum_j b_j e^(p-j)`` (a 2-vector);
- eq. (30): ``z = [xi, xi', ..., xi^(p-1), delta_1, delta_2]``, length p + 2;
- eq. (42): the weighted error ``theta = w . z`` with w the last row of P of the Lyapunov
  equation (37) ``Am^T P + P Am + Q = 0`` (Am of (36) from alpha, alpha0), or w given directly as
  the experiments do (``theta = 1e-3 e'' + e' + 17 e`` is ``w = [17, 1, 1e-3]``);
- eq. (41), in the proportional-plus-integral form of (63)/(67) (K0^-1 folded into the gains):
  ``mu_j = mu_j(0) + rho_bar_j xi^(p-j) theta + rho_j^-1 int(xi^(p-j) theta)``,
  ``mu0_i = mu0_i(0) + rho_bar_0i delta_i theta + rho_0i^-1 int(delta_i theta)``;
- eq. (33): ``Lambda = -mu0 . delta - sum_j mu_j xi^(p-j)``;
- eq. (21) integrated: ``aleph^(p) = Lambda + sum_j b_j aleph^(p-j)`` (for p = 1, b1 = 0:
  ``aleph' = Lambda``), discretised exactly (ZOH on Lambda);
- eq. (50): ``nu = nu_d + aleph``; eq. (13): ``V = -K x + K0 nu``.

The integrals are rectangle sums that include the current tick: ``I_k = I_{k-1} + T x_k``.

Saturation (an option beyond the paper; ``saturation = "paper"`` is the default and the paper's
law): the aleph integrator of (21) keeps integrating while the voltage is saturated, which winds
it up and overshoots after a saturated step. ``"back_calculation"`` feeds the clamp's excess s
(requested minus applied volts, told by the loop) back into the chain,
``aleph^(p) = Lambda + sum_j b_j aleph^(p-j) - k_aw s / K0`` (s / K0 is the excess in units of
nu); ``"freeze"`` holds aleph and the adaptation integrals on every saturated tick.
Everything the controller carries is an attribute, reset by :meth:`reset`; it does no I/O and
reads no clock. The per-tick path is plain Python floats.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass
from operator import mul
from typing import Any

import numpy as np

from rtloop.control.base import Controller, ParameterLayout, choice
from rtloop.control.derivative import FilteredDerivative
from rtloop.control.reference_model import (
    InnerLoopGains,
    ReferenceModel,
    discretise_zoh,
    reference_model_coefficients,
)
from rtloop.settings.declare import MAX_GAIN, Section, read_setting, read_settings, setting

GAIN: dict[str, Any] = {"ge": 0.0, "le": MAX_GAIN}  # an adaptation gain: finite, bounded
SIGNED: dict[str, Any] = {"ge": -MAX_GAIN, "le": MAX_GAIN}  # an initial value of a gain


def error_model_matrix(b: list[float], alpha: list[float], alpha0: list[float]) -> np.ndarray:
    """``Am`` of eq. (36), (p+2) x (p+2), for z = [xi, ..., xi^(p-1), delta_1, delta_2].

    Rows 0..p-2 shift the chain; row p-1 is ``[b_p ... b_1, C]`` with C = [1, 0]
    (xi^(p) = delta_1 + sum_j b_j xi^(p-j)); the delta rows are ``A - B alpha0`` with
    ``-B alpha_j`` on xi^(p-j).
    """
    p = len(b)
    am = np.zeros((p + 2, p + 2))
    for i in range(p - 1):
        am[i, i + 1] = 1.0
    for j in range(1, p + 1):
        am[p - 1, p - j] = b[j - 1]
        am[p + 1, p - j] = -alpha[j - 1]
    am[p - 1, p] = 1.0
    am[p, p + 1] = 1.0
    am[p + 1, p] = -alpha0[0]
    am[p + 1, p + 1] = -alpha0[1]
    return am


def lyapunov_weights(b: list[float], alpha: list[float], alpha0: list[float],
                     q: np.ndarray) -> list[float]:
    """The last row of P solving eq. (37) ``Am^T P + P Am + Q = 0``: the weights of theta (42).

    Raises ValueError if Am is not Hurwitz (then no positive-definite P exists).
    """
    am = error_model_matrix(b, alpha, alpha0)
    eig = np.linalg.eigvals(am)
    if not np.all(eig.real < 0.0):
        raise ValueError(f"Am of eq. (36) is not Hurwitz (eigenvalues {np.round(eig, 4)})")
    from scipy import linalg  # here: a process that only parses the config does without it

    p_matrix = linalg.solve_continuous_lyapunov(am.T, -q)
    return [float(v) for v in p_matrix[-1, :]]


def aleph_chain_matrices(b: list[float], period: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH of the chain ``aleph^(p) = Lambda + sum_j b_j aleph^(p-j)`` (eq. (21)),
    state ``[aleph, aleph', ..., aleph^(p-1)]``."""
    p = len(b)
    a = np.zeros((p, p))
    for i in range(p - 1):
        a[i, i + 1] = 1.0
    for j in range(1, p + 1):
        a[p - 1, p - j] += b[j - 1]
    bvec = np.zeros((p, 1))
    bvec[p - 1, 0] = 1.0
    return discretise_zoh(a, bvec, period)


SATURATION_MODES = ("paper", "back_calculation", "freeze")


@dataclass(frozen=True, kw_only=True)
class RacParams:
    """Validated parameters of one joint's RAC: ``gains`` (``K``, ``K0`` of the controller
    table) and the keys of ``[controller.rac]``, declared here. The defaults shown are those of
    p = 1: the arrays of p values (``b``, ``mu_*``) are p long and zero by default, sized at the
    read. ``theta_weights`` is given, or computed from ``[controller.rac.lyapunov]``
    (:class:`LyapunovSettings`)."""

    gains: InnerLoopGains
    p: int = setting(1, "the order p: the length of b and of the mu arrays", ge=1, le=8)
    b: tuple[float, ...] = setting((0.0,), "b_1..b_p of (20), p values (default: p zeros)",
                                   ge=0.0, le=MAX_GAIN)
    theta_weights: tuple[float, ...] = setting(  # None: read by parse, or from lyapunov
        None, "the weights of z in theta (42), p + 2 values; unset: lyapunov", **SIGNED)
    mu_initial: tuple[float, ...] = setting((0.0,), "mu_j(0) of (41), p values", **SIGNED)
    mu_proportional: tuple[float, ...] = setting(
        (0.0,), "rho_bar_j of (63), p values", **GAIN)
    mu_integral: tuple[float, ...] = setting(
        (0.0,), "rho_j^-1 of (63), p values", **GAIN)
    mu0_initial: tuple[float, ...] = setting((0.0, 0.0), "mu0_i(0) of (41)", length=2,
                                             **SIGNED)
    mu0_proportional: tuple[float, ...] = setting((0.0, 0.0), "rho_bar_0i of (63)", length=2,
                                                  **GAIN)
    mu0_integral: tuple[float, ...] = setting((0.0, 0.0), "rho_0i^-1 of (63)", length=2,
                                              **GAIN)
    derivative_cutoff_hz: float = setting(
        20.0, "Hz, of the derivatives that give xi''; < 0.5 / run.period", gt=0.0)
    saturation: str = setting("paper", "the paper's law, or beyond it",
                                 choices=SATURATION_MODES)
    antiwindup_gain: float = setting(20.0, "1/s, k_aw of back_calculation", ge=0.0,
                                     le=MAX_GAIN)

    @property
    def order(self) -> int:
        return len(self.b)


@dataclass(frozen=True)
class LyapunovSettings:
    """``[controller.rac.lyapunov]``: theta's weights (42) as the last row of P solving the
    Lyapunov equation (37), for Am of (36). The defaults shown are those of p = 1."""

    alpha: tuple[float, ...] = setting(MISSING, "alpha_1..alpha_p of Am (36), p values",
                                       **SIGNED)
    alpha0: tuple[float, ...] = setting(MISSING, "alpha0 of Am (36)", length=2, **SIGNED)
    Q_diagonal: tuple[float, ...] = setting((1.0, 1.0, 1.0), "Q of (37), p + 2 values "
                                            "(default: ones)", gt=0.0, le=MAX_GAIN)


def _p_values(p: int, fill: float = 0.0) -> dict[str, Any]:
    """The read of an array of p values: its length, and its default."""
    return {"length": p, "default": (fill,) * p}


def parse(s: Section, period: float) -> RacParams:
    """Read ``K``, ``K0`` and the ``[controller.rac]`` table."""
    gains = InnerLoopGains.parse(s)
    r = s.section("rac")
    p = read_setting(RacParams, r, "p")
    b = read_setting(RacParams, r, "b", **_p_values(p))
    if r.has("theta_weights") and r.has("lyapunov"):
        raise r.error("lyapunov", "give either theta_weights or lyapunov, not both")
    if r.has("lyapunov"):
        ly = r.section("lyapunov")
        form = read_settings(LyapunovSettings, ly, adjust={
            "alpha": {"length": p}, "Q_diagonal": _p_values(p + 2, 1.0)})
        ly.finish()
        try:
            weights = lyapunov_weights(list(b), list(form.alpha), list(form.alpha0),
                                       np.diag(form.Q_diagonal))
        except ValueError as exc:
            raise ly.error("alpha", str(exc)) from None
    else:
        if not r.has("theta_weights"):  # one of the two forms is required
            raise r.error("theta_weights", "missing (required)")
        weights = read_setting(RacParams, r, "theta_weights", length=p + 2)
    params = read_settings(RacParams, r, adjust={
        "mu_initial": _p_values(p), "mu_proportional": _p_values(p),
        "mu_integral": _p_values(p), "derivative_cutoff_hz": {"lt": 0.5 / period}},
        gains=gains, p=p, b=b, theta_weights=tuple(weights))
    r.finish()
    return params


class RobustAdaptiveController(Controller):
    """The RAC of Section 3 for one joint (see the module docstring for the equations)."""

    kind = "rac"
    keys = RacParams
    tables = {"lyapunov": LyapunovSettings}
    parse = staticmethod(parse)

    def __init__(self, params: RacParams, period: float) -> None:
        p = params.order
        self.p = p
        self.reference_model = ReferenceModel(params.gains, period)
        self._derivatives = [FilteredDerivative(params.derivative_cutoff_hz, period)
                             for _ in range(p)]
        self.signal_names = (
            ("desired_velocity", "xi", "xi_dot", "xi_ddot", "delta_1", "delta_2", "theta",
             "lambda", "aleph", "nu")
            + tuple(f"mu{j}" for j in range(1, p + 1)) + ("mu0_1", "mu0_2"))
        super().__init__(params, period)

    # ---------------------------------------------------------------- the parameter forms

    @classmethod
    def layout(cls, params: RacParams) -> ParameterLayout:
        p = params.order
        return ParameterLayout(
            ("K", 3), ("reference_model", 6), ("b", p), ("theta_weights", p + 2),
            ("mu_initial", p), ("mu_proportional", p), ("mu_integral", p),
            ("mu0_initial", 2), ("mu0_proportional", 2), ("mu0_integral", 2),
            ("derivative_cutoff_hz", 1), ("saturation", 1), ("antiwindup_gain", 1),
            ("aleph_a", p * p), ("aleph_b", p))

    @classmethod
    def encode(cls, params: RacParams, period: float) -> list[float]:
        """The numeric form, with the ZOH of the reference model (15) and of the aleph chain
        (21) computed here (scipy)."""
        g = params.gains
        ad, bd = aleph_chain_matrices(list(params.b), period)
        return [g.k1, g.k2, g.k0, *reference_model_coefficients(g, period), *params.b,
                *params.theta_weights, *params.mu_initial, *params.mu_proportional,
                *params.mu_integral, *params.mu0_initial, *params.mu0_proportional,
                *params.mu0_integral, params.derivative_cutoff_hz,
                float(SATURATION_MODES.index(params.saturation)), params.antiwindup_gain,
                *(float(v) for v in ad.ravel()), *(float(v) for v in bd[:, 0])]

    @classmethod
    def decode(cls, fields: dict[str, list[float]]) -> RacParams:
        f = {name: tuple(v) for name, v in fields.items()}

        def pair(name: str) -> tuple[float, float]:
            return fields[name][0], fields[name][1]

        return RacParams(
            gains=InnerLoopGains(*f["K"]), p=len(f["b"]), b=f["b"],
            theta_weights=f["theta_weights"],
            mu_initial=f["mu_initial"], mu_proportional=f["mu_proportional"],
            mu_integral=f["mu_integral"], mu0_initial=pair("mu0_initial"),
            mu0_proportional=pair("mu0_proportional"), mu0_integral=pair("mu0_integral"),
            derivative_cutoff_hz=f["derivative_cutoff_hz"][0],
            saturation=SATURATION_MODES[int(f["saturation"][0])],
            antiwindup_gain=f["antiwindup_gain"][0])

    @classmethod
    def structure_change(cls, old: RacParams, new: RacParams) -> str | None:
        if old.order != new.order:
            return "the RAC's order p cannot change while running (it sizes the logged signals)"
        return None

    def _load(self, fields: dict[str, list[float]]) -> None:
        saturation = choice(SATURATION_MODES, fields["saturation"][0], "saturation")
        cutoff = fields["derivative_cutoff_hz"][0]  # > 0: checked as declared (base class)
        p = self.p
        self.gains = InnerLoopGains(*fields["K"])
        self.reference_model.load(self.gains, fields["reference_model"])
        for d in self._derivatives:
            d.set_cutoff(cutoff)
        self._b = fields["b"]
        self._w = fields["theta_weights"]
        self._mu_initial = fields["mu_initial"]
        self._mu_proportional = fields["mu_proportional"]
        self._mu_integral = fields["mu_integral"]
        self._mu0_initial = fields["mu0_initial"]
        self._mu0_proportional = fields["mu0_proportional"]
        self._mu0_integral = fields["mu0_integral"]
        self._saturation = saturation
        self._antiwindup_gain = fields["antiwindup_gain"][0]
        a = fields["aleph_a"]
        self._aleph_a = [a[i * p:(i + 1) * p] for i in range(p)]
        self._aleph_b = fields["aleph_b"]

    # ---------------------------------------------------------------- the tick

    def reset(self) -> None:
        """Back to the state before the first tick (adaptive gains at their initial values)."""
        p = self.p
        self.reference_model.reset()
        for d in self._derivatives:
            d.reset()
        self.aleph_state = [0.0] * p  # [aleph, aleph', ..., aleph^(p-1)]
        self.mu_integrals = [0.0] * p  # int(xi^(p-j) theta), j = 1..p
        self.mu0_integrals = [0.0, 0.0]  # int(delta_i theta)
        self.mu = list(self._mu_initial)
        self.mu0 = list(self._mu0_initial)
        self.error_derivatives = [0.0] * (p + 2)  # xi, xi', ..., xi^(p+1)
        self.delta = [0.0, 0.0]
        self.theta = 0.0
        self.corrective_rate = 0.0  # Lambda of (21), (33)
        self.aleph = 0.0
        self.nu = 0.0
        self.desired = 0.0
        self.desired_velocity = 0.0
        self.voltage = 0.0
        self.saturation_excess = 0.0
        self._held = ([0.0] * p, [0.0] * p, [0.0, 0.0])

    def step(self, reference: float, position: float, velocity: float) -> float:
        """One tick: measured q, q' and nu_d in, the voltage command V of (13) out."""
        if self.p == 1:
            return self._step_first_order(reference, position, velocity)
        p, dt = self.p, self.period
        model = self.reference_model
        if not model.started:
            model.start(position, velocity)
        desired, desired_velocity = model.position, model.velocity
        self.desired, self.desired_velocity = desired, desired_velocity

        # (17) errors and their derivatives: xi, xi' measured; xi'' .. xi^(p+1) filtered.
        xi = [position - desired, velocity - desired_velocity]
        for d in self._derivatives:
            xi.append(d.update(xi[-1]))
        self.error_derivatives = xi

        # (20) delta = e^(p) - sum_j b_j e^(p-j), with e^(k) = [xi^(k), xi^(k+1)].
        b = self._b
        delta_1, delta_2 = xi[p], xi[p + 1]
        for j in range(1, p + 1):
            delta_1 -= b[j - 1] * xi[p - j]
            delta_2 -= b[j - 1] * xi[p - j + 1]
        self.delta = [delta_1, delta_2]

        # (30), (42): theta = w . z, z = [xi .. xi^(p-1), delta_1, delta_2].
        w = self._w
        theta = w[p] * delta_1 + w[p + 1] * delta_2
        for i in range(p):
            theta += w[i] * xi[i]
        self.theta = theta

        # (41) as (63)/(67): proportional plus integral adaptation (mu0: _adapt_mu0).
        mu, mu_initial, mu_integrals = self.mu, self._mu_initial, self.mu_integrals
        mu_proportional, mu_integral = self._mu_proportional, self._mu_integral
        lam = 0.0
        for j in range(1, p + 1):
            regressor = xi[p - j] * theta
            mu_integrals[j - 1] += dt * regressor
            mu[j - 1] = (mu_initial[j - 1] + mu_proportional[j - 1] * regressor
                         + mu_integral[j - 1] * mu_integrals[j - 1])
            lam -= mu[j - 1] * xi[p - j]
        # (33) Lambda = -mu0 . delta - sum_j mu_j xi^(p-j)
        lam -= self._adapt_mu0(delta_1, delta_2, theta)
        self.corrective_rate = lam

        state, _, voltage = self._command(reference, position, velocity)

        # Advance the states held over the period: aleph chain (21) and the reference model.
        advanced = []  # a loop, not a comprehension: p is 1 or 2, a comprehension's frame costs
        for row, bk in zip(self._aleph_a, self._aleph_b):
            advanced.append(sum(map(mul, row, state)) + bk * lam)
        self.aleph_state = advanced
        model.advance(reference)
        return voltage

    def _command(self, reference: float, position: float, velocity: float,
                 ) -> tuple[list[float], float, float]:
        """(50) nu = nu_d + aleph; (13) V = -K x + K0 nu (both steps'); with ``freeze``, the
        states this tick started from are held. Returns the aleph state, aleph and V."""
        state = self.aleph_state
        self.aleph = aleph = state[0]
        self.nu = nu = reference + aleph
        self.voltage = voltage = self.gains.voltage(position, velocity, nu)
        if self._saturation == "freeze":
            self._held = (state, list(self.mu_integrals), list(self.mu0_integrals))
        return state, aleph, voltage

    def _adapt_mu0(self, delta_1: float, delta_2: float, theta: float) -> float:
        """(41) as (63) for mu0 on delta (both steps'); returns mu0 . delta for (33)."""
        dt, mu0, mu0_integrals = self.period, self.mu0, self.mu0_integrals
        mu0_initial, mu0_proportional, mu0_integral = (self._mu0_initial, self._mu0_proportional,
                                                       self._mu0_integral)
        regressor = delta_1 * theta
        mu0_integrals[0] += dt * regressor
        mu0[0] = (mu0_initial[0] + mu0_proportional[0] * regressor
                  + mu0_integral[0] * mu0_integrals[0])
        regressor = delta_2 * theta
        mu0_integrals[1] += dt * regressor
        mu0[1] = (mu0_initial[1] + mu0_proportional[1] * regressor
                  + mu0_integral[1] * mu0_integrals[1])
        return mu0[0] * delta_1 + mu0[1] * delta_2

    def _step_first_order(self, reference: float, position: float, velocity: float) -> float:
        """:meth:`step` for p = 1, the paper's experiments, with its loops written out: a
        lockstep run of experiment 1 is 13 % faster for it. The same floating-point operations
        in the same order, so the same values to the bit, the sign of a zero included
        (tests/test_lockstep_fast_path.py checks it against the equations as they read)."""
        dt, model = self.period, self.reference_model
        if not model.started:
            model.start(position, velocity)
        desired, desired_velocity = model.position, model.velocity
        self.desired, self.desired_velocity = desired, desired_velocity

        # (17): xi, xi' measured, xi'' filtered; (20) with b1; (30), (42) theta = w . z.
        xi, xi_dot = position - desired, velocity - desired_velocity
        xi_ddot = self._derivatives[0].update(xi_dot)
        self.error_derivatives = [xi, xi_dot, xi_ddot]
        b1 = self._b[0]
        delta_1, delta_2 = xi_dot - b1 * xi, xi_ddot - b1 * xi_dot
        self.delta = [delta_1, delta_2]
        w = self._w
        theta = w[1] * delta_1 + w[2] * delta_2
        theta += w[0] * xi
        self.theta = theta

        # (41) as (63): mu1 on xi, mu0 on delta; (33) Lambda, from 0.0 as step() sums it.
        mu, mu_integrals = self.mu, self.mu_integrals
        regressor = xi * theta
        mu_integrals[0] += dt * regressor
        mu[0] = mu_1 = (self._mu_initial[0] + self._mu_proportional[0] * regressor
                        + self._mu_integral[0] * mu_integrals[0])
        lam = 0.0 - mu_1 * xi
        lam -= self._adapt_mu0(delta_1, delta_2, theta)
        self.corrective_rate = lam

        # (50), (13); then the aleph integrator (21) over the period (0.0 + ...: what step()'s
        # sum() of the one term gives).
        _, aleph, voltage = self._command(reference, position, velocity)
        self.aleph_state = [0.0 + self._aleph_a[0][0] * aleph + self._aleph_b[0] * lam]
        model.advance(reference)
        return voltage

    def clamp_feedback(self, excess: float) -> None:
        """The loop's clamp cut ``excess`` volts off this tick's request (0 when it did not).

        The paper's law ignores it; the saturation-aware modes act on the states just advanced.
        """
        self.saturation_excess = excess
        mode = self._saturation
        if mode == "paper" or excess == 0.0:
            return
        if mode == "back_calculation":
            correction = -self._antiwindup_gain * excess / self.gains.k0
            self.aleph_state = [s + bk * correction
                                for s, bk in zip(self.aleph_state, self._aleph_b)]
        else:  # freeze: aleph and the adaptation integrals keep their values of this tick
            aleph_state, mu_integrals, mu0_integrals = self._held
            self.aleph_state = aleph_state
            self.mu_integrals, self.mu0_integrals = mu_integrals, mu0_integrals

    def signals(self) -> tuple[float, ...]:
        """The values of :attr:`signal_names` at the last tick."""
        xi = self.error_derivatives
        return (self.desired_velocity, xi[0], xi[1], xi[2], self.delta[0], self.delta[1],
                self.theta, self.corrective_rate, self.aleph, self.nu, *self.mu, *self.mu0)
