"""Benchmark of the browser UI: prints one JSON object.

Targets (issue 7): with two browsers connected the sim holds a real-time factor >= 0.98 at 500 Hz control;
the UI node costs <= 20 % of a core; a drag reaches a new plan on screen within 100 ms.

Setup: ``quadmanip sim --headless`` (whole-body controller, MuJoCo at 1 kHz, control at 500 Hz, paced to wall
time) in a subprocess; the UiNode in this process; two headless Chromium pages (Playwright, software WebGL) in
their own processes. Phases of ``--seconds`` each:

1. ``sim_alone``: the sim with nobody watching (the machine's own baseline);
2. ``ui_no_browser``: the UI node subscribed, no browser;
3. ``ui_two_browsers``: the UI node with two browsers connected.

Per phase: the sim's real-time factor (sim seconds / wall seconds over the phase, from the states it publishes),
its missed deadlines, and this process's CPU time / wall time (the UI node: viser, its update loop, Zenoh;
the Playwright driver idles). Then ``--drags`` gizmo drag messages are fed through viser's dispatch for one
connected operator with Live edit on: the time to the redrawn preview in the scene, and to the new plan
published by the sim. ``--same-process`` runs the SimNode in a thread of this process instead (as
``quadmanip run`` does); the CPU share then includes the sim.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import subprocess
import sys
import threading
import time

import numpy as np

from server import bus
from server.ui_node import UiNode

CHROMIUM = "/usr/bin/chromium"
TARGETS = ("rtf_two_browsers>=0.98", "ui_cpu_share<=0.20", "drag_to_plan_on_screen<=100ms")  # issue 7's goals
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]


class StateWatch:
    """Latest state and every plan (with arrival time), from a subscriber of our own."""

    def __init__(self, session: object, robot: str) -> None:
        self.state: bus.State | None = None
        self.plans: list[tuple[float, bus.Plan]] = []
        self.subs = [session.declare_subscriber(bus.key_state(robot), self._st),  # type: ignore[attr-defined]
                     session.declare_subscriber(bus.key_plan(robot), self._pl)]  # type: ignore[attr-defined]

    def _st(self, s: object) -> None:
        self.state = bus.decode(s.payload.to_bytes(), bus.State)  # type: ignore[attr-defined]

    def _pl(self, s: object) -> None:
        self.plans.append((time.perf_counter(), bus.decode(s.payload.to_bytes(), bus.Plan)))  # type: ignore

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def wait(pred, timeout: float = 60.0, what: str = "condition"):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.005)
    raise TimeoutError(f"timed out waiting for {what}")


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def phase(watch: StateWatch, seconds: float) -> dict:
    """Sim RTF and missed deadlines from the published states, and this process's CPU share, over ``seconds``."""
    wait(lambda: watch.state is not None, what="state")
    s0, w0, c0 = watch.state, time.perf_counter(), cpu_s()
    time.sleep(seconds)
    s1, w1, c1 = watch.state, time.perf_counter(), cpu_s()
    wall = w1 - w0
    return {"rtf": round((s1.t - s0.t) / wall, 4), "rtf_reported": round(s1.rtf, 4),
            "missed_deadlines": s1.missed_deadlines - s0.missed_deadlines,
            "control_ticks": int(round((s1.t - s0.t) * 500)),
            "process_cpu_share": round((c1 - c0) / wall, 4), "wall_s": round(wall, 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=15.0, help="length of each phase (wall s)")
    p.add_argument("--drags", type=int, default=20, help="drag messages to time")
    p.add_argument("--same-process", action="store_true", help="SimNode in a thread of this process")
    p.add_argument("--controller", default="wbc", choices=["wbc", "joint-hold"])
    a = p.parse_args()
    robot = "aliengo"
    ep = bus.free_endpoint()
    proc = None
    sim_thread = None
    node = None
    if a.same_process:
        from server.sim_node import JointHoldController, SimNode, Simulation

        s_sim = bus.open_session(listen=[ep])
        sim = Simulation(controller=JointHoldController() if a.controller == "joint-hold" else None)
        node = SimNode(sim, s_sim, robot)
        sim_thread = threading.Thread(target=lambda: asyncio.run(node.run()), daemon=True)
        sim_thread.start()
    else:
        exe = os.path.join(os.path.dirname(sys.executable), "quadmanip")
        proc = subprocess.Popen([exe, "sim", "--headless", "--listen", ep, "--controller", a.controller],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    s_watch = bus.open_session(listen=[bus.free_endpoint()], connect=[ep])
    watch = StateWatch(s_watch, robot)
    out: dict = {"benchmark": "ui", "controller": a.controller, "control_hz": 500,
                 "sim": "thread of this process" if a.same_process else "subprocess (quadmanip sim --headless)",
                 "cpu_count": os.cpu_count(), "loadavg_start": [round(x, 2) for x in os.getloadavg()]}
    ui = None
    try:
        wait(lambda: watch.state is not None, timeout=120, what="the sim's first state")
        time.sleep(2.0)  # let the controller settle and the pacing find its rhythm
        out["sim_alone"] = phase(watch, a.seconds)

        s_ui = bus.open_session(listen=[bus.free_endpoint()], connect=[ep])
        ui = UiNode(s_ui, robot=robot, port=bus.free_port(), help_port=0).start()
        wait(lambda: ui.scene_ready.is_set(), timeout=60, what="the UI scene")
        time.sleep(1.0)
        out["ui_no_browser"] = phase(watch, a.seconds)
        if not os.path.exists(CHROMIUM):  # the browser phases need it, as the browser tests do
            out["ui_two_browsers"] = {"skipped": f"needs Debian's chromium at {CHROMIUM} (apt-get install chromium)"}
            out["targets"] = dict.fromkeys(TARGETS)
            return 0

        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            br = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            pages = []
            for _ in range(2):
                before = set(ui.server.get_clients())
                pg = br.new_context(viewport={"width": 1100, "height": 720}).new_page()
                pg.set_default_timeout(120000)
                pg.goto(ui.url)
                pg.get_by_role("button", name="E-STOP", exact=True).wait_for()
                new = wait(lambda: set(ui.server.get_clients()) - before, what="browser connection")
                pages.append((pg, max(new)))
            time.sleep(2.0)
            out["ui_two_browsers"] = phase(watch, a.seconds)
            out["ui_node_cpu_share_two_browsers"] = out["ui_two_browsers"]["process_cpu_share"]

            # drag latency: one operator, Live edit on, a gripper keypoint 10 cm ahead of the gripper
            pg, cid = pages[0]
            pg.get_by_role("checkbox", name="Live edit").check(no_wait_after=True)
            wait(lambda: ui._live_edit(cid), what="live edit")
            pg.get_by_role("button", name="Add gripper", exact=True).click(no_wait_after=True)
            wait(lambda: len(ui.editor.points["gripper"]) == 1, what="keypoint")
            k = ui.editor.points["gripper"][0]
            X = k.pose.copy()
            ui.inject_gizmo(k.kid, cid, "start")
            scene_ms, plan_ms = [], []
            for i in range(a.drags):
                X = X.copy()
                X[2, 3] += 0.004 * (1 if i % 10 < 5 else -1)
                v0, n0 = ui.preview_version, len(watch.plans)
                t0 = time.perf_counter()
                ui.inject_gizmo(k.kid, cid, "update", X)
                wait(lambda: ui.preview_version > v0, timeout=10, what="preview")
                scene_ms.append((time.perf_counter() - t0) * 1e3)
                try:
                    tp = wait(lambda: next((t for t, pl in watch.plans[n0:] if pl.gripper and
                                            np.allclose(pl.gripper[-1].position, X[:3, 3], atol=1e-6)), None),
                              timeout=10, what="plan")
                    plan_ms.append((tp - t0) * 1e3)
                except TimeoutError:
                    plan_ms.append(float("nan"))
                time.sleep(0.05)  # viser sends drag messages at most every 50 ms
            ui.inject_gizmo(k.kid, cid, "end")
            out["drag_to_scene_ms"] = {"median": round(float(np.median(scene_ms)), 2),
                                       "p95": round(float(np.percentile(scene_ms, 95)), 2),
                                       "max": round(float(np.max(scene_ms)), 2)}
            ok = [x for x in plan_ms if x == x]
            out["drag_to_bus_plan_ms"] = {"median": round(float(np.median(ok)), 2) if ok else None,
                                          "p95": round(float(np.percentile(ok, 95)), 2) if ok else None,
                                          "lost": len(plan_ms) - len(ok)}
            out["planner_redraw_ms_median"] = round(float(np.median(list(ui.timings))), 2)
            br.close()
        out["targets"] = dict(zip(TARGETS, (
            out["ui_two_browsers"]["rtf"] >= 0.98,
            (out["ui_node_cpu_share_two_browsers"] <= 0.20) if not a.same_process else None,
            out["drag_to_scene_ms"]["median"] <= 100.0,
        )))
        out["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    finally:
        if ui is not None:
            ui.stop()
        watch.close()
        s_watch.close()
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        if node is not None:
            node.stop()
            sim_thread.join(10)
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
