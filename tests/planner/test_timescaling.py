"""Time scalings (eq 1 and the quintic) against independent formulas, finite differences and Modern Robotics."""

from __future__ import annotations

import math

import modern_robotics as mr
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.timescaling import cubic, get_scaling, quintic

bounds = st.tuples(st.floats(-10.0, 10.0), st.floats(0.1, 10.0))


def poly_coefficients(t0: float, t1: float, order: int) -> np.ndarray:
    """Solve for a0..a_order of s(t) = sum a_k t^k from the boundary conditions (independent of the code)."""
    rows, rhs = [], []

    def deriv_row(t: float, d: int) -> list[float]:
        return [math.perm(k, d) * t ** (k - d) if k >= d else 0.0 for k in range(order + 1)]

    for d in range((order + 1) // 2):
        rows += [deriv_row(t0, d), deriv_row(t1, d)]
        rhs += [0.0, 1.0 if d == 0 else 0.0]
    return np.linalg.solve(np.array(rows), np.array(rhs))


@pytest.mark.parametrize("fn, order", [(cubic, 3), (quintic, 5)])
@settings(max_examples=50, deadline=None)
@given(b=bounds, frac=st.floats(0.0, 1.0))
def test_matches_polynomial_from_boundary_conditions(fn, order, b, frac) -> None:
    t0, T = b
    a = poly_coefficients(0.0, T, order)  # in shifted time u = t - t0
    p = np.polynomial.Polynomial(a)
    u = frac * T
    s, sd, sdd = fn(t0, t0 + T, t0 + u)
    assert s == pytest.approx(p(u), abs=1e-9)
    assert sd == pytest.approx(p.deriv(1)(u), abs=1e-9 / T)
    assert sdd == pytest.approx(p.deriv(2)(u), abs=1e-9 / T ** 2)


@pytest.mark.parametrize("fn, method", [(cubic, mr.CubicTimeScaling), (quintic, mr.QuinticTimeScaling)])
def test_matches_modern_robotics(fn, method) -> None:
    for T in (0.5, 2.0, 7.0):
        for t in np.linspace(0.0, T, 13):
            assert fn(0.0, T, t)[0] == pytest.approx(method(T, t), abs=1e-12)


@pytest.mark.parametrize("fn", [cubic, quintic])
@settings(max_examples=50, deadline=None)
@given(b=bounds, frac=st.floats(0.02, 0.98))
def test_rates_equal_finite_differences(fn, b, frac) -> None:
    t0, T = b
    t = t0 + frac * T
    h = 1e-6 * T
    s_p, sd_p, _ = fn(t0, t0 + T, t + h)
    s_m, sd_m, _ = fn(t0, t0 + T, t - h)
    _, sd, sdd = fn(t0, t0 + T, t)
    assert sd == pytest.approx((s_p - s_m) / (2 * h), rel=1e-5, abs=1e-7 / T)
    assert sdd == pytest.approx((sd_p - sd_m) / (2 * h), rel=1e-5, abs=1e-7 / T ** 2)


@pytest.mark.parametrize("fn", [cubic, quintic])
def test_end_conditions_and_clamping(fn) -> None:
    t0, t1 = 1.0, 3.5
    assert fn(t0, t1, t0)[:2] == (0.0, 0.0)
    s1, sd1, _ = fn(t0, t1, t1)
    assert s1 == pytest.approx(1.0, abs=1e-15) and sd1 == pytest.approx(0.0, abs=1e-15)
    assert fn(t0, t1, 0.0) == (0.0, 0.0, 0.0)
    assert fn(t0, t1, 10.0) == (1.0, 0.0, 0.0)
    s = fn(t0, t1, np.linspace(t0, t1, 101))[0]
    assert np.all(np.diff(s) > 0)  # monotone


def test_quintic_zero_end_accelerations_cubic_not() -> None:
    assert quintic(0.0, 2.0, 0.0)[2] == 0.0 and quintic(0.0, 2.0, 2.0)[2] == pytest.approx(0.0, abs=1e-15)
    assert cubic(0.0, 2.0, 0.0)[2] == pytest.approx(6.0 / 4.0)


@pytest.mark.parametrize("fn", [cubic, quintic])
def test_vectorised_and_scalar(fn) -> None:
    t = np.linspace(-1.0, 4.0, 57)
    s, sd, sdd = fn(0.0, 3.0, t)
    assert s.shape == sd.shape == sdd.shape == t.shape
    for k in range(len(t)):  # a float t runs in scalar arithmetic: the very same bits
        assert (s[k], sd[k], sdd[k]) == fn(0.0, 3.0, float(t[k]))
    assert all(isinstance(x, float) for x in fn(0.0, 3.0, 1.0))
    assert all(isinstance(x, float) for x in fn(0.0, 3.0, np.float64(1.0)))  # a 0-d number gives floats too


@pytest.mark.parametrize("fn", [cubic, quintic])
def test_bad_input_raises(fn) -> None:
    with pytest.raises(ValueError, match="t1 > t0"):
        fn(1.0, 1.0, 0.5)
    with pytest.raises(ValueError, match="t1 > t0"):
        fn(2.0, 1.0, 0.5)
    with pytest.raises(ValueError, match="NaN"):
        fn(0.0, 1.0, float("nan"))
    with pytest.raises(ValueError, match="NaN or infinity"):
        fn(0.0, 1.0, float("inf"))
    with pytest.raises(ValueError, match="NaN or infinity"):
        fn(0.0, 1.0, np.array([0.5, np.inf]))
    with pytest.raises(ValueError, match="finite"):
        fn(float("nan"), 1.0, 0.5)
    with pytest.raises(ValueError, match="bounds must be numbers"):
        fn("0", 1.0, 0.5)
    for t in (0.0, np.array([0.0, 1e-200])):  # rates that would not be numbers: refused, scalar and array alike
        with pytest.raises(ValueError, match="too short"):
            fn(0.0, 1e-200, t)
    with pytest.raises(ValueError, match="too short"):  # 1/T is finite, 1/T^2 is not
        fn(0.0, 1e-155, 3e-156)
    with pytest.raises(ValueError, match="overflows"):  # finite bounds, infinite duration
        fn(-1e308, 1e308, 0.0)
    with pytest.raises(ValueError, match="unknown time scaling"):
        get_scaling("septic")
