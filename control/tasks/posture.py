"""Posture task: selected joints track reference angles, vdot_j = K_p (q_ref - q_j) - K_d v_j."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows, native


@dataclass
class Posture(Task):
    """Joint-space PD on the listed velocity indices (``dofs`` index v; q index = dof + 1)."""

    dofs: tuple[int, ...]
    reference: np.ndarray
    name: str = "posture"
    kp: float = 20.0
    kd: float = 6.0
    weight: float = 1.0
    _rows_key: tuple | None = field(default=None, init=False, repr=False, compare=False)
    _rows_cache: tuple = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.reference = np.asarray(self.reference, dtype=float)
        if self.reference.shape != (len(self.dofs),):
            raise ValueError(f"{self.name}: reference must have one angle per dof ({len(self.dofs)})")

    def compute(self, ws: Workspace) -> TaskRows:
        A, idx, qidx = self._rows(ws.robot.nx, ws.robot.nv)
        k = native(ws)
        if k is not None:
            return TaskRows(A=A, b=k.posture(self.reference, ws.q, ws.v, idx, self.kp, self.kd))
        b = self.kp * (self.reference - ws.q[qidx]) - self.kd * ws.v[idx]
        return TaskRows(A=A, b=b)

    def _rows(self, nx: int, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, v indices, q indices) of the dofs: A selects vdot_j (read-only), kept until dofs or nx change."""
        key = (tuple(self.dofs), nx)
        if self._rows_key != key:
            idx = np.asarray(self.dofs, dtype=int)
            if idx.size and (idx.min() < 0 or idx.max() >= nv):
                raise ValueError(f"{self.name}: dofs {tuple(self.dofs)} are not all velocity indices of the robot")
            A = np.zeros((len(idx), nx))
            A[np.arange(len(idx)), idx] = 1.0
            A.flags.writeable = False
            self._rows_cache, self._rows_key = (A, idx, idx + 1), key
        return self._rows_cache
