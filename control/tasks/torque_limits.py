"""Torque limits through eq (5): -tau_max <= M_a vdot + h_a - J_{c,a}^T lambda <= tau_max (actuated rows)."""

from __future__ import annotations

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows, native


def actuated_rows(ws: Workspace) -> tuple[np.ndarray, np.ndarray]:
    """(T, t0) with tau = T x + t0: eq (5) as an affine map of x = [vdot; lambda] (read-only, once per update)."""
    T = ws.memo(("actuated", "T"), lambda: _actuated_matrix(ws))
    return T, ws.memo(("actuated", "t0"), lambda: ws.h[6:].copy())


def _actuated_matrix(ws: Workspace) -> np.ndarray:
    """T = [M_a, -J_{c,a}^T] of eq (5): the actuated rows of M and of the feet's Jacobians."""
    k = native(ws)
    if k is not None:
        return k.actuated_matrix(ws.M, ws.foot_jacobians, ws.robot.nx)
    nv, n = ws.robot.nv, ws.robot.ncontact
    T = np.zeros((nv - 6, ws.robot.nx))
    T[:, :nv] = ws.M[6:]
    for i in range(n):
        T[:, nv + 3 * i:nv + 3 * i + 3] = -ws.foot_jacobians[i][:, 6:].T
    return T


class TorqueLimits(Task):
    """Keeps every joint torque of eq (5) within the published limit (scaled by ``margin``)."""

    name = "torque_limits"

    def __init__(self, margin: float = 0.95) -> None:
        if not 0 < margin <= 1:
            raise ValueError(f"torque margin must be in (0, 1], got {margin}")
        self.margin = margin

    def compute(self, ws: Workspace) -> TaskRows:
        T, t0 = actuated_rows(ws)
        k = native(ws)
        if k is not None:
            C, d = k.torque_limits(T, t0, ws.robot.effort, self.margin)
            return TaskRows(C=C, d=d)
        limit = self.margin * ws.robot.effort
        return TaskRows(C=np.concatenate((T, -T)), d=np.concatenate((limit - t0, limit + t0)))
