"""The robot model: MuJoCo and Pinocchio agree at random states; published figures; the standing keyframe.

Conventions checked here (see ``models.to_pinocchio``):
MuJoCo qvel = [v_world, w_body, qdot], Pinocchio v = [R^T v_world, w_body, qdot], i.e. v_pin = T v_mj with
T = blockdiag(R^T, I, I). Equal kinetic energy for every v_mj gives M_mj = T^T M_pin T. Generalised forces map
by duality, tau_mj = T^T tau_pin, and since a_pin = T a_mj + Tdot v_mj with Tdot v_mj = [-w_body x R^T v_world; 0],
the bias forces map as h_mj = T^T (h_pin + M_pin Tdot v_mj).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

import models
from models.robot import robot_spec

DEG = math.pi / 180.0
TOL = 1e-8
SITES = ("FL_foot", "FR_foot", "RL_foot", "RR_foot", "gripper")

# Published figures, typed in from ../shared/robot-figures.md (independent of models/figures.py on purpose).
PUBLISHED = {  # joint: (lower, upper, torque limit)
    "hip": (-70 * DEG, 70 * DEG, 35.278),
    "thigh": (-120 * DEG, 240 * DEG, 35.278),
    "calf": (-159 * DEG, -37 * DEG, 44.4),
    "waist": (-180 * DEG, 180 * DEG, 10.0),
    "shoulder": (-106 * DEG, 72 * DEG, 20.0),
    "elbow": (-101 * DEG, 92 * DEG, 15.0),
    "wrist_angle": (-107 * DEG, 128 * DEG, 5.0),
    "wrist_rotate": (-180 * DEG, 180 * DEG, 1.0),
    "left_finger": (0.021, 0.057, 5.0),
    "right_finger": (0.021, 0.057, 5.0),
}
PUBLISHED_SPEED = {"hip": 20.0, "thigh": 20.0, "calf": 15.89}  # rad/s; arm joints pi rad/s
PUBLISHED_MASS = {
    "trunk": 11.041, "FL_hip": 1.993, "FL_thigh": 0.639, "FL_calf": 0.207, "FL_foot_link": 0.06,
    "arm_base_link": 0.969034, "shoulder_link": 0.798614, "upper_arm_link": 0.792592, "forearm_link": 0.544659,
    "wrist_link": 0.115395, "gripper_link": 0.097666 + 0.150986, "left_finger_link": 0.034,
    "right_finger_link": 0.034,
}


def published(joint: str) -> tuple[float, float, float]:
    """The published (lower, upper, effort) of a joint by its model name."""
    for part in ("hip", "thigh", "calf"):
        if joint.endswith(f"_{part}_joint"):
            return PUBLISHED[part]
    return PUBLISHED[joint]


@pytest.fixture(scope="module")
def robot_model() -> mujoco.MjModel:
    return robot_spec().compile()


@pytest.fixture(scope="module")
def scene_model() -> mujoco.MjModel:
    return models.build_scene()


@pytest.fixture(scope="module")
def pin_model() -> pin.Model:
    return models.build_pinocchio()


def random_state(model: mujoco.MjModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random full MuJoCo state: base pose and twist, robot joints within their ranges, random rates."""
    qpos = model.qpos0.copy()
    qvel = np.zeros(model.nv)
    root = model.joint("root")
    qa, va = int(model.jnt_qposadr[root.id]), int(model.jnt_dofadr[root.id])
    qpos[qa:qa + 3] = rng.uniform(-2.0, 2.0, 3)
    quat = rng.normal(size=4)
    qpos[qa + 3:qa + 7] = quat / np.linalg.norm(quat)
    qvel[va:va + 6] = rng.uniform(-2.0, 2.0, 6)
    for name in models.ROBOT_JOINTS:
        j = model.joint(name)
        lo, hi = model.jnt_range[j.id]
        qpos[model.jnt_qposadr[j.id]] = rng.uniform(lo, hi)
        qvel[model.jnt_dofadr[j.id]] = rng.uniform(-3.0, 3.0)
    return qpos, qvel


def velocity_map(qpos_robot: np.ndarray) -> np.ndarray:
    """T = blockdiag(R^T, I, I) with v_pin = T v_mj; R from the MuJoCo quaternion [w x y z]."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, qpos_robot[3:7] / np.linalg.norm(qpos_robot[3:7]))
    t = np.eye(models.NV)
    t[:3, :3] = rot.reshape(3, 3).T
    return t


def robot_slices(model: mujoco.MjModel) -> tuple[slice, slice]:
    root = model.joint("root")
    qa, va = int(model.jnt_qposadr[root.id]), int(model.jnt_dofadr[root.id])
    return slice(qa, qa + models.NQ), slice(va, va + models.NV)


def test_robot_dimensions_and_order(robot_model: mujoco.MjModel, scene_model: mujoco.MjModel) -> None:
    for m in (robot_model, scene_model):
        assert m.nu == models.NU == 19
        qs, vs = robot_slices(m)
        assert (qs.start, vs.start) == (0, 0)
        for i, name in enumerate(models.ROBOT_JOINTS):
            j = m.joint(name)
            assert m.jnt_qposadr[j.id] == 7 + i and m.jnt_dofadr[j.id] == 6 + i
            a = m.actuator(name)
            assert a.id == i
            assert m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT and m.actuator_trnid[i, 0] == j.id
            assert m.actuator_gear[i, 0] == 1.0
    assert robot_model.nq == models.NQ == 26 and robot_model.nv == models.NV == 25
    assert scene_model.nq == models.NQ + 2 and scene_model.nv == models.NV + 2


@pytest.mark.parametrize("which", ["robot", "scene"])
def test_dynamics_agree_with_pinocchio_at_random_states(which: str, robot_model, scene_model, pin_model) -> None:
    """Mass, COM, kinetic energy, mass matrix, bias forces, site placements: MuJoCo == Pinocchio to 1e-8."""
    m = robot_model if which == "robot" else scene_model
    d = mujoco.MjData(m)
    m.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    pd = pin_model.createData()
    qs, vs = robot_slices(m)
    trunk = m.body("trunk").id
    rng = np.random.default_rng(1234 if which == "robot" else 4321)
    try:
        for _ in range(8):
            qpos, qvel = random_state(m, rng)
            d.qpos[:], d.qvel[:] = qpos, qvel
            mujoco.mj_forward(m, d)
            q, v = models.to_pinocchio(m, qpos, qvel)
            t = velocity_map(qpos[qs])

            # total mass and centre of mass of the robot
            assert m.body_subtreemass[trunk] == pytest.approx(pin.computeTotalMass(pin_model), abs=TOL)
            com = pin.centerOfMass(pin_model, pd, q)
            np.testing.assert_allclose(d.subtree_com[trunk], com, rtol=0, atol=TOL)

            # mass matrix: M_mj = T^T M_pin T on the robot block
            full = np.zeros((m.nv, m.nv))
            mujoco.mj_fullM(m, d, full)
            m_pin = pin.crba(pin_model, pd, q)
            m_pin = np.triu(m_pin) + np.triu(m_pin, 1).T
            m_mj = full[vs, vs]
            np.testing.assert_allclose(m_mj, t.T @ m_pin @ t, rtol=0, atol=TOL)
            assert not np.allclose(m_mj, m_pin, atol=1e-3)  # the coordinates do differ at a random attitude
            if which == "scene":  # the robot is a separate tree: no inertial coupling to the door
                assert np.all(full[vs, vs.stop:] == 0.0)

            # kinetic energy
            ke_pin = pin.computeKineticEnergy(pin_model, pd, q, v)
            ke_mj = 0.5 * qvel[vs] @ m_mj @ qvel[vs]
            assert ke_pin == pytest.approx(ke_mj, rel=0, abs=TOL)
            if which == "robot":  # MuJoCo's own energy (whole model = the robot)
                assert d.energy[1] == pytest.approx(ke_pin, rel=0, abs=TOL)

            # bias forces (Coriolis, centrifugal, gravity): h_mj = T^T (h_pin + M_pin Tdot v_mj)
            h_pin = pin.nonLinearEffects(pin_model, pd, q, v)
            tdot_v = np.zeros(models.NV)
            tdot_v[:3] = -np.cross(v[3:6], v[:3])
            np.testing.assert_allclose(d.qfrc_bias[vs], t.T @ (h_pin + m_pin @ tdot_v), rtol=0, atol=TOL)
            h_rnea = pin.rnea(pin_model, pd, q, v, np.zeros(models.NV))
            np.testing.assert_allclose(h_rnea, h_pin, rtol=0, atol=TOL)

            # site placements: feet and gripper, positions and orientations
            pin.framesForwardKinematics(pin_model, pd, q)
            for site in SITES:
                fid = pin_model.getFrameId(site)
                assert pin_model.frames[fid].name == site
                sid = m.site(site).id
                np.testing.assert_allclose(d.site_xpos[sid], pd.oMf[fid].translation, rtol=0, atol=TOL)
                np.testing.assert_allclose(d.site_xmat[sid].reshape(3, 3), pd.oMf[fid].rotation, rtol=0, atol=TOL)
    finally:
        m.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)


def test_velocity_map_round_trip(robot_model: mujoco.MjModel) -> None:
    """from_pinocchio_velocity inverts the velocity part of to_pinocchio; quaternion order is [x y z w]."""
    rng = np.random.default_rng(7)
    for _ in range(5):
        qpos, qvel = random_state(robot_model, rng)
        q, v = models.to_pinocchio(robot_model, qpos, qvel)
        np.testing.assert_allclose(q[3:7], [qpos[4], qpos[5], qpos[6], qpos[3]], atol=1e-15)
        np.testing.assert_allclose(q[7:], qpos[7:], atol=0)
        np.testing.assert_allclose(models.from_pinocchio_velocity(q, v), qvel, atol=1e-12)
        np.testing.assert_allclose(v, velocity_map(qpos) @ qvel, atol=1e-12)


def test_actuators_and_joint_ranges_are_the_published_figures(robot_model: mujoco.MjModel) -> None:
    m = robot_model
    limits = models.effort_limits()
    lower, upper = models.position_limits()
    for i, name in enumerate(models.ROBOT_JOINTS):
        lo, hi, effort = published(name)
        j = m.joint(name)
        assert m.jnt_limited[j.id] and m.actuator_ctrllimited[i]
        np.testing.assert_allclose(m.jnt_range[j.id], [lo, hi], rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.actuator_ctrlrange[i], [-effort, effort], rtol=0, atol=1e-12)
        assert limits[i] == pytest.approx(effort, abs=1e-12)
        assert (lower[i], upper[i]) == (pytest.approx(lo, abs=1e-12), pytest.approx(hi, abs=1e-12))
    speeds = models.speed_limits()
    for i, name in enumerate(models.ROBOT_JOINTS):
        part = name.split("_")[1] if name in models.LEG_JOINTS else None
        if part is not None:
            assert speeds[i] == pytest.approx(PUBLISHED_SPEED[part])
        elif name in models.ARM_JOINTS:
            assert speeds[i] == pytest.approx(math.pi)
    # fingers are slide joints, the rest hinges
    for name in models.ROBOT_JOINTS:
        kind = m.jnt_type[m.joint(name).id]
        expected = mujoco.mjtJoint.mjJNT_SLIDE if name in models.FINGER_JOINTS else mujoco.mjtJoint.mjJNT_HINGE
        assert kind == expected, name


def test_masses_are_the_published_figures(robot_model: mujoco.MjModel) -> None:
    m = robot_model
    for body, mass in PUBLISHED_MASS.items():
        assert m.body(body).mass[0] == pytest.approx(mass, abs=1e-12), body
    for leg in ("FR", "RL", "RR"):
        for part in ("hip", "thigh", "calf", "foot_link"):
            assert m.body(f"{leg}_{part}").mass[0] == pytest.approx(PUBLISHED_MASS[f"FL_{part}"], abs=1e-12)
    legs = 11.041 + 4 * (1.993 + 0.639 + 0.207 + 0.06)
    arm = 0.969034 + 0.798614 + 0.792592 + 0.544659 + 0.115395 + 0.097666 + 0.150986 + 2 * 0.034
    assert m.body_subtreemass[m.body("trunk").id] == pytest.approx(legs + arm, abs=1e-9)
    aliengo = m.body_subtreemass[m.body("trunk").id] - m.body_subtreemass[m.body("arm_base_link").id]
    assert 21.0 < aliengo < 23.0  # "about 22 kg" for the Aliengo alone, as compiled
    # the trunk's full published inertia (with products) survives the principal-axes decomposition
    trunk = m.body("trunk")
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, trunk.iquat)
    rot = rot.reshape(3, 3)
    inertia = rot @ np.diag(trunk.inertia) @ rot.T
    published_inertia = np.array([[0.050874, -0.000451628, 0.000487603], [-0.000451628, 0.64036, 0.000048356],
                                  [0.000487603, 0.000048356, 0.65655]])
    np.testing.assert_allclose(inertia, published_inertia, rtol=0, atol=1e-12)
    np.testing.assert_allclose(trunk.ipos, [0.008465, 0.004045, -0.000763], atol=1e-15)


def test_foot_friction_is_realistic(scene_model: mujoco.MjModel) -> None:
    for foot in models.FEET:
        mu = scene_model.geom(foot).friction[0]
        assert 0.5 <= mu <= 1.2, (foot, mu)
        assert scene_model.geom(foot).size[0] == pytest.approx(0.0265)
        assert scene_model.geom_type[scene_model.geom(foot).id] == mujoco.mjtGeom.mjGEOM_SPHERE


def standing_data(model: mujoco.MjModel) -> mujoco.MjData:
    d = mujoco.MjData(model)
    qs, _ = robot_slices(model)
    d.qpos[qs] = models.standing_qpos()
    mujoco.mj_forward(model, d)
    return d


def test_standing_keyframe_geometry(scene_model: mujoco.MjModel) -> None:
    """Trunk about 0.38 m, level and at the origin facing +x; feet under the hips, touching the floor."""
    m = scene_model
    d = standing_data(m)
    trunk = m.body("trunk").id
    assert d.xpos[trunk][2] == pytest.approx(0.38, abs=0.01)
    np.testing.assert_allclose(d.xpos[trunk][:2], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(d.xmat[trunk].reshape(3, 3), np.eye(3), atol=1e-12)
    radius = 0.0265
    for leg in ("FL", "FR", "RL", "RR"):
        foot = d.site_xpos[m.site(f"{leg}_foot").id]
        thigh = d.xpos[m.body(f"{leg}_thigh").id]  # the hip's lateral offset point, where the leg hangs from
        np.testing.assert_allclose(foot[:2], thigh[:2], atol=1e-9)
        assert foot[2] == pytest.approx(radius, abs=1e-9)
        g = m.geom(f"{leg}_foot").id
        assert d.geom_xpos[g][2] - m.geom_size[g][0] == pytest.approx(0.0, abs=1e-9)
    # the keyframe stored in the scene is the same state, door closed
    key = m.key("stand")
    np.testing.assert_allclose(key.qpos[:models.NQ], models.standing_qpos(), atol=0)
    np.testing.assert_allclose(key.qpos[models.NQ:], [0.0, 0.0], atol=0)
    # every joint of the keyframe within its range
    q = models.standing_qpos()[7:]
    lower, upper = models.position_limits()
    assert np.all(q >= lower) and np.all(q <= upper)


def test_standing_keyframe_is_statically_feasible(scene_model: mujoco.MjModel) -> None:
    """Solve the floating-base rows for the foot forces (least squares), then the joint torques:
    g(q) = J_c^T f + S^T tau, with g = qfrc_bias at zero velocity and J_c the stacked 3-row foot Jacobians."""
    m = scene_model
    d = standing_data(m)
    _, vs = robot_slices(m)
    g = d.qfrc_bias[vs].copy()
    jac = np.zeros((12, m.nv))
    for i, leg in enumerate(("FL", "FR", "RL", "RR")):
        jp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, None, m.site(f"{leg}_foot").id)
        jac[3 * i:3 * i + 3] = jp
    jac = jac[:, vs]
    f, *_ = np.linalg.lstsq(jac[:, :6].T, g[:6], rcond=None)
    np.testing.assert_allclose(jac[:, :6].T @ f, g[:6], atol=1e-9)  # the base rows are met exactly
    fz = f[2::3]
    weight = m.body_subtreemass[m.body("trunk").id] * 9.81
    assert fz.sum() == pytest.approx(weight, rel=1e-9)
    assert np.all(fz > 0.1 * weight / 4), fz  # every foot pushes on the floor
    assert np.all(np.hypot(f[0::3], f[1::3]) <= 0.5 * fz)  # inside a conservative friction cone
    tau = g[6:] - jac[:, 6:].T @ f
    limits = models.effort_limits()
    assert np.all(np.abs(tau) <= limits), np.abs(tau) / limits
    assert np.max(np.abs(tau[:12]) / limits[:12]) < 0.5  # comfortable margin on the legs


def test_standing_holds_under_pd_in_simulation(scene_model: mujoco.MjModel) -> None:
    """Physics check of the keyframe: a joint PD hold with gravity feed-forward keeps the trunk up for 1 s."""
    m = scene_model
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    q0 = d.qpos[7:7 + models.NU].copy()
    # stiff legs, soft arm (wrist_rotate's roll inertia is ~2e-4 kg m^2: kd * dt / I must stay < 2)
    kp = np.r_[np.full(12, 150.0), np.full(7, 20.0)]
    kd = np.r_[np.full(12, 4.0), np.full(7, 0.1)]
    limits = models.effort_limits()
    for _ in range(1000):
        tau = kp * (q0 - d.qpos[7:7 + models.NU]) - kd * d.qvel[6:6 + models.NU]
        d.ctrl[:] = np.clip(tau, -limits, limits)
        models.sim_step(m, d)
    trunk = m.body("trunk").id
    assert d.xpos[trunk][2] == pytest.approx(0.38, abs=0.03)
    assert d.xmat[trunk][8] > 0.99  # still upright
    assert np.abs(d.qpos[7:7 + models.NU] - q0).max() < 0.15  # the joints stay near the keyframe
    assert np.abs(d.qvel[:models.NV]).max() < 0.5  # no chatter
    forces = models.foot_contact_forces(m, d)
    weight = m.body_subtreemass[trunk] * 9.81
    assert np.all(forces > 0.1 * weight / 4), forces
    assert forces.sum() == pytest.approx(weight, rel=0.1)


def test_robot_params_refuse_bad_input() -> None:
    with pytest.raises(ValueError, match="arm_mount"):
        models.RobotParams(arm_mount=(1.0, 0.0, 0.05))
    with pytest.raises(ValueError, match="arm_mount"):
        models.RobotParams(arm_mount=(float("nan"), 0.0, 0.05))
    with pytest.raises(ValueError, match="foot_friction"):
        models.RobotParams(foot_friction=-0.1)
    with pytest.raises(ValueError, match="finger_open"):
        models.RobotParams(finger_open=0.2)
    with pytest.raises(ValueError, match="off the trunk's top"):
        models.RobotParams(arm_mount=(0.1, 0.0, -0.5))
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="arm_friction"):
            models.RobotParams(arm_friction=bad)


def test_state_and_keyframe_helpers_refuse_bad_input() -> None:
    qpos = models.standing_qpos()
    with pytest.raises(ValueError, match="qpos and .* qvel entries"):
        models.to_pinocchio(None, qpos[:10], np.zeros(9))
    zero = qpos.copy()
    zero[3:7] = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        models.to_pinocchio(None, zero, np.zeros(models.NV))
    with pytest.raises(ValueError, match="5 arm joint angles"):
        models.standing_qpos(arm=(0.3,))
    with pytest.raises(ValueError, match="outside the joint ranges"):
        models.standing_qpos(arm=(0.0, -3.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"start must be \(x, y, yaw\)"):
        models.build_scene(start=(0.0, 0.0))


def test_arm_mount_parameter_moves_the_arm() -> None:
    """The mount offset is a parameter: the arm base sits on the trunk's top centre line at that x."""
    for x in (0.0, 0.15):
        m = robot_spec(models.RobotParams(arm_mount=(x, 0.0, 0.056))).compile()
        d = mujoco.MjData(m)
        d.qpos[:] = models.standing_qpos()
        mujoco.mj_kinematics(m, d)
        base = d.xpos[m.body("arm_base_link").id] - d.xpos[m.body("trunk").id]
        np.testing.assert_allclose(base, [x, 0.0, 0.056], atol=1e-12)


def test_default_arm_mount_is_on_top_forward_of_centre(robot_model: mujoco.MjModel) -> None:
    """The arm base sits on the trunk's top face (z = height/2), on the centre line, forward of the centre."""
    mount = robot_model.body("arm_base_link").pos
    assert mount[0] > 0.0 and mount[1] == 0.0
    assert mount[2] == pytest.approx(0.112 / 2)
    assert robot_model.body("arm_base_link").parentid == robot_model.body("trunk").id


def test_leg_coms_are_mirrored(robot_model: mujoco.MjModel) -> None:
    """Published COMs are for the front-left leg: hips mirror y for right legs and x for hind legs,
    thighs mirror y for right legs, calves are not mirrored."""
    m = robot_model
    signs = {"FL": (1, 1), "FR": (1, -1), "RL": (-1, 1), "RR": (-1, -1)}
    for leg, (sx, sy) in signs.items():
        np.testing.assert_allclose(m.body(f"{leg}_hip").ipos, [sx * -0.022191, sy * 0.015144, -0.000015], atol=1e-15)
        np.testing.assert_allclose(m.body(f"{leg}_thigh").ipos, [-0.005607, sy * -0.003877, -0.048199], atol=1e-15)
        np.testing.assert_allclose(m.body(f"{leg}_calf").ipos, [0.002781, 0.000063, -0.142518], atol=1e-15)
        np.testing.assert_allclose(m.body(f"{leg}_hip").pos, [sx * 0.2407, sy * 0.051, 0.0], atol=1e-15)
        np.testing.assert_allclose(m.body(f"{leg}_thigh").pos, [0.0, sy * 0.083, 0.0], atol=1e-15)
        np.testing.assert_allclose(m.body(f"{leg}_calf").pos, [0.0, 0.0, -0.25], atol=1e-15)
        np.testing.assert_allclose(m.body(f"{leg}_foot_link").pos, [0.0, 0.0, -0.25], atol=1e-15)


def test_arm_joint_damping_and_friction_are_the_source_values(robot_model: mujoco.MjModel) -> None:
    for name in models.ARM_JOINTS:
        dof = robot_model.jnt_dofadr[robot_model.joint(name).id]
        assert robot_model.dof_damping[dof] == pytest.approx(0.1)
        assert robot_model.dof_frictionloss[dof] == pytest.approx(0.1)


def test_gripper_site_frame_and_finger_width(robot_model: mujoco.MjModel) -> None:
    """Site ``gripper``: x axis points out of the gripper (away from the wrist), y axis is the fingers' closing
    direction, the site lies between the pads; the pad gap is 2 (q - 0.021) (fingers touch at the lower limit)."""
    m = robot_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(11)
    site, ee = m.site("gripper").id, m.site("ee_arm").id
    pads = [m.geom(f"{side}_finger_pad").id for side in ("left", "right")]
    lf, rf = (m.jnt_qposadr[m.joint(j).id] for j in models.FINGER_JOINTS)
    for width_q in (0.021, 0.03, 0.045, 0.057):
        qpos, _ = random_state(m, rng)
        qpos[lf] = qpos[rf] = width_q
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        frame = d.site_xmat[site].reshape(3, 3)
        out = d.site_xpos[site] - d.site_xpos[ee]
        assert out @ frame[:, 0] > 0.03 and np.linalg.norm(np.cross(out, frame[:, 0])) < 1e-12
        # pad inner faces, measured along the site's y axis
        ys = [(d.geom_xpos[p] - d.site_xpos[site]) @ frame[:, 1] for p in pads]
        half = [m.geom_size[p][1] for p in pads]
        left_inner, right_inner = ys[0] - half[0], ys[1] + half[1]
        assert left_inner - right_inner == pytest.approx(2 * (width_q - 0.021), abs=1e-12)
        assert left_inner == pytest.approx(-right_inner, abs=1e-12)  # symmetric about the site
        for p in pads:  # the site is within the pads' length and height
            local = d.geom_xmat[p].reshape(3, 3).T @ (d.site_xpos[site] - d.geom_xpos[p])
            assert abs(local[0]) <= m.geom_size[p][0] and abs(local[2]) <= m.geom_size[p][2]


def test_sim_step_advances_nstep_physics_steps() -> None:
    m = models.build_scene()
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    models.sim_step(m, d, nstep=7)
    assert d.time == pytest.approx(7 * m.opt.timestep)
    d2 = mujoco.MjData(m)
    models.reset_to_stand(m, d2)
    for _ in range(7):
        mujoco.mj_step(m, d2)
    np.testing.assert_array_equal(d.qpos, d2.qpos)  # latched door, handle up: the latch update changes nothing


def test_pinocchio_joint_limits_and_damping_match(pin_model: pin.Model, robot_model: mujoco.MjModel) -> None:
    """Pinocchio reads the same ranges and joint damping (its effortLimit is not read from MJCF actuators:
    controllers take torque limits from models.effort_limits())."""
    lower, upper = models.position_limits()
    np.testing.assert_allclose(pin_model.lowerPositionLimit[7:], lower, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pin_model.upperPositionLimit[7:], upper, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pin_model.damping[6:], robot_model.dof_damping[6:], rtol=0, atol=1e-12)
