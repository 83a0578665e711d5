"""Frame pose task: a frame tracks a planned pose with PD feedback plus the planner's feed-forward.

Desired acceleration (world-aligned, [linear; angular]):
  a* = a_ff + K_p e + K_d (twist_ff - twist) + K_i integral(e) dt,
  e  = [p_d - p ; R log3(R^T R_d)],
the SE(3) error log6(X^-1 X_d) with its translation taken as the world position difference (log6's own linear
part mixes the rotation error into the translation, which would make masked rows such as the base's x and y
depend on its orientation error). Rows: J vdot = a* - Jdot v, restricted to the selected directions.
The integral term (off by default) removes the steady error of an unknown constant load; its contribution is
clamped to ``integral_limit`` (anti-windup).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from control.description import Workspace
from control.tasks.base import Task, TaskRows, native
from planner.se3 import ROTATION_TOL, rigid_transform_errors

ALL_DIRECTIONS = (0, 1, 2, 3, 4, 5)


_ROWS: dict[tuple[int, ...], slice | list[int]] = {}


def _rows_of(directions: tuple[int, ...]) -> slice | list[int]:
    """The rows of ``directions`` in [linear; angular]: a slice when they are consecutive (a view, no copy)."""
    rows = _ROWS.get(directions)
    if rows is None:
        d = list(directions)
        consecutive = d == list(range(d[0], d[0] + len(d)))
        rows = _ROWS[directions] = slice(d[0], d[0] + len(d)) if consecutive else d
    return rows


def pose_error(X: np.ndarray, X_des: np.ndarray) -> np.ndarray:
    """[p_d - p; R log3(R^T R_d)] in the world frame (Pinocchio's log3 of the relative rotation).

    R^T R_d and R log3(.) are summed in index order in Python floats, where numpy's BLAS would round its own way,
    so that the compiled twin ``control._task_kernels.pose_error`` gives the same bits."""
    X, X_des = np.asarray(X, dtype=float), np.asarray(X_des, dtype=float)
    if X.shape != (4, 4) or X_des.shape != (4, 4):
        raise ValueError(f"pose_error takes two 4x4 poses, got shapes {X.shape} and {X_des.shape}")
    (r00, r01, r02, px), (r10, r11, r12, py), (r20, r21, r22, pz) = X[:3].tolist()
    (d00, d01, d02, qx), (d10, d11, d12, qy), (d20, d21, d22, qz) = X_des[:3].tolist()
    rel = np.array([[r00 * d00 + r10 * d10 + r20 * d20, r00 * d01 + r10 * d11 + r20 * d21, r00 * d02 + r10 * d12 + r20 * d22],
                    [r01 * d00 + r11 * d10 + r21 * d20, r01 * d01 + r11 * d11 + r21 * d21, r01 * d02 + r11 * d12 + r21 * d22],
                    [r02 * d00 + r12 * d10 + r22 * d20, r02 * d01 + r12 * d11 + r22 * d21, r02 * d02 + r12 * d12 + r22 * d22]])
    w0, w1, w2 = pin.log3(rel).tolist()
    return np.array([qx - px, qy - py, qz - pz, r00 * w0 + r01 * w1 + r02 * w2, r10 * w0 + r11 * w1 + r12 * w2,
                     r20 * w0 + r21 * w1 + r22 * w2])


@dataclass
class FramePose(Task):
    """Track the pose of one Pinocchio frame in selected world directions (0-2 linear, 3-5 angular)."""

    frame: int
    name: str = "frame_pose"
    kp: tuple[float, float] = (100.0, 100.0)  # (linear, angular)
    kd: tuple[float, float] = (20.0, 20.0)
    directions: tuple[int, ...] = ALL_DIRECTIONS
    weight: float = 1.0
    ki: tuple[float, float] = (0.0, 0.0)
    integral_limit: float = 60.0  # m/s^2 (rad/s^2) of the integral term at most
    target: np.ndarray = field(default_factory=lambda: np.eye(4))
    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    accel: np.ndarray = field(default_factory=lambda: np.zeros(6))
    last_error: np.ndarray = field(default_factory=lambda: np.zeros(6))
    integral: np.ndarray = field(default_factory=lambda: np.zeros(6))
    last_time: float | None = None
    _gain_key: tuple | None = field(default=None, init=False, repr=False, compare=False)
    _gain: tuple = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.directions or any(d not in ALL_DIRECTIONS for d in self.directions) \
                or len(set(self.directions)) != len(self.directions):
            raise ValueError(f"frame task directions must be a non-empty subset of 0..5 without repeats, "
                             f"got {self.directions}")
        self.directions = tuple(int(d) for d in self.directions)

    def set_target(self, X: np.ndarray, twist: np.ndarray | None = None, accel: np.ndarray | None = None,
                   checked: bool = False) -> None:
        """Desired pose (4x4, world), twist and acceleration ([linear; angular], world).

        ``checked``: X is a finite float rigid transform and the rates finite float 6-vectors (a planner
        ``Trajectory``'s samples, as the whole-body controller passes them); they are kept as given, unchecked."""
        if checked:
            self.target, self.twist, self.accel = X, twist, accel
            return
        X = np.asarray(X, dtype=float)
        if X.shape != (4, 4) or not np.isfinite(X).all():
            raise ValueError(f"{self.name}: target must be a finite 4x4 pose")
        bottom, ortho, det = rigid_transform_errors(X)
        if bottom > ROTATION_TOL:
            raise ValueError(f"{self.name}: target's last row must be [0, 0, 0, 1], got {X[3].tolist()}")
        if ortho > ROTATION_TOL or det < 0.0:
            raise ValueError(f"{self.name}: target's rotation part is not a rotation matrix")
        rates = self._rate(twist, "twist"), self._rate(accel, "accel")
        self.target = X
        self.twist, self.accel = rates

    def share_target(self, other: "FramePose") -> None:
        """Track ``other``'s target, twist and acceleration (already checked by its :meth:`set_target`): two tasks
        on one planned pose, such as the base's height and its x and y in different levels."""
        self.target, self.twist, self.accel = other.target, other.twist, other.accel

    def _rate(self, value: np.ndarray | None, what: str) -> np.ndarray:
        """A finite (6,) [linear; angular] vector (zeros for None), or ValueError naming it."""
        if value is None:
            return np.zeros(6)
        out = np.asarray(value, dtype=float)
        if out.shape != (6,) or not np.isfinite(out).all():
            raise ValueError(f"{self.name}: target {what} must be a finite 6-vector [linear; angular], "
                             f"got shape {out.shape}" + ("" if out.shape != (6,) else " with NaN or inf"))
        return out

    def desired_acceleration(self, ws: Workspace) -> np.ndarray:
        """a* = a_ff + Kp e + Kd (twist_ff - twist) (+ the integral term), world-aligned."""
        e, kp, kd, term = self._feedback(ws)
        a = self.accel + kp * e + kd * (self.twist - ws.frame_twist(self.frame))
        return a if term is None else a + term

    def _feedback(self, ws: Workspace) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """(e, Kp, Kd, integral term) of this tick, keeping e as ``last_error`` and advancing the integral: the
        integral term is K_i integral(e) dt, clamped to ``integral_limit`` (anti-windup: the integral keeps what
        the clamp lets through), after adding e over the time since the last tick (at most 10 ms); None without
        an integral gain."""
        e = self._error(ws)
        self.last_error = e
        kp, kd, ki, integrating, on, ki_div = self._gains()
        term = None
        if integrating:
            dt = 0.0 if self.last_time is None else min(max(ws.t - self.last_time, 0.0), 0.01)
            lim = self.integral_limit
            k = native(ws)
            out = None
            if k is not None:
                try:
                    out = k.frame_integral(self.integral, e, dt, ki, float(lim), on, ki_div)
                except TypeError:  # an integral other than a float64 6-vector: numpy's arithmetic converts it
                    pass
            if out is not None:
                term, self.integral = out
            else:
                self.integral += e * dt
                term = np.minimum(np.maximum(ki * self.integral, -lim), lim)  # np.clip's values, without its overhead
                self.integral = np.where(on, term / ki_div, 0.0)
        self.last_time = ws.t
        return e, kp, kd, term

    def _error(self, ws: Workspace) -> np.ndarray:
        """pose_error of the frame against the target (read-only), computed once per workspace update for tasks
        sharing the frame and the target object (e.g. the base's height and its x and y)."""
        key = ("pose_error", self.frame)
        hit = ws.cache.get(key)
        if hit is not None and hit[0] is self.target:
            return hit[1]
        k = native(ws)
        e = (k.pose_error if k is not None else pose_error)(ws.frame_pose(self.frame), self.target)
        e.flags.writeable = False
        ws.cache[key] = (self.target, e)
        return e

    def _gains(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, np.ndarray, np.ndarray]:
        """(kp, kd, ki) per direction of [linear; angular], whether any integral gain is on, where it is on, and ki
        with 1 where it is off (the anti-windup's divisor); kept until the gains change."""
        key = (tuple(self.kp), tuple(self.kd), tuple(self.ki))
        if key != self._gain_key:
            ki = np.repeat(self.ki, 3)
            on = ki > 0
            self._gain = (np.repeat(self.kp, 3), np.repeat(self.kd, 3), ki, bool(on.any()), on, np.where(on, ki, 1.0))
            self._gain_key = key
        return self._gain

    def reset_integral(self) -> None:
        """Forget the accumulated error (on a new target or a reset)."""
        self.integral[:] = 0.0
        self.last_time = None

    def compute(self, ws: Workspace) -> TaskRows:
        J = ws.frame_jacobian(self.frame)
        k = native(ws)
        if k is not None:  # desired_acceleration's terms, each row built in the kernel
            e, kp, kd, term = self._feedback(ws)
            A, b = k.frame_pose(J, ws.frame_drift(self.frame), self.accel, self.twist, ws.frame_twist(self.frame), e,
                                kp, kd, term, self.directions, ws.robot.nx)
            return TaskRows(A=A, b=b)
        b = self.desired_acceleration(ws) - ws.frame_drift(self.frame)
        if self.directions != ALL_DIRECTIONS:
            sel = _rows_of(self.directions)
            J, b = J[sel], b[sel]
        A = np.zeros((len(b), ws.robot.nx))
        A[:, :ws.robot.nv] = J
        return TaskRows(A=A, b=b)

    def error(self) -> float:
        sel = [d for d in self.directions if d < 3]
        if not sel:
            return 0.0
        e = self.last_error[sel]
        return math.sqrt(e.dot(e))
