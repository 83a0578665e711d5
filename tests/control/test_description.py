"""control/description.py: the immutable robot description and the per-tick workspace."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from control.description import Workspace
from control.tasks import actuated_rows
from tests.control.tasks.helpers import WORLD, random_state


def _frames(robot, q, v) -> pin.Data:
    """Pinocchio's own frame placements, Jacobians and velocities at (q, v), vdot = 0, on data of their own."""
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, q, v, np.zeros(robot.nv))
    pin.computeJointJacobians(robot.model, data, q)
    pin.updateFramePlacements(robot.model, data)
    return data


def test_the_description_is_immutable_down_to_its_limits(robot):
    with pytest.raises(dataclasses.FrozenInstanceError):
        robot.mass = 1.0
    for name in ("effort", "speed", "q_lower", "q_upper"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(robot, name)[0] = 0.0
    assert robot.nx == robot.nv + 3 * robot.ncontact and robot.nu == robot.nv - 6
    assert robot.mass == pytest.approx(sum(i.mass for i in robot.model.inertias))


def test_workspace_dynamics_are_pinocchios(robot):
    """M is CRBA's full symmetric matrix and h = rnea(q, v, 0) + D v - tau_ext, each against Pinocchio's own
    algorithm on separate data; the feet's terms against its frame functions."""
    w = Workspace.create(robot)
    q, v = random_state(robot, 8)
    tau_ext = np.random.default_rng(8).normal(0.0, 3.0, robot.nv)
    w.external_force = tau_ext
    w.update(q, v, np.array([True, True, False, True]), 0.25)
    data = robot.model.createData()
    M = pin.crba(robot.model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    np.testing.assert_allclose(w.M, M, atol=1e-12)
    np.testing.assert_array_equal(w.M, w.M.T)
    h = pin.rnea(robot.model, data, q, v, np.zeros(robot.nv)) + robot.model.damping * v - tau_ext
    np.testing.assert_allclose(w.h, h, atol=1e-10)
    data = _frames(robot, q, v)
    for i, fid in enumerate(robot.foot_frames):
        J = pin.getFrameJacobian(robot.model, data, fid, WORLD)[:3]
        np.testing.assert_allclose(w.foot_jacobians[i], J, atol=1e-12)
        np.testing.assert_allclose(w.foot_positions[i], data.oMf[fid].translation, atol=1e-12)
        np.testing.assert_allclose(w.foot_velocities[i], J @ v, atol=1e-12)
        np.testing.assert_allclose(w.foot_drift[i],
                                   pin.getFrameClassicalAcceleration(robot.model, data, fid, WORLD).linear, atol=1e-10)
    assert w.t == 0.25 and w.stance.dtype == bool and not w.stance[2]


def test_workspace_frame_terms_are_kept_per_update_read_only_and_renewed(robot):
    """Tasks sharing a frame read one copy per tick (read-only, so no task can change another's); the next
    update computes them afresh for its own state."""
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
    data = _frames(robot, q, v)  # independent Pinocchio evaluation of the same terms
    np.testing.assert_allclose(X, data.oMf[g].homogeneous, atol=1e-12)
    np.testing.assert_allclose(J, pin.getFrameJacobian(robot.model, data, g, WORLD), atol=1e-12)
    np.testing.assert_allclose(tw, pin.getFrameVelocity(robot.model, data, g, WORLD).vector, atol=1e-12)
    np.testing.assert_allclose(dr, pin.getFrameClassicalAcceleration(robot.model, data, g, WORLD).vector, atol=1e-10)
    q2, v2 = random_state(robot, 6)
    w.update(q2, v2, np.ones(4, dtype=bool))
    assert w.frame_pose(g) is not X and not np.allclose(w.frame_pose(g), X)
    assert not np.allclose(w.frame_twist(g), tw)
