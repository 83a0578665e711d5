"""Time scalings s(t) on [t0, t1], eq (1) of the paper, and a quintic.

With T = t1 - t0 and tau = (t - t0) / T clamped to [0, 1]:

- cubic (eq 1, zero end rates):            s = 3 tau^2 - 2 tau^3
- quintic (zero end rates and accelerations): s = 10 tau^3 - 15 tau^4 + 6 tau^5

Both return (s, sdot, sddot) with sdot = ds/dt = s'(tau) / T and sddot = s''(tau) / T^2.
Outside [t0, t1] the scaling holds (s = 0 before, s = 1 after) with zero rates.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

ScalarOrArray = float | np.ndarray


def _bounds(t0: float, t1: float) -> float:
    """T = t1 - t0 after checking that t0 < t1 are finite numbers."""
    try:
        finite = math.isfinite(t0) and math.isfinite(t1)
    except TypeError:
        raise ValueError(f"time scaling bounds must be numbers, got t0={t0!r}, t1={t1!r}") from None
    if not finite:
        raise ValueError(f"time scaling bounds must be finite, got t0={t0!r}, t1={t1!r}")
    if not t1 > t0:
        raise ValueError(f"time scaling needs t1 > t0, got t0={t0!r}, t1={t1!r}")
    T = float(t1 - t0)
    if not math.isfinite(T):  # finite bounds whose difference overflows
        raise ValueError(f"time scaling: t1 - t0 overflows (t0={t0!r}, t1={t1!r})")
    if T * T == 0.0 or not math.isfinite(30.0 / (T * T)):  # the rates (up to 30/T^2 of the quintic) overflow
        raise ValueError(f"time scaling: t1 - t0 = {T!r} s is too short, its rates overflow")
    return T


def _prepare(t0: float, t1: float, t: ScalarOrArray) -> tuple[ScalarOrArray, ScalarOrArray, float, bool]:
    """Validate and return (tau clamped, whether t is inside [t0, t1], T, scalar?).

    A Python float t (control loops) stays a float: the formulas below then run in scalar arithmetic, the same
    IEEE operations in the same order as numpy's element-wise ones, so both paths give the same bits."""
    T = _bounds(t0, t1)
    if type(t) is float:
        if not math.isfinite(t):
            raise ValueError("time scaling: t contains NaN or infinity")
        tau = (t - t0) / T
        return min(max(tau, 0.0), 1.0), 0.0 <= tau <= 1.0, T, True
    ta = np.asarray(t, dtype=float)
    if not np.isfinite(ta).all():
        raise ValueError("time scaling: t contains NaN or infinity")
    tau = (ta - t0) / T
    inside = (tau >= 0.0) & (tau <= 1.0)
    return np.clip(tau, 0.0, 1.0), inside, T, ta.ndim == 0


def _finish(s: ScalarOrArray, sd: ScalarOrArray, sdd: ScalarOrArray, inside: ScalarOrArray,
            scalar: bool) -> tuple[ScalarOrArray, ScalarOrArray, ScalarOrArray]:
    if type(inside) is bool:
        return (s, sd, sdd) if inside else (s, 0.0, 0.0)
    sd = np.where(inside, sd, 0.0)
    sdd = np.where(inside, sdd, 0.0)
    if scalar:
        return float(s), float(sd), float(sdd)
    return s, sd, sdd


def cubic(t0: float, t1: float, t: ScalarOrArray) -> tuple[ScalarOrArray, ScalarOrArray, ScalarOrArray]:
    """Eq (1): s = 3 tau^2 - 2 tau^3, s(t0) = 0, s(t1) = 1, sdot(t0) = sdot(t1) = 0.

    Returns (s, ds/dt, d2s/dt2); floats for scalar t, arrays for array t.
    """
    tau, inside, T, scalar = _prepare(t0, t1, t)
    s = tau * tau * (3.0 - 2.0 * tau)
    sd = 6.0 * tau * (1.0 - tau) / T
    sdd = (6.0 - 12.0 * tau) / (T * T)
    return _finish(s, sd, sdd, inside, scalar)


def quintic(t0: float, t1: float, t: ScalarOrArray) -> tuple[ScalarOrArray, ScalarOrArray, ScalarOrArray]:
    """s = 10 tau^3 - 15 tau^4 + 6 tau^5: zero rate and acceleration at both ends.

    Returns (s, ds/dt, d2s/dt2); floats for scalar t, arrays for array t.
    """
    tau, inside, T, scalar = _prepare(t0, t1, t)
    tau2 = tau * tau
    s = tau2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    om = 1.0 - tau
    sd = 30.0 * tau2 * (om * om) / T  # numpy's array ** 2 is this product: the scalar path gets the same bits
    sdd = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / (T * T)
    return _finish(s, sd, sdd, inside, scalar)


SCALINGS: dict[str, Callable[[float, float, ScalarOrArray], tuple]] = {"cubic": cubic, "quintic": quintic}


def get_scaling(name: str) -> Callable[[float, float, ScalarOrArray], tuple]:
    """The time scaling called ``name`` ("cubic" or "quintic"); ValueError for anything else."""
    try:
        return SCALINGS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown time scaling {name!r}; expected one of {sorted(SCALINGS)}") from None
