"""Fixtures shared by the controller's tests."""

from __future__ import annotations

import pytest

from control.description import RobotDescription


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    """The controller's description of the default robot."""
    return RobotDescription.build()
