"""Tests of control/gait.py: schedules, swing trajectories, footholds, crawl stability, touchdown, gait choice.

The walks here are kinematic: the base follows the planned trajectory plus the commanded base shift exactly, every
foot follows its commanded position exactly, and a foot is measured in contact when it is on the ground.
Independent oracles: scipy's Rotation and ConvexHull, np.cross, finite differences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from control.gait import (
    FOOT_RADIUS,
    GAITS,
    LEGS,
    GaitCommand,
    GaitParams,
    GaitSchedule,
    GaitScheduler,
    constrain_foothold,
    crawl_schedule,
    keep_out_of,
    load_zmp_offset,
    polygon_margin,
    raibert_foothold,
    swing_trajectory,
    trot_schedule,
)

FL, FR, RL, RR = range(4)
NOMINAL = np.array([[0.2407, 0.134], [0.2407, -0.134], [-0.2407, 0.134], [-0.2407, -0.134]])
H, G = 0.38, 9.81


# ------------------------------------------------------------------------------------------ helpers
def pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0, z: float = H) -> np.ndarray:
    """Base pose at (x, y, z), rotated by yaw about world z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


def constant_velocity(vx: float = 0.0, vy: float = 0.0, wz: float = 0.0, t_end: float = math.inf,
                      start: tuple[float, float, float] = (0.0, 0.0, 0.0)):
    """base_at for a constant twist (world frame) from ``start`` (x, y, yaw) until t_end, then holding."""
    def base_at(t: float):
        tt = min(max(t, 0.0), t_end)
        X = pose(start[0] + vx * tt, start[1] + vy * tt, start[2] + wz * tt)
        moving = 0.0 <= t < t_end
        return X, np.array([vx, vy, 0.0, 0.0, 0.0, wz]) * moving
    return base_at


def feet_under(X: np.ndarray) -> np.ndarray:
    """Nominal feet under base pose X, on the ground."""
    f = (X[:3, :3] @ np.c_[NOMINAL, np.zeros(4)].T).T + X[:3, 3]
    f[:, 2] = FOOT_RADIUS
    return f


@dataclass
class Tick:
    t: float
    cmd: GaitCommand
    feet: np.ndarray  # feet after following the command
    com: np.ndarray   # planned base xy + commanded shift


def walk(sched: GaitScheduler, base_at, duration: float, dt: float = 0.002, twist_measured=None,
         contact_tol: float = 1e-3) -> list[Tick]:
    """Kinematic walk: base = plan + shift, feet follow their commands, contact = foot within contact_tol of
    the ground."""
    X0 = base_at(0.0)[0]
    feet = feet_under(X0)
    ticks: list[Tick] = []
    shift = np.zeros(2)
    for k in range(int(round(duration / dt)) + 1):
        t = k * dt
        X, tw = base_at(t)[:2]
        Xm = X.copy()
        Xm[:2, 3] += shift
        contact = feet[:, 2] <= FOOT_RADIUS + contact_tol
        cmd = sched.update(t, Xm, tw, feet, contact, base_twist_measured=twist_measured)
        feet = cmd.foot_pos.copy()
        shift = cmd.base_shift.copy()
        ticks.append(Tick(t, cmd, feet, X[:2, 3] + shift))
    return ticks


def hull_margin(point: np.ndarray, pts: np.ndarray) -> float:
    """Distance of point inside the convex hull of pts (scipy: facets a.x + b <= 0 inside, |a| = 1)."""
    hull = ConvexHull(pts)
    return float(np.min(-(hull.equations[:, :2] @ point + hull.equations[:, 2])))


def runs(values: list[str]) -> list[str]:
    """Consecutive distinct values."""
    out: list[str] = []
    for v in values:
        if not out or out[-1] != v:
            out.append(v)
    return out


# ------------------------------------------------------------------------------------- pure schedules
def test_trot_schedule_diagonals_in_phase_and_two_feet_down() -> None:
    s = trot_schedule()
    assert (s.period, s.duty) == (0.5, 0.6)
    ts = np.arange(0.0, 3.0, 0.001)
    c = np.array([s.contact(t) for t in ts])
    assert np.array_equal(c[:, FL], c[:, RR]) and np.array_equal(c[:, FR], c[:, RL])
    assert c.sum(axis=1).min() == 2
    swinging = ~c.all(axis=1)
    assert np.all(c[swinging, FL] != c[swinging, FR])  # when a pair swings, the other pair stands
    assert np.isclose(c[:, FL].mean(), 0.6, atol=0.005)


def test_crawl_schedule_one_leg_at_a_time_in_order() -> None:
    s = crawl_schedule()
    assert s.period == 2.0 and np.isclose(s.swing_duration, 0.3) and np.isclose(s.duty, 0.85)
    ts = np.arange(0.0, 4.0, 0.001)
    c = np.array([s.contact(t) for t in ts])
    n = c.sum(axis=1)
    assert set(np.unique(n)) == {3, 4}
    lifts = [LEGS[int(np.flatnonzero(~c[k])[0])] for k in range(1, len(ts)) if n[k] == 3 and n[k - 1] == 4]
    assert lifts == ["RL", "FL", "RR", "FR"] * 2
    # each slot of period/4 starts with a four-foot shift phase of 0.4 of the slot
    assert np.all(n[(np.mod(ts, 0.5) < 0.19)] == 4)


@pytest.mark.parametrize("kwargs, what", [
    (dict(period=-0.5), "period"), (dict(period=0.0), "period"), (dict(period=math.nan), "period"),
    (dict(duty=0.0), "duty"), (dict(duty=1.0), "duty"), (dict(duty=1.2), "duty"), (dict(duty=math.nan), "duty"),
    (dict(offsets=(0.0, 0.5, 0.5)), "offsets"), (dict(offsets=(0.0, 0.5, 1.5, 0.0)), "offsets"),
    (dict(offsets=(0.0, math.nan, 0.5, 0.0)), "offsets"),
])
def test_bad_schedule_raises(kwargs: dict, what: str) -> None:
    args = dict(name="x", period=0.5, duty=0.6, offsets=(0.0, 0.5, 0.5, 0.0)) | kwargs
    with pytest.raises(ValueError, match=what):
        GaitSchedule(**args)


def test_bad_factories_and_params_raise() -> None:
    with pytest.raises(ValueError, match="period"):
        trot_schedule(period=-1.0)
    with pytest.raises(ValueError, match="duty"):
        trot_schedule(duty=0.4)
    with pytest.raises(ValueError, match="swing_fraction"):
        crawl_schedule(swing_fraction=1.0)
    with pytest.raises(ValueError, match="order"):
        crawl_schedule(order=("FL", "FL", "RR", "FR"))
    with pytest.raises(ValueError, match="reach_radius"):
        GaitParams(reach_radius=-0.1)
    with pytest.raises(ValueError, match="trot_clearance"):
        GaitParams(trot_clearance=math.nan)
    with pytest.raises(ValueError, match="crawl"):
        GaitParams(crawl=trot_schedule())


# ------------------------------------------------------------------------------------ swing trajectory
@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), st.floats(0.0, 0.15), st.floats(0.1, 1.0))
def test_swing_trajectory_ends_clearance_and_derivatives(xs: list[float], clearance: float, T: float) -> None:
    p0, pf = np.array(xs[:3]), np.array(xs[3:])
    pa, va, aa = swing_trajectory(p0, pf, clearance, T, 0.0)
    pb, vb, ab = swing_trajectory(p0, pf, clearance, T, 1.0)
    np.testing.assert_allclose(pa, p0, atol=1e-12)
    np.testing.assert_allclose(pb, pf, atol=1e-12)
    for x in (va, vb, aa, ab):
        np.testing.assert_allclose(x, 0.0, atol=1e-12)
    pm = swing_trajectory(p0, pf, clearance, T, 0.5)[0]
    np.testing.assert_allclose(pm, [(p0[0] + pf[0]) / 2, (p0[1] + pf[1]) / 2, (p0[2] + pf[2]) / 2 + clearance],
                               atol=1e-12)
    h = 1e-6
    for s in np.linspace(0.05, 0.95, 10):
        t = s * T
        p_plus, v_plus, _ = swing_trajectory(p0, pf, clearance, T, (t + h) / T)
        p_minus, v_minus, _ = swing_trajectory(p0, pf, clearance, T, (t - h) / T)
        _, v, a = swing_trajectory(p0, pf, clearance, T, s)
        np.testing.assert_allclose((p_plus - p_minus) / (2 * h), v, atol=1e-5 * (1 + np.abs(v).max()))
        np.testing.assert_allclose((v_plus - v_minus) / (2 * h), a, atol=1e-4 * (1 + np.abs(a).max()))


def test_swing_peak_is_clearance_at_mid_swing_on_flat_ground() -> None:
    p0, pf = np.array([0.0, 0.0, FOOT_RADIUS]), np.array([0.2, 0.05, FOOT_RADIUS])
    zs = [swing_trajectory(p0, pf, 0.08, 0.2, s)[0][2] for s in np.linspace(0.0, 1.0, 1001)]
    assert int(np.argmax(zs)) == 500
    assert np.isclose(max(zs), FOOT_RADIUS + 0.08, atol=1e-12)
    assert min(zs) >= FOOT_RADIUS - 1e-12
    with pytest.raises(ValueError, match="duration"):
        swing_trajectory(p0, pf, 0.08, -0.2, 0.5)


def test_scheduler_swing_velocity_matches_finite_difference_of_position() -> None:
    sched = GaitScheduler(base_at=constant_velocity(0.3))
    ticks = walk(sched, constant_velocity(0.3), 1.5, dt=0.001, contact_tol=1e-6)
    assert {tk.cmd.gait for tk in ticks} == {"trot"}
    checked = 0
    for a, b, c in zip(ticks, ticks[1:], ticks[2:]):
        for i in range(4):
            if not (a.cmd.contact[i] or b.cmd.contact[i] or c.cmd.contact[i]) and b.cmd.swing_phase[i] > 0.5:
                # footholds are frozen from mid-swing on: the trajectory is one fixed polynomial there
                fd = (c.cmd.foot_pos[i] - a.cmd.foot_pos[i]) / (c.t - a.t)
                np.testing.assert_allclose(fd, b.cmd.foot_vel[i], atol=2e-3)
                checked += 1
    assert checked > 300
    # each swing starts at the lift-off point and ends at its foothold
    for a, b in zip(ticks, ticks[1:]):
        for i in range(4):
            if b.cmd.liftoff[i]:
                assert np.linalg.norm(b.cmd.foot_pos[i] - a.feet[i]) < 1e-3
            if b.cmd.touchdown[i]:
                np.testing.assert_allclose(b.cmd.foot_pos[i], a.cmd.foothold[i], atol=1e-4)
                assert a.cmd.swing_phase[i] > 0.95
                np.testing.assert_allclose(a.cmd.foot_vel[i], 0.0, atol=0.05)


# ------------------------------------------------------------------------------------------ footholds
@settings(max_examples=40, deadline=None)
@given(st.floats(-math.pi, math.pi), st.lists(st.floats(-0.5, 0.5), min_size=6, max_size=6),
       st.lists(st.floats(-0.3, 0.3), min_size=2, max_size=2), st.integers(0, 3), st.floats(0.1, 1.0))
def test_raibert_formula_against_independent_calculation(yaw: float, tw: list[float], dv: list[float],
                                                         leg: int, t_stance: float) -> None:
    R = Rotation.from_euler("zyx", [yaw, 0.05, -0.03]).as_matrix()
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, [0.3, -0.2, 0.37]
    twist = np.array(tw)
    v_des = np.array([0.1, 0.0, 0.0])
    v_meas = v_des + np.array([dv[0], dv[1], 0.0])
    hip = X[:3, 3] + R @ np.array([*NOMINAL[leg], 0.0])
    v_hip = twist[:3] + np.cross(twist[3:], hip - X[:3, 3])
    expected = hip[:2] + 0.5 * t_stance * v_hip[:2] + 0.7 * np.array(dv) * math.sqrt(0.38 / 9.81)
    got = raibert_foothold(X, twist, NOMINAL[leg], t_stance, v_meas, v_des, height=0.38, capture_gain=0.7)
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_scheduler_foothold_is_raibert_at_touchdown_time() -> None:
    """Forced trot, base at 0.2 m/s forward and 0.2 rad/s turning, measured velocity off by 0.1 m/s sideways."""
    base_at = constant_velocity(0.2, 0.0, 0.2)
    sched = GaitScheduler(base_at=base_at)
    sched.force_gait = "trot"
    tw_meas = np.array([0.2, 0.1, 0.0, 0.0, 0.0, 0.2])
    ticks = walk(sched, base_at, 0.06, dt=0.002, twist_measured=tw_meas)
    cmd = ticks[-1].cmd
    assert list(cmd.contact) == [True, False, False, True]  # FR+RL swing first: window [0.05, 0.25] s
    t_td, T_st = 0.25, 0.3
    X, tw = base_at(t_td)
    for i in (FR, RL):
        r = X[:3, :3] @ np.array([*NOMINAL[i], 0.0])
        v_hip = tw[:3] + np.cross(tw[3:], r)
        expected = (X[:3, 3] + r)[:2] + v_hip[:2] * T_st / 2 + np.array([0.0, 0.1]) * math.sqrt(H / G)
        np.testing.assert_allclose(cmd.foothold[i, :2], expected, atol=1e-9)
        assert np.isclose(cmd.foothold[i, 2], FOOT_RADIUS)


def test_foothold_clipped_to_reach_when_raibert_asks_too_much() -> None:
    """A large capture correction (measured 1.5 m/s ahead of desired) would put the foot far outside reach."""
    base_at = constant_velocity(0.0)
    sched = GaitScheduler(base_at=base_at)
    sched.force_gait = "trot"
    ticks = walk(sched, base_at, 0.06, twist_measured=np.array([1.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
    cmd = ticks[-1].cmd
    for i in (FR, RL):
        d = cmd.foothold[i, :2] - NOMINAL[i]
        assert np.isclose(np.linalg.norm(d), 0.18, atol=1e-9)  # on the edge of the reach disc
        assert d[0] > 0.179  # pushed straight ahead, as far as the leg reaches


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-0.6, 0.6), min_size=2, max_size=2),
       st.lists(st.tuples(st.floats(0.1, 0.4), st.floats(-math.pi, math.pi)), min_size=1, max_size=3))
def test_constrain_foothold_within_reach_and_away_from_other_feet(p: list[float], polar: list) -> None:
    center = np.array([0.24, 0.13])
    others = np.array([center + r * np.array([math.cos(a), math.sin(a)]) for r, a in polar])  # centre admissible
    q, moved = constrain_foothold(np.array(p), center, 0.18, others, 0.1)
    assert np.linalg.norm(q - center) <= 0.18 + 1e-9
    assert np.min(np.linalg.norm(others - q, axis=1)) >= 0.1 - 1e-9
    ok_before = (np.linalg.norm(np.array(p) - center) <= 0.18
                 and np.min(np.linalg.norm(others - np.array(p), axis=1)) >= 0.1)
    if ok_before:
        assert not moved and np.allclose(q, p)


def test_foothold_never_under_another_foot() -> None:
    """A stance foot parked right where Raibert would put the swing foot: the foothold moves 0.1 m away."""
    base_at = constant_velocity(0.0)
    sched = GaitScheduler(base_at=base_at)
    sched.force_gait = "trot"
    feet = feet_under(pose())
    feet[FL, :2] = NOMINAL[FR] + [0.0, 0.03]  # FL (stance in the first trot half) stands near FR's nominal spot
    cmd = None
    for k in range(40):
        cmd = sched.update(k * 0.002, pose(), np.zeros(6), feet, feet[:, 2] <= FOOT_RADIUS + 1e-3)
        feet = cmd.foot_pos.copy()
    assert cmd is not None and not cmd.contact[FR]
    assert np.linalg.norm(cmd.foothold[FR, :2] - feet[FL, :2]) >= 0.1 - 1e-9
    assert np.linalg.norm(cmd.foothold[FR, :2] - NOMINAL[FR]) <= 0.18 + 1e-9


@settings(max_examples=80, deadline=None)
@given(st.floats(0.7, 1.3), st.floats(-0.6, 0.0))
def test_keep_out_of_a_wall_moves_a_foothold_to_the_nearest_face(x: float, y: float) -> None:
    """A jamb x 0.96..1.04, y below -0.416, grown by 5 cm: a point inside goes to the nearest grown face (by an
    independent count of the four distances); outside, it stays."""
    box = np.array([[0.96, 1.04, -1.6, -0.416]])
    q, moved = keep_out_of(np.array([x, y]), box, 0.05)
    x0, x1, y0, y1 = 0.91, 1.09, -1.65, -0.366
    inside = x0 < x < x1 and y0 < y < y1
    assert moved == inside
    if not inside:
        assert np.allclose(q, [x, y])
        return
    gaps = {"x0": x - x0, "x1": x1 - x, "y1": y1 - y}
    face = min(gaps, key=gaps.get)
    expected = {"x0": [x0, y], "x1": [x1, y], "y1": [x, y1]}[face]
    np.testing.assert_allclose(q, expected, atol=1e-12)
    assert not (x0 < q[0] < x1 and y0 < q[1] < y1)


@pytest.mark.parametrize("box, what", [((1.0, 0.0, 0.0, 1.0), "min < max"), ((0.0, 1.0, 0.0), "shape"),
                                        ((0.0, math.nan, 0.0, 1.0), "NaN")])
def test_bad_keep_out_box_raises(box: tuple, what: str) -> None:
    with pytest.raises(ValueError, match=r"keep_out\[0\]") as e:
        GaitParams(keep_out=(box,))
    assert what in str(e.value)


def test_keep_out_of_two_touching_boxes_leaves_both() -> None:
    boxes = np.array([[0.0, 1.0, 0.0, 1.0], [1.0, 2.0, 0.0, 0.5]])
    q, moved = keep_out_of(np.array([0.97, 0.3]), boxes, 0.0)  # nearest face of the first lies in the second
    assert moved and not any(b[0] < q[0] < b[1] and b[2] < q[1] < b[3] for b in boxes)


def test_footholds_keep_off_a_wall_beside_the_feet() -> None:
    """Trotting in place with a wall 3 cm outside the right feet (nominal y -0.134, wall face at -0.19): with the
    wall as a keep-out box (5 cm margin) every right foothold lands at y >= -0.14; without, the Raibert term of a
    measured drift to the right (0.2 m/s) puts them beyond -0.16, into the margin."""
    base_at = constant_velocity(0.0)
    wall = (-0.5, 0.5, -1.0, -0.19)

    def right_footholds(keep_out: tuple) -> list[float]:
        sched = GaitScheduler(GaitParams(keep_out=keep_out), base_at=base_at)
        sched.force_gait = "trot"
        ticks = walk(sched, base_at, 1.0, twist_measured=np.array([0.0, -0.2, 0.0, 0.0, 0.0, 0.0]))
        return [float(tk.cmd.foothold[i, 1]) for tk in ticks for i in (FR, RR) if not tk.cmd.contact[i]]

    free, kept = right_footholds(()), right_footholds((wall,))
    assert free and kept
    assert min(free) < -0.16
    assert min(kept) >= -0.14 - 1e-9


# ------------------------------------------------------------------------------- walks: schedules, crawl
def _check_footholds_at_touchdown(ticks: list[Tick], base_at) -> int:
    """Every touchdown: within reach of the nominal foot under the planned base, 0.1 m from the others."""
    n = 0
    for a, b in zip(ticks, ticks[1:]):
        for i in np.flatnonzero(b.cmd.touchdown):
            X = base_at(b.t)[0]
            nom = (X[:3, :3] @ np.array([*NOMINAL[i], 0.0]))[:2] + X[:2, 3]
            assert np.linalg.norm(b.feet[i, :2] - nom) <= 0.18 + 2e-3
            others = [j for j in range(4) if j != i]
            assert np.min(np.linalg.norm(b.feet[others, :2] - b.feet[i, :2], axis=1)) >= 0.1 - 1e-3
            n += 1
    return n


def test_trot_walk_contacts() -> None:
    base_at = constant_velocity(0.3)
    ticks = walk(GaitScheduler(base_at=base_at), base_at, 3.0)
    c = np.array([tk.cmd.contact for tk in ticks])
    assert {tk.cmd.gait for tk in ticks} == {"trot"}
    assert np.array_equal(c[:, FL], c[:, RR]) and np.array_equal(c[:, FR], c[:, RL])
    assert c.sum(axis=1).min() == 2
    assert _check_footholds_at_touchdown(ticks, base_at) >= 20
    # the feet kept up with the base: 0.9 m travelled
    assert np.all(np.abs(ticks[-1].feet[:, 0] - NOMINAL[:, 0] - 0.9) < 0.12)


def test_stand_keeps_four_feet_down() -> None:
    base_at = constant_velocity(0.0)
    ticks = walk(GaitScheduler(base_at=base_at), base_at, 1.0)
    assert all(tk.cmd.gait == "stand" and tk.cmd.contact.all() for tk in ticks)
    assert all(np.allclose(tk.cmd.foot_vel, 0.0) and np.allclose(tk.cmd.base_shift, 0.0) for tk in ticks)


@pytest.mark.parametrize("vx, vy, wz", [(0.1, 0.0, 0.0), (0.14, 0.0, 0.0), (0.0, 0.1, 0.0), (0.0, 0.0, 0.3),
                                        (0.08, -0.04, 0.15)])
def test_crawl_com_inside_support_triangle_with_margin(vx: float, vy: float, wz: float) -> None:
    base_at = constant_velocity(vx, vy, wz)
    params = GaitParams()
    sched = GaitScheduler(params, base_at=base_at)
    ticks = walk(sched, base_at, 6.0)
    assert {tk.cmd.gait for tk in ticks} == {"crawl"}
    n_swing = 0
    for tk in ticks:
        stance = tk.cmd.contact
        assert stance.sum() in (3, 4)
        m = hull_margin(tk.com, tk.feet[stance, :2])
        assert m >= params.crawl_margin - 1e-6, (tk.t, m)
        assert np.isclose(tk.cmd.stability_margin, m, atol=1e-9)
        np.testing.assert_allclose(tk.cmd.com_target, tk.com, atol=1e-12)
        n_swing += stance.sum() == 3
    assert n_swing > 0.5 * len(ticks)
    assert _check_footholds_at_touchdown(ticks, base_at) >= 10
    # the feet really walked: every foot is near its nominal spot under the planned base at the end
    X = base_at(ticks[-1].t)[0]
    assert np.max(np.linalg.norm(ticks[-1].feet[:, :2] - feet_under(X)[:, :2], axis=1)) < 0.15
    # shift continuity: the base reference never jumps
    steps = [np.linalg.norm(b.com - a.com) for a, b in zip(ticks, ticks[1:])]
    assert max(steps) < 0.003


def test_crawl_shift_rates_match_finite_differences() -> None:
    base_at = constant_velocity(0.1, 0.02)
    ticks = walk(GaitScheduler(base_at=base_at), base_at, 3.0, dt=0.001)
    for a, b, c in zip(ticks, ticks[1:], ticks[2:]):
        fd = (c.cmd.base_shift - a.cmd.base_shift) / (c.t - a.t)
        np.testing.assert_allclose(fd, b.cmd.base_shift_vel, atol=2e-3)
    assert max(np.linalg.norm(tk.cmd.base_shift) for tk in ticks) > 0.02  # the crawl does shift the base


# ------------------------------------------------------------------------------------------ touchdown
def test_touchdown_early_detection_and_timing_fallback() -> None:
    sched = GaitScheduler(base_at=constant_velocity(0.0))
    sched.force_gait = "trot"
    feet = feet_under(pose())
    dt = 0.002
    seen_early = seen_late = False
    for k in range(0, 200):
        t = k * dt
        contact = np.ones(4, dtype=bool)
        # FR swings in [0.05, 0.25] s: contact reported at 50 % (too early to trust) and from 65 % on;
        # RL never reports contact during its swing.
        if 0.05 < t < 0.25:
            contact[FR] = (abs(t - 0.15) < 0.003) or t >= 0.18
        if 0.05 < t < 0.27:
            contact[RL] = False
        cmd = sched.update(t, pose(), np.zeros(6), feet, contact)
        feet = cmd.foot_pos.copy()
        if 0.06 <= t <= 0.17:
            assert not cmd.contact[FR], t  # 50 % contact ignored
        if 0.181 <= t < 0.25:
            assert cmd.contact[FR] and cmd.early_touchdown[FR], t  # early touchdown, and no re-lift
            assert not cmd.contact[RL], t
        if np.isclose(t, 0.18, atol=1e-9):
            assert cmd.touchdown[FR] and cmd.contact[FR] and not cmd.late_touchdown[FR]
            seen_early = True
        if 0.25 <= t < 0.3:  # scheduled end passed without contact: stance by the timing fallback, flagged
            assert cmd.contact[RL] and cmd.late_touchdown[RL] and not cmd.early_touchdown[RL], t
            seen_late = True
    assert seen_early and seen_late


# --------------------------------------------------------------------------------------- gait choice
def _first_gait(base_at, *, force: str | None = None, precise: bool = False, twist=None) -> str:
    sched = GaitScheduler(base_at=base_at)
    sched.force_gait = force
    sched.precise = precise
    tw = base_at(0.0)[1] if twist is None else twist
    return sched.update(0.0, pose(), tw, feet_under(pose()), np.ones(4, dtype=bool)).gait


@pytest.mark.parametrize("base_at, expected", [
    (constant_velocity(0.0), "stand"),
    (constant_velocity(0.0, start=(0.05, 0.0, 0.0)), "stand"),          # 5 cm away: the legs reach
    (constant_velocity(0.0, start=(0.0, 0.0, math.radians(6))), "stand"),
    (constant_velocity(0.0, start=(0.1, 0.0, 0.0)), "crawl"),           # 10 cm away: needs steps, no speed
    (constant_velocity(0.0, start=(0.0, 0.0, math.radians(12))), "crawl"),
    (constant_velocity(0.03, t_end=1.0), "stand"),                      # 3 cm in the next second
    (constant_velocity(0.1), "crawl"),
    (constant_velocity(0.14), "crawl"),
    (constant_velocity(0.2), "trot"),
    (constant_velocity(0.3), "trot"),
    (constant_velocity(0.0, 0.3), "trot"),
    (constant_velocity(0.0, 0.0, 0.3), "crawl"),                        # 0.3 rad/s * 0.275 m = 0.08 m/s
    (constant_velocity(0.0, 0.0, 1.0), "trot"),
])
def test_automatic_gait_choice(base_at, expected: str) -> None:
    assert _first_gait(base_at) == expected


def test_operator_override_and_precise() -> None:
    assert _first_gait(constant_velocity(0.0), force="trot") == "trot"
    assert _first_gait(constant_velocity(0.3), force="stand") == "stand"
    assert _first_gait(constant_velocity(0.3), force="crawl") == "crawl"
    assert _first_gait(constant_velocity(0.3), precise=True) == "crawl"
    sched = GaitScheduler()
    with pytest.raises(ValueError, match="force_gait"):
        sched.force_gait = "gallop"
    assert set(GAITS) == {"stand", "crawl", "trot"}


def test_gait_choice_without_base_trajectory_extrapolates_the_desired_twist() -> None:
    sched = GaitScheduler()
    cmd = sched.update(0.0, pose(), np.array([0.3, 0, 0, 0, 0, 0]), feet_under(pose()), np.ones(4, bool))
    assert cmd.gait == "trot"
    sched = GaitScheduler()
    assert sched.update(0.0, pose(), np.zeros(6), feet_under(pose()), np.ones(4, bool)).gait == "stand"


def test_forced_trot_steps_in_place_and_forced_stand_stops() -> None:
    base_at = constant_velocity(0.0)
    sched = GaitScheduler(base_at=base_at)
    sched.force_gait = "trot"
    ticks = walk(sched, base_at, 1.0)
    assert any(not tk.cmd.contact.all() for tk in ticks)
    sched.force_gait = "stand"
    feet = ticks[-1].feet
    t = ticks[-1].t
    for k in range(1, 400):
        cmd = sched.update(t + k * 0.002, pose(), np.zeros(6), feet, feet[:, 2] <= FOOT_RADIUS + 1e-3)
        feet = cmd.foot_pos.copy()
    assert cmd.gait == "stand" and cmd.contact.all()


# ------------------------------------------------------------------------------------- back to stand
@pytest.mark.parametrize("speed", [0.1, 0.3])
def test_returns_to_square_stand_at_goal(speed: float) -> None:
    t_end = 0.6 / speed
    base_at = constant_velocity(speed, t_end=t_end)
    ticks = walk(GaitScheduler(base_at=base_at), base_at, t_end + 5.0)
    gaits = runs([tk.cmd.gait for tk in ticks])
    assert gaits == ["crawl" if speed < 0.15 else "trot", "stand"], gaits
    first_stand = next(k for k, tk in enumerate(ticks) if tk.cmd.gait == "stand")
    assert ticks[first_stand - 1].cmd.stopping  # it announced the stop and finished the swings first
    assert all(tk.cmd.contact.all() for tk in ticks[first_stand:])
    assert ticks[first_stand].t < t_end + 3.0
    final = ticks[-1]
    assert final.cmd.contact.all()
    np.testing.assert_allclose(final.cmd.base_shift, 0.0, atol=1e-12)
    X = base_at(final.t)[0]
    assert np.max(np.linalg.norm(final.feet[:, :2] - feet_under(X)[:, :2], axis=1)) <= 0.03  # squared up


def test_return_to_stand_without_square_up_only_finishes_current_swings() -> None:
    base_at = constant_velocity(0.3, t_end=2.0)
    ticks = walk(GaitScheduler(GaitParams(square_up=False), base_at=base_at), base_at, 4.0)
    assert runs([tk.cmd.gait for tk in ticks]) == ["trot", "stand"]
    k_stop = next(k for k, tk in enumerate(ticks) if tk.cmd.stopping or tk.cmd.gait == "stand")
    assert ticks[k_stop].t < 2.3
    assert not any(tk.cmd.liftoff.any() for tk in ticks[k_stop:])
    # without squaring up the feet stay where the last steps put them, not square under the goal
    X = base_at(4.0)[0]
    assert np.max(np.linalg.norm(ticks[-1].feet[:, :2] - feet_under(X)[:, :2], axis=1)) > 0.01


class _SquareUpOffAtStop(GaitScheduler):
    """Turns ``square_up`` off the first tick a stop is under way (as the door mission does while it holds)."""

    flipped_at = math.inf

    def update(self, t, *args, **kw):  # type: ignore[override]
        cmd = super().update(t, *args, **kw)
        if cmd.stopping and self.square_up:
            self.square_up = False
            self.flipped_at = t
        return cmd


def test_square_up_turned_off_during_a_stop_drops_the_squaring_steps() -> None:
    base_at = constant_velocity(0.3, t_end=2.0)
    squared = walk(GaitScheduler(base_at=base_at), base_at, 4.0)
    k0 = next(k for k, tk in enumerate(squared) if tk.cmd.stopping)
    assert any(tk.cmd.liftoff.any() for tk in squared[k0 + 1:])  # with square_up the stop takes more steps
    sched = _SquareUpOffAtStop(base_at=base_at)
    ticks = walk(sched, base_at, 4.0)
    assert math.isfinite(sched.flipped_at)
    after = [tk for tk in ticks if tk.t > sched.flipped_at]
    assert not any(tk.cmd.liftoff.any() for tk in after)  # only the legs already in swing finish
    assert after[-1].cmd.gait == "stand" and after[-1].cmd.contact.all()


def test_design_keypoints_walk_ends_in_stand_at_goal() -> None:
    """DESIGN's bus example: base 1 m ahead in 5 s, then a quarter turn by 9 s (planner trajectory)."""
    from planner import Trajectory

    poses = [pose(), pose(1.0, 0.0, 0.0), pose(1.0, 0.0, math.pi / 2)]
    traj = Trajectory.from_keypoints([0.0, 5.0, 9.0], poses)
    ticks = walk(GaitScheduler(base_at=traj.sample), traj.sample, 13.0)
    gaits = runs([tk.cmd.gait for tk in ticks])
    assert gaits[0] in ("crawl", "trot") and gaits[-1] == "stand" and "trot" in gaits
    final = ticks[-1]
    assert final.cmd.contact.all()
    assert np.max(np.linalg.norm(final.feet[:, :2] - feet_under(poses[-1])[:, :2], axis=1)) <= 0.03
    assert min(tk.cmd.contact.sum() for tk in ticks) >= 2


# ----------------------------------------------------------------------------------------- bad input
def test_bad_update_input_raises() -> None:
    ok = dict(t=0.0, base_pose=pose(), base_twist_desired=np.zeros(6), foot_positions=feet_under(pose()),
              contact_measured=np.ones(4, dtype=bool))
    bad_pose = pose()
    bad_pose[0, 3] = math.nan
    skew = pose()
    skew[0, 1] = 0.5
    feet_nan = feet_under(pose())
    feet_nan[2, 1] = math.nan
    cases = [(dict(t=math.nan), "t must be finite"), (dict(base_pose=bad_pose), "base_pose"), (dict(base_pose=skew), "rotation"),
             (dict(base_pose=np.eye(3)), "base_pose"),
             (dict(base_twist_desired=np.array([0, 0, 0, math.inf, 0, 0])), "base_twist_desired"),
             (dict(foot_positions=feet_nan), "foot_positions"), (dict(foot_positions=np.zeros((3, 3))), "shape"),
             (dict(contact_measured=[True, True, True]), "contact_measured")]
    for change, what in cases:
        with pytest.raises(ValueError, match=what):
            GaitScheduler().update(**(ok | change))
    sched = GaitScheduler()
    sched.update(**ok)
    with pytest.raises(ValueError, match="backwards"):
        sched.update(**(ok | dict(t=-0.1)))
    with pytest.raises(ValueError, match="base_twist_measured"):
        sched.update(**ok, base_twist_measured=np.full(6, math.nan))

    def nan_base(t: float):
        return pose(math.nan), np.zeros(6)
    with pytest.raises(ValueError, match="base_at"):
        GaitScheduler(base_at=nan_base).update(**ok)
    with pytest.raises(ValueError, match="base_at"):
        GaitScheduler(base_at=42)  # type: ignore[arg-type]


# ------------------------------------------------------------------- touchdown at speed, search, load ramps
@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), st.floats(0.0, 0.15), st.floats(0.1, 1.0),
       st.floats(0.01, 1.0))
def test_swing_trajectory_meets_the_ground_at_touchdown_speed(xs: list[float], clearance: float, T: float,
                                                               v_td: float) -> None:
    p0, pf = np.array(xs[:3]), np.array(xs[3:])
    pa, va, aa = swing_trajectory(p0, pf, clearance, T, 0.0, v_td)
    pb, vb, _ = swing_trajectory(p0, pf, clearance, T, 1.0, v_td)
    np.testing.assert_allclose(pa, p0, atol=1e-12)
    np.testing.assert_allclose(va, 0.0, atol=1e-12)
    np.testing.assert_allclose(aa, 0.0, atol=1e-12)
    np.testing.assert_allclose(pb, pf, atol=1e-12)
    np.testing.assert_allclose(vb, [0.0, 0.0, -v_td], atol=1e-12)  # straight down at the touchdown speed
    h = 1e-6
    for s in np.linspace(0.05, 1.3, 12):  # derivatives by finite differences, also past s = 1 (search)
        if abs(s - 1.0) < 1e-3:
            continue
        t = s * T
        p_plus, v_plus, _ = swing_trajectory(p0, pf, clearance, T, (t + h) / T, v_td)
        p_minus, v_minus, _ = swing_trajectory(p0, pf, clearance, T, (t - h) / T, v_td)
        _, v, a = swing_trajectory(p0, pf, clearance, T, s, v_td)
        np.testing.assert_allclose((p_plus - p_minus) / (2 * h), v, atol=1e-5 * (1 + np.abs(v).max()))
        np.testing.assert_allclose((v_plus - v_minus) / (2 * h), a, atol=1e-4 * (1 + np.abs(a).max()))
    p_late = swing_trajectory(p0, pf, clearance, T, 1.2, v_td)[0]
    np.testing.assert_allclose(p_late, pf - [0.0, 0.0, v_td * 0.2 * T], atol=1e-12)


def test_late_foot_searches_down_then_falls_back_to_stance() -> None:
    params = GaitParams(touchdown_speed=0.3, touchdown_search=0.3)
    sched = GaitScheduler(params, base_at=constant_velocity(0.0))
    sched.force_gait = "trot"
    feet = feet_under(pose())
    dt, T_sw = 0.002, params.trot.swing_duration
    t_td = 0.25  # RL swings in [0.05, 0.25] s and never reports contact; the others always do when down
    z_prev, searched = math.inf, 0
    for k in range(0, 200):
        t = k * dt
        contact = feet[:, 2] <= FOOT_RADIUS + 1e-3
        contact[RL] = False
        cmd = sched.update(t, pose(), np.zeros(6), feet, contact)
        feet = cmd.foot_pos.copy()
        if t_td + dt <= t < t_td + params.touchdown_search * T_sw - 1e-9:
            assert not cmd.contact[RL], t  # still searching, moving down at the touchdown speed
            assert cmd.foot_pos[RL, 2] < z_prev and np.isclose(cmd.foot_vel[RL, 2], -0.3)
            searched += 1
        if t_td + params.touchdown_search * T_sw + 1e-9 <= t < 0.35:
            assert cmd.contact[RL] and cmd.late_touchdown[RL], t  # the timing fallback
        z_prev = cmd.foot_pos[RL, 2]
    assert searched >= 0.3 * T_sw / dt - 2


def test_loads_ramp_and_a_leg_lifts_only_when_the_others_carry() -> None:
    ramp = 0.03
    params = GaitParams(load_ramp=ramp, touchdown_speed=0.3, touchdown_search=0.3, late_liftoff_tolerance=0.6)
    sched = GaitScheduler(params, base_at=constant_velocity(0.3))
    dt = 0.002
    ticks = walk(sched, constant_velocity(0.3), 3.0, dt=dt)
    assert {tk.cmd.gait for tk in ticks} == {"trot"}
    lifts = 0
    for a, b in zip(ticks, ticks[1:]):
        la, lb = a.cmd.load, b.cmd.load
        assert np.all((lb >= 0.0) & (lb <= 1.0))
        assert np.all(lb[~b.cmd.contact] == 0.0)
        assert np.sum(lb) >= 1.0 - 1e-9  # someone always carries the robot
        assert np.all(np.abs(lb - la)[a.cmd.contact & b.cmd.contact] <= dt / ramp + 1e-9)  # ramps, no jumps
        for i in np.flatnonzero(b.cmd.liftoff):
            lifts += 1
            assert la[i] <= dt / ramp + 1e-9  # unloaded before it lifts
            others = [j for j in range(4) if j != i and not b.cmd.liftoff[j]]
            assert all(a.cmd.contact[j] for j in others)  # no leg lifts while another swings
        for i in np.flatnonzero(b.cmd.touchdown):
            assert lb[i] <= dt / ramp + 1e-9  # a foot that just landed takes its load gradually
    assert lifts >= 20


def test_footholds_step_about_the_measured_base_not_the_planned_one() -> None:
    """A base that lags the plan by e steps about its own hips: foothold = Raibert(planned hip + e) at touchdown."""
    base_at = constant_velocity(0.2)
    sched = GaitScheduler(base_at=base_at)
    sched.force_gait = "trot"
    e = np.array([-0.04, 0.02])
    feet = feet_under(pose())
    dt = 0.002
    checked = 0
    for k in range(0, 300):
        t = k * dt
        X, tw = base_at(t)
        Xm = X.copy()
        Xm[:2, 3] += e
        contact = feet[:, 2] <= FOOT_RADIUS + 1e-3
        cmd = sched.update(t, Xm, tw, feet, contact, base_twist_measured=tw)
        feet = cmd.foot_pos.copy()
        for i in np.flatnonzero(cmd.liftoff):
            _, _, t_td = sched._sched.swing_window(i, t)  # type: ignore[union-attr]
            X_td, tw_td = base_at(t_td)
            X_td = X_td.copy()
            X_td[:2, 3] += e
            expect = raibert_foothold(X_td, tw_td, sched.params.nominal_xy[i], sched.params.trot.stance_duration,
                                      tw[:3], tw[:3])
            np.testing.assert_allclose(cmd.foothold[i, :2], expect, atol=1e-9)
            checked += 1
    assert checked >= 4


# ------------------------------------------------------------------------------ balancing a load at the hand
@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-60.0, 60.0), min_size=3, max_size=3), st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2),
       st.floats(0.3, 1.2), st.lists(st.floats(-0.1, 0.1), min_size=2, max_size=2), st.floats(15.0, 40.0))
def test_load_zmp_offset_leaves_no_horizontal_moment_about_the_centre_of_pressure(
        f: list[float], p_xy: list[float], h: float, c_xy: list[float], mass: float) -> None:
    """Gravity at the COM and the load at its point have no horizontal moment about the returned point on the
    ground (checked with cross products, not the closed form)."""
    f = np.array(f)
    p = np.array([p_xy[0], p_xy[1], h])
    c = np.array([c_xy[0], c_xy[1], 0.4])
    d = load_zmp_offset(f, p, c, mass, gravity=G)
    z = np.array([c[0] + d[0], c[1] + d[1], 0.0])
    moment = np.cross(c - z, [0.0, 0.0, -mass * G]) + np.cross(p - z, f)
    np.testing.assert_allclose(moment[:2], 0.0, atol=1e-9)


def test_checked_inputs_give_the_same_commands_as_checked_ones() -> None:
    """The controller passes its own validated arrays with checked=True: the commands must be the very same as
    with the checks, through trot and stop, and the scheduler must copy what it keeps (the caller's arrays are
    changed after each tick)."""
    base_at = constant_velocity(vx=0.3, wz=0.2, t_end=1.5)
    plain, trusted = GaitScheduler(base_at=base_at), GaitScheduler(base_at=base_at)
    feet = feet_under(base_at(0.0)[0])
    measured = np.array([0.25, 0.02, 0.0, 0.0, 0.0, 0.18])
    gaits, liftoffs = [], 0
    for k in range(1200):
        t = k * 0.002
        X, tw = base_at(t)[:2]
        contact = feet[:, 2] <= FOOT_RADIUS + 1e-3
        a = plain.update(t, X, tw, feet, contact, base_twist_measured=measured)
        Xc, twc, feetc, cc, mc = X.copy(), tw.copy(), feet.copy(), contact.copy(), measured.copy()
        b = trusted.update(t, Xc, twc, feetc, cc, base_twist_measured=mc, checked=True)
        for arr in (Xc, twc, feetc, mc):
            arr[...] = np.nan  # a caller reusing its buffers must not reach the scheduler's state
        cc[:] = False
        for name in ("contact", "foot_pos", "foot_vel", "foot_acc", "foothold", "base_shift", "load", "com_target"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (t, name)
        assert a.gait == b.gait
        gaits.append(a.gait)
        liftoffs += int(a.liftoff.sum())
        feet = a.foot_pos.copy()
    assert runs(gaits)[0] == "trot" and liftoffs >= 8  # it walked, then stopped
    assert gaits[-1] == "stand"


def test_load_zmp_offset_checked_is_the_checked_one() -> None:
    f, p, c = np.array([3.0, -28.0, 5.0]), np.array([0.5, 0.3, 0.9]), np.array([0.01, 0.0, 0.4])
    assert np.array_equal(load_zmp_offset(f, p, c, 28.0, ground_z=0.05, gravity=G),
                          load_zmp_offset(f, p, c, 28.0, ground_z=0.05, gravity=G, checked=True))
    with pytest.raises(ValueError, match="lifts the robot"):
        load_zmp_offset(np.array([0.0, 0.0, 400.0]), p, c, 28.0, gravity=G, checked=True)


def test_load_zmp_offset_of_a_door_pushing_the_hand_sideways() -> None:
    """28 N to the right at 0.9 m on a 28 kg robot: the centre of pressure 9.2 cm to the right of the COM; a
    ground 0.1 m higher shortens the lever."""
    d = load_zmp_offset([0.0, -28.0, 0.0], [0.5, 0.3, 0.9], [0.0, 0.0, 0.4], 28.0, gravity=G)
    np.testing.assert_allclose(d, [0.0, -0.9 * 28.0 / (28.0 * G)], atol=1e-12)
    d2 = load_zmp_offset([0.0, -28.0, 0.0], [0.5, 0.3, 0.9], [0.0, 0.0, 0.4], 28.0, ground_z=0.1, gravity=G)
    np.testing.assert_allclose(d2, [0.0, -0.8 * 28.0 / (28.0 * G)], atol=1e-12)


@pytest.mark.parametrize("kwargs, what", [
    ({"force": [0.0, 0.0, 300.0]}, "lifts the robot"), ({"force": [0.0, 1.0]}, "force"),
    ({"point": [0.0, math.nan, 1.0]}, "point"), ({"mass": -1.0}, "lifts the robot")])
def test_bad_load_zmp_offset_input_raises(kwargs: dict, what: str) -> None:
    args = {"force": [0.0, -20.0, 0.0], "point": [0.5, 0.0, 0.9], "com": [0.0, 0.0, 0.4], "mass": 28.0, **kwargs}
    with pytest.raises(ValueError, match=what):
        load_zmp_offset(**args)


def test_load_offset_moves_the_base_reference_and_keeps_the_footholds() -> None:
    """With a load offset d the base reference moves by -d (base_shift), and a base following it (measured at
    plan - d) gets the footholds a base on the plan gets without an offset: the feet stay on the plan's pattern,
    centred d from the COM. Standing, base_shift is -d too."""
    d = np.array([0.01, -0.07])
    base_at = constant_velocity(0.2)
    plain, loaded = GaitScheduler(base_at=base_at), GaitScheduler(base_at=base_at)
    loaded.load_offset = d
    np.testing.assert_allclose(loaded.load_offset, d)
    for s in (plain, loaded):
        s.force_gait = "trot"
    feet_p = feet_under(pose())
    feet_l = feet_p.copy()
    dt, checked = 0.002, 0
    for k in range(500):
        t = k * dt
        X, tw = base_at(t)
        Xl = X.copy()
        Xl[:2, 3] -= d
        cp = plain.update(t, X, tw, feet_p, feet_p[:, 2] <= FOOT_RADIUS + 1e-3, base_twist_measured=tw)
        cl = loaded.update(t, Xl, tw, feet_l, feet_l[:, 2] <= FOOT_RADIUS + 1e-3, base_twist_measured=tw)
        np.testing.assert_allclose(cl.base_shift, cp.base_shift - d, atol=1e-12)
        np.testing.assert_allclose(cl.foot_pos, cp.foot_pos, atol=1e-9)
        checked += int(np.any(cl.liftoff))
        feet_p, feet_l = cp.foot_pos.copy(), cl.foot_pos.copy()
    assert checked >= 4
    standing = GaitScheduler(base_at=constant_velocity())
    standing.load_offset = d
    cmd = standing.update(0.0, pose(-d[0], -d[1]), np.zeros(6), feet_under(pose()), np.ones(4, dtype=bool))
    assert cmd.gait == "stand"
    np.testing.assert_allclose(cmd.base_shift, -d)
    with pytest.raises(ValueError, match="load_offset"):
        standing.load_offset = [0.0, math.inf]


@pytest.mark.parametrize("name", ["touchdown_speed", "touchdown_search", "load_ramp", "position_gain"])
def test_bad_contact_switching_params_raise(name: str) -> None:
    with pytest.raises(ValueError, match=name):
        GaitParams(**{name: -0.1})
    with pytest.raises(ValueError, match=name):
        GaitParams(**{name: math.nan})
    with pytest.raises(ValueError, match="max_position_error"):
        GaitParams(max_position_error=0.0)


@pytest.mark.parametrize("slip", [False, True])
def test_phase_slip_keeps_every_trot_step_when_touchdowns_are_late(slip: bool) -> None:
    """Every touchdown late (no contact measured: the timing fallback, touchdown_search of the swing after the
    scheduled end, longer than the trot's four-feet-down gap). Without phase slip each pair lifts later than
    the last (the delay grows by search + load ramp - gap per swing) until a window passes beyond
    late_liftoff_tolerance and that pair skips a step; with it the schedule's phase follows the late lift-offs
    and no leg goes a whole extra period without a step."""
    params = GaitParams(touchdown_speed=0.3, touchdown_search=0.3, load_ramp=0.03, late_liftoff_tolerance=0.6,
                        phase_slip=slip)
    sched = GaitScheduler(params, base_at=constant_velocity(0.3))
    sched.force_gait = "trot"
    assert sched.phase_slip is slip
    feet = feet_under(pose())
    dt, period = 0.002, params.trot.period
    lifts: list[list[float]] = [[] for _ in range(4)]
    in_swing = np.zeros(4, dtype=bool)
    for k in range(int(4.0 / dt)):
        t = k * dt
        cmd = sched.update(t, constant_velocity(0.3)(t)[0], np.array([0.3, 0, 0, 0, 0, 0]), feet, ~in_swing)
        in_swing = ~cmd.contact
        feet = cmd.foot_pos.copy()
        for i in np.flatnonzero(cmd.liftoff):
            lifts[i].append(t)
    gaps = [max(np.diff(ts)) for ts in lifts]
    assert all(len(ts) >= 4 for ts in lifts)
    if slip:
        assert max(gaps) < 1.5 * period, gaps  # a step every cycle, the cycle only stretched by the lateness
    else:
        assert max(gaps) > 1.5 * period, gaps  # the fixed schedule drops a step


def test_schedules_and_inputs_that_would_break_the_gaits_are_refused():
    """A 'trot' whose four feet swing together, a crawl whose offsets do not follow its order, zero lift-off
    tolerance or touchdown phase, NaN or misshapen swing and margin inputs: refused, naming the problem."""
    for offsets in ((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.5, 0.5)):  # all four feet together; lateral pairs
        trot = GaitSchedule("trot", 0.5, 0.6, offsets)
        with pytest.raises(ValueError, match="GaitParams.trot must be a trot"):
            GaitParams(trot=trot)
    with pytest.raises(ValueError, match="GaitParams.trot must be a trot"):
        GaitParams(trot=GaitSchedule("trot", 0.5, 0.3, (0.0, 0.5, 0.5, 0.0)))
    with pytest.raises(ValueError, match="offsets and duty of its order"):
        GaitParams(crawl=GaitSchedule("crawl", 2.0, 0.5, (0.0, 0.0, 0.0, 0.0), 0.4, order=LEGS))
    for name in ("late_liftoff_tolerance", "touchdown_min_phase"):
        with pytest.raises(ValueError, match=f"{name} must be > 0"):
            GaitParams(**{name: 0.0})
    for bad in (math.nan, 2.7, "3"):
        with pytest.raises(ValueError, match="lookahead_samples must be an integer"):
            GaitParams(lookahead_samples=bad)
    with pytest.raises(ValueError, match="order must be a tuple"):
        GaitSchedule("crawl", 2.0, 0.85, (0.75, 0.5, 0.0, 0.25), 0.4, order=None)
    GaitParams()  # the defaults are valid
    p0, pf = np.zeros(3), np.array([0.1, 0.0, 0.0])
    with pytest.raises(ValueError, match="swing phase s must be finite"):
        swing_trajectory(p0, pf, 0.08, 0.2, math.nan)
    with pytest.raises(ValueError, match="clearance"):
        swing_trajectory(p0, pf, math.nan, 0.2, 0.5)
    with pytest.raises(ValueError, match=">= 0"):
        swing_trajectory(p0, pf, 0.08, 0.2, 0.5, touchdown_speed=-0.1)
    with pytest.raises(ValueError, match="swing p0"):
        swing_trajectory(np.zeros(2), pf, 0.08, 0.2, 0.5)
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert polygon_margin([0.5, 0.2], square) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="point must be finite"):
        polygon_margin(np.array([math.nan, 0.5]), square)
    with pytest.raises(ValueError, match="polygon must be finite"):
        polygon_margin([0.5, 0.2], [[0, 0], [1, 0], [math.nan, 1]])
    with pytest.raises(ValueError, match="point must be"):
        polygon_margin([0.5], square)
