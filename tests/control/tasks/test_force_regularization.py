"""control/tasks/force_regularization.py: the weight shared over the stance feet by their load factors."""

from __future__ import annotations

import numpy as np

from control.description import GRAVITY
from control.tasks import ForceRegularization


def test_force_regularisation_shares_the_weight(ws):
    rows = ForceRegularization().compute(ws)
    b = rows.b.reshape(4, 3)
    share = ws.robot.mass * 9.81 / ws.stance.sum()
    np.testing.assert_allclose(b[ws.stance, 2], share)
    assert not b[~ws.stance].any()
    nv = ws.robot.nv  # the rows select the 12 contact forces, nothing of vdot
    np.testing.assert_array_equal(rows.A, np.hstack([np.zeros((12, nv)), np.eye(12)]))


def test_force_regularisation_shares_by_load_and_falls_back_to_equal_shares(ws):
    """b_z,i = m g l_i / sum of the stance feet's l (l clipped to [0, 1]); with no load left anywhere, equal shares."""
    mg = ws.robot.mass * GRAVITY
    task = ForceRegularization()
    task.load = np.array([1.0, 1.0, 0.25, 2.0])  # FR swings; RR's 2 counts as 1
    bz = task.compute(ws).b.reshape(4, 3)[:, 2]
    np.testing.assert_allclose(bz, mg * np.array([1.0, 0.0, 0.25, 1.0]) / 2.25)
    task.load = np.array([0.0, 1.0, 0.0, -1.0])  # the swing foot's load does not count
    bz = task.compute(ws).b.reshape(4, 3)[:, 2]
    np.testing.assert_allclose(bz, mg * np.array([1.0, 0.0, 1.0, 1.0]) / 3.0)
    assert np.isclose(bz.sum(), mg)  # the whole weight, over the stance feet only
