"""Shared test helpers for the planner: random poses (scipy, independent of Pinocchio) and finite differences."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

finite = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


def pose_from(rotvec: np.ndarray, p: np.ndarray) -> np.ndarray:
    """4x4 pose from a rotation vector (scipy) and a translation."""
    X = np.eye(4)
    X[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    X[:3, 3] = p
    return X


@st.composite
def poses(draw, max_angle: float = 2.5) -> np.ndarray:
    """A random pose with rotation angle at most ``max_angle``."""
    w = draw(vec3)
    n = np.linalg.norm(w)
    if n > max_angle:
        w = w * (max_angle / n)
    return pose_from(w, draw(vec3))


@st.composite
def keypoint_sets(draw, min_n: int = 2, max_n: int = 6, max_step: float = 1.5):
    """(times, poses): increasing times, poses as a random walk with bounded relative rotations."""
    n = draw(st.integers(min_n, max_n))
    dts = draw(st.lists(st.floats(0.3, 3.0), min_size=n - 1, max_size=n - 1))
    t0 = draw(st.floats(-5.0, 5.0))
    times = np.concatenate([[t0], t0 + np.cumsum(dts)])
    X = [draw(poses())]
    for _ in range(n - 1):
        w = draw(vec3)
        nw = np.linalg.norm(w)
        if nw > max_step:
            w = w * (max_step / nw)
        step = pose_from(w, draw(vec3))
        X.append(X[-1] @ step)
    return times, np.array(X)


def angular_velocity_fd(X_minus: np.ndarray, X_plus: np.ndarray, X: np.ndarray, h: float) -> np.ndarray:
    """World angular velocity from central differences: [w]x = R_dot R^T (vee of the skew part)."""
    Rd = (X_plus[..., :3, :3] - X_minus[..., :3, :3]) / (2 * h)
    W = Rd @ np.swapaxes(X[..., :3, :3], -1, -2)
    W = 0.5 * (W - np.swapaxes(W, -1, -2))
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def assert_rotations(X: np.ndarray, tol: float = 1e-9) -> None:
    """Every rotation block is orthonormal with det +1."""
    R = np.asarray(X)[..., :3, :3]
    eye = np.broadcast_to(np.eye(3), R.shape)
    assert np.abs(np.swapaxes(R, -1, -2) @ R - eye).max() < tol
    assert np.abs(np.linalg.det(R) - 1.0).max() < tol
