"""control/tasks/contact.py: stance feet held still, swing feet without force."""

from __future__ import annotations

import numpy as np
import pytest

from control.tasks import StanceContact
from tests.control.tasks.helpers import classical_acceleration, split


def test_stance_contact_zeroes_foot_acceleration_and_swing_force(ws):
    rows = StanceContact(kd=0.0).compute(ws)
    # a vdot satisfying the rows gives zero classical foot acceleration: checked with Pinocchio's own forward pass
    x = np.linalg.lstsq(rows.A, rows.b, rcond=None)[0]
    vdot, f = split(ws, x)
    for i, fid in enumerate(ws.robot.foot_frames):
        if ws.stance[i]:
            np.testing.assert_allclose(classical_acceleration(ws, fid, vdot)[:3], 0.0, atol=1e-7)
        else:
            np.testing.assert_allclose(f[i], 0.0, atol=1e-9)
    assert not ws.stance.all()  # the fixture has a swing foot: both branches were checked


def test_stance_contact_damping_decelerates_the_foot(ws):
    rows = StanceContact(kd=20.0).compute(ws)
    x = np.linalg.lstsq(rows.A, rows.b, rcond=None)[0]
    vdot, _ = split(ws, x)
    i = 0  # FL is in stance in the fixture
    acc = ws.foot_jacobians[i] @ vdot + ws.foot_drift[i]
    np.testing.assert_allclose(acc, -20.0 * ws.foot_velocities[i], atol=1e-7)


@pytest.mark.parametrize("kd", [-1.0, float("nan"), float("inf")])
def test_stance_contact_refuses_damping_that_is_negative_or_not_finite(kd):
    with pytest.raises(ValueError, match="contact damping"):
        StanceContact(kd=kd)
