"""Force regularisation: stance-foot forces stay near a share of the weight, lambda_i = (0, 0, m g l_i / sum_j l_j),
with l_i the foot's load factor (1 for every stance foot by default: an even share, m g / n_stance)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.description import GRAVITY, Workspace
from control.tasks.base import Task, TaskRows, native


@dataclass
class ForceRegularization(Task):
    """Low-priority equality that spreads the weight over the stance feet."""

    name: str = "force_regularization"
    weight: float = 0.01
    load: np.ndarray = field(default_factory=lambda: np.ones(4))

    def compute(self, ws: Workspace) -> TaskRows:
        n, nv = ws.robot.ncontact, ws.robot.nv
        A = _force_rows(nv, ws.robot.nx)
        k = native(ws)
        if k is not None:
            return TaskRows(A=A, b=k.force_regularization(ws.stance, self.load, ws.robot.mass))
        b = np.zeros(3 * n)
        share = np.where(ws.stance, np.clip(self.load, 0.0, 1.0), 0.0)
        total = float(share.sum())
        if total <= 1e-9:
            share, total = ws.stance.astype(float), max(float(ws.stance.sum()), 1.0)
        for i in range(n):
            if ws.stance[i]:
                b[3 * i + 2] = ws.robot.mass * GRAVITY * share[i] / total
        return TaskRows(A=A, b=b)


_FORCE_ROWS: dict[tuple[int, int], np.ndarray] = {}


def _force_rows(nv: int, nx: int) -> np.ndarray:
    """[0, I] over x = [vdot; lambda]: every contact force component (read-only, one per problem size)."""
    A = _FORCE_ROWS.get((nv, nx))
    if A is None:
        A = np.zeros((nx - nv, nx))
        A[:, nv:] = np.eye(nx - nv)
        A.flags.writeable = False
        _FORCE_ROWS[(nv, nx)] = A
    return A
