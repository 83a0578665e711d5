"""Whole-body control tasks, one per file, each adding rows over x = [vdot; lambda]."""

from control.tasks.base import Task, TaskRows
from control.tasks.contact import StanceContact
from control.tasks.floating_base import FloatingBaseDynamics
from control.tasks.force_regularization import ForceRegularization
from control.tasks.frame_pose import FramePose, pose_error
from control.tasks.friction_cone import FrictionCone
from control.tasks.joint_limits import JointLimits
from control.tasks.posture import Posture
from control.tasks.swing_foot import SwingFoot
from control.tasks.torque_limits import TorqueLimits, actuated_rows

__all__ = ["FloatingBaseDynamics", "ForceRegularization", "FramePose", "FrictionCone", "JointLimits", "Posture",
           "StanceContact", "SwingFoot", "Task", "TaskRows", "TorqueLimits", "actuated_rows", "pose_error"]
