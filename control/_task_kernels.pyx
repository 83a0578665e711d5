# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled twin of the task rows: control/tasks/*.py, the reference, whose docstrings state the maths.

Each function builds one task's rows (or the part of them that costs) from the workspace's arrays with the
reference's arithmetic, operation for operation: the same products, sums and comparisons in the same order,
built without fused multiply-adds (setup.py: -ffp-contract=off). So the rows are the reference's bit for bit
(one exception, a diagnostic: the swing feet's error norm sums its three squares in order, where numpy's dot
may not). What it saves is numpy's overhead per call on arrays of 3 to 37 entries, which was most of a task's
cost: on the default door the rows and their stacking into levels took 0.39 ms a tick with numpy and take 0.2
ms with these kernels; what is left is mostly Pinocchio's frame terms and the tasks' own Python.

A task calls its kernel when its workspace says ``native`` (control.description.Workspace, set from
``WbcConfig.native``) and this module is built; tests/control/test_task_kernels.py holds every kernel against
its reference.
"""

cimport numpy as cnp
from libc.math cimport isnan, sqrt

import numpy as np
import pinocchio as pin

from models._arrays cimport _d, _empty1, _empty2, _zeros1, _zeros2

cnp.import_array()

cdef double GRAVITY = 9.81  # control.description.GRAVITY
cdef object _log3 = pin.log3


ctypedef struct Arr:
    double *p
    Py_ssize_t n0, n1, n2, s0, s1, s2  # shape and strides in elements (unused dimensions: size 1, stride 0)


cdef Arr _arr(object a, int ndim) except *:
    """A strided view of a float64 array of ``ndim`` dimensions."""
    cdef cnp.ndarray x = <cnp.ndarray?>a
    if cnp.PyArray_TYPE(x) != cnp.NPY_DOUBLE or cnp.PyArray_NDIM(x) != ndim:
        raise TypeError(f"expected a {ndim}-D float64 array, got {x.dtype} with {x.ndim} dimension(s)")
    cdef Arr r
    cdef Py_ssize_t k, s
    r.p = <double*>cnp.PyArray_DATA(x)
    r.n0 = r.n1 = r.n2 = 1
    r.s0 = r.s1 = r.s2 = 0
    for k in range(ndim):
        s = cnp.PyArray_STRIDES(x)[k]
        if s % 8:
            raise TypeError("expected a float64 array with aligned strides")
        if k == 0:
            r.n0, r.s0 = cnp.PyArray_DIMS(x)[0], s // 8
        elif k == 1:
            r.n1, r.s1 = cnp.PyArray_DIMS(x)[1], s // 8
        else:
            r.n2, r.s2 = cnp.PyArray_DIMS(x)[2], s // 8
    return r


cdef enum:
    MAX_CONTACTS = 16  # the size of the kernels' per-foot buffers


cdef bint* _flags(object a, Py_ssize_t n, bint *out) except NULL:
    """``out[:n]`` = the truth of each entry of a bool array of n entries (the workspace's stance), n at most
    MAX_CONTACTS (the size of ``out``)."""
    if n > MAX_CONTACTS:
        raise ValueError(f"at most {MAX_CONTACTS} contacts, got {n}")
    cdef cnp.ndarray x = <cnp.ndarray?>a
    if cnp.PyArray_TYPE(x) != cnp.NPY_BOOL or cnp.PyArray_NDIM(x) != 1 or cnp.PyArray_DIMS(x)[0] != n:
        raise TypeError(f"expected a bool array of {n} entries")
    cdef char *p = <char*>cnp.PyArray_DATA(x)
    cdef Py_ssize_t s = cnp.PyArray_STRIDES(x)[0], i
    for i in range(n):
        out[i] = p[i * s] != 0
    return out


cdef inline void _foot_rows(Arr j, Py_ssize_t i, double *a, Py_ssize_t nx) noexcept:
    """Foot i's Jacobian (3 x nv of the (n, 3, nv) ``j``) into rows 3i..3i+2 of the C-order ``a`` (nx columns)."""
    cdef Py_ssize_t k, c
    for k in range(3):
        for c in range(j.n2):
            a[(3 * i + k) * nx + c] = j.p[i * j.s0 + k * j.s1 + c * j.s2]


cdef object _float_array(object a):
    """``a`` itself when it is a float64 array, else converted as numpy would (the feet's load factors may be
    a list); the caller keeps the result alive while it reads it through :func:`_arr`."""
    if type(a) is np.ndarray and (<cnp.ndarray>a).dtype == np.float64:
        return a
    return np.asarray(a, dtype=float)


cdef inline double _minimum(double a, double b) noexcept:
    """np.minimum of two floats (NaN propagates)."""
    return a if (a <= b or isnan(a)) else b


cdef inline double _maximum(double a, double b) noexcept:
    """np.maximum of two floats (NaN propagates)."""
    return a if (a >= b or isnan(a)) else b


cdef inline double _clip(double x, double lo, double hi) noexcept:
    """np.clip of a float: min(max(x, lo), hi) as numpy's clip loop takes them (NaN propagates, -0 gives lo)."""
    if not isnan(x):
        x = x if x > lo else lo
    if not isnan(x):
        x = x if x < hi else hi
    return x


# ---------------------------------------------------------------------------------------------------------------
# the tasks (each function names the reference it twins)
# ---------------------------------------------------------------------------------------------------------------

cdef object _dynamics_rows(object M, object Jf, Py_ssize_t r0, Py_ssize_t r1, Py_ssize_t nx):
    """Rows r0..r1 of [M, -J_c^T] over x = [vdot; lambda]: the equations of motion's rows of the generalised
    coordinates r0..r1 (the first six: unactuated; the rest: eq (5))."""
    cdef Arr m = _arr(M, 2), j = _arr(Jf, 3)
    cdef Py_ssize_t nv = m.n1, r, c, i, k
    out = _zeros2(r1 - r0, nx, 0)
    cdef double *a = _d(out)
    for r in range(r1 - r0):
        for c in range(nv):
            a[r * nx + c] = m.p[(r0 + r) * m.s0 + c * m.s1]
        for i in range(j.n0):
            for k in range(3):
                a[r * nx + nv + 3 * i + k] = -j.p[i * j.s0 + k * j.s1 + (r0 + r) * j.s2]
    return out


def floating_base(M, Jf, h, Py_ssize_t nx):
    """(A, b) of FloatingBaseDynamics.compute: [M_u, -J_{c,u}^T] and -h_u."""
    cdef Arr hv = _arr(h, 1)
    A = _dynamics_rows(M, Jf, 0, 6, nx)
    b = _empty1(6)
    cdef double *bp = _d(b)
    cdef Py_ssize_t r
    for r in range(6):
        bp[r] = -hv.p[r * hv.s0]
    return A, b


def actuated_matrix(M, Jf, Py_ssize_t nx):
    """T = [M_a, -J_{c,a}^T] of eq (5) (control.tasks.torque_limits._actuated_matrix)."""
    return _dynamics_rows(M, Jf, 6, (<cnp.ndarray?>M).shape[0], nx)


def torque_limits(T, t0, effort, double margin):
    """(C, d) of TorqueLimits.compute: [T; -T] and [limit - t0; limit + t0], limit = margin tau_max."""
    cdef Arr tm = _arr(T, 2), tv = _arr(t0, 1), ev = _arr(effort, 1)
    cdef Py_ssize_t nu = tm.n0, nx = tm.n1, r, c
    cdef double lim, x
    C = _zeros2(2 * nu, nx, 0)
    d = _empty1(2 * nu)
    cdef double *cp = _d(C)
    cdef double *dp = _d(d)
    for r in range(nu):
        for c in range(nx):
            x = tm.p[r * tm.s0 + c * tm.s1]
            cp[r * nx + c] = x
            cp[(nu + r) * nx + c] = -x
        lim = margin * ev.p[r * ev.s0]
        dp[r] = lim - tv.p[r * tv.s0]
        dp[nu + r] = lim + tv.p[r * tv.s0]
    return C, d


def contact(Jf, drift, velocity, stance, double kd, Py_ssize_t nx):
    """(A, b) of StanceContact.compute: J_i vdot = -Jdot_i v - K_d J_i v for a stance foot, lambda_i = 0 else."""
    cdef Arr j = _arr(Jf, 3), dr = _arr(drift, 2), ve = _arr(velocity, 2)
    cdef Py_ssize_t n = j.n0, nv = j.n2, i, k
    cdef bint st[MAX_CONTACTS]
    _flags(stance, n, st)
    A = _zeros2(3 * n, nx, 0)
    b = _zeros1(3 * n)
    cdef double *a = _d(A)
    cdef double *bp = _d(b)
    for i in range(n):
        if st[i]:
            _foot_rows(j, i, a, nx)
        for k in range(3):
            if st[i]:
                bp[3 * i + k] = -dr.p[i * dr.s0 + k * dr.s1] - kd * ve.p[i * ve.s0 + k * ve.s1]
            else:
                a[(3 * i + k) * nx + nv + 3 * i + k] = 1.0
    return A, b


def friction_cone(stance, load, double mu, double f_min, double f_max, double mass, Py_ssize_t nv, Py_ssize_t nx):
    """(C, d) of FrictionCone.compute: the pyramid's four faces and the normal-force bounds of each stance foot,
    the upper bound capped by the foot's load factor below 1."""
    load = _float_array(load)
    cdef Arr lo = _arr(load, 1)
    cdef Py_ssize_t n = lo.n0, i, row, col
    cdef bint st[MAX_CONTACTS]
    cdef double l, cap, fmx, fmn
    _flags(stance, n, st)
    C = _zeros2(6 * n, nx, 0)
    d = _zeros1(6 * n)
    cdef double *cp = _d(C)
    cdef double *dp = _d(d)
    for i in range(n):
        if not st[i]:
            continue
        row, col = 6 * i, nv + 3 * i
        cp[row * nx + col] = 1.0
        cp[row * nx + col + 2] = -mu
        cp[(row + 1) * nx + col] = -1.0
        cp[(row + 1) * nx + col + 2] = -mu
        cp[(row + 2) * nx + col + 1] = 1.0
        cp[(row + 2) * nx + col + 2] = -mu
        cp[(row + 3) * nx + col + 1] = -1.0
        cp[(row + 3) * nx + col + 2] = -mu
        cp[(row + 4) * nx + col + 2] = -1.0
        cp[(row + 5) * nx + col + 2] = 1.0
        fmx, fmn = f_max, f_min
        l = lo.p[i * lo.s0]
        if l < 1.0:  # Python's min(f_max, f_min + max(0, l) m g) and min(f_min, that), argument for argument
            cap = f_min + (l if l > 0.0 else 0.0) * mass * GRAVITY
            fmx = cap if cap < f_max else f_max
            fmn = fmx if fmx < f_min else f_min
        dp[row + 4] = -fmn
        dp[row + 5] = fmx
    return C, d


def joint_limits(q, v, speed, q_min, q_max, double dt, double dt_v, double dt2):
    """d = [upper; -lower] of JointLimits.compute, the bounds of JointLimits.bounds for the actuated joints
    (q[7:], v[6:]); ``dt2`` is the reference's ``dt**2``."""
    cdef Arr qv = _arr(q, 1), vv = _arr(v, 1), sp = _arr(speed, 1), lo = _arr(q_min, 1), hi = _arr(q_max, 1)
    cdef Py_ssize_t nu = sp.n0, i
    cdef double qa, va, up, low, mid
    d = _empty1(2 * nu)
    cdef double *dp = _d(d)
    for i in range(nu):
        qa = qv.p[(7 + i) * qv.s0]
        va = vv.p[(6 + i) * vv.s0]
        up = _minimum((sp.p[i * sp.s0] - va) / dt_v, 2.0 * (hi.p[i * hi.s0] - qa - va * dt) / dt2)
        low = _maximum((-sp.p[i * sp.s0] - va) / dt_v, 2.0 * (lo.p[i * lo.s0] - qa - va * dt) / dt2)
        if low > up:
            mid = 0.5 * (low + up)
            low = up = mid
        dp[i] = up
        dp[nu + i] = -low
    return d


def swing_feet(Jf, drift, positions, velocities, stance, target_p, target_v, target_a, double kp, double kd,
               last_error, Py_ssize_t nx):
    """(A, b) of SwingFoot.compute: J_i vdot = a*_i - Jdot_i v for each swing foot, zero rows for stance feet;
    writes each foot's position error into ``last_error`` (0 in stance)."""
    cdef Arr j = _arr(Jf, 3), dr = _arr(drift, 2), fp = _arr(positions, 2), fv = _arr(velocities, 2)
    cdef Arr tp = _arr(target_p, 2), tv = _arr(target_v, 2), ta = _arr(target_a, 2), le = _arr(last_error, 1)
    cdef Py_ssize_t n = j.n0, nv = j.n2, i, k
    cdef bint st[MAX_CONTACTS]
    cdef double e[3]
    cdef double acc
    _flags(stance, n, st)
    A = _zeros2(3 * n, nx, 0)
    b = _zeros1(3 * n)
    cdef double *a = _d(A)
    cdef double *bp = _d(b)
    for i in range(n):
        if st[i]:
            le.p[i * le.s0] = 0.0
            continue
        for k in range(3):
            e[k] = tp.p[i * tp.s0 + k * tp.s1] - fp.p[i * fp.s0 + k * fp.s1]
        le.p[i * le.s0] = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        _foot_rows(j, i, a, nx)
        for k in range(3):
            acc = (ta.p[i * ta.s0 + k * ta.s1] + kp * e[k]) \
                + kd * (tv.p[i * tv.s0 + k * tv.s1] - fv.p[i * fv.s0 + k * fv.s1])
            bp[3 * i + k] = acc - dr.p[i * dr.s0 + k * dr.s1]
    return A, b


def posture(reference, q, v, dofs, double kp, double kd):
    """b of Posture.compute: K_p (q_ref - q_j) - K_d v_j for each listed dof j (q index j + 1)."""
    cdef Arr rf = _arr(reference, 1), qv = _arr(q, 1), vv = _arr(v, 1)
    cdef cnp.ndarray idx = <cnp.ndarray?>dofs
    if cnp.PyArray_TYPE(idx) != cnp.NPY_INTP or not cnp.PyArray_IS_C_CONTIGUOUS(idx) or cnp.PyArray_NDIM(idx) != 1:
        raise TypeError("expected a contiguous intp array of dofs")
    cdef Py_ssize_t n = cnp.PyArray_DIMS(idx)[0], i, k
    cdef Py_ssize_t *ip = <Py_ssize_t*>cnp.PyArray_DATA(idx)
    if rf.n0 != n:
        raise ValueError("one reference angle per dof")
    b = _empty1(n)
    cdef double *bp = _d(b)
    for i in range(n):
        k = ip[i]
        bp[i] = kp * (rf.p[i * rf.s0] - qv.p[(k + 1) * qv.s0]) - kd * vv.p[k * vv.s0]
    return b


def force_regularization(stance, load, double mass):
    """b of ForceRegularization.compute: (0, 0, m g l_i / sum_j l_j) for each stance foot, l clipped to [0, 1]
    (an even share when no stance foot carries load), 0 for swing feet."""
    load = _float_array(load)
    cdef Arr lo = _arr(load, 1)
    cdef Py_ssize_t n = lo.n0, i
    cdef bint st[MAX_CONTACTS]
    cdef double share[MAX_CONTACTS]
    cdef double total = 0.0, x, count = 0.0
    _flags(stance, n, st)
    for i in range(n):
        x = lo.p[i * lo.s0]
        x = _clip(x, 0.0, 1.0)
        share[i] = x if st[i] else 0.0
        total += share[i]
    if total <= 1e-9:  # also NaN: no stance foot carries load
        for i in range(n):
            share[i] = 1.0 if st[i] else 0.0
            count += share[i]
        total = count if count > 1.0 else 1.0
    b = _zeros1(3 * n)
    cdef double *bp = _d(b)
    for i in range(n):
        if st[i]:
            bp[3 * i + 2] = mass * GRAVITY * share[i] / total
    return b


def pose_error(X, X_des):
    """control.tasks.frame_pose.pose_error: [p_d - p; R log3(R^T R_d)], Pinocchio's log3, the products summed in
    index order as the reference sums them."""
    cdef Arr x = _arr(X, 2), xd = _arr(X_des, 2)
    if x.n0 != 4 or x.n1 != 4 or xd.n0 != 4 or xd.n1 != 4:
        raise ValueError(f"pose_error takes two 4x4 poses, got shapes {np.shape(X)} and {np.shape(X_des)}")
    cdef Py_ssize_t i, j
    rel = _empty2(3, 3, 0)
    cdef double *m = _d(rel)
    for i in range(3):
        for j in range(3):
            m[3 * i + j] = (x.p[i * x.s1] * xd.p[j * xd.s1] + x.p[x.s0 + i * x.s1] * xd.p[xd.s0 + j * xd.s1]
                            + x.p[2 * x.s0 + i * x.s1] * xd.p[2 * xd.s0 + j * xd.s1])
    w = _log3(rel)
    cdef Arr wv = _arr(w, 1)
    cdef double w0 = wv.p[0], w1 = wv.p[wv.s0], w2 = wv.p[2 * wv.s0]
    e = _empty1(6)
    cdef double *ep = _d(e)
    for i in range(3):
        ep[i] = xd.p[i * xd.s0 + 3 * xd.s1] - x.p[i * x.s0 + 3 * x.s1]
        ep[3 + i] = x.p[i * x.s0] * w0 + x.p[i * x.s0 + x.s1] * w1 + x.p[i * x.s0 + 2 * x.s1] * w2
    return e


def frame_integral(integral, e, double dt, ki, double limit, on, ki_div):
    """FramePose._feedback's integral step: integral += e dt (in place), term = min(max(K_i integral, -limit),
    limit), and the integral kept, where(on, term / ki_div, 0). Returns (term, the new integral); numpy's
    maximum and minimum keep a NaN as the reference does."""
    cdef Arr ig = _arr(integral, 1), ev = _arr(e, 1), kv = _arr(ki, 1), dv = _arr(ki_div, 1)
    if ig.n0 != 6 or ev.n0 != 6 or kv.n0 != 6 or dv.n0 != 6:
        raise TypeError("expected 6-vectors")
    if not cnp.PyArray_ISWRITEABLE(<cnp.ndarray>integral):
        raise TypeError("the integral is read-only")
    cdef bint flags[MAX_CONTACTS]
    _flags(on, 6, flags)
    term = _empty1(6)
    kept = _empty1(6)
    cdef double *tp = _d(term)
    cdef double *kp = _d(kept)
    cdef double x
    cdef Py_ssize_t i
    for i in range(6):
        ig.p[i * ig.s0] = ig.p[i * ig.s0] + ev.p[i * ev.s0] * dt
    for i in range(6):
        x = kv.p[i * kv.s0] * ig.p[i * ig.s0]
        if not (x >= -limit or isnan(x)):
            x = -limit
        if not (x <= limit or isnan(x)):
            x = limit
        tp[i] = x
        kp[i] = x / dv.p[i * dv.s0] if flags[i] else 0.0
    return term, kept


def frame_pose(J, drift, accel, twist, frame_twist, e, kp, kd, term, tuple directions, Py_ssize_t nx):
    """(A, b) of FramePose.compute: rows ``directions`` of J vdot = a* - Jdot v, with
    a* = a_ff + K_p e + K_d (twist_ff - twist) (+ the integral ``term`` when not None)."""
    cdef Arr jm = _arr(J, 2), dr = _arr(drift, 1), af = _arr(accel, 1), tf = _arr(twist, 1)
    cdef Arr tw = _arr(frame_twist, 1), ev = _arr(e, 1), p = _arr(kp, 1), dv = _arr(kd, 1)
    cdef bint integrating = term is not None
    cdef Arr tm = _arr(term, 1) if integrating else ev
    cdef Py_ssize_t m = len(directions), nv = jm.n1, r, c, k
    cdef double a
    A = _zeros2(m, nx, 0)
    b = _empty1(m)
    cdef double *ap = _d(A)
    cdef double *bp = _d(b)
    for r in range(m):
        k = <Py_ssize_t>directions[r]
        a = (af.p[k * af.s0] + p.p[k * p.s0] * ev.p[k * ev.s0]) \
            + dv.p[k * dv.s0] * (tf.p[k * tf.s0] - tw.p[k * tw.s0])
        if integrating:
            a = a + tm.p[k * tm.s0]
        bp[r] = a - dr.p[k * dr.s0]
        for c in range(nv):
            ap[r * nx + c] = jm.p[k * jm.s0 + c * jm.s1]
    return A, b


# ---------------------------------------------------------------------------------------------------------------
# one priority level from its tasks' rows
# ---------------------------------------------------------------------------------------------------------------

cdef Py_ssize_t _copy_rows(object M, double w, double *out, Py_ssize_t row, Py_ssize_t n) except -1:
    """Write w M (w = 1: M itself) into rows ``row``... of the C-order ``out`` with n columns; the rows written."""
    cdef Arr m = _arr(M, 2)
    cdef Py_ssize_t i, j
    if m.n1 != n:
        raise ValueError(f"a task's rows have {m.n1} columns, the level's {n}")
    if w == 1.0:
        for i in range(m.n0):
            for j in range(n):
                out[(row + i) * n + j] = m.p[i * m.s0 + j * m.s1]
    else:
        for i in range(m.n0):
            for j in range(n):
                out[(row + i) * n + j] = w * m.p[i * m.s0 + j * m.s1]
    return m.n0


cdef Py_ssize_t _copy_entries(object v, double w, double *out, Py_ssize_t row) except -1:
    cdef Arr x = _arr(v, 1)
    cdef Py_ssize_t i
    if w == 1.0:
        for i in range(x.n0):
            out[row + i] = x.p[i * x.s0]
    else:
        for i in range(x.n0):
            out[row + i] = w * x.p[i * x.s0]
    return x.n0


cdef Py_ssize_t _rows_of(object M, object v) except -1:
    """The rows of a task's M (A or C), after checking that M is 2-D float64 and v (b or d) 1-D float64 with
    one entry per row."""
    cdef Arr m = _arr(M, 2), x = _arr(v, 1)
    if x.n0 != m.n0:
        raise ValueError(f"a task's rows: {m.n0} rows of the matrix against {x.n0} entries of its right-hand side")
    return m.n0


def stack(list rows, list scales):
    """(A, b, C, d) of one level from its tasks' TaskRows (None for a part no task has): the equality rows
    scaled by ``scales`` (the square roots of the tasks' weights; 1: as they are) and the inequality rows, each
    stacked in task order, as WholeBodyController.levels stacks them with numpy."""
    cdef Py_ssize_t t, nt = len(rows), ma = 0, mc = 0, n = -1, nc = -1, ra = 0, rc = 0
    cdef double w
    for t in range(nt):  # sizes first: every part is a float64 array, b and d one entry per row of A and C
        r = rows[t]
        if r.A is not None:
            ma += _rows_of(r.A, r.b)
            if n < 0:
                n = (<cnp.ndarray>r.A).shape[1]
        if r.C is not None:
            mc += _rows_of(r.C, r.d)
            if nc < 0:
                nc = (<cnp.ndarray>r.C).shape[1]
    A = b = C = d = None
    cdef double *ap = NULL
    cdef double *bp = NULL
    cdef double *cp = NULL
    cdef double *dp = NULL
    if n >= 0:
        A = _zeros2(ma, n, 0)
        b = _empty1(ma)
        ap, bp = _d(A), _d(b)
    if nc >= 0:
        C = _zeros2(mc, nc, 0)
        d = _empty1(mc)
        cp, dp = _d(C), _d(d)
    for t in range(nt):
        r = rows[t]
        if r.A is not None:
            w = scales[t]
            _copy_rows(r.A, w, ap, ra, n)  # checks the column count before writing
            ra += _copy_entries(r.b, w, bp, ra)
        if r.C is not None:
            _copy_rows(r.C, 1.0, cp, rc, nc)
            rc += _copy_entries(r.d, 1.0, dp, rc)
    return A, b, C, d
