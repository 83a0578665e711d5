"""The door mission's lock step with a sim node on the bus (server/door_bus.py): what it refuses, how it steps,
and that it fails cleanly, naming the cause, when another client takes the node's clock away. (The whole
mission on the bus against the embedded run: tests/e2e/test_door_mission.py.)"""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from server import bus
from server.cli import spawn_sim, stop_process
from server.client import Client
from server.door_bus import BusDoorWorld
from server.door_mission import DoorMission, LockstepLost
from server.mission import MissionError


def _sim(*extra: str) -> tuple[subprocess.Popen, str]:
    ep = bus.free_endpoint()
    return spawn_sim(ep, *extra), ep


@pytest.fixture(scope="module")
def node():
    p, ep = _sim()
    try:
        with Client(connect=[ep], role=None) as c:
            c.wait_for_sim(timeout=60)
            c.wait_state(timeout=30)
        yield ep
    finally:
        stop_process(p)


def test_steps_are_the_nodes_states_in_order_and_bad_counts_are_refused(node):
    with Client(connect=[node], role="mission", name="lockstep-test") as c:
        world = BusDoorWorld(c, reset=False)
        try:
            s0 = world.state()
            assert s0.paused and s0.t > 0  # not reset: where the node was
            states = world.step(30, 10)
            assert [s.steps for s in states] == [s0.steps + 10, s0.steps + 20, s0.steps + 30]
            assert world.state() is states[-1] and world.t == pytest.approx(s0.t + 0.03, abs=1e-9)
            assert all(s.gripper_reference is not None for s in states) and not world.grasped
            pts, rad = world.body_spheres()  # the mirror at the last state: the trunk is where the state says
            assert pts.shape[1] == 3 and len(rad) == len(pts)
            assert abs(pts[:, 0].mean() - states[-1].base.position[0]) < 0.3
            for n, every in ((15, 10), (0, 10), (10, 0)):
                with pytest.raises(ValueError, match="multiple"):
                    world.step(n, every)
            with pytest.raises(bus.CommandError, match="width"):  # a refusal comes back from the node's applied
                world.send("gripper", bus.GripperCmd(action="width", width=0.5))
        finally:
            world.close()
        assert not c.wait_until(lambda s: not s.paused, timeout=10).paused  # it ran before: resumed


def test_another_client_resuming_the_node_fails_the_mission_and_says_why(node):
    with Client(connect=[node], role="mission", name="lockstep-lost") as c, Client(connect=[node], role=None) as other:
        world = BusDoorWorld(c)
        assert world.state().steps == 0 and world.t == 0.0  # reset to the start
        mission = DoorMission(remote=world)  # the whole mission: it cannot end before the resume is seen

        at_resume: dict[str, float] = {}

        def resume_midway() -> None:
            deadline = time.monotonic() + 60
            while len(mission.states) < 60 and time.monotonic() < deadline:  # into the approach
                time.sleep(0.002)
            st = other.state  # the node's latest state: it is at least where the mission is
            at_resume["t"] = st.t if st is not None else float("inf")
            other.sim("resume")

        t = threading.Thread(target=resume_midway, daemon=True)
        t.start()
        try:
            rep = mission.run()
        finally:
            world.close()
        t.join(timeout=10)
        assert not rep["success"] and "another client" in rep["failure"] and "resume" in rep["failure"]
        # the states up to the resume, then no more: the mission failed within the step it was in (its states
        # are the node's up to about the latest one when the resume went out; a step command already on its
        # way may run first, and the other client may see the states a few ms late: 0.5 s of margin)
        assert 0.5 < rep["duration_s"] <= at_resume["t"] + 0.5


def test_a_followed_node_that_ran_ahead_loses_no_state(node):
    """The mission lags (it planned, it sent a command) and the node's states queue up: each step takes its own
    states and leaves the next ones for the next step."""
    with Client(connect=[node], role="mission", name="lagging") as c:
        world = BusDoorWorld(c, reset=False, lockstep=False)
        try:
            s0 = world.state().steps
            time.sleep(0.5)  # 50 states queue up at 1x
            seen = [s.steps for _ in range(4) for s in world.step(10, 10)]
            assert seen == [s0 + 10, s0 + 20, s0 + 30, s0 + 40]
        finally:
            world.close()


def test_another_client_stepping_the_node_is_caught(node):
    """In lock step only the mission's own step commands move the node's clock: another client's step shows up
    in the node's applied records and fails the mission's next step (the states alone could not tell)."""
    with Client(connect=[node], role="mission", name="stepped") as c, Client(connect=[node], role=None) as other:
        world = BusDoorWorld(c, reset=False)
        try:
            world.step(10, 10)
            other.sim("step", n=10)
            other.wait_until(lambda s: s.steps == world.state().steps + 10, timeout=10)
            with pytest.raises(LockstepLost, match="another client stepped"):
                world.step(10, 10)
        finally:
            world.close()


def test_the_missions_own_reset_record_arriving_late_is_not_another_clients(node, monkeypatch):
    """zenoh runs each subscriber's callbacks on its own thread, so the node's record of the mission's own reset
    can reach the mission after the reset's state (seen in CI). Here every record is held back 0.1 s: the
    mission still steps, and another client's reset afterwards is still caught."""
    original = BusDoorWorld._on_applied

    def late(self, sample):
        time.sleep(0.1)
        original(self, sample)

    monkeypatch.setattr(BusDoorWorld, "_on_applied", late)
    with Client(connect=[node], role="mission", name="late-records") as c, Client(connect=[node], role=None) as other:
        world = BusDoorWorld(c)
        try:
            assert world.state().steps == 0
            for _ in range(3):
                world.step(10, 10)
            time.sleep(1.0)  # the pause, reset and step records are in now
            world.step(10, 10)
            assert world.state().steps == 40
            other.sim("reset")
            time.sleep(1.0)
            with pytest.raises(LockstepLost, match="another client"):
                world.step(10, 10)
        finally:
            world.close()


def test_phases_on_the_bus_end_in_snapshots_of_the_mirror(node, tmp_path):
    """Up to the grasp on the bus: the grasp engages on the node (its state's ``grasped``, its event in the grasp
    log), and the phases' snapshots are the mirror's full states at the node's q: the hand at the lever."""
    with Client(connect=[node], role="mission", name="snapshots") as c:
        world = BusDoorWorld(c)
        try:
            mission = DoorMission(remote=world, snapshots=str(tmp_path / "snaps"), stop_after="grasp")
            rep = mission.run()
        finally:
            world.close()
    assert rep["completed_phases"] == ["approach", "grasp"] and rep["failure"] is None
    assert [k for _, k, _ in rep["grasp_log"]] == ["engaged"] and mission.states[-1].grasped
    name, t, full = mission.snapshot_states[-1]
    assert name == "grasp" and t == mission.states[-1].t
    sim = world.mirror  # the full state puts the mirror's hand where the node's state has it
    sim.set_full_state(np.asarray(full))
    # (a state's poses are MuJoCo's kinematics at the start of the step that ended at its q: 1 ms behind it)
    np.testing.assert_allclose(sim.gripper_matrix()[:3, 3], mission.states[-1].gripper.position, atol=1e-4)
    try:
        files = mission.write_snapshots()
    except RuntimeError as e:
        assert "cannot render" in str(e)
        pytest.skip(f"no offscreen GL here: {e}")
    assert [Path(f).name for f in files] == ["00_approach.png", "01_grasp.png"]


def test_in_lock_step_the_body_spheres_are_the_nodes_own():
    """The leaf's clearance to the body (the release's lean) reads the node's own link geometry in lock step,
    exactly what the embedded mission reads (the kinematics of the step's start), not the mirror's at the
    state's q; following a running node it is the mirror's, within the body's motion in 1 ms."""
    import asyncio

    from server.door_mission import DoorSimulation
    from server.sim_node import SimNode

    ep = bus.free_endpoint()
    sim = DoorSimulation()
    with bus.open_session(listen=[ep]) as s_sim:
        node = SimNode(sim, s_sim, "aliengo")
        th = threading.Thread(target=lambda: asyncio.run(node.run()), daemon=True)
        th.start()
        try:
            with Client(connect=[ep], role="mission", name="spheres") as c:
                c.wait_for_sim(timeout=30)
                world = BusDoorWorld(c)
                try:
                    world.step(300, 10)  # the robot settles on its feet: its links move
                    pts, rad = world.body_spheres()
                    ref_pts, ref_rad = sim.body_spheres()  # the paused node's, at the same step
                    assert sim.steps == world.state().steps
                    assert np.array_equal(pts, ref_pts) and np.array_equal(rad, ref_rad)
                    mirror_pts, _ = world._mirror_at().body_spheres()
                    assert not np.array_equal(mirror_pts, ref_pts)  # 1 ms ahead ...
                    np.testing.assert_allclose(mirror_pts, ref_pts, atol=1e-3)  # ... by a little
                finally:
                    world.close()
        finally:
            node.stop()
            th.join(10)


def test_a_reset_node_reports_a_new_runs_contacts_again():
    """A commanded reset starts a new run in the door world: the first contacts per body, the grasp log and
    the hand load are forgotten (a second mission on the same node would otherwise not hear of a body that
    touched the floor or the door in the first)."""
    from server.door_mission import DoorSimulation

    sim = DoorSimulation()
    sim.fall_contacts["trunk"] = 1.0
    sim.door_contacts["FL_calf"] = 2.0
    sim.frame_contacts["FR_foot"] = 3.0
    sim.grasp_log.append((4.0, "engaged", "x"))
    sim.hand_load_force[:] = 5.0
    sim.reset()  # (physics diverged): the run goes on, its history kept
    assert sim.fall_contacts and sim.grasp_log
    sim.apply(bus.SimCmd(action="reset"))
    assert not (sim.fall_contacts or sim.door_contacts or sim.frame_contacts or sim.grasp_log)
    assert not sim.hand_load_force.any()


def test_a_node_without_the_door_worlds_controller_is_refused():
    p, ep = _sim("--controller", "joint-hold")
    try:
        with Client(connect=[ep], role="mission", name="refused") as c:
            c.wait_for_sim(timeout=60)
            with pytest.raises(MissionError, match="whole-body controller"):
                BusDoorWorld(c)
            assert not c.wait_until(lambda s: True, timeout=10).paused  # refused before it paused anything
    finally:
        stop_process(p)


def test_lockstep_lost_is_a_mission_failure():
    from server.door_mission import MissionFailed

    assert issubclass(LockstepLost, MissionFailed)


def test_a_followed_node_is_waited_for_while_an_operator_pauses_it(node):
    """``lockstep=False``: the mission takes the states as the node runs and never pauses it; a pause by
    someone else is waited out (the node still answers), not taken for a lost node."""
    with Client(connect=[node], role="mission", name="follower") as c, Client(connect=[node], role=None) as other:
        world = BusDoorWorld(c, reset=False, lockstep=False, timeout=1.0)
        try:
            s0 = world.state()
            assert not s0.paused
            states = world.step(50, 10)
            assert [s.steps for s in states] == [s0.steps + 10 * k for k in range(1, 6)]
            other.sim("pause")
            p = other.wait_until(lambda s: s.paused, timeout=10).steps  # (a pause may land off the 10-step grid)
            if p > world.state().steps:
                world.step(p - world.state().steps)  # up to where the node stands, the paused state included
            assert world.state().steps == p
            done: list = []
            th = threading.Thread(target=lambda: done.append(world.step(10, 10)), daemon=True)
            th.start()
            th.join(2.5)  # longer than the timeout: paused, yet alive
            assert th.is_alive() and not done
            other.sim("resume")
            th.join(10)
            assert done and [s.steps for s in done[0]] == [p + 10]
            more = world.step(20, 10)  # and the mission goes on from there, every state seen
            assert [s.steps for s in more] == [p + 20, p + 30]
        finally:
            world.close()
        assert not other.wait_until(lambda s: True, timeout=5).paused
