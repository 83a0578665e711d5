"""A workspace at a random, valid robot state for the task tests."""

from __future__ import annotations

import numpy as np
import pytest

from control.description import Workspace
from tests.control.tasks.helpers import random_state


@pytest.fixture(params=[(seed, native) for seed in (0, 1, 2) for native in (True, False)],
                ids=lambda p: f"{p[0]}-{'native' if p[1] else 'reference'}")
def ws(robot, request) -> Workspace:
    """Each task's rows from its compiled kernels and from its numpy reference (control._task_kernels); FR swings."""
    seed, native = request.param
    w = Workspace.create(robot)
    w.native = native
    q, v = random_state(robot, seed)
    stance = np.array([True, False, True, True])
    w.update(q, v, stance, 0.0)
    return w
