"""Whole-body controller: hierarchical inverse dynamics (eq 4 in control.hqp) and joint torques, eq (5).

Each control tick:
1. Pinocchio terms once (control.description.Workspace.update): M(q), h(q, v) = C(q, v) v + g(q) + D v - tau_ext
   (the model's joint damping, a measured external force if any), frame placements, Jacobians and drifts.
2. Tasks write rows over x = [vdot; lambda]; tasks of one priority are stacked (equality rows scaled by
   sqrt(weight)) into one control.hqp.Level, levels ordered by ``WbcConfig.priorities``. Where it is built,
   control._task_kernels computes those rows and stacks them: the tasks' own numpy arithmetic, compiled, with
   the same rows bit for bit (``WbcConfig.native=False``: the numpy reference).
3. The strict-priority QP of eq (4) gives x* = [vdot*; lambda*].
4. Eq (5), the actuated rows of the equations of motion:
       tau = M_a(q) vdot* + h_a(q, v) - J_{c,a}(q)^T lambda*.

Default priorities (physics first, then the motion tasks, then the preferences):
  0. floating-base dynamics and torque limits;
  1. stance contact, friction cone, joint limits;
  2. base height, roll, pitch and yaw; the gripper's position; swing feet; fingers;
  3. base x and y, and the gripper's orientation (weighted against each other);
  4. posture and force regularisation.
Physics takes two levels so that the actuators' limits never yield. Level 0 is always feasible (zero torque and
zero force: the robot falls freely). When contact, friction and joint limits cannot all hold with those torques
(a stance foot kicked by a closing door, a knee spun at 18 rad/s), level 1 yields. In one physics level the
slacks were shared out among all its rows, and the demanded torques passed the limits: the shoulder asked
108 % while a leaf kicked a rear foot.
When the base and the gripper conflict (a 5-DoF arm cannot reach every 6-D pose alone), the gripper's position
never yields: it may use every joint, the base's included. What yields is shared at level 3 between the
gripper's orientation and the base's horizontal position. The base's x and y carry the larger weight because
the support polygon is narrow (feet 0.27 m apart sideways): letting the base wander under the gripper tips the
robot over, while a few degrees of gripper orientation cost little. Base height and orientation keep level 2
because balance and the legs' reach depend on them.

How walking works (``walking`` on, the default; control.gait has the details and the maths):
- Each tick the gait scheduler (control.gait.GaitScheduler) looks at the base plan: when every planned pose of
  the next second stays within the feet's reach (6 cm, 20 deg of the pose the feet support) it stands; otherwise
  it walks, a static crawl below 0.15 m/s of effective speed (|v_xy| + |w_z| r_turn) and a trot above, and it
  returns to a square four-foot stand when the plan comes to rest. ``gait.force_gait`` overrides the choice.
- Stance legs carry the contact task (foot acceleration zero) and the friction pyramid; swing legs carry the
  swing-foot task (level 2, with the base orientation) and zero force. The gait gives each swing foot a
  quintic-plus-bump trajectory from its lift-off point to its foothold, ``clearance`` high, that meets the ground
  moving down at ``touchdown_speed`` (0.3 m/s): MuJoCo's soft contact needs a few millimetres of penetration to
  carry load, and a foot that arrives with zero speed hovers on the surface.
- Touchdown is measured: ``compute(..., foot_contact=...)`` (touch per foot, e.g. models.foot_contact_forces > 1 N;
  without it the controller takes a foot within ``contact_height`` of the ground as touching). A foot touching
  after 60 % of its swing is in stance at once; a foot still in the air at the scheduled touchdown keeps
  descending for up to ``touchdown_search`` of the swing, then the timing fallback puts it in stance.
- Loads change over ``load_ramp`` (30 ms), not in one tick: a stance foot's normal force is capped at
  f_min + l m g with its load factor l rising from 0 after touchdown and falling to 0 before lift-off, and the
  force regularisation shares the weight in proportion to l. A leg lifts only when no other leg swings and the
  others have had load_ramp to take its load; a late lift-off keeps the full swing (its touchdown moves too).
- Footholds: Raibert's rule with a capture-point term at the planned touchdown time, about the hip of the
  *measured* base (planned hip + the current xy tracking error): stepping under the planned hip would be a
  positive feedback for the inverted pendulum of a trot, a lagging or drifting base stepping away from itself.
  They are clipped to a reach disc around the nominal foot and kept 10 cm from the other feet.
- Crawl: before each leg lifts, the base shifts its centre of mass into the support triangle of the other three
  legs (``GaitCommand.base_shift`` added to the base xy target).
- The gripper keeps its own target throughout: relative to the base target by default, or fixed in the world
  (``set_targets(gripper=..., gripper_in_base=False)``), loco-manipulation.
- A measured force at the hand (``set_hand_force``, e.g. a held door pushing back) moves the centre of pressure
  that balance needs by d (control.gait.load_zmp_offset). The base reference moves by -``hand_load_balance`` d
  and the feet keep the plan's pattern, so the trunk leans against the load over feet that stay where the plan
  puts them (GaitScheduler.load_offset). A trot, with two feet down, otherwise resists a sideways push at the
  hand only by stepping towards it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields

import numpy as np
import pinocchio as pin

import models
from control import hqp
from control.description import RobotDescription, Workspace
from control.gait import (HIP_OFFSET, HIP_Y, GaitCommand, GaitParams, GaitScheduler, _cross, load_zmp_offset,
                          trot_schedule)
from planner.se3 import level_pose
from planner.trajectory import PLANNED, shared_sampler
from control.tasks import (FloatingBaseDynamics, ForceRegularization, FramePose, FrictionCone, JointLimits,
                           Posture, StanceContact, SwingFoot, Task, TaskRows, TorqueLimits, actuated_rows)
from control.tasks.base import native as task_kernels

DEFAULT_PRIORITIES: tuple[tuple[str, ...], ...] = (
    ("floating_base", "torque_limits"),
    ("contact", "friction_cone", "joint_limits"),
    ("base", "gripper", "swing_feet", "fingers"),
    ("base_xy", "gripper_orientation"),
    ("posture", "force_regularization"),
)
ARM_POSE_TASKS = ("gripper", "gripper_orientation")
"""The tasks that :meth:`WholeBodyController.stow_arm` switches off."""


CRITICAL_TASKS = frozenset(("floating_base", "torque_limits", "contact", "friction_cone", "joint_limits",
                            "base", "gripper", "swing_feet", "fingers"))
"""Physics and the motion tasks: every level down to the last one holding one of these must be solved for a tick
to be ok (:attr:`WholeBodyController.critical_levels`, 3 with the default priorities); the levels below may be
degraded (:attr:`WbcStatus.degraded`)."""


@dataclass
class WbcConfig:
    """Gains, friction and the priority list of the whole-body controller."""

    priorities: tuple[tuple[str, ...], ...] = DEFAULT_PRIORITIES
    mu: float = models.figures.CONTROLLER_FRICTION
    base_kp: tuple[float, float] = (150.0, 150.0)
    base_kd: tuple[float, float] = (25.0, 25.0)
    # integral gain of the base orientation (1/s^3; 0: off) and its authority (rad/s^2): an unknown constant moment
    # on the trunk (a held door pulling the hand) otherwise leaves a static tilt of kp e = the moment's acceleration
    base_orientation_ki: float = 0.0
    base_orientation_integral_limit: float = 150.0
    gripper_kp: tuple[float, float] = (900.0, 300.0)
    gripper_kd: tuple[float, float] = (60.0, 35.0)
    gripper_ki: float = 4000.0  # integral gain of the gripper position (unknown constant loads, e.g. a door)
    arm_stow_kp: float = 100.0  # stow_arm: joint-space PD of the arm to its stand angles
    arm_stow_kd: float = 20.0
    posture_kp: float = 20.0
    posture_kd: float = 6.0
    finger_kp: float = 400.0
    finger_kd: float = 40.0
    torque_margin: float = 0.95
    contact_kd: float = 0.0  # 1/s: a stance foot's residual speed decays with this rate (0: plain zero acceleration)
    base_xy_weight: float = 10.0
    gripper_orientation_weight: float = 0.01
    arm_posture: tuple[float, ...] = models.robot.READY_ARM
    touchdown_speed: float = 0.3  # m/s: a swing foot meets the ground moving down (see GaitParams)
    touchdown_search: float = 0.3  # of T_swing: a late foot keeps descending this long before the fallback
    load_ramp: float = 0.03  # s: a foot's normal-force cap ramps up after touchdown and down before lift-off
    trot_period: float = 0.45  # s; with duty 0.62 a diagonal pair swings 0.17 s, four feet down 0.054 s twice a cycle
    trot_duty: float = 0.62
    stand_yaw_tol: float = math.radians(20.0)  # a base yaw within this of the feet's needs no steps
    contact_height: float = 0.003  # m: kinematic touch detection when compute() gets no foot_contact
    late_liftoff_tolerance: float = 0.6  # of T_swing: a lift-off delayed by late touchdowns still happens
    gait_phase_slip: bool = False  # a trot's late lift-off moves the gait's phase (see GaitParams.phase_slip)
    stance_half_width: float = HIP_Y + HIP_OFFSET  # m: the gait's nominal foot offset from the trunk's centre line
    # floor boxes (world x_min, x_max, y_min, y_max) that footholds keep foothold_margin away from (GaitParams.keep_out)
    foothold_keep_out: tuple[tuple[float, float, float, float], ...] = ()
    foothold_margin: float = 0.05
    # 1/s: footholds correct the base's position error, v_des - K e in the capture-point term (GaitParams.position_gain)
    foothold_position_gain: float = 0.0
    # fraction of the centre-of-pressure offset that a measured hand force needs (control.gait.load_zmp_offset)
    # which the trunk takes by moving the other way over the planned feet (see set_hand_force), at most
    # hand_load_max_offset (m). Measured on door-mission sweep doors that fell without it: 1.0 moved the trunk
    # into the opening leaf (4 of 4 failed), 0.5 kept it clear (11 of 12 doors succeeded, 10 of them failing
    # without it)
    hand_load_balance: float = 0.5
    hand_load_max_offset: float = 0.12
    # the compiled kernels of the HQP (control._hqp_kernels), of the task rows (control._task_kernels) and of the
    # gait (control._gait_kernels) where they are built; False: the Python reference of all three (the same rows
    # and gait bit for bit, the same solution to rounding)
    native: bool = True

    def __post_init__(self) -> None:
        """Refuse gains, weights and rates that are not finite numbers of the right sign, naming the field
        (a negative weight failed at the first tick as a math domain error, a NaN gain as a level with NaN)."""
        for f in fields(self):
            if f.name in ("priorities", "arm_posture", "foothold_keep_out", "gait_phase_slip", "native"):
                continue
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            try:
                ok = all(not isinstance(v, bool) and math.isfinite(float(v)) for v in values)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"WbcConfig.{f.name} must be finite numbers, got {value!r}")
            positive = f.name.endswith("_weight") or f.name in ("mu", "trot_period", "trot_duty", "torque_margin")
            if positive and min(values) <= 0.0:
                raise ValueError(f"WbcConfig.{f.name} must be > 0, got {value!r}")
            if min(values) < 0.0:
                raise ValueError(f"WbcConfig.{f.name} must be >= 0, got {value!r}")


@dataclass
class WbcStatus:
    """What one control tick did."""

    ok: bool = True
    level_costs: list[float] = field(default_factory=list)
    relaxed: list[str] = field(default_factory=list)
    degraded: list[str] = field(default_factory=list)  # levels piqp left inaccurate or at u = 0 this tick
    solve_ms: float = 0.0
    tick_ms: float = 0.0
    message: str = ""
    base_error: float = 0.0
    gripper_error: float = 0.0
    vdot: np.ndarray = field(default_factory=lambda: np.zeros(0))
    forces: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    tau_demand: np.ndarray = field(default_factory=lambda: np.zeros(0))  # eq (5)'s torques before the clip
    # wall time (ms) of each stage of the tick, STAGES in order; they add up to tick_ms
    stage_ms: dict[str, float] = field(default_factory=dict)


STAGES = ("state", "workspace", "gait", "targets", "rows", "hqp", "torques")
"""The stages of :meth:`WholeBodyController.compute` timed in :attr:`WbcStatus.stage_ms`: the state's checks and
conversion to Pinocchio's conventions; Pinocchio's terms (:meth:`Workspace.update`); the gait scheduler's
update (0 without walking); the rest up to the rows: the base and gripper targets (trajectory samples, the
gait's base shift and feet, the hand-load offset); the tasks' rows stacked into levels; eq (4), the HQP; eq (5),
the torques, their clip and this status."""


def stack_rows(rows: list[TaskRows], scales: list[float]) -> tuple[np.ndarray | None, ...]:
    """(A, b, C, d) of one level: its tasks' equality rows scaled by ``scales`` (1: as they are) and their
    inequality rows, each stacked in task order (None for a part no task has). The numpy reference of
    ``control._task_kernels.stack``."""
    As = [r.A if s == 1.0 else s * r.A for r, s in zip(rows, scales) if r.A is not None]
    bs = [r.b if s == 1.0 else s * r.b for r, s in zip(rows, scales) if r.A is not None]
    Cs = [r.C for r in rows if r.C is not None]
    ds = [r.d for r in rows if r.C is not None]
    return (np.concatenate(As) if As else None, np.concatenate(bs) if bs else None,
            np.concatenate(Cs) if Cs else None, np.concatenate(ds) if ds else None)


def compose_relative(base: tuple[np.ndarray, np.ndarray, np.ndarray], X_rel: np.ndarray,
                     twist_rel: np.ndarray | None = None, accel_rel: np.ndarray | None = None):
    """Pose, twist and acceleration of a frame X_rel (in the base frame) carried by a moving base.

    X = X_b X_rel; with r = p - p_b = R_b p_rel, and the frame's own rates in the base frame
    (``twist_rel`` = [v_rel; w_rel], ``accel_rel`` = [a_rel; alpha_rel], both zero when None):
    v = v_b + w_b x r + R_b v_rel,  w = w_b + R_b w_rel;
    a = a_b + alpha_b x r + w_b x (w_b x r) + 2 w_b x (R_b v_rel) + R_b a_rel,
    alpha = alpha_b + w_b x (R_b w_rel) + R_b alpha_rel.
    """
    Xb, tb, ab = base
    X = Xb @ X_rel
    r = X[:3, 3] - Xb[:3, 3]
    w, alpha = tb[3:], ab[3:]
    v = tb[:3] + _cross(w, r)
    a = ab[:3] + _cross(alpha, r) + _cross(w, _cross(w, r))
    moving = (twist_rel is not None and twist_rel.any()) or (accel_rel is not None and accel_rel.any())
    if not moving:  # rigidly attached (a hold): the rigid-body terms alone
        return X, np.concatenate([v, w]), np.concatenate([a, alpha])
    Rb = Xb[:3, :3]
    tr = np.zeros(6) if twist_rel is None else twist_rel
    ar = np.zeros(6) if accel_rel is None else accel_rel
    v_rel, w_rel = Rb @ tr[:3], Rb @ tr[3:]
    twist = np.concatenate([v + v_rel, w + w_rel])
    accel = np.concatenate([a + 2.0 * _cross(w, v_rel) + Rb @ ar[:3], alpha + _cross(w, w_rel) + Rb @ ar[3:]])
    return X, twist, accel


class WholeBodyController:
    """Tracks base and gripper trajectories with a strict-priority QP over [vdot; lambda], torques by eq (5)."""

    def __init__(self, robot: models.RobotParams | None = None, config: WbcConfig | None = None) -> None:
        if robot is not None and not isinstance(robot, models.RobotParams):
            raise TypeError(f"robot must be a models.RobotParams or None, got {type(robot).__name__}"
                            + (" (pass the controller's options as config=)" if isinstance(robot, WbcConfig) else ""))
        if config is not None and not isinstance(config, WbcConfig):
            raise TypeError(f"config must be a WbcConfig or None, got {type(config).__name__}")
        self.config = config or WbcConfig()
        self.robot = RobotDescription.build(robot)
        self.ws = Workspace.create(self.robot)
        self.ws.native = bool(self.config.native)
        r, c = self.robot, self.config
        stand = models.standing_qpos(r.params, arm=c.arm_posture)
        self.tasks: dict[str, Task] = {
            "floating_base": FloatingBaseDynamics(),
            "contact": StanceContact(kd=c.contact_kd),
            "friction_cone": FrictionCone(mu=c.mu),
            "torque_limits": TorqueLimits(margin=c.torque_margin),
            # the margin in each joint's own unit: 0.01 rad, but 1 mm on the prismatic fingers (0.01 m took 10 mm
            # off each end of their 36 mm travel: the gripper opened 52 of its 72 mm)
            "joint_limits": JointLimits(margin=np.where(np.isin(np.arange(6, r.nv), r.finger_dofs), 0.001, 0.01)),
            "base": FramePose(r.base_frame, name="base", kp=c.base_kp, kd=c.base_kd, directions=(2, 3, 4, 5),
                              ki=(0.0, c.base_orientation_ki), integral_limit=c.base_orientation_integral_limit),
            "base_xy": FramePose(r.base_frame, name="base_xy", kp=c.base_kp, kd=c.base_kd, directions=(0, 1),
                                 weight=c.base_xy_weight),
            "gripper": FramePose(r.gripper_frame, name="gripper", kp=c.gripper_kp, kd=c.gripper_kd,
                                 ki=(c.gripper_ki, 0.0), directions=(0, 1, 2)),
            "gripper_orientation": FramePose(r.gripper_frame, name="gripper_orientation", kp=c.gripper_kp,
                                             kd=c.gripper_kd, directions=(3, 4, 5),
                                             weight=c.gripper_orientation_weight),
            "swing_feet": SwingFoot(),
            "fingers": Posture(r.finger_dofs, stand[[d + 1 for d in r.finger_dofs]], name="fingers",
                               kp=c.finger_kp, kd=c.finger_kd),
            "posture": Posture(tuple(range(6, r.nv)), stand[7:], name="posture", kp=c.posture_kp,
                               kd=c.posture_kd, weight=0.1),
            "force_regularization": ForceRegularization(),
        }
        # stow_arm's replacement for the gripper's pose tasks (not in the priority list: it takes the gripper's
        # place at the gripper's level while the arm is stowed)
        self.arm_stow = Posture(r.arm_dofs, stand[[d + 1 for d in r.arm_dofs]], name="arm_stow",
                                kp=c.arm_stow_kp, kd=c.arm_stow_kd)
        names = [n for level in c.priorities for n in level]
        unknown = sorted(set(names) - set(self.tasks))
        if unknown:
            raise ValueError(f"unknown task(s) in the priority list: {', '.join(unknown)}")
        if len(set(names)) != len(names):
            raise ValueError("a task appears more than once in the priority list")
        self.critical_levels = 1 + max((i for i, level in enumerate(c.priorities) if CRITICAL_TASKS & set(level)),
                                       default=-1)
        if not (math.isfinite(c.hand_load_balance) and 0.0 <= c.hand_load_balance <= 1.0):
            raise ValueError(f"WbcConfig.hand_load_balance must be within [0, 1], got {c.hand_load_balance!r}")
        if not (math.isfinite(c.hand_load_max_offset) and c.hand_load_max_offset >= 0.0):
            raise ValueError(f"WbcConfig.hand_load_max_offset must be >= 0 (m), got {c.hand_load_max_offset!r}")
        self.solver = hqp.HierarchicalQP(native=self.config.native)
        self.base_trajectory = None
        self.gripper_trajectory = None
        self.gripper_in_base = True
        self._targets_checked = True  # the trajectories are planner Trajectories (or holds): their samples are valid
        self.base_hold = np.eye(4)
        self.gripper_hold = np.eye(4)  # world pose, or relative to the base when gripper_in_base
        self.stance = np.ones(4, dtype=bool)
        self.last_x = np.zeros(r.nx)
        self.gait = self._gait_scheduler((0.0, 0.0))  # reset() centres its foot pattern on the COM
        self.walking = True  # base keypoints beyond the legs' reach make the robot step
        self.arm_stowed = False  # see stow_arm
        self.last_gait: GaitCommand | None = None
        self.hand_force: np.ndarray | None = None  # see set_hand_force
        # where the feet were when the gait was last bypassed (compute(stance=...) or walking off): the targets
        # of feet out of stance then; None while the gait runs
        self._bypass_feet: np.ndarray | None = None

    def _gait_scheduler(self, com_offset_b: tuple[float, float]) -> GaitScheduler:
        """A gait scheduler with this controller's options, its foot pattern centred ``com_offset_b`` (trunk xy)
        from the trunk origin."""
        c = self.config
        return GaitScheduler(GaitParams(com_offset_b=com_offset_b,
                                        touchdown_speed=c.touchdown_speed, touchdown_search=c.touchdown_search,
                                        load_ramp=c.load_ramp, late_liftoff_tolerance=c.late_liftoff_tolerance,
                                        phase_slip=c.gait_phase_slip,
                                        stand_yaw_tol=c.stand_yaw_tol, hip_y=c.stance_half_width,
                                        keep_out=tuple(c.foothold_keep_out), keep_out_margin=c.foothold_margin,
                                        position_gain=c.foothold_position_gain,
                                        trot=trot_schedule(c.trot_period, c.trot_duty)),
                             native=c.native)

    # ---- targets ---------------------------------------------------------------------------------
    def reset(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Hold the current base pose and the gripper's current pose relative to the base."""
        q, v = models.to_pinocchio(None, qpos, qvel)
        self.ws.update(q, v, self.stance)
        Xb = self.ws.frame_pose(self.robot.base_frame)
        Xg = self.ws.frame_pose(self.robot.gripper_frame)
        self.base_hold = level_pose(Xb)
        self.gripper_hold = np.linalg.inv(self.base_hold) @ Xg
        self.gripper_in_base = True
        self.base_trajectory = self.gripper_trajectory = None
        self.arm_stowed = False
        self.ws.external_force = None
        self.hand_force = None
        self.solver = hqp.HierarchicalQP(native=self.config.native)
        for task in (*self.tasks.values(), self.arm_stow):  # no wound-up integral pushes the new hold
            if isinstance(task, FramePose):
                task.reset_integral()
        com = pin.centerOfMass(self.robot.model, self.ws.data, q)
        com_b = Xb[:3, :3].T @ (com - Xb[:3, 3])
        old = self.gait  # the operator's gait settings (cmd/controller) outlive the reset
        self.gait = self._gait_scheduler((float(com_b[0]), float(com_b[1])))
        self.gait.force_gait, self.gait.square_up, self.gait.phase_slip = old.force_gait, old.square_up, old.phase_slip
        self.last_gait = None
        self.stance = np.ones(4, dtype=bool)
        self._bypass_feet = None

    @property
    def base_trajectory(self):
        """The base's trajectory (``sample(t) -> (X, twist, accel)``, world) or None to hold ``base_hold``."""
        return self._base_trajectory

    @base_trajectory.setter
    def base_trajectory(self, traj) -> None:
        # a planner trajectory's samples go to the gait and the tasks as it keeps them, read-only (sample_shared)
        self._base_trajectory, self._base_sample = traj, None if traj is None else shared_sampler(traj)

    @property
    def gripper_trajectory(self):
        """The gripper's trajectory (in the base frame with ``gripper_in_base``) or None to hold ``gripper_hold``."""
        return self._gripper_trajectory

    @gripper_trajectory.setter
    def gripper_trajectory(self, traj) -> None:
        self._gripper_trajectory, self._gripper_sample = traj, None if traj is None else shared_sampler(traj)

    def set_targets(self, base=None, gripper=None, gripper_in_base: bool = True) -> None:
        """Base and gripper trajectories (planner.Trajectory or None to hold).

        With ``gripper_in_base`` and no gripper trajectory, the gripper keeps its pose relative to the base target;
        a gripper trajectory with ``gripper_in_base`` is expressed in the base frame, otherwise in the world.
        """
        for what, traj in (("base", base), ("gripper", gripper)):
            if traj is not None and not callable(getattr(traj, "sample", None)):
                raise ValueError(f"the {what} trajectory must have sample(t) -> (X, twist, accel) "
                                 f"(e.g. planner.Trajectory) or be None, got {type(traj).__name__}")
        self.base_trajectory = base
        self.gripper_trajectory = gripper
        self.gripper_in_base = gripper_in_base
        self._targets_checked = all(traj is None or isinstance(traj, PLANNED) for traj in (base, gripper))
        if gripper is not None:
            self.arm_stowed = False  # a gripper trajectory is a pose to track again
        self.gait.set_base_trajectory(self._base_sample)

    def stow_arm(self) -> None:
        """Stop tracking a gripper pose: the gripper's position and orientation tasks add no rows; in their
        place (the gripper position's level) the arm's joints follow a PD to their stand angles,
        vdot_arm = kp (q_stand - q) - kd v (``WbcConfig.arm_stow_kp/kd``), until the next gripper trajectory
        (:meth:`set_targets`). For a free arm that only has to get out of the way while the base
        walks: a Cartesian fold between two reachable poses passes through orientations a 5-DoF arm cannot
        reach, and at level 2 the gripper's position then drags the base (measured after a door release:
        1.2 rad of orientation error and the base 0.3 m off its plan)."""
        self.arm_stowed = True
        reset = getattr(self.tasks["gripper"], "reset_integral", None)
        if reset is not None:
            reset()

    def set_external_force(self, tau_ext: np.ndarray | None) -> None:
        """A measured external generalized force (Pinocchio's v order, (nv,)), e.g. J_g^T w for a wrench w
        sensed at the hand, or None for none. It enters the dynamics as M vdot + h - tau_ext = S tau + J_c^T
        lambda: the QP balances the body against it and eq (5) holds the arm against it. What produces the
        force (a door's springs, a payload) stays unknown; only its current value is used."""
        if tau_ext is None:
            self.ws.external_force = None
            return
        f = np.asarray(tau_ext, dtype=float).reshape(-1)
        if f.shape != (self.robot.nv,) or not np.isfinite(f).all():
            raise ValueError(f"external force must be {self.robot.nv} finite numbers (Pinocchio's v order), "
                             f"got shape {np.shape(tau_ext)}")
        self.ws.external_force = f

    def set_hand_force(self, force: np.ndarray | None) -> None:
        """The measured force on the hand (world, N, acting on the robot; e.g. a wrist force sensor's, low-passed),
        or None for none. While walking, the trunk balances it instead of being pushed over: each tick the
        centre-of-pressure offset d = control.gait.load_zmp_offset(f, gripper position, COM, mass), scaled by
        ``hand_load_balance`` and clipped to ``hand_load_max_offset``, becomes the gait's
        :attr:`~control.gait.GaitScheduler.load_offset`: the base reference moves by -d and the feet keep the
        plan's pattern, so they are centred under the needed centre of pressure. Without it a trot's two-foot
        support can resist a sideways push at the hand only by stepping towards it, tick after tick. What makes
        the force (a door's springs) stays unknown; only its current value is used."""
        if force is None:
            self.hand_force = None
            return
        f = np.array(force, dtype=float).reshape(-1)  # a copy: the caller's array may change after the check
        if f.shape != (3,) or not models.all_finite(f):
            raise ValueError(f"hand force must be 3 finite numbers (world, N), got shape {np.shape(force)}")
        self.hand_force = f

    @property
    def load_offset(self) -> np.ndarray:
        """The last tick's balance offset (world xy, m): the gait's :attr:`~control.gait.GaitScheduler.load_offset`."""
        return self.gait.load_offset

    def _load_offset(self) -> np.ndarray:
        """d of :meth:`set_hand_force` for the state in ``ws`` (zeros without a hand force)."""
        c = self.config
        if self.hand_force is None or c.hand_load_balance <= 0.0:
            return np.zeros(2)
        p = self.ws.frame_pose(self.robot.gripper_frame)[:3, 3]
        try:
            d = c.hand_load_balance * load_zmp_offset(self.hand_force, p, self.ws.data.com[0], float(self.robot.mass),
                                                      ground_z=float(self.gait.params.ground_z), checked=True)
        except ValueError:  # a force lifting the robot: no balance point exists, nothing to shift towards
            return np.zeros(2)
        n = float(np.hypot(d[0], d[1]))
        return d if n <= c.hand_load_max_offset else d * (c.hand_load_max_offset / n)

    def set_gripper(self, width: float) -> None:
        """Finger opening (distance between the finger pads, m): each finger's target lo + width / 2, clamped
        to its travel less the joint-limit task's margin, so that the fingers' task (level 2) never asks for a
        position that the joint limits (level 1) forbid (fully open, the fingers pushed 1 mm against that
        margin for ever and the motion level was always relaxed)."""
        if not math.isfinite(width):
            raise ValueError("gripper width must be finite")
        dofs = np.asarray(self.robot.finger_dofs) - 6  # actuated-joint indices of the fingers
        qmin, qmax = self.tasks["joint_limits"].position_range(self.robot)
        self.tasks["fingers"].reference = np.clip(self.robot.q_lower[dofs] + width / 2.0, qmin[dofs], qmax[dofs])

    def base_target(self, t: float):
        """(X, twist, accel) of the base at time t (read-only arrays where they are a planner trajectory's own
        samples, :meth:`planner.Trajectory.sample_shared`: copy them to change them)."""
        if self.base_trajectory is None:
            return self.base_hold, np.zeros(6), np.zeros(6)
        return self._base_sample(t)

    def gripper_target(self, t: float, base=None):
        """(X, twist, accel) of the gripper in the world at time t (``base``: base_target(t) if known)."""
        base = self.base_target(t) if base is None else base
        if self.gripper_trajectory is None:
            return compose_relative(base, self.gripper_hold) if self.gripper_in_base else (
                self.gripper_hold, np.zeros(6), np.zeros(6))
        X, tw, acc = self._gripper_sample(t)
        if self.gripper_in_base:  # a trajectory in the base frame, carried by the moving base
            return compose_relative(base, X, tw, acc)
        return X, tw, acc

    # ---- the control tick ------------------------------------------------------------------------
    def levels(self) -> list[hqp.Level]:
        """Stack the tasks of each priority into one HQP level: equality rows scaled by sqrt(weight)."""
        out = []
        kernels = task_kernels(self.ws)
        for names in self.config.priorities:
            tasks = self._level_tasks(names)
            rows = [task.compute(self.ws) for task in tasks]
            scales = [1.0 if task.weight == 1.0 else math.sqrt(task.weight) for task in tasks]
            parts = None
            if kernels is not None:
                try:
                    parts = kernels.stack(rows, scales)
                except TypeError:  # a task's rows other than float64 arrays: numpy's concatenation converts them
                    pass
            if parts is None:
                parts = stack_rows(rows, scales)
            # its entries are checked for NaN and inf as the solver reads them
            out.append(hqp.Level.stacked(*parts, name="+".join(names)))
        return out

    def _level_tasks(self, names: tuple[str, ...]) -> list[Task]:
        """The tasks of one priority level, the stowing arm's posture in the gripper's place while it is stowed."""
        if not self.arm_stowed:
            return [self.tasks[name] for name in names]
        return [self.arm_stow if name == "gripper" else self.tasks[name]
                for name in names if name == "gripper" or name not in ARM_POSE_TASKS]

    def compute(self, t: float, qpos: np.ndarray, qvel: np.ndarray, stance=None,
                foot_contact=None) -> tuple[np.ndarray, WbcStatus]:
        """Joint torques (actuator order, (nu,)) for the MuJoCo state (qpos, qvel) at time t.

        ``stance`` forces the contact set (no gait); otherwise, with ``walking`` on, the gait scheduler chooses it
        from the base plan, using ``foot_contact`` (measured touch per foot, FL FR RL RR) to detect touchdown.
        """
        start = time.perf_counter()
        status = WbcStatus()
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"the control time t must be a number, got {t!r}") from None
        if not math.isfinite(t):
            raise ValueError(f"the control time t must be finite, got {t!r}")
        if stance is not None:
            st = np.asarray(stance, dtype=bool)
            if st.shape != (self.robot.ncontact,):
                raise ValueError(f"stance must give one flag per foot ({self.robot.ncontact}), got shape {st.shape}")
            self.stance = st
        q, v = models.to_pinocchio(None, qpos, qvel)
        if not (models.all_finite(q) and models.all_finite(v)):
            status.ok, status.message = False, "state contains NaN or inf"
            return np.zeros(self.robot.nu), status
        t_state = time.perf_counter()
        planned = self.base_target(t)
        Xb, tb, ab = planned
        t_gait = t_workspace = 0.0  # the two stages' durations (s)
        if stance is None and self.walking:
            t_mark = time.perf_counter()
            self.ws.update(q, v, self.stance, t)
            t_workspace = time.perf_counter() - t_mark
            Xm = self.ws.frame_pose(self.robot.base_frame)
            measured = self.ws.frame_twist(self.robot.base_frame)
            if foot_contact is None:  # no touch sensing: a foot within contact_height of the ground touches it
                contact = self.ws.foot_positions[:, 2] <= self.gait.params.foot_z + self.config.contact_height
            else:
                contact = np.asarray(foot_contact, dtype=bool)
                if contact.shape != (self.robot.ncontact,):
                    raise ValueError(f"foot_contact must give one flag per foot ({self.robot.ncontact}), "
                                     f"got shape {contact.shape}")
            self.gait.set_load_offset(self._load_offset(), checked=True)
            t_mark = time.perf_counter()
            cmd = self.gait.update(t, Xm, tb, self.ws.foot_positions, contact, base_twist_measured=measured,
                                   checked=self._targets_checked)
            t_gait = time.perf_counter() - t_mark
            self.last_gait = cmd
            self.stance = np.asarray(cmd.contact, dtype=bool)
            self.tasks["swing_feet"].set_targets(cmd.foot_pos, cmd.foot_vel, cmd.foot_acc, checked=True)
            self.tasks["friction_cone"].load = cmd.load
            self.tasks["force_regularization"].load = cmd.load
            if any(cmd.base_shift.tolist()):  # np.any's answer, in a fifth of its time
                Xb = Xb.copy()
                Xb[:2, 3] += cmd.base_shift[:2]
                tb = tb.copy()
                ab = ab.copy()
                tb[:2] += cmd.base_shift_vel[:2]
                ab[:2] += cmd.base_shift_acc[:2]
        else:
            self.tasks["friction_cone"].load = np.ones(4)
            self.tasks["force_regularization"].load = np.ones(4)
        if stance is None and self.walking:
            self.ws.stance = self.stance  # the Pinocchio terms of this state are already in ws
            self._bypass_feet = None
        else:
            t_mark = time.perf_counter()
            self.ws.update(q, v, self.stance, t)
            t_workspace = time.perf_counter() - t_mark
            if self._bypass_feet is None:  # without the gait a foot out of stance stays where it was
                self._bypass_feet = self.ws.foot_positions.copy()
                self.tasks["swing_feet"].set_targets(self._bypass_feet, np.zeros((4, 3)), np.zeros((4, 3)))
        base, grip = self.tasks["base"], self.tasks["gripper"]
        base.set_target(Xb, tb, ab, checked=self._targets_checked)
        self.tasks["base_xy"].share_target(base)
        Xg, tg, ag = self.gripper_target(t, planned)
        grip.set_target(Xg, tg, ag, checked=self._targets_checked)
        self.tasks["gripper_orientation"].share_target(grip)
        t_rows = time.perf_counter()
        levels = self.levels()
        t_hqp = time.perf_counter()
        x, qp_status = self.solver.solve(levels)
        t_torques = time.perf_counter()
        status.solve_ms = qp_status.solve_ms
        status.level_costs = list(qp_status.level_costs)
        status.relaxed = [lv.name for lv, r in zip(levels, qp_status.relaxed) if r]
        if not models.all_finite(x):
            status.ok, status.message = False, "QP returned a non-finite solution"
            return np.zeros(self.robot.nu), status
        self.last_x = x
        T, t0 = actuated_rows(self.ws)
        tau = T @ x + t0  # eq (5)
        limit = self.robot.effort
        status.tau_demand = tau
        if (np.abs(tau) > limit * 1.001).any():
            status.message = "torque clipped to the limits"
        tau = np.minimum(np.maximum(tau, -limit), limit)  # np.clip's values, without its overhead
        # Only a failed solve of the physics levels or of the motion tasks fails the tick: a level below them
        # that piqp left inaccurate (or at u = 0) still keeps every higher level's rows, so the torques are
        # physically consistent and only that level's tracking is degraded for one tick (measured: three such
        # ticks on base_xy + gripper_orientation, with the lever pressed at its stop, put the robot into damping
        # mode and it fell)
        failed = [i for i, lev in enumerate(qp_status.levels) if lev.failed]
        status.degraded = [qp_status.levels[i].name for i in failed]
        status.ok = not any(i < self.critical_levels for i in failed)
        if failed and not status.message:
            status.message = qp_status.message
        status.vdot = x[:self.robot.nv]
        status.forces = x[self.robot.nv:].reshape(-1, 3)
        base_err = self.tasks["base"].last_error
        xy_err = self.tasks["base_xy"].last_error
        e = np.array([xy_err[0], xy_err[1], base_err[2]])
        status.base_error = math.sqrt(e.dot(e))
        status.gripper_error = 0.0 if self.arm_stowed else grip.error()
        end = time.perf_counter()
        status.tick_ms = (end - start) * 1e3
        status.stage_ms = {
            "state": (t_state - start) * 1e3, "workspace": t_workspace * 1e3, "gait": t_gait * 1e3,
            "targets": (t_rows - t_state - t_workspace - t_gait) * 1e3, "rows": (t_hqp - t_rows) * 1e3,
            "hqp": (t_torques - t_hqp) * 1e3, "torques": (end - t_torques) * 1e3}
        return tau, status
