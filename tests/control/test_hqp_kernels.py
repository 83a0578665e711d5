"""Tests of control._hqp_kernels, the compiled twin of control.hqp's hot path, against the Python reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from control import _hqp_kernels as kernels  # no skip: an install that did not build them must fail here
from control import hqp
from control.hqp import HierarchicalQP

from .test_hqp import _moving_problem, random_hierarchy


def test_kernels_are_built_and_used_by_default() -> None:
    # `pip install -e .` builds them; a checkout without them silently runs the (slower) Python reference
    assert hqp.NATIVE_AVAILABLE, "control/_hqp_kernels.pyx is not built: run `pip install -e .`"
    assert HierarchicalQP().native and not HierarchicalQP(native=False).native


def _matrices(rng: np.random.Generator):
    """Wide, square and tall matrices, of full rank and rank-deficient, C- and Fortran-ordered, and views."""
    for _ in range(60):
        m, r = (int(v) for v in rng.integers(1, 14, 2))
        rank = int(rng.integers(1, min(m, r) + 1))
        M = rng.standard_normal((m, rank)) @ rng.standard_normal((rank, r))
        yield M
        yield np.asfortranarray(M)
        yield np.hstack((M, M))[:, ::2]  # a strided view


def test_rank_revealing_qr_matches_the_reference() -> None:
    rng = np.random.default_rng(3)
    for M in _matrices(rng):
        m, r = M.shape
        scale = float(np.abs(M).max()) * r**0.5
        ref, got = hqp._RRQR(M, 1e-9, 1e-12, True, scale), kernels.RRQR(M, 1e-9, 1e-12, True, scale)
        assert got.rank == ref.rank == np.linalg.matrix_rank(M)
        np.testing.assert_array_equal(got.perm, ref.perm)
        N = got.kernel()
        assert N.shape == (r, r - got.rank)
        np.testing.assert_allclose(N.T @ N, np.eye(r - got.rank), atol=1e-12)
        np.testing.assert_allclose(M @ N, 0.0, atol=1e-10 * (1 + np.abs(M).max()))
        np.testing.assert_allclose(N @ N.T, ref.kernel() @ ref.kernel().T, atol=1e-10)  # the same kernel
        c = rng.standard_normal(m)
        u = got.lstsq(c)
        np.testing.assert_allclose(u, ref.lstsq(c), atol=1e-9 * (1 + np.abs(u).max()))
        np.testing.assert_allclose(u, np.linalg.pinv(M) @ c, atol=1e-7 * (1 + np.abs(u).max()))  # minimum norm
        g = M.T @ rng.standard_normal(m)
        if got.rank == m:
            np.testing.assert_allclose(M.T @ got.multipliers(g), g, atol=1e-9 * (1 + np.abs(g).max()))
        else:
            assert got.multipliers(g) is None
            cl = got.left_null()
            assert np.abs(cl).max() > 0.5
            np.testing.assert_allclose(M.T @ cl, 0.0, atol=1e-8 * (1 + np.abs(M).max() * np.abs(cl).max()))


def test_factor_of_a_tall_full_rank_matrix_is_its_least_squares() -> None:
    rng = np.random.default_rng(5)
    for _ in range(40):
        r = int(rng.integers(1, 10))
        M = rng.standard_normal((r + int(rng.integers(1, 8)), r))
        c = rng.standard_normal(M.shape[0])
        dec = kernels.factor(M, 1e-9, 1e-12, False, 1.0)
        assert isinstance(dec, kernels.TallQR) and dec.rank == r
        np.testing.assert_allclose(dec.lstsq(c), np.linalg.lstsq(M, c, rcond=None)[0], atol=1e-10)
    # a rank-deficient tall matrix falls back to the rank-revealing QR and its minimum-norm solution
    M = rng.standard_normal((9, 2)) @ rng.standard_normal((2, 4))
    dec = kernels.factor(M, 1e-9, 1e-12, False, float(np.abs(M).max()) * 2.0)
    assert isinstance(dec, kernels.RRQR) and dec.rank == 2
    c = rng.standard_normal(9)
    np.testing.assert_allclose(dec.lstsq(c), np.linalg.pinv(M) @ c, atol=1e-9)
    np.testing.assert_array_equal(kernels.lstsq_min_norm(np.zeros((0, 3)), np.zeros(0), 1e-9, 1e-12, 1.0),
                                  np.zeros(3))


def test_kernels_refuse_arrays_that_are_not_float64() -> None:
    with pytest.raises(TypeError, match="2-D float64"):
        kernels.factor(np.ones((3, 2), dtype=np.float32), 1e-9, 1e-12, False, 1.0)
    with pytest.raises(TypeError, match="2-D float64"):
        kernels.RRQR(np.ones(3), 1e-9, 1e-12, True)
    dec = kernels.RRQR(np.eye(3), 1e-9, 1e-12, True)
    with pytest.raises(TypeError, match="1-D float64"):
        dec.lstsq(np.ones((3, 1)))


@settings(max_examples=120, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1))
def test_compiled_and_reference_solvers_reach_the_same_level_costs(seed: int) -> None:
    """Both are exact solvers of eq (4): the same cost at every level (their x may differ where a level leaves
    directions free to rounding, e.g. a rank decision at 1e-9), the same flags, never NaN."""
    levels, n = random_hierarchy(seed)
    x_n, st_n = HierarchicalQP(native=True).solve(levels, n=n)
    x_r, st_r = HierarchicalQP(native=False).solve(levels, n=n)
    assert np.isfinite(x_n).all()
    for p, (a, b) in enumerate(zip(st_n.level_costs, st_r.level_costs)):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-7), f"level {p}: {a} against the reference's {b}"
    assert st_n.ok == st_r.ok


def test_compiled_and_reference_solvers_agree_tick_after_tick() -> None:
    """The warm path (hot start from the previous tick) through changes of the active set: the same x."""
    native, reference = HierarchicalQP(native=True), HierarchicalQP(native=False)
    methods, other_method = set(), 0
    for i in range(150):
        levels = _moving_problem(0.04 * i)
        x_n, st_n = native.solve(levels)
        x_r, st_r = reference.solve(levels)
        np.testing.assert_allclose(x_n, x_r, atol=1e-9, err_msg=f"tick {i}")
        np.testing.assert_allclose(st_n.level_costs, st_r.level_costs, rtol=1e-10, atol=1e-12)
        # a certificate decided at its tolerance may send one of them to piqp, for the same answer
        other_method += [lv.method for lv in st_n.levels] != [lv.method for lv in st_r.levels]
        methods.update(lv.method for lv in st_n.levels)
    assert "hot_start" in methods
    assert other_method <= 3


@pytest.mark.parametrize("order", ["C", "F"])
def test_the_level_loops_product_sums_each_entry_in_order(order: str) -> None:
    """The compiled A B (four rows of A at a time, B read row by row) must give every entry as the plain sum
    sum_l a_il b_lj in order of l, bit for bit: the solver's results may not depend on how it is blocked.
    Rows counts 1..9 cover the blocks and the remainder; zeros and negative zeros in A are skipped or added."""
    rng = np.random.default_rng(11)
    for m in range(1, 10):
        for n, r in ((1, 1), (7, 3), (37, 20)):
            A = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.6)
            A[rng.random((m, n)) < 0.1] = -0.0
            B = np.asarray(rng.normal(size=(n, r)), order=order)
            got = kernels.matmul(A, B)
            ref = np.zeros((m, r))
            for i in range(m):
                for j in range(r):
                    acc = 0.0
                    for l in range(n):
                        acc += float(A[i, l]) * float(B[l, j])
                    ref[i, j] = acc
            assert np.array_equal(got, ref) and not np.signbit(got[got == 0.0]).any(), (m, n, r)
    with pytest.raises(ValueError, match="do not chain"):
        kernels.matmul(np.zeros((2, 3)), np.zeros((2, 3)))
