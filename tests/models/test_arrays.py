"""models/arrays.py: the control loop's finiteness check gives numpy's answer."""

from __future__ import annotations

import numpy as np
import pytest

from models import all_finite


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_all_finite_finds_one_bad_entry_anywhere(bad):
    rng = np.random.default_rng(3)
    for n in (1, 2, 37):
        x = rng.normal(size=n)
        assert all_finite(x) is True
        for i in range(n):
            y = x.copy()
            y[i] = bad
            assert all_finite(y) is False


def test_all_finite_agrees_with_numpy_where_the_dot_product_overflows_or_cannot_be_used():
    huge = np.array([1e200, -3e250, 1.0])  # finite, but x . x overflows to inf (numpy warns of that overflow)
    with np.errstate(over="ignore"):
        assert all_finite(huge) is True
        assert all_finite(np.array([1e200, np.nan])) is False
    assert all_finite(np.array([np.inf, -np.inf])) is False  # inf - inf would be NaN in a plain sum
    assert all_finite(np.zeros(0)) is True
    m = np.ones((3, 4))
    assert all_finite(m) is True
    m[2, 1] = np.nan
    assert all_finite(m) is False
    strided = np.arange(10.0)[::3]
    assert all_finite(strided) is True
    assert all_finite(np.array([1.0, np.nan, 2.0, 3.0])[::2]) is True  # the NaN is not in the view
