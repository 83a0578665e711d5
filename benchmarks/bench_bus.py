"""Benchmark of the bus and the sim node; prints one JSON object.

- ``state_latency_ms``: publish -> subscriber in another process (a sim process on tcp/127.0.0.1, this process
  subscribing), from the state's ``wall_time`` (set just before the put) to the callback; median, p99, max.
  Goal p99 <= 5 ms on loopback.
- ``command_latency``: a command published here -> applied in the sim process's loop (its ``applied`` record's
  ``wall_time``), median and p99 in ms; and the control ticks from application to the first control tick that
  uses it (in-process, every phase of the control period).
- ``rtf``: real-time factor of the node, paced and ``fast``, with the whole-body controller and with the joint
  PD hold (the runtime's own overhead), and the controller's tick time.
- ``flood``: 1000 malformed commands/s for a few seconds against a paced sim process: commands refused, the
  real-time factor and the missed control deadlines during the flood vs. before it (500 Hz held or not).

Usage: ``python benchmarks/bench_bus.py [--quick]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from server import bus  # noqa: E402
from server.cli import spawn_sim, stop_process  # noqa: E402
from server.client import Client  # noqa: E402


def _pct(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def state_and_command_latency(seconds: float) -> dict:
    ep = bus.free_endpoint()
    sim = spawn_sim(ep, "--controller", "joint-hold")
    try:
        with bus.open_session(connect=[ep]) as z, Client(session=z, role=None) as c:
            c.wait_for_sim(timeout=60)
            lat: list[float] = []
            raw: list[tuple[float, bytes]] = []
            applied: list[bytes] = []
            sub = z.declare_subscriber(bus.key_state(), lambda s: raw.append((time.time(), s.payload.to_bytes())))
            sub2 = z.declare_subscriber(bus.key_applied(), lambda s: applied.append(s.payload.to_bytes()))
            time.sleep(seconds)
            sub.undeclare()
            for t_recv, b in raw:
                lat.append((t_recv - bus.decode(b, bus.State).wall_time) * 1e3)
            # commands: a gripper width every 20 ms, timed from the put to its application in the sim loop
            sent: dict[float, float] = {}
            for i in range(100):
                w = round(0.001 * (i % 50) + 0.0005 * (i // 50), 6)
                cmd = bus.GripperCmd(action="width", width=w)
                sent[w] = time.time()
                c.publish(cmd)
                time.sleep(0.02)
            time.sleep(0.5)
            sub2.undeclare()
            cmd_lat = []
            for b in applied:
                a = bus.decode(b, bus.AppliedCmd)
                if a.kind == "gripper":
                    w = bus.decode(bytes(a.cmd), bus.GripperCmd).width
                    if w in sent:
                        cmd_lat.append((a.wall_time - sent[w]) * 1e3)
            return {"state_latency_ms": _pct(lat), "states_per_s": len(raw) / seconds,
                    "command_publish_to_applied_ms": _pct(cmd_lat)}
    finally:
        stop_process(sim, 10.0)


def ticks_to_first_affected() -> dict:
    """Apply an e-stop and a keypoint command at every phase of the control period; count control ticks until a
    tick uses it (the e-stop's damping torque is set at once, the keypoints enter the next compute)."""
    from server.sim_node import JointHoldController, Simulation

    out = {}
    for kind in ("estop", "keypoints"):
        worst = 0
        for phase in range(2):
            sim = Simulation(controller=JointHoldController())
            seen: list[int] = []
            orig = sim.controller.set_targets
            sim.step(100 + phase)
            tick0 = sim.control_ticks
            if kind == "estop":
                sim.submit("estop", b'{"action": "engage"}')
                ticks = sim.estop_tick - tick0
            else:
                p = sim.state().base.position
                sim.submit("keypoints", json.dumps({"base": [{"t": 0.5, "position": [p[0], p[1], p[2] - 0.02],
                                                              "quaternion": [1, 0, 0, 0]}]}).encode())
                # the targets are set at once; the first compute after this uses them
                calls = []
                c0 = sim.controller.compute
                sim.controller.compute = lambda t, q, v: (calls.append(sim.control_ticks), c0(t, q, v))[1]
                sim.step(2)
                ticks = calls[0] - tick0
            worst = max(worst, ticks)
            del seen, orig
        out[kind] = worst
    return {"control_ticks_to_first_affected_max": out}


def rtf(seconds_wbc: float, seconds_hold: float) -> dict:
    from server.sim_node import JointHoldController, Simulation, SimNode

    res = {}
    for name, ctrl, secs in (("wbc", None, seconds_wbc), ("joint_hold", "hold", seconds_hold)):
        for fast in (False, True):
            ep = bus.free_endpoint()
            with bus.open_session(listen=[ep]) as z:
                sim = Simulation(controller=JointHoldController() if ctrl else None)
                node = SimNode(sim, z, fast=fast)
                w0 = time.perf_counter()
                asyncio.run(node.run(duration=secs))
                wall = time.perf_counter() - w0
                res[f"{name}_{'fast' if fast else 'paced'}"] = {
                    "sim_s": sim.t, "wall_s": wall, "rtf": sim.t / wall, "missed_deadlines": sim.missed_deadlines,
                    "control_ticks": sim.control_ticks, "states_published": node.published_states,
                    "controller_tick_ms": float(getattr(sim.last_status, "tick_ms", 0.0) or
                                                getattr(sim.last_status, "solve_ms", 0.0))}
    return res


def flood(seconds: float, rate: float = 1000.0) -> dict:
    ep = bus.free_endpoint()
    sim = spawn_sim(ep, "--controller", "joint-hold")
    try:
        with Client(connect=[ep], role=None) as c:
            c.wait_for_sim(timeout=60)
            time.sleep(1.0)
            s0 = c.status()
            w0 = time.monotonic()
            time.sleep(seconds)
            s1 = c.status()
            base = {"rtf": (s1.t - s0.t) / (time.monotonic() - w0), "missed": s1.missed_deadlines - s0.missed_deadlines}
            garbage = [("keypoints", b"{garbage"), ("keypoints", b'{"base": [{"t": -1, "position": [0, 0, 0.4], '
                                                               b'"quaternion": [1, 0, 0, 0]}]}'),
                       ("gripper", b'{"action": 3}'), ("sim", b'{"action": "step", "n": 0}'), ("estop", b"\xff")]
            n = 0
            w0 = time.monotonic()
            t_sim0 = c.status().t
            missed0 = c.status().missed_deadlines
            while time.monotonic() - w0 < seconds:
                target = int((time.monotonic() - w0) * rate)
                while n < target:
                    k, p = garbage[n % len(garbage)]
                    c.publish_raw(k, p)
                    n += 1
                time.sleep(0.001)
            wall = time.monotonic() - w0
            s2 = c.status()
            time.sleep(0.5)
            s3 = c.status()
            return {"commands_sent": n, "rate_per_s": n / wall, "refused": s3.refused_commands,
                    "rtf_during_flood": (s2.t - t_sim0) / wall, "missed_deadlines_during_flood": s2.missed_deadlines - missed0,
                    "control_hz_during_flood": 500.0 * (s2.t - t_sim0) / wall,
                    "rtf_before": base["rtf"], "missed_before": base["missed"],
                    "held_500hz": bool((s2.t - t_sim0) / wall > 0.97)}
    finally:
        stop_process(sim, 10.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    a = ap.parse_args()
    q = a.quick
    out: dict = {"machine_cpus": os.cpu_count()}
    out.update(state_and_command_latency(2.0 if q else 5.0))
    out.update(ticks_to_first_affected())
    out["rtf"] = rtf(0.5 if q else 2.0, 1.0 if q else 3.0)
    out["flood"] = flood(2.0 if q else 4.0)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
