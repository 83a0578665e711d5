"""A small MuJoCo loop for controller tests: 1 kHz physics, 500 Hz control, measurements on the way."""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

import models
from control.wbc import WholeBodyController


@dataclass
class Run:
    """What a closed-loop run measured."""

    t: list[float] = field(default_factory=list)
    gripper_error: list[float] = field(default_factory=list)
    base_error: list[float] = field(default_factory=list)
    trunk_z: list[float] = field(default_factory=list)
    max_torque_ratio: float = 0.0
    max_slip: float = 0.0
    min_trunk_z: float = 1.0
    cone_violation: float = 0.0
    tick_ms: list[float] = field(default_factory=list)
    statuses: list = field(default_factory=list)

    def rmse(self, values: list[float], after: float = 0.0) -> float:
        sel = [v for t, v in zip(self.t, values) if t >= after]
        return float(np.sqrt(np.mean(np.square(sel))))


def setup(arm=models.robot.READY_ARM, door=None, robot=None):
    """Scene, data at the standing keyframe with ``arm``, and a controller holding that pose."""
    m = models.build_scene(door=door, robot=robot)
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    d.qpos[19:24] = arm
    mujoco.mj_forward(m, d)
    c = WholeBodyController(robot)
    c.reset(d.qpos, d.qvel)
    return m, d, c


def contact_points(m, d) -> dict[int, np.ndarray]:
    """World contact position of each foot touching the floor, by foot index."""
    floor = m.geom("floor").id
    feet = [m.geom(f).id for f in models.FEET]
    out = {}
    for i in range(d.ncon):
        c = d.contact[i]
        other = c.geom2 if c.geom1 == floor else c.geom1 if c.geom2 == floor else None
        if other in feet:
            out[feet.index(other)] = c.pos.copy()
    return out


def run(m, d, c: WholeBodyController, duration: float, disturb=None, every=2) -> Run:
    """Close the loop for ``duration`` s; ``disturb(t, d)`` may write d.xfrc_applied."""
    out = Run()
    tau = np.zeros(models.NU)
    limits = models.effort_limits()
    start = contact_points(m, d)
    mu = c.config.mu
    steps = int(round(duration / m.opt.timestep))
    for k in range(steps):
        if k % every == 0:
            tau, st = c.compute(d.time, d.qpos, d.qvel)
            out.t.append(d.time)
            out.gripper_error.append(st.gripper_error)
            out.base_error.append(st.base_error)
            out.tick_ms.append(st.tick_ms)
            out.statuses.append(st)
            f = st.forces
            tangential = np.maximum(np.abs(f[:, 0]), np.abs(f[:, 1])) - mu * f[:, 2]
            out.cone_violation = max(out.cone_violation, float(tangential.max()))
            out.max_torque_ratio = max(out.max_torque_ratio, float(np.max(np.abs(tau) / limits)))
        d.xfrc_applied[:] = 0.0
        if disturb is not None:
            disturb(d.time, d)
        d.ctrl[:] = tau
        models.sim_step(m, d)
        out.trunk_z.append(float(d.qpos[2]))
        out.min_trunk_z = min(out.min_trunk_z, float(d.qpos[2]))
        now = contact_points(m, d)
        for i, p in now.items():
            if i in start:
                out.max_slip = max(out.max_slip, float(np.linalg.norm((p - start[i])[:2])))
    return out
