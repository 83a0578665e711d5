"""The whole-body controller in MuJoCo: the controller knows the robot's model, nothing of the disturbances."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

import models
from control.wbc import DEFAULT_PRIORITIES, STAGES, WbcConfig, WholeBodyController, compose_relative
from planner import Trajectory
from tests.control.sim import run, setup


def rpy_pose(X0: np.ndarray, dz=0.0, roll=0.0, pitch=0.0, yaw=0.0) -> np.ndarray:
    X = X0.copy()
    X[2, 3] += dz
    X[:3, :3] = X0[:3, :3] @ pin.utils.rpyToMatrix(roll, pitch, yaw)
    return X


class Circle:
    """A circle of radius r in the y-z plane about a centre, at f Hz, with a smooth start of the phase."""

    def __init__(self, X_start: np.ndarray, radius: float, freq: float, ramp: float = 1.0) -> None:
        self.X0, self.r, self.w, self.ramp = X_start, radius, 2 * math.pi * freq, ramp

    def phase(self, t: float) -> tuple[float, float, float]:
        T = self.ramp  # phi = w (t - T/2) after the ramp, with a cubic-in-rate start: phi'(0)=0, phi'(T)=w
        if t < T:
            return self.w * t**3 / (T**2) - self.w * t**4 / (2 * T**3), \
                self.w * (3 * t**2 / T**2 - 2 * t**3 / T**3), self.w * (6 * t / T**2 - 6 * t**2 / T**3)
        return self.w * (t - T / 2), self.w, 0.0

    def sample(self, t: float):
        phi, dphi, ddphi = self.phase(t)
        r = self.r
        off = np.array([0.0, r * math.sin(phi), r * (math.cos(phi) - 1.0)])
        vel = np.array([0.0, r * math.cos(phi) * dphi, -r * math.sin(phi) * dphi])
        acc = np.array([0.0, -r * math.sin(phi) * dphi**2 + r * math.cos(phi) * ddphi,
                        -r * math.cos(phi) * dphi**2 - r * math.sin(phi) * ddphi])
        X = self.X0.copy()
        X[:3, 3] += off
        return X, np.concatenate([vel, np.zeros(3)]), np.concatenate([acc, np.zeros(3)])


def test_stands_still_and_level():
    m, d, c = setup()
    out = run(m, d, c, 1.0)
    assert abs(d.qpos[2] - 0.38) < 0.005
    assert max(out.base_error) < 0.005 and max(out.gripper_error) < 0.005
    assert out.max_torque_ratio <= 1.0
    assert all(s.ok for s in out.statuses)


def test_base_tracks_height_and_orientation_while_gripper_holds_world_pose():
    m, d, c = setup()
    Xb = c.base_hold
    Xg = c.ws.frame_pose(c.robot.gripper_frame).copy()
    deg = math.radians(15)
    keys = [Xb, rpy_pose(Xb, dz=0.05), rpy_pose(Xb, dz=-0.05), rpy_pose(Xb, roll=deg), rpy_pose(Xb, roll=-deg),
            rpy_pose(Xb, pitch=deg), rpy_pose(Xb, pitch=-deg), rpy_pose(Xb, yaw=deg), rpy_pose(Xb, yaw=-deg), Xb]
    times = np.linspace(0.0, 12.0, len(keys))
    base = Trajectory.from_keypoints(times, keys, mode="decoupled", scaling="cubic")
    c.set_targets(base=base, gripper=Trajectory.hold(Xg), gripper_in_base=False)
    trunk = m.body("trunk").id
    height_err, angle_err = [], []

    def measure(t: float, d) -> None:  # the measured trunk against the plan, every 10 ms
        if round(t * 1000) % 10 == 0:
            X_plan = base.sample(t)[0]
            height_err.append(d.xpos[trunk][2] - X_plan[2, 3])
            angle_err.append(np.linalg.norm(pin.log3(d.xmat[trunk].reshape(3, 3).T @ X_plan[:3, :3])))

    out = run(m, d, c, 12.5, disturb=measure)
    # the base followed every key pose's height and orientation (+-5 cm, +-15 deg; measured: 0.1 mm, 0.14 deg) ...
    assert np.sqrt(np.mean(np.square(height_err))) <= 0.001 and max(np.abs(height_err)) <= 0.002
    assert math.degrees(np.sqrt(np.mean(np.square(angle_err)))) <= 0.5 and math.degrees(max(angle_err)) <= 1.0
    # ... while the gripper held its world pose
    assert out.rmse(out.gripper_error) <= 0.01
    assert out.max_slip <= 0.005
    assert out.min_trunk_z > 0.3
    assert out.max_torque_ratio <= 1.0


def test_gripper_tracks_a_circle_with_the_base_still():
    m, d, c = setup()
    Xg = c.ws.frame_pose(c.robot.gripper_frame).copy()
    c.set_targets(base=None, gripper=Circle(Xg, radius=0.1, freq=0.5), gripper_in_base=False)
    out = run(m, d, c, 5.0)
    assert out.rmse(out.gripper_error, after=1.0) <= 0.01
    assert max(out.base_error) < 0.03
    assert out.max_torque_ratio <= 1.0


def test_stowed_arm_goes_to_its_posture_without_moving_the_base():
    """stow_arm: the gripper's pose tasks add no rows, the arm folds to its stand angles in joint space
    even with a gripper target it could not reach, the base stays; a gripper trajectory un-stows it."""
    m, d, c = setup()
    Xg = c.ws.frame_pose(c.robot.gripper_frame).copy()
    far = Xg.copy()
    far[:3, 3] += [0.6, 0.4, 0.5]  # out of reach
    c.set_targets(base=None, gripper=Trajectory.from_keypoints([0.0, 0.5], [Xg, far]), gripper_in_base=False)
    def rows() -> list[int]:
        return [0 if lv.A is None else lv.A.shape[0] for lv in c.levels()]

    before = rows()
    c.stow_arm()
    assert c.arm_stowed
    after = rows()
    # gripper position (3 rows) -> the arm's 5 joints; no gripper orientation; the other levels unchanged
    motion = next(i for i, names in enumerate(DEFAULT_PRIORITIES) if "gripper" in names)
    yields = next(i for i, names in enumerate(DEFAULT_PRIORITIES) if "gripper_orientation" in names)
    assert after[motion] - before[motion] == 5 - 3 and before[yields] - after[yields] == 3
    assert all(after[i] == before[i] for i in range(len(before)) if i not in (motion, yields))
    arm = [models.ROBOT_JOINTS.index(j) for j in models.ARM_JOINTS]
    q_ref = c.arm_stow.reference
    d.qpos[7 + np.array(arm)] += 0.3  # start away from the posture
    mujoco.mj_forward(m, d)
    out = run(m, d, c, 2.0)
    # waist, shoulder, elbow reach their stand angles; the light wrist joints stop short by their dry friction
    # (published, see test_light_wrist_stays_still...: the controller does not model friction)
    np.testing.assert_allclose(d.qpos[7 + np.array(arm[:3])], q_ref[:3], atol=0.05)
    assert max(out.base_error) < 0.02 and out.gripper_error[-1] == 0.0
    c.set_targets(base=None, gripper=None)
    assert c.arm_stowed  # holding is not a new gripper trajectory
    c.set_targets(base=None, gripper=Circle(Xg, radius=0.05, freq=0.5), gripper_in_base=False)
    assert not c.arm_stowed


def test_constant_gripper_force_error_settles():
    m, d, c = setup()
    gid = m.body("gripper_link").id

    def push(t, data):
        data.xfrc_applied[gid, :3] = [0.0, 0.0, -20.0]

    out = run(m, d, c, 3.0, disturb=push)
    late = [e for t, e in zip(out.t, out.gripper_error) if t > 2.0]
    # the integral term works the unknown load off: 0.55 mm measured, against 55 mm with gripper_ki=0
    assert max(late) < 0.003
    assert max(late) - min(late) < 0.002  # settled: neither drifting nor oscillating
    assert out.min_trunk_z > 0.3 and out.max_torque_ratio <= 1.0


@pytest.mark.parametrize("direction", [(0.0, 1.0, 0.0), (1.0, 0.0, 0.0)], ids=["sideways", "forward"])
def test_trunk_push_no_fall(direction):
    m, d, c = setup()
    tid = m.body("trunk").id

    def push(t, data):
        if 0.5 <= t < 0.7:
            data.xfrc_applied[tid, :3] = 50.0 * np.asarray(direction)

    out = run(m, d, c, 2.5, disturb=push)
    assert out.min_trunk_z > 0.3
    assert out.max_torque_ratio <= 1.0
    assert out.cone_violation <= 1e-6
    assert out.base_error[-1] < 0.02  # recovered


def measured_vdot(m, d_before_qvel, d, q_pin) -> np.ndarray:
    """Pinocchio-coordinates vdot from two MuJoCo velocities one step apart."""
    dt = m.opt.timestep
    R = pin.Quaternion(q_pin[6], q_pin[3], q_pin[4], q_pin[5]).toRotationMatrix()
    v0, v1 = d_before_qvel[:models.NV], d.qvel[:models.NV]
    out = (v1 - v0) / dt
    a_world = out[:3]
    w = v0[3:6]
    out[:3] = R.T @ a_world - np.cross(w, R.T @ v0[:3])
    return out


def test_eq5_torques_produce_the_optimised_acceleration():
    # Dry friction cannot be inverted (it sticks at zero speed), so this check of eq (5) uses the robot with its
    # arm's published 0.1 N m joint friction set to zero in both the simulation and the controller.
    m, d, c = setup(robot=models.RobotParams(arm_friction=0.0))
    Xg = c.ws.frame_pose(c.robot.gripper_frame).copy()
    c.set_targets(base=None, gripper=Circle(Xg, radius=0.1, freq=0.5, ramp=0.5), gripper_in_base=False)
    run(m, d, c, 0.8)
    errors = []
    for _ in range(20):
        q, _v = models.to_pinocchio(None, d.qpos, d.qvel)
        tau, st = c.compute(d.time, d.qpos, d.qvel)
        qvel0 = d.qvel.copy()
        d.ctrl[:] = tau
        models.sim_step(m, d)
        meas = measured_vdot(m, qvel0, d, q)
        errors.append(np.linalg.norm(meas - st.vdot) / np.linalg.norm(st.vdot))
    assert np.median(errors) <= 0.02


def test_compose_relative_matches_finite_differences():
    base = Trajectory.from_keypoints([0, 1], [np.eye(4), rpy_pose(np.eye(4), dz=0.2, roll=0.5, yaw=0.7)])
    X_rel = np.eye(4)
    X_rel[:3, 3] = [0.3, 0.1, 0.2]
    h = 1e-5
    for t in (0.3, 0.6):
        X, tw, acc = compose_relative(base.sample(t), X_rel)
        Xp, twp, _ = compose_relative(base.sample(t + h), X_rel)
        Xm, twm, _ = compose_relative(base.sample(t - h), X_rel)
        np.testing.assert_allclose(tw[:3], (Xp[:3, 3] - Xm[:3, 3]) / (2 * h), atol=1e-6)
        np.testing.assert_allclose(acc[:3], (twp[:3] - twm[:3]) / (2 * h), atol=1e-4)


def test_compose_relative_with_a_moving_frame_matches_finite_differences():
    """A gripper trajectory in the base frame, carried by a moving base: the world twist and acceleration are
    the derivatives of the world pose (the frame's own rates included)."""
    base = Trajectory.from_keypoints([0, 1], [np.eye(4), rpy_pose(np.eye(4), dz=0.2, roll=0.5, yaw=0.7)])
    X0 = np.eye(4)
    X0[:3, 3] = [0.3, 0.1, 0.2]
    rel = Trajectory.from_keypoints([0, 1], [X0, rpy_pose(X0, dz=-0.1, pitch=0.6, yaw=-0.4)], mode="screw")
    h = 1e-5

    def world(t: float):
        return compose_relative(base.sample(t), *rel.sample(t))

    for t in (0.3, 0.6):
        X, tw, acc = world(t)
        (Xp, twp, _), (Xm, twm, _) = world(t + h), world(t - h)
        np.testing.assert_allclose(tw[:3], (Xp[:3, 3] - Xm[:3, 3]) / (2 * h), atol=1e-6)
        omega_fd = pin.log3(Xm[:3, :3].T @ Xp[:3, :3]) / (2 * h)  # body rate at t, to O(h^2)
        np.testing.assert_allclose(tw[3:], X[:3, :3] @ omega_fd, atol=1e-6)
        np.testing.assert_allclose(acc, (twp - twm) / (2 * h), atol=1e-4)
        assert np.abs(rel.sample(t)[1]).max() > 0.1  # the relative frame does move


def test_bad_inputs_to_the_controller_are_refused_and_leave_it_working():
    m, d, c = setup()
    with pytest.raises(ValueError, match="time"):
        c.compute(math.nan, d.qpos, d.qvel)
    with pytest.raises(ValueError, match="stance"):
        c.compute(0.0, d.qpos, d.qvel, stance=[True, True, True])
    with pytest.raises(ValueError, match="base trajectory"):
        c.set_targets(base=np.eye(4))
    with pytest.raises(ValueError, match="gripper trajectory"):
        c.set_targets(gripper="hold")
    assert c.walking  # the measured touch goes to the gait unchecked: the controller checks its shape
    with pytest.raises(ValueError, match=r"foot_contact must give one flag per foot \(4\)"):
        c.compute(0.0, d.qpos, d.qvel, foot_contact=[True, True, True])

    class Sheared:  # any object with sample(t): its samples are checked, unlike a planner Trajectory's
        def sample(self, t):
            X = np.eye(4)
            X[0, 1] = 0.3
            return X, np.zeros(6), np.zeros(6)
    c.set_targets(base=Sheared())
    with pytest.raises(ValueError, match="base_at\\(t\\) pose rotation part is not a rotation matrix"):
        c.compute(0.0, d.qpos, d.qvel)  # the gait reads the plan first
    with pytest.raises(ValueError, match="base: target's rotation part is not a rotation matrix"):
        c.compute(0.0, d.qpos, d.qvel, stance=[True] * 4)  # no gait: the base task refuses it
    c.set_targets()
    tau, st = c.compute(0.0, d.qpos, d.qvel)  # nothing was changed by the refused calls
    assert st.ok and np.isfinite(tau).all() and c.base_trajectory is None
    assert np.isfinite(c.tasks["gripper"].integral).all()


def test_bad_configuration_refused():
    with pytest.raises(TypeError, match="config="):  # the options passed where the robot goes
        WholeBodyController(WbcConfig())
    with pytest.raises(TypeError, match="config must be a WbcConfig"):
        WholeBodyController(config={"native": False})
    with pytest.raises(ValueError, match="unknown task"):
        WholeBodyController(config=WbcConfig(priorities=(("floating_base", "nonsense"),)))
    with pytest.raises(ValueError, match="more than once"):
        WholeBodyController(config=WbcConfig(priorities=DEFAULT_PRIORITIES + (("posture",),)))
    for bad in ({"hand_load_balance": 1.5}, {"hand_load_balance": math.nan}, {"hand_load_max_offset": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            WholeBodyController(config=WbcConfig(**bad))
    # gains, weights and rates: named when built, not a math domain error or a NaN level at the first tick
    for bad, why in (({"base_xy_weight": -1.0}, "> 0"), ({"gripper_orientation_weight": 0.0}, "> 0"),
                     ({"base_kp": (math.nan, 150.0)}, "finite"), ({"finger_kp": math.inf}, "finite"),
                     ({"contact_kd": math.nan}, "finite"), ({"gripper_kd": (-1.0, 35.0)}, ">= 0"),
                     ({"contact_height": math.nan}, "finite"), ({"posture_kd": -6.0}, ">= 0")):
        with pytest.raises(ValueError, match=f"WbcConfig.{next(iter(bad))} must be .*{why}"):
            WbcConfig(**bad)


def test_reset_forgets_wound_up_integrals_and_keeps_the_operators_gait_settings():
    """After an e-stop clear (controller.reset) the hold starts without the old integral's push, and the
    gait settings of cmd/controller stay."""
    m, d, c = setup()
    grip = c.tasks["gripper"]
    grip.integral[:] = 1.0
    grip.last_time = 0.5
    c.gait.force_gait, c.gait.square_up = "crawl", False
    c.reset(d.qpos, d.qvel)
    assert not grip.integral.any() and grip.last_time is None
    assert c.gait.force_gait == "crawl" and c.gait.square_up is False


def test_a_foot_out_of_a_forced_stance_holds_where_it_is():
    """compute(stance=...) with a foot out of stance on a fresh controller: that foot's target is where it
    stood (it was the world origin: tens of m/s^2 of commanded foot acceleration)."""
    m, d, c = setup()
    tau, st = c.compute(0.0, d.qpos, d.qvel, stance=[True, False, True, True])
    sw = c.tasks["swing_feet"]
    rows = sw.compute(c.ws)
    assert st.ok and rows.A is not None
    np.testing.assert_allclose(sw.position[1], c.ws.foot_positions[1], atol=1e-12)
    assert np.abs(rows.b).max() < 1.0  # m/s^2: a foot at rest at its target


def test_foothold_options_reach_the_gait():
    import models

    boxes = models.frame_boxes(models.DoorParams())
    c = WholeBodyController(config=WbcConfig(foothold_keep_out=boxes, foothold_margin=0.04,
                                             foothold_position_gain=1.5))
    p = c.gait.params
    assert p.keep_out == boxes and p.keep_out_margin == 0.04 and p.position_gain == 1.5
    with pytest.raises(ValueError, match="keep_out"):
        WholeBodyController(config=WbcConfig(foothold_keep_out=((1.0, 0.0, 0.0, 1.0),)))


def test_a_measured_hand_force_moves_the_base_reference_by_the_balance_offset():
    """set_hand_force(f): the tick's load offset is hand_load_balance x load_zmp_offset(f, gripper, COM, mass)
    (clipped to hand_load_max_offset), and the base's xy target moves by minus that; None ends it."""
    from control.gait import load_zmp_offset

    m, d, _ = setup()
    c = WholeBodyController(config=WbcConfig(hand_load_balance=0.5, hand_load_max_offset=0.12))
    c.reset(d.qpos, d.qvel)
    f = np.array([3.0, -20.0, -5.0])
    c.set_hand_force(f)
    c.compute(0.0, d.qpos, d.qvel)
    p = c.ws.frame_pose(c.robot.gripper_frame)[:3, 3]
    expect = 0.5 * load_zmp_offset(f, p, c.ws.data.com[0], c.robot.mass)
    assert np.linalg.norm(expect) > 0.02
    np.testing.assert_allclose(c.load_offset, expect, atol=1e-12)
    np.testing.assert_allclose(c.tasks["base_xy"].target[:2, 3], c.base_hold[:2, 3] - expect, atol=1e-12)
    c.set_hand_force([0.0, -200.0, 0.0])
    c.compute(0.002, d.qpos, d.qvel)
    assert np.linalg.norm(c.load_offset) == pytest.approx(0.12)
    c.set_hand_force(None)
    c.compute(0.004, d.qpos, d.qvel)
    np.testing.assert_allclose(c.load_offset, 0.0)
    np.testing.assert_allclose(c.tasks["base_xy"].target[:2, 3], c.base_hold[:2, 3])
    for bad in ([0.0, 1.0], [0.0, math.nan, 0.0]):
        with pytest.raises(ValueError, match="hand force"):
            c.set_hand_force(bad)


@pytest.mark.parametrize("balance", [0.0, 0.5], ids=["unbalanced", "balanced"])
def test_a_sideways_pull_at_the_hand_is_leant_against_when_measured(balance: float):
    """20 N to the robot's right at the gripper (0.76 m high), measured through a 0.3 s low-pass. Unbalanced,
    the trunk stays and the left feet unload to about 32 N; balanced (0.5 of the offset), the trunk moves
    left by half the centre-of-pressure offset (2.9 cm) and every left foot keeps more than 40 N."""
    m, d, _ = setup()
    c = WholeBodyController(config=WbcConfig(hand_load_balance=balance))
    c.reset(d.qpos, d.qvel)
    y0 = float(d.qpos[1])
    gid, sid = m.body("gripper_link").id, m.site("gripper").id
    force = np.array([0.0, -20.0, 0.0])
    sensed = np.zeros(3)
    left = []

    def pull(t, data):
        nonlocal sensed
        data.xfrc_applied[gid, :3] = force
        data.xfrc_applied[gid, 3:] = np.cross(data.site_xpos[sid] - data.xipos[gid], force)
        sensed = sensed + (force - sensed) * (m.opt.timestep / 0.3)
        c.set_hand_force(sensed)
        if t > 2.0:
            left.append(models.foot_contact_forces(m, data)[[0, 2]].min())

    out = run(m, d, c, 3.0, disturb=pull)
    assert out.min_trunk_z > 0.3 and out.max_torque_ratio <= 1.0
    if balance == 0.0:
        np.testing.assert_allclose(c.load_offset, 0.0)
        assert abs(d.qpos[1] - y0) < 0.01
        assert 20.0 < min(left) < 38.0, min(left)
    else:
        assert -0.035 < c.load_offset[1] < -0.025
        assert d.qpos[1] - y0 == pytest.approx(-c.load_offset[1], abs=0.01)
        assert min(left) > 40.0, min(left)


@pytest.mark.parametrize("forced_stance", [False, True])
def test_the_stages_of_a_tick_add_up_to_its_time(forced_stance: bool):
    """WbcStatus.stage_ms times every stage of the tick, each once: they add up to tick_ms; the gait's is zero
    when a forced stance bypasses it, and the HQP's is the solver's own solve time and a little more."""
    m, d, c = setup()
    for k in range(3):
        tau, st = c.compute(0.002 * k, d.qpos, d.qvel, stance=[True] * 4 if forced_stance else None)
    assert st.ok and list(st.stage_ms) == list(STAGES)
    assert all(v >= 0.0 for v in st.stage_ms.values())
    assert sum(st.stage_ms.values()) == pytest.approx(st.tick_ms, rel=1e-9)
    assert (st.stage_ms["gait"] == 0.0) == forced_stance
    assert st.stage_ms["workspace"] > 0.0 and st.stage_ms["rows"] > 0.0
    assert st.solve_ms <= st.stage_ms["hqp"] < st.solve_ms + 1.0


def test_nan_state_gives_zero_torque_and_error_status():
    m, d, c = setup()
    qpos = d.qpos.copy()
    qpos[8] = np.nan
    tau, st = c.compute(0.0, qpos, d.qvel)
    assert not st.ok and "NaN" in st.message
    assert np.all(tau == 0.0)


def test_light_wrist_stays_still_with_its_published_dry_friction():
    """The arm's 0.1 N m joint friction is an unknown disturbance: no limit cycle of the 1e-4 kg m^2 wrist."""
    m, d, c = setup()
    assert m.dof_frictionloss[m.joint("wrist_rotate").dofadr[0]] == pytest.approx(0.1)
    run(m, d, c, 3.0)
    assert abs(d.qvel[m.joint("wrist_rotate").dofadr[0]]) < 0.05
    assert np.linalg.norm(c.tasks["gripper_orientation"].last_error[3:]) < math.radians(2)


@pytest.mark.parametrize("level, ok", [(0, False), (1, False), (2, False), (3, True), (4, True)])
def test_only_physics_and_motion_failures_fail_the_tick(level: int, ok: bool):
    """A level that piqp leaves inaccurate still keeps every higher level's rows: below the motion tasks it
    only degrades that level's tracking (``WbcStatus.degraded``), so the tick stays ok; at a physics level or
    at the motion tasks it fails."""
    m, d, c = setup()
    solve = c.solver.solve

    def inaccurate_at(levels):
        x, status = solve(levels)
        status.levels[level].method = "piqp_inaccurate"
        status.ok = False
        return x, status

    c.solver.solve = inaccurate_at
    tau, st = c.compute(0.0, d.qpos, d.qvel)
    assert st.ok is ok
    assert st.degraded == ["+".join(DEFAULT_PRIORITIES[level])]
    assert "piqp failed on" in st.message and np.all(np.isfinite(tau))


ONE_PHYSICS_LEVEL = (("floating_base", "contact", "friction_cone", "torque_limits", "joint_limits"),
                     *DEFAULT_PRIORITIES[2:])


@pytest.mark.parametrize("knee_speed", [18.0, 30.0])
def test_torque_limits_outrank_contact_when_physics_cannot_all_hold(knee_speed: float):
    """A stance knee spinning at 18-30 rad/s (a foot kicked, as by a closing door leaf on a rear foot) makes
    contact, friction and joint limits impossible to meet together. The torque limits share the top level with
    the floating-base dynamics only, which is always feasible (zero torque, free fall), so the demanded torques
    stay within their 95 % limit and the contact level yields; with all of physics in one level the slacks are
    shared out and the demand passes the limits (measured: 111 % and 166 %)."""
    limit = models.effort_limits()
    m, d, c = setup()
    v = d.qvel.copy()
    v[m.joint("RL_calf_joint").dofadr[0]] = knee_speed
    tau, st = c.compute(0.0, d.qpos, v)
    assert np.all(np.abs(st.tau_demand) <= 0.95 * limit * (1 + 1e-6))
    assert "+".join(DEFAULT_PRIORITIES[1]) in st.relaxed and np.all(np.isfinite(tau))
    rows = c.tasks["floating_base"].compute(c.ws)
    assert np.abs(rows.A @ c.last_x - rows.b).max() < 1e-9  # the floating-base dynamics hold exactly
    one = WholeBodyController(config=WbcConfig(priorities=ONE_PHYSICS_LEVEL))
    one.reset(d.qpos, d.qvel)
    _, st_one = one.compute(0.0, d.qpos, v)
    assert np.max(np.abs(st_one.tau_demand) / limit) > 1.05


def test_critical_levels_follow_the_priority_list():
    """The levels down to the motion tasks are critical, wherever a custom priority list puts them."""
    assert WholeBodyController().critical_levels == 3
    assert WholeBodyController(config=WbcConfig(priorities=ONE_PHYSICS_LEVEL)).critical_levels == 2


def test_a_duck_typed_base_plan_is_checked_each_tick_and_a_bad_twist_leaves_no_trace() -> None:
    m, d, c = setup()
    X0 = c.base_hold.copy()

    class TuplePlan:  # valid values as tuples: accepted, as from any object with sample(t)
        def sample(self, t):
            return X0, (0.0,) * 6, (0.0,) * 6

    class NanTwist:
        def sample(self, t):
            return X0.copy(), np.array([np.nan, 0, 0, 0, 0, 0.0]), np.zeros(6)

    c.set_targets(base=TuplePlan())
    tau, status = c.compute(0.0, d.qpos, d.qvel)
    assert status.ok and np.isfinite(tau).all()
    c.set_targets(base=NanTwist())
    with pytest.raises(ValueError, match="NaN"):
        c.compute(0.002, d.qpos, d.qvel)
    assert np.isfinite(np.asarray(c.gait._twist_now, dtype=float)).all()  # refused before it reached the gait
    c.set_targets()
    tau, status = c.compute(0.004, d.qpos, d.qvel)
    assert status.ok and np.isfinite(tau).all()


@pytest.mark.parametrize("width", [0.0, models.figures.FINGER.upper * 2 - models.figures.FINGER.lower * 2])
def test_the_fingers_reach_their_whole_travel(width: float):
    """The joint-limit margin is in each joint's unit: 1 mm on the prismatic fingers (0.01 m took 10 mm off
    each end of their 36 mm travel, so the gripper opened 52 of its 72 mm and closed to 20 mm)."""
    m, d, c = setup()
    c.set_gripper(width)
    run(m, d, c, 0.6)
    lo, hi = models.figures.FINGER.lower, models.figures.FINGER.upper
    q = np.asarray([d.qpos[m.jnt_qposadr[m.joint(j).id]] for j in models.FINGER_JOINTS])
    target = min(max(lo + width / 2.0, lo), hi)
    assert np.all(np.abs(q - target) <= 0.0015), (q, target)


@pytest.mark.parametrize("width", [0.0, 0.072])
def test_a_gripper_at_either_end_of_its_travel_leaves_the_motion_level_unrelaxed(width: float):
    """The fingers' target stays inside the joint limits' margin: fully open (or shut on nothing) the fingers
    settle at it, and the motion level (base, gripper, swing feet, fingers) is met exactly standing still.
    (With the target at the travel's end, 1 mm beyond the margin, the fingers pushed against level 1 for ever
    and level 2 was relaxed on every tick.)"""
    m, d, c = setup()
    c.set_gripper(width)
    out = run(m, d, c, 0.8)
    motion = "+".join(DEFAULT_PRIORITIES[2])
    assert not any(motion in st.relaxed for st in out.statuses[-50:]), out.statuses[-1].relaxed
    lo, hi = models.figures.FINGER.lower, models.figures.FINGER.upper
    target = min(max(lo + width / 2.0, lo + 0.001), hi - 0.001)
    q = np.asarray([d.qpos[m.jnt_qposadr[m.joint(j).id]] for j in models.FINGER_JOINTS])
    np.testing.assert_allclose(q, target, atol=2e-4)
