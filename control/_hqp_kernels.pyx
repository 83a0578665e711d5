# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled twin of control.hqp's hot path: the level loop of eq (4), the rank-revealing factorisations, the
active-set hot start's candidates and the KKT certificate.

The algorithms are those of the pure-Python reference in control/hqp.py (``HierarchicalQP.solve``, ``_refine``,
``_candidate``, ``_certify``, ``_RRQR``, ``_TallQR``, ``_factor``), whose docstrings state the maths; here they
run without numpy's per-call overhead, which at these sizes (tens of rows and columns) is most of the cost of a
product. The factorisations call the LAPACK routines scipy.linalg.lapack wraps (dgeqp3, dorgqr, dgeqrf, dormqr,
dtrtrs) through scipy.linalg.cython_lapack's function pointers, with the same workspace sizes. Products and
reductions are plain loops, so the results agree with the reference to rounding, not bit for bit. What stays in
Python: piqp's levels and their polish (``HierarchicalQP._piqp_level`` and ``_polish``, called back), and the
non-negative least squares of the certificate (``control.hqp._nnls``, scipy's).
"""

cimport numpy as cnp
from cpython.pycapsule cimport PyCapsule_GetName, PyCapsule_GetPointer
from libc.math cimport fabs, isfinite, sqrt
from libc.string cimport memcpy, memset

import numpy as np
import scipy.linalg.cython_lapack as _cython_lapack

from models._arrays cimport _d, _empty1, _empty2, _iempty, _zeros1, _zeros2

cnp.import_array()

ctypedef void (*geqp3_t)(int *m, int *n, double *a, int *lda, int *jpvt, double *tau, double *work, int *lwork,
                         int *info) noexcept nogil
ctypedef void (*geqrf_t)(int *m, int *n, double *a, int *lda, double *tau, double *work, int *lwork,
                         int *info) noexcept nogil
ctypedef void (*orgqr_t)(int *m, int *n, int *k, double *a, int *lda, double *tau, double *work, int *lwork,
                         int *info) noexcept nogil
ctypedef void (*ormqr_t)(char *side, char *trans, int *m, int *n, int *k, double *a, int *lda, double *tau,
                         double *c, int *ldc, double *work, int *lwork, int *info) noexcept nogil
ctypedef void (*trtrs_t)(char *uplo, char *trans, char *diag, int *n, int *nrhs, double *a, int *lda, double *b,
                         int *ldb, int *info) noexcept nogil


cdef void* _lapack(str name) except NULL:
    cap = _cython_lapack.__pyx_capi__[name]
    return PyCapsule_GetPointer(cap, PyCapsule_GetName(cap))


cdef geqp3_t _geqp3 = <geqp3_t>_lapack("dgeqp3")
cdef geqrf_t _geqrf = <geqrf_t>_lapack("dgeqrf")
cdef orgqr_t _orgqr = <orgqr_t>_lapack("dorgqr")
cdef ormqr_t _ormqr = <ormqr_t>_lapack("dormqr")
cdef trtrs_t _trtrs = <trtrs_t>_lapack("dtrtrs")

cdef object _nnls = None  # control.hqp._nnls (scipy's Lawson-Hanson routine), set by control.hqp
cdef object _LevelStatus = None  # control.hqp.LevelStatus
cdef object _Lv = None  # control.hqp._Lv


def bind(nnls, level_status, lv) -> None:
    """The pieces of control.hqp this module calls back: ``_nnls``, ``LevelStatus`` and ``_Lv``."""
    global _nnls, _LevelStatus, _Lv
    _nnls, _LevelStatus, _Lv = nnls, level_status, lv


# ---------------------------------------------------------------------------------------------------------------
# strided views of float64 arrays and new arrays
# ---------------------------------------------------------------------------------------------------------------

ctypedef struct Mat:
    double *p
    Py_ssize_t m, n, s0, s1  # shape and strides in elements

ctypedef struct Vec:
    double *p
    Py_ssize_t n, s


cdef inline Mat _mat(object a) except *:
    cdef cnp.ndarray arr = <cnp.ndarray?>a
    if (cnp.PyArray_TYPE(arr) != cnp.NPY_DOUBLE or cnp.PyArray_NDIM(arr) != 2
            or cnp.PyArray_STRIDES(arr)[0] % 8 or cnp.PyArray_STRIDES(arr)[1] % 8):
        raise TypeError("expected a 2-D float64 array with aligned strides")
    cdef Mat M
    M.p = <double*>cnp.PyArray_DATA(arr)
    M.m = cnp.PyArray_DIMS(arr)[0]
    M.n = cnp.PyArray_DIMS(arr)[1]
    M.s0 = cnp.PyArray_STRIDES(arr)[0] // 8
    M.s1 = cnp.PyArray_STRIDES(arr)[1] // 8
    return M


cdef inline Vec _vec(object a) except *:
    cdef cnp.ndarray arr = <cnp.ndarray?>a
    if cnp.PyArray_TYPE(arr) != cnp.NPY_DOUBLE or cnp.PyArray_NDIM(arr) != 1 or cnp.PyArray_STRIDES(arr)[0] % 8:
        raise TypeError("expected a 1-D float64 array with an aligned stride")
    cdef Vec v
    v.p = <double*>cnp.PyArray_DATA(arr)
    v.n = cnp.PyArray_DIMS(arr)[0]
    v.s = cnp.PyArray_STRIDES(arr)[0] // 8
    return v


cdef inline Py_ssize_t* _idx(object a) except NULL:
    """Data of a contiguous intp array (an empty one gives a valid dummy pointer)."""
    cdef cnp.ndarray arr = <cnp.ndarray?>a
    if cnp.PyArray_TYPE(arr) != cnp.NPY_INTP or not cnp.PyArray_IS_C_CONTIGUOUS(arr):
        raise TypeError("expected a contiguous intp array")
    return <Py_ssize_t*>cnp.PyArray_DATA(arr) if cnp.PyArray_SIZE(arr) else &_dummy_idx


cdef Py_ssize_t _dummy_idx = 0


cdef inline double _absmax_m(Mat A) noexcept:
    cdef Py_ssize_t i, j
    cdef double v = 0.0, a
    for i in range(A.m):
        for j in range(A.n):
            a = fabs(A.p[i * A.s0 + j * A.s1])
            if a > v:
                v = a
    return v


cdef inline double _absmax_v(Vec x) noexcept:
    cdef Py_ssize_t i
    cdef double v = 0.0, a
    for i in range(x.n):
        a = fabs(x.p[i * x.s])
        if a > v:
            v = a
    return v


cdef object _matvec(Mat M, Vec u):
    """M u."""
    out = _empty1(M.m)
    cdef double *o = _d(out)
    cdef Py_ssize_t i, j
    cdef double s
    for i in range(M.m):
        s = 0.0
        for j in range(M.n):
            s += M.p[i * M.s0 + j * M.s1] * u.p[j * u.s]
        o[i] = s
    return out


cdef object _rhs(Mat M, Vec u, Vec b):
    """b - M u."""
    out = _matvec(M, u)
    cdef double *o = _d(out)
    cdef Py_ssize_t i
    for i in range(M.m):
        o[i] = b.p[i * b.s] - o[i]
    return out


cdef object _matmul(Mat A, Mat B):
    """A B (C order). Each entry sums a_il b_lj over l in order (zero a_il skipped), row by row of B: B is read
    through a C-order copy when it is not one (a factorisation's Fortran-order Q), so the loop over j has unit
    stride and vectorises. The same sums in the same order either way."""
    out = _zeros2(A.m, B.n, 0)
    cdef double *o = _d(out)
    cdef double *orow
    cdef const double *brow
    cdef const double *bp = B.p
    cdef Py_ssize_t i, j, l, n = B.n, bs0 = B.s0
    cdef double a
    cdef object Bc = None
    if B.s1 != 1 and A.m > 1:
        Bc = _empty2(B.m, n, 0)
        bp = _d(Bc)
        for l in range(B.m):
            for j in range(n):
                (<double*>bp)[l * n + j] = B.p[l * B.s0 + j * B.s1]
        bs0 = n
    elif B.s1 != 1:  # one row of A: the strided read costs less than a copy
        for l in range(A.n):
            a = A.p[l * A.s1]
            if a != 0.0:
                for j in range(n):
                    o[j] += a * B.p[l * B.s0 + j * B.s1]
        return out
    cdef double *o1
    cdef double *o2
    cdef double *o3
    cdef double a1, a2, a3
    cdef const double *ap
    i = 0
    while i + 4 <= A.m:  # four rows of A per pass over B (a zero a_il adds +-0 to a sum that is never -0: exact)
        orow, o1, o2, o3 = o + i * n, o + (i + 1) * n, o + (i + 2) * n, o + (i + 3) * n
        for l in range(A.n):
            ap = A.p + i * A.s0 + l * A.s1
            a, a1, a2, a3 = ap[0], ap[A.s0], ap[2 * A.s0], ap[3 * A.s0]
            if a != 0.0 or a1 != 0.0 or a2 != 0.0 or a3 != 0.0:
                brow = bp + l * bs0
                for j in range(n):
                    orow[j] += a * brow[j]
                    o1[j] += a1 * brow[j]
                    o2[j] += a2 * brow[j]
                    o3[j] += a3 * brow[j]
        i += 4
    while i < A.m:
        orow = o + i * n
        for l in range(A.n):
            a = A.p[i * A.s0 + l * A.s1]
            if a != 0.0:
                brow = bp + l * bs0
                for j in range(n):
                    orow[j] += a * brow[j]
        i += 1
    return out


cdef object _axpy(Vec x, Vec y):
    """x + y."""
    out = _empty1(x.n)
    cdef double *o = _d(out)
    cdef Py_ssize_t i
    for i in range(x.n):
        o[i] = x.p[i * x.s] + y.p[i * y.s]
    return out


cdef object _rows(Mat A, Mat B, object ia, object ib):
    """[A[ia]; B[ib]] (C order)."""
    cdef Py_ssize_t *ja = _idx(ia)
    cdef Py_ssize_t *jb = _idx(ib)
    cdef Py_ssize_t na = len(ia), nb = len(ib), n = A.n, i, j
    out = _empty2(na + nb, n, 0)
    cdef double *o = _d(out)
    for i in range(na):
        for j in range(n):
            o[i * n + j] = A.p[ja[i] * A.s0 + j * A.s1]
    for i in range(nb):
        for j in range(n):
            o[(na + i) * n + j] = B.p[jb[i] * B.s0 + j * B.s1]
    return out


cdef object _entries(Vec a, Vec b, object ia, object ib):
    """[a[ia]; b[ib]]."""
    cdef Py_ssize_t *ja = _idx(ia)
    cdef Py_ssize_t *jb = _idx(ib)
    cdef Py_ssize_t na = len(ia), nb = len(ib), i
    out = _empty1(na + nb)
    cdef double *o = _d(out)
    for i in range(na):
        o[i] = a.p[ja[i] * a.s]
    for i in range(nb):
        o[na + i] = b.p[jb[i] * b.s]
    return out


cdef object _stack(Mat A, Mat B):
    """[A; B] (C order)."""
    cdef Py_ssize_t n = A.n, i, j
    out = _empty2(A.m + B.m, n, 0)
    cdef double *o = _d(out)
    for i in range(A.m):
        for j in range(n):
            o[i * n + j] = A.p[i * A.s0 + j * A.s1]
    for i in range(B.m):
        for j in range(n):
            o[(A.m + i) * n + j] = B.p[i * B.s0 + j * B.s1]
    return out


cdef object _concat(Vec a, Vec b):
    out = _empty1(a.n + b.n)
    cdef double *o = _d(out)
    cdef Py_ssize_t i
    for i in range(a.n):
        o[i] = a.p[i * a.s]
    for i in range(b.n):
        o[a.n + i] = b.p[i * b.s]
    return out


cdef double _eq_residual(Mat E, Vec u, Vec f) noexcept:
    """max |E u - f|."""
    cdef Py_ssize_t i, j
    cdef double s, v = 0.0
    for i in range(E.m):
        s = 0.0
        for j in range(E.n):
            s += E.p[i * E.s0 + j * E.s1] * u.p[j * u.s]
        s = fabs(s - f.p[i * f.s])
        if s > v:
            v = s
    return v


# ---------------------------------------------------------------------------------------------------------------
# factorisations (control.hqp._RRQR, _TallQR and _factor)
# ---------------------------------------------------------------------------------------------------------------

cdef class RRQR:
    """Rank-revealing QR with column pivoting of ``M^T``: ``M^T[:, perm] = Q R`` (see control.hqp._RRQR)."""

    cdef public int m, r, rank
    cdef public bint full
    cdef public object Q      # r x q, Fortran order
    cdef public object perm   # intp, 0-based
    cdef object a             # dgeqp3's output: r x m, Fortran order (R in its upper part)
    cdef object qr2, tau2     # QR of R_1^T for the rank-deficient least squares (lazy)

    def __init__(self, M, double rtol, double atol, bint full, double scale=0.0):
        _rrqr_init(self, _mat(M), rtol, atol, full, scale)

    @property
    def R(self):
        """The first ``rank`` rows of R (upper trapezoidal; the reflectors below the diagonal are not R's)."""
        return self.a[: self.rank]

    def kernel(self):
        """Orthonormal basis of ker M (r x (r - rank)); only valid when built with ``full=True``."""
        return self.Q[:, self.rank:]

    def left_null(self):
        """A vector c != 0 with ``M^T c = 0`` (M with dependent rows, rank < m)."""
        cdef int rho = self.rank, m = self.m, i, one = 1, info = 0, lda = max(self.r, 1)
        cdef double *a = _d(self.a)
        cdef Py_ssize_t *perm = _idx(self.perm)
        cp = _zeros1(m)
        cdef double *cv = _d(cp)
        cv[rho] = 1.0
        if rho:
            for i in range(rho):
                cv[i] = a[i + rho * lda]
            _trtrs(b"U", b"N", b"N", &rho, &one, a, &lda, cv, &rho, &info)
            for i in range(rho):
                cv[i] = -cv[i]
        c = _empty1(m)
        cdef double *out = _d(c)
        for i in range(m):
            out[perm[i]] = cv[i]
        return c

    def multipliers(self, g):
        """Least-squares ``nu`` of ``M^T nu = g`` when M has full row rank (else None)."""
        return _rrqr_multipliers(self, _vec(g))

    def lstsq(self, c):
        """Minimum-norm least-squares solution of ``M u = c``."""
        return _rrqr_lstsq(self, _vec(c))


cdef int _rrqr_init(RRQR self, Mat M, double rtol, double atol, bint full, double scale) except -1:
    cdef int m = <int>M.m, r = <int>M.n, kk = min(r, m), i, j, info = 0, lwork, lda = max(r, 1), rank = 0, ncol
    self.m, self.r, self.full, self.qr2 = m, r, full, None
    a = _empty2(r, m, 1)
    cdef double *av = _d(a)
    for j in range(m):
        for i in range(r):
            av[i + j * lda] = M.p[j * M.s0 + i * M.s1]
    jpvt = np.zeros(max(m, 1), dtype=np.intc)
    cdef int *jv = <int*>cnp.PyArray_DATA(<cnp.ndarray>jpvt)
    tau = _zeros1(max(kk, 1))
    cdef double *tv = _d(tau)
    lwork = max(3 * (m + 1), 1)
    work = _empty1(max(lwork, 3 * r, 1))
    cdef double *wv = _d(work)
    cdef double tol
    if m and r:
        _geqp3(&r, &m, av, &lda, jv, tv, wv, &lwork, &info)
        if info != 0:
            raise np.linalg.LinAlgError("dgeqp3 failed")
        tol = max(max(rtol * fabs(av[0]), atol), 1e-12 * scale)
        for i in range(kk):
            if fabs(av[i + i * lda]) > tol:
                rank += 1
    else:
        for i in range(m):
            jv[i] = i + 1
    self.rank = rank
    perm = _iempty(m)
    cdef Py_ssize_t *pv = <Py_ssize_t*>cnp.PyArray_DATA(<cnp.ndarray>perm)
    for i in range(m):
        pv[i] = jv[i] - 1
    self.perm = perm
    self.a = a
    if full and r > kk:
        q = _zeros2(r, r, 1)
        ncol = r
    elif kk:
        q = _empty2(r, kk, 1)
        ncol = kk
    else:
        self.Q = np.eye(r, order="F") if full else _zeros2(r, 0, 1)
        return 0
    cdef double *qv = _d(q)
    memcpy(qv, av, sizeof(double) * r * kk)
    lwork = max(3 * ncol, 1)
    _orgqr(&r, &ncol, &kk, qv, &lda, tv, wv, &lwork, &info)
    if info != 0:
        raise np.linalg.LinAlgError("dorgqr failed")
    self.Q = q
    return 0


cdef object _rrqr_multipliers(RRQR self, Vec g):
    cdef int m = self.m, r = self.r, i, j, one = 1, info = 0, lda = max(self.r, 1)
    if self.rank != m or m == 0:
        return None
    cdef double *a = _d(self.a)
    cdef double *q = _d(self.Q)
    cdef Py_ssize_t *perm = _idx(self.perm)
    y = _empty1(m)
    cdef double *yv = _d(y)
    cdef double s
    for j in range(m):
        s = 0.0
        for i in range(r):
            s += q[i + j * r] * g.p[i * g.s]
        yv[j] = s
    _trtrs(b"U", b"N", b"N", &m, &one, a, &lda, yv, &m, &info)
    nu = _empty1(m)
    cdef double *nv = _d(nu)
    for i in range(m):
        nv[perm[i]] = yv[i]
    return nu


cdef object _rrqr_lstsq(RRQR self, Vec c):
    cdef int rho = self.rank, m = self.m, r = self.r, i, j, one = 1, info = 0, lda = max(self.r, 1), lwork
    if rho == 0:
        return _zeros1(r)
    cdef double *a = _d(self.a)
    cdef double *q = _d(self.Q)
    cdef Py_ssize_t *perm = _idx(self.perm)
    cp = _empty1(m)
    cdef double *cv = _d(cp)
    for i in range(m):
        cv[i] = c.p[perm[i] * c.s]
    cdef double *bv
    cdef double *t2v
    cdef double *wv
    if rho == m:
        _trtrs(b"U", b"T", b"N", &rho, &one, a, &lda, cv, &rho, &info)
    else:  # rho < m: min ||R_1^T y - c|| by a QR of R_1^T (m x rho, full column rank)
        if self.qr2 is None:
            b = _zeros2(m, rho, 1)
            bv = _d(b)
            for j in range(rho):  # R_1^T: b[i, j] = R[j, i] for i >= j (R's upper part only)
                for i in range(j, m):
                    bv[i + j * m] = a[j + i * lda]
            tau2 = _empty1(rho)
            lwork = max(3 * rho, 1)
            work = _empty1(lwork)
            _geqrf(&m, &rho, bv, &m, _d(tau2), _d(work), &lwork, &info)
            self.qr2, self.tau2 = b, tau2
        bv = _d(self.qr2)
        t2v = _d(self.tau2)
        lwork = max(1, 4 * m)
        work = _empty1(lwork)
        wv = _d(work)
        _ormqr(b"L", b"T", &m, &one, &rho, bv, &m, t2v, cv, &m, wv, &lwork, &info)
        _trtrs(b"U", b"N", b"N", &rho, &one, bv, &m, cv, &m, &info)
    u = _empty1(r)
    cdef double *uv = _d(u)
    cdef double s
    for i in range(r):
        s = 0.0
        for j in range(rho):
            s += q[i + j * r] * cv[j]
        uv[i] = s
    return u


cdef class TallQR:
    """QR with column pivoting of a tall ``M`` (m > r) of full column rank (see control.hqp._TallQR)."""

    cdef public int m, r, rank
    cdef public bint full
    cdef public object perm
    cdef object qr, tau

    def lstsq(self, c):
        """Least-squares solution of ``M u = c``."""
        return _tall_lstsq(self, _vec(c))


cdef object _tall_lstsq(TallQR self, Vec c):
    cdef int m = self.m, r = self.r, i, one = 1, info = 0, lwork = max(1, 4 * self.m)
    cdef double *qv = _d(self.qr)
    cdef double *tv = _d(self.tau)
    cdef Py_ssize_t *perm = _idx(self.perm)
    qc = _empty1(m)
    cdef double *cv = _d(qc)
    for i in range(m):
        cv[i] = c.p[i * c.s]
    work = _empty1(lwork)
    _ormqr(b"L", b"T", &m, &one, &r, qv, &m, tv, cv, &m, _d(work), &lwork, &info)
    _trtrs(b"U", b"N", b"N", &r, &one, qv, &m, cv, &m, &info)
    u = _empty1(r)
    cdef double *uv = _d(u)
    for i in range(r):
        uv[perm[i]] = cv[i]
    return u


def matmul(A, B):
    """A B by the level loop's product (2-D float64 arrays of any strides; for tests)."""
    cdef Mat Am = _mat(A), Bm = _mat(B)
    if Am.n != Bm.m:
        raise ValueError(f"matmul: shapes {A.shape} and {B.shape} do not chain")
    return _matmul(Am, Bm)


def factor(M, double rtol, double atol, bint full, double scale):
    """Rank-revealing factorisation of M for ``lstsq`` (and, with ``full``, ``RRQR.kernel``)."""
    return _factor(_mat(M), rtol, atol, full, scale)


cdef object _factor(Mat M, double rtol, double atol, bint full, double scale):
    cdef int m = <int>M.m, r = <int>M.n, i, j, info = 0, lwork, lda = max(<int>M.m, 1)
    cdef TallQR t
    cdef RRQR d
    cdef double *qv
    if not full and m > r and r > 0:
        qr = _empty2(m, r, 1)
        qv = _d(qr)
        for j in range(r):
            for i in range(m):
                qv[i + j * lda] = M.p[i * M.s0 + j * M.s1]
        jpvt = np.zeros(r, dtype=np.intc)
        tau = _zeros1(r)
        lwork = max(3 * (r + 1), 1)
        work = _empty1(lwork)
        _geqp3(&m, &r, qv, &lda, <int*>cnp.PyArray_DATA(<cnp.ndarray>jpvt), _d(tau), _d(work), &lwork, &info)
        if info == 0 and fabs(qv[(r - 1) + (r - 1) * lda]) > max(max(rtol * fabs(qv[0]), atol), 1e-12 * scale):
            t = TallQR.__new__(TallQR)
            t.m, t.r, t.rank, t.full = m, r, r, False
            perm = _iempty(r)
            for i in range(r):
                (<Py_ssize_t*>cnp.PyArray_DATA(<cnp.ndarray>perm))[i] = (<int*>cnp.PyArray_DATA(<cnp.ndarray>jpvt))[i] - 1
            t.qr, t.tau, t.perm = qr, tau, perm
            return t
    d = RRQR.__new__(RRQR)
    _rrqr_init(d, M, rtol, atol, full, scale)
    return d


cdef object _lstsq(object dec, Vec c):
    """``dec.lstsq(c)`` of a factorisation from :func:`_factor`."""
    if type(dec) is RRQR:
        return _rrqr_lstsq(<RRQR>dec, c)
    return _tall_lstsq(<TallQR?>dec, c)


cdef object _lstsq_min_norm(Mat M, Vec c, double rtol, double atol, double scale):
    """Minimum-norm least-squares solution of ``M u = c`` (an empty M gives u = 0)."""
    if M.m == 0 or M.n == 0:
        return _zeros1(M.n)
    return _lstsq(_factor(M, rtol, atol, False, scale), c)


def lstsq_min_norm(M, c, double rtol, double atol, double scale):
    """Minimum-norm least-squares solution of ``M u = c`` (an empty M gives u = 0)."""
    return _lstsq_min_norm(_mat(M), _vec(c), rtol, atol, scale)


# ---------------------------------------------------------------------------------------------------------------
# one level of eq (4): candidate, certificate and the corrected guesses
# (control.hqp.HierarchicalQP._candidate, _certify and _refine)
# ---------------------------------------------------------------------------------------------------------------

cdef object _EMPTY_IDX = np.zeros(0, dtype=np.intp)


def candidate(L, viol, eq_o, eq_h, u_c, double rank_rtol, double rank_atol):
    """Closed-form solution of eq (4) for a guessed active set, centred on ``u_c``; (None, E's factorisation)
    when the held rows are dependent and inconsistent. See control.hqp.HierarchicalQP._candidate."""
    return _candidate(L, viol, eq_o, eq_h, u_c, rank_rtol, rank_atol)


cdef tuple _candidate(object L, object viol, object eq_o, object eq_h, object u_c, double rt, double at):
    cdef int r = L.r
    cdef Py_ssize_t nv = len(viol), no = len(eq_o), nh = len(eq_h)
    cdef double sr = sqrt(<double>r), emax
    cdef Mat CZo = _mat(L.CZo), CZh = _mat(L.CZh), Mm, Em, Km, Nm, AZm
    cdef Vec h_own = _vec(L.h_own), h_hi = _vec(L.h_hi), uc = _vec(u_c), fv, u0v, uv, upv, tv, r0v
    cdef RRQR de
    AZ = L.AZ
    if AZ is not None:
        AZm = _mat(AZ)
        r0v = _vec(L.r0)
    if nv:
        Mv = _rows(CZo, CZo, viol, _EMPTY_IDX)
        tvec = _entries(h_own, h_own, viol, _EMPTY_IDX)
        if AZ is not None:
            M, t = _stack(AZm, _mat(Mv)), _concat(r0v, _vec(tvec))
        else:
            M, t = Mv, tvec
    else:
        M, t = AZ, L.r0
    if no or nh:
        E = _rows(CZo, CZh, eq_o, eq_h)
        f = _entries(h_own, h_hi, eq_o, eq_h)
        Em = _mat(E)
        fv = _vec(f)
        emax = _absmax_m(Em)
        if not nv and AZ is not None and L.full:
            dec = L.dec
            rhs = _rhs(AZm, uc, r0v)
            du = _lstsq(dec, _vec(rhs))
            u0 = _axpy(uc, _vec(du))
            u0v = _vec(u0)
            Kn = dec.kernel()
            Km = _mat(Kn)
            if Km.n:
                EK = _matmul(Em, Km)
                rhs = _rhs(Em, u0v, fv)
                z = _lstsq_min_norm(_mat(EK), _vec(rhs), max(rt, 1e-8), at, emax * sr)
                Kz = _matvec(Km, _vec(z))
                u = _axpy(u0v, _vec(Kz))
                uv = _vec(u)
                if _eq_residual(Em, uv, fv) <= 1e-9 * (1.0 + _absmax_v(fv) + emax * _absmax_v(uv)):
                    return u, None
        de = RRQR.__new__(RRQR)
        _rrqr_init(de, Em, max(rt, 1e-8), at, True, emax * sr)
        rhs = _rhs(Em, uc, fv)
        du = _rrqr_lstsq(de, _vec(rhs))
        u_p = _axpy(uc, _vec(du))
        upv = _vec(u_p)
        if de.rank < Em.m and _eq_residual(Em, upv, fv) > 1e-9 * (1.0 + _absmax_v(fv) + emax * _absmax_v(upv)):
            return None, de
        if M is None:
            return u_p, de
        N = de.Q[:, de.rank:]
        Nm = _mat(N)
        if Nm.n == 0:
            return u_p, de
        Mm = _mat(M)
        tv = _vec(t)
        MN = _matmul(Mm, Nm)
        rhs = _rhs(Mm, upv, tv)
        y = _lstsq_min_norm(_mat(MN), _vec(rhs), rt, at, _absmax_m(Mm) * sr)
        Ny = _matvec(Nm, _vec(y))
        return _axpy(upv, _vec(Ny)), de
    if M is None:
        return u_c, None
    if not nv:
        rhs = _rhs(AZm, uc, r0v)
        du = _lstsq(L.dec, _vec(rhs))
        return _axpy(uc, _vec(du)), None
    Mm = _mat(M)
    tv = _vec(t)
    rhs = _rhs(Mm, uc, tv)
    du = _lstsq_min_norm(Mm, _vec(rhs), rt, at, _absmax_m(Mm) * sr)
    return _axpy(uc, _vec(du)), None


def certify(L, u, RRQR de, int n_own, eq_h, double feas_tol, double stat_tol):
    """KKT certificate that ``u`` solves eq (4), up to rounding. See control.hqp.HierarchicalQP._certify."""
    return _certify(L, u, de, n_own, eq_h, feas_tol, stat_tol)


cdef bint _certify(object L, object u_o, RRQR de, int n_own, object eq_h, double feas_tol,
                   double stat_tol) except -1:
    cdef Vec u = _vec(u_o)
    cdef Py_ssize_t r = u.n, i, j, kk, m, c
    cdef double s, a, e, ae, umax = 0.0
    for i in range(r):
        if not isfinite(u.p[i * u.s]):
            return False
        a = fabs(u.p[i * u.s])
        if a > umax:
            umax = a
    grad_o = _zeros1(r)
    scale_o = _zeros1(r)
    cdef double *grad = _d(grad_o)
    cdef double *scale = _d(scale_o)
    cdef Mat A, Co, Ch
    cdef Vec r0, h_own, h_hi, crow
    if L.AZ is not None:
        A = _mat(L.AZ)
        r0 = _vec(L.r0)
        for i in range(A.m):
            e = -r0.p[i * r0.s]
            ae = fabs(r0.p[i * r0.s])
            for j in range(r):
                a = A.p[i * A.s0 + j * A.s1]
                e += a * u.p[j * u.s]
                ae += fabs(a) * fabs(u.p[j * u.s])
            for j in range(r):
                a = A.p[i * A.s0 + j * A.s1]
                grad[j] += a * e
                scale[j] += fabs(a) * ae
    cdef int k = L.k, K = L.K
    if k:
        Co = _mat(L.CZo)
        h_own = _vec(L.h_own)
        for i in range(k):
            e = -h_own.p[i * h_own.s]
            for j in range(r):
                e += Co.p[i * Co.s0 + j * Co.s1] * u.p[j * u.s]
            if e > 0.0:
                ae = fabs(h_own.p[i * h_own.s])
                for j in range(r):
                    ae += fabs(Co.p[i * Co.s0 + j * Co.s1]) * fabs(u.p[j * u.s])
                for j in range(r):
                    a = Co.p[i * Co.s0 + j * Co.s1]
                    grad[j] += a * e
                    scale[j] += fabs(a) * ae
    cdef double *gv
    cdef double *tolv
    cdef double *nuv
    cdef double *res
    cdef double *sc
    cdef Py_ssize_t *eh
    cdef Py_ssize_t *actv
    cdef bint all_act
    cdef Py_ssize_t nact = 0, nh
    cdef double live_thr, rmax, c_ij
    if K:
        Ch = _mat(L.CZh)
        h_hi = _vec(L.h_hi)
        crow = _vec(L.crow)
        g_o = _empty1(K)
        tol_o = _empty1(K)
        act_o = _iempty(K)
        gv = _d(g_o)
        tolv = _d(tol_o)
        actv = <Py_ssize_t*>cnp.PyArray_DATA(<cnp.ndarray>act_o)
        live_thr = _live_threshold(Ch)
        for i in range(K):
            s = -h_hi.p[i * h_hi.s]
            a = 0.0
            rmax = 0.0
            for j in range(r):
                c_ij = Ch.p[i * Ch.s0 + j * Ch.s1]
                s += c_ij * u.p[j * u.s]
                a += fabs(c_ij) * fabs(u.p[j * u.s])
                if fabs(c_ij) > rmax:
                    rmax = fabs(c_ij)
            tolv[i] = feas_tol * (h_hi.p[i * h_hi.s] + a) + 1e-12 * crow.p[i * crow.s] * (1.0 + umax)
            if s > tolv[i]:
                return False
            gv[i] = s
            # active: at the bound and still depending on u (see control.hqp.HierarchicalQP._certify)
            actv[i] = s >= -tolv[i] and rmax > live_thr
            nact += actv[i]
        nh = len(eq_h)
        if de is not None and nh:
            neg = _negated(grad, r)
            nu = _rrqr_multipliers(de, _vec(neg))
            if nu is not None:
                nuv = _d(nu)
                eh = _idx(eq_h)
                res_o = _empty1(r)
                sc_o = _empty1(r)
                res = _d(res_o)
                sc = _d(sc_o)
                memcpy(res, grad, sizeof(double) * r)
                memcpy(sc, scale, sizeof(double) * r)
                all_act = True
                for kk in range(nh):
                    i = eh[kk]
                    a = nuv[n_own + kk]
                    if a < 0.0:
                        a = 0.0
                    if gv[i] < -tolv[i]:
                        all_act = False
                    for j in range(r):
                        res[j] += Ch.p[i * Ch.s0 + j * Ch.s1] * a
                        sc[j] += fabs(Ch.p[i * Ch.s0 + j * Ch.s1]) * a
                if all_act and _stationary(res, sc, r, stat_tol):
                    return True
        if nact:
            Et_o = _empty2(r, nact, 0)
            c = 0
            for i in range(K):
                if actv[i]:
                    for j in range(r):
                        _d(Et_o)[j * nact + c] = Ch.p[i * Ch.s0 + j * Ch.s1]
                    c += 1
            neg = _negated(grad, r)
            nu_o, _ = _nnls(Et_o, neg)
            nuv = _d(nu_o)
            c = 0
            for i in range(K):
                if actv[i]:
                    a = nuv[c]
                    if a != 0.0:
                        for j in range(r):
                            grad[j] += Ch.p[i * Ch.s0 + j * Ch.s1] * a
                            scale[j] += fabs(Ch.p[i * Ch.s0 + j * Ch.s1]) * a
                    c += 1
    return r == 0 or _stationary(grad, scale, r, stat_tol)


cdef object _negated(const double *g, Py_ssize_t r):
    """-g as a new array."""
    out = _empty1(r)
    cdef double *o = _d(out)
    cdef Py_ssize_t j
    for j in range(r):
        o[j] = -g[j]
    return out


cdef bint _stationary(const double *grad, const double *scale, Py_ssize_t r, double stat_tol) noexcept:
    """max |grad| <= stat_tol max(scale): the certificate's stationarity test."""
    cdef double bound = 0.0, gmax = 0.0
    cdef Py_ssize_t j
    for j in range(r):
        if scale[j] > bound:
            bound = scale[j]
        if fabs(grad[j]) > gmax:
            gmax = fabs(grad[j])
    return gmax <= stat_tol * bound


cdef inline double _live_threshold(Mat CZh) noexcept:
    """A higher row still depends on u when max_j |C̄Z_ij| exceeds this, 1e-12 (1 + max|C̄Z|)
    (control.hqp._Lv.live)."""
    return 1e-12 * (1.0 + (_absmax_m(CZh) if CZh.n else 0.0))


cdef object _prefilter(Mat CZh, object eq_h):
    """The held higher rows that still depend on u (:func:`_live_threshold`)."""
    cdef double thr = _live_threshold(CZh), a
    cdef Py_ssize_t *eh = _idx(eq_h)
    cdef Py_ssize_t nh = len(eq_h), i, j, c = 0
    keep = _iempty(nh)
    cdef Py_ssize_t *kp = <Py_ssize_t*>cnp.PyArray_DATA(<cnp.ndarray>keep)
    for i in range(nh):
        a = 0.0
        for j in range(CZh.n):
            if fabs(CZh.p[eh[i] * CZh.s0 + j * CZh.s1]) > a:
                a = fabs(CZh.p[eh[i] * CZh.s0 + j * CZh.s1])
        if a > thr:
            kp[c] = eh[i]
            c += 1
    return keep if c == nh else keep[:c].copy()


def refine(self, L, viol, eq_o, eq_h, u_c, int tries):
    """Candidate + certificate, then corrected guesses (control.hqp.HierarchicalQP._refine: the corrections,
    ``_drop_dependent`` and ``_next_guess``, are the reference's own, called back)."""
    cdef double feas = self.feas_tol, rt = self.rank_rtol, at = self.rank_atol, stat = self.stat_tol
    cdef int it
    if len(eq_h):
        eq_h = _prefilter(_mat(L.CZh), eq_h)
    u_feas = None
    centre = u_c
    for it in range(tries):
        u, de = _candidate(L, viol, eq_o, eq_h, centre, rt, at)
        if u is None:
            held = self._drop_dependent(L, de, eq_o, eq_h)
            if held is None:
                return None
            eq_o, eq_h = held
            continue
        if _certify(L, u, de, len(eq_o), eq_h, feas, stat):
            return u
        guess = self._next_guess(L, u, de, viol, eq_o, eq_h, u_feas, centre)
        if guess is None:
            return None
        viol, eq_o, eq_h, u_feas, centre = guess
    return None


# ---------------------------------------------------------------------------------------------------------------
# the level loop (control.hqp.HierarchicalQP.solve after validation)
# ---------------------------------------------------------------------------------------------------------------

cdef object _block(object idx, Py_ssize_t lo, Py_ssize_t hi):
    """The entries of the sorted intp array ``idx`` in [lo, hi), shifted by -lo."""
    cdef Py_ssize_t *p = _idx(idx)
    cdef Py_ssize_t n = len(idx), i, i0 = 0, i1
    while i0 < n and p[i0] < lo:
        i0 += 1
    i1 = i0
    while i1 < n and p[i1] < hi:
        i1 += 1
    out = _iempty(i1 - i0)
    cdef Py_ssize_t *o = <Py_ssize_t*>cnp.PyArray_DATA(<cnp.ndarray>out)
    for i in range(i1 - i0):
        o[i] = p[i0 + i] - lo
    return out


cdef bint _finite_m(Mat A) noexcept:
    """Whether every entry of A is finite."""
    cdef Py_ssize_t i, j
    for i in range(A.m):
        for j in range(A.n):
            if not isfinite(A.p[i * A.s0 + j * A.s1]):
                return False
    return True


cdef bint _finite_v(Vec x) noexcept:
    """Whether every entry of x is finite."""
    cdef Py_ssize_t i
    for i in range(x.n):
        if not isfinite(x.p[i * x.s]):
            return False
    return True


cdef int _refuse_nonfinite(object lev, str what, bint finite) except -1:
    """Level.check_finite's ValueError for the part ``what`` of ``lev`` unless it is finite."""
    if not finite:
        raise ValueError(f"{lev.label()}: {what} contains NaN or inf")
    return 0


def solve_levels(self, list levels, Py_ssize_t n, list ms, list ks):
    """The level loop of ``HierarchicalQP.solve`` for validated levels; returns (x, statuses, ok, piqp_calls)
    and leaves the solver's previous-tick state (``last_x``, ``_prev_x``, ``_prev_g``) as the reference does."""
    cdef Py_ssize_t P = len(levels), p, i, j, l, K, k, m, r, K_tot = 0, last_p = -1, nz
    cdef double a, s, cls
    off = [0]
    for p in range(P):
        K_tot += <Py_ssize_t>ks[p]
        off.append(K_tot)
        if ms[p] or ks[p]:
            last_p = p
    # all inequality rows stacked in priority order, C order
    C_all = _empty2(K_tot, n, 0)
    d_all = _empty1(K_tot)
    cdef double *Cp = _d(C_all)
    cdef double *dp = _d(d_all)
    cdef Mat Cm, Am, Zm, Km
    cdef Vec dv, bv, xv
    cdef Py_ssize_t row0  # off[p] as a C integer: Python arithmetic on it per entry took a third of the solve
    cdef bint finite
    for p in range(P):
        lev = levels[p]
        if ms[p] and not lev.finite_checked:  # a Level.stacked level: its entries are checked here
            Am = _mat(lev.A)
            bv = _vec(lev.b)
            _refuse_nonfinite(lev, "A", _finite_m(Am))
            _refuse_nonfinite(lev, "b", _finite_v(bv))
        if ks[p]:
            Cm = _mat(lev.C)
            dv = _vec(lev.d)
            row0 = off[p]
            finite = True
            for i in range(Cm.m):
                for j in range(n):
                    a = Cm.p[i * Cm.s0 + j * Cm.s1]
                    finite = finite and isfinite(a)
                    Cp[(row0 + i) * n + j] = a
                a = dv.p[i * dv.s]
                dp[row0 + i] = a
            if not lev.finite_checked:
                _refuse_nonfinite(lev, "C", finite)
                _refuse_nonfinite(lev, "d", _finite_v(dv))
    d_eff = _empty1(K_tot)
    crow_all = _empty1(K_tot)
    cdef double *de = _d(d_eff)
    cdef double *cr = _d(crow_all)
    for i in range(K_tot):
        a = 0.0
        for j in range(n):
            if fabs(Cp[i * n + j]) > a:
                a = fabs(Cp[i * n + j])
        cr[i] = a
    prev_x = self._prev_x if self.hot_start else None
    cdef double *pg
    cdef Py_ssize_t nviol = 0, nnear = 0, neqo = 0
    if prev_x is not None:
        # rows of the previous solution: violated (w > 0) and met with equality
        pg = _d(self._prev_g)
        viol_all = _iempty(K_tot)
        near_all = _iempty(K_tot)
        eqo_all = _iempty(K_tot)
        for i in range(K_tot):
            cls = 1e-6 * (1.0 + fabs(dp[i]))
            if pg[i] > cls:
                (<Py_ssize_t*>cnp.PyArray_DATA(<cnp.ndarray>viol_all))[nviol] = i
                nviol += 1
            if pg[i] >= -cls:
                (<Py_ssize_t*>cnp.PyArray_DATA(<cnp.ndarray>near_all))[nnear] = i
                nnear += 1
                if not pg[i] > cls:
                    (<Py_ssize_t*>cnp.PyArray_DATA(<cnp.ndarray>eqo_all))[neqo] = i
                    neqo += 1
        viol_all, near_all, eqo_all = viol_all[:nviol], near_all[:nnear], eqo_all[:neqo]

    x = _zeros1(n)
    cdef double *xp
    cdef double *hp
    cdef double *cxp
    cdef double *pxp
    Z = None  # None: the identity
    statuses = []
    ok = True
    piqp_calls = 0
    r = n
    rtol, atol = self.rank_rtol, self.rank_atol
    feas, stat = self.feas_tol, self.stat_tol
    hot = self.hot_start
    factor_fn = self._factor
    for p in range(P):
        lev = levels[p]
        name = lev.name
        if r == 0 or p > last_p:
            statuses.append(_LevelStatus(name, 0.0, 0.0, False, "skipped", freedom=r))
            continue
        m, k = ms[p], ks[p]
        if not (m or k):
            statuses.append(_LevelStatus(name, 0.0, 0.0, False, "closed_form", freedom=r))
            continue
        K = off[p]
        xv = _vec(x)
        L = _Lv(r, k, K, factor_fn)
        if m:
            A = lev.A
            Am = _mat(A)
            L.AZ = A if Z is None else _matmul(Am, _mat(Z))
            L.r0 = _rhs(Am, xv, _vec(lev.b))
        if K + k:
            Crows = C_all[: K + k]
            CZ = Crows if Z is None else _matmul(_mat(Crows), _mat(Z))
            Cx = _matvec(_mat(Crows), xv)
            L.CZh = CZ[:K]
            hh = _empty1(K)
            hp, cxp = _d(hh), _d(Cx)
            for i in range(K):
                hp[i] = de[i] - cxp[i]
            L.h_hi = hh
            L.crow = crow_all[:K]
            L.CZo = CZ[K:]
            if k:
                ho = _empty1(k)
                dv = _vec(lev.d)
                hp = _d(ho)
                for i in range(k):
                    hp[i] = dv.p[i * dv.s] - cxp[K + i]
                L.h_own = ho
            else:
                L.h_own = Cx[:0]
        if m:
            L.factor(rtol, atol, p < last_p, _absmax_m(Am) * sqrt(<double>n))

        method, sstat, iters = "closed_form", "", 0
        if K + k == 0:
            u = L.dec.lstsq(L.r0) if m else _zeros1(r)
        else:
            u = None
            if prev_x is not None:
                # hot start: the previous solution's active rows, centred on the previous solution
                dx = _empty1(n)
                hp, pxp, xp = _d(dx), _d(prev_x), _d(x)
                for i in range(n):
                    hp[i] = pxp[i] - xp[i]
                if Z is None:
                    u_c = dx
                else:
                    Zm = _mat(Z)
                    u_c = _zeros1(r)
                    for i in range(n):
                        a = _d(dx)[i]
                        for j in range(r):
                            _d(u_c)[j] += Zm.p[i * Zm.s0 + j * Zm.s1] * a
                u = refine(self, L, _block(viol_all, K, K + k), _block(eqo_all, K, K + k),
                           _block(near_all, 0, K), u_c, 5)
                if u is not None:
                    method = "hot_start"
            if u is None and hot:
                u = L.dec.lstsq(L.r0) if m else _zeros1(r)
                if not _certify(L, u, None, 0, _EMPTY_IDX, feas, stat):
                    u = None
            if u is None:
                u, method, sstat, iters, good = self._piqp_polished(p, L, d_eff[:K])
                piqp_calls += 1
                ok = ok and good

        if Z is None:
            x = _axpy(xv, _vec(u))
        else:
            Zu = _matvec(_mat(Z), _vec(u))
            x = _axpy(xv, _vec(Zu))
        if K + k:
            Cx_new = _matvec(_mat(Crows), _vec(x))
            cxp = _d(Cx_new)
            for i in range(K):
                if cxp[i] > de[i]:
                    de[i] = cxp[i]
            dv = _vec(lev.d) if k else _vec(Cx_new)
            for i in range(k):
                a = dv.p[i * dv.s]
                de[K + i] = a if a >= cxp[K + i] else cxp[K + i]
        if m and p < last_p and L.dec.rank:
            kern = L.dec.kernel()
            Z = kern if Z is None else _matmul(_mat(Z), _mat(kern))
            r = Z.shape[1]
        statuses.append(_LevelStatus(name, 0.0, 0.0, False, method, sstat, iters, freedom=L.r))

    xp = _d(x)
    for i in range(n):
        if not isfinite(xp[i]):  # cannot happen (every step is checked), but never hand out NaN
            last = self.last_x
            x = _zeros1(n) if last is None or last.shape != (n,) else last.copy()
            ok = False
            break
    xv = _vec(x)
    g_all = _rhs(_mat(C_all), xv, _vec(d_all))
    hp = _d(g_all)
    for i in range(K_tot):
        hp[i] = -hp[i]
    tol = self.relax_tol
    for p in range(P):
        st = statuses[p]
        lev = levels[p]
        if ms[p]:
            Am = _mat(lev.A)
            bv = _vec(lev.b)
            s = 0.0
            for i in range(Am.m):
                a = -bv.p[i * bv.s]
                for j in range(n):
                    a += Am.p[i * Am.s0 + j * Am.s1] * xv.p[j]
                s += a * a
            st.residual = s
        if ks[p]:
            s = 0.0
            for i in range(off[p], off[p + 1]):
                if hp[i] > 0.0:
                    s += hp[i]
            st.slack = s
        st.relaxed = st.residual > tol or st.slack > tol
    self.last_x = x
    self._prev_x = x
    self._prev_g = g_all
    return x, statuses, ok, piqp_calls
