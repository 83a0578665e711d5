# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled twin of the gait scheduler's per-tick arithmetic: control/gait.py, the reference, whose docstrings
state the maths.

Each function does what its reference in control/gait.py does, operation for operation: the same products,
sums, powers and comparisons in the same order, built without fused multiply-adds (setup.py: -ffp-contract=off)
and with libm's pow called for every power, as Python's ``**`` calls it (-fno-builtin-pow). So the answers are
the reference's bit for bit; tests/control/test_gait_kernels.py holds each against it. What it saves is numpy's
overhead on arrays of 2 to 12 entries, which was most of the gait's cost.

The scheduler calls these when :attr:`control.gait.GaitScheduler.native` is True and this module is built.
"""

cimport numpy as cnp
from libc.math cimport hypot, pow, sqrt

import numpy as np

from models._arrays cimport _contiguous as _c, _d, _zeros1, _zeros2

cnp.import_array()

cdef double GRAVITY = 9.81  # control.description.GRAVITY
cdef int CONSTRAIN_ROUNDS = 20  # control.gait.constrain_foothold's rounds before its grid
cdef int KEEP_OUT_ROUNDS = 4  # control.gait.keep_out_of's rounds


cdef inline const double* _p(object a) noexcept:
    return <const double*>cnp.PyArray_DATA(<cnp.ndarray>a)


def planned_com(X, twist, accel, double cx, double cy):
    """control.gait.planned_com: the planned COM's ground point P = p + R [c_x, c_y, 0] and its rates P', P''
    (xy), as the tuple (P_x, P_y, P'_x, P'_y, P''_x, P''_y)."""
    X, twist, accel = _c(X, 16), _c(twist, 6), _c(accel, 6)
    cdef const double *x = _p(X)
    cdef const double *tw = _p(twist)
    cdef const double *ac = _p(accel)
    cdef double r0 = x[0] * cx + x[1] * cy
    cdef double r1 = x[4] * cx + x[5] * cy
    cdef double r2 = x[8] * cx + x[9] * cy
    cdef double w0 = tw[3], w1 = tw[4], w2 = tw[5]
    cdef double wr0 = w1 * r2 - w2 * r1
    cdef double wr1 = w2 * r0 - w0 * r2
    cdef double wr2 = w0 * r1 - w1 * r0
    cdef double ar0 = ac[4] * r2 - ac[5] * r1
    cdef double ar1 = ac[5] * r0 - ac[3] * r2
    cdef double wwr0 = w1 * wr2 - w2 * wr1
    cdef double wwr1 = w2 * wr0 - w0 * wr2
    return (x[3] + r0, x[7] + r1, tw[0] + wr0, tw[1] + wr1, ac[0] + ar0 + wwr0, ac[1] + ar1 + wwr1)


cdef inline void _clip(double *q, double cx, double cy, double reach) noexcept:
    """q <- the reach disc's clip of q (constrain_foothold's clip)."""
    cdef double dx = q[0] - cx, dy = q[1] - cy
    cdef double n = hypot(dx, dy)
    if not n <= reach:
        q[0] = cx + dx * (reach / n)
        q[1] = cy + dy * (reach / n)


def foothold_xy(X_td, twist_td, double nom_x, double nom_y, double err_x, double err_y, double t_stance,
                twist_measured, twist_desired, double position_gain, double height, double capture_gain,
                double reach, hold, foothold, int leg, object in_swing, object stale, double min_separation,
                object boxes, double margin):
    """control.gait.GaitScheduler._plan_foothold's xy: the Raibert foothold with the capture-point term
    (raibert_foothold) under the hip predicted with the tracking error, the reach disc and the separation from
    the other feet (constrain_foothold, its rounds), then the keep-out boxes (keep_out_of, ``boxes`` a sequence
    of (x_min, x_max, y_min, y_max), each a sequence of floats). Returns (x, y), or None where the rounds do not
    settle and the reference's grid decides."""
    X_td, twist_td, twist_measured, twist_desired = _c(X_td, 16), _c(twist_td, 6), _c(twist_measured, 6), \
        _c(twist_desired, 6)
    hold, foothold = _c(hold, 12), _c(foothold, 12)
    cdef const double *x = _p(X_td)
    cdef const double *tw = _p(twist_td)
    cdef const double *vm = _p(twist_measured)
    cdef const double *vd = _p(twist_desired)
    cdef const double *hp = _p(hold)
    cdef const double *fp = _p(foothold)
    # the hip at touchdown, the planned pose moved by the error e = (err_x, err_y, 0)
    cdef double p0 = x[3] + err_x, p1 = x[7] + err_y
    cdef double r0 = x[0] * nom_x + x[1] * nom_y
    cdef double r1 = x[4] * nom_x + x[5] * nom_y
    cdef double r2 = x[8] * nom_x + x[9] * nom_y
    cdef double hip0 = p0 + r0, hip1 = p1 + r1
    cdef double vh0 = tw[0] + (tw[4] * r2 - tw[5] * r1)
    cdef double vh1 = tw[1] + (tw[5] * r0 - tw[3] * r2)
    cdef double vd0 = vd[0] - position_gain * err_x, vd1 = vd[1] - position_gain * err_y
    cdef double dv0 = vm[0] - vd0, dv1 = vm[1] - vd1
    cdef double half = 0.5 * t_stance, root = sqrt(height / GRAVITY)
    cdef double q[2]
    q[0] = hip0 + vh0 * half + capture_gain * dv0 * root
    q[1] = hip1 + vh1 * half + capture_gain * dv1 * root
    cdef double c0 = r0 + p0, c1 = r1 + p1  # the centre of the reach disc
    # the other feet: stance legs at their hold points, swing legs at their footholds unless not planned yet
    cdef double ox[4]
    cdef double oy[4]
    cdef int n_other = 0, j, k, rounds
    cdef bint swinging
    for j in range(4):
        if j == leg:
            continue
        swinging = bool(in_swing[j])
        if swinging and bool(stale[j]):
            continue
        ox[n_other] = fp[3 * j] if swinging else hp[3 * j]
        oy[n_other] = fp[3 * j + 1] if swinging else hp[3 * j + 1]
        n_other += 1
    cdef double sep = min_separation * (1.0 + 1e-9), dx, dy, n
    cdef bint ok = False
    _clip(q, c0, c1, reach)
    for rounds in range(CONSTRAIN_ROUNDS):
        ok = True
        for k in range(n_other):
            if not hypot(ox[k] - q[0], oy[k] - q[1]) >= min_separation:
                ok = False
                break
        if ok:
            break
        for k in range(n_other):
            dx = q[0] - ox[k]
            dy = q[1] - oy[k]
            n = hypot(dx, dy)
            if n < min_separation:
                if n < 1e-12:
                    if hypot(c0 - ox[k], c1 - oy[k]) > 1e-12:
                        dx = c0 - ox[k]
                        dy = c1 - oy[k]
                    else:
                        dx = 1.0
                        dy = 0.0
                    n = hypot(dx, dy)
                q[0] = ox[k] + dx * (sep / n)
                q[1] = oy[k] + dy * (sep / n)
                _clip(q, c0, c1, reach)
    if not ok:
        return None
    cdef double b0, b1, b2, b3, g, best
    cdef int kb
    cdef bint inside
    if boxes:
        for rounds in range(KEEP_OUT_ROUNDS):
            inside = False
            for box in boxes:
                b0 = box[0] + (-margin)
                b1 = box[1] + margin
                b2 = box[2] + (-margin)
                b3 = box[3] + margin
                if b0 < q[0] < b1 and b2 < q[1] < b3:
                    inside = True
                    best = q[0] - b0
                    kb = 0
                    g = b1 - q[0]
                    if g < best:
                        best, kb = g, 1
                    g = q[1] - b2
                    if g < best:
                        best, kb = g, 2
                    g = b3 - q[1]
                    if g < best:
                        best, kb = g, 3
                    if kb == 0:
                        q[0] = b0
                    elif kb == 1:
                        q[0] = b1
                    elif kb == 2:
                        q[1] = b2
                    else:
                        q[1] = b3
            if not inside:
                break
    return q[0], q[1]


cdef inline void _quintic(double s, double *q) noexcept:
    """control.gait.quintic_blend: q(s), q'(s), q''(s)."""
    if s <= 0.0:
        q[0] = 0.0
        q[1] = 0.0
        q[2] = 0.0
    elif s >= 1.0:
        q[0] = 1.0
        q[1] = 0.0
        q[2] = 0.0
    else:
        q[0] = pow(s, 3.0) * (10.0 - 15.0 * s + 6.0 * s * s)
        q[1] = 30.0 * s * s * pow(1.0 - s, 2.0)
        q[2] = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s)


cdef inline void _bump(double s, double *b) noexcept:
    """control.gait.bump: b(s), b'(s), b''(s)."""
    cdef double u, du
    if s <= 0.0 or s >= 1.0:
        b[0] = 0.0
        b[1] = 0.0
        b[2] = 0.0
    else:
        u = s * (1.0 - s)
        du = 1.0 - 2.0 * s
        b[0] = 64.0 * pow(u, 3.0)
        b[1] = 192.0 * u * u * du
        b[2] = 384.0 * u * du * du - 384.0 * u * u


cdef void _swing(const double *p0, const double *pf, double clearance, double duration, double s,
                 double touchdown_speed, double *p, double *v, double *a) noexcept:
    """control.gait._swing_trajectory into p, v, a (3 each)."""
    cdef double ez[3]
    ez[0] = 0.0
    ez[1] = 0.0
    ez[2] = 1.0
    cdef int k
    cdef double q[3]
    cdef double b[3]
    cdef double h, d, sc, w, g0, g1, g2, up, dup, ddup, d2
    if s > 1.0:
        h = touchdown_speed * (s - 1.0) * duration
        for k in range(3):
            p[k] = pf[k] - h * ez[k]
            v[k] = -touchdown_speed * ez[k]
            a[k] = 0.0
        return
    _quintic(s, q)
    _bump(s, b)
    sc = min(max(s, 0.0), 1.0)
    w = touchdown_speed * duration
    if s > 0.0:
        g0 = pow(sc, 3.0) - pow(sc, 4.0)
        g1 = 3.0 * pow(sc, 2.0) - 4.0 * pow(sc, 3.0)
        g2 = 6.0 * sc - 12.0 * pow(sc, 2.0)
    else:
        g0 = g1 = g2 = 0.0
    up = clearance * b[0] + w * g0
    dup = clearance * b[1] + w * g1
    ddup = clearance * b[2] + w * g2
    d2 = pow(duration, 2.0)
    for k in range(3):
        d = pf[k] - p0[k]
        p[k] = p0[k] + d * q[0] + up * ez[k]
        v[k] = (d * q[1] + dup * ez[k]) / duration
        a[k] = (d * q[2] + ddup * ez[k]) / d2


def swing_outputs(hold, lo_pos, foothold, object in_swing, object t_lo, double t, double swing_duration,
                  double clearance, double touchdown_speed):
    """control.gait.GaitScheduler's swing outputs: (foot_pos, foot_vel, foot_acc, foothold, swing_phase), the
    stance legs at their hold points at rest, each swing leg i on its swing trajectory at
    s = max(0, (t - t_lo[i]) / T_swing) from lo_pos[i] to foothold[i] (arrays (4, 3); in_swing and t_lo
    sequences of 4)."""
    if not swing_duration > 0.0:
        raise ValueError(f"swing duration must be > 0, got {swing_duration!r}")
    hold, lo_pos, foothold = _c(hold, 12), _c(lo_pos, 12), _c(foothold, 12)
    cdef const double *hp = _p(hold)
    cdef const double *lp = _p(lo_pos)
    cdef const double *fp = _p(foothold)
    pos, vel, acc = _zeros2(4, 3, 0), _zeros2(4, 3, 0), _zeros2(4, 3, 0)
    fh, phase = _zeros2(4, 3, 0), _zeros1(4)
    cdef double *po = _d(pos)
    cdef double *vo = _d(vel)
    cdef double *ao = _d(acc)
    cdef double *fo = _d(fh)
    cdef double *so = _d(phase)
    cdef int i, k
    cdef double s
    for i in range(4):
        if not in_swing[i]:
            for k in range(3):
                po[3 * i + k] = hp[3 * i + k]
                fo[3 * i + k] = hp[3 * i + k]
            continue
        s = max(0.0, (t - <double>t_lo[i]) / swing_duration)
        so[i] = min(1.0, s)
        _swing(lp + 3 * i, fp + 3 * i, clearance, swing_duration, s, touchdown_speed,
               po + 3 * i, vo + 3 * i, ao + 3 * i)
        for k in range(3):
            fo[3 * i + k] = fp[3 * i + k]
    return pos, vel, acc, fh, phase
