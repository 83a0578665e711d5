"""SE(3) interpolation, eqs (2) and (3), against scipy's matrix exponential/logarithm and Modern Robotics."""

from __future__ import annotations

import modern_robotics as mr
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm, logm

import pinocchio as pin

from planner.se3 import Segment, check_pose, interpolate, interpolate_rates, level_pose
from planner.timescaling import cubic

from .helpers import angular_velocity_fd, assert_rotations, pose_from, poses

unit = st.floats(0.0, 1.0)
SETTINGS = settings(max_examples=50, deadline=None)


def hat6(V: np.ndarray) -> np.ndarray:
    """4x4 twist matrix of V = [v, w]."""
    v, w = V[:3], V[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


def screw_reference(X0: np.ndarray, X1: np.ndarray, s: float) -> np.ndarray:
    """X0 expm(s logm(X0^-1 X1)) with scipy's matrix functions."""
    L = np.real(logm(np.linalg.inv(X0) @ X1))
    return X0 @ expm(s * L)


def decoupled_reference(X0: np.ndarray, X1: np.ndarray, s: float) -> np.ndarray:
    X = np.eye(4)
    W = np.real(logm(X0[:3, :3].T @ X1[:3, :3]))
    X[:3, :3] = X0[:3, :3] @ expm(s * W)
    X[:3, 3] = (1 - s) * X0[:3, 3] + s * X1[:3, 3]
    return X


@SETTINGS
@given(X0=poses(), X1=poses(), s=unit)
def test_screw_matches_matrix_exponential(X0, X1, s) -> None:
    if np.linalg.norm(Segment(X0, X1, "screw").w) > 3.0:  # logm's branch is ill-conditioned near pi
        return
    assert np.allclose(interpolate(X0, X1, s, "screw"), screw_reference(X0, X1, s), atol=1e-8)


@SETTINGS
@given(X0=poses(), X1=poses(), s=unit)
def test_decoupled_matches_matrix_exponential(X0, X1, s) -> None:
    if np.linalg.norm(Segment(X0, X1, "decoupled").w) > 3.0:
        return
    assert np.allclose(interpolate(X0, X1, s, "decoupled"), decoupled_reference(X0, X1, s), atol=1e-8)


@pytest.mark.parametrize("mode, oracle, method", [("screw", mr.ScrewTrajectory, 3), ("decoupled", mr.CartesianTrajectory, 3),
                                                  ("screw", mr.ScrewTrajectory, 5), ("decoupled", mr.CartesianTrajectory, 5)])
def test_matches_modern_robotics_trajectories(mode, oracle, method) -> None:
    rng = np.random.default_rng(7)
    for _ in range(5):
        X0 = pose_from(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
        X1 = pose_from(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
        Tf, N = 2.0, 9
        ref = oracle(X0, X1, Tf, N, method)
        t = np.linspace(0.0, Tf, N)
        s = np.array([mr.CubicTimeScaling(Tf, ti) if method == 3 else mr.QuinticTimeScaling(Tf, ti) for ti in t])
        ours = interpolate(X0, X1, s, mode)
        assert ours.shape == (N, 4, 4)
        assert np.allclose(ours, np.array(ref), atol=1e-9)


@pytest.mark.parametrize("mode", ["decoupled", "screw"])
@SETTINGS
@given(X0=poses(), X1=poses())
def test_endpoints_exact_and_rotations_valid(mode, X0, X1) -> None:
    assert np.allclose(interpolate(X0, X1, 0.0, mode), X0, atol=1e-12)
    assert np.allclose(interpolate(X0, X1, 1.0, mode), X1, atol=1e-12)
    assert_rotations(interpolate(X0, X1, np.linspace(0, 1, 25), mode))


@SETTINGS
@given(X0=poses(), X1=poses(), s=unit)
def test_decoupled_origin_on_segment(X0, X1, s) -> None:
    p = interpolate(X0, X1, s, "decoupled")[:3, 3]
    p0, p1 = X0[:3, 3], X1[:3, 3]
    d = p1 - p0
    # p - p0 is parallel to d, at fraction s along it
    assert np.allclose(p - p0, s * d, atol=1e-12)
    assert np.linalg.norm(np.cross(p - p0, d)) < 1e-10


def test_screw_origin_leaves_the_segment() -> None:
    """A rotation about an axis away from the origin: the screw path bows off the straight line."""
    X0 = np.eye(4)
    X1 = pose_from(np.array([0, 0, np.pi / 2]), np.array([1.0, 1.0, 0.0]))  # quarter turn about the vertical line through (0, 1)
    p = interpolate(X0, X1, 0.5, "screw")[:3, 3]
    assert np.linalg.norm(np.cross(p - X0[:3, 3], X1[:3, 3] - X0[:3, 3])) > 0.1
    # and stays on the circle of radius 1 about the screw axis through (1, 0, 0)
    assert np.linalg.norm(p[:2] - [0.0, 1.0]) == pytest.approx(1.0)


@SETTINGS
@given(X0=poses(), X1=poses())
def test_screw_body_twist_constant(X0, X1) -> None:
    s = np.linspace(0.0, 0.9, 10)
    ds = 0.1
    Xa = interpolate(X0, X1, s, "screw")
    Xb = interpolate(X0, X1, s + ds, "screw")
    # X(s)^-1 X(s + ds) = exp(ds V) is the same for every s when the body twist V is constant
    steps = [np.linalg.inv(a) @ b for a, b in zip(Xa, Xb)]
    for D in steps[1:]:
        assert np.allclose(D, steps[0], atol=1e-9)
    body = [np.real(logm(steps[0])) / ds]
    # and the analytic twist, taken to the body frame, is sdot times that same twist
    _, V, _ = interpolate_rates(X0, X1, s, np.full(len(s), 2.0), np.zeros(len(s)), "screw")
    R = Xa[:, :3, :3]
    v_b = np.einsum("nji,nj->ni", R, V[:, :3])
    w_b = np.einsum("nji,nj->ni", R, V[:, 3:])
    assert np.allclose(v_b, 2.0 * body[0][:3, 3], atol=1e-7)
    assert np.allclose(w_b, 2.0 * np.array([body[0][2, 1], body[0][0, 2], body[0][1, 0]]), atol=1e-7)


@pytest.mark.parametrize("mode", ["decoupled", "screw"])
@SETTINGS
@given(X0=poses(), X1=poses(), T=st.floats(0.5, 5.0), frac=st.floats(0.05, 0.95))
def test_twist_and_acceleration_equal_finite_differences(mode, X0, X1, T, frac) -> None:
    t = frac * T
    h = 1e-6

    def state(tt: float):
        s, sd, sdd = cubic(0.0, T, tt)
        return interpolate_rates(X0, X1, s, sd, sdd, mode)

    X, V, A = state(t)
    Xp, Vp, _ = state(t + h)
    Xm, Vm, _ = state(t - h)
    scale = 1.0 + np.abs(V).max() + np.abs(A).max()
    assert np.allclose(V[:3], (Xp[:3, 3] - Xm[:3, 3]) / (2 * h), atol=1e-6 * scale)
    assert np.allclose(V[3:], angular_velocity_fd(Xm, Xp, X, h), atol=1e-6 * scale)
    assert np.allclose(A, (Vp - Vm) / (2 * h), atol=1e-5 * scale)


def test_scalar_and_array_shapes() -> None:
    X0, X1 = np.eye(4), pose_from(np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0]))
    assert interpolate(X0, X1, 0.3).shape == (4, 4)
    assert interpolate(X0, X1, [0.1, 0.2, 0.3]).shape == (3, 4, 4)
    X, V, A = interpolate_rates(X0, X1, 0.3, 1.0, 0.0, "screw")
    assert X.shape == (4, 4) and V.shape == (6,) and A.shape == (6,)


def test_bad_input_raises() -> None:
    X = np.eye(4)
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    reflect = np.diag([1.0, 1.0, -1.0, 1.0])
    nan = np.eye(4)
    nan[0, 3] = np.nan
    bottom = np.eye(4)
    bottom[3, 0] = 1.0
    with pytest.raises(ValueError, match="not orthonormal"):
        interpolate(X, scaled, 0.5)
    with pytest.raises(ValueError, match="det -1"):
        interpolate(reflect, X, 0.5)
    with pytest.raises(ValueError, match="NaN"):
        interpolate(X, nan, 0.5)
    with pytest.raises(ValueError, match="NaN"):
        interpolate(X, X, float("nan"))
    with pytest.raises(ValueError, match="bottom row"):
        check_pose(bottom)
    with pytest.raises(ValueError, match="4x4"):
        interpolate(np.eye(3), X, 0.5)
    with pytest.raises(ValueError, match="unknown interpolation mode 'linear'"):
        interpolate(X, X, 0.5, "linear")


def test_level_pose_keeps_position_and_heading_drops_roll_and_pitch():
    from planner.se3 import level_pose

    for _ in range(20):
        X = pin.SE3.Random().homogeneous
        L = level_pose(X)
        np.testing.assert_allclose(L[:3, 3], X[:3, 3])
        np.testing.assert_allclose(L[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)  # level
        heading = X[:2, 0] / np.linalg.norm(X[:2, 0])
        np.testing.assert_allclose(L[:2, 0], heading, atol=1e-12)  # same heading


def test_interpolation_refuses_path_parameters_outside_the_segment_and_mismatched_rates():
    X0, X1 = np.eye(4), pin.SE3.Random().homogeneous
    for s in (1.5, -0.1, [0.0, 0.5, 1.2]):
        with pytest.raises(ValueError, match=r"s must be within \[0, 1\]"):
            interpolate(X0, X1, s)
    with pytest.raises(ValueError, match="sdot must be a scalar or have one entry per s"):
        interpolate_rates(X0, X1, [0.1, 0.2, 0.3], [1.0, 2.0], 0.0)
    X, V, A = interpolate_rates(X0, X1, [0.1, 0.2], 1.0, [0.5, 0.5])  # a scalar rate applies to every s
    assert X.shape == (2, 4, 4) and V.shape == A.shape == (2, 6)


def test_level_pose_refuses_what_is_not_a_pose():
    with pytest.raises(ValueError, match="4x4"):
        level_pose(np.eye(3))
    with pytest.raises(ValueError, match="NaN"):
        level_pose(np.full((4, 4), np.nan))


def test_rigid_transform_errors_equal_the_matrix_formulas() -> None:
    """The scalar checks every control tick runs (gait, frame tasks, check_pose) against numpy's R^T R and det."""
    from planner.se3 import rigid_transform_errors

    rng = np.random.default_rng(4)
    for _ in range(50):
        X = rng.normal(size=(4, 4))
        bottom, ortho, det = rigid_transform_errors(X)
        R = X[:3, :3]
        assert bottom == pytest.approx(np.abs(X[3] - [0, 0, 0, 1]).max(), rel=1e-12)
        assert ortho == pytest.approx(np.abs(R.T @ R - np.eye(3)).max(), rel=1e-9)
        assert det == pytest.approx(np.linalg.det(R), rel=1e-9, abs=1e-12)
    X = pin.exp6(rng.normal(size=6)).homogeneous
    bottom, ortho, det = rigid_transform_errors(X)
    assert bottom == 0.0 and ortho < 1e-14 and det == pytest.approx(1.0, abs=1e-14)
    X[:3, :3] = X[:3, :3] @ np.diag([1.0, 1.0, -1.0])  # a reflection: orthonormal, det -1
    assert rigid_transform_errors(X)[1] < 1e-14 and rigid_transform_errors(X)[2] == pytest.approx(-1.0)
