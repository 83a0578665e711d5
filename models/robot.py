"""The Aliengo quadruped with a ViperX 300 (5 DoF) arm, built in code from :mod:`models.figures`.

One MJCF, generated with ``mujoco.MjSpec``, is the source of both the MuJoCo model and the Pinocchio model
(Pinocchio reads the same XML), so the two agree by construction.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from models import figures as F

LEG_JOINTS = tuple(f"{leg}_{part}_joint" for leg in F.LEGS for part in ("hip", "thigh", "calf"))
ARM_JOINTS = tuple(link.joint for link in F.ARM)
FINGER_JOINTS = ("left_finger", "right_finger")
ROBOT_JOINTS = LEG_JOINTS + ARM_JOINTS + FINGER_JOINTS
FEET = tuple(f"{leg}_foot" for leg in F.LEGS)
NQ = 7 + len(ROBOT_JOINTS)
NV = 6 + len(ROBOT_JOINTS)
NU = len(ROBOT_JOINTS)

STAND_LEG = (0.0, math.pi / 4, -math.pi / 2)  # hip, thigh, calf: feet under the hips
FOLDED_ARM = (0.0, -1.80, 1.55, 0.25, 0.0)  # waist, shoulder, elbow, wrist_angle, wrist_rotate
READY_ARM = (0.0, -0.6, 0.9, -0.3, 0.0)  # forward-facing working posture


@dataclass(frozen=True)
class RobotParams:
    """Parameters of the robot model that are not published figures."""

    name: str = "aliengo"
    arm_mount: tuple[float, float, float] = (0.15, 0.0, F.TRUNK_SIZE[2] / 2)  # arm base from trunk centre
    foot_friction: float = F.FOOT_FRICTION
    finger_open: float = 0.045  # m: the fingers' travel in the standing keyframe (48 mm apart), a choice
    arm_friction: float = F.ARM_FRICTION  # dry friction (N m) of the arm joints, published 0.1

    def __post_init__(self) -> None:
        if len(self.arm_mount) != 3 or not all(math.isfinite(v) for v in self.arm_mount):
            raise ValueError(f"RobotParams.arm_mount must be three finite numbers, got {self.arm_mount!r}")
        if (abs(self.arm_mount[0]) > F.TRUNK_SIZE[0] / 2 or abs(self.arm_mount[1]) > F.TRUNK_SIZE[1] / 2
                or self.arm_mount[2] < F.TRUNK_SIZE[2] / 2 - 1e-9):
            raise ValueError(f"RobotParams.arm_mount {self.arm_mount} is off the trunk's top "
                             f"(|x| <= {F.TRUNK_SIZE[0] / 2}, |y| <= {F.TRUNK_SIZE[1] / 2}, z >= {F.TRUNK_SIZE[2] / 2})")
        if not (math.isfinite(self.arm_friction) and self.arm_friction >= 0):
            raise ValueError(f"RobotParams.arm_friction must be a finite, non-negative torque (N m), "
                             f"got {self.arm_friction!r}")
        if not (math.isfinite(self.foot_friction) and 0 < self.foot_friction <= 3):
            raise ValueError(f"RobotParams.foot_friction must be in (0, 3], got {self.foot_friction!r}")
        if not (F.FINGER.lower <= self.finger_open <= F.FINGER.upper):
            raise ValueError(f"RobotParams.finger_open must be within the finger travel, got {self.finger_open!r}")

    def standing_height(self) -> float:
        """Trunk height of the standing keyframe, feet on the floor under the hips."""
        _, thigh, calf = STAND_LEG
        return F.THIGH_LENGTH * math.cos(thigh) + F.CALF_LENGTH * math.cos(thigh + calf) + F.FOOT_RADIUS


ROBOT_RGBA = (0.85, 0.55, 0.15, 1.0)
DARK_RGBA = (0.15, 0.15, 0.17, 1.0)
ARM_RGBA = (0.12, 0.12, 0.14, 1.0)


def _cylinder_inertia(mass: float, radius: float, length: float, axis: int) -> list[float]:
    """Principal inertia of a solid cylinder (standard formula), long axis along ``axis`` (0 x, 1 y, 2 z)."""
    axial = 0.5 * mass * radius**2
    transverse = mass * (3 * radius**2 + length**2) / 12.0
    out = [transverse] * 3
    out[axis] = axial
    return out


def _geom(body, kind, size, pos=(0, 0, 0), rgba=ROBOT_RGBA, name=None, fromto=None, **kw):
    """Add a collision/visual geom that carries no mass (bodies have explicit inertials)."""
    g = body.add_geom(type=kind, size=list(size) + [0.0] * (3 - len(size)), rgba=list(rgba), **kw)
    if fromto is not None:
        g.fromto = list(fromto)
    else:
        g.pos = list(pos)
    if name:
        g.name = name
    g.contype, g.conaffinity = 1, 0  # robot geoms touch the world, never each other
    g.density = 0.0
    return g


def _inertial(body, mass, com, diag, full=None):
    body.explicitinertial = True
    body.mass = mass
    body.ipos = list(com)
    if full is not None:
        body.fullinertia = list(full)
    else:
        body.inertia = list(diag)


def add_robot(parent, params: RobotParams, spec: mujoco.MjSpec, pos=(0.0, 0.0, 0.0)) -> None:
    """Add the robot (free-floating trunk, legs, arm, gripper) and its torque motors to ``spec``.

    Masses, centres of mass, inertias, joint origins, ranges and limits are the published figures of
    ``models.figures``. The collision shapes are not published (the descriptions carry meshes): their sizes
    below are model assumptions, capsules and cylinders that cover the links of the published lengths, and so
    are the contact settings other than the feet's sliding friction. Where the arm's sources give a mass but no
    centre of mass or inertia, the link's capsule gives them (its centroid, a solid cylinder's inertia).
    """
    G = mujoco.mjtGeom
    trunk = parent.add_body(name="trunk", pos=list(pos))
    trunk.add_freejoint(name="root")
    _inertial(trunk, F.TRUNK_MASS, F.TRUNK_COM, None, full=F.TRUNK_INERTIA)
    _geom(trunk, G.mjGEOM_BOX, [s / 2 for s in F.TRUNK_SIZE], name="trunk")
    trunk.add_site(name="imu", pos=[0, 0, 0])

    for leg in F.LEGS:
        sx, sy = F.LEG_SIGNS[leg]
        hip = trunk.add_body(name=f"{leg}_hip", pos=[sx * F.HIP_ORIGIN[0], sy * F.HIP_ORIGIN[1], 0.0])
        _inertial(hip, F.HIP_MASS, (sx * F.HIP_COM[0], sy * F.HIP_COM[1], F.HIP_COM[2]), F.HIP_INERTIA)
        hip.add_joint(name=f"{leg}_hip_joint", axis=[1, 0, 0], range=[F.HIP.lower, F.HIP.upper])
        # collision shapes (model assumptions, see the docstring): hip motor housing, thigh and calf capsules
        _geom(hip, G.mjGEOM_CYLINDER, [0.046, 0.03], pos=[0, sy * 0.04, 0], rgba=DARK_RGBA,
              quat=[math.sqrt(0.5), math.sqrt(0.5), 0, 0])

        thigh = hip.add_body(name=f"{leg}_thigh", pos=[0.0, sy * F.HIP_OFFSET, 0.0])
        _inertial(thigh, F.THIGH_MASS, (F.THIGH_COM[0], sy * F.THIGH_COM[1], F.THIGH_COM[2]), F.THIGH_INERTIA)
        thigh.add_joint(name=f"{leg}_thigh_joint", axis=[0, 1, 0], range=[F.THIGH.lower, F.THIGH.upper])
        _geom(thigh, G.mjGEOM_CAPSULE, [0.022], fromto=[0, 0, -0.03, 0, 0, -F.THIGH_LENGTH + 0.03])

        calf = thigh.add_body(name=f"{leg}_calf", pos=[0.0, 0.0, -F.THIGH_LENGTH])
        _inertial(calf, F.CALF_MASS, F.CALF_COM, F.CALF_INERTIA)
        calf.add_joint(name=f"{leg}_calf_joint", axis=[0, 1, 0], range=[F.CALF.lower, F.CALF.upper])
        _geom(calf, G.mjGEOM_CAPSULE, [0.013], fromto=[0, 0, -0.02, 0, 0, -F.CALF_LENGTH + 0.04],
              rgba=DARK_RGBA)

        foot = calf.add_body(name=f"{leg}_foot_link", pos=[0.0, 0.0, -F.CALF_LENGTH])
        _inertial(foot, F.FOOT_MASS, (0, 0, 0), [0.4 * F.FOOT_MASS * F.FOOT_RADIUS**2] * 3)  # a solid sphere
        fg = _geom(foot, G.mjGEOM_SPHERE, [F.FOOT_RADIUS], name=f"{leg}_foot", rgba=DARK_RGBA)
        fg.friction = [params.foot_friction, 0.02, 0.001]  # torsional and rolling: model assumptions
        fg.condim = 3
        fg.priority = 1  # the foot's friction is the contact's (MuJoCo would otherwise take the larger of the two)
        foot.add_site(name=f"{leg}_foot", pos=[0, 0, 0])

    # Arm. All link frames are aligned with the arm base at zero joint angles.
    arm_base = trunk.add_body(name="arm_base_link", pos=list(params.arm_mount))
    _inertial(arm_base, F.ARM_BASE_MASS, (0, 0, 0.035), _cylinder_inertia(F.ARM_BASE_MASS, 0.05, 0.07, 2))
    _geom(arm_base, G.mjGEOM_CYLINDER, [0.05, 0.035], pos=[0, 0, 0.035], rgba=ARM_RGBA)
    link_shapes = {  # (radius, fromto in the link's own frame) of each link's capsule; radii: model assumptions
        "shoulder_link": (0.04, (0, 0, 0.0, 0, 0, 0.04)),
        "upper_arm_link": (0.03, (0, 0, 0.0, F.ARM[2].origin[0], 0, F.ARM[2].origin[2])),
        "forearm_link": (0.028, (0.0, 0, 0, F.ARM[3].origin[0], 0, 0)),
        "wrist_link": (0.025, (0.0, 0, 0, F.ARM[4].origin[0], 0, 0)),
        "gripper_link": (0.022, (0.0, 0, 0, F.EE_ARM_OFFSET, 0, 0)),
    }
    parent_body = arm_base
    for link in F.ARM:
        body = parent_body.add_body(name=link.link, pos=list(link.origin))
        radius, fromto = link_shapes[link.link]
        length = float(np.linalg.norm(np.subtract(fromto[3:], fromto[:3])))
        centroid = tuple(0.5 * (a + b) for a, b in zip(fromto[:3], fromto[3:]))
        long_axis = int(np.argmax(np.abs(np.subtract(fromto[3:], fromto[:3]))))
        com = link.com if link.com is not None else centroid  # unpublished: the capsule's centroid
        mass = link.mass
        if link.link == "gripper_link":
            # gripper bar (without the fingers, which are bodies of their own) rigidly on the last link
            mass = link.mass + F.GRIPPER_BAR_MASS
        _inertial(body, mass, com, _cylinder_inertia(mass, radius, max(length, 2 * radius), long_axis))
        j = body.add_joint(name=link.joint, axis=list(link.axis),
                           range=[link.joint_figure.lower, link.joint_figure.upper])
        j.damping = [F.ARM_DAMPING, 0.0, 0.0]
        j.frictionloss = params.arm_friction
        _geom(body, G.mjGEOM_CAPSULE, [radius], fromto=fromto, rgba=ARM_RGBA)
        parent_body = body
    gripper_link = parent_body
    bar_x = F.EE_ARM_OFFSET + 0.01  # the gripper bar and the finger pads below: model assumptions in size
    _geom(gripper_link, G.mjGEOM_BOX, [0.01, 0.065, 0.02], pos=[bar_x, 0, 0], rgba=ARM_RGBA, name="gripper_bar")
    finger_x = F.EE_ARM_OFFSET + F.FINGER_START + F.FINGER_LENGTH / 2
    gripper_link.add_site(name="gripper", pos=[finger_x, 0, 0])
    gripper_link.add_site(name="ee_arm", pos=[F.EE_ARM_OFFSET, 0, 0])
    for side, sign in (("left", 1.0), ("right", -1.0)):
        # the finger joint is the finger's travel from the centre line: its inner pad face sits
        # (q - FINGER.lower) from the centre, so the fingers touch at q = FINGER.lower
        finger = gripper_link.add_body(name=f"{side}_finger_link", pos=[0, 0, 0])
        fm = F.FINGER_MASS
        _inertial(finger, fm, (finger_x, 0.0, 0), [fm * 1e-4] * 3)
        fj = finger.add_joint(name=f"{side}_finger", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, sign, 0],
                              range=[F.FINGER.lower, F.FINGER.upper])
        fj.damping = [0.5, 0.0, 0.0]  # model assumption (N s/m): the published damping is the arm joints' 0.1
        pad = _geom(finger, G.mjGEOM_BOX, [F.FINGER_LENGTH / 2 + F.FINGER_START / 2, 0.006, 0.014],
                    pos=[finger_x - F.FINGER_START / 2, sign * (0.006 - F.FINGER.lower), 0], rgba=DARK_RGBA,
                    name=f"{side}_finger_pad")
        pad.friction = [1.0, 0.02, 0.001]

    for jname in ROBOT_JOINTS:
        fig = joint_figure(jname)
        a = spec.add_actuator(name=jname, target=jname, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.ctrllimited = True
        a.ctrlrange = [-fig.effort, fig.effort]


def joint_figure(joint: str) -> F.JointFigure:
    """The published range and limits of a robot joint by name."""
    if joint in FINGER_JOINTS:
        return F.FINGER
    for link in F.ARM:
        if link.joint == joint:
            return link.joint_figure
    for part, fig in (("hip", F.HIP), ("thigh", F.THIGH), ("calf", F.CALF)):
        if joint.endswith(f"_{part}_joint"):
            return fig
    raise KeyError(f"no joint named {joint!r}")


def effort_limits() -> np.ndarray:
    """Torque (force for fingers) limits of the actuated joints, in actuator order."""
    return np.array([joint_figure(j).effort for j in ROBOT_JOINTS])


def speed_limits() -> np.ndarray:
    """Speed limits of the actuated joints, in actuator order."""
    return np.array([joint_figure(j).speed for j in ROBOT_JOINTS])


def position_limits() -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper position limits of the actuated joints, in actuator order."""
    figs = [joint_figure(j) for j in ROBOT_JOINTS]
    return np.array([f.lower for f in figs]), np.array([f.upper for f in figs])


def standing_qpos(params: RobotParams | None = None, arm=FOLDED_ARM, pose=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """Robot qpos (MuJoCo order, length NQ) of the standing keyframe at (x, y, yaw-free z offset, yaw)."""
    params = params or RobotParams()
    x, y, dz, yaw = pose
    arm = np.asarray(arm, dtype=float)
    lo, hi = position_limits()
    lo, hi = lo[12:17], hi[12:17]
    if arm.shape != (5,) or not np.isfinite(arm).all():
        raise ValueError(f"arm must be the 5 arm joint angles (rad), got shape {arm.shape}")
    if ((arm < lo - 1e-9) | (arm > hi + 1e-9)).any():
        raise ValueError(f"arm angles {arm.round(3).tolist()} are outside the joint ranges "
                         f"[{lo.round(3).tolist()}, {hi.round(3).tolist()}]")
    q = np.zeros(NQ)
    q[:3] = [x, y, params.standing_height() + dz]
    q[3:7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    q[7:19] = np.tile(STAND_LEG, 4)
    q[19:24] = arm
    q[24:26] = params.finger_open
    return q


def robot_spec(params: RobotParams | None = None) -> mujoco.MjSpec:
    """A spec holding only the robot (no floor), for Pinocchio and for inspection."""
    params = params or RobotParams()
    spec = mujoco.MjSpec()
    spec.modelname = params.name
    spec.compiler.degree = False
    add_robot(spec.worldbody, params, spec)
    return spec


def _set_xml_precision(digits: int) -> int:
    """Set the significant digits MuJoCo's XML writer uses (default 6); returns the previous value.

    MuJoCo exposes this only as the exported C symbol ``_mjPRIVATE__set_xml_precision`` (its own tests use
    it for full-precision saves); returns -1 and changes nothing where the library lacks it.
    """
    import ctypes
    import glob

    libs = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
    if not libs:
        return -1
    lib = ctypes.CDLL(libs[0])
    if not hasattr(lib, "_mjPRIVATE__set_xml_precision"):
        return -1
    previous = int(lib._mjPRIVATE__get_xml_precision())
    lib._mjPRIVATE__set_xml_precision(int(digits))
    return previous


@functools.lru_cache(maxsize=8)
def robot_xml(params: RobotParams | None = None) -> str:
    """The robot's generated MJCF text, numbers written with 17 significant digits.

    MuJoCo writes 6 digits by default, which would make the Pinocchio model read from this text differ
    from the MuJoCo model compiled from the spec by ~1e-6 (e.g. the trunk's principal inertia).
    """
    previous = _set_xml_precision(17)
    try:
        return robot_spec(params).to_xml()
    finally:
        if previous > 0:
            _set_xml_precision(previous)


def build_pinocchio(robot: RobotParams | None = None) -> pin.Model:
    """The same robot as a Pinocchio model with a free-flyer base, read from the generated MJCF."""
    xml = robot_xml(robot)
    with tempfile.NamedTemporaryFile("w", suffix=".xml", delete=False) as fh:
        fh.write(xml)
        path = fh.name
    try:
        model = pin.buildModelFromMJCF(path)
    finally:
        os.unlink(path)
    names = list(model.names)[2:]
    if tuple(names) != ROBOT_JOINTS:
        raise RuntimeError(f"Pinocchio joint order {names} differs from the model's {ROBOT_JOINTS}")
    return model


def to_pinocchio(model: mujoco.MjModel | None, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map the robot part of a MuJoCo state to Pinocchio's conventions.

    MuJoCo free joint: qpos = [p, qw qx qy qz], qvel = [v_world, w_body].
    Pinocchio free flyer: q = [p, qx qy qz qw], v = [R^T v_world, w_body].
    """
    qpos = np.asarray(qpos, dtype=float)
    qvel = np.asarray(qvel, dtype=float)
    if model is None:  # the robot comes first in every quadmanip scene
        qa, va = 0, 0
    else:
        jid = model.joint("root").id
        qa, va = model.jnt_qposadr[jid], model.jnt_dofadr[jid]
    qr = qpos[qa:qa + NQ]
    vr = qvel[va:va + NV]
    if qr.shape != (NQ,) or vr.shape != (NV,):
        raise ValueError(f"the robot's state needs {NQ} qpos and {NV} qvel entries from its root joint, got "
                         f"{qr.shape[0]} and {vr.shape[0]}")
    q = qr.copy()
    quat = qr[3:7]
    norm = math.sqrt(quat.dot(quat))  # np.linalg.norm's sum, without its checks
    if not norm > 1e-9:  # also NaN
        raise ValueError(f"the base quaternion {quat.tolist()} is zero or not finite")
    w, x, y, z = (quat / norm).tolist()
    q[3:7] = (x, y, z, w)
    rot = pin.Quaternion(w, x, y, z).toRotationMatrix()
    v = vr.copy()
    v[:3] = rot.T @ vr[:3]
    return q, v


def from_pinocchio_velocity(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Inverse of the velocity map of :func:`to_pinocchio`: Pinocchio v -> MuJoCo qvel of the robot."""
    rot = pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()
    out = np.asarray(v, dtype=float).copy()
    out[:3] = rot @ out[:3]
    return out
