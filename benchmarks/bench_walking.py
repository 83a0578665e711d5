"""Benchmark of walking with the whole-body controller; prints one JSON object.

The run: the robot trots 2 m straight ahead in 6.67 s (mean 0.3 m/s) and returns to a stand, in MuJoCo at 1 kHz
physics with the controller at 500 Hz (``tests.control.test_walking.walk``'s loop, without the measurements).
Reported: the control tick (Pinocchio terms + gait + task assembly + all HQP levels + eq 5, ``WbcStatus.tick_ms``)
median and p99 over all ticks and over the ticks where the contact set changed; the real-time factor
sim_time / wall_time of the whole loop (physics + control), and the same from process CPU time (less sensitive
to other load on a shared machine); the number of contact-set changes and the load average.
``python benchmarks/bench_walking.py [--distance M] [--speed M_S]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import models  # noqa: E402
from planner import Trajectory  # noqa: E402
from tests.control.test_walking import pose, setup  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--distance", type=float, default=2.0)
    parser.add_argument("--speed", type=float, default=0.3, help="mean speed of the cubic-scaled walk, m/s")
    parser.add_argument("--settle", type=float, default=2.0)
    args = parser.parse_args()
    if args.distance <= 0 or args.speed <= 0:
        raise ValueError("distance and speed must be positive")
    m, d, c = setup()
    T = args.distance / args.speed
    c.set_targets(base=Trajectory.from_keypoints([0.0, T], [pose(), pose(x=args.distance)]))
    tau = np.zeros(models.NU)
    ticks, switch_ticks = [], []
    prev = c.stance.copy()
    gaits = set()
    steps = int(round((T + args.settle) / m.opt.timestep))
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        if k % 2 == 0:
            contact = models.foot_contact_forces(m, d) > 1.0
            tau, st = c.compute(d.time, d.qpos, d.qvel, foot_contact=contact)
            ticks.append(st.tick_ms)
            if np.any(c.stance != prev):
                switch_ticks.append(st.tick_ms)
            prev = c.stance.copy()
            gaits.add(c.last_gait.gait)
        d.ctrl[:] = tau
        models.sim_step(m, d)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    sim_time = steps * m.opt.timestep
    med = lambda a: float(np.median(a)) if a else float("nan")  # noqa: E731
    p99 = lambda a: float(np.percentile(a, 99)) if a else float("nan")  # noqa: E731
    print(json.dumps({
        "benchmark": "walking_wbc",
        "walk": {"distance_m": args.distance, "duration_s": T, "mean_speed_m_s": args.speed},
        "physics_hz": round(1.0 / m.opt.timestep), "control_hz": round(0.5 / m.opt.timestep),
        "ticks": len(ticks), "contact_changes": len(switch_ticks), "gaits": sorted(gaits),
        "tick_ms_median": med(ticks), "tick_ms_p99": p99(ticks),
        "tick_ms_median_at_contact_change": med(switch_ticks), "tick_ms_p99_at_contact_change": p99(switch_ticks),
        "real_time_factor": sim_time / wall, "real_time_factor_cpu": sim_time / cpu,
        "final_x_error_m": float(d.qpos[0] - pose(x=args.distance)[0, 3]),
        "loadavg_1min": os.getloadavg()[0],
    }))


if __name__ == "__main__":
    main()
