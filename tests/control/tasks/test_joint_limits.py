"""control/tasks/joint_limits.py: acceleration bounds from the joints' ranges and speed limits."""

from __future__ import annotations

import numpy as np
import pytest

from control.tasks import JointLimits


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
    # and back from a margin per joint to one float, and to another
    for margin in (0.2, 0.05):
        task.margin = margin
        fresh = JointLimits(horizon=0.05, velocity_horizon=0.02, margin=margin).bounds(ws)
        for a, b in zip(task.bounds(ws), fresh):
            np.testing.assert_array_equal(a, b)
    # what the task keeps is derived from the robot's limits, which cannot change: the description is immutable
    with pytest.raises(ValueError, match="read-only"):
        ws.robot.q_upper[0] = 1.0


def test_joint_limit_rows_are_the_bounds_on_the_actuated_accelerations(ws):
    task = JointLimits()
    lower, upper = task.bounds(ws)
    rows = task.compute(ws)
    nu, nv = ws.robot.nu, ws.robot.nv
    S = np.zeros((nu, ws.robot.nx))
    S[:, 6:nv] = np.eye(nu)
    np.testing.assert_array_equal(rows.C, np.vstack([S, -S]))
    np.testing.assert_array_equal(rows.d, np.concatenate([upper, -lower]))


@pytest.mark.parametrize("bad", [dict(horizon=0.0), dict(velocity_horizon=-0.01), dict(horizon=float("nan")),
                                 dict(velocity_horizon=float("inf")), dict(margin=-0.01),
                                 dict(margin=[0.01, float("nan")])])
def test_joint_limits_refuse_horizons_and_margins_that_are_not_positive_and_finite(bad):
    with pytest.raises(ValueError, match="joint-limit"):
        JointLimits(**bad)
