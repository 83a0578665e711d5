"""Tests of control.hqp: strict priorities of eq (4) against independent solvers, refusals, robustness."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from control.hqp import HierarchicalQP, Level, naive_solve, solve

# ------------------------------------------------------------------------------------------------------------
# Independent references
# ------------------------------------------------------------------------------------------------------------


def level_cost(lev: Level, x: np.ndarray) -> float:
    """Eq (4)'s optimal value of one level at x: ||A x - b||^2 + ||max(0, C x - d)||^2 (slacks eliminated)."""
    c = 0.0
    if lev.A is not None:
        e = lev.A @ x - lev.b
        c += float(e @ e)
    if lev.C is not None:
        w = np.maximum(lev.C @ x - lev.d, 0.0)
        c += float(w @ w)
    return c


def _slsqp_qp(P, q, G, h, Aeq, beq, lb) -> np.ndarray | None:
    """min 1/2 z^T P z + q^T z s.t. G z <= h, Aeq z = beq, z >= lb, by scipy's SLSQP (an active-set SQP)."""
    nv = q.shape[0]
    cons = []
    if G is not None:
        cons.append({"type": "ineq", "fun": lambda z: h - G @ z, "jac": lambda z: -G})
    if Aeq is not None:
        cons.append({"type": "eq", "fun": lambda z: Aeq @ z - beq, "jac": lambda z: Aeq})
    bounds = None if lb is None else [(None if not np.isfinite(v) else v, None) for v in lb]
    res = minimize(lambda z: 0.5 * z @ P @ z + q @ z, np.zeros(nv), jac=lambda z: P @ z + q, method="SLSQP",
                   constraints=cons, bounds=bounds, options={"ftol": 1e-15, "maxiter": 1000})
    if res.success:
        return res.x
    # at ftol 1e-15 SLSQP often ends with "positive directional derivative" once it cannot improve further:
    # keep such an answer only if it is feasible
    z = res.x
    viol = 0.0
    if G is not None:
        viol = max(viol, float((G @ z - h).max() / (1 + np.abs(h).max())))
    if Aeq is not None:
        viol = max(viol, float(np.abs(Aeq @ z - beq).max() / (1 + np.abs(beq).max())))
    if lb is not None:
        viol = max(viol, float((lb - z).max()))
    return z if "directional derivative" in res.message and viol <= 1e-8 else None


def level_optimum(levels: list[Level], p: int, x_hi: np.ndarray, backend: str = "piqp") -> np.ndarray:
    """Solve level p over the full x (no null-space basis, no hot start): one QP in (x, w).

    min ||A_p x - b_p||^2 + ||w||^2  s.t.  C_p x - w <= d_p, w >= 0, and x in the optimal set of every higher
    level j. The objective of level j is strictly convex in (A_j x, w_j), so all its optimal points share
    A_j x and w_j = max(0, C_j x - d_j): its optimal set is {x : A_j x = A_j x_hi, C_j x <= max(d_j, C_j x_hi)} for
    any optimal x_hi. ``backend="piqp"``: qpsolvers + piqp (SLSQP when piqp stalls); ``"slsqp"``: SLSQP only.
    A 1e-10 ||x - x_hi||^2 term makes the QP strictly convex.
    """
    n = x_hi.shape[0]
    lev = levels[p]
    k = lev.k
    nv = n + k
    P = np.zeros((nv, nv))
    q = np.zeros(nv)
    if lev.m:
        P[:n, :n] = 2 * lev.A.T @ lev.A
        q[:n] = -2 * lev.A.T @ lev.b
    P[:n, :n] += 2e-10 * np.eye(n)  # 1e-10 ||x - x_hi||^2: a tie-break that does not bias the cost when x is big
    q[:n] -= 2e-10 * x_hi
    P[n:, n:] = 2 * np.eye(k)
    G_rows, h_rows = [], []
    if k:
        G_rows.append(np.hstack((lev.C, -np.eye(k))))
        h_rows.append(lev.d)
    for hi in levels[:p]:
        if hi.k:
            G_rows.append(np.hstack((hi.C, np.zeros((hi.k, k)))))
            # + 1e-10: rows kept exactly at their achieved value leave no interior for an interior-point method
            h_rows.append(np.maximum(hi.d, hi.C @ x_hi) + 1e-10 * (1 + np.abs(hi.d)))
    G = np.vstack(G_rows) if G_rows else None
    h = np.concatenate(h_rows) if h_rows else None
    Aeq = beq = None
    eqs = [hi.A for hi in levels[:p] if hi.m]
    if eqs:
        # {A_j x = A_j x_hi, j < p} = {E x = E x_hi} with E an orthonormal basis of the stacked rows (an
        # independent set: redundant equalities with rounding errors stall the interior-point method)
        M = np.vstack(eqs)
        _, sv, Vt = np.linalg.svd(M)
        E = Vt[: int(np.count_nonzero(sv > 1e-10 * max(sv[0], np.abs(M).max())))]
        if E.shape[0]:
            Aeq = np.hstack((E, np.zeros((E.shape[0], k))))
            beq = E @ x_hi
    lb = np.concatenate((np.full(n, -np.inf), np.zeros(k))) if k else None
    sol = None
    if backend == "piqp":
        for opts in ({"eps_abs": 1e-9, "eps_rel": 1e-10}, {"eps_abs": 1e-8, "eps_rel": 1e-9},
                     {"eps_abs": 1e-8, "eps_rel": 1e-9, "check_duality_gap": False},
                     {"eps_abs": 1e-7, "eps_rel": 1e-8, "check_duality_gap": False}):
            sol = qpsolvers.solve_qp(P, q, G, h, Aeq, beq, lb=lb, solver="piqp", max_iter=500,
                                     eps_primal_inf=1e-14, eps_dual_inf=1e-14, **opts)
            if sol is not None:
                break
    if sol is None:
        sol = _slsqp_qp(P, q, G, h, Aeq, beq, lb)
    if sol is None and backend == "piqp":
        # last resort on degenerate problems: a firmer 1e-8 ||x||^2 (its effect on the costs is below the
        # tests' tolerances)
        P[:n, :n] += 2e-8 * np.eye(n)
        q[:n] -= 2e-8 * x_hi
        sol = qpsolvers.solve_qp(P, q, G, h, Aeq, beq, lb=lb, solver="piqp", max_iter=500, eps_abs=1e-8,
                                 eps_rel=1e-9, eps_primal_inf=1e-14, eps_dual_inf=1e-14)
    assert sol is not None, "reference QP failed"
    return sol[:n]


def lexicographic_reference(levels: list[Level], n: int, backend: str = "piqp") -> tuple[np.ndarray, list[float]]:
    """Sequential reference: level after level with :func:`level_optimum`; returns (x, optimal cost per level)."""
    x = np.zeros(n)
    opt = []
    for p in range(len(levels)):
        x = level_optimum(levels, p, x, backend)
        opt.append(level_cost(levels[p], x))
    return x, opt


def pinv_nullspace_solution(levels: list[Level], n: int) -> np.ndarray:
    """Classic recursive null-space projection (equality-only hierarchies):

    x_1 = A_1^+ b_1, N_1 = I - A_1^+ A_1;  x_{p+1} = x_p + (A_{p+1} N_p)^+ (b_{p+1} - A_{p+1} x_p),
    N_{p+1} = N_p - (A_{p+1} N_p)^+ (A_{p+1} N_p).
    """
    x = np.zeros(n)
    N = np.eye(n)
    for lev in levels:
        AN = lev.A @ N
        U, s, Vt = np.linalg.svd(AN, full_matrices=False)
        keep = s > 1e-10 * max(1.0, np.abs(lev.A).max())  # singular values of rounding noise are not rank
        ANp = (Vt[keep].T / s[keep]) @ U[:, keep].T
        x = x + ANp @ (lev.b - lev.A @ x)
        N = N - ANp @ AN
    return x


def projected_conditioning(levels: list[Level], n: int) -> float:
    """Smallest ratio sigma_i(A_p N_p) / ||A_p|| over the non-zero singular values, N_p = ker of the tasks above."""
    N = np.eye(n)
    worst = np.inf
    for lev in levels:
        if lev.A is None or N.shape[1] == 0:
            continue
        AN = lev.A @ N
        _, s, Vt = np.linalg.svd(AN)
        scale = np.linalg.norm(lev.A, 2)
        nz = s[s > 1e-12 * scale]
        if nz.size:
            worst = min(worst, float(nz.min() / scale))
        N = N @ Vt[nz.size:].T
    return worst


def random_hierarchy(seed: int, n_range=(3, 10), allow_infeasible=True) -> tuple[list[Level], int]:
    """A random hierarchy: rank-deficient tasks, duplicated and contradictory rows, empty parts."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(*n_range))
    levels = []
    for p in range(int(rng.integers(2, 5))):
        m = int(rng.integers(0, 5))
        k = int(rng.integers(0, 6))
        A = b = C = d = None
        if m:
            rank = int(rng.integers(1, m + 1))
            A = rng.standard_normal((m, rank)) @ rng.standard_normal((rank, n))
            b = rng.standard_normal(m) * 2
        if k:
            C = rng.standard_normal((k, n))
            d = rng.standard_normal(k)
            if allow_infeasible and k >= 2 and rng.random() < 0.3:
                C[1] = -C[0]  # C0 x <= d0 and C0 x >= -d1: infeasible when d0 < -d1
                d[1] = -d[0] - rng.uniform(0.1, 1.0)
            if k >= 3 and rng.random() < 0.3:
                C[2], d[2] = C[0], d[0]  # a duplicated row
        levels.append(Level(A, b, C, d, name=f"L{p}"))
    return levels, n


# ------------------------------------------------------------------------------------------------------------
# Strict priorities
# ------------------------------------------------------------------------------------------------------------


@settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1))
def test_priorities_match_independent_lexicographic_solver(seed: int) -> None:
    levels, n = random_hierarchy(seed)
    # Compare only well-conditioned hierarchies: when a task is nearly dependent on the ones above it, a 1e-10
    # error of the reference at that level moves the lower levels' optima by O(1) (the degenerate ones are
    # covered by the never-NaN test below).
    assume(projected_conditioning(levels, n) > 1e-3)
    x, status = HierarchicalQP().solve(levels, n=n)
    assert np.isfinite(x).all()
    # Inductive check of the strict priorities: level 0 against the reference alone; level p against the
    # reference optimum over the optimal sets of levels < p, which (by the induction) our x realises. Comparing
    # with a purely sequential reference instead would compound its 1e-10 errors through degenerate geometry.
    for p, lev in enumerate(levels):
        try:
            x_ref = level_optimum(levels, p, x)
        except AssertionError:  # the references (piqp, then SLSQP) gave up: ~1 degenerate case in 1000
            assume(False)
        ref = level_cost(lev, x_ref)
        got = level_cost(lev, x)
        tol = 1e-6 * (1.0 + ref)
        # no lower level made this one worse than its optimum, and this one is optimal given the ones above
        assert got <= ref + tol, f"level {p}: cost {got} above the optimum {ref}"
        assert got >= ref - tol, f"level {p}: cost {got} below the reference optimum {ref}: reference wrong?"
    # the status reports the same numbers (residual ||Ax-b||^2 and slack sum at x)
    for lev, ls in zip(levels, status.levels):
        e = lev.A @ x - lev.b if lev.m else np.zeros(0)
        assert ls.residual == pytest.approx(float(e @ e), rel=1e-13, abs=1e-12)
        s = np.maximum(lev.C @ x - lev.d, 0).sum() if lev.k else 0.0
        assert ls.slack == pytest.approx(float(s), rel=1e-13, abs=1e-12)


def test_lower_level_cannot_worsen_higher_one() -> None:
    """Level 1 wants x = (5, -3, 5) against level 0's x0 + x1 = 1 and x0 <= 1: level 0 stays exactly met."""
    levels = [
        Level(A=[[1.0, 1.0, 0.0]], b=[1.0], C=[[1.0, 0.0, 0.0]], d=[1.0], name="top"),
        Level(A=np.eye(3), b=[5.0, -3.0, 5.0], name="low"),
    ]
    x, st_ = HierarchicalQP().solve(levels)
    # on the line x0 + x1 = 1 the closest point would be x0 = 4.5; the bound x0 <= 1 stops it: (1, 0, 5)
    np.testing.assert_allclose(x, [1.0, 0.0, 5.0], atol=1e-7)
    assert st_.relaxed == [False, True]
    assert st_.levels[0].residual < 1e-14 and st_.levels[0].slack < 1e-9


def test_matches_lexicographic_slsqp() -> None:
    """A second reference with another algorithm: the same lexicographic problems solved by scipy's SLSQP."""
    rng = np.random.default_rng(7)
    for trial in range(6):
        n = 5
        levels = [
            Level(A=rng.standard_normal((2, n)), b=rng.standard_normal(2), C=rng.standard_normal((3, n)),
                  d=rng.standard_normal(3) - 1.0),
            Level(A=rng.standard_normal((1, n)), b=rng.standard_normal(1), C=rng.standard_normal((2, n)),
                  d=rng.standard_normal(2)),
            Level(A=np.eye(n), b=rng.standard_normal(n)),
        ]
        x, _ = HierarchicalQP().solve(levels)
        _, opt = lexicographic_reference(levels, n, backend="slsqp")
        for p, lev in enumerate(levels):
            assert level_cost(lev, x) == pytest.approx(opt[p], rel=1e-5, abs=1e-6), (trial, p)


# ------------------------------------------------------------------------------------------------------------
# Equality-only hierarchies: closed form
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(12))
def test_equality_hierarchy_equals_nullspace_projection(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(4, 12))
    levels = []
    for p in range(int(rng.integers(2, 5))):
        m = int(rng.integers(1, 6))
        rank = int(rng.integers(1, m + 1))
        A = rng.standard_normal((m, rank)) @ rng.standard_normal((rank, n))  # often rank-deficient
        levels.append(Level(A, rng.standard_normal(m)))
    x, st_ = HierarchicalQP().solve(levels)
    x_ref = pinv_nullspace_solution(levels, n)
    np.testing.assert_allclose(x, x_ref, atol=1e-9 * (1 + np.abs(x_ref).max()))
    assert all(lv.method in ("closed_form", "skipped") for lv in st_.levels)
    assert st_.piqp_calls == 0


def test_full_rank_top_level_leaves_no_freedom() -> None:
    rng = np.random.default_rng(3)
    A0 = rng.standard_normal((4, 4))
    levels = [Level(A0, rng.standard_normal(4)), Level(np.eye(4), np.ones(4), name="posture"),
              Level(C=np.eye(4), d=-10 * np.ones(4), name="bounds")]
    x, st_ = HierarchicalQP().solve(levels)
    np.testing.assert_allclose(A0 @ x, levels[0].b, atol=1e-10)
    assert [lv.method for lv in st_.levels] == ["closed_form", "skipped", "skipped"]
    assert st_.relaxed == [False, True, True]  # evaluated at x: the early exit still reports their costs
    assert st_.levels[2].slack == pytest.approx(float(np.maximum(x + 10, 0).sum()))


# ------------------------------------------------------------------------------------------------------------
# Infeasible levels, failures, never NaN
# ------------------------------------------------------------------------------------------------------------


def test_infeasible_inequalities_give_best_effort_and_flag() -> None:
    # level 0: x0 <= -1 and x0 >= 1 (impossible): the least-squares compromise of the slacks is x0 = 0, w = (1, 1)
    levels = [
        Level(C=[[1.0, 0.0], [-1.0, 0.0]], d=[-1.0, -1.0], name="impossible"),
        Level(A=[[1.0, 0.0], [0.0, 1.0]], b=[5.0, 3.0], name="target"),
    ]
    x, st_ = HierarchicalQP().solve(levels)
    np.testing.assert_allclose(x, [0.0, 3.0], atol=1e-7)  # x0 kept where level 0 left it, x1 free
    assert st_.relaxed == [True, True]
    assert st_.relaxed_names == ["impossible", "target"]
    assert st_.levels[0].slack == pytest.approx(2.0, abs=1e-6)
    assert st_.ok


def test_lower_inequality_conflicting_with_higher_equality_is_relaxed() -> None:
    levels = [Level(A=[[1.0, 0.0]], b=[1.0], name="eq"), Level(C=[[1.0, 0.0]], d=[0.0], name="ineq"),
              Level(A=[[0.0, 1.0]], b=[2.0], name="last")]
    x, st_ = HierarchicalQP().solve(levels)
    np.testing.assert_allclose(x, [1.0, 2.0], atol=1e-8)
    assert st_.relaxed == [False, True, False]
    assert st_.levels[1].slack == pytest.approx(1.0, abs=1e-7)


def test_piqp_failure_falls_back_and_is_flagged() -> None:
    """With one interior-point iteration allowed piqp cannot finish: no exception, no NaN, flagged."""
    rng = np.random.default_rng(5)
    n = 6
    levels = [
        Level(A=rng.standard_normal((2, n)), b=rng.standard_normal(2)),
        Level(A=np.eye(n), b=10 * rng.standard_normal(n), C=rng.standard_normal((4, n)), d=-np.ones(4)),
    ]
    solver = HierarchicalQP(hot_start=False, polish=False, piqp_settings={"max_iter": 1})
    x, st_ = solver.solve(levels)
    assert np.isfinite(x).all()
    assert not st_.ok
    assert st_.levels[1].failed
    assert "piqp failed" in st_.message
    if st_.levels[1].method == "fallback":  # the level kept the solution of the levels above it
        np.testing.assert_allclose(x, solve(levels[:1], n=n), atol=1e-9)
    np.testing.assert_allclose(levels[0].A @ x, levels[0].b, atol=1e-8)  # level 0 untouched


def test_piqp_failure_below_kept_rows_keeps_the_higher_solution() -> None:
    """Level 1 pushes x to 10 against level 0's x <= 0; piqp stopped after one iteration would cross the kept
    rows, so level 1 falls back to u = 0: x stays where level 0 left it (x <= 0 still holds)."""
    levels = [Level(C=np.eye(4), d=np.zeros(4), name="bounds"), Level(A=np.eye(4), b=10 * np.ones(4), name="push")]
    settings_ = {"hot_start": False, "polish": False, "piqp_settings": {"max_iter": 1}}
    x, st_ = HierarchicalQP(**settings_).solve(levels)
    x0, _ = HierarchicalQP(**settings_).solve(levels[:1])
    assert st_.levels[1].method == "fallback" and not st_.ok
    assert "MAX_ITER" in st_.levels[1].solver_status
    np.testing.assert_array_equal(x, x0)
    assert np.all(x <= 1e-9)


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1), st.sampled_from([1e-6, 1.0, 1e6]))
def test_never_nan_on_degenerate_and_badly_scaled_problems(seed: int, scale: float) -> None:
    rng = np.random.default_rng(seed)
    levels, n = random_hierarchy(seed)
    extra = Level(A=np.zeros((2, n)), b=np.ones(2), C=np.zeros((2, n)), d=-np.ones(2), name="zero rows")
    levels = [Level(None if lv.A is None else scale * lv.A, None if lv.b is None else scale * lv.b,
                    None if lv.C is None else scale * lv.C, None if lv.d is None else scale * lv.d)
              for lv in levels]
    where = int(rng.integers(0, len(levels) + 1))
    levels.insert(where, extra)
    x, st_ = HierarchicalQP().solve(levels)
    assert np.isfinite(x).all()
    assert all(np.isfinite(c) for c in st_.level_costs)
    assert st_.relaxed[where]  # a zero row cannot meet b = 1 nor 0 <= -1


# ------------------------------------------------------------------------------------------------------------
# Warm start and reuse
# ------------------------------------------------------------------------------------------------------------


def _moving_problem(t: float, n: int = 8) -> list[Level]:
    """A slowly varying hierarchy with active inequalities; the last level makes the solution unique."""
    rng = np.random.default_rng(11)
    A0 = rng.standard_normal((3, n))
    C0 = rng.standard_normal((6, n))
    A1 = rng.standard_normal((3, n))
    C1 = rng.standard_normal((3, n))
    s = np.sin(t)
    return [
        Level(A0 + 0.05 * s, rng.standard_normal(3) + 0.3 * np.cos(t), C0,
              0.2 * rng.standard_normal(6) + s * np.cos(np.arange(6) + t)),
        Level(A1, 3 * rng.standard_normal(3) + s, C1, -0.5 + np.cos(2 * t + np.arange(3))),
        Level(np.eye(n), 2 * rng.standard_normal(n) * np.cos(t)),
    ]


def test_warm_started_repeated_solves_equal_cold_solves() -> None:
    warm = HierarchicalQP()
    methods = set()
    active = []
    for i in range(150):
        levels = _moving_problem(0.04 * i)
        x_w, st_w = warm.solve(levels)
        x_c, st_c = HierarchicalQP().solve(levels)
        x_p, _ = HierarchicalQP(hot_start=False, polish=False).solve(levels)
        np.testing.assert_allclose(x_w, x_c, atol=1e-8, err_msg=f"tick {i}")
        np.testing.assert_allclose(x_w, x_p, atol=1e-5, err_msg=f"tick {i}")  # piqp alone, at its accuracy
        np.testing.assert_allclose(st_w.level_costs, st_c.level_costs, rtol=1e-7, atol=1e-9)
        methods.update(lv.method for lv in st_w.levels)
        active.append(tuple(np.flatnonzero(np.concatenate([lv.C @ x_w - lv.d for lv in levels if lv.k]) > -1e-7)))
    assert "hot_start" in methods  # the warm path was exercised...
    assert sum(a != b for a, b in zip(active, active[1:])) >= 5  # ...through changes of the active set


def test_same_problem_twice_gives_same_answer_and_uses_hot_start() -> None:
    levels = _moving_problem(0.3)
    solver = HierarchicalQP()
    x1, st1 = solver.solve(levels)
    x2, st2 = solver.solve(levels)
    np.testing.assert_allclose(x1, x2, atol=1e-10)
    assert st2.piqp_calls == 0
    assert {lv.method for lv in st2.levels} <= {"hot_start", "closed_form"}


def test_empty_trailing_level_keeps_the_solution_across_warm_ticks() -> None:
    """An empty level (or levels below the last non-empty one) must leave x alone, warm or cold."""
    solver = HierarchicalQP()
    for i in range(30):
        levels = _moving_problem(0.05 * i)[:2]
        x_ref, _ = HierarchicalQP().solve(levels)
        x, st_ = solver.solve(levels + [Level()], n=8)
        np.testing.assert_allclose(x, x_ref, atol=1e-9, err_msg=f"tick {i}")
        assert st_.levels[2].method == "skipped"


def test_shape_change_resets_and_still_solves() -> None:
    solver = HierarchicalQP()
    x1, _ = solver.solve(_moving_problem(0.1, n=8))
    x2, _ = solver.solve(_moving_problem(0.1, n=6))
    x3, _ = solver.solve(_moving_problem(0.1, n=8))
    np.testing.assert_allclose(x1, x3, atol=1e-8)
    # the resized problem is solved afresh, not from the 8-variable warm start: a new solver's answer
    np.testing.assert_allclose(x2, HierarchicalQP().solve(_moving_problem(0.1, n=6))[0], atol=1e-8)


def test_naive_baseline_agrees() -> None:
    for i in range(10):
        levels = _moving_problem(0.37 * i)
        np.testing.assert_allclose(naive_solve(levels), solve(levels), atol=1e-5)


def test_solve_functional_wrapper_and_column_vectors() -> None:
    A = np.array([[1.0, 2.0], [3.0, 4.0]])
    b = np.array([[1.0], [2.0]])  # an (m, 1) column is accepted
    x = solve([Level(A, b)])
    np.testing.assert_allclose(A @ x, b[:, 0], atol=1e-12)


# ------------------------------------------------------------------------------------------------------------
# Refusals
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(A=np.ones((3, 4)), b=np.ones(2)), "b has 2 entries but its matrix has 3 rows"),
        (dict(C=np.ones((3, 4)), d=np.ones(4)), "d has 4 entries"),
        (dict(A=np.ones((2, 4)), b=np.ones(2), C=np.ones((1, 3)), d=np.ones(1)), "A has 4 columns but C has 3"),
        (dict(A=np.ones((2, 4))), "A and b must be given together"),
        (dict(d=np.ones(2)), "C and d must be given together"),
        (dict(A=[[1.0, np.nan]], b=[0.0]), "A contains NaN or inf"),
        (dict(A=[[1.0, 0.0]], b=[np.inf]), "b contains NaN or inf"),
        (dict(C=[[1.0, 0.0]], d=[np.nan]), "d contains NaN or inf"),
        (dict(C=[[np.inf, 0.0]], d=[1.0]), "C contains NaN or inf"),
        (dict(A=np.ones((2, 2, 2)), b=np.ones(2)), "A must be 2-D"),
        (dict(A=[["a", "b"]], b=[1.0]), "A is not a numeric matrix"),
    ],
)
def test_bad_level_raises(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Level(**kwargs, name="bad")


def test_bad_hierarchy_raises() -> None:
    with pytest.raises(ValueError, match="no levels"):
        solve([])
    with pytest.raises(ValueError, match="levels disagree on the number of variables"):
        solve([Level(np.eye(3), np.ones(3)), Level(np.eye(2), np.ones(2))])
    with pytest.raises(ValueError, match="not a Level"):
        solve([Level(np.eye(2), np.ones(2)), (np.eye(2), np.ones(2))])
    with pytest.raises(ValueError, match="cannot infer the number of variables"):
        solve([Level()])
    with pytest.raises(ValueError, match="n=3"):
        solve([Level(np.eye(2), np.ones(2))], n=3)
    with pytest.raises(ValueError, match="single Level"):
        solve(Level(np.eye(2), np.ones(2)))
    with pytest.raises(ValueError, match="reg must be"):
        HierarchicalQP(reg=0.0)
    with pytest.raises(ValueError, match="reg must be a number"):
        HierarchicalQP(reg=None)
    with pytest.raises(ValueError, match="stat_tol must be a non-negative"):
        HierarchicalQP(stat_tol=-1e-9)
    # an empty level with n given is fine
    np.testing.assert_allclose(solve([Level()], n=2), [0.0, 0.0])


def test_nnls_without_checks_is_scipys_nnls_bit_for_bit():
    """The certificate's NNLS calls scipy's Lawson-Hanson routine directly (skipping nnls's argument checks);
    it must give what scipy.optimize.nnls gives, for the transposed (Fortran-ordered) matrices it receives."""
    from scipy.optimize import nnls

    from control.hqp import _nnls

    rng = np.random.default_rng(11)
    for _ in range(50):
        E = rng.normal(size=(rng.integers(3, 12), rng.integers(19, 31))).T  # (r, active rows), as in _certify
        g = rng.normal(size=E.shape[0])
        y, rn = _nnls(E, g)
        y_ref, rn_ref = nnls(E, g)
        assert np.array_equal(y, y_ref) and rn == rn_ref
        assert (y >= 0).all()


def _level_workspace(r: int, AZ: np.ndarray, r0: np.ndarray, CZh: np.ndarray, h_hi: np.ndarray):
    """A level's workspace as HierarchicalQP.solve builds it: objective ``A Z u ~ r0``, higher rows
    ``C̄ Z u <= h̄`` whose original rows have unit magnitude, no own inequalities."""
    from control.hqp import _Lv

    L = _Lv(r, 0, CZh.shape[0])
    L.AZ, L.r0 = AZ, r0
    L.CZh, L.h_hi, L.crow = CZh, h_hi, np.ones(CZh.shape[0])
    return L


@pytest.mark.parametrize("native", [False, True])
def test_certificate_gives_no_multiplier_to_rows_that_no_longer_depend_on_u(native: bool) -> None:
    """A higher row whose projection C̄_i Z is rounding noise (here 1e-18 of a unit row) holds for every u.
    u = 0 is not optimal for min ||u - (1, 0)||^2 under it: NNLS alone would balance the gradient with
    nu = 1e18 on that row and certify. The certificate must refuse, and still accept a real active row."""
    solver = HierarchicalQP(native=native)
    u = np.zeros(2)
    dead = _level_workspace(2, np.eye(2), np.array([1.0, 0.0]), np.array([[1e-18, 0.0]]), np.zeros(1))
    assert not solver._certify(dead, u)
    # the same row, not projected away: u = 0 is the optimum, with multiplier 1
    live = _level_workspace(2, np.eye(2), np.array([1.0, 0.0]), np.array([[1.0, 0.0]]), np.zeros(1))
    assert solver._certify(live, u)
    # and its suboptimal neighbour is refused
    assert not solver._certify(live, np.array([-0.5, 0.0]))


@pytest.mark.parametrize("native", [False, True])
@pytest.mark.parametrize("part", ["A", "b", "C", "d"])
def test_stacked_level_with_nan_or_inf_is_refused_by_the_solver(native: bool, part: str) -> None:
    """Level.stacked takes float64 arrays as they are; the solver (compiled or not) must still refuse a NaN or
    an inf in any of them with the constructor's message, and naive_solve too."""
    rng = np.random.default_rng(3)
    arrays = {"A": rng.normal(size=(3, 4)), "b": rng.normal(size=3), "C": rng.normal(size=(2, 4)),
              "d": rng.normal(size=2)}
    top = Level.stacked(A=np.eye(4)[:1], b=np.zeros(1), name="top")
    bad = dict(arrays)
    bad[part] = bad[part].copy()
    bad[part].flat[1] = np.nan if part in ("A", "d") else np.inf
    with pytest.raises(ValueError, match=f"level 'tasks': {part} contains NaN or inf"):
        HierarchicalQP(native=native).solve([top, Level.stacked(**bad, name="tasks")])
    with pytest.raises(ValueError, match=f"level 'tasks': {part} contains NaN or inf"):
        naive_solve([top, Level.stacked(**bad, name="tasks")])
    # the finite level solves as the constructor's does
    x1, _ = HierarchicalQP(native=native).solve([top, Level.stacked(**arrays, name="tasks")])
    x2, _ = HierarchicalQP(native=native).solve([Level(A=np.eye(4)[:1], b=np.zeros(1)), Level(**arrays)])
    np.testing.assert_array_equal(x1, x2)


def test_stacked_level_falls_back_to_the_constructor_for_other_input() -> None:
    """Lists, other dtypes, column vectors and mismatched shapes go through the constructor: converted, or
    refused with its messages."""
    lev = Level.stacked(A=[[1.0, 0.0]], b=np.array([[2.0]]))
    assert lev.finite_checked and lev.A.dtype == np.float64 and lev.b.shape == (1,)
    with pytest.raises(ValueError, match="b has 2 entries but its matrix has 1 rows"):
        Level.stacked(A=np.eye(2)[:1], b=np.zeros(2))
    with pytest.raises(ValueError, match="A has 2 columns but C has 3"):
        Level.stacked(A=np.eye(2), b=np.zeros(2), C=np.zeros((1, 3)), d=np.zeros(1))
    with pytest.raises(ValueError, match="C contains NaN"):
        Level.stacked(C=np.array([[np.nan, 0.0]], dtype=np.float32), d=np.zeros(1))
