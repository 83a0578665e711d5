"""Benchmark of the world model: MuJoCo steps per second for the scene at its 1 ms timestep, and what dominates.

Scenario: the default scene (robot, floor, closed and latched door), the robot standing on its four feet under a
joint PD hold that is part of the model (joint springs with ``springref`` = the standing keyframe plus joint
damping, so the loop is physics only, no Python controller). Prints one JSON object:

- ``mj_step_*``: raw ``mujoco.mj_step`` in a Python loop; ``rollout_steps_per_s``: the same physics in MuJoCo's
  native rollout loop (no per-step Python);
- ``sim_step_us`` vs ``mj_step_us``: the cost of ``models.sim_step`` (latch update, then mj_step);
- ``timer_fraction``: shares of ``mjTIMER_STEP`` from MuJoCo's own timers (``data.timer[mjtTimer.*]``), collected
  with a ``perf_counter`` time callback, whose overhead ``timer_callback_slowdown`` reports;
- ``stage_us``: a second, independent breakdown: the forward pass called stage by stage
  (mj_fwdPosition, mj_fwdVelocity, mj_fwdActuation, mj_fwdAcceleration, mj_fwdConstraint, mj_implicit), each timed.

Usage: ``python benchmarks/bench_models.py [--steps N] [--rounds R]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import mujoco
import numpy as np

import models

KP_LEG, KD_LEG = 150.0, 4.0
KP_ARM, KD_ARM = 20.0, 0.5


def held_scene() -> mujoco.MjModel:
    """The default scene with a PD hold of the standing keyframe built in: joint stiffness about the keyframe
    angles (tau = -kp (q - q_stand)) and joint damping (tau = -kd qdot), integrated by MuJoCo itself."""
    spec = models.scene_spec()
    q_stand = models.standing_qpos()[7:]
    for i, name in enumerate(models.ROBOT_JOINTS):
        j = spec.joint(name)
        leg = name in models.LEG_JOINTS
        j.stiffness = [KP_LEG if leg else KP_ARM, 0.0, 0.0]
        j.springref = float(q_stand[i])
        j.damping = [KD_LEG if leg else KD_ARM, 0.0, 0.0]
    return spec.compile()


def settled(m: mujoco.MjModel) -> mujoco.MjData:
    """Data at the standing keyframe after 0.5 s of settling onto the floor."""
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    for _ in range(500):
        models.sim_step(m, d)
    return d


def time_loop(step, m: mujoco.MjModel, d: mujoco.MjData, n: int) -> float:
    """Seconds per call of ``step(m, d)`` over ``n`` calls."""
    t0 = time.perf_counter()
    for _ in range(n):
        step(m, d)
    return (time.perf_counter() - t0) / n


def best_of(fn, repeats: int = 3) -> float:
    return min(fn() for _ in range(repeats))


def timer_fractions(m: mujoco.MjModel, d0: mujoco.MjData, n: int) -> tuple[dict[str, float], float]:
    """Shares of mjTIMER_STEP measured by MuJoCo's timers, and the slowdown the Python time callback causes."""
    T = mujoco.mjtTimer
    d = mujoco.MjData(m)
    mujoco.mj_copyData(d, m, d0)
    plain = time_loop(mujoco.mj_step, m, d, n)
    mujoco.mj_copyData(d, m, d0)
    mujoco.set_mjcb_time(time.perf_counter)
    try:
        for i in range(len(d.timer)):
            d.timer[i].duration, d.timer[i].number = 0.0, 0
        timed = time_loop(mujoco.mj_step, m, d, n)
        dur = {name: float(d.timer[int(getattr(T, f"mjTIMER_{name}"))].duration) for name in (
            "STEP", "FORWARD", "POSITION", "POS_KINEMATICS", "POS_INERTIA", "POS_COLLISION", "COL_BROAD",
            "COL_NARROW", "POS_MAKE", "POS_PROJECT", "VELOCITY", "ACTUATION", "CONSTRAINT", "ADVANCE")}
    finally:
        mujoco.set_mjcb_time(None)
    step = dur["STEP"]
    frac = {
        "kinematics": dur["POS_KINEMATICS"] / step,
        "inertia": dur["POS_INERTIA"] / step,
        "collision": dur["POS_COLLISION"] / step,
        "collision_broad": dur["COL_BROAD"] / step,
        "collision_narrow": dur["COL_NARROW"] / step,
        "make_constraint": dur["POS_MAKE"] / step,
        "project_constraint": dur["POS_PROJECT"] / step,
        "velocity": dur["VELOCITY"] / step,
        "actuation": dur["ACTUATION"] / step,
        "constraint_solver": dur["CONSTRAINT"] / step,
        "integrator": dur["ADVANCE"] / step,
    }
    frac["other"] = max(0.0, 1.0 - sum(v for k, v in frac.items() if not k.startswith("collision_")))
    return {k: round(v, 4) for k, v in frac.items()}, timed / plain


def stage_times(m: mujoco.MjModel, d0: mujoco.MjData, n: int) -> dict[str, float]:
    """Mean microseconds per stage, calling the forward pass and the implicit-fast integrator stage by stage."""
    stages = (("position (kinematics, inertia, collision, constraint make)", mujoco.mj_fwdPosition),
              ("velocity (passive, bias)", mujoco.mj_fwdVelocity),
              ("actuation", mujoco.mj_fwdActuation),
              ("acceleration (unconstrained)", mujoco.mj_fwdAcceleration),
              ("constraint solver", mujoco.mj_fwdConstraint),
              ("integrator (implicitfast)", mujoco.mj_implicit))
    d = mujoco.MjData(m)
    mujoco.mj_copyData(d, m, d0)
    acc = np.zeros(len(stages))
    clock = time.perf_counter_ns
    for _ in range(n):
        for k, (_, fn) in enumerate(stages):
            t0 = clock()
            fn(m, d)
            acc[k] += clock() - t0
    out = {name: round(float(acc[k]) / n / 1000.0, 3) for k, (name, _) in enumerate(stages)}
    # collision alone, on the same states
    mujoco.mj_copyData(d, m, d0)
    mujoco.mj_fwdPosition(m, d)
    out["of which collision (mj_collision alone)"] = round(1e6 * best_of(lambda: time_loop(mujoco.mj_collision, m, d, n)), 3)
    return out


def contact_stats(m: mujoco.MjModel, d0: mujoco.MjData, n: int) -> dict[str, float]:
    d = mujoco.MjData(m)
    mujoco.mj_copyData(d, m, d0)
    ncon, nefc, niter = [], [], []
    for _ in range(n):
        mujoco.mj_step(m, d)
        ncon.append(d.ncon)
        nefc.append(d.nefc)
        niter.append(int(d.solver_niter[0]))
    return {"ncon_mean": float(np.mean(ncon)), "nefc_mean": float(np.mean(nefc)),
            "solver_iterations_mean": float(np.mean(niter)), "trunk_height_m": round(float(d.qpos[2]), 4),
            "latched": models.latch_engaged(m, d)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000, help="steps per timed loop")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds (best is reported)")
    args = ap.parse_args()
    n = args.steps

    m = held_scene()
    d0 = settled(m)

    def fresh() -> mujoco.MjData:
        d = mujoco.MjData(m)
        mujoco.mj_copyData(d, m, d0)
        return d

    # interleaved rounds, best of each: the machine is shared, so compare like with like
    rounds = {"mj_step": [], "sim_step": [], "update_latch": []}
    for _ in range(args.rounds):
        for name, fn in (("mj_step", mujoco.mj_step), ("sim_step", models.sim_step),
                         ("update_latch", models.update_latch)):
            rounds[name].append(time_loop(fn, m, fresh(), n))
    mj_step_s, sim_step_s, latch_s = (min(rounds[k]) for k in ("mj_step", "sim_step", "update_latch"))

    # native loop: MuJoCo's rollout (one thread, no Python per step)
    from mujoco import rollout

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d0, state0, spec)
    ctrl = np.zeros((1, n, m.nu))

    def native() -> float:
        t0 = time.perf_counter()
        rollout.rollout(m, fresh(), state0[None, :], ctrl, nstep=n)
        return (time.perf_counter() - t0) / n

    rollout_s = best_of(native, args.rounds)

    fractions, slowdown = timer_fractions(m, d0, n)
    stages = stage_times(m, d0, n)
    top = max((k for k in fractions if not k.startswith("collision_") and k != "other"), key=fractions.get)

    out = {
        "benchmark": "models",
        "scenario": "default scene, robot standing under a built-in joint PD hold (springs + damping), "
                    "door closed and latched; physics only",
        "mujoco": mujoco.__version__,
        "machine": platform.processor() or platform.machine(),
        "timestep_s": float(m.opt.timestep),
        "integrator": "implicitfast",
        "cone": "elliptic",
        "nq": int(m.nq), "nv": int(m.nv), "ngeom": int(m.ngeom),
        "steps_per_loop": n,
        "mj_step_steps_per_s": round(1.0 / mj_step_s),
        "mj_step_us": round(1e6 * mj_step_s, 3),
        "realtime_factor_mj_step": round(m.opt.timestep / mj_step_s, 1),
        "rollout_steps_per_s": round(1.0 / rollout_s),
        "rollout_us": round(1e6 * rollout_s, 3),
        "sim_step_us": round(1e6 * sim_step_s, 3),
        "sim_step_steps_per_s": round(1.0 / sim_step_s),
        "latch_overhead_us": round(1e6 * (sim_step_s - mj_step_s), 3),
        "latch_overhead_fraction": round((sim_step_s - mj_step_s) / mj_step_s, 3),
        "update_latch_alone_us": round(1e6 * latch_s, 3),
        **contact_stats(m, d0, 500),
        "timer_fraction": fractions,
        "timer_callback_slowdown": round(slowdown, 2),
        "stage_us": stages,
        "dominant": top,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
