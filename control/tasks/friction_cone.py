"""Friction cone, linearised as a pyramid: |f_x| <= mu f_z, |f_y| <= mu f_z, f_min <= f_z <= f_max
for each stance foot (the floor's normal is +z)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows


@dataclass
class FrictionCone(Task):
    """Inequalities that keep stance-foot forces inside a friction pyramid with normal-force bounds."""

    mu: float = 0.5
    f_min: float = 5.0
    f_max: float = 400.0
    name: str = "friction_cone"

    def __post_init__(self) -> None:
        if not (0 < self.mu < 2):
            raise ValueError(f"friction coefficient mu must be in (0, 2), got {self.mu}")
        if not (0 <= self.f_min < self.f_max):
            raise ValueError(f"normal force bounds must satisfy 0 <= f_min < f_max, got {self.f_min}, {self.f_max}")

    def compute(self, ws: Workspace) -> TaskRows:
        nv, n = ws.robot.nv, ws.robot.ncontact
        face = np.array([[1.0, 0.0, -self.mu], [-1.0, 0.0, -self.mu], [0.0, 1.0, -self.mu], [0.0, -1.0, -self.mu],
                         [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
        C = np.zeros((6 * n, ws.robot.nx))
        d = np.zeros(6 * n)
        for i in range(n):
            if not ws.stance[i]:
                continue  # the contact task holds its force at zero
            rows = slice(6 * i, 6 * i + 6)
            C[rows, nv + 3 * i:nv + 3 * i + 3] = face
            d[rows] = [0.0, 0.0, 0.0, 0.0, -self.f_min, self.f_max]
        return TaskRows(C=C, d=d)
