"""The world: floor, robot at its start pose, and the door; plus the simulation step that runs the latch."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from models import figures as F
from models.door import DoorIndex, DoorParams, add_door, add_grasp_weld, update_latch
from models.robot import RobotParams, add_robot, standing_qpos

TIMESTEP = 0.001


def scene_spec(door: DoorParams | None = None, robot: RobotParams | None = None,
               start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> mujoco.MjSpec:
    """The scene as an editable spec. ``start`` = (x, y, yaw) of the robot's start pose."""
    door = door or DoorParams()
    robot = robot or RobotParams()
    spec = mujoco.MjSpec()
    spec.modelname = f"quadmanip_{robot.name}"
    spec.compiler.degree = False
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.visual.global_.offwidth = 1280  # offscreen snapshots (mission --snapshots, README pictures)
    spec.visual.global_.offheight = 960
    floor = spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[10, 10, 0.05],
                                    rgba=[0.45, 0.5, 0.55, 1])
    floor.contype, floor.conaffinity = 0, 1
    floor.friction = [1.0, 0.005, 0.0001]
    light = spec.worldbody.add_light(name="sun", pos=[0, 0, 4], dir=[0, 0, -1])
    light.castshadow = False
    qpos0 = standing_qpos(robot, pose=(start[0], start[1], 0.0, start[2]))
    add_robot(spec.worldbody, robot, spec, pos=(0.0, 0.0, 0.0))
    add_door(spec, door)
    add_grasp_weld(spec)
    spec.add_numeric(name="door_unlatch_angle", data=[door.unlatch_angle], size=1)
    spec.add_numeric(name="door_relatch_angle", data=[door.relatch_angle], size=1)
    key = spec.add_key(name="stand", qpos=list(qpos0) + [0.0, 0.0])
    key.time = 0.0
    return spec


def build_scene(door: DoorParams | None = None, robot: RobotParams | None = None,
                start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> mujoco.MjModel:
    """Floor, the robot standing at ``start`` (x, y, yaw) facing +x, and the closed, latched door."""
    try:
        x, y, yaw = (float(v) for v in start)
    except (TypeError, ValueError):
        raise ValueError(f"start must be (x, y, yaw) in m, m, rad, got {start!r}") from None
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise ValueError(f"start must be finite, got {start!r}")
    return scene_spec(door, robot, start).compile()


def reset_to_stand(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Reset the world to the standing keyframe, door closed and latched."""
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    data.eq_active[model.equality("door_latch").id] = 1
    mujoco.mj_forward(model, data)


def sim_step(model: mujoco.MjModel, data: mujoco.MjData, nstep: int = 1, index: DoorIndex | None = None) -> None:
    """Advance the world ``nstep`` physics steps, switching the door latch before each (``index``:
    :meth:`DoorIndex.of` the model, looked up if None)."""
    index = DoorIndex.of(model) if index is None else index
    for _ in range(nstep):
        update_latch(model, data, index=index)
        mujoco.mj_step(model, data)


def foot_contact_forces(model: mujoco.MjModel, data: mujoco.MjData, floor: int | None = None,
                        feet: dict[int, int] | None = None) -> np.ndarray:
    """Normal force (N) of the floor on each foot, FL FR RL RR. ``floor`` (its geom id) and ``feet`` (foot geom
    id -> leg index) are looked up by name when None; a loop that asks every control tick passes its own."""
    floor = model.geom("floor").id if floor is None else floor
    if feet is None:
        feet = {model.geom(f"{leg}_foot").id: k for k, leg in enumerate(F.LEGS)}
    out = [0.0] * 4
    if not data.ncon:
        return np.array(out)
    force = np.zeros(6)
    for i, (g1, g2) in enumerate(zip(data.contact.geom1.tolist(), data.contact.geom2.tolist())):
        if g1 == floor or g2 == floor:
            leg = feet.get(g2 if g1 == floor else g1)
            if leg is not None:
                mujoco.mj_contactForce(model, data, i, force)
                out[leg] += abs(float(force[0]))
    return np.array(out)
