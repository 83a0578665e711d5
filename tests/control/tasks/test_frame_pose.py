"""control/tasks/frame_pose.py: a frame tracking a planned pose (PD on the SE(3) error plus feed-forward)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from control.tasks import FramePose, pose_error
from tests.control.tasks.helpers import classical_acceleration


def test_pose_error_matches_independent_formula():
    X = pin.SE3.Random().homogeneous
    Xd = pin.SE3.Random().homogeneous
    e = pose_error(X, Xd)
    np.testing.assert_allclose(e[:3], Xd[:3, 3] - X[:3, 3])
    # world-frame rotation vector from R to R_d: R_d R^T = exp(e_w)
    from scipy.spatial.transform import Rotation
    ew = Rotation.from_matrix(Xd[:3, :3] @ X[:3, :3].T).as_rotvec()
    np.testing.assert_allclose(e[3:], ew, atol=1e-9)


def test_frame_pose_rows_realise_the_desired_acceleration(ws):
    task = FramePose(ws.robot.gripper_frame, kp=(100.0, 50.0), kd=(20.0, 10.0))
    Xd = ws.frame_pose(ws.robot.gripper_frame).copy()
    Xd[:3, 3] += [0.02, -0.01, 0.03]
    task.set_target(Xd, twist=np.ones(6) * 0.1, accel=np.ones(6) * 0.2)
    rows = task.compute(ws)
    x = np.linalg.lstsq(rows.A, rows.b, rcond=None)[0]
    acc = classical_acceleration(ws, ws.robot.gripper_frame, x[:ws.robot.nv])
    expected = task.accel + np.repeat(task.kp, 3) * pose_error(ws.frame_pose(ws.robot.gripper_frame), Xd) \
        + np.repeat(task.kd, 3) * (task.twist - ws.frame_twist(ws.robot.gripper_frame))
    np.testing.assert_allclose(acc, expected, atol=1e-6)
    with pytest.raises(ValueError):
        FramePose(ws.robot.gripper_frame, directions=(7,))
    with pytest.raises(ValueError):
        task.set_target(np.full((4, 4), np.nan))


def test_frame_pose_sharing_a_target_gives_the_rows_of_setting_it(ws):
    """share_target (the base's x, y beside its height; the gripper's orientation beside its position) gives the
    rows that set_target with the same target, twist and acceleration gives, and follows later targets."""
    frame = ws.robot.gripper_frame
    leader = FramePose(frame, directions=(0, 1, 2))
    shared = FramePose(frame, directions=(3, 4, 5), kp=(50.0, 80.0))
    own = FramePose(frame, directions=(3, 4, 5), kp=(50.0, 80.0))
    Xd = ws.frame_pose(frame).copy()
    Xd[:3, 3] += [0.01, 0.02, -0.01]
    for k in range(2):
        Xd[:3, 3] += 0.01 * k
        tw, acc = np.full(6, 0.1 * (k + 1)), np.full(6, -0.2)
        leader.set_target(Xd, tw, acc)
        shared.share_target(leader)
        own.set_target(Xd, tw, acc)
        a, b = shared.compute(ws), own.compute(ws)
        np.testing.assert_array_equal(a.A, b.A)
        np.testing.assert_array_equal(a.b, b.b)


def test_frame_pose_directions_may_be_any_sequence(ws):
    frame = ws.robot.gripper_frame
    listed, tupled = FramePose(frame, directions=[0, 2, 5]), FramePose(frame, directions=(0, 2, 5))
    X = ws.frame_pose(frame).copy()
    X[:3, 3] += 0.05
    for task in (listed, tupled):
        task.set_target(X)
    a, b = listed.compute(ws), tupled.compute(ws)
    np.testing.assert_array_equal(a.A, b.A)
    np.testing.assert_array_equal(a.b, b.b)


@pytest.mark.parametrize("directions", [(0, 1, 2, 3, 4, 5), (2, 3, 4), (0, 1), (0, 2, 5)])
def test_frame_pose_checked_target_gives_the_rows_of_a_checked_one(ws, directions):
    """set_target(..., checked=True) (a planner Trajectory's samples, from the controller) keeps the arrays as
    given and gives the very rows of the checking path, for all six directions (no index) and subsets."""
    frame = ws.robot.gripper_frame
    plain, trusted = FramePose(frame, directions=directions), FramePose(frame, directions=directions)
    Xd = ws.frame_pose(frame).copy()
    Xd[:3, 3] += [0.01, 0.02, -0.01]
    tw, acc = np.full(6, 0.1), np.linspace(-0.3, 0.3, 6)
    plain.set_target(Xd, tw, acc)
    trusted.set_target(Xd, tw, acc, checked=True)
    assert trusted.target is Xd and trusted.twist is tw
    a, b = plain.compute(ws), trusted.compute(ws)
    assert a.A.shape == (len(directions), ws.robot.nx)
    np.testing.assert_array_equal(a.A, b.A)
    np.testing.assert_array_equal(a.b, b.b)
    J = ws.frame_jacobian(frame)[list(directions)]
    np.testing.assert_array_equal(a.A[:, :ws.robot.nv], J)
    assert not a.A[:, ws.robot.nv:].any()


def test_frame_pose_refuses_targets_that_are_not_poses_or_rates(ws):
    """A scaled or mirrored rotation, a wrong last row, a NaN or wrong-sized twist: refused by name, and the
    task keeps its previous target."""
    task = FramePose(ws.robot.gripper_frame)
    good = ws.frame_pose(ws.robot.gripper_frame).copy()
    task.set_target(good)
    scaled, mirrored, bottom = good.copy(), good.copy(), good.copy()
    scaled[:3, :3] *= 1.5
    mirrored[:3, 0] *= -1.0
    bottom[3, 0] = 0.1
    for X, why in ((scaled, "rotation"), (mirrored, "rotation"), (bottom, "last row")):
        with pytest.raises(ValueError, match=why):
            task.set_target(X)
    moved = good.copy()
    moved[:3, 3] += 0.1
    with pytest.raises(ValueError, match="twist"):
        task.set_target(moved, twist=np.full(6, np.nan))
    with pytest.raises(ValueError, match="twist.*shape \\(3,\\)"):
        task.set_target(good, twist=np.zeros(3))
    with pytest.raises(ValueError, match="accel"):
        task.set_target(good, accel=[0.0, 0.0, np.inf, 0.0, 0.0, 0.0])
    assert task.target is not None and np.array_equal(task.target, good) and np.isfinite(task.compute(ws).b).all()


def test_frame_pose_integral_removes_a_constant_error_and_is_clamped(ws):
    """K_i integral(e) dt: after n ticks of dt at a fixed error e the term is K_i n dt e, clamped to
    ``integral_limit``; the integral keeps what the clamp lets through (anti-windup), and reset_integral clears it."""
    frame = ws.robot.gripper_frame
    task = FramePose(frame, kp=(0.0, 0.0), kd=(0.0, 0.0), ki=(10.0, 0.0), integral_limit=0.5)
    Xd = ws.frame_pose(frame).copy()
    Xd[:3, 3] += [0.01, 0.0, 0.0]  # e = (0.01, 0, 0; 0, 0, 0)
    task.set_target(Xd)
    base = task.desired_acceleration(ws)  # the first tick integrates nothing (no previous time)
    np.testing.assert_allclose(base, 0.0, atol=1e-12)
    for k in range(1, 4):
        ws.t += 0.002
        a = task.desired_acceleration(ws)
        np.testing.assert_allclose(a[0], 10.0 * 0.01 * 0.002 * k, rtol=1e-9)
        np.testing.assert_allclose(a[1:], 0.0, atol=1e-12)
    ws.t += 0.01  # a long gap counts as 10 ms at most
    np.testing.assert_allclose(task.desired_acceleration(ws)[0], 10.0 * 0.01 * (0.006 + 0.01), rtol=1e-9)
    for _ in range(1000):  # wound up past the limit: the term stays at the limit
        ws.t += 0.01
        a = task.desired_acceleration(ws)
    assert a[0] == pytest.approx(0.5)
    Xd = Xd.copy()  # a new target (the error is kept per target object within one workspace update)
    Xd[:3, 3] -= [0.02, 0.0, 0.0]  # the error reverses: the term leaves the limit at once (no windup to undo)
    task.set_target(Xd)
    ws.t += 0.01
    assert task.desired_acceleration(ws)[0] == pytest.approx(0.5 - 10.0 * 0.01 * 0.01)
    task.reset_integral()
    assert not task.integral.any() and task.last_time is None
