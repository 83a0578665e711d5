"""server.ui_node without a browser: the keypoint editor, the local planner preview against independent formulas,
the scene geometry, the help-page server, drag locks, and the node on a real bus next to a SimNode."""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import json
import math
import threading
import time

import msgspec
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server import bus
from server.sim_node import JointHoldController, SimNode, Simulation
from server.ui_node import (BODIES, STATIC_DIR, KeypointEditor, LateTicks, StaticFileServer, UiNode,
                            _door_plan_to_command,
                            body_meshes, geom_mesh)


def pose(xyz=(0.0, 0.0, 0.4), rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    X[:3, 3] = xyz
    return X


# ================================================================================================ editor


def test_add_insert_delete_and_times_are_running_sums_of_durations():
    e = KeypointEditor()
    a = e.add("gripper", pose((0.5, 0, 0.5)), duration=1.0)
    b = e.add("gripper", pose((0.6, 0, 0.5)), duration=3.0)
    assert e.times("gripper") == [1.0, 4.0]
    c = e.insert("gripper", 1, pose((0.55, 0, 0.5)))  # splits the 3 s segment in two halves
    assert [k.kid for k in e.points["gripper"]] == [a, c, b]
    assert e.times("gripper") == [1.0, 2.5, 4.0]
    e.delete(c)  # its segment's time goes to the next keypoint: the later times stay
    assert [k.kid for k in e.points["gripper"]] == [a, b] and e.times("gripper") == [1.0, 4.0]
    e.delete(b)  # the last: nothing after it to keep in time
    assert e.times("gripper") == [1.0]
    b = e.add("gripper", pose((0.6, 0, 0.5)), duration=3.0)
    assert e.points["base"] == []
    with pytest.raises(ValueError, match="no keypoint with id"):
        e.delete(c)
    with pytest.raises(ValueError, match="insert index 5 out of range"):
        e.insert("gripper", 5, pose())
    with pytest.raises(ValueError, match="unknown body 'arm'"):
        e.add("arm", pose())


def test_bad_segments_and_poses_are_refused_with_the_reason():
    e = KeypointEditor()
    kid = e.add("base", pose())
    with pytest.raises(ValueError, match="duration must be a positive"):
        e.set_segment(kid, duration=0.0)
    with pytest.raises(ValueError, match="duration must be a positive"):
        e.set_segment(kid, duration=float("nan"))
    with pytest.raises(ValueError, match="unknown interpolation mode 'spline'"):
        e.set_segment(kid, mode="spline")
    with pytest.raises(ValueError, match="unknown time scaling 'linear'"):
        e.set_segment(kid, scaling="linear")
    bad = pose()
    bad[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="not a rigid transform"):
        e.set_pose(kid, bad)
    with pytest.raises(ValueError, match="4x4"):
        e.add("base", np.eye(3))
    with pytest.raises(ValueError, match="up to 3600"):
        e.set_segment(kid, duration=1e5)  # the bus refuses plans that long; the preview would be unbounded
    assert e.points["base"][0].duration == 2.0 and e.points["base"][0].mode == "decoupled"
    nan = pose()
    nan[0, 3] = float("nan")
    e.add("base", pose((0.2, 0, 0.4)), duration=4.0)
    with pytest.raises(ValueError):
        e.insert("base", 1, nan)  # refused before the split segment is halved
    assert e.times("base") == [2.0, 6.0]


def test_long_plans_are_previewed_with_a_bounded_number_of_samples():
    e = KeypointEditor()
    e.add("base", pose((0.5, 0, 0.4)), duration=3000.0)
    pv = e.preview({"base": pose()})
    assert len(pv.times["base"]) <= 4001 and pv.times["base"][-1] == 3000.0


def test_drag_lock_refuses_other_operators_until_released():
    e = KeypointEditor()
    kid = e.add("gripper", pose((0.5, 0, 0.5)))
    assert e.lock(kid, "A")
    assert not e.lock(kid, "B")
    with pytest.raises(ValueError, match="being dragged by operator A"):
        e.set_pose(kid, pose((0.7, 0, 0.5)), operator="B")
    with pytest.raises(ValueError, match="being dragged by operator A"):
        e.delete(kid, operator="B")
    e.set_pose(kid, pose((0.6, 0, 0.5)), operator="A")
    assert e.points["gripper"][0].pose[0, 3] == 0.6
    e.unlock(kid, "B")  # not B's lock: no effect
    assert e.locks == {kid: "A"}
    assert e.release_all("A") == [kid] and e.locks == {}
    e.set_pose(kid, pose((0.7, 0, 0.5)), operator="B")
    assert e.points["gripper"][0].pose[0, 3] == 0.7
    # replacing the lists (Clear, Door preset, Load) is refused too while another operator drags one
    assert e.lock(kid, "A")
    with pytest.raises(ValueError, match="being dragged by operator A"):
        e.clear(operator="B")
    with pytest.raises(ValueError, match="being dragged by operator A"):
        e.load_json(e.to_json(), operator="B")
    with pytest.raises(ValueError, match="being dragged by operator A"):
        e.load_door_preset(operator="B")
    assert [k.kid for k in e.points["gripper"]] == [kid] and e.locks == {kid: "A"}
    e.clear("base", operator="B")  # the other body's list is free
    e.clear(operator="A")
    assert e.points["gripper"] == [] and e.locks == {}


def test_json_file_round_trip_is_a_keypoints_command():
    e = KeypointEditor()
    e.add("base", pose((0.2, 0.1, 0.38), (0, 0, 0.3)), duration=2.0, mode="screw", scaling="quintic")
    e.add("gripper", pose((0.6, 0.0, 0.6), (0.2, 0.1, 0.0)), duration=1.5)
    e.add("gripper", pose((0.7, 0.1, 0.6)), duration=0.5, mode="smooth")
    data = e.to_json()
    cmd = bus.parse_command("keypoints", data)  # what the sim would accept
    assert [k.t for k in cmd.gripper] == [1.5, 2.0] and cmd.base[0].mode == "screw"
    f = KeypointEditor()
    f.load_json(data)
    for b in BODIES:
        assert len(f.points[b]) == len(e.points[b])
        for k0, k1 in zip(e.points[b], f.points[b]):
            np.testing.assert_allclose(k1.pose, k0.pose, atol=1e-12)
            assert (k1.duration, k1.mode, k1.scaling) == pytest.approx((k0.duration, k0.mode, k0.scaling))


@pytest.mark.parametrize("data, reason", [
    (b"not json", "not valid JSON"),
    (b'{"gripper": [{"t": 1, "position": [0, 0], "quaternion": [1, 0, 0, 0]}]}', "wrong field"),
    (b'{"gripper": [{"t": 2, "position": [0.5, 0, 0.5], "quaternion": [1, 0, 0, 0]},'
     b' {"t": 1, "position": [0.5, 0, 0.5], "quaternion": [1, 0, 0, 0]}]}', "times must increase"),
    (b'{"base": [{"t": 1, "position": [0, 0, 0.4], "quaternion": [0, 0, 0, 0]}]}', "zero quaternion"),
])
def test_loading_a_bad_file_names_the_problem_and_keeps_the_keypoints(data, reason):
    e = KeypointEditor()
    e.add("base", pose())
    with pytest.raises(ValueError, match=reason):
        e.load_json(data)
    assert len(e.points["base"]) == 1


# ================================================================================================ preview maths


def _cubic(tau: float) -> float:
    return 3 * tau**2 - 2 * tau**3


def test_preview_decoupled_segment_matches_eq_2_with_cubic_scaling():
    """p(s) = p0 + s (p1 - p0), R(s) = R0 exp(log(R0^T R1) s), s = 3 tau^2 - 2 tau^3 (scipy as the oracle)."""
    X0 = pose((0.1, -0.2, 0.4), (0.1, 0.2, -0.3))
    X1 = pose((0.5, 0.3, 0.45), (-0.4, 0.5, 0.9))
    e = KeypointEditor()
    e.add("base", X1, duration=2.0)
    pv = e.preview({"base": X0}, dt=0.05)
    assert pv.duration == 2.0 and pv.times["base"][0] == 0.0 and pv.times["base"][-1] == 2.0
    R0, R1 = Rotation.from_matrix(X0[:3, :3]), Rotation.from_matrix(X1[:3, :3])
    rel = (R0.inv() * R1).as_rotvec()
    for t, X in zip(pv.times["base"], pv.poses["base"]):
        s = _cubic(t / 2.0)
        np.testing.assert_allclose(X[:3, 3], X0[:3, 3] + s * (X1[:3, 3] - X0[:3, 3]), atol=1e-9)
        np.testing.assert_allclose(X[:3, :3], (R0 * Rotation.from_rotvec(s * rel)).as_matrix(), atol=1e-9)


def test_preview_per_segment_modes_screw_leaves_the_straight_line():
    """Segment 1 decoupled (straight), segment 2 screw: X(s) = X0 exp(s log(X0^-1 X1)), checked with scipy expm."""
    from scipy.linalg import expm, logm

    X0 = pose((0.0, 0.0, 0.4))
    X1 = pose((0.3, 0.0, 0.4))
    X2 = pose((0.3, 0.4, 0.4), (0, 0, 1.2))
    e = KeypointEditor()
    e.add("base", X1, duration=1.0)
    e.add("base", X2, duration=2.0, mode="screw", scaling="quintic")
    pv = e.preview({"base": X0}, dt=0.05)
    ts, Xs = pv.times["base"], pv.poses["base"]
    L = np.real(logm(np.linalg.inv(X1) @ X2))
    off_line = 0.0
    for t, X in zip(ts, Xs):
        if t <= 1.0:
            assert abs(X[1, 3]) < 1e-12  # straight along x
        else:
            tau = (t - 1.0) / 2.0
            s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
            np.testing.assert_allclose(X, X1 @ expm(s * L), atol=1e-8)
            # distance of the origin from the chord X1 -> X2
            d = X[:2, 3] - X1[:2, 3]
            c = (X2[:2, 3] - X1[:2, 3]) / np.linalg.norm(X2[:2, 3] - X1[:2, 3])
            off_line = max(off_line, abs(d[0] * c[1] - d[1] * c[0]))
    assert off_line > 0.02  # the screw's origin does not move straight


def test_preview_without_keypoints_is_empty_and_door_preset_keeps_the_mission_times():
    from planner.door import door_plan
    from server.door_mission import MISSION_PLAN

    e = KeypointEditor()
    assert e.preview({"base": pose(), "gripper": pose((0.5, 0, 0.6))}).poses == {}
    plan = door_plan(**MISSION_PLAN)
    cmd = _door_plan_to_command(plan)
    np.testing.assert_allclose([k.t for k in cmd.base], plan.base.times[1:])
    np.testing.assert_allclose([k.t for k in cmd.gripper], plan.gripper.times[1:])
    assert [k.mode for k in cmd.base] == list(plan.base.modes)
    e.load_door_preset()
    np.testing.assert_allclose(e.times("gripper"), plan.gripper.times[1:], atol=1e-12)
    np.testing.assert_allclose(e.points["gripper"][-1].pose, plan.gripper.poses[-1], atol=1e-12)
    # a door whose latch and handle stop differ: the preset plans from its geometry, as the mission does
    import models

    hidden = models.DoorParams(width=0.95, unlatch_angle=0.78, handle_max=0.9)
    mission = door_plan(models.door_geometry(hidden), **MISSION_PLAN)
    e.load_door_preset(hidden)
    got = _door_plan_to_command(mission)
    np.testing.assert_allclose([k.position for k in e.to_command().gripper], [k.position for k in got.gripper],
                               atol=1e-9)
    assert door_plan(hidden, **MISSION_PLAN).handle_angle != mission.handle_angle  # it would have differed


# ================================================================================================ geometry


def _geom(type_, size, pos=(0, 0, 0), quat=(1, 0, 0, 0), rgba=(0.5, 0.5, 0.5, 1.0), body="b", name="g"):
    return bus.Geom(body=body, name=name, type=type_, size=list(size), pos=list(pos), quat=list(quat),
                    rgba=list(rgba))


def test_geom_meshes_have_mujoco_sizes_and_poses():
    box = geom_mesh(_geom("box", (0.1, 0.2, 0.3), pos=(1, 2, 3)))
    np.testing.assert_allclose(box.bounds, [[0.9, 1.8, 2.7], [1.1, 2.2, 3.3]], atol=1e-12)
    # capsule along z: radius 0.05, half-length 0.2 -> total 0.5 tall; rotated 90 deg about x -> along y
    q = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0]
    cap = geom_mesh(_geom("capsule", (0.05, 0.2), quat=q))
    ext = cap.bounds[1] - cap.bounds[0]
    assert ext[1] == pytest.approx(0.5, abs=1e-6) and ext[2] == pytest.approx(0.1, abs=1e-3)
    sph = geom_mesh(_geom("sphere", (0.03,)))
    assert np.max(np.linalg.norm(sph.vertices, axis=1)) == pytest.approx(0.03, rel=1e-6)
    cyl = geom_mesh(_geom("cylinder", (0.02, 0.1)))
    np.testing.assert_allclose(cyl.bounds[1] - cyl.bounds[0], [0.04, 0.04, 0.2], atol=1e-3)
    floor = geom_mesh(_geom("plane", (10, 10, 0.05)))
    np.testing.assert_allclose(floor.bounds, [[-3, -3, -0.01], [3, 3, 0]], atol=1e-12)
    assert geom_mesh(_geom("mesh", (1, 1, 1))) is None
    assert geom_mesh(_geom("box", (1, 1, 1), rgba=(1, 0, 0, 0))) is None


def test_body_meshes_batch_a_bodys_geoms_per_colour():
    model = bus.ModelDescription(robot="r", bodies=["a", "b"], joints=[], actuators=[], nq=0, nv=0, nu=0, geoms=[
        _geom("box", (0.1, 0.1, 0.1), body="a"),
        _geom("sphere", (0.1,), pos=(1, 0, 0), body="a"),
        _geom("box", (0.1, 0.1, 0.1), body="b", rgba=(1, 0, 0, 1)),
        _geom("box", (0.1, 0.1, 0.1), body="b", rgba=(0, 0, 1, 1)),
    ])
    m = body_meshes(model)
    assert len(m["a"]) == 1 and len(m["b"]) == 2
    rgb, alpha, mesh = m["a"][0]
    assert rgb == (128, 128, 128) and alpha == 1.0
    assert mesh.bounds[1][0] == pytest.approx(1.1, abs=1e-6)  # the sphere joined the box
    assert {c for c, _, _ in m["b"]} == {(255, 0, 0), (0, 0, 255)}


# ================================================================================================ help server


def _get(port: int, path: str, method: str = "GET") -> tuple[int, bytes]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    c.request(method, path)
    r = c.getresponse()
    out = r.status, r.read()
    c.close()
    return out


def test_static_server_serves_the_help_page_and_nothing_outside_it():
    srv = StaticFileServer(STATIC_DIR, "127.0.0.1", 0)
    port = srv.start()
    try:
        status, body = _get(port, "/help.html")
        assert status == 200 and b"E-STOP" in body and body == (STATIC_DIR / "help.html").read_bytes()
        assert _get(port, "/")[0] == 200
        assert _get(port, "/../pyproject.toml")[0] == 404
        assert _get(port, "/%2e%2e/pyproject.toml")[0] == 404
        assert _get(port, "/nope.html")[0] == 404
        assert _get(port, "/help.html", "POST")[0] == 405
    finally:
        srv.stop()


# ================================================================================================ node on the bus


def _sim_node(ep: str, sim: Simulation) -> tuple:
    """A sim node listening on ``ep``, running in a thread: (session, node, thread)."""
    s_sim = bus.open_session(listen=[ep])
    node = SimNode(sim, s_sim, "aliengo")
    th = threading.Thread(target=lambda: asyncio.run(node.run()), daemon=True)
    th.start()
    return s_sim, node, th


@contextlib.contextmanager
def sim_and_ui(sim: Simulation | None = None, ep: str | None = None):
    ep = ep or bus.free_endpoint()
    s_sim, node, th = _sim_node(ep, sim or Simulation(controller=JointHoldController()))
    s_ui = bus.open_session(listen=[bus.free_endpoint()], connect=[ep])
    ui = UiNode(s_ui, port=bus.free_port(), help_port=0).start()
    try:
        yield node, ui, s_ui
    finally:
        ui.stop()
        node.stop()
        th.join(10)
        s_ui.close()
        s_sim.close()


def wait(pred, timeout=10.0, what="condition"):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


class FakeHandle:
    """What a gizmo event's target offers: wxyz and position."""

    def __init__(self, X):
        from server.ui_node import matrix_wxyz_xyz

        self.wxyz, self.position = matrix_wxyz_xyz(X)


def test_node_draws_the_model_follows_the_state_and_sends_commands():
    with sim_and_ui() as (node, ui, s_ui):
        wait(lambda: ui.scene_ready.is_set() and ui._state is not None and ui._state_seq > 5, what="model, state")
        model = node.sim.describe()
        drawn = {g.body for g in model.geoms if g.type in ("box", "sphere", "capsule", "cylinder", "plane")}
        assert set(ui._body_handles) == drawn
        # body poses in the scene are the latest state's: with the node paused, the scene (redrawn at 30 Hz,
        # sending what moved more than POSE_EPS) shows the paused state (the e-stop below moves the robot)
        from server.ui_node import POSE_EPS

        trunk = model.bodies.index("trunk")
        s_ui.put(bus.key_cmd_sim(), b'{"action": "pause"}')
        wait(lambda: ui._state.paused, what="the paused state")
        time.sleep(0.3)
        st = ui._state
        bp = np.asarray(st.body_poses).reshape(-1, 7)
        np.testing.assert_allclose(ui._body_handles["trunk"].position, bp[trunk, :3], atol=POSE_EPS + 1e-7)
        # foot-force arrows start at the feet and are FORCE_SCALE m per newton of normal force, pointing up
        from server.ui_node import FORCE_SCALE

        feet = np.asarray([node.sim.data.geom_xpos[node.sim.model.geom(f"{f}_foot").id] for f in ("FL", "FR", "RL", "RR")])
        pts = ui._forces.points
        np.testing.assert_allclose(pts[:, 0], feet, atol=0.01)
        np.testing.assert_allclose(pts[:, 1, :2], pts[:, 0, :2], atol=1e-6)
        lengths = (pts[:, 1, 2] - pts[:, 0, 2]) / FORCE_SCALE
        total = sum(ui._state.foot_forces)
        assert total > 100.0  # the robot (~25 kg) stands on its feet
        np.testing.assert_allclose(lengths.sum(), total, rtol=0.1)
        s_ui.put(bus.key_cmd_sim(), b'{"action": "resume"}')  # the plots below need states again
        wait(lambda: not ui._state.paused, what="a running state")
        # plots: time increasing, door closed, feet carrying the weight, errors not negative
        wait(lambda: len(ui._plot) > 5, what="plot samples")
        ui._update_plots()
        t_feet = ui._plots["feet"].data
        assert np.all(np.diff(t_feet[0]) > 0) and len(t_feet) == 5
        # the latest samples (the first ones may fall in the start-up transient, feet still settling)
        np.testing.assert_allclose(np.sum(t_feet[1:], axis=0)[-3:], [sum(ui._state.foot_forces)] * 3, rtol=0.2)
        door = ui._plots["door"].data  # deg
        assert np.max(np.abs(door[1])) < 0.5 and np.max(np.abs(door[2])) < 3.0
        err = ui._plots["error"].data  # (t, gripper, base) in mm
        assert np.all(np.asarray(err[1:]) >= 0)
        rows = {r[0]: r for r in list(ui._plot)}  # the samples by time (more may have come since)
        for plot, unit, cols in ((err, 1e3, (2, 1)), (door, math.degrees(1.0), (3, 4))):  # m -> mm, rad -> deg
            same = [(i, rows[tk]) for i, tk in enumerate(plot[0]) if tk in rows]
            assert same
            for i, r in same:
                assert plot[1][i] == pytest.approx(unit * r[cols[0]]) and plot[2][i] == pytest.approx(unit * r[cols[1]])
        # the help page is up on its port
        assert _get(ui.help_port, "/help.html")[0] == 200

        plans: list[bus.Plan] = []
        sub = s_ui.declare_subscriber(bus.key_plan(), lambda s: plans.append(bus.decode(s.payload.to_bytes(), bus.Plan)))
        st = ui._state  # the latest: the plan starts from where the gripper is now
        g0 = bus.matrix_from_pose(st.gripper.position, st.gripper.quaternion)
        goal = g0.copy()
        goal[:3, 3] += [0.05, 0.0, 0.03]
        kid = ui.editor.add("gripper", goal, duration=1.0)
        # in the editor's list but not yet drawn: a drag waits for the gizmo, then says it never came
        with pytest.raises(ValueError, match=f"keypoint {kid}'s gizmo was not drawn within 0.1 s"):
            ui.inject_gizmo(kid, 1, "start", timeout=0.1)
        ui._sync_gizmos()
        assert ui.gizmo_name(kid) == f"/keypoints/gripper/k{kid}"
        with pytest.raises(ValueError, match=f"no keypoint with id {kid + 1}"):
            ui.inject_gizmo(kid + 1, 1, "start")
        pv = ui.replan()
        np.testing.assert_allclose(pv.poses["gripper"][-1], goal, atol=1e-9)
        np.testing.assert_allclose(pv.poses["gripper"][0][:3, 3], g0[:3, 3], atol=0.01)
        assert "base" not in pv.poses or len(pv.poses["base"]) == 0
        end = ui._edit_paths["gripper"].points[-1, 1]
        np.testing.assert_allclose(end, goal[:3, 3], atol=1e-6)
        cmd = ui.execute()
        plan = wait(lambda: next((p for p in plans if p.source_id == cmd.id), None), what="plan on the bus")
        assert len(plan.gripper) == 1 and plan.gripper[0].position == pytest.approx(list(goal[:3, 3]))
        wait(lambda: ui.active_plan_version > 0, what="the bus plan drawn")

        # drag locks through on_drag: operator 1 holds it, operator 2's move is undone
        h1 = FakeHandle(goal)
        ui.on_drag(kid, 1, "start", h1)
        assert ui.editor.locks == {kid: 1}
        moved = goal.copy()
        moved[2, 3] += 0.1
        h2 = FakeHandle(moved)
        ui.on_drag(kid, 2, "update", h2)
        np.testing.assert_allclose(ui.editor.points["gripper"][0].pose, goal, atol=1e-9)
        np.testing.assert_allclose(h2.position, goal[:3, 3], atol=1e-9)  # snapped back
        ui.on_drag(kid, 1, "update", FakeHandle(moved))
        np.testing.assert_allclose(ui.editor.points["gripper"][0].pose, moved, atol=1e-9)
        ui.on_drag(kid, 1, "end", FakeHandle(moved))
        assert ui.editor.locks == {}

        # e-stop through the node's publisher: the sim's state says so; the damped robot sinks, and the scene
        # follows it down to where the paused node holds it
        standing = np.asarray(ui._state.body_poses).reshape(-1, 7)[trunk, :3].copy()
        ui.estop()
        wait(lambda: ui._state.mode == "estop", what="estop mode")
        wait(lambda: ui._state.base.position[2] < standing[2] - 0.01, what="the damped robot sinking")
        s_ui.put(bus.key_cmd_sim(), b'{"action": "pause"}')
        wait(lambda: ui._state.paused, what="the paused state")
        time.sleep(0.3)
        sunk = np.asarray(ui._state.body_poses).reshape(-1, 7)[trunk, :3]
        np.testing.assert_allclose(ui._body_handles["trunk"].position, sunk, atol=POSE_EPS + 1e-7)
        assert standing[2] - sunk[2] > 0.01
        s_ui.put(bus.key_cmd_sim(), b'{"action": "resume"}')
        ui.publish(bus.EstopCmd(action="clear"))
        wait(lambda: ui._state.mode != "estop", what="estop cleared")
        sub.undeclare()


def test_door_preset_is_planned_from_the_robot_and_accepted_by_the_sim():
    from planner.door import door_plan
    from server.door_mission import MISSION_PLAN

    with sim_and_ui() as (node, ui, s_ui):
        wait(lambda: ui.scene_ready.is_set() and ui._state is not None, what="model, state")
        plans: list[bus.Plan] = []
        sub = s_ui.declare_subscriber(bus.key_plan(), lambda s: plans.append(bus.decode(s.payload.to_bytes(), bus.Plan)))
        start = ui._current_start()
        ui._after_edit(ui.editor.load_door_preset, None, start)
        ref = door_plan(None, start_pose=start["base"], gripper_start=start["gripper"], **MISSION_PLAN)
        np.testing.assert_allclose(ui.editor.times("base"), ref.base.times[1:], atol=1e-12)
        np.testing.assert_allclose(ui.preview.poses["gripper"][-1], ref.gripper.poses[-1], atol=1e-9)
        assert len(ui._gizmos) == len(ref.base.times) - 1 + len(ref.gripper.times) - 1
        cmd = ui.execute()
        plan = wait(lambda: next((p for p in plans if p.source_id == cmd.id), None), what="the door plan on the bus")
        assert len(plan.base) == len(ref.base.times) - 1 and plan.duration == pytest.approx(ref.duration, abs=0.02)
        sub.undeclare()
        # the Mission tab: DESIGN's metrics over the states seen, live (the robot stands 1 m before the door)
        wait(lambda: ui.metrics is not None and ui.metrics.states > 5, what="live metrics")
        assert ui.metrics.door_distance == 1.0  # the door's place, from the model
        m = ui.metrics.summary()
        assert m["door_max_angle_deg"] == pytest.approx(0.0, abs=1.0) and m["base_past_door_m"] == pytest.approx(-1.0, abs=0.05)
        assert not m["fell"] and not m["success"] and not m["success_criteria"]["door_opened_75deg"]
        ui._update_metrics()
        assert "**base past the door plane:** -1.0" in ui._metrics_md.content and "not released" in ui._metrics_md.content
        ui.reset_metrics()
        assert ui.metrics.states < 5


def test_timeline_follows_a_playback_and_seeks_it():
    from server import recorder

    with sim_and_ui() as (node, ui, s_ui):
        seeks: list[recorder.PlaybackCmd] = []
        sub = s_ui.declare_subscriber(f"quadmanip/{ui.robot}/cmd/playback",
                                      lambda s: seeks.append(bus.decode(s.payload.to_bytes(), recorder.PlaybackCmd)))
        pub = s_ui.declare_publisher(f"quadmanip/{ui.robot}/playback")
        assert not ui._timeline.visible
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and not (ui._timeline.visible and ui._timeline.value == 3.25):
            pub.put(bus.encode(recorder.PlaybackStatus(file="x.mcap", t=3.25, t_start=1.0, t_end=9.5)))
            time.sleep(0.05)
        assert ui._timeline.visible and (ui._timeline.min, ui._timeline.max, ui._timeline.value) == (1.0, 9.5, 3.25)

        class Ev:  # what viser hands the callback when an operator moves the slider
            client_id = 7

            class target:
                value = 6.5

        ui._on_timeline(Ev)
        wait(lambda: seeks, what="the seek command")
        assert (seeks[0].action, seeks[0].t) == ("seek", 6.5)
        # the playback stops publishing: the slider hides again
        wait(lambda: not ui._timeline.visible, timeout=5.0, what="the timeline to hide")
        pub.undeclare()
        sub.undeclare()


def test_readouts_say_when_the_sim_is_silent_space_toggles_a_playback_and_a_forward_seek_resets_metrics():
    from server import recorder

    with sim_and_ui() as (node, ui, s_ui):
        wait(lambda: ui._state is not None and ui.metrics is not None, what="a state and the model")
        node.stop()  # the sim goes quiet
        wait(lambda: (ui._update_readouts(), "sim not connected" in ui._readout.content)[1], timeout=10.0,
             what="the readout to say the sim is silent")
        cmds: list[recorder.PlaybackCmd] = []
        sub = s_ui.declare_subscriber(f"quadmanip/{ui.robot}/cmd/playback",
                                      lambda smp: cmds.append(bus.decode(smp.payload.to_bytes(), recorder.PlaybackCmd)))
        pub = s_ui.declare_publisher(f"quadmanip/{ui.robot}/playback")
        for paused, want in ((True, "resume"), (False, "pause")):
            t_end = time.monotonic() + 10
            while time.monotonic() < t_end and not (ui._playback is not None and ui._playback.paused == paused):
                pub.put(bus.encode(recorder.PlaybackStatus(file="x.mcap", t=3.0, t_start=0.0, t_end=9.0,
                                                           paused=paused)))
                time.sleep(0.05)
            n = len(cmds)
            ui.toggle_pause()  # Space: the player's own flag, not the replayed state's
            wait(lambda: len(cmds) > n, what="a playback command")
            assert cmds[-1].action == want
        sub.undeclare()
        pub.undeclare()

        class Sample:  # what zenoh hands the state callback
            def __init__(self, st):
                self.payload = type("P", (), {"to_bytes": lambda _self, b=bus.encode(st): b})()

        base = ui._state
        for t in (3.0, 3.01, 3.02):
            ui._on_state_sample(Sample(msgspec.structs.replace(base, t=t, source="playback", door_angle=1.2)))
        ui.fold_metrics()  # the UI loop does this at SCENE_HZ; here at once
        assert math.degrees(ui.metrics.door_max) == pytest.approx(math.degrees(1.2))
        ui._on_state_sample(Sample(msgspec.structs.replace(base, t=8.0, source="playback", door_angle=0.1)))
        ui.fold_metrics()
        assert ui.metrics.door_max == pytest.approx(0.1)  # seeking forward starts the metrics afresh too


def test_a_sim_restarted_with_another_door_is_drawn_and_measured_anew():
    import models

    ep = bus.free_endpoint()
    with sim_and_ui(ep=ep) as (node, ui, s_ui):
        wait(lambda: ui.metrics is not None, what="the first sim's model")
        assert ui.model.door["distance"] == pytest.approx(1.0)
        node.stop()
        node.session.close()
        time.sleep(2.5)  # long enough for the UI's status query to go unanswered
        door = models.DoorParams(width=0.8, distance=1.3)
        s2, node2, th2 = _sim_node(ep, Simulation(door=door, controller=JointHoldController()))
        try:
            wait(lambda: ui.model.door["distance"] == pytest.approx(1.3), timeout=20.0, what="the new sim's model")
            assert ui.model.door["width"] == pytest.approx(0.8) and ui.metrics.door_distance == pytest.approx(1.3)
        finally:
            node2.stop()
            th2.join(10)
            s2.close()


def test_queued_drag_moves_coalesce_into_one_replan_before_the_next_message():
    with sim_and_ui() as (node, ui, s_ui):
        calls: list[tuple[str, float]] = []
        ui.on_drag = lambda kid, client, phase, handle: calls.append((phase, handle.position[0]))

        class Handle:
            position = (0.0, 0.0, 0.0)

        class Event:
            def __init__(self, phase):
                self.phase, self.client_id, self.target = phase, 1, Handle

        cb = ui._make_drag_cb(7)

        async def drag() -> None:
            await cb(Event("start"))
            for i in range(50):  # 50 moves queued on the loop before it gets to run anything else
                Handle.position = (0.01 * i, 0.0, 0.0)
                await cb(Event("update"))
            await cb(Event("end"))
            await asyncio.sleep(0.01)

        asyncio.run(drag())
        assert calls == [("start", 0.0), ("update", 0.49), ("end", 0.49)]  # one replan, at the newest pose


def test_execute_refuses_in_the_panel_what_the_sim_would_refuse_from_where_the_base_is():
    with sim_and_ui() as (node, ui, s_ui):
        wait(lambda: ui._state is not None, what="a state")
        notes: list[tuple[str, str]] = []

        class Client:
            client_id = 3

            def add_notification(self, title, body, **kw):
                notes.append((title, body))

        op = type("Op", (), {"client": Client()})()
        x, y, z = ui._state.base.position
        ui.editor.add("gripper", pose((x + 1.5, y, z)), duration=2.0)  # beyond the arm's reach from the base now
        sent = []
        ui.execute = lambda source: sent.append(source)
        ui._gui_execute(op)
        assert not sent and notes and notes[0][0] == "Not sent" and "out of reach" in notes[0][1]


def test_node_without_a_sim_serves_the_page_waits_and_stops_cleanly():
    import zenoh

    cfg = bus.make_config(listen=[bus.free_endpoint()])
    assert isinstance(cfg, zenoh.Config)
    ui = UiNode(cfg, port=bus.free_port(), help_port=0).start()  # owns the session made from the config
    try:
        assert _get(ui.port, "/")[0] == 200 and _get(ui.help_port, "/help.html")[0] == 200
        time.sleep(1.5)
        assert ui.model is None and not ui.scene_ready.is_set() and ui._state is None
        assert "no state yet" in ui._readout.content
    finally:
        stopper = threading.Thread(target=ui.stop, daemon=True)
        stopper.start()
        stopper.join(60)  # a hang guard, not a speed target
    assert not stopper.is_alive() and ui.session is None
    with pytest.raises(OSError):  # the page is gone with the node
        _get(ui.port, "/")


class _Widget:
    """A viser input handle as the panel sees it: a server-side write calls the callbacks synchronously in the
    writing thread (viser's setter); ``client_update`` is a browser's edit arriving in another thread."""

    def __init__(self, value=None):
        self._v, self.callbacks, self.disabled, self.options, self.content, self.gate = value, [], False, (), "", None

    @property
    def value(self):
        if self.gate is not None:
            self.gate()
        return self._v

    @value.setter
    def value(self, v):
        if self._v != v:
            self._v = v
            for cb in self.callbacks:
                cb(self)

    def client_update(self, v):
        self._v = v
        for cb in self.callbacks:
            cb(self)


def test_an_operators_edit_during_a_panel_refresh_is_applied_not_taken_for_an_echo():
    """The refresh mutes only the echoes of its own writes (callbacks in its own thread): an operator's
    duration edit that arrives from another thread while the panel is being refreshed reaches the editor."""
    from server.ui_node import _Operator

    class Client:
        client_id = 7

        def add_notification(self, *a, **k):
            raise AssertionError(f"unexpected notification {a}")

    node = UiNode()
    node._sync_gizmos = lambda: None
    node.replan = lambda: None
    op = _Operator(Client(), "a")
    for b in BODIES:
        for n, v in (("sel", "(none)"), ("dur", 2.0), ("mode", "decoupled"), ("scl", "cubic"),
                     ("pos", (0.0, 0.0, 0.0)), ("ins", None), ("del", None)):
            op.h[f"{b}_{n}"] = _Widget(v)
    op.h["plan_info"] = _Widget("")
    op.h["base_dur"].callbacks.append(lambda h: node._gui_segment(op, "base", duration=float(h.value)))
    node._ops[7] = op
    kid = node.editor.add("base", pose((0.0, 0.0, 0.38)))
    op.selected["base"] = kid
    node._refresh_operator(op)
    assert op.h["base_dur"].value == 2.0
    paused, go = threading.Event(), threading.Event()

    def hold_the_refresh():
        if threading.current_thread().name == "refresh":
            paused.set()
            go.wait(5.0)

    op.h["base_pos"].gate = hold_the_refresh
    refresh = threading.Thread(target=node._refresh_operator, args=(op, True), name="refresh")
    refresh.start()
    assert paused.wait(5.0)
    op.h["base_pos"].gate = None
    threading.Timer(0.2, go.set).start()
    op.h["base_dur"].client_update(3.0)  # the operator types 3 s while the refresh is half-way
    refresh.join(5.0)
    assert node.editor.find(kid)[2].duration == 3.0
    node._refresh_operator(op)
    assert op.h["base_dur"].value == 3.0


class _Slider(_Widget):
    def __init__(self, value, lo, hi, step):
        super().__init__(value)
        self.min, self.max, self.step = lo, hi, step


def test_speed_slider_shows_the_sims_pacing_without_echoing_it_back():
    """The slider follows the sim's speed (set by another operator, a script or --speed) without sending it back
    as a command; an operator's own move is sent and not undone by a status asked before it arrived."""
    from server import ui_node
    from server.ui_node import _Operator

    node = UiNode()
    sent: list = []
    node.publish = sent.append
    op = _Operator(object(), "a")
    op.h["speed"] = _Slider(1.0, 0.1, 4.0, 0.1)
    op.h["speed"].callbacks.append(lambda h: node._speed_changed(op, float(h.value)))
    node._ops[7] = op

    def status(speed):
        return bus.Status(robot="aliengo", t=1.0, mode="stand", paused=False, estop=False, speed=speed, fast=False,
                          physics_hz=1000.0, control_hz=500.0, state_hz=100.0)

    node._show_speed(status(2.0))
    assert op.h["speed"].value == pytest.approx(2.0) and sent == []  # shown, not echoed
    op.h["speed"].client_update(3.0)  # the operator's move is a command
    assert [(c.action, c.speed) for c in sent] == [("speed", 3.0)]
    node._show_speed(status(2.0))  # a status asked before the command arrived: the slider stays
    assert op.h["speed"].value == 3.0
    op.speed_set_at -= ui_node.SPEED_HOLD
    node._show_speed(status(50.0))  # beyond the slider: its end, still not sent back
    assert op.h["speed"].value == pytest.approx(4.0) and len(sent) == 1


def test_an_operators_execute_signs_the_plan_with_that_operator():
    """The plan an operator sends names them (KeypointsCmd.source), so the sim holds it when that operator's
    tab goes, and not when another one's does."""
    node = UiNode()
    sent: list = []
    node.publish = sent.append
    node.editor.add("base", pose((0.05, 0.0, 0.38)), duration=1.0)
    assert node.execute(source="operator3", operator="ui-ab-3").source == "operator/ui-ab-3"
    assert node.execute(source="hotkey").source == ""  # no operator known: any operator's leaving holds it
    assert [c.source for c in sent] == ["operator/ui-ab-3", ""]


def test_the_door_mission_runs_from_the_browser_and_stops_on_request():
    """"Run door mission" runs the headless mission's phase logic against the sim node in lock step (here up to
    the approach's end), the Mission tab shows its phase and outcome; a second run is refused while one runs;
    "Stop mission" ends a run at its next state, failing it with that cause, the robot holding."""
    from server.door_mission import DoorSimulation

    with sim_and_ui(DoorSimulation()) as (node, ui, s_ui):
        wait(lambda: ui.scene_ready.is_set() and ui._state is not None, timeout=30, what="model, state")
        th = ui.run_door_mission(stop_after="approach")
        assert th is not None and ui.run_door_mission() is None and "running already" in ui.mission_status
        wait(lambda: ui._mission is not None and ui._mission.phases, timeout=60, what="the first phase")
        ui._update_metrics()
        assert "phase **approach**" in ui._metrics_md.content
        th.join(120)
        assert ui.mission_report is not None and "end of approach: every phase held" in ui.mission_status, \
            ui.mission_status
        assert ui.mission_report["completed_phases"] == ["approach"] and not ui.mission_report["success"]
        ui._update_metrics()
        assert "every phase held" in ui._metrics_md.content
        th = ui.run_door_mission()
        wait(lambda: ui._mission is not None and len(ui._mission.states) > 30, timeout=60, what="a running mission")
        ui.stop_door_mission()
        th.join(60)
        assert "stopped by the operator" in ui.mission_status
        s = wait(lambda: ui._state if ui._state is not None and not ui._state.paused else None, timeout=30,
                 what="the sim resumed")
        assert s.mode in ("stand", "hold")


def test_late_ticks_give_the_share_of_the_last_ten_seconds_and_start_afresh_on_a_reset() -> None:
    """The readout's share of late control ticks: half of them late gives 50 %; ten seconds on time later the
    late past is forgotten; a reset (time going back) starts again; no share before a tick has passed."""
    late = LateTicks(span=10.0)
    assert late.share(500.0) is None
    missed = 0
    for k in range(1, 51):  # 10 s of states at 5 Hz, half of the 100 ticks between two of them late
        missed += 50
        late.add(0.2 * k, missed)
    assert late.share(500.0) == pytest.approx(0.5)
    for k in range(51, 111):  # 12 s more, every tick on time
        late.add(0.2 * k, missed)
    assert late.share(500.0) == pytest.approx(0.0, abs=0.02)
    late.add(0.1, missed + 3)  # a reset: the node's clock restarts, its counters do not
    assert late.share(500.0) is None
    late.add(0.1 + 1e-4, missed + 3)  # a twentieth of a tick: still nothing to share
    assert late.share(500.0) is None
    late.add(1.1, missed + 3 + 500)  # every tick of a second late (the count cannot say more than every one)
    assert late.share(500.0) == pytest.approx(1.0)
    late.add(1.1, missed + 3 + 2000)  # the same state again with a larger count: kept within [0, 1]
    assert late.share(500.0) == 1.0
