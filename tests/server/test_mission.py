"""server.mission and server.client: the condition language, mission files, embedded missions, the CLI entry."""

from __future__ import annotations

import json
import math
import textwrap

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server import bus, mission
from server.client import Condition
from server.sim_node import JointHoldController, Simulation

POSE = bus.Pose(position=[0.1, -0.2, 0.38], quaternion=[1.0, 0.0, 0.0, 0.0])
STATE = bus.State(t=2.5, base=POSE, gripper=bus.Pose(position=[0.5, 0.0, 0.6], quaternion=[1.0, 0.0, 0.0, 0.0]),
                  door_angle=1.3, handle_angle=0.7, q=[0.0, 1.0, 2.0], v=[0.0], mode="track",
                  foot_forces=[50.0, 60.0, 70.0, 80.0])

# ------------------------------------------------------------------------------------------------ conditions


@pytest.mark.parametrize("text,value", [
    ("door_angle > 1.2", True),
    ("door_angle > 1.2 and handle_angle < 0.5", False),
    ("door_angle > 1.4 or handle_angle >= 0.7", True),
    ("not door_angle > 1.2", False),
    ("base.position[2]", 0.38),
    ("base.position[-1] == base.position[2]", True),
    ("abs(base.position[1]) < 0.25", True),
    ("deg(door_angle)", math.degrees(1.3)),
    ("norm(gripper.position) ", math.hypot(0.5, 0.6)),
    ("min(foot_forces[0], foot_forces[3]) + max(1, 2) * 3 - -1", 50.0 + 6 + 1),
    ("(1 + 2) * 3 / 4", 2.25),
    ("mode == 'track' and t >= 2.5", True),
    ('mode != "stand"', True),
    ("q[2] / 0 > 1e9", True),
    ("1.5e-3 < 2E-3", True),
    ("estop == false", True),
])
def test_conditions_evaluate_like_the_formula(text, value):
    got = Condition(text).evaluate(STATE)
    assert got == pytest.approx(value) if isinstance(value, float) else got == value


@pytest.mark.parametrize("text,message", [
    ("", "non-empty"),
    ("door_angle >", "ends too early"),
    ("door_angle > 1.2 )", "unexpected"),
    ("__import__('os')", "unknown function"),
    ("door_angle ; 1", "cannot read"),
    ("open('x')", "unknown function"),
    ("base.", "field name"),
    ("q[x]", "integer index"),
    ("x" * 600, "longer than"),
    ("lambda: 1", "cannot read"),
    ("(" * 120 + "1" + ")" * 120, "nested too deeply"),
])
def test_bad_conditions_are_refused_at_parse_time(text, message):
    with pytest.raises(ValueError, match=message):
        Condition(text)


@pytest.mark.parametrize("text,message", [
    ("doorangle > 1", "unknown field 'doorangle'"),
    ("base.__class__", "no field"),
    ("q[10] > 0", "out of range"),
    ("mode + 1", "cannot apply"),
    ("-mode == 1", "cannot negate a str"),
])
def test_bad_fields_are_refused_when_evaluated(text, message):
    with pytest.raises(ValueError, match=message):
        Condition(text).evaluate(STATE)


def test_extra_names_shadow_state_fields():
    assert Condition("elapsed > 1 and t0 == 0").evaluate(STATE, {"elapsed": 2.0, "t0": 0.0})


@settings(max_examples=200, deadline=None)
@given(a=st.floats(-1e6, 1e6), b=st.floats(-1e6, 1e6), c=st.floats(-1e6, 1e6))
def test_arithmetic_matches_python(a, b, c):
    text = f"{a!r} + {b!r} * {c!r} - ({a!r} - {c!r})"
    assert Condition(text).evaluate(STATE) == pytest.approx(a + b * c - (a - c), rel=1e-9, abs=1e-6)
    assert Condition(f"{a!r} < {b!r} or {c!r} >= {a!r}").evaluate(STATE) == (a < b or c >= a)


# ------------------------------------------------------------------------------------------------ mission files


def write(tmp_path, text: str):
    p = tmp_path / "m.toml"
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.parametrize("body,message", [
    ("name = 'x'", "at least one"),
    ("[[step]]\nwait = 1\nexpect = 't > 0'", "exactly one action"),
    ("[[step]]\nfly = 1", "unknown key"),
    ("[[step]]\nwait_until = 'door_angle >'", "ends too early"),
    ("[[step]]\nwait = -1", "positive"),
    (f"[[step]]\nwait = 1{'0' * 400}", "step 1.wait: 1000.* is not a finite number"),  # beyond float range
    (f"timeout = 1{'0' * 400}\n[[step]]\nwait = 1", "timeout must be a positive number"),
    ("[[step]]\nkeypoints = { base = [ { t = nan, position = [0, 0, 0.4] } ] }",
     r"step 1.keypoints.base\[0\].t: nan is not a finite number"),
    ("[[step]]\nkeypoints = { gripper = [ { t = 1.0, position = [0.1, inf, 0.5] } ] }",
     r"gripper\[0\].position\[1\]: inf is not a finite number"),
    ("[[step]]\ngripper = 'squeeze'", "step 1"),
    ("[[step]]\nkeypoints = { base = [ { t = 1 } ] }", "needs t and position"),
    ("[[step]]\nkeypoints = { bases = [] }", "unknown keypoints field"),
    ("speed = 3\n[[step]]\nwait = 1", "unknown mission field"),
    ("[[step]\nwait = 1", "not valid TOML"),
    ("[[step]]\nkeypoints = { base = 3 }", "keypoints.base must be a list"),
    ("[[step]]\nkeypoints = { base = [] }\nrelative = 'no'", "relative must be true or false"),
    ("[[step]]\nwait = 1\nfatal = 0", "fatal must be true or false"),
    # keypoint contents are checked when the file is read, not when the step runs
    ("[[step]]\nkeypoints = { gripper = [ { t = 1.0, position = [0.1, 0.0] } ] }", "step 1: bad keypoints:.*position"),
    ("[[step]]\nkeypoints = { base = [ { t = 1.0, position = [0, 0, 0.4] }, { t = 0.5, position = [0, 0, 0.4] } ] }",
     "step 1: bad keypoints: base\\[1\\].t = 0.5 is not after"),
    ("[[step]]\nkeypoints = { base = [ { t = 1.0, position = [0, 0, 0.4], quaternion = [0, 0, 0, 0] } ] }",
     "zero quaternion"),
    ("[[step]]\nkeypoints = { gripper = [ { t = 1.0, position = [0.1, 0.0, 0.5] } ], mode = 'warp' }",
     "Invalid enum value 'warp'"),
    ("[[step]]\nkeypoints = { gripper = [ { t = 1.0, position = [0.1, 0.0, 1e6] } ] }\nrelative = true",
     "out of the workspace"),
    ("[[step]]\nkeypoints = { gripper = [ { t = 1.0, position = ['a', 0, 0] } ] }\nrelative = true",
     "gripper\\[0\\].position must be 3 numbers"),
    ("[[step]]\nkeypoints = { gripper = [ { t = 1.0, position = [0.1, 0, 0, 0] } ] }\nrelative = true",
     "must be 3 numbers"),
    ("[[step]]\nkeypoints = { base = [ { t = 1.0, position = 1.0 } ] }\nrelative = true", "must be 3 numbers"),
])
def test_bad_mission_files_are_refused_with_a_named_problem(tmp_path, body, message):
    with pytest.raises(ValueError, match=message):
        mission.Mission.from_toml(write(tmp_path, body))


def test_example_missions_parse():
    names = sorted(p.stem for p in mission.MISSION_DIR.glob("*.toml"))
    assert {"squat", "reach", "look_around"} <= set(names)
    for n in names:
        m = mission.find_mission(n)
        assert m.steps and m.timeout > 0
    with pytest.raises(ValueError, match="no mission"):
        mission.find_mission("no_such_mission")


def test_registry_takes_named_missions(monkeypatch):
    monkeypatch.setitem(mission.MISSIONS, "hello", lambda args: 7)
    import argparse

    assert mission.main(argparse.Namespace(name="hello")) == 7


# ------------------------------------------------------------------------------------------------ embedded runs


def test_embedded_mission_steps_conditions_and_expectations(tmp_path):
    m = mission.Mission.from_toml(write(tmp_path, """
        name = "t"
        timeout = 5.0
        [[step]]
        keypoints = { base = [ { t = 0.3, position = [0.0, 0.0, -0.02] } ] }
        relative = true
        [[step]]
        wait = 0.25
        [[step]]
        wait_until = "elapsed > 0.1 and t > 0.6"
        timeout = 1.0
        [[step]]
        expect = "mode == 'stand' and not estop"
        [[step]]
        gripper = "close"
        [[step]]
        estop = "engage"
        [[step]]
        expect = "estop"
    """))
    backend = mission.EmbeddedBackend(Simulation(controller=JointHoldController()))
    rep = mission.run_mission(m, backend)
    assert rep["success"], rep["failure"]
    assert [s["ok"] for s in rep["steps"]] == [True] * 7
    assert rep["steps"][0]["t_end"] == pytest.approx(0.3, abs=1e-6)  # waited for the plan to end
    assert rep["steps"][1]["t_end"] - rep["steps"][1]["t_start"] == pytest.approx(0.25, abs=0.011)
    assert rep["steps"][2]["t_end"] >= 0.6
    assert rep["states"] > 50 and rep["duration_s"] > 0.6 and not rep["fell"]
    json.dumps(rep)


def test_embedded_mission_fails_on_timeouts_refusals_and_false_expectations(tmp_path):
    for body, message in [
        ("[[step]]\nwait_until = 'door_angle > 1.0'\ntimeout = 0.2", "not met within 0.2 s"),
        ("[[step]]\nexpect = 'base.position[2] > 1.0'", "expected"),
        ("[[step]]\nkeypoints = { base = [ { t = 1.0, position = [0.0, 0.0, 0.9] } ] }", "out of the workspace"),
        ("[[step]]\nestop = 'engage'\n[[step]]\ngripper = 'open'", "e-stop engaged"),
        ("[[step]]\nsim = 'pause'\n[[step]]\nwait = 0.2", "no meaning in an embedded mission"),
        ("timeout = 0.3\n[[step]]\nwait = 0.5\n[[step]]\nwait = 0.1", "within 0.3 s"),
        ("timeout = 1.0\n[[step]]\nkeypoints = { base = [ { t = 3.0, position = [0.0, 0.0, -0.02] } ] }\n"
         "relative = true\ntimeout = 0.5", "after the mission's timeout of 1 s"),
    ]:
        m = mission.Mission.from_toml(write(tmp_path, body))
        rep = mission.run_mission(m, mission.EmbeddedBackend(Simulation(controller=JointHoldController())))
        assert not rep["success"] and message in rep["failure"], (body, rep["failure"])


def test_a_mission_whose_robot_falls_fails_whatever_its_steps_said(tmp_path):
    m = mission.Mission.from_toml(write(tmp_path, "[[step]]\nwait = 1.5"))
    limp = Simulation(controller=JointHoldController(kp=0.0, kd=0.0))  # no torque: the legs fold
    rep = mission.run_mission(m, mission.EmbeddedBackend(limp))
    assert rep["steps"][0]["ok"] and rep["fell"]
    assert not rep["success"] and "the robot fell" in rep["failure"]


def test_cli_mission_refuses_a_bus_it_cannot_open_and_takes_any_bus_option_for_the_bus(tmp_path, capsys):
    from server.cli import build_parser

    path = write(tmp_path, "[[step]]\nwait = 0.1")
    args = build_parser().parse_args(["mission", str(path), "--connect", "foo", "--no-progress"])
    assert mission.main(args) == 2 and "cannot open the Zenoh session" in capsys.readouterr().err
    args = build_parser().parse_args(["mission", str(path), "--zenoh-config", str(tmp_path / "none.json5")])
    assert mission._uses_bus(args)
    assert mission.main(args) == 2 and "cannot open the Zenoh session" in capsys.readouterr().err


def test_cli_mission_with_the_real_controller_writes_a_report(tmp_path, capsys):
    """``quadmanip mission FILE --report`` against an embedded sim with the whole-body controller."""
    from server import cli

    p = write(tmp_path, """
        name = "dip"
        [[step]]
        keypoints = { base = [ { t = 0.3, position = [0.0, 0.0, -0.03] } ] }
        relative = true
        [[step]]
        wait = 0.1
        [[step]]
        expect = "abs(base.position[2] - 0.35) < 0.005 and controller.ok"
    """)
    report = tmp_path / "out" / "r.json"
    assert cli.main(["mission", str(p), "--report", str(report), "--no-progress"]) == 0
    r = json.loads(report.read_text())
    assert r["success"] and r["mission"] == "dip" and r["hqp_ms_median"] > 0
    assert r["min_base_height_m"] == pytest.approx(0.35, abs=0.006)
    bad = write(tmp_path, "[[step]]\nexpect = 'base.position[2] > 1'")
    capsys.readouterr()
    assert cli.main(["mission", str(bad), "--no-progress"]) == 1
    assert "mission FAILED" in capsys.readouterr().err  # without the bar, a failure still says why
    assert cli.main(["mission", "no_such", "--no-progress"]) == 2


# ------------------------------------------------------------------------------------------------ metrics


def _state(t: float, x: float, z: float = 0.38, door_deg: float = 0.0) -> bus.State:
    return bus.State(t=t, base=bus.Pose(position=[x, 0.0, z], quaternion=[1.0, 0.0, 0.0, 0.0]), gripper=POSE,
                     door_angle=math.radians(door_deg), handle_angle=0.0, q=[], v=[], mode="stand")


def test_metrics_follow_design_base_past_the_door_where_it_ends_and_the_closing_after_the_release():
    """DESIGN's metrics: ``base_past_door_m`` is where the base centre ends beyond the door plane (not its
    furthest point), ``door_closed_after_release`` times the door below 5 deg within 10 s of the release."""
    m = mission.Metrics(door_plane_x=1.0)
    for i, (x, deg) in enumerate([(1.2, 60.0), (2.0, 60.0), (1.7, 40.0)]):
        m.add(_state(0.1 * i, x, door_deg=deg))
    rep = m.report(1.0)
    assert rep["base_past_door_m"] == pytest.approx(0.7)  # it went to 2.0 m, and ended at 1.7
    assert rep["door_closed_after_release"] is False and rep["door_closed_s_after_release"] is None  # no release
    m.add_event(bus.Event(t=0.3, level="info", what="grasp released", detail="gripper opened"))
    m.add(_state(5.0, 1.7, door_deg=10.0))
    assert m.report(1.0)["door_closed_after_release"] is False
    m.add(_state(6.3, 1.7, door_deg=4.0))
    rep = m.report(1.0)
    assert rep["door_closed_after_release"] is True and rep["door_closed_s_after_release"] == pytest.approx(6.0)
    late = mission.Metrics()
    late.add_event(bus.Event(t=0.0, level="info", what="grasp released", detail="gripper opened"))
    late.add(_state(10.5, 0.0, door_deg=1.0))  # closed, but after the 10 s window
    assert late.report(1.0)["door_closed_after_release"] is False


def test_metrics_count_a_body_on_the_floor_as_a_fall():
    """DESIGN's ``fell``: the trunk below 0.2 m, or any body but a foot or the gripper touching the floor."""
    m = mission.Metrics()
    m.add(_state(0.0, 0.0, z=0.3))
    assert not m.report(1.0)["fell"]
    m.add_event(bus.Event(t=0.5, level="warning", what="fall contact", detail="FL_thigh touches floor at t=0.500 s"))
    rep = m.report(1.0)
    assert rep["fell"] and rep["fall_contacts"] == {"FL_thigh": 0.5}
    assert m.t_fell == 0.5 and "FL_thigh touched the floor" in m.fell_why


def test_metrics_peaks_read_the_demanded_torques_and_every_physics_steps_force():
    """A generic mission's peaks are the door mission's: the arm's torque the controller asked for (a saturated
    joint reads above its limit, though the applied torque is clipped to it) at every tick between states, and
    the hand force at every physics step between states."""
    import models
    from server.door_mission import LiveMetrics

    limits = models.effort_limits()
    tau = [0.0] * 19
    tau[12] = float(limits[12])  # applied: clipped to the shoulder's limit
    demand = list(tau)
    demand[12] = 1.5 * float(limits[12])
    s = msgspec.structs.replace(_state(0.0, 0.0), tau=tau, gripper_force=10.0, gripper_force_peak=45.0,
                                controller=bus.ControllerStatus(tau_demand=tau, tau_demand_peak=demand))
    m = mission.Metrics()
    m.add(s)
    rep = m.report(1.0)
    assert rep["peak_arm_torque_ratio"] == pytest.approx(1.5) and rep["peak_gripper_force_n"] == 45.0
    live = LiveMetrics()
    live.add_state(s)
    assert live.summary()["peak_arm_torque_ratio"] == rep["peak_arm_torque_ratio"]
    assert live.summary()["peak_gripper_force_n"] == rep["peak_gripper_force_n"]
    bare = msgspec.structs.replace(_state(0.1, 0.0), tau=tau)  # no demanded torques: the applied ones
    assert mission.peak_arm_torque_ratio(bare, limits[12:17]) == pytest.approx(1.0)
    assert mission.peak_arm_torque_ratio(_state(0.2, 0.0), limits[12:17]) is None


def test_an_embedded_mission_runs_the_sim_nodes_world_and_reports_its_fall_contacts(tmp_path, monkeypatch):
    """The embedded generic mission runs :class:`DoorSimulation`, as ``quadmanip sim`` does, so its report has the
    door world's events: a limp robot's thighs on the floor fail it as a fall."""
    from server import cli
    from server.door_mission import DoorSimulation

    m = mission.Mission.from_toml(write(tmp_path, "[[step]]\nwait = 1.5"))
    limp = DoorSimulation(controller=JointHoldController(kp=0.0, kd=0.0))
    rep = mission.run_mission(m, mission.EmbeddedBackend(limp))
    assert rep["fell"] and rep["fall_contacts"], rep
    assert not rep["success"] and rep["failure"].startswith("the robot fell")
    built = []
    real = DoorSimulation.__init__

    def spy(self, *a, **k):
        built.append(type(self))
        real(self, *a, **k)

    monkeypatch.setattr(DoorSimulation, "__init__", spy)
    assert cli.main(["mission", str(write(tmp_path, "[[step]]\nwait = 0.05")), "--no-progress"]) == 0
    assert built == [DoorSimulation]


def test_a_bus_mission_folds_the_sims_events_into_its_metrics():
    """Over the bus the events come through the client: the ones since the mission began reach the metrics
    (a fall contact before it does not)."""

    class Client:
        def __init__(self):
            self.n = 0
            self.events = [(1, bus.Event(t=0.0, level="warning", what="fall contact", detail="trunk touches floor"))]

        def wait_state(self, timeout):
            return _state(0.0, 0.0)

        @property
        def event_count(self):
            return max(k for k, _ in self.events)

        def events_since(self, n):
            return [(k, e) for k, e in self.events if k > n]

        @property
        def states_received(self):
            self.n += 1
            if self.n == 3:
                self.events.append((2, bus.Event(t=0.02, level="warning", what="fall contact",
                                                 detail="RL_calf touches floor at t=0.020 s")))
            return self.n

        @property
        def state(self):
            return _state(0.01 * self.n, 0.0)

    backend = mission.BusBackend(Client())
    backend.metrics = mission.Metrics()
    backend.advance(lambda s: s.t >= 0.05, 1.0)
    assert backend.metrics.fall_contacts == {"RL_calf": 0.02}
