"""Joint position and velocity limits as acceleration bounds over a short horizon.

For each actuated joint with position q, rate v and horizon dt:
  velocity:  (-v_max - v) / dt_v <= vdot <= (v_max - v) / dt_v
  position:  q + v dt + vdot dt^2 / 2 within [q_min, q_max]  =>  vdot <= 2 (q_max - q - v dt) / dt^2, and likewise below.
The tighter bound of each side is kept; if they cross (the joint is already past a limit) the bound becomes the
deceleration that brings it back.
"""

from __future__ import annotations

import math

import numpy as np

from control.description import Workspace
from control.tasks.base import Task, TaskRows, native


class JointLimits(Task):
    """Acceleration bounds that keep the joints within their ranges and speed limits."""

    name = "joint_limits"

    def __init__(self, horizon: float = 0.05, velocity_horizon: float = 0.02, margin: float = 0.01) -> None:
        if not (math.isfinite(horizon) and math.isfinite(velocity_horizon) and horizon > 0 and velocity_horizon > 0):
            raise ValueError(f"joint-limit horizons must be positive, finite seconds, got {horizon}, {velocity_horizon}")
        m = np.asarray(margin, dtype=float)
        if not (np.isfinite(m).all() and (m >= 0).all()):
            raise ValueError(f"joint-limit margins must be >= 0 and finite, got {margin}")
        self.horizon, self.velocity_horizon, self.margin = horizon, velocity_horizon, margin

    def bounds(self, ws: Workspace) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper acceleration bounds of the actuated joints."""
        r = ws.robot
        qa = ws.q[7:]
        va = ws.v[6:]
        dt, dv = self.horizon, self.velocity_horizon
        qmin, qmax = self.position_range(r)
        upper = np.minimum((r.speed - va) / dv, 2 * (qmax - qa - va * dt) / dt**2)
        lower = np.maximum((-r.speed - va) / dv, 2 * (qmin - qa - va * dt) / dt**2)
        crossed = lower > upper
        mid = 0.5 * (lower + upper)
        lower = np.where(crossed, mid, lower)
        upper = np.where(crossed, mid, upper)
        return lower, upper

    def position_range(self, robot) -> tuple[np.ndarray, np.ndarray]:
        """(q_min + margin, q_max - margin) of the actuated joints (read-only), kept until the robot or the margin
        change: the positions this task lets them reach."""
        cached = getattr(self, "_range_cache", None)
        if cached is not None and cached[0] is robot:
            kept, given = cached[1], self.margin
            if given.__class__ is float:  # the usual margin, compared as a float (np.array_equal costs 5 us)
                same = kept.ndim == 0 and given == float(kept)
            elif given.__class__ is np.ndarray and given.dtype == kept.dtype and given.shape == kept.shape:
                same = given.tobytes() == kept.tobytes()  # the controller's per-joint margin: equal bytes, 0.3 us
            else:
                same = np.array_equal(kept, given)
            if same:
                return cached[2], cached[3]
        margin = np.array(self.margin, dtype=float)  # a copy: a margin array changed in place is seen
        qmin, qmax = robot.q_lower + margin, robot.q_upper - margin
        qmin.flags.writeable = qmax.flags.writeable = False
        self._range_cache = (robot, margin, qmin, qmax)
        return qmin, qmax

    def compute(self, ws: Workspace) -> TaskRows:
        k = native(ws)
        if k is not None:
            r = ws.robot
            qmin, qmax = self.position_range(r)
            d = k.joint_limits(ws.q, ws.v, r.speed, qmin, qmax, self.horizon, self.velocity_horizon, self.horizon**2)
            return TaskRows(C=_selection(r.nv, r.nx), d=d)
        lower, upper = self.bounds(ws)
        return TaskRows(C=_selection(ws.robot.nv, ws.robot.nx), d=np.concatenate([upper, -lower]))


_SELECTIONS: dict[tuple[int, int], np.ndarray] = {}


def _selection(nv: int, nx: int) -> np.ndarray:
    """[[0, I, 0], [0, -I, 0]] over x = [vdot; lambda]: the actuated accelerations and their negatives
    (read-only, one per problem size)."""
    C = _SELECTIONS.get((nv, nx))
    if C is None:
        nu = nv - 6
        C = np.zeros((2 * nu, nx))
        C[:nu, 6:nv] = np.eye(nu)
        C[nu:, 6:nv] = -np.eye(nu)
        C.flags.writeable = False
        _SELECTIONS[(nv, nx)] = C
    return C
