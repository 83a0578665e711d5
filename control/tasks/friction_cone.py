"""Friction cone, linearised as a pyramid: |f_x| <= mu f_z, |f_y| <= mu f_z, f_min_i <= f_z <= f_max_i
for each stance foot (the floor's normal is +z).

With a load factor l_i in [0, 1] per foot (set by the controller from the gait, 1 by default) the normal force
is capped while a foot takes or gives up its share of the weight: for l_i < 1,
f_max_i = min(f_max, f_min + l_i m g) and f_min_i = min(f_min, f_max_i); for l_i = 1 the plain bounds."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.description import GRAVITY, Workspace
from control.tasks.base import Task, TaskRows, native


@dataclass
class FrictionCone(Task):
    """Inequalities that keep stance-foot forces inside a friction pyramid with normal-force bounds."""

    mu: float = 0.5
    f_min: float = 5.0
    f_max: float = 400.0
    name: str = "friction_cone"
    load: np.ndarray = field(default_factory=lambda: np.ones(4))

    def __post_init__(self) -> None:
        if not (0 < self.mu < 2):
            raise ValueError(f"friction coefficient mu must be in (0, 2), got {self.mu}")
        if not (0 <= self.f_min < self.f_max < float("inf")):
            raise ValueError(f"normal force bounds must satisfy 0 <= f_min < f_max, got {self.f_min}, {self.f_max}")

    def compute(self, ws: Workspace) -> TaskRows:
        nv, n = ws.robot.nv, ws.robot.ncontact
        k = native(ws)
        if k is not None:
            C, d = k.friction_cone(ws.stance, self.load, self.mu, self.f_min, self.f_max, ws.robot.mass, nv, ws.robot.nx)
            return TaskRows(C=C, d=d)
        face = np.array([[1.0, 0.0, -self.mu], [-1.0, 0.0, -self.mu], [0.0, 1.0, -self.mu], [0.0, -1.0, -self.mu],
                         [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
        C = np.zeros((6 * n, ws.robot.nx))
        d = np.zeros(6 * n)
        for i in range(n):
            if not ws.stance[i]:
                continue  # the contact task holds its force at zero
            rows = slice(6 * i, 6 * i + 6)
            C[rows, nv + 3 * i:nv + 3 * i + 3] = face
            f_max, f_min = self.f_max, self.f_min
            if self.load[i] < 1.0:
                f_max = min(self.f_max, self.f_min + max(0.0, float(self.load[i])) * ws.robot.mass * GRAVITY)
                f_min = min(self.f_min, f_max)
            d[rows] = [0.0, 0.0, 0.0, 0.0, -f_min, f_max]
        return TaskRows(C=C, d=d)
