"""The simulation node: a deterministic core (:class:`Simulation`) and its Zenoh wrapper (:class:`SimNode`).

:class:`Simulation` owns the MuJoCo model and data, the whole-body controller and the active plan. Time is sim
time only: :meth:`Simulation.step` advances one physics step of ``1/physics_hz`` s (1 kHz) and runs the
controller every ``control_every`` steps (2, i.e. 500 Hz) *before* that step, holding its torques in between
(zero-order hold). Commands are applied with :meth:`Simulation.apply` at the current step; with the same start
state and the same commands at the same steps, two runs are bit-identical.

:class:`SimNode` runs a :class:`Simulation` in an asyncio loop, paced to wall time (sim time = speed x wall
time) or as fast as it can (``fast``); it publishes ``state`` at 100 Hz, ``plan`` on change and ``events``,
subscribes to ``cmd/*``, answers ``q/status`` and ``q/model`` and holds the liveliness token ``alive/sim``.
Zenoh callbacks only hand bytes to the loop (:func:`server.bus.to_loop`); all work happens on the loop.

Safety:
- e-stop: damping torques ``tau = -kd * qdot`` from the control tick the command is applied at; motion
  commands (keypoints, gripper) are refused until ``clear``.
- controller failure (an exception, a non-finite torque, or ``status.ok`` false for ``max_failed_ticks``
  ticks in a row): damping mode and an error event; cleared by ``estop clear`` or ``sim reset``.
- operator lost (a token under ``alive/operator/*`` disappears) while a plan executes: hold the reference
  pose reached (``hold_on_operator_loss``, default on).
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import copy
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import msgspec
import mujoco
import numpy as np

import models
from planner.se3 import level_pose
from planner.trajectory import HoldTrajectory
from server import bus

log = logging.getLogger("quadmanip.sim")

_FINGER = models.figures.FINGER  # finger travel from the centre line (lower, upper)
GRIPPER_OPEN_WIDTH = 2.0 * (_FINGER.upper - _FINGER.lower)  # m: the finger pads' opening, fully open
GRIPPER_CLOSED_WIDTH = 0.0  # m: close until the fingers stop (on the object or at their lower end)
FULLSTATE_PERIOD = 0.1  # s of sim time between two published full states
FOOT_CONTACT_N = 1.0  # N: a foot with more normal force than this touches the ground
DAMPING_KD = 2.0  # N m s/rad of the damping mode on every robot joint


def _is_reset(cmd: Any) -> bool:
    """A ``sim`` command whose action is ``reset``."""
    return isinstance(cmd, bus.SimCmd) and cmd.action == "reset"


def _mat_to_quat(R: np.ndarray) -> list[float]:
    """Rotation matrix -> unit quaternion [w, x, y, z] with w >= 0 (MuJoCo's mju_mat2Quat)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    out = q.tolist()
    return [-x for x in out] if out[0] < 0 else out


def _pose(pos: np.ndarray, R: np.ndarray) -> bus.Pose:
    return bus.Pose(position=np.asarray(pos, dtype=float).tolist(), quaternion=_mat_to_quat(R))


def _homogeneous(pos: np.ndarray, R: np.ndarray) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = np.asarray(R, dtype=float).reshape(3, 3)
    X[:3, 3] = pos
    return X


MAX_QUEUED = 32  # keypoint commands with a later start queued behind a running plan, at most


class JointHoldController:
    """A joint-space PD hold, ``tau = kp (q_ref - q) - kd qdot`` on the 19 robot joints, with ``q_ref`` the
    posture at :meth:`reset`. It ignores Cartesian targets. For tests of the runtime and as a diagnostic
    stand-in; the node's default is :class:`control.wbc.WholeBodyController`.
    """

    def __init__(self, robot: Any = None, kp: float = 200.0, kd: float = 8.0) -> None:
        self.kp, self.kd = kp, kd
        self.q_ref = np.zeros(models.NU)
        self.width = GRIPPER_OPEN_WIDTH
        self.targets: tuple = (None, None, True)

    def reset(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Hold the posture of ``qpos`` (its robot joints)."""
        self.q_ref = np.array(qpos[7:7 + models.NU], dtype=float)

    def set_targets(self, base: Any, gripper: Any, gripper_in_base: bool) -> None:
        """Remember the targets (not tracked by this controller)."""
        self.targets = (base, gripper, gripper_in_base)

    def set_gripper(self, width: float) -> None:
        """Finger reference = lower end of the travel + width / 2 each."""
        self.width = width

    def compute(self, t: float, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, Any]:
        """PD torques and a status with ``ok=True``."""
        q = qpos[7:7 + models.NU]
        v = qvel[6:6 + models.NU]
        ref = self.q_ref.copy()
        ref[-2:] = np.clip(_FINGER.lower + self.width / 2.0, _FINGER.lower, _FINGER.upper)
        tau = self.kp * (ref - q) - self.kd * v
        return tau, _SimpleStatus()


class _PeakWindow:
    """The largest value added since the previous state (``combine``: ``max`` for numbers, ``np.maximum`` per
    element for arrays); None when nothing was added. A state at a new step count closes the open window, and
    every state of that step (a recorder's and a mission's) reports the closed one."""

    __slots__ = ("combine", "open", "closed", "steps")

    def __init__(self, combine: Any) -> None:
        self.combine = combine
        self.clear()

    def clear(self) -> None:
        """Forget both windows."""
        self.open = self.closed = None
        self.steps = 0

    def add(self, value: Any) -> None:
        """One more value (a physics step's, a control tick's) into the open window."""
        self.open = value if self.open is None else self.combine(self.open, value)

    def close(self, steps: int) -> Any:
        """The window a state at step count ``steps`` reports (closing the open one at a new step count)."""
        if steps != self.steps:
            self.closed, self.open, self.steps = self.open, None, steps
        return self.closed


@dataclass
class _SimpleStatus:
    ok: bool = True
    level_costs: tuple = ()
    relaxed: tuple = ()
    solve_ms: float = 0.0
    message: str = ""
    base_error: float = 0.0
    gripper_error: float = 0.0


class Simulation:
    """The deterministic core: MuJoCo world + whole-body controller + planner, on sim time only.

    Public API: :attr:`t`, :attr:`steps`, :attr:`control_ticks`, :attr:`mode`, :attr:`estop`,
    :meth:`apply`, :meth:`submit` (bytes -> parse -> apply, refusals become error events), :meth:`step`,
    :meth:`state`, :meth:`plan_message`, :meth:`describe`, :meth:`status`, :meth:`reset`,
    :meth:`get_full_state`/:meth:`set_full_state`, :meth:`pop_events`/:meth:`pop_applied` and
    :meth:`add_listener` (events and applied commands as they happen).

    :meth:`reset` behaves exactly like a new Simulation: the physics goes back to the standing keyframe and
    the controller is rebuilt from a pristine copy of the one given (taken before its first use), so no
    integrator, hot start, gait phase or hold survives; only counters (plan ids, refusals, missed deadlines,
    resets) and the e-stop carry over.

    Modes: ``stand`` (no plan: hold the pose of the last reset/plan end), ``track``, ``hold`` (operator lost),
    ``damping`` (controller failure), ``estop``. Base keypoints are world poses; gripper keypoints are world
    poses; an empty gripper list holds the gripper's pose relative to the base.
    """

    def __init__(self, door: models.DoorParams | None = None, robot: models.RobotParams | None = None, *,
                 controller: Any = None, physics_hz: float = 1000.0, control_every: int = 2,
                 robot_name: str | None = None, max_failed_ticks: int = 3,
                 hold_on_operator_loss: bool = True, model: mujoco.MjModel | None = None) -> None:
        self.door = door or models.DoorParams()
        self.robot = robot or models.RobotParams()
        self.robot_name = robot_name or self.robot.name
        self.model = model if model is not None else models.build_scene(self.door, self.robot)
        if physics_hz <= 0 or not math.isfinite(physics_hz):
            raise ValueError(f"physics_hz must be positive, got {physics_hz}")
        if int(control_every) < 1:
            raise ValueError(f"control_every must be >= 1, got {control_every}")
        self.model.opt.timestep = 1.0 / physics_hz
        self.door_index = models.DoorIndex.of(self.model)  # the door's ids, for the per-step latch and forces
        self.physics_hz = float(physics_hz)
        self.control_every = int(control_every)
        self._deadline_ms = 1000.0 * self.control_dt  # a tick longer than this missed its deadline (kept: per tick)
        self.data = mujoco.MjData(self.model)
        if controller is None:
            from control.wbc import WholeBodyController

            controller = WholeBodyController(self.robot)
        self.controller = controller
        try:  # a pristine copy: every reset starts from a controller that never ran
            self._controller_template: Any = copy.deepcopy(controller)
        except Exception as e:  # a controller that cannot be copied is only reset (its reset must be complete)
            log.warning("controller %s cannot be copied (%s): a reset only calls its reset()",
                        type(controller).__name__, e)
            self._controller_template = None
        self._controller_used = False
        try:
            import inspect

            self._pass_contact = "foot_contact" in inspect.signature(controller.compute).parameters
        except (TypeError, ValueError):
            self._pass_contact = False
        self.max_failed_ticks = int(max_failed_ticks)
        self.hold_on_operator_loss = hold_on_operator_loss
        self._state_size = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION)
        self._trunk = self.model.body("trunk").id
        self._grip_site = self.model.site("gripper").id
        self._floor = self.model.geom("floor").id
        self._feet = [self.model.geom(f).id for f in models.FEET]
        self._foot_of = {g: leg for leg, g in enumerate(self._feet)}  # foot geom id -> leg index, FL FR RL RR
        self._hand_geoms = self._subtree_geoms(self.model.site_bodyid[self._grip_site])
        self._robot_geoms = self._subtree_geoms(self._trunk)
        # per geom id: hand geom? robot geom? (lists: the per-step hand force loops over a dozen contacts in
        # Python, which beats numpy's fancy indexing there)
        self._hand_flags = [g in self._hand_geoms for g in range(self.model.ngeom)]
        self._robot_flags = [g in self._robot_geoms for g in range(self.model.ngeom)]
        self._warn_badqacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        self._kd = np.full(models.NU, DAMPING_KD)
        self._kd[-2:] = 20.0  # fingers (N s/m)
        self._events: collections.deque[bus.Event] = collections.deque(maxlen=10000)
        self._applied: collections.deque[bus.AppliedCmd] = collections.deque(maxlen=10000)
        self.applied_seq = 0
        self._listeners: list[tuple[Callable[[bus.Event], Any] | None, Callable[[bus.AppliedCmd], Any] | None]] = []
        self.resets = -1  # reset() below makes it 0: the number of resets since construction
        self.reset()

    # ---------------------------------------------------------------------------------------------- basics

    def _subtree_geoms(self, root: int) -> set[int]:
        bodies = {root}
        for b in range(self.model.nbody):
            p = b
            while p > 0:
                if p == root:
                    bodies.add(b)
                    break
                p = self.model.body_parentid[p]
        return {g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] in bodies}

    @property
    def t(self) -> float:
        """Sim time (s)."""
        return float(self.data.time)

    @property
    def dt(self) -> float:
        """Physics step (s)."""
        return float(self.model.opt.timestep)

    @property
    def control_dt(self) -> float:
        """Control period (s) = control_every / physics_hz."""
        return self.control_every * self.dt

    def reset(self) -> None:
        """Standing keyframe, door closed and latched, no plan, gripper open, sim time 0, and a controller as
        new (:meth:`_fresh_controller`): from here on the simulation behaves bit for bit like a new one given
        the same commands at the same steps. The e-stop is kept as it was; a controller failure's damping is
        cleared; refusal, deadline, plan and reset counters continue."""
        estop = getattr(self, "estop", False)
        self.resets += 1
        models.reset_to_stand(self.model, self.data)
        self._bad_qacc = int(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        self.steps = 0
        self.control_ticks = 0
        self._grip_window = _PeakWindow(max)  # the hand force of every physics step
        self._tau_window = _PeakWindow(np.maximum)  # |demanded torque| per joint of every control tick
        self.estop = estop
        self.damping = False
        self.failed_ticks = 0
        # counters that outlive a reset: missed deadlines, refusals, plan ids
        self.missed_deadlines = getattr(self, "missed_deadlines", 0)
        self.refused = getattr(self, "refused", 0)
        self.last_error = ""
        self.last_status: Any = _SimpleStatus()
        self.tau = np.zeros(models.NU)
        self.base_traj: Any = None
        self.gripper_traj: Any = None
        self.gripper_in_base = True
        self.plan: bus.Plan | None = None
        self.plan_source = ""  # the running plan's sender (KeypointsCmd.source), see operator_lost
        self.plan_id = getattr(self, "plan_id", 0)
        self.plan_end = 0.0
        self.plan_changed = True
        self.holding = False
        self.gripper_width = GRIPPER_OPEN_WIDTH
        self.estop_tick: int | None = None
        self.command_log: list[tuple[int, str, bytes]] = []  # (step, kind, JSON) accepted since the last reset
        self._fresh_controller()
        self._hold_here()
        self.plan_changed = True
        self._set_controller_targets()
        self.controller.set_gripper(self.gripper_width)

    def _fresh_controller(self) -> None:
        """Replace the controller by a copy of its pristine template (unless it never ran) and reset it at the
        current state: no state of the old one (QP hot start, gait phase, task integrators, holds) survives.
        A controller that could not be copied is only reset."""
        if self._controller_used and self._controller_template is not None:
            self.controller = copy.deepcopy(self._controller_template)
        self._controller_used = True  # reset() and compute() change it from here on
        self.controller.reset(self.data.qpos.copy(), self.data.qvel.copy())

    @property
    def mode(self) -> str:
        """``estop`` > ``damping`` > ``hold`` > ``track`` (a plan not yet finished) > ``stand``."""
        if self.estop:
            return "estop"
        if self.damping:
            return "damping"
        if self.holding:
            return "hold"
        if self.plan is not None and self.t < self.plan_end:
            return "track"
        return "stand"

    def event(self, level: str, what: str, detail: str = "") -> bus.Event:
        """Queue an event (see :meth:`pop_events`) and return it."""
        ev = bus.Event(t=self.t, level=level, what=what, detail=detail, source="sim", step=self.steps)
        self._events.append(ev)
        if level == "error":
            self.last_error = f"{what}: {detail}"
        self._notify(0, ev)
        return ev

    def add_listener(self, on_event: Callable[[bus.Event], Any] | None = None,
                     on_applied: Callable[[bus.AppliedCmd], Any] | None = None) -> Callable[[], None]:
        """Call ``on_event(event)`` for every event and ``on_applied(applied)`` for every command applied or
        refused, at the moment it happens (on the simulation's thread, after it is queued: listeners take
        nothing from :meth:`pop_events`/:meth:`pop_applied`). A listener that raises is logged, never
        propagated. Returns a function that removes this listener."""
        if on_event is None and on_applied is None:
            raise ValueError("add_listener needs on_event, on_applied or both")
        entry = (on_event, on_applied)
        self._listeners.append(entry)

        def remove() -> None:
            try:
                self._listeners.remove(entry)
            except ValueError:
                pass

        return remove

    def _notify(self, which: int, msg: Any) -> None:
        for entry in list(self._listeners):
            fn = entry[which]
            if fn is None:
                continue
            try:
                fn(msg)
            except Exception:  # a listener never breaks the simulation
                log.exception("simulation listener %r failed", fn)

    def pop_events(self) -> list[bus.Event]:
        """The events queued since the last call."""
        out = list(self._events)
        self._events.clear()
        return out

    # ---------------------------------------------------------------------------------------------- poses

    def base_matrix(self) -> np.ndarray:
        """Measured 4x4 pose of the trunk."""
        return _homogeneous(self.data.xpos[self._trunk], self.data.xmat[self._trunk])

    def gripper_matrix(self) -> np.ndarray:
        """Measured 4x4 pose of the ``gripper`` site."""
        return _homogeneous(self.data.site_xpos[self._grip_site], self.data.site_xmat[self._grip_site])

    def _reference(self, which: str) -> np.ndarray:
        """The controller's reference pose of ``which`` (``base``/``gripper``, world frame) now, so that a
        replan starts where the reference is (no jump); the measured pose if the controller cannot say."""
        measured = self.base_matrix() if which == "base" else self.gripper_matrix()
        fn = getattr(self.controller, f"{which}_target", None)
        traj = self.base_traj if which == "base" else self.gripper_traj
        try:
            if fn is not None:
                X = fn(self.t)[0]
            elif traj is not None and not (which == "gripper" and self.gripper_in_base):
                X = traj.sample(self.t)[0]
            else:
                return measured
            X = np.asarray(X, dtype=float)
            if X.shape == (4, 4) and np.isfinite(X).all():
                return X
        except Exception:  # a broken trajectory never stops the loop
            pass
        return measured

    # ---------------------------------------------------------------------------------------------- commands

    def log_applied(self, kind: str, cmd: Any, accepted: bool = True, detail: str = "", *,
                    t: float | None = None, step: int | None = None) -> bus.AppliedCmd:
        """Remember an applied (or refused) command as an :class:`server.bus.AppliedCmd` (see :meth:`pop_applied`)
        and hand it to the listeners. ``t`` (default: now) is the sim time the command was applied at, ``step``
        the physics step count then: a reset passes the time before it."""
        raw = msgspec.Raw(bus.encode(cmd)) if cmd is not None else msgspec.Raw(b"null")
        a = bus.AppliedCmd(t=self.t if t is None else float(t), kind=kind, cmd=raw, seq=self.applied_seq,
                           accepted=accepted, detail=detail, wall_time=time.time())
        self._applied.append(a)
        self.applied_seq += 1
        if accepted and not _is_reset(cmd):
            self.command_log.append((self.steps if step is None else step, kind, bytes(raw)))
        self._notify(1, a)
        return a

    def pop_applied(self) -> list[bus.AppliedCmd]:
        """The commands applied or refused since the last call."""
        out = list(self._applied)
        self._applied.clear()
        return out

    def refuse(self, kind: str, reason: str, cmd: Any = None) -> None:
        """Count a refusal, queue its error event (naming the problem) and its ``applied`` record."""
        self.refused += 1
        cid = getattr(cmd, "id", "")
        self.event("error", f"refused {kind} command", reason + (f" [id {cid}]" if cid else ""))
        self.log_applied(kind, cmd, accepted=False, detail=reason)

    def parse_command(self, kind: str, payload: bytes | str) -> bus.Command:
        """:func:`server.bus.parse_command` at this sim time; a keypoints command is checked against where a new
        plan starts: the base's measured position, and the orientations and the gripper position of the
        references the plan starts from. Raises :class:`server.bus.CommandError`."""
        if kind != "keypoints":
            return bus.parse_command(kind, payload, now=self.t)
        base, grip = self._reference("base"), self._reference("gripper")
        return bus.parse_command(kind, payload, now=self.t, base_position=self.data.xpos[self._trunk].copy(),
                                 base_quaternion=_mat_to_quat(base[:3, :3]), gripper_position=grip[:3, 3].copy(),
                                 gripper_quaternion=_mat_to_quat(grip[:3, :3]))

    def submit(self, kind: str, payload: bytes | str) -> bool:
        """Parse, validate and apply raw command bytes from ``cmd/{kind}``. A refusal becomes an error event
        naming the problem (never an exception); returns whether the command was applied."""
        try:
            cmd = self.parse_command(kind, payload)
        except bus.CommandError as e:
            self.refuse(kind, str(e))
            if kind == "estop" and not self.estop:  # fail-safe: whoever sent something to cmd/estop wants it
                self.apply(bus.EstopCmd(action="engage", source="unreadable cmd/estop"))
            return False
        try:
            self.apply(cmd)
        except bus.CommandError:
            return False  # apply() already refused it
        except Exception as e:  # anything else is a bug: report it, keep stepping
            log.exception("applying %s command", kind)
            self.refuse(kind, f"internal error: {type(e).__name__}: {e}", cmd)
            return False
        return True

    def apply(self, cmd: bus.Command) -> None:
        """Apply a typed command at the current sim time; raises :class:`server.bus.CommandError` if refused
        (after queuing the error event). Pacing commands (pause/resume/step/speed) are logged only: the node
        paces. The ``applied`` record carries the sim time at which the command arrived, for a reset the time
        before it (a reset applied at t ends the run that reached t)."""
        kind = bus.command_kind(cmd)
        t, step = self.t, self.steps
        try:
            self._apply(cmd)
        except bus.CommandError as e:
            self.refuse(kind, str(e), cmd)
            raise
        self.log_applied(kind, cmd, t=t, step=step)

    def _apply(self, cmd: bus.Command) -> None:
        if isinstance(cmd, bus.EstopCmd):
            self._apply_estop(cmd)
        elif isinstance(cmd, bus.SimCmd):
            if cmd.action == "reset":
                self.reset()
                self.event("info", "sim reset", "")
            # pause/resume/step/speed are about pacing: the node handles them
        elif isinstance(cmd, bus.GripperCmd):
            self._refuse_if_stopped("gripper")
            if cmd.action == "open":
                width = GRIPPER_OPEN_WIDTH
            elif cmd.action == "close":
                width = GRIPPER_CLOSED_WIDTH
            else:
                width = float(cmd.width)
            self.gripper_width = width
            self.controller.set_gripper(width)
            self.event("info", "gripper", f"{cmd.action} (width {width:.3f} m)")
        elif isinstance(cmd, bus.KeypointsCmd):
            self._refuse_if_stopped("keypoints")
            self._apply_keypoints(cmd)
        elif isinstance(cmd, bus.ControllerCmd):
            self._apply_controller(cmd)
        else:
            raise bus.CommandError(f"unknown command type {type(cmd).__name__}")

    def _apply_controller(self, cmd: bus.ControllerCmd) -> None:
        """Controller settings (:class:`server.bus.ControllerCmd`); refused, changing nothing, when the controller
        lacks what a field sets (e.g. the joint-hold controller has no gait)."""
        c = self.controller
        gait = getattr(c, "gait", None)
        if (cmd.gait is not None or cmd.square_up is not None or cmd.phase_slip is not None) and not hasattr(
                gait, "force_gait"):
            raise bus.CommandError(f"controller refused: {type(c).__name__} has no gait scheduler")
        tasks = getattr(c, "tasks", None)
        task = tasks.get("gripper") if isinstance(tasks, dict) else None
        if cmd.gripper_integral_limit is not None and not hasattr(task, "integral_limit"):
            raise bus.CommandError(f"controller refused: {type(c).__name__} has no gripper position integral")
        done = []
        if cmd.gait is not None:
            gait.force_gait = None if cmd.gait == "auto" else cmd.gait
            done.append(f"gait {cmd.gait}")
        if cmd.square_up is not None:
            gait.square_up = bool(cmd.square_up)
            done.append(f"square_up {cmd.square_up}")
        if cmd.phase_slip is not None:
            gait.phase_slip = bool(cmd.phase_slip)
            done.append(f"phase_slip {cmd.phase_slip}")
        if cmd.gripper_integral_limit is not None:
            task.integral_limit = float(cmd.gripper_integral_limit)
            done.append(f"gripper integral limit {cmd.gripper_integral_limit:g} m/s^2")
        self.event("info", "controller", ", ".join(done))

    def _refuse_if_stopped(self, kind: str) -> None:
        if self.estop:
            raise bus.CommandError(f"{kind} refused: e-stop engaged (send estop clear first)")
        if self.damping:
            raise bus.CommandError(f"{kind} refused: damping mode after a controller failure "
                                   f"({self.last_error}); send estop clear or sim reset")

    def _apply_estop(self, cmd: bus.EstopCmd) -> None:
        if cmd.action == "engage":
            if not self.estop:
                self.estop = True
                self.estop_tick = self.control_ticks
                self.tau = self._damping_torque()
                self.data.ctrl[:] = self.tau
                self.event("warning", "e-stop engaged", f"damping from step {self.steps}" +
                           (f" (by {cmd.source})" if cmd.source else ""))
        else:
            was = self.estop or self.damping
            self.estop = False
            self.damping = False
            self.failed_ticks = 0
            if was:
                self._hold_here()
                self.controller.reset(self.data.qpos.copy(), self.data.qvel.copy())
                self._set_controller_targets()
                # no status or torque demand from before the stop reaches a state after it
                self.last_status = _SimpleStatus()
                self._tau_window.clear()
                self.event("info", "e-stop cleared", "holding the current pose")

    def _hold_here(self) -> None:
        """Replace the plan by a hold of the current measured base pose, the gripper fixed relative to it."""
        Xb = level_pose(self.base_matrix())
        self.base_traj = HoldTrajectory(Xb)
        self.gripper_traj = HoldTrajectory(np.linalg.inv(Xb) @ self.gripper_matrix())
        self.gripper_in_base = True
        self.plan = None
        self.plan_end = self.t
        self.plan_changed = True
        self.holding = False

    def _hold_relative(self) -> HoldTrajectory:
        """The gripper's reference pose now, relative to the base's reference: held in the base frame."""
        return HoldTrajectory(np.linalg.inv(self._reference("base")) @ self._reference("gripper"))

    def _set_controller_targets(self) -> None:
        self.controller.set_targets(self.base_traj, self.gripper_traj, self.gripper_in_base)

    def _build(self, which: str, t0: float, kps: list[bus.Keypoint], cmd: bus.KeypointsCmd,
               base_plan: Any = None) -> Any:
        """Trajectory from the current reference pose of ``which`` through ``kps`` (world poses).

        An active planner trajectory is replanned (``Trajectory.replan``, which keeps the reference's
        velocity continuous); with ``start`` later than now it runs on until then and the new keypoints
        follow from where it is at the start (``QueuedTrajectory``, at most ``MAX_QUEUED`` plans deep).
        Otherwise the new trajectory starts from the reference pose, held until ``start``. A gripper held in
        the base frame is carried by the base's new plan ``base_plan`` (the one this command makes): its
        world plan starts with the twist that plan gives it now, and with a later start it goes first to
        where that plan carries it by the start.
        """
        from control.wbc import compose_relative
        from planner import QueuedTrajectory, Trajectory

        old = self.base_traj if which == "base" else (None if self.gripper_in_base else self.gripper_traj)
        if isinstance(old, QueuedTrajectory):
            old = old.since(self.t)  # forget the parts that have run
        times, poses, modes, scalings = [], [], [], []
        for k in kps:
            times.append(t0 + k.t)
            poses.append(bus.matrix_from_pose(k.position, k.quaternion))
            modes.append(k.mode or cmd.mode)
            scalings.append(k.scaling or cmd.scaling)
        later = t0 > self.t + 1e-9
        active = self._running(old)

        def per_segment(values: list[str]) -> Any:
            return values[0] if len(set(values)) == 1 else values

        if active and later:
            ahead = 0 if not isinstance(old, QueuedTrajectory) else bisect.bisect_left(old.switches, t0)
            if ahead >= MAX_QUEUED:  # the queued plans that start before this one stay queued
                raise bus.CommandError(f"{which}: {ahead} plans are already queued behind the running one before "
                                       f"t = {t0:g} s (at most {MAX_QUEUED}); send one with an earlier start or "
                                       f"start \"now\" to replace them")
            return QueuedTrajectory(old, t0, times, poses, mode=per_segment(modes), scaling=per_segment(scalings))
        if active:
            return old.replan(self.t, times, poses, mode=per_segment(modes), scaling=per_segment(scalings))
        X_now = self._reference(which)
        X_start, v_start = X_now.copy(), None  # the pose at the start, and the twist now
        if which == "gripper" and self.gripper_in_base:
            carrier = base_plan if base_plan is not None else self.base_traj
            Xb, Vb, Ab = carrier.sample(self.t)
            X_rel = np.linalg.inv(Xb) @ X_now
            v_start = compose_relative((Xb, Vb, Ab), X_rel)[1]
            if later:
                X_start = carrier.sample(t0)[0] @ X_rel
        if later:
            times.insert(0, t0)
            poses.insert(0, X_start)
            modes.insert(0, cmd.mode)
            scalings.insert(0, cmd.scaling)
        return Trajectory.from_keypoints([self.t, *times], [X_now, *poses], mode=per_segment(modes),
                                         scaling=per_segment(scalings), v_start=v_start)

    def _running(self, traj: Any) -> bool:
        """Whether ``traj`` is a planner trajectory that has not ended (not a hold)."""
        return traj is not None and hasattr(traj, "replan") and self.t < getattr(traj, "t_end", self.plan_end)

    def _apply_keypoints(self, cmd: bus.KeypointsCmd) -> None:
        t0 = self.t if cmd.start == "now" else max(float(cmd.start), self.t)
        later = t0 > self.t + 1e-9
        keep_base = not cmd.base and later and self._running(self.base_traj)
        keep_gripper = not cmd.gripper and later and not self.gripper_in_base and self._running(self.gripper_traj)
        try:  # an empty list holds that body, except with a later start: then its running plan goes on
            if cmd.base:
                base = self._build("base", t0, cmd.base, cmd)
            else:
                base = self.base_traj if keep_base else HoldTrajectory(self._reference("base"))
            if cmd.gripper:
                gripper, in_base = self._build("gripper", t0, cmd.gripper, cmd, base_plan=base), False
            elif keep_gripper:
                gripper, in_base = self.gripper_traj, False
            else:
                gripper, in_base = self._hold_relative(), True
        except bus.CommandError:
            raise
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
            raise bus.CommandError(f"the planner refused the keypoints: {e}") from None
        self.base_traj, self.gripper_traj, self.gripper_in_base = base, gripper, in_base
        self._set_controller_targets()
        self.holding = False
        ends = [t0 + cmd.base[-1].t if cmd.base else t0, t0 + cmd.gripper[-1].t if cmd.gripper else t0]
        ends += [base.t_end] if keep_base else []
        ends += [gripper.t_end] if keep_gripper else []
        self.plan_end = max(ends)
        self.plan_id += 1
        self.plan_source = cmd.source
        self.plan = self._plan_message(cmd, t0)
        self.plan_changed = True
        self.event("info", "plan accepted",
                   f"plan {self.plan_id}: {len(cmd.base)} base, {len(cmd.gripper)} gripper keypoints, "
                   f"{cmd.mode}, {self.plan_end - self.t:.2f} s" + (f" [id {cmd.id}]" if cmd.id else ""))

    def _plan_message(self, cmd: bus.KeypointsCmd, t0: float, samples: int = 60) -> bus.Plan:
        t_end = max(self.plan_end, self.t + 1e-3)
        times = list(np.linspace(self.t, t_end, samples))
        base_path, grip_path = [], []
        for t in times:
            Xb = self.base_traj.sample(t)[0]
            base_path.append(bus.pose_from_matrix(Xb))
            Xg = self.gripper_traj.sample(t)[0]
            grip_path.append(bus.pose_from_matrix(Xb @ Xg if self.gripper_in_base else Xg))
        shift = lambda ks: [bus.Keypoint(t=t0 + k.t, position=k.position, quaternion=k.quaternion,
                                         mode=k.mode, scaling=k.scaling) for k in ks]
        return bus.Plan(id=self.plan_id, t0=t0, duration=t_end - self.t, mode=cmd.mode, base=shift(cmd.base),
                        gripper=shift(cmd.gripper), times=[float(t) for t in times], base_path=base_path,
                        gripper_path=grip_path, gripper_in_base=self.gripper_in_base, source_id=cmd.id)

    def plan_message(self) -> bus.Plan | None:
        """The active plan (keypoints at absolute sim times, sampled paths), or None."""
        return self.plan

    def operator_lost(self, who: str, role: str = "operator") -> bool:
        """A liveliness token ``alive/{role}/{who}`` vanished: while a plan executes, hold the reference pose
        reached (if :attr:`hold_on_operator_loss`), when the plan was sent by that token (its ``source``), or,
        for a plan that names no sender, when an operator left. Returns whether it now holds."""
        name = bus.alive_name(role, who)
        what = "operator lost" if role == "operator" else f"{role} lost"
        if not self.hold_on_operator_loss or self.mode != "track":
            self.event("warning", what, f"{who}; nothing executing" if self.mode != "track" else who)
            return False
        # a plan that names no sender is held when any operator leaves
        mine = self.plan_source == name if self.plan_source else role == "operator"
        if not mine:
            self.event("info", what, f"{who}; the executing plan is {self.plan_source}'s")
            return False
        self.base_traj = HoldTrajectory(self._reference("base"))
        self.gripper_traj = self._hold_relative()
        self.gripper_in_base = True
        self._set_controller_targets()
        self.holding = True
        self.plan = None
        self.plan_end = self.t
        self.plan_changed = True
        self.event("warning", f"{what}: holding", f"{who} left during execution; holding the current pose")
        self.plan_source = ""
        return True

    # ---------------------------------------------------------------------------------------------- stepping

    def _damping_torque(self) -> np.ndarray:
        return -self._kd * self.data.qvel[6:6 + models.NU]

    def _enter_damping(self, reason: str) -> None:
        if not self.damping:
            self.damping = True
            self.event("error", "controller failure: damping mode", reason)
        self.tau = self._damping_torque()

    def _control(self) -> None:
        """One control tick: damping torques when stopped, else the controller's (failures -> damping)."""
        self.control_ticks += 1
        if self.estop or self.damping:
            return
        try:
            if self._pass_contact:  # measured touch per foot (normal force above FOOT_CONTACT_N) for touchdown
                kw = {"foot_contact": np.asarray(self._foot_forces()) > FOOT_CONTACT_N}
                tau, status = self.controller.compute(self.t, self.data.qpos, self.data.qvel, **kw)
            else:
                tau, status = self.controller.compute(self.t, self.data.qpos, self.data.qvel)
            tau = np.asarray(tau, dtype=float).reshape(-1)
        except Exception as e:
            self._enter_damping(f"controller raised {type(e).__name__}: {e}")
            return
        self.last_status = status
        if tau.shape != (models.NU,) or not models.all_finite(tau):
            self._enter_damping(f"controller returned {'a non-finite' if tau.shape == (models.NU,) else 'a wrong-sized'} torque")
            return
        demand = getattr(status, "tau_demand", None)
        if demand is not None and len(demand) == models.NU:
            a = np.abs(np.asarray(demand, dtype=float))
            if models.all_finite(a):
                self._tau_window.add(a)
        if not getattr(status, "ok", True):
            self.failed_ticks += 1
            if self.failed_ticks >= self.max_failed_ticks:
                self._enter_damping(f"controller not ok for {self.failed_ticks} ticks: {getattr(status, 'message', '')}")
                return
        else:
            self.failed_ticks = 0
        if float(getattr(status, "tick_ms", 0.0) or getattr(status, "solve_ms", 0.0)) > self._deadline_ms:
            self.missed_deadlines += 1
        self.tau = tau

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps; the controller runs before every ``control_every``-th step."""
        for _ in range(n):
            if self.steps % self.control_every == 0:
                self._control()
            if self.estop or self.damping:
                self.tau = self._damping_torque()
            self.data.ctrl[:] = self.tau
            models.sim_step(self.model, self.data, index=self.door_index)
            self.steps += 1
            self._grip_window.add(self._hand_force())
            bad = int(self.data.warning[self._warn_badqacc].number)
            if bad != self._bad_qacc or not models.all_finite(self.data.qacc):
                # physics blew up (MuJoCo resets the data by itself on a bad qacc): restart from the stand
                self._bad_qacc = bad
                self.event("error", "physics diverged", "non-finite accelerations; the world was reset to the stand")
                self.reset()

    def run_until(self, t: float) -> None:
        """Step until sim time reaches ``t``."""
        n = int(round((t - self.t) / self.dt))
        if n > 0:
            self.step(n)

    # ---------------------------------------------------------------------------------------------- messages

    def _contact_forces(self) -> tuple[list[float], float]:
        """(normal force of each foot on the floor, FL FR RL RR; the hand force of :meth:`_hand_force`)."""
        return self._foot_forces(), self._hand_force()

    def _foot_forces(self) -> list[float]:
        """The normal contact force (N) of each foot on the floor, FL FR RL RR (:func:`models.foot_contact_forces`)."""
        return models.foot_contact_forces(self.model, self.data, self._floor, self._foot_of).tolist()

    def _hand_force(self) -> float:
        """The magnitude of the force on the hand from anything but the robot and the floor, summed over its
        contacts: the state's ``gripper_force``, and each physics step's value for ``gripper_force_peak``."""
        d = self.data
        grip = 0.0
        if not d.ncon:
            return grip
        con = d.contact
        hand, robot, floor = self._hand_flags, self._robot_flags, self._floor
        f6 = None
        for i, (g1, g2) in enumerate(zip(con.geom1.tolist(), con.geom2.tolist())):
            h1 = hand[g1]
            if h1 == hand[g2] or robot[g2 if h1 else g1] or g1 == floor or g2 == floor:
                continue  # not between the hand and something other than the robot and the floor
            if f6 is None:
                f6 = np.zeros(6)
            mujoco.mj_contactForce(self.model, d, i, f6)
            f = f6[:3]
            grip += math.sqrt(f.dot(f))  # np.linalg.norm's sum, without its checks
        return grip

    def _gripper_force_peak(self, now: float) -> float:
        """The largest hand force over the physics steps since the previous state (``now``: this state's own
        value, included). Several states of the same step (a recorder's and a mission's) report the same."""
        peak = self._grip_window.close(self.steps)
        return now if peak is None else max(peak, now)

    def state(self, rtf: float = 0.0, wall_time: float | None = None) -> bus.State:
        """The :class:`server.bus.State` message of now."""
        d = self.data
        door_angle, handle_angle = models.door_angles(self.model, d, self.door_index)
        feet, grip = self._contact_forces()
        st = self.last_status
        demand = self._tau_demand(st)
        fingers = d.qpos[7 + models.NU - 2:7 + models.NU].tolist()
        progress = 0.0
        if self.plan is not None and self.plan.duration > 0:
            progress = float(min(1.0, max(0.0, 1.0 - (self.plan_end - self.t) / max(self.plan.duration, 1e-9))))
        return bus.State(
            t=self.t,
            base=_pose(d.xpos[self._trunk], d.xmat[self._trunk]),
            gripper=_pose(d.site_xpos[self._grip_site], d.site_xmat[self._grip_site]),
            door_angle=door_angle, handle_angle=handle_angle,
            q=d.qpos.tolist(), v=d.qvel.tolist(), mode=self.mode, estop=self.estop,
            gripper_width=2.0 * ((fingers[0] + fingers[1]) / 2 - _FINGER.lower),
            gripper_force=grip, gripper_force_peak=self._gripper_force_peak(grip), foot_forces=feet,
            body_poses=np.concatenate((d.xpos, d.xquat), axis=1).ravel().tolist(),
            base_error=float(getattr(st, "base_error", 0.0) or 0.0),
            gripper_error=float(getattr(st, "gripper_error", 0.0) or 0.0),
            controller=bus.ControllerStatus(ok=bool(getattr(st, "ok", True)) and not self.damping,
                                            solve_ms=float(getattr(st, "solve_ms", 0.0)),
                                            message=str(getattr(st, "message", "")),
                                            level_costs=[float(x) for x in getattr(st, "level_costs", [])],
                                            relaxed=[str(x) for x in getattr(st, "relaxed", [])],
                                            tau_demand=demand, tau_demand_peak=self._tau_demand_peak(demand)),
            tau=self.tau.tolist(), plan_id=self.plan_id, plan_progress=progress,
            missed_deadlines=self.missed_deadlines, rtf=rtf, steps=self.steps,
            wall_time=time.time() if wall_time is None else wall_time,
            gripper_reference=bus.pose_from_matrix(self._reference("gripper")),
        )

    def _tau_demand(self, status: Any) -> list[float]:
        """The controller's torques before the clip, while its torques are the ones applied (else [])."""
        demand = getattr(status, "tau_demand", None)
        if self.damping or self.estop or demand is None or len(demand) != models.NU:
            return []
        return np.asarray(demand, dtype=float).tolist()

    def _tau_demand_peak(self, now: list[float]) -> list[float]:
        """The largest |torque| the controller asked of each joint over the control ticks since the previous state
        (``now``: this state's :meth:`_tau_demand`, included; [] when that is). Several states of the same step
        report the same window."""
        peak = self._tau_window.close(self.steps)
        if not now:
            return []
        a = np.abs(np.asarray(now))
        return (a if peak is None else np.maximum(a, peak)).tolist()

    def model_description(self) -> bus.ModelDescription:
        """Same as :meth:`describe`."""
        return self.describe()

    def full_state_message(self, reason: str = "periodic") -> bus.FullState:
        """:meth:`get_full_state` as a :class:`server.bus.FullState` message."""
        return bus.FullState(t=self.t, state=self.get_full_state().tolist(), reason=reason)

    def describe(self) -> bus.ModelDescription:
        """The :class:`server.bus.ModelDescription` for ``q/model``: bodies, visual geoms, joints, door."""
        m = self.model
        geoms = []
        for g in range(m.ngeom):
            rgba = m.geom_rgba[g]
            if m.geom_matid[g] >= 0:
                rgba = m.mat_rgba[m.geom_matid[g]]
            geoms.append(bus.Geom(body=m.body(m.geom_bodyid[g]).name, name=m.geom(g).name,
                                  type=mujoco.mjtGeom(m.geom_type[g]).name.replace("mjGEOM_", "").lower(),
                                  size=m.geom_size[g].tolist(), pos=m.geom_pos[g].tolist(),
                                  quat=m.geom_quat[g].tolist(), rgba=[float(x) for x in rgba]))
        import dataclasses

        from server.recorder import simulation_metadata

        return bus.ModelDescription(
            robot=self.robot_name, bodies=[m.body(i).name for i in range(m.nbody)], geoms=geoms,
            joints=[m.joint(i).name for i in range(m.njnt)], actuators=[m.actuator(i).name for i in range(m.nu)],
            nq=m.nq, nv=m.nv, nu=m.nu, feet=list(models.FEET),
            door={f.name: float(getattr(self.door, f.name)) for f in dataclasses.fields(self.door)},
            physics_hz=self.physics_hz, control_hz=self.physics_hz / self.control_every,
            simulation=simulation_metadata(self))

    # ---------------------------------------------------------------------------------------------- state I/O

    def get_full_state(self) -> np.ndarray:
        """MuJoCo's integration state (``mj_getState``, ``mjSTATE_INTEGRATION``: time, qpos, qvel, act,
        warm start, ctrl, applied forces, equality activations (the latch), mocap, userdata)."""
        out = np.empty(self._state_size)
        mujoco.mj_getState(self.model, self.data, out, mujoco.mjtState.mjSTATE_INTEGRATION)
        return out

    def set_full_state(self, state: np.ndarray, *, reset_controller: bool = True) -> None:
        """Restore a :meth:`get_full_state` array (``mj_setState``); the plan is kept, the controller is
        rebuilt as new and reset at the restored state (so a branch starts from exactly that physics state)."""
        state = np.asarray(state, dtype=float)
        if state.shape != (self._state_size,):
            raise ValueError(f"full state must have {self._state_size} numbers, got shape {state.shape}")
        if not np.isfinite(state).all():
            raise ValueError("full state has non-finite numbers")
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)
        self.steps = int(round(self.t / self.dt))
        self.tau = np.array(self.data.ctrl, dtype=float)
        if reset_controller:
            self._fresh_controller()
            self._set_controller_targets()
            self.controller.set_gripper(self.gripper_width)


# ======================================================================================================
# The node
# ======================================================================================================


class SimNode:
    """A :class:`Simulation` on the bus.

    Usage::

        sim = Simulation()
        with bus.open_session(listen=["tcp/127.0.0.1:7447"]) as session:
            asyncio.run(SimNode(sim, session, robot="aliengo").run())

    Publishing order is causal order: an ``applied`` record and an event go out the moment they happen (a
    :meth:`Simulation.add_listener` hook), a changed plan right after the command that changed it, a state
    after the physics step that produced it. A reset is followed at once by its ``fullstate`` (reason
    ``reset``) and the state at t = 0; states then continue every ``1/state_hz`` of sim time.

    Pacing: sim time advances at ``speed`` x wall time, one control period at a time; with ``fast`` it runs
    as fast as it can (yielding to the loop every control tick so commands are still served). A tick that
    ends more than one control period after its wall deadline counts as a missed deadline (as does a
    controller solve longer than the control period).
    """

    def __init__(self, sim: Simulation, session: Any, robot: str | None = None, *, fast: bool = False,
                 speed: float = 1.0, state_hz: float = 100.0, paused: bool = False,
                 on_state: Callable[[bus.State], None] | None = None) -> None:
        self.sim = sim
        self.session = session
        self.robot = robot or sim.robot_name
        bus._check_robot(self.robot)
        self.fast = fast
        self.speed = float(speed)
        self.state_hz = float(state_hz)
        self.paused = paused
        self.pending_steps = 0
        self.operators: set[str] = set()
        self.on_state = on_state
        self._stopping = False
        self._wake: asyncio.Event | None = None  # set by every command while run() loops
        self._rtf_window: collections.deque[tuple[float, float]] = collections.deque(maxlen=200)
        self.rtf = 0.0
        self._handles: list[Any] = []
        self.published_states = 0
        self._state_every = max(1, int(round(sim.physics_hz / self.state_hz)))
        self._last_state_step = -10**9  # the step count at the last published state
        self._seen_resets = sim.resets
        self._remove_listener: Callable[[], None] | None = None

    # --------------------------------------------------------------------------------------- bus handlers

    def _on_command(self, key: str, payload: bytes) -> None:
        if self._wake is not None:
            self._wake.set()  # a paused loop answers a step N at once (a mission in lock step sends one per state)
        kind = key.rsplit("/", 1)[-1]
        if kind == "playback":
            return  # cmd/playback (server.bus.PlaybackCmd) is for a player (quadmanip play), not for the sim
        if kind == "sim":
            try:
                cmd = bus.parse_command("sim", payload)
            except bus.CommandError as e:
                self.sim.refuse("sim", str(e))
                return
            self._apply_sim(cmd)
            self._publish_plan()
            return
        if kind not in bus.COMMAND_TYPES:
            self.sim.refuse(kind, f"unknown command key {key!r}; expected cmd/ one of {sorted(bus.COMMAND_TYPES)}")
            return
        self.sim.submit(kind, payload)
        self._publish_plan()

    def _apply_sim(self, cmd: bus.SimCmd) -> None:
        if cmd.action == "step" and not self.paused:
            self.sim.refuse("sim", "step N works while paused; send pause first", cmd)
            return
        if cmd.action != "reset":
            self.sim.log_applied("sim", cmd)
        if cmd.action == "pause":
            self.paused = True
            self.sim.event("info", "paused", "")
        elif cmd.action == "resume":
            self.paused = False
            self.pending_steps = 0
            self._resync()
            self.sim.event("info", "resumed", "")
        elif cmd.action == "step":
            self.pending_steps += cmd.n
        elif cmd.action == "speed":
            self.speed = cmd.speed
            self._resync()
            self.sim.event("info", "speed", f"{cmd.speed:g}x wall time")
        elif cmd.action == "reset":
            self.sim.apply(cmd)  # its applied record (stamped before the reset) is published by the listener
            self._after_reset()

    def _after_reset(self) -> None:
        """Right after a reset: pace from the new sim time, publish the ``reset`` full state and the state at
        the new step count, and count states from there (the step count went back)."""
        s = self.sim
        self._seen_resets = s.resets
        self._resync()
        self._pub_full.put(bus.encode(s.full_state_message("reset")))
        self._next_full = s.t + FULLSTATE_PERIOD
        self._last_state_step = s.steps
        self.publish_state()

    def _on_liveliness(self, key: str, alive: bool) -> None:
        """An operator's or a mission's token came or went (``alive/{role}/{name}``); the sim's own is not one."""
        role, _, who = key.split("/alive/", 1)[-1].partition("/")
        if role not in ("operator", "mission") or not who:
            return
        if role == "operator":
            if alive and who not in self.operators:
                self.operators.add(who)
                self.sim.event("info", "operator joined", who)
            elif not alive:
                self.operators.discard(who)
        if not alive:
            self.sim.operator_lost(who, role)

    def _on_query(self, query: Any) -> None:
        try:
            key = str(query.key_expr)
            if key.endswith("/q/model"):
                payload = bus.encode(self.sim.describe())
            elif key.endswith("/q/plan"):
                payload = bus.encode(self.plan_message())
            elif key.endswith("/q/body_spheres"):
                spheres = getattr(self.sim, "body_spheres", None)
                if spheres is None:  # not the door world: no answer (the asker's query times out, saying so)
                    return
                pts, rad = spheres()
                payload = bus.encode(bus.BodySpheres(t=self.sim.t, steps=self.sim.steps,
                                                     points=pts.ravel().tolist(), radii=rad.tolist()))
            else:
                payload = bus.encode(self.status())
            query.reply(query.key_expr, payload)
        except Exception as e:  # never let a query break the loop
            log.warning("query failed: %s", e)
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def status(self) -> bus.Status:
        """The :class:`server.bus.Status` for ``q/status``."""
        s = self.sim
        return bus.Status(robot=self.robot, t=s.t, mode=s.mode, paused=self.paused, estop=s.estop, speed=self.speed,
                          fast=self.fast, physics_hz=s.physics_hz, control_hz=s.physics_hz / s.control_every,
                          state_hz=self.state_hz, steps=s.steps, control_ticks=s.control_ticks,
                          missed_deadlines=s.missed_deadlines, refused_commands=s.refused, rtf=self.rtf,
                          plan_id=s.plan_id, operators=sorted(self.operators),
                          hold_on_operator_loss=s.hold_on_operator_loss, last_error=s.last_error)

    # --------------------------------------------------------------------------------------- publishing

    def _on_sim_event(self, ev: bus.Event) -> None:
        self._pub_events.put(bus.encode(ev))
        if ev.level == "error":
            log.info("%s: %s", ev.what, ev.detail)

    def _on_sim_applied(self, a: bus.AppliedCmd) -> None:
        self._pub_applied.put(bus.encode(a))

    def _publish_plan(self) -> None:
        if self.sim.plan_changed:
            self.sim.plan_changed = False
            self._pub_plan.put(bus.encode(self.plan_message()))

    def _publish(self) -> None:
        """After a tick: the periodic full state when due, the plan if it changed. (Events and applied records
        went out as they happened; their queues are emptied here.)"""
        s = self.sim
        s.pop_applied()
        s.pop_events()
        if s.t >= self._next_full - 1e-9:
            self._pub_full.put(bus.encode(s.full_state_message("periodic")))
            self._next_full = s.t + FULLSTATE_PERIOD
        self._publish_plan()

    def plan_message(self) -> bus.Plan:
        """The active plan, or an empty one (no keypoints, ``duration`` 0, mode ``"hold"``) when there is none."""
        s = self.sim
        if s.plan is not None:
            return s.plan
        return bus.Plan(id=s.plan_id, t0=s.t, duration=0.0, mode="hold")

    def publish_state(self) -> bus.State:
        """Publish the state now (also called at ``state_hz`` by the loop)."""
        st = self.sim.state(rtf=self.rtf)
        st.paused = self.paused
        # a paused node's states are the ones a lock-step mission steps through, each one read: they block
        # rather than drop when the link is congested (a running node's next state would replace a lost one)
        (self._pub_stepped_state if self.paused else self._pub_state).put(bus.encode(st))
        self.published_states += 1
        if self.on_state is not None:
            self.on_state(st)
        return st

    # --------------------------------------------------------------------------------------- loop

    def _resync(self) -> None:
        """Pace from now (after a resume, a speed change, a reset, a stall); the real-time factor is measured
        afresh from here too (its window would otherwise span the pause, or sim time that went back)."""
        self._wall0 = time.perf_counter()
        self._sim0 = self.sim.t
        self._rtf_window.clear()

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current tick (thread-safe through the loop)."""
        self._stopping = True

    def declare(self, loop: asyncio.AbstractEventLoop) -> None:
        """Declare publishers, subscribers, queryables and the liveliness token."""
        import zenoh

        r, z = self.robot, self.session
        block = zenoh.CongestionControl.BLOCK  # never lose an event, a plan or a re-simulation record
        self._pub_state = z.declare_publisher(bus.key_state(r), congestion_control=zenoh.CongestionControl.DROP,
                                              express=True)  # 100 Hz: the latest one matters; no batching delay
        self._pub_stepped_state = z.declare_publisher(bus.key_state(r), congestion_control=block, express=True)
        self._pub_plan = z.declare_publisher(bus.key_plan(r), congestion_control=block)
        # express as the states are (rare messages: no batching to gain), so that an event or an applied record
        # reaches a subscriber before the state that follows it, as it was published
        self._pub_events = z.declare_publisher(bus.key_events(r), congestion_control=block, express=True)
        self._pub_applied = z.declare_publisher(bus.key_applied(r), congestion_control=block, express=True)
        self._pub_full = z.declare_publisher(bus.key_fullstate(r), congestion_control=block)
        self._handles += [
            self._pub_state, self._pub_stepped_state, self._pub_plan, self._pub_events, self._pub_applied,
            self._pub_full,
            z.declare_subscriber(bus.key_cmd_all(r), bus.to_loop(loop, self._on_command)),
            z.declare_queryable(bus.key_q_status(r), bus.query_to_loop(loop, self._on_query)),
            z.declare_queryable(bus.key_q_model(r), bus.query_to_loop(loop, self._on_query)),
            z.declare_queryable(bus.key_q_plan(r), bus.query_to_loop(loop, self._on_query)),
            z.declare_queryable(bus.key_q_body_spheres(r), bus.query_to_loop(loop, self._on_query)),
            z.liveliness().declare_subscriber(bus.key_alive(r), bus.liveliness_to_loop(loop, self._on_liveliness),
                                              history=True),
            z.liveliness().declare_token(bus.key_alive_sim(r)),
        ]
        self._remove_listener = self.sim.add_listener(on_event=self._on_sim_event, on_applied=self._on_sim_applied)

    def undeclare(self) -> None:
        """Undeclare everything :meth:`declare` made (the liveliness token goes first)."""
        if self._remove_listener is not None:
            self._remove_listener()
            self._remove_listener = None
        bus.undeclare_all(self._handles)
        self._handles.clear()

    async def run(self, duration: float | None = None) -> None:
        """Step, pace and publish until :meth:`stop` (or until ``duration`` sim seconds have passed)."""
        loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self.declare(loop)
        s = self.sim
        t_end = None if duration is None else s.t + duration
        self._resync()
        self._pub_full.put(bus.encode(s.full_state_message("initial")))
        self._next_full = s.t + FULLSTATE_PERIOD
        self._seen_resets = s.resets
        self._last_state_step = s.steps
        self.publish_state()  # the state at the start; then every 1/state_hz of sim time from it
        last_paused_pub = time.perf_counter()
        self.sim.event("info", "sim started", f"robot {self.robot}, {'fast' if self.fast else f'{self.speed:g}x'}")
        try:
            while not self._stopping:
                if t_end is not None and s.t >= t_end - 1e-12:
                    break
                if self.paused and self.pending_steps <= 0:
                    try:
                        self._publish()
                        now = time.perf_counter()
                        if s.steps != self._last_state_step or now - last_paused_pub > 0.1:
                            self._last_state_step = s.steps
                            last_paused_pub = now
                            self.publish_state()  # at 10 Hz while paused, so that watchers see it
                    except Exception as e:  # never out of the loop, paused or not
                        log.exception("sim loop (paused)")
                        s.event("error", "sim loop error", f"{type(e).__name__}: {e}")
                    self._wake.clear()  # a command (a step N) wakes the loop at once; else it looks again in 10 ms
                    try:
                        await asyncio.wait_for(self._wake.wait(), 0.01)
                    except asyncio.TimeoutError:
                        pass
                    self._resync()
                    continue
                n = s.control_every
                if self.paused:
                    # a step N (a mission in lock step) runs up to the next state in one go: the same physics
                    # steps and states, fewer turns of this loop (commands still come in between states)
                    to_state = self._state_every - (s.steps - self._last_state_step)
                    n = min(max(n, to_state), self.pending_steps)
                    self.pending_steps -= n
                missed0 = s.missed_deadlines
                try:
                    s.step(n)
                    if s.resets != self._seen_resets:  # reset inside the step (physics diverged)
                        self._seen_resets = s.resets
                        self._rtf_window.clear()
                        self._next_full = s.t  # periodic full states again from the new clock
                        self._last_state_step = s.steps - self._state_every
                    if s.steps - self._last_state_step >= self._state_every:
                        self._last_state_step = s.steps
                        self.publish_state()
                    self._publish()
                except Exception as e:  # never out of the loop: report, damp, keep stepping
                    log.exception("sim loop")
                    s._enter_damping(f"sim loop raised {type(e).__name__}: {e}")
                    s.event("error", "sim loop error", f"{type(e).__name__}: {e}")
                    await asyncio.sleep(0.01)  # a persistent fault must not spin the CPU
                now = time.perf_counter()
                self._rtf_window.append((now, s.t))
                if len(self._rtf_window) > 1:
                    w0, t0 = self._rtf_window[0]
                    if now - w0 > 0:
                        self.rtf = (s.t - t0) / (now - w0)
                if self.fast or self.paused:
                    await asyncio.sleep(0)
                    continue
                deadline = self._wall0 + (s.t - self._sim0) / self.speed
                delay = deadline - now
                if delay > 0:
                    await asyncio.sleep(delay)
                else:
                    if -delay > s.control_dt / self.speed and s.missed_deadlines == missed0:
                        s.missed_deadlines += 1  # late, and not already counted as a controller overrun
                    if -delay > 0.25:  # far behind (a stall): do not try to catch up
                        self._resync()
                    await asyncio.sleep(0)
        finally:
            self._publish()
            self.undeclare()


# ======================================================================================================
# quadmanip sim
# ======================================================================================================


def build_simulation(args: Any) -> Simulation:
    """The node's simulation from CLI arguments (``--door FILE.toml``, ``--robot NAME``, ``--no-hold``,
    ``--controller wbc|joint-hold``): the door mission's world, :class:`server.door_mission.DoorSimulation`, so
    that an operator running the door preset from the browser gets what ``quadmanip mission door`` gets: the
    grasp weld that engages when the closed fingers are around the lever, the mission's controller options
    (wide stance, gentle touchdowns) and the fall / door-contact warnings. The robot starts at the DESIGN
    start, 1 m in front of the door."""
    from server.door_mission import DoorSimulation

    door = models.DoorParams.from_toml(args.door) if getattr(args, "door", None) else None
    kw: dict[str, Any] = {"controller": JointHoldController()} if getattr(args, "controller", "wbc") == "joint-hold" else {}
    return DoorSimulation(door, robot_name=getattr(args, "robot", None) or bus.DEFAULT_ROBOT,
                          hold_on_operator_loss=not getattr(args, "no_hold", False), **kw)


def main(args: Any) -> int:
    """``quadmanip sim`` (see :func:`server.cli.cmd_sim`)."""
    from server.cli import cmd_sim

    return cmd_sim(args, with_ui=not getattr(args, "headless", True))
