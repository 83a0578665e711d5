"""Numeric checks: whether a number read from a file is finite, and whether the float64 arrays of the control
loop are (cheaper than numpy's general check at these sizes)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def finite_number(x: Any) -> bool:
    """Whether ``x`` is an int or a float (not a bool) that is finite as a float: a NaN, an infinity or an
    integer beyond float range (about 1.8e308, which TOML allows) is not."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:  # an integer too large for a float
        return False


def all_finite(x: np.ndarray) -> bool:
    """Whether every entry of the float64 array ``x`` is finite: ``np.isfinite(x).all()``.

    For a vector the test is first x . x, one BLAS call: a NaN or an infinity in x makes it NaN or infinite,
    so a finite x . x proves every entry finite. An infinite x . x can also come from finite entries above
    about 1e154 (overflow, which numpy reports as a RuntimeWarning), so only then, and for other shapes, numpy
    decides entry by entry. The answer is always numpy's; the control loop asks about a dozen vectors a tick,
    where ``np.isfinite(x).all()`` costs several times the dot product.
    """
    if x.ndim == 1 and math.isfinite(x.dot(x)):
        return True
    return bool(np.isfinite(x).all())
