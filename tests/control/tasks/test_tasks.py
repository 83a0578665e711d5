"""Each task's rows against independent formulas (Pinocchio's own algorithms, finite differences)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from control.tasks import (FloatingBaseDynamics, ForceRegularization, FramePose, FrictionCone, JointLimits,
                           Posture, StanceContact, SwingFoot, TorqueLimits, actuated_rows, pose_error)

WORLD = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def split(ws, x):
    nv = ws.robot.nv
    return x[:nv], x[nv:].reshape(-1, 3)


def random_x(ws, seed=0):
    return np.random.default_rng(seed).normal(0, 3, ws.robot.nx)


def test_floating_base_rows_are_the_unactuated_equations_of_motion(ws):
    """[M_u, -J_u^T] x = -h_u  <=>  rnea(q, v, vdot) - sum J^T f has zero unactuated rows."""
    rows = FloatingBaseDynamics().compute(ws)
    x = random_x(ws)
    vdot, f = split(ws, x)
    tau = pin.rnea(ws.robot.model, ws.robot.model.createData(), ws.q, ws.v, vdot)
    tau = tau + ws.robot.model.damping * ws.v
    for i in range(4):
        tau -= ws.foot_jacobians[i].T @ f[i]
    np.testing.assert_allclose(rows.A @ x - rows.b, tau[:6], atol=1e-8)


def test_eq5_torque_map_matches_inverse_dynamics(ws):
    T, t0 = actuated_rows(ws)
    x = random_x(ws, 1)
    vdot, f = split(ws, x)
    data = ws.robot.model.createData()
    tau = pin.rnea(ws.robot.model, data, ws.q, ws.v, vdot)
    tau = tau + ws.robot.model.damping * ws.v
    for i in range(4):
        tau -= ws.foot_jacobians[i].T @ f[i]
    np.testing.assert_allclose(T @ x + t0, tau[6:], atol=1e-8)


def test_torque_limit_rows_bound_eq5(ws):
    rows = TorqueLimits(margin=0.9).compute(ws)
    T, t0 = actuated_rows(ws)
    x = random_x(ws, 2)
    tau = T @ x + t0
    lim = 0.9 * ws.robot.effort
    np.testing.assert_allclose(rows.C @ x - rows.d, np.concatenate([tau - lim, -tau - lim]), atol=1e-9)
    with pytest.raises(ValueError, match="margin"):
        TorqueLimits(margin=1.5)


def test_stance_contact_zeroes_foot_acceleration_and_swing_force(ws):
    rows = StanceContact(kd=0.0).compute(ws)
    # a vdot satisfying the rows gives zero classical foot acceleration: check with Pinocchio's own forward pass
    x = np.linalg.lstsq(rows.A, rows.b, rcond=None)[0]
    vdot, f = split(ws, x)
    model, data = ws.robot.model, ws.robot.model.createData()
    pin.forwardKinematics(model, data, ws.q, ws.v, vdot)
    pin.updateFramePlacements(model, data)
    for i, fid in enumerate(ws.robot.foot_frames):
        if ws.stance[i]:
            acc = pin.getFrameClassicalAcceleration(model, data, fid, WORLD).linear
            np.testing.assert_allclose(acc, 0.0, atol=1e-7)
        else:
            np.testing.assert_allclose(f[i], 0.0, atol=1e-9)


def test_stance_contact_damping_decelerates_the_foot(ws):
    rows = StanceContact(kd=20.0).compute(ws)
    x = np.linalg.lstsq(rows.A, rows.b, rcond=None)[0]
    vdot, _ = split(ws, x)
    i = 0  # FL is in stance in the fixture
    acc = ws.foot_jacobians[i] @ vdot + ws.foot_drift[i]
    np.testing.assert_allclose(acc, -20.0 * ws.foot_velocities[i], atol=1e-7)


def test_friction_pyramid(ws):
    cone = FrictionCone(mu=0.5, f_min=5.0, f_max=300.0)
    rows = cone.compute(ws)
    nv = ws.robot.nv

    def feasible(forces):
        x = np.zeros(ws.robot.nx)
        x[nv:] = np.asarray(forces, dtype=float).ravel()
        return bool(np.all(rows.C @ x <= rows.d + 1e-12))

    inside = [[10, 10, 100], [0, 0, 0], [1, -1, 50], [0, 0, 6]]  # the swing foot (index 1) is unconstrained
    assert feasible(inside)
    assert not feasible([[60, 0, 100], [0, 0, 0], [1, -1, 50], [0, 0, 6]])  # |fx| > mu fz
    assert not feasible([[0, 0, 100], [0, 0, 0], [1, -1, 50], [0, 0, 2]])  # below f_min
    assert not feasible([[0, 0, 400], [0, 0, 0], [1, -1, 50], [0, 0, 6]])  # above f_max
    for bad in (dict(mu=0.0), dict(mu=-1.0), dict(f_min=10.0, f_max=5.0)):
        with pytest.raises(ValueError):
            FrictionCone(**bad)


def test_joint_limits_keep_the_joints_inside_over_the_horizon(ws):
    task = JointLimits(horizon=0.05, velocity_horizon=0.02, margin=0.0)
    lower, upper = task.bounds(ws)
    assert np.all(lower <= upper + 1e-12)
    qa, va = ws.q[7:], ws.v[6:]
    r = ws.robot
    for a in (lower, upper):
        q_end = qa + va * 0.05 + 0.5 * a * 0.05**2
        inside = (r.q_lower - 1e-9 <= qa) & (qa <= r.q_upper + 1e-9)
        assert np.all(q_end[inside] <= r.q_upper[inside] + 1e-9)
        assert np.all(q_end[inside] >= r.q_lower[inside] - 1e-9)
        assert np.all(np.abs(va + a * 0.02) <= r.speed + 1e-9)
    # a wider margin (the range is kept between ticks) gives at once the bounds of a task built with it
    task.margin = 0.2
    fresh = JointLimits(horizon=0.05, velocity_horizon=0.02, margin=0.2).bounds(ws)
    changed = task.bounds(ws)
    for a, b in zip(changed, fresh):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(changed[1], upper)  # and the margin does matter at this state
    # a margin per joint, changed in place between ticks, is seen too
    per_joint = np.full(ws.robot.nu, 0.1)
    task.margin = per_joint
    task.bounds(ws)
    per_joint[:3] = 0.3
    fresh = JointLimits(horizon=0.05, velocity_horizon=0.02, margin=per_joint.copy()).bounds(ws)
    for a, b in zip(task.bounds(ws), fresh):
        np.testing.assert_array_equal(a, b)
    # what the task keeps is derived from the robot's limits, which cannot change: the description is immutable
    with pytest.raises(ValueError, match="read-only"):
        ws.robot.q_upper[0] = 1.0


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
    vdot = x[:ws.robot.nv]
    model, data = ws.robot.model, ws.robot.model.createData()
    pin.forwardKinematics(model, data, ws.q, ws.v, vdot)
    pin.updateFramePlacements(model, data)
    acc = pin.getFrameClassicalAcceleration(model, data, ws.robot.gripper_frame, WORLD).vector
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


def test_swing_foot_rows_only_for_swing_feet(ws):
    task = SwingFoot(kp=100.0, kd=10.0)
    target = ws.foot_positions + [0.0, 0.0, 0.05]
    task.set_targets(target, np.zeros((4, 3)), np.zeros((4, 3)))
    rows = task.compute(ws)
    for i in range(4):
        block = rows.A[3 * i:3 * i + 3]
        if ws.stance[i]:
            assert not block.any()
        else:  # J_i vdot = a - Jdot_i v: the foot's linear Jacobian on vdot, nothing on the contact forces
            a = 100.0 * (target[i] - ws.foot_positions[i]) - 10.0 * ws.foot_velocities[i]
            np.testing.assert_allclose(rows.b[3 * i:3 * i + 3], a - ws.foot_drift[i])
            np.testing.assert_array_equal(block[:, :ws.robot.nv], ws.foot_jacobians[i])
            assert not block[:, ws.robot.nv:].any()
    assert not ws.stance.all()  # the fixture has a swing foot: the rows above were checked


def test_posture_is_joint_pd(ws):
    dofs = (6, 7, 8)
    ref = np.array([0.1, 0.2, -0.3])
    rows = Posture(dofs, ref, kp=10.0, kd=2.0).compute(ws)
    idx = np.asarray(dofs)
    np.testing.assert_allclose(rows.b, 10.0 * (ref - ws.q[idx + 1]) - 2.0 * ws.v[idx])
    expected = np.zeros((3, ws.robot.nx))  # each row selects one dof's acceleration, nothing else
    expected[[0, 1, 2], list(dofs)] = 1.0
    np.testing.assert_array_equal(rows.A, expected)
    with pytest.raises(ValueError):
        Posture(dofs, np.zeros(2))


def test_force_regularisation_shares_the_weight(ws):
    rows = ForceRegularization().compute(ws)
    b = rows.b.reshape(4, 3)
    share = ws.robot.mass * 9.81 / ws.stance.sum()
    np.testing.assert_allclose(b[ws.stance, 2], share)
    assert not b[~ws.stance].any()
    nv = ws.robot.nv  # the rows select the 12 contact forces, nothing of vdot
    np.testing.assert_array_equal(rows.A, np.hstack([np.zeros((12, nv)), np.eye(12)]))


def test_workspace_frame_terms_are_kept_per_update_read_only_and_renewed(robot):
    """Tasks sharing a frame read one copy per tick (read-only, so no task can change another's); the next
    update computes them afresh for its own state."""
    from control.description import Workspace
    from tests.control.tasks.conftest import random_state

    w = Workspace.create(robot)
    q, v = random_state(robot, 5)
    w.update(q, v, np.ones(4, dtype=bool))
    g = robot.gripper_frame
    X, J, tw, dr = w.frame_pose(g), w.frame_jacobian(g), w.frame_twist(g), w.frame_drift(g)
    assert w.frame_pose(g) is X and w.frame_jacobian(g) is J
    for arr in (X, J, tw, dr, actuated_rows(w)[0], actuated_rows(w)[1]):
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr[0] = 1.0
    data = robot.model.createData()  # independent Pinocchio evaluation of the same terms
    pin.forwardKinematics(robot.model, data, q, v, np.zeros(robot.nv))
    pin.computeJointJacobians(robot.model, data, q)
    pin.updateFramePlacements(robot.model, data)
    np.testing.assert_allclose(X, data.oMf[g].homogeneous, atol=1e-12)
    np.testing.assert_allclose(J, pin.getFrameJacobian(robot.model, data, g, WORLD), atol=1e-12)
    q2, v2 = random_state(robot, 6)
    w.update(q2, v2, np.ones(4, dtype=bool))
    assert w.frame_pose(g) is not X and not np.allclose(w.frame_pose(g), X)
    assert not np.allclose(w.frame_twist(g), tw)
