"""Key poses of the door mission, from the door's geometry only (never its springs, damping or latch).

Phases (paper, section V), base and gripper planned together:

1. ``approach``: the trunk walks to a stance ``stance_distance`` in front of the grasp point, its arm mount on
   the line through the grasp point along the approach direction (a 5-DoF arm keeps its approach direction
   in the vertical plane through its waist axis); the gripper goes to a pre-grasp pose ``pregrasp`` back
   along the approach.
2. ``grasp``: the gripper moves in along its approach axis (world +x) to the lever, fingers closing
   vertically (gripper y = world +z) so the lever sits between them; then the gripper closes.
3. ``turn_handle``: the gripper follows the lever's arc about the handle axis (one screw segment, eq 3:
   a pure rotation about a fixed line is a constant screw, so the interpolated origin stays on the arc).
4. ``push_open``: the gripper follows the handle's circle about the hinge axis to ``door_angle`` (again one
   screw segment), while the base walks in through the doorway on a lane near the free-edge jamb
   (smooth spline through keypoints that keep the arm mount behind the handle, about ``push_reach`` back along
   the approach; the trunk moves into the lane by door_angle / ``lane_shift`` and, once wholly past the wall,
   drifts back to that mount line so the arm stays in reach).
5. ``rotate_base``: holding the door, the trunk turns in place (``turn_base``, the default) to yaw
   ``door_angle - 90 deg`` (clamped to [-45 deg, 0]), its side parallel to the open leaf; or it holds its
   heading. Measured in the mission: turning in place (crawl steps) with the door pulling the hand tipped the
   robot over, holding the heading on four feet does not; for an 80 deg door the turn would be 10 deg.
6. ``release``: the gripper turns the handle back up (screw about the open leaf's handle axis), so the lever
   does not spring against the fingers, opens, backs straight off the lever by ``backoff`` (a third of
   ``retract``) and folds onto the trunk (the gripper's home pose; the door mission keeps the backed-off pose
   instead: see its release phase), ``retract`` s in all, before the swinging
   leaf reaches it. The leaf then comes to rest on the trunk's side, as
   in the paper, and slides along it during the walk-through.
7. ``walk_through``: the trunk walks along its heading, and ``walk_out_side`` to the side away from the hinge
   (one straight segment: diagonally, away from the leaf resting on its side), until it is more than
   max(0.9, width) beyond the door plane and its footprint is clear of the circle of radius ``width`` about the
   hinge (the door closes behind it); the gripper returns to its folded pose on the trunk.

Base poses are trunk poses: level, at the standing height, yaw only. The planned door angle during the push
follows the gripper's screw exactly: door_angle * s(t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pinocchio as pin

from models import door as door_model
from models import figures as robot_figures
from models.door import DoorGeometry, DoorParams
from models.robot import RobotParams

from .se3 import check_pose
from .timescaling import cubic
from .trajectory import Trajectory

# ---- robot facts used for key poses (trunk frame: x forward, z up) --------------------------------------
TRUNK_HEIGHT = round(RobotParams().standing_height(), 3)  # the standing keyframe's (0.38005), to the millimetre
ARM_MOUNT = np.array(RobotParams().arm_mount)  # arm base on the trunk top, forward of the trunk centre
SHOULDER = ARM_MOUNT + np.array([0.0, 0.0, robot_figures.ARM[0].origin[2] + robot_figures.ARM[1].origin[2]])
ARM_REACH = robot_figures.ARM_REACH  # shoulder to gripper at full stretch
REACH_LIMIT = 0.65  # keep gripper targets this close to the shoulder
FOOTPRINT = robot_figures.FOOTPRINT  # trunk + legs, length x width, centred on the trunk centre

DOOR_ANGLE_RANGE = (math.radians(55.0), math.radians(105.0))  # target openings the key poses are checked for
PHASES = ("approach", "grasp", "turn_handle", "push_open", "rotate_base", "release", "walk_through")


@dataclass(frozen=True)
class Phase:
    """One phase of the mission, [t_start, t_end] in plan seconds."""

    name: str
    t_start: float
    t_end: float


@dataclass
class KeypointPath:
    """Keypoints of one frame: times (n,), world poses (n, 4, 4) and one mode and scaling per segment."""

    times: np.ndarray
    poses: np.ndarray
    modes: list[str]
    scalings: list[str]

    def trajectory(self) -> Trajectory:
        """The planner Trajectory through these keypoints."""
        return Trajectory.from_keypoints(self.times, self.poses, mode=self.modes, scaling=self.scalings)


@dataclass(frozen=True)
class PhaseDurations:
    """Durations (s). ``approach`` and ``walk_through`` are at least these, longer for long walks."""

    approach: float = 4.0
    move_in: float = 1.5
    close: float = 0.5
    turn_handle: float = 1.5
    push_open: float = 6.0  # for 80 deg; scaled with the door angle (at least 3 s)
    rotate_base: float = 2.0
    return_handle: float = 1.0
    open: float = 0.15  # fingers open; the door starts to swing back at once
    retract: float = 0.6  # the arm folds onto the trunk before the swinging leaf reaches it
    walk_through: float = 3.0
    walk_speed: float = 0.25  # m/s, sets approach/walk_through durations for longer walks

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not (
                    math.isfinite(value) and value > 0):
                raise ValueError(f"PhaseDurations.{name} must be a positive finite number (s), got {value!r}")


@dataclass
class DoorPlan:
    """The door mission: phases, base and gripper keypoints, and the door/handle angles they imply."""

    phases: list[Phase]
    base: KeypointPath
    gripper: KeypointPath
    geometry: DoorGeometry
    door_angle: float  # target door angle (rad)
    handle_angle: float  # handle turn (rad), after clamping
    grasp_along: float  # grasp point along the lever (m)
    handle_return: tuple[float, float] = (0.0, 0.0)  # [t0, t1] of turning the handle back up, within release
    gripper_events: list[tuple[float, str]] = field(default_factory=list)  # (t, "close" | "open")

    @property
    def duration(self) -> float:
        """End time of the last phase."""
        return self.phases[-1].t_end

    def phase(self, name: str) -> Phase:
        """The phase called ``name``; ValueError if there is none."""
        for p in self.phases:
            if p.name == name:
                return p
        raise ValueError(f"no phase {name!r}; phases are {[p.name for p in self.phases]}")

    def trajectories(self) -> tuple[Trajectory, Trajectory]:
        """(base, gripper) Trajectories in the world frame."""
        return self.base.trajectory(), self.gripper.trajectory()

    def planned_door_angle(self, t: float | np.ndarray) -> np.ndarray | float:
        """Door angle the plan assumes at t: 0 before the push, door_angle * s(t) during it, then held.

        After ``release`` the door closes by itself; the plan does not model that (the walk-through ends
        clear of the whole sweep instead).
        """
        push = self.phase("push_open")
        s, _, _ = cubic(push.t_start, push.t_end, t)
        return self.door_angle * s

    def planned_handle_angle(self, t: float | np.ndarray) -> np.ndarray | float:
        """Handle angle the plan assumes: turned by handle_angle * s(t) in ``turn_handle``, held through the push,
        turned back by the gripper at the start of ``release`` (before it opens)."""
        turn = self.phase("turn_handle")
        s_turn, _, _ = cubic(turn.t_start, turn.t_end, t)
        s_back, _, _ = cubic(self.handle_return[0], self.handle_return[1], t)
        out = self.handle_angle * (np.asarray(s_turn) - np.asarray(s_back))
        return float(out) if out.ndim == 0 else out


# ---- small geometry helpers ------------------------------------------------------------------------------
def _rz(yaw: float) -> np.ndarray:
    """Rotation about world z (pin.exp3 of yaw * z)."""
    return pin.exp3(np.array([0.0, 0.0, yaw]))


def _pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = p
    return X


def base_pose(x: float, y: float, yaw: float, height: float = TRUNK_HEIGHT) -> np.ndarray:
    """Level trunk pose at (x, y, height) with heading ``yaw``."""
    return _pose(_rz(yaw), np.array([x, y, height]))


def shoulder_position(base: np.ndarray) -> np.ndarray:
    """World position of the arm's shoulder for a trunk pose."""
    return base[:3, :3] @ SHOULDER + base[:3, 3]


def footprint_corners(base: np.ndarray, footprint: tuple[float, float] = FOOTPRINT) -> np.ndarray:
    """(4, 2) world xy corners of the robot's footprint (length x width, centred on the trunk, along its heading)."""
    hl, hw = footprint[0] / 2, footprint[1] / 2
    local = np.array([[hl, hw, 0], [hl, -hw, 0], [-hl, -hw, 0], [-hl, hw, 0]])
    return (local @ base[:3, :3].T + base[:3, 3])[:, :2]


def footprint_distance(base: np.ndarray, point_xy: np.ndarray, footprint: tuple[float, float] = FOOTPRINT) -> float:
    """Distance from a world xy point to the robot's footprint rectangle (0 inside)."""
    R = base[:2, :2]
    local = R.T @ (np.asarray(point_xy, dtype=float) - base[:2, 3])
    half = np.array(footprint) / 2
    return float(np.linalg.norm(np.maximum(np.abs(local) - half, 0.0)))


@lru_cache(maxsize=1)
def gripper_home_in_base() -> np.ndarray:
    """Gripper site pose relative to the trunk with the arm folded (the standing keyframe's arm).

    Forward kinematics of ``models``' robot (Pinocchio), in the standing keyframe.
    """
    import models

    model = models.build_pinocchio()
    data = model.createData()
    qpos = models.standing_qpos()
    q, _ = models.to_pinocchio(None, qpos, np.zeros(models.NV))
    pin.framesForwardKinematics(model, data, q)
    trunk = data.oMf[model.getFrameId("trunk")] if model.existFrame("trunk") else pin.SE3(
        pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix(), q[:3])
    X = (trunk.actInv(data.oMf[model.getFrameId("gripper")])).homogeneous
    X.setflags(write=False)
    return X


def _grasp_rotation(geo: DoorGeometry) -> np.ndarray:
    """Gripper rotation at the closed door, handle up: x = approach (into the leaf), y = hinge axis (up)."""
    x = -geo.closed_normal
    y = geo.hinge_axis
    return np.column_stack([x, y, np.cross(x, y)])


def gripper_on_handle(geo: DoorGeometry, door_angle: float, handle_angle: float, along: float) -> np.ndarray:
    """Gripper pose holding the lever ``along`` m from its pivot, for given door and handle angles.

    R = exp(hinge_axis * door_angle) exp(handle_axis * handle_angle) R_grasp; p = geo.handle_point(...).
    """
    R = pin.exp3(geo.hinge_axis * door_angle) @ pin.exp3(geo.handle_axis * handle_angle) @ _grasp_rotation(geo)
    return _pose(R, geo.handle_point(door_angle, handle_angle, along))


LEAF_ANGLE_STEP = 0.002  # rad: the grid of leaf_contact_angle


def _leaf_polar(geo: DoorGeometry, points: np.ndarray, radii: np.ndarray, gap: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked spheres in polar coordinates about the hinge: (r, psi, rho), see :func:`leaf_contact_angle`."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    rho = np.asarray(radii, dtype=float).reshape(-1)
    if len(rho) != len(pts):
        raise ValueError(f"need one radius per point, got {len(rho)} radii for {len(pts)} points")
    if gap < 0 or not np.all(np.isfinite(pts)) or not np.all(np.isfinite(rho)) or np.any(rho < 0):
        raise ValueError("points must be finite, radii and gap non-negative")
    d0 = np.cross(geo.hinge_axis, geo.closed_normal)  # closed leaf: hinge -> free edge
    d0 = d0 / np.linalg.norm(d0)
    d1 = np.cross(geo.hinge_axis, d0)  # direction of increasing angle
    rel = pts - geo.hinge_point
    x, y = rel @ d0, rel @ d1
    return np.hypot(x, y), np.arctan2(y, x), rho


def _leaf_distance(geo: DoorGeometry, r: np.ndarray, psi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Distance of the points (r, psi) to the leaf's section rectangle at angle(s) ``theta`` (broadcast)."""
    along, across = r * np.cos(psi - theta), r * np.sin(psi - theta)
    return np.hypot(np.maximum(np.maximum(-along, along - geo.width), 0.0),
                    np.maximum(np.abs(across) - geo.thickness / 2, 0.0))


def leaf_contact_angle(geo: DoorGeometry, points: np.ndarray, radii: np.ndarray, gap: float = 0.0,
                       below: float | None = None) -> float | None:
    """The largest door angle below ``below`` (default pi) at which the closing leaf comes within ``gap`` of one
    of the spheres (``points`` (N, 3) world, ``radii`` (N,)), or None if it would close without meeting any.

    In the horizontal plane about the hinge point h, with d_0 = hinge_axis x closed_normal (the closed leaf's
    direction from the hinge to its free edge) and d_1 = hinge_axis x d_0 (the direction of opening), a point at
    polar coordinates (r, psi) (psi = atan2(d . d_1, d . d_0), d = p - h) sits at along = r cos(psi - theta),
    across = r sin(psi - theta) in the frame of the leaf at angle theta, whose section is the rectangle
    [0, width] x [-thickness/2, thickness/2]. It touches the leaf when its distance to the rectangle,
    hypot(max(-along, 0, along - width), max(|across| - thickness/2, 0)), is at most rho + gap (this covers the
    face and the free edge's end). The angle is searched on a grid of ``LEAF_ANGLE_STEP`` from ``below`` down
    to 0, so it is the true one to within a step. Only spheres on the closing side count (psi < ``below``).
    """
    r, psi, rho = _leaf_polar(geo, points, radii, gap)
    lim = math.pi if below is None else float(below)
    ok = (psi < lim) & (r - rho - gap <= math.hypot(geo.width, geo.thickness / 2))
    if not np.any(ok) or lim <= 0:
        return None
    r, psi, reach = r[ok], psi[ok], rho[ok] + gap
    thetas = np.arange(lim, 0.0, -LEAF_ANGLE_STEP)[:, None]  # (K, 1), from the current angle down
    hit = np.any(_leaf_distance(geo, r, psi, thetas) <= reach, axis=1)
    return float(thetas[np.argmax(hit), 0]) if np.any(hit) else None


def leaf_clearance(geo: DoorGeometry, points: np.ndarray, radii: np.ndarray, angle: float) -> float:
    """The smallest gap (m) between the leaf at ``angle`` and the spheres on its closing side (psi < angle),
    min(distance to the leaf's section rectangle - rho) as in :func:`leaf_contact_angle`; inf if there are
    none. ``leaf_clearance(...) <= gap`` exactly when ``leaf_contact_angle(..., gap, below=angle)`` is
    ``angle`` itself (the leaf is within ``gap`` now)."""
    r, psi, rho = _leaf_polar(geo, points, radii, 0.0)
    ok = psi < angle
    if not np.any(ok):
        return math.inf
    return float(np.min(_leaf_distance(geo, r[ok], psi[ok], float(angle)) - rho[ok]))


def lever_distance(geo: DoorGeometry, door_angle: float, handle_angle: float, point: np.ndarray) -> float:
    """Distance (m) from ``point`` to the lever's axis, the segment from its pivot to its tip, at the given door
    and handle angles: min over s in [0, L] of |point - handle_point(door_angle, handle_angle, s)|."""
    pivot = geo.handle_point(door_angle, handle_angle, 0.0)
    tip = geo.handle_point(door_angle, handle_angle, geo.handle_length)
    return door_model.segment_distance(np.asarray(point, dtype=float), pivot, tip)


def _yaw_of(v: np.ndarray) -> float:
    return math.atan2(v[1], v[0])


def door_plan(door: DoorParams | DoorGeometry | None = None, *, door_angle: float = math.radians(80.0),
              handle_angle: float = 0.85, grasp_along: float = 0.085, start_pose: np.ndarray | None = None,
              gripper_start: np.ndarray | None = None, stance_distance: float = 0.5, push_reach: float = 0.45,
              pregrasp: float = 0.10, backoff: float | None = None, lane_margin: float | None = None,
              push_lag: float = 0.15, lane_shift: float = 3.0, turn_base: bool = True,
              durations: PhaseDurations | None = None, push_keypoints: int = 8,
              footprint: tuple[float, float] = FOOTPRINT, walk_out_side: float = 0.0) -> DoorPlan:
    """Key poses of the door mission for ``door`` (DoorParams, or its DoorGeometry; default door if None).

    - ``door_angle``: target opening (rad), within [55, 105] deg (the range the key poses are checked for) and
      at most the door's ``hinge_max``.
    - ``handle_angle``: handle turn (rad), clamped to [unlatch + 0.15, handle_max - 0.05] (the upper bound wins
      when they cross). With a DoorGeometry the default door's unlatch/stop angles are used.
    - ``grasp_along``: grasp point along the lever from its pivot (m), within the lever.
    - ``start_pose``: trunk pose at t = 0 (default: origin, facing +x, height 0.38).
    - ``gripper_start``: gripper pose at t = 0 (default: the folded arm on the start trunk pose).
    - ``stance_distance``: horizontal distance trunk centre -> grasp point at the stance;
      ``backoff``: how far the open hand backs straight off the lever at the release (default ``pregrasp``);
      ``push_reach``: horizontal distance arm mount -> handle, behind it along the approach, at the end of the push,
      before the lane's sideways offset (which changes the actual distance: 0.23-0.50 m measured over 55-105 deg
      and 0.8-1.0 m doors, the reach staying within 0.61 m);
      ``push_lag``: extra distance the trunk stays back mid-push (added as push_lag * sin(pi * phi / door_angle));
      ``lane_margin``: clearance between the footprint and the free-edge jamb in the lane through the doorway
      (default 40 % of the slack (width - footprint width) / 2, at most 0.12 m), as a target for the trunk's
      keypoints: the footprint enters the doorway before the lane is reached, and the spline and a diagonal
      ``walk_out_side`` leave it closer on the way (3.6-6 cm measured for 0.8-1.0 m doors);
      ``lane_shift``: the trunk reaches the lane when phi = door_angle / lane_shift;
      ``turn_base``: whether ``rotate_base`` turns the trunk (False: it holds its heading, see above; the door
      mission passes False for its 80 deg opening, where the turn would be 10 deg). Below about 65 deg without
      the turn, the straight walk-through crosses where the leaf stood at ``door_angle``: the released leaf
      then comes to rest on the trunk's side, as it does in the mission.
    - ``footprint``: (length, width) of the robot's outline on the floor, centred on the trunk (default
      ``FOOTPRINT``, the hips-wide stance); the lane keeps it ``lane_margin`` from the free-edge jamb and the
      walk-through end clear of the door's sweep.
    - ``walk_out_side``: how far the walk-through's end lies to the side away from the hinge (m, within
      [0, 0.5]; 0: straight along the heading).
    Raises ValueError for parameters outside these ranges.
    """
    if isinstance(door, DoorGeometry):
        geo, params = door, DoorParams()
    elif door is None or isinstance(door, DoorParams):
        params = door or DoorParams()
        geo = door_model.door_geometry(params)
    else:
        raise ValueError(f"door must be DoorParams, DoorGeometry or None, got {type(door).__name__}")
    hinge_max = params.hinge_max if not isinstance(door, DoorGeometry) else math.pi
    lo_angle, hi_angle = DOOR_ANGLE_RANGE
    if not (math.isfinite(door_angle) and lo_angle <= door_angle <= min(hi_angle, hinge_max)):
        raise ValueError(f"door_angle must be within [{math.degrees(lo_angle):.0f}, "
                         f"{math.degrees(min(hi_angle, hinge_max)):.0f}] deg, got {door_angle!r} rad")
    if not math.isfinite(handle_angle):
        raise ValueError(f"handle_angle must be finite, got {handle_angle!r}")
    lo, hi = params.unlatch_angle + 0.15, params.handle_max - 0.05
    handle_angle = min(max(handle_angle, lo), hi)
    if not (math.isfinite(grasp_along) and 0.0 < grasp_along <= geo.handle_length):
        raise ValueError(f"grasp_along must be in (0, {geo.handle_length}] m, got {grasp_along!r}")
    try:
        length, width = footprint
        footprint = (float(length), float(width))
    except (TypeError, ValueError):
        raise ValueError(f"footprint must be two lengths (m): (length, width), got {footprint!r}") from None
    if not all(math.isfinite(v) and v > 0 for v in footprint):
        raise ValueError(f"footprint must be two positive lengths (m), got {footprint!r}")
    if footprint[1] >= geo.width:
        raise ValueError(f"footprint width {footprint[1]:.3f} m does not fit the {geo.width:.3f} m doorway")
    if lane_margin is None:  # 40 % of the slack between a centred footprint and a jamb, at most 0.12 m
        lane_margin = min(0.12, 0.4 * (geo.width - footprint[1]) / 2)
    for name, value in (("stance_distance", stance_distance), ("push_reach", push_reach), ("pregrasp", pregrasp),
                        ("lane_margin", lane_margin), ("backoff", pregrasp if backoff is None else backoff)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive, got {value!r}")
    if isinstance(push_keypoints, bool) or not isinstance(push_keypoints, (int, np.integer)) or push_keypoints < 2:
        raise ValueError(f"push_keypoints must be an integer of at least 2, got {push_keypoints!r}")
    if not (math.isfinite(walk_out_side) and 0.0 <= walk_out_side <= 0.5):
        raise ValueError(f"walk_out_side must be within [0, 0.5] m, got {walk_out_side!r}")
    dur = durations or PhaseDurations()
    start = base_pose(0.0, 0.0, 0.0) if start_pose is None else check_pose(start_pose, "start_pose").copy()
    home = gripper_home_in_base()
    grip0 = start @ home if gripper_start is None else check_pose(gripper_start, "gripper_start").copy()

    # ---- the grasp and the stance in front of it ---------------------------------------------------------
    approach = -geo.closed_normal  # horizontal, into the leaf
    yaw0 = _yaw_of(approach)
    X_grasp = gripper_on_handle(geo, 0.0, 0.0, grasp_along)
    X_pre = X_grasp.copy()
    X_pre[:3, 3] -= pregrasp * approach
    g0 = X_grasp[:3, 3]
    stance_xy = g0[:2] - stance_distance * approach[:2]
    B_stance = base_pose(stance_xy[0], stance_xy[1], yaw0)
    mount_x = ARM_MOUNT[0]
    rho0 = stance_distance - mount_x  # mount -> grasp point, horizontally
    # lane through the doorway: near the free-edge jamb, footprint inside the opening with lane_margin
    free_edge = geo.hinge_point + (-geo.width) * np.cross(geo.hinge_axis, -geo.closed_normal)  # closed free edge
    side = np.cross(geo.hinge_axis, approach)[:2]  # unit, from the free edge towards the hinge (+y)
    lane_offset = float(free_edge[:2] @ side) + footprint[1] / 2 + lane_margin

    # ---- timeline ---------------------------------------------------------------------------------------
    walk = np.linalg.norm(B_stance[:2, 3] - start[:2, 3])
    t_app = max(dur.approach, walk / dur.walk_speed)
    t = [0.0]
    t.append(t_app)  # approach ends at pre-grasp
    t.append(t[-1] + dur.move_in)  # at the lever
    t.append(t[-1] + dur.close)  # gripper closed: grasp ends
    t.append(t[-1] + dur.turn_handle)
    t_push = max(3.0, dur.push_open * door_angle / math.radians(80.0))
    t.append(t[-1] + t_push)
    t.append(t[-1] + dur.rotate_base)
    t.append(t[-1] + dur.return_handle)
    t.append(t[-1] + dur.open)
    t.append(t[-1] + dur.retract)
    T_app, T_in, T_closed, T_turned, T_pushed, T_rotated, T_returned, T_opened, T_retracted = t[1:]

    # ---- gripper keypoints ------------------------------------------------------------------------------
    X_turned = gripper_on_handle(geo, 0.0, handle_angle, grasp_along)
    X_open = gripper_on_handle(geo, door_angle, handle_angle, grasp_along)
    X_up = gripper_on_handle(geo, door_angle, 0.0, grasp_along)  # handle returned before letting go
    X_back = X_up.copy()  # straight back off the lever first: folding at once dragged it along in the fingers
    X_back[:3, 3] -= (pregrasp if backoff is None else backoff) * X_up[:3, 0]
    T_back = T_opened + dur.retract / 3.0
    g_times = [0.0, T_app, T_in, T_closed, T_turned, T_pushed, T_rotated, T_returned, T_opened, T_back, T_retracted]
    g_poses = [grip0, X_pre, X_grasp, X_grasp, X_turned, X_open, X_open, X_up, X_up, X_back, None]  # fold: below
    g_modes = ["decoupled", "decoupled", "decoupled", "screw", "screw", "decoupled", "screw", "decoupled",
               "decoupled", "decoupled"]

    # ---- base keypoints ---------------------------------------------------------------------------------
    b_times = [0.0, T_app, T_turned]
    b_poses = [start, B_stance, B_stance]
    b_modes = ["decoupled", "decoupled"]
    rz_axis = geo.hinge_axis
    stance_side = float(stance_xy @ side)
    plane = float(geo.hinge_point @ approach)  # the door plane, along the approach
    B_k = B_stance
    for k in range(1, push_keypoints + 1):
        tk = T_turned + k * t_push / push_keypoints
        s, _, _ = cubic(T_turned, T_pushed, tk)
        phi = door_angle * s
        frac = phi / door_angle
        rho = rho0 + (push_reach - rho0) * frac + push_lag * math.sin(math.pi * frac)
        a_k = pin.exp3(rz_axis * phi) @ approach
        mount = geo.handle_point(phi, handle_angle, grasp_along)[:2] - rho * a_k[:2]
        xy = mount - mount_x * approach[:2]
        lateral = stance_side + (lane_offset - stance_side) * min(1.0, lane_shift * frac)
        # once the whole trunk is past the wall, drift back to the mount line (arm aligned, in reach)
        past = (float(xy @ approach[:2]) - footprint[0] / 2) - (plane + geo.thickness + 0.05)
        blend = min(max(past / 0.3, 0.0), 1.0)
        lateral += blend * (float(xy @ side) - lateral)
        xy = xy + (lateral - float(xy @ side)) * side
        B_k = base_pose(xy[0], xy[1], yaw0)
        b_times.append(tk)
        b_poses.append(B_k)
        b_modes.append("smooth")
    B_pushed = B_k
    yaw_r = yaw0 + (min(0.0, max(-math.radians(45.0), door_angle - math.pi / 2)) if turn_base else 0.0)
    B_rot = base_pose(B_pushed[0, 3], B_pushed[1, 3], yaw_r)
    g_poses[-1] = B_rot @ home  # the arm folded onto the trunk
    b_times += [T_rotated, T_retracted]
    b_poses += [B_rot, B_rot]
    b_modes += ["decoupled", "decoupled"]

    # ---- walk through: along the heading until past the door and clear of the door's sweep -----------------
    heading = _rz(yaw_r)[:, 0]
    beyond = max(0.9, geo.width) + 0.1
    clear = geo.width + geo.thickness / 2 + 0.10
    aside = -walk_out_side * side  # away from the hinge
    step = 0.0
    while True:
        xy = B_rot[:2, 3] + step * heading[:2] + aside
        B_end = base_pose(xy[0], xy[1], yaw_r)
        if float(B_end[:3, 3] @ approach) - plane >= beyond and footprint_distance(B_end, geo.hinge_point[:2], footprint) >= clear:
            break
        step += 0.02
        if step > 10.0:  # pragma: no cover - geometry guarantees an exit long before this
            raise ValueError("could not find a walk-through end pose clear of the door")
    T_end = T_retracted + max(dur.walk_through, step / dur.walk_speed)
    b_times.append(T_end)
    b_poses.append(B_end)
    b_modes.append("decoupled")
    g_times.append(T_end)
    g_poses.append(B_end @ home)
    g_modes.append("decoupled")

    phases = [Phase("approach", 0.0, T_app), Phase("grasp", T_app, T_closed), Phase("turn_handle", T_closed, T_turned),
              Phase("push_open", T_turned, T_pushed), Phase("rotate_base", T_pushed, T_rotated),
              Phase("release", T_rotated, T_retracted), Phase("walk_through", T_retracted, T_end)]
    base = KeypointPath(np.array(b_times), np.array(b_poses), b_modes, ["cubic"] * len(b_modes))
    gripper = KeypointPath(np.array(g_times), np.array(g_poses), g_modes, ["cubic"] * len(g_modes))
    return DoorPlan(phases=phases, base=base, gripper=gripper, geometry=geo, door_angle=float(door_angle),
                    handle_angle=float(handle_angle), grasp_along=float(grasp_along),
                    handle_return=(T_rotated, T_returned),
                    gripper_events=[(T_in, "close"), (T_returned, "open")])
