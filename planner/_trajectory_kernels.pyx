# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled twin of a trajectory's single-time sample: planner/trajectory.py and planner/se3.py, the reference,
whose docstrings state the maths (eqs 1-3 and the smooth spline).

Each kernel evaluates one piece at one time as its reference's ``evaluate_one`` does, with the exponentials
(and Jexp3, Hlog3) from Pinocchio and the rest (the time scaling, the polynomials, the small products and
sums) in C. The products are summed in index order, where numpy hands them to BLAS, which rounds its own way;
so the samples are the reference's to rounding (1e-15 relative), not bit for bit: tests/planner/
test_trajectory_kernels.py holds each kernel against its reference. What it saves is numpy's overhead on
3-vectors and 3x3 matrices, a dozen calls a sample, twice or more per control tick.
"""

cimport numpy as cnp
from libc.math cimport cos, sin, sqrt

import numpy as np
import pinocchio as pin

from models._arrays cimport _contiguous as _c, _d, _empty1 as _vec

cnp.import_array()

cdef object _exp3 = pin.exp3
cdef object _exp6 = pin.exp6
cdef object _jexp3 = pin.Jexp3
cdef object _hlog3 = pin.Hlog3


cdef void _load(object a, double *out, Py_ssize_t n) except *:
    """out[:n] = the entries of a (any float array of n entries), in C order."""
    a = _c(a, n)
    cdef double *p = _d(a)
    cdef Py_ssize_t k
    for k in range(n):
        out[k] = p[k]


cdef inline object _pose():
    """A new 4x4 array with the homogeneous bottom row [0, 0, 0, 1]."""
    cdef cnp.npy_intp d[2]
    d[0] = 4
    d[1] = 4
    X = cnp.PyArray_ZEROS(2, d, cnp.NPY_DOUBLE, 0)
    _d(X)[15] = 1.0
    return X


cdef inline void _mat3_vec(const double *R, Py_ssize_t ld, const double *v, double *out) noexcept:
    """out = R v for the 3x3 block of row stride ld at R."""
    cdef int i
    for i in range(3):
        out[i] = R[ld * i] * v[0] + R[ld * i + 1] * v[1] + R[ld * i + 2] * v[2]


cdef class SegmentKernel:
    """planner.se3.Segment.evaluate_one: X(s) by eq (2) (decoupled) or eq (3) (screw), and the world twist and
    acceleration for the path rates (sdot, sddot)."""

    cdef double X0[16]
    cdef double X1[16]
    cdef double w[3]
    cdef double dp[3]
    cdef double V[6]
    cdef double v[3]
    cdef double wxv[3]
    cdef double om[3]
    cdef bint decoupled

    def __init__(self, segment) -> None:
        if not all(hasattr(segment, name) for name in ("X0", "X1", "omega_dir", "w", "mode")):
            raise TypeError(f"SegmentKernel takes a planner.se3.Segment, got {type(segment).__name__}")
        _load(segment.X0, self.X0, 16)
        _load(segment.X1, self.X1, 16)
        _load(segment.omega_dir, self.om, 3)
        _load(segment.w, self.w, 3)
        self.decoupled = segment.mode == "decoupled"
        if self.decoupled:
            _load(segment.dp, self.dp, 3)
        else:
            _load(segment.V, self.V, 6)
            _load(segment.v, self.v, 3)
            _load(segment.w_cross_v, self.wxv, 3)

    cdef tuple _evaluate(self, double s, double sdot, double sddot):
        X = _pose()
        cdef double *x = _d(X)
        cdef double *e
        cdef int i, j, k
        if s == 0.0 or s == 1.0:
            for k in range(16):
                x[k] = self.X0[k] if s == 0.0 else self.X1[k]
        elif self.decoupled:
            sw = _vec(3)
            for k in range(3):
                _d(sw)[k] = s * self.w[k]
            E = _c(_exp3(sw), 9)
            e = _d(E)
            for i in range(3):
                for j in range(3):
                    x[4 * i + j] = self.X0[4 * i] * e[j] + self.X0[4 * i + 1] * e[3 + j] + self.X0[4 * i + 2] * e[6 + j]
                x[4 * i + 3] = self.X0[4 * i + 3] + s * self.dp[i]
        else:
            sV = _vec(6)
            for k in range(6):
                _d(sV)[k] = s * self.V[k]
            H = _c(_exp6(sV).homogeneous, 16)
            e = _d(H)
            for i in range(3):
                for j in range(4):
                    x[4 * i + j] = (self.X0[4 * i] * e[j] + self.X0[4 * i + 1] * e[4 + j]
                                    + self.X0[4 * i + 2] * e[8 + j] + self.X0[4 * i + 3] * e[12 + j])
        twist, accel = _vec(6), _vec(6)
        cdef double *tw = _d(twist)
        cdef double *ac = _d(accel)
        cdef double Rv[3]
        cdef double Rwv[3]
        for k in range(3):
            tw[3 + k] = sdot * self.om[k]
            ac[3 + k] = sddot * self.om[k]
        if self.decoupled:
            for k in range(3):
                tw[k] = sdot * self.dp[k]
                ac[k] = sddot * self.dp[k]
        else:
            _mat3_vec(x, 4, self.v, Rv)
            _mat3_vec(x, 4, self.wxv, Rwv)
            for k in range(3):
                tw[k] = sdot * Rv[k]
                ac[k] = sddot * Rv[k] + (sdot * sdot) * Rwv[k]
        return X, twist, accel

    def evaluate(self, double s, double sdot, double sddot) -> tuple:
        """(X (4, 4), twist (6,), accel (6,)) at the path parameter s and its rates."""
        return self._evaluate(s, sdot, sddot)


cdef class InterpKernel:
    """planner.trajectory._InterpPiece.evaluate_one: the time scaling (eq 1's cubic or the quintic) at t, then
    the segment at s(t)."""

    cdef double t0, t1
    cdef bint quintic
    cdef SegmentKernel segment

    def __init__(self, double t0, double t1, str scaling, SegmentKernel segment) -> None:
        if scaling not in ("cubic", "quintic"):
            raise ValueError(f"unknown time scaling {scaling!r}")
        if not t1 > t0 or not (t1 - t0) < float("inf"):
            raise ValueError(f"the time scaling needs finite t1 > t0, got t0={t0!r}, t1={t1!r}")
        self.t0, self.t1, self.quintic, self.segment = t0, t1, scaling == "quintic", segment

    def evaluate(self, double t) -> tuple:
        """(X, twist, accel) at time t (the scaling holds outside [t0, t1] with zero rates)."""
        if not (t - t) == 0.0:  # NaN or infinity
            raise ValueError("time scaling: t contains NaN or infinity")
        cdef double T = self.t1 - self.t0
        cdef double tau = (t - self.t0) / T
        cdef bint inside = 0.0 <= tau <= 1.0
        tau = min(max(tau, 0.0), 1.0)
        cdef double s, sd, sdd, tau2, om
        if self.quintic:
            tau2 = tau * tau
            s = tau2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
            om = 1.0 - tau
            sd = 30.0 * tau2 * (om * om) / T
            sdd = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / (T * T)
        else:
            s = tau * tau * (3.0 - 2.0 * tau)
            sd = 6.0 * tau * (1.0 - tau) / T
            sdd = (6.0 - 12.0 * tau) / (T * T)
        if not inside:
            sd = sdd = 0.0
        return self.segment._evaluate(s, sd, sdd)


cdef inline void _ppoly(const double *c, Py_ssize_t m, const double *x, Py_ssize_t nx, double t,
                        double *val, double *der, double *acc, Py_ssize_t *piece) noexcept:
    """Value, first and second derivative of a cubic scipy PPoly of 3 columns (c: (4, m, 3) in C order,
    breakpoints x) at t, and the piece: the reference's _ppoly_eval_one."""
    cdef Py_ssize_t lo = 0, hi = nx, mid
    while lo < hi:  # bisect_right
        mid = (lo + hi) // 2
        if t < x[mid]:
            hi = mid
        else:
            lo = mid + 1
    cdef Py_ssize_t i = min(max(lo - 1, 0), nx - 2)
    cdef double d = t - x[i]
    cdef double c3, c2, c1, c0
    cdef int k
    for k in range(3):
        c3 = c[(0 * m + i) * 3 + k]
        c2 = c[(1 * m + i) * 3 + k]
        c1 = c[(2 * m + i) * 3 + k]
        c0 = c[(3 * m + i) * 3 + k]
        val[k] = ((c3 * d + c2) * d + c1) * d + c0
        der[k] = (3.0 * c3 * d + 2.0 * c2) * d + c1
        acc[k] = 6.0 * c3 * d + 2.0 * c2
    piece[0] = i


cdef void _jexp3_rate(const double *r, const double *rd, double *out) noexcept:
    """planner.trajectory._jexp3_rate_term: (d/dt Jexp3(r)) r_dot."""
    cdef double rx = r[0], ry = r[1], rz = r[2], dx = rd[0], dy = rd[1], dz = rd[2]
    cdef double a2 = rx * rx + ry * ry + rz * rz
    cdef double a = sqrt(a2), s, c, c1, c2, k2
    if a > 1e-4:
        s, c = sin(a), cos(a)
        c1 = (2.0 * (1.0 - c) - a * s) / (a2 * a2)
        c2 = (3.0 * s - 2.0 * a - a * c) / (a2 * a2 * a)
        k2 = (a - s) / (a2 * a)
    else:
        c1 = 1.0 / 12.0 - a2 / 180.0
        c2 = -1.0 / 60.0 + a2 / 1260.0
        k2 = 1.0 / 6.0 - a2 / 120.0
    cdef double dpr = rx * dx + ry * dy + rz * dz
    cdef double cx = ry * dz - rz * dy, cy = rz * dx - rx * dz, cz = rx * dy - ry * dx
    cdef double ccx = ry * cz - rz * cy, ccy = rz * cx - rx * cz, ccz = rx * cy - ry * cx
    cdef double dcx = dy * cz - dz * cy, dcy = dz * cx - dx * cz, dcz = dx * cy - dy * cx
    out[0] = dpr * (c1 * cx + c2 * ccx) + k2 * dcx
    out[1] = dpr * (c1 * cy + c2 * ccy) + k2 * dcy
    out[2] = dpr * (c1 * cz + c2 * ccz) + k2 * dcz


cdef class SplineKernel:
    """planner.trajectory._SplinePiece.evaluate_one for three or more keypoints: the position spline, and
    R(t) = R_i exp(r_i(t)) with the body rate w_b = Jexp3(r) r_dot and acceleration
    w_b_dot = Jexp3(r) (r_ddot - Hlog3(exp r, w_b) w_b) (Jexp3(r) r_ddot + (d/dt Jexp3(r)) r_dot outside
    [min_angle, max_angle]), both turned into the world by R."""

    cdef object pc, px, rc, rx, R  # C-contiguous float64 copies of the splines' coefficients and breakpoints
    cdef Py_ssize_t pm, rm, npx, nrx
    cdef double t0, t1, min_angle, max_angle

    def __init__(self, double t0, double t1, pc, px, rc, rx, R, double min_angle, double max_angle) -> None:
        self.pc, self.px = np.ascontiguousarray(pc, dtype=np.float64), np.ascontiguousarray(px, dtype=np.float64)
        self.rc, self.rx = np.ascontiguousarray(rc, dtype=np.float64), np.ascontiguousarray(rx, dtype=np.float64)
        self.R = np.ascontiguousarray(R, dtype=np.float64)
        if (self.pc.ndim != 3 or self.pc.shape[0] != 4 or self.pc.shape[2] != 3 or self.rc.ndim != 3
                or self.px.ndim != 1 or self.rx.ndim != 1 or len(self.px) < 2 or len(self.rx) < 2 or not t1 > t0
                or self.rc.shape[0] != 4 or self.rc.shape[2] != 3 or self.pc.shape[1] != len(self.px) - 1
                or self.rc.shape[1] != len(self.rx) - 1 or self.R.shape != (len(self.rx), 3, 3)):
            raise ValueError("spline kernel: coefficients (4, m, 3), m + 1 >= 2 breakpoints, m + 1 rotations and "
                             "t1 > t0 expected")
        self.pm, self.rm = self.pc.shape[1], self.rc.shape[1]
        self.npx, self.nrx = len(self.px), len(self.rx)
        self.t0, self.t1, self.min_angle, self.max_angle = t0, t1, min_angle, max_angle

    def evaluate(self, double t) -> tuple:
        """(X, twist, accel) at time t, clamped to [t0, t1]."""
        t = min(max(t, self.t0), self.t1)
        X, twist, accel = _pose(), _vec(6), _vec(6)
        cdef double *x = _d(X)
        cdef double *tw = _d(twist)
        cdef double *ac = _d(accel)
        cdef double p[3]
        cdef double pd[3]
        cdef double pdd[3]
        cdef double rd[3]
        cdef double rdd[3]
        cdef double wb[3]
        cdef double ab[3]
        cdef double u[3]
        cdef double hw[3]
        cdef double jr[3]
        cdef Py_ssize_t i, piece
        cdef int k, j
        _ppoly(_d(self.pc), self.pm, _d(self.px), self.npx, t, p, pd, pdd, &piece)
        for k in range(3):
            x[4 * k + 3] = p[k]
            tw[k] = pd[k]
            ac[k] = pdd[k]
        r = _vec(3)
        cdef double *rp = _d(r)
        _ppoly(_d(self.rc), self.rm, _d(self.rx), self.nrx, t, rp, rd, rdd, &i)
        E = _c(_exp3(r), 9)
        J = _c(_jexp3(r), 9)
        cdef double *e = _d(E)
        cdef double *jm = _d(J)
        _mat3_vec(jm, 3, rd, wb)
        cdef double angle = sqrt(rp[0] * rp[0] + rp[1] * rp[1] + rp[2] * rp[2])
        if self.min_angle < angle < self.max_angle:
            w_b = _vec(3)
            for k in range(3):
                _d(w_b)[k] = wb[k]
            Hm = _c(_hlog3(E, w_b), 9)
            _mat3_vec(_d(Hm), 3, wb, hw)
            for k in range(3):
                u[k] = rdd[k] - hw[k]
            _mat3_vec(jm, 3, u, ab)
        else:
            _mat3_vec(jm, 3, rdd, u)
            _jexp3_rate(rp, rd, jr)
            for k in range(3):
                ab[k] = u[k] + jr[k]
        cdef double *Ri = _d(self.R) + 9 * i
        for k in range(3):
            for j in range(3):
                x[4 * k + j] = Ri[3 * k] * e[j] + Ri[3 * k + 1] * e[3 + j] + Ri[3 * k + 2] * e[6 + j]
        _mat3_vec(x, 4, wb, tw + 3)
        _mat3_vec(x, 4, ab, ac + 3)
        return X, twist, accel
