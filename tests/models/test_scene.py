"""The scene: layout (robot 1.0 m before the door, facing it), names, collision filtering, parameter pass-through."""

from __future__ import annotations

import itertools
import math

import mujoco
import numpy as np
import pytest

import models
from models import DoorParams

WORLD_COLLIDERS = {"floor", "wall_left", "wall_right", "wall_top", "door_leaf", "handle_rose", "handle_lever"}


# joint PD hold: stiff legs, soft arm (wrist_rotate's roll inertia is ~2e-4 kg m^2: kd * dt / I must stay < 2)
KP = np.r_[np.full(12, 150.0), np.full(7, 20.0)]
KD = np.r_[np.full(12, 4.0), np.full(7, 0.1)]


def pd_hold(m: mujoco.MjModel, d: mujoco.MjData, q0: np.ndarray) -> None:
    """ctrl = clip(KP (q0 - q) - KD qdot) within the torque limits."""
    limits = models.effort_limits()
    d.ctrl[:] = np.clip(KP * (q0 - d.qpos[7:7 + models.NU]) - KD * d.qvel[6:6 + models.NU], -limits, limits)


@pytest.fixture(scope="module")
def scene() -> mujoco.MjModel:
    return models.build_scene()


def robot_bodies(m: mujoco.MjModel) -> set[int]:
    trunk = m.body("trunk").id
    return {b for b in range(m.nbody) if m.body_rootid[b] == trunk}


def can_collide(m: mujoco.MjModel, g1: int, g2: int) -> bool:
    """MuJoCo's contype/conaffinity rule: (contype1 & conaffinity2) or (contype2 & conaffinity1)."""
    return bool((m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1]))


def test_names_and_options(scene: mujoco.MjModel) -> None:
    for joint in ("root", "door_hinge", "door_handle", *models.ROBOT_JOINTS):
        scene.joint(joint)
    for body in ("trunk", "door_leaf", "door_handle"):
        scene.body(body)
    for site in ("gripper", "handle_grasp", *models.FEET):
        scene.site(site)
    for geom in ("floor", *models.FEET):
        scene.geom(geom)
    scene.equality("door_latch")
    scene.key("stand")
    with pytest.raises(KeyError):
        scene.joint("no_such_joint")
    assert scene.opt.timestep == pytest.approx(0.001)
    # door joints come right after the robot's
    assert scene.jnt_qposadr[scene.joint("door_hinge").id] == models.NQ
    assert scene.jnt_qposadr[scene.joint("door_handle").id] == models.NQ + 1
    assert scene.jnt_dofadr[scene.joint("door_hinge").id] == models.NV


def test_robot_stands_one_metre_before_the_door_facing_it(scene: mujoco.MjModel) -> None:
    door = DoorParams()
    d = mujoco.MjData(scene)
    models.reset_to_stand(scene, d)
    trunk = scene.body("trunk").id
    base = d.xpos[trunk]
    np.testing.assert_allclose(base[:2], [0.0, 0.0], atol=1e-12)
    forward = d.xmat[trunk].reshape(3, 3)[:, 0]
    np.testing.assert_allclose(forward, [1.0, 0.0, 0.0], atol=1e-12)
    leaf = scene.geom("door_leaf").id
    leaf_centre = d.geom_xpos[leaf]
    assert leaf_centre[0] - base[0] == pytest.approx(1.0, abs=1e-12)  # the door plane is 1.0 m ahead
    assert leaf_centre[1] == pytest.approx(0.0, abs=1e-12)  # centred on the robot's heading
    # the leaf spans the opening, the hinge is on the robot's left (+y)
    assert d.xanchor[scene.joint("door_hinge").id][1] == pytest.approx(door.width / 2)
    assert models.latch_engaged(scene, d)
    assert models.door_angles(scene, d) == (0.0, 0.0)


def test_start_pose_moves_the_keyframe() -> None:
    m = models.build_scene(start=(-0.5, 0.2, 0.3))
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    trunk = m.body("trunk").id
    np.testing.assert_allclose(d.xpos[trunk][:2], [-0.5, 0.2], atol=1e-12)
    forward = d.xmat[trunk].reshape(3, 3)[:, 0]
    np.testing.assert_allclose(forward, [math.cos(0.3), math.sin(0.3), 0.0], atol=1e-12)


def test_collision_filtering(scene: mujoco.MjModel) -> None:
    """Robot geoms never collide with each other; only the floor, walls and door collide with the robot;
    world geoms do not collide among themselves. No explicit pairs or excludes bypass the rule."""
    m = scene
    assert m.npair == 0 and m.nexclude == 0
    rb = robot_bodies(m)
    robot_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] in rb]
    world_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] not in rb]
    assert len(robot_geoms) >= 4 + 4 + 1  # trunk, legs, feet, arm
    for g1, g2 in itertools.combinations(robot_geoms, 2):
        assert not can_collide(m, g1, g2), (m.geom(g1).name, m.geom(g2).name)
    for g1, g2 in itertools.combinations(world_geoms, 2):
        assert not can_collide(m, g1, g2), (m.geom(g1).name, m.geom(g2).name)
    colliders = {m.geom(w).name for w in world_geoms if any(can_collide(m, w, r) for r in robot_geoms)}
    assert colliders == WORLD_COLLIDERS
    # every robot geom touches every world collider (nothing on the robot is a ghost)
    for r in robot_geoms:
        assert all(can_collide(m, r, m.geom(name).id) for name in WORLD_COLLIDERS), m.geom(r).name


def test_standing_contacts_are_the_four_feet_on_the_floor(scene: mujoco.MjModel) -> None:
    """Physics: with the arm folded and the legs held, the only contacts are feet on the floor."""
    m = scene
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    q0 = d.qpos[7:7 + models.NU].copy()
    for _ in range(200):
        pd_hold(m, d, q0)
        models.sim_step(m, d)
    pairs = {tuple(sorted((m.geom(c.geom1).name, m.geom(c.geom2).name))) for c in d.contact[:d.ncon]}
    assert pairs == {tuple(sorted(("floor", f))) for f in models.FEET}


def test_robot_collides_with_the_door_and_the_wall(scene: mujoco.MjModel) -> None:
    """A trunk pushed 1 cm into the closed leaf, and beside it into the wall, makes contacts there."""
    m = scene
    d = mujoco.MjData(m)
    door = DoorParams()
    trunk = m.geom("trunk").id
    half_length = m.geom_size[trunk][0]
    face = door.distance - door.thickness / 2
    for y, other in ((0.0, "door_leaf"), (door.width / 2 + 0.3, "wall_left"), (-door.width / 2 - 0.3, "wall_right")):
        models.reset_to_stand(m, d)
        d.qpos[0] = face - half_length + 0.01
        d.qpos[1] = y
        d.qpos[2] = 1.0  # high above the floor, trunk at handle height
        mujoco.mj_forward(m, d)
        pairs = {frozenset((m.geom(c.geom1).name, m.geom(c.geom2).name)) for c in d.contact[:d.ncon]}
        assert frozenset(("trunk", other)) in pairs, (other, pairs)


def test_non_default_door_passes_through() -> None:
    door = DoorParams(width=0.8, mass=40.0, unlatch_angle=0.5, relatch_angle=0.02, hinge_stiffness=10.0)
    m = models.build_scene(door)
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    geo = models.door_geometry(door)
    assert m.body("door_leaf").mass[0] == pytest.approx(40.0)
    np.testing.assert_allclose(d.xanchor[m.joint("door_hinge").id], [1.0, 0.4, 0.0], atol=1e-12)
    np.testing.assert_allclose(d.xanchor[m.joint("door_handle").id], geo.handle_pivot, atol=1e-12)
    assert geo.handle_pivot[1] == pytest.approx(-0.4 + door.handle_inset)
    assert float(m.numeric("door_unlatch_angle").data[0]) == pytest.approx(0.5)
    assert float(m.numeric("door_relatch_angle").data[0]) == pytest.approx(0.02)
    leaf = m.geom("door_leaf").id
    assert 2 * m.geom_size[leaf][1] == pytest.approx(0.8, abs=0.01)  # the leaf fills the 0.8 m opening
    # the wall's opening is 0.8 m wide: its inner edges are just beyond +-0.4
    for name, sign in (("wall_left", 1.0), ("wall_right", -1.0)):
        g = m.geom(name).id
        inner = d.geom_xpos[g][1] - sign * m.geom_size[g][1]
        assert sign * inner == pytest.approx(0.405, abs=1e-9)
    # springs use this door's stiffness
    hv = m.jnt_dofadr[m.joint("door_hinge").id]
    d.qpos[m.jnt_qposadr[m.joint("door_hinge").id]] = 0.5
    mujoco.mj_forward(m, d)
    assert d.qfrc_passive[hv] == pytest.approx(-(door.hinge_preload + 10.0 * 0.5))
    # its own unlatch angle: a handle at 0.55 releases this latch (it would not release the default one)
    gq = m.jnt_qposadr[m.joint("door_handle").id]
    d.qpos[m.jnt_qposadr[m.joint("door_hinge").id]] = 0.0
    d.qpos[gq] = 0.55
    d.eq_active[m.equality("door_latch").id] = 1
    models.update_latch(m, d)
    assert not models.latch_engaged(m, d)


def test_robot_params_pass_through() -> None:
    """foot_friction is the friction of the feet's contacts with the floor (not the floor's own 1.0)."""
    m = models.build_scene(robot=models.RobotParams(foot_friction=0.7, arm_mount=(0.1, 0.0, 0.056)))
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    for _ in range(20):  # the feet settle onto the floor
        mujoco.mj_step(m, d)
    feet = {m.geom(foot).id for foot in models.FEET}
    floor = m.geom("floor").id
    frictions = [d.contact[i].friction[0] for i in range(d.ncon)
                 if {int(d.contact[i].geom1), int(d.contact[i].geom2)} & feet and floor in
                 (d.contact[i].geom1, d.contact[i].geom2)]
    assert len(frictions) == 4 and frictions == pytest.approx([0.7] * 4)
    assert m.body("arm_base_link").pos[0] == pytest.approx(0.1)


def test_foot_contact_forces_carry_the_weight(scene: mujoco.MjModel) -> None:
    """foot_contact_forces: four normal forces summing to the robot's weight when it stands still."""
    m = scene
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    np.testing.assert_array_equal(models.foot_contact_forces(m, d), np.zeros(4))  # exactly touching: no force yet
    q0 = d.qpos[7:7 + models.NU].copy()
    weight = m.body_subtreemass[m.body("trunk").id] * -m.opt.gravity[2]
    total = []
    for i in range(600):
        pd_hold(m, d, q0)
        models.sim_step(m, d)
        if i >= 200:
            forces = models.foot_contact_forces(m, d)
            assert np.all(forces > 0.1 * weight / 4), forces  # all four feet stay loaded
            total.append(forces.sum())
    # averaged over 0.4 s (the PD-held body sways slowly), the floor carries the weight
    assert np.mean(total) == pytest.approx(weight, rel=0.02)
