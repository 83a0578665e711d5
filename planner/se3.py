"""SE(3) interpolation between two poses, eqs (2) and (3) of the paper, with analytic rates.

Poses are 4x4 homogeneous matrices X = (R, p) in the world frame. Twists and accelerations are
6-vectors [linear, angular] in the world frame: the velocity of the frame's origin p_dot and the
angular velocity omega (R_dot = [omega]x R), then p_ddot and omega_dot.

Given a path parameter s(t) with rates sdot, sddot:

- ``"decoupled"`` (eq 2): p(s) = p0 + s (p1 - p0), R(s) = R0 exp(s w), w = log(R0^T R1).
  p_dot = sdot (p1 - p0), omega = sdot R0 w; p_ddot = sddot (p1 - p0), omega_dot = sddot R0 w
  (R(s) w = R0 w because exp(s w) w = w, so the world angular velocity keeps its direction).
- ``"screw"`` (eq 3): X(s) = X0 exp(s V), V = log(X0^-1 X1) = [v; w] (body twist, constant).
  p_dot = sdot R(s) v, omega = sdot R0 w;
  p_ddot = sddot R(s) v + sdot^2 R(s) (w x v), omega_dot = sddot R0 w.

All exp/log maps are Pinocchio's (exp3/log3/exp6/log6).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

MODES = ("decoupled", "screw")
ROTATION_TOL = 1e-6


def check_poses(X: np.ndarray, name: str = "pose") -> np.ndarray:
    """Return a stack X (N, 4, 4) as floats after checking every matrix is a rigid transform (vectorised).

    Raises ValueError naming the first bad pose (``{name} k``) and the problem: NaN/inf, bottom row not
    [0 0 0 1], R not orthonormal (|R^T R - I| > 1e-6) or det R != 1.
    """
    X = np.asarray(X, dtype=float)
    if X.ndim != 3 or X.shape[1:] != (4, 4):
        raise ValueError(f"{name}s must be a stack of 4x4 homogeneous matrices, got shape {X.shape}")
    finite = np.isfinite(X).all(axis=(1, 2))
    bottom = (np.abs(X[:, 3] - [0.0, 0.0, 0.0, 1.0]) <= ROTATION_TOL).all(axis=1)
    R = X[:, :3, :3]
    ortho = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    bad = ~finite | ~bottom | ~(ortho <= ROTATION_TOL)
    if bad.any():
        k = int(np.argmax(bad))
        check_pose(X[k], f"{name} {k}")  # raises with the reason
    det = np.linalg.det(R)
    if (det < 0.0).any():
        k = int(np.argmax(det < 0.0))
        raise ValueError(f"{name} {k} rotation has det -1 (a reflection, not a rotation)")
    return X


def rigid_transform_errors(X: np.ndarray) -> tuple[float, float, float]:
    """(max |bottom row - [0 0 0 1]|, max |R^T R - I|, det R) of a finite 4x4 array, in scalar arithmetic
    (no array temporaries: cheap enough for the checks of every control tick)."""
    (a, b, c, _), (d, e, f, _), (g, h, i, _), (w0, w1, w2, w3) = np.asarray(X, dtype=float).tolist()
    bottom = max(abs(w0), abs(w1), abs(w2), abs(w3 - 1.0))
    # R^T R - I is symmetric: six entries
    ortho = max(abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0), abs(c * c + f * f + i * i - 1.0),
                abs(a * b + d * e + g * h), abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return bottom, ortho, det


def check_pose(X: np.ndarray, name: str = "pose") -> np.ndarray:
    """Return X as a float (4, 4) array after checking it is a rigid transform.

    Raises ValueError naming the problem: wrong shape, NaN/inf, bottom row not [0 0 0 1],
    R not orthonormal (|R^T R - I| > 1e-6) or det R != 1.
    """
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 homogeneous matrix, got shape {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError(f"{name} contains NaN or infinity")
    bottom, err, det = rigid_transform_errors(X)
    if bottom > ROTATION_TOL:
        raise ValueError(f"{name} bottom row must be [0, 0, 0, 1], got {X[3].tolist()}")
    if not err <= ROTATION_TOL:
        raise ValueError(f"{name} rotation is not orthonormal (max |R^T R - I| = {err:.3g})")
    if det < 0.0:
        raise ValueError(f"{name} rotation has det -1 (a reflection, not a rotation)")
    return X


def check_mode(mode: str) -> str:
    """Return mode if it is "decoupled" or "screw", else raise ValueError."""
    if mode not in MODES:
        raise ValueError(f"unknown interpolation mode {mode!r}; expected one of {list(MODES)}")
    return mode


def _as_s(s: float | np.ndarray, name: str = "s") -> tuple[np.ndarray, bool]:
    a = np.asarray(s, dtype=float)
    if a.ndim > 1:
        raise ValueError(f"{name} must be a scalar or a 1-D array, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinity")
    return np.atleast_1d(a), a.ndim == 0


def _check_path_parameter(s: np.ndarray) -> None:
    """Refuse path parameters outside [0, 1] (the interpolation runs from X0 at s = 0 to X1 at s = 1)."""
    if s.size and (s.min() < 0.0 or s.max() > 1.0):
        raise ValueError(f"s must be within [0, 1] (0: X0, 1: X1), got values in [{s.min():g}, {s.max():g}]")


def _exp3_stack(w: np.ndarray) -> np.ndarray:
    """pin.exp3 of each row of w (N, 3) -> (N, 3, 3)."""
    out = np.empty((len(w), 3, 3))
    for i in range(len(w)):
        out[i] = pin.exp3(w[i])
    return out


def _exp6_stack(V: np.ndarray) -> np.ndarray:
    """pin.exp6 of each row of V (N, 6) = [v; w] -> (N, 4, 4)."""
    out = np.empty((len(V), 4, 4))
    for i in range(len(V)):
        out[i] = pin.exp6(V[i]).homogeneous
    return out


class Segment:
    """An interpolation between X0 and X1 in one mode; the logs are computed once.

    ``evaluate(s, sdot, sddot)`` gives poses and world-frame [linear, angular] twists and accelerations
    (formulas in the module docstring).
    """

    def __init__(self, X0: np.ndarray, X1: np.ndarray, mode: str = "decoupled", checked: bool = False) -> None:
        """``checked=True`` skips validating X0, X1 and mode (the caller already did)."""
        if checked:
            self.X0, self.X1, self.mode = X0, X1, mode
        else:
            self.X0 = check_pose(X0, "X0").copy()
            self.X1 = check_pose(X1, "X1").copy()
            self.mode = check_mode(mode)
        R0 = self.X0[:3, :3]
        if mode == "decoupled":
            self.w = np.asarray(pin.log3(R0.T @ self.X1[:3, :3]), dtype=float)
            self.dp = self.X1[:3, 3] - self.X0[:3, 3]
        else:
            R0T = R0.T
            rel = np.eye(4)  # X0^-1 X1
            rel[:3, :3] = R0T @ self.X1[:3, :3]
            rel[:3, 3] = R0T @ (self.X1[:3, 3] - self.X0[:3, 3])
            V = pin.log6(rel)
            self.v = np.asarray(V.linear, dtype=float).copy()
            self.w = np.asarray(V.angular, dtype=float).copy()
            self.V = np.concatenate([self.v, self.w])
            self.w_cross_v = np.cross(self.w, self.v)  # of the screw's acceleration, eq (3)
        self.omega_dir = R0 @ self.w  # world angular velocity per unit sdot

    def poses(self, s: np.ndarray) -> np.ndarray:
        """X(s) for a 1-D array s -> (N, 4, 4); exactly X0 at s = 0 and X1 at s = 1."""
        s = np.asarray(s, dtype=float)
        n = len(s)
        if self.mode == "decoupled":
            X = np.zeros((n, 4, 4))
            X[:, :3, :3] = self.X0[:3, :3] @ _exp3_stack(s[:, None] * self.w)
            X[:, :3, 3] = self.X0[:3, 3] + s[:, None] * self.dp
            X[:, 3, 3] = 1.0
        else:
            X = self.X0 @ _exp6_stack(s[:, None] * self.V)
        # exp(log(.)) is exact only to rounding (worst near a half turn): pin the ends
        X[s == 0.0] = self.X0
        X[s == 1.0] = self.X1
        return X

    def evaluate_one(self, s: float, sdot: float, sddot: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate` at one (s, sdot, sddot): the same arithmetic without the stacks (control loops)."""
        if s == 0.0:
            X = self.X0.copy()
        elif s == 1.0:
            X = self.X1.copy()
        elif self.mode == "decoupled":
            X = np.zeros((4, 4))
            X[:3, :3] = self.X0[:3, :3] @ pin.exp3(s * self.w)
            X[:3, 3] = self.X0[:3, 3] + s * self.dp
            X[3, 3] = 1.0
        else:
            X = self.X0 @ pin.exp6(s * self.V).homogeneous
        twist = np.empty(6)
        accel = np.empty(6)
        twist[3:] = sdot * self.omega_dir
        accel[3:] = sddot * self.omega_dir
        if self.mode == "decoupled":
            twist[:3] = sdot * self.dp
            accel[:3] = sddot * self.dp
        else:
            R = X[:3, :3]
            Rv = R @ self.v
            Rwv = R @ self.w_cross_v
            twist[:3] = sdot * Rv
            accel[:3] = sddot * Rv + (sdot * sdot) * Rwv
        return X, twist, accel

    def evaluate(self, s: np.ndarray, sdot: np.ndarray, sddot: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X (N,4,4), twist (N,6), accel (N,6)) for 1-D arrays s, sdot, sddot."""
        s = np.asarray(s, dtype=float)
        sdot = np.asarray(sdot, dtype=float)
        sddot = np.asarray(sddot, dtype=float)
        X = self.poses(s)
        twist = np.empty((len(s), 6))
        accel = np.empty((len(s), 6))
        twist[:, 3:] = sdot[:, None] * self.omega_dir
        accel[:, 3:] = sddot[:, None] * self.omega_dir
        if self.mode == "decoupled":
            twist[:, :3] = sdot[:, None] * self.dp
            accel[:, :3] = sddot[:, None] * self.dp
        else:
            R = X[:, :3, :3]
            Rv = R @ self.v
            Rwv = R @ self.w_cross_v
            twist[:, :3] = sdot[:, None] * Rv
            accel[:, :3] = sddot[:, None] * Rv + (sdot * sdot)[:, None] * Rwv
        return X, twist, accel


def interpolate(X0: np.ndarray, X1: np.ndarray, s: float | np.ndarray, mode: str = "decoupled") -> np.ndarray:
    """X(s) between X0 (s = 0) and X1 (s = 1): eq (2) for "decoupled", eq (3) for "screw".

    Scalar s gives a (4, 4) pose, a 1-D array of s gives (N, 4, 4); s outside [0, 1] (an extrapolation
    past the key poses) is refused.
    """
    seg = Segment(X0, X1, mode)
    sa, scalar = _as_s(s)
    _check_path_parameter(sa)
    X = seg.poses(sa)
    return X[0] if scalar else X


def interpolate_rates(X0: np.ndarray, X1: np.ndarray, s: float | np.ndarray, sdot: float | np.ndarray,
                      sddot: float | np.ndarray, mode: str = "decoupled"
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose, world twist [p_dot, omega] and acceleration [p_ddot, omega_dot] along eq (2)/(3).

    s, sdot, sddot are the path parameter and its time derivatives (e.g. from
    :func:`planner.timescaling.cubic`); scalars give ((4,4), (6,), (6,)), arrays give stacks.
    """
    seg = Segment(X0, X1, mode)
    sa, scalar = _as_s(s)
    _check_path_parameter(sa)
    sd, _ = _as_s(sdot, "sdot")
    sdd, _ = _as_s(sddot, "sddot")
    for name, rate in (("sdot", sd), ("sddot", sdd)):
        if rate.shape not in ((1,), sa.shape):
            raise ValueError(f"{name} must be a scalar or have one entry per s ({sa.shape[0]}), got {rate.shape[0]}")
    sd = np.broadcast_to(sd, sa.shape)
    sdd = np.broadcast_to(sdd, sa.shape)
    X, V, A = seg.evaluate(sa, sd, sdd)
    if scalar:
        return X[0], V[0], A[0]
    return X, V, A


def level_pose(X: np.ndarray) -> np.ndarray:
    """The pose with its roll and pitch removed: R = Rz(yaw), yaw = atan2(R[1,0], R[0,0]); position kept.

    What "hold the base where it is" means for a legged robot: level, at its current heading.
    """
    X = check_pose(X, "pose")
    yaw = float(np.arctan2(X[1, 0], X[0, 0]))
    out = np.eye(4)
    out[:3, :3] = pin.utils.rpyToMatrix(0.0, 0.0, yaw)
    out[:3, 3] = X[:3, 3]
    return out
