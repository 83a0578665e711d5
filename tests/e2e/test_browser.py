"""Real-browser tests of the UI: Debian's Chromium driven by Playwright, a SimNode and the UiNode on a loopback bus.

What they show: the page loads and the 3D canvas draws the scene; the E-STOP button changes the state's mode;
a keypoint added through the GUI appears in the plan the sim publishes; two browsers at once (two operators,
two liveliness tokens, shared keypoints, a drag lock); and a gizmo drag fed through viser's own message
dispatch (what a browser sends) updates the plan on the bus and in the scene, at every drag message. How fast
(the 100 ms target) is measured by ``benchmarks/bench_ui.py``, not asserted here.

The sim node uses the joint-hold controller (the whole-body controller's QP at 500 Hz would take both of the
CI machine's cores next to a software-rendered browser); the UI does not know the difference.
Screenshots go to pytest's tmp dir, and also to $QUADMANIP_SCREENSHOTS when that is set.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from server import bus
from server.sim_node import JointHoldController, SimNode, Simulation
from server.ui_node import UiNode

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Debian's chromium (apt-get install chromium)"),
]


def wait(pred, timeout=60.0, what="condition", every=0.005):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Watcher:
    """An independent bus client: the latest state and every plan the sim publishes."""

    def __init__(self, session, robot="aliengo"):
        self.state: bus.State | None = None
        self.plans: list[tuple[float, bus.Plan]] = []
        self.s1 = session.declare_subscriber(bus.key_state(robot), self._on_state)
        self.s2 = session.declare_subscriber(bus.key_plan(robot), self._on_plan)

    def _on_state(self, sample):
        self.state = bus.decode(sample.payload.to_bytes(), bus.State)

    def _on_plan(self, sample):
        self.plans.append((time.perf_counter(), bus.decode(sample.payload.to_bytes(), bus.Plan)))

    def close(self):
        self.s1.undeclare()
        self.s2.undeclare()


@pytest.fixture(scope="module")
def stack():
    """SimNode (thread) + UiNode + a watcher session, on free loopback ports."""
    ep = bus.free_endpoint()
    s_sim = bus.open_session(listen=[ep])
    sim = Simulation(controller=JointHoldController())
    node = SimNode(sim, s_sim, "aliengo")
    th = threading.Thread(target=lambda: asyncio.run(node.run()), daemon=True)
    th.start()
    s_ui = bus.open_session(listen=[bus.free_endpoint()], connect=[ep])
    ui = UiNode(s_ui, port=bus.free_port(), help_port=0, shadows=False).start()
    s_w = bus.open_session(listen=[bus.free_endpoint()], connect=[ep])
    watcher = Watcher(s_w)
    wait(lambda: ui.scene_ready.is_set() and watcher.state is not None, what="the UI to draw the sim's model")
    try:
        yield node, ui, watcher, s_w
    finally:
        watcher.close()
        ui.stop()
        node.stop()
        th.join(10)
        s_w.close()
        s_ui.close()
        s_sim.close()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            yield b
        finally:
            b.close()


@contextlib.contextmanager
def page_on(browser, ui, width=1100, height=720):
    """A fresh browser context on the UI, loaded (E-STOP shown) and registered as an operator."""
    before = set(ui.server.get_clients())
    ctx = browser.new_context(viewport={"width": width, "height": height})
    page = ctx.new_page()
    page.set_default_timeout(90000)  # software WebGL on a shared 2-core machine is slow
    page.goto(ui.url)
    page.get_by_role("button", name="E-STOP", exact=True).wait_for()
    new = wait(lambda: set(ui.server.get_clients()) - before, what="the browser to connect")
    cid = max(new)
    wait(lambda: cid in ui._ops and ui._ops[cid].h, what="the operator's panel")
    page.client_id = cid
    try:
        yield page
    finally:
        ctx.close()


@pytest.fixture(scope="module")
def page(stack, browser):
    """One operator's page, shared by the tests of this module (a page load takes tens of seconds of software
    rendering on a busy 2-core machine)."""
    with page_on(browser, stack[1]) as p:
        yield p


def click(page, name):
    page.get_by_role("button", name=name, exact=True).click(no_wait_after=True)


def clear_estop(ui, watcher):
    """Clear any e-stop and reset the world (the robot stands again)."""
    ui.publish(bus.EstopCmd(action="clear", source="test"))
    wait(lambda: watcher.state is not None and watcher.state.mode != "estop", what="e-stop cleared")
    ui.publish(bus.SimCmd(action="reset"))
    try:
        wait(lambda: watcher.state.base.position[2] > 0.3 and watcher.state.mode == "stand", timeout=20.0,
             what="standing after reset")
    except AssertionError:
        st = watcher.state
        raise AssertionError(f"not standing after reset: mode {st.mode}, z {st.base.position[2]:.3f}, t {st.t:.2f}, "
                             f"events {[e.what + ': ' + e.detail for e in list(ui._events)]}") from None


def save_screenshot(png: bytes, tmp_path: Path, name: str) -> Path:
    p = tmp_path / name
    p.write_bytes(png)
    out = os.environ.get("QUADMANIP_SCREENSHOTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        shutil.copy(p, Path(out) / name)
    return p


def test_page_loads_and_the_canvas_draws_the_scene(stack, page, tmp_path):
    from PIL import Image

    node, ui, watcher, _ = stack
    canvas = page.locator("canvas").first
    canvas.wait_for()
    time.sleep(2.0)  # software WebGL: let a few frames render
    box = canvas.bounding_box()
    page_png = page.screenshot()  # (an element screenshot waits for "stable", which a live canvas never is)
    png = page.screenshot(clip=box)
    save_screenshot(page_png, tmp_path, "ui_page.png")
    save_screenshot(png, tmp_path, "ui_canvas.png")
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(float)
    assert img.shape[0] > 300 and img.shape[1] > 300
    assert img.std() > 20.0, "the canvas is blank"
    # the robot (orange) and the door leaf (brown) are saturated warm colours; floor, walls, background are grey
    hsv = np.asarray(Image.open(io.BytesIO(png)).convert("HSV")).astype(float)
    hue_deg, sat = hsv[..., 0] * 360 / 255, hsv[..., 1] / 255
    warm = (hue_deg > 10) & (hue_deg < 50) & (sat > 0.45)
    assert warm.mean() > 0.01, f"robot/door not drawn: only {warm.mean():.4f} of the canvas is orange/brown"
    grey_floor = (sat < 0.25) & (hsv[..., 2] > 60) & (hsv[..., 2] < 200)
    assert grey_floor.mean() > 0.05, "floor not drawn"
    # the help page link is there and is served
    href = page.get_by_role("link", name="Help").get_attribute("href")
    assert href == ui.help_url
    r = page.request.get(href)
    assert r.status == 200 and "E-STOP" in r.text()


def test_estop_button_changes_the_states_mode(stack, page):
    node, ui, watcher, _ = stack
    clear_estop(ui, watcher)
    assert watcher.state.mode != "estop"
    click(page, "E-STOP")
    wait(lambda: watcher.state.mode == "estop" and watcher.state.estop, what="state mode estop")
    assert node.sim.estop
    page.get_by_text("E-STOP", exact=False).first.wait_for()
    wait(lambda: "mode:** estop" in ui._readout.content, what="the readout to show the e-stop")
    click(page, "Clear e-stop")
    wait(lambda: watcher.state.mode != "estop" and not watcher.state.estop, what="e-stop cleared")


def test_a_keypoint_added_in_the_gui_appears_in_the_published_plan(stack, page):
    node, ui, watcher, _ = stack
    clear_estop(ui, watcher)
    ui._after_edit(ui.editor.clear)
    click(page, "Add gripper")
    wait(lambda: len(ui.editor.points["gripper"]) == 1, what="the keypoint in the editor")
    click(page, "Add gripper")
    wait(lambda: len(ui.editor.points["gripper"]) == 2, what="the second keypoint in the editor")
    page.get_by_text("G2 t=4.00s").first.wait_for(state="attached")  # this operator's list shows it
    wanted = [k.pose[:3, 3].copy() for k in ui.editor.points["gripper"]]
    n0 = len(watcher.plans)
    click(page, "Execute")
    _, plan = wait(lambda: next(((t, p) for t, p in watcher.plans[n0:] if p.source_id.startswith(ui.node_id)),
                                None), what="the plan on the bus")
    assert [k.t - plan.t0 for k in plan.gripper] == pytest.approx([2.0, 4.0], abs=1e-9)  # plan times are absolute
    for k, p in zip(plan.gripper, wanted):
        np.testing.assert_allclose(k.position, p, atol=1e-9)
    assert len(plan.gripper_path) > 2 and not plan.gripper_in_base
    wait(lambda: watcher.state.mode == "track", what="the sim to track the plan")
    wait(lambda: ui._active_paths["gripper"].visible, what="the active plan drawn")


def _operator_tokens(session, ui) -> set[str]:
    replies = session.liveliness().get(bus.key_alive_operator(ui.robot), timeout=2.0)
    return {str(r.ok.key_expr) for r in replies if r.ok is not None and ui.node_id in str(r.ok.key_expr)}


def test_two_browsers_share_the_scene_hold_tokens_and_lock_drags(stack, browser, page, tmp_path):
    node, ui, watcher, s_w = stack
    clear_estop(ui, watcher)
    ui._after_edit(ui.editor.clear)
    a = page
    before = set(ui.operators()) - {f"{ui.node_id}-{a.client_id}"}
    id_a = a.client_id
    with page_on(browser, ui) as b:
        id_b = b.client_id
        assert id_a != id_b and {f"{ui.node_id}-{i}" for i in (id_a, id_b)} <= set(ui.operators())
        tokens = wait(lambda: (t := _operator_tokens(s_w, ui)) and len(t) >= len(before) + 2 and t,
                      what="two operator tokens")
        assert {bus.key_alive_operator(ui.robot, f"{ui.node_id}-{i}") for i in (id_a, id_b)} <= tokens
        wait(lambda: len(node.operators) >= 2, what="the sim to see both operators")

        # a keypoint added in A shows up in B's list
        click(a, "Add gripper")
        wait(lambda: len(ui.editor.points["gripper"]) == 1, what="keypoint added by A")
        b.get_by_text("G1 t=2.00s").first.wait_for(state="attached")

        # A drags it: locked for B, whose moves are undone; B sees the lock label
        kid = ui.editor.points["gripper"][0].kid
        X0 = ui.editor.points["gripper"][0].pose.copy()
        ui.inject_gizmo(kid, id_a, "start")
        wait(lambda: ui.editor.locks.get(kid) == id_a, what="A's lock")
        assert ui._lock_labels[kid].text == f"locked by operator {id_a}"  # a 3D label over the gizmo
        ui.inject_gizmo(kid, id_b, "start")  # B grabs it too: refused, and B is told so
        b.get_by_text("Keypoint locked").first.wait_for()
        assert ui.editor.locks[kid] == id_a
        Xb = X0.copy()
        Xb[2, 3] += 0.2
        ui.inject_gizmo(kid, id_b, "update", Xb)
        time.sleep(0.2)
        np.testing.assert_allclose(ui.editor.points["gripper"][0].pose, X0, atol=1e-9)
        Xa = X0.copy()
        Xa[1, 3] += 0.05
        ui.inject_gizmo(kid, id_a, "update", Xa)
        wait(lambda: np.allclose(ui.editor.points["gripper"][0].pose, Xa, atol=1e-6), what="A's move")
        ui.inject_gizmo(kid, id_a, "end")
        wait(lambda: kid not in ui.editor.locks, what="lock released")
        save_screenshot(b.screenshot(), tmp_path, "ui_two_browsers_b.png")
    # B closed: its token goes away, A's stays
    wait(lambda: bus.key_alive_operator(ui.robot, f"{ui.node_id}-{id_b}") not in _operator_tokens(s_w, ui),
         what="B's token to go")
    assert bus.key_alive_operator(ui.robot, f"{ui.node_id}-{id_a}") in _operator_tokens(s_w, ui)


def test_every_gizmo_drag_message_updates_the_plan_on_the_bus_and_in_the_scene(stack, page):
    node, ui, watcher, _ = stack
    clear_estop(ui, watcher)
    ui._after_edit(ui.editor.clear)
    cid = page.client_id
    page.get_by_role("checkbox", name="Live edit").check(no_wait_after=True)
    wait(lambda: ui._live_edit(cid), what="live edit on")
    click(page, "Add gripper")
    wait(lambda: len(ui.editor.points["gripper"]) == 1, what="keypoint")
    kid = ui.editor.points["gripper"][0].kid
    X = ui.editor.points["gripper"][0].pose.copy()
    ui.inject_gizmo(kid, cid, "start")
    scene_ms, bus_ms = [], []
    for i in range(6):
        X = X.copy()
        X[2, 3] += 0.01
        X[1, 3] -= 0.01
        v0, n0 = ui.preview_version, len(watcher.plans)
        t0 = time.perf_counter()
        ui.inject_gizmo(kid, cid, "update", X)
        wait(lambda: ui.preview_version > v0
             and np.allclose(ui._edit_paths["gripper"].points[-1, 1], X[:3, 3], atol=1e-5), timeout=5.0,
             what="the preview polyline at the dragged pose")
        scene_ms.append((time.perf_counter() - t0) * 1e3)
        t_plan, plan = wait(lambda: next(((t, p) for t, p in watcher.plans[n0:]
                                          if p.gripper and np.allclose(p.gripper[-1].position, X[:3, 3],
                                                                       atol=1e-6)), None),
                            timeout=5.0, what="the new plan on the bus")
        bus_ms.append((t_plan - t0) * 1e3)
        np.testing.assert_allclose(plan.gripper_path[-1].position, X[:3, 3], atol=1e-6)
        time.sleep(0.05)  # drags arrive at most every 50 ms
    ui.inject_gizmo(kid, cid, "end")
    # the latency is benchmarks/bench_ui.py's figure (a timed assert would fail on a loaded machine, not a defect)
    print(f"drag -> scene ms {np.round(scene_ms, 1)}, -> plan on the bus ms {np.round(bus_ms, 1)}")
    page.get_by_role("checkbox", name="Live edit").uncheck(no_wait_after=True)


def test_keypoint_sets_save_to_a_json_file_and_load_back(stack, page, tmp_path):
    node, ui, watcher, _ = stack
    ui._after_edit(ui.editor.clear)
    g = bus.matrix_from_pose(watcher.state.gripper.position, watcher.state.gripper.quaternion)
    b = bus.matrix_from_pose(watcher.state.base.position, watcher.state.base.quaternion)
    g[:3, 3] += [0.05, -0.02, 0.04]
    b[:3, 3] += [0.05, 0.0, 0.0]
    ui._after_edit(ui.editor.add, "gripper", g, 1.5, "screw", "quintic")
    ui._after_edit(ui.editor.add, "base", b, 2.5)
    with page.expect_download() as dl:
        click(page, "Save keypoints")
    path = tmp_path / "saved.json"
    dl.value.save_as(path)
    saved = bus.parse_command("keypoints", path.read_bytes())
    assert [k.t for k in saved.gripper] == [1.5] and saved.gripper[0].mode == "screw"
    assert saved.gripper[0].scaling == "quintic" and [k.t for k in saved.base] == [2.5]
    np.testing.assert_allclose(saved.gripper[0].position, g[:3, 3], atol=1e-12)

    ui._after_edit(ui.editor.clear)
    with page.expect_file_chooser() as fc:
        page.get_by_role("button", name="Load keypoints").click(no_wait_after=True)
    fc.value.set_files(str(path))
    wait(lambda: len(ui.editor.points["gripper"]) == 1 and len(ui.editor.points["base"]) == 1, what="the file loaded")
    np.testing.assert_allclose(ui.editor.points["gripper"][0].pose, g, atol=1e-9)
    assert ui.editor.points["gripper"][0].mode == "screw" and ui.editor.times("base") == [2.5]

    bad = tmp_path / "bad.json"
    bad.write_bytes(b'{"gripper": [{"t": -1, "position": [0, 0, 0.5], "quaternion": [1, 0, 0, 0]}]}')
    with page.expect_file_chooser() as fc:
        page.get_by_role("button", name="Load keypoints").click(no_wait_after=True)
    fc.value.set_files(str(bad))
    page.get_by_text("Not loaded").first.wait_for()  # the operator is told why
    page.get_by_text("negative").first.wait_for()
    assert len(ui.editor.points["gripper"]) == 1  # nothing changed


def test_camera_follows_the_base_when_asked(stack, page):
    node, ui, watcher, _ = stack
    client = ui.server.get_clients()[page.client_id]
    page.get_by_role("checkbox", name="Camera follows").check(no_wait_after=True)
    wait(lambda: ui.follow, what="follow on")
    base = np.asarray(watcher.state.base.position)
    wait(lambda: np.allclose(client.camera.look_at, [base[0], base[1], 0.4], atol=0.02), what="camera on the base")
    ui._set_follow(False)  # the F hotkey's path: every operator's checkbox follows
    wait(lambda: not page.get_by_role("checkbox", name="Camera follows").is_checked(), what="checkbox cleared")


def test_sim_buttons_pause_step_and_play(stack, page):
    node, ui, watcher, _ = stack
    clear_estop(ui, watcher)
    click(page, "Pause")
    wait(lambda: watcher.state.paused and node.paused, what="paused")
    time.sleep(0.3)
    t0 = watcher.state.t
    time.sleep(0.5)
    assert watcher.state.t == t0  # sim time stands still
    click(page, "Step")  # 10 physics steps of 1 ms
    wait(lambda: watcher.state.t > t0, what="a step")
    time.sleep(0.3)
    assert watcher.state.t == pytest.approx(t0 + 0.010, abs=1e-9)
    click(page, "Play")
    wait(lambda: not watcher.state.paused and watcher.state.t > t0 + 0.5, what="running again")


def test_stop_ends_the_motion_and_grabbing_a_gizmo_selects_its_keypoint(stack, page):
    node, ui, watcher, _ = stack
    clear_estop(ui, watcher)
    ui._after_edit(ui.editor.clear)
    g = bus.matrix_from_pose(watcher.state.gripper.position, watcher.state.gripper.quaternion)
    g[:3, 3] += [0.05, 0.0, 0.05]
    kid = ui._after_edit(ui.editor.add, "gripper", g, 30.0)  # a slow 30 s move
    ui.inject_gizmo(kid, page.client_id, "start")
    wait(lambda: ui._ops[page.client_id].h["gripper_sel"].value == "G1 t=30.00s", what="selected in the panel")
    page.locator('input[value="G1 t=30.00s"]').first.wait_for()  # and the browser shows it as the selection
    ui.inject_gizmo(kid, page.client_id, "end")
    click(page, "Execute")
    wait(lambda: watcher.state.mode == "track", what="tracking")
    click(page, "Stop")
    wait(lambda: watcher.state.mode == "stand", what="standing after Stop")
    # the plan arrives on its own topic: a state can reach the watcher before it (seen once on a loaded machine)
    wait(lambda: watcher.plans[-1][1].source_id.endswith("-stop"), what="the Stop's plan")
    assert watcher.plans[-1][1].gripper == [] and watcher.plans[-1][1].base == []


def test_the_mission_tab_runs_the_door_mission_or_says_why_it_cannot(stack, page):
    """The Mission tab's "Run door mission" button: this stack's sim is a plain Simulation with a joint-space
    controller, not the door world, and the tab says so (the run itself: tests/server/test_ui_node.py)."""
    node, ui, watcher, _ = stack
    page.get_by_role("tab", name="Mission").click(no_wait_after=True)
    click(page, "Run door mission")
    wait(lambda: "could not run" in ui.mission_status, timeout=60, what="the refusal")
    page.get_by_text("not the door world").first.wait_for()
    assert not watcher.state.paused  # refused before it touched the sim's clock
    page.get_by_role("tab", name="Safety").click(no_wait_after=True)
