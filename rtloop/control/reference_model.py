"""The reference model (15)-(16) and the inner state feedback (13), for one joint.

Inner loop (13): ``V = -K x + K0 nu`` with ``x = [q, q']``, ``K = [k1, k2]``; ``K0 = k1`` gives
unit DC gain from nu to q on a double integrator.

Reference model (15)-(16): ``xd' = (A - B K) xd + B K0 nu_d``, ``yd = C xd``, the double
integrator ``A = [[0, 1], [0, 0]], B = [0, 1]^T`` closed by the same K. It is discretised exactly
(zero-order hold on nu_d) at the loop period with scipy, once, at construction; the per-tick
update is plain float arithmetic. Remark 3.2: it starts at the measured state, so the initial
tracking error is zero.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass

import numpy as np

from rtloop import lti
from rtloop.settings.declare import MAX_GAIN, Section, read_setting, setting


@dataclass(frozen=True)
class InnerLoopSettings:
    """The keys of (13) in the ``controller`` table itself, shared by ``rac`` and
    ``without_rac`` (the kinds that run the reference model)."""

    K: tuple[float, ...] = setting(MISSING, "[k1, k2] of (13), V/rad, V s/rad; rac and "
                                            "without_rac", gt=0.0, le=MAX_GAIN, length=2)
    K0: float | None = setting(None, "K0 of (13), V/rad; unset: k1 (unit DC gain)",
                               gt=0.0, le=MAX_GAIN)


@dataclass(frozen=True)
class InnerLoopGains:
    """``K = [k1, k2]`` and ``K0`` of (13)."""

    k1: float
    k2: float
    k0: float

    @classmethod
    def parse(cls, s: Section) -> InnerLoopGains:
        """``K`` and ``K0`` of the controller table ``s``, as :class:`InnerLoopSettings`
        declares them."""
        k1, k2 = read_setting(InnerLoopSettings, s, "K")
        return cls(k1, k2, read_setting(InnerLoopSettings, s, "K0", default=k1))

    def voltage(self, position: float, velocity: float, nu: float) -> float:
        """Eq. (13): ``V = -k1 q - k2 q' + K0 nu``."""
        return -self.k1 * position - self.k2 * velocity + self.k0 * nu


def reference_model_matrices(gains: InnerLoopGains) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(A - B K, B K0)`` of eq. (15)."""
    a = np.array([[0.0, 1.0], [-gains.k1, -gains.k2]])
    b = np.array([[0.0], [gains.k0]])
    return a, b


def discretise_zoh(a: np.ndarray, b: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation ``(Ad, Bd)`` of ``x' = a x + b u``."""
    return lti.zoh(a, b, period)


def reference_model_coefficients(gains: InnerLoopGains, period: float) -> list[float]:
    """``[a11, a12, a21, a22, b1, b2]`` of the ZOH discretisation of (15) (scipy: at build time
    or outside the loop process)."""
    ad, bd = discretise_zoh(*reference_model_matrices(gains), period)
    return [float(ad[0, 0]), float(ad[0, 1]), float(ad[1, 0]), float(ad[1, 1]),
            float(bd[0, 0]), float(bd[1, 0])]


class ReferenceModel:
    """Eqs. (15)-(16) discretised by ZOH: state ``xd = [yd, yd']``, input nu_d.

    ``started`` is False until :meth:`start` sets the state to the measured one (Remark 3.2).
    """

    def __init__(self, gains: InnerLoopGains, period: float) -> None:
        self.load(gains, reference_model_coefficients(gains, period))
        self.reset()

    def load(self, gains: InnerLoopGains, coefficients: list[float]) -> None:
        """New gains and their :func:`reference_model_coefficients`, the state kept."""
        self.gains = gains
        self._a11, self._a12, self._a21, self._a22, self._b1, self._b2 = coefficients

    def reset(self) -> None:
        self.position = 0.0  # yd
        self.velocity = 0.0  # yd'
        self.started = False

    def start(self, position: float, velocity: float) -> None:
        """Remark 3.2: start at the measured state, so that z_m(0) = 0 (48)."""
        self.position, self.velocity, self.started = position, velocity, True

    def acceleration(self, reference: float) -> float:
        """``yd''`` at the current state, exactly, from (15)."""
        g = self.gains
        return -g.k1 * self.position - g.k2 * self.velocity + g.k0 * reference

    def advance(self, reference: float) -> None:
        """One period with nu_d held (ZOH)."""
        p, v = self.position, self.velocity
        self.position = self._a11 * p + self._a12 * v + self._b1 * reference
        self.velocity = self._a21 * p + self._a22 * v + self._b2 * reference
