"""Cartesian planner: time scaling (eq 1), SE(3) interpolation (eqs 2-3), keypoint trajectories, door key poses."""

from .se3 import interpolate, interpolate_rates
from .timescaling import cubic, quintic
from .trajectory import HoldTrajectory, QueuedTrajectory, Trajectory

__all__ = ["Trajectory", "QueuedTrajectory", "HoldTrajectory", "interpolate", "interpolate_rates", "cubic", "quintic"]
