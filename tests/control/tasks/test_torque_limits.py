"""control/tasks/torque_limits.py: eq (5)'s affine map of x and the torque limits through it."""

from __future__ import annotations

import numpy as np
import pytest

from control.tasks import TorqueLimits, actuated_rows
from tests.control.tasks.helpers import inverse_dynamics, random_x


def test_eq5_torque_map_matches_inverse_dynamics(ws):
    T, t0 = actuated_rows(ws)
    x = random_x(ws, 1)
    np.testing.assert_allclose(T @ x + t0, inverse_dynamics(ws, x)[6:], atol=1e-8)


def test_torque_limit_rows_bound_eq5(ws):
    rows = TorqueLimits(margin=0.9).compute(ws)
    T, t0 = actuated_rows(ws)
    x = random_x(ws, 2)
    tau = T @ x + t0
    lim = 0.9 * ws.robot.effort
    np.testing.assert_allclose(rows.C @ x - rows.d, np.concatenate([tau - lim, -tau - lim]), atol=1e-9)
    # the x that realises torques just inside and just outside the limit of one joint: feasible, then not
    vdot_free = np.linalg.lstsq(T[:, :ws.robot.nv], -t0, rcond=None)[0]  # tau = 0 with zero forces
    x0 = np.concatenate([vdot_free, np.zeros(ws.robot.nx - ws.robot.nv)])
    assert np.all(rows.C @ x0 <= rows.d + 1e-9)
    step = np.linalg.lstsq(T[:, :ws.robot.nv], np.eye(ws.robot.nu)[0], rcond=None)[0]  # d tau = e_0
    for scale, ok in ((0.99, True), (1.01, False)):
        x1 = x0.copy()
        x1[:ws.robot.nv] += scale * lim[0] * step
        assert bool(np.all(rows.C @ x1 <= rows.d + 1e-9)) is ok


@pytest.mark.parametrize("margin", [0.0, -0.5, 1.5])
def test_torque_limits_refuse_a_margin_outside_0_1(margin):
    with pytest.raises(ValueError, match="margin"):
        TorqueLimits(margin=margin)
