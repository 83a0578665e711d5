"""server.bus: key expressions, message schemas, validation of commands, the Zenoh config, the asyncio bridge."""

from __future__ import annotations

import asyncio
import json
import math
import threading

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server import bus

# ------------------------------------------------------------------------------------------------- key expressions


def test_key_expressions_follow_design():
    r = "aliengo"
    assert bus.key_state(r) == "quadmanip/aliengo/state"
    assert bus.key_plan(r) == "quadmanip/aliengo/plan"
    assert bus.key_cmd_keypoints(r) == "quadmanip/aliengo/cmd/keypoints"
    assert bus.key_cmd_gripper(r) == "quadmanip/aliengo/cmd/gripper"
    assert bus.key_cmd_sim(r) == "quadmanip/aliengo/cmd/sim"
    assert bus.key_cmd_estop(r) == "quadmanip/aliengo/cmd/estop"
    assert bus.key_cmd_controller(r) == "quadmanip/aliengo/cmd/controller"
    assert bus.key_events(r) == "quadmanip/aliengo/events"
    assert bus.key_q_status(r) == "quadmanip/aliengo/q/status"
    assert bus.key_q_model(r) == "quadmanip/aliengo/q/model"
    assert bus.key_alive(r) == "quadmanip/aliengo/alive/**"
    assert bus.key_alive_sim("spot") == "quadmanip/spot/alive/sim"
    assert bus.key_alive_operator("spot", "ui1") == "quadmanip/spot/alive/operator/ui1"
    assert bus.key_alive_operator("spot") == "quadmanip/spot/alive/operator/*"
    assert bus.key_playback(r) == "quadmanip/aliengo/playback"
    assert bus.key_cmd_playback(r) == "quadmanip/aliengo/cmd/playback"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a?", " a", 3])
def test_bad_robot_names_are_refused(bad):
    with pytest.raises(ValueError, match="robot name"):
        bus.key_state(bad)


def test_unknown_command_kind():
    with pytest.raises(ValueError, match="unknown command kind"):
        bus.key_cmd("aliengo", "dance")
    with pytest.raises(bus.CommandError, match="unknown command kind"):
        bus.parse_command("dance", b"{}")


# ------------------------------------------------------------------------------------------------- messages


def test_design_example_keypoints_message_parses_exactly():
    raw = json.dumps({
        "base": [{"t": 1.0, "position": [0.1, 0.0, 0.38], "quaternion": [1, 0, 0, 0]}],
        "gripper": [{"t": 0.5, "position": [0.4, 0.0, 0.6], "quaternion": [0, 0, 0, 2]},
                    {"t": 1.5, "position": [0.5, 0.0, 0.6], "quaternion": [1, 0, 0, 0], "mode": "screw"}],
        "mode": "smooth", "start": "now"}).encode()
    cmd = bus.parse_command("keypoints", raw, base_position=np.array([0.0, 0.0, 0.38]))
    assert isinstance(cmd, bus.KeypointsCmd)
    assert cmd.mode == "smooth" and cmd.start == "now"
    assert cmd.gripper[0].quaternion == [0.0, 0.0, 0.0, 1.0]  # normalised
    assert cmd.gripper[1].mode == "screw"
    assert bus.parse_command("keypoints", b'{"start": 2.5}', now=2.0).start == 2.5


def test_state_encodes_design_fields_and_round_trips():
    pose = bus.Pose(position=[1.0, 2.0, 3.0], quaternion=[1.0, 0.0, 0.0, 0.0])
    s = bus.State(t=0.5, base=pose, gripper=pose, door_angle=0.1, handle_angle=0.2, q=[0.0] * 3, v=[0.0] * 2,
                  mode="stand", tau=np.arange(3.0))
    d = json.loads(bus.encode(s))
    for f in ("t", "base", "gripper", "door_angle", "handle_angle", "q", "v", "mode"):
        assert f in d
    assert d["base"] == {"position": [1.0, 2.0, 3.0], "quaternion": [1.0, 0.0, 0.0, 0.0]}
    assert d["tau"] == [0.0, 1.0, 2.0]
    assert bus.decode(bus.encode(s), bus.State).base == pose
    ev = json.loads(bus.encode(bus.Event(t=1.0, level="error", what="refused", detail="why")))
    assert {"t", "level", "what", "detail"} <= set(ev)


@pytest.mark.parametrize("typ", list(bus.MESSAGE_TYPES.values()))
def test_every_message_has_a_json_schema(typ):
    sch = bus.schema(typ)
    name = typ.__name__
    assert sch["$defs"][name]["type"] == "object"
    assert sch["$defs"][name]["properties"]


def test_keypoints_schema_restricts_modes_and_quaternion_length():
    sch = bus.schema(bus.KeypointsCmd)["$defs"]
    assert set(sch["KeypointsCmd"]["properties"]["mode"]["enum"]) == {"decoupled", "screw", "smooth"}
    assert sch["Keypoint"]["properties"]["quaternion"]["minItems"] == 4
    assert sch["Keypoint"]["properties"]["quaternion"]["maxItems"] == 4


def test_pose_matrix_round_trip_matches_independent_rotation():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    for _ in range(20):
        R = Rotation.random(random_state=rng)
        X = np.eye(4)
        X[:3, :3] = R.as_matrix()
        X[:3, 3] = rng.normal(size=3)
        p = bus.pose_from_matrix(X)
        x, y, z, w = R.as_quat()
        expected = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        assert np.allclose(p.quaternion, expected, atol=1e-12)
        assert np.allclose(bus.matrix_from_pose(p.position, p.quaternion), X, atol=1e-12)


# ------------------------------------------------------------------------------------------------- refusals

K = lambda t=1.0, pos=(0.1, 0.0, 0.38), q=(1, 0, 0, 0): {"t": t, "position": list(pos), "quaternion": list(q)}

REFUSALS = [
    ("keypoints", b"not json", "not valid JSON"),
    ("keypoints", b"\xff\xfe", "not UTF-8"),
    ("keypoints", b'{"base": [], "mode": "\xed\xa0\x80"}', "not UTF-8"),  # a lone surrogate, in a string
    ("keypoints", b"[1, 2]", "wrong field"),
    ("keypoints", json.dumps({"base": "x"}).encode(), "wrong field"),
    ("keypoints", json.dumps({"base": [{"t": "1", "position": [0, 0, 0.4], "quaternion": [1, 0, 0, 0]}]}).encode(), "wrong field"),
    ("keypoints", json.dumps({"base": [{"t": 1, "position": [0, 0.4], "quaternion": [1, 0, 0, 0]}]}).encode(), "length"),
    ("keypoints", json.dumps({"bse": []}).encode(), "unknown field"),
    ("keypoints", json.dumps({"mode": "spline"}).encode(), "wrong field"),
    ("keypoints", json.dumps({"start": "later"}).encode(), "wrong field"),
    ("keypoints", b'{"base": [{"t": 1e999, "position": [0, 0, 0.4], "quaternion": [1, 0, 0, 0]}]}', "wrong field"),
    ("keypoints", b'{"base": [{"t": NaN, "position": [0, 0, 0.4], "quaternion": [1, 0, 0, 0]}]}', "not valid JSON"),
    ("keypoints", json.dumps({"base": [K(q=(0, 0, 0, 0))]}).encode(), "zero quaternion"),
    ("keypoints", json.dumps({"base": [K(t=-1.0)]}).encode(), "negative"),
    ("keypoints", json.dumps({"base": [K(t=0.0)]}).encode(), "must be > 0"),
    ("keypoints", json.dumps({"base": [K(t=2.0), K(t=1.0)]}).encode(), "not after"),
    ("keypoints", json.dumps({"base": [K(t=1.0), K(t=1.0)]}).encode(), "not after"),
    ("keypoints", json.dumps({"base": [K(t=1e-200)]}).encode(), "less than 1 ms after the start"),
    ("keypoints", json.dumps({"base": [K(t=1.0), K(t=1.0005)]}).encode(), "less than 1 ms after base.0..t = 1.0"),
    ("keypoints", json.dumps({"base": [K(pos=(0, 0, 0.9))]}).encode(), "out of the workspace"),
    ("keypoints", json.dumps({"base": [K(pos=(0, 0, 0.1))]}).encode(), "out of the workspace"),
    ("keypoints", json.dumps({"base": [K(q=(0.7071, 0.7071, 0, 0))]}).encode(), "tilted 90.0 deg"),
    ("keypoints", json.dumps({"base": [K(t=1.0, pos=(0, 0, 0.4)), K(t=1.5, pos=(1.0, 0, 0.4))]}).encode(),
     "2.00 m/s from base.0.: faster"),
    ("keypoints", json.dumps({"gripper": [K(pos=(0.3, 0, -0.3))]}).encode(), "below the floor"),
    ("keypoints", json.dumps({"base": [K(pos=(150.0, 0, 0.4))]}).encode(), "beyond 100"),
    ("keypoints", json.dumps({"gripper": [K(pos=(1.5, 0, 0.4))]}).encode(), "out of reach"),
    ("keypoints", json.dumps({"base": [K(t=i + 1.0) for i in range(1001)]}).encode(), "more than the limit"),
    ("keypoints", b" " * (bus.MAX_PAYLOAD + 1), "larger than the limit"),
    ("keypoints", json.dumps({"start": -1.0}).encode(), "negative sim time"),
    ("gripper", b'{"action": "width"}', "needs a 'width'"),
    ("gripper", b'{"action": "width", "width": 5}', "out of range"),
    ("gripper", b'{"action": "width", "width": 0.2}', "out of range"),  # wider than the fingers open
    ("gripper", b'{"action": "open", "width": 0.01}', "takes no width"),
    ("sim", b'{"action": "speed"}', "needs a 'speed'"),
    ("gripper", b'{"action": "squeeze"}', "wrong field"),
    ("gripper", b'{}', "wrong field"),
    ("sim", b'{"action": "step", "n": 0}', "out of range"),
    ("sim", b'{"action": "speed", "speed": 0}', "out of range"),
    ("sim", b'{"action": "step", "n": 1.5}', "wrong field"),
    ("estop", b'{"action": "maybe"}', "wrong field"),
    # msgspec skips an unknown field's bytes unread, and keeps the last of two values: neither may read as a clear
    ("estop", b'{"action": "clear", "reason": "\xff\xfe"}', "not UTF-8"),
    ("estop", b'{"action": "engage", "action": "clear"}', "appears twice"),
    ("estop", b'{"action": "clear", "why": {"a": 1, "a": 2}}', "appears twice"),
    ("estop", b'{"action": true}', "wrong field"),
    ("controller", b'{}', "sets nothing"),
    ("controller", b'{"gait": "gallop"}', "wrong field"),
    ("controller", b'{"gripper_integral_limit": -1}', "out of range"),
    ("controller", b'{"gripper_integral_limit": 1e6}', "out of range"),
    ("controller", b'{"gripper_integral_limit": NaN}', "not valid JSON"),
    ("controller", b'{"square_up": "yes"}', "wrong field"),
]


def test_keypoints_one_millisecond_apart_are_accepted():
    kps = [K(t=0.001 * (i + 1), pos=(0.0, 0.0, 0.38)) for i in range(20)]
    assert len(bus.parse_command("keypoints", json.dumps({"base": kps}).encode()).base) == 20


@pytest.mark.parametrize("kind,payload,message", REFUSALS, ids=[f"{k}-{m}-{i}" for i, (k, _, m) in enumerate(REFUSALS)])
def test_malformed_commands_are_refused_with_a_named_problem(kind, payload, message):
    with pytest.raises(bus.CommandError, match=message):
        bus.parse_command(kind, payload, base_position=np.array([0.0, 0.0, 0.38]), now=0.0)


def test_estop_takes_extra_fields_and_the_width_range_is_the_grippers():
    """An e-stop must not fail on form (a sender's reason is ignored, not refused); the widths the bus takes
    are the ones the fingers can make."""
    from server.sim_node import GRIPPER_OPEN_WIDTH

    assert bus.parse_command("estop", b'{"action": "engage", "reason": "x"}').action == "engage"
    assert bus.WIDTH_RANGE == (0.0, pytest.approx(GRIPPER_OPEN_WIDTH))


def test_command_error_is_a_value_error():
    assert issubclass(bus.CommandError, ValueError)


def test_start_in_the_past_is_refused():
    with pytest.raises(bus.CommandError, match="in the past"):
        bus.parse_command("keypoints", b'{"start": 1.0}', now=3.0)


def test_gripper_reach_follows_the_base_keypoints():
    """The gripper may go 1.2 m forward if the base walks 0.5 m forward by then (reach from the base there)."""
    ok = {"base": [K(t=2.0, pos=(0.5, 0, 0.38))], "gripper": [K(t=2.0, pos=(1.2, 0, 0.5))]}
    bus.parse_command("keypoints", json.dumps(ok).encode(), base_position=np.array([0.0, 0.0, 0.38]))
    early = {"base": [K(t=2.0, pos=(0.5, 0, 0.38))], "gripper": [K(t=0.2, pos=(1.2, 0, 0.5))]}
    with pytest.raises(bus.CommandError, match="out of reach"):
        bus.parse_command("keypoints", json.dumps(early).encode(), base_position=np.array([0.0, 0.0, 0.38]))


def test_base_turns_and_gripper_moves_faster_than_the_robot_can_are_refused():
    """Mean rates between consecutive keypoints, and from the pose now when it is given: the base turns at most
    BASE_TURN_RATE_MAX, the gripper moves at most GRIPPER_SPEED_MAX and turns at most GRIPPER_TURN_RATE_MAX."""
    def yaw(a: float) -> tuple[float, float, float, float]:
        return (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))

    base = np.array([0.0, 0.0, 0.38])
    now = {"base_position": base, "base_quaternion": [1.0, 0.0, 0.0, 0.0],
           "gripper_position": np.array([0.3, 0.0, 0.6]), "gripper_quaternion": [1.0, 0.0, 0.0, 0.0]}

    def parse(cmd: dict, **pose) -> bus.KeypointsCmd:
        return bus.parse_command("keypoints", json.dumps(cmd).encode(), **pose)

    turn = bus.BASE_TURN_RATE_MAX
    parse({"base": [K(t=1.0, pos=base, q=yaw(0.99 * turn))]}, **now)  # just under the limit, from now
    with pytest.raises(bus.CommandError, match=r"base\[0\] turns at .* from its orientation now"):
        parse({"base": [K(t=1.0, pos=base, q=yaw(1.01 * turn))]}, **now)
    two = {"base": [K(t=1.0, pos=base), K(t=1.5, pos=base, q=yaw(0.6 * turn))]}  # 1.2x the limit in the second
    with pytest.raises(bus.CommandError, match=r"base\[1\] turns at 1\.80 rad/s from base\[0\]"):
        parse(two)
    parse({"base": [K(t=1.0, pos=base, q=yaw(math.pi))]})  # a half turn in 1 s, from an unknown orientation
    # with a later start the plan begins where the running one will be then: no rates from the pose now
    later = {"base": [K(t=0.1, pos=(0.3, 0.0, 0.38), q=yaw(math.pi))], "start": 5.0}
    parse(later, now=1.0, **now)
    with pytest.raises(bus.CommandError, match="from its position now"):
        parse({**later, "start": "now"}, now=1.0, **now)
    speed = bus.GRIPPER_SPEED_MAX
    parse({"gripper": [K(t=0.2, pos=(0.3, 0.2 * 0.99 * speed, 0.6))]}, **now)
    with pytest.raises(bus.CommandError, match=rf"gripper\[0\] is {1.01 * speed:.2f} m/s from its pose now"):
        parse({"gripper": [K(t=0.2, pos=(0.3, 0.2 * 1.01 * speed, 0.6))]}, **now)
    zigzag = {"gripper": [K(t=0.001 * (i + 1), pos=(0.3, 0.4 * (i % 2), 0.6)) for i in range(4)]}
    with pytest.raises(bus.CommandError, match=r"gripper\[1\] is 400\.00 m/s from gripper\[0\]"):
        parse(zigzag)
    spin = bus.GRIPPER_TURN_RATE_MAX
    parse({"gripper": [K(t=0.25, pos=(0.3, 0.0, 0.6), q=yaw(0.25 * 0.99 * spin))]}, **now)  # turns under pi
    with pytest.raises(bus.CommandError, match=r"gripper\[0\] turns at .* from its pose now"):
        parse({"gripper": [K(t=0.25, pos=(0.3, 0.0, 0.6), q=yaw(0.25 * 1.01 * spin))]}, **now)
    # the turn is the rotation's angle whichever sign the quaternion has
    parse({"gripper": [K(t=0.01, pos=(0.3, 0.0, 0.6), q=(-1.0, 0.0, 0.0, 0.0))]}, **now)
    # the door mission's own key poses, all in one command as the browser's door preset sends them, pass
    import models
    from planner import door as door_planner
    from server.door_mission import MISSION_PLAN
    from server.ui_node import _door_plan_to_command

    for door in (models.DoorParams(), models.DoorParams(width=1.0, handle_height=0.95)):
        preset = _door_plan_to_command(door_planner.door_plan(models.door_geometry(door), **MISSION_PLAN))
        bus.parse_command("keypoints", bus.encode(preset))


def test_quaternions_are_normalised():
    cmd = bus.parse_command("keypoints", json.dumps({"gripper": [K(q=(0, 3, 0, 4))]}).encode())
    assert cmd.gripper[0].quaternion == pytest.approx([0.0, 0.6, 0.0, 0.8])
    cmd = bus.parse_command("keypoints", json.dumps({"base": [K(q=(0, 0, 0, 4))]}).encode())  # a base turns only
    assert cmd.base[0].quaternion == pytest.approx([0.0, 0.0, 0.0, 1.0])


_json = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=8),
                     lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                     max_leaves=12)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(sorted(bus.COMMAND_TYPES)), payload=st.binary(max_size=200) | _json.map(
    lambda v: json.dumps(v).encode()))
def test_fuzzed_bytes_never_raise_anything_but_command_error(kind, payload):
    try:
        cmd = bus.parse_command(kind, payload, base_position=np.zeros(3), now=0.0)
    except bus.CommandError as e:
        assert str(e)
    else:
        assert isinstance(cmd, bus.COMMAND_TYPES[kind])


# ------------------------------------------------------------------------------------------------- zenoh config


def test_config_is_loopback_peer_without_multicast():
    c = bus.make_config()
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    (ep,) = json.loads(c.get_json("listen/endpoints"))
    assert ep.startswith("tcp/127.0.0.1:") and int(ep.rsplit(":", 1)[1]) > 0
    c2 = bus.make_config(listen=["tcp/127.0.0.1:7447"], connect="tcp/127.0.0.1:7448")
    assert json.loads(c2.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c2.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7448"]
    with pytest.raises(ValueError, match="not a Zenoh endpoint"):
        bus.make_config(connect=["127.0.0.1"])


def test_config_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{mode: "peer", scouting: {multicast: {enabled: false}}, listen: {endpoints: ["tcp/127.0.0.1:7999"]}}')
    c = bus.make_config(config_file=str(f))
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]


def test_to_loop_hands_samples_to_the_loop_thread():
    class FakePayload:
        def to_bytes(self):
            return b"payload"

    class FakeSample:
        key_expr = "quadmanip/aliengo/cmd/sim"
        payload = FakePayload()

    got = []

    async def main():
        loop = asyncio.get_running_loop()
        cb = bus.to_loop(loop, lambda k, p: got.append((k, p, threading.get_ident())))
        t = threading.Thread(target=cb, args=(FakeSample(),))
        t.start()
        t.join()
        await asyncio.sleep(0.01)
        return threading.get_ident()

    loop_thread = asyncio.run(main())
    assert got == [("quadmanip/aliengo/cmd/sim", b"payload", loop_thread)]


def test_pub_sub_and_query_between_two_sessions():
    ep = bus.free_endpoint()
    with bus.open_session(listen=[ep]) as a, bus.open_session(connect=[ep]) as b:
        got = []
        ev = threading.Event()
        sub = a.declare_subscriber(bus.key_events("t1"), lambda s: (got.append(s.payload.to_bytes()), ev.set()))

        def on_query(q):
            q.reply(q.key_expr, bus.encode(bus.Event(t=2.0, level="info", what="status")))

        qa = a.declare_queryable(bus.key_q_status("t1"), on_query)
        import time

        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            b.put(bus.key_events("t1"), bus.encode(bus.Event(t=1.0, level="info", what="hello")))
            ev.wait(0.1)
        assert bus.decode(got[0], bus.Event).what == "hello"
        assert bus.query_one(b, bus.key_q_status("t1"), bus.Event, timeout=5.0).what == "status"
        sub.undeclare()
        qa.undeclare()


def test_playback_messages_live_in_the_bus_and_states_say_where_they_come_from():
    from server import recorder

    assert recorder.PlaybackCmd is bus.PlaybackCmd and recorder.PlaybackStatus is bus.PlaybackStatus
    assert bus.MESSAGE_TYPES["playback"] is bus.PlaybackStatus and bus.MESSAGE_TYPES["cmd_playback"] is bus.PlaybackCmd
    cmd = bus.decode(b'{"action": "seek", "t": 1.5}', bus.PlaybackCmd)
    assert cmd.action == "seek" and cmd.t == 1.5
    with pytest.raises(msgspec.ValidationError, match="warp"):
        bus.decode(b'{"action": "warp"}', bus.PlaybackCmd)
    with pytest.raises(msgspec.ValidationError, match="unknown"):
        bus.decode(b'{"action": "pause", "when": 1}', bus.PlaybackCmd)
    with pytest.raises(bus.CommandError, match="unknown command kind"):
        bus.parse_command("playback", b'{"action": "pause"}')  # not a sim command
    pose = bus.Pose(position=[0.0, 0.0, 0.0], quaternion=[1.0, 0.0, 0.0, 0.0])
    st = bus.State(t=0.0, base=pose, gripper=pose, door_angle=0.0, handle_angle=0.0, q=[], v=[], mode="stand")
    assert json.loads(bus.encode(st))["source"] == "live"
    status = bus.Status(robot="a", t=0.0, mode="stand", paused=False, estop=False, speed=1.0, fast=False,
                        physics_hz=1000.0, control_hz=500.0, state_hz=100.0)
    assert status.source == "live"
    assert bus.decode(b'{"file": "f", "t": 0, "t_start": 0, "t_end": 1}', bus.PlaybackStatus).source == "playback"
