"""MCAP recording: round trip through the official mcap reader, Foxglove channels, crash safety, recovery."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from server import bus
from server import recorder as R

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _state(i: int, bodies: int = 3) -> bus.State:
    """A synthetic state number ``i`` with distinct body poses (unit quaternions about z)."""
    rng = np.random.default_rng(i)
    poses = []
    for _ in range(bodies):
        a = rng.uniform(-np.pi, np.pi)
        poses += list(rng.normal(size=3)) + [float(np.cos(a / 2)), 0.0, 0.0, float(np.sin(a / 2))]
    return bus.State(t=i * 0.01, base=bus.Pose(poses[0:3], poses[3:7]), gripper=bus.Pose([0.5, 0.0, 0.6], [1, 0, 0, 0]),
                     door_angle=0.0, handle_angle=0.0, q=list(rng.normal(size=26)), v=list(rng.normal(size=25)),
                     mode="stand", body_poses=poses)


MODEL = bus.ModelDescription(
    robot="aliengo", bodies=["trunk", "door_leaf", "door_handle"],
    geoms=[bus.Geom("trunk", "trunk", "box", [0.3, 0.075, 0.056], [0, 0, 0], [1, 0, 0, 0], [0.8, 0.5, 0.1, 1]),
           bus.Geom("door_leaf", "leaf", "box", [0.02, 0.45, 1.0], [0, -0.45, 1.0], [1, 0, 0, 0], [0.6, 0.4, 0.2, 1]),
           bus.Geom("door_handle", "lever", "capsule", [0.011, 0.06], [0, 0.06, 0], [0.7071067811865476, 0.7071067811865476, 0, 0],
                    [0.7, 0.7, 0.7, 1])],
    joints=[], actuators=[], nq=28, nv=27, nu=19)


def test_round_trip_counts_schemas_and_foxglove_channels(tmp_path):
    """Record states, plans, events and commands; read back with the mcap library's own reader."""
    path = tmp_path / "rt.mcap"
    n = 250
    states = [_state(i) for i in range(n)]
    with R.McapSink(path, "aliengo", {"seeds": [1, 2], "door": {"width": 0.9}}, model=MODEL,
                    initial_state=bus.FullState(t=0.0, state=[0.1, 1e-300, -2.5])) as sink:
        for i, st in enumerate(states):
            sink.put_message("state", st)
            if i % 50 == 0:
                sink.put_message("events", bus.Event(t=st.t, level="info", what=f"e{i}"))
        sink.put_message("cmd/gripper", bus.GripperCmd(action="close"))
        sink.put_message("plan", bus.Plan(id=1, t0=0.5, duration=1.0, mode="decoupled"))
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        by_topic = {ch.topic: ch for ch in summary.channels.values()}
        counts = {by_topic_name: summary.statistics.channel_message_counts[ch.id] for by_topic_name, ch in by_topic.items()}
        assert counts["quadmanip/aliengo/state"] == n
        assert counts["quadmanip/aliengo/tf"] == n // 2  # every second state: 50 Hz
        assert counts["quadmanip/aliengo/events"] == 5
        assert counts["quadmanip/aliengo/cmd/gripper"] == 1
        assert counts["quadmanip/aliengo/plan"] == 1
        assert counts["quadmanip/aliengo/q/model"] == 1
        assert counts["quadmanip/aliengo/scene"] >= 1
        schemas = summary.schemas
        for topic, typ in (("state", bus.State), ("events", bus.Event), ("cmd/gripper", bus.GripperCmd), ("plan", bus.Plan)):
            ch = by_topic[f"quadmanip/aliengo/{topic}"]
            sc = schemas[ch.schema_id]
            assert ch.message_encoding == "json"
            assert sc.encoding == "jsonschema" and sc.name == typ.__name__
            assert json.loads(sc.data) == bus.schema(typ)
        assert schemas[by_topic["quadmanip/aliengo/tf"].schema_id].name == "foxglove.FrameTransforms"
        assert schemas[by_topic["quadmanip/aliengo/scene"].schema_id].name == "foxglove.SceneUpdate"
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["quadmanip"]["seeds"]) == [1, 2]
        assert json.loads(meta["quadmanip"]["software"])["quadmanip"]
        assert json.loads(meta["initial_state"]["state"]) == [0.1, 1e-300, -2.5]
        got_states, got_tf = [], []
        for schema, channel, message in reader.iter_messages(topics=["quadmanip/aliengo/state", "quadmanip/aliengo/tf"]):
            (got_states if channel.topic.endswith("/state") else got_tf).append(message)
    # every number comes back bit for bit, in order, with log time = wall time and publish time = sim time
    for st, m in zip(states, got_states):
        back = bus.decode(m.data, bus.State)
        assert back.q == st.q and back.v == st.v and back.t == st.t
        assert m.publish_time == round(st.t * 1e9)
        assert abs(m.log_time - time.time_ns()) < 60e9
    # tf: world -> body with Foxglove's quaternion order (x, y, z, w), from the state's body poses
    tf = msgspec.json.decode(got_tf[7].data)  # from state 14
    bp = states[14].body_poses
    door = next(x for x in tf["transforms"] if x["child_frame_id"] == "door_leaf")
    assert door["parent_frame_id"] == "world"
    # rounded to a micrometre (TF_DECIMALS): tf is for viewing, the exact numbers are in the state
    assert [door["translation"][k] for k in "xyz"] == pytest.approx(bp[7:10], abs=0.6e-6, rel=0)
    assert [door["rotation"][k] for k in "wxyz"] == pytest.approx(bp[10:14], abs=0.6e-6, rel=0)
    assert [door["translation"][k] for k in "xyz"] != bp[7:10]
    grip = next(x for x in tf["transforms"] if x["child_frame_id"] == "gripper")
    assert [grip["translation"][k] for k in "xyz"] == [0.5, 0.0, 0.6]
    assert tf["transforms"][0]["timestamp"] == {"sec": 0, "nsec": 140_000_000}


def test_scene_update_geometry():
    """MuJoCo half sizes become Foxglove full sizes; a capsule is a cylinder plus two end spheres."""
    sc = R.scene_update(MODEL)
    ents = {e.frame_id: e for e in sc.entities}
    assert set(ents) == {"trunk", "door_leaf", "door_handle"}
    assert all(e.frame_locked for e in sc.entities)
    cube = ents["trunk"].cubes[0]
    assert (cube.size.x, cube.size.y, cube.size.z) == (0.6, 0.15, 0.112)
    lever = ents["door_handle"]
    assert len(lever.cylinders) == 1 and len(lever.spheres) == 2
    assert lever.cylinders[0].size.z == pytest.approx(0.12)
    # the capsule's axis (local z) is turned 90 deg about x onto -y: its ends lie at y = 0.06 -+ 0.06, z = 0
    ends = sorted(round(s.pose.position.y, 9) for s in lever.spheres)
    assert ends == pytest.approx([0.0, 0.12])
    assert all(abs(s.pose.position.z) < 1e-12 for s in lever.spheres)


def test_writer_takes_messages_in_batches_and_flushes_when_asked(tmp_path):
    """put() only enqueues: a burst of 500 messages is written in a few wake-ups of the writer thread (one per
    message took the GIL from the control loop hundreds of times a second), and flush() reaches the file at once,
    not at the next flush interval."""
    path = tmp_path / "batch.mcap"
    # no chunk fills up (1 GiB): only flush() can bring the messages to the file before the 60 s interval
    sink = R.McapSink(path, "aliengo", model=MODEL, flush_interval=60.0, chunk_size=1 << 30).start()
    t0 = time.monotonic()
    try:
        for i in range(500):
            sink.put_message("state", _state(i))
        size0 = os.path.getsize(path)
        sink.flush()
        deadline = time.monotonic() + 5.0
        while os.path.getsize(path) == size0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert os.path.getsize(path) > size0 + 10_000, "flush() did not reach the file"
        elapsed = time.monotonic() - t0
    finally:
        sink.close()
    assert sink.counts["quadmanip/aliengo/state"] == 500
    # one batch per wake-up at most, however slow the machine: a writer woken per message would have 500
    assert 1 <= sink.batches <= 2 + elapsed / R.WAKE_INTERVAL and sink.batches < 100, (sink.batches, elapsed)


def test_sink_refuses_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="chunk_size"):
        R.McapSink(tmp_path / "x.mcap", chunk_size=0)
    with pytest.raises(ValueError, match="robot name"):
        R.McapSink(tmp_path / "x.mcap", robot="a/b")
    with pytest.raises(ValueError, match="differ"):
        R.recover(tmp_path / "x.mcap", tmp_path / "x.mcap")


def _publisher_and_recorder(tmp_path, out: str):
    """A bus peer listening on a free port and a ``quadmanip record`` subprocess connected to it."""
    ep = bus.free_endpoint()
    session = bus.open_session(listen=[ep])
    code = ("import sys; from server.recorder import main; "
            f"sys.exit(main(['--connect', {ep!r}, '--output', {out!r}]))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    line = proc.stdout.readline()
    assert "recording" in line, line
    return session, proc


def _publish_until(session, pub, proc_alive, seconds: float, start: int = 0) -> tuple[int, list[float]]:
    """Publish states at about 200 Hz for ``seconds``; returns the next index and the wall time of each."""
    times = []
    i = start
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        pub.put(bus.encode(_state(i)))
        times.append(time.monotonic())
        i += 1
        time.sleep(0.005)
    return i, times


@pytest.mark.e2e
def test_recorder_killed_with_sigkill_is_readable_up_to_its_last_chunk(tmp_path):
    out = str(tmp_path / "killed.mcap")
    session, proc = _publisher_and_recorder(tmp_path, out)
    try:
        pub = session.declare_publisher(bus.key_state())
        # wait until the recorder receives (its file grows past the header and first chunk)
        i, times = _publish_until(session, pub, proc, 0.5)
        deadline = time.monotonic() + 10
        while os.path.getsize(out) < 2000 and time.monotonic() < deadline:
            i, more = _publish_until(session, pub, proc, 0.1, i)
            times += more
        i, more = _publish_until(session, pub, proc, 2.0, i)
        times += more
        kill_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        session.close()
    res = R.read_recording(out)
    assert not res.complete and res.stopped_by  # no footer: the writer never finished
    idx = [round(bus.decode(m.data, bus.State).t / 0.01) for m in res.topic("state")]
    assert idx, "nothing could be read back"
    assert idx == list(range(idx[0], idx[0] + len(idx)))  # a gap-free run of messages
    # everything published more than 1.5 s before the kill (3 flush intervals) is in the file
    published_before = max(k for k, t in enumerate(times) if t < kill_at - 1.5)
    assert idx[-1] >= published_before
    # the Foxglove tf channel made it too, one per second state
    assert len(res.topic("tf")) == (len(idx) + 1) // 2
    # recover() makes a finished, indexed file with the same messages
    fixed = str(tmp_path / "fixed.mcap")
    rep = R.recover(out, fixed)
    assert rep.per_topic["quadmanip/aliengo/state"] == len(idx) and not rep.complete
    with open(fixed, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        n = {ch.topic: summary.statistics.channel_message_counts[cid] for cid, ch in summary.channels.items()}
        assert n["quadmanip/aliengo/state"] == len(idx)
        assert "quadmanip" in {m.name for m in reader.iter_metadata()}
    again = R.read_recording(fixed)
    assert again.complete and [m.data for m in again.topic("state")] == [m.data for m in res.topic("state")]


@pytest.mark.e2e
def test_recorder_stopped_with_sigterm_leaves_a_finished_file(tmp_path):
    out = str(tmp_path / "term.mcap")
    session, proc = _publisher_and_recorder(tmp_path, out)
    try:
        pub = session.declare_publisher(bus.key_state())
        i, _ = _publish_until(session, pub, proc, 1.5)
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=20)
    finally:
        session.close()
    assert proc.returncode == 0, rest
    report = json.loads(rest.strip().splitlines()[-1])
    res = R.read_recording(out)
    assert res.complete and res.stopped_by == ""
    with open(out, "rb") as fh:
        summary = make_reader(fh).get_summary()
    states = [ch for ch in summary.channels.values() if ch.topic == "quadmanip/aliengo/state"][0]
    n = summary.statistics.channel_message_counts[states.id]
    assert n == report["per_topic"]["quadmanip/aliengo/state"] == len(res.topic("state"))
    assert 0.5 * i < n <= i


def test_simulation_recorder_listens_without_wrapping_the_simulation(tmp_path):
    """Events and applied commands are recorded through ``Simulation.add_listener``, as they happen and in
    causal order; the simulation's methods are not replaced, another listener and ``pop_*`` still see all."""
    from server.sim_node import JointHoldController, Simulation

    sim = Simulation(controller=JointHoldController())
    other: list = []
    sim.add_listener(on_applied=other.append)
    path = tmp_path / "listen.mcap"
    rec = R.SimulationRecorder(sim, path).start()
    assert "event" not in vars(sim) and "log_applied" not in vars(sim) and len(sim._listeners) == 2
    rec.step(30)
    rec.apply(bus.GripperCmd(action="close"))
    assert not rec.submit("keypoints", b"not json")
    rec.step(95)
    rec.apply(bus.SimCmd(action="reset"))
    rec.step(10)
    rec.close()
    assert len(sim._listeners) == 1  # the recorder's listener is gone, the other one stays
    assert [a.kind for a in other] == ["gripper", "keypoints", "sim"]
    res = R.read_recording(path)
    order = [(m.topic.rsplit("/", 1)[-1], msgspec.json.decode(m.data)) for m in res.messages
             if m.topic.endswith(("/applied", "/events", "/fullstate"))]
    applied = [m for k, m in order if k == "applied"]
    assert [(a["kind"], a["accepted"], a["t"]) for a in applied] == [
        ("gripper", True, pytest.approx(0.03)), ("keypoints", False, pytest.approx(0.03)),
        ("sim", True, pytest.approx(0.125))]  # the reset at the time before it
    whats = [m["what"] for k, m in order if k == "events"]
    assert whats == ["gripper", "refused keypoints command", "sim reset"]
    i = next(j for j, (k, m) in enumerate(order) if k == "applied" and m["kind"] == "sim")
    assert [(k, m.get("reason")) for k, m in order[i + 1:]][:1] == [("fullstate", "reset")]


def test_every_command_channel_is_recorded_with_its_messages_schema():
    """Each cmd/{kind} the sim takes (controller included) has its Struct, hence its JSON Schema, in the MCAP."""
    from server.recorder import message_types

    types = message_types()
    for kind, typ in bus.COMMAND_TYPES.items():
        assert types[f"cmd/{kind}"] is typ
    assert types["cmd/controller"] is bus.ControllerCmd


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
@pytest.mark.parametrize("bad_message_first", [False, True])
def test_a_recording_that_cannot_be_written_says_so_and_stops_queueing(bad_message_first):
    """Also after a bad message was noted first (the first error is kept; the disk's is what fails the run)."""
    from server.sim_node import JointHoldController, Simulation

    rec = R.SimulationRecorder(Simulation(controller=JointHoldController()), "/dev/full").start()
    if bad_message_first:
        rec.sink.put("quadmanip/aliengo/q/model", b"{not json")
    for _ in range(30):
        rec.step(50)  # a few chunks' worth: the writer's flush hits the full disk
        time.sleep(0.01)
    deadline = time.monotonic() + 5.0
    while not rec.sink.failed and time.monotonic() < deadline:
        rec.step(10)
        time.sleep(0.05)
    assert rec.sink.failed and "No space left" in str(rec.sink.io_error)
    assert ("No space left" in str(rec.sink.error)) != bad_message_first
    queued = rec.sink._queue.qsize()
    rec.step(200)
    assert rec.sink._queue.qsize() == queued  # nothing more is queued for a writer that is gone
    rec.close()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_record_cli_exits_non_zero_when_the_file_cannot_be_written(capsys):
    assert R.main(["--output", "/dev/full", "--duration", "1.5"]) == 1
    assert "writing /dev/full failed" in capsys.readouterr().err


def _damage_chunk(data: bytes, k: int) -> bytes:
    """The file with one byte flipped in the middle of its k-th chunk's compressed records (0-based)."""
    import io

    summary = make_reader(io.BytesIO(data)).get_summary()
    ci = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[k]
    at = ci.chunk_start_offset + ci.chunk_length - ci.compressed_size // 2
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]


@pytest.mark.parametrize("k", [0, 3])
def test_a_damaged_chunk_is_skipped_and_reading_goes_on(tmp_path, k):
    """A flipped byte inside one chunk loses that chunk only: the messages of the chunks after it are read (the
    channels from the summary when the damaged chunk held their records), the damage is named, and recover()
    writes a clean file of the rest."""
    path = tmp_path / "many.mcap"
    with R.McapSink(path, "aliengo", model=MODEL, chunk_size=16 * 1024) as sink:
        for i in range(300):
            sink.put_message("state", _state(i), sim_t=i * 0.01)
    data = path.read_bytes()
    whole = R.read_recording(path)
    n_chunks = len(make_reader(open(path, "rb")).get_summary().chunk_indexes)
    assert n_chunks > 5 and whole.complete and not whole.damaged
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_damage_chunk(data, k))
    res = R.read_recording(bad)
    assert not res.complete and res.damaged and res.damaged[0].startswith(f"chunk {k + 1} ")
    states = [m for m in res.messages if m.topic.endswith("/state")]
    all_states = [m for m in whole.messages if m.topic.endswith("/state")]
    lost = {m.sequence for m in all_states} - {m.sequence for m in states}
    assert 0 < len(lost) < len(all_states) / n_chunks * 3  # about one chunk's worth
    assert max(m.sequence for m in states) == 299  # the chunks after the damaged one are read
    fixed = tmp_path / "fixed.mcap"
    rep = R.recover(bad, fixed)
    with open(fixed, "rb") as fh:  # every channel keeps its schema, also where its schema record was lost
        summary = make_reader(fh).get_summary()
    assert all(ch.schema_id in summary.schemas for ch in summary.channels.values())
    assert {summary.schemas[ch.schema_id].name for ch in summary.channels.values()} >= {"foxglove.FrameTransforms"}
    assert rep.damaged == res.damaged and rep.per_topic["quadmanip/aliengo/state"] == len(states)
    again = R.read_recording(fixed)
    assert again.complete and not again.damaged
    assert [m.data for m in again.messages if m.topic.endswith("/state")] == [m.data for m in states]


def test_bus_recorder_keeps_what_arrived_before_close_and_logs_states_at_publication(tmp_path, monkeypatch):
    """The Recorder's samples wait in zenoh's buffer for the writer's next batch: with no batch due before
    close(), everything delivered is still recorded (the writer takes the buffer once more after close), and a
    state is logged at its own wall_time when that is recent, at the time it was taken otherwise (a replayed
    old state)."""
    monkeypatch.setattr(R, "WAKE_INTERVAL", 60.0)
    path = tmp_path / "bus.mcap"
    ep = bus.free_endpoint()
    with bus.open_session(listen=[ep]) as s_pub, bus.open_session(connect=[ep]) as s_rec:
        rec = R.Recorder(s_rec, "aliengo", path, model=MODEL, flush_interval=60.0).start(handle_sigterm=False)
        pub = s_pub.declare_publisher(bus.key_state("aliengo"))
        time.sleep(0.5)  # the route between the two sessions
        now = time.time()
        for i in range(60):
            st = _state(i)
            st.wall_time = now - 0.2 if i < 30 else 1000.0  # recent, then from long ago
            pub.put(bus.encode(st))
        time.sleep(0.3)  # delivered to the subscriber's buffer; the writer sleeps until close()
        assert rec.sink.counts.get("quadmanip/aliengo/state", 0) == 0
        rec.close()
    states = [m for m in R.read_recording(path).messages if m.topic.endswith("/state")]
    assert [m.sequence for m in states] == list(range(60))
    assert all(m.log_ns == int((now - 0.2) * 1e9) for m in states[:30])
    assert all(abs(m.log_ns / 1e9 - now) < 5.0 for m in states[30:])


def test_a_writer_behind_its_producer_still_flushes_on_time(tmp_path, monkeypatch):
    """A batch ends when the flush interval is up, not only when the queue is empty: with a writer slower than
    what is put, chunks still reach the file every flush interval (a crash then loses at most that much)."""
    path = tmp_path / "behind.mcap"
    sink = R.McapSink(path, "aliengo", model=MODEL, flush_interval=0.2, chunk_size=1 << 30).start()
    write = sink._write

    def slow(item):
        time.sleep(0.003)  # at most 333 messages a second, whatever the machine
        write(item)

    monkeypatch.setattr(sink, "_write", slow)
    st = bus.encode(_state(0))
    t_end = time.monotonic() + 1.5
    size_while_busy = 0
    while time.monotonic() < t_end:
        for _ in range(20):
            sink.put("quadmanip/aliengo/state", st)
        time.sleep(0.002)  # up to 10000 messages a second against a writer that takes 333 at most
        if time.monotonic() > t_end - 0.3:
            size_while_busy = max(size_while_busy, os.path.getsize(path))
    assert sink._queue.qsize() > 1000  # it is behind
    assert size_while_busy > 10_000, "no chunk reached the file while the writer was behind"
    sink._queue = type(sink._queue)()  # drop the backlog: close() need not write it all
    sink.close()
