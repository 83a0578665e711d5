"""control/tasks/floating_base.py: the unactuated rows of the equations of motion."""

from __future__ import annotations

import numpy as np

from control.tasks import FloatingBaseDynamics
from tests.control.tasks.helpers import inverse_dynamics, random_x


def test_floating_base_rows_are_the_unactuated_equations_of_motion(ws):
    """[M_u, -J_u^T] x = -h_u  <=>  rnea(q, v, vdot) + D v - sum J^T f has zero unactuated rows."""
    rows = FloatingBaseDynamics().compute(ws)
    assert rows.A.shape == (6, ws.robot.nx) and rows.C is None
    x = random_x(ws)
    np.testing.assert_allclose(rows.A @ x - rows.b, inverse_dynamics(ws, x)[:6], atol=1e-8)


def test_floating_base_rows_carry_a_measured_external_force(ws):
    """With a sensed generalised force tau_ext in the workspace, M vdot + h - tau_ext = J^T f on the base rows."""
    tau_ext = np.random.default_rng(3).normal(0.0, 5.0, ws.robot.nv)
    ws.external_force = tau_ext
    ws.update(ws.q, ws.v, ws.stance, ws.t)
    rows = FloatingBaseDynamics().compute(ws)
    x = random_x(ws, 4)
    np.testing.assert_allclose(rows.A @ x - rows.b, inverse_dynamics(ws, x)[:6] - tau_ext[:6], atol=1e-8)
