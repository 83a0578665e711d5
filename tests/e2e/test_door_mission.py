"""The door mission: the grasp weld, the phases that work while standing, the metrics against the recording,
snapshots, the sweep's door draw, and the full mission on the default door and five others (one of them through the
re-grasp after a crack-open that met the latch).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import msgspec
import mujoco
import numpy as np
import pytest

import models
from server import bus
from server.cli import spawn_sim, stop_process
from planner.door import PHASES, door_plan, lever_distance
from server.door_mission import (RELEASE_CLEARANCE, STANCE_DEFAULT, SWEEP_RANGES, DoorMission, DoorSimulation, LiveMetrics, first_contacts,
                                 metrics_from_states, print_table, random_door, random_start, sweep_row)

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parents[2]

# the plan's stance for the default door (start there: no walking needed to reach the lever)
STANCE = (*(float(v) for v in door_plan(models.DoorParams()).base.poses[1][:2, 3]), 0.0)


def test_stance_constant_is_the_plans_stance():
    assert STANCE_DEFAULT == pytest.approx(STANCE, abs=1e-3)


# ---------------------------------------------------------------------------------------------- the weld


def _scene():
    m = models.build_scene()
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    return m, d


def test_weld_exists_inactive_between_gripper_and_handle():
    m, d = _scene()
    eq = m.equality(models.GRASP_WELD)
    assert m.eq_type[eq.id] == mujoco.mjtEq.mjEQ_WELD
    assert m.body(m.eq_obj1id[eq.id]).name == "gripper_link" and m.body(m.eq_obj2id[eq.id]).name == "door_handle"
    assert not d.eq_active[eq.id] and not models.grasp_engaged(m, d)
    assert models.grasp_force(m, d) == 0.0


def test_weld_refuses_to_engage_away_from_the_lever():
    m, d = _scene()
    chk = models.grasp_check(m, d)
    # independent distance: gripper site to the lever's end points / centre (the closest point is no closer than
    # the distance to the segment's supporting line)
    site = d.site_xpos[m.site("gripper").id]
    g = m.geom("handle_lever").id
    axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
    r = site - d.geom_xpos[g]
    line = np.linalg.norm(r - (r @ axis) * axis)
    assert chk["axis_distance"] >= line - 1e-12 and chk["axis_distance"] > 0.3
    assert not chk["ok"] and "from the lever axis" in chk["reason"]
    assert models.engage_grasp(m, d) is False
    assert not models.grasp_engaged(m, d)


def test_weld_engages_with_zero_residual_and_holds_the_grasp_point():
    """Fingers placed around the lever by the standing mission; once engaged (end of the grasp phase, before
    the turn) the weld's residual is ~0, the gripper site is on the weld's lever point, and the weld's
    translational force is in the state's gripper force."""
    mission = DoorMission(start=STANCE, stop_after="grasp")
    rep = mission.run()
    assert rep["completed_phases"] == ["approach", "grasp"], rep["failure"]
    sim = mission.core
    m, d = sim.model, sim.data
    assert sim.grasped
    chk = models.grasp_check(m, d)
    assert chk["axis_distance"] <= models.door.GRASP_AXIS_TOLERANCE
    eq = m.equality(models.GRASP_WELD).id
    rows = np.nonzero((d.efc_type[:d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (d.efc_id[:d.nefc] == eq))[0]
    assert len(rows) == 6 and np.max(np.abs(d.efc_pos[rows[:3]])) < 2e-3
    # weld_rows looks among the equality rows only, with or without the simulation's DoorIndex
    assert np.array_equal(models.door.weld_rows(m, d), rows)
    assert np.array_equal(models.door.weld_rows(m, d, sim.door_index), rows)
    # the lever point of the weld, in world coordinates, against the gripper site
    b2 = m.eq_obj2id[eq]
    anchor = d.xpos[b2] + d.xmat[b2].reshape(3, 3) @ m.eq_data[eq, 0:3]
    assert np.linalg.norm(anchor - d.site_xpos[m.site("gripper").id]) < 3e-3
    # its force counts as gripper force: the state's gripper force includes it
    assert sim.state().gripper_force >= models.weld_force(m, d) - 1e-9 > 0.0
    # ... and is exactly the weld's plus the hand's contacts with anything but the robot and the floor (an
    # independent loop over MuJoCo's contacts; the pads touch the lever here)
    touching, expected, f6 = 0, models.weld_force(m, d), np.zeros(6)
    for i in range(d.ncon):
        g1, g2 = int(d.contact[i].geom1), int(d.contact[i].geom2)
        h1, h2 = g1 in sim._hand_geoms, g2 in sim._hand_geoms
        if h1 != h2 and m.geom("floor").id not in (g1, g2) and (g2 if h1 else g1) not in sim._robot_geoms:
            mujoco.mj_contactForce(m, d, i, f6)
            expected += float(np.linalg.norm(f6[:3]))
            touching += 1
    assert touching > 0 and sim.state().gripper_force == pytest.approx(expected, rel=1e-12)
    # welded, the lever touches only the finger pads (no palm squeeze against the weld); released, every geom
    lever = m.geom("handle_lever").id
    palm, pad = m.geom("gripper_bar").id, m.geom("left_finger_pad").id

    def touches(a: int, b: int) -> bool:
        return bool((m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a]))

    assert touches(lever, pad) and not touches(lever, palm)
    models.release_grasp(m, d)
    assert not models.grasp_engaged(m, d)
    assert touches(lever, pad) and touches(lever, palm)


# ---------------------------------------------------------------------------------------------- standing phases


@pytest.fixture(scope="module")
def standing_push(tmp_path_factory):
    """Approach, grasp, turn the handle and push the door to 15 deg with the base standing (recorded)."""
    path = tmp_path_factory.mktemp("door") / "standing.mcap"
    mission = DoorMission(start=STANCE, standing_push=math.radians(15.0), record=str(path))
    report = mission.run()
    return mission, report, path


def test_handle_turned_past_unlatch_and_door_pushed_open_standing(standing_push):
    mission, rep, _ = standing_push
    assert rep["completed_phases"] == ["approach", "grasp", "turn_handle", "push_open"], rep["failure"]
    door = mission.door
    assert rep["handle_max_angle_deg"] > math.degrees(door.unlatch_angle)
    assert not models.latch_engaged(mission.core.model, mission.core.data)
    assert rep["door_max_angle_deg"] >= 12.0
    assert not rep["fell"] and rep["fall_contacts"] == {}
    assert mission.core.grasped  # the lever is still in the hand at the end of the push
    assert rep["peak_arm_torque_ratio"] <= 1.0
    turn = next(p for p in rep["phases"] if p["name"] == "turn_handle")
    during_turn = [s.gripper_force for s in mission.states if turn["t_start"] <= s.t <= turn["t_end"]]
    assert max(during_turn) <= 40.0  # turning the handle: the handle spring's ~15 N
    assert rep["success"] is False  # a partial run is never a success


def test_standing_push_gripper_force_within_40n(standing_push):
    """With the full weld the lever cannot yaw onto the palm (it did with a point weld: 150 N peaks)."""
    _, rep, _ = standing_push
    assert rep["peak_gripper_force_n"] <= 40.0


def test_the_controller_feels_the_held_door_as_a_hand_force(standing_push):
    """At the end of the standing push the controller has the weld's force on the hand (low-passed) as its hand
    force: the door pushing the hand back (towards -x), as large as the weld force, and the trunk's balance
    offset along it (WholeBodyController.set_hand_force)."""
    mission, _, _ = standing_push
    core = mission.core
    f = core.controller.hand_force
    assert f is not None
    np.testing.assert_allclose(f, core.hand_load_force)
    weld = models.weld_force(core.model, core.data)
    assert weld > 5.0 and f[0] < -5.0
    assert np.linalg.norm(f) == pytest.approx(weld, rel=0.3)
    d = core.controller.load_offset
    assert d[0] < -0.01 and np.dot(d, f[:2]) > 0.0


def test_report_agrees_with_the_recording(standing_push):
    from server.recorder import read_recording

    mission, rep, path = standing_push
    res = read_recording(path)
    assert res.complete
    states = [bus.decode(msg.data, bus.State) for msg in res.topic("state")]
    # the recording holds the mission's states (the initial one is written twice: by the recorder and here)
    assert abs(states[-1].t - mission.states[-1].t) < 1e-9
    door_deg = math.degrees(max(s.q[-2] for s in states))  # door_hinge qpos, independently of door_angle
    assert door_deg == pytest.approx(rep["door_max_angle_deg"], abs=1e-9)
    assert math.degrees(max(s.handle_angle for s in states)) == pytest.approx(rep["handle_max_angle_deg"], abs=1e-9)
    # the peak over every physics step (each state carries the largest since the previous one), not only the samples
    assert max(s.gripper_force_peak for s in states) == pytest.approx(rep["peak_gripper_force_n"], abs=1e-9)
    assert all(s.gripper_force <= s.gripper_force_peak for s in states)
    # the arm's torque demand at every control tick (each state the largest per joint since the previous one)
    lim = models.effort_limits()[12:17]
    arm = [np.abs(np.asarray(s.controller.tau_demand_peak[12:17])) / lim for s in states if s.controller.tau_demand_peak]
    assert len(arm) >= len(states) - 2 and max(a.max() for a in arm) == pytest.approx(rep["peak_arm_torque_ratio"], abs=1e-9)
    assert states[-1].base.position[0] - mission.door.distance == pytest.approx(rep["base_past_door_m"], abs=1e-9)
    again = metrics_from_states(states, mission.door, rep["release_t"], rep["fall_contacts"], rep["wall_s"],
                                rep["door_body_contacts"])
    for k in ("door_max_angle_deg", "peak_arm_torque_ratio", "gripper_rmse_m", "base_rmse_m", "hqp_ms_median",
              "fell", "min_base_height_m"):
        assert again[k] == pytest.approx(rep[k], rel=1e-6, abs=1e-9), k
    events = [bus.decode(msg.data, bus.Event) for msg in res.topic("events")]
    assert any(e.what == "grasp engaged" for e in events)


def test_the_recording_re_simulates_bit_exact(standing_push):
    """``quadmanip play --verify``: the recording rebuilds the mission's DoorSimulation (grasp weld, stance and
    touchdown options) and replays every command, the mission's controller settings included (cmd/controller:
    the turn's gripper integral authority, the push's gait), to the same states bit for bit."""
    from server import playback

    _, _, path = standing_push
    rec = playback.Recording.load(path)
    applied = [e.obj for e in rec.of("applied")]
    assert any(a.kind == "controller" and b"gripper_integral_limit" in bytes(a.cmd) for a in applied)
    assert rec.metadata["simulation"]["class"] == "server.door_mission:DoorSimulation"
    rep = playback.verify(rec)
    assert rep.ok and rep.max_divergence == 0.0, rep
    assert rep.states_compared > 900


def test_plot_of_planned_and_tracked(standing_push, tmp_path):
    mission, _, _ = standing_push
    tr = mission.tracked()
    assert tr["base"].shape == (len(tr["t"]), 4, 4) and np.all(np.diff(tr["t"]) >= -1e-9)
    # the tracked poses are the simulated states' from the (last attempt of the) first phase on, on the plan's
    # clock: inside the plan's span
    last = {p.name: p for p in mission.phases}
    kept = [st for st in mission.states if st.t >= min(p.t_start for p in last.values()) - 1e-9]
    assert len(kept) == len(tr["t"]) > 100
    np.testing.assert_allclose(tr["base"][:, :3, 3], [st.base.position for st in kept], atol=1e-12)
    np.testing.assert_allclose(tr["gripper"][:, :3, 3], [st.gripper.position for st in kept], atol=1e-12)
    # the third row's tracking errors are the states' own, at the same times
    assert tr["base_error"].tolist() == [st.base_error for st in kept]
    assert tr["gripper_error"].tolist() == [st.gripper_error for st in kept]
    assert tr["gripper_error"].max() > 0.0
    assert tr["t"][0] >= -1e-9 and tr["t"][-1] <= mission.plan.duration + 1e-9
    out = mission.plot(str(tmp_path / "fig3.png"))
    assert out.stat().st_size > 10_000


def test_a_gl_backend_that_cannot_make_a_context_says_why():
    """Snapshots are skipped only where no backend gives a GL context; a render that fails with one that
    does is an error of its own ("rendering ... failed"), never taken for missing libraries."""
    from server.door_mission import gl_context_error

    assert "MUJOCO_GL" in gl_context_error("no-such-backend")


def test_snapshots_render_or_say_why(standing_push, tmp_path):
    mission, _, _ = standing_push
    mission.snapshots = str(tmp_path / "snaps")
    if not mission.snapshot_states:
        mission._snapshot("now")
    try:
        files = mission.write_snapshots()
    except RuntimeError as e:
        assert "cannot render" in str(e)
        pytest.skip(f"no offscreen GL here: {e}")
    assert len(files) == len(mission.snapshot_states)
    import matplotlib.image

    img = matplotlib.image.imread(files[-1])
    assert img.shape[:2] == (480, 640) and img.std() > 0.01  # not a blank frame


# ---------------------------------------------------------------------------------------------- metrics and sweep


def _state(t, door=0.0, z=0.38, x=0.0, force=0.0, tau_arm=0.0, force_peak=0.0, door_force=0.0):
    return bus.State(t=t, base=bus.Pose(position=[x, 0.0, z], quaternion=[1, 0, 0, 0]),
                     gripper=bus.Pose(position=[0, 0, 0], quaternion=[1, 0, 0, 0]), door_angle=door,
                     handle_angle=0.0, q=[], v=[], mode="track", gripper_force=force,
                     gripper_force_peak=max(force, force_peak), tau=[0.0] * 12 + [tau_arm] + [0.0] * 6,
                     body_door_force_peak=door_force)


def test_live_metrics_follow_the_events_of_the_stream():
    """LiveMetrics (the browser's Mission tab) takes the release and the contacts from the sim's events: the
    close counts from "grasp released", a "fall contact" is a fall, a "door contact" before the release fails
    and after it does not; reset forgets everything."""
    live = LiveMetrics(1.0)
    with pytest.raises(ValueError, match="no states"):
        live.summary()

    def ev(t, what, detail=""):
        return bus.Event(t=t, level="info", what=what, detail=detail)

    live.add_state(_state(0.0))
    live.add_event(ev(0.5, "door contact", "FL_calf touches door_leaf at t=0.500 s"))
    live.add_state(_state(1.0, door=math.radians(80), x=1.6, force=30.0))
    assert live.summary()["success_criteria"]["no_body_door_contact_before_release"] is False
    live.reset()
    live.add_state(_state(0.0))
    live.add_state(_state(1.0, door=math.radians(80), x=1.6, force=30.0))
    live.add_state(_state(2.0, door=math.radians(3), x=1.6))  # closed, but not released yet: does not count
    assert not live.summary()["door_closed_after_release"] and "not released" in live.markdown()
    live.add_event(ev(2.5, "grasp released", "gripper opened"))
    live.add_event(ev(3.0, "door contact", "trunk touches door_leaf at t=3.000 s"))  # the leaf on the body
    live.add_state(_state(4.0, door=math.radians(3), x=1.6))
    m = live.summary()
    assert m["success"] and m["door_closed_s_after_release"] == pytest.approx(1.5) and "❌" not in live.markdown()
    live.add_event(ev(4.5, "fall contact", "trunk touches floor at t=4.500 s"))
    assert live.summary()["fell"] and not live.summary()["success"] and "❌" in live.markdown()
    # a leg on the door frame is reported (the usual cause of a narrow doorway's failure), not a criterion
    live.reset()
    states = ok_states()
    for st in states[:2]:
        live.add_state(st)
    live.add_event(ev(1.2, "frame contact", "RR_hip touches wall_right at t=1.200 s"))
    live.add_state(states[2])
    live.add_event(ev(2.5, "grasp released", "gripper opened"))
    live.add_state(states[3])
    assert live.frame_contacts == {"RR_hip": 1.2} and live.summary()["success"]
    assert "**door frame touched by:** RR_hip" in live.markdown()


def ok_states() -> list[bus.State]:
    """A successful run in four states: door opened to 80 deg, released at 2.5 s, closed at 4 s, base past it."""
    return [_state(0.0), _state(1.0, door=math.radians(80), x=1.6, force=30.0), _state(2.0, door=math.radians(80), x=1.6),
            _state(4.0, door=math.radians(3), x=1.6)]


def test_first_contacts_names_the_earliest_body_of_each_kind():
    rep = {"frame_contacts": {"RR_thigh": 13.6, "RR_hip": 13.44}, "door_body_contacts": {},
           "fall_contacts": {"FR_calf": 22.77, "trunk": 23.7}}
    assert first_contacts(rep) == "frame RR_hip 13.44; floor FR_calf 22.77"
    assert first_contacts({}) == ""


def test_sweep_row_reports_the_outcome_and_the_failed_criteria():
    drawn = {"width": 0.82194, "mass": 31.00004}
    rep = {"success": False, "door_max_angle_deg": 79.8765, "base_past_door_m": 1.0912,
           "peak_gripper_force_n": 88.64, "peak_arm_torque_ratio": 0.51037, "fell": False, "failure": None,
           "success_criteria": {"door_opened_75deg": True, "gripper_force_le_40n": False,
                                "arm_torque_within_limits": True}}
    row = sweep_row(drawn, rep)
    assert row["width"] == 0.8219 and row["mass"] == 31.0
    assert (row["success"], row["door_max_angle_deg"], row["peak_gripper_force_n"]) == (False, 79.88, 88.6)
    assert row["peak_arm_torque_pct"] == 51.0
    assert row["failed_criteria"] == "gripper_force_le_40n" and row["failure"] == ""
    empty = sweep_row(drawn, None)  # a door whose process died: no success, zeros
    assert empty["success"] is False and empty["peak_arm_torque_pct"] == 0.0


def test_sweep_table_ends_with_the_failure_and_the_first_contacts():
    import io

    rows = [{"width": 0.8219, "success": False, "failure": "walk_through: base 0.25 m past the door plane",
             "first_contacts": "frame RR_hip 13.44; floor FR_calf 22.77"}]
    out = io.StringIO()
    print_table(rows, list(rows[0]), out)
    head, line = out.getvalue().splitlines()
    assert head.split()[-3:] == ["failure", "|", "first_contacts"]
    assert line.endswith("walk_through: base 0.25 m past the door plane | frame RR_hip 13.44; floor FR_calf 22.77")
    assert line.split()[:2] == ["0.8219", "False"]


def test_a_leg_against_the_jamb_is_a_frame_contact():
    """Standing in the doorway with the centre line 0.14 m from the right jamb, the robot's right side touches the
    frame: reported once per body as a warning event; standing in the open, nothing."""
    door = models.DoorParams()
    clear = DoorSimulation(door=door, start=STANCE)
    clear.step(200)
    assert clear.frame_contacts == {}
    y = -door.width / 2 + 0.13 + 0.01
    sim = DoorSimulation(door=door, start=(door.distance, y, 0.0))
    sim.step(200)
    assert sim.frame_contacts
    events = [e for e in sim.pop_events() if e.what == "frame contact"]
    assert len(events) == len(sim.frame_contacts) and all("wall_right" in e.detail for e in events)


def test_metrics_success_rules():
    d = models.DoorParams()
    ok = [_state(0.0), _state(1.0, door=math.radians(80), x=1.6, force=30.0, tau_arm=9.0),
          _state(5.0, door=math.radians(3), x=1.6)]
    r = metrics_from_states(ok, d, release_t=1.0)
    assert r["success"] and r["door_closed_s_after_release"] == pytest.approx(4.0)
    assert r["peak_arm_torque_ratio"] == pytest.approx(9.0 / 10.0)
    late = ok[:2] + [_state(11.5, door=math.radians(3), x=1.6)]  # closes 10.5 s after release: too late
    assert not metrics_from_states(late, d, release_t=1.0)["door_closed_after_release"]
    fell = ok[:2] + [_state(2.0, z=0.15, x=1.6), ok[2]]
    assert metrics_from_states(fell, d, 1.0)["fell"]
    assert metrics_from_states(ok, d, 1.0, fall_contacts={"trunk": 0.5})["fell"]
    heavy = [ok[0], _state(1.0, door=math.radians(80), x=1.6, force=41.0), ok[2]]
    assert not metrics_from_states(heavy, d, 1.0)["success_criteria"]["gripper_force_le_40n"]
    short = [ok[0], _state(1.0, door=math.radians(74), x=1.6), ok[2]]
    assert not metrics_from_states(short, d, 1.0)["success"]
    # a body touching the door before the release fails; after it (the leaf on the trunk's side) it is reported
    # (the force from the states' body_door_force_peak: a state at t holds the ticks before t, so the state at the
    # release time holds the last ticks before it)
    bumped = [ok[0], _state(0.5, door_force=12.0), msgspec.structs.replace(ok[1], body_door_force_peak=7.0), ok[2]]
    bump = metrics_from_states(bumped, d, 1.0, door_contacts={"FL_calf": 0.5})
    assert not bump["success"] and bump["door_body_contacts_before_release"] == {"FL_calf": 0.5}
    assert bump["peak_body_door_force_before_release_n"] == 12.0 and bump["peak_body_door_force_after_release_n"] == 0
    rested = [ok[0], ok[1], _state(1.5, door=math.radians(60), x=1.6, door_force=30.0), ok[2]]
    rest = metrics_from_states(rested, d, 1.0, door_contacts={"trunk": 1.5})
    assert rest["success"] and not rest["only_feet_and_gripper_touch_door"]
    assert rest["peak_body_door_force_after_release_n"] == 30.0 and not rest["fell"]
    assert rest["peak_body_door_force_before_release_n"] == 0.0
    with pytest.raises(ValueError):
        metrics_from_states([], d, None)


def test_sweep_draws_within_the_issue_ranges():
    rng = np.random.default_rng(3)
    base = models.DoorParams()
    for _ in range(50):
        door, v = random_door(rng, base)
        for k, (lo, hi) in SWEEP_RANGES.items():
            assert lo <= v[k] <= hi
        assert door.handle_stiffness == pytest.approx(base.handle_stiffness * v["handle_spring_scale"])
        assert door.width == v["width"] and door.unlatch_angle == v["unlatch_angle"]
        x, y, yaw = random_start(rng)
        assert abs(x) <= 0.1 and abs(y) <= 0.1 and abs(yaw) <= math.radians(10)


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="stop_after"):
        DoorMission(stop_after="dance")
    with pytest.raises(ValueError, match="retries"):
        DoorMission(retries=-1)


# ---------------------------------------------------------------------------------------------- end to end


def _contacts_from_events(events: list, what: str) -> dict[str, float]:
    """{body: first time} from the recorded "fall contact" / "door contact" warnings ("BODY touches GEOM at t=...")."""
    out: dict[str, float] = {}
    for e in events:
        if e.what == what:
            body = e.detail.split(" touches ")[0]
            out.setdefault(body, e.t)
    return out


@pytest.fixture(scope="module")
def default_door_run(tmp_path_factory):
    """The default door mission, embedded and recorded: (mission, report, recording path)."""
    path = tmp_path_factory.mktemp("default_door") / "door.mcap"
    mission = DoorMission(record=str(path))
    return mission, mission.run(), path


@pytest.mark.slow
def test_full_mission_default_door_succeeds(default_door_run):
    """The default door from the DESIGN start (1 m in front of the closed, latched door), headless, recorded;
    the report's figures recomputed from the recorded states and events."""
    from server.recorder import read_recording

    mission, rep, path = default_door_run
    assert rep["success"], (rep["failure"], rep["success_criteria"])
    assert rep["completed_phases"] == list(PHASES)
    assert rep["door_max_angle_deg"] >= 75.0 and rep["base_past_door_m"] >= 0.5
    assert rep["door_closed_after_release"] and rep["door_closed_s_after_release"] <= 10.0
    assert not rep["fell"] and rep["min_base_height_m"] > 0.3 and rep["fall_contacts"] == {}
    assert rep["door_body_contacts_before_release"] == {}
    assert rep["peak_gripper_force_n"] <= 40.0 and rep["peak_arm_torque_ratio"] <= 1.0
    res = read_recording(path)
    assert res.complete
    states = [bus.decode(msg.data, bus.State) for msg in res.topic("state")]
    events = [bus.decode(msg.data, bus.Event) for msg in res.topic("events")]
    falls, touches = _contacts_from_events(events, "fall contact"), _contacts_from_events(events, "door contact")
    assert falls == {} and touches.keys() == rep["door_body_contacts"].keys()
    again = metrics_from_states(states, mission.door, rep["release_t"], falls, rep["wall_s"], touches)
    for k in ("door_max_angle_deg", "handle_max_angle_deg", "base_past_door_m", "door_closed_s_after_release",
              "peak_gripper_force_n", "peak_arm_torque_ratio", "min_base_height_m", "gripper_rmse_m", "base_rmse_m",
              "peak_body_door_force_before_release_n", "peak_body_door_force_after_release_n"):
        assert again[k] == pytest.approx(rep[k], rel=1e-6, abs=1e-6), k
    assert again["success_criteria"] == rep["success_criteria"]
    # the browser's live figures: the recorded bus stream (states and events in file order) through LiveMetrics
    live = LiveMetrics(mission.door.distance)
    for msg in res.messages:
        if msg.topic.endswith("/state"):
            live.add_state(bus.decode(msg.data, bus.State))
        elif msg.topic.endswith("/events"):
            live.add_event(bus.decode(msg.data, bus.Event))
    shown = live.summary()
    assert shown["success"] and shown["success_criteria"] == rep["success_criteria"]
    for k in ("door_max_angle_deg", "handle_max_angle_deg", "base_past_door_m", "peak_gripper_force_n",
              "peak_arm_torque_ratio", "min_base_height_m"):
        assert shown[k] == pytest.approx(rep[k], abs=1e-9), k
    assert abs(live.release_t - rep["release_t"]) < 0.05  # the weld lets go at the next tick after "open"
    assert "❌" not in live.markdown()
    # the door's own joint in the recorded q, independently of the reported door_angle
    assert math.degrees(max(s.q[-2] for s in states)) == pytest.approx(rep["door_max_angle_deg"], abs=1e-9)
    assert math.degrees(states[-1].q[-2]) < 5.0  # closed behind the robot at the end
    # the release ended with the hand off the lever, as the recorded state at its end shows
    release = next(p for p in rep["phases"] if p["name"] == "release")
    end = min(states, key=lambda s: abs(s.t - release["t_end"]))
    clear = lever_distance(models.door_geometry(mission.door), end.door_angle, end.handle_angle,
                           np.asarray(end.gripper.position))
    assert clear >= RELEASE_CLEARANCE and f"{clear * 100:.1f} cm from the lever" in release["detail"]


def _node() -> tuple[subprocess.Popen, str]:
    """A ``quadmanip sim --headless`` process (paced at 1x) listening on a free endpoint."""
    ep = bus.free_endpoint()
    return spawn_sim(ep), ep


def _cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=400)


# the report's fields a run decides (not its wall time or its host's timing)
PHYSICS_FIELDS = ("success", "failure", "door_max_angle_deg", "handle_max_angle_deg", "base_past_door_m",
                  "door_closed_after_release", "door_closed_s_after_release", "fell", "min_base_height_m",
                  "peak_gripper_force_n", "peak_arm_torque_ratio", "duration_s", "gripper_rmse_m", "base_rmse_m",
                  "success_criteria", "fall_contacts", "door_body_contacts", "frame_contacts",
                  "peak_body_door_force_before_release_n", "peak_body_door_force_after_release_n", "phases",
                  "grasp_log", "release_t", "states", "completed_phases", "door", "start", "plan")


@pytest.mark.slow
def test_the_door_mission_on_the_bus_is_the_embedded_run(default_door_run, tmp_path):
    """``quadmanip mission door --connect`` against a running ``quadmanip sim`` (paced at 1x, not paused) in
    another process: the mission pauses and resets the node, steps it in lock step, and its report is the
    embedded run's, field for field; the bus recording holds the same states; the node runs on afterwards."""
    from server.client import Client
    from server.recorder import read_recording

    _, embedded, _ = default_door_run
    sim, ep = _node()
    try:
        with Client(connect=[ep], role=None) as watch:
            watch.wait_for_sim(timeout=60)
            watch.wait_until(lambda s: s.t > 0.5, timeout=30)  # it has been running: the mission resets it
            report, rec = tmp_path / "bus.json", tmp_path / "bus.mcap"
            m = _cli("mission", "door", "--connect", ep, "--report", str(report), "--record", str(rec),
                     "--no-progress")
            assert m.returncode == 0, m.stderr[-3000:]
            rep = json.loads(report.read_text())
            for k in PHYSICS_FIELDS:
                assert rep[k] == embedded[k], k
            # the node was running before: it runs on (not paused) from where the mission left it
            after = watch.wait_until(lambda s: not s.paused and s.t > rep["duration_s"] + 0.2, timeout=30)
            assert after.mode in ("stand", "hold", "track")
    finally:
        stop_process(sim)
    res = read_recording(rec)
    assert res.complete
    states: dict[int, bus.State] = {}  # the mission's: from the reset (step 0) while paused, once per step count
    for msg in res.topic("state"):
        s = bus.decode(msg.data, bus.State)
        if s.paused and (states or s.steps == 0):
            states.setdefault(s.steps, s)
        elif states and not s.paused:
            break
    events = [bus.decode(msg.data, bus.Event) for msg in res.topic("events")]
    ordered = [states[k] for k in sorted(states)]
    again = metrics_from_states(ordered, models.DoorParams(), rep["release_t"])
    for k in ("door_max_angle_deg", "base_past_door_m", "peak_gripper_force_n", "peak_arm_torque_ratio",
              "door_closed_s_after_release", "peak_body_door_force_after_release_n"):
        assert again[k] == rep[k], k
    from server.playback import verify

    exact = verify(rec)  # the node's clock was the mission's: re-simulated bit for bit from the reset on
    assert exact.ok and exact.max_divergence == 0.0, exact.problems
    assert exact.states_compared >= rep["states"] and "from its first reset on" in exact.notes[0]
    mine = [e for e in events if e.source.startswith("mission/door-")]
    assert [e.detail for e in mine if e.what == "phase" and "starts" in e.detail][:2] == ["approach starts",
                                                                                          "grasp starts"]


@pytest.mark.slow
def test_the_door_mission_follows_a_running_node_on_its_clock(tmp_path):
    """``--follow``: the mission leaves a node paced at 1x running and answers its states as they come (its
    commands some ms late, as with a network in between), every state seen in order, through the grasp and
    the turn of the handle. (The whole door on the node's clock depends on how late the commands come on a
    loaded machine: it is a benchmark, ``bench_door``'s ``bus_follow``, not a test.)"""
    from server.client import Client
    from server.door_bus import BusDoorWorld

    sim, ep = _node()
    try:
        with Client(connect=[ep], role="mission", name="follow-test") as c:
            c.wait_for_sim(timeout=60)
            world = BusDoorWorld(c, lockstep=False)
            try:
                mission = DoorMission(remote=world, stop_after="turn_handle")
                rep = mission.run()
            finally:
                world.close()
            assert rep["failure"] is None and rep["completed_phases"] == ["approach", "grasp", "turn_handle"]
            assert rep["handle_max_angle_deg"] > math.degrees(models.DoorParams().unlatch_angle)
            steps = [s.steps for s in mission.states]
            assert steps == sorted(set(steps)) and not any(s.paused for s in mission.states)  # never paused
            assert all(b - a == 10 for a, b in zip(steps, steps[1:]))  # every state of the node, in order
    finally:
        stop_process(sim)


STIFF_NARROW = models.DoorParams(width=0.8, hinge_stiffness=12.0, hinge_preload=5.0, handle_preload=0.45,
                                 handle_stiffness=1.8)
SOFT_WIDE = models.DoorParams(width=1.0, hinge_stiffness=5.0, hinge_preload=2.0, handle_preload=0.21,
                              handle_stiffness=0.84)
MODERATE_NARROW = models.DoorParams(width=0.85, hinge_stiffness=10.0, hinge_preload=4.0, hinge_damping=3.0,
                                    mass=30.0, handle_preload=0.45, handle_stiffness=1.8)


def _sweep_draw(seed: int, index: int) -> tuple[models.DoorParams, tuple[float, float, float]]:
    """The door and start pose that ``run_sweep(n, seed)`` gives its door ``index`` (the same draws in order)."""
    rng = np.random.default_rng(seed)
    for _ in range(index + 1):
        door, _ = random_door(rng)
        start = random_start(rng)
    return door, start


def test_doorways_below_0p86_m_get_the_narrow_stance():
    from server.door_mission import NARROW_STANCE_HALF_WIDTH, STANCE_HALF_WIDTH, mission_stance_half_width

    assert NARROW_STANCE_HALF_WIDTH < STANCE_HALF_WIDTH
    for w in (0.80, 0.85, 0.857, 0.8599):
        assert mission_stance_half_width(w) == NARROW_STANCE_HALF_WIDTH, w
    for w in (0.86, 0.9, 1.0):
        assert mission_stance_half_width(w) == STANCE_HALF_WIDTH, w


def test_sweep_draw_is_the_sweeps():
    door, start = _sweep_draw(1, 1)
    assert door.width == pytest.approx(0.8268, abs=1e-4) and door.hinge_stiffness == pytest.approx(9.3814, abs=1e-4)
    assert math.degrees(start[2]) == pytest.approx(-4.39, abs=0.01)


@pytest.mark.slow
def test_full_mission_sweep_door_succeeds():
    """Door 24 of ``--sweep 40 --seed 1`` (0.87 m wide, 12.3 N m/rad, 1.3 N m preload, handle spring x1.94,
    unlatch 0.59 rad, start 7.5 cm to the left and yawed -1.6 deg): a narrower, stiffer door with a strong handle
    from a perturbed start. (Door 1, used before the wide stance, fell in the walk-through on it; it succeeds
    again with the walk-through's phase slip and the narrow doorway's stance: see the README's sweep figures.)"""
    door, start = _sweep_draw(1, 24)
    assert door.width == pytest.approx(0.8676, abs=1e-4) and door.hinge_stiffness == pytest.approx(12.2622, abs=1e-4)
    rep = DoorMission(door, start).run()
    assert rep["success"], (rep["failure"], rep["success_criteria"])


@pytest.mark.slow
def test_a_crack_open_against_the_latch_grasps_the_lever_again_further_out_and_succeeds():
    """Door 34 of ``--sweep 40 --seed 1`` (handle spring x1.95, unlatch 0.78 rad): the hand stalls the lever at
    0.75 rad, so the crack-open meets the latch. The mission stops that push at LATCHED_PUSH_N, lets the lever
    back up, grasps it again LATCHED_GRASP_ALONG from its pivot (same phase times), turns it past the unlatch
    angle and completes, the hand's peak within the 40 N limit (it pushed 67 N before this retry existed)."""
    from server.door_mission import LATCHED_GRASP_ALONG, LATCHED_PUSH_N

    door, start = _sweep_draw(1, 34)
    assert door.unlatch_angle == pytest.approx(0.7807, abs=1e-4) and door.width == pytest.approx(0.9666, abs=1e-4)
    m = DoorMission(door, start)
    times = [(p.name, p.t_start, p.t_end) for p in m.plan.phases]
    assert m.plan.grasp_along < LATCHED_GRASP_ALONG
    rep = m.run()
    names = [p["name"] for p in rep["phases"]]
    assert names == ["approach", "grasp", "turn_handle", "push_open", "grasp", "turn_handle", "push_open",
                     "rotate_base", "release", "walk_through"], names
    latched = rep["phases"][3]
    assert "still latched" in latched["detail"] and "re-grasp" in latched["detail"]
    # the push reached the threshold and stopped there, with the door closed throughout (the phase record ends
    # when the retry begins, after the hand has let the lever back up); the turn after the re-grasp got past
    # the latch
    window = [s for s in m.states if latched["t_start"] <= s.t <= latched["t_end"] + 1e-9]
    assert max(math.degrees(s.door_angle) for s in window) < 0.3
    assert LATCHED_PUSH_N <= max(s.gripper_force for s in window) <= 40.0
    assert m.plan.grasp_along == LATCHED_GRASP_ALONG
    assert [(p.name, p.t_start, p.t_end) for p in m.plan.phases] == times
    assert rep["phases"][5]["ok"] and rep["handle_max_angle_deg"] > math.degrees(door.unlatch_angle)
    assert rep["success"], (rep["failure"], rep["success_criteria"])
    assert rep["peak_gripper_force_n"] <= 40.0


@pytest.mark.slow
@pytest.mark.parametrize("door", [
    pytest.param(SOFT_WIDE, id="soft-wide"),
    # fell until the narrow-doorway stance reached 0.86 m doors: at 0.22 m the rear-right foot caught the
    # free-edge jamb at 13.1 s in the push, and the robot fell 1 s into the walk-through
    pytest.param(MODERATE_NARROW, id="moderate-narrow"),
    # failed on a 41.5 N hand-force peak (limit 40) until the trunk leant against the hand force
    pytest.param(STIFF_NARROW, id="stiff-narrow"),
])
def test_full_mission_other_doors_succeed(door):
    rep = DoorMission(door).run()
    assert rep["success"], (rep["failure"], rep["success_criteria"])


def test_body_spheres_cover_trunk_and_legs_not_the_arm():
    """The robot's trunk box by its 8 corners and each leg segment by its end spheres; no arm geom."""
    sim = DoorSimulation(start=STANCE)
    m, d = sim.model, sim.data
    pts, rad = sim.body_spheres()
    assert pts.shape == (len(rad), 3) and np.all(rad >= 0)
    trunk = m.geom("trunk").id
    R, c, half = d.geom_xmat[trunk].reshape(3, 3), d.geom_xpos[trunk], m.geom_size[trunk]
    corner = c + R @ half
    assert np.min(np.linalg.norm(pts - corner, axis=1)) < 1e-9
    foot = d.geom_xpos[m.geom("FL_foot").id]
    assert np.min(np.linalg.norm(pts - foot, axis=1)) < 1e-9
    hand = d.site_xpos[m.site("gripper").id]
    assert np.min(np.linalg.norm(pts - hand, axis=1)) > 0.05  # the arm is left out


def test_release_keypoints_turn_about_the_hinge():
    """_rotate_release turns the hold/handle-up/open/back-off keypoints rigidly about the hinge axis and leaves
    the others; the segment into the hold becomes a screw."""
    mission = DoorMission(start=STANCE)
    P = mission.plan
    before = P.gripper.poses.copy()
    mission._rotate_release(-0.3)
    after = mission.plan.gripper.poses
    geo = P.geometry
    t_push, t_rel = P.phase("push_open").t_end, P.phase("release").t_end
    moved = [i for i, tk in enumerate(P.gripper.times) if t_push + 1e-9 < tk < t_rel - 1e-9]
    assert len(moved) >= 3
    c, s_ = math.cos(-0.3), math.sin(-0.3)
    Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    for i in range(len(before)):
        if i in moved:
            np.testing.assert_allclose(after[i][:3, 3], geo.hinge_point + Rz @ (before[i][:3, 3] - geo.hinge_point),
                                       atol=1e-12)
            np.testing.assert_allclose(after[i][:3, :3], Rz @ before[i][:3, :3], atol=1e-12)
        else:
            np.testing.assert_array_equal(after[i], before[i])
    assert mission.plan.gripper.modes[moved[0] - 1] == "screw"


def test_the_mission_walks_out_diagonally_away_from_the_hinge():
    """The mission's walk-through ends WALK_OUT_SIDE to the side away from the hinge (-y: the hinge is on the
    robot's left), heading kept; the option is in MISSION_PLAN, which the browser's door preset uses too."""
    from server.door_mission import MISSION_PLAN, WALK_OUT_SIDE

    assert MISSION_PLAN["walk_out_side"] == WALK_OUT_SIDE > 0.0
    P = DoorMission(start=STANCE).plan
    release, end = P.base.poses[-2], P.base.poses[-1]
    assert end[1, 3] - release[1, 3] == pytest.approx(-WALK_OUT_SIDE, abs=1e-9)
    assert end[0, 3] > release[0, 3]
    np.testing.assert_allclose(end[:3, :3], release[:3, :3], atol=1e-9)


def test_a_saturated_arm_fails_the_torque_criterion():
    """The states' tau is the applied torque, which the controller clips to the limits; the criterion uses
    the torque it demanded (controller.tau_demand), so an arm that saturates fails instead of reading 100 %."""
    limit = models.effort_limits()[12]
    states = ok_states()
    within = LiveMetrics(1.0)
    for st in states:
        within.add_state(st)
    assert within.summary()["success_criteria"]["arm_torques_within_limits"]
    saturated = LiveMetrics(1.0)
    for k, st in enumerate(states):
        if k == 1:  # applied: exactly at the limit; demanded: 1.7 times it
            st = _state(st.t, door=st.door_angle, x=st.base.position[0], force=st.gripper_force, tau_arm=limit)
            st.controller = bus.ControllerStatus(tau_demand=[0.0] * 12 + [1.7 * limit] + [0.0] * 6)
        saturated.add_state(st)
    m = saturated.summary()
    assert m["peak_arm_torque_ratio"] == pytest.approx(1.7) and not m["success_criteria"]["arm_torques_within_limits"]


def test_an_arm_saturation_between_states_fails_the_torque_criterion():
    """The torque criterion takes every control tick (controller.tau_demand_peak), not only the 100 Hz samples."""
    limit = models.effort_limits()[13]
    states = ok_states()
    demand = [0.0] * 19
    peak = [0.0] * 12 + [0.0, 1.2 * limit] + [0.0] * 5  # a tick between two states asked 120 % of the shoulder
    states[2].controller = bus.ControllerStatus(tau_demand=demand, tau_demand_peak=peak)
    live = LiveMetrics(1.0)
    for st in states:
        live.add_state(st)
    m = live.summary()
    assert m["peak_arm_torque_ratio"] == pytest.approx(1.2) and not m["success_criteria"]["arm_torques_within_limits"]


def test_a_gripper_force_spike_between_states_fails_the_force_criterion():
    """The 40 N criterion takes every physics step (state.gripper_force_peak), not only the 100 Hz samples."""
    states = ok_states()
    states[2] = _state(2.0, door=math.radians(80), x=1.6, force=20.0, force_peak=46.0)
    live = LiveMetrics(1.0)
    for st in states:
        live.add_state(st)
    m = live.summary()
    assert m["peak_gripper_force_n"] == pytest.approx(46.0) and not m["success_criteria"]["gripper_force_le_40n"]
