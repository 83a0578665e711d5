"""control/tasks/posture.py: joint-space PD on chosen degrees of freedom."""

from __future__ import annotations

import numpy as np
import pytest

from control.tasks import Posture


def test_posture_is_joint_pd(ws):
    dofs = (6, 7, 8)
    ref = np.array([0.1, 0.2, -0.3])
    rows = Posture(dofs, ref, kp=10.0, kd=2.0).compute(ws)
    idx = np.asarray(dofs)
    np.testing.assert_allclose(rows.b, 10.0 * (ref - ws.q[idx + 1]) - 2.0 * ws.v[idx])
    expected = np.zeros((3, ws.robot.nx))  # each row selects one dof's acceleration, nothing else
    expected[[0, 1, 2], list(dofs)] = 1.0
    np.testing.assert_array_equal(rows.A, expected)


def test_posture_follows_a_changed_dof_list(ws):
    task = Posture((6, 7), np.zeros(2))
    task.compute(ws)
    task.dofs, task.reference = (20,), np.array([0.5])
    rows = task.compute(ws)
    assert rows.A.shape == (1, ws.robot.nx) and rows.A[0, 20] == 1.0 and rows.A.sum() == 1.0


def test_posture_refuses_references_and_dofs_that_do_not_match(ws):
    with pytest.raises(ValueError, match="one angle per dof"):
        Posture((6, 7, 8), np.zeros(2))
    for dofs in ((6, ws.robot.nv), (-1,)):
        with pytest.raises(ValueError, match="not all velocity indices"):
            Posture(dofs, np.zeros(len(dofs))).compute(ws)
