"""server.sim_node: the deterministic Simulation core, and the SimNode on a real Zenoh bus (loopback)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import threading
import time

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import models
from server import bus
from server.client import Client
from server.sim_node import (DAMPING_KD, GRIPPER_OPEN_WIDTH, MAX_QUEUED, HoldTrajectory, JointHoldController,
                             Simulation, SimNode)

K = lambda t=1.0, pos=(0.0, 0.0, 0.38), q=(1.0, 0.0, 0.0, 0.0): {"t": t, "position": list(pos), "quaternion": list(q)}


def kp_bytes(**kw) -> bytes:
    return json.dumps(kw).encode()


@pytest.fixture
def sim() -> Simulation:
    return Simulation(controller=JointHoldController())


def damping_of(s: Simulation) -> np.ndarray:
    kd = np.full(models.NU, DAMPING_KD)
    kd[-2:] = 20.0
    return -kd * s.data.qvel[6:6 + models.NU]


# ================================================================================================ Simulation core


def test_standing_state_message_matches_the_physics(sim):
    sim.step(500)
    s = sim.state()
    assert s.t == pytest.approx(0.5)
    assert s.mode == "stand" and not s.estop
    # the floor carries the robot's weight through the four feet
    mass = sim.model.body_subtreemass[sim.model.body("trunk").id]
    g = -sim.model.opt.gravity[2]
    assert sum(s.foot_forces) == pytest.approx(mass * g, rel=0.05)
    assert all(f > 0.1 * mass * g / 4 for f in s.foot_forces)
    # poses: trunk body and gripper site, body poses flat in model body order
    assert len(s.body_poses) == 7 * sim.model.nbody
    trunk = sim.model.body("trunk").id
    assert s.body_poses[7 * trunk:7 * trunk + 3] == pytest.approx(s.base.position)
    assert np.allclose(s.gripper.position, sim.data.site_xpos[sim.model.site("gripper").id])
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.array(s.base.quaternion))
    assert np.allclose(R, sim.data.xmat[trunk], atol=1e-9)
    assert s.door_angle == pytest.approx(0.0, abs=1e-4) and len(s.q) == sim.model.nq and len(s.v) == sim.model.nv
    assert json.loads(bus.encode(s))["mode"] == "stand"


def test_gripper_force_peak_sees_every_physics_step_between_states(sim, monkeypatch):
    """state.gripper_force is the hand force at the state's step; gripper_force_peak the largest over every
    physics step since the previous state (a one-step spike between two 100 Hz states included). Two states
    of the same step (a recorder's and a mission's) report the same peak."""
    sim.step(10)
    assert sim.state().gripper_force_peak == 0.0  # nothing touches the hand
    spikes = {15: 55.0}
    monkeypatch.setattr(sim, "_hand_force", lambda: spikes.get(sim.steps, 1.0))
    sim.step(10)  # steps 11..20, a 55 N spike at step 15
    first, again = sim.state(), sim.state()
    # the state's own force is that of its step (1 N here); the peak that of its window
    assert first.gripper_force == 1.0 and first.gripper_force_peak == 55.0 and again.gripper_force_peak == 55.0
    sim.step(10)
    assert sim.state().gripper_force_peak == 1.0  # the spike belongs to the previous window only


def test_tau_demand_peak_sees_every_control_tick_between_states(sim, monkeypatch):
    """controller.tau_demand is the demand of the state's last control tick; tau_demand_peak the largest |demand|
    per joint over every tick since the previous state (a saturation between two 100 Hz states included), each
    tick in exactly one window; a state of the same step repeats its window; a reset forgets an open window."""
    compute = sim.controller.compute
    spikes = {10: 40.0, 11: -50.0, 23: 60.0}  # demands on joint 3 at these control ticks
    demands: dict[int, np.ndarray] = {}

    def spiking(t, qpos, qvel, **kw):
        tau, st = compute(t, qpos, qvel, **kw)
        st.tau_demand = np.array(tau, dtype=float)  # the hold's torques, as if they had been demanded
        st.tau_demand[3] = spikes.get(sim.control_ticks, st.tau_demand[3])
        demands[sim.control_ticks] = np.abs(st.tau_demand)
        return tau, st

    monkeypatch.setattr(sim.controller, "compute", spiking)

    def window(ticks: range) -> np.ndarray:
        return np.max([demands[k] for k in ticks], axis=0)

    sim.step(10 * sim.control_every)  # control ticks 1..10: the state closes the window of ticks 1..10
    first = sim.state()
    assert first.controller.tau_demand_peak == pytest.approx(window(range(1, 11)).tolist(), abs=0)
    assert first.controller.tau_demand_peak[3] == 40.0
    sim.step(10 * sim.control_every)  # ticks 11..20
    s, again = sim.state(), sim.state()
    assert s.controller.tau_demand_peak == pytest.approx(window(range(11, 21)).tolist(), abs=0)
    assert s.controller.tau_demand_peak[3] == 50.0 and abs(s.controller.tau_demand[3]) < 40.0
    assert again.controller.tau_demand_peak == s.controller.tau_demand_peak
    sim.step(10 * sim.control_every)  # ticks 21..30, 60 at tick 23: then a reset before any state sees it
    sim.reset()
    monkeypatch.setattr(sim.controller, "compute", spiking)  # the reset's fresh controller
    assert sim.state().controller.tau_demand_peak == []  # no tick since the reset
    sim.step(5 * sim.control_every)
    assert max(sim.state().controller.tau_demand_peak) < 60.0


def test_an_engaged_estop_stays_engaged_on_a_clear_it_cannot_read_for_sure(sim):
    """A clear whose bytes are not UTF-8 (msgspec would skip the bad string unread) or that names its action twice
    is refused, and the e-stop stays engaged; a plain clear then clears it."""
    assert sim.submit("estop", b'{"action": "engage"}')
    for hostile in (b'{"action": "clear", "reason": "\xff\xfe"}', b'{"action": "engage", "action": "clear"}',
                    b'{"action": "clear", "note": {"k": 1, "k": 2}}'):
        assert sim.submit("estop", hostile) is False
        assert sim.estop and sim.mode == "estop"
    assert sim.submit("estop", b'{"action": "clear"}')
    assert not sim.estop


def test_no_torque_demand_from_before_an_estop_reaches_a_state_after_it(sim, monkeypatch):
    """After ``estop clear`` the state has no demand from before the stop (the last tick's status was the old one)."""
    compute = sim.controller.compute

    def demanding(t, qpos, qvel, **kw):
        tau, st = compute(t, qpos, qvel, **kw)
        st.tau_demand = np.full(models.NU, 7.0)
        return tau, st

    monkeypatch.setattr(sim.controller, "compute", demanding)
    sim.step(4 * sim.control_every)
    assert sim.state().controller.tau_demand_peak == [7.0] * models.NU
    sim.step(4 * sim.control_every)  # an open window of demands, then the stop
    assert sim.submit("estop", b'{"action": "engage"}')
    sim.step(2)
    assert sim.submit("estop", b'{"action": "clear"}')
    s = sim.state()
    assert s.controller.tau_demand == [] and s.controller.tau_demand_peak == []
    sim.step(4 * sim.control_every)  # the controller's ticks after the clear count again
    assert sim.state().controller.tau_demand_peak == [7.0] * models.NU


def test_model_description_lists_bodies_geoms_and_door(sim):
    m = sim.describe()
    assert m.bodies[1] == "trunk" and len(m.bodies) == sim.model.nbody
    assert len(m.geoms) == sim.model.ngeom
    assert {g.type for g in m.geoms} >= {"plane", "box", "sphere"}
    assert m.joints[0] == "root" and "door_hinge" in m.joints and m.nu == models.NU
    assert m.door["width"] == models.DoorParams().width
    assert m.control_hz == 500.0 and m.physics_hz == 1000.0
    bus.decode(bus.encode(m), bus.ModelDescription)


def test_controller_runs_every_second_physics_step(sim):
    calls = []
    orig = sim.controller.compute
    sim.controller.compute = lambda t, q, v: (calls.append(round(t * 1000)), orig(t, q, v))[1]
    sim.step(10)
    assert calls == [0, 2, 4, 6, 8]
    assert sim.control_ticks == 5 and sim.steps == 10


# ---- refusals: a hypothesis corpus of malformed commands -------------------------------------------------------


def _not_json(b: bytes) -> bool:
    try:
        json.loads(b)
    except Exception:
        return True
    return False


finite = st.floats(-5, 5, allow_nan=False)
quat_ok = st.just([1.0, 0.0, 0.0, 0.0])
malformed = st.one_of(
    st.tuples(st.sampled_from(sorted(bus.COMMAND_TYPES)), st.binary(max_size=80).filter(_not_json)),
    # zero (or numerically zero) quaternions
    st.builds(lambda s: ("keypoints", kp_bytes(base=[K(q=(0.0 * s, s, s, s))])), st.floats(0, 1e-12)),
    # negative times
    st.builds(lambda t: ("keypoints", kp_bytes(gripper=[K(t=t, pos=(0.3, 0, 0.4))])), st.floats(-1e6, -1e-9)),
    # non-increasing times
    st.builds(lambda a, d: ("keypoints", kp_bytes(base=[K(t=a), K(t=a - d)])), st.floats(0.1, 10), st.floats(0, 0.09)),
    # base height out of the workspace
    st.builds(lambda z: ("keypoints", kp_bytes(base=[K(pos=(0, 0, z))])),
              st.floats(-10, 0.199) | st.floats(0.601, 50)),
    # beyond 100 m
    st.builds(lambda x: ("keypoints", kp_bytes(base=[K(pos=(x, 0, 0.4))])), st.floats(100.001, 1e6) | st.floats(-1e6, -100.001)),
    # gripper out of reach of the base (bus.GRIPPER_REACH 0.95 m from the measured trunk): (d, angle) from the
    # trunk where the example finds it. The examples share this sim, and its trunk moves by centimetres over them
    # (the e-stop examples let it sag): 1.0 m from the origin was once accepted
    st.builds(lambda d, a: ("keypoints", ("from the trunk", d, a)), st.floats(1.0, 50), st.floats(0, 2 * math.pi)),
    # wrong types in each field
    st.builds(lambda f, v: ("keypoints", kp_bytes(base=[{**K(), f: v}])),
              st.sampled_from(["t", "position", "quaternion"]),
              st.sampled_from(["x", None, True, {"a": 1}, [[1, 2, 3]], [1, 2]])),
    st.builds(lambda v: ("keypoints", kp_bytes(base=[{**K(), "mode": v}])), st.sampled_from(["x", 1, True, [], "Screw"])),
    # numbers out of float range (inf after decoding)
    st.builds(lambda f: ("keypoints", (b'{"base": [{"t": %s, "position": [0, 0, 0.4], "quaternion": [1, 0, 0, 0]}]}' % f)),
              st.sampled_from([b"1e999", b"-1e999", b"NaN", b"Infinity"])),
    st.builds(lambda w: ("gripper", json.dumps({"action": "width", "width": w}).encode()),
              st.floats(-100, -1e-6) | st.floats(0.0721, 100)),
    st.builds(lambda n: ("sim", json.dumps({"action": "step", "n": n}).encode()), st.integers(-100, 0)),
    st.builds(lambda v: ("sim", json.dumps({"action": "speed", "speed": v}).encode()),
              st.floats(-10, 0.009) | st.floats(100.1, 1e9)),
    st.builds(lambda a: ("estop", json.dumps({"action": a}).encode()), st.text(max_size=6).filter(
        lambda a: a not in ("engage", "clear"))),
    # a clear that is not UTF-8 or names its action twice engages instead
    st.sampled_from([("estop", b'{"action": "clear", "reason": "\xff\xfe"}'),
                     ("estop", b'{"action": "engage", "action": "clear"}')]),
    # a base half turn in 10 ms where the trunk is, and a gripper 0.3 m up from where it is in 10 ms (faster than
    # bus.BASE_TURN_RATE_MAX and bus.GRIPPER_SPEED_MAX from the pose now)
    st.sampled_from([("keypoints", ("turn the trunk", math.pi, 0.01)), ("keypoints", ("lift the gripper", 0.3, 0.01))]),
)


def payload_at(payload: bytes | tuple, trunk: np.ndarray, gripper: np.ndarray | None = None) -> bytes:
    """A corpus payload's bytes: a ("from the trunk", d, angle) example becomes a gripper keypoint d m from the
    trunk's position ``trunk``, horizontally; ("turn the trunk", angle, t) a base keypoint at the trunk turned
    by angle about the vertical t s from now; ("lift the gripper", dz, t) a gripper keypoint dz above
    ``gripper`` t s from now."""
    if not isinstance(payload, tuple):
        return payload
    what, x, y = payload
    if what == "turn the trunk":
        return kp_bytes(base=[K(t=y, pos=tuple(trunk), q=(math.cos(x / 2), 0.0, 0.0, math.sin(x / 2)))])
    if what == "lift the gripper":
        return kp_bytes(gripper=[K(t=y, pos=(gripper[0], gripper[1], gripper[2] + x))])
    return kp_bytes(gripper=[K(pos=(trunk[0] + x * math.cos(y), trunk[1] + x * math.sin(y), 0.38))])


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(cmd=malformed)
def test_malformed_commands_are_refused_with_error_events_and_time_advances(sim, cmd):
    kind, payload = cmd
    payload = payload_at(payload, sim.data.xpos[sim.model.body("trunk").id], sim.gripper_matrix()[:3, 3])
    t0, n0 = sim.t, sim.refused
    sim.pop_events()
    assert sim.submit(kind, payload) is False
    evs = sim.pop_events()
    assert evs[0].level == "error" and evs[0].what == f"refused {kind} command" and evs[0].detail
    assert sim.refused == n0 + 1
    applied = sim.pop_applied()
    assert applied[0].accepted is False and applied[0].detail
    sim.step(2)
    assert sim.t == pytest.approx(t0 + 0.002) and np.all(np.isfinite(sim.data.qpos))
    if kind == "estop":  # fail-safe: an unreadable e-stop command engages it
        assert sim.mode == "estop" and [a.kind for a in applied] == ["estop", "estop"] and applied[1].accepted
        sim.apply(bus.EstopCmd(action="clear"))
        sim.pop_events()
        sim.pop_applied()
    else:
        assert len(evs) == 1 and len(applied) == 1 and sim.mode == "stand"


def test_too_many_keypoints_and_too_many_bytes_are_refused(sim):
    assert not sim.submit("keypoints", kp_bytes(base=[K(t=1.0 + i) for i in range(1001)]))
    assert "more than the limit of 1000" in sim.pop_events()[0].detail
    assert not sim.submit("keypoints", b"[" + b"1," * 600_000 + b"1]")
    assert "larger than the limit" in sim.pop_events()[0].detail


def test_valid_commands_are_accepted_and_logged(sim):
    assert sim.submit("keypoints", kp_bytes(base=[K(t=0.5, pos=(0.0, 0.0, 0.36))], id="abc"))
    ev = sim.pop_events()
    assert ev[0].what == "plan accepted" and "[id abc]" in ev[0].detail
    assert sim.mode == "track" and sim.plan is not None and sim.plan.source_id == "abc"
    assert sim.plan.base[0].t == pytest.approx(0.5)  # absolute sim time
    assert len(sim.plan.base_path) == len(sim.plan.times) == len(sim.plan.gripper_path)
    assert sim.plan.base_path[-1].position == pytest.approx([0.0, 0.0, 0.36])
    assert sim.submit("gripper", b'{"action": "close"}')
    a = sim.pop_applied()
    assert [x.kind for x in a] == ["keypoints", "gripper"] and all(x.accepted for x in a)
    sim.step(600)
    assert sim.mode == "stand"


def test_controller_command_sets_the_gait_and_the_gripper_integral_and_is_logged():
    """cmd/controller reaches the whole-body controller's gait scheduler and gripper task; a field left out keeps
    its value; the joint-hold controller (no gait, no gripper task) refuses it and nothing changes."""
    s = Simulation()
    c = s.controller
    assert c.gait.force_gait is None and c.gait.square_up
    assert not c.gait.phase_slip
    assert s.submit("controller", b'{"gait": "stand", "square_up": false, "phase_slip": true}')
    assert c.gait.force_gait == "stand" and not c.gait.square_up and c.gait.phase_slip
    assert s.submit("controller", b'{"gripper_integral_limit": 30}')
    assert c.tasks["gripper"].integral_limit == 30.0
    assert c.gait.force_gait == "stand" and not c.gait.square_up and c.gait.phase_slip  # untouched
    assert s.submit("controller", b'{"gait": "auto"}')
    assert c.gait.force_gait is None
    assert "gait auto" in s.pop_events()[-1].detail
    assert [a.kind for a in s.pop_applied()] == ["controller"] * 3
    hold = Simulation(controller=JointHoldController())
    assert not hold.submit("controller", b'{"gait": "trot"}')
    assert "has no gait scheduler" in hold.pop_events()[-1].detail
    assert not hold.submit("controller", b'{"gripper_integral_limit": 10}')
    assert "no gripper position integral" in hold.pop_events()[-1].detail


# ---- e-stop -----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("offset", [0, 1])
def test_estop_damps_within_one_control_tick_and_blocks_motion(sim, offset):
    sim.step(100 + offset)  # the command may arrive at any physics step, not only at a control tick
    assert sim.submit("estop", b'{"action": "engage", "source": "test"}')
    assert sim.mode == "estop"
    # the very next physics step already runs on damping torques, tau = -kd qdot
    expected = damping_of(sim)
    sim.step(1)
    assert np.allclose(sim.data.ctrl, expected)
    for _ in range(10):
        expected = damping_of(sim)
        sim.step(1)
        assert np.allclose(sim.data.ctrl, expected)
    assert not sim.submit("keypoints", kp_bytes(base=[K()]))
    assert "e-stop engaged" in sim.pop_events()[-1].detail
    assert not sim.submit("gripper", b'{"action": "open"}')
    assert sim.submit("estop", b'{"action": "clear"}')
    assert sim.mode == "stand"
    assert sim.submit("keypoints", kp_bytes(base=[K(t=0.5, pos=(0, 0, 0.37))]))


# ---- controller failure ---------------------------------------------------------------------------------------


class _Failing(JointHoldController):
    def __init__(self, how: str) -> None:
        super().__init__()
        self.how = how
        self.armed = False

    def compute(self, t, qpos, qvel):
        tau, status = super().compute(t, qpos, qvel)
        if self.armed:
            if self.how == "raise":
                raise RuntimeError("QP infeasible")
            if self.how == "nan":
                tau = tau * np.nan
            if self.how == "not ok":
                status.ok = False
                status.message = "max iterations"
        return tau, status


@pytest.mark.parametrize("how,text", [("raise", "QP infeasible"), ("nan", "non-finite"), ("not ok", "not ok")])
def test_controller_failure_gives_damping_and_an_error_event_never_an_exception(how, text):
    sim = Simulation(controller=_Failing(how))
    sim.step(50)
    sim.controller.armed = True
    sim.step(20)  # no exception comes out
    assert sim.mode == "damping"
    errs = [e for e in sim.pop_events() if e.level == "error"]
    assert len(errs) == 1 and "damping" in errs[0].what and text in errs[0].detail
    expected = damping_of(sim)
    sim.step(1)
    assert np.allclose(sim.data.ctrl, expected)
    assert not sim.submit("keypoints", kp_bytes(base=[K()]))
    sim.controller.armed = False
    assert sim.submit("estop", b'{"action": "clear"}')
    sim.step(10)
    assert sim.mode == "stand"


def test_one_failed_tick_is_tolerated():
    sim = Simulation(controller=_Failing("not ok"))
    sim.controller.armed = True
    sim.step(2 * (sim.max_failed_ticks - 1))
    assert sim.mode == "stand"
    sim.step(2)
    assert sim.mode == "damping"


# ---- replanning and holds (real planner) ---------------------------------------------------------------------------


def test_replan_mid_motion_has_no_jump_in_pose_or_velocity(sim):
    assert sim.submit("keypoints", kp_bytes(base=[K(t=1.0, pos=(0.1, 0.0, 0.38))]))
    sim.step(400)
    old = sim.base_traj
    X0, V0, _ = old.sample(sim.t)
    assert np.linalg.norm(V0[:3]) > 0.05  # moving
    assert sim.submit("keypoints", kp_bytes(base=[K(t=1.0, pos=(0.0, 0.05, 0.36))], mode="smooth"))
    X1, V1, _ = sim.base_traj.sample(sim.t)
    assert np.allclose(X1, X0, atol=1e-12) and np.allclose(V1, V0, atol=1e-9)
    X2, V2, _ = sim.base_traj.sample(sim.t + 1e-4)
    assert np.linalg.norm(X2[:3, 3] - X1[:3, 3]) < 1e-4


def test_empty_gripper_list_holds_the_gripper_relative_to_the_base(sim):
    assert sim.submit("keypoints", kp_bytes(base=[K(t=1.0, pos=(0.1, 0.0, 0.38))]))
    assert sim.gripper_in_base and isinstance(sim.gripper_traj, HoldTrajectory)
    Xb0 = sim.base_traj.sample(sim.t)[0]
    Xrel = sim.gripper_traj.sample(0.0)[0]
    assert np.allclose(Xb0 @ Xrel, sim.gripper_matrix(), atol=1e-9)
    gp = sim.plan.gripper_path
    assert gp[-1].position[0] - gp[0].position[0] == pytest.approx(0.1, abs=1e-9)  # carried by the base


def test_gripper_keypoints_are_world_poses(sim):
    g = sim.gripper_matrix()
    target = (g[:3, 3] + [0.05, 0.0, 0.02]).tolist()
    assert sim.submit("keypoints", kp_bytes(gripper=[{"t": 0.5, "position": target, "quaternion": [1, 0, 0, 0]}]))
    assert not sim.gripper_in_base
    X = sim.gripper_traj.sample(sim.t + 0.5)[0]
    assert np.allclose(X[:3, 3], target) and np.allclose(X[:3, :3], np.eye(3))
    assert isinstance(sim.base_traj, HoldTrajectory)  # the base holds its world pose


def test_start_later_holds_until_start(sim):
    assert sim.submit("keypoints", kp_bytes(base=[K(t=0.5, pos=(0.0, 0.0, 0.34))], start=0.3))
    z0 = sim.base_traj.sample(0.0)[0][2, 3]
    assert sim.base_traj.sample(0.25)[0][2, 3] == pytest.approx(z0)
    assert sim.base_traj.sample(0.8)[0][2, 3] == pytest.approx(0.34)
    assert sim.plan_end == pytest.approx(0.8)


def test_start_later_during_a_motion_queues_the_keypoints_behind_it(sim):
    assert sim.submit("keypoints", kp_bytes(base=[K(t=2.0, pos=(0.3, 0.0, 0.38))]))
    sim.step(500)
    running = sim.base_traj
    now, start = sim.t, sim.t + 0.5
    assert sim.submit("keypoints", kp_bytes(base=[K(t=1.0, pos=(0.5, 0.0, 0.38))], start=start))
    traj = sim.base_traj
    t = np.linspace(now, start - 1e-6, 26)
    # the running motion goes on until the start (it does not turn back to the pose of the command's arrival)
    assert np.array_equal(traj.sample(t)[0], running.sample(t)[0])
    x = traj.sample(np.linspace(now, start + 1.0, 151))[0][:, 0, 3]
    assert np.all(np.diff(x) >= -1e-12) and x[-1] == pytest.approx(0.5)
    assert np.allclose(traj.sample(start)[1], running.sample(start)[1], atol=1e-12)  # no velocity jump
    assert sim.plan_end == pytest.approx(start + 1.0)
    sim.step(400)  # a command that arrives before the start replaces the queued keypoints
    assert sim.submit("keypoints", kp_bytes(base=[K(t=0.5, pos=(0.1, 0.0, 0.38))]))
    assert sim.base_traj.sample(sim.t + 0.5)[0][0, 3] == pytest.approx(0.1)


def test_a_later_command_for_one_body_leaves_the_others_running_plan_alone(sim):
    """A gripper-only command with a later start queues the gripper's keypoints; the base's running plan goes
    on (an empty list holds a body only with start "now"), and likewise the other way round."""
    assert sim.submit("keypoints", kp_bytes(base=[K(t=2.0, pos=(0.3, 0.0, 0.38))]))
    sim.step(400)
    running = sim.base_traj
    X = sim.gripper_matrix()
    g = {"t": 1.0, "position": [X[0, 3] + 0.03, X[1, 3], X[2, 3]],
         "quaternion": bus.pose_from_matrix(X).quaternion}
    t_sent = sim.t
    assert sim.submit("keypoints", json.dumps({"gripper": [g], "start": t_sent + 0.5}))
    t = np.linspace(sim.t, 3.0, 40)
    assert sim.base_traj is running and np.array_equal(sim.base_traj.sample(t)[0], running.sample(t)[0])
    # the plan ends with the later of the two: the base's running plan, or the queued gripper's 0.5 + 1.0 s
    assert sim.plan_end == pytest.approx(max(running.t_end, t_sent + 1.5), abs=1e-9)
    assert running.t_end > t_sent + 1.5  # (here the base's: the check above is not the gripper's alone)
    gripper = sim.gripper_traj
    assert sim.submit("keypoints", kp_bytes(base=[K(t=1.0, pos=(0.35, 0.0, 0.38))], start=sim.t + 0.2))
    assert sim.gripper_traj is gripper  # the queued gripper plan stays too
    assert sim.submit("keypoints", b'{"base": [], "gripper": []}')  # start now: both hold
    assert isinstance(sim.base_traj, HoldTrajectory) and isinstance(sim.gripper_traj, HoldTrajectory)


def test_an_unreadable_estop_command_engages_the_estop(sim):
    """cmd/estop fails safe: a payload the sim cannot read is refused and engages; extra fields are taken."""
    assert not sim.submit("estop", b"stop!!")
    assert sim.estop and sim.mode == "estop"
    assert any(e.what == "refused estop command" for e in sim.pop_events())
    assert sim.submit("estop", b'{"action": "clear"}') and not sim.estop
    assert sim.submit("estop", b'{"action": "engage", "reason": "a person in the doorway"}') and sim.estop


def test_a_gripper_plan_starts_with_the_twist_the_walking_base_gives_the_held_gripper():
    sim = Simulation()
    assert sim.submit("keypoints", kp_bytes(base=[K(t=3.0, pos=(0.4, 0.0, 0.38))]))
    assert sim.gripper_in_base
    sim.step(400)
    carried = sim.controller.gripper_target(sim.t)
    assert np.abs(carried[1][:3]).max() > 0.02  # the base carries the gripper forward
    g = sim.gripper_matrix()
    grip = [{"t": 1.0, "position": (g[:3, 3] + [0.2, 0.0, 0.05]).tolist(),
             "quaternion": bus.pose_from_matrix(g).quaternion}]
    base_on = [K(t=2.6 - sim.t, pos=(0.4, 0.0, 0.38))]  # the base walks on: replanned, its twist kept
    assert sim.submit("keypoints", kp_bytes(base=base_on, gripper=grip))
    assert not sim.gripper_in_base
    X, V, _ = sim.gripper_traj.sample(sim.t)
    assert np.allclose(X, carried[0], atol=1e-12) and np.allclose(V, carried[1], atol=1e-12)
    # without base keypoints the base holds its pose at once, and the gripper starts from rest with it
    sim2 = Simulation()
    assert sim2.submit("keypoints", kp_bytes(base=[K(t=3.0, pos=(0.4, 0.0, 0.38))]))
    sim2.step(400)
    assert sim2.submit("keypoints", kp_bytes(gripper=grip))
    assert not sim2.gripper_traj.sample(sim2.t)[1].any()
    # with a later start the gripper rides on the base's plan until then, from the pose it has now
    sim3 = Simulation(controller=JointHoldController())
    assert sim3.submit("keypoints", kp_bytes(base=[K(t=3.0, pos=(0.4, 0.0, 0.38))]))
    sim3.step(400)
    X_now = sim3._reference("gripper")
    start = sim3.t + 0.5
    assert sim3.submit("keypoints", kp_bytes(base=[K(t=2.0, pos=(0.6, 0.0, 0.38))], gripper=grip, start=start))
    B = sim3.base_traj
    carry = np.linalg.inv(B.sample(sim3.t)[0]) @ X_now
    assert np.allclose(sim3.gripper_traj.sample(sim3.t)[0], X_now, atol=1e-12)
    assert np.allclose(sim3.gripper_traj.sample(start)[0], B.sample(start)[0] @ carry, atol=1e-12)


def test_later_starts_queue_flat_and_at_most_max_queued(sim):
    assert sim.submit("keypoints", kp_bytes(base=[K(t=100.0, pos=(0.3, 0.0, 0.38))]))
    for i in range(MAX_QUEUED):
        assert sim.submit("keypoints", kp_bytes(base=[K(t=1.0, pos=(0.3, 0.01 * i, 0.38))], start=50.0 + i))
    assert len(sim.base_traj.parts) == MAX_QUEUED + 1 and sim.base_traj.switches == [50.0 + i for i in range(MAX_QUEUED)]
    assert not sim.submit("keypoints", kp_bytes(base=[K(t=1.0, pos=(0.3, 0.0, 0.38))], start=90.0))
    assert "queued" in sim.pop_events()[-1].detail
    # a later start at or before queued ones replaces them
    assert sim.submit("keypoints", kp_bytes(base=[K(t=1.0, pos=(0.2, 0.0, 0.38))], start=60.0))
    assert sim.base_traj.switches == [50.0 + i for i in range(10)] + [60.0]
    assert sim.base_traj.sample(61.0)[0][0, 3] == pytest.approx(0.2)


@pytest.mark.parametrize("hold", [True, False])
def test_operator_loss_during_execution_holds_the_reference_pose(hold):
    sim = Simulation(controller=JointHoldController(), hold_on_operator_loss=hold)
    assert sim.submit("keypoints", kp_bytes(base=[K(t=2.0, pos=(0.2, 0.0, 0.38))]))
    sim.step(500)
    ref = sim.base_traj.sample(sim.t)[0]
    sim.operator_lost("ui-1")
    if not hold:
        assert sim.mode == "track"
        return
    assert sim.mode == "hold"
    sim.step(300)
    for t in (sim.t, sim.t + 5.0):
        assert np.allclose(sim.base_traj.sample(t)[0], ref, atol=1e-12)
    assert any("holding" in e.what for e in sim.pop_events())
    assert sim.submit("keypoints", kp_bytes(base=[K(t=0.5, pos=(0.0, 0.0, 0.38))]))
    assert sim.mode == "track"


def test_a_plan_holds_when_its_own_sender_leaves_not_another(sim):
    """A plan signed by its sender (KeypointsCmd.source) holds when that sender's token goes, a mission's
    included, and runs on when someone else (a passive viewer) leaves."""
    cmd = json.loads(kp_bytes(base=[K(t=2.0, pos=(0.2, 0.0, 0.38))]))
    assert sim.submit("keypoints", json.dumps({**cmd, "source": "mission/squat-1"}))
    sim.step(200)
    assert not sim.operator_lost("viewer-7") and sim.mode == "track"  # another operator left: nothing
    assert not sim.operator_lost("squat-2", "mission") and sim.mode == "track"
    assert sim.operator_lost("squat-1", "mission") and sim.mode == "hold"
    assert any(e.what == "mission lost: holding" for e in sim.pop_events())
    assert sim.submit("keypoints", json.dumps(cmd))  # no sender named: any operator's leaving holds it
    sim.step(100)
    assert not sim.operator_lost("squat-1", "mission") and sim.mode == "track"
    assert sim.operator_lost("viewer-7") and sim.mode == "hold"


def test_operator_loss_when_idle_only_warns(sim):
    sim.operator_lost("ui-1")
    assert sim.mode == "stand"
    assert sim.pop_events()[-1].level == "warning"


# ---- determinism -------------------------------------------------------------------------------------------------


def _scripted(sim: Simulation) -> np.ndarray:
    sim.step(20)
    sim.submit("keypoints", kp_bytes(base=[K(t=0.1, pos=(0.0, 0.0, 0.37))]))
    sim.step(40)
    sim.submit("gripper", b'{"action": "close"}')
    sim.step(40)
    return sim.get_full_state()


def test_same_commands_at_the_same_steps_are_bit_identical_with_the_real_controller():
    a = _scripted(Simulation())
    b = _scripted(Simulation())
    assert np.array_equal(a, b)


def test_full_state_branching_is_bit_exact(sim):
    sim.submit("keypoints", kp_bytes(base=[K(t=0.3, pos=(0.0, 0.0, 0.36))]))
    sim.step(100)
    saved = sim.get_full_state()
    sim.step(200)
    a = sim.get_full_state()
    sim.set_full_state(saved, reset_controller=False)
    assert sim.steps == 100
    sim.step(200)
    assert np.array_equal(sim.get_full_state(), a)
    with pytest.raises(ValueError, match="numbers"):
        sim.set_full_state(saved[:-1])


def test_full_state_includes_the_latch():
    sim = Simulation(controller=JointHoldController())
    s0 = sim.get_full_state()
    sim.data.eq_active[sim.model.equality("door_latch").id] = 0
    sim.set_full_state(s0)
    assert models.latch_engaged(sim.model, sim.data)


# ---- the real whole-body controller --------------------------------------------------------------------------------


def test_base_keypoints_are_tracked_by_the_whole_body_controller():
    sim = Simulation()
    p = sim.state().base.position
    assert sim.submit("keypoints", kp_bytes(base=[K(t=0.3, pos=(p[0], p[1], p[2] - 0.03))]))
    sim.step(400)
    s = sim.state()
    assert s.mode == "stand" and s.controller.ok
    assert s.base.position[2] == pytest.approx(p[2] - 0.03, abs=0.005)
    assert s.controller.solve_ms > 0 and len(s.controller.level_costs) >= 3


# ================================================================================================ SimNode on the bus


@contextlib.contextmanager
def running_node(robot: str = "aliengo", fast: bool = False, connect: list[str] | None = None, **kw):
    ep = bus.free_endpoint()
    session = bus.open_session(listen=[ep], connect=connect)
    sim = Simulation(controller=kw.pop("controller", None) or JointHoldController(), robot_name=robot,
                     hold_on_operator_loss=kw.pop("hold", True))
    node = SimNode(sim, session, robot, fast=fast, **kw)
    th = threading.Thread(target=lambda: asyncio.run(node.run()), daemon=True)
    th.start()
    try:
        yield node, ep
    finally:
        node.stop()
        th.join(10)
        session.close()
    assert not th.is_alive()


def test_node_answers_queries_and_publishes_state_at_100_hz():
    with running_node(fast=True) as (node, ep), Client(connect=[ep], role=None) as c:
        status = c.wait_for_sim()
        assert status.robot == "aliengo" and status.control_hz == 500.0 and status.state_hz == 100.0
        model = c.model()
        assert model.bodies == node.sim.describe().bodies
        ts: list[float] = []  # every state's sim time, as the subscriber gets them
        sub = c.session.declare_subscriber(bus.key_state(), lambda smp: ts.append(
            bus.decode(smp.payload.to_bytes(), bus.State).t))
        try:
            deadline = time.monotonic() + 60  # a hang guard, not a speed target
            while len(ts) < 100 and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            sub.undeclare()
        got = list(ts)
        steps = np.round(np.diff(got) / 0.01, 6)
        assert len(got) >= 100 and np.all(steps == np.round(steps)) and np.all(steps >= 1)
        # one state every 10 ms of sim time: a node publishing at 50 Hz, or dropping a state in twenty, fails
        assert len(got) - 1 >= 0.95 * round((got[-1] - got[0]) / 0.01)


BUS_CORPUS = [
    ("keypoints", b"not json"), ("keypoints", b"\xff\xfe"), ("keypoints", b"[1, 2]"),
    ("keypoints", kp_bytes(base="x")), ("keypoints", kp_bytes(bse=[])), ("keypoints", kp_bytes(mode="spline")),
    ("keypoints", b'{"base": [{"t": 1e999, "position": [0, 0, 0.4], "quaternion": [1, 0, 0, 0]}]}'),
    ("keypoints", kp_bytes(base=[K(q=(0, 0, 0, 0))])), ("keypoints", kp_bytes(base=[K(t=-1.0)])),
    ("keypoints", kp_bytes(base=[K(t=2.0), K(t=1.0)])), ("keypoints", kp_bytes(base=[K(pos=(0, 0, 0.9))])),
    ("keypoints", kp_bytes(base=[K(pos=(150.0, 0, 0.4))])), ("keypoints", kp_bytes(gripper=[K(pos=(1.5, 0, 0.4))])),
    ("keypoints", kp_bytes(base=[K(t=i + 1.0) for i in range(1001)])),
    ("gripper", b'{"action": "width"}'), ("gripper", b'{"action": "squeeze"}'),
    ("sim", b'{"action": "step", "n": 0}'), ("sim", b'{"action": "fly"}'), ("estop", b'{"action": "maybe"}'),
    ("estop", b""),
]


def test_malformed_commands_over_the_bus_are_refused_and_the_sim_keeps_stepping():
    corpus = BUS_CORPUS
    with running_node() as (node, ep), Client(connect=[ep], role=None) as c:
        c.wait_for_sim()
        t0 = c.wait_state().t
        since = c.event_count
        for kind, payload in corpus:
            c.publish_raw(kind, payload)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            errs = [e for e in c.events("error") if e.what.startswith("refused")]
            if len(errs) >= len(corpus):
                break
            time.sleep(0.05)
        assert len(errs) == len(corpus) and all(e.detail for e in errs)
        assert c.status().refused_commands == len(corpus)
        # it keeps stepping; the unreadable e-stop commands (the corpus's last) engaged the e-stop, fail-safe
        assert c.wait_state().t > t0 and c.state.mode == "estop"
        del since


def test_estop_over_the_bus_and_sim_commands():
    with running_node() as (node, ep), Client(connect=[ep], role=None) as c:
        c.wait_for_sim()
        c.estop()
        s = c.wait_until("mode == 'estop'", timeout=5)
        assert s.estop
        since = c.event_count
        c.send_keypoints(base=[(0.5, [0.0, 0.0, 0.37], [1, 0, 0, 0])])
        ev = c.wait_event(lambda e: e.level == "error", since=since)
        assert "e-stop" in ev.detail
        c.estop(clear=True)
        c.wait_until("mode == 'stand'", timeout=5)
        # pause, step exactly 10 physics steps, resume
        c.sim("pause")
        c.wait_until("paused", timeout=5)
        time.sleep(0.1)
        t_paused = c.status().t
        c.sim("step", n=10)
        deadline = time.monotonic() + 5
        while c.status().t < t_paused + 0.0099 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert c.status().t == pytest.approx(t_paused + 0.010, abs=1e-9)
        c.sim("resume")
        c.wait_until(lambda s: s.t > t_paused + 0.1, timeout=5)


def test_operator_liveliness_loss_during_execution_holds():
    with running_node() as (node, ep), Client(connect=[ep], role=None) as watcher:
        watcher.wait_for_sim()
        op = Client(connect=[ep], role="operator", name="ui-test")
        deadline = time.monotonic() + 5
        while "ui-test" not in watcher.status().operators and time.monotonic() < deadline:
            time.sleep(0.05)
        op.send_keypoints(base=[(3.0, [0.2, 0.0, 0.38], [1, 0, 0, 0])])
        watcher.wait_until("mode == 'track'", timeout=5)
        op.close()  # its liveliness token goes away
        s = watcher.wait_until("mode == 'hold'", timeout=5)
        # the plan is dropped and the reference is a hold at the reference pose reached, not the plan's end
        sim = node.sim
        assert sim.plan is None and sim.holding and s.t < 3.0
        held = sim.base_traj.sample(s.t + 1.0)[0][:3, 3]
        assert np.allclose(held, sim.base_traj.sample(s.t + 5.0)[0][:3, 3]) and held[0] < 0.2 - 1e-3
        ev = watcher.wait_event(lambda e: "operator lost" in e.what, since=0)
        assert "ui-test" in ev.detail


def test_a_mission_clients_plan_holds_when_the_mission_goes_and_not_when_a_viewer_does():
    with running_node() as (node, ep), Client(connect=[ep], role=None) as watcher, \
            Client(connect=[ep], role="operator", name="viewer") as viewer, \
            Client(connect=[ep], role="mission", name="m-test") as mission:
        watcher.wait_for_sim()
        deadline = time.monotonic() + 5
        while "viewer" not in watcher.status().operators and time.monotonic() < deadline:
            time.sleep(0.05)
        sent = mission.send_keypoints(base=[(3.0, [0.2, 0.0, 0.38], [1, 0, 0, 0])])
        assert sent.source == "mission/m-test"  # signed by the client
        watcher.wait_until("mode == 'track'", timeout=5)
        viewer.close()
        watcher.wait_event(lambda e: e.what == "operator lost", since=0)
        assert node.sim.mode == "track"  # a viewer leaving does not stop the mission's plan
        mission.close()
        watcher.wait_until("mode == 'hold'", timeout=5)
        assert watcher.wait_event(lambda e: e.what == "mission lost: holding", since=0)


def test_two_sims_with_different_robot_names_do_not_cross_talk():
    with running_node(robot="alpha") as (na, ep_a), running_node(robot="beta", connect=[ep_a]) as (nb, ep_b):
        with Client("alpha", connect=[ep_a], role=None) as ca, Client("beta", connect=[ep_a], role=None) as cb:
            ca.wait_for_sim()
            cb.wait_for_sim()
            ca.estop()
            ca.publish_raw("keypoints", b"garbage")
            ca.wait_until("mode == 'estop'", timeout=5)
            time.sleep(0.3)
            assert cb.status().mode == "stand" and cb.status().refused_commands == 0
            assert ca.status().refused_commands == 1
            assert cb.wait_state().mode == "stand"
            assert all(e.source == "sim" for e in cb.events()) and not cb.events("error")
            assert nb.sim.mode == "stand" and na.sim.mode == "estop"


@pytest.fixture(scope="module")
def bus_node():
    with running_node() as (node, ep), Client(connect=[ep], role=None) as c:
        c.wait_for_sim()
        yield node, c


@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck))
@given(cmd=malformed)
def test_hypothesis_corpus_over_the_real_bus_is_refused_with_error_events(bus_node, cmd):
    node, c = bus_node
    kind, payload = cmd
    n0 = node.sim.refused
    st = c.wait_state()
    t0 = st.t
    since = c.event_count
    c.publish_raw(kind, payload_at(payload, st.base.position, st.gripper.position))
    ev = c.wait_event(lambda e: e.level == "error", since=since, timeout=5)
    assert ev.what == f"refused {kind} command" and ev.detail
    assert node.sim.refused == n0 + 1
    if kind == "estop":  # fail-safe: an unreadable e-stop command engages it; clear it for the next example
        assert c.wait_state().t > t0 and c.state.mode == "estop"
        c.estop(clear=True)
        deadline = time.monotonic() + 5
        while (c.state is None or c.state.mode == "estop") and time.monotonic() < deadline:
            time.sleep(0.02)
    assert c.wait_state().t > t0 and node.sim.mode == "stand"


def test_late_joiners_can_ask_for_the_plan_and_a_cleared_plan_is_published():
    with running_node() as (node, ep), Client(connect=[ep], role=None) as c:
        c.wait_for_sim()
        empty = bus.query_one(c.session, bus.key_q_plan(), bus.Plan)
        assert empty.base == [] and empty.duration == 0.0
        since = c.event_count
        c.send_keypoints(base=[(3.0, [0.0, 0.0, 0.37], [1, 0, 0, 0])], id="late")
        c.wait_event(lambda e: "[id late]" in e.detail, since=since, timeout=10)
        p = bus.query_one(c.session, bus.key_q_plan(), bus.Plan)
        assert p.source_id == "late" and len(p.base) == 1 and p.base_path, p
        deadline = time.monotonic() + 10
        while (c.plan is None or c.plan.source_id != "late") and time.monotonic() < deadline:
            time.sleep(0.02)
        assert c.plan is not None and c.plan.source_id == "late", c.plan
        c.estop()
        c.estop(clear=True)  # clearing replaces the plan by a hold: an empty plan is published
        deadline = time.monotonic() + 10
        while (c.plan is None or c.plan.base) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert c.plan.base == [] and c.plan.duration == 0.0, c.plan


def test_a_fault_inside_the_loop_never_escapes_it():
    with running_node() as (node, ep), Client(connect=[ep], role=None) as c:
        c.wait_for_sim()
        orig = node.sim.state
        calls = {"n": 0}

        def flaky(*a, **k):
            calls["n"] += 1
            if calls["n"] == 3:
                raise RuntimeError("state broke")
            return orig(*a, **k)

        node.sim.state = flaky
        ev = c.wait_event(lambda e: e.what == "sim loop error", since=0, timeout=5)
        assert "state broke" in ev.detail
        t = c.wait_state().t
        assert c.wait_until(lambda s: s.t > t + 0.05, timeout=5).mode == "damping"


def test_the_client_docstring_example_runs_against_a_sim(capsys):
    import re

    import server.client as client_mod

    doc = client_mod.__doc__
    lines = []
    for line in doc.split("::", 1)[1].splitlines()[1:]:
        if line.strip() and not line.startswith("    "):
            break
        lines.append(line[4:])
    code = "\n".join(lines)
    assert "send_keypoints" in code and "wait_until" in code and "estop" in code
    with running_node(speed=4.0) as (node, ep):
        exec(compile(code.replace("tcp/127.0.0.1:7447", ep), "client-example", "exec"), {})
    out = capsys.readouterr().out
    t = float(out.split()[0])
    assert t > 2.5
    assert node.sim.mode == "stand" and node.sim.plan_id == 1
    assert re.search(r"\[.*\]", out)


# ================================================================================================ resets, listeners


def _reach(sim: Simulation, dx: float, dz: float, dt: float) -> bus.KeypointsCmd:
    """Move the gripper by (dx, 0, dz) in the world in ``dt`` seconds, keeping its orientation."""
    X = sim.gripper_matrix()
    q = bus.pose_from_matrix(X).quaternion
    return bus.KeypointsCmd(gripper=[bus.Keypoint(t=dt, position=[X[0, 3] + dx, X[1, 3], X[2, 3] + dz], quaternion=q)])


def test_a_reset_behaves_bit_for_bit_like_a_fresh_simulation_with_the_real_controller():
    """120 ms of a reach, a reset, then 30 ms of another plan == the same 30 ms on a new Simulation (the
    controller's integrators, hot start and gait must not survive the reset)."""
    a = Simulation()
    a.apply(_reach(a, 0.05, 0.05, 0.2))
    a.step(120)
    old = a.controller
    a.apply(bus.SimCmd(action="reset"))
    assert a.mode == "stand" and a.plan is None and not np.any(a.tau)
    a.apply(_reach(a, -0.04, 0.03, 0.2))
    a.step(30)
    b = Simulation()
    b.apply(_reach(b, -0.04, 0.03, 0.2))
    b.step(30)
    assert np.array_equal(a.get_full_state(), b.get_full_state())
    assert np.array_equal(a.tau, b.tau)
    assert a.plan_id == b.plan_id + 1  # counters outlive the reset
    assert a.controller is not old and a.resets == 1  # rebuilt from the pristine copy


def test_a_reset_is_applied_and_recorded_at_the_time_before_it(sim):
    sim.submit("gripper", b'{"action": "close"}')
    sim.step(125)
    before = sim.t
    sim.pop_applied()
    sim.apply(bus.SimCmd(action="reset"))
    (a,) = sim.pop_applied()
    assert a.kind == "sim" and a.accepted and json.loads(bytes(a.cmd))["action"] == "reset"
    assert a.t == before and before == pytest.approx(0.125, abs=1e-12)
    assert sim.t == 0.0 and sim.steps == 0 and sim.command_log == []  # the log starts again after a reset
    assert sim.gripper_width == GRIPPER_OPEN_WIDTH and sim.mode == "stand"


def test_listeners_see_events_and_applied_commands_as_they_happen(sim):
    seen: list = []
    remove = sim.add_listener(on_event=lambda e: seen.append(("event", e.what, sim.steps)),
                              on_applied=lambda a: seen.append(("applied", a.kind, a.accepted, sim.steps)))
    sim.add_listener(on_applied=lambda a: 1 / 0)  # a broken listener breaks nothing
    sim.step(3)
    assert sim.submit("keypoints", kp_bytes(base=[K(t=0.5, pos=(0.0, 0.0, 0.37))]))
    assert not sim.submit("gripper", b'{"action": "squeeze"}')
    assert seen == [("event", "plan accepted", 3), ("applied", "keypoints", True, 3),
                    ("event", "refused gripper command", 3), ("applied", "gripper", False, 3)]
    # listeners take nothing from the queues
    assert [a.kind for a in sim.pop_applied()] == ["keypoints", "gripper"] and len(sim.pop_events()) == 2
    remove()
    remove()  # twice is harmless
    sim.submit("gripper", b'{"action": "close"}')
    assert len(seen) == 4
    with pytest.raises(ValueError, match="on_event"):
        sim.add_listener()


class _Pub:
    """A publisher of :class:`_FakeSession`: logs (key, payload, physics step at the put)."""

    def __init__(self, key, log, node_box):
        self.key, self.log, self.box = key, log, node_box

    def put(self, payload):
        self.log.append((self.key, bytes(payload), self.box[0].sim.steps))

    def undeclare(self):
        pass


class _FakeSession:
    """Just enough of a zenoh.Session for SimNode: publishers that log what is put, inert subscribers."""

    class _Handle:
        def undeclare(self):
            pass

    def __init__(self):
        self.log: list[tuple[str, bytes, int]] = []
        self.box: list = [None]

    def declare_publisher(self, key, **kw):
        return _Pub(key, self.log, self.box)

    def declare_subscriber(self, *a, **kw):
        return self._Handle()

    def declare_queryable(self, *a, **kw):
        return self._Handle()

    def liveliness(self):
        return self

    def declare_token(self, *a, **kw):
        return self._Handle()


def test_node_publishes_in_causal_order_and_states_resume_at_once_after_a_reset():
    """With the node's own loop: a command's applied record and events go out before the next physics step;
    a reset's applied record carries the time before the reset and is followed by the reset full state and
    the state at t = 0; states then come every 10 ms from 0 again (not only once the old step count is
    passed)."""
    z = _FakeSession()
    sim = Simulation(controller=JointHoldController())
    plan = kp_bytes(base=[K(t=0.3, pos=(0.0, 0.0, 0.37))])
    node = SimNode(sim, z, fast=True)
    z.box[0] = node
    sent = {}

    def on_state(st):
        loop = asyncio.get_running_loop()
        if node.published_states == 9 and "reset" not in sent:  # t = 0.08: arrives before the next tick
            sent["reset"] = st.t
            loop.call_soon(node._on_command, bus.key_cmd_sim(), b'{"action": "reset"}')
        elif sent.get("reset") is not None and st.t == pytest.approx(0.03) and "plan" not in sent:
            sent["plan"] = st.t
            loop.call_soon(node._on_command, bus.key_cmd_keypoints(), plan)

    node.on_state = on_state
    asyncio.run(node.run(duration=0.1))
    log = [(k.rsplit("/", 1)[-1], json.loads(p), step) for k, p, step in z.log]
    i = next(j for j, (k, m, _) in enumerate(log) if k == "applied" and m["kind"] == "sim")
    k, reset, step = log[i]
    assert reset["t"] == sent["reset"] == pytest.approx(0.08)  # stamped with the time before the reset
    assert [m["t"] for k, m, _ in log[:i] if k == "state"][:3] == pytest.approx([0.0, 0.01, 0.02])
    after = [(k, m) for k, m, _ in log[i + 1:] if k != "events"]
    assert after[0][0] == "fullstate" and after[0][1]["reason"] == "reset" and after[0][1]["t"] == 0.0
    assert after[1][0] == "state" and after[1][1]["t"] == 0.0 and after[1][1]["source"] == "live"
    ts = [m["t"] for k, m in after if k == "state"]
    assert np.allclose(ts[:6], [0.0, 0.01, 0.02, 0.03, 0.04, 0.05])
    assert min(m["rtf"] for k, m in after if k == "state") >= 0.0  # measured afresh: sim time went back
    # the keypoints command: its applied record, event and plan go out at the step it was applied at
    j = next(j for j, (k, m, _) in enumerate(log) if k == "applied" and m["kind"] == "keypoints")
    applied_step = log[j][2]
    assert log[j][1]["t"] == pytest.approx(applied_step * sim.dt)
    assert any(k == "events" and m["what"] == "plan accepted" and s == applied_step for k, m, s in log)
    assert any(k == "plan" and m["base"] and s == applied_step for k, m, s in log[j:])
    prev_state = [m for k, m, s in log[:j] if k == "state"][-1]
    assert prev_state["t"] == pytest.approx(log[j][1]["t"])  # the state at the time of the command came first
    assert not sim._listeners  # removed when the node stopped
    n = sim.refused
    node._on_command(bus.key_cmd_playback(), b'{"action": "pause"}')  # for a player: not refused, ignored
    assert sim.refused == n and not sim.pop_events()


def test_the_node_runs_the_door_missions_world():
    """``quadmanip sim``'s simulation is the door mission's: the grasp weld (inactive until the closed fingers are
    around the lever) and the mission's controller options, so the browser's door preset runs as the mission."""
    from server import cli, door_mission, sim_node

    sim = sim_node.build_simulation(cli.build_parser().parse_args(["sim", "--headless"]))
    assert isinstance(sim, door_mission.DoorSimulation) and not sim.grasped
    assert sim.controller.config.stance_half_width == door_mission.STANCE_HALF_WIDTH  # the 0.9 m default doorway
    narrow = door_mission.DoorSimulation(models.DoorParams(width=0.8))
    assert narrow.controller.config.stance_half_width == door_mission.NARROW_STANCE_HALF_WIDTH
    assert sim.controller.config.touchdown_speed == door_mission.TOUCHDOWN_SPEED
    assert sim.data.qpos[:2] == pytest.approx([0.0, 0.0])  # the DESIGN start, 1 m in front of the door
    assert sim.door.distance == pytest.approx(1.0)


def test_sim_main_records_the_simulation_parameters(tmp_path):
    """``quadmanip sim --record`` (sim_node.main) writes the simulation entry that verify rebuilds from."""
    from server import cli, sim_node
    from server import playback as P

    out = str(tmp_path / "main.mcap")
    args = cli.build_parser().parse_args(["sim", "--headless", "--fast", "--duration", "0.2", "--controller",
                                          "joint-hold", "--listen", bus.free_endpoint(), "--record", out])
    assert sim_node.main(args) == 0
    r = P.Recording.load(out)
    meta = r.metadata["simulation"]
    assert meta["controller"] == "server.sim_node:JointHoldController"
    assert meta["class"] == "server.door_mission:DoorSimulation" and meta["start"] == [0.0, 0.0, 0.0]
    assert P.verify(r).ok
    assert meta["robot"] == json.loads(json.dumps({f: getattr(models.RobotParams(), f)
                                                   for f in meta["robot"]}, default=list))
    assert meta["door"]["width"] == models.DoorParams().width
    assert r.of("state") and r.model is not None


def test_a_fault_while_paused_does_not_stop_the_node_and_step_while_running_is_refused():
    """An exception in the paused branch (publishing the state) is reported as an error event and the node goes
    on answering; ``step N`` while running is a refusal (error event), not a silent no-op."""
    with running_node() as (node, ep), Client(connect=[ep], role=None) as c:
        c.wait_for_sim()
        c.wait_state()
        since = c.event_count
        c.publish_raw("sim", b'{"action": "step", "n": 5}')  # running: refused
        ev = c.wait_event(lambda e: e.level == "error" and "step N works while paused" in e.detail, since=since)
        assert ev.what == "refused sim command"
        c.publish_raw("sim", b'{"action": "pause"}')
        c.wait_until(lambda s: s.paused, timeout=5.0)
        real, broke = node.sim.state, []

        def state_once_broken(*a, **k):
            if not broke:
                broke.append(True)
                raise RuntimeError("state broke once")
            return real(*a, **k)

        node.sim.state = state_once_broken
        c.wait_event(lambda e: e.what == "sim loop error" and "state broke once" in e.detail, since=since)
        c.publish_raw("sim", b'{"action": "resume"}')
        t = c.wait_state().t
        assert c.wait_until(lambda s: s.t > t + 0.05 and not s.paused, timeout=10.0)
        assert c.status(timeout=5.0).robot == "aliengo"
