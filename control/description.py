"""The robot as the controller sees it (immutable) and the per-tick workspace (Pinocchio's model/data split).

Decision variable of every task: x = [vdot (nv); lambda (3 * 4)], Pinocchio's generalised accelerations
(free-flyer linear part in the base frame) followed by the world-frame contact force at each foot, in the
order FL FR RL RR. Swing feet keep their lambda columns, held at zero by the contact task, so the problem
shape never changes with the contact set (one allocation, warm starts across ticks).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import pinocchio as pin

import models
from models import figures as F

WORLD = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
GRAVITY = 9.81
"""Gravity the controller assumes (m/s^2): the weight tasks' m g and the capture point's sqrt(h / g)."""


@dataclass(frozen=True)
class RobotDescription:
    """Immutable: the Pinocchio model, frame ids and published limits."""

    model: pin.Model
    params: models.RobotParams
    foot_frames: tuple[int, ...]
    base_frame: int
    gripper_frame: int
    effort: np.ndarray  # (nu,) torque limits, actuator order = v[6:]
    speed: np.ndarray  # (nu,)
    q_lower: np.ndarray  # (nu,)
    q_upper: np.ndarray  # (nu,)
    finger_dofs: tuple[int, ...]  # indices into v
    arm_dofs: tuple[int, ...]
    leg_dofs: tuple[int, ...]
    mass: float

    def __post_init__(self) -> None:
        # immutable down to the limits: read-only copies, so that tasks may keep what they derive from them
        for name in ("effort", "speed", "q_lower", "q_upper"):
            value = np.array(getattr(self, name), dtype=float)
            value.flags.writeable = False
            object.__setattr__(self, name, value)

    # sizes, read by every task every tick: computed once (cached_property writes the instance's __dict__, which
    # a frozen dataclass allows)
    @cached_property
    def nv(self) -> int:
        return self.model.nv

    @cached_property
    def nu(self) -> int:
        return self.model.nv - 6

    @cached_property
    def ncontact(self) -> int:
        return len(self.foot_frames)

    @cached_property
    def nx(self) -> int:
        return self.model.nv + 3 * len(self.foot_frames)

    @cached_property
    def strict_lower(self) -> np.ndarray:
        """Mask (nv, nv) of the strictly lower triangle of an nv x nv matrix (the half of M that CRBA leaves)."""
        mask = np.tri(self.model.nv, k=-1, dtype=bool)
        mask.flags.writeable = False
        return mask

    @classmethod
    def build(cls, params: models.RobotParams | None = None) -> "RobotDescription":
        """Describe the robot of ``params`` (the same generated MJCF as the simulation)."""
        params = params or models.RobotParams()
        model = models.build_pinocchio(params)
        lower, upper = models.position_limits()
        names = models.ROBOT_JOINTS
        return cls(
            model=model,
            params=params,
            foot_frames=tuple(model.getFrameId(f) for f in models.FEET),
            base_frame=model.getFrameId("trunk"),
            gripper_frame=model.getFrameId("gripper"),
            effort=models.effort_limits(),
            speed=models.speed_limits(),
            q_lower=lower,
            q_upper=upper,
            finger_dofs=tuple(6 + names.index(j) for j in models.FINGER_JOINTS),
            arm_dofs=tuple(6 + names.index(j) for j in models.ARM_JOINTS),
            leg_dofs=tuple(6 + names.index(j) for j in models.LEG_JOINTS),
            mass=float(sum(i.mass for i in model.inertias)),
        )


@dataclass
class Workspace:
    """Everything computed from (q, v) once per control tick; tasks only read it."""

    robot: RobotDescription
    data: pin.Data
    q: np.ndarray = field(default_factory=lambda: np.zeros(0))
    v: np.ndarray = field(default_factory=lambda: np.zeros(0))
    M: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    h: np.ndarray = field(default_factory=lambda: np.zeros(0))
    foot_jacobians: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0)))  # (4, 3, nv)
    foot_drift: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (4, 3): Jdot v
    foot_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    foot_velocities: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    stance: np.ndarray = field(default_factory=lambda: np.ones(4, dtype=bool))
    t: float = 0.0
    # measured external generalized force (nv,), e.g. J_g^T w of a wrench sensed at the hand; None: none
    external_force: np.ndarray | None = None
    # per-tick memo of the frame quantities and derived rows (read-only arrays), emptied by update()
    cache: dict = field(default_factory=dict, repr=False)
    # the tasks build their rows with the compiled kernels (control._task_kernels) where built; False: with
    # their numpy reference (the same rows, bit for bit)
    native: bool = True

    @classmethod
    def create(cls, robot: RobotDescription) -> "Workspace":
        return cls(robot=robot, data=robot.model.createData())

    def update(self, q: np.ndarray, v: np.ndarray, stance: np.ndarray, t: float = 0.0) -> None:
        """Pinocchio terms for this tick: M, h = C v + g + D v - tau_ext, frame placements, Jacobians, drifts.

        ``tau_ext`` is :attr:`external_force` (a measured external generalized force, zero when None): moving
        it into h makes both the floating-base rows and eq (5) account for it, M vdot + h = S tau + J_c^T lambda.
        """
        model, data = self.robot.model, self.data
        self.cache.clear()
        self.q, self.v, self.t = q, v, t
        self.stance = np.asarray(stance, dtype=bool)
        pin.computeAllTerms(model, data, q, v)
        self.M = np.where(self.robot.strict_lower, data.M.T, data.M)  # CRBA fills the upper triangle
        # h(q, v) = C(q, v) v + g(q) + D v: the joint damping the model declares is part of the known dynamics.
        # The joints' dry friction is not: it sticks at zero speed, so no feed-forward can invert it, and a
        # smoothed one (F tanh(v / v_f)) acts as a negative damping that drives the light wrist into a
        # stick-slip limit cycle. It stays an unknown, dissipative disturbance for the feedback to reject.
        self.h = data.nle + model.damping * v
        if self.external_force is not None:
            self.h = self.h - self.external_force
        # computeAllTerms' forward pass already holds the joint accelerations at vdot = 0 (data.a), from which the
        # drifts Jdot v are read: only the frame placements are left
        pin.updateFramePlacements(model, data)
        n = self.robot.ncontact
        self.foot_jacobians = np.empty((n, 3, model.nv))
        self.foot_drift = np.empty((n, 3))
        self.foot_positions = np.empty((n, 3))
        self.foot_velocities = np.empty((n, 3))
        for i, fid in enumerate(self.robot.foot_frames):
            J = pin.getFrameJacobian(model, data, fid, WORLD)
            self.foot_jacobians[i] = J[:3]
            self.foot_drift[i] = pin.getFrameClassicalAcceleration(model, data, fid, WORLD).linear
            self.foot_positions[i] = data.oMf[fid].translation
            self.foot_velocities[i] = J[:3] @ v

    def memo(self, key: tuple, compute) -> np.ndarray:
        """``compute()`` once per update for ``key``, kept read-only (several tasks read the same frame)."""
        out = self.cache.get(key)
        if out is None:
            out = self.cache[key] = compute()
            out.flags.writeable = False
        return out

    # The frame quantities below are memo() written out: several tasks read them every tick, and a closure per
    # call costs as much as the Pinocchio call it would wrap.
    def frame_pose(self, frame: int) -> np.ndarray:
        """4x4 world pose of a frame (read-only)."""
        out = self.cache.get(("pose", frame))
        if out is None:
            out = self.cache[("pose", frame)] = self.data.oMf[frame].homogeneous
            out.flags.writeable = False
        return out

    def frame_jacobian(self, frame: int) -> np.ndarray:
        """6 x nv Jacobian [linear; angular] of the frame's origin, world-aligned (read-only)."""
        out = self.cache.get(("jacobian", frame))
        if out is None:
            out = self.cache[("jacobian", frame)] = pin.getFrameJacobian(self.robot.model, self.data, frame, WORLD)
            out.flags.writeable = False
        return out

    def frame_drift(self, frame: int) -> np.ndarray:
        """Jdot v of the frame (classical acceleration at vdot = 0), [linear; angular], world-aligned (read-only)."""
        out = self.cache.get(("drift", frame))
        if out is None:
            out = self.cache[("drift", frame)] = pin.getFrameClassicalAcceleration(
                self.robot.model, self.data, frame, WORLD).vector
            out.flags.writeable = False
        return out

    def frame_twist(self, frame: int) -> np.ndarray:
        """[velocity of the origin; angular velocity], world-aligned (read-only)."""
        out = self.cache.get(("twist", frame))
        if out is None:
            out = self.cache[("twist", frame)] = pin.getFrameVelocity(self.robot.model, self.data, frame, WORLD).vector
            out.flags.writeable = False
        return out
