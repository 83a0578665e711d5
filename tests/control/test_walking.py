"""Walking with the whole-body controller in MuJoCo: base keypoints beyond the legs' reach make the robot step.

The controller knows nothing of the disturbances. The robot starts 3 m behind the origin (``START``): the default
scene has its closed door at x = 1.0, and 1-2 m walks from the origin would run the gripper into the door leaf.
Every run also measures what must hold for all of them: no foot slips more than 1 cm while in stance (slip =
the integrated horizontal velocity of the foot's material point at the contact, so rolling of the spherical
foot is not counted as slip), and the controller never asks for torques beyond the limits (no tick clips eq 5).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import pinocchio as pin

import models
from control.wbc import WbcConfig, WholeBodyController
from planner import Trajectory

START = (-3.0, 0.0)  # world xy of the robot's start; the door is at x = 1.0
SLIP_FORCE = 5.0  # N: a foot pressed at least this hard is in stance for the slip measurement


def yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def trunk_rotation(d: mujoco.MjData) -> np.ndarray:
    return pin.Quaternion(d.qpos[3], d.qpos[4], d.qpos[5], d.qpos[6]).toRotationMatrix()  # w, x, y, z


def pose(x=0.0, y=0.0, yaw=0.0) -> np.ndarray:
    """Base pose relative to the start (x forward, y left), at the standing height."""
    X = np.eye(4)
    X[:3, :3] = pin.utils.rpyToMatrix(0.0, 0.0, yaw)
    X[:3, 3] = [START[0] + x, START[1] + y, models.RobotParams().standing_height()]
    return X


def setup(config: WbcConfig | None = None):
    """Scene with the robot at START, the arm ready, a controller (``config``) holding that pose."""
    m = models.build_scene(start=(START[0], START[1], 0.0))
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    d.qpos[19:24] = models.robot.READY_ARM
    mujoco.mj_forward(m, d)
    c = WholeBodyController(config=config)
    c.reset(d.qpos, d.qvel)
    return m, d, c


class SlipMeter:
    """Per foot, the horizontal displacement of the contact's material point during one stance episode:
    s = integral of (v_o + w x (p_c - p_o))_xy dt while the foot is pressed (v_o, w: foot body velocity)."""

    def __init__(self, m: mujoco.MjModel) -> None:
        self.floor = m.geom("floor").id
        self.geoms = [m.geom(f).id for f in models.FEET]
        self.bodies = [m.geom_bodyid[g] for g in self.geoms]
        self.acc = np.zeros((4, 2))
        self.max_slip = 0.0
        self.vel = np.zeros(6)
        self.force = np.zeros(6)

    def step(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        pressed = np.zeros(4, dtype=bool)
        for k in range(d.ncon):
            con = d.contact[k]
            if self.floor not in (con.geom1, con.geom2):
                continue
            other = con.geom2 if con.geom1 == self.floor else con.geom1
            if other not in self.geoms:
                continue
            i = self.geoms.index(other)
            mujoco.mj_contactForce(m, d, k, self.force)
            if abs(self.force[0]) < SLIP_FORCE:
                continue
            pressed[i] = True
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, self.bodies[i], self.vel, 0)
            w, v = self.vel[:3], self.vel[3:]
            vc = v + np.cross(w, con.pos - d.xpos[self.bodies[i]])
            self.acc[i] += vc[:2] * m.opt.timestep
            self.max_slip = max(self.max_slip, float(np.linalg.norm(self.acc[i])))
        self.acc[~pressed] = 0.0


def walk(times, keys, settle=2.0, gripper=None, gripper_in_base=True, disturb=None, force_gait=None, config=None):
    """Close the loop (1 kHz physics, 500 Hz control) over the keypoints plus ``settle`` seconds."""
    m, d, c = setup(config)
    c.set_targets(base=Trajectory.from_keypoints(times, keys), gripper=gripper, gripper_in_base=gripper_in_base)
    if force_gait is not None:
        c.gait.force_gait = force_gait
    tau = np.zeros(models.NU)
    slip = SlipMeter(m)
    out = {"clipped": 0, "min_z": 1.0, "max_tilt": 0.0, "lateral": 0.0, "heading": 0.0, "gripper_error": [],
           "gaits": set(), "ticks": 0}
    steps = int(round((times[-1] + settle) / m.opt.timestep))
    for k in range(steps):
        if k % 2 == 0:
            contact = models.foot_contact_forces(m, d) > 1.0
            tau, st = c.compute(d.time, d.qpos, d.qvel, foot_contact=contact)
            out["clipped"] += st.message == "torque clipped to the limits"
            out["gripper_error"].append((d.time, st.gripper_error))
            out["gaits"].add(c.last_gait.gait)
            if abs(d.time - 2.0) < 1e-6:
                out["gait_at_push"] = c.last_gait.gait
            out["ticks"] += 1
            Xd = c.base_target(d.time)[0]
            R = trunk_rotation(d)
            e = d.qpos[:2] - Xd[:2, 3]
            out["lateral"] = max(out["lateral"], abs(float(-Xd[1, 0] * e[0] + Xd[0, 0] * e[1])))
            out["heading"] = max(out["heading"], abs(math.atan2(math.sin(yaw_of(R) - yaw_of(Xd)),
                                                                math.cos(yaw_of(R) - yaw_of(Xd)))))
            out["max_tilt"] = max(out["max_tilt"], math.acos(min(1.0, R[2, 2])))
        d.xfrc_applied[:] = 0.0
        if disturb is not None:
            disturb(d.time, d)
        d.ctrl[:] = tau
        models.sim_step(m, d)
        slip.step(m, d)
        out["min_z"] = min(out["min_z"], float(d.qpos[2]))
    out["max_slip"] = slip.max_slip
    return m, d, c, out


def final_error(d: mujoco.MjData, goal: np.ndarray) -> tuple[float, float]:
    """(xy distance, |yaw difference|) of the trunk to a goal pose."""
    dyaw = yaw_of(trunk_rotation(d)) - yaw_of(goal)
    return float(np.hypot(*(d.qpos[:2] - goal[:2, 3]))), abs(math.atan2(math.sin(dyaw), math.cos(dyaw)))


def assert_walked_well(c, out) -> None:
    """What every walking run must show: upright, no slip, no torque beyond the limits, back to a stand."""
    assert out["min_z"] > 0.3 and out["max_tilt"] < math.radians(20)
    assert out["max_slip"] <= 0.01, out["max_slip"]
    assert out["clipped"] == 0
    assert "trot" in out["gaits"] or "crawl" in out["gaits"]
    assert c.last_gait.gait == "stand" and c.stance.all()
    if c.gripper_in_base and c.gripper_trajectory is None:  # the gripper rode along with the base target
        assert max(e for _, e in out["gripper_error"]) <= 0.02


def test_straight_two_metres_at_0_3_m_s():
    """2 m in 6.67 s (mean 0.3 m/s, peak 0.45 m/s of the cubic scaling): lateral <= 5 cm, heading <= 5 deg."""
    T = 2.0 / 0.3
    m, d, c, out = walk([0.0, T], [pose(), pose(x=2.0)])
    assert out["lateral"] <= 0.05 and out["heading"] <= math.radians(5)
    dist, dyaw = final_error(d, pose(x=2.0))
    assert dist <= 0.05 and dyaw <= math.radians(5)
    assert_walked_well(c, out)


def test_turn_in_place_then_sideways():
    """A quarter turn in place in 4 s, then 0.5 m to the robot's left in 3 s."""
    goal = pose(x=-0.5, yaw=math.pi / 2)  # after the turn the robot's left is -x
    m, d, c, out = walk([0.0, 4.0, 7.0], [pose(), pose(yaw=math.pi / 2), goal])
    dist, dyaw = final_error(d, goal)
    assert dist <= 0.05 and dyaw <= math.radians(5)
    assert_walked_well(c, out)


def test_design_keypoints_walk_then_quarter_turn():
    """DESIGN's bus example: the base 1 m ahead in 5 s, then a quarter turn by 9 s; ends within 10 cm, 10 deg."""
    goal = pose(x=1.0, yaw=math.pi / 2)
    m, d, c, out = walk([0.0, 5.0, 9.0], [pose(), pose(x=1.0), goal])
    dist, dyaw = final_error(d, goal)
    assert dist <= 0.10 and dyaw <= math.radians(10)
    assert_walked_well(c, out)


def test_walk_with_gripper_fixed_in_the_world():
    """0.3 m forward while the gripper holds its start pose in the world: error <= 2 cm throughout."""
    m, d, c = setup()
    Xg = c.ws.frame_pose(c.robot.gripper_frame).copy()
    m, d, c, out = walk([0.0, 2.0], [pose(), pose(x=0.3)], gripper=Trajectory.hold(Xg), gripper_in_base=False)
    assert max(e for _, e in out["gripper_error"]) <= 0.02
    dist, dyaw = final_error(d, pose(x=0.3))
    assert dist <= 0.05 and dyaw <= math.radians(5)
    assert_walked_well(c, out)


def test_sideways_push_during_a_trot_does_not_fell_the_robot():
    """30 N to the robot's left on the trunk for 0.3 s in the middle of a 1 m trot."""
    trunk = None

    def push(t, data):
        nonlocal trunk
        if 2.0 <= t < 2.3:
            data.xfrc_applied[trunk, 1] = 30.0

    m, d, c = setup()
    trunk = m.body("trunk").id
    goal = pose(x=1.0)
    m, d, c, out = walk([0.0, 4.0], [pose(), goal], disturb=push)
    assert out["gait_at_push"] == "trot"
    dist, dyaw = final_error(d, goal)
    assert dist <= 0.10 and dyaw <= math.radians(10)
    assert out["min_z"] > 0.3 and out["max_tilt"] < math.radians(20)
    assert out["max_slip"] <= 0.01, out["max_slip"]
    assert out["clipped"] == 0


def test_forced_crawl_walks_without_falling():
    """The operator forces the static crawl: 0.6 m in 6 s, one leg at a time, the base shifting over each triangle."""
    m, d, c, out = walk([0.0, 6.0], [pose(), pose(x=0.6)], force_gait="crawl")
    assert out["gaits"] == {"crawl"}
    shift = c.last_gait.base_shift  # the crawl keeps its last base shift while forced
    assert abs(d.qpos[0] - shift[0] - pose(x=0.6)[0, 3]) <= 0.03 and abs(d.qpos[1] - shift[1]) <= 0.03
    assert out["min_z"] > 0.3 and out["max_tilt"] < math.radians(20)
    assert out["max_slip"] <= 0.01, out["max_slip"]
    assert out["clipped"] == 0


@pytest.mark.parametrize("half_width, ki, stands", [(0.134, 0.0, False), (0.22, 0.0, True), (0.22, 300.0, True)],
                         ids=["hips-wide", "wide", "wide-orientation-integral"])
def test_stance_width_against_a_sideways_pull_at_handle_height(half_width: float, ki: float, stands: bool):
    """A held door's closing force on an unknowing controller: 40 N to the robot's right at 0.9 m height (on the
    trunk, with the equivalent moment) after a 0.3 m walk that sets the feet ``WbcConfig.stance_half_width``
    from the centre line. On the hips' width (0.134 m) the left feet unload and the robot tips over; on the door
    mission's 0.22 m it stands with every foot pressed. Without an integral on the base orientation it stands
    rolled by about 27 deg (the PD's static error under an unknown 21 N m); with ``base_orientation_ki`` the
    roll returns below 2 deg."""
    forces = []
    geo = models.build_scene(start=(START[0], START[1], 0.0))  # the same scene: ids for the foot forces
    trunk = geo.body("trunk").id

    def pull(t, data):
        if t >= 3.0:
            f = np.array([0.0, -40.0, 0.0])
            at = np.array([data.xpos[trunk][0], data.xpos[trunk][1], 0.9])
            data.xfrc_applied[trunk, :3] = f
            data.xfrc_applied[trunk, 3:] = np.cross(at - data.xipos[trunk], f)
            forces.append(models.foot_contact_forces(geo, data).copy())

    m, d, c, out = walk([0.0, 2.0], [pose(), pose(x=0.3)], settle=4.0, disturb=pull,
                        config=WbcConfig(stance_half_width=half_width, base_orientation_ki=ki))
    assert c.gait.params.hip_y == half_width
    left = np.array(forces)[len(forces) // 2:, [0, 2]]  # FL, RL over the last 1.5 s of the pull
    roll = math.acos(min(1.0, trunk_rotation(d)[2, 2]))
    if not stands:
        assert out["min_z"] < 0.2
        return
    assert out["min_z"] > 0.3 and out["max_tilt"] < math.radians(35)
    assert left.min() > 10.0, left.min()
    if ki > 0:
        assert roll < math.radians(2.0), math.degrees(roll)
    else:
        assert roll > math.radians(15.0), math.degrees(roll)
