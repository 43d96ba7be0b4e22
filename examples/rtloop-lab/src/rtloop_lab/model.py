"""The mass-spring-damper both kinds share: ``m q'' + c q' + k q = gain u`` (u: the joint's
command, volts), as a continuous state space on ``x = [q, q']`` and its exact ZOH at a step."""

from __future__ import annotations

import numpy as np
from scipy.signal import cont2discrete


def continuous(mass: float, damping: float, stiffness: float,
               gain: float) -> tuple[np.ndarray, np.ndarray]:
    """``A``, ``B`` of ``x' = A x + B u``."""
    a = np.array([[0.0, 1.0], [-stiffness / mass, -damping / mass]])
    b = np.array([[0.0], [gain / mass]])
    return a, b


def discrete(mass: float, damping: float, stiffness: float, gain: float,
             h: float) -> tuple[np.ndarray, np.ndarray]:
    """``Ad``, ``Bd``: the exact zero-order-hold step of ``h`` seconds."""
    a, b = continuous(mass, damping, stiffness, gain)
    ad, bd, *_ = cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), h, method="zoh")
    return ad, bd
