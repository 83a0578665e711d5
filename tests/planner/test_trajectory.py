"""Keypoint trajectories: exact keypoints, holding, rates vs finite differences, smooth mode, replanning, refusals."""

from __future__ import annotations

import copy
import math
import pickle

import modern_robotics as mr
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import HoldTrajectory, QueuedTrajectory, Trajectory
import planner.trajectory as trajectory_module
from planner.trajectory import _ppoly_eval, is_planned_sampler, shared_sampler

from .helpers import angular_velocity_fd, assert_rotations, keypoint_sets, pose_from

SETTINGS = settings(max_examples=50, deadline=None)
modes = st.sampled_from(["decoupled", "screw", "smooth"])
scalings = st.sampled_from(["cubic", "quintic"])


def fd_check(traj: Trajectory, t: np.ndarray, h: float = 1e-6) -> None:
    """Analytic twist and acceleration equal central differences of the sampled poses and twists."""
    X, V, A = traj.sample(t)
    Xp, Vp, _ = traj.sample(t + h)
    Xm, Vm, _ = traj.sample(t - h)
    scale = 1.0 + np.abs(V).max() + np.abs(A).max()
    assert np.allclose(V[:, :3], (Xp[:, :3, 3] - Xm[:, :3, 3]) / (2 * h), atol=2e-6 * scale)
    assert np.allclose(V[:, 3:], angular_velocity_fd(Xm, Xp, X, h), atol=2e-6 * scale)
    assert np.allclose(A, (Vp - Vm) / (2 * h), atol=2e-5 * scale)


def away_from_knots(times: np.ndarray, n: int = 60, gap: float = 1e-3) -> np.ndarray:
    t = np.linspace(times[0] - 0.5, times[-1] + 0.5, n)
    d = np.min(np.abs(t[:, None] - times[None, :]), axis=1)
    return t[d > gap]


@SETTINGS
@given(kp=keypoint_sets(), mode=modes, scaling=scalings)
def test_keypoints_exact_rotations_valid_and_holding(kp, mode, scaling) -> None:
    times, poses = kp
    traj = Trajectory.from_keypoints(times, poses, mode=mode, scaling=scaling)
    X, V, _ = traj.sample(times)
    assert np.allclose(X, poses, atol=1e-9)
    assert traj.duration == pytest.approx(times[-1] - times[0]) and traj.t0 == times[0]
    t = np.linspace(times[0] - 1.0, times[-1] + 1.0, 97)
    Xs, Vs, As = traj.sample(t)
    assert_rotations(Xs)
    before, after = t < times[0], t > times[-1]
    assert np.array_equal(Xs[before], np.broadcast_to(poses[0], Xs[before].shape))
    assert np.array_equal(Xs[after], np.broadcast_to(poses[-1], Xs[after].shape))
    assert not Vs[before | after].any() and not As[before | after].any()
    assert np.allclose(V[[0, -1]], 0.0, atol=1e-9)  # starts and ends at rest
    if mode != "smooth":
        assert np.allclose(V, 0.0, atol=1e-9)  # eq (1) stops at every keypoint


@SETTINGS
@given(kp=keypoint_sets(), mode=modes, scaling=scalings)
def test_rates_equal_finite_differences(kp, mode, scaling) -> None:
    times, poses = kp
    traj = Trajectory.from_keypoints(times, poses, mode=mode, scaling=scaling)
    fd_check(traj, away_from_knots(times))


@SETTINGS
@given(kp=keypoint_sets(min_n=3), data=st.data())
def test_per_segment_modes_rates_and_keypoints(kp, data) -> None:
    times, poses = kp
    n = len(times) - 1
    ms = data.draw(st.lists(modes, min_size=n, max_size=n))
    ss = data.draw(st.lists(scalings, min_size=n, max_size=n))
    traj = Trajectory.from_keypoints(times, poses, mode=ms, scaling=ss)
    assert np.allclose(traj.sample(times)[0], poses, atol=1e-9)
    fd_check(traj, away_from_knots(times))
    # velocity is continuous everywhere, including where smooth runs meet stopping segments
    eps = 1e-7
    for tk in times[1:-1]:
        assert np.allclose(traj.sample(tk - eps)[1], traj.sample(tk + eps)[1], atol=1e-4)


@SETTINGS
@given(kp=keypoint_sets(min_n=3))
def test_smooth_mode_velocity_and_acceleration_continuous_at_keypoints(kp) -> None:
    times, poses = kp
    traj = Trajectory.from_keypoints(times, poses, mode="smooth")
    eps = 1e-7
    for tk in times[1:-1]:
        _, Vl, Al = traj.sample(tk - eps)
        _, Vr, Ar = traj.sample(tk + eps)
        scale = 1.0 + np.abs(Al).max()
        assert np.allclose(Vl, Vr, atol=1e-5 * scale)
        assert np.allclose(Al, Ar, atol=1e-4 * scale)  # C2


def test_decoupled_stops_at_keypoints_but_smooth_does_not() -> None:
    times = [0.0, 1.0, 2.0]
    poses = [pose_from(np.zeros(3), np.array([x, 0.0, 0.0])) for x in (0.0, 1.0, 2.0)]
    V_dec = Trajectory.from_keypoints(times, poses).sample(1.0)[1]
    V_smooth = Trajectory.from_keypoints(times, poses, mode="smooth").sample(1.0)[1]
    assert np.allclose(V_dec, 0.0)
    # a C2 cubic spline through 0, 1, 2 with zero end slopes: symmetric, v(1) = 1.5 (solve 4 v = 6 with v0 = v2 = 0)
    assert V_smooth[0] == pytest.approx(1.5)


@pytest.mark.parametrize("mode, oracle", [("screw", mr.ScrewTrajectory), ("decoupled", mr.CartesianTrajectory)])
@pytest.mark.parametrize("scaling, method", [("cubic", 3), ("quintic", 5)])
def test_one_segment_matches_modern_robotics(mode, oracle, scaling, method) -> None:
    X0 = pose_from(np.array([0.3, -0.2, 0.9]), np.array([0.1, 0.2, 0.3]))
    X1 = pose_from(np.array([-1.0, 0.4, 0.2]), np.array([1.0, -0.5, 0.8]))
    Tf, N = 3.0, 11
    traj = Trajectory.from_keypoints([2.0, 2.0 + Tf], [X0, X1], mode=mode, scaling=scaling)
    ours = traj.sample(2.0 + np.linspace(0.0, Tf, N))[0]
    assert np.allclose(ours, np.array(oracle(X0, X1, Tf, N, method)), atol=1e-9)


@SETTINGS
@given(kp=keypoint_sets(), new=keypoint_sets(min_n=2, max_n=4), frac=st.floats(0.0, 1.0),
       mode=modes, mode2=modes, scaling=scalings)
def test_replanning_continuous_in_pose_and_velocity(kp, new, frac, mode, mode2, scaling) -> None:
    times, poses = kp
    traj = Trajectory.from_keypoints(times, poses, mode=mode)
    t_now = times[0] - 0.2 + frac * (times[-1] - times[0] + 0.4)
    new_times = t_now + 0.1 + (new[0] - new[0][0])
    new_modes = [mode2] * len(new_times)
    re = traj.replan(t_now, new_times, new[1], mode=new_modes, scaling=scaling)
    X0, V0, _ = traj.sample(t_now)
    X1, V1, _ = re.sample(t_now)
    assert np.allclose(X1, X0, atol=1e-12)
    assert np.allclose(V1, V0, atol=1e-9)
    # just after t_now too: no jump in the pose or the velocity
    eps = 1e-6
    Xa, Va, Aa = re.sample(t_now + eps)
    a_max = max(np.abs(re.sample(t_now)[2]).max(), np.abs(Aa).max())
    assert np.allclose(Va, V0, atol=2 * eps * a_max + 1e-9)
    assert np.allclose(Xa[:3, 3], X0[:3, 3], atol=eps * (np.abs(V0).max() + eps * a_max) + 1e-12)
    assert np.allclose(re.sample(new_times)[0], new[1], atol=1e-9)
    fd_check(re, away_from_knots(re.times))


def test_replan_from_rest_is_the_requested_interpolation() -> None:
    X0 = pose_from(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.4]))
    X1 = pose_from(np.array([0.2, 0.0, 0.0]), np.array([1.0, 0.5, 0.4]))
    held = Trajectory.hold(X0, 0.0)
    re = held.replan(2.0, [4.0], [X1], mode="screw", scaling="quintic")
    direct = Trajectory.from_keypoints([2.0, 4.0], [X0, X1], mode="screw", scaling="quintic")
    t = np.linspace(1.5, 4.5, 31)
    for a, b in zip(re.sample(t), direct.sample(t)):
        assert np.allclose(a, b, atol=1e-12)


def test_replan_mid_motion_blends_instead_of_stopping() -> None:
    X0 = pose_from(np.zeros(3), np.zeros(3))
    X1 = pose_from(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    traj = Trajectory.from_keypoints([0.0, 2.0], [X0, X1])
    V_now = traj.sample(1.0)[1]
    assert np.abs(V_now).max() > 0.1
    re = traj.replan(1.0, [3.0], [X0])  # turn back
    assert np.allclose(re.sample(1.0)[1], V_now, atol=1e-12)
    assert np.allclose(re.sample(3.0)[0], X0, atol=1e-12)
    assert np.allclose(re.sample(3.0)[1], 0.0, atol=1e-12)


def test_vectorised_sample_equals_scalar_samples() -> None:
    rng = np.random.default_rng(3)
    poses = [pose_from(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)) for _ in range(5)]
    traj = Trajectory.from_keypoints([0, 1, 2, 3.5, 4], poses, mode=["smooth", "smooth", "screw", "decoupled"])
    t = np.linspace(-0.5, 4.5, 41)
    X, V, A = traj.sample(t)
    assert X.shape == (41, 4, 4) and V.shape == (41, 6) and A.shape == (41, 6)
    for k in range(0, 41, 5):
        Xk, Vk, Ak = traj.sample(float(t[k]))
        assert Xk.shape == (4, 4) and Vk.shape == (6,)
        assert np.allclose(Xk, X[k]) and np.allclose(Vk, V[k]) and np.allclose(Ak, A[k])


@pytest.mark.parametrize("mode", ["decoupled", "screw", "smooth"])
@pytest.mark.parametrize("scaling", ["cubic", "quintic"])
@pytest.mark.parametrize("replanned", [False, True])
def test_scalar_sample_is_the_vectorised_one_bit_for_bit(mode, scaling, replanned, monkeypatch) -> None:
    """The controller samples one time per tick (a path without stacks); a plot of the same plan samples
    arrays. In numpy both must give the very same numbers, keypoints and the held ends included; also for a
    replan that starts in motion (its first segment a Hermite blend or a smooth run with a start velocity). (The
    compiled single samples are the same to rounding: tests/planner/test_trajectory_kernels.py.)"""
    monkeypatch.setattr(trajectory_module, "_kernels", None)
    rng = np.random.default_rng(7)
    poses = [pose_from(rng.uniform(-1, 1, 3), rng.uniform(-2, 2, 3)) for _ in range(4)]
    traj = Trajectory.from_keypoints([0.0, 0.7, 1.9, 2.5], poses, mode=mode, scaling=scaling)
    if replanned:
        traj = traj.replan(0.3, [0.9, 1.9, 2.5], poses[1:], mode=mode, scaling=scaling)
        assert np.abs(traj.v_start).max() > 0.1
    times = np.concatenate([rng.uniform(-0.3, 2.8, 60), traj.times])
    X, V, A = traj.sample(times)
    for k, t in enumerate(times):
        traj._recent.clear()  # no memo: each scalar sample computed afresh
        Xk, Vk, Ak = traj.sample(float(t))
        if mode == "smooth":  # many samples take scipy's vectorised rotation rates; a few take Pinocchio's, exactly
            assert np.allclose(Xk, X[k], atol=1e-12) and np.allclose(Vk, V[k], atol=1e-9), t
            assert np.allclose(Ak, A[k], atol=1e-8), t
            X1, V1, A1 = traj.sample(np.array([t]))
            assert np.array_equal(Xk, X1[0]) and np.array_equal(Vk, V1[0]) and np.array_equal(Ak, A1[0]), t
        else:
            assert np.array_equal(Xk, X[k]) and np.array_equal(Vk, V[k]) and np.array_equal(Ak, A[k]), t


def test_bad_input_raises() -> None:
    X = np.eye(4)
    bad_R = np.eye(4)
    bad_R[:3, :3] *= 1.1
    nan = np.eye(4)
    nan[1, 1] = np.nan
    with pytest.raises(ValueError, match="at least two keypoints"):
        Trajectory.from_keypoints([0.0], [X])
    with pytest.raises(ValueError, match="strictly increasing"):
        Trajectory.from_keypoints([0.0, 1.0, 1.0], [X, X, X])
    with pytest.raises(ValueError, match="strictly increasing"):
        Trajectory.from_keypoints([0.0, 2.0, 1.0], [X, X, X])
    with pytest.raises(ValueError, match="NaN"):
        Trajectory.from_keypoints([0.0, np.nan], [X, X])
    with pytest.raises(ValueError, match="pose 1 rotation is not orthonormal"):
        Trajectory.from_keypoints([0.0, 1.0], [X, bad_R])
    with pytest.raises(ValueError, match="pose 1 contains NaN"):
        Trajectory.from_keypoints([0.0, 1.0], [X, nan])
    with pytest.raises(ValueError, match="pose 1 rotation has det -1"):
        Trajectory.from_keypoints([0.0, 1.0], [X, np.diag([1.0, -1.0, 1.0, 1.0])])
    with pytest.raises(ValueError, match="mode must be a string or a list"):
        Trajectory.from_keypoints([0.0, 1.0], [X, X], mode=None)
    with pytest.raises(ValueError, match="unknown mode 'spline'"):
        Trajectory.from_keypoints([0.0, 1.0], [X, X], mode="spline")
    with pytest.raises(ValueError, match="unknown scaling 'linear'"):
        Trajectory.from_keypoints([0.0, 1.0], [X, X], scaling="linear")
    with pytest.raises(ValueError, match="one entry per segment"):
        Trajectory.from_keypoints([0.0, 1.0, 2.0], [X, X, X], mode=["screw"])
    with pytest.raises(ValueError, match="2 times but 3 poses"):
        Trajectory.from_keypoints([0.0, 1.0], [X, X, X])
    traj = Trajectory.from_keypoints([0.0, 1.0], [X, X])
    with pytest.raises(ValueError, match="strictly increasing"):
        traj.replan(0.5, [0.4], [X])
    with pytest.raises(ValueError, match="at least one new keypoint"):
        traj.replan(0.5, [], np.zeros((0, 4, 4)))
    # wrong types and shapes: a ValueError naming the argument, not numpy's TypeError or concatenate message
    with pytest.raises(ValueError, match="t_now must be a number of seconds"):
        traj.replan(None, [2.0], X)
    with pytest.raises(ValueError, match="t_switch must be a number of seconds"):
        QueuedTrajectory(traj, None, [2.0], [X])
    with pytest.raises(ValueError, match="hold t0 must be a number of seconds"):
        Trajectory.hold(X, t0=None)
    with pytest.raises(ValueError, match="poses must be a sequence of 4x4 matrices"):
        traj.replan(1.0, [2.0], np.eye(3))
    with pytest.raises(ValueError, match="poses must be a sequence of 4x4 matrices"):
        traj.replan(1.0, [2.0, 3.0], [X, np.eye(3)])
    with pytest.raises(ValueError, match="NaN"):
        traj.sample(np.nan)
    for bad in (float("nan"), float("inf"), -float("inf")):  # the control loops' float path
        with pytest.raises(ValueError, match="NaN or infinity"):
            traj.sample(bad)


@SETTINGS
@given(kp=keypoint_sets(min_n=3), frac=st.floats(0.01, 0.99))
def test_scalar_sample_rates_equal_finite_differences(kp, frac) -> None:
    """Scalar samples (the control loop's path) have exact rates too, near keypoints and away from them."""
    times, poses = kp
    traj = Trajectory.from_keypoints(times, poses, mode="smooth")
    t = times[0] + frac * (times[-1] - times[0])
    h = 1e-6
    X, V, A = traj.sample(t)
    Xp, Vp, _ = traj.sample(t + h)
    Xm, Vm, _ = traj.sample(t - h)
    scale = 1.0 + np.abs(V).max() + np.abs(A).max()
    assert np.allclose(V[:3], (Xp[:3, 3] - Xm[:3, 3]) / (2 * h), atol=2e-6 * scale)
    assert np.allclose(V[3:], angular_velocity_fd(Xm, Xp, X, h), atol=2e-6 * scale)
    if np.min(np.abs(times - t)) > 2 * h:
        assert np.allclose(A, (Vp - Vm) / (2 * h), atol=2e-5 * scale)
    Xv, Vv, Av = traj.sample(np.array([t, t + 1e-4, times[1], times[1] + 1e-5]))
    for k, tk in enumerate([t, t + 1e-4, times[1], times[1] + 1e-5]):
        Xs, Vs, As = traj.sample(float(tk))
        assert np.allclose(Xs, Xv[k], atol=1e-12) and np.allclose(Vs, Vv[k], atol=1e-10)
        assert np.allclose(As, Av[k], atol=1e-8 * scale)


@pytest.mark.parametrize("angle", [0.0, 3e-5, 2e-4, 5e-3, 0.3, 2.5])
def test_jexp3_rate_term_is_the_time_derivative_of_jexp3(angle: float) -> None:
    """(d/dt Jexp3(r)) r_dot against a central difference of Pinocchio's Jexp3 along r_dot, both branches."""
    import pinocchio as pin

    from planner.trajectory import _jexp3_rate_term

    rng = np.random.default_rng(7)
    r = rng.normal(size=3)
    r *= angle / np.linalg.norm(r)
    rd = rng.normal(size=3)
    h = 1e-6
    fd = (pin.Jexp3(r + h * rd) - pin.Jexp3(r - h * rd)) / (2 * h) @ rd
    assert np.allclose(_jexp3_rate_term(r, rd), fd, atol=1e-8)


def test_repeated_scalar_samples_are_equal_and_independent_copies() -> None:
    """A control loop samples the same t several times per tick: same values, and mutating one is harmless."""
    poses = [np.eye(4), np.eye(4), np.eye(4)]
    poses[1][:3, 3] = [0.3, 0.1, 0.0]
    poses[2][:3, 3] = [0.6, 0.0, 0.2]
    traj = Trajectory.from_keypoints([0.0, 1.0, 2.0], poses, mode="smooth")
    X1, V1, A1 = traj.sample(0.7)
    X1[0, 3] = 99.0
    V1[:] = 0.0
    X2, V2, A2 = traj.sample(0.7)
    assert X2[0, 3] != 99.0 and np.any(V2 != 0.0)
    assert np.array_equal(A1, A2)


def test_scalar_samples_keep_the_last_two_times(monkeypatch) -> None:
    """A control tick samples its own time around a gait's samples of other times: the last two times are kept
    (newest first), a third evicts the oldest, and every answer equals a fresh computation."""
    rng = np.random.default_rng(5)
    poses = [pose_from(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)) for _ in range(3)]
    traj = Trajectory.from_keypoints([0.0, 1.0, 2.0], poses, mode=["screw", "smooth"])
    fresh = Trajectory.from_keypoints([0.0, 1.0, 2.0], poses, mode=["screw", "smooth"])
    computed = []
    original = traj._sample_one
    monkeypatch.setattr(traj, "_sample_one", lambda t: computed.append(t) or original(t))
    for t, expected_computed in ((0.4, [0.4]), (1.5, [0.4, 1.5]), (0.4, [0.4, 1.5]), (1.5, [0.4, 1.5]),
                                 (1.9, [0.4, 1.5, 1.9]), (1.5, [0.4, 1.5, 1.9]), (0.4, [0.4, 1.5, 1.9, 0.4])):
        got = traj.sample(t)
        assert computed == expected_computed, t
        fresh._recent.clear()
        for a, b in zip(got, fresh.sample(t)):
            assert np.array_equal(a, b)


def test_smooth_rotation_rates_stay_exact_where_the_spline_passes_a_half_turn() -> None:
    """A slow segment followed by a fast 1.5 rad turn: the rotation spline's rotation vector passes pi inside
    the slow segment, where log3 wraps (a falsifying example hypothesis found). The angular acceleration must
    still be the derivative of the angular velocity."""
    y_turn = pose_from(np.array([0.0, 1.0, 0.0]), np.zeros(3))
    then_z = y_turn @ pose_from(np.array([0.0, 0.0, 1.5]), np.zeros(3))
    poses = [np.eye(4), np.eye(4), y_turn, then_z]
    times = np.array([0.0, 1.0, 4.0, 4.3125])
    traj = Trajectory.from_keypoints(times, poses, mode="smooth")
    piece = traj._pieces[0]
    h = 1e-6
    passed_pi = False
    for t in np.linspace(1.05, 3.95, 30):
        r = np.linalg.norm(_ppoly_eval(piece._rc, piece._rx, np.array([t]))[0])
        passed_pi |= r > math.pi
        _, _, A = traj.sample(t)
        _, Vp, _ = traj.sample(t + h)
        _, Vm, _ = traj.sample(t - h)
        np.testing.assert_allclose(A, (Vp - Vm) / (2 * h), atol=1e-5 * (1.0 + np.abs(A).max()))
    assert passed_pi


def test_smooth_angular_acceleration_is_continuous_at_knots_for_steps_near_a_half_turn() -> None:
    """Steps of 2.8-3.1 rad between keypoints: scipy's knot-rate solve needs more than its 10 iterations; the
    angular acceleration just before and after each inner knot must agree (a jump of 7 % with 10)."""
    rng = np.random.default_rng(5)
    poses, R = [], np.eye(3)
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = R @ pose_from(axis * rng.uniform(2.8, 3.13), np.zeros(3))[:3, :3]
        X = np.eye(4)
        X[:3, :3] = R
        X[:3, 3] = rng.normal(size=3)
        poses.append(X)
    times = np.cumsum(rng.uniform(0.2, 1.0, size=len(poses)))
    traj = Trajectory.from_keypoints(times - times[0], poses, mode="smooth")
    h = 1e-9
    for t in (times - times[0])[1:-1]:
        a_before, a_after = traj.sample(float(t - h))[2][3:], traj.sample(float(t + h))[2][3:]
        assert np.abs(a_after - a_before).max() <= 1e-5 * (1.0 + np.abs(a_before).max()), t


def test_from_keypoints_with_a_start_twist_is_the_replan_from_that_motion() -> None:
    X0 = pose_from(np.zeros(3), np.zeros(3))
    X1 = pose_from(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    X2 = pose_from(np.array([0.3, 0.0, 0.0]), np.array([0.2, 0.5, 0.1]))
    moving = Trajectory.from_keypoints([0.0, 2.0], [X0, X1])
    X, V, _ = moving.sample(1.0)
    direct = Trajectory.from_keypoints([1.0, 3.0], [X, X2], v_start=V)
    re = moving.replan(1.0, [3.0], [X2])
    t = np.linspace(0.5, 3.5, 31)
    for a, b in zip(direct.sample(t), re.sample(t)):
        assert np.array_equal(a, b)
    assert np.allclose(direct.sample(1.0)[1], V, atol=1e-12)
    for bad in ([0.0] * 5, [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0]):
        with pytest.raises(ValueError, match="v_start"):
            Trajectory.from_keypoints([0.0, 1.0], [X0, X1], v_start=bad)


def test_a_queued_plan_follows_the_running_one_until_its_start() -> None:
    X0 = pose_from(np.zeros(3), np.zeros(3))
    X1 = pose_from(np.array([0.0, 0.0, 0.6]), np.array([1.0, 0.0, 0.0]))
    X2 = pose_from(np.array([0.0, 0.0, 0.9]), np.array([1.6, 0.4, 0.0]))
    running = Trajectory.from_keypoints([0.0, 2.0], [X0, X1])
    q = QueuedTrajectory(running, 1.5, [3.0], [X2])
    assert (q.t0, q.t_end) == (0.0, 3.0)
    for t in (0.0, 0.7, 1.4999):  # the running motion goes on (it does not turn back to where it was at 0)
        for a, b in zip(q.sample(t), running.sample(t)):
            assert np.array_equal(a, b)
    X, V, _ = running.sample(1.5)
    assert np.abs(V).max() > 0.1
    Xq, Vq, _ = q.sample(1.5)
    assert np.allclose(Xq, X, atol=1e-12) and np.allclose(Vq, V, atol=1e-12)  # no jump at the switch
    assert np.allclose(q.sample(3.0)[0], X2, atol=1e-12) and np.allclose(q.sample(3.0)[1], 0.0, atol=1e-12)
    t = np.linspace(-0.5, 3.5, 41)
    for a, b in zip(q.sample(t), zip(*(q.sample(float(tk)) for tk in t))):
        assert np.array_equal(a, np.array(b))
    # a running plan that ends before the start holds its end pose until then
    early = QueuedTrajectory(running, 2.5, [3.0], [X2])
    assert np.array_equal(early.sample(2.2)[0], X1) and not early.sample(2.2)[1].any()
    # a replan before the switch drops the queued keypoints; after it, it continues the queued ones
    assert np.allclose(q.replan(1.0, [2.5], [X0]).sample(1.0)[1], running.sample(1.0)[1], atol=1e-12)
    assert np.allclose(q.replan(2.0, [4.0], [X0]).sample(2.0)[1], q.queued.sample(2.0)[1], atol=1e-12)
    with pytest.raises(ValueError, match="t_switch"):
        QueuedTrajectory(running, float("nan"), [3.0], [X2])
    with pytest.raises(ValueError):
        QueuedTrajectory(running, 1.5, [1.0], [X2])  # a keypoint before the start


def test_queues_behind_a_queue_stay_flat_and_a_new_switch_drops_the_later_ones() -> None:
    X0 = pose_from(np.zeros(3), np.zeros(3))
    running = Trajectory.from_keypoints([0.0, 100.0], [X0, pose_from(np.zeros(3), np.array([1.0, 0.0, 0.0]))])
    q: Trajectory | QueuedTrajectory = running
    for i in range(1200):  # deeper than the recursion limit, were they nested
        q = QueuedTrajectory(q, 10.0 + 0.01 * i, [10.5 + 0.01 * i], [pose_from(np.zeros(3), np.array([0.0, 1e-3 * i, 0.0]))])
    assert len(q.parts) == 1201 and q.switches == sorted(q.switches)
    assert q.sample(5.0)[0][0, 3] == running.sample(5.0)[0][0, 3]
    last = q.sample(30.0)[0]
    assert last[1, 3] == pytest.approx(1e-3 * 1199)
    cut = QueuedTrajectory(q, 10.015, [11.0], [X0])  # between the 2nd and the 3rd switch: those after are dropped
    assert cut.switches == [10.0, 10.01, 10.015] and np.allclose(cut.sample(12.0)[0], X0)
    same = QueuedTrajectory(q, 10.01, [11.0], [X0])  # at a queued switch: replaces that one
    assert same.switches == [10.0, 10.01]
    later = q.since(10.005)
    assert later.switches[0] == 10.01 and np.array_equal(later.sample(10.007)[0], q.sample(10.007)[0])
    assert q.since(50.0) is q.parts[-1]  # every switch passed: the last plan alone
    t = np.array([1.0, 10.0, 10.0049, 10.015, 20.0])
    for a, b in zip(q.sample(t), zip(*(q.sample(float(tk)) for tk in t))):
        assert np.array_equal(a, np.array(b))
    with pytest.raises(ValueError, match="NaN"):
        q.sample(float("nan"))


def test_segments_shorter_than_a_microsecond_are_refused() -> None:
    X0 = np.eye(4)
    with pytest.raises(ValueError, match="shorter than"):
        Trajectory.from_keypoints([0.0, 1e-9], [X0, X0])
    with pytest.raises(ValueError, match="shorter than"):
        Trajectory.from_keypoints([0.0, 1.0], [X0, X0]).replan(0.5, [0.5 + 1e-12], [X0])


def test_a_hold_gives_its_pose_at_rest_as_fresh_arrays_and_refuses_a_pose_that_is_not_rigid() -> None:
    X = pose_from(np.array([0.1, 0.4, -0.2]), np.array([0.3, -0.2, 0.5]))
    hold = HoldTrajectory(X)
    X1, tw, acc = hold.sample(3.0)
    assert np.array_equal(X1, X) and not tw.any() and not acc.any()
    X1[0, 3] = 9.0  # a caller's change to one sample is not in the next
    assert np.array_equal(hold.sample(-1.0)[0], X)
    X[0, 3] = 7.0  # nor a change to the pose it was given
    assert hold.sample(0.0)[0][0, 3] == pytest.approx(0.3)
    sheared = np.eye(4)
    sheared[0, 1] = 0.1
    with pytest.raises(ValueError, match="hold pose"):
        HoldTrajectory(sheared)


def test_only_the_planners_own_samplers_count_as_checked() -> None:
    """What a controller may take unchecked: the sample method of a Trajectory, a QueuedTrajectory or a
    HoldTrajectory, not a subclass's override or any other callable."""
    traj = Trajectory.from_keypoints([0.0, 1.0], [np.eye(4), pose_from(np.zeros(3), np.array([0.1, 0.0, 0.0]))])

    class Shifted(Trajectory):
        def sample(self, t):
            X, tw, acc = super().sample(t)
            return X, tw, acc

    shifted = Shifted.from_keypoints([0.0, 1.0], [np.eye(4), np.eye(4)])
    assert is_planned_sampler(traj.sample) and is_planned_sampler(HoldTrajectory(np.eye(4)).sample)
    assert is_planned_sampler(QueuedTrajectory(traj, 0.5, [1.5], [np.eye(4)]).sample)
    assert not is_planned_sampler(shifted.sample)
    assert not is_planned_sampler(lambda t: traj.sample(t)) and not is_planned_sampler(None)
    # the shared samples of the planner's own, a subclass's override of sample() where it has one
    assert is_planned_sampler(traj.sample_shared) and shared_sampler(traj) == traj.sample_shared
    assert shared_sampler(shifted) == shifted.sample


def test_shared_samples_are_the_samples_read_only_and_kept_for_the_same_time() -> None:
    """sample_shared(t): the same values as sample(t), bit for bit, before, inside and after the motion, for a
    trajectory, a queue and a hold; arrays that refuse changes; the same arrays for the same t, while sample()
    still gives fresh, writable copies."""
    X1 = pose_from(np.array([0.2, -0.1, 0.4]), np.array([0.3, 0.1, -0.2]))
    traj = Trajectory.from_keypoints([0.0, 1.0, 2.0], [np.eye(4), X1, np.eye(4)], mode="smooth")
    queued = QueuedTrajectory(traj, 1.5, [2.5], [X1])
    for plan in (traj, queued, HoldTrajectory(X1)):
        for t in (-0.5, 0.0, 0.37, 1.0, 1.5, 1.71, 2.0, 3.0):
            shared = plan.sample_shared(t)
            for a, b in zip(shared, plan.sample(t)):
                assert a.tobytes() == b.tobytes() and b.flags.writeable
                assert not a.flags.writeable and not np.shares_memory(a, b)
            with pytest.raises(ValueError, match="read-only"):
                shared[0][0, 3] = 1.0
            assert all(a is b for a, b in zip(plan.sample_shared(t), shared))
        for bad in (math.nan, math.inf):
            with pytest.raises(ValueError, match="NaN or infinity"):
                plan.sample_shared(bad)
        with pytest.raises(ValueError, match="one time"):
            plan.sample_shared(np.array([0.1, 0.2]))


def test_a_queue_shares_the_samples_of_its_parts_own_sample_methods() -> None:
    """A queued part whose class overrides sample(): the queue's shared sampler gives what its sample() gives."""
    class Shifted(Trajectory):
        def sample(self, t):
            X, tw, acc = super().sample(t)
            X[0, 3] += 1.0
            return X, tw, acc

    running = Shifted.from_keypoints([0.0, 1.0], [np.eye(4), np.eye(4)])
    queued = QueuedTrajectory(running, 2.0, [3.0], [pose_from(np.zeros(3), np.array([0.5, 0.0, 0.0]))])
    for t in (0.5, 2.5):
        for a, b in zip(shared_sampler(queued)(t), queued.sample(t)):
            assert np.array_equal(a, b)
    assert shared_sampler(queued)(0.5)[0][0, 3] == 1.0


def test_a_hold_pose_is_replaced_not_changed() -> None:
    hold = HoldTrajectory(np.eye(4))
    with pytest.raises(ValueError, match="read-only"):
        hold.X[0, 3] = 1.0
    X1 = pose_from(np.zeros(3), np.array([0.5, 0.0, 0.0]))
    hold.X = X1
    assert np.array_equal(hold.sample_shared(0.0)[0], X1) and np.array_equal(hold.sample(0.0)[0], X1)
    with pytest.raises(ValueError, match="hold pose"):
        hold.X = np.full((4, 4), np.nan)
    for other in (copy.deepcopy(hold), pickle.loads(pickle.dumps(hold))):  # the copies' arrays read-only too
        assert np.array_equal(other.X, X1) and not any(a.flags.writeable for a in other.sample_shared(0.0))
