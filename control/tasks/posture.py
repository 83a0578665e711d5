"""Posture task: selected joints track reference angles, vdot_j = K_p (q_ref - q_j) - K_d v_j."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows


@dataclass
class Posture(Task):
    """Joint-space PD on the listed velocity indices (``dofs`` index v; q index = dof + 1)."""

    dofs: tuple[int, ...]
    reference: np.ndarray
    name: str = "posture"
    kp: float = 20.0
    kd: float = 6.0
    weight: float = 1.0

    def __post_init__(self) -> None:
        self.reference = np.asarray(self.reference, dtype=float)
        if self.reference.shape != (len(self.dofs),):
            raise ValueError(f"{self.name}: reference must have one angle per dof ({len(self.dofs)})")

    def compute(self, ws: Workspace) -> TaskRows:
        idx = np.asarray(self.dofs)
        A = np.zeros((len(idx), ws.robot.nx))
        A[np.arange(len(idx)), idx] = 1.0
        b = self.kp * (self.reference - ws.q[idx + 1]) - self.kd * ws.v[idx]
        return TaskRows(A=A, b=b)
