"""control/tasks/friction_cone.py: the linearised friction pyramid with load-dependent normal-force bounds."""

from __future__ import annotations

import numpy as np
import pytest

from control.description import GRAVITY
from control.tasks import FrictionCone


def _feasible(ws, rows, forces) -> bool:
    x = np.zeros(ws.robot.nx)
    x[ws.robot.nv:] = np.asarray(forces, dtype=float).ravel()
    return bool(np.all(rows.C @ x <= rows.d + 1e-12))


def test_friction_pyramid(ws):
    rows = FrictionCone(mu=0.5, f_min=5.0, f_max=300.0).compute(ws)
    assert not rows.C[:, :ws.robot.nv].any()  # forces only, nothing of vdot
    inside = [[10, 10, 100], [0, 0, 0], [1, -1, 50], [0, 0, 6]]  # the swing foot (index 1) is unconstrained
    assert _feasible(ws, rows, inside)
    assert _feasible(ws, rows, [[10, 10, 100], [900, 0, -50], [1, -1, 50], [0, 0, 6]])
    assert not _feasible(ws, rows, [[60, 0, 100], [0, 0, 0], [1, -1, 50], [0, 0, 6]])  # |fx| > mu fz
    assert not _feasible(ws, rows, [[0, -51, 100], [0, 0, 0], [1, -1, 50], [0, 0, 6]])  # |fy| > mu fz
    assert not _feasible(ws, rows, [[0, 0, 100], [0, 0, 0], [1, -1, 50], [0, 0, 2]])  # below f_min
    assert not _feasible(ws, rows, [[0, 0, 400], [0, 0, 0], [1, -1, 50], [0, 0, 6]])  # above f_max


def test_friction_cone_load_caps_the_normal_force_of_an_unloading_foot(ws):
    """l_i < 1: f_max_i = min(f_max, f_min + l_i m g), f_min_i = min(f_min, f_max_i); l_i = 1: the plain bounds."""
    mg = ws.robot.mass * GRAVITY
    cone = FrictionCone(mu=0.5, f_min=5.0, f_max=300.0)
    cone.load = np.array([0.1, 1.0, 0.0, 1.0])
    rows = cone.compute(ws)
    d = rows.d.reshape(4, 6)
    np.testing.assert_allclose(d[0, 4:], [-5.0, min(300.0, 5.0 + 0.1 * mg)])
    np.testing.assert_allclose(d[2, 4:], [-5.0, 5.0])  # no load left: pinned at f_min
    np.testing.assert_allclose(d[3, 4:], [-5.0, 300.0])
    assert not d[1].any() and not rows.C[6:12].any()  # the swing foot: no rows


@pytest.mark.parametrize("bad", [dict(mu=0.0), dict(mu=-1.0), dict(mu=2.5), dict(f_min=10.0, f_max=5.0),
                                 dict(f_min=-1.0), dict(f_max=float("inf"))])
def test_friction_cone_refuses_bad_coefficients(bad):
    with pytest.raises(ValueError, match="mu|normal force"):
        FrictionCone(**bad)
