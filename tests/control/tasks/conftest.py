"""A workspace at a random, valid robot state for the task tests."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import models
from control.description import RobotDescription, Workspace


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return RobotDescription.build()


def random_state(robot: RobotDescription, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio (q, v) with joints inside their ranges."""
    rng = np.random.default_rng(seed)
    q = pin.neutral(robot.model)
    q[:3] = rng.uniform(-0.3, 0.3, 3) + [0, 0, 0.38]
    q[3:7] = pin.Quaternion(pin.rpy.rpyToMatrix(*rng.uniform(-0.3, 0.3, 3))).coeffs()
    span = robot.q_upper - robot.q_lower
    q[7:] = rng.uniform(robot.q_lower + 0.1 * span, robot.q_upper - 0.1 * span)
    v = rng.normal(0, 0.5, robot.nv)
    return q, v


@pytest.fixture(params=[(seed, native) for seed in (0, 1, 2) for native in (True, False)],
                ids=lambda p: f"{p[0]}-{'native' if p[1] else 'reference'}")
def ws(robot, request) -> Workspace:
    """Each task's rows from its compiled kernels and from its numpy reference (control._task_kernels)."""
    seed, native = request.param
    w = Workspace.create(robot)
    w.native = native
    q, v = random_state(robot, seed)
    stance = np.array([True, False, True, True])
    w.update(q, v, stance, 0.0)
    return w
