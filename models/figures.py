"""Published figures of the Unitree Aliengo and the Trossen ViperX 300 (5 DoF).

One parameter table, the single source of the generated MJCF (and so of both MuJoCo and Pinocchio).
Values are copied from ../shared/robot-figures.md (unitree_ros aliengo_description; Interbotix vx300.urdf.xacro).
Units: metres, kilograms, kg m^2, radians, N m (N for the fingers), rad/s (m/s for the fingers).
Where the sources give no inertia (the arm links), it is derived from the link's collision shape and mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

DEG = math.pi / 180.0

# ---- Aliengo -------------------------------------------------------------------------------------------
TRUNK_SIZE = (0.647, 0.150, 0.112)  # full box length, width, height
TRUNK_MASS = 11.041
TRUNK_COM = (0.008465, 0.004045, -0.000763)
# ixx iyy izz ixy ixz iyz
TRUNK_INERTIA = (0.050874, 0.64036, 0.65655, -0.000451628, 0.000487603, 0.000048356)

HIP_ORIGIN = (0.2407, 0.051, 0.0)  # front-left; mirror y for right legs, x for hind legs
HIP_OFFSET = 0.083
THIGH_LENGTH = 0.25
CALF_LENGTH = 0.25
FOOT_RADIUS = 0.0265
FOOT_MASS = 0.06

HIP_MASS = 1.993
HIP_COM = (-0.022191, 0.015144, -0.000015)  # front-left
HIP_INERTIA = (0.002903894, 0.004907517, 0.005586944)
THIGH_MASS = 0.639
THIGH_COM = (-0.005607, -0.003877, -0.048199)  # left; mirror y for right
THIGH_INERTIA = (0.005666803, 0.005847229, 0.000369811)
CALF_MASS = 0.207
CALF_COM = (0.002781, 0.000063, -0.142518)
CALF_INERTIA = (0.006341369, 0.006355157, 0.000039188)


@dataclass(frozen=True)
class JointFigure:
    """Range, torque (or force) limit and speed limit of one joint."""

    lower: float
    upper: float
    effort: float
    speed: float


HIP = JointFigure(-70 * DEG, 70 * DEG, 35.278, 20.0)
THIGH = JointFigure(-120 * DEG, 240 * DEG, 35.278, 20.0)
CALF = JointFigure(-159 * DEG, -37 * DEG, 44.4, 15.89)

LEGS = ("FL", "FR", "RL", "RR")
LEG_SIGNS = {"FL": (1, 1), "FR": (1, -1), "RL": (-1, 1), "RR": (-1, -1)}  # (x sign, y sign)

# ---- ViperX 300, 5 DoF --------------------------------------------------------------------------------
ARM_BASE_MASS = 0.969034
ARM_SPEED = math.pi


@dataclass(frozen=True)
class ArmLink:
    """One arm joint and the link it moves."""

    joint: str
    axis: tuple[float, float, float]
    origin: tuple[float, float, float]  # from the parent link frame
    joint_figure: JointFigure
    link: str
    mass: float
    com: tuple[float, float, float] | None  # published COM, None where the source gives none


ARM = (
    ArmLink("waist", (0, 0, 1), (0, 0, 0.079), JointFigure(-180 * DEG, 180 * DEG, 10.0, ARM_SPEED),
            "shoulder_link", 0.798614, None),
    ArmLink("shoulder", (0, 1, 0), (0, 0, 0.04805), JointFigure(-106 * DEG, 72 * DEG, 20.0, ARM_SPEED),
            "upper_arm_link", 0.792592, (0.0207, 0.0, 0.2265)),
    ArmLink("elbow", (0, 1, 0), (0.05955, 0, 0.3), JointFigure(-101 * DEG, 92 * DEG, 15.0, ARM_SPEED),
            "forearm_link", 0.544659, (0.1813, 0.0, 0.0)),
    ArmLink("wrist_angle", (0, 1, 0), (0.3, 0, 0), JointFigure(-107 * DEG, 128 * DEG, 5.0, ARM_SPEED),
            "wrist_link", 0.115395, None),
    ArmLink("wrist_rotate", (1, 0, 0), (0.069744, 0, 0), JointFigure(-180 * DEG, 180 * DEG, 1.0, ARM_SPEED),
            "gripper_link", 0.097666, None),
)
EE_ARM_OFFSET = 0.042825  # ee_arm from wrist_rotate frame, along x
FINGER_START = 0.026  # fingers start this far beyond ee_arm
FINGER_LENGTH = 0.04  # model assumption (robot-figures.md gives no finger length)
GRIPPER_BAR_MASS = 0.150986
FINGER_MASS = 0.034
# finger travel (m) from the centre line and force (N) as published; the speed (m/s) is a model assumption
FINGER = JointFigure(0.021, 0.057, 5.0, 0.2)
ARM_DAMPING = 0.1
ARM_FRICTION = 0.1

# ---- envelopes for planning (model assumptions, rounded from the figures above) --------------------------
ARM_REACH = 0.75  # m: shoulder to gripper at full stretch (upper arm, forearm, wrist and gripper, rounded)
FOOTPRINT = (0.65, 0.30)  # m: trunk and legs standing, length x width, centred on the trunk centre

# ---- contact ------------------------------------------------------------------------------------------
# Sliding friction of the feet on the floor (and on anything else they touch: the foot geoms have contact
# priority, so their friction is the contact's). A model assumption: robot-figures.md gives none; every
# result in the README was measured with 1.0. The controller assumes far less (CONTROLLER_FRICTION).
FOOT_FRICTION = 1.0
CONTROLLER_FRICTION = 0.5  # mu used inside the QP (public Aliengo WBCs use 0.3-0.7)
