"""Stance-foot contact: a foot in stance does not move, J_i vdot + Jdot_i v = -K_d J_i v (zero acceleration,
plus a damping term that stops a foot which touched down with some speed); a swing foot carries no force,
lambda_i = 0."""

from __future__ import annotations

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows, native

_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


class StanceContact(Task):
    """Holds stance feet still and swing-foot forces at zero."""

    name = "contact"

    def __init__(self, kd: float = 0.0) -> None:
        if not kd >= 0 or kd == float("inf"):  # also NaN
            raise ValueError(f"contact damping must be a finite number >= 0, got {kd}")
        self.kd = kd

    def compute(self, ws: Workspace) -> TaskRows:
        k = native(ws)
        if k is not None:
            A, b = k.contact(ws.foot_jacobians, ws.foot_drift, ws.foot_velocities, ws.stance, self.kd, ws.robot.nx)
            return TaskRows(A=A, b=b)
        nv, n = ws.robot.nv, ws.robot.ncontact
        A = np.zeros((3 * n, ws.robot.nx))
        b = np.zeros(3 * n)
        for i in range(n):
            rows = slice(3 * i, 3 * i + 3)
            if ws.stance[i]:
                A[rows, :nv] = ws.foot_jacobians[i]
                b[rows] = -ws.foot_drift[i] - self.kd * ws.foot_velocities[i]
            else:
                A[rows, nv + 3 * i:nv + 3 * i + 3] = _EYE3
        return TaskRows(A=A, b=b)
