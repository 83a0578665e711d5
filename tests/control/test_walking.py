"""Walking with the whole-body controller in MuJoCo: base keypoints beyond the legs' reach make the robot step."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

import models
from planner import Trajectory
from tests.control.sim import setup


def yaw_of(X: np.ndarray) -> float:
    return math.atan2(X[1, 0], X[0, 0])


def walk(keys_times, keys, settle=2.5, gripper=None, gripper_in_base=True, disturb=None):
    """Run the controller with the gait on; returns (model, data, controller, measurements)."""
    m, d, c = setup()
    c.set_targets(base=Trajectory.from_keypoints(keys_times, keys), gripper=gripper, gripper_in_base=gripper_in_base)
    tau = np.zeros(models.NU)
    limits = models.effort_limits()
    out = {"max_torque_ratio": 0.0, "min_z": 1.0, "lateral": 0.0, "gripper_error": [], "gaits": set()}
    steps = int((keys_times[-1] + settle) / m.opt.timestep)
    for k in range(steps):
        if k % 2 == 0:
            contact = models.foot_contact_forces(m, d) > 1.0
            tau, st = c.compute(d.time, d.qpos, d.qvel, foot_contact=contact)
            out["max_torque_ratio"] = max(out["max_torque_ratio"], float(np.max(np.abs(tau) / limits)))
            out["gripper_error"].append(st.gripper_error)
            if c.last_gait is not None:
                out["gaits"].add(c.last_gait.gait)
        d.xfrc_applied[:] = 0.0
        if disturb is not None:
            disturb(d.time, d)
        d.ctrl[:] = tau
        models.sim_step(m, d)
        out["min_z"] = min(out["min_z"], float(d.qpos[2]))
    return m, d, c, out


def pose(x=0.0, y=0.0, yaw=0.0, z=0.38) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = pin.utils.rpyToMatrix(0.0, 0.0, yaw)
    X[:3, 3] = [x, y, z]
    return X


def test_walks_forward_half_a_metre_and_stands():
    start = pose(z=models.RobotParams().standing_height())
    goal = start.copy()
    goal[0, 3] += 0.5
    m, d, c, out = walk([0.0, 3.0], [start, goal])
    assert abs(d.qpos[0] - 0.5) < 0.05 and abs(d.qpos[1]) < 0.05
    assert out["min_z"] > 0.3
    assert out["max_torque_ratio"] <= 1.0
    assert "trot" in out["gaits"] or "crawl" in out["gaits"]
    assert c.last_gait.gait == "stand" and c.stance.all()


def test_design_keypoints_walk_then_quarter_turn():
    h = models.RobotParams().standing_height()
    keys = [pose(z=h), pose(x=1.0, z=h), pose(x=1.0, yaw=math.pi / 2, z=h)]
    m, d, c, out = walk([0.0, 5.0, 9.0], keys, settle=3.0)
    X = np.eye(4)
    X[:3, :3] = pin.Quaternion(d.qpos[3], d.qpos[4], d.qpos[5], d.qpos[6]).toRotationMatrix()  # w, x, y, z
    assert math.hypot(d.qpos[0] - 1.0, d.qpos[1]) <= 0.10
    assert abs(yaw_of(X) - math.pi / 2) <= math.radians(10)
    assert out["min_z"] > 0.3 and out["max_torque_ratio"] <= 1.0
