"""planner/plot.py: the Euler angles of the plot, the checks of tracked data, and the tracking-error row."""

from __future__ import annotations

import math

import matplotlib.image
import numpy as np
import pytest

from planner.door import door_plan
from planner.plot import plot_plan, rpy, tracked_arrays


def _rot_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), written out."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


def test_rpy_recovers_the_angles_and_unwraps_yaw_past_a_half_turn():
    t = np.linspace(0.0, 1.0, 200)
    angles = np.stack([0.3 * np.sin(3 * t), -0.4 * t, -0.5 + 4.5 * t], axis=1)  # yaw from -0.5 to 4.0 rad
    X = np.tile(np.eye(4), (len(t), 1, 1))
    for i, (r, p, y) in enumerate(angles):
        X[i, :3, :3] = _rot_zyx(r, p, y)
    np.testing.assert_allclose(rpy(X), angles, atol=1e-9)


def _track(n: int = 50) -> dict:
    t = np.linspace(0.0, 5.0, n)
    X = np.tile(np.eye(4), (n, 1, 1))
    return {"t": t, "base": X, "gripper": X.copy(), "base_error": np.full(n, 0.01),
            "gripper_error": np.linspace(0.0, 0.02, n)}


def test_tracked_arrays_keeps_errors_and_accepts_the_old_tuple():
    tr = tracked_arrays(_track())
    assert tr.has_errors and tr.base_error.shape == (50,) and tr.gripper.shape == (50, 4, 4)
    d = _track()
    old = tracked_arrays((d["t"], d["base"], None))
    assert not old.has_errors and old.gripper is None and old.base.shape == (50, 4, 4)


@pytest.mark.parametrize("change, message", [
    ({"base": np.zeros((49, 4, 4))}, "tracked base poses must have shape (50, 4, 4)"),
    ({"gripper_error": np.zeros(49)}, "tracked gripper_error must have one value per time"),
    ({"base_error": np.full(50, -1e-3)}, "tracked base_error must be finite distances >= 0"),
    ({"base_error": np.full(50, np.nan)}, "tracked base_error must be finite distances >= 0"),
    ({"t": np.full(50, np.inf)}, "tracked times must be a finite 1-D array"),
    ({"t": None}, "tracked needs its times 't'"),
    ({"speed": np.zeros(50)}, "tracked has unknown entries ['speed']"),
])
def test_tracked_arrays_refuses_bad_data_by_name(change, message):
    d = _track()
    d.update(change)
    with pytest.raises(ValueError) as e:
        tracked_arrays(d)
    assert message in str(e.value)


def test_plot_with_errors_adds_a_row(tmp_path):
    """Fig. 3 has two rows of panels (position, orientation); the tracking errors add a third, so the image grows
    by about half its height."""
    plan = door_plan()
    d = _track()
    plain = plot_plan(plan, tmp_path / "plain.png", tracked={k: d[k] for k in ("t", "base", "gripper")}, samples=200)
    errors = plot_plan(plan, tmp_path / "errors.png", tracked=d, samples=200)
    h_plain = matplotlib.image.imread(plain).shape[0]
    h_errors = matplotlib.image.imread(errors).shape[0]
    assert 1.3 < h_errors / h_plain < 1.7
