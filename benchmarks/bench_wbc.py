"""Benchmark of the whole-body control tick on the standing demo; prints one JSON object.

The tick = Pinocchio terms + task assembly + all HQP levels + eq (5). The demo: the robot stands in MuJoCo
(1 kHz physics, 500 Hz control) while the gripper tracks a 0.1 m circle at 0.5 Hz. The same run times the
naive HQP (control.hqp.naive_solve: one qpsolvers call per level, SVD null space, no reuse) on the identical
levels of every tick, and reports where the tick's time goes.
``python benchmarks/bench_wbc.py [--ticks N]``.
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
from control import hqp  # noqa: E402
from tests.control.sim import setup  # noqa: E402
from tests.control.test_wbc import Circle  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--ticks", type=int, default=10_000)
    args = parser.parse_args()
    m, d, c = setup()
    Xg = c.ws.frame_pose(c.robot.gripper_frame).copy()
    c.set_targets(base=None, gripper=Circle(Xg, radius=0.1, freq=0.5), gripper_in_base=False)
    tick, qp, naive, pinocchio_ms, assembly_ms = [], [], [], [], []
    tau = np.zeros(models.NU)
    for k in range(2 * args.ticks):
        if k % 2 == 0:
            tau, st = c.compute(d.time, d.qpos, d.qvel)
            tick.append(st.tick_ms)
            qp.append(st.solve_ms)
            if k % 20 == 0:  # a tenth of the ticks: time the parts and the naive solver on the same data
                q, v = models.to_pinocchio(None, d.qpos, d.qvel)
                t0 = time.perf_counter()
                c.ws.update(q, v, c.stance, d.time)
                t1 = time.perf_counter()
                levels = c.levels()
                t2 = time.perf_counter()
                hqp.naive_solve(levels)
                t3 = time.perf_counter()
                pinocchio_ms.append((t1 - t0) * 1e3)
                assembly_ms.append((t2 - t1) * 1e3)
                naive.append((t3 - t2) * 1e3)
        d.ctrl[:] = tau
        models.sim_step(m, d)
    med = lambda a: float(np.median(a))  # noqa: E731
    p99 = lambda a: float(np.percentile(a, 99))  # noqa: E731
    print(json.dumps({
        "benchmark": "wbc_tick_standing_demo",
        "ticks": args.ticks,
        "tick_ms_median": med(tick), "tick_ms_p99": p99(tick),
        "hqp_ms_median": med(qp), "hqp_ms_p99": p99(qp),
        "naive_hqp_ms_median": med(naive), "naive_hqp_ms_p99": p99(naive),
        "hqp_speedup_vs_naive_median": med(naive) / med(qp),
        "pinocchio_terms_ms_median": med(pinocchio_ms),
        "task_assembly_ms_median": med(assembly_ms),
        "goal": "tick median <= 0.5 ms, p99 <= 1 ms",
    }))


if __name__ == "__main__":
    main()
