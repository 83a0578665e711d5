"""The spring-loaded door: parameters, geometry, and its MJCF parts.

World layout (shared by every part of quadmanip):
- the robot starts at the world origin facing +x;
- the closed door leaf lies in the plane x = ``DoorParams.distance`` (the robot-side face is at
  ``distance - thickness/2``), centred on y = 0;
- the hinge is on the robot's left (+y), at y = +width/2; the free edge at y = -width/2;
- the door opens away from the robot: ``door_hinge`` has axis +z and a positive angle moves the free edge to +x;
- the lever handle sits on the robot's side, its pivot ``handle_inset`` from the free edge; the lever points
  towards the hinge (+y when closed) and ``door_handle`` turns it down for positive angles (axis -x of the leaf).

The latch is an equality constraint ``door_latch`` (joint ``door_hinge`` held at 0) that
:func:`update_latch` switches every simulation step: it releases once the handle is past ``unlatch_angle``
and engages again when the leaf is back at the frame with the handle up. The closing spring and the handle
spring are MuJoCo joint springs with a shifted reference angle, so that torque = -(preload + stiffness * angle).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from models.arrays import finite_number


RELATCH_MAX = 0.1  # rad: a latch bolt catches the strike plate in the last few degrees of closing

# What the simulated door world is built for, per DoorParams field: (lowest, highest, unit). Real doors and the
# sweep's ranges lie well inside; outside, the model stops making sense or breaks (a 1e300 m leaf overflows the
# planner, a 1e300 N m/rad spring turns the simulation to NaN at its first step, a door 1e6 m away plans a
# walk of 4e6 s, one 0.01 m away starts the robot inside the leaf).
DOOR_RANGES: dict[str, tuple[float, float, str]] = {
    "width": (0.5, 2.0, "m"), "height": (1.5, 3.0, "m"), "thickness": (0.01, 0.15, "m"),
    "mass": (1.0, 200.0, "kg"), "distance": (0.6, 3.0, "m"),
    "hinge_preload": (0.0, 30.0, "N m"), "hinge_stiffness": (0.0, 60.0, "N m/rad"),
    "hinge_damping": (0.0, 30.0, "N m s/rad"),
    "handle_length": (0.05, 0.3, "m"), "handle_height": (0.5, 1.5, "m"), "handle_inset": (0.0, 0.3, "m"),
    "handle_standoff": (0.02, 0.15, "m"), "handle_radius": (0.005, 0.05, "m"),
    "handle_preload": (0.0, 5.0, "N m"), "handle_stiffness": (0.0, 20.0, "N m/rad"),
    "handle_damping": (0.0, 1.0, "N m s/rad"), "handle_max": (0.1, math.pi / 2, "rad"),
}


@dataclass(frozen=True)
class DoorParams:
    """Door parameters. Field names are the keys of a ``--door FILE.toml``.

    The defaults are DESIGN's (width, height, mass, distance, the hinge's and the handle's springs, damping,
    stop and unlatch angle). Each field must lie in its :data:`DOOR_RANGES` entry. The others are model assumptions, since neither DESIGN nor the building codes of
    robot-figures.md give them: a 40 mm leaf; the leaf's stop at 2 rad (115 deg) past closed; the lever 60 mm
    off the leaf, 22 mm thick, with 0.02 N·m·s/rad of damping; the latch catching again within 0.01 rad of
    closed. In ``add_door`` the lever's mass (0.3 kg), its rose and the frame's walls are assumptions too.
    """

    width: float = 0.9
    height: float = 2.0
    thickness: float = 0.04
    mass: float = 25.0
    distance: float = 1.0
    hinge_preload: float = 3.0
    hinge_stiffness: float = 8.0
    hinge_damping: float = 2.0
    hinge_max: float = 2.0
    handle_length: float = 0.12
    handle_height: float = 0.90
    handle_inset: float = 0.07
    handle_standoff: float = 0.06
    handle_radius: float = 0.011
    handle_preload: float = 0.3
    handle_stiffness: float = 1.2
    handle_damping: float = 0.02
    handle_max: float = 1.0
    unlatch_angle: float = 0.6
    relatch_angle: float = 0.01

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ValueError(f"DoorParams.{f.name} must be a number, got {value!r}")
            if not finite_number(value):
                raise ValueError(f"DoorParams.{f.name} must be finite, got {value!r:.40}")
        positive = ("width", "height", "thickness", "mass", "distance", "handle_length", "handle_height",
                    "handle_standoff", "handle_radius", "handle_max", "unlatch_angle", "hinge_max", "relatch_angle")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"DoorParams.{name} must be positive, got {getattr(self, name)!r}")
        non_negative = ("hinge_preload", "hinge_stiffness", "hinge_damping", "handle_inset", "handle_preload",
                        "handle_stiffness", "handle_damping")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"DoorParams.{name} must not be negative, got {getattr(self, name)!r}")
        for name, (lo, hi, unit) in DOOR_RANGES.items():
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"DoorParams.{name} = {value!r} is outside {lo:g}..{hi:g} {unit}, the range the "
                                 f"simulated door world is built for")
        if self.handle_height >= self.height:
            raise ValueError(f"DoorParams.handle_height {self.handle_height} must be below the leaf's height {self.height}")
        if self.handle_inset + self.handle_length >= self.width:
            raise ValueError(f"DoorParams.handle_inset + handle_length must fit on the leaf (width {self.width})")
        if self.unlatch_angle >= self.handle_max:
            raise ValueError(f"DoorParams.unlatch_angle {self.unlatch_angle} must be below handle_max {self.handle_max}")
        if self.hinge_max > math.pi:
            raise ValueError(f"DoorParams.hinge_max {self.hinge_max} must be at most pi")
        for spring in ("hinge", "handle"):  # MuJoCo's spring carries the preload (springref = -preload / stiffness)
            if getattr(self, f"{spring}_preload") > 0 and getattr(self, f"{spring}_stiffness") == 0:
                raise ValueError(f"DoorParams.{spring}_preload needs {spring}_stiffness > 0 (the preload is the "
                                 f"spring's pretension; a constant-torque closer is not modelled)")
        if self.relatch_angle > RELATCH_MAX or self.relatch_angle >= self.hinge_max:
            raise ValueError(f"DoorParams.relatch_angle {self.relatch_angle} rad must be at most {RELATCH_MAX} rad "
                             f"(the latch catches in the last few degrees of closing) and below hinge_max")

    @classmethod
    def from_toml(cls, path: str) -> "DoorParams":
        """Read a door from a TOML file whose keys are this dataclass's field names, at the top level or all in a
        ``[door]`` table (not both: keys beside the table would be ignored, so they are refused)."""
        import tomllib

        with open(path, "rb") as fh:
            try:
                data = tomllib.load(fh)
            except tomllib.TOMLDecodeError as e:
                raise ValueError(f"{path} is not valid TOML: {e}") from None
        if "door" in data and len(data) > 1:
            others = ", ".join(sorted(k for k in data if k != "door"))
            raise ValueError(f"{path}: give the door's fields in its [door] table or at the top level, not both "
                             f"(found {others} beside [door])")
        data = data.get("door", data)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: 'door' must be a table of DoorParams fields, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown door field(s) in {path}: {', '.join(unknown)}")
        return cls(**data)


@dataclass(frozen=True)
class DoorGeometry:
    """What a perception system would report about a door: geometry only, never springs.

    All vectors are in the world frame (metres). ``hinge_point`` is on the hinge axis at floor height.
    """

    hinge_point: np.ndarray  # (3,)
    hinge_axis: np.ndarray  # (3,) unit, +z: positive angles open the door
    closed_normal: np.ndarray  # (3,) unit normal of the closed leaf pointing towards the robot (-x)
    width: float
    thickness: float
    handle_pivot: np.ndarray  # (3,) handle pivot (on its axis) with the door closed
    handle_axis: np.ndarray  # (3,) unit axis of the handle joint with the door closed; positive turns it down
    handle_direction: np.ndarray  # (3,) unit direction from pivot to lever tip with handle up, door closed
    handle_length: float
    handle_radius: float

    def handle_point(self, door_angle: float, handle_angle: float, along: float) -> np.ndarray:
        """World position of the point ``along`` metres out on the lever, for given door and handle angles."""
        rz = pin.exp3(self.hinge_axis * door_angle)
        rh = pin.exp3(self.handle_axis * handle_angle)
        local = (self.handle_pivot - self.hinge_point) + rh @ (self.handle_direction * along)
        return self.hinge_point + rz @ local


def door_geometry(door: DoorParams | None = None) -> DoorGeometry:
    """The door's geometry in the world frame (see the module docstring for the layout)."""
    door = door or DoorParams()
    face_x = door.distance - door.thickness / 2.0
    hinge_y = door.width / 2.0
    return DoorGeometry(
        hinge_point=np.array([door.distance, hinge_y, 0.0]),
        hinge_axis=np.array([0.0, 0.0, 1.0]),
        closed_normal=np.array([-1.0, 0.0, 0.0]),
        width=door.width,
        thickness=door.thickness,
        handle_pivot=np.array([face_x - door.handle_standoff, -door.width / 2.0 + door.handle_inset, door.handle_height]),
        handle_axis=np.array([-1.0, 0.0, 0.0]),
        handle_direction=np.array([0.0, 1.0, 0.0]),
        handle_length=door.handle_length,
        handle_radius=door.handle_radius,
    )


WALL_RGBA = (0.82, 0.8, 0.76, 1.0)
LEAF_RGBA = (0.55, 0.36, 0.2, 1.0)
HANDLE_RGBA = (0.75, 0.75, 0.78, 1.0)
FRAME_GEOMS = ("wall_left", "wall_right", "wall_top")  # the door frame: the walls beside and above the opening
FRAME_WALL_HALF = 1.2  # m: the wall extends this far beyond each side of the opening


def _world_geom(body, kind, size, pos, rgba, name=None, quat=None):
    """A geom that robot geoms collide with (contype 0, conaffinity 1) and that carries no mass."""
    g = body.add_geom(type=kind, size=list(size), pos=list(pos), rgba=list(rgba))
    if name:
        g.name = name
    if quat is not None:
        g.quat = list(quat)
    g.contype, g.conaffinity = 0, 1
    g.density = 0.0
    return g


def frame_boxes(door: DoorParams | None = None) -> tuple[tuple[float, float, float, float], ...]:
    """The floor footprints of the walls beside the opening (``wall_left``, ``wall_right``), world (x_min, x_max,
    y_min, y_max): from ``distance - thickness`` to ``distance + thickness`` along x, from 5 mm beyond the leaf's
    edges out to ``FRAME_WALL_HALF`` m from them along y. The scene is built from these; a planner or a gait can
    keep the feet off them (the door's geometry, as perception would report it)."""
    door = door or DoorParams()
    x0, x1 = door.distance - door.thickness, door.distance + door.thickness
    inner, outer = door.width / 2 + 0.005, door.width / 2 + FRAME_WALL_HALF
    return ((x0, x1, inner, outer), (x0, x1, -outer, -inner))


def add_door(spec, door: DoorParams) -> None:
    """Add the wall with its door frame, the leaf on ``door_hinge``, the lever on ``door_handle`` and the latch.

    Springs: MuJoCo's joint spring is -k (q - q_ref). With q_ref = -preload / k it gives
    -(preload + k q): a closing torque of ``preload`` at the closed position growing by ``stiffness`` per radian.
    The closed leaf rests against the frame (the hinge's lower limit at 0).
    """
    import mujoco

    G = mujoco.mjtGeom
    geo = door_geometry(door)
    world = spec.worldbody
    t = door.thickness
    frame_top = door.height + 0.02
    for name, (_, _, y0, y1) in zip(FRAME_GEOMS, frame_boxes(door)):  # x: distance +- t, as frame_boxes
        _world_geom(world, G.mjGEOM_BOX, [t, (y1 - y0) / 2, (frame_top + 0.3) / 2],
                    [door.distance, (y0 + y1) / 2, (frame_top + 0.3) / 2], WALL_RGBA, name=name)
    _world_geom(world, G.mjGEOM_BOX, [t, door.width / 2 + 0.005, 0.15], [door.distance, 0, frame_top + 0.15],
                WALL_RGBA, name=FRAME_GEOMS[2])

    hinge = geo.hinge_point
    leaf = world.add_body(name="door_leaf", pos=hinge.tolist())
    leaf.explicitinertial = True
    leaf.mass = door.mass
    leaf.ipos = [0.0, -door.width / 2, door.height / 2]
    # a plate (x: thickness t, y: width w, z: height h) about its own centre:
    # Ixx = m(w^2 + h^2)/12, Iyy = m(t^2 + h^2)/12, Izz = m(t^2 + w^2)/12
    leaf.inertia = [door.mass * (door.width**2 + door.height**2) / 12, door.mass * (t**2 + door.height**2) / 12,
                    door.mass * (door.width**2 + t**2) / 12]
    j = leaf.add_joint(name="door_hinge", axis=geo.hinge_axis.tolist(), range=[0.0, door.hinge_max])
    j.damping = [door.hinge_damping, 0.0, 0.0]
    if door.hinge_stiffness > 0:
        j.stiffness = [door.hinge_stiffness, 0.0, 0.0]
        j.springref = -door.hinge_preload / door.hinge_stiffness
    j.armature = 0.0
    _world_geom(leaf, G.mjGEOM_BOX, [t / 2, door.width / 2 - 0.004, door.height / 2 - 0.005],
                [0, -door.width / 2, door.height / 2], LEAF_RGBA, name="door_leaf")
    # handle: rose (fixed) + lever (on door_handle), on the robot's (-x) side
    pivot_local = geo.handle_pivot - hinge
    _world_geom(leaf, G.mjGEOM_CYLINDER, [0.025, door.handle_standoff / 2],
                [pivot_local[0] + door.handle_standoff / 2, pivot_local[1], pivot_local[2]], HANDLE_RGBA,
                name="handle_rose", quat=[np.sqrt(0.5), 0, np.sqrt(0.5), 0])
    lever = leaf.add_body(name="door_handle", pos=pivot_local.tolist())
    lever.explicitinertial = True
    lever.mass = 0.3
    lever.ipos = [0.0, door.handle_length / 2, 0.0]
    lever.inertia = [0.3 * door.handle_length**2 / 12, 1e-5, 0.3 * door.handle_length**2 / 12]
    h = lever.add_joint(name="door_handle", axis=geo.handle_axis.tolist(), range=[0.0, door.handle_max])
    h.damping = [door.handle_damping, 0.0, 0.0]
    if door.handle_stiffness > 0:
        h.stiffness = [door.handle_stiffness, 0.0, 0.0]
        h.springref = -door.handle_preload / door.handle_stiffness
    lg = _world_geom(lever, G.mjGEOM_CAPSULE, [door.handle_radius, door.handle_length / 2],
                     [0, door.handle_length / 2, 0], HANDLE_RGBA, name="handle_lever",
                     quat=[np.sqrt(0.5), -np.sqrt(0.5), 0, 0])
    lg.friction = [1.0, 0.02, 0.001]
    lever.add_site(name="handle_grasp", pos=[0.0, door.handle_length * 0.7, 0.0])
    # the latch: an equality that holds door_hinge at 0, switched by update_latch()
    eq = spec.add_equality(name="door_latch", type=mujoco.mjtEq.mjEQ_JOINT, name1="door_hinge")
    eq.data[:5] = [0.0, 0.0, 0.0, 0.0, 0.0]
    eq.active = True


@dataclass(frozen=True)
class DoorIndex:
    """Where the door lives in a compiled scene: ids, qpos addresses and the latch thresholds, looked up once
    (each name lookup costs microseconds, and the latch is switched every physics step)."""

    latch: int  # equality id of door_latch
    weld: int  # equality id of the grasp weld
    hinge_qpos: int
    handle_qpos: int
    unlatch: float  # rad of the handle (the model's numeric door_unlatch_angle)
    relatch: float  # rad of the leaf (door_relatch_angle)

    @classmethod
    def of(cls, model) -> "DoorIndex":
        """Look the door up in ``model`` (a scene of :func:`models.build_scene`)."""
        return cls(latch=int(model.equality("door_latch").id), weld=int(model.equality(GRASP_WELD).id),
                   hinge_qpos=int(model.jnt_qposadr[model.joint("door_hinge").id]),
                   handle_qpos=int(model.jnt_qposadr[model.joint("door_handle").id]),
                   unlatch=float(model.numeric("door_unlatch_angle").data[0]),
                   relatch=float(model.numeric("door_relatch_angle").data[0]))


def door_angles(model, data, index: DoorIndex | None = None) -> tuple[float, float]:
    """(door_angle, handle_angle) in radians (``index``: :meth:`DoorIndex.of` the model, looked up if None)."""
    index = DoorIndex.of(model) if index is None else index
    return float(data.qpos[index.hinge_qpos]), float(data.qpos[index.handle_qpos])


def latch_engaged(model, data) -> bool:
    """Whether the latch currently holds the leaf closed."""
    return bool(data.eq_active[model.equality("door_latch").id])


def update_latch(model, data, door: DoorParams | None = None, index: DoorIndex | None = None) -> None:
    """Switch the latch: release past ``unlatch_angle`` of the handle, catch again when the leaf is back
    at the frame (door angle below ``relatch_angle``) with the handle up (below ``unlatch_angle``).

    The thresholds are read from the model's numeric fields written by :func:`models.build_scene` (or from
    ``index``, :meth:`DoorIndex.of` the model), so callers need not pass ``door``.
    """
    index = DoorIndex.of(model) if index is None else index
    eq = index.latch
    door_angle, handle_angle = door_angles(model, data, index)
    unlatch = index.unlatch if door is None else door.unlatch_angle
    relatch = index.relatch if door is None else door.relatch_angle
    if data.eq_active[eq]:
        if handle_angle > unlatch:
            data.eq_active[eq] = 0
    elif door_angle < relatch and handle_angle < unlatch:
        data.eq_active[eq] = 1


# ---- the grasp: a weld between the gripper and the lever, engaged only around a closed grasp -----------------
GRASP_WELD = "grasp"
GRASP_AXIS_TOLERANCE = 0.015  # m: gripper site to the lever's axis, for the weld to engage
GRASP_CLOSED_SLACK = 0.004  # m: finger travel beyond the lever's radius that still counts as "closed on it"
# The weld's torquescale: 1 makes it a full weld (position and orientation), the lever held firmly between the
# finger pads. Measured with 0 (a point constraint, orientation free): the lever yawed 25-40 deg between the pads
# while the handle turned, pressed on the palm (gripper_bar, 27-49 N) as the door cracked open and the weld
# slipped at 80 N; with 1 the turn reaches 0.88 rad and the crack-open needs 14-18 N.
GRASP_TORQUE_SCALE = 1.0
# While the weld holds, the lever touches only the finger pads (which squeeze it, and stop there): its
# geom_conaffinity goes from 1 (every robot geom, contype 1) to GRASP_PAD_BIT, a contype bit that only the pads
# carry; :func:`release_grasp` restores it. Measured with all contacts on: the soft weld let the lever sink into
# the palm (gripper_bar) during the walking push, and weld and palm squeezed it between them with up to 50 N each
# (peaks of 90-120 N "gripper force" on doors where the weld alone carried 20-38 N).
LEVER_CONAFFINITY = 1
GRASP_PAD_BIT = 2
GRASP_PADS = ("left_finger_pad", "right_finger_pad")


def add_grasp_weld(spec) -> None:
    """Add the weld equality ``grasp`` between body ``gripper_link`` (body1) and ``door_handle`` (body2),
    inactive. Needs both bodies in ``spec`` (call after the robot and the door are added).

    MuJoCo's weld holds body2's anchor point (eq_data[0:3], body2 frame) on the point eq_data[3:6] of body1's
    frame, and body2's orientation at quat(body1) * eq_data[6:10]; :func:`engage_grasp` writes these.
    """
    import mujoco

    eq = spec.add_equality(name=GRASP_WELD, type=mujoco.mjtEq.mjEQ_WELD, name1="gripper_link", name2="door_handle")
    eq.objtype = mujoco.mjtObj.mjOBJ_BODY
    eq.active = False
    # time constant 0.01 s, critically damped. Measured with MuJoCo's default 0.02 s: the touchdown spikes in the
    # weld while pushing drop (60-73 N -> 21-28 N on sweep doors 8, 28 of seed 1), but the softer grasp lets the
    # lever lag, and the seed-1 sweep went from 31 to 28 of 40 doors. Re-measured with the walk-through's phase
    # slip and the narrow doorway's stance at 0.014 s: seed 1 35 -> 33, seed 2 33 -> 37 of 40 (70 of 80
    # against 68: small changes flip single doors either way), so 0.01 stays
    eq.solref = [0.01, 1.0]
    for name in GRASP_PADS:  # the pads also carry the bit the welded lever keeps (see GRASP_PAD_BIT)
        g = spec.geom(name)
        g.contype = int(g.contype) | GRASP_PAD_BIT


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point p to the segment [a, b]: |p - (a + clip(((p-a).(b-a))/|b-a|^2, 0, 1) (b-a))|."""
    ab = b - a
    s = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))


def grasp_check(model, data) -> dict:
    """Whether the closed fingers are around the lever, and why not.

    Returns {"ok", "axis_distance" (m, gripper site to the lever's axis segment), "pad_contacts" (how many of the
    two finger pads touch ``handle_lever``), "fingers_closed" (both finger joints within
    ``GRASP_CLOSED_SLACK`` of the lever's radius), "reason"}. ok = axis_distance <= GRASP_AXIS_TOLERANCE and
    (both pads touch the lever or both fingers are closed on its radius).
    """
    from models import figures as F

    lever = model.geom("handle_lever")
    lever_id = lever.id
    half = float(model.geom_size[lever_id][1])
    centre = data.geom_xpos[lever_id]
    axis = data.geom_xmat[lever_id].reshape(3, 3)[:, 2]  # a capsule's axis is its local z
    site = data.site_xpos[model.site("gripper").id]
    dist = segment_distance(site, centre - half * axis, centre + half * axis)
    pads = {model.geom("left_finger_pad").id, model.geom("right_finger_pad").id}
    touching = set()
    for i in range(data.ncon):
        c = data.contact[i]
        if c.geom1 == lever_id and c.geom2 in pads:
            touching.add(int(c.geom2))
        elif c.geom2 == lever_id and c.geom1 in pads:
            touching.add(int(c.geom1))
    radius = float(model.geom_size[lever_id][0])
    fq = [float(data.qpos[model.jnt_qposadr[model.joint(j).id]]) for j in ("left_finger", "right_finger")]
    closed = all(q - F.FINGER.lower <= radius + GRASP_CLOSED_SLACK for q in fq)
    near = dist <= GRASP_AXIS_TOLERANCE
    ok = near and (len(touching) == 2 or closed)
    reason = "" if ok else ("gripper site %.1f mm from the lever axis (max %.0f)" % (dist * 1e3, GRASP_AXIS_TOLERANCE * 1e3)
                            if not near else f"fingers not closed on the lever ({len(touching)} pad contacts, "
                            f"finger travel {fq[0]:.4f}/{fq[1]:.4f} m)")
    return {"ok": ok, "axis_distance": dist, "pad_contacts": len(touching), "fingers_closed": closed, "reason": reason}


def grasp_engaged(model, data) -> bool:
    """Whether the ``grasp`` weld is active."""
    return bool(data.eq_active[model.equality(GRASP_WELD).id])


def engage_grasp(model, data) -> bool:
    """Engage the ``grasp`` weld at the current relative pose, only if :func:`grasp_check` passes.

    With the gripper site at p_s (body1 = gripper_link at (p1, R1, q1), body2 = door_handle at (p2, R2, q2)):
    eq_data anchor = R2^T (p_s - p2) (the grasp point on the lever), relpose position = R1^T (p_s - p1) (the
    same point in the hand), relpose quaternion = q1^-1 q2, torquescale ``GRASP_TORQUE_SCALE``. So the weld's
    residual is zero when engaged. While engaged the lever touches only the finger pads (``GRASP_PAD_BIT``).
    Returns whether it is engaged.
    """
    import mujoco

    eq = model.equality(GRASP_WELD).id
    if data.eq_active[eq]:
        return True
    if not grasp_check(model, data)["ok"]:
        return False
    b1, b2 = model.eq_obj1id[eq], model.eq_obj2id[eq]
    p1, p2 = data.xpos[b1], data.xpos[b2]
    R1, R2 = data.xmat[b1].reshape(3, 3), data.xmat[b2].reshape(3, 3)
    site = data.site_xpos[model.site("gripper").id]
    q1inv = np.zeros(4)
    mujoco.mju_negQuat(q1inv, data.xquat[b1])
    rel = np.zeros(4)
    mujoco.mju_mulQuat(rel, q1inv, data.xquat[b2])
    model.eq_data[eq, 0:3] = R2.T @ (site - p2)  # the grasp point on the lever
    model.eq_data[eq, 3:6] = R1.T @ (site - p1)  # the same point in the hand
    model.eq_data[eq, 6:10] = rel
    model.eq_data[eq, 10] = GRASP_TORQUE_SCALE
    data.eq_active[eq] = 1
    sync_lever_contacts(model, data)
    return True


def release_grasp(model, data) -> None:
    """Deactivate the ``grasp`` weld and give the lever back its contacts with every robot geom."""
    data.eq_active[model.equality(GRASP_WELD).id] = 0
    sync_lever_contacts(model, data)


def sync_lever_contacts(model, data) -> None:
    """The lever's contacts for the weld's activation: only the finger pads while welded (``GRASP_PAD_BIT``),
    every robot geom otherwise (``LEVER_CONAFFINITY``). Call after restoring a state that sets eq_active."""
    welded = bool(data.eq_active[model.equality(GRASP_WELD).id])
    model.geom_conaffinity[model.geom("handle_lever").id] = GRASP_PAD_BIT if welded else LEVER_CONAFFINITY


def weld_force(model, data, index: DoorIndex | None = None) -> float:
    """|f| (N) of the ``grasp`` weld's translational constraint force: the first three of its equality rows
    in data.efc_force (0 when the weld is off)."""
    start, stop = weld_row_range(model, data, index)
    if start == stop:
        return 0.0
    f = data.efc_force[start:start + 3]
    return math.sqrt(f.dot(f))  # np.linalg.norm's sum, without its checks (this runs every physics step)


def weld_rows(model, data, index: DoorIndex | None = None) -> np.ndarray:
    """Indices of the ``grasp`` weld's rows in data.efc_* (empty when the weld is off): 3 force, 3 torque."""
    return np.arange(*weld_row_range(model, data, index))


def weld_row_range(model, data, index: DoorIndex | None = None) -> tuple[int, int]:
    """(start, stop) of the ``grasp`` weld's rows in data.efc_* (start == stop when the weld is off).

    MuJoCo puts the equality rows first (data.ne of them, then friction, limit and contact rows), each active
    constraint's rows together: the weld's are the run of its id among a dozen ids, found in a Python list
    (cheaper than numpy masks over every row; this runs every physics step while grasped)."""
    eq = model.equality(GRASP_WELD).id if index is None else index.weld
    if not data.eq_active[eq] or not data.nefc:
        return 0, 0
    ids = data.efc_id[:data.ne].tolist()
    try:
        start = ids.index(eq)
    except ValueError:  # active, but not in these rows yet (engaged since the last step)
        return 0, 0
    return start, start + ids.count(eq)


def grasp_force(model, data) -> float:
    """Gripper force (N): |f| of the weld's translational constraint rows (data.efc_force of the equality
    rows of ``grasp``, the first three are the force) plus the |force| of every contact between a finger pad
    and the lever."""
    import mujoco

    total = weld_force(model, data)
    lever = model.geom("handle_lever").id
    pads = {model.geom("left_finger_pad").id, model.geom("right_finger_pad").id}
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        if (c.geom1 == lever and c.geom2 in pads) or (c.geom2 == lever and c.geom1 in pads):
            mujoco.mj_contactForce(model, data, i, f6)
            total += float(np.linalg.norm(f6[:3]))
    return total
