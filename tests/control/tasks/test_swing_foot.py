"""control/tasks/swing_foot.py: PD tracking of the swing feet's planned positions."""

from __future__ import annotations

import numpy as np
import pytest

from control.tasks import SwingFoot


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
    # the error is the largest swing foot's distance to its target (5 cm here), stance feet count 0
    assert task.error() == pytest.approx(0.05)


def test_swing_foot_feed_forward_adds_to_the_pd(ws):
    task = SwingFoot(kp=0.0, kd=0.0)
    vel, acc = np.full((4, 3), 0.3), np.arange(12.0).reshape(4, 3)
    task.set_targets(ws.foot_positions, vel, acc)
    b = task.compute(ws).b.reshape(4, 3)
    i = 1  # FR swings in the fixture
    np.testing.assert_allclose(b[i], acc[i] - ws.foot_drift[i])


@pytest.mark.parametrize("which, value, why", [
    ("position", np.zeros((3, 3)), "position.*shape \\(3, 3\\)"),
    ("velocity", np.full((4, 3), np.nan), "velocity.*NaN"),
    ("acceleration", np.zeros(12), "acceleration.*shape \\(12,\\)"),
])
def test_swing_foot_refuses_targets_that_are_not_finite_4_by_3(ws, which, value, why):
    task = SwingFoot()
    good = dict(position=ws.foot_positions.copy(), velocity=np.zeros((4, 3)), acceleration=np.zeros((4, 3)))
    task.set_targets(**good)
    with pytest.raises(ValueError, match=why):
        task.set_targets(**(good | {which: value}))
    np.testing.assert_array_equal(task.position, good["position"])  # the previous targets are kept
