"""Floating-base dynamics: the six unactuated rows of the equations of motion, as an equality.

M_u(q) vdot + h_u(q, v) = J_{c,u}^T lambda, i.e. [M_u, -J_{c,u}^T] x = -h_u, with u the first six rows.
"""

from __future__ import annotations

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows, native


class FloatingBaseDynamics(Task):
    """The Newton-Euler equations of the trunk: no actuator acts on the first six coordinates."""

    name = "floating_base"

    def compute(self, ws: Workspace) -> TaskRows:
        k = native(ws)
        if k is not None:
            A, b = k.floating_base(ws.M, ws.foot_jacobians, ws.h, ws.robot.nx)
            return TaskRows(A=A, b=b)
        nv, n = ws.robot.nv, ws.robot.ncontact
        A = np.zeros((6, ws.robot.nx))
        A[:, :nv] = ws.M[:6]
        for i in range(n):
            A[:, nv + 3 * i:nv + 3 * i + 3] = -ws.foot_jacobians[i][:, :6].T
        return TaskRows(A=A, b=-ws.h[:6])
