"""The task base class: each task writes rows over x = [vdot; lambda] (see control.description)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from control.description import Workspace

try:  # the compiled twin of the tasks' rows (control/_task_kernels.pyx, built on install)
    from control import _task_kernels as kernels
except ImportError:  # pragma: no cover - an unbuilt checkout runs the reference
    kernels = None

NATIVE_AVAILABLE = kernels is not None
"""Whether the compiled task rows (control._task_kernels) are importable."""


def native(ws: Workspace) -> ModuleType | None:
    """The compiled kernels of the task rows when ``ws.native`` asks for them and they are built, else None:
    a task's ``compute`` then runs its own numpy, the reference that the kernels are tested against."""
    return kernels if ws.native else None


@dataclass
class TaskRows:
    """Equality rows A x = b and/or inequality rows C x <= d of one task for one tick."""

    A: np.ndarray | None = None
    b: np.ndarray | None = None
    C: np.ndarray | None = None
    d: np.ndarray | None = None


class Task(ABC):
    """A task: a name, a weight inside its priority level, and the rows it adds for the current tick."""

    name: str = "task"
    weight: float = 1.0

    @abstractmethod
    def compute(self, ws: Workspace) -> TaskRows:
        """Rows of this task at the state held by ``ws``."""

    def error(self) -> float:
        """The task's last tracking error (task-specific units), 0 for constraints."""
        return 0.0


def split(nx: int, nv: int) -> tuple[slice, slice]:
    """Slices of vdot and lambda in x."""
    return slice(0, nv), slice(nv, nx)
