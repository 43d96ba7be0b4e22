"""The two linear-system conversions a run needs, without :mod:`scipy.signal`.

Importing :mod:`scipy.signal` costs 1.2-1.9 s (it imports scipy.stats, scipy.interpolate,
scipy.optimize and parses their docstrings); every process of a run (the loop's, the emulator's,
the companion's) would pay it before the first tick for two small functions. These are
scipy's own algorithms, operation for operation, so their results are bit for bit those of
``scipy.signal.tf2ss`` and ``scipy.signal.cont2discrete(..., method="zoh")`` (tests/test_lti.py
compares them); the matrix exponential is :func:`scipy.linalg.expm` (a light import).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np


def tf2ss(num: Sequence[float], den: Sequence[float]) -> tuple[np.ndarray, np.ndarray,
                                                               np.ndarray, np.ndarray]:
    """``(A, B, C, D)`` of ``num(s) / den(s)`` (one input, one output) in controller canonical
    form: :func:`scipy.signal.tf2ss` for 1-D coefficient sequences."""
    den_a = np.atleast_1d(np.asarray(den))
    num_a = np.atleast_2d(np.asarray(num))
    if den_a.ndim != 1:
        raise ValueError("Denominator polynomial must be rank-1 array.")
    if num_a.ndim > 2:
        raise ValueError("Numerator polynomial must be rank-1 or rank-2 array.")
    if np.all(den_a == 0):
        raise ValueError("Denominator must have at least on nonzero element.")
    den_a = np.trim_zeros(den_a, "f")  # (scipy's normalize, then tf2ss)
    num_a, den_a = num_a / den_a[0], den_a / den_a[0]
    leading_zeros = 0
    for j in range(num_a.shape[-1]):
        if np.all(np.abs(num_a[:, j]) <= 1e-14):
            leading_zeros += 1
        else:
            break
    if leading_zeros > 0:
        warnings.warn("Badly conditioned filter coefficients (numerator): the results may be "
                      "meaningless", RuntimeWarning, stacklevel=2)
        if leading_zeros == num_a.shape[1]:
            leading_zeros -= 1
        num_a = num_a[:, leading_zeros:]
    m, k = num_a.shape[1], len(den_a)
    if m > k:
        raise ValueError("Improper transfer function. `num` is longer than `den`.")
    if m == 0 or k == 0:  # a null system
        return (np.array([], float), np.array([], float), np.array([], float),
                np.array([], float))
    num_a = np.hstack((np.zeros((num_a.shape[0], k - m), dtype=num_a.dtype), num_a))
    d = np.atleast_2d(num_a[:, 0]) if num_a.shape[-1] > 0 \
        else np.array([[0]], float)
    if k == 1:
        rows, columns = num_a.shape
        return np.zeros((1, 1)), np.zeros((1, columns)), np.zeros((rows, 1)), \
            d.reshape((rows, columns))
    a = np.r_[-np.array([den_a[1:]]), np.eye(k - 2, k - 1)]
    b = np.eye(k - 1, 1)
    c = num_a[:, 1:] - np.outer(num_a[:, 0], den_a[1:])
    d = d.reshape((c.shape[0], b.shape[1]))
    return a, b, c, d


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Ad, Bd)``, the exact zero-order-hold discretisation of ``x' = a x + b u`` at ``dt``:
    :func:`scipy.signal.cont2discrete` with ``method="zoh"`` (whose C and D are unchanged)."""
    from scipy import linalg

    a, b = np.asarray(a), np.asarray(b)
    em_upper = np.hstack((a, b))
    em_lower = np.hstack((np.zeros((b.shape[1], a.shape[0])),
                          np.zeros((b.shape[1], b.shape[1]))))
    ms = linalg.expm(dt * np.vstack((em_upper, em_lower)))[:a.shape[0], :]
    return ms[:, 0:a.shape[1]], ms[:, a.shape[1]:]
