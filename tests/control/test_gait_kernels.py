"""Tests of control._gait_kernels, the compiled twin of the gait's per-tick arithmetic, against its reference in
control/gait.py.

The kernels do the reference's arithmetic operation for operation, so their answers must be equal bit for bit
(arrays compared as bytes: -0.0 and 0.0 differ there), not merely close; and a scheduler that runs them must give
the same commands, tick after tick, as one that runs the reference."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from control import _gait_kernels as kernels  # no skip: an install that did not build them must fail here
from control import gait
from control.gait import (FOOT_RADIUS, NATIVE_AVAILABLE, GaitCommand, GaitParams, GaitScheduler, constrain_foothold,
                          foothold_xy, keep_out_of, planned_com, raibert_foothold, swing_outputs)
from control.wbc import WbcConfig, WholeBodyController


def same_bits(a, b) -> bool:
    """Equal shape, dtype and bytes for arrays; equal bytes of each float for tuples of floats."""
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(
            np.float64(x).tobytes() == np.float64(y).tobytes() for x, y in zip(a, b))
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def random_pose(rng: np.random.Generator) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = pin.exp3(rng.normal(size=3))
    X[:3, 3] = rng.normal(size=3)
    return X


def test_kernels_are_built_and_used_by_default() -> None:
    assert NATIVE_AVAILABLE, "control/_gait_kernels.pyx is not built: run `pip install -e .`"
    assert GaitScheduler().native
    assert not GaitScheduler(native=False).native
    assert WholeBodyController().gait.native
    assert not WholeBodyController(config=WbcConfig(native=False)).gait.native


def test_planned_com_against_rigid_body_kinematics_and_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        X, tw, acc = random_pose(rng), rng.normal(size=6), rng.normal(size=6)
        cx, cy = rng.normal(scale=0.1, size=2).tolist()
        ref = planned_com(X, tw, acc, cx, cy)
        assert same_bits(kernels.planned_com(X, tw, acc, cx, cy), ref)
        r = X[:3, :3] @ np.array([cx, cy, 0.0])  # independent: numpy's products
        w, alpha = tw[3:], acc[3:]
        want = np.r_[(X[:3, 3] + r)[:2], (tw[:3] + np.cross(w, r))[:2],
                     (acc[:3] + np.cross(alpha, r) + np.cross(w, np.cross(w, r)))[:2]]
        np.testing.assert_allclose(ref, want, rtol=1e-12, atol=1e-12)


def test_swing_outputs_bit_for_bit_before_during_and_after_the_swing() -> None:
    rng = np.random.default_rng(1)
    for k in range(300):
        hold, lo_pos, foothold = (rng.normal(size=(4, 3)) for _ in range(3))
        in_swing = (rng.random(4) < 0.6).tolist()
        T = float(rng.uniform(0.1, 1.0))
        t = float(rng.uniform(0.0, 2.0))
        t_lo = (t - T * rng.uniform(-0.2, 1.4, size=4)).tolist()  # s from -0.2 (clamped to 0) to 1.4 (searching)
        if k % 10 == 0:
            t_lo[0] = t  # s = 0 exactly
        clearance, speed = float(rng.uniform(0.0, 0.1)), float(rng.choice([0.0, rng.uniform(0.0, 0.3)]))
        ref = swing_outputs(hold, lo_pos, foothold, in_swing, t_lo, t, T, clearance, speed)
        got = kernels.swing_outputs(hold, lo_pos, foothold, in_swing, t_lo, t, T, clearance, speed)
        for name, a, b in zip(("foot_pos", "foot_vel", "foot_acc", "foothold", "swing_phase"), got, ref):
            assert same_bits(a, b), name
        for i in range(4):  # the reference is the public swing trajectory
            if in_swing[i]:
                s = max(0.0, (t - t_lo[i]) / T)
                p, v, a = gait.swing_trajectory(lo_pos[i], foothold[i], clearance, T, s, speed)
                assert same_bits(ref[0][i], p) and same_bits(ref[1][i], v) and same_bits(ref[2][i], a)
            else:
                assert same_bits(ref[0][i], hold[i]) and not ref[1][i].any() and ref[4][i] == 0.0


def _foothold_args(rng: np.random.Generator, boxes: tuple) -> tuple:
    X, tw = random_pose(rng), rng.normal(scale=0.3, size=6)
    feet = X[:3, 3] + rng.normal(scale=0.25, size=(4, 3))
    hold, foothold = feet.copy(), feet + rng.normal(scale=0.05, size=(4, 3))
    leg = int(rng.integers(4))
    in_swing = (rng.random(4) < 0.4).tolist()
    in_swing[leg] = True
    stale = (rng.random(4) < 0.3).tolist()
    nom_x, nom_y = rng.normal(scale=0.25, size=2).tolist()
    err_x, err_y = rng.normal(scale=0.05, size=2).tolist()
    return (X, tw, nom_x, nom_y, err_x, err_y, float(rng.uniform(0.2, 1.2)), rng.normal(scale=0.3, size=6),
            rng.normal(scale=0.3, size=6), float(rng.choice([0.0, 1.5])), 0.38, float(rng.uniform(0.0, 1.0)),
            float(rng.uniform(0.1, 0.25)), hold, foothold, leg, in_swing, stale, float(rng.uniform(0.05, 0.2)),
            boxes, 0.05)


@pytest.mark.parametrize("boxes", [(), ((0.0, 0.4, -1.0, -0.05), (0.4, 0.8, -0.3, 0.3))])
def test_foothold_bit_for_bit_and_the_reference_is_its_definition(boxes: tuple) -> None:
    rng = np.random.default_rng(2)
    settled = 0
    for _ in range(400):
        args = _foothold_args(rng, boxes)
        ref = foothold_xy(*args)
        got = kernels.foothold_xy(*args)
        if got is None:  # the rounds did not settle: the reference's grid decides
            continue
        settled += 1
        assert same_bits(tuple(got), ref)
        (X, tw, nx, ny, ex, ey, T, vm, vd, kp, h, kc, reach, hold, fh, leg, in_swing, stale, sep, bx, m) = args
        e = np.array([ex, ey, 0.0])
        Xe = X.copy()
        Xe[:3, 3] += e
        xy = raibert_foothold(Xe, tw, np.array([nx, ny]), T, vm[:3], vd[:3] - kp * e, h, kc)
        center = (Xe[:3, :3] @ np.array([nx, ny, 0.0]))[:2] + Xe[:2, 3]
        others = np.array([fh[j, :2] if in_swing[j] else hold[j, :2] for j in range(4)
                           if j != leg and not (in_swing[j] and stale[j])]).reshape(-1, 2)
        want, _ = constrain_foothold(xy, center, reach, others, sep)
        if bx:
            want, _ = keep_out_of(want, np.asarray(bx), m)
        np.testing.assert_allclose(ref, want, atol=1e-12)
    assert settled > 300


def test_foothold_kernel_leaves_an_unsettled_foothold_to_the_reference_grid() -> None:
    """Another foot at the centre of a reach disc smaller than the separation: no point of the disc is far enough,
    the rounds never settle, the kernel answers None and the reference takes its grid's farthest point."""
    rng = np.random.default_rng(3)
    args = list(_foothold_args(rng, ()))
    X, tw = np.eye(4), np.zeros(6)
    hold = np.zeros((4, 3))
    hold[:, :2] = [[0.3, 0.2], [0.3, -0.2], [-0.3, 0.2], [-0.3, -0.2]]
    args[:2] = X, tw
    args[2:6] = 0.3, 0.2, 0.0, 0.0
    args[7], args[8] = np.zeros(6), np.zeros(6)
    args[12] = 0.05  # reach
    args[13], args[14], args[15], args[16], args[17] = hold, hold.copy(), 1, [False, True, False, False], [False] * 4
    args[18] = 0.6  # separation > 0.3 + reach from the other feet
    assert kernels.foothold_xy(*args) is None
    x, y = foothold_xy(*args)
    assert math.hypot(x - 0.3, y - 0.2) <= 0.05 + 1e-12


def _walk(native: bool, params: GaitParams, base_at, seconds: float, drift: np.ndarray, lag: np.ndarray,
          force: str | None) -> list[GaitCommand]:
    """A kinematic walk whose base lags the plan by ``lag`` and drifts at ``drift`` (measured twist)."""
    sched = GaitScheduler(params, base_at=base_at, native=native)
    sched.force_gait = force
    X0 = base_at(0.0)[0]
    feet = (X0[:3, :3] @ np.c_[params.nominal_xy, np.zeros(4)].T).T + X0[:3, 3]
    feet[:, 2] = FOOT_RADIUS
    out = []
    for k in range(int(seconds / 0.002)):
        t = k * 0.002
        X, tw = base_at(t)[:2]
        Xm = X.copy()
        Xm[:2, 3] += lag
        contact = feet[:, 2] <= FOOT_RADIUS + 1e-3
        cmd = sched.update(t, Xm, tw, feet, contact, base_twist_measured=tw + drift)
        feet = cmd.foot_pos.copy()
        out.append(cmd)
    return out


def _turning(vx: float, wz: float):
    def base_at(t: float):
        yaw = wz * t
        X = np.eye(4)
        X[:3, :3] = pin.exp3(np.array([0.0, 0.0, yaw]))
        X[:3, 3] = [vx * t * math.cos(yaw), vx * t * math.sin(yaw), 0.38]
        return X, np.array([vx * math.cos(yaw), vx * math.sin(yaw), 0.0, 0.0, 0.0, wz]), \
            np.array([-vx * wz * math.sin(yaw), vx * wz * math.cos(yaw), 0.0, 0.0, 0.0, 0.0])
    return base_at


@pytest.mark.parametrize("force, params, drift", [
    ("trot", GaitParams(keep_out=((-0.5, 0.5, -1.0, -0.19),), touchdown_speed=0.1, touchdown_search=0.2,
                        load_ramp=0.04, position_gain=1.0), np.array([0.05, -0.2, 0.0, 0.0, 0.0, 0.1])),
    (None, GaitParams(com_offset_b=(0.03, -0.01), load_ramp=0.03), np.zeros(6)),
    ("crawl", GaitParams(com_offset_b=(0.02, 0.01), min_foot_separation=0.2), np.array([0.1, 0.1, 0, 0, 0, 0.0])),
])
def test_scheduler_native_and_reference_give_the_same_commands(force, params, drift) -> None:
    base_at = _turning(0.12, 0.25)
    lag = np.array([-0.03, 0.02])
    native = _walk(True, params, base_at, 3.0, drift, lag, force)
    reference = _walk(False, params, base_at, 3.0, drift, lag, force)
    assert {c.gait for c in native} - {"stand"}, "the walk never stepped"
    assert sum(int(c.liftoff.sum()) for c in native) >= 6
    for a, b in zip(native, reference):
        for name in ("contact", "swing_phase", "foot_pos", "foot_vel", "foot_acc", "foothold", "base_shift",
                     "base_shift_vel", "base_shift_acc", "com_target", "support", "load"):
            assert same_bits(getattr(a, name), getattr(b, name)), (a.t, name)
        assert (a.gait, a.gait_desired, a.stopping) == (b.gait, b.gait_desired, b.stopping)


def test_bad_input_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="native must be True or False"):
        GaitScheduler(native="no")
    hold = np.zeros((4, 3))
    for fn in (swing_outputs, kernels.swing_outputs):
        with pytest.raises(ValueError, match="swing duration must be > 0"):
            fn(hold, hold, hold, [True] * 4, [0.0] * 4, 0.1, 0.0, 0.05, 0.0)
    with pytest.raises(ValueError, match="12 entries"):
        kernels.swing_outputs(np.zeros((3, 3)), hold, hold, [True] * 4, [0.0] * 4, 0.1, 0.2, 0.05, 0.0)


def test_keep_out_boxes_and_com_offset_given_as_arrays_or_lists_are_kept_as_float_tuples() -> None:
    """GaitParams(keep_out=an array of boxes) used to pass its checks and fail at the first foothold (the truth
    value of an array); a list com_offset_b could be changed in place under the scheduler's caches."""
    params = GaitParams(keep_out=np.array([[-0.5, 0.5, -1.0, -0.19]]), com_offset_b=[0.01, -0.02])
    assert params.keep_out == ((-0.5, 0.5, -1.0, -0.19),) and params.com_offset_b == (0.01, -0.02)
    cmds = _walk(True, params, _turning(0.1, 0.0), 1.0, np.array([0.0, -0.2, 0, 0, 0, 0]), np.zeros(2), "trot")
    right = [c.foothold[i, 1] for c in cmds for i in (1, 3) if not c.contact[i]]
    assert right and min(right) >= -0.14 - 1e-9  # kept off the wall, as test_gait's tuple of boxes is
