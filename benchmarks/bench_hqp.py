"""Benchmark of control.hqp on a quadruped whole-body tick; prints one JSON object.

Problem (x = [vdot (25); lambda (12)], n = 37), data from the real robot model (Pinocchio, models.build_pinocchio)
at a slowly moving standing state (500 Hz ticks, the trunk and joints swaying at 0.3-0.7 Hz):

- level 0: floating-base dynamics (6 rows) + stance-foot contact (12 rows) as equalities; friction pyramids
  (4 feet x 4 faces), normal-force bounds (4 x 2) and torque limits through eq (5) (2 x 19) as inequalities;
- level 1: base pose (6 rows) + gripper pose (6 rows) accelerations;
- level 2: posture (25 rows) + force regularisation (12 rows).

Scenarios: ``nominal`` (published limits, mu = 0.6: the inequalities stay inactive) and ``stressed``
(mu = 0.3, leg torque limits at 30 %, a +-3 m/s^2 lateral base acceleration demand: friction faces and torque
limits become active and the active set changes during the run). Each runs 10^4 solves of
HierarchicalQP (reused, warm) and of naive_solve on the same data; times are wall-clock per solve.
This three-level hierarchy is the solver's benchmark problem, not the controller's priority list: it keeps the
torque limits in the level of the contacts.

Scenario ``door_controller``: the controller's own hierarchy (control.wbc's five levels: floating base and
torque limits > contact, friction and joint limits > base, gripper, swing feet, fingers > base xy and gripper
orientation > posture and force regularisation), recorded at every control tick of the default door mission
in MuJoCo (the approach's walking, the grasp, the handle turn and the walking push; ``--quick``: up to the
grasp), then solved again by a fresh HierarchicalQP, by piqp alone and by naive_solve.
Every scenario also times the Python reference of the same solver (``HierarchicalQP(native=False)``: control/hqp.py
without its compiled kernels) on the same ticks, and compares its level costs.
``python benchmarks/bench_hqp.py [--ticks N] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import pinocchio as pin

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import models  # noqa: E402
from control.hqp import HierarchicalQP, Level, naive_solve  # noqa: E402

DT = 0.002  # controller period (500 Hz)


class TickProblem:
    """Builds the three-level hierarchy of one whole-body tick at time t (see the module docstring)."""

    def __init__(self, scenario: str = "nominal", seed: int = 0) -> None:
        if scenario not in ("nominal", "stressed"):
            raise ValueError(f"unknown scenario {scenario!r}")
        self.scenario = scenario
        self.model = models.build_pinocchio()
        self.data = self.model.createData()
        m = self.model
        self.nv = m.nv
        self.feet = [m.getFrameId(f) for f in models.FEET]
        self.grip = m.getFrameId("gripper")
        q0, _ = models.to_pinocchio(None, models.standing_qpos(arm=(0.0, -0.6, 0.9, -0.3, 0.0)), np.zeros(models.NV))
        self.q0 = q0
        rng = np.random.default_rng(seed)
        self.amp = np.zeros(self.nv)
        self.amp[:6] = [0.01, 0.01, 0.03, 0.08, 0.08, 0.1]  # base: m and rad
        self.amp[6:] = 0.05
        self.amp[6 + 12 :] = 0.15  # arm sways more
        self.amp[-2:] = 0.005
        self.omega = 2 * np.pi * rng.uniform(0.3, 0.7, self.nv)
        self.phase = rng.uniform(0, 2 * np.pi, self.nv)
        self.grip_amp = rng.uniform(0.5, 1.5, 6)
        self.grip_omega = 2 * np.pi * rng.uniform(0.3, 0.7, 6)
        self.mass = float(sum(inert.mass for inert in m.inertias))
        tau_max = models.effort_limits().astype(float)
        if scenario == "stressed":
            tau_max[:12] *= 0.3
            self.mu = 0.3
        else:
            self.mu = 0.6
        self.tau_max = tau_max
        self.f_min, self.f_max = 5.0, 400.0
        self.kp, self.kd = 100.0, 20.0
        self.w_force = 0.03

    def levels(self, t: float) -> list[Level]:
        """The hierarchy at time t."""
        m, d, nv = self.model, self.data, self.nv
        s = np.sin(self.omega * t + self.phase)
        c = np.cos(self.omega * t + self.phase)
        dq = self.amp * s
        q = pin.integrate(m, self.q0, dq)
        v = self.amp * self.omega * c
        M = pin.crba(m, d, q)
        M = np.triu(M) + np.triu(M, 1).T
        h = pin.nonLinearEffects(m, d, q, v)
        pin.computeJointJacobians(m, d, q)
        pin.forwardKinematics(m, d, q, v, np.zeros(nv))
        pin.updateFramePlacements(m, d)
        LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        Jc = np.vstack([pin.getFrameJacobian(m, d, f, LWA)[:3] for f in self.feet])  # 12 x 25
        dJv_c = np.concatenate([pin.getFrameClassicalAcceleration(m, d, f, LWA).linear for f in self.feet])
        Jg = pin.getFrameJacobian(m, d, self.grip, LWA)
        dJv_g = pin.getFrameClassicalAcceleration(m, d, self.grip, LWA).vector
        nf = 12
        n = nv + nf
        # level 0: dynamics (unactuated rows) and contacts; friction, normal bounds, torque limits
        A0 = np.zeros((18, n))
        A0[:6, :nv] = M[:6]
        A0[:6, nv:] = -Jc[:, :6].T
        A0[6:, :nv] = Jc
        b0 = np.concatenate((-h[:6], -dJv_c))
        mu = self.mu
        C_fr = np.zeros((24, n))
        d_fr = np.zeros(24)
        for i in range(4):
            fx, fy, fz = nv + 3 * i, nv + 3 * i + 1, nv + 3 * i + 2
            rows = C_fr[6 * i : 6 * i + 6]
            rows[0, fx], rows[0, fz] = 1.0, -mu
            rows[1, fx], rows[1, fz] = -1.0, -mu
            rows[2, fy], rows[2, fz] = 1.0, -mu
            rows[3, fy], rows[3, fz] = -1.0, -mu
            rows[4, fz] = -1.0
            rows[5, fz] = 1.0
            d_fr[6 * i + 4] = -self.f_min
            d_fr[6 * i + 5] = self.f_max
        T = np.hstack((M[6:], -Jc[:, 6:].T))  # tau = T x + h_a  (eq 5)
        C_tau = np.vstack((T, -T))
        d_tau = np.concatenate((self.tau_max - h[6:], self.tau_max + h[6:]))
        lev0 = Level(A0, b0, np.vstack((C_fr, C_tau)), np.concatenate((d_fr, d_tau)), name="physics")
        # level 1: base and gripper accelerations (PD + feed-forward)
        A1 = np.zeros((12, n))
        A1[:6, :6] = np.eye(6)
        A1[6:, :nv] = Jg
        a_base = -self.kp * dq[:6] - self.kd * v[:6]
        if self.scenario == "stressed":
            a_base[1] += 3.0 * np.sin(2 * np.pi * 0.25 * t)
        a_grip = self.grip_amp * np.sin(self.grip_omega * t) - dJv_g
        lev1 = Level(A1, np.concatenate((a_base, a_grip)), name="base+gripper")
        # level 2: posture and force regularisation
        A2 = np.zeros((nv + nf, n))
        A2[:nv, :nv] = np.eye(nv)
        A2[nv:, nv:] = self.w_force * np.eye(nf)
        f_nom = np.tile([0.0, 0.0, self.mass * 9.81 / 4], 4)
        b2 = np.concatenate((-self.kp * dq - self.kd * v, self.w_force * f_nom))
        b2[:6] = 0.0
        lev2 = Level(A2, b2, name="posture+force")
        return [lev0, lev1, lev2]


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q))


def _stats(t: np.ndarray) -> dict:
    """Median, p99 and max of per-solve times (seconds) in ms."""
    return {"median_ms": _pct(t, 50) * 1e3, "p99_ms": _pct(t, 99) * 1e3, "max_ms": float(t.max() * 1e3)}


def _level_costs(levels: list[Level], x: np.ndarray) -> np.ndarray:
    """Eq (4)'s value per level at x: ||A x - b||^2 + ||max(0, C x - d)||^2."""
    out = np.zeros(len(levels))
    for p, lv in enumerate(levels):
        if lv.A is not None:
            out[p] += float(np.sum((lv.A @ x - lv.b) ** 2))
        if lv.C is not None:
            out[p] += float(np.sum(np.maximum(lv.C @ x - lv.d, 0) ** 2))
    return out


def _physics_error(levels: list[Level], x: np.ndarray) -> tuple[float, float]:
    """(max |A_0 x - b_0|, max(C_0 x - d_0)): how exactly the top level (dynamics, contacts, limits) holds."""
    lv = levels[0]
    return float(np.abs(lv.A @ x - lv.b).max()), float((lv.C @ x - lv.d).max())


def door_controller_levels(ticks: int, quick: bool = False) -> list[list[Level]]:
    """The whole-body controller's hierarchies of the first ``ticks`` control ticks of the default door mission
    (simulated in MuJoCo up to the walking push, or up to the grasp with ``quick``), as the controller built them."""
    from server.door_mission import DoorMission

    mission = DoorMission(stop_after="grasp" if quick else "push_open")
    solver = mission.core.controller.solver
    solve = solver.solve
    recorded: list[list[Level]] = []

    def recording(levels, n=None):
        recorded.append(list(levels))
        return solve(levels, n)

    solver.solve = recording  # this instance only: the controller solves as ever, the levels are kept
    mission.run()
    return recorded[:ticks]


def run_scenario(scenario: str, ticks: int, repeats: int = 3, quick: bool = False) -> dict:
    """Time HierarchicalQP (one instance, warm), piqp alone and naive_solve on the same slowly varying ticks."""
    if scenario == "door_controller":
        data = door_controller_levels(ticks, quick)
        ticks = len(data)
    else:
        prob = TickProblem(scenario)
        data = [prob.levels(i * DT) for i in range(ticks)]
    n_levels = len(data[0])
    wall = np.empty((repeats, ticks))
    cpu = np.empty(ticks)
    methods: dict[str, int] = {}
    piqp_tick = np.zeros(ticks, dtype=bool)
    not_ok = 0
    relaxed = np.zeros(n_levels)
    xs = np.empty((ticks, 37))
    for rep in range(repeats):  # fresh solver each time: the same work, so the per-tick minimum filters preemption
        solver = HierarchicalQP()
        for i, levels in enumerate(data):
            c0 = time.thread_time()
            t0 = time.perf_counter()
            x, st = solver.solve(levels)
            wall[rep, i] = time.perf_counter() - t0
            if rep == 0:
                cpu[i] = time.thread_time() - c0
                xs[i] = x
                piqp_tick[i] = st.piqp_calls > 0
                not_ok += not st.ok
                relaxed += st.relaxed
                for lv in st.levels:
                    methods[lv.method] = methods.get(lv.method, 0) + 1
    best = wall.min(axis=0)
    # the Python reference of the same solver (control/hqp.py without its compiled kernels), same ticks
    reference = HierarchicalQP(native=False)
    t_ref = np.empty(ticks)
    ref_dcost = np.empty(ticks)
    for i, levels in enumerate(data):
        t0 = time.perf_counter()
        xr, st_r = reference.solve(levels)
        t_ref[i] = time.perf_counter() - t0
        ch, cr = _level_costs(levels, xs[i]), _level_costs(levels, xr)
        ref_dcost[i] = float(np.max(np.abs(cr - ch) / (1.0 + np.abs(ch))))
    # piqp only (no hot start, no polish): instance reuse alone
    plain = HierarchicalQP(hot_start=False, polish=False)
    t_plain = np.empty(ticks)
    for i, levels in enumerate(data):
        t0 = time.perf_counter()
        plain.solve(levels)
        t_plain[i] = time.perf_counter() - t0
    t_naive = np.empty(ticks)
    dx = np.empty(ticks)
    rel = np.empty((ticks, n_levels))  # (naive - hqp) / (1 + hqp) per level
    phys = np.empty((ticks, 4))  # hqp |A0 x - b0|, hqp max(C0 x - d0), the same for naive
    for i, levels in enumerate(data):
        t0 = time.perf_counter()
        xn = naive_solve(levels)
        t_naive[i] = time.perf_counter() - t0
        dx[i] = np.abs(xn - xs[i]).max()
        ch, cn = _level_costs(levels, xs[i]), _level_costs(levels, xn)
        rel[i] = (cn - ch) / (1.0 + ch)
        phys[i] = (*_physics_error(levels, xs[i]), *_physics_error(levels, xn))
    # where the time goes (a separate run with the section timers on)
    prof_solver = HierarchicalQP(profile=True)
    for levels in data:
        prof_solver.solve(levels)
    prof = prof_solver.profile
    g = np.array([np.concatenate([lv.C @ x - lv.d for lv in levels if lv.k]) for levels, x in zip(data, xs)])
    active = g > -1e-6
    raw = wall[0]
    return {
        "ticks": ticks,
        "levels": [lv.name for lv in data[0]],
        "hqp_wall": _stats(raw),
        "hqp_wall_min_of_%d_repeats" % repeats: _stats(best),
        "hqp_cpu": _stats(cpu),
        "hqp_wall_ticks_with_piqp": _stats(raw[piqp_tick]) if piqp_tick.any() else None,
        "hqp_wall_ticks_without_piqp": _stats(raw[~piqp_tick]),
        "compiled_kernels": solver.native,
        "python_reference_wall": _stats(t_ref),
        "ratio_median_python_reference_over_hqp": _pct(t_ref, 50) / _pct(raw, 50),
        "python_reference_level_cost_rel_diff_median": float(np.median(ref_dcost)),
        "python_reference_level_cost_rel_diff_max": float(ref_dcost.max()),
        "piqp_only_wall": _stats(t_plain),
        "naive_wall": _stats(t_naive),
        "ratio_median_naive_over_hqp": _pct(t_naive, 50) / _pct(raw, 50),
        "ratio_p99_naive_over_hqp": _pct(t_naive, 99) / _pct(raw, 99),
        "ticks_with_piqp_call": int(piqp_tick.sum()),
        "ticks_not_ok": int(not_ok),
        "level_methods": methods,
        "relaxed_fraction_per_level": (relaxed / ticks).round(4).tolist(),
        "active_inequality_rows_mean": float(active.sum(axis=1).mean()),
        "active_inequality_rows_max": int(active.sum(axis=1).max()),
        "ticks_active_set_changed": int(np.count_nonzero(np.any(active[1:] != active[:-1], axis=1))),
        "vs_naive": {
            "max_abs_dx": float(dx.max()),
            "median_abs_dx": float(np.median(dx)),
            "level_cost_rel_diff_naive_minus_hqp_median": np.median(rel, axis=0).tolist(),
            "level_cost_rel_diff_naive_minus_hqp_min": rel.min(axis=0).tolist(),
            "level_cost_rel_diff_naive_minus_hqp_max": rel.max(axis=0).tolist(),
            "hqp_top_level_max_eq_residual": float(phys[:, 0].max()),
            "hqp_top_level_max_ineq_violation": float(phys[:, 1].max()),
            "naive_top_level_max_eq_residual": float(phys[:, 2].max()),
            "naive_top_level_max_ineq_violation": float(phys[:, 3].max()),
        },
        "profile_fractions": {k: round(v, 4) for k, v in prof.fractions().items()},
        "profile_us_per_solve": {k: round(v / prof.calls * 1e6, 1) for k, v in prof.seconds.items()},
        "profile_total_us_per_solve": round(prof.total / prof.calls * 1e6, 1),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=10_000)
    ap.add_argument("--quick", action="store_true", help="1000 ticks")
    args = ap.parse_args(argv)
    ticks = 1000 if args.quick else args.ticks
    if ticks < 10:
        raise SystemExit("--ticks must be at least 10")
    res: dict = {
        "benchmark": "hqp",
        "n": 37,
        "levels": "physics (18 eq, 62 ineq) > base+gripper (12 eq) > posture+force (37 eq)",
        "ticks": ticks,
        "goal": {"median_ms": 0.5, "p99_ms": 1.0},
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "loadavg_start": [round(v, 2) for v in os.getloadavg()]},
        "notes": "wall = perf_counter per solve (what a control tick sees); min_of_3: per tick the minimum over "
                 "3 runs of the same sequence (filters preemption on a shared machine); cpu = thread CPU time.",
    }
    for sc in ("nominal", "stressed", "door_controller"):
        res[sc] = run_scenario(sc, ticks, quick=args.quick)
    res["machine"]["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    nom = res["nominal"]
    res["hqp_median_ms"] = nom["hqp_wall"]["median_ms"]
    res["hqp_p99_ms"] = nom["hqp_wall"]["p99_ms"]
    res["naive_median_ms"] = nom["naive_wall"]["median_ms"]
    res["naive_p99_ms"] = nom["naive_wall"]["p99_ms"]
    res["ratio_median"] = nom["ratio_median_naive_over_hqp"]
    door = res["door_controller"]
    res["door_controller_hqp_median_ms"] = door["hqp_wall"]["median_ms"]
    res["door_controller_hqp_p99_ms"] = door["hqp_wall"]["p99_ms"]
    res["door_controller_ratio_median"] = door["ratio_median_naive_over_hqp"]
    res["goal_met_wall"] = {
        sc: bool(res[sc]["hqp_wall"]["median_ms"] <= 0.5 and res[sc]["hqp_wall"]["p99_ms"] <= 1.0)
        for sc in ("nominal", "stressed", "door_controller")
    }
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
