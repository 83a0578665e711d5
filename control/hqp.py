"""Strict-priority hierarchical QP, eq (4) of DESIGN.md ("The method", item 2).

A hierarchy is a list of :class:`Level` objects, highest priority first. Level p has an equality part
``A_p x = b_p`` (solved in the least-squares sense) and an inequality part ``C_p x <= d_p`` (relaxed by
slacks ``w_p >= 0``); either may be absent.

With ``x̄*`` the solution so far (``x̄* = 0`` before the first level) and ``Z`` an orthonormal basis of the
null space of all higher equality parts (``Z = I`` before the first level), level p+1 solves eq (4)::

    min_{X=[u; w]}  1/2 X^T Q X + p^T X,     x = x̄* + Z u,
    Q = [Z^T A^T A Z + eps I, 0; 0, I],     p = [Z^T A^T (A x̄* - b); 0],
    s.t.  C Z u - w <= d - C x̄*                 (this level's inequalities, relaxed by w)
          C̄ Z u     <= d̄ - C̄ x̄* + w̄*          (all higher inequalities, kept as they were met)
          w >= 0.

Regularisation: ``eps`` (``reg``, default 1e-9) is a tiny Tikhonov term on ``u`` only, in the QPs given to
piqp: it makes ``Q`` positive definite. The closed forms below compute its ``eps -> 0`` limit (the least-squares
optimum; among several, the one nearest a centre: ``u = 0`` or the previous tick's solution). Either way the
level's cost differs from the exact optimum by O(eps ||u||^2) at most, and directions the level leaves free are
settled by the levels below.

"Kept as they were met" is implemented as ``d̄ + w̄* = max(d̄, C̄ x̄*)`` row by row after every level (see
API-NOTES): the previous solution stays exactly feasible, so ``u = 0`` is always a feasible point of the next
level (a lower level can never be infeasible because of a higher one). After the level, ``x̄* <- x̄* + Z u`` and
``Z <- Z kernel(A Z)``; the kernel comes from a rank-revealing QR (column pivoting, LAPACK dgeqp3) of ``(A Z)^T``
with the rank decided by ``|R_ii| > max(rank_rtol |R_00|, rank_atol, 1e-12 sqrt(n) max|A|)``. The loop stops
early when ``Z`` has no columns left (the remaining levels are ``skipped`` and only evaluated).

How each level's QP is solved (the answer is the optimum of eq (4) either way; only the cost differs):

* a level without any inequality (neither its own nor a higher one): closed form, the minimum-norm
  least-squares ``u = (A Z)^+ (b - A x̄*)``;
* otherwise, with ``hot_start=True``, the *active-set hot start*: a guess of the active set (the previous tick's
  final solution: own rows with ``w > 0``, rows met with equality) turns eq (4) into an equality-constrained
  least squares, solved in closed form (null-space method) nearest the previous solution. Up to 5 such
  candidates are tried, each corrected from the last one like a primal active-set method (add the first row
  crossed, let go of the row with the most negative multiplier, break ties among dependent rows). A candidate
  is accepted only if it passes the KKT conditions of eq (4) (:meth:`HierarchicalQP._certify`: every row
  feasible, ``w = max(0, C x - d)``, a ``nu >= 0`` on the active higher rows with a vanishing gradient of the
  Lagrangian), which certify the global optimum of this convex QP; then the empty active set (the
  unconstrained least squares) is tried the same way;
* otherwise piqp's dense interior-point solver: one ``piqp.DenseSolver`` per level and problem shape, set up
  once, then ``update`` + ``solve`` on preallocated arrays. Its active set is then *polished* by the same closed
  form and certificate (machine-precision answer; piqp's own is kept if the certificate fails). If piqp fails
  (status not solved: "infeasible" can only be numerical here), it retries once with its cost scaling on; if
  that fails too, the level keeps ``u = 0`` (the higher levels' solution) and is flagged ``fallback``; an answer
  piqp left at its iteration limit that keeps the higher levels' rows (to 1e-6 relative) is kept instead,
  flagged ``piqp_inaccurate``.

piqp (an interior-point method) cannot start from a given point, so the warm start across ticks is the reuse of
its allocations plus the active-set hot start above. ``hot_start=False`` gives the plain piqp path (piqp for every
level that involves an inequality).

This module is the statement and the reference implementation of all of the above. The level loop, the
factorisations, the candidates and the certificate also exist compiled, in control/_hqp_kernels.pyx (Cython,
built on install): the same algorithms and LAPACK routines without numpy's per-call overhead, which at these
sizes is most of the cost (``HierarchicalQP(native=True)``, the default when the extension is built). piqp's
levels and their polish stay here and are called back. Both are tested against each other.
"""

from __future__ import annotations

import time
from bisect import bisect_left
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np
import piqp
import qpsolvers
from scipy.linalg import lapack as _lapack
from scipy.optimize import nnls as _nnls_checked

try:  # scipy's Lawson-Hanson routine itself, without scipy.optimize.nnls's argument checks (private: may move)
    from scipy.optimize._nnls import _nnls as _nnls_lh
except ImportError:  # pragma: no cover - another scipy layout
    _nnls_lh = None

try:  # the compiled kernels (control/_hqp_kernels.pyx, built on install); without them the Python reference runs
    from control import _hqp_kernels as _kernels
except ImportError:  # pragma: no cover - a source tree whose extension was not built
    _kernels = None

NATIVE_AVAILABLE = _kernels is not None
"""Whether the compiled kernels of the hot start (control._hqp_kernels) are importable."""

_F64 = np.dtype(np.float64)
_geqp3 = _lapack.dgeqp3
_geqrf = _lapack.dgeqrf
_orgqr = _lapack.dorgqr
_ormqr = _lapack.dormqr
_trtrs = _lapack.dtrtrs

__all__ = [
    "Level",
    "LevelStatus",
    "HQPStatus",
    "HierarchicalQP",
    "solve",
    "naive_solve",
]

_INF = np.inf


# ----------------------------------------------------------------------------------------------------------------
# Input
# ----------------------------------------------------------------------------------------------------------------


def _as_matrix(M: object, what: str) -> np.ndarray:
    """Convert ``M`` to a finite 2-D float64 array or raise ValueError naming ``what``."""
    try:
        arr = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not a numeric matrix: {exc}") from None
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 0)
    if arr.ndim != 2:
        raise ValueError(f"{what} must be 2-D, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} contains NaN or inf")
    return arr


def _as_vector(v: object, rows: int, what: str) -> np.ndarray:
    """Convert ``v`` to a finite 1-D float64 array of length ``rows`` (an (rows, 1) column is accepted)."""
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not a numeric vector: {exc}") from None
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    elif arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"{what} must be 1-D, got shape {arr.shape}")
    if arr.shape[0] != rows:
        raise ValueError(f"{what} has {arr.shape[0]} entries but its matrix has {rows} rows")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} contains NaN or inf")
    return arr


@dataclass
class Level:
    """One priority level: equality part ``A x = b`` (least squares) and inequality part ``C x <= d``.

    Either part may be absent (``None``); ``A`` and ``b`` (``C`` and ``d``) come together. Arrays are converted
    to float64 and checked on construction: wrong shapes, NaN or inf raise ValueError naming the field.
    """

    A: np.ndarray | None = None
    b: np.ndarray | None = None
    C: np.ndarray | None = None
    d: np.ndarray | None = None
    name: str = ""
    # False for a level of :meth:`stacked` whose entries the solver has yet to check for NaN and inf
    finite_checked: bool = field(default=True, init=False, repr=False, compare=False)

    @classmethod
    def stacked(cls, A: np.ndarray | None = None, b: np.ndarray | None = None, C: np.ndarray | None = None,
                d: np.ndarray | None = None, name: str = "") -> "Level":
        """A level from arrays its caller built as the solver takes them (a controller stacking its tasks' rows
        every tick): float64 2-D ``A``, ``C`` and 1-D ``b``, ``d`` with their rows and one column count. Those
        are taken as they are, and their entries are checked for NaN and inf by whatever solves the level
        (:meth:`HierarchicalQP.solve`, in its compiled loop as it reads them; :func:`naive_solve`), with the
        constructor's ValueError. Anything else goes through the constructor's conversions and checks."""
        ok = True  # written out: a controller builds five of these a tick
        if A is not None or b is not None:
            ok = (type(A) is np.ndarray and type(b) is np.ndarray and A.dtype == _F64 and b.dtype == _F64
                  and A.ndim == 2 and b.ndim == 1 and A.shape[0] == b.shape[0])
        if ok and (C is not None or d is not None):
            ok = (type(C) is np.ndarray and type(d) is np.ndarray and C.dtype == _F64 and d.dtype == _F64
                  and C.ndim == 2 and d.ndim == 1 and C.shape[0] == d.shape[0]
                  and (A is None or C.shape[1] == A.shape[1]))
        if not ok:
            return cls(A, b, C, d, name)
        lev = cls.__new__(cls)
        lev.A, lev.b, lev.C, lev.d, lev.name = A, b, C, d, name
        lev.finite_checked = False
        return lev

    def label(self) -> str:
        """How errors name the level: ``level 'name'``, or ``level`` without a name."""
        return f"level {self.name!r}" if self.name else "level"

    def check_finite(self) -> None:
        """Raise the constructor's ValueError if an entry is NaN or inf (a level of :meth:`stacked`)."""
        label = self.label()
        for what, v in (("A", self.A), ("b", self.b), ("C", self.C), ("d", self.d)):
            if v is not None and not np.isfinite(v).all():
                raise ValueError(f"{label}: {what} contains NaN or inf")
        self.finite_checked = True

    def __post_init__(self) -> None:
        label = self.label()
        if (self.A is None) != (self.b is None):
            raise ValueError(f"{label}: A and b must be given together")
        if (self.C is None) != (self.d is None):
            raise ValueError(f"{label}: C and d must be given together")
        n_seen: int | None = None
        if self.A is not None:
            self.A = _as_matrix(self.A, f"{label}: A")
            self.b = _as_vector(self.b, self.A.shape[0], f"{label}: b")
            n_seen = self.A.shape[1]
        if self.C is not None:
            self.C = _as_matrix(self.C, f"{label}: C")
            self.d = _as_vector(self.d, self.C.shape[0], f"{label}: d")
            if n_seen is not None and self.C.shape[1] != n_seen:
                raise ValueError(f"{label}: A has {n_seen} columns but C has {self.C.shape[1]}")
            n_seen = self.C.shape[1]

    @property
    def n(self) -> int | None:
        """Number of variables the level's matrices act on (None when both parts are absent)."""
        if self.A is not None:
            return self.A.shape[1]
        if self.C is not None:
            return self.C.shape[1]
        return None

    @property
    def m(self) -> int:
        """Rows of the equality part."""
        return 0 if self.A is None else self.A.shape[0]

    @property
    def k(self) -> int:
        """Rows of the inequality part."""
        return 0 if self.C is None else self.C.shape[0]


def _check_levels(levels: Iterable[Level], n: int | None, finite: bool = True) -> tuple[list[Level], int]:
    """Validate a hierarchy and return it as a list with its number of variables (``finite``: also the entries
    of :meth:`Level.stacked` levels; the compiled loop checks those itself)."""
    if isinstance(levels, Level):
        raise ValueError("levels must be a sequence of Level, got a single Level")
    try:
        levels = list(levels)
    except TypeError:
        raise ValueError("levels must be a sequence of Level") from None
    if not levels:
        raise ValueError("no levels given")
    for i, lev in enumerate(levels):
        if not isinstance(lev, Level):
            raise ValueError(f"levels[{i}] is a {type(lev).__name__}, not a Level")
        if finite and not lev.finite_checked:
            lev.check_finite()
    ns = {lev.n for lev in levels if lev.n is not None}
    if n is not None:
        if int(n) != n or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        n = int(n)
        ns.add(n)
    if len(ns) > 1:
        detail = ", ".join(f"{lev.name or i}: {lev.n}" for i, lev in enumerate(levels) if lev.n is not None)
        raise ValueError(f"levels disagree on the number of variables ({detail}" + (f", n={n})" if n else ")"))
    if not ns:
        raise ValueError("cannot infer the number of variables: no level has A or C and n is not given")
    n_var = ns.pop()
    if n_var < 1:
        raise ValueError("the levels have zero variables")
    return levels, n_var


# ----------------------------------------------------------------------------------------------------------------
# Status
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class LevelStatus:
    """Outcome of one level, evaluated at the returned x.

    ``residual = ||A x - b||^2``, ``slack = sum_i max(0, (C x - d)_i)``, ``relaxed`` when either exceeds the
    tolerance. ``method`` says how the level's QP was solved: ``closed_form`` (no inequality involved),
    ``hot_start`` (previous tick's active set, KKT-certified), ``piqp`` / ``piqp+polish`` (piqp, then the
    KKT-certified closed form on its active set), ``piqp_inaccurate`` (piqp hit its iteration limit; its answer
    kept the higher levels' rows), ``fallback`` (piqp failed: the level kept the previous levels' solution,
    u = 0) or ``skipped`` (no freedom left).
    """

    name: str
    residual: float
    slack: float
    relaxed: bool
    method: str
    solver_status: str = ""
    iterations: int = 0
    freedom: int = 0

    @property
    def cost(self) -> float:
        """``residual + slack``."""
        return self.residual + self.slack

    @property
    def failed(self) -> bool:
        """piqp stopped inaccurate (``piqp_inaccurate``) or failed (``fallback``) on this level."""
        return self.method in ("fallback", "piqp_inaccurate")


@dataclass
class HQPStatus:
    """Outcome of a hierarchy solve.

    ``ok`` is False when piqp failed or stopped inaccurate on some level (see ``levels[i].method``).
    ``solve_ms`` is the wall time of the whole call; ``piqp_calls`` the number of levels that needed piqp.
    """

    ok: bool
    levels: list[LevelStatus] = field(default_factory=list)
    solve_ms: float = 0.0
    piqp_calls: int = 0

    @property
    def level_costs(self) -> list[float]:
        """Per level ``||A x - b||^2 + sum max(0, C x - d)``."""
        return [lev.cost for lev in self.levels]

    @property
    def residuals(self) -> list[float]:
        """Per level ``||A x - b||^2``."""
        return [lev.residual for lev in self.levels]

    @property
    def slacks(self) -> list[float]:
        """Per level ``sum max(0, C x - d)``."""
        return [lev.slack for lev in self.levels]

    @property
    def relaxed(self) -> list[bool]:
        """Per level: could it not be met (residual or slack above tolerance)?"""
        return [lev.relaxed for lev in self.levels]

    @property
    def relaxed_names(self) -> list[str]:
        """Names of the relaxed levels (``level<i>`` for unnamed ones)."""
        return [lev.name or f"level{i}" for i, lev in enumerate(self.levels) if lev.relaxed]

    @property
    def message(self) -> str:
        """A one-line summary."""
        bad = [f"{lev.name or i} ({lev.method}: {lev.solver_status})" for i, lev in enumerate(self.levels)
               if lev.failed]
        if bad:
            return "piqp failed on " + ", ".join(bad)
        if self.relaxed_names:
            return "relaxed: " + ", ".join(self.relaxed_names)
        return "all levels met"


# ----------------------------------------------------------------------------------------------------------------
# Dense linear algebra (LAPACK through scipy: numpy's SVD/QR wrappers cost 30-90 us each at these sizes)
# ----------------------------------------------------------------------------------------------------------------


_MASKS: dict[int, np.ndarray] = {}


def _strict_upper(k: int) -> np.ndarray:
    """Cached boolean mask of the strictly upper triangle of a k x k matrix."""
    mask = _MASKS.get(k)
    if mask is None:
        mask = _MASKS[k] = np.triu(np.ones((k, k), dtype=bool), 1)
    return mask


class _RRQR:
    """Rank-revealing QR with column pivoting of ``M^T``: ``M^T[:, perm] = Q R`` (LAPACK dgeqp3).

    The rank is the number of ``|R_ii| > max(rtol |R_00|, atol, 1e-12 scale)`` (``scale`` bounds the norm of
    the matrix ``M`` was computed from, so that a product that is rounding noise, e.g. ``A Z`` with the rows of A
    in the span of higher tasks, has rank 0 whatever ``R_00``); then ``Q[:, :rank]`` spans the row space of
    ``M``, ``Q[:, rank:]`` (when ``full``) is an orthonormal basis of ``ker M``, and :meth:`lstsq` returns the
    minimum-norm least-squares solution of ``M u = c`` (``u = Q_1 y``, ``R_1^T y = c[perm]`` in the
    least-squares sense).
    """

    __slots__ = ("Q", "R", "perm", "rank", "m", "r", "full", "qr2")

    def __init__(self, M: np.ndarray, rtol: float, atol: float, full: bool, scale: float = 0.0) -> None:
        m, r = M.shape
        self.m, self.r, self.full, self.qr2 = m, r, full, None
        qr, jpvt, tau, _, info = _geqp3(M.T)
        kk = min(r, m)
        diag = np.abs(qr.diagonal()[:kk])
        if info != 0:
            raise np.linalg.LinAlgError("dgeqp3 failed")
        tol = max(rtol * diag[0] if kk else 0.0, atol, 1e-12 * scale)
        self.rank = int(np.count_nonzero(diag > tol))
        self.perm = jpvt - 1
        self.R = qr[: self.rank]  # upper trapezoidal part only is meaningful (reflectors below)
        if full and r > kk:
            a = np.zeros((r, r), order="F")
            a[:, :kk] = qr[:, :kk]
            self.Q = _orgqr(a, tau)[0]
        elif kk:
            self.Q = _orgqr(qr[:, :kk], tau)[0]
        else:
            self.Q = np.eye(r) if full else np.zeros((r, 0))

    def kernel(self) -> np.ndarray:
        """Orthonormal basis of ker M (r x (r - rank)); only valid when built with ``full=True``."""
        return self.Q[:, self.rank :]

    def left_null(self) -> np.ndarray:
        """A vector c != 0 with ``M^T c = 0`` (M with dependent rows, rank < m).

        With ``M^T[:, perm] = Q [R11 R12]``: ``c[perm] = [-R11^{-1} R12 e_1; e_1]``.
        """
        rho = self.rank
        cp = np.zeros(self.m)
        cp[rho] = 1.0
        if rho:
            cp[:rho] = -_trtrs(self.R[:, :rho], self.R[:, rho], lower=0, trans=0)[0]
        c = np.empty(self.m)
        c[self.perm] = cp
        return c

    def multipliers(self, g: np.ndarray) -> np.ndarray | None:
        """Least-squares ``nu`` of ``M^T nu = g`` when M has full row rank (else None).

        ``M^T[:, perm] = Q R`` gives ``R nu[perm] = Q^T g`` (R square upper triangular).
        """
        if self.rank != self.m or self.m == 0:
            return None
        y = _trtrs(self.R[:, : self.m], self.Q[:, : self.m].T @ g, lower=0, trans=0)[0]
        nu = np.empty(self.m)
        nu[self.perm] = y
        return nu

    def lstsq(self, c: np.ndarray) -> np.ndarray:
        """Minimum-norm least-squares solution of ``M u = c``."""
        rho = self.rank
        if rho == 0:
            return np.zeros(self.r)
        cp = c[self.perm]
        R1 = self.R  # rho x m, upper trapezoidal (rows of R_1)
        if rho == self.m:
            y = _trtrs(R1[:, :rho], cp, lower=0, trans=1)[0]
        else:  # rho < m: least squares min ||R_1^T y - c||, by a QR of R_1^T (m x rho, full column rank)
            if self.qr2 is None:
                R1t = R1.T.copy()
                R1t[:rho][_strict_upper(rho)] = 0.0  # drop the reflectors stored below R's diagonal
                self.qr2 = _geqrf(R1t)[:2]
            qr2, tau2 = self.qr2
            qc = _ormqr("L", "T", qr2, tau2, cp.reshape(-1, 1), max(1, 4 * self.m))[0]
            y = _trtrs(qr2[:rho, :rho], qc[:rho, 0], lower=0, trans=0)[0]
        return self.Q[:, :rho] @ y


class _TallQR:
    """QR with column pivoting of a tall ``M`` (m > r) of full column rank: ``M[:, perm] = Q R``.

    The least-squares solution is ``u[perm] = R^{-1} (Q^T c)_{1..r}`` (unique). Three LAPACK calls instead of the
    five that :class:`_RRQR` needs for a tall matrix; :func:`_factor` falls back to :class:`_RRQR` when the
    rank test (as in :class:`_RRQR`) finds M rank-deficient.
    """

    __slots__ = ("qr", "tau", "perm", "rank", "m", "r", "full")

    def __init__(self, qr: np.ndarray, tau: np.ndarray, jpvt: np.ndarray, m: int, r: int) -> None:
        self.qr, self.tau, self.perm, self.rank, self.m, self.r = qr, tau, jpvt - 1, r, m, r
        self.full = False

    def lstsq(self, c: np.ndarray) -> np.ndarray:
        """Least-squares solution of ``M u = c``."""
        qc = _ormqr("L", "T", self.qr, self.tau, c.reshape(-1, 1), max(1, 4 * self.m))[0]
        y = _trtrs(self.qr[: self.r, : self.r], qc[: self.r, 0], lower=0, trans=0)[0]
        u = np.empty(self.r)
        u[self.perm] = y
        return u


def _factor(M: np.ndarray, rtol: float, atol: float, full: bool, scale: float) -> "_RRQR | _TallQR":
    """Rank-revealing factorisation of M for :meth:`lstsq` (and, with ``full``, :meth:`_RRQR.kernel`)."""
    m, r = M.shape
    if not full and m > r:
        qr, jpvt, tau, _, info = _geqp3(M)
        if info == 0:
            diag = np.abs(qr.diagonal())
            if diag[-1] > max(rtol * diag[0], atol, 1e-12 * scale):
                return _TallQR(qr, tau, jpvt, m, r)
    return _RRQR(M, rtol, atol, full, scale)


def _lstsq_min_norm(M: np.ndarray, c: np.ndarray, rtol: float, atol: float, scale: float) -> np.ndarray:
    """Minimum-norm least-squares solution of ``M u = c`` (an empty M gives u = 0)."""
    if M.shape[0] == 0 or M.shape[1] == 0:
        return np.zeros(M.shape[1])
    return _factor(M, rtol, atol, False, scale).lstsq(c)


# ----------------------------------------------------------------------------------------------------------------
# Solver
# ----------------------------------------------------------------------------------------------------------------

_EMPTY = np.zeros(0, dtype=np.intp)


def _block(idx: np.ndarray, idx_list: list[int], lo: int, hi: int) -> np.ndarray:
    """The entries of the sorted index array ``idx`` (``idx_list``: the same as a list) in [lo, hi), shifted
    by -lo."""
    if not idx_list:
        return _EMPTY
    i0, i1 = bisect_left(idx_list, lo), bisect_left(idx_list, hi)
    return idx[i0:i1] - lo if i1 > i0 else _EMPTY


def _nnls(E: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, float]:
    """Non-negative least squares ``min ||E y - g||, y >= 0`` (scipy's Lawson-Hanson routine, 3 n iterations
    at most, as ``scipy.optimize.nnls``); E and g are finite here."""
    if _nnls_lh is None:
        return _nnls_checked(E, g)
    y, rnorm, info = _nnls_lh(np.ascontiguousarray(E), g, 3 * E.shape[1])
    if info == 3:
        raise RuntimeError("Maximum number of iterations reached.")
    return y, rnorm


_NO_ROWS = np.zeros(0)
_NO_ROWS.flags.writeable = False
_NO_ROW_MATRICES: dict[int, np.ndarray] = {}


def _no_rows(r: int) -> np.ndarray:
    """A read-only (0, r) matrix, one per r: a level without rows of one kind (five levels a tick ask)."""
    out = _NO_ROW_MATRICES.get(r)
    if out is None:
        out = _NO_ROW_MATRICES[r] = np.zeros((0, r))
        out.flags.writeable = False
    return out


class _Lv:
    """One level's data of eq (4) in the coordinates u of ``x = x̄* + Z u``, with cached scales.

    ``AZ = A Z``, ``r0 = b - A x̄*``; own rows ``CZo = C Z``, ``h_own = d - C x̄*``; higher rows ``CZh = C̄ Z``,
    ``h_hi = d̄ + w̄* - C̄ x̄* >= 0``; ``dec`` the rank-revealing QR of ``(A Z)^T``.
    """

    __slots__ = ("r", "k", "K", "AZ", "r0", "_dec", "_dec_args", "full", "CZo", "h_own", "CZh", "h_hi", "_rowh", "_live",
                 "_rowo", "_sc", "_aA", "_aCo", "_aCh", "crow", "_factor")

    def __init__(self, r: int, k: int, K: int, factor=None) -> None:
        self.r, self.k, self.K = r, k, K
        self._factor = factor or _factor  # _factor or its compiled twin
        self.AZ = self.r0 = self._dec = self._dec_args = None
        self.full = False  # whether dec gives the kernel of A Z (every level but the last)
        self.CZo = self.CZh = _no_rows(r)  # until the level's rows are set
        self.h_own = self.h_hi = self.crow = _NO_ROWS  # crow: max_j |C̄_ij| of the higher rows (not projected)
        self._rowh = self._rowo = self._sc = self._live = None
        self._aA = self._aCo = self._aCh = None

    def factor(self, rtol: float, atol: float, full: bool, scale: float) -> None:
        """How :attr:`dec` is computed (:func:`_factor`'s arguments). A level that passes its kernel down
        (``full``) factors now; the last one only when its candidate needs it."""
        self.full = full
        self._dec_args = (rtol, atol, full, scale)
        if full:
            self._dec = self._factor(self.AZ, *self._dec_args)

    @property
    def dec(self) -> "_RRQR | _TallQR":
        """The rank-revealing QR of ``(A Z)^T`` (:func:`_factor`), computed when first needed: the last level
        needs no kernel, and with held rows its candidate does not use it."""
        if self._dec is None:
            self._dec = self._factor(self.AZ, *self._dec_args)
        return self._dec

    def absAZ(self) -> np.ndarray:
        """|A Z| (cached)."""
        if self._aA is None:
            self._aA = np.abs(self.AZ)
        return self._aA

    def absCZo(self) -> np.ndarray:
        """|C Z| of the own rows (cached)."""
        if self._aCo is None:
            self._aCo = np.abs(self.CZo)
        return self._aCo

    def absCZh(self) -> np.ndarray:
        """|C̄ Z| of the higher rows (cached)."""
        if self._aCh is None:
            self._aCh = np.abs(self.CZh)
        return self._aCh

    def rowh(self) -> np.ndarray:
        """max_j |(C̄ Z)_ij| per higher row."""
        if self._rowh is None:
            self._rowh = np.abs(self.CZh).max(axis=1) if self.K else np.zeros(0)
        return self._rowh

    def rowo(self) -> np.ndarray:
        """max_j |(C Z)_ij| per own row."""
        if self._rowo is None:
            self._rowo = np.abs(self.CZo).max(axis=1) if self.k else np.zeros(0)
        return self._rowo

    def live(self) -> np.ndarray:
        """Which higher rows still depend on u: ``max_j |(C̄ Z)_ij| > 1e-12 (1 + max |C̄ Z|)``. The others are
        ``C̄_i Z = 0`` up to the rounding of the product and hold for every u (``h̄ >= 0``). Cached: the
        candidates and every certificate of the level ask."""
        if self._live is None:
            self._live = self.rowh() > 1e-12 * (1.0 + self.chmax())
        return self._live

    def chmax(self) -> float:
        """max |C̄ Z|."""
        if not self.K or not self.r:
            return 0.0
        return max(float(self.CZh.max()), -float(self.CZh.min()))

    def scales(self) -> tuple[float, float]:
        """(s0, s1): ``s0 + s1 ||u||_inf`` bounds the rounding scale of ``grad F(u)`` (see ``_certify``)."""
        if self._sc is None:
            s0, s1 = 1.0, 0.0
            if self.AZ is not None and self.AZ.size:
                a = float(np.abs(self.AZ).max())
                m = self.AZ.shape[0]
                s0 += a * float(np.abs(self.r0).max()) * m
                s1 += a * a * self.r * m
            if self.k:
                c = float(self.rowo().max())
                s0 += c * float(np.abs(self.h_own).max()) * self.k
                s1 += c * c * self.r * self.k
            self._sc = (s0, s1)
        return self._sc



class _Profile:
    """Accumulated wall time per section (only used when profiling is on; "piqp" includes its polish)."""

    SECTIONS = ("validate", "products", "nullspace", "hot_start", "piqp", "bookkeeping")

    def __init__(self) -> None:
        self.seconds = {s: 0.0 for s in self.SECTIONS}
        self.total = 0.0
        self.calls = 0

    def fractions(self) -> dict[str, float]:
        """Share of the total time spent in each section (``other``: the rest of the Python loop)."""
        tot = self.total or 1.0
        out = {s: v / tot for s, v in self.seconds.items()}
        out["other"] = max(0.0, 1.0 - sum(out.values()))
        return out


class _PiqpSlot:
    """A piqp DenseSolver with its preallocated problem arrays for one level shape (r, k, K).

    Variables ``X = [u (r); w (k)]``; ``P = Q`` of eq (4), ``c = p``; ``G = [[C Z, -I], [C̄ Z, 0]]``,
    ``h_u = [d - C x̄*; d̄ + w̄* - C̄ x̄*]``; bounds ``w >= 0``.
    """

    def __init__(self, r: int, k: int, K: int, settings: dict) -> None:
        nx, ng = r + k, k + K
        self.r, self.k, self.K = r, k, K
        self.solver = piqp.DenseSolver()
        for key, val in settings.items():
            setattr(self.solver.settings, key, val)
        self.P = np.zeros((nx, nx), order="F")
        self.P[r:, r:] = np.eye(k)
        self.c = np.zeros(nx)
        self.G = np.zeros((ng, nx), order="F")
        self.G[:k, r:] = -np.eye(k)
        self.h_l = np.full(ng, -_INF)
        self.h_u = np.zeros(ng)
        self.x_l = np.full(nx, -_INF)
        self.x_l[r:] = 0.0
        self.x_u = np.full(nx, _INF)
        self.ready = False

    def solve(self) -> tuple[object, np.ndarray, np.ndarray]:
        """Set up (first call) or update, then solve; returns (status, X, multipliers of the G rows)."""
        s = self.solver
        has_bounds = self.k > 0
        if not self.ready:
            s.setup(
                self.P, self.c, None, None, self.G, self.h_l, self.h_u,
                self.x_l if has_bounds else None, self.x_u if has_bounds else None,
            )
            self.ready = True
        else:
            s.update(P=self.P, c=self.c, G=self.G, h_u=self.h_u)
        status = s.solve()
        res = s.result
        return status, np.array(res.x), np.array(res.z_u)


class HierarchicalQP:
    """Reusable strict-priority solver of eq (4) (see the module docstring for the maths).

    Keep one instance per controller: it keeps a piqp DenseSolver per level and shape (set up once, then
    updated), and the previous tick's solution and active rows for the active-set hot start.

    Parameters
    ----------
    reg: the ``eps`` of ``Q = [Z^T A^T A Z + eps I, 0; 0, I]`` (Tikhonov term on u) in the piqp problems; the
        closed forms compute its ``eps -> 0`` limit (minimum-norm least squares).
    rank_rtol, rank_atol: pivots of the rank-revealing QR of ``(A Z)^T`` above
        ``max(rank_rtol |R_00|, rank_atol, 1e-12 sqrt(n) max|A|)`` count towards the rank; the rest spans the
        kernel passed down.
    relax_tol: a level is flagged relaxed when ``||A x - b||^2`` or ``sum max(0, C x - d)`` exceeds it.
    hot_start: try the previous tick's active set (then the empty one) in closed form before calling piqp;
        False: piqp for every level that involves an inequality (closed form only for the others).
    polish: after a piqp solve, re-solve with piqp's active set in closed form (kept if KKT-certified).
    feas_tol, stat_tol: tolerances of the KKT certificate, relative to rounding bounds of the quantities
        tested (primal feasibility of the higher rows, stationarity); see ``_certify``.
    piqp_settings: overrides for ``piqp.DenseSolver().settings`` (e.g. ``{"eps_abs": 1e-8}``).
    profile: accumulate time per section in ``self.profile`` (costs a few microseconds per solve).
    native: run the level loop, the factorisations, the hot start's candidates and the certificate in the
        compiled kernels (control._hqp_kernels: the same algorithms without numpy's per-call overhead, equal to
        the Python reference up to rounding); False, or kernels that were not built, runs the Python reference.
        With ``profile`` the sections are timed in the Python loop (which still calls the compiled kernels).
    """

    def __init__(
        self,
        reg: float = 1e-9,
        rank_rtol: float = 1e-9,
        rank_atol: float = 1e-12,
        relax_tol: float = 1e-6,
        hot_start: bool = True,
        polish: bool = True,
        feas_tol: float = 1e-9,
        stat_tol: float = 1e-10,
        piqp_settings: dict | None = None,
        profile: bool = False,
        native: bool = True,
    ) -> None:
        for nm, val in (("reg", reg), ("rank_rtol", rank_rtol), ("rank_atol", rank_atol), ("relax_tol", relax_tol),
                        ("feas_tol", feas_tol), ("stat_tol", stat_tol)):
            if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)):
                raise ValueError(f"{nm} must be a number, got {val!r}")
            if not (val >= 0 and np.isfinite(val)) or (nm == "reg" and val == 0):
                raise ValueError(f"{nm} must be a {'positive' if nm == 'reg' else 'non-negative'} finite number, "
                                 f"got {val!r}")
        self.reg = float(reg)
        self.rank_rtol = float(rank_rtol)
        self.rank_atol = float(rank_atol)
        self.relax_tol = float(relax_tol)
        self.hot_start = bool(hot_start)
        self.polish = bool(polish)
        self.feas_tol = float(feas_tol)
        self.stat_tol = float(stat_tol)
        # Every QP of eq (4) is feasible (u = 0, w = max(0, -h)) and bounded (eps > 0, Q_ww = I): piqp's
        # infeasibility tests (default thresholds 1e-4) can only misfire, on the near-flat directions of a
        # rank-deficient level, so they are set out of reach.
        self.piqp_settings = {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-9, "max_iter": 40,
                              "eps_primal_inf": 1e-14, "eps_dual_inf": 1e-14}
        if piqp_settings:
            self.piqp_settings.update(piqp_settings)
        self.profile: _Profile | None = _Profile() if profile else None
        self.native = bool(native) and _kernels is not None
        self._factor = _kernels.factor if self.native else _factor
        self._slots: list[dict[tuple, _PiqpSlot]] = []
        self._key: tuple | None = None
        self._eye: dict[int, np.ndarray] = {}
        self._prev_x: np.ndarray | None = None  # last tick's x (same problem shape)
        self._prev_g: np.ndarray | None = None  # last tick's C x - d, all inequality rows
        self.last_x: np.ndarray | None = None

    # -- public -----------------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget all remembered state (piqp instances, previous solution)."""
        self._slots = []
        self._key = None
        self._prev_x = None
        self._prev_g = None
        self.last_x = None

    def solve(self, levels: Sequence[Level], n: int | None = None) -> tuple[np.ndarray, HQPStatus]:
        """Solve the hierarchy (first level = highest priority); returns ``(x, status)``.

        Raises ValueError on bad input; never raises for infeasible levels (they are relaxed and flagged) and
        never returns NaN.
        """
        prof = self.profile
        t_start = time.perf_counter()
        compiled = self.native and prof is None  # the compiled loop checks the entries of stacked levels itself
        levels, n = _check_levels(levels, n, finite=not compiled)
        ms = [lev.m for lev in levels]
        ks = [lev.k for lev in levels]
        key = (n, *ms, *ks)
        if key != self._key:
            self._slots = [{} for _ in levels]
            self._key = key
            self._prev_x = None
            self._prev_g = None
        if compiled:  # the same loop, compiled (control/_hqp_kernels.pyx)
            x, statuses, ok, piqp_calls = _kernels.solve_levels(self, levels, n, ms, ks)
            return x, HQPStatus(ok, statuses, (time.perf_counter() - t_start) * 1e3, piqp_calls)
        if prof is not None:
            t_mark = time.perf_counter()
            prof.seconds["validate"] += t_mark - t_start

        # All inequality rows stacked in priority order; the block of level p is rows [off[p], off[p+1]).
        off = [0]
        for k in ks:
            off.append(off[-1] + k)
        K_tot = off[-1]
        if K_tot:
            C_blocks = [lev.C for lev in levels if lev.k]
            C_all = C_blocks[0] if len(C_blocks) == 1 else np.vstack(C_blocks)
            d_all = np.concatenate([lev.d for lev in levels if lev.k])
        else:
            C_all = np.zeros((0, n))
            d_all = np.zeros(0)
        d_eff = np.empty(K_tot)  # d̄ + w̄* = max(d̄, C̄ x̄*) for the rows of the levels already solved
        crow_all = np.abs(C_all).max(axis=1) if K_tot else d_all
        last_p = max([p for p in range(len(levels)) if ms[p] or ks[p]], default=-1)
        prev_x = self._prev_x if self.hot_start else None
        if prev_x is not None:
            # rows of the previous solution: violated (w > 0) and met with equality, as index arrays
            prev_g = self._prev_g
            cls_tol = 1e-6 * (1.0 + np.abs(d_all))
            above = prev_g > cls_tol
            near = prev_g >= -cls_tol
            viol_all = np.flatnonzero(above)
            near_all = np.flatnonzero(near)
            eqo_all = np.flatnonzero(near & ~above)  # near and not violated (the violated rows are near too)
            viol_list, near_list, eqo_list = viol_all.tolist(), near_all.tolist(), eqo_all.tolist()

        x = np.zeros(n)
        Z = self._identity(n)
        z_eye = True
        statuses: list[LevelStatus] = []
        ok = True
        piqp_calls = 0
        for p, lev in enumerate(levels):
            r = Z.shape[1]
            name = lev.name
            if r == 0 or p > last_p:  # no freedom left, or only empty levels below: u = 0
                statuses.append(LevelStatus(name, 0.0, 0.0, False, "skipped", freedom=r))
                continue
            if not (ms[p] or ks[p]):  # an empty level: any u is optimal, u = 0 keeps x
                statuses.append(LevelStatus(name, 0.0, 0.0, False, "closed_form", freedom=r))
                continue
            if prof is not None:
                t0 = time.perf_counter()
            K, k, m = off[p], ks[p], ms[p]
            # products: A Z, b - A x̄*, C Z and the right-hand sides of eq (4)
            L = _Lv(r, k, K, self._factor)
            if m:
                L.AZ = lev.A if z_eye else lev.A @ Z
                L.r0 = lev.b - lev.A @ x
            if K + k:
                Crows = C_all[: K + k]
                CZ = Crows if z_eye else Crows @ Z
                Cx = Crows @ x
                L.CZh = CZ[:K]
                L.h_hi = d_eff[:K] - Cx[:K]  # >= 0 exactly: d_eff = max(d, C x̄*) with the same C x̄*
                L.crow = crow_all[:K]
                L.CZo = CZ[K:]
                L.h_own = lev.d - Cx[K:] if k else Cx[:0]
            if prof is not None:
                t1 = time.perf_counter()
                prof.seconds["products"] += t1 - t0
            # rank-revealing QR of (A Z)^T: rank, kernel and the minimum-norm least-squares solution
            if m:
                L.factor(self.rank_rtol, self.rank_atol, p < last_p, float(np.abs(lev.A).max()) * n**0.5)
            if prof is not None:
                t2 = time.perf_counter()
                prof.seconds["nullspace"] += t2 - t1

            method, sstat, iters = "closed_form", "", 0
            if K + k == 0:
                u = L.dec.lstsq(L.r0) if m else np.zeros(r)
            else:
                u = None
                if prev_x is not None:
                    # hot start: the previous solution's active rows, centred on the previous solution
                    dx = prev_x - x
                    u_c = dx if z_eye else Z.T @ dx
                    viol = _block(viol_all, viol_list, K, K + k)
                    eq_o = _block(eqo_all, eqo_list, K, K + k)
                    eq_h = _block(near_all, near_list, 0, K)
                    u = self._refine(L, viol, eq_o, eq_h, u_c, 5)
                    if u is not None:
                        method = "hot_start"
                if u is None and self.hot_start:
                    # the unconstrained minimum-norm least-squares solution, if it is feasible
                    u = L.dec.lstsq(L.r0) if m else np.zeros(r)
                    if not self._certify(L, u):
                        u = None
                if prof is not None:
                    t3 = time.perf_counter()
                    prof.seconds["hot_start"] += t3 - t2
                if u is None:
                    u, method, sstat, iters, good = self._piqp_polished(p, L, d_eff[:K])
                    piqp_calls += 1
                    ok = ok and good
                    if prof is not None:
                        prof.seconds["piqp"] += time.perf_counter() - t3

            if prof is not None:
                t5 = time.perf_counter()
            x = x + (u if z_eye else Z @ u)
            if K + k:
                Cx_new = Crows @ x
                np.maximum(d_eff[:K], Cx_new[:K], out=d_eff[:K])
                if k:
                    np.maximum(lev.d, Cx_new[K:], out=d_eff[K : K + k])
            if prof is not None:
                t6 = time.perf_counter()
                prof.seconds["bookkeeping"] += t6 - t5
            if m and p < last_p and L.dec.rank:
                Z = L.dec.kernel() if z_eye else Z @ L.dec.kernel()
                z_eye = False
            if prof is not None:
                prof.seconds["nullspace"] += time.perf_counter() - t6
            statuses.append(LevelStatus(name, 0.0, 0.0, False, method, sstat, iters, freedom=r))

        if prof is not None:
            t7 = time.perf_counter()
        if not np.isfinite(x).all():  # cannot happen (every step is checked), but never hand out NaN
            x = np.zeros(n) if self.last_x is None or self.last_x.shape != (n,) else self.last_x.copy()
            ok = False
        g_all = C_all @ x - d_all
        tol = self.relax_tol
        for p, (lev, st) in enumerate(zip(levels, statuses)):
            if ms[p]:
                e = lev.A @ x - lev.b
                st.residual = float(e @ e)
            if ks[p]:
                gp = g_all[off[p] : off[p + 1]]
                st.slack = float(gp[gp > 0.0].sum())
            st.relaxed = st.residual > tol or st.slack > tol
        self.last_x = x
        self._prev_x = x
        self._prev_g = g_all
        t_end = time.perf_counter()
        if prof is not None:
            prof.seconds["bookkeeping"] += t_end - t7
            prof.total += t_end - t_start
            prof.calls += 1
        return x, HQPStatus(ok, statuses, (t_end - t_start) * 1e3, piqp_calls)

    # -- internals -------------------------------------------------------------------------------------------

    def _identity(self, n: int) -> np.ndarray:
        eye = self._eye.get(n)
        if eye is None:
            eye = self._eye[n] = np.eye(n)
        return eye

    def _candidate(
        self, L: "_Lv", viol: np.ndarray, eq_o: np.ndarray, eq_h: np.ndarray, u_c: np.ndarray
    ) -> tuple[np.ndarray | None, _RRQR | None]:
        """Closed-form solution of eq (4) for a guessed active set, centred on ``u_c``; (None, _) if inconsistent.

        Guess: own rows ``viol`` have ``w > 0`` (so ``w_j = C_j Z u - h_j`` joins the least-squares objective),
        own rows ``eq_o`` and higher rows ``eq_h`` hold with equality (``E u = f``), the other rows are inactive.
        Returns the least-squares optimum ``min ||M u - t||^2`` (``M = [A Z; C_viol Z]``, ``t = [b - A x̄*; h_viol]``)
        over ``E u = f`` that is closest to ``u_c``: ``u = u_p + N y`` with ``u_p = u_c + E^+ (f - E u_c)``,
        ``N`` an orthonormal basis of ``ker E`` and ``y`` the minimum-norm solution of ``M N y = t - M u_p``.
        Whether it is the optimum is decided by :meth:`_certify`. Also returns the factorisation of E (rows:
        ``eq_o`` then the kept ``eq_h``) for the multipliers, or None when no row is held.
        """
        if self.native:
            return _kernels.candidate(L, viol, eq_o, eq_h, u_c, self.rank_rtol, self.rank_atol)
        rt, at, r = self.rank_rtol, self.rank_atol, L.r
        AZ = L.AZ
        if viol.size:
            Mv, tv = L.CZo[viol], L.h_own[viol]
            if AZ is not None:
                M, t = np.vstack((AZ, Mv)), np.concatenate((L.r0, tv))
            else:
                M, t = Mv, tv
        else:
            M, t = AZ, L.r0
        if eq_o.size or eq_h.size:
            if eq_h.size and eq_o.size:
                E = np.vstack((L.CZo[eq_o], L.CZh[eq_h]))
                f = np.concatenate((L.h_own[eq_o], L.h_hi[eq_h]))
            elif eq_h.size:
                E, f = L.CZh[eq_h], L.h_hi[eq_h]
            else:
                E, f = L.CZo[eq_o], L.h_own[eq_o]
            emax = float(np.abs(E).max())
            if not viol.size and AZ is not None and L.full:
                # Fast path: the held rows met inside the least-squares optimal set u_0 + ker(A Z) (the usual case
                # where the rows only pin directions the task leaves free). Then grad F = 0 there, so the
                # certificate needs no multiplier; ker(A Z) is the next level's basis, already computed.
                u0 = u_c + L.dec.lstsq(L.r0 - AZ @ u_c)
                K = L.dec.kernel()
                if K.shape[1]:
                    z = _lstsq_min_norm(E @ K, f - E @ u0, max(rt, 1e-8), at, emax * r**0.5)
                    u = u0 + K @ z
                    if np.abs(E @ u - f).max() <= 1e-9 * (1.0 + np.abs(f).max() + emax * np.abs(u).max()):
                        return u, None
            de = _RRQR(E, max(rt, 1e-8), at, True, emax * r**0.5)
            u_p = u_c + de.lstsq(f - E @ u_c)
            if de.rank < E.shape[0] and (
                np.abs(E @ u_p - f).max() > 1e-9 * (1.0 + np.abs(f).max() + emax * np.abs(u_p).max())
            ):
                return None, de  # the guessed active rows are dependent and inconsistent
            if M is None:
                return u_p, de
            N = de.kernel()
            if N.shape[1] == 0:
                return u_p, de
            return u_p + N @ _lstsq_min_norm(M @ N, t - M @ u_p, rt, at, float(np.abs(M).max()) * r**0.5), de
        if M is None:
            return u_c, None
        if not viol.size:
            return u_c + L.dec.lstsq(L.r0 - AZ @ u_c), None
        return u_c + _lstsq_min_norm(M, t - M @ u_c, rt, at, float(np.abs(M).max()) * r**0.5), None

    def _certify(self, L: "_Lv", u: np.ndarray, de: "_RRQR | None" = None, n_own: int = 0,
                 eq_h: np.ndarray = _EMPTY) -> bool:
        """KKT certificate that ``u`` solves eq (4) (without the ``eps`` term), up to rounding.

        Eliminating the slacks, eq (4) is ``min F(u) = 1/2||A Z u - r||^2 + 1/2||max(0, C Z u - h)||^2`` subject
        to ``C̄ Z u <= h̄``, with F convex and C^1. ``u`` is a global optimum iff it is feasible and some
        ``nu >= 0`` on the active higher rows gives ``grad F(u) + (C̄ Z)_act^T nu = 0``: first tried with the
        least-squares multipliers of the rows the candidate held (``de``: their factorisation, own rows first,
        whose multipliers must vanish), then by NNLS over all active higher rows. A row counts as active only if it
        still depends on u (:meth:`_Lv.live`): one with ``C̄_i Z = 0`` up to rounding holds for every u, and NNLS
        would otherwise meet stationarity with a multiplier ~ 1/|C̄_i Z| on it (seen: 6.6e18, on a level left
        8.8x above its optimum), which the test below, relative to ``|C̄ Z|^T nu``, cannot tell from a true one.

        Tolerances are multiples of the rounding bounds of the quantities tested: a higher row is feasible when
        ``(C̄ Z u - h̄)_i <= feas_tol (|h̄_i| + |C̄_i Z| |u|) + 1e-12 max|C̄_i| (1 + |u|)``; the Lagrangian gradient must be below
        ``stat_tol max(|A Z|^T (|A Z| |u| + |r|) + |C Z|_+^T (|C Z|_+ |u| + |h|_+) + |C̄ Z|_act^T nu)`` (``_+``: the
        violated own rows), i.e. about 1e6 ulps of the terms that cancel in it (stat_tol = 1e-10).
        """
        if self.native:
            return _kernels.certify(L, u, de, n_own, eq_h, self.feas_tol, self.stat_tol)
        if not np.isfinite(u).all():
            return False
        au = np.abs(u)
        if L.AZ is not None:
            grad = L.AZ.T @ (L.AZ @ u - L.r0)
            aA = L.absAZ()
            scale = aA.T @ (aA @ au + np.abs(L.r0))
        else:
            grad = np.zeros(L.r)
            scale = np.zeros(L.r)
        if L.k:
            w = L.CZo @ u - L.h_own
            pos = w > 0.0
            if pos.any():
                grad += L.CZo[pos].T @ w[pos]
                aC = L.absCZo()[pos]
                scale += aC.T @ (aC @ au + np.abs(L.h_own[pos]))
        if L.K:
            aH = L.absCZh()
            g = L.CZh @ u - L.h_hi
            # + the rounding of C̄ Z itself (~ulps of |C̄|): rows with C̄ Z = 0 up to rounding hold (h̄ >= 0)
            tol = self.feas_tol * (L.h_hi + aH @ au) + 1e-12 * L.crow * (1.0 + float(au.max()))
            if (g > tol).any():
                return False
            # active: at the bound within the tolerance, and still depending on u (rows with C̄ Z = 0 up to rounding
            # hold for every u and get no multiplier: NNLS would meet stationarity with nu ~ 1/|C̄ Z| on them)
            act = (g >= -tol) & L.live()
            if de is not None and eq_h.size:
                nu = de.multipliers(-grad)
                if nu is not None:
                    nu_h = np.maximum(nu[n_own:], 0.0)
                    res = grad + L.CZh[eq_h].T @ nu_h
                    bound = self.stat_tol * float((scale + aH[eq_h].T @ nu_h).max())
                    if float(np.abs(res).max()) <= bound and act[eq_h].all():
                        return True
            if act.any():
                Et = L.CZh[act].T
                nu, _ = _nnls(Et, -grad)
                grad = grad + Et @ nu
                scale = scale + aH[act].T @ nu
        return bool(np.abs(grad).max() <= self.stat_tol * float(scale.max())) if grad.size else True

    def _piqp_polished(self, p: int, L: "_Lv", d_hi: np.ndarray) -> tuple[np.ndarray, str, str, int, bool]:
        """piqp on level p (:meth:`_piqp_level`), then its polish (:meth:`_polish`, when on and piqp did not fail);
        returns (u, method, solver status, iterations, success)."""
        X, z_u, method, sstat, iters, good = self._piqp_level(p, L, d_hi)
        u = X[: L.r]
        if method != "fallback" and self.polish:
            up = self._polish(L, u, z_u)
            if up is not None:  # certified optimal, whatever piqp's accuracy was
                u, method, good = up, "piqp+polish", True
        return u, method, sstat, iters, good

    def _polish(self, L: "_Lv", u: np.ndarray, z_u: np.ndarray) -> np.ndarray | None:
        """Re-solve with piqp's active set in closed form, centred on piqp's ``u``; None unless certified.

        Own rows with a positive multiplier are the violated ones (their multiplier equals w > 0); higher rows
        with a positive multiplier, or met with equality, are held as equalities. Rows the candidate still
        violates are added to the equalities, at most twice.
        """
        k = L.k
        z_thr = 1e-6 * max(1.0, float(z_u.max()) if z_u.size else 0.0)
        viol = np.flatnonzero(z_u[:k] > z_thr)
        if k:
            g_o = L.CZo @ u - L.h_own
            eq_o = np.flatnonzero((np.abs(g_o) <= 1e-9 * (1.0 + np.abs(L.h_own))) & (z_u[:k] <= z_thr))
        else:
            eq_o = viol
        if L.K:
            g_h = L.CZh @ u - L.h_hi
            eq_h = np.flatnonzero((z_u[k:] > z_thr) | (g_h >= -1e-9 * (1.0 + L.h_hi)))
        else:
            eq_h = _EMPTY
        return self._refine(L, viol, eq_o, eq_h, u, 4)

    def _grad(self, L: "_Lv", u: np.ndarray) -> np.ndarray:
        """``grad F(u) = (A Z)^T (A Z u - r) + (C Z)^T max(0, C Z u - h)`` (see :meth:`_certify`)."""
        grad = L.AZ.T @ (L.AZ @ u - L.r0) if L.AZ is not None else np.zeros(L.r)
        if L.k:
            w = L.CZo @ u - L.h_own
            if (w > 0.0).any():
                grad += L.CZo.T @ np.maximum(w, 0.0)
        return grad

    def _refine(
        self, L: "_Lv", viol: np.ndarray, eq_o: np.ndarray, eq_h: np.ndarray, u_c: np.ndarray, tries: int
    ) -> np.ndarray | None:
        """Candidate + certificate, then (at most ``tries`` candidates in all) a corrected guess.

        The corrections are those of a primal active-set method, one row at a time: of held rows that are
        linearly dependent and inconsistent, one that the others keep strictly satisfied is let go; an
        infeasible candidate adds the first row it crosses on the segment from the last feasible candidate (or
        its most violated row); a feasible
        one lets go of the held row with the most negative multiplier (``E^T nu = -grad F``), or gives a slack
        to an own row held at its bound with ``nu > 0``. After the first candidate the centre moves to the last
        feasible candidate. Whatever the guesses, only a candidate that passes :meth:`_certify` is returned, so
        this decides how often piqp is needed, not the answer.
        """
        if self.native:
            return _kernels.refine(self, L, viol, eq_o, eq_h, u_c, tries)
        if eq_h.size:  # rows that no longer depend on u (C̄ Z = 0) hold trivially: never hold them as equalities
            eq_h = eq_h[L.live()[eq_h]]
        u_feas = None
        centre = u_c
        for _ in range(tries):
            u, de = self._candidate(L, viol, eq_o, eq_h, centre)
            if u is None:
                held = self._drop_dependent(L, de, eq_o, eq_h)
                if held is None:
                    return None
                eq_o, eq_h = held
                continue
            if self._certify(L, u, de, eq_o.size, eq_h):
                return u
            guess = self._next_guess(L, u, de, viol, eq_o, eq_h, u_feas, centre)
            if guess is None:
                return None
            viol, eq_o, eq_h, u_feas, centre = guess
        return None

    def _drop_dependent(
        self, L: "_Lv", de: "_RRQR", eq_o: np.ndarray, eq_h: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Held rows that are dependent and disagree (``de``: their factorisation): with ``c^T E = 0`` not all of
        them can be tight, and letting go of a row j with ``sign(c_j) = sign(c^T f)`` leaves it strictly
        satisfied, so it is not re-added. Returns the held rows without it (None if there is no such row)."""
        no = eq_o.size
        c = de.left_null()
        f = np.concatenate((L.h_own[eq_o], L.h_hi[eq_h]))
        sgn = 1.0 if c @ f > 0 else -1.0
        score = np.where(sgn * c > 1e-12 * np.abs(c).max(), np.abs(c), -1.0)
        j = int(np.argmax(score))
        if score[j] < 0:
            return None
        if j < no:
            return np.delete(eq_o, j), eq_h
        return eq_o, np.delete(eq_h, j - no)

    def _next_guess(
        self, L: "_Lv", u: np.ndarray, de: "_RRQR | None", viol: np.ndarray, eq_o: np.ndarray, eq_h: np.ndarray,
        u_feas: np.ndarray | None, centre: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray] | None:
        """The corrected guess after an uncertified candidate ``u`` centred on ``centre``, ``u_feas`` the last
        feasible candidate (see :meth:`_refine`): returns ``(viol, eq_o, eq_h, u_feas, centre)``, or None when
        the multipliers offer no correction."""
        feas, r = self.feas_tol, L.r
        unorm = float(np.abs(u).max()) if u.size else 0.0
        # rows violated by u (not held, not given a slack), scaled by their norms
        g_h = L.CZh @ u - L.h_hi if L.K else None
        g_o = L.CZo @ u - L.h_own if L.k else None
        bad_h = bad_o = None
        if L.K:
            bad_h = g_h > feas * (1.0 + L.h_hi + L.rowh() * (unorm * r))
            bad_h[eq_h] = False
        if L.k:
            bad_o = g_o > feas * (1.0 + np.abs(L.h_own) + L.rowo() * (unorm * r))
            bad_o[viol] = False
            bad_o[eq_o] = False
        infeasible = (bad_h is not None and bad_h.any()) or (bad_o is not None and bad_o.any())
        if infeasible:
            if u_feas is not None:  # ratio test: the first row crossed on the way from u_feas to u
                best, which, row = 2.0, 0, -1
                for kind, bad, g, CZ, h in ((1, bad_h, g_h, L.CZh, L.h_hi), (2, bad_o, g_o, L.CZo, L.h_own)):
                    if bad is None or not bad.any():
                        continue
                    idx = np.flatnonzero(bad)
                    g0 = CZ[idx] @ u_feas - h[idx]
                    alpha = np.clip(-g0 / np.maximum(g[idx] - g0, 1e-300), 0.0, 1.0)
                    j = int(np.argmin(alpha))
                    if alpha[j] < best:
                        best, which, row = float(alpha[j]), kind, int(idx[j])
                u_feas = u_feas + best * (u - u_feas)
                centre = u_feas
            else:  # no feasible point yet: hold the most violated row
                ex_h = np.where(bad_h, g_h / (1.0 + L.rowh()), -1.0) if bad_h is not None else None
                ex_o = np.where(bad_o, g_o / (1.0 + L.rowo()), -1.0) if bad_o is not None else None
                mh = float(ex_h.max()) if ex_h is not None and ex_h.size else -1.0
                mo = float(ex_o.max()) if ex_o is not None and ex_o.size else -1.0
                which, row = (1, int(np.argmax(ex_h))) if mh >= mo else (2, int(np.argmax(ex_o)))
            if which == 1:
                eq_h = np.union1d(eq_h, [row])
            else:
                eq_o = np.union1d(eq_o, [row])
            return viol, eq_o, eq_h, u_feas, centre
        # feasible but not optimal: correct the held set by the multipliers
        if de is None:
            return None
        nu = de.multipliers(-self._grad(L, u))
        if nu is None:
            return None
        no = eq_o.size
        thr = 1e-9 * (1.0 + float(np.abs(nu).max()))
        nu_o = nu[:no]
        if no and nu_o.max() > thr:  # an own row held at its bound wants a slack
            j = int(np.argmax(nu_o))
            return np.union1d(viol, [eq_o[j]]), np.delete(eq_o, j), eq_h, u, u
        j = int(np.argmin(nu))
        if nu[j] >= -thr:
            return None
        if j < no:
            return viol, np.delete(eq_o, j), eq_h, u, u
        return viol, eq_o, np.delete(eq_h, j - no), u, u

    def _piqp_level(
        self, p: int, L: "_Lv", d_hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, str, int, bool]:
        """Solve eq (4) with piqp's dense solver; returns ([u; w], z, method, status, iterations, success).

        The higher rows get a margin of ``1e-7 (1 + |d̄ + w̄*|)``: rows kept exactly at their achieved value
        leave the feasible set without interior, where an interior-point method stalls (API-NOTES); the
        polish, or the ``max(d̄, C̄ x)`` bookkeeping, absorbs what piqp uses of it. On failure the level falls back
        to u = 0 (the previous levels' solution, always feasible).
        """
        AZ, r0, r, CZo, h_own, CZh, h_hi = L.AZ, L.r0, L.r, L.CZo, L.h_own, L.CZh, L.h_hi
        k, K = L.k, L.K
        slots = self._slots[p]
        slot = slots.get((r, k, K))
        if slot is None:
            slot = slots[(r, k, K)] = _PiqpSlot(r, k, K, self.piqp_settings)
        P, c, G, h_u = slot.P, slot.c, slot.G, slot.h_u
        if AZ is not None:
            P[:r, :r] = AZ.T @ AZ
            c[:r] = -(AZ.T @ r0)
        else:
            P[:r, :r] = 0.0
            c[:r] = 0.0
        P[:r, :r] += self.reg * self._identity(r)
        G[:k, :r] = CZo
        G[k:, :r] = CZh
        h_u[:k] = h_own
        h_u[k:] = h_hi + 1e-7 * (1.0 + np.abs(d_hi))
        if K:
            # higher rows that no longer depend on u (C̄ Z = 0) hold trivially (h_hi >= 0): drop them
            # (a zero row with a bound of 1 keeps piqp's problem shape; an infinite bound makes piqp print)
            dead = np.abs(CZh).max(axis=1) <= 1e-12 * (1.0 + np.abs(CZh).max())
            if dead.any():
                rows = k + np.flatnonzero(dead)
                G[rows, :r] = 0.0
                h_u[rows] = 1.0
        status, X, z_u = slot.solve()
        iters = int(slot.solver.result.info.iter)
        name = getattr(status, "name", str(status))
        good = status == piqp.PIQP_SOLVED and bool(np.isfinite(X).all())
        if not good:
            # u = 0 is always feasible, so "infeasible" (or a stall) is numerical: piqp's Ruiz scaling leaves
            # the cost unscaled by default, and a large gradient against tight rows trips its infeasibility test.
            # Retry once with the cost scaled too.
            rob = slots.get((r, k, K, "scaled"))
            if rob is None:
                rob = slots[(r, k, K, "scaled")] = _PiqpSlot(
                    r, k, K, {**self.piqp_settings, "preconditioner_scale_cost": True}
                )
            np.copyto(rob.P, P)
            np.copyto(rob.c, c)
            np.copyto(rob.G, G)
            np.copyto(rob.h_u, h_u)
            status, X, z_u = rob.solve()
            iters += int(rob.solver.result.info.iter)
            name = f"{name}, retry: {getattr(status, 'name', str(status))}"
            good = status == piqp.PIQP_SOLVED and bool(np.isfinite(X).all())
        if good:
            return X, z_u, "piqp", name, iters, True
        if status == piqp.PIQP_MAX_ITER_REACHED and np.isfinite(X).all():
            # keep an inaccurate answer if it keeps the higher levels' constraints (up to a small tolerance)
            if not K or (CZh @ X[:r] - h_hi).max() <= 1e-6 * (1.0 + float(np.abs(d_hi).max())):
                return X, z_u, "piqp_inaccurate", name, iters, False
        return np.zeros(r + k), z_u, "fallback", name, iters, False


def solve(levels: Sequence[Level], n: int | None = None) -> np.ndarray:
    """Solve the strict-priority hierarchy of eq (4) once and return x (see :class:`HierarchicalQP`)."""
    x, _ = HierarchicalQP().solve(levels, n)
    return x


# ----------------------------------------------------------------------------------------------------------------
# Baseline
# ----------------------------------------------------------------------------------------------------------------


def _svd_kernel(M: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """Orthonormal basis of ker M by a full SVD (rank: sigma > rtol * sigma_max)."""
    _, s, Vt = np.linalg.svd(M, full_matrices=True)
    rank = int(np.count_nonzero(s > max(rtol * (s[0] if s.size else 0.0), 1e-12)))
    return Vt[rank:].T.copy()


def naive_solve(levels: Sequence[Level], n: int | None = None, reg: float = 1e-9) -> np.ndarray:
    """Baseline of eq (4): one ``qpsolvers.solve_problem(..., solver="piqp")`` per level, SVD null space.

    No warm start, no reuse of anything between levels or calls, no closed-form shortcut. Same maths as
    :class:`HierarchicalQP` (including ``max(d̄, C̄ x̄*)`` for the higher inequalities, and the same margin of
    ``1e-7 (1 + |d̄ + w̄*|)`` on them that its piqp path has: rows kept exactly as they were met leave no interior,
    where piqp stalls; and its infeasibility tests out of reach, as there: every level is feasible. Without these
    two it failed a third of the level solves on the controller's own hierarchy); an answer at piqp's iteration
    limit is kept when it keeps the higher rows (as there), and a failed level keeps u = 0.
    """
    levels, n = _check_levels(levels, n)
    x = np.zeros(n)
    Z = np.eye(n)
    C_hi = np.zeros((0, n))
    d_hi = np.zeros(0)
    for lev in levels:
        r = Z.shape[1]
        if r == 0:
            break
        k = lev.k
        P = np.zeros((r + k, r + k))
        q = np.zeros(r + k)
        if lev.m:
            AZ = lev.A @ Z
            P[:r, :r] = AZ.T @ AZ
            q[:r] = AZ.T @ (lev.A @ x - lev.b)
        P[:r, :r] += reg * np.eye(r)
        P[r:, r:] = np.eye(k)
        rows = []
        rhs = []
        if k:
            rows.append(np.hstack((lev.C @ Z, -np.eye(k))))
            rhs.append(lev.d - lev.C @ x)
        if C_hi.shape[0]:
            rows.append(np.hstack((C_hi @ Z, np.zeros((C_hi.shape[0], k)))))
            rhs.append(d_hi - C_hi @ x + 1e-7 * (1.0 + np.abs(d_hi)))
        G = np.vstack(rows) if rows else None
        h = np.concatenate(rhs) if rhs else None
        lb = np.concatenate((np.full(r, -_INF), np.zeros(k))) if k else None
        sol = qpsolvers.solve_problem(qpsolvers.Problem(P, q, G, h, lb=lb), solver="piqp", eps_primal_inf=1e-14,
                                      eps_dual_inf=1e-14)
        X = sol.x if sol.x is not None and np.isfinite(sol.x).all() else None
        if X is not None and not sol.found and C_hi.shape[0]:
            # piqp at its iteration limit: kept if it keeps the higher rows, as HierarchicalQP keeps it
            if (C_hi @ (x + Z @ X[:r]) - d_hi).max() > 1e-6 * (1.0 + float(np.abs(d_hi).max())):
                X = None
        u = X[:r] if X is not None else np.zeros(r)
        x = x + Z @ u
        if k:
            C_hi = np.vstack((C_hi, lev.C))
            d_hi = np.concatenate((d_hi, lev.d))
        if C_hi.shape[0]:
            d_hi = np.maximum(d_hi, C_hi @ x)
        if lev.m:
            Z = Z @ _svd_kernel(lev.A @ Z)
    return x


if _kernels is not None:
    _kernels.bind(_nnls, LevelStatus, _Lv)
