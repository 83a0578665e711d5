"""Swing-foot task: each foot in swing tracks its swing trajectory, a* = a_ff + K_p (p_d - p) + K_d (v_d - v);
rows J_i vdot = a* - Jdot_i v. Stance feet contribute zero rows (the contact task holds them)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows, native


@dataclass
class SwingFoot(Task):
    """Position tracking of the swing feet, FL FR RL RR."""

    name: str = "swing_feet"
    kp: float = 300.0
    kd: float = 35.0
    weight: float = 1.0
    position: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    last_error: np.ndarray = field(default_factory=lambda: np.zeros(4))

    def set_targets(self, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray,
                    checked: bool = False) -> None:
        """Targets of every foot (world, shape (4, 3), finite); only swing feet use them. ``checked``: they are
        finite float (4, 3) arrays already (the gait's command, as the whole-body controller passes it), kept as
        given."""
        if checked:
            self.position, self.velocity, self.acceleration = position, velocity, acceleration
            return
        out = []
        for what, value in (("position", position), ("velocity", velocity), ("acceleration", acceleration)):
            arr = np.asarray(value, dtype=float)
            if arr.shape != (4, 3) or not np.isfinite(arr).all():
                raise ValueError(f"swing foot {what} targets must be a finite (4, 3) array (FL FR RL RR), got "
                                 f"shape {arr.shape}" + (" with NaN or inf" if arr.shape == (4, 3) else ""))
            out.append(arr)
        self.position, self.velocity, self.acceleration = out

    def compute(self, ws: Workspace) -> TaskRows:
        k = native(ws)
        if k is not None:
            A, b = k.swing_feet(ws.foot_jacobians, ws.foot_drift, ws.foot_positions, ws.foot_velocities, ws.stance,
                                self.position, self.velocity, self.acceleration, self.kp, self.kd, self.last_error,
                                ws.robot.nx)
            return TaskRows(A=A, b=b)
        n, nv = ws.robot.ncontact, ws.robot.nv
        A = np.zeros((3 * n, ws.robot.nx))
        b = np.zeros(3 * n)
        for i in range(n):
            if ws.stance[i]:
                self.last_error[i] = 0.0
                continue
            e = self.position[i] - ws.foot_positions[i]
            self.last_error[i] = math.sqrt(e.dot(e))  # np.linalg.norm's own formula for a vector
            a = self.acceleration[i] + self.kp * e + self.kd * (self.velocity[i] - ws.foot_velocities[i])
            A[3 * i:3 * i + 3, :nv] = ws.foot_jacobians[i]
            b[3 * i:3 * i + 3] = a - ws.foot_drift[i]
        return TaskRows(A=A, b=b)

    def error(self) -> float:
        return float(self.last_error.max())
