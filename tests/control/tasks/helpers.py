"""Shared helpers of the task tests: random valid states and decision vectors."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from control.description import RobotDescription, Workspace

WORLD = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def random_state(robot: RobotDescription, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio (q, v) with joints inside their ranges."""
    rng = np.random.default_rng(seed)
    q = pin.neutral(robot.model)
    q[:3] = rng.uniform(-0.3, 0.3, 3) + [0, 0, 0.38]
    q[3:7] = pin.Quaternion(pin.rpy.rpyToMatrix(*rng.uniform(-0.3, 0.3, 3))).coeffs()
    span = robot.q_upper - robot.q_lower
    q[7:] = rng.uniform(robot.q_lower + 0.1 * span, robot.q_upper - 0.1 * span)
    v = rng.normal(0, 0.5, robot.nv)
    return q, v


def split(ws: Workspace, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vdot, contact forces (4, 3)) of x = [vdot; lambda]."""
    nv = ws.robot.nv
    return x[:nv], x[nv:].reshape(-1, 3)


def random_x(ws: Workspace, seed: int = 0) -> np.ndarray:
    """A random decision vector x = [vdot; lambda]."""
    return np.random.default_rng(seed).normal(0, 3, ws.robot.nx)


def inverse_dynamics(ws: Workspace, x: np.ndarray) -> np.ndarray:
    """Generalised forces of x by Pinocchio's RNEA, independently of the workspace's M and h:
    rnea(q, v, vdot) + D v - sum_i J_i^T f_i."""
    vdot, f = split(ws, x)
    tau = pin.rnea(ws.robot.model, ws.robot.model.createData(), ws.q, ws.v, vdot)
    tau = tau + ws.robot.model.damping * ws.v
    for i in range(ws.robot.ncontact):
        tau -= ws.foot_jacobians[i].T @ f[i]
    return tau


def classical_acceleration(ws: Workspace, frame: int, vdot: np.ndarray) -> np.ndarray:
    """[linear; angular] classical acceleration of ``frame`` (world-aligned) at vdot, by Pinocchio's forward pass."""
    model, data = ws.robot.model, ws.robot.model.createData()
    pin.forwardKinematics(model, data, ws.q, ws.v, vdot)
    pin.updateFramePlacements(model, data)
    return pin.getFrameClassicalAcceleration(model, data, frame, WORLD).vector
