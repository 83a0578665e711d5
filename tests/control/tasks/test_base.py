"""control/tasks/base.py: the task base class, its rows and the choice between kernels and reference."""

from __future__ import annotations

import numpy as np
import pytest

from control.tasks import FloatingBaseDynamics, ForceRegularization, FrictionCone, JointLimits, Posture, \
    StanceContact, SwingFoot, Task, TaskRows, TorqueLimits
from control.tasks.base import NATIVE_AVAILABLE, kernels, native, split


def test_a_task_must_say_its_rows():
    class Unfinished(Task):
        pass

    with pytest.raises(TypeError, match="abstract"):
        Unfinished()

    class Rows(Task):
        name = "rows"

        def compute(self, ws):
            return TaskRows(A=np.eye(2), b=np.ones(2))

    task = Rows()
    assert task.error() == 0.0 and task.weight == 1.0  # constraints and plain rows have no tracking error
    rows = task.compute(None)
    assert rows.C is None and rows.d is None


def test_split_gives_the_accelerations_and_the_forces_of_x():
    vdot, lam = split(37, 25)
    x = np.arange(37.0)
    np.testing.assert_array_equal(x[vdot], np.arange(25.0))
    np.testing.assert_array_equal(x[lam], np.arange(25.0, 37.0))


def test_native_follows_the_workspace(ws):
    assert NATIVE_AVAILABLE  # built by `pip install -e .`, which make runs: the tests hold both paths
    assert native(ws) is (kernels if ws.native else None)


def test_every_task_gives_rows_over_x_only(ws):
    """Each task's rows have x's columns, entries finite, and equalities and inequalities in pairs."""
    tasks = [FloatingBaseDynamics(), TorqueLimits(), StanceContact(kd=5.0), FrictionCone(), JointLimits(),
             SwingFoot(), Posture((6, 7), np.zeros(2)), ForceRegularization()]
    for task in tasks:
        rows = task.compute(ws)
        assert (rows.A is None) == (rows.b is None) and (rows.C is None) == (rows.d is None), task.name
        for M, v in ((rows.A, rows.b), (rows.C, rows.d)):
            if M is not None:
                assert M.ndim == 2 and M.shape == (len(v), ws.robot.nx), task.name
                assert np.isfinite(M).all() and np.isfinite(v).all(), task.name
