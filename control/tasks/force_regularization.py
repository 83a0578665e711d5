"""Force regularisation: stance-foot forces stay near an even share of the weight, lambda_i = (0, 0, m g / n_stance)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows

GRAVITY = 9.81


@dataclass
class ForceRegularization(Task):
    """Low-priority equality that spreads the weight over the stance feet."""

    name: str = "force_regularization"
    weight: float = 0.01

    def compute(self, ws: Workspace) -> TaskRows:
        n, nv = ws.robot.ncontact, ws.robot.nv
        A = np.zeros((3 * n, ws.robot.nx))
        A[:, nv:] = np.eye(3 * n)
        b = np.zeros(3 * n)
        k = max(int(ws.stance.sum()), 1)
        for i in range(n):
            if ws.stance[i]:
                b[3 * i + 2] = ws.robot.mass * GRAVITY / k
        return TaskRows(A=A, b=b)
