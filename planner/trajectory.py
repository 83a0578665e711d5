"""Piecewise SE(3) trajectories through keypoints, with exact world-frame rates and live replanning.

A trajectory has keypoints (t_k, X_k), k = 0..n-1, and one mode per segment [t_k, t_k+1]:

- ``"decoupled"`` / ``"screw"``: eq (2) / eq (3) of the paper with a time scaling s(t) (``"cubic"``,
  eq (1), or ``"quintic"``), so the pose stops (zero twist) at both keypoints of the segment;
- ``"smooth"``: consecutive smooth segments form one run through their keypoints with continuous
  velocity and acceleration: a C2 cubic spline on the position (scipy ``CubicSpline``) and a cubic
  spline on SO(3) (scipy ``RotationSpline``: rotation vectors relative to each keypoint are cubics,
  angular rate and acceleration continuous). Each run has prescribed end velocities: zero where it
  meets a trajectory end or a stopping segment, the current velocity where a replan starts it.

Twists are [p_dot, omega] and accelerations [p_ddot, omega_dot], both in the world frame.
Before the first and after the last keypoint the trajectory holds the end pose with zero rates.

Replanning (:meth:`Trajectory.replan`) samples the current pose X_c and twist V_c at t_now and
starts the new trajectory at (t_now, X_c). When V_c != 0 its first segment is a cubic Hermite blend
(position: cubic with p_dot(t_now) = V_c[:3]; orientation: cumulative cubic Bezier on SO(3),
Kim, Kim & Shin 1995, with omega(t_now) = V_c[3:]), or the first smooth run starts with V_c.
So neither pose nor velocity jump at t_now.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import pinocchio as pin
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline
from scipy.spatial.transform._rotation_spline import _compute_angular_acceleration, _compute_angular_rate

from .se3 import MODES as _SE3_MODES
from .se3 import Segment, check_pose, check_poses
from .timescaling import SCALINGS, get_scaling

try:  # the compiled twin of the single-time samples (planner/_trajectory_kernels.pyx, built on install)
    from planner import _trajectory_kernels as _kernels
except ImportError:  # pragma: no cover - a source tree whose extension was not built
    _kernels = None

NATIVE_AVAILABLE = _kernels is not None
"""Whether the compiled single-time samples (planner._trajectory_kernels) are importable: a trajectory built
while they are evaluates its decoupled and screw pieces and its smooth runs of three or more keypoints with them
(see ``evaluate_one``; a two-keypoint run and the blend that starts a replan in motion stay in numpy)."""

MODES = (*_SE3_MODES, "smooth")
_ZERO_TWIST_TOL = 1e-12
MIN_SEGMENT = 1e-6  # s: the shortest segment (a cubic over T has accelerations ~ 1/T^2)
_FEW = 16  # up to this many samples, smooth-mode rotation rates are evaluated with Pinocchio per sample
_HLOG3_MIN_ANGLE = 1e-2  # pin.Hlog3 is NaN at 0 and inaccurate below ~1e-3 rad; agrees with scipy to 1e-14 above
# Hlog3(exp r) differentiates log3, which wraps rotation vectors into [0, pi]: it is d/dt Jlog3 at r only for
# |r| < pi, and ill-conditioned near pi. A spline's r_i(t) can pass pi (consecutive keypoints nearly a half
# turn apart), so beyond this angle the acceleration uses the analytic d/dt Jexp3(r), valid for every r.
_HLOG3_MAX_ANGLE = 3.0


class _Piece(Protocol):
    t0: float
    t1: float

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def evaluate_one(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class _InterpPiece:
    """One decoupled/screw segment with a time scaling s(t) on [t0, t1]."""

    def __init__(self, t0: float, t1: float, X0: np.ndarray, X1: np.ndarray, mode: str, scaling: str) -> None:
        self.t0, self.t1 = float(t0), float(t1)
        self.segment = Segment(X0, X1, mode, checked=True)
        self.scaling = get_scaling(scaling)
        self._kernel = None if _kernels is None else _kernels.InterpKernel(
            self.t0, self.t1, scaling, _kernels.SegmentKernel(self.segment))

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s, sd, sdd = self.scaling(self.t0, self.t1, t)
        return self.segment.evaluate(s, sd, sdd)

    def evaluate_one(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate` at one time: (4, 4), (6,), (6,); compiled where built, the same to rounding as
        :meth:`evaluate_one_reference`."""
        if self._kernel is not None:
            return self._kernel.evaluate(float(t))
        return self.evaluate_one_reference(t)

    def evaluate_one_reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate` at one time in numpy, the reference: the time scaling runs in scalar arithmetic on a
        float t, with the same bits as on an array."""
        s, sd, sdd = self.scaling(self.t0, self.t1, float(t))
        return self.segment.evaluate_one(s, sd, sdd)


class _ClampedRotationSpline(RotationSpline):
    """scipy's RotationSpline with prescribed body angular rates at the first and last keypoint.

    scipy fixes the end rates to the chord rates log(R0^T R1)/dt; its solver takes the end rates from
    the first and last rows of its initial guess, which this subclass replaces. The first spline built in a
    process is checked against the requested rates (a guard against changed scipy internals).
    """

    _verified = False
    # scipy stops its solve for the knot rates after 10 iterations, silently: for steps near pi between
    # keypoints that left jumps of up to 34 % in the angular acceleration at knots; 100 converge (to 3e-8)
    MAX_ITER = 100

    def __init__(self, times: np.ndarray, rotations: Rotation, rate_start: np.ndarray, rate_end: np.ndarray) -> None:
        self._rate_start = np.asarray(rate_start, dtype=float)
        self._rate_end = np.asarray(rate_end, dtype=float)
        super().__init__(times, rotations)
        if not _ClampedRotationSpline._verified:
            got0, got1 = self(times[0], 1), self(times[-1], 1)
            scale = 1.0 + np.abs(self._rate_start).max() + np.abs(self._rate_end).max()
            if not (np.allclose(got0, self._rate_start, atol=1e-9 * scale)
                    and np.allclose(got1, self._rate_end, atol=1e-9 * scale)):
                raise RuntimeError("scipy RotationSpline ignored the end-rate conditions (changed internals?)")
            _ClampedRotationSpline._verified = True

    def _solve_for_angular_rates(self, dt, angular_rates, rotvecs):  # type: ignore[override]
        angular_rates = np.array(angular_rates, dtype=float)
        angular_rates[0] = self._rate_start
        angular_rates[-1] = self._rate_end
        return super()._solve_for_angular_rates(dt, angular_rates, rotvecs)


def _ppoly_eval(c: np.ndarray, x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Value, first and second derivative of a cubic scipy PPoly (c: (4, m, d), breakpoints x) at t; and the piece."""
    i = np.clip(np.searchsorted(x, t, side="right") - 1, 0, len(x) - 2)
    d = (t - x[i])[:, None]
    c3, c2, c1, c0 = c[0, i], c[1, i], c[2, i], c[3, i]
    return ((c3 * d + c2) * d + c1) * d + c0, (3.0 * c3 * d + 2.0 * c2) * d + c1, 6.0 * c3 * d + 2.0 * c2, i


def _ppoly_eval_one(c: np.ndarray, x: list[float], t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """:func:`_ppoly_eval` at one time t (breakpoints x as a list): the same arithmetic per coefficient."""
    i = min(max(bisect.bisect_right(x, t) - 1, 0), len(x) - 2)
    d = t - x[i]
    c3, c2, c1, c0 = c[0, i], c[1, i], c[2, i], c[3, i]
    return ((c3 * d + c2) * d + c1) * d + c0, (3.0 * c3 * d + 2.0 * c2) * d + c1, 6.0 * c3 * d + 2.0 * c2, i


class _SO3Hermite:
    """Cubic Hermite on SO(3) between (R0, w0) at t0 and (R1, w1) at t1 (w: body angular rates).

    Cumulative cubic Bezier form: with h = t1 - t0, tau = (t - t0)/h, control rotations
    q0 = R0, q1 = R0 exp(w0 h/3), q2 = R1 exp(-w1 h/3), q3 = R1 and a1 = w0 h/3, a2 = log(q1^T q2), a3 = w1 h/3:
    R(tau) = R0 exp(a1 b1) exp(a2 b2) exp(a3 b3), b1 = 1-(1-tau)^3, b2 = 3tau^2-2tau^3, b3 = tau^3.
    With P1 = R0, P2 = R0 E1, P3 = R0 E1 E2 and u_k = P_k a_k b_k': omega = sum u_k and
    omega_dot = sum_k (sum_{j<k} u_j) x u_k + P_k a_k b_k'' (world frame).
    """

    def __init__(self, t0: float, t1: float, R0: np.ndarray, R1: np.ndarray, w0: np.ndarray, w1: np.ndarray) -> None:
        self.t0, self.t1 = float(t0), float(t1)
        h = self.t1 - self.t0
        self.R0 = R0
        self.a1 = np.asarray(w0, dtype=float) * h / 3.0
        self.a3 = np.asarray(w1, dtype=float) * h / 3.0
        q1 = R0 @ pin.exp3(self.a1)
        q2 = R1 @ pin.exp3(-self.a3)
        self.a2 = np.asarray(pin.log3(q1.T @ q2), dtype=float)

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h = self.t1 - self.t0
        tau = np.clip((np.asarray(t, dtype=float) - self.t0) / h, 0.0, 1.0)
        om = 1.0 - tau
        b = (1.0 - om ** 3, tau * tau * (3.0 - 2.0 * tau), tau ** 3)
        bd = (3.0 * om * om / h, 6.0 * tau * om / h, 3.0 * tau * tau / h)
        bdd = (-6.0 * om / h ** 2, (6.0 - 12.0 * tau) / h ** 2, 6.0 * tau / h ** 2)
        n = len(tau)
        P = np.broadcast_to(self.R0, (n, 3, 3)).copy()
        omega = np.zeros((n, 3))
        alpha = np.zeros((n, 3))
        for a, bk, bdk, bddk in zip((self.a1, self.a2, self.a3), b, bd, bdd):
            Pa = P @ a  # (n, 3)
            u = Pa * bdk[:, None]
            alpha += np.cross(omega, u) + Pa * bddk[:, None]
            omega += u
            E = np.empty((n, 3, 3))
            for i in range(n):
                E[i] = pin.exp3(a * bk[i])
            P = P @ E
        return P, omega, alpha


def _jexp3_rate_term(r: np.ndarray, rd: np.ndarray) -> np.ndarray:
    """(d/dt Jexp3(r)) r_dot for one rotation vector r and its rate r_dot, in scalar arithmetic.

    With Jexp3(r) = I - k1 [r]x + k2 [r]x^2 (k1 = (1 - cos a)/a^2, k2 = (a - sin a)/a^3, a = |r|),
    differentiating and applying to r_dot gives
    (r . r_dot) (c1 (r x r_dot) + c2 r x (r x r_dot)) + k2 r_dot x (r x r_dot) with
    c1 = (2 (1 - cos a) - a sin a)/a^4 and c2 = (3 sin a - 2 a - a cos a)/a^5 (series below 1e-4 rad);
    the same quantity as scipy's ``_angular_acceleration_nonlinear_term``, without its per-call array cost.
    """
    rx, ry, rz = float(r[0]), float(r[1]), float(r[2])
    dx, dy, dz = float(rd[0]), float(rd[1]), float(rd[2])
    a2 = rx * rx + ry * ry + rz * rz
    a = math.sqrt(a2)
    if a > 1e-4:
        s, c = math.sin(a), math.cos(a)
        c1 = (2.0 * (1.0 - c) - a * s) / (a2 * a2)
        c2 = (3.0 * s - 2.0 * a - a * c) / (a2 * a2 * a)
        k2 = (a - s) / (a2 * a)
    else:
        c1 = 1.0 / 12.0 - a2 / 180.0
        c2 = -1.0 / 60.0 + a2 / 1260.0
        k2 = 1.0 / 6.0 - a2 / 120.0
    dp = rx * dx + ry * dy + rz * dz
    cx, cy, cz = ry * dz - rz * dy, rz * dx - rx * dz, rx * dy - ry * dx  # r x r_dot
    ccx, ccy, ccz = ry * cz - rz * cy, rz * cx - rx * cz, rx * cy - ry * cx  # r x (r x r_dot)
    dcx, dcy, dcz = dy * cz - dz * cy, dz * cx - dx * cz, dx * cy - dy * cx  # r_dot x (r x r_dot)
    return np.array([dp * (c1 * cx + c2 * ccx) + k2 * dcx,
                     dp * (c1 * cy + c2 * ccy) + k2 * dcy,
                     dp * (c1 * cz + c2 * ccz) + k2 * dcz])


class _SplinePiece:
    """A smooth run through keypoints (times, poses) with prescribed world twists at both ends.

    Position: scipy CubicSpline (C2, clamped to the end velocities). Orientation: for three or more keypoints
    scipy's RotationSpline, R(t) = R_i exp(r_i(t)) with cubic rotation vectors r_i, evaluated here from its
    polynomial coefficients (R via pin.exp3; body rate and acceleration by Pinocchio's Jexp3/Hlog3 for a few
    samples, by scipy's own vectorised formulas for many); for two
    keypoints the cumulative cubic Hermite :class:`_SO3Hermite`.
    """

    def __init__(self, times: np.ndarray, poses: np.ndarray, v_start: np.ndarray, v_end: np.ndarray) -> None:
        self.t0, self.t1 = float(times[0]), float(times[-1])
        pos = CubicSpline(times, poses[:, :3, 3], bc_type=((1, v_start[:3]), (1, v_end[:3])))
        self._pc, self._px = pos.c, pos.x
        self._px_list = pos.x.tolist()
        R = poses[:, :3, :3]
        w0 = R[0].T @ v_start[3:]  # body rates at the ends
        w1 = R[-1].T @ v_end[3:]
        self.rot: _SO3Hermite | None = None
        if len(times) == 2:
            self.rot = _SO3Hermite(times[0], times[1], R[0], R[1], w0, w1)
        else:
            spline = _ClampedRotationSpline(times, Rotation.from_matrix(R), w0, w1)
            self._rc, self._rx = spline.interpolator.c, spline.interpolator.x
            self._rx_list = self._rx.tolist()
            self._R = spline.rotations.as_matrix()
        self._kernel = None if _kernels is None or self.rot is not None else _kernels.SplineKernel(
            self.t0, self.t1, self._pc, self._px, self._rc, self._rx, self._R, _HLOG3_MIN_ANGLE, _HLOG3_MAX_ANGLE)

    def evaluate_one(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate` at one time: (4, 4), (6,), (6,); compiled where built (three or more keypoints), the
        same to rounding as :meth:`evaluate_one_reference`."""
        if self._kernel is not None:
            return self._kernel.evaluate(float(t))
        return self.evaluate_one_reference(t)

    def evaluate_one_reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate` at one time in numpy, the reference: the same arithmetic as a stack of few samples,
        without the stacks' overhead."""
        t = min(max(t, self.t0), self.t1)
        if self.rot is not None:
            Xs, Vs, As = self.evaluate(np.array([t]))
            return Xs[0], Vs[0], As[0]
        X = np.zeros((4, 4))
        X[3, 3] = 1.0
        twist = np.empty(6)
        accel = np.empty(6)
        X[:3, 3], twist[:3], accel[:3], _ = _ppoly_eval_one(self._pc, self._px_list, t)
        r, rd, rdd, i = _ppoly_eval_one(self._rc, self._rx_list, t)
        E = pin.exp3(r)
        J = pin.Jexp3(r)
        w_b = J @ rd
        if _HLOG3_MIN_ANGLE < np.linalg.norm(r) < _HLOG3_MAX_ANGLE:  # as in evaluate
            a_b = J @ (rdd - pin.Hlog3(E, w_b) @ w_b)
        else:
            a_b = J @ rdd + _jexp3_rate_term(r, rd)
        R = self._R[i] @ E
        X[:3, :3] = R
        twist[3:] = np.einsum("ij,j->i", R, w_b)
        accel[3:] = np.einsum("ij,j->i", R, a_b)
        return X, twist, accel

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t, dtype=float), self.t0, self.t1)
        n = len(t)
        X = np.zeros((n, 4, 4))
        X[:, 3, 3] = 1.0
        twist = np.empty((n, 6))
        accel = np.empty((n, 6))
        X[:, :3, 3], twist[:, :3], accel[:, :3], _ = _ppoly_eval(self._pc, self._px, t)
        if self.rot is not None:
            R, omega, alpha = self.rot.evaluate(t)
        else:
            r, rd, rdd, i = _ppoly_eval(self._rc, self._rx, t)
            E = np.empty((n, 3, 3))
            if n <= _FEW:
                # body rate w_b = Jexp3(r) r_dot; with d/dt Jlog3(exp r) = Hlog3(exp r, w_b) and Jlog3 = Jexp3^-1:
                # w_b_dot = Jexp3(r) (r_ddot - Hlog3(exp r, w_b) w_b). Hlog3 loses accuracy near r = 0 and
                # wraps beyond pi: there w_b_dot = Jexp3(r) r_ddot + (d/dt Jexp3(r)) r_dot, the second term by
                # _jexp3_rate_term.
                w_b = np.empty((n, 3))
                a_b = np.empty((n, 3))
                for k in range(n):
                    E[k] = pin.exp3(r[k])
                    J = pin.Jexp3(r[k])
                    w_b[k] = J @ rd[k]
                    if _HLOG3_MIN_ANGLE < np.linalg.norm(r[k]) < _HLOG3_MAX_ANGLE:
                        a_b[k] = J @ (rdd[k] - pin.Hlog3(E[k], w_b[k]) @ w_b[k])
                    else:
                        a_b[k] = J @ rdd[k] + _jexp3_rate_term(r[k], rd[k])
            else:  # scipy's own vectorised formulas for the same quantities
                for k in range(n):
                    E[k] = pin.exp3(r[k])
                w_b = _compute_angular_rate(r, rd)
                a_b = _compute_angular_acceleration(r, rd, rdd)
            R = self._R[i] @ E
            omega = np.einsum("nij,nj->ni", R, w_b)  # body -> world
            alpha = np.einsum("nij,nj->ni", R, a_b)  # d/dt(R w_b) = R w_b_dot
        X[:, :3, :3] = R
        twist[:, 3:] = omega
        accel[:, 3:] = alpha
        return X, twist, accel


def _one_time(t: object) -> float:
    """t as a finite float (a ``sample_shared`` time), or ValueError naming the problem."""
    try:
        tf = float(t)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"sample_shared takes one time (a number), got {type(t).__name__} "
                         f"{np.shape(t) if isinstance(t, np.ndarray) else ''}".rstrip()) from None
    if not math.isfinite(tf):
        raise ValueError("sample times contain NaN or infinity")
    return tf


def _check_times(times: Sequence[float] | np.ndarray, what: str = "times") -> np.ndarray:
    t = np.asarray(times, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"{what} must be a 1-D sequence, got shape {t.shape}")
    if len(t) < 2:
        raise ValueError(f"a trajectory needs at least two keypoints, got {len(t)}")
    if not np.isfinite(t).all():
        raise ValueError(f"{what} contain NaN or infinity")
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        k = int(np.argmax(dt <= 0.0))
        raise ValueError(f"{what} must be strictly increasing: t[{k}]={t[k]!r} >= t[{k + 1}]={t[k + 1]!r}")
    if np.any(dt < MIN_SEGMENT):
        k = int(np.argmax(dt < MIN_SEGMENT))
        raise ValueError(f"{what}: the segment from t[{k}]={t[k]!r} to t[{k + 1}]={t[k + 1]!r} is shorter than "
                         f"{MIN_SEGMENT:g} s (its rates would overflow)")
    return t


def _time(value: object, what: str) -> float:
    """A finite number of seconds as a float, or ValueError naming ``what``."""
    try:
        t = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number of seconds, got {value!r}") from None
    if not math.isfinite(t):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return t


def _check_poses(poses: Sequence[np.ndarray] | np.ndarray, n: int) -> np.ndarray:
    try:
        P = np.asarray(poses, dtype=float)
    except (TypeError, ValueError) as e:  # ragged lists, non-numbers
        raise ValueError(f"poses must be a sequence of 4x4 matrices: {e}") from None
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"poses must be a sequence of 4x4 matrices, got shape {P.shape}")
    if len(P) != n:
        raise ValueError(f"got {n} times but {len(P)} poses")
    return check_poses(P).copy()


def _per_segment(value: str | Sequence[str], n_seg: int, allowed: Sequence[str], what: str) -> list[str]:
    if isinstance(value, str):
        values = [value] * n_seg
    elif isinstance(value, Sequence):
        values = list(value)
    else:
        raise ValueError(f"{what} must be a string or a list of strings, got {value!r}")
    if len(values) != n_seg:
        raise ValueError(f"{what} list must have one entry per segment ({n_seg}), got {len(values)}")
    for v in values:
        if v not in allowed:
            raise ValueError(f"unknown {what} {v!r}; expected one of {list(allowed)}")
    return values


class Trajectory:
    """A piecewise SE(3) trajectory through keypoints; see the module docstring for the maths.

    Attributes: ``times`` (n,), ``poses`` (n, 4, 4), ``modes`` and ``scalings`` (one per segment),
    ``t0``, ``t_end`` and ``duration``. Build with :meth:`from_keypoints`, :meth:`hold` or :meth:`replan`.
    """

    def __init__(self, times: np.ndarray, poses: np.ndarray, modes: list[str], scalings: list[str],
                 v_start: np.ndarray | None = None) -> None:
        """Internal: use :meth:`from_keypoints`. Inputs must already be validated."""
        self.times = times
        self.poses = poses
        self.modes = modes
        self.scalings = scalings
        self.v_start = np.zeros(6) if v_start is None else np.asarray(v_start, dtype=float)
        self._pieces: list[_Piece] = []
        n_seg = len(times) - 1
        moving = bool(np.abs(self.v_start).max() > _ZERO_TWIST_TOL)
        i = 0
        while i < n_seg:
            v0 = self.v_start if i == 0 else np.zeros(6)
            if modes[i] == "smooth":
                j = i
                while j + 1 < n_seg and modes[j + 1] == "smooth":
                    j += 1
                self._pieces.append(_SplinePiece(times[i:j + 2], poses[i:j + 2], v0, np.zeros(6)))
                i = j + 1
            elif i == 0 and moving:
                self._pieces.append(_SplinePiece(times[:2], poses[:2], v0, np.zeros(6)))
                i += 1
            else:
                self._pieces.append(_InterpPiece(times[i], times[i + 1], poses[i], poses[i + 1], modes[i], scalings[i]))
                i += 1
        self._starts = np.array([p.t0 for p in self._pieces])
        self._start_list = self._starts.tolist()
        # the last two scalar samples (time, (X, twist, accel)), newest first: a control tick samples its own time
        # several times and, in between, a few other times (a gait's touchdown times and lookahead)
        self._recent: list[tuple[float, tuple[np.ndarray, np.ndarray, np.ndarray]]] = []

    @classmethod
    def from_keypoints(cls, times: Sequence[float] | np.ndarray, poses: Sequence[np.ndarray] | np.ndarray,
                       mode: str | Sequence[str] = "decoupled",
                       scaling: str | Sequence[str] = "cubic",
                       v_start: Sequence[float] | np.ndarray | None = None) -> "Trajectory":
        """A trajectory through (times[k], poses[k]).

        ``mode`` ("decoupled", "screw", "smooth") and ``scaling`` ("cubic", "quintic"; used by decoupled
        and screw segments) are one value for every segment or a list with one per segment.
        ``v_start``: the world twist [p_dot, omega] at times[0] (default zero); a non-zero one makes the
        first segment blend from it, as :meth:`replan` does.
        Raises ValueError for fewer than two keypoints, non-increasing or NaN times, a pose that is not
        a rigid transform, an unknown mode/scaling, or a v_start that is not 6 finite numbers.
        """
        t = _check_times(times)
        P = _check_poses(poses, len(t))
        modes = _per_segment(mode, len(t) - 1, MODES, "mode")
        scalings = _per_segment(scaling, len(t) - 1, tuple(SCALINGS), "scaling")
        if v_start is not None:
            v_start = np.array(v_start, dtype=float)
            if v_start.shape != (6,) or not np.isfinite(v_start).all():
                raise ValueError(f"v_start must be 6 finite numbers [p_dot, omega], got {v_start!r}")
        return cls(t, P, modes, scalings, v_start=v_start)

    @classmethod
    def hold(cls, pose: np.ndarray, t0: float = 0.0, duration: float = 1.0) -> "Trajectory":
        """A trajectory that stays at ``pose`` (zero twist) for all t."""
        X = check_pose(pose)
        t0 = _time(t0, "hold t0")
        return cls.from_keypoints([t0, t0 + _time(duration, "hold duration")], [X, X])

    @property
    def t0(self) -> float:
        """Time of the first keypoint."""
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        """Time of the last keypoint."""
        return float(self.times[-1])

    @property
    def duration(self) -> float:
        """t_end - t0."""
        return float(self.times[-1] - self.times[0])

    def sample(self, t: float | Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X, twist, accel) at t: shapes (4,4), (6,), (6,) for scalar t, (N,4,4), (N,6), (N,6) for N times.

        Outside [t0, t_end] the end pose is held with zero twist and acceleration.
        """
        if type(t) is float:  # the control loops' path (several samples of the same t per tick), without arrays
            if not math.isfinite(t):
                raise ValueError("sample times contain NaN or infinity")
            return self._sample_cached(t)
        ta = np.asarray(t, dtype=float)
        if ta.ndim > 1:
            raise ValueError(f"sample times must be a scalar or 1-D, got shape {ta.shape}")
        if not np.isfinite(ta).all():
            raise ValueError("sample times contain NaN or infinity")
        if ta.ndim == 0:
            return self._sample_cached(float(ta))
        ta = np.atleast_1d(ta)
        n = len(ta)
        X = np.empty((n, 4, 4))
        V = np.zeros((n, 6))
        A = np.zeros((n, 6))
        tc = np.clip(ta, self.times[0], self.times[-1])
        idx = np.clip(np.searchsorted(self._starts, tc, side="right") - 1, 0, len(self._pieces) - 1)
        for k in np.unique(idx):
            sel = np.nonzero(idx == k)[0]
            X[sel], V[sel], A[sel] = self._pieces[k].evaluate(tc[sel])
        before = ta <= self.times[0]
        after = ta >= self.times[-1]
        X[before] = self.poses[0]
        X[after] = self.poses[-1]
        outside = (ta < self.times[0]) | (ta > self.times[-1])
        V[outside] = 0.0
        A[outside] = 0.0
        return X, V, A

    def sample_shared(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`sample` at one time t, as read-only arrays that the trajectory keeps (for the last two times
        sampled) and hands out again for the same t: a control loop's several samples of one tick, without the
        copies. Copy them to change them."""
        return self._sample_recent(_one_time(t))

    def __getstate__(self) -> dict:
        """A copy or a pickle leaves the kept samples behind (they are read-only, and copies would not be)."""
        state = self.__dict__.copy()
        state["_recent"] = []
        return state

    def _sample_cached(self, tf: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of :meth:`_sample_recent` at the finite time tf."""
        X0, V0, A0 = self._sample_recent(tf)
        return X0.copy(), V0.copy(), A0.copy()

    def _sample_recent(self, tf: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_sample_one` at the finite time tf, read-only, keeping the last two scalar samples."""
        recent = self._recent
        for k, (tk, out) in enumerate(recent):
            if tk == tf:
                if k:
                    recent.insert(0, recent.pop(k))
                break
        else:
            out = self._sample_one(tf)
            for a in out:
                a.flags.writeable = False
            recent.insert(0, (tf, out))
            del recent[2:]
        return out

    def _sample_one(self, tf: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X, twist, accel) at one finite time tf (end poses held outside [t0, t_end])."""
        tc = min(max(tf, self.t0), self.t_end)
        k = min(max(bisect.bisect_right(self._start_list, tc) - 1, 0), len(self._pieces) - 1)
        piece = self._pieces[k]
        X, V, A = piece.evaluate_one(tc)
        if tf <= self.t0 or tf >= self.t_end:
            X = (self.poses[0] if tf <= self.t0 else self.poses[-1]).copy()
            if tf < self.t0 or tf > self.t_end:
                return X, np.zeros(6), np.zeros(6)
        return X, V, A

    def replan(self, t_now: float, times: Sequence[float] | np.ndarray, poses: Sequence[np.ndarray] | np.ndarray,
               mode: str | Sequence[str] = "decoupled", scaling: str | Sequence[str] = "cubic") -> "Trajectory":
        """A new trajectory that starts at this one's sampled pose and twist at ``t_now``.

        ``times`` (absolute, all > t_now, increasing) and ``poses`` are the new keypoints; the new
        trajectory's keypoints are [(t_now, X(t_now))] + new ones, so there is one segment per new
        keypoint and ``mode``/``scaling`` lists have len(times) entries. If the current twist is
        non-zero the first segment blends from it (see the module docstring), so pose and velocity
        are continuous at t_now.
        """
        t_now = _time(t_now, "t_now")
        new_t = np.atleast_1d(np.asarray(times, dtype=float))
        if new_t.ndim != 1:
            raise ValueError(f"replan times must be a scalar or a 1-D sequence, got shape {new_t.shape}")
        if len(new_t) < 1:
            raise ValueError("replan needs at least one new keypoint")
        try:  # one pose may be given as a 4x4 matrix
            one = np.ndim(poses) == 2
        except ValueError:  # ragged: _check_poses names it
            one = False
        P_new = _check_poses([poses] if one else poses, len(new_t))
        X, V, _ = self.sample(float(t_now))
        t = _check_times(np.concatenate([[float(t_now)], new_t]), "replan times (t_now followed by the new times)")
        P = _check_poses(np.concatenate([X[None], P_new]), len(t))
        modes = _per_segment(mode, len(t) - 1, MODES, "mode")
        scalings = _per_segment(scaling, len(t) - 1, tuple(SCALINGS), "scaling")
        return Trajectory(t, P, modes, scalings, v_start=V)

    def __repr__(self) -> str:
        return (f"Trajectory({len(self.times)} keypoints, t0={self.t0:g}, duration={self.duration:g}, "
                f"modes={sorted(set(self.modes))})")


class HoldTrajectory:
    """A constant pose: ``sample(t) = (X, 0, 0)`` for every t (what holding a pose means to the controller)."""

    def __init__(self, X: np.ndarray) -> None:
        self.X = X
        self.duration = 0.0

    @property
    def X(self) -> np.ndarray:
        """The pose held (read-only: assign a new one to change it)."""
        return self._X

    @X.setter
    def X(self, value: np.ndarray) -> None:
        X = check_pose(value, "hold pose").copy()
        X.flags.writeable = False
        zero = np.zeros(6)
        zero.flags.writeable = False
        self._X, self._shared = X, (X, zero, zero)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X, zero twist, zero acceleration), fresh arrays."""
        return self._X.copy(), np.zeros(6), np.zeros(6)

    def sample_shared(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`sample` as read-only arrays, the same ones at every t (see :meth:`Trajectory.sample_shared`)."""
        _one_time(t)
        return self._shared

    def __reduce__(self) -> tuple:
        """A copy or a pickle is a hold of the same pose, built again (its arrays read-only)."""
        return type(self), (self._X.copy(),)


class QueuedTrajectory:
    """Plans queued behind a running one: ``parts[0]`` until ``switches[0]``, then ``parts[1]`` until
    ``switches[1]``, and so on; each queued part is the previous one's ``replan(switch, times, poses, ...)``,
    so pose and twist are continuous at every switch.

    What a keypoint command with a later start means while a trajectory runs: the running motion goes on
    (it holds its end pose if it ends first), and the new keypoints follow from wherever it is at the start.
    Queuing behind a ``QueuedTrajectory`` keeps one flat list (sampling bisects the switch times); a new
    switch at or before a queued one drops that queued part and everything after it.
    """

    def __init__(self, running: "Trajectory | QueuedTrajectory", t_switch: float,
                 times: Sequence[float] | np.ndarray, poses: Sequence[np.ndarray] | np.ndarray,
                 mode: str | Sequence[str] = "decoupled", scaling: str | Sequence[str] = "cubic") -> None:
        t_switch = _time(t_switch, "t_switch")
        if isinstance(running, QueuedTrajectory):
            k = bisect.bisect_left(running.switches, t_switch)  # the parts that start before the new switch
            parts, switches = running.parts[:k + 1], running.switches[:k]
        else:
            parts, switches = [running], []
        self.parts: list[Trajectory] = [*parts, parts[-1].replan(t_switch, times, poses, mode=mode, scaling=scaling)]
        self.switches: list[float] = [*switches, t_switch]

    @property
    def queued(self) -> "Trajectory":
        """The last queued part (the newest keypoints)."""
        return self.parts[-1]

    @property
    def t_switch(self) -> float:
        """The last switch time (when the newest keypoints start)."""
        return self.switches[-1]

    @property
    def t0(self) -> float:
        """The running trajectory's first time."""
        return self.parts[0].t0

    @property
    def t_end(self) -> float:
        """The last queued part's last keypoint."""
        return self.parts[-1].t_end

    @property
    def duration(self) -> float:
        """t_end - t0."""
        return self.t_end - self.t0

    def part_at(self, t: float) -> "Trajectory":
        """The part that holds at time t (the later one at a switch)."""
        return self.parts[bisect.bisect_right(self.switches, t)]

    def since(self, t: float) -> "Trajectory | QueuedTrajectory":
        """The same motion from time t on, without the parts that ended before it (a plain ``Trajectory``
        once every switch has passed)."""
        k = bisect.bisect_right(self.switches, t)
        if k == len(self.switches):
            return self.parts[-1]
        out = object.__new__(QueuedTrajectory)
        out.parts, out.switches = self.parts[k:], self.switches[k:]
        return out

    def sample(self, t: float | Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X, twist, accel) of the part that holds at each time (shapes as :meth:`Trajectory.sample`)."""
        ta = np.asarray(t, dtype=float)
        if ta.ndim == 0:
            tf = float(ta)
            if not math.isfinite(tf):
                raise ValueError("sample times contain NaN or infinity")
            return self.part_at(tf).sample(tf)
        if ta.ndim > 1:
            raise ValueError(f"sample times must be a scalar or 1-D, got shape {ta.shape}")
        if not np.isfinite(ta).all():
            raise ValueError("sample times contain NaN or infinity")
        n = len(ta)
        X, V, A = np.empty((n, 4, 4)), np.empty((n, 6)), np.empty((n, 6))
        which = np.searchsorted(np.asarray(self.switches), ta, side="right")
        for k in np.unique(which):
            sel = which == k
            X[sel], V[sel], A[sel] = self.parts[k].sample(ta[sel])
        return X, V, A

    def sample_shared(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`Trajectory.sample_shared` of the part that holds at time t."""
        tf = _one_time(t)
        return shared_sampler(self.part_at(tf))(tf)  # a part's own sample(), where a subclass overrides it

    def replan(self, t_now: float, times: Sequence[float] | np.ndarray, poses: Sequence[np.ndarray] | np.ndarray,
               mode: str | Sequence[str] = "decoupled", scaling: str | Sequence[str] = "cubic") -> Trajectory:
        """A new plan from the pose and twist at ``t_now`` (the parts queued after ``t_now`` are dropped)."""
        return self.part_at(t_now).replan(t_now, times, poses, mode=mode, scaling=scaling)

    def __repr__(self) -> str:
        return f"QueuedTrajectory({len(self.parts)} parts, switches at {[round(t, 6) for t in self.switches]})"


PLANNED = (Trajectory, QueuedTrajectory, HoldTrajectory)
"""The planner's trajectories: their ``sample(t)`` gives fresh arrays, a rigid pose and finite rates, so a
controller may take those samples without checking them again (a user's own ``sample`` is checked); their
``sample_shared(t)`` the same values, read-only and not copied."""


def is_planned_sampler(fn: object) -> bool:
    """Whether ``fn`` is the ``sample`` or ``sample_shared`` method of one of the :data:`PLANNED` trajectories, as
    they define it (not a subclass's override)."""
    owner = getattr(fn, "__self__", None)
    func = getattr(fn, "__func__", None)
    return isinstance(owner, PLANNED) and any(func is cls.sample or func is cls.sample_shared for cls in PLANNED)


def shared_sampler(traj: object) -> Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``traj.sample_shared`` where ``traj`` is one of the :data:`PLANNED` trajectories whose ``sample`` is the
    planner's own (read-only samples, not copied), else ``traj.sample`` (a subclass's override, a user's object)."""
    if is_planned_sampler(getattr(traj, "sample", None)) and is_planned_sampler(getattr(traj, "sample_shared", None)):
        return traj.sample_shared  # type: ignore[attr-defined]
    return traj.sample  # type: ignore[attr-defined]
