"""The door mission against a simulation node on the bus, in lock step (or following its clock).

``quadmanip mission door --connect EP`` runs :class:`server.door_mission.DoorMission`'s phase logic against
the door world of a running ``quadmanip sim`` (or ``quadmanip run``) instead of an embedded one. The mission
drives the node's clock through ``cmd/sim``: it pauses the node, resets it to the start (unless told not
to), and then asks for one state period of physics steps at a time (``step`` N), waiting for the state at
the end of each before it looks at it and sends the next commands. So the mission sees every state the node
publishes, its commands reach the same control ticks as in an embedded run, and the run is the embedded
run's bit for bit (a test holds them to it), at whatever pacing the node had; every other node (the browser,
a recorder) watches it happen. At the end the node is resumed if it was running before.

With ``--follow`` the mission does not touch the node's clock: it takes the states as the node publishes them
at its own pacing (paced at 1x, ``--fast``, paused by an operator) and answers each; its commands then reach
the node some milliseconds after the state they answer, a tick or more later than in an embedded run, as on
a real robot with a network in between.

Everything the mission reads comes from the node's messages: the states (``grasped``, the controller's
``gripper_reference`` and ``body_door_force_peak`` are fields of the door world's state), the events (the
grasp's, and the floor, door and door-frame contacts), ``applied`` (a refused command fails the mission as
an embedded refusal does), and ``q/model``, whose ``simulation`` entry rebuilds the node's world here as a
mirror: the robot's link geometry (how close the leaf is to the body) and the full states of the snapshots
come from it, set to each state's ``q``. The mission holds an ``alive/mission/<name>`` token; its own
progress goes out as events (source ``mission/<name>``).
"""

from __future__ import annotations

import collections
import threading
import time
import uuid
from typing import Any

import msgspec
import mujoco
import numpy as np

import models
from server import bus
from server import mission as mission_mod
from server.door_mission import GRASP_EVENTS, LockstepLost, MissionStopped


def _sim_action(a: bus.AppliedCmd) -> str | None:
    """The ``cmd/sim`` action an applied record holds (pause, step, ...); None for other kinds."""
    return _decoded(a, bus.SimCmd, "action") if a.kind == "sim" else None


def _decoded(a: bus.AppliedCmd, typ: type, field: str) -> Any:
    """``field`` of an applied record's command decoded as ``typ``; None when it holds none (bytes that did not
    decode) or another type."""
    try:
        return getattr(bus.decode(a.cmd, typ), field)
    except (msgspec.ValidationError, msgspec.DecodeError, TypeError):
        return None


class BusDoorWorld:
    """What :class:`server.door_mission.DoorMission` reads of its ``DoorSimulation`` (``core``) and does with it
    (``sim``: ``step``, ``send``), for a node on the bus.

    ``client``: a :class:`server.client.Client` (role ``mission``) connected to the node; ``reset``: start from
    the node's start (a ``cmd/sim reset``) rather than from where the robot is; ``lockstep``: drive the node's
    clock (pause it, step it; the embedded run's ticks), else follow it as it runs (its pacing, other clients'
    pauses; each command reaches the node a few milliseconds after the state it answers, so the run is not the
    embedded one); ``timeout``: wall seconds to wait for any one answer of the node. Raises
    :class:`mission_mod.MissionError` when the node is not the door world or does not answer."""

    def __init__(self, client: Any, *, reset: bool = True, lockstep: bool = True, timeout: float = 30.0) -> None:
        self.client = client
        self.lockstep = bool(lockstep)
        self.timeout = float(timeout)
        model = client.model(timeout=self.timeout)
        meta = model.simulation or {}
        if not str(meta.get("class", "")).endswith(":DoorSimulation"):
            raise mission_mod.MissionError(
                f"the sim node runs {meta.get('class') or 'an unknown simulation'}, not the door world "
                "(server.door_mission:DoorSimulation, what `quadmanip sim` runs)")
        if not str(meta.get("controller", "")).startswith("control.wbc:"):
            raise mission_mod.MissionError(f"the sim node's controller is {meta.get('controller')!r}; the door "
                                           "mission needs the whole-body controller (not --controller joint-hold)")
        from server.playback import simulation_from_metadata

        self.mirror = simulation_from_metadata(meta, "the sim node's q/model")
        self.door: models.DoorParams = self.mirror.door
        self.robot: models.RobotParams = self.mirror.robot
        self.start: tuple[float, float, float] = tuple(self.mirror.start)
        self.physics_hz = float(self.mirror.physics_hz)
        self.source = bus.alive_name(client.role, client.name)
        self.grasp_log: list[tuple[float, str, str]] = []
        self.fall_contacts: dict[str, float] = {}
        self.door_contacts: dict[str, float] = {}
        self.frame_contacts: dict[str, float] = {}
        self._seen = {"fall contact": self.fall_contacts, "door contact": self.door_contacts,
                      "frame contact": self.frame_contacts}
        self._kinds = {v: k for k, v in GRASP_EVENTS.items()}
        self._applied: collections.deque[bytes] = collections.deque()
        self._applied_lock = threading.Lock()
        self._applied_new = threading.Event()
        self._keypoints_since_state = False
        self._closed = False
        self._steps_sent = self._steps_applied = 0  # the mission's step commands, and the node's records of them
        self._preamble: str | None = None  # the mission's own opening sim action, its record not seen yet
        self.stop_requested: threading.Event | None = None  # DoorMission's: ends a long step early
        import zenoh

        z, r = client.session, client.robot
        self._states: collections.deque[bytes] = collections.deque()
        self._states_new = threading.Event()
        self._handles = [z.declare_subscriber(bus.key_applied(r), self._on_applied),
                         z.declare_subscriber(bus.key_state(r), self._on_state)]
        self._pub_events = z.declare_publisher(bus.key_events(r), congestion_control=zenoh.CongestionControl.BLOCK)
        self._handles.append(self._pub_events)
        try:
            paused = client.status(timeout=self.timeout).paused
            self._was_running = self.lockstep and not paused
            self._events_seen = client.event_count
            if self.lockstep:
                client.sim("pause")
                self._state = self._wait_state(lambda s: s.paused, "to pause")
            else:
                self._states.clear()
                self._state = self._wait_state(lambda s: True, "with a state")
            if reset:
                client.sim("reset")
                self._state = self._wait_state(lambda s: s.steps == 0 and (s.paused or not self.lockstep), "to reset")
            self._events_seen = client.event_count  # what happened before the start is not the mission's
            # Nor the node's records up to its own pause or reset. Those may reach us after the state that
            # followed them (zenoh runs each subscriber's callbacks on its own thread), so they are skipped as
            # they come, in the order the node published them, rather than cleared here.
            self._preamble = "reset" if reset else "pause" if self.lockstep else None
            self._missed0 = self._state.missed_deadlines
        except BaseException:
            self.close()
            raise

    # ---- what the node tells ----------------------------------------------------------------------------
    def _on_applied(self, sample: Any) -> None:  # zenoh's thread: copy, flag, nothing else
        with self._applied_lock:
            self._applied.append(sample.payload.to_bytes())
        self._applied_new.set()

    def _on_state(self, sample: Any) -> None:  # zenoh's thread: every state, kept until a step takes it
        self._states.append(sample.payload.to_bytes())
        self._states_new.set()

    def _wait_state(self, ok: Any, what: str) -> bus.State:
        """The first state received (kept since the last step) for which ``ok(state)``, dropping those before
        it; :class:`LockstepLost` after ``timeout``."""
        deadline = time.monotonic() + self.timeout
        while True:
            self._states_new.clear()
            while self._states:
                st = bus.decode(self._states.popleft(), bus.State)
                if ok(st):
                    return st
            if time.monotonic() > deadline:
                raise LockstepLost(f"the sim node did not answer {what} within {self.timeout:g} s")
            self._states_new.wait(0.005)

    def _fold_events(self) -> None:
        """The node's events since the last call: the grasp's to :attr:`grasp_log`, first contacts per body."""
        for k, e in self.client.events_since(self._events_seen):
            self._events_seen = k
            if e.source != "sim":
                continue
            kind = self._kinds.get(e.what)
            if kind is not None:
                self.grasp_log.append((float(e.t), kind, e.detail))
            else:
                mission_mod.note_first_contact(self._seen, e)

    @property
    def t(self) -> float:
        return float(self._state.t)

    @property
    def grasped(self) -> bool:
        return bool(self._state.grasped)

    @property
    def missed_deadlines(self) -> int:
        """The node's missed deadlines since the mission began."""
        return int(self._state.missed_deadlines) - self._missed0

    def state(self) -> bus.State:
        """The state at the end of the last step."""
        return self._state

    def gripper_reference(self) -> bus.Pose:
        """The controller's gripper reference now (the state's ``gripper_reference``). A keypoints command sent
        since that state would have changed it: asking then is a mistake of the mission's (RuntimeError)."""
        if self._keypoints_since_state:
            raise RuntimeError("the gripper reference of the last state is stale: keypoints were sent since")
        p = self._state.gripper_reference
        if p is None:
            raise LockstepLost("the sim node's state has no gripper_reference (an older quadmanip?)")
        return p

    def _mirror_at(self) -> Any:
        """The mirror world at the last state's q, v (forward kinematics, the weld as the state says)."""
        m, d = self.mirror.model, self.mirror.data
        st = self._state
        d.time = st.t
        d.qpos[:] = st.q
        d.qvel[:] = st.v
        d.eq_active[self.mirror._weld] = 1 if st.grasped else 0
        mujoco.mj_kinematics(m, d)
        return self.mirror

    def body_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`DoorSimulation.body_spheres` at the last state. In lock step the node's own (``q/body_spheres``:
        its kinematics of that step, as the embedded run reads them, while the node waits); following a node
        that runs on, the mirror's at the state's q (MuJoCo's kinematics of a step are those of its start, so
        these are 1 ms ahead of the node's: the clearance differs by the body's motion in 1 ms)."""
        if not self.lockstep:
            return self._mirror_at().body_spheres()
        try:
            b = bus.query_one(self.client.session, bus.key_q_body_spheres(self.client.robot), bus.BodySpheres,
                              self.timeout)
        except TimeoutError:
            raise LockstepLost("the sim node did not answer q/body_spheres (not the door world, or gone)") from None
        if b.steps != self._state.steps:
            raise LockstepLost(f"the sim node's body spheres are of step {b.steps}, not {self._state.steps}: "
                               "another client moved its clock")
        return np.asarray(b.points, dtype=float).reshape(-1, 3), np.asarray(b.radii, dtype=float)

    def get_full_state(self) -> np.ndarray:
        """The mirror's full state at the last state (q, v, time and the weld: what a snapshot draws)."""
        return self._mirror_at().get_full_state()

    # ---- what the mission does ----------------------------------------------------------------------------
    def _take_applied(self) -> list[bus.AppliedCmd]:
        """The node's ``applied`` records received since the last call; ``cmd/sim`` ones are checked at once: in
        lock step only the mission's own step may move the node's clock."""
        with self._applied_lock:
            raws = list(self._applied)
            self._applied.clear()
        out = [bus.decode(raw, bus.AppliedCmd) for raw in raws]
        if self._preamble is not None:
            out = self._skip_preamble(out)
        if self.lockstep:
            for a in out:
                action = _sim_action(a)
                if action == "step" and not a.accepted:
                    raise LockstepLost(f"the sim node refused a step: {a.detail} (another client resumed it?)")
                if action == "step":
                    self._steps_applied += 1
                    if self._steps_applied > self._steps_sent:
                        raise LockstepLost("another client stepped the sim node: the mission's clock is not its own")
                elif action in ("resume", "reset") and a.accepted:
                    raise LockstepLost(f"another client sent {action} to the sim node: the mission's clock is not "
                                       "its own")
        return out

    def _skip_preamble(self, records: list[bus.AppliedCmd]) -> list[bus.AppliedCmd]:
        """``records`` less those up to and including the node's record of the mission's opening pause or
        reset (one stream keeps the node's order). A step's record also ends the opening: only the mission
        steps a node it paused, after its opening."""
        for i, a in enumerate(records):
            action = _sim_action(a)
            if action == self._preamble:
                self._preamble = None
                return records[i + 1:]
            if action == "step":
                self._preamble = None
                return records[i:]
        return []

    def _check_stop(self) -> None:
        ev = self.stop_requested
        if ev is not None and ev.is_set():
            raise MissionStopped("stopped by the operator")

    def step(self, n: int, every: int | None = None) -> list[bus.State]:
        """``n`` physics steps on the node (in lock step: one command; else: as the node runs them); returns the
        states it published on the way, one every ``every`` steps (default ``n``: the last), in order, and keeps
        the last as :meth:`state`. The node publishes them as it steps, so the mission reads one while the node
        computes the next. A followed node's states are whatever it published up to the step count reached
        (another client may have paused it off the grid). :attr:`stop_requested` ends a long one early."""
        n = int(n)
        every = n if every is None else int(every)
        if n <= 0 or every <= 0 or n % every:
            raise ValueError(f"step: n ({n}) must be a positive multiple of every ({every})")
        s0 = self._state.steps
        target = s0 + n
        got: dict[int, bus.State] = {}
        if self.lockstep:
            self._take_applied()  # anything another client did since the last step
            self._states.clear()
            self._steps_sent += 1
            self.client.sim("step", n=n)
        deadline = time.monotonic() + self.timeout * max(1.0, n / self.physics_hz)
        while target not in got:
            self._states_new.clear()
            if self.lockstep:
                self._take_applied()
            self._check_stop()
            beyond = None
            while self._states:
                raw = self._states.popleft()
                st = bus.decode(raw, bus.State)
                if not self.lockstep:  # a followed node may be paused for as long as it likes: it is alive
                    deadline = time.monotonic() + self.timeout
                if st.steps < s0:
                    raise LockstepLost(f"the sim node went back to step {st.steps} from {s0}: another client "
                                       "reset it")
                if self.lockstep and (not st.paused or st.steps > target):
                    raise LockstepLost(f"the sim node left lock step (paused {st.paused}, step {st.steps}, "
                                       f"expected {s0 + every}..{target}): another client resumed or stepped it")
                if st.steps > target:  # a followed node ran past: this state belongs to the next step
                    beyond = (raw, st)
                    break
                if st.steps > s0:
                    got.setdefault(st.steps, st)
            if beyond is not None:
                if got:
                    self._states.appendleft(beyond[0])  # the next step's first state
                else:
                    got[beyond[1].steps] = beyond[1]
                break
            if target in got:
                break
            if time.monotonic() > deadline:
                raise LockstepLost(f"the sim node did not reach step {target} within {self.timeout:g} s (stopped, "
                                   "or paused by another client)" if self.lockstep else
                                   f"no state from the sim node for {self.timeout:g} s: is it running?")
            self._states_new.wait(0.005)
        if self.lockstep:
            missing = [k for k in range(s0 + every, target + 1, every) if k not in got]
            if missing:
                raise LockstepLost(f"{len(missing)} of the node's states were lost on the bus (the first at step "
                                   f"{missing[0]}): the mission would not see them")
            out = [got[k] for k in range(s0 + every, target + 1, every)]
        else:
            out = [got[k] for k in sorted(got)]
        self._state = out[-1]
        self._keypoints_since_state = False
        self._fold_events()
        return out

    def send(self, kind: str, cmd: Any) -> None:
        """Publish a typed command and wait for the node's ``applied`` record of it (keypoints: the one with its
        ``id``, given one here); a refusal raises :class:`server.bus.CommandError` with the node's reason (as an
        embedded refusal does)."""
        self._take_applied()
        if isinstance(cmd, bus.KeypointsCmd) and not cmd.id:
            cmd = msgspec.structs.replace(cmd, id=uuid.uuid4().hex[:12])
        cmd = self.client.publish(cmd)
        mine = getattr(cmd, "id", "")
        if kind == "keypoints":
            self._keypoints_since_state = True
        deadline = time.monotonic() + self.timeout
        while True:
            for a in self._take_applied():
                if a.kind != kind:
                    continue
                if mine and _decoded(a, bus.KeypointsCmd, "id") not in (None, mine):
                    continue  # another client's keypoints (a record without a readable command may be ours)
                if not a.accepted:
                    raise bus.CommandError(a.detail)
                return
            if time.monotonic() > deadline:
                raise LockstepLost(f"the sim node did not apply the {kind} command within {self.timeout:g} s")
            self._applied_new.clear()
            self._applied_new.wait(0.005)

    def event(self, level: str, what: str, detail: str = "") -> bus.Event:
        """Publish the mission's own event (its progress) on ``events``."""
        ev = bus.Event(t=self.t, level=level, what=what, detail=detail, source=self.source, step=self._state.steps)
        self._pub_events.put(bus.encode(ev))
        return ev

    def settle(self, seconds: float = 0.2) -> None:
        """Fold events that may still be on their way (before the report is made)."""
        time.sleep(seconds)
        self._fold_events()

    def close(self) -> None:
        """Resume the node if it was running before the mission; undeclare what this world declared."""
        if self._closed:
            return
        self._closed = True
        try:
            if getattr(self, "_was_running", False):
                self.client.sim("resume")
        except Exception:
            pass
        bus.undeclare_all(self._handles)
        self._handles.clear()


def run_on_bus(args: Any, progress: bool, outputs: Any) -> int:
    """``quadmanip mission door --connect EP ...``: the mission against the node on the bus, in lock step (or
    following its clock with ``--follow``);
    ``outputs(mission, report)`` writes the plot, snapshots and report (as for an embedded run) and gives the
    exit status. 2 when it cannot start (no session, no sim node, not the door world, no plan)."""
    import sys

    from server.door_mission import DoorMission

    def fail(msg: str) -> int:
        print(f"quadmanip mission door: {msg}", file=sys.stderr)
        return 2

    try:
        client = mission_mod.mission_client(args, "door")
    except mission_mod.BusUnavailable as e:
        return fail(str(e))
    with client:
        try:
            client.wait_for_sim(timeout=20.0)
        except TimeoutError as e:
            return fail(str(e))
        rec = None
        world = None
        try:
            rec = mission_mod.start_bus_recorder(client, args, {"mission": "door",
                                                                "lockstep": not getattr(args, "follow", False)})
            try:
                world = BusDoorWorld(client, reset=not getattr(args, "no_reset", False),
                                     lockstep=not getattr(args, "follow", False))
                mission = DoorMission(remote=world, snapshots=getattr(args, "snapshots", None), progress=progress)
            except (mission_mod.MissionError, LockstepLost, TimeoutError) as e:  # not the door world; no answer
                return fail(str(e))
            except ValueError as e:  # the node's door: one the planner cannot plan for, or bad parameters
                return fail(f"cannot run on the sim node's door: {e}")
            report = mission.run()
        finally:
            if rec is not None:
                rec.close()  # before the node is resumed: the recording ends with the mission
            if world is not None:
                world.close()
        report = mission_mod.fail_if_recording_failed(report, None if rec is None else rec.sink)
        return outputs(mission, report)
