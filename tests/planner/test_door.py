"""The door mission's key poses against the geometric constraints, with geometry written here independently.

Checked for the default door and for widths 0.8 m and 1.0 m: reach from the shoulder, stance distance,
grasp orientation, the gripper on the handle arc (turn) and on the hinge circle (push), the trunk footprint
never intersecting the leaf (at the plan's door angle) or the wall, and the end pose clear of the door's sweep.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.door import DoorParams, door_geometry
from planner.door import (LEAF_ANGLE_STEP, PHASES, DoorPlan, PhaseDurations, door_plan, leaf_clearance,
                          leaf_contact_angle, lever_distance)

FOOT_L, FOOT_W = 0.65, 0.30
SHOULDER_IN_TRUNK = np.array([0.15, 0.0, 0.056 + 0.079 + 0.04805])
DEG = math.pi / 180
CASES = [(DoorParams(), 80 * DEG), (DoorParams(width=0.8), 80 * DEG), (DoorParams(width=1.0), 80 * DEG),
         (DoorParams(), 55 * DEG), (DoorParams(), 105 * DEG)]
IDS = ["default", "width0.8", "width1.0", "open55", "open105"]


def yaw_of(X: np.ndarray) -> float:
    return math.atan2(X[1, 0], X[0, 0])


def trunk_polygon(X: np.ndarray, width: float = FOOT_W) -> np.ndarray:
    c, s = math.cos(yaw_of(X)), math.sin(yaw_of(X))
    local = np.array([[FOOT_L / 2, width / 2], [FOOT_L / 2, -width / 2], [-FOOT_L / 2, -width / 2],
                      [-FOOT_L / 2, width / 2]])
    return local @ np.array([[c, -s], [s, c]]).T + X[:2, 3]


def leaf_polygon(door: DoorParams, angle: float) -> np.ndarray:
    """The leaf's footprint: x in [-t/2, t/2], y in [-width, 0] about the hinge, turned by ``angle`` about +z."""
    t = door.thickness
    local = np.array([[-t / 2, 0.0], [t / 2, 0.0], [t / 2, -door.width], [-t / 2, -door.width]])
    c, s = math.cos(angle), math.sin(angle)
    return local @ np.array([[c, -s], [s, c]]).T + np.array([door.distance, door.width / 2])


def wall_polygons(door: DoorParams) -> list[np.ndarray]:
    x0, x1 = door.distance - door.thickness, door.distance + door.thickness
    out = []
    for y0, y1 in ((door.width / 2, door.width / 2 + 1.2), (-door.width / 2 - 1.2, -door.width / 2)):
        out.append(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
    return out


def separation(A: np.ndarray, B: np.ndarray) -> float:
    """Separating-axis gap between two convex polygons (> 0: apart by at least that much; <= 0: overlapping)."""
    best = -np.inf
    for P in (A, B):
        for i in range(len(P)):
            e = P[(i + 1) % len(P)] - P[i]
            n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
            pa, pb = A @ n, B @ n
            best = max(best, pb.min() - pa.max(), pa.min() - pb.max())
    return best


def rect_point_distance(X: np.ndarray, p: np.ndarray) -> float:
    c, s = math.cos(yaw_of(X)), math.sin(yaw_of(X))
    d = np.array([[c, s], [-s, c]]) @ (p - X[:2, 3])
    return float(np.hypot(max(abs(d[0]) - FOOT_L / 2, 0.0), max(abs(d[1]) - FOOT_W / 2, 0.0)))


def test_separation_helper_detects_overlap() -> None:
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert separation(square, square + [2.0, 0.0]) == pytest.approx(1.0)
    assert separation(square, square + [0.5, 0.5]) < 0


@pytest.fixture(scope="module", params=CASES, ids=IDS)
def planned(request) -> tuple[DoorParams, DoorPlan, np.ndarray, np.ndarray, np.ndarray]:
    door, angle = request.param
    plan = door_plan(door, door_angle=angle)
    base, grip = plan.trajectories()
    t = np.linspace(0.0, plan.duration, 3001)
    return door, plan, t, base.sample(t)[0], grip.sample(t)[0]


def test_phases_in_order(planned) -> None:
    _, plan, *_ = planned
    assert [p.name for p in plan.phases] == list(PHASES)
    for a, b in zip(plan.phases, plan.phases[1:]):
        assert a.t_end == pytest.approx(b.t_start)
        assert a.t_end > a.t_start
    assert plan.phases[0].t_start == 0.0
    assert plan.base.times[-1] == pytest.approx(plan.duration)
    assert plan.gripper.times[-1] == pytest.approx(plan.duration)
    assert [e for _, e in plan.gripper_events] == ["close", "open"]


def test_base_level_at_standing_height(planned) -> None:
    _, _, _, B, _ = planned
    assert np.allclose(B[:, :3, 2], [0.0, 0.0, 1.0], atol=1e-9)
    assert np.allclose(B[:, 2, 3], 0.38, atol=1e-9)


def test_reach_from_shoulder(planned) -> None:
    _, _, _, B, G = planned
    shoulder = np.einsum("nij,j->ni", B[:, :3, :3], SHOULDER_IN_TRUNK) + B[:, :3, 3]
    assert np.linalg.norm(G[:, :3, 3] - shoulder, axis=1).max() <= 0.65


def test_stance_in_front_of_handle_and_grasp_orientation(planned) -> None:
    door, plan, *_ = planned
    geo = door_geometry(door)
    grasp = plan.phase("grasp")
    base, grip = plan.trajectories()
    Xb, Xg = base.sample(grasp.t_end)[0], grip.sample(grasp.t_end)[0]
    handle = geo.handle_point(0.0, 0.0, plan.grasp_along)
    assert np.allclose(Xg[:3, 3], handle, atol=1e-9)
    assert 0.45 <= np.linalg.norm(handle[:2] - Xb[:2, 3]) <= 0.55
    assert np.allclose(Xg[:3, 0], [1.0, 0.0, 0.0], atol=1e-9)  # approach toward the door
    assert abs(abs(Xg[2, 1]) - 1.0) < 1e-9  # fingers close vertically
    # pre-grasp: same orientation, backed off along the approach
    Xp = grip.sample(plan.phase("approach").t_end)[0]
    assert np.allclose(Xp[:3, :3], Xg[:3, :3], atol=1e-9)
    assert Xp[0, 3] < Xg[0, 3] - 0.05


def test_gripper_on_handle_arc_and_hinge_circle(planned) -> None:
    door, plan, t, _, G = planned
    geo = door_geometry(door)
    turn, push = plan.phase("turn_handle"), plan.phase("push_open")
    pivot = geo.handle_pivot
    # turn: on the circle of radius `along` about the handle axis (x = pivot x, in the plane x = pivot x)
    m = (t >= turn.t_start) & (t <= turn.t_end)
    p = G[m, :3, 3]
    assert np.allclose(p[:, 0], pivot[0], atol=1e-9)
    assert np.allclose(np.hypot(p[:, 1] - pivot[1], p[:, 2] - pivot[2]), plan.grasp_along, atol=1e-9)
    # the lever turns down
    assert G[m, 2, 3][-1] < pivot[2] - 0.5 * plan.grasp_along * math.sin(plan.handle_angle)
    # push: on the circle about the hinge axis through the turned handle point, at constant height
    m = (t >= push.t_start) & (t <= push.t_end)
    p = G[m, :3, 3]
    h = np.array([door.distance, door.width / 2])
    start = geo.handle_point(0.0, plan.handle_angle, plan.grasp_along)
    r0 = np.linalg.norm(start[:2] - h)
    assert np.allclose(np.linalg.norm(p[:, :2] - h, axis=1), r0, atol=1e-9)
    assert np.allclose(p[:, 2], start[2], atol=1e-9)
    # and exactly where the door's own handle is at the plan's door angle
    for k in np.linspace(0, m.sum() - 1, 7).astype(int):
        tk = t[m][k]
        want = geo.handle_point(float(plan.planned_door_angle(tk)), plan.handle_angle, plan.grasp_along)
        assert np.allclose(p[k], want, atol=1e-9)
    assert plan.planned_door_angle(push.t_end) == pytest.approx(plan.door_angle)


def test_handle_returned_before_the_gripper_opens(planned) -> None:
    door, plan, *_ = planned
    geo = door_geometry(door)
    _, grip = plan.trajectories()
    t_open = dict((e, t) for t, e in plan.gripper_events)["open"]
    assert plan.planned_handle_angle(t_open) == pytest.approx(0.0, abs=1e-12)
    assert plan.planned_handle_angle(plan.phase("rotate_base").t_end) == pytest.approx(plan.handle_angle)
    want = geo.handle_point(plan.door_angle, 0.0, plan.grasp_along)
    assert np.allclose(grip.sample(t_open)[0][:3, 3], want, atol=1e-9)
    # while turning back, the gripper stays on the lever (on the handle's arc about its turned axis)
    t0, t1 = plan.handle_return
    for tk in np.linspace(t0, t1, 9):
        a = float(plan.planned_handle_angle(tk))
        assert np.allclose(grip.sample(tk)[0][:3, 3], geo.handle_point(plan.door_angle, a, plan.grasp_along), atol=1e-9)


def test_handle_turn_clamped_between_unlatch_and_stop() -> None:
    assert door_plan().handle_angle == pytest.approx(0.85)
    stiff = DoorParams(handle_max=0.8, unlatch_angle=0.5)
    assert door_plan(stiff).handle_angle == pytest.approx(0.75)
    assert door_plan(handle_angle=0.1).handle_angle == pytest.approx(0.6 + 0.15)


def test_trunk_never_hits_leaf_or_wall(planned) -> None:
    door, plan, t, B, _ = planned
    walls = wall_polygons(door)
    worst = np.inf
    for k in range(0, len(t), 3):
        trunk = trunk_polygon(B[k])
        angle = float(plan.planned_door_angle(t[k]))
        worst = min(worst, separation(trunk, leaf_polygon(door, angle)))
        for w in walls:
            assert separation(trunk, w) > 0.05, f"trunk within 5 cm of the wall at t={t[k]:.2f}"
    assert worst > 0.05, f"trunk within {worst:.3f} m of the leaf"


def test_end_pose_clear_of_door_sweep(planned) -> None:
    door, plan, _, B, _ = planned
    end = B[-1]
    hinge = np.array([door.distance, door.width / 2])
    assert end[0, 3] >= door.distance + 0.9
    assert rect_point_distance(end, hinge) > door.width + door.thickness / 2
    # and the closing leaf, at every angle from open to closed, misses the trunk
    for angle in np.linspace(0.0, plan.door_angle, 30):
        assert separation(trunk_polygon(end), leaf_polygon(door, angle)) > 0.0


def test_bad_parameters_raise() -> None:
    with pytest.raises(ValueError, match="door_angle"):
        door_plan(door_angle=0.0)
    with pytest.raises(ValueError, match="door_angle"):
        door_plan(door_angle=math.radians(120))
    with pytest.raises(ValueError, match="door_angle"):
        door_plan(DoorParams(hinge_max=1.2), door_angle=math.radians(80))
    with pytest.raises(ValueError, match="door_angle"):
        door_plan(door_angle=float("nan"))
    with pytest.raises(ValueError, match="grasp_along"):
        door_plan(grasp_along=0.5)
    with pytest.raises(ValueError, match="start_pose"):
        door_plan(start_pose=np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="door must be"):
        door_plan("wide")
    with pytest.raises(ValueError, match="footprint must be two lengths"):
        door_plan(footprint=(0.65,))
    with pytest.raises(ValueError, match="push_keypoints must be an integer"):
        door_plan(push_keypoints=2.5)
    with pytest.raises(ValueError, match="PhaseDurations.approach must be a positive finite number"):
        PhaseDurations(approach="4")


def test_accepts_geometry_and_start_pose() -> None:
    geo = door_geometry(DoorParams())
    a, b = door_plan(geo), door_plan(DoorParams())
    assert np.allclose(a.gripper.poses, b.gripper.poses)
    start = np.eye(4)
    start[:3, 3] = [-0.5, 0.2, 0.38]
    plan = door_plan(start_pose=start)
    base, _ = plan.trajectories()
    assert np.allclose(base.sample(0.0)[0], start)
    assert np.allclose(plan.base.poses[1], b.base.poses[1])  # same stance


def test_leaf_contact_angle_against_the_circle_geometry() -> None:
    """A point at radius r and angular position psi about the hinge meets the near face of the closing leaf
    (half thickness t/2) at psi + asin((t/2 + rho + gap) / r)."""
    geo = door_geometry(DoorParams())
    h = geo.hinge_point
    psi, r = math.radians(40.0), 0.6
    p = h + r * np.array([math.sin(psi), -math.cos(psi), 0.0]) + np.array([0.0, 0.0, 0.4])
    got = leaf_contact_angle(geo, [p], [0.05], gap=0.02)
    step = LEAF_ANGLE_STEP
    assert got == pytest.approx(psi + math.asin((geo.thickness / 2 + 0.07) / r), abs=step)
    # the largest of several; points the leaf cannot reach (beyond its width, or past the current angle) ignored
    far = h + (geo.width + 0.2) * np.array([math.sin(1.2), -math.cos(1.2), 0.0])
    assert leaf_contact_angle(geo, [p, far], [0.05, 0.0], gap=0.02) == pytest.approx(got, abs=1e-12)
    # just beyond the free edge (r = width + 2 cm, radius 3 cm): the leaf's end meets it, the corner
    # (width, -t/2) of the near face at distance 3 cm; solved here by bisection on that distance
    r2, psi2 = geo.width + 0.02, math.radians(50.0)
    q = h + r2 * np.array([math.sin(psi2), -math.cos(psi2), 0.0])

    def corner_gap(theta: float) -> float:
        along, across = r2 * math.cos(psi2 - theta), r2 * math.sin(psi2 - theta)
        return math.hypot(max(along - geo.width, 0.0), max(abs(across) - geo.thickness / 2, 0.0)) - 0.03

    lo, hi = psi2, psi2 + 0.5  # touching at psi2, clear half a radian later
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if corner_gap(mid) <= 0 else (lo, mid)
    edge = leaf_contact_angle(geo, [q], [0.03])
    assert edge == pytest.approx(lo, abs=step)
    assert leaf_contact_angle(geo, [p], [0.0], below=math.radians(30.0)) is None
    with pytest.raises(ValueError, match="one radius per point"):
        leaf_contact_angle(geo, [p, p], [0.0])
    with pytest.raises(ValueError, match="non-negative"):
        leaf_contact_angle(geo, [p], [-0.1])


def test_release_backoff_distance() -> None:
    """The open hand backs straight off along its approach axis by ``backoff`` (``pregrasp`` by default)."""
    for kw, dist in (({}, 0.10), ({"backoff": 0.15}, 0.15)):
        P = door_plan(**kw)
        g = P.gripper
        t_open = P.gripper_events[1][0]
        i_up = [i for i, tk in enumerate(g.times) if abs(tk - t_open) < 1e-9][0]
        X_up, X_back = g.poses[i_up + 1], g.poses[i_up + 2]
        np.testing.assert_allclose(X_back[:3, 3], X_up[:3, 3] - dist * X_up[:3, 0], atol=1e-12)
    with pytest.raises(ValueError, match="backoff"):
        door_plan(backoff=0.0)


def test_leaf_clearance_is_the_face_gap_and_agrees_with_the_contact_angle() -> None:
    """A point at radius r, angular position psi, sphere radius rho: the leaf at theta > psi (near face towards
    it) leaves r sin(theta - psi) - t/2 - rho; within ``gap`` exactly when the contact angle is theta itself."""
    geo = door_geometry(DoorParams())
    h = geo.hinge_point
    psi, r, rho = math.radians(40.0), 0.6, 0.05
    p = h + r * np.array([math.sin(psi), -math.cos(psi), 0.0]) + np.array([0.0, 0.0, 0.4])
    for deg in (45.0, 50.0, 60.0):
        theta = math.radians(deg)
        gap = leaf_clearance(geo, [p], [rho], theta)
        assert gap == pytest.approx(r * math.sin(theta - psi) - geo.thickness / 2 - rho, abs=1e-12)
        for g in (gap - 1e-4, gap + 1e-4):
            g = max(g, 0.0)
            now = leaf_contact_angle(geo, [p], [rho], gap=g, below=theta) == pytest.approx(theta, abs=1e-12)
            assert now == (gap <= g)
    assert leaf_clearance(geo, [p], [rho], math.radians(30.0)) == math.inf  # behind the leaf: not on its way



@pytest.mark.parametrize("width", [0.8, 0.9])
def test_a_wider_footprint_keeps_its_outline_off_the_jambs(width: float) -> None:
    """The door mission's wide stance (feet 0.22 m from the centre line, outline 0.493 m wide): with the
    hips-wide default footprint its outline would come within 2 cm of the free-edge jamb on a 0.8 m door; given
    as ``footprint`` the lane keeps it 4 cm or more from both walls throughout the base plan."""
    door = DoorParams(width=width)
    wide = 0.493
    walls = wall_polygons(door)

    def closest(plan: DoorPlan) -> float:
        base, _ = plan.trajectories()
        B = base.sample(np.linspace(0.0, plan.duration, 600))[0]
        return min(separation(trunk_polygon(X, wide), w) for X in B for w in walls)

    assert closest(door_plan(door, footprint=(FOOT_L, wide))) > 0.04
    if width == 0.8:
        assert closest(door_plan(door)) < 0.02


def test_footprint_wider_than_the_doorway_refused() -> None:
    with pytest.raises(ValueError, match="does not fit"):
        door_plan(DoorParams(width=0.8), footprint=(0.65, 0.85))
    with pytest.raises(ValueError, match="footprint"):
        door_plan(DoorParams(), footprint=(0.65, -0.1))


@pytest.mark.parametrize("width", [0.8, 0.9, 1.0])
def test_walk_out_side_walks_out_diagonally_away_from_the_hinge(width: float) -> None:
    """With ``walk_out_side`` the walk-through ends that far to the side away from the hinge (-y here; the trunk
    keeps its heading +x, as in the mission), on a straight line from the release pose, and still past the door
    and clear of its sweep."""
    door = DoorParams(width=width)
    straight, aside = door_plan(door, turn_base=False), door_plan(door, turn_base=False, walk_out_side=0.2)
    start, end = aside.base.poses[-2], aside.base.poses[-1]
    np.testing.assert_allclose(start, straight.base.poses[-2], atol=1e-12)  # the same plan up to the walk
    assert end[1, 3] - start[1, 3] == pytest.approx(-0.2, abs=1e-12)
    assert yaw_of(end) == pytest.approx(yaw_of(start), abs=1e-12)
    hinge = np.array([door.distance, door.width / 2])
    assert end[0, 3] >= door.distance + 0.9
    assert rect_point_distance(end, hinge) > door.width + door.thickness / 2
    for angle in np.linspace(0.0, aside.door_angle, 30):
        assert separation(trunk_polygon(end), leaf_polygon(door, angle)) > 0.0
    base, _ = aside.trajectories()
    walk = aside.phase("walk_through")
    P = base.sample(np.linspace(walk.t_start, walk.t_end, 50))[0][:, :2, 3]
    d = end[:2, 3] - start[:2, 3]
    cross = (P[:, 0] - start[0, 3]) * d[1] - (P[:, 1] - start[1, 3]) * d[0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-9)  # on the segment from the release pose to the end
    dist = np.hypot(P[:, 0] - hinge[0], P[:, 1] - hinge[1])
    assert np.all(np.diff(dist) >= -1e-12)  # always moving away from the hinge


def test_walk_out_side_out_of_range_refused() -> None:
    for bad in (-0.1, 0.6, float("nan")):
        with pytest.raises(ValueError, match="walk_out_side"):
            door_plan(walk_out_side=bad)


@pytest.mark.parametrize("door_angle, handle_angle", [(0.0, 0.0), (1.2, 0.0), (0.6, 0.8)])
def test_lever_distance_is_the_nearest_point_of_the_lever_axis(door_angle, handle_angle):
    geo = door_geometry(DoorParams())
    rng = np.random.default_rng(3)
    along = np.linspace(0.0, geo.handle_length, 20001)
    axis = np.array([geo.handle_point(door_angle, handle_angle, a) for a in along])
    pivot = geo.handle_point(door_angle, handle_angle, 0.0)
    for _ in range(20):
        p = pivot + rng.normal(scale=0.1, size=3)
        dense = float(np.min(np.linalg.norm(axis - p, axis=1)))
        assert lever_distance(geo, door_angle, handle_angle, p) == pytest.approx(dense, abs=1e-5)
    on = geo.handle_point(door_angle, handle_angle, 0.5 * geo.handle_length)
    assert lever_distance(geo, door_angle, handle_angle, on) == pytest.approx(0.0, abs=1e-12)
