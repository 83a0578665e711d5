"""Playback on the bus, bit-exact re-simulation (--verify), tamper detection, branching."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time

import msgspec
import numpy as np
import pytest
from mcap.records import Message
from mcap.writer import CompressionType, Writer

from server import bus
from server import playback as P
from server import recorder as R
from server.sim_node import Simulation, SimNode

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _reach_cmd(sim: Simulation, dx: float, dz: float, dt: float) -> bus.KeypointsCmd:
    """Move the gripper by (dx, 0, dz) in the world in ``dt`` seconds, keeping its orientation."""
    X = sim.gripper_matrix()
    pose = bus.pose_from_matrix(X)
    p = [X[0, 3] + dx, X[1, 3], X[2, 3] + dz]
    return bus.KeypointsCmd(gripper=[bus.Keypoint(t=dt, position=p, quaternion=pose.quaternion)])


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    """A recorded in-process session: stand, a gripper keypoint command, an e-stop, a refused command."""
    path = str(tmp_path_factory.mktemp("rec") / "session.mcap")
    sim = Simulation()
    g0 = sim.gripper_matrix()[:3, 3].copy()
    rec = R.SimulationRecorder(sim, path, metadata={"seeds": {"test": 0}}).start()
    rec.step(40)
    rec.apply(_reach_cmd(sim, 0.06, 0.06, 0.2))
    rec.step(200)
    rec.apply(bus.EstopCmd(action="engage", source="test"))
    with pytest.raises(ValueError, match="e-stop"):
        rec.apply(bus.GripperCmd(action="close"))
    rec.step(60)
    rec.close()
    g1 = sim.gripper_matrix()[:3, 3].copy()
    return {"path": path, "moved": float(np.linalg.norm(g1 - g0)), "final_mode": sim.mode}


def test_verify_passes_bit_exact_with_keypoints_and_estop(session_file):
    assert session_file["final_mode"] == "estop"
    assert session_file["moved"] > 0.02  # the plan moved the gripper: the commands mattered
    rep = P.verify(session_file["path"])
    assert rep.ok, rep.problems
    assert rep.max_divergence == 0.0 and rep.fullstate_max_divergence == 0.0
    assert rep.states_compared == 31 and rep.fullstates_compared == 3  # 0.3 s at 100 Hz; 0.1, 0.2, 0.3 s
    assert rep.commands_applied == 2  # the refused gripper command is not re-applied
    r = P.Recording.load(session_file["path"])
    assert [a.obj.kind for a in r.of("applied")] == ["keypoints", "estop", "gripper"]
    assert [a.obj.accepted for a in r.of("applied")] == [True, True, False]
    assert r.of("state")[-1].obj.mode == "estop"


def test_verify_cli_exit_codes(session_file, tmp_path):
    code = "import sys; from server.playback import main; sys.exit(main(sys.argv[1:]))"
    ok = subprocess.run([sys.executable, "-c", code, session_file["path"], "--verify"], cwd=ROOT,
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    report = json.loads(ok.stdout.strip().splitlines()[-1])
    assert report["ok"] and report["max_divergence"] == 0.0
    bad = _tampered(session_file["path"], tmp_path / "bad.mcap", _bump_state_q)
    no = subprocess.run([sys.executable, "-c", code, bad, "--verify"], cwd=ROOT, capture_output=True, text=True,
                        timeout=300)
    assert no.returncode == 1 and json.loads(no.stdout.strip().splitlines()[-1])["ok"] is False


# -- tampering ----------------------------------------------------------------------------------------------


def _tampered(src: str, dst, edit) -> str:
    """Copy a recording record by record; ``edit(topic, index_on_topic, data) -> bytes | None`` may change a
    message's JSON or drop it (None)."""
    res = R.read_recording(src, keep_records=True)
    seen: dict[str, int] = {}
    topics = {}
    with open(dst, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start()
        sids, cids = {}, {}
        from mcap.records import Channel, Metadata, Schema

        for rec in res._raw:
            if isinstance(rec, Schema) and rec.id not in sids:
                sids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in cids:
                cids[rec.id] = w.register_channel(rec.topic, rec.message_encoding, sids[rec.schema_id])
                topics[rec.id] = rec.topic
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Message):
                topic = topics[rec.channel_id]
                k = seen.get(topic, 0)
                seen[topic] = k + 1
                data = edit(topic, k, rec.data)
                if data is not None:
                    w.add_message(cids[rec.channel_id], rec.log_time, data, rec.publish_time, rec.sequence)
        w.finish()
    return str(dst)


def _bump_state_q(topic, k, data):
    """State number 20: q[9] (a leg joint) one ulp larger."""
    if topic.endswith("/state") and k == 20:
        d = msgspec.json.decode(data)
        d["q"][9] = float(np.nextafter(d["q"][9], np.inf))
        return msgspec.json.encode(d)
    return data


def _move_keypoint(topic, k, data):
    """The applied keypoints command asks for a gripper 1 mm higher."""
    if topic.endswith("/applied"):
        d = msgspec.json.decode(data)
        if d["kind"] == "keypoints":
            d["cmd"]["gripper"][0]["position"][2] += 0.001
            return msgspec.json.encode(d)
    return data


def _drop_state(topic, k, data):
    return None if topic.endswith("/state") and k == 12 else data


def _later_estop(topic, k, data):
    """The e-stop applied 10 ms later than it was."""
    if topic.endswith("/applied"):
        d = msgspec.json.decode(data)
        if d["kind"] == "estop":
            d["t"] = d["t"] + 0.01
            return msgspec.json.encode(d)
    return data


def test_untouched_copy_still_verifies(session_file, tmp_path):
    """The tampering helper itself changes nothing when told to change nothing."""
    same = _tampered(session_file["path"], tmp_path / "same.mcap", lambda topic, k, data: data)
    assert P.verify(same).ok


@pytest.mark.parametrize("edit, expect", [
    (_bump_state_q, "q[9]"),
    (_move_keypoint, None),
    (_drop_state, "missing"),
    (_later_estop, None),
])
def test_verify_fails_when_tampered(session_file, tmp_path, edit, expect):
    bad = _tampered(session_file["path"], tmp_path / "bad.mcap", edit)
    rep = P.verify(bad)
    assert not rep.ok
    if expect == "q[9]":
        assert rep.worst_field == "q[9]" and rep.worst_t == pytest.approx(0.2) and 0 < rep.max_divergence < 1e-12
    elif expect == "missing":
        assert any("missing" in p for p in rep.problems)
    else:
        assert rep.max_divergence > 0.0


def test_verify_refuses_a_recording_without_initial_state(tmp_path):
    path = tmp_path / "bare.mcap"
    with R.McapSink(path) as sink:
        sink.put_message("events", bus.Event(t=0.0, level="info", what="x"))
    with pytest.raises(ValueError, match="initial full state"):
        P.verify(str(path))


# -- a session recorded from the bus ------------------------------------------------------------------------


def _run_driven(node: SimNode, sim: Simulation, session, duration: float, commands: list) -> None:
    """Run ``node`` for ``duration`` s of sim time while a second peer (``session``) puts ``commands``, each
    (sim time, key, payload), in order, as soon as the sim reaches its time."""
    def operator() -> None:
        for t, key, payload in commands:
            while sim.t < t:
                time.sleep(0.002)
            session.put(key, payload)

    th = threading.Thread(target=operator)
    th.start()
    asyncio.run(node.run(duration=duration))
    th.join()


def _wait_for(cond, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.002)


def _run_operated(node: SimNode, operator) -> None:
    """Run ``node`` until ``operator`` (in a thread, a second peer's doings) returns, then stop it."""
    def run() -> None:
        try:
            operator()
        finally:
            node.stop()

    th = threading.Thread(target=run)
    th.start()
    asyncio.run(node.run())
    th.join()


@pytest.mark.e2e
def test_bus_recording_of_a_sim_node_verifies(tmp_path):
    """A sim node (fast) with --record, driven by a second peer: keypoints, a refused command, e-stop."""
    path = str(tmp_path / "bus.mcap")
    ep = bus.free_endpoint()
    sim = Simulation()
    cmd = _reach_cmd(sim, 0.05, 0.05, 0.2)
    with bus.open_session(listen=[ep]) as s1, bus.open_session(connect=[ep]) as s2:
        recorder = R.start_embedded(s1, "aliengo", path, sim=sim)
        node = SimNode(sim, s1, "aliengo", fast=True)

        _run_driven(node, sim, s2, 0.4, [(0.05, bus.key_cmd_keypoints(), bus.encode(cmd)),
                                         (0.25, bus.key_cmd_gripper(), b'{"action": "squeeze"}'),
                                         (0.25, bus.key_cmd_estop(), bus.encode(bus.EstopCmd(action="engage")))])
        time.sleep(0.3)
        recorder.close()
    r = P.Recording.load(path)
    assert r.complete
    kinds = [(a.obj.kind, a.obj.accepted) for a in r.of("applied")]
    assert ("keypoints", True) in kinds and ("estop", True) in kinds and ("gripper", False) in kinds
    rep = P.verify(r)
    assert rep.ok, rep.problems
    assert rep.max_divergence == 0.0 and rep.states_compared >= 35 and rep.commands_applied == 2


@pytest.mark.e2e
def test_a_bus_recorder_of_a_door_sim_node_rebuilds_the_door_simulation(tmp_path):
    """``quadmanip record`` (a Recorder that only listens) of a node running the door world, the robot walking:
    the node describes its simulation in q/model, so the re-simulation is the same class and bit exact."""
    from server.door_mission import DoorSimulation

    path = str(tmp_path / "bus_door.mcap")
    ep = bus.free_endpoint()
    sim = DoorSimulation()
    x, y, z = sim.base_matrix()[:3, 3]
    walk = bus.KeypointsCmd(base=[bus.Keypoint(t=0.4, position=[x + 0.15, y, z], quaternion=[1.0, 0.0, 0.0, 0.0])])
    with bus.open_session(listen=[ep]) as s1, bus.open_session(connect=[ep]) as s2:
        recorder = R.Recorder(s2, "aliengo", path, {"recorded_by": "test"}).start(handle_sigterm=False)
        time.sleep(0.5)  # the recorder's subscription reaches the node before its first state
        node = SimNode(sim, s1, "aliengo", fast=True)

        _run_driven(node, sim, s2, 0.5, [(0.05, bus.key_cmd_keypoints(), bus.encode(walk))])
        time.sleep(0.5)
        recorder.close()
    r = P.Recording.load(path)
    assert "simulation" not in r.metadata and r.model is not None
    assert r.model.simulation["class"] == "server.door_mission:DoorSimulation"
    assert type(P.make_simulation(r)) is DoorSimulation
    rep = P.verify(r)
    assert rep.ok, rep.problems
    assert rep.max_divergence == 0.0 and rep.commands_applied == 1


def test_verify_fails_a_damaged_recording_and_notes_one_cut_short(session_file, tmp_path):
    data = open(session_file["path"], "rb").read()
    damaged = tmp_path / "damaged.mcap"
    at = len(data) // 3
    damaged.write_bytes(data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:])
    rep = P.verify(str(damaged))
    assert not rep.ok and any("damaged" in p for p in rep.problems)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:2 * len(data) // 3])
    rep = P.verify(str(cut))
    assert rep.ok and any("ends early" in n for n in rep.notes), (rep.problems, rep.notes)


@pytest.mark.e2e
def test_bus_recording_across_a_reset_verifies(tmp_path):
    """A sim node (fast) recorded from the bus, reset mid-plan by a second peer, then given a new plan: the
    reset's applied record carries the time before it, states resume at t = 0 every 10 ms, verify is exact."""
    path = str(tmp_path / "bus_reset.mcap")
    ep = bus.free_endpoint()
    sim = Simulation()
    first = _reach_cmd(sim, 0.05, 0.05, 0.2)
    second = _reach_cmd(sim, -0.03, 0.02, 0.1)
    with bus.open_session(listen=[ep]) as s1, bus.open_session(connect=[ep]) as s2:
        recorder = R.start_embedded(s1, "aliengo", path, sim=sim)
        node = SimNode(sim, s1, "aliengo", fast=True)

        def operator() -> None:
            _wait_for(lambda: sim.t >= 0.05)
            s2.put(bus.key_cmd_keypoints(), bus.encode(first))
            _wait_for(lambda: sim.t >= 0.15)
            s2.put(bus.key_cmd_sim(), b'{"action": "reset"}')
            # after the reset the clock restarts: wait until it is past 0.05 s again (and below the
            # pre-reset 0.15 s, so a not-yet-rewound clock does not satisfy it)
            _wait_for(lambda: sim.resets >= 1 and 0.05 <= sim.t < 0.15)
            s2.put(bus.key_cmd_keypoints(), bus.encode(second))
            _wait_for(lambda: sim.resets >= 1 and sim.plan_id >= 2 and sim.t >= 0.2)

        _run_operated(node, operator)
        time.sleep(0.3)
        recorder.close()
    r = P.Recording.load(path)
    applied = [(a.obj.kind, a.t) for a in r.of("applied") if a.obj.accepted]
    assert [k for k, _ in applied] == ["keypoints", "sim", "keypoints"], applied
    t_reset = applied[1][1]
    assert t_reset >= 0.15 and applied[2][1] >= 0.05
    states = r.of("state")
    i = next(j for j in range(1, len(states)) if states[j].t < states[j - 1].t)  # the clock went back
    assert states[i - 1].t <= t_reset and states[i].t == 0.0  # the state at t = 0 right after the reset
    assert np.allclose(np.diff([e.t for e in states[i:i + 10]]), 0.01)
    assert [e.tau for e in states] == sorted(e.tau for e in states)
    rep = P.verify(r)
    assert rep.ok, rep.problems
    assert rep.max_divergence == 0.0 and rep.commands_applied == 3


@pytest.mark.e2e
def test_a_recording_joined_mid_session_verifies_from_its_first_reset(tmp_path):
    """A recorder that joins a running node (its first full state a periodic one) cannot re-simulate what came
    before a reset, but from a reset on (as a door mission on the bus does: pause, reset, steps) the run is
    defined: verify is exact from there and says what it left out. Without a reset it stays a problem."""
    plan = _reach_cmd(Simulation(), 0.04, 0.03, 0.2)

    def record(path: str, reset: bool) -> P.Recording:
        ep = bus.free_endpoint()
        sim = Simulation()
        with bus.open_session(listen=[ep]) as s1, bus.open_session(connect=[ep]) as s2:
            node = SimNode(sim, s1, "aliengo", fast=True)
            recorder = None

            def operator() -> None:
                nonlocal recorder
                _wait_for(lambda: sim.t >= 0.3)
                recorder = R.Recorder(s2, "aliengo", path, {}).start(handle_sigterm=False)
                _wait_for(lambda: sim.t >= 0.55)
                if reset:
                    s2.put(bus.key_cmd_sim(), b'{"action": "reset"}')
                    _wait_for(lambda: sim.resets >= 1 and 0.05 <= sim.t < 0.3)
                s2.put(bus.key_cmd_keypoints(), bus.encode(plan))
                _wait_for(lambda: sim.plan_id >= 1 and sim.t >= (0.3 if reset else 0.85))

            _run_operated(node, operator)
            time.sleep(0.3)
            recorder.close()
        return P.Recording.load(path)

    r = record(str(tmp_path / "joined_reset.mcap"), reset=True)
    assert r.of("fullstate")[0].obj.reason == "periodic"
    rep = P.verify(r)
    assert rep.ok, rep.problems
    assert rep.max_divergence == 0.0 and rep.commands_applied == 2 and rep.states_compared >= 20
    assert "verified from its first reset on" in rep.notes[0]
    rep = P.verify(record(str(tmp_path / "joined.mcap"), reset=False))
    assert not rep.ok and "starts mid-session" in rep.problems[0]


# -- branching -----------------------------------------------------------------------------------------------


def test_branch_reproduces_the_state_at_any_time_and_continues_live(session_file):
    r = P.Recording.load(session_file["path"])
    states = r.of("state")
    for e in (states[3], states[13], states[22], states[27]):  # before, during the plan, after the e-stop
        sim = P.branch(r, e.tau)
        assert sim.t == e.t
        now = sim.state()
        assert now.q == e.obj.q and now.v == e.obj.v and now.mode == e.obj.mode
    # continue live from the middle of the plan with a different command: the future changes
    e = states[13]
    sim = P.branch(r, e.tau)
    sim.apply(_reach_cmd(sim, -0.05, 0.0, 0.2))
    sim.step(100)
    recorded_later = states[23].obj
    assert sim.t == recorded_later.t and sim.mode == "track"
    assert np.linalg.norm(np.subtract(sim.state().gripper.position, recorded_later.gripper.position)) > 0.02


def test_branch_from_checkpoint_restores_the_recorded_full_state(session_file):
    r = P.Recording.load(session_file["path"])
    ck = [e for e in r.of("fullstate") if e.obj.reason == "periodic"][1]
    sim = P.branch(r, ck.tau + 0.005, exact=False)
    assert sim.t == ck.t
    assert sim.get_full_state().tolist() == ck.obj.state
    with pytest.raises(ValueError, match="outside"):
        P.branch(r, r.t_end + 1.0)
    with pytest.raises(ValueError, match="outside"):
        P.branch(r, float("nan"))


# -- playback on the bus -------------------------------------------------------------------------------------


@pytest.mark.e2e
def test_playback_is_received_by_a_separate_client(session_file):
    r = P.Recording.load(session_file["path"])
    n_states = len(r.of("state"))
    ep = bus.free_endpoint()
    code = ("import sys; from server.playback import main; "
            f"sys.exit(main([{session_file['path']!r}, '--listen', {ep!r}, '--speed', '0.5', '--paused', '--once']))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    got: list[tuple[float, dict]] = []
    status: list[dict] = []
    events: list[dict] = []
    try:
        assert "playing" in proc.stdout.readline()
        with bus.open_session(connect=[ep]) as s:
            s.declare_subscriber(bus.key_state(), lambda smp: got.append((time.monotonic(), msgspec.json.decode(smp.payload.to_bytes()))))
            s.declare_subscriber(R.key("aliengo", "playback"), lambda smp: status.append(msgspec.json.decode(smp.payload.to_bytes())))
            s.declare_subscriber(bus.key_events(), lambda smp: events.append(msgspec.json.decode(smp.payload.to_bytes())))
            deadline = time.monotonic() + 10
            while not status and time.monotonic() < deadline:
                time.sleep(0.05)
            assert status and status[-1]["paused"] and status[-1]["source"] == "playback"
            assert status[-1]["t_start"] == 0.0 and status[-1]["t_end"] == pytest.approx(0.3)
            model = bus.query_one(s, bus.key_q_model(), bus.ModelDescription)
            assert "door_leaf" in model.bodies
            got.clear()
            s.put(R.key("aliengo", "cmd/playback"), b'{"action": "seek", "t": 0.1}')
            s.put(R.key("aliengo", "cmd/playback"), b'{"action": "warp"}')
            time.sleep(0.5)
            assert got and got[-1][1]["t"] == pytest.approx(0.1)  # seek shows that moment at once
            assert any(e["level"] == "error" and "warp" in e["detail"] for e in events)
            got.clear()
            s.put(bus.key_cmd_sim(), b'{"action": "reset"}')  # the UI's reset button: back to the start
            s.put(R.key("aliengo", "cmd/playback"), b'{"action": "resume"}')
            deadline = time.monotonic() + 10
            while not (status and status[-1].get("finished")) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert status[-1]["finished"]
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    played = [(w, m) for w, m in got if w >= got[0][0]]
    ts = [m["t"] for _, m in played]
    assert ts == sorted(ts) and ts[-1] == pytest.approx(0.3)
    assert all(m["source"] == "playback" for _, m in played)
    assert len(played) >= n_states - 1  # from the start again (the seek's state may come first)
    # the original timing at half speed: 0.3 s of sim took about 0.6 s of wall time
    first = next(w for w, m in played if m["t"] < 0.015)
    wall = played[-1][0] - first
    assert wall > 0.45  # paced, not dumped: at least the half-speed duration (a loaded machine only adds)
    assert [m["q"] for _, m in played[-5:]] == [e.obj.q for e in r.of("state")[-5:]]


def test_player_refuses_bad_speed(session_file):
    r = P.Recording.load(session_file["path"])
    with pytest.raises(ValueError, match="speed"):
        P.Player(None, r, speed=0.0)
    assert P.mark_playback(b'{"t":1.0}') == b'{"source":"playback","t":1.0}'
    assert msgspec.json.decode(P.mark_playback(b'{"t":1.0,"source":"live"}')) == {"t": 1.0, "source": "playback"}


@pytest.mark.e2e
def test_takeover_from_a_playback_continues_live_from_that_moment(session_file):
    """cmd/playback takeover at t: the player stops, hands over a Simulation at exactly that recorded state."""
    r = P.Recording.load(session_file["path"])
    target = r.of("state")[15]
    handed: list = []
    ep = bus.free_endpoint()
    with bus.open_session(listen=[ep]) as s1, bus.open_session(connect=[ep]) as s2:
        status: list[dict] = []
        s2.declare_subscriber(R.key("aliengo", "playback"), lambda smp: status.append(msgspec.json.decode(smp.payload.to_bytes())))
        player = P.Player(s1, r, on_takeover=handed.append).start()
        time.sleep(0.3)
        s2.put(R.key("aliengo", "cmd/playback"), msgspec.json.encode({"action": "takeover", "t": target.tau}))
        assert player.wait(30)
        player.close()
        time.sleep(0.2)
    assert len(handed) == 1
    sim = handed[0]
    assert sim.t == target.t and sim.state().q == target.obj.q and sim.mode == "track"
    assert status and status[-1]["source"] == "live"
    sim.apply(bus.EstopCmd(action="engage"))  # the operator goes on from there
    sim.step(10)
    assert sim.mode == "estop"


def test_export_viser_replay(session_file, tmp_path):
    import struct

    import zstandard

    out = tmp_path / "replay.viser"
    n = P.export_viser(session_file["path"], out, fps=20)
    assert n == 7  # 0.3 s of states at 20 frames per second: t = 0, 0.05, ..., 0.3
    data = out.read_bytes()
    size = struct.unpack("<Q", data[:8])[0]  # viser's format: payload length, then a zstd frame
    payload = zstandard.ZstdDecompressor().decompress(data[8:], max_output_size=size)
    assert len(payload) == size and b"door_leaf" in payload
    with pytest.raises(ValueError, match="fps"):
        P.export_viser(session_file["path"], tmp_path / "x.viser", fps=0)


def test_verify_and_branch_across_a_reset(tmp_path):
    """A reset turns the sim clock back: the timeline keeps going, verify and branch still match exactly."""
    path = str(tmp_path / "reset.mcap")
    sim = Simulation()
    rec = R.SimulationRecorder(sim, path).start()
    rec.apply(_reach_cmd(sim, 0.05, 0.05, 0.2))
    rec.step(120)
    rec.apply(bus.SimCmd(action="reset"))
    assert sim.t == 0.0
    rec.apply(_reach_cmd(sim, -0.04, 0.03, 0.2))
    rec.step(80)
    rec.close()
    r = P.Recording.load(path)
    taus = [e.tau for e in r.of("state")]
    assert taus == sorted(taus) and r.t_end == pytest.approx(0.2)  # 0.12 s, then 0.08 s after the reset
    rep = P.verify(r)
    assert rep.ok, rep.problems
    assert rep.max_divergence == 0.0 and rep.commands_applied == 3 and rep.states_compared == 22
    after = [e for e in r.of("state") if e.tau > 0.15][0]  # in the second segment
    b = P.branch(r, after.tau)
    assert b.t == after.t and b.state().q == after.obj.q
    bad = _tampered(path, tmp_path / "bad.mcap", _move_keypoint)  # the first plan, before the reset
    assert P.verify(bad).max_divergence > 0.0


def test_play_refuses_a_file_that_is_not_a_recording(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert P.main([str(junk), "--verify"]) == 2
    assert P.main([str(junk)]) == 2
    assert P.main([str(tmp_path / "missing.mcap")]) == 2
    assert P.main([str(tmp_path), "--verify"]) == 2  # a folder
    other = tmp_path / "other.mcap"  # an MCAP whose state channel carries another tool's messages
    with open(other, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("State", "jsonschema", b"{}")
        cid = w.register_channel("quadmanip/aliengo/state", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b'{"t": 0.0, "speed": 3}')
        w.finish()
    assert P.main([str(other), "--verify"]) == 2


def test_a_reset_between_two_states_is_replayed_at_its_own_time(tmp_path):
    """A reset at 0.125 s (between the states at 0.12 and 0.13): its applied record says 0.125, the timeline
    loses nothing (0.125 + 0.08 s), and verify and branch re-run it exactly."""
    path = str(tmp_path / "reset125.mcap")
    sim = Simulation()
    rec = R.SimulationRecorder(sim, path).start()
    rec.apply(_reach_cmd(sim, 0.05, 0.05, 0.2))
    rec.step(125)
    rec.apply(bus.SimCmd(action="reset"))
    rec.apply(_reach_cmd(sim, -0.04, 0.03, 0.2))
    rec.step(80)
    rec.close()
    r = P.Recording.load(path)
    reset = [e for e in r.of("applied") if e.obj.kind == "sim"]
    assert len(reset) == 1 and reset[0].t == pytest.approx(0.125, abs=1e-12)
    assert r.t_end == pytest.approx(0.205, abs=1e-9)
    seg = P._segments(r.entries[P._start_index(r):])[0]
    assert P._is_reset(seg[-1]) and P._reset_time(seg) == reset[0].t
    rep = P.verify(r)
    assert rep.ok, rep.problems
    assert rep.max_divergence == 0.0 and rep.commands_applied == 3
    after = [e for e in r.of("state") if e.tau > 0.17][0]
    b = P.branch(r, after.tau)
    assert b.t == after.t and b.state().q == after.obj.q


def test_playback_marks_states_and_status_as_playback(session_file):
    r = P.Recording.load(session_file["path"])
    raw = r.of("state")[5].msg.data
    assert bus.decode(raw, bus.State).source == "live"
    marked = bus.decode(P.mark_playback(raw), bus.State)
    assert marked.source == "playback" and marked.q == bus.decode(raw, bus.State).q
    player = P.Player(None, r)
    assert player._playback_node_status().source == "playback" and player._status().source == "playback"


@pytest.mark.parametrize("entry,what", [({"class": "os:system"}, "simulation class"),
                                        ({"controller": "subprocess:Popen"}, "controller class")])
def test_a_recording_naming_code_outside_quadmanip_is_refused(entry, what):
    """A recording is data: make_simulation imports only quadmanip's own simulation and controller classes."""
    rec = P.Recording(path="x.mcap", robot="aliengo", metadata={"simulation": entry}, initial=None, entries=[],
                      model=None, status=None, complete=True, stopped_by="")
    with pytest.raises(ValueError, match=f"{what} .* is not one of quadmanip's"):
        P.make_simulation(rec)


def test_a_command_recorded_after_the_last_state_is_played_and_once_ends(tmp_path):
    """The last state at 0.02 s, then a command applied at 0.023 s (its applied record and its plan): playing
    once publishes them and finishes (it waited forever for them)."""
    path = str(tmp_path / "tail.mcap")
    sim = Simulation()
    rec = R.SimulationRecorder(sim, path).start()
    rec.step(23)
    X = sim.gripper_matrix()
    pose = bus.pose_from_matrix(X)
    rec.apply(bus.KeypointsCmd(gripper=[bus.Keypoint(t=0.3, position=[X[0, 3], X[1, 3], X[2, 3] + 0.02],
                                                     quaternion=pose.quaternion)]))
    rec.close()
    r = P.Recording.load(path)
    assert r.entries[-1].tau > r.t_end - 1e-12 and r.entries[-1].kind != "state"
    published: list[str] = []

    class Publisher:  # a stand-in for Zenoh's publishers: what the player puts, in order
        def __init__(self, key: str) -> None:
            self.key = key

        def put(self, data: bytes) -> None:
            published.append(self.key)

        def undeclare(self) -> None:
            pass

    class Session:
        def declare_publisher(self, key, **kw):
            return Publisher(key)

        declare_subscriber = declare_queryable = lambda self, key, cb: Publisher(key)

    player = P.Player(Session(), r, speed=10.0, once=True).start()
    assert player.wait(5.0) and player.finished and player._i == len(player._timeline)
    player.close()
    last = {k.rsplit("/", 1)[-1]: i for i, k in enumerate(published)}
    assert last["plan"] > last["state"]  # the plan of the last command, after the last state
