"""Door mission benchmark: headless wall time against sim time, HQP tick times, and the sweep's wall time.

Prints one JSON object:
- ``mission``: the default door from the default start (outcome, the phase it reached, sim s, wall s,
  realtime factor (goal >= 3), HQP median/p99 ms);
- ``tick``: where that run's control ticks went, every tick counted: the mean and the median tick, and the
  mean microseconds a tick of each stage of ``WholeBodyController.compute`` (``control.wbc.STAGES``, from
  ``WbcStatus.stage_ms``), of the simulation's own handling of the tick around it (``sim_control``), and of
  everything between two ticks (``physics_and_sim``: MuJoCo's two steps, the contacts, the grasp and the hand
  force, the 100 Hz state and the mission's checks); the parts add up to the wall time a tick;
- ``standing``: the part that needs no walking (start at the stance; grasp, turn, push to 15 deg standing);
- ``bus_lockstep``: the same mission on the bus against a ``quadmanip sim`` process, in lock step
  (``quadmanip mission door --connect``): its wall time, ``same_as_embedded`` (every figure of the report
  equal) and ``bus_over_embedded_wall`` (the two wall times' ratio, from this one run);
- ``bus_follow``: the same mission following a node paced at 1x (``--follow``): its outcome depends on how
  late the commands reach the node on the day's machine;
- ``sweep``: ``--sweep N`` random doors (default 0: skipped, since 40 doors take long on 2 shared cores) in 2
  processes; its wall time and success rate; ``sweep_40_estimate_s`` extrapolates 40 doors from the mission's
  wall time on 2 processes (goal <= 600 s).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _summary(rep: dict) -> dict:
    keys = ("success", "failure", "completed_phases", "door_max_angle_deg", "handle_max_angle_deg", "base_past_door_m",
            "peak_gripper_force_n", "duration_s", "wall_s", "realtime_factor", "hqp_ms_median", "hqp_ms_p99")
    return {k: rep.get(k) for k in keys}


FIGURES = ("success", "failure", "door_max_angle_deg", "handle_max_angle_deg", "base_past_door_m",
           "door_closed_s_after_release", "peak_gripper_force_n", "peak_arm_torque_ratio", "gripper_rmse_m",
           "base_rmse_m", "duration_s", "phases", "grasp_log")


def _on_the_bus(*options: str) -> dict:
    """The default door mission against a ``quadmanip sim`` process (paced at 1x) on a free loopback endpoint,
    in lock step (``options``: e.g. ``--follow``); its report."""
    import subprocess
    import tempfile

    from server import bus
    from server.cli import spawn_sim, stop_process

    ep = bus.free_endpoint()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sim = spawn_sim(ep)
    try:
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "bus.json")
            subprocess.run([sys.executable, "-m", "server.cli", "mission", "door", "--connect", ep, "--report", path,
                            "--no-progress", *options], cwd=root, capture_output=True, timeout=900)
            with open(path) as f:
                return json.load(f)
    finally:
        stop_process(sim)


def _with_tick_parts(run) -> tuple[dict, dict]:
    """``run()``'s report, and where its control ticks went (the ``tick`` figures of the module docstring).
    Each tick is timed around ``Simulation._control``, which costs well under a microsecond a tick."""
    import numpy as np

    from control.wbc import STAGES
    from server.sim_node import Simulation

    ticks: list[tuple[float, float, dict]] = []  # (wall at the tick's start, at its end, its stages)
    control = Simulation._control

    def timed(self: Simulation) -> None:
        start = time.perf_counter()
        control(self)
        ticks.append((start, time.perf_counter(), getattr(self.last_status, "stage_ms", None) or {}))

    Simulation._control = timed
    try:
        rep = run()
    finally:
        Simulation._control = control
    n = len(ticks) - 1  # each tick with the time up to the next one
    if n < 1:
        return rep, {}
    whole = np.array([ticks[i + 1][0] - ticks[i][0] for i in range(n)]) * 1e6
    inside = np.array([ticks[i][1] - ticks[i][0] for i in range(n)]) * 1e6
    stages = {k: np.array([ticks[i][2].get(k, 0.0) for i in range(n)]) * 1e3 for k in STAGES}
    controller = sum(stages.values())
    parts = {k: float(v.mean()) for k, v in stages.items()}
    parts["sim_control"] = float((inside - controller).mean())
    parts["physics_and_sim"] = float((whole - inside).mean())
    return rep, {"ticks": n, "mean_us": float(whole.mean()), "median_us": float(np.median(whole)),
                 "goal_3x_us": 2000.0 / 3.0, "parts_mean_us": parts}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--sweep", type=int, default=int(os.environ.get("QUADMANIP_BENCH_SWEEP", "0")))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-mission", action="store_true", help="only the standing part (quicker)")
    p.add_argument("--skip-bus", action="store_true", help="no run of the mission on the bus")
    a = p.parse_args()
    from server.door_mission import STANCE_DEFAULT, DoorMission, run_sweep

    out: dict = {"load_average_1min": os.getloadavg()[0], "cpus": os.cpu_count()}
    t0 = time.perf_counter()
    out["standing"] = _summary(DoorMission(start=STANCE_DEFAULT, standing_push=math.radians(15.0)).run())
    if not a.skip_mission:
        rep, out["tick"] = _with_tick_parts(DoorMission().run)
        out["mission"] = _summary(rep)
        out["sweep_40_estimate_s"] = rep["wall_s"] * 40 / 2
        if not a.skip_bus:
            bus_rep = _on_the_bus()
            out["bus_lockstep"] = _summary(bus_rep) | {
                "same_as_embedded": all(bus_rep[k] == rep[k] for k in FIGURES),
                "bus_over_embedded_wall": bus_rep["wall_s"] / rep["wall_s"]}
            out["bus_follow"] = _summary(_on_the_bus("--follow"))
    if a.sweep > 0:
        s = run_sweep(a.sweep, a.seed, None, progress=False)
        out["sweep"] = {"n": s["n"], "succeeded": s["succeeded"], "success_rate": s["success_rate"], "wall_s": s["wall_s"],
                        "failures": [r["failure"] or r["failed_criteria"] for r in s["rows"] if not r["success"]]}
    out["bench_total_s"] = time.perf_counter() - t0
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
