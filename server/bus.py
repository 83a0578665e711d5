"""The quadmanip bus: key expressions, message schemas, validation and the Zenoh session config.

Every message on the bus is JSON and has exactly one definition here, a ``msgspec.Struct``; the same class
gives validation (:func:`decode`), encoding (:func:`encode`) and the JSON Schema (:func:`schema`) that MCAP
channels carry. Key expressions are functions of the robot name ``r`` (default ``aliengo``):

==================================  ===========  ==========================================
``quadmanip/{r}/state``             publisher    :class:`State`, 100 Hz (10 Hz while paused)
``quadmanip/{r}/plan``              publisher    :class:`Plan`, on change
``quadmanip/{r}/cmd/keypoints``     subscriber   :class:`KeypointsCmd`
``quadmanip/{r}/cmd/gripper``       subscriber   :class:`GripperCmd`
``quadmanip/{r}/cmd/sim``           subscriber   :class:`SimCmd`
``quadmanip/{r}/cmd/estop``         subscriber   :class:`EstopCmd`
``quadmanip/{r}/cmd/controller``    subscriber   :class:`ControllerCmd` (beyond DESIGN's table: gait, integral)
``quadmanip/{r}/events``            publisher    :class:`Event`
``quadmanip/{r}/applied``           publisher    :class:`AppliedCmd` (every command applied or refused)
``quadmanip/{r}/fullstate``         publisher    :class:`FullState`, every 0.1 s of sim time
``quadmanip/{r}/q/status``          queryable    :class:`Status`
``quadmanip/{r}/q/model``           queryable    :class:`ModelDescription`
``quadmanip/{r}/q/plan``            queryable    :class:`Plan` (the active one; empty when none)
``quadmanip/{r}/q/body_spheres``    queryable    :class:`BodySpheres` (the door world's trunk and legs)
``quadmanip/{r}/playback``          publisher    :class:`PlaybackStatus` (``quadmanip play``, 10 Hz)
``quadmanip/{r}/cmd/playback``      subscriber   :class:`PlaybackCmd` (``quadmanip play``)
``quadmanip/{r}/alive/**``          liveliness   ``alive/sim``, ``alive/operator/<id>``, ``alive/mission/<id>``
==================================  ===========  ==========================================

Validation of commands (:func:`parse_command`) turns raw bytes into a typed command or raises
:class:`CommandError` (a ``ValueError``) whose message names the problem: bytes that are not JSON, wrong
types or unknown fields, NaN/inf, zero quaternions (other quaternions are normalised), negative or
non-increasing keypoint times, targets out of the workspace, more than :data:`MAX_KEYPOINTS` keypoints or
more than :data:`MAX_PAYLOAD` bytes.

zenoh-python has no asyncio API; its callbacks run on Zenoh's threads and must neither block nor call Zenoh.
:func:`to_loop` wraps a handler so that each sample is handed to an asyncio loop with
``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
from collections.abc import Sequence
from typing import Annotated, Any, Callable, Literal, TypeVar, Union

import msgspec
import numpy as np

# --------------------------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------------------------

PREFIX = "quadmanip"
DEFAULT_ROBOT = "aliengo"


def _check_robot(r: str) -> str:
    """A robot name must be one non-empty key chunk without wildcards."""
    if not isinstance(r, str) or not r or any(c in r for c in "/*$?#") or r.strip() != r:
        raise ValueError(f"robot name must be a non-empty key chunk without '/', '*', '$', '?', '#': {r!r}")
    return r


def key_state(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/state``: :class:`State` at 100 Hz."""
    return f"{PREFIX}/{_check_robot(r)}/state"


def key_plan(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/plan``: :class:`Plan`, published when the active plan changes."""
    return f"{PREFIX}/{_check_robot(r)}/plan"


def key_cmd(r: str = DEFAULT_ROBOT, what: str = "keypoints") -> str:
    """``quadmanip/{r}/cmd/{what}`` with what in keypoints, gripper, sim, estop, controller."""
    if what not in COMMAND_TYPES:
        raise ValueError(f"unknown command kind {what!r}; expected one of {sorted(COMMAND_TYPES)}")
    return f"{PREFIX}/{_check_robot(r)}/cmd/{what}"


def key_cmd_keypoints(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/cmd/keypoints``: :class:`KeypointsCmd`."""
    return key_cmd(r, "keypoints")


def key_cmd_gripper(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/cmd/gripper``: :class:`GripperCmd`."""
    return key_cmd(r, "gripper")


def key_cmd_sim(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/cmd/sim``: :class:`SimCmd`."""
    return key_cmd(r, "sim")


def key_cmd_estop(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/cmd/estop``: :class:`EstopCmd`."""
    return key_cmd(r, "estop")


def key_cmd_controller(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/cmd/controller``: :class:`ControllerCmd`."""
    return key_cmd(r, "controller")


def key_cmd_all(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/cmd/*``: every command kind (what the sim node subscribes to)."""
    return f"{PREFIX}/{_check_robot(r)}/cmd/*"


def key_events(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/events``: :class:`Event`."""
    return f"{PREFIX}/{_check_robot(r)}/events"


def key_fullstate(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/fullstate``: :class:`FullState` every 0.1 s of sim time (for re-simulation)."""
    return f"{PREFIX}/{_check_robot(r)}/fullstate"


def key_applied(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/applied``: :class:`AppliedCmd` for every command the sim applied or refused."""
    return f"{PREFIX}/{_check_robot(r)}/applied"


def key_playback(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/playback``: :class:`PlaybackStatus`, published by ``quadmanip play``."""
    return f"{PREFIX}/{_check_robot(r)}/playback"


def key_cmd_playback(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/cmd/playback``: :class:`PlaybackCmd`, to a running ``quadmanip play`` (not a sim command:
    :func:`key_cmd` does not know it, :func:`parse_command` refuses it)."""
    return f"{PREFIX}/{_check_robot(r)}/cmd/playback"


def key_q_status(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/q/status``: queryable answering :class:`Status`."""
    return f"{PREFIX}/{_check_robot(r)}/q/status"


def key_q_plan(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/q/plan``: queryable answering the active :class:`Plan` (for late joiners)."""
    return f"{PREFIX}/{_check_robot(r)}/q/plan"


def key_q_body_spheres(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/q/body_spheres``: queryable of the door world answering :class:`BodySpheres` now (a
    mission on the bus asks it for the leaf's clearance to the robot's body)."""
    return f"{PREFIX}/{_check_robot(r)}/q/body_spheres"


def key_q_model(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/q/model``: queryable answering :class:`ModelDescription`."""
    return f"{PREFIX}/{_check_robot(r)}/q/model"


def key_alive(r: str = DEFAULT_ROBOT, role: str = "**", ident: str | None = None) -> str:
    """Liveliness keys: ``quadmanip/{r}/alive/sim``, ``.../alive/operator/<id>``, ``.../alive/mission/<id>``.

    With the default ``role="**"`` this is the wildcard that matches every token of the robot.
    """
    base = f"{PREFIX}/{_check_robot(r)}/alive/{role}"
    if ident is not None:
        _check_robot(ident)
        base += f"/{ident}"
    return base


def alive_name(role: str, ident: str) -> str:
    """A liveliness token's name below ``alive/``, ``role/ident`` (``operator/<id>``, ``mission/<id>``): what a
    ``cmd/keypoints`` ``source`` names and what a sim matches against the tokens that go."""
    return f"{role}/{ident}"


def key_alive_sim(r: str = DEFAULT_ROBOT) -> str:
    """``quadmanip/{r}/alive/sim``: held by the simulation node while it runs."""
    return key_alive(r, "sim")


def key_alive_operator(r: str = DEFAULT_ROBOT, ident: str | None = None) -> str:
    """``quadmanip/{r}/alive/operator/<id>`` (or ``/*`` without id): one token per operator (UI, client)."""
    if ident is None:
        return f"{PREFIX}/{_check_robot(r)}/alive/operator/*"
    return key_alive(r, "operator", ident)


def key_alive_mission(r: str = DEFAULT_ROBOT, ident: str = "mission") -> str:
    """``quadmanip/{r}/alive/mission/<id>``: held by a running mission."""
    return key_alive(r, "mission", ident)


# --------------------------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------------------------

Vec3 = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3, description="[x, y, z] metres, world frame")]
Quat = Annotated[list[float], msgspec.Meta(min_length=4, max_length=4, description="[w, x, y, z]")]
Mode = Literal["decoupled", "screw", "smooth"]
Scaling = Literal["cubic", "quintic"]
Level = Literal["info", "warning", "error"]


class Pose(msgspec.Struct, forbid_unknown_fields=True):
    """A pose in the world frame: ``{"position": [x, y, z], "quaternion": [w, x, y, z]}``."""

    position: Vec3
    quaternion: Quat


class Keypoint(msgspec.Struct, forbid_unknown_fields=True):
    """One key pose ``t`` seconds after the command's start; ``mode``/``scaling`` override the command's
    interpolation for the segment that ends at this keypoint."""

    t: float
    position: Vec3
    quaternion: Quat
    mode: Mode | None = None
    scaling: Scaling | None = None


class KeypointsCmd(msgspec.Struct, forbid_unknown_fields=True):
    """``cmd/keypoints``: set the base and gripper keypoints.

    ``start`` is ``"now"`` or a sim time in seconds; keypoint times count from it. The current pose is the
    implicit keypoint at ``t = 0``, so keypoint times must be positive and strictly increasing. With a later
    ``start`` a running plan goes on until then and the keypoints follow from where it is at the start; a
    body at rest holds its pose until then. An empty
    ``base`` list holds the base's pose in the world; an empty ``gripper`` list holds the gripper's pose
    relative to the base; with a later ``start``, a body whose list is empty and whose plan is running keeps
    that plan (the command queues only what it names). Gripper keypoints are world poses.
    """

    base: list[Keypoint] = []
    gripper: list[Keypoint] = []
    mode: Mode = "decoupled"
    start: Union[Literal["now"], float] = "now"
    scaling: Scaling = "cubic"
    id: str = ""
    # the sender's liveliness name under alive/ ("operator/<id>", "mission/<id>"): the plan holds when that token
    # goes. Empty: when any operator's token goes (hold_on_operator_loss)
    source: str = ""


class GripperCmd(msgspec.Struct, forbid_unknown_fields=True):
    """``cmd/gripper``: ``{"action": "open"|"close"|"width", "width": metres}`` (width only for ``"width"``)."""

    action: Literal["open", "close", "width"]
    width: float | None = None


class SimCmd(msgspec.Struct, forbid_unknown_fields=True):
    """``cmd/sim``: pause, resume, step ``n`` physics steps (while paused), reset, or set the pacing ``speed``."""

    action: Literal["pause", "resume", "step", "reset", "speed"]
    n: int = 1
    speed: float | None = None  # required for "speed"


class ControllerCmd(msgspec.Struct, forbid_unknown_fields=True):
    """``cmd/controller``: controller settings changed while it runs; a field left out (None) keeps its value.

    ``gait``: force a gait (``"auto"``: the scheduler chooses from the base plan); ``square_up``: whether a stop
    ends with the steps that square the feet; ``phase_slip``: whether a trot's late lift-off moves the gait's
    phase (see ``control.gait.GaitScheduler.phase_slip``); ``gripper_integral_limit``: the authority (m/s^2) of
    the gripper position task's integral term, 0..:data:`MAX_INTEGRAL_LIMIT`. A mission sets these as commands, not on
    the controller object, so that a recording holds them and a re-simulation applies them at the same tick.
    """

    gait: Literal["auto", "stand", "crawl", "trot"] | None = None
    square_up: bool | None = None
    phase_slip: bool | None = None
    gripper_integral_limit: float | None = None


class EstopCmd(msgspec.Struct):
    """``cmd/estop``: ``engage`` damps every joint and refuses motion commands until ``clear``.

    Unlike the other commands it takes unknown fields (a sender's ``reason``, say) without refusing them, and
    the simulation engages on a ``cmd/estop`` it cannot read at all: an emergency stop must not fail on form."""

    action: Literal["engage", "clear"]
    source: str = ""


Command = Union[KeypointsCmd, GripperCmd, SimCmd, EstopCmd, ControllerCmd]


class Event(msgspec.Struct):
    """``events``: mission progress, warnings and every refused command with its reason; ``step`` is the
    sim's physics step count when it happened (-1 when not from the sim)."""

    t: float
    level: Level
    what: str
    detail: str = ""
    source: str = "sim"
    step: int = -1


class ControllerStatus(msgspec.Struct):
    """The whole-body controller's last tick: solved or not, per-level costs, relaxed tasks, solve time, and
    ``tau_demand``: the 19 torques it asked for before they were clipped to the limits (equal to the state's
    ``tau`` unless it saturated; empty when the torques are not the controller's, e.g. in damping mode), and
    ``tau_demand_peak`` the largest |torque| it asked of each of the 19 over every control tick since the
    previous state (empty likewise)."""

    ok: bool = True
    solve_ms: float = 0.0
    message: str = ""
    level_costs: list[float] = []
    relaxed: list[str] = []
    tau_demand: list[float] = []
    tau_demand_peak: list[float] = []


class State(msgspec.Struct):
    """``state``: what the sim node publishes at 100 Hz.

    ``mode``: ``"stand"`` (holding, no plan), ``"track"`` (executing a plan), ``"hold"`` (operator lost: holding
    the pose reached), ``"damping"`` (controller failure), ``"estop"``. ``body_poses`` is flat, 7 numbers per
    body in the order of :attr:`ModelDescription.bodies`: ``x y z qw qx qy qz``. ``foot_forces`` are the
    normal contact forces (N) of FL, FR, RL, RR; ``gripper_force`` the magnitude (N) of the contact forces on
    the hand from anything but the robot (with the grasp weld's force in the door world), and
    ``gripper_force_peak`` the largest of those over every physics step since the previous state. ``q``/``v`` are MuJoCo's full qpos/qvel (robot free joint, robot
    joints, door joints); ``tau`` the 19 actuator commands. ``rtf`` is sim seconds per wall second over the
    last ~0.4 s; ``steps`` the physics step count; ``wall_time`` Unix seconds at publication. ``source`` is
    ``"live"`` from a sim node and ``"playback"`` when ``quadmanip play`` republishes a recorded state.
    ``gripper_reference`` is the pose the controller tracks for the gripper now (world frame; None when it
    cannot say). In the door world (``DoorSimulation``): ``grasped`` whether the grasp weld holds the lever, and
    ``body_door_force_peak`` the largest total normal force (N) of robot bodies other than the feet and the hand
    on the door over the control ticks since the previous state.
    """

    t: float
    base: Pose
    gripper: Pose
    door_angle: float
    handle_angle: float
    q: list[float]
    v: list[float]
    mode: str
    paused: bool = False
    estop: bool = False
    gripper_width: float = 0.0
    gripper_force: float = 0.0
    gripper_force_peak: float = 0.0
    foot_forces: list[float] = []
    body_poses: list[float] = []
    base_error: float = 0.0
    gripper_error: float = 0.0
    controller: ControllerStatus = msgspec.field(default_factory=ControllerStatus)
    tau: list[float] = []
    plan_id: int = 0
    plan_progress: float = 0.0
    missed_deadlines: int = 0
    rtf: float = 0.0
    steps: int = 0
    wall_time: float = 0.0
    source: str = "live"
    gripper_reference: Pose | None = None
    grasped: bool = False
    body_door_force_peak: float = 0.0


class Plan(msgspec.Struct):
    """``plan``: the active plan: its keypoints (absolute sim times) and sampled paths for drawing.

    ``base_path``/``gripper_path`` are sampled at ``times`` (absolute sim seconds); ``gripper_in_base`` is true
    when the gripper has no keypoints and holds its pose relative to the base (its path is then empty).
    """

    id: int
    t0: float
    duration: float
    mode: str
    base: list[Keypoint] = []
    gripper: list[Keypoint] = []
    times: list[float] = []
    base_path: list[Pose] = []
    gripper_path: list[Pose] = []
    gripper_in_base: bool = True
    source_id: str = ""


class Status(msgspec.Struct):
    """``q/status``: the node's current status; ``source`` ``"live"`` from a sim node, ``"playback"`` from
    ``quadmanip play``."""

    robot: str
    t: float
    mode: str
    paused: bool
    estop: bool
    speed: float
    fast: bool
    physics_hz: float
    control_hz: float
    state_hz: float
    steps: int = 0
    control_ticks: int = 0
    missed_deadlines: int = 0
    refused_commands: int = 0
    rtf: float = 0.0
    plan_id: int = 0
    operators: list[str] = []
    hold_on_operator_loss: bool = True
    last_error: str = ""
    source: str = "live"


class Geom(msgspec.Struct):
    """One visual geom: MuJoCo type name (``box``, ``sphere``, ``capsule``, ``cylinder``, ``plane``,
    ``ellipsoid``, ``mesh``), MuJoCo ``size``, position and quaternion in its body's frame, and colour."""

    body: str
    name: str
    type: str
    size: list[float]
    pos: list[float]
    quat: list[float]
    rgba: list[float]


class ModelDescription(msgspec.Struct):
    """``q/model``: what a UI needs to draw the scene: bodies (the order of :attr:`State.body_poses`),
    their geoms, joint names (the order of ``State.q`` after the free joint), feet, door parameters."""

    robot: str
    bodies: list[str]
    geoms: list[Geom]
    joints: list[str]
    actuators: list[str]
    nq: int
    nv: int
    nu: int
    feet: list[str] = []
    door: dict[str, float] = {}
    physics_hz: float = 1000.0
    control_hz: float = 500.0
    # what it takes to rebuild this simulation for a re-simulation (server.recorder.simulation_metadata: its
    # class, start, door and robot parameters, rates, controller), so a bus recording verifies like an embedded one
    simulation: dict[str, Any] = {}


STATE_SPEC = "mjSTATE_INTEGRATION"


class BodySpheres(msgspec.Struct):
    """``q/body_spheres``: the robot's trunk and legs as spheres from the door world's link geometry at step
    ``steps`` (``DoorSimulation.body_spheres``: the node's own kinematics of that step): ``points`` flat, 3 per
    sphere, world frame; ``radii`` one per sphere (m)."""

    t: float
    steps: int
    points: list[float]
    radii: list[float]


class FullState(msgspec.Struct):
    """``fullstate``: the full MuJoCo state ``mj_getState(model, data, state, mjSTATE_INTEGRATION)`` at sim time
    ``t`` (time, qpos, qvel, act, warm start, ctrl, applied forces, equality activations, mocap, user data,
    plugin state); the sim node publishes one every 0.1 s of sim time and on start/reset. ``mj_setState`` of
    these numbers, then the same inputs, reproduces the simulation bit for bit."""

    t: float
    state: list[float]
    spec: str = STATE_SPEC
    reason: str = "periodic"  # "periodic" | "initial" | "reset" | "restore"


class AppliedCmd(msgspec.Struct):
    """``applied``: a command as the simulation applied it (or refused it).

    ``kind`` is the ``cmd/{kind}`` it came from; ``cmd`` the JSON of the validated typed command (``null`` for
    bytes that did not decode); ``t`` the sim time of application (before the physics step that starts at
    ``t``; for a ``sim`` reset, the sim time before the reset, which turns the clock back to 0); ``seq`` counts
    commands from 0; ``accepted`` False for a refusal, with ``detail`` saying why;
    ``wall_time`` Unix seconds when it was applied.
    """

    t: float
    kind: str
    cmd: msgspec.Raw
    seq: int = 0
    accepted: bool = True
    detail: str = ""
    wall_time: float = 0.0


class PlaybackCmd(msgspec.Struct, forbid_unknown_fields=True):
    """``cmd/playback``: control a running ``quadmanip play``.

    ``action``: ``pause``, ``resume``, ``seek`` (to sim time ``t``), ``speed`` (``speed`` x real time),
    ``step`` (to the next recorded message), ``takeover`` (stop the playback at sim time ``t``, or now when
    ``t`` is None, and start a live simulation from the recorded state at that time).
    """

    action: Literal["pause", "resume", "seek", "speed", "step", "takeover"]
    t: float | None = None
    speed: float | None = None


class PlaybackStatus(msgspec.Struct):
    """``playback``: published by ``quadmanip play`` at 10 Hz and on every change.

    ``source`` is ``"playback"`` (``"live"`` after a takeover); ``t`` the sim time being shown; ``t_start``,
    ``t_end`` the recording's sim time range (for a timeline slider); ``speed``, ``paused`` the player's state;
    ``finished`` once it reached the end.
    """

    file: str
    t: float
    t_start: float
    t_end: float
    speed: float = 1.0
    paused: bool = False
    source: str = "playback"
    finished: bool = False


MESSAGE_TYPES: dict[str, type] = {
    "state": State, "plan": Plan, "keypoints": KeypointsCmd, "gripper": GripperCmd, "sim": SimCmd,
    "estop": EstopCmd, "controller": ControllerCmd, "events": Event, "status": Status, "model": ModelDescription,
    "fullstate": FullState, "applied": AppliedCmd, "playback": PlaybackStatus, "cmd_playback": PlaybackCmd,
}
COMMAND_TYPES: dict[str, type] = {"keypoints": KeypointsCmd, "gripper": GripperCmd, "sim": SimCmd, "estop": EstopCmd,
                                  "controller": ControllerCmd}

# --------------------------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------------------------

T = TypeVar("T")


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_np_encoder = msgspec.json.Encoder(enc_hook=_enc_hook)


def encode(msg: Any) -> bytes:
    """JSON bytes of a message (numpy arrays and scalars become lists and numbers)."""
    return _np_encoder.encode(msg)


_decoders: dict[type, msgspec.json.Decoder] = {}


def decode(data: bytes | str, type: type[T]) -> T:
    """Decode and validate JSON into ``type`` (raises ``msgspec.ValidationError``/``DecodeError``)."""
    dec = _decoders.get(type)
    if dec is None:
        dec = _decoders[type] = msgspec.json.Decoder(type)
    return dec.decode(data)


def schema(type: type) -> dict:
    """The JSON Schema of a message (what an MCAP channel carries)."""
    return msgspec.json.schema(type)


def pose_from_matrix(X: np.ndarray) -> Pose:
    """4x4 homogeneous matrix -> :class:`Pose` (quaternion [w, x, y, z], w >= 0)."""
    import pinocchio as pin

    X = np.asarray(X, dtype=float)
    x, y, z, w = pin.Quaternion(X[:3, :3]).coeffs().tolist()  # coeffs() is [x, y, z, w]
    quat = [-w, -x, -y, -z] if w < 0 else [w, x, y, z]
    return Pose(position=X[:3, 3].tolist(), quaternion=quat)


def matrix_from_pose(position: list[float], quaternion: list[float]) -> np.ndarray:
    """``position`` and unit quaternion ``[w, x, y, z]`` -> 4x4 homogeneous matrix (R from the quaternion)."""
    import pinocchio as pin

    w, x, y, z = (float(v) for v in quaternion)
    R = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = np.asarray(position, dtype=float)
    return X


# --------------------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------------------

MAX_PAYLOAD = 1_000_000  # bytes
MAX_KEYPOINTS = 1000  # base + gripper
MAX_COORD = 100.0  # m: no position further than this from the origin
BASE_Z_RANGE = (0.2, 0.6)  # m: base (trunk centre) height
BASE_TILT_MAX = math.radians(30.0)  # rad: a base keypoint's roll and pitch together (its z axis off the vertical)
BASE_SPEED_MAX = 1.0  # m/s: the base's mean speed between consecutive keypoints (from its position now, if known)
BASE_TURN_RATE_MAX = 1.5  # rad/s: the base's mean turn between consecutive keypoints (from its orientation now)
# the gripper's mean speed (m/s) and turn rate (rad/s) in the world between consecutive keypoints (from its pose
# now): twice what the door mission's own plan asks (up to 1.2 m/s and 5 rad/s, its wrist joints' pi rad/s
# adding up), far below what made the robot fall (a gripper sent 0.5 m in 1 ms)
GRIPPER_SPEED_MAX = 2.5
GRIPPER_TURN_RATE_MAX = 10.0
GRIPPER_Z_MIN = 0.0  # m: no gripper keypoint below the floor
GRIPPER_REACH = 0.95  # m: the gripper no further than this from the base centre (the ViperX chain from the
# shoulder is about 0.78 m to the gripper site, the shoulder 0.24 m from the trunk centre: 1.0 m at full stretch;
# 0.9 refused the door mission's own hold commands when the trunk lagged its plan by a few cm)
MAX_DURATION = 3600.0  # s: the last keypoint of a command
MIN_KEYPOINT_GAP = 1e-3  # s: keypoints at least one physics step apart (and after the start)
MAX_STEP_N = 1_000_000
SPEED_RANGE = (0.01, 100.0)
# m between the pads: closed .. fully open, 2 x the ViperX finger travel of models.figures (a copy, so that a
# bus client needs no MuJoCo; tests/server/test_bus.py holds it equal to the model's)
WIDTH_RANGE = (0.0, 0.072)
MAX_INTEGRAL_LIMIT = 200.0  # m/s^2: the gripper position integral's authority at most (cmd/controller)


class CommandError(ValueError):
    """A refused command; the message names the problem (it becomes an error event's ``detail``)."""


def _finite(x: float, where: str) -> None:
    if not math.isfinite(x):
        raise CommandError(f"{where} is not finite ({x!r})")


def _normalise_quat(q: list[float], where: str) -> list[float]:
    for i, x in enumerate(q):
        _finite(x, f"{where}[{i}]")
    n = math.sqrt(sum(x * x for x in q))
    if not math.isfinite(n):  # the squares overflowed: hypot scales internally (same norm, other rounding)
        n = math.hypot(*q)
    if n < 1e-9:
        raise CommandError(f"{where} is a zero quaternion {q!r}; expected a unit quaternion [w, x, y, z]")
    return [x / n for x in q]


def _check_keypoints(kps: list[Keypoint], name: str) -> None:
    prev = 0.0
    for i, k in enumerate(kps):
        where = f"{name}[{i}]"
        _finite(k.t, f"{where}.t")
        if k.t < 0:
            raise CommandError(f"{where}.t = {k.t} is negative; keypoint times count from the start and must be > 0")
        if k.t <= prev:
            if i == 0:
                raise CommandError(f"{where}.t = {k.t} must be > 0 (the current pose is the keypoint at t = 0)")
            raise CommandError(f"{where}.t = {k.t} is not after {name}[{i - 1}].t = {prev}; times must increase")
        if k.t - prev < MIN_KEYPOINT_GAP - 1e-9:  # 1e-9: times written as 0.001 * i are 1 ms apart
            after = "the start (the current pose)" if i == 0 else f"{name}[{i - 1}].t = {prev}"
            raise CommandError(f"{where}.t = {k.t} is less than {MIN_KEYPOINT_GAP * 1e3:g} ms after {after}: "
                               "a segment must last at least one physics step")
        if k.t > MAX_DURATION:
            raise CommandError(f"{where}.t = {k.t} s is beyond the longest plan ({MAX_DURATION} s)")
        prev = k.t
        for j, x in enumerate(k.position):
            _finite(x, f"{where}.position[{j}]")
            if abs(x) > MAX_COORD:
                raise CommandError(f"{where}.position[{j}] = {x} m is beyond {MAX_COORD} m: out of the workspace")
        k.quaternion = _normalise_quat(k.quaternion, f"{where}.quaternion")


def _base_positions_at(times: list[float], base: list[Keypoint], current: np.ndarray | None) -> np.ndarray | None:
    """Base positions (len(times), 3) at keypoint times: linear interpolation of the base keypoints (with the
    current base position at t = 0, if known), the first before the start and the last after the end; None
    without any base position. One pass for all times (a command may hold hundreds of keypoints)."""
    ts = ([0.0] if current is not None else []) + [k.t for k in base]
    if not ts:
        return None
    ps = np.array(([list(np.asarray(current, dtype=float))] if current is not None else []) + [k.position for k in base],
                  dtype=float)
    return np.stack([np.interp(times, ts, ps[:, j]) for j in range(3)], axis=1)


def validate_keypoint_structure(cmd: KeypointsCmd, now: float | None = None) -> KeypointsCmd:
    """The part of :func:`validate_keypoints` that needs no robot state (a mission file is checked with it when it
    is read): the number of keypoints, ``start``, times (positive, increasing, at least
    :data:`MIN_KEYPOINT_GAP` apart, within :data:`MAX_DURATION`), finite coordinates within :data:`MAX_COORD`
    and unit quaternions (normalised in place). Raises :class:`CommandError`."""
    n = len(cmd.base) + len(cmd.gripper)
    if n > MAX_KEYPOINTS:
        raise CommandError(f"{n} keypoints is more than the limit of {MAX_KEYPOINTS}")
    if isinstance(cmd.start, float):
        _finite(cmd.start, "start")
        if cmd.start < 0:
            raise CommandError(f"start = {cmd.start} is a negative sim time")
        if now is not None and cmd.start < now - 0.5:
            raise CommandError(f"start = {cmd.start} s is in the past (sim time is {now:.3f} s)")
        if now is not None and cmd.start > now + MAX_DURATION:
            raise CommandError(f"start = {cmd.start} s is more than {MAX_DURATION:g} s ahead (sim time is {now:.3f} s)")
    _check_keypoints(cmd.base, "base")
    _check_keypoints(cmd.gripper, "gripper")
    return cmd


def _turn(q0: Sequence[float], q1: Sequence[float]) -> float:
    """The angle (rad, 0..pi) of the rotation from unit quaternion q0 to q1 ([w, x, y, z]): 2 acos |q0 . q1|."""
    dot = abs(q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3])
    return 2.0 * math.acos(min(1.0, dot))


_Rates = tuple[float, "np.ndarray | None", "Sequence[float] | None"]  # (t, position, quaternion) of the pose before


def _check_rates(body: str, i: int, k: Keypoint, before: _Rates, speed_max: float, turn_max: float,
                 now: tuple[str, str]) -> _Rates:
    """Refuse keypoint ``body[i]`` if its mean speed or turn rate from the pose before (the previous keypoint,
    or the pose now for i = 0, whose parts may be unknown: None) is above ``speed_max`` (m/s) or ``turn_max``
    (rad/s); ``now`` names the pose now in the speed's and the turn's messages. Returns ``k`` as the next
    keypoint's pose before."""
    t0, p0, q0 = before
    p = np.asarray(k.position, dtype=float)
    if p0 is not None:
        speed = float(np.linalg.norm(p - p0)) / (k.t - t0)
        if speed > speed_max:
            where = now[0] if i == 0 else f"{body}[{i - 1}]"
            raise CommandError(f"{body}[{i}] is {speed:.2f} m/s from {where}: faster than the {body}'s "
                               f"{speed_max:g} m/s")
    if q0 is not None:
        rate = _turn(q0, k.quaternion) / (k.t - t0)
        if rate > turn_max:
            where = now[1] if i == 0 else f"{body}[{i - 1}]"
            raise CommandError(f"{body}[{i}] turns at {rate:.2f} rad/s from {where}: faster than the {body}'s "
                               f"{turn_max:g} rad/s")
    return k.t, p, k.quaternion


def validate_keypoints(cmd: KeypointsCmd, base_position: np.ndarray | None = None, now: float | None = None,
                       base_quaternion: Sequence[float] | None = None,
                       gripper_position: np.ndarray | None = None,
                       gripper_quaternion: Sequence[float] | None = None) -> KeypointsCmd:
    """Check a :class:`KeypointsCmd` in place (quaternions normalised) or raise :class:`CommandError`.

    Workspace: every base keypoint's height within :data:`BASE_Z_RANGE`, its tilt within :data:`BASE_TILT_MAX`
    and its mean speed and turn rate from the previous one within :data:`BASE_SPEED_MAX` and
    :data:`BASE_TURN_RATE_MAX`; no gripper keypoint below the floor; every gripper keypoint within
    :data:`GRIPPER_REACH` of the base position at that time (linear interpolation of the base keypoints,
    starting from ``base_position`` when given), and its mean speed and turn rate from the previous one within
    :data:`GRIPPER_SPEED_MAX` and :data:`GRIPPER_TURN_RATE_MAX`; no coordinate beyond :data:`MAX_COORD`.
    The first keypoint's rates are counted from the pose now (``base_position``, ``base_quaternion``,
    ``gripper_position``, ``gripper_quaternion``, each when given; world frame, [w, x, y, z]), unless ``start``
    is a later sim time than ``now``: that plan starts wherever the running one is then.
    ``start``, when a number, must be finite, not before ``now - 0.5`` s and not more than
    :data:`MAX_DURATION` ahead when ``now`` is given.
    """
    validate_keypoint_structure(cmd, now)
    lo, hi = BASE_Z_RANGE
    def pose_now(position: np.ndarray | None, quaternion: Sequence[float] | None) -> _Rates:
        if isinstance(cmd.start, float) and now is not None and cmd.start > now + MIN_KEYPOINT_GAP:
            return 0.0, None, None  # a later start: where the robot will be then is not known
        return (0.0, None if position is None else np.asarray(position, dtype=float),
                None if quaternion is None else list(quaternion))

    before = pose_now(base_position, base_quaternion)
    for i, k in enumerate(cmd.base):
        z = k.position[2]
        if not lo <= z <= hi:
            raise CommandError(f"base[{i}].position z = {z:.3f} m is out of the workspace ({lo}..{hi} m)")
        _, qx, qy, _ = k.quaternion  # normalised above: the body z axis's angle to the vertical
        tilt = math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (qx * qx + qy * qy))))
        if tilt > BASE_TILT_MAX:
            raise CommandError(f"base[{i}] is tilted {math.degrees(tilt):.1f} deg from level: more than "
                               f"{math.degrees(BASE_TILT_MAX):.0f} deg of roll and pitch")
        before = _check_rates("base", i, k, before, BASE_SPEED_MAX, BASE_TURN_RATE_MAX,
                              ("its position now", "its orientation now"))
    bases = _base_positions_at([k.t for k in cmd.gripper], cmd.base, base_position) if cmd.gripper else None
    before = pose_now(gripper_position, gripper_quaternion)
    for i, k in enumerate(cmd.gripper):
        if k.position[2] < GRIPPER_Z_MIN:
            raise CommandError(f"gripper[{i}].position z = {k.position[2]:.3f} m is below the floor")
        before = _check_rates("gripper", i, k, before, GRIPPER_SPEED_MAX, GRIPPER_TURN_RATE_MAX,
                              ("its pose now", "its pose now"))
        if bases is None:
            continue
        d = float(np.linalg.norm(before[1] - bases[i]))
        if d > GRIPPER_REACH:
            raise CommandError(f"gripper[{i}] is {d:.2f} m from the base: out of reach (at most {GRIPPER_REACH} m)")
    return cmd


def validate_gripper(cmd: GripperCmd) -> GripperCmd:
    """``width`` is required for ``action="width"`` (and refused with open/close) and must be finite within
    :data:`WIDTH_RANGE`."""
    if cmd.action == "width":
        if cmd.width is None:
            raise CommandError("gripper action 'width' needs a 'width' in metres")
        _finite(cmd.width, "width")
        lo, hi = WIDTH_RANGE
        if not lo <= cmd.width <= hi:
            raise CommandError(f"gripper width {cmd.width} m is out of range ({lo}..{hi} m)")
    elif cmd.width is not None:
        raise CommandError(f"gripper action {cmd.action!r} takes no width (got {cmd.width}); use action 'width'")
    return cmd


def validate_sim(cmd: SimCmd) -> SimCmd:
    """``n`` in 1..:data:`MAX_STEP_N` for ``step``; ``speed`` finite within :data:`SPEED_RANGE`."""
    if cmd.action == "step" and not 1 <= cmd.n <= MAX_STEP_N:
        raise CommandError(f"step n = {cmd.n} is out of range (1..{MAX_STEP_N})")
    if cmd.speed is not None:
        _finite(cmd.speed, "speed")
    if cmd.action == "speed":
        if cmd.speed is None:
            raise CommandError("sim action 'speed' needs a 'speed' (sim seconds per wall second)")
        lo, hi = SPEED_RANGE
        if not lo <= cmd.speed <= hi:
            raise CommandError(f"speed {cmd.speed} is out of range ({lo}..{hi})")
    return cmd


def validate_controller(cmd: ControllerCmd) -> ControllerCmd:
    """``gripper_integral_limit`` finite within 0..:data:`MAX_INTEGRAL_LIMIT`; at least one field set."""
    if cmd.gait is None and cmd.square_up is None and cmd.phase_slip is None and cmd.gripper_integral_limit is None:
        raise CommandError("controller command sets nothing: give gait, square_up, phase_slip or "
                           "gripper_integral_limit")
    if cmd.gripper_integral_limit is not None:
        _finite(cmd.gripper_integral_limit, "gripper_integral_limit")
        if not 0.0 <= cmd.gripper_integral_limit <= MAX_INTEGRAL_LIMIT:
            raise CommandError(f"gripper_integral_limit {cmd.gripper_integral_limit} is out of range "
                               f"(0..{MAX_INTEGRAL_LIMIT} m/s^2)")
    return cmd


def _refuse_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` of :func:`json.loads` that refuses an object naming a key twice."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise CommandError(f"the key {key!r} appears twice in one object")
        out[key] = value
    return out


def parse_command(kind: str, data: bytes | bytearray | memoryview | str,
                  base_position: np.ndarray | None = None, now: float | None = None,
                  base_quaternion: Sequence[float] | None = None, gripper_position: np.ndarray | None = None,
                  gripper_quaternion: Sequence[float] | None = None) -> Command:
    """Bytes from ``cmd/{kind}`` -> a validated typed command, or :class:`CommandError` naming the problem.

    The bytes must be UTF-8 (JSON's encoding; msgspec alone would pass invalid bytes inside strings it skips,
    such as an unknown field of ``cmd/estop``). An ``estop`` command that names a key twice is refused too
    (JSON parsers keep either value; for an e-stop "engage" then "clear" must not read as a clear). The robot's
    pose now (``base_position``, ``base_quaternion``, ``gripper_position``, ``gripper_quaternion``) goes to
    :func:`validate_keypoints`."""
    typ = COMMAND_TYPES.get(kind)
    if typ is None:
        raise CommandError(f"unknown command kind {kind!r}; expected one of {sorted(COMMAND_TYPES)}")
    if isinstance(data, str):
        data = data.encode("utf-8", errors="surrogatepass")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CommandError(f"{kind} command must be bytes or text, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_PAYLOAD:
        raise CommandError(f"{kind} command of {len(data)} bytes is larger than the limit of {MAX_PAYLOAD} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise CommandError(f"{kind} command is not UTF-8 text: {e}") from None
    if kind == "estop":
        try:
            json.loads(text, object_pairs_hook=_refuse_duplicate_keys)
        except (json.JSONDecodeError, RecursionError):  # not JSON (or nested too deep): msgspec's decode names it
            pass
    try:
        cmd = decode(data, typ)
    except msgspec.ValidationError as e:
        raise CommandError(f"{kind} command has a wrong field: {e}") from None
    except msgspec.DecodeError as e:
        raise CommandError(f"{kind} command is not valid JSON: {e}") from None
    except Exception as e:  # pragma: no cover - defensive: never let decoding raise anything else
        raise CommandError(f"{kind} command could not be decoded: {type(e).__name__}: {e}") from None
    if isinstance(cmd, KeypointsCmd):
        return validate_keypoints(cmd, base_position, now, base_quaternion, gripper_position, gripper_quaternion)
    if isinstance(cmd, GripperCmd):
        return validate_gripper(cmd)
    if isinstance(cmd, SimCmd):
        return validate_sim(cmd)
    if isinstance(cmd, ControllerCmd):
        return validate_controller(cmd)
    return cmd


def command_kind(cmd: Command) -> str:
    """The ``cmd/{kind}`` a typed command is published on."""
    for kind, typ in COMMAND_TYPES.items():
        if isinstance(cmd, typ):
            return kind
    raise ValueError(f"not a command: {type(cmd).__name__}")


# --------------------------------------------------------------------------------------------------------------
# Zenoh session
# --------------------------------------------------------------------------------------------------------------


def free_port(host: str = "127.0.0.1") -> int:
    """An unused TCP port on ``host`` (asked of the OS; a tiny race with other processes remains)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/{host}:{free port}``: a listen endpoint that parallel tests do not share."""
    return f"tcp/{host}:{free_port(host)}"


def _check_endpoint(ep: str) -> str:
    if not isinstance(ep, str) or "/" not in ep or not ep.split("/", 1)[1]:
        raise ValueError(f"not a Zenoh endpoint (expected e.g. tcp/127.0.0.1:7447): {ep!r}")
    return ep


def undeclare_all(handles: Any) -> None:
    """Undeclare Zenoh publishers, subscribers, queryables and tokens, last declared first; one that fails (its
    session closing) does not stop the others. None entries are skipped."""
    for h in reversed(list(handles)):
        if h is None:
            continue
        try:
            h.undeclare()
        except Exception:  # noqa: BLE001 - the session may be closing
            pass


def make_config(listen: list[str] | str | None = None, connect: list[str] | str | None = None,
                config_file: str | None = None, mode: str = "peer") -> "Any":
    """A ``zenoh.Config``: peer mode, multicast scouting off, pinned listen endpoints.

    ``listen`` defaults to one free port on ``tcp/127.0.0.1`` (so parallel tests do not collide);
    ``connect`` endpoints are added as given (a ``zenohd`` router's endpoint works). With ``config_file`` the
    file is loaded first and only endpoints given here override it.
    """
    import json

    import zenoh

    if isinstance(listen, str):
        listen = [listen]
    if isinstance(connect, str):
        connect = [connect]
    if config_file:
        conf = zenoh.Config.from_file(config_file)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if listen is None:
            listen = [free_endpoint()]
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([_check_endpoint(e) for e in listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([_check_endpoint(e) for e in connect]))
    return conf


def open_session(listen: list[str] | str | None = None, connect: list[str] | str | None = None,
                 config_file: str | None = None) -> "Any":
    """``zenoh.open(make_config(...))``; close it (or use it as a context manager) when done."""
    import zenoh

    return zenoh.open(make_config(listen, connect, config_file))


def robot_argument(text: str) -> str:
    """argparse type of ``--robot``: a name that can be one key chunk (see :func:`_check_robot`)."""
    import argparse

    try:
        return _check_robot(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def port_argument(text: str) -> int:
    """argparse type of a TCP port: an integer in 1..65535."""
    import argparse

    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a port must be an integer, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a port must be within 1..65535, got {port}")
    return port


def speed_argument(text: str) -> float:
    """argparse type of a pacing or playback speed (sim seconds per wall second) within :data:`SPEED_RANGE`."""
    import argparse

    try:
        speed = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a speed must be a number, got {text!r}") from None
    try:
        validate_sim(SimCmd(action="speed", speed=speed))  # the range cmd/sim speed has
    except CommandError:
        lo, hi = SPEED_RANGE
        raise argparse.ArgumentTypeError(f"a speed must be within {lo:g}..{hi:g} (x real time), got {text}") from None
    return speed


def seconds_argument(text: str) -> float:
    """argparse type of a duration or timeout: a positive, finite number of seconds."""
    import argparse

    try:
        seconds = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a number of seconds is needed, got {text!r}") from None
    if not (math.isfinite(seconds) and seconds > 0):
        raise argparse.ArgumentTypeError(f"a positive, finite number of seconds is needed, got {text}")
    return seconds


def add_bus_arguments(parser: Any) -> None:
    """Add ``--listen``, ``--connect`` (repeatable), ``--zenoh-config`` and ``--robot`` to an argparse parser."""
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on (repeatable; default: a free port on tcp/127.0.0.1)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config file")
    parser.add_argument("--robot", default=DEFAULT_ROBOT, type=robot_argument,
                        help=f"robot name in the key expressions (default {DEFAULT_ROBOT})")


def session_from_args(args: Any) -> "Any":
    """Open a session from the arguments :func:`add_bus_arguments` defined."""
    return open_session(getattr(args, "listen", None), getattr(args, "connect", None),
                        getattr(args, "zenoh_config", None))


# --------------------------------------------------------------------------------------------------------------
# asyncio bridge
# --------------------------------------------------------------------------------------------------------------


def to_loop(loop: asyncio.AbstractEventLoop, handler: Callable[[str, bytes], Any]) -> Callable[[Any], None]:
    """A Zenoh sample callback that copies ``(key, payload bytes)`` and hands them to ``handler`` on ``loop``.

    It never blocks and never calls Zenoh: it only reads the sample and calls ``loop.call_soon_threadsafe``;
    samples arriving after the loop closed are dropped.
    """

    def callback(sample: Any) -> None:
        try:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            loop.call_soon_threadsafe(handler, key, payload)
        except RuntimeError:  # loop closed
            pass

    return callback


def liveliness_to_loop(loop: asyncio.AbstractEventLoop, handler: Callable[[str, bool], Any]) -> Callable[[Any], None]:
    """A Zenoh liveliness callback handing ``(key, alive)`` to ``handler`` on ``loop`` (``alive`` False on
    a DELETE, i.e. the token's owner left or was lost)."""
    import zenoh

    def callback(sample: Any) -> None:
        try:
            loop.call_soon_threadsafe(handler, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        except RuntimeError:
            pass

    return callback


def query_to_loop(loop: asyncio.AbstractEventLoop, handler: Callable[[Any], Any]) -> Callable[[Any], None]:
    """A queryable callback handing the ``zenoh.Query`` to ``handler`` on ``loop``; the handler replies
    (from the loop's thread) and drops the query."""

    def callback(query: Any) -> None:
        try:
            loop.call_soon_threadsafe(handler, query)
        except RuntimeError:
            pass

    return callback


def query_one(session: Any, key: str, type: type[T], timeout: float = 5.0) -> T:
    """``session.get(key)`` and decode the first reply into ``type``; ``TimeoutError`` when none came.

    Blocking: call it from a plain thread, never from inside a Zenoh callback.
    """
    replies = session.get(key, timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), type)
    raise TimeoutError(f"no reply on {key} within {timeout} s")
