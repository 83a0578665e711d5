"""Gait scheduler for the quadruped: contact schedules, swing-foot trajectories, footholds, gait choice.

Kinematics only, no dynamics; numpy and Python floats, with the per-tick arithmetic also compiled
(control/_gait_kernels.pyx, the same bits). The whole-body controller calls :meth:`GaitScheduler.update` once per control tick
and gets a :class:`GaitCommand`:

- ``contact[i]`` True: leg i is a stance leg. The controller gives it the contact and friction-cone tasks
  (foot acceleration zero, contact force inside the cone) and keeps its foot where it is
  (``foot_pos[i]`` is the position it touched down at).
- ``contact[i]`` False: leg i swings. The controller forces its contact force to zero and tracks the swing-foot
  task ``foot_acc[i] + kd (foot_vel[i] - v) + kp (foot_pos[i] - p)`` (world frame).
- The base xy reference is the planned base xy plus ``base_shift`` (with ``base_shift_vel``, ``base_shift_acc``
  added to the planned rates). Only the crawl shifts the base: it moves the centre of mass over the support
  triangle of the three stance feet before each leg lifts.

Legs are always in the order ``LEGS = (FL, FR, RL, RR)``. Poses are 4x4 homogeneous arrays in the world frame,
twists ``[linear, angular]`` in the world frame (velocity of the frame origin, angular velocity).

Phase convention (:class:`GaitSchedule`): leg i's phase is ``phi_i(t) = ((t - t0)/period + offset_i) mod 1``;
the leg is scheduled in stance while ``phi_i < duty`` and in swing for ``duty <= phi_i < 1``. So
``T_stance = duty * period`` and ``T_swing = (1 - duty) * period``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from control.description import GRAVITY
from models import figures as robot_figures
from models.robot import RobotParams
from planner.se3 import rigid_transform_errors
from planner.trajectory import is_planned_sampler

try:  # the compiled twin of the per-tick arithmetic (control/_gait_kernels.pyx, built on install)
    from control import _gait_kernels as _kernels
except ImportError:  # pragma: no cover - a source tree whose extension was not built
    _kernels = None

NATIVE_AVAILABLE = _kernels is not None
"""Whether the compiled gait arithmetic (control._gait_kernels) is importable."""

LEGS: tuple[str, str, str, str] = ("FL", "FR", "RL", "RR")
"""Leg order of every per-leg array."""
GAITS: tuple[str, str, str] = ("stand", "crawl", "trot")
"""Gait names accepted by :attr:`GaitScheduler.force_gait`."""

HIP_X = robot_figures.HIP_ORIGIN[0]
"""Hip joint x from the trunk centre (Aliengo), m."""
HIP_Y = robot_figures.HIP_ORIGIN[1]
"""Hip joint |y| from the trunk centre, m."""
HIP_OFFSET = robot_figures.HIP_OFFSET
"""Thigh joint offset outward from the hip joint, m: the nominal foot is under (±HIP_X, ±(HIP_Y + HIP_OFFSET))."""
STAND_HEIGHT = round(RobotParams().standing_height(), 3)
"""Nominal trunk height when standing, m: the standing keyframe's (0.38005), to the millimetre."""
FOOT_RADIUS = robot_figures.FOOT_RADIUS
"""Foot sphere radius: the foot centre is this high above the ground in contact, m."""

_SIGNS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])


def nominal_feet_xy(hip_x: float = HIP_X, hip_y: float = HIP_Y + HIP_OFFSET) -> np.ndarray:
    """Nominal foot xy in the trunk frame, (4, 2): (±hip_x, ±hip_y) in FL FR RL RR order."""
    return _SIGNS * np.array([hip_x, hip_y])


BaseAt = Callable[[float], Sequence[np.ndarray]]
"""``base_at(t) -> (X 4x4, twist 6)`` or ``(X, twist, accel 6)``: the planned base trajectory (world frame)."""


# --------------------------------------------------------------------------------------------- validation
def _scalar(name: str, value: object) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def _array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array of shape {shape}") from exc
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _pose(name: str, value: object) -> np.ndarray:
    X = _array(name, value, (4, 4))
    bottom, ortho, det = rigid_transform_errors(X)
    if bottom > 1e-9:
        raise ValueError(f"{name} must be homogeneous: last row [0, 0, 0, 1], got {X[3]}")
    if ortho > 1e-6 or det < 0.0:
        raise ValueError(f"{name} rotation part is not a rotation matrix")
    return X


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross is slow on tiny arrays), in Python floats (numpy scalars cost more)."""
    a0, a1, a2 = a.tolist() if type(a) is np.ndarray else a
    b0, b1, b2 = b.tolist() if type(b) is np.ndarray else b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _yaw(R: np.ndarray) -> float:
    """Heading of the frame's x axis in the world xy plane: atan2(R[1,0], R[0,0])."""
    return math.atan2(R[1, 0], R[0, 0])


def _wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


# ----------------------------------------------------------------------------------------------- schedules
@dataclass(frozen=True)
class GaitSchedule:
    """Periodic contact schedule of one gait.

    Leg i's phase is ``phi_i(t) = ((t - t0)/period + offsets[i]) mod 1`` and its cycle index
    ``n_i(t) = floor((t - t0)/period + offsets[i])``. The leg is in stance while ``phi_i < duty`` and swings
    while ``phi_i >= duty``; the swing of cycle n lasts from ``t0 + (n + duty - offset_i) period`` to
    ``t0 + (n + 1 - offset_i) period`` (length ``T_swing = (1 - duty) period``).

    ``shift_fraction`` and ``order`` describe a static crawl: the period is split into four slots, one per leg
    in ``order``; the first ``shift_fraction`` of a slot has all four feet down (the base moves over the next
    support triangle), the rest is the swing of that slot's leg.
    """

    name: str
    period: float
    duty: float
    offsets: tuple[float, float, float, float]
    shift_fraction: float = 0.0
    order: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        period = _scalar("GaitSchedule.period", self.period)
        duty = _scalar("GaitSchedule.duty", self.duty)
        if period <= 0.0:
            raise ValueError(f"GaitSchedule.period must be > 0, got {self.period!r}")
        if not 0.0 < duty < 1.0:
            raise ValueError(f"GaitSchedule.duty must be inside (0, 1), got {self.duty!r}")
        offsets = _array("GaitSchedule.offsets", self.offsets, (4,))
        if np.any(offsets < 0.0) or np.any(offsets >= 1.0):
            raise ValueError(f"GaitSchedule.offsets must lie in [0, 1), got {self.offsets!r}")
        shift = _scalar("GaitSchedule.shift_fraction", self.shift_fraction)
        if not 0.0 <= shift < 1.0:
            raise ValueError(f"GaitSchedule.shift_fraction must lie in [0, 1), got {self.shift_fraction!r}")
        if not isinstance(self.order, (tuple, list)):
            raise ValueError(f"GaitSchedule.order must be a tuple of leg names (empty for a trot), got {self.order!r}")
        if self.order and sorted(self.order) != sorted(LEGS):
            raise ValueError(f"GaitSchedule.order must be a permutation of {LEGS}, got {self.order!r}")
        object.__setattr__(self, "period", period)
        object.__setattr__(self, "duty", duty)
        object.__setattr__(self, "offsets", tuple(float(o) for o in offsets))
        object.__setattr__(self, "shift_fraction", shift)
        object.__setattr__(self, "order", tuple(self.order))

    @property
    def stance_duration(self) -> float:
        """T_stance = duty * period, s."""
        return self.duty * self.period

    @property
    def swing_duration(self) -> float:
        """T_swing = (1 - duty) * period, s."""
        return (1.0 - self.duty) * self.period

    @property
    def is_static(self) -> bool:
        """True for a crawl schedule (slots with base-shift phases)."""
        return bool(self.order)

    def _u(self, t: float, t0: float) -> np.ndarray:
        return (t - t0) / self.period + np.asarray(self.offsets)

    def phase(self, t: float, t0: float = 0.0) -> np.ndarray:
        """phi_i(t) = ((t - t0)/period + offset_i) mod 1, shape (4,)."""
        return np.mod(self._u(t, t0), 1.0)

    def contact(self, t: float, t0: float = 0.0) -> np.ndarray:
        """Scheduled contact flags, shape (4,) bool: phi_i(t) < duty."""
        return self.phase(t, t0) < self.duty

    def swing_window(self, leg: int, t: float, t0: float = 0.0) -> tuple[int, float, float] | None:
        """If leg is scheduled to swing at t: (cycle n, lift-off time, touchdown time); else None."""
        u = (t - t0) / self.period + self.offsets[leg]  # _u's entry, in float arithmetic
        n = math.floor(u)
        if u - n < self.duty:
            return None
        off = self.offsets[leg]
        return n, t0 + (n + self.duty - off) * self.period, t0 + (n + 1.0 - off) * self.period

    def slot(self, t: float, t0: float = 0.0) -> tuple[int, float]:
        """Crawl slot: (index m = floor(4 (t - t0)/period), fraction tau in [0, 1) within the slot)."""
        x = 4.0 * (t - t0) / self.period
        m = math.floor(x)
        return m, x - m


def trot_schedule(period: float = 0.5, duty: float = 0.6) -> GaitSchedule:
    """Trot: diagonal pairs FL+RR (offset 0) and FR+RL (offset 0.5) swing together.

    With duty >= 0.5 at least two feet (a diagonal pair) are always down.
    """
    if _scalar("duty", duty) < 0.5:
        raise ValueError(f"a trot needs duty >= 0.5 to keep a diagonal pair down, got {duty!r}")
    return GaitSchedule("trot", period, duty, (0.0, 0.5, 0.5, 0.0))


def crawl_schedule(period: float = 2.0, swing_fraction: float = 0.6,
                   order: tuple[str, ...] = ("RL", "FL", "RR", "FR")) -> GaitSchedule:
    """Static crawl: one leg at a time in ``order``, each in its own quarter of the period.

    Each slot of length period/4 starts with a four-foot base-shift phase of (1 - swing_fraction) of the slot,
    then the slot's leg swings for the rest: T_swing = swing_fraction * period / 4, duty = 1 - swing_fraction/4.
    The leg at position k of ``order`` swings for global phase in [(k + s)/4, (k + 1)/4) with s = 1 - swing_fraction,
    which with phi = g + offset and stance phi < duty gives offset_k = (3 - k)/4.
    """
    sf = _scalar("swing_fraction", swing_fraction)
    if not 0.0 < sf < 1.0:
        raise ValueError(f"crawl swing_fraction must be inside (0, 1), got {swing_fraction!r}")
    if sorted(order) != sorted(LEGS):
        raise ValueError(f"crawl order must be a permutation of {LEGS}, got {order!r}")
    offsets = [0.0] * 4
    for k, name in enumerate(order):
        offsets[LEGS.index(name)] = (3 - k) / 4.0
    off4 = (offsets[0], offsets[1], offsets[2], offsets[3])
    return GaitSchedule("crawl", period, 1.0 - sf / 4.0, off4, shift_fraction=1.0 - sf, order=tuple(order))


# ------------------------------------------------------------------------------------- swing trajectories
def quintic_blend(s: float) -> tuple[float, float, float]:
    """q(s) = 10 s^3 - 15 s^4 + 6 s^5 on [0, 1] (clamped outside), with dq/ds and d2q/ds2.

    q(0) = 0, q(1) = 1, and dq/ds, d2q/ds2 vanish at both ends.
    """
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    return (s**3 * (10.0 - 15.0 * s + 6.0 * s * s), 30.0 * s * s * (1.0 - s) ** 2,
            60.0 * s * (1.0 - s) * (1.0 - 2.0 * s))


def bump(s: float) -> tuple[float, float, float]:
    """b(s) = 64 s^3 (1 - s)^3 = 64 u^3 with u = s (1 - s), and its first two s-derivatives.

    b(0) = b(1) = 0, b(1/2) = 1 (its maximum); b' = 192 u^2 (1 - 2s), b'' = 384 u (1 - 2s)^2 - 384 u^2,
    both zero at s = 0 and s = 1.
    """
    if s <= 0.0 or s >= 1.0:
        return 0.0, 0.0, 0.0
    u = s * (1.0 - s)
    du = 1.0 - 2.0 * s
    return 64.0 * u**3, 192.0 * u * u * du, 384.0 * u * du * du - 384.0 * u * u


def swing_trajectory(p0: np.ndarray, pf: np.ndarray, clearance: float, duration: float,
                     s: float, touchdown_speed: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Swing-foot position, velocity and acceleration at normalised time s = (t - t_liftoff)/T_swing.

    p(s) = p0 + (pf - p0) q(s) + [clearance b(s) + v_td T (s^3 - s^4)] e_z, with q the quintic blend, b the bump
    above and v_td = ``touchdown_speed``; v = (dp/ds) / T_swing, a = (d2p/ds2) / T_swing^2. Zero velocity and
    acceleration at lift-off; at touchdown (s = 1) the foot is at pf moving straight down at v_td (zero
    velocity when v_td = 0), so that it presses into the soft ground instead of hovering on it. At s = 1/2 the
    foot is ``clearance`` (+ v_td T / 16) above the midpoint of p0 and pf. Past s = 1 (a late foot searching
    for the ground) the foot keeps descending: p = pf - v_td (s - 1) T e_z, v = -v_td e_z, a = 0.
    """
    duration, s = _scalar("swing duration", duration), _scalar("swing phase s", s)
    clearance, touchdown_speed = _scalar("clearance", clearance), _scalar("touchdown_speed", touchdown_speed)
    if duration <= 0.0:
        raise ValueError(f"swing duration must be > 0, got {duration!r}")
    if clearance < 0.0 or touchdown_speed < 0.0:
        raise ValueError(f"clearance and touchdown_speed must be >= 0, got {clearance!r}, {touchdown_speed!r}")
    return _swing_trajectory(_array("swing p0", p0, (3,)), _array("swing pf", pf, (3,)), clearance, duration, s,
                             touchdown_speed)


def _swing_trajectory(p0: np.ndarray, pf: np.ndarray, clearance: float, duration: float, s: float,
                      touchdown_speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`swing_trajectory` for finite float 3-vectors p0, pf and checked Python floats (the scheduler's own)."""
    ez = np.array([0.0, 0.0, 1.0])
    if s > 1.0:
        return pf - touchdown_speed * (s - 1.0) * duration * ez, -touchdown_speed * ez, np.zeros(3)
    q, dq, ddq = quintic_blend(s)
    b, db, ddb = bump(s)
    d = pf - np.asarray(p0, dtype=float)
    sc = min(max(s, 0.0), 1.0)
    w = touchdown_speed * duration
    g, dg, ddg = (sc**3 - sc**4, 3.0 * sc**2 - 4.0 * sc**3, 6.0 * sc - 12.0 * sc**2) if s > 0.0 else (0.0, 0.0, 0.0)
    p = np.asarray(p0, dtype=float) + d * q + (clearance * b + w * g) * ez
    v = (d * dq + (clearance * db + w * dg) * ez) / duration
    a = (d * ddq + (clearance * ddb + w * ddg) * ez) / duration**2
    return p, v, a


def swing_outputs(hold: np.ndarray, lo_pos: np.ndarray, foothold: np.ndarray, in_swing: Sequence[bool],
                  t_lo: Sequence[float], t: float, swing_duration: float, clearance: float,
                  touchdown_speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The scheduler's foot targets at t: (foot_pos, foot_vel, foot_acc, foothold (4, 3), swing_phase (4,)).

    A stance leg holds ``hold[i]`` at rest (its foothold is its hold point, its phase 0); a swing leg i follows
    :func:`swing_trajectory` from ``lo_pos[i]`` to ``foothold[i]`` at s = max(0, (t - t_lo[i]) / T_swing), its
    phase min(1, s). Checked float inputs (the scheduler's own); ``control._gait_kernels.swing_outputs`` is its
    compiled twin."""
    if not swing_duration > 0.0:
        raise ValueError(f"swing duration must be > 0, got {swing_duration!r}")
    foot_pos = hold.copy()
    foot_vel = np.zeros((4, 3))
    foot_acc = np.zeros((4, 3))
    targets = hold.copy()
    swing_phase = np.zeros(4)
    for i in range(4):
        if not in_swing[i]:
            continue
        s = max(0.0, (t - t_lo[i]) / swing_duration)
        swing_phase[i] = min(1.0, s)
        foot_pos[i], foot_vel[i], foot_acc[i] = _swing_trajectory(lo_pos[i], foothold[i], clearance,
                                                                  swing_duration, s, touchdown_speed)
        targets[i] = foothold[i]
    return foot_pos, foot_vel, foot_acc, targets, swing_phase


def planned_com(X: np.ndarray, twist: np.ndarray, accel: np.ndarray, cx: float,
                cy: float) -> tuple[float, float, float, float, float, float]:
    """Ground point of a centre of mass c_b = (cx, cy) (trunk xy) on the base (X, twist, accel), by rigid-body
    point kinematics: r = R [cx, cy, 0], P = p + r, P' = v + w x r, P'' = a + alpha x r + w x (w x r).
    Returns the xy of each, (P_x, P_y, P'_x, P'_y, P''_x, P''_y), in Python floats (r as
    r_i = R_i0 cx + R_i1 cy: no BLAS, whose rounding varies with the CPU); ``control._gait_kernels.planned_com``
    is its compiled twin."""
    (x00, x01, _, px), (x10, x11, _, py), (x20, x21, _, _), _ = X.tolist()
    v0, v1, _, w0, w1, w2 = twist.tolist()
    a0, a1, _, al0, al1, al2 = accel.tolist()
    r0, r1, r2 = x00 * cx + x01 * cy, x10 * cx + x11 * cy, x20 * cx + x21 * cy
    wr0, wr1, wr2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0
    return (px + r0, py + r1, v0 + wr0, v1 + wr1, a0 + (al1 * r2 - al2 * r1) + (w1 * wr2 - w2 * wr1),
            a1 + (al2 * r0 - al0 * r2) + (w2 * wr0 - w0 * wr2))


# -------------------------------------------------------------------------------------------- footholds
def load_zmp_offset(force: np.ndarray, point: np.ndarray, com: np.ndarray, mass: float,
                    ground_z: float = 0.0, gravity: float = GRAVITY, checked: bool = False) -> np.ndarray:
    """Where the ground reaction's centre of pressure z must lie relative to the centre of mass c (xy, m) for a
    robot of ``mass`` standing still under gravity and an external force f (world, N, on the robot) at
    ``point`` p: the horizontal moments about z vanish,
        m g (z - c)_xy + (p - z)_xy f_z - h f_xy = 0 with h = p_z - ground_z,
    so z - c = (h f_xy + f_z (c - p)_xy) / (m g - f_z). A door pushing the hand back at 0.9 m height with
    f_y = -28 N moves it 9 cm sideways for a 28 kg robot. Raises ValueError when f_z would lift the robot.
    ``checked``: the vectors are finite float 3-vectors and the numbers finite Python floats (the controller's
    own); they are not checked again."""
    if checked:
        f, pt, c, w, gz = force, point, com, mass * gravity, ground_z
    else:
        f = _array("force", force, (3,))
        pt = _array("point", point, (3,))
        c = _array("com", com, (3,))
        w = _scalar("mass", mass) * _scalar("gravity", gravity)
        gz = _scalar("ground_z", ground_z)
    (fx, fy, fz), (px, py, pz), (cx, cy, _) = f.tolist(), pt.tolist(), c.tolist()  # numpy's operations on floats
    if w - fz <= 0.0:
        raise ValueError(f"the external force's vertical part {fz:.1f} N lifts the robot (weight {w:.1f} N)")
    h = pz - gz
    return np.array([(h * fx + fz * (cx - px)) / (w - fz), (h * fy + fz * (cy - py)) / (w - fz)])


def raibert_foothold(X_td: np.ndarray, twist_td: np.ndarray, nominal_xy: np.ndarray, t_stance: float,
                     v_measured: np.ndarray, v_desired: np.ndarray, height: float = STAND_HEIGHT,
                     capture_gain: float = 1.0) -> np.ndarray:
    """Raibert foothold with a capture-point correction, xy in the world frame.

    With r = R_td [x_nom, y_nom, 0] (the nominal foot point under the hip, trunk frame to world):
    p_hip = p_td + r, v_hip = v_td + omega_td x r (the hip point's velocity at touchdown), and
    foothold_xy = p_hip + v_hip T_stance / 2 + k (v_measured - v_desired) sqrt(h / g) (xy components only).
    """
    (x00, x01, _, px), (x10, x11, _, py), (x20, x21, _, _) = np.asarray(X_td, dtype=float)[:3].tolist()
    nx, ny = float(nominal_xy[0]), float(nominal_xy[1])
    r0, r1, r2 = x00 * nx + x01 * ny, x10 * nx + x11 * ny, x20 * nx + x21 * ny  # R [x_nom, y_nom, 0]
    v0, v1, _, w0, w1, w2 = np.asarray(twist_td, dtype=float)[:6].tolist()
    vh0, vh1 = v0 + (w1 * r2 - w2 * r1), v1 + (w2 * r0 - w0 * r2)
    vm0, vm1 = np.asarray(v_measured, dtype=float)[:2].tolist()
    vd0, vd1 = np.asarray(v_desired, dtype=float)[:2].tolist()
    half, root = 0.5 * t_stance, math.sqrt(height / GRAVITY)
    return np.array([px + r0 + vh0 * half + capture_gain * (vm0 - vd0) * root,
                     py + r1 + vh1 * half + capture_gain * (vm1 - vd1) * root])


def constrain_foothold(p_xy: np.ndarray, center_xy: np.ndarray, reach: float, others_xy: np.ndarray,
                       min_separation: float) -> tuple[np.ndarray, bool]:
    """Move a foothold into the reach disc |p - center| <= reach and at least ``min_separation`` from others.

    First the radial clip p <- center + (p - center) min(1, reach/|p - center|); then, for each other foot o
    closer than min_separation, p <- o + (p - o) min_separation/|p - o| followed by the clip again (a few
    rounds). If that does not settle, the nearest admissible point of a polar grid over the disc is used.
    Returns (foothold xy, whether it was moved).
    """
    p = np.asarray(p_xy, dtype=float).copy()
    c = np.asarray(center_xy, dtype=float)
    others = np.asarray(others_xy, dtype=float).reshape(-1, 2)
    sep = min_separation * (1.0 + 1e-9)

    def clip(x: np.ndarray) -> np.ndarray:
        d = x - c
        n = float(np.hypot(d[0], d[1]))
        return x if n <= reach else c + d * (reach / n)

    def ok(x: np.ndarray) -> bool:
        return bool(np.all(np.hypot(*(others - x).T) >= min_separation)) if len(others) else True

    q = clip(p)
    for _ in range(20):
        if ok(q):
            return q, bool(np.linalg.norm(q - p) > 1e-12)
        for o in others:
            d = q - o
            n = float(np.hypot(d[0], d[1]))
            if n < min_separation:
                if n < 1e-12:
                    d = c - o if np.hypot(*(c - o)) > 1e-12 else np.array([1.0, 0.0])
                    n = float(np.hypot(d[0], d[1]))
                q = clip(o + d * (sep / n))
    radii = np.linspace(0.0, reach, 13)
    angles = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
    grid = c + np.array([[r * math.cos(a), r * math.sin(a)] for r in radii for a in angles])
    dmin = np.min(np.linalg.norm(grid[:, None, :] - others[None, :, :], axis=2), axis=1)
    feasible = dmin >= min_separation
    if np.any(feasible):
        cand = grid[feasible]
        return cand[np.argmin(np.linalg.norm(cand - p, axis=1))], True
    return grid[np.argmax(dmin)], True


def keep_out_of(p_xy: np.ndarray, boxes: np.ndarray, margin: float) -> tuple[np.ndarray, bool]:
    """Move a foothold out of keep-out boxes on the floor (world xy, rows (x_min, x_max, y_min, y_max), e.g. the
    walls beside a doorway) grown by ``margin``: a point inside a grown box goes to its nearest face, p_k <- the
    bound of the smallest of (p_x - x_min, x_max - p_x, p_y - y_min, y_max - p_y). A few rounds, for boxes that
    touch. Returns (foothold xy, whether it was moved)."""
    p = np.asarray(p_xy, dtype=float).copy()
    q = p.copy()
    grown = np.asarray(boxes, dtype=float).reshape(-1, 4) + np.array([-margin, margin, -margin, margin])
    for _ in range(4):
        inside = False
        for x0, x1, y0, y1 in grown:
            if x0 < q[0] < x1 and y0 < q[1] < y1:
                inside = True
                gaps = (q[0] - x0, x1 - q[0], q[1] - y0, y1 - q[1])
                k = int(np.argmin(gaps))
                q[k // 2] = (x0, x1, y0, y1)[k]
        if not inside:
            break
    return q, bool(np.linalg.norm(q - p) > 1e-12)


def foothold_xy(X_td: np.ndarray, twist_td: np.ndarray, nom_x: float, nom_y: float, err_x: float, err_y: float,
                t_stance: float, twist_measured: np.ndarray, twist_desired: np.ndarray, position_gain: float,
                height: float, capture_gain: float, reach: float, hold: np.ndarray, foothold: np.ndarray, leg: int,
                in_swing: Sequence[bool], stale: Sequence[bool], min_separation: float,
                boxes: Sequence[Sequence[float]], margin: float) -> tuple[float, float]:
    """The scheduler's foothold xy for swing leg ``leg`` (see :meth:`GaitScheduler._plan_foothold`): with the
    planned base (X_td, twist_td) at touchdown moved by the tracking error e = (err_x, err_y, 0),
    :func:`raibert_foothold` of the nominal foot point (nom_x, nom_y) with v_des' = v_des - position_gain e,
    then :func:`constrain_foothold` to the reach disc around that point under the hip and away from the other
    feet (stance legs at ``hold``, swing legs at ``foothold`` unless ``stale``), then :func:`keep_out_of` the
    ``boxes``. ``control._gait_kernels.foothold_xy`` is its compiled twin."""
    e = np.array([err_x, err_y, 0.0])
    X = np.array(X_td, dtype=float)
    X[:3, 3] += e
    xy = raibert_foothold(X, twist_td, (nom_x, nom_y), t_stance, twist_measured[:3],
                          twist_desired[:3] - position_gain * e, height, capture_gain)
    (x00, x01, _, _), (x10, x11, _, _) = X[:2].tolist()
    center = np.array([x00 * nom_x + x01 * nom_y, x10 * nom_x + x11 * nom_y]) + X[:2, 3]  # (R n)_xy + p_xy
    others = [hold[j, :2] if not in_swing[j] else foothold[j, :2]
              for j in range(4) if j != leg and not (in_swing[j] and stale[j])]
    xy, _ = constrain_foothold(xy, center, reach, np.array(others).reshape(-1, 2), min_separation)
    if boxes:
        xy, _ = keep_out_of(xy, np.asarray(boxes), margin)
    return float(xy[0]), float(xy[1])


# ------------------------------------------------------------------------------------- polygons, support
def support_pose(foot_positions: np.ndarray, nominal_xy: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Base xy and yaw that the four feet support: a 2-D Procrustes fit of the nominal foot pattern.

    With centred nominal points n_i and centred measured points m_i:
    yaw = atan2(sum n_i x m_i, sum n_i . m_i) and xy = mean(m) - R(yaw) mean(n).
    """
    feet = np.asarray(foot_positions, dtype=float)[:, :2]
    nom = nominal_feet_xy() if nominal_xy is None else np.asarray(nominal_xy, dtype=float)
    nc, mc = nom.mean(axis=0), feet.mean(axis=0)
    n, m = nom - nc, feet - mc
    yaw = math.atan2(float(np.sum(n[:, 0] * m[:, 1] - n[:, 1] * m[:, 0])), float(np.sum(n * m)))
    c, s = math.cos(yaw), math.sin(yaw)
    return mc - np.array([c * nc[0] - s * nc[1], s * nc[0] + c * nc[1]]), yaw


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Convex hull of 2-D points, counter-clockwise, by Andrew's monotone chain."""
    pts = sorted(map(tuple, np.asarray(points, dtype=float)[:, :2]))
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0.0:
            lower.pop()
        lower.append(p)
    upper: list[tuple] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0.0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def polygon_margin(point: np.ndarray, polygon: np.ndarray) -> float:
    """Stability margin of a point in a convex polygon (any vertex order, hull taken): min over the edges (a, b)
    of the counter-clockwise hull of cross(b - a, p - a)/|b - a|, the signed distance to the nearest edge's
    line. Inside it is the distance to the boundary (positive); outside it is negative, the largest violation
    of an edge's line (not the Euclidean distance to the polygon near a corner)."""
    pts = np.asarray(polygon, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all():
        raise ValueError(f"polygon must be finite (N, 2) vertices, got shape {pts.shape}")
    try:
        px, py = (float(v) for v in point)
    except (TypeError, ValueError):
        raise ValueError(f"point must be (x, y), got {point!r}") from None
    if not (math.isfinite(px) and math.isfinite(py)):
        raise ValueError(f"point must be finite, got {point!r}")
    hull = convex_hull_2d(pts).tolist()
    if len(hull) < 3:
        return -math.inf
    best = math.inf
    for k, (ax, ay) in enumerate(hull):
        bx, by = hull[(k + 1) % len(hull)]
        ex, ey = bx - ax, by - ay
        best = min(best, (ex * (py - ay) - ey * (px - ax)) / math.hypot(ex, ey))
    return best


def inset_triangle(tri: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Triangle shrunk by ``margin`` (every edge moved inward by margin), its incentre and inradius.

    The inset triangle is homothetic about the incentre I with ratio (r - margin)/r, r the inradius:
    V' = I + (r - margin)/r (V - I). If r <= margin it collapses to I.
    Incentre I = (a A + b B + c C)/(a + b + c), a = |B - C|, ...; r = 2 area / perimeter.
    """
    A, B, C = np.asarray(tri, dtype=float)[:, :2]
    a, b, c = np.linalg.norm(B - C), np.linalg.norm(C - A), np.linalg.norm(A - B)
    per = a + b + c
    area = 0.5 * abs((B[0] - A[0]) * (C[1] - A[1]) - (B[1] - A[1]) * (C[0] - A[0]))
    if per <= 1e-12:
        return np.array([A, A, A]), A.copy(), 0.0
    inc = (a * A + b * B + c * C) / per
    r = 2.0 * area / per
    ratio = max(0.0, (r - margin) / r) if r > 0.0 else 0.0
    return inc + ratio * (np.array([A, B, C]) - inc), inc, r


def project_to_polygon(point: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Closest point of a convex polygon (its hull) to ``point``: the point itself if inside,
    else the nearest of the edge projections a + clip(((p - a).e)/|e|^2, 0, 1) e."""
    p = np.asarray(point, dtype=float)[:2]
    hull = convex_hull_2d(polygon)
    if len(hull) == 1:
        return hull[0].copy()
    if len(hull) >= 3 and polygon_margin(p, hull) >= 0.0:
        return p.copy()
    best, bestd = hull[0], math.inf
    for a, b in zip(hull, np.roll(hull, -1, axis=0)):
        e = b - a
        ee = float(e @ e)
        s = 0.0 if ee <= 0.0 else min(1.0, max(0.0, float((p - a) @ e) / ee))
        x = a + s * e
        d = float(np.linalg.norm(p - x))
        if d < bestd:
            best, bestd = x, d
    return np.array(best, dtype=float)


# ------------------------------------------------------------------------------------------ parameters
@dataclass(frozen=True)
class GaitParams:
    """Tunables of :class:`GaitScheduler` (SI units, radians).

    Gait choice: the base "needs no steps" while every planned pose over the next ``lookahead`` seconds is
    within ``stand_position_tol`` (xy) and ``stand_yaw_tol`` (yaw) of :func:`support_pose` of the feet; then
    stand. Otherwise the effective speed ``|v_xy| + |omega_z| r_turn`` (r_turn = distance of the nominal foot
    from the trunk centre), maximised over the look-ahead, picks a crawl below ``crawl_max_speed`` (or when
    ``precise``) and a trot above; a trot falls back to a crawl only below ``crawl_max_speed * hysteresis``.
    A walking robot returns to stand when the base needs no steps and the effective speed is below ``stop_speed``.

    Contact switching: a swing foot reaches its foothold moving down at ``touchdown_speed`` (m/s); if no contact is
    measured by the scheduled touchdown it keeps descending for up to ``touchdown_search`` (fraction of T_swing)
    before the timing fallback puts it in stance. ``load_ramp`` (s) is the time over which a stance foot's load
    factor (:attr:`GaitCommand.load`) rises after touchdown and falls before lift-off. The defaults (all zero)
    give the plain schedule: zero touchdown speed, fallback at the scheduled end, no ramps.

    Footholds: ``keep_out`` holds boxes on the floor (world x_min, x_max, y_min, y_max: obstacles such as the
    walls beside a doorway, known from perception) that no foothold may come within ``keep_out_margin`` of
    (see :func:`keep_out_of`; applied after the reach and separation limits).
    """

    trot: GaitSchedule = field(default_factory=trot_schedule)
    crawl: GaitSchedule = field(default_factory=crawl_schedule)
    trot_clearance: float = 0.08
    crawl_clearance: float = 0.06
    stand_height: float = STAND_HEIGHT
    foot_radius: float = FOOT_RADIUS
    ground_z: float = 0.0
    hip_x: float = HIP_X
    hip_y: float = HIP_Y + HIP_OFFSET
    reach_radius: float = 0.18
    min_foot_separation: float = 0.10
    capture_gain: float = 1.0
    position_gain: float = 0.0
    max_position_error: float = 0.15
    touchdown_min_phase: float = 0.6
    touchdown_speed: float = 0.0
    touchdown_search: float = 0.0
    load_ramp: float = 0.0
    late_liftoff_tolerance: float = 0.25
    phase_slip: bool = False
    foothold_freeze_phase: float = 0.5
    crawl_margin: float = 0.03
    com_offset_b: tuple[float, float] = (0.0, 0.0)
    stand_position_tol: float = 0.06
    stand_yaw_tol: float = math.radians(8.0)
    crawl_max_speed: float = 0.15
    hysteresis: float = 0.8
    stop_speed: float = 0.05
    lookahead: float = 1.0
    lookahead_samples: int = 11
    choice_interval: float = 0.05
    square_up: bool = True
    square_tol: float = 0.03
    shift_return_time: float = 0.3
    precise: bool = False
    keep_out: tuple[tuple[float, float, float, float], ...] = ()
    keep_out_margin: float = 0.05

    def __post_init__(self) -> None:
        if not isinstance(self.trot, GaitSchedule) or not isinstance(self.crawl, GaitSchedule):
            raise ValueError("GaitParams.trot and .crawl must be GaitSchedule objects")
        if not self.crawl.is_static:
            raise ValueError("GaitParams.crawl must be a crawl schedule (see crawl_schedule)")
        tr = self.trot
        off = tr.offsets
        if (tr.is_static or tr.duty < 0.5 or off[0] != off[3] or off[1] != off[2]
                or abs(math.remainder(off[1] - off[0], 1.0)) != 0.5):
            raise ValueError("GaitParams.trot must be a trot (see trot_schedule): diagonal pairs FL+RR and FR+RL "
                             f"half a period apart, duty >= 0.5; got offsets {off} and duty {tr.duty}")
        cr = self.crawl
        expect = crawl_schedule(cr.period, 1.0 - cr.shift_fraction, cr.order)
        if cr.offsets != expect.offsets or abs(cr.duty - expect.duty) > 1e-12:
            raise ValueError("GaitParams.crawl must have the offsets and duty of its order and shift fraction "
                             f"(see crawl_schedule): expected {expect.offsets} and {expect.duty}, got "
                             f"{cr.offsets} and {cr.duty}")
        positive = ("stand_height", "hip_x", "hip_y", "reach_radius", "lookahead", "choice_interval",
                    "max_position_error", "shift_return_time", "crawl_max_speed")
        nonneg = ("trot_clearance", "crawl_clearance", "foot_radius", "min_foot_separation", "capture_gain",
                  "position_gain",
                  "touchdown_speed", "touchdown_search", "load_ramp",
                  "crawl_margin", "stand_position_tol", "stand_yaw_tol", "stop_speed", "square_tol",
                  "keep_out_margin")
        unit = ("touchdown_min_phase", "late_liftoff_tolerance", "foothold_freeze_phase", "hysteresis")
        for name in positive + nonneg + unit + ("ground_z",):
            v = _scalar(f"GaitParams.{name}", getattr(self, name))
            if name in positive and v <= 0.0:
                raise ValueError(f"GaitParams.{name} must be > 0, got {v!r}")
            if name in nonneg and v < 0.0:
                raise ValueError(f"GaitParams.{name} must be >= 0, got {v!r}")
            if name in unit and not 0.0 <= v <= 1.0:
                raise ValueError(f"GaitParams.{name} must lie in [0, 1], got {v!r}")
            if name in ("touchdown_min_phase", "late_liftoff_tolerance") and v == 0.0:
                raise ValueError(f"GaitParams.{name} must be > 0 (at 0 a leg {'never swings' if name[0] == 't' else 'lifts only on a tick exactly at its lift-off time'})")
        com = _array("GaitParams.com_offset_b", self.com_offset_b, (2,))
        object.__setattr__(self, "com_offset_b", (float(com[0]), float(com[1])))  # kept as floats, not a list
        boxes = []
        for k, box in enumerate(self.keep_out):
            b = _array(f"GaitParams.keep_out[{k}]", box, (4,))
            if not (b[0] < b[1] and b[2] < b[3]):
                raise ValueError(f"GaitParams.keep_out[{k}] must be (x_min, x_max, y_min, y_max) with min < max, "
                                 f"got {tuple(box)!r}")
            boxes.append(tuple(float(x) for x in b))
        object.__setattr__(self, "keep_out", tuple(boxes))  # e.g. an array of boxes: a tuple of float 4-tuples
        if (isinstance(self.lookahead_samples, bool) or not isinstance(self.lookahead_samples, (int, np.integer))
                or self.lookahead_samples < 1):
            raise ValueError(f"GaitParams.lookahead_samples must be an integer >= 1, got {self.lookahead_samples!r}")

    @property
    def nominal_xy(self) -> np.ndarray:
        """Nominal foot xy in the trunk frame, (4, 2)."""
        # the foot pattern is centred on the COM (not the trunk origin), so that a trot's diagonal support line
        # passes under the COM and a crawl's support triangles stay around it
        return nominal_feet_xy(self.hip_x, self.hip_y) + np.asarray(self.com_offset_b, dtype=float)

    @property
    def turn_radius(self) -> float:
        """r_turn = |(hip_x, hip_y)|: converts a yaw rate into a foot speed."""
        return math.hypot(self.hip_x, self.hip_y)

    @property
    def foot_z(self) -> float:
        """Height of a foot centre standing on the ground: ground_z + foot_radius."""
        return self.ground_z + self.foot_radius


# ------------------------------------------------------------------------------------------- the command
@dataclass
class GaitCommand:
    """What the gait asks of the whole-body controller at time t (world frame, legs FL FR RL RR).

    - ``contact`` (4,) bool: stance legs (contact + friction tasks); the others swing (zero force, swing task).
    - ``foot_pos``, ``foot_vel``, ``foot_acc`` (4, 3): desired foot motion; a stance leg holds its touchdown
      point with zero velocity and acceleration.
    - ``foothold`` (4, 3): where each swing leg will touch down (a stance leg: its hold point).
    - ``swing_phase`` (4,): (t - t_liftoff)/T_swing in [0, 1] for swing legs, 0 for stance legs.
    - ``base_shift``, ``base_shift_vel``, ``base_shift_acc`` (2,): add to the planned base xy and its rates
      (the crawl's shift minus :attr:`GaitScheduler.load_offset`; the rates are the crawl's).
    - ``com_target`` (2,): where the centre of pressure is wanted: the planned COM + the crawl's shift (with a
      load offset d the COM itself is wanted d away from it).
    - ``stability_margin``: distance of com_target inside the support polygon of the stance feet (m; negative
      outside; NaN with fewer than three stance feet), computed on access from ``support`` (k, 2), the stance
      feet's hold points in xy.
    - ``touchdown`` / ``liftoff`` (4,) bool: events of this tick. ``early_touchdown``: contact measured after at
      least ``touchdown_min_phase`` of the swing; ``late_touchdown``: no contact at the scheduled end, the leg
      was put in stance by the timing fallback. Both flags stay set until the leg lifts again.
    - ``gait``: the gait being executed; ``gait_desired``: the automatic/forced choice; ``stopping``: walking
      towards a four-foot stand (remaining swings, optional squaring-up step).
    - ``load`` (4,): load factor in [0, 1] of each foot: 0 for swing legs; for a stance leg
      min(1, (t - t_touchdown)/load_ramp, (t_liftoff - t)/load_ramp), with t_liftoff its next scheduled lift-off
      (only counted while no other leg swings, i.e. while the leg could lift). The controller caps the normal
      force with it, so a foot takes its share of the weight over load_ramp instead of in one tick.
    """

    t: float
    gait: str
    gait_desired: str
    contact: np.ndarray
    swing_phase: np.ndarray
    foot_pos: np.ndarray
    foot_vel: np.ndarray
    foot_acc: np.ndarray
    foothold: np.ndarray
    base_shift: np.ndarray
    base_shift_vel: np.ndarray
    base_shift_acc: np.ndarray
    com_target: np.ndarray
    support: np.ndarray  # (k, 2): the stance feet's hold points, xy (the support polygon's vertices)
    touchdown: np.ndarray
    liftoff: np.ndarray
    early_touchdown: np.ndarray
    late_touchdown: np.ndarray
    stopping: bool
    swing_duration: float
    stance_duration: float
    load: np.ndarray = field(default_factory=lambda: np.ones(4))

    @property
    def stability_margin(self) -> float:
        """Distance of ``com_target`` inside the support polygon (m; negative outside, NaN with fewer than three
        stance feet); computed when asked (a diagnostic: the gait itself keeps the crawl's COM margin)."""
        return polygon_margin(self.com_target, self.support) if len(self.support) >= 3 else math.nan

    @property
    def stance_legs(self) -> list[str]:
        """Names of the stance legs."""
        return [n for n, c in zip(LEGS, self.contact) if c]

    @property
    def swing_legs(self) -> list[str]:
        """Names of the swing legs."""
        return [n for n, c in zip(LEGS, self.contact) if not c]


# ----------------------------------------------------------------------------------------- the scheduler
class GaitScheduler:
    """Stateful gait scheduler: contact schedule, touchdown detection, footholds, swing trajectories, crawl shift.

    Call :meth:`update` every control tick with non-decreasing t. The planned base trajectory comes from
    ``base_at(t) -> (X, twist[, accel])`` (e.g. ``lambda t: traj.sample(t)``); without one the base is
    extrapolated from the measured pose with the desired twist (position only, orientation held).

    Leg state machine (walking gaits): a stance leg lifts off at the start of its scheduled swing window
    (at most ``late_liftoff_tolerance`` of the swing late, else it waits a cycle; with ``GaitParams.phase_slip``
    a trot's late lift-off instead moves the schedule's phase by the delay, t0 <- t0 + delay, so that delays do
    not add up over cycles into a skipped step while the base keeps moving), but only while no other leg
    swings and at least ``load_ramp`` after the last touchdown of the others (so that they carry its load); a late
    lift-off keeps the full swing duration, its touchdown time moving by the same delay. A swing leg touches down
    when its measured contact turns true after ``touchdown_min_phase`` of the swing (early touchdown), or, with no
    contact, ``touchdown_search`` of the swing after the scheduled end (timing fallback, flagged late), having
    kept descending at ``touchdown_speed`` meanwhile.

    Crawl: in slot m the centre of mass target c_m is latched as the projection of the planned COM at mid-swing
    onto the stance triangle inset by ``crawl_margin``; during the slot's shift phase
    c(t) = c_{m-1} + q(tau/s) (c_m - c_{m-1}) (quintic q), during the swing c(t) = c_m. The base shift is
    c(t) - P(t), P the planned COM. With four feet down the segment c_{m-1} -> c_m stays inside the hull of
    the feet (both ends are inset points of triangles of those feet), so the margin holds throughout.
    """

    def __init__(self, params: GaitParams | None = None, base_at: BaseAt | None = None, native: bool = True) -> None:
        self.params = params if params is not None else GaitParams()
        if not isinstance(self.params, GaitParams):
            raise ValueError("params must be a GaitParams")
        self.native = native
        self._base_at: BaseAt | None = None
        self._nominal_of: GaitParams | None = None  # see _nominal_array
        self.set_base_trajectory(base_at)
        self._force: str | None = None
        self._precise = bool(self.params.precise)
        self._square_up = bool(self.params.square_up)
        self._phase_slip = bool(self.params.phase_slip)
        self.reset()

    # ------------------------------------------------------------------ configuration
    def set_base_trajectory(self, base_at: BaseAt | None) -> None:
        """Set the planned base trajectory ``base_at(t) -> (X, twist[, accel])``, or None to extrapolate."""
        if base_at is not None and not callable(base_at):
            raise ValueError("base_at must be callable or None")
        self._base_at = base_at
        # a planner trajectory's own sample() returns fresh, checked arrays: its samples (a dozen a tick, for the
        # lookahead) skip the checks a user's callback gets (9 of the 13 us each)
        self._base_at_checked = is_planned_sampler(base_at)
        self._choice_t = -math.inf
        # this tick's samples of base_at by time (emptied by update: the plan may change between ticks), read-only
        # by convention: the base at t, at each swing leg's touchdown, the look-ahead's
        self._samples: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    @property
    def native(self) -> bool:
        """Whether the per-tick arithmetic (the planned COM, the footholds, the swing targets) runs in the compiled
        twin ``control._gait_kernels`` (True by default where it is built) or in this module's Python, the
        reference: the same answers bit for bit."""
        return self._native

    @native.setter
    def native(self, value: bool) -> None:
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"native must be True or False, got {value!r}")
        self._native = bool(value) and _kernels is not None

    @property
    def force_gait(self) -> str | None:
        """Operator override: one of GAITS, or None for the automatic choice."""
        return self._force

    @force_gait.setter
    def force_gait(self, name: str | None) -> None:
        if name is not None and name not in GAITS:
            raise ValueError(f"force_gait must be one of {GAITS} or None, got {name!r}")
        self._force = name
        self._choice_t = -math.inf

    @property
    def square_up(self) -> bool:
        """Whether a stop first steps the feet back to their nominal square (``GaitParams.square_up`` at first).
        False stops as soon as the legs in swing are down (e.g. holding a door open, where each step costs
        balance); set during a stop, the squaring steps not yet begun are dropped."""
        return self._square_up

    @square_up.setter
    def square_up(self, value: bool) -> None:
        self._square_up = bool(value)
        if self._stopping and not self._square_up:
            self._done |= ~self._in_swing

    @property
    def phase_slip(self) -> bool:
        """Whether a trot's late lift-off moves the schedule's phase by its delay (``GaitParams.phase_slip`` at
        first): t0 <- t0 + delay, so that late touchdowns slow the cadence instead of adding up, over cycles,
        into a skipped step of a pair (measured in the door mission's walk-through: the rear pair skipped a
        window, the base walked on, the rear left foot was left 0.46 m behind its hip and the robot fell)."""
        return self._phase_slip

    @phase_slip.setter
    def phase_slip(self, value: bool) -> None:
        self._phase_slip = bool(value)

    @property
    def precise(self) -> bool:
        """When True, walking always uses the crawl."""
        return self._precise

    @precise.setter
    def precise(self, value: bool) -> None:
        self._precise = bool(value)
        self._choice_t = -math.inf

    @property
    def gait(self) -> str:
        """The gait being executed."""
        return self._gait

    def reset(self) -> None:
        """Forget all state: the next update starts a four-foot stand on the measured feet."""
        self._initialised = False
        self._t_last = -math.inf
        self._gait = "stand"
        self._sched: GaitSchedule | None = None
        self._t0 = 0.0
        self._stopping = False
        self._done = np.zeros(4, dtype=bool)
        self._in_swing = np.zeros(4, dtype=bool)
        self._hold = np.zeros((4, 3))
        self._lo_pos = np.zeros((4, 3))
        self._foothold = np.zeros((4, 3))
        # per leg, Python lists of floats and ints: the update loops read them one leg at a time, where a
        # numpy scalar costs several times a float (the same IEEE doubles either way)
        self._t_lo = [0.0] * 4
        self._t_td = [0.0] * 4
        self._swing_cycle = [-(10**9)] * 4
        self._early = np.zeros(4, dtype=bool)
        self._late = np.zeros(4, dtype=bool)
        self._t_touch = [-math.inf] * 4
        self._slot = -(10**9)
        self._c_prev = np.zeros(2)
        self._c_target = np.zeros(2)
        self._ret: tuple[float, np.ndarray] | None = None
        self._last_shift = np.zeros(2)
        self._choice_t = -math.inf
        self._choice = "stand"
        self._choice_within = True
        self._choice_speed = 0.0
        self._X_now = np.eye(4)
        self._twist_now = np.zeros(6)
        self._err_xy = (0.0, 0.0)  # the base's tracking error in xy (m), clipped to max_position_error
        self._load_offset = np.zeros(2)

    @property
    def load_offset(self) -> np.ndarray:
        """Load offset d (world xy, m): the base reference moves by -d (``GaitCommand.base_shift``) and the
        foot pattern stays where the plan puts it, so the feet are centred d from the centre of mass; the
        footholds' tracking error is measured from the moved reference. With d = :func:`load_zmp_offset` of an
        external load the feet are centred under the centre of pressure that balances it (the whole-body
        controller passes a fraction of that, ``WbcConfig.hand_load_balance``)."""
        return self._load_offset.copy()

    @load_offset.setter
    def load_offset(self, value: np.ndarray) -> None:
        self.set_load_offset(value)

    def set_load_offset(self, value: np.ndarray, checked: bool = False) -> None:
        """Set :attr:`load_offset`. ``checked``: ``value`` is a finite float (2,) array that the caller hands
        over (the whole-body controller's own, new each tick); it is kept as given, not checked or copied."""
        self._load_offset = value if checked else _array("load_offset", value, (2,)).copy()

    # ------------------------------------------------------------------ base prediction
    def _base(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Planned base (X, twist, accel) at t; accel zeros when base_at gives none."""
        if self._base_at is None:
            X = self._X_now.copy()
            X[:3, 3] += self._twist_now[:3] * (t - self._t_last)
            return X, self._twist_now.copy(), np.zeros(6)
        out = self._samples.get(t)
        if out is not None:
            return out
        out = self._base_at(t)
        if self._base_at_checked:
            self._samples[t] = out
            return out
        if not isinstance(out, (tuple, list)) or len(out) < 2:
            raise ValueError("base_at(t) must return (X, twist) or (X, twist, accel)")
        X = _pose("base_at(t) pose", out[0])
        tw = _array("base_at(t) twist", out[1], (6,))
        acc = _array("base_at(t) accel", out[2], (6,)) if len(out) > 2 and out[2] is not None else np.zeros(6)
        self._samples[t] = X, tw, acc
        return X, tw, acc

    def _com(self, t: float) -> tuple[float, float, float, float, float, float]:
        """Planned COM ground projection P(t) = p + R c_b and its rates, xy (:func:`planned_com`):
        (P_x, P_y, P'_x, P'_y, P''_x, P''_y)."""
        X, tw, acc = self._base(t)
        cx, cy = self.params.com_offset_b
        k = _kernels if self._native else None
        return (k.planned_com if k is not None else planned_com)(X, tw, acc, float(cx), float(cy))

    def _nominal_array(self) -> np.ndarray:
        """``params.nominal_xy`` (4, 2), kept while ``params`` is the same object (a frozen dataclass)."""
        if self._nominal_of is not self.params:
            self._nominal_of = self.params
            self._nominal_xy = self.params.nominal_xy
            self._nominal_xy.flags.writeable = False
            self._nominal_list = [tuple(row) for row in self._nominal_xy.tolist()]
            n = int(self.params.lookahead_samples)
            self._taus = np.linspace(0.0, self.params.lookahead, n).tolist() if n > 1 else [float(self.params.lookahead)]
        return self._nominal_xy

    def _nominal(self) -> list[tuple[float, float]]:
        """``params.nominal_xy`` as Python floats, leg by leg."""
        self._nominal_array()
        return self._nominal_list

    def _lookahead_taus(self) -> list[float]:
        """The look-ahead's sample times from now: ``lookahead_samples`` from 0 to ``lookahead`` (np.linspace's)."""
        self._nominal_array()
        return self._taus

    def _speed(self, tw: np.ndarray) -> float:
        return float(math.hypot(tw[0], tw[1]) + abs(tw[5]) * self.params.turn_radius)

    # ------------------------------------------------------------------ gait choice
    def _choose(self, t: float, feet: np.ndarray) -> str:
        """Automatic gait choice (see GaitParams); updates the cached (within, speed) too."""
        p = self.params
        sup_xy, sup_yaw = support_pose(feet, self._nominal_array())
        within = True
        speed = self._speed(self._twist_now)
        for tau in self._lookahead_taus():
            X, tw, _ = self._base(t + tau)
            if (np.hypot(*(X[:2, 3] - sup_xy)) > p.stand_position_tol
                    or abs(_wrap(_yaw(X[:3, :3]) - sup_yaw)) > p.stand_yaw_tol):
                within = False
            speed = max(speed, self._speed(tw))
        self._choice_within, self._choice_speed = within, speed
        if self._force is not None:
            return self._force
        walking = self._gait != "stand"
        if within and (not walking or speed < p.stop_speed):
            return "stand"
        if self._precise:
            return "crawl"
        threshold = p.crawl_max_speed * (p.hysteresis if self._gait == "trot" else 1.0)
        return "crawl" if speed < threshold else "trot"

    # ------------------------------------------------------------------ transitions
    def _start(self, name: str, t: float) -> None:
        """Start walking gait ``name`` at t (phase 0); a crawl takes over the current shift as c_{-1}."""
        shift = self._shift_return(t)[0]
        self._gait = name
        self._sched = self.params.crawl if name == "crawl" else self.params.trot
        self._t0 = t
        self._stopping = False
        self._done[:] = False
        self._swing_cycle = [-(10**9)] * 4
        if name == "crawl":
            self._c_prev = np.array(self._com(t)[:2]) + shift
            self._c_target = self._c_prev.copy()
            self._slot = -(10**9)
            self._ret = None
        elif np.any(shift != 0.0) and self._ret is None:
            self._ret = (t, shift)

    def _feet_square(self, t: float) -> bool:
        """True when every foot (stance: hold point, swing: foothold) is within square_tol of its nominal
        point under the planned base at the end of the look-ahead (where the base is going to stop)."""
        X, _, _ = self._base(t + self.params.lookahead)
        nom = (X[:3, :3] @ np.c_[self.params.nominal_xy, np.zeros(4)].T).T[:, :2] + X[:2, 3]
        return bool(np.all(np.linalg.norm(self._support_feet()[:, :2] - nom, axis=1) <= self.params.square_tol))

    def _begin_stop(self, t: float) -> None:
        self._stopping = True
        if self._square_up and not self._feet_square(t):
            self._done[:] = False
        else:
            self._done[:] = ~self._in_swing

    def _shift_return(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decaying shift after a crawl: s(t) = (1 - q(tau)) s_a, tau = (t - t_a)/T_return."""
        if self._ret is None:
            return np.zeros(2), np.zeros(2), np.zeros(2)
        t_a, s_a = self._ret
        T = self.params.shift_return_time
        q, dq, ddq = quintic_blend((t - t_a) / T)
        if t - t_a >= T:
            self._ret = None
        return (1.0 - q) * s_a, -dq / T * s_a, -ddq / T**2 * s_a

    # ------------------------------------------------------------------ main entry
    def update(self, t: float, base_pose: np.ndarray, base_twist_desired: np.ndarray,
               foot_positions: np.ndarray, contact_measured: Sequence[bool],
               base_twist_measured: np.ndarray | None = None, checked: bool = False) -> GaitCommand:
        """Advance the gait to time t and return the :class:`GaitCommand`.

        base_pose: measured base pose (4x4); base_twist_desired: commanded base twist now (6, world);
        foot_positions: measured foot centres (4, 3) world; contact_measured: (4,) bools;
        base_twist_measured: measured base twist (6, world) for the capture-point correction
        k (v - v_des) sqrt(h/g) of the footholds (no correction when None).
        Raises ValueError on NaN/inf, wrong shapes, or t earlier than the previous call.
        ``checked``: the arrays are already float arrays of these shapes, finite, the pose rigid and the contacts
        bools (the whole-body controller's own, from a state it checked); they are neither checked nor copied
        (the scheduler reads them during this call only).
        """
        p = self.params
        t = _scalar("t", t)
        if t < self._t_last:
            raise ValueError(f"t went backwards: {t} < {self._t_last} (call reset() to restart)")
        if checked:
            X_now, tw_des, feet = base_pose, base_twist_desired, foot_positions
            cm_arr = contact_measured
            tw_meas = tw_des if base_twist_measured is None else base_twist_measured
        else:
            X_now = _pose("base_pose", base_pose)
            tw_des = _array("base_twist_desired", base_twist_desired, (6,))
            feet = _array("foot_positions", foot_positions, (4, 3))
            cm_arr = np.asarray(contact_measured)
            if cm_arr.shape != (4,):
                raise ValueError(f"contact_measured must have shape (4,), got {cm_arr.shape}")
            if cm_arr.dtype != bool:
                cmf = _array("contact_measured", cm_arr, (4,))
                cm_arr = cmf != 0.0
            tw_meas = tw_des if base_twist_measured is None else _array("base_twist_measured",
                                                                        base_twist_measured, (6,))
        if not self._initialised:
            self._hold = feet.copy()
            self._initialised = True
        self._X_now, self._twist_now = X_now, tw_des
        self._samples.clear()  # base_at may have been replanned since the last tick
        if self._base_at is not None:  # tracking error of the base xy (measured - planned, crawl shift included)
            (mx, my), (bx, by) = X_now[:2, 3].tolist(), self._base(t)[0][:2, 3].tolist()
            (sx, sy), (ox, oy) = self._last_shift.tolist(), self._load_offset.tolist()
            ex, ey = mx - (bx + sx - ox), my - (by + sy - oy)
            n = math.hypot(ex, ey)
            self._err_xy = (ex, ey) if n <= p.max_position_error else (ex * (p.max_position_error / n),
                                                                        ey * (p.max_position_error / n))
        else:
            self._err_xy = (0.0, 0.0)
        self._t_last = t

        # --- gait choice and transitions
        if t - self._choice_t >= p.choice_interval or self._choice_t == -math.inf:
            self._choice = self._choose(t, self._support_feet())
            self._choice_t = t
        desired = self._choice
        if self._gait == "stand":
            if desired != "stand":
                self._start(desired, t)
        elif desired == "stand":
            if not self._stopping:
                self._begin_stop(t)
        else:
            if self._stopping:
                self._stopping = False
                self._done[:] = False
            if desired != self._gait and not self._in_swing.any():
                self._last_shift = self._current_shift(t)[0]
                if self._gait == "crawl":
                    self._ret = (t, self._last_shift.copy())
                self._start(desired, t)

        touchdown = [False] * 4
        liftoff = [False] * 4
        sched = self._sched
        if sched is not None:
            T_sw = sched.swing_duration
            # touchdowns first, so that lift-offs and footholds see the new stance feet
            for i in range(4):
                if not self._in_swing[i]:
                    continue
                s = (t - self._t_lo[i]) / T_sw
                if (cm_arr[i] and s >= p.touchdown_min_phase) or t >= self._t_td[i] + p.touchdown_search * T_sw:
                    self._early[i] = bool(cm_arr[i] and t < self._t_td[i])
                    self._late[i] = bool(not cm_arr[i])
                    self._in_swing[i] = False
                    self._hold[i] = feet[i]
                    self._t_touch[i] = t
                    touchdown[i] = True
                    if self._stopping:
                        self._done[i] = True
            slot_ready = True
            if sched.is_static:  # latch the crawl COM target of a new slot before its leg may lift
                m = sched.slot(t, self._t0)[0]
                if m != self._slot:
                    self._new_slot(m, t)
                slot_ready = m == self._slot
            others_swinging = any(self._in_swing.tolist())  # a leg lifts only once the others are down
            slip = 0.0
            for i in range(4):
                if self._in_swing[i] or (self._stopping and self._done[i]) or not slot_ready or others_swinging:
                    continue
                win = sched.swing_window(i, t, self._t0)
                if win is None:
                    continue
                n, t_lo, t_td = win
                if n == self._swing_cycle[i] or t - t_lo > p.late_liftoff_tolerance * T_sw or t >= t_td:
                    continue
                if t < self._t_ready(i):
                    continue  # the others took over the load only just now: unload this foot first
                self._swing_cycle[i] = n
                self._in_swing[i] = True
                delay = t - t_lo  # a late lift-off keeps the full swing duration (touchdown shifted too)
                slip = max(slip, delay)
                self._t_lo[i], self._t_td[i] = t_lo + delay, t_td + delay
                self._lo_pos[i] = feet[i]
                self._early[i] = self._late[i] = False
                liftoff[i] = True
            if self._phase_slip and slip > 0.0 and not sched.is_static:
                self._t0 += slip  # the late pair's window now starts when it lifted: later windows follow it
            # footholds of swing legs
            stale = liftoff.copy()  # a list: the foothold kernel reads it leg by leg
            for i in range(4):
                if not self._in_swing[i]:
                    continue
                s = (t - self._t_lo[i]) / T_sw
                if liftoff[i] or s < p.foothold_freeze_phase:
                    self._foothold[i] = self._plan_foothold(i, tw_meas, tw_des, stale)
                    stale[i] = False
            if self._stopping and self._done.all() and not self._in_swing.any():
                shift = self._current_shift(t)[0]
                self._gait = "stand"
                self._sched = None
                self._stopping = False
                self._ret = (t, shift) if np.any(shift != 0.0) else None

        # --- outputs
        shift, dshift, ddshift = self._current_shift(t)
        self._last_shift = shift
        contact = ~self._in_swing
        sched = self._sched
        clearance = p.crawl_clearance if self._gait == "crawl" else p.trot_clearance
        k = _kernels if self._native else None
        foot_pos, foot_vel, foot_acc, foothold, swing_phase = (  # floats: Python's power, as checked
            k.swing_outputs if k is not None else swing_outputs)(
            self._hold, self._lo_pos, self._foothold, self._in_swing.tolist(), self._t_lo, t,
            float(sched.swing_duration) if sched is not None else 1.0, float(clearance), float(p.touchdown_speed))
        load = self._load(t, contact)
        com = np.array(self._com(t)[:2]) + shift
        return GaitCommand(
            t=t, gait=self._gait, gait_desired=desired, contact=contact, swing_phase=swing_phase,
            foot_pos=foot_pos, foot_vel=foot_vel, foot_acc=foot_acc, foothold=foothold,
            base_shift=shift - self._load_offset, base_shift_vel=dshift, base_shift_acc=ddshift, com_target=com,
            support=self._hold[contact, :2], touchdown=np.array(touchdown), liftoff=np.array(liftoff),
            early_touchdown=self._early.copy(), late_touchdown=self._late.copy(), stopping=self._stopping,
            swing_duration=sched.swing_duration if sched is not None else 0.0,
            stance_duration=sched.stance_duration if sched is not None else 0.0, load=load)

    def _load(self, t: float, contact: np.ndarray) -> np.ndarray:
        """Load factor of each foot (see :attr:`GaitCommand.load`)."""
        ramp = self.params.load_ramp
        load = contact.astype(float)
        if ramp <= 0.0:
            return load
        sched = self._sched
        anyone_swinging = any(self._in_swing.tolist())
        for i, stance in enumerate(contact.tolist()):
            if not stance:
                continue
            up = (t - self._t_touch[i]) / ramp
            down = math.inf
            if sched is not None and not anyone_swinging and not (self._stopping and self._done[i]):
                win = sched.swing_window(i, t, self._t0)
                phase = ((t - self._t0) / sched.period + sched.offsets[i]) % 1.0  # GaitSchedule.phase, in floats
                if win is not None and win[0] != self._swing_cycle[i]:  # due to lift now (late)
                    t_lift = t
                elif phase < sched.duty:
                    t_lift = t + (sched.duty - phase) * sched.period
                else:
                    t_lift = math.inf
                down = (max(t_lift, self._t_ready(i)) - t) / ramp
            load[i] = min(1.0, max(0.0, min(up, down)))
        return load

    def _t_ready(self, i: int) -> float:
        """Earliest lift-off of leg i: load_ramp after the latest touchdown of the other legs."""
        others = [self._t_touch[j] for j in range(4) if j != i]
        return max(others) + self.params.load_ramp

    # ------------------------------------------------------------------ internals
    def _plan_foothold(self, i: int, tw_meas: np.ndarray, tw_des: np.ndarray, stale: list[bool]) -> np.ndarray:
        """Foothold of swing leg i: Raibert + capture point at its touchdown time, clipped to the reach disc
        around the nominal foot point under the hip at touchdown, and kept away from the other feet (stance
        feet where they stand, other swing legs at their footholds unless ``stale``, i.e. not planned yet).

        The hip at touchdown is predicted from the plan plus the current tracking error e = p_measured - p_planned
        (xy, clipped to ``max_position_error``): the base is assumed to keep its error until then. The desired
        velocity of the capture-point term carries a position feedback, v_des' = v_des - K_p e
        (K_p = ``position_gain``), so footholds = Raibert(planned hip + e) + k (v - v_des + K_p e) sqrt(h/g).
        Placing feet under the *planned* hip instead would be a positive feedback for the inverted pendulum
        (a lagging base would step ahead of itself and lag more)."""
        p = self.params
        sched = self._sched
        assert sched is not None
        X_td, tw_td, _ = self._base(float(self._t_td[i]))
        ex, ey = self._err_xy
        nom_x, nom_y = self._nominal()[i]
        args = (X_td, tw_td, nom_x, nom_y, ex, ey, float(sched.stance_duration), tw_meas, tw_des,
                float(p.position_gain), float(p.stand_height), float(p.capture_gain), float(p.reach_radius),
                self._hold, self._foothold, i, self._in_swing.tolist(), stale, float(p.min_foot_separation),
                p.keep_out, float(p.keep_out_margin))
        k = _kernels if self._native else None
        xy = k.foothold_xy(*args) if k is not None else None
        if xy is None:  # the reference (or its grid, where the kernel's rounds do not settle)
            xy = foothold_xy(*args)
        return np.array([xy[0], xy[1], p.foot_z])

    def _support_feet(self) -> np.ndarray:
        """Where the feet support the base: stance legs at their hold points, swing legs at their footholds."""
        return np.where(self._in_swing[:, None], self._foothold, self._hold)

    def _current_shift(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Base shift (xy) and its rates at t for the gait being executed."""
        if self._gait != "crawl" or self._sched is None:
            return self._shift_return(t)
        sched = self._sched
        m, tau = sched.slot(t, self._t0)
        if m != self._slot:
            self._new_slot(m, t)
        Px, Py, dPx, dPy, ddPx, ddPy = self._com(t)
        P, dP, ddP = np.array([Px, Py]), np.array([dPx, dPy]), np.array([ddPx, ddPy])
        s = sched.shift_fraction
        T_slot = sched.period / 4.0
        if m == self._slot and s > 0.0 and tau < s:
            q, dq, ddq = quintic_blend(tau / s)
            d = self._c_target - self._c_prev
            c = self._c_prev + q * d
            dc = dq / (s * T_slot) * d
            ddc = ddq / (s * T_slot) ** 2 * d
        else:
            c, dc, ddc = self._c_target, np.zeros(2), np.zeros(2)
        return c - P, dc - dP, ddc - ddP

    def _new_slot(self, m: int, t: float) -> None:
        """Latch the crawl COM target of slot m: the planned COM at mid-swing projected onto the inset
        support triangle of the three legs that stay down."""
        sched = self._sched
        assert sched is not None
        leg = LEGS.index(sched.order[m % 4])
        others = [j for j in range(4) if j != leg]
        if self._in_swing[others].any():
            return  # the previous slot's leg has not touched down yet: latch on a later tick
        self._c_prev = self._c_target.copy()
        self._slot = m
        if self._in_swing[leg] or (self._stopping and self._done[leg]):
            return  # no swing in this slot: hold the COM where it is
        T_slot = sched.period / 4.0
        t_slot = self._t0 + m * T_slot
        t_mid = t_slot + (sched.shift_fraction + 0.5 * (1.0 - sched.shift_fraction)) * T_slot
        P_mid = np.array(self._com(t_mid)[:2])
        inset, inc, r = inset_triangle(self._hold[others, :2], self.params.crawl_margin)
        self._c_target = project_to_polygon(P_mid, inset) if r > self.params.crawl_margin else inc
