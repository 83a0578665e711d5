"""Benchmark of the planner: vectorised pose sampling and live-replanning latency.

Prints one JSON object:
- ``samples_per_s``: poses (with twists and accelerations) per second from ``Trajectory.sample`` on 1e5 times,
  for a 20-keypoint trajectory in each mode, and for the door plan's base and gripper trajectories;
- ``scalar_sample_us``: median time of one scalar ``sample(t)`` (the controller's call), per mode;
- ``replan_ms``: median / p99 / max wall latency and median CPU time (ms) of ``Trajectory.replan`` to 20 new
  keypoints from the middle of a moving trajectory (samples the current pose and twist, validates, builds),
  per mode; goal <= 1 ms (``replan_goal_met`` compares the worst median);
- ``from_keypoints_ms``: median latency of building a 20-keypoint trajectory, per mode;
- ``door_plan_ms``: median latency of ``planner.door.door_plan`` for the default door.

Usage: ``python benchmarks/bench_planner.py [--samples N] [--repeats R]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
from scipy.spatial.transform import Rotation

from planner import Trajectory
from planner.door import door_plan

MODES = ("decoupled", "screw", "smooth")
GOAL_REPLAN_MS = 1.0


def keypoints(n: int, seed: int, t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """n keypoints 0.5 s apart: a random walk of poses."""
    rng = np.random.default_rng(seed)
    X = np.eye(4)
    out = []
    for _ in range(n):
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(rng.uniform(-0.4, 0.4, 3)).as_matrix()
        step[:3, 3] = rng.uniform(-0.2, 0.2, 3)
        X = X @ step
        out.append(X)
    return t0 + 0.5 * np.arange(n), np.array(out)


def samples_per_s(traj: Trajectory, n: int, repeats: int) -> float:
    t = np.linspace(traj.t0, traj.t_end, n)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        traj.sample(t)
        best = min(best, time.perf_counter() - t0)
    return n / best


def latencies_ms(fn, repeats: int) -> dict[str, float]:
    """Wall-clock median/p99/max (ms) of fn(), and the median CPU time of this process (less sensitive to a
    machine shared with other jobs)."""
    fn()  # warm up
    ts, cs = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
        cs.append((time.process_time() - c0) * 1e3)
    ts = np.array(ts)
    return {"median": float(np.median(ts)), "p99": float(np.percentile(ts, 99)), "max": float(ts.max()),
            "cpu_median": float(np.median(cs))}


def scalar_sample_us(traj: Trajectory, n: int = 2000) -> float:
    """Median wall time (us) of one scalar ``sample(t)``, as a control loop calls it."""
    ts = np.random.default_rng(0).uniform(traj.t0, traj.t_end, n)
    out = []
    for t in ts:
        t0 = time.perf_counter()
        traj.sample(float(t))
        out.append(time.perf_counter() - t0)
    return float(np.median(out) * 1e6)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=300)
    args = ap.parse_args()

    times, poses = keypoints(20, seed=1)
    new_times, new_poses = keypoints(20, seed=2)
    result: dict = {"python": platform.python_version(), "machine": platform.machine(), "samples": args.samples,
                    "load_average_1min": os.getloadavg()[0], "cpu_count": os.cpu_count(),
                    "samples_per_s": {}, "scalar_sample_us": {}, "replan_ms": {}, "from_keypoints_ms": {}}
    for mode in MODES:
        traj = Trajectory.from_keypoints(times, poses, mode=mode)
        result["samples_per_s"][mode] = samples_per_s(traj, args.samples, 3)
        result["scalar_sample_us"][mode] = scalar_sample_us(traj)
        t_now = 0.5 * (traj.t0 + traj.t_end) + 0.123  # mid-segment: moving
        nt = t_now + 0.5 + new_times
        result["replan_ms"][mode] = latencies_ms(lambda: traj.replan(t_now, nt, new_poses, mode=mode), args.repeats)
        result["from_keypoints_ms"][mode] = latencies_ms(
            lambda: Trajectory.from_keypoints(times, poses, mode=mode), args.repeats)["median"]
    plan = door_plan()
    base, grip = plan.trajectories()
    result["samples_per_s"]["door_base"] = samples_per_s(base, args.samples, 3)
    result["samples_per_s"]["door_gripper"] = samples_per_s(grip, args.samples, 3)
    result["door_plan_ms"] = latencies_ms(door_plan, 30)["median"]
    result["replan_goal_ms"] = GOAL_REPLAN_MS
    result["replan_goal_met"] = {m: bool(v["median"] <= GOAL_REPLAN_MS) for m, v in result["replan_ms"].items()}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
