"""Recording benchmark: overhead of recording on the control loop, and megabytes per minute of session.

Prints one JSON object. Figures:
- ``bus_overhead_pct``: a sim node (``--fast``, 500 Hz control, 100 Hz state) running with a recorder on its
  session (``--record``) against the same node without, median over alternating runs of
  (cpu_with / cpu_without - 1) x 100, where cpu is the process's CPU time (all threads: the writer thread's
  encoding and compression included). With one GIL, that extra CPU is what the control loop can lose; CPU
  time, unlike wall time, does not depend on what else the machine runs. Goal <= 2 %. ``*_wall_pct`` are the
  same ratios of wall time (noisy on a loaded machine).
- ``bus_recorder_cpu_pct``: the recorder's own CPU (its writer thread's ``thread_time``, which also empties
  the subscriber's ring buffer) as a percentage of the node's CPU without recording: the direct measure, stable
  under load, and the one ``meets_goal`` uses. ``inprocess_recorder_cpu_pct`` likewise, plus the time the
  control thread spends in the recorder's hooks.
- ``inprocess_overhead_pct``: the same A/B for a Simulation driven directly, recorded with
  :class:`server.recorder.SimulationRecorder` (which also builds the 100 Hz state messages, work a sim node
  does anyway to publish them).
- ``mb_per_min``: file size per minute of sim time of those sessions (state at 100 Hz, tf, full state at
  10 Hz, scene, zstd chunks); ``uncompressed_mb_per_min`` the JSON bytes before compression.
- ``writer_states_per_s``: how many states per second the writer thread can take (no simulation).

Usage: ``python benchmarks/bench_recorder.py [--sim-seconds S] [--pairs N]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from server import bus  # noqa: E402
from server import recorder as R  # noqa: E402
from server.sim_node import SimNode, Simulation  # noqa: E402


def _reach(sim: Simulation) -> bus.KeypointsCmd:
    """A gripper motion so that the controller does real work during the run."""
    X = sim.gripper_matrix()
    q = bus.pose_from_matrix(X).quaternion
    return bus.KeypointsCmd(gripper=[bus.Keypoint(t=0.5, position=[X[0, 3] + 0.05, X[1, 3], X[2, 3] + 0.05], quaternion=q),
                                     bus.Keypoint(t=1.0, position=[X[0, 3], X[1, 3], X[2, 3]], quaternion=q)])


def run_inprocess(seconds: float, path: str | None) -> tuple[float, float, int, float, float]:
    """(CPU s, wall s) to simulate ``seconds`` (recorded to ``path`` if given, file closed), the file size,
    the writer thread's CPU s and the CPU s the control thread spent inside the recorder's own code."""
    sim = Simulation()
    target = sim if path is None else R.SimulationRecorder(sim, path).start()
    n = int(round(seconds * sim.physics_hz))
    in_rec = 0.0
    if path is not None:  # time the recorder's own work on the control thread (wrapping its three hooks)
        orig = {k: getattr(target, k) for k in ("_write_state", "_drain", "_full_state")}

        def timed(f):
            def g(*a, **kw):
                nonlocal in_rec
                c = time.thread_time()
                try:
                    return f(*a, **kw)
                finally:
                    in_rec += time.thread_time() - c
            return g

        for k, f in orig.items():
            setattr(target, k, timed(f))
    c0, t0 = time.process_time(), time.perf_counter()
    target.apply(_reach(sim))
    for _ in range(n // 2):
        target.step(2)
    if path is not None:
        target.close()
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    writer = target.sink.writer_cpu_s if path else 0.0
    return cpu, wall, os.path.getsize(path) if path else 0, writer, in_rec


def run_bus(seconds: float, path: str | None) -> tuple[float, float, int, dict]:
    """(CPU s, wall s) of a fast sim node simulating ``seconds`` (with an embedded recorder if ``path``,
    closed), the file size and the message counts."""
    sim = Simulation()
    with bus.open_session() as session:
        rec = R.start_embedded(session, sim.robot_name, path, sim=sim) if path else None
        node = SimNode(sim, session, sim.robot_name, fast=True)
        sim.apply(_reach(sim))
        c0, t0 = time.process_time(), time.perf_counter()
        asyncio.run(node.run(duration=seconds))
        if rec is not None:
            rec.close()
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    return (cpu, wall, os.path.getsize(path) if path else 0, dict(rec.sink.counts) if rec else {},
            rec.sink.writer_cpu_s if rec else 0.0)


def writer_throughput(n: int = 5000) -> float:
    """States per second through McapSink (enqueue to finished file) with real-sized states."""
    sim = Simulation()
    st = sim.state()
    with tempfile.TemporaryDirectory() as d:
        sink = R.McapSink(os.path.join(d, "w.mcap"), model=sim.describe()).start()
        t0 = time.perf_counter()
        for i in range(n):
            st.t = i * 0.01
            sink.put_message("state", st)
        sink.close()
        return n / (time.perf_counter() - t0)


def uncompressed_bytes(path: str) -> int:
    """Total JSON bytes of the messages of a recording."""
    return sum(len(m.data) for m in R.read_recording(path).messages)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-seconds", type=float, default=2.0)
    ap.add_argument("--pairs", type=int, default=3)
    a = ap.parse_args()
    out: dict = {"sim_seconds_per_run": a.sim_seconds, "pairs": a.pairs, "state_hz": 100, "control_hz": 500}
    with tempfile.TemporaryDirectory() as d:
        ratios, walls, size, sizes_raw, direct = [], [], 0, 0, []
        for k in range(a.pairs):
            c0, w0, _, _, _ = run_inprocess(a.sim_seconds, None)
            path = os.path.join(d, f"in{k}.mcap")
            c1, w1, size, wcpu, in_rec = run_inprocess(a.sim_seconds, path)
            ratios.append(c1 / c0 - 1.0)
            walls.append(w1 / w0 - 1.0)
            direct.append((wcpu + in_rec) / c0)
        sizes_raw = uncompressed_bytes(path)
        out["inprocess_overhead_pct"] = round(100 * statistics.median(ratios), 2)
        out["inprocess_overhead_runs_pct"] = [round(100 * r, 2) for r in ratios]
        out["inprocess_wall_pct"] = round(100 * statistics.median(walls), 2)
        out["cpu_per_sim_s"] = round(c0 / a.sim_seconds, 3)
        out["inprocess_recorder_cpu_pct"] = round(100 * statistics.median(direct), 2)
        out["inprocess_writer_cpu_ms_per_sim_s"] = round(1e3 * wcpu / a.sim_seconds, 1)
        out["inprocess_control_thread_ms_per_sim_s"] = round(1e3 * in_rec / a.sim_seconds, 1)
        ratios, walls = [], []
        counts: dict = {}
        bus_size = 0
        direct = []
        for k in range(a.pairs):
            c0, w0, _, _, _ = run_bus(a.sim_seconds, None)
            path = os.path.join(d, f"bus{k}.mcap")
            c1, w1, bus_size, counts, wcpu = run_bus(a.sim_seconds, path)
            ratios.append(c1 / c0 - 1.0)
            walls.append(w1 / w0 - 1.0)
            direct.append(wcpu / c0)
        out["bus_recorder_cpu_pct"] = round(100 * statistics.median(direct), 2)
        out["bus_overhead_pct"] = round(100 * statistics.median(ratios), 2)
        out["bus_overhead_runs_pct"] = [round(100 * r, 2) for r in ratios]
        out["bus_wall_pct"] = round(100 * statistics.median(walls), 2)
        out["bus_messages_per_run"] = counts
        per_min = 60.0 / a.sim_seconds / 1e6
        out["mb_per_min"] = round(size * per_min, 2)
        out["bus_mb_per_min"] = round(bus_size * per_min, 2)
        out["uncompressed_mb_per_min"] = round(sizes_raw * per_min, 2)
        out["compression_ratio"] = round(sizes_raw / max(size, 1), 1)
    out["writer_states_per_s"] = round(writer_throughput())
    out["goal_overhead_pct"] = 2.0
    out["meets_goal"] = out["bus_recorder_cpu_pct"] <= 2.0
    print(json.dumps(out))


if __name__ == "__main__":
    main()
