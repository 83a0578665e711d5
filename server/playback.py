"""Playing a recording back on the bus, re-simulating it (``--verify``), and branching off it.

``quadmanip play FILE``: the recorded ``state``, ``plan`` and ``events`` messages go back on the bus under
their original key expressions, at their original sim-time spacing scaled by ``--speed``. Every republished
state carries ``"source": "playback"``; the player also publishes :class:`server.bus.PlaybackStatus` on
``quadmanip/{r}/playback`` (10 Hz and on every change: file, shown sim time ``t``, the range ``t_start`` ..
``t_end``, ``speed``, ``paused``) so that the UI can show a timeline slider, and it answers ``q/model`` (the
recorded scene) and ``q/status`` like a sim node. It is controlled on ``quadmanip/{r}/cmd/playback`` with
:class:`server.bus.PlaybackCmd` (``pause``, ``resume``, ``seek`` to ``t``, ``speed``, ``takeover``);
``cmd/sim`` ``pause``/``resume``/``speed``/``reset`` (= seek to the start) work too, so the UI's ordinary
buttons drive a playback.

``quadmanip play FILE --verify``: a new ``Simulation`` is built from the recording's metadata, set to the
recorded initial full MuJoCo state, and stepped; every recorded applied command (``applied`` channel) is
applied at its recorded sim time, and the re-simulated ``q``, ``v`` are compared with every recorded state
(and the whole MuJoCo state with every recorded full state). MuJoCo is deterministic for the same model,
state and inputs, the controller is deterministic, and the JSON numbers round-trip exactly (msgspec writes
the shortest decimal that parses back to the same float64), so the default tolerance is 0: bit-exact.

Branching (:func:`branch`): from any sim time of a recording, a Simulation at exactly that state: restore the
last recorded full state at or before that time, then re-simulate the recorded commands up to it.
"""

from __future__ import annotations

import json
import math
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import msgspec
import numpy as np

from server import bus
from server import recorder as rec
from server.bus import AppliedCmd, FullState, PlaybackCmd, PlaybackStatus
from server.recorder import RecordedMessage

REPUBLISHED = ("state", "plan", "events")
COMMAND_TYPES = bus.COMMAND_TYPES


# ----------------------------------------------------------------------------------------------------------------
# A loaded recording
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class Entry:
    """One message of a recording on its timeline.

    ``tau`` is the timeline time: the sim time, plus the sim time lost at every reset (a reset turns the sim
    clock back), so that it never decreases in file order. ``t`` is the message's sim time, ``obj`` the
    decoded message (:class:`server.bus.State`, :class:`FullState`, :class:`AppliedCmd`; ``None`` for plans
    and events, which are republished as recorded)."""

    tau: float
    kind: str
    t: float
    msg: RecordedMessage
    obj: Any = None


CLOCK_KINDS = ("state", "fullstate", "applied")


@dataclass
class Recording:
    """A recording read into memory: its timeline (file order) and its metadata."""

    path: str
    robot: str
    metadata: dict[str, Any]
    initial: FullState | None
    entries: list[Entry]
    model: bus.ModelDescription | None
    status: bus.Status | None
    complete: bool
    stopped_by: str
    sequences: dict[str, list[int]] = field(default_factory=dict)
    damaged: list[str] = field(default_factory=list)  # damaged parts skipped when reading (ReadResult.damaged)

    def of(self, kind: str) -> list[Entry]:
        """The entries of one kind (state, plan, events, applied, fullstate), in file order."""
        return [e for e in self.entries if e.kind == kind]

    @property
    def t_start(self) -> float:
        """Timeline time of the first state."""
        return next((e.tau for e in self.entries if e.kind == "state"), 0.0)

    @property
    def t_end(self) -> float:
        """Timeline time of the last state."""
        return next((e.tau for e in reversed(self.entries) if e.kind == "state"), 0.0)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Recording":
        """Read ``path`` (a finished recording or one cut short by a crash)."""
        res = rec.read_recording(path)
        meta = rec.recording_metadata(res)
        robot = str(meta.get("robot", bus.DEFAULT_ROBOT))
        types = {"state": bus.State, "fullstate": FullState, "applied": AppliedCmd}
        entries: list[Entry] = []
        model = status = None
        seqs: dict[str, list[int]] = {}
        offset, last_t, last_tau = 0.0, None, 0.0
        for m in res.messages:
            split = rec.split_key(m.topic)
            if split is None or split[0] != robot:
                continue
            kind = split[1]
            seqs.setdefault(kind, []).append(m.sequence)
            if kind == "q/model":
                model = bus.decode(m.data, bus.ModelDescription)
                continue
            if kind == "q/status":
                status = bus.decode(m.data, bus.Status)
                continue
            if kind in CLOCK_KINDS:
                obj = bus.decode(m.data, types[kind])
                t = float(obj.t)
                if last_t is not None and t < last_t - 1e-9:  # a reset turned the clock back
                    offset += last_t - t
                last_t = t
                last_tau = max(last_tau, t + offset)
                entries.append(Entry(t + offset, kind, t, m, obj))
            elif kind in ("plan", "events"):
                entries.append(Entry(last_tau, kind, m.sim_t, m))
        return cls(os.fspath(path), robot, meta, rec.initial_full_state(res), entries, model, status,
                   res.complete, res.stopped_by, seqs, list(res.damaged))


# ----------------------------------------------------------------------------------------------------------------
# Re-simulation
# ----------------------------------------------------------------------------------------------------------------


def simulation_from_metadata(meta: dict[str, Any], where: str = "the simulation metadata") -> Any:
    """A fresh simulation built as a :func:`server.recorder.simulation_metadata` entry describes it (a
    recording's, or a sim node's ``q/model`` ``simulation``): its class (only quadmanip's), start, door and robot
    parameters, rates, safety settings and controller class. ``where`` names the source in errors."""
    import importlib

    import models
    from server.sim_node import Simulation

    rp = {k: tuple(v) if isinstance(v, list) else v for k, v in meta.get("robot", {}).items()}
    robot = models.RobotParams(**rp) if rp else None
    door = models.DoorParams(**meta["door"]) if meta.get("door") else None

    def named_class(what: str, name: str, packages: tuple[str, ...]) -> Any:
        """The class ``module:qualname`` a recording names; a recording is data: only quadmanip's code."""
        mod, _, qual = name.partition(":")
        if not mod.startswith(packages):
            raise ValueError(f"{where}: {what} class {name!r} is not one of quadmanip's")
        return getattr(importlib.import_module(mod), qual)

    cls: Any = Simulation
    name = str(meta.get("class", ""))
    if name and name != "server.sim_node:Simulation":
        cls = named_class("simulation", name, ("server.",))
    kw: dict[str, Any] = {}
    if "start" in meta:
        kw["start"] = tuple(float(v) for v in meta["start"])
    path = str(meta.get("controller", ""))
    if path and not path.startswith("control.wbc:"):
        kw["controller"] = named_class("controller", path, ("server.", "control."))(robot)
    return cls(door=door, robot=robot, physics_hz=float(meta.get("physics_hz", 1000.0)),
               control_every=int(meta.get("control_every", 2)), robot_name=meta.get("robot_name"),
               max_failed_ticks=int(meta.get("max_failed_ticks", 3)),
               hold_on_operator_loss=bool(meta.get("hold_on_operator_loss", True)), **kw)


def make_simulation(recording: Recording) -> Any:
    """A fresh ``server.sim_node.Simulation`` configured as the recorded one: from the ``simulation`` entry of
    the ``quadmanip`` metadata (its class, e.g. the door mission's ``DoorSimulation`` with its grasp weld and
    its controller options, and start; door and robot parameters, rates, controller class), else from the
    recorded ``q/model`` (door parameters, rates) and ``q/status`` with default robot parameters."""
    import dataclasses

    import models
    from server.sim_node import Simulation

    meta = recording.metadata.get("simulation")
    if not isinstance(meta, dict) and recording.model is not None and recording.model.simulation:
        meta = recording.model.simulation  # a bus recording: the sim node describes itself in q/model
    if isinstance(meta, dict):
        return simulation_from_metadata(meta, str(recording.path))
    m = recording.model
    if m is None:
        raise ValueError(f"{recording.path}: neither simulation metadata nor a q/model message: cannot rebuild the simulation")
    known = {f.name for f in dataclasses.fields(models.DoorParams)}
    door = models.DoorParams(**{k: v for k, v in m.door.items() if k in known}) if m.door else None
    hold = recording.status.hold_on_operator_loss if recording.status is not None else True
    return Simulation(door=door, physics_hz=m.physics_hz, control_every=max(1, int(round(m.physics_hz / m.control_hz))),
                      robot_name=m.robot, hold_on_operator_loss=hold)


def cut_short(stopped_by: str) -> bool:
    """Whether a recording's reading stopped where the file simply ends (a crash or a kill cut it short: no
    footer, or the last record unfinished), rather than at damaged data (a CRC or decompression error)."""
    return stopped_by == "no footer" or stopped_by.startswith(("EndOfFile", "error: unpack requires"))


def _apply(sim: Any, a: AppliedCmd) -> None:
    """Apply a recorded command: decode the typed command exactly as recorded and ``sim.apply`` it."""
    typ = COMMAND_TYPES.get(a.kind)
    if typ is None:
        raise ValueError(f"recorded command of unknown kind {a.kind!r} at t = {a.t}")
    sim.apply(bus.decode(a.cmd, typ))


@dataclass
class VerifyReport:
    """Result of :func:`verify`: ``ok`` when the largest divergence is within ``tolerance``."""

    ok: bool
    tolerance: float
    max_divergence: float  # max |q_rec - q_sim|, |v_rec - v_sim| over all compared states (inf if a time differed)
    worst_t: float | None
    worst_field: str
    states_compared: int
    fullstates_compared: int
    fullstate_max_divergence: float
    commands_applied: int
    sim_seconds: float
    wall_s: float
    problems: list[str]
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(self.__dict__, default=float)


def _step_to(sim: Any, t: float) -> None:
    """Step ``sim`` until its sim time is at least ``t``."""
    while rec.sim_time(sim) < t:
        before = rec.sim_time(sim)
        sim.step()
        if not rec.sim_time(sim) > before:
            raise RuntimeError(f"the simulation did not advance from t = {before} (paused?)")


def _diff(a: Any, b: Any) -> tuple[float, int]:
    """Largest absolute difference of two vectors and its index (inf when the lengths differ or a value is
    NaN on one side only; equal values, NaN on both sides included, count 0)."""
    x = np.asarray(a, dtype=float).ravel()
    y = np.asarray(b, dtype=float).ravel()
    if x.shape != y.shape:
        return math.inf, -1
    if x.size == 0:
        return 0.0, -1
    with np.errstate(invalid="ignore"):
        d = np.abs(x - y)
    same = (x == y) | (np.isnan(x) & np.isnan(y))
    d[same] = 0.0
    d[np.isnan(d)] = math.inf
    i = int(np.argmax(d))
    return float(d[i]), i


def _start_index(r: Recording) -> int:
    """Index of the first entry after the recording's initial full state (the first ``fullstate``)."""
    for i, e in enumerate(r.entries):
        if e.kind == "fullstate":
            return i + 1
    return 0


def _is_reset(e: Entry) -> bool:
    return e.kind == "applied" and e.obj.accepted and e.obj.kind == "sim" and b'"reset"' in bytes(e.obj.cmd)


def _segments(entries: list[Entry]) -> list[list[Entry]]:
    """The re-simulation schedule: the entries between two resets, each segment sorted by sim time with
    states and full states before the commands of the same time (a state at t is taken after the step that
    ends at t; a command applied at t acts on the step that starts at t), and the reset that ends a segment
    last. A sim node may publish a command's ``applied`` record after the next state, and a reset's full
    state before the reset's ``applied`` record: this schedule does not depend on either."""
    segs: list[list[Entry]] = [[]]
    ends: list[Entry | None] = [None]
    pending: list[Entry] = []
    for e in entries:
        if e.kind not in CLOCK_KINDS or (e.kind == "applied" and not e.obj.accepted):
            continue
        if _is_reset(e):
            ends[-1] = e
            segs.append(list(pending))
            ends.append(None)
            pending = []
            continue
        if e.kind == "fullstate" and e.obj.reason == "reset" and segs[-1]:
            pending.append(e)  # published before its reset's applied record
            continue
        segs[-1].append(e)
    rank = {"fullstate": 0, "state": 0, "applied": 1}
    out = []
    for seg, end in zip(segs, ends):
        seg = sorted(seg, key=lambda e: (e.t, rank[e.kind]))
        out.append(seg + ([end] if end is not None else []))
    return out


def _reset_time(seg: list[Entry]) -> float:
    """Sim time at which the reset that ends ``seg`` was applied: its own ``t`` (the sim time before the reset,
    as the sim node stamps it). Only a recording made before resets were stamped so (their ``t`` is 0, earlier
    than what preceded them) falls back to the time of the segment's last entry."""
    t = seg[-1].t
    before = seg[-2].t if len(seg) > 1 else 0.0
    return t if t >= before else before


def verify(path: str | os.PathLike | Recording, tolerance: float = 0.0,
           simulation_factory: Callable[[Recording], Any] | None = None) -> VerifyReport:
    """Re-simulate a recording and compare it with what was recorded.

    The simulation starts from the recorded initial full state (``mj_setState``); then the recording is
    walked in file order (the order in which things happened): an accepted applied command is applied once
    the sim time reaches its recorded time, and at every recorded state the re-simulated ``q`` and ``v`` are
    compared with the recorded ones, at every recorded full state the whole MuJoCo state. ``max_divergence``
    is the largest absolute difference of q or v. ``ok`` when it is <= ``tolerance`` and no other check failed:
    no gaps in the channels' sequence numbers (deleted messages), the first full state message equal to the
    ``initial_state`` metadata, every recorded sim time reached exactly, every full state within tolerance.
    """
    t0 = time.perf_counter()
    r = path if isinstance(path, Recording) else Recording.load(path)
    problems: list[str] = []
    if r.initial is None:
        raise ValueError(f"{r.path}: no initial full state in the recording; it cannot be re-simulated")
    for suffix in ("state", "applied", "fullstate"):
        seq = r.sequences.get(suffix, [])
        if seq and seq != list(range(seq[0], seq[0] + len(seq))):
            missing = sorted(set(range(seq[0], seq[-1] + 1)) - set(seq))
            problems.append(f"{suffix}: messages missing or out of order (sequence gaps {missing[:5]})")
    notes: list[str] = []
    if r.damaged:
        problems.append(f"the recording is damaged: {'; '.join(r.damaged)} skipped (read around); what is left "
                        "cannot be re-simulated as recorded")
    elif not r.complete:
        if cut_short(r.stopped_by):
            notes.append(f"the recording ends early ({r.stopped_by}): it was cut short, e.g. by a crash; what it "
                         f"holds, up to t = {r.t_end:g} s, is verified")
        else:
            problems.append(f"the recording is damaged ({r.stopped_by}): only what precedes the damage, up to "
                            f"t = {r.t_end:g} s, could be read")
    start = _start_index(r)
    segments = _segments(r.entries[start:])
    sim = (simulation_factory or make_simulation)(r)
    n_states = n_fs = n_cmd = 0
    mid_session = False
    if start:
        first = r.entries[start - 1].obj
        d, i = _diff(first.state, r.initial.state)
        if d != 0.0 or first.t != r.initial.t:
            problems.append(f"the first full state differs from the initial_state metadata (index {i}, by {d:g})")
        mid_session = getattr(first, "reason", "") == "periodic"
    if mid_session and len(segments) > 1:
        # a reset later on (a mission on the bus resets the node it joined): from there the run is defined
        reset = segments[0][-1]
        notes.append(f"the recording starts mid-session (at t = {first.t:g} s); verified from its first reset on "
                     f"(the {_reset_time(segments[0]) - first.t:g} s of sim time before it are not: the "
                     "controller's state then is not in the recording)")
        _apply(sim, reset.obj)
        n_cmd += 1
        segments = segments[1:]
    else:
        if mid_session:
            problems.append(f"the recording starts mid-session (its first full state, at t = {first.t:g} s, is a "
                            "periodic one): the controller's state at that time is not in it, so it cannot be "
                            "re-simulated exactly; start the recorder before the sim, or branch with exact=False")
        sim.set_full_state(np.asarray(r.initial.state, dtype=float))
        if rec.sim_time(sim) != r.initial.t:
            problems.append(f"restored sim time {rec.sim_time(sim)} differs from the recorded initial time "
                            f"{r.initial.t}")
    t_init = rec.sim_time(sim)
    worst, worst_t, worst_field = 0.0, None, ""
    fs_worst = 0.0
    stop = False
    for seg in segments:
        for e in seg:
            when = _reset_time(seg) if _is_reset(e) else e.t  # must be a step time of the simulation
            try:
                _step_to(sim, when)
            except RuntimeError as err:
                problems.append(f"re-simulation stopped at t = {rec.sim_time(sim)}: {err}")
                stop = True
                break
            if rec.sim_time(sim) != when:
                problems.append(f"recorded {e.kind} at t = {when!r} but the simulation steps to {rec.sim_time(sim)!r}")
                stop = True
                break
            if e.kind == "applied":
                try:
                    _apply(sim, e.obj)
                    n_cmd += 1
                except ValueError as err:
                    problems.append(f"command {e.obj.kind} accepted at t = {e.t} is refused now: {err}")
            elif e.kind == "state":
                now = sim.state()
                for name in ("q", "v"):
                    d, i = _diff(getattr(e.obj, name), getattr(now, name))
                    if d > worst:
                        worst, worst_t, worst_field = d, e.t, f"{name}[{i}]"
                n_states += 1
            else:
                d, i = _diff(e.obj.state, sim.get_full_state())
                fs_worst = max(fs_worst, d)
                if d > tolerance and len(problems) < 20:
                    problems.append(f"full state at t = {e.t} differs by {d:g} at index {i}")
                n_fs += 1
        if stop:
            worst = math.inf
            break
    if n_states == 0:
        problems.append("no recorded state to compare with")
    ok = not problems and worst <= tolerance
    recorded = r.metadata.get("software", {}).get("source_digest") if isinstance(r.metadata.get("software"), dict) else None
    if recorded and recorded != rec.source_digest():
        notes.append(f"recorded with other simulation sources (digest {recorded}, now {rec.source_digest()}): "
                     "a divergence may come from the code, not from the recording")
    return VerifyReport(ok, tolerance, worst, worst_t, worst_field, n_states, n_fs, fs_worst, n_cmd,
                        rec.sim_time(sim) - t_init, time.perf_counter() - t0, problems, notes)


def branch(path: str | os.PathLike | Recording, tau: float, exact: bool = True,
           simulation_factory: Callable[[Recording], Any] | None = None) -> Any:
    """A Simulation at timeline time ``tau`` of a recording (the sim time when no reset happened), ready to
    continue live (an operator's commands, a sim node).

    ``exact`` (default): restore the initial full state and re-simulate the recorded commands up to ``tau``,
    exactly as :func:`verify` does; physics, plan and controller are then those of the recorded session at
    ``tau`` (the cost is re-simulating ``tau`` seconds). ``exact=False``: restore the last recorded full state
    at or before ``tau`` (every 0.1 s) and stop there: the physics state is the recorded one at that time,
    the controller starts afresh holding the current pose (``Simulation.set_full_state``), no plan.
    ``tau`` outside the recording is refused with a ValueError."""
    r = path if isinstance(path, Recording) else Recording.load(path)
    if r.initial is None:
        raise ValueError(f"{r.path}: no initial full state in the recording; cannot branch")
    if not math.isfinite(tau) or tau < r.initial.t or tau > max(r.t_end, r.initial.t):
        raise ValueError(f"branch time {tau} is outside the recording ({r.initial.t} .. {r.t_end} s)")
    sim = (simulation_factory or make_simulation)(r)
    if not exact:
        ck = r.initial
        for e in r.entries:
            if e.tau > tau:
                break
            if e.kind == "fullstate":
                ck = e.obj
        sim.set_full_state(np.asarray(ck.state, dtype=float))
        return sim
    sim.set_full_state(np.asarray(r.initial.state, dtype=float))
    offset = 0.0
    for seg in _segments(r.entries[_start_index(r):]):
        for e in seg:
            if e.tau > tau:
                _step_to(sim, tau - offset - 1e-9)  # 1e-9: the offset's rounding must not cost a step
                return sim
            offset = e.tau - e.t
            if e.kind == "applied":
                _step_to(sim, _reset_time(seg) if _is_reset(e) else e.t)
                _apply(sim, e.obj)
    _step_to(sim, tau - offset - 1e-9)
    return sim


# ----------------------------------------------------------------------------------------------------------------
# Playback on the bus
# ----------------------------------------------------------------------------------------------------------------


def mark_playback(data: bytes, source: str = "playback") -> bytes:
    """A state's JSON with ``"source": source`` set (inserted as the first field, or replaced). A live state
    as msgspec writes it carries ``"source":"live"`` once: that is replaced in the bytes; anything else with
    a ``"source"`` is decoded and re-encoded."""
    live = b'"source":"live"'
    if data.count(live) == 1 and data.count(b'"source"') == 1:
        return data.replace(live, b'"source":' + msgspec.json.encode(source))
    if b'"source"' in data:
        d = msgspec.json.decode(data)
        d["source"] = source
        return msgspec.json.encode(d)
    return b'{"source":"' + source.encode() + b'",' + data.lstrip()[1:]


class Player:
    """Republishes a :class:`Recording` on a Zenoh ``session`` with its original timing.

    The timeline is the recording's sim time: the player shows sim time ``t`` = ``t_cursor + speed * (wall -
    wall_cursor)`` and publishes every message whose sim time has been reached. Commands arrive on
    ``cmd/playback`` (and ``cmd/sim``); Zenoh callbacks only enqueue them (and the queries) for the player
    thread, which does all publishing and replying. ``on_takeover(sim)``, if given, receives the branched
    Simulation when an operator takes over. At the end the player waits (``finished`` in its status) for a
    seek, a resume (from the start) or a takeover; with ``once`` it stops there, with ``loop`` it starts again.
    """

    def __init__(self, session: Any, recording: Recording, robot: str | None = None, speed: float = 1.0,
                 loop: bool = False, on_takeover: Callable[[Any], None] | None = None,
                 simulation_factory: Callable[[Recording], Any] | None = None, once: bool = False) -> None:
        if not (math.isfinite(speed) and bus.SPEED_RANGE[0] <= speed <= bus.SPEED_RANGE[1]):
            raise ValueError(f"speed {speed} is out of range {bus.SPEED_RANGE}")
        self.session = session
        self.rec = recording
        self.robot = bus._check_robot(robot or recording.robot)
        self.speed = float(speed)
        self.loop = loop
        self.once = once
        self.paused = False
        self.finished = False
        self.source = "playback"
        self.on_takeover = on_takeover
        self.simulation_factory = simulation_factory
        self.taken_over: Any = None
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._timeline = [(e.tau, e.kind, e.msg) for e in recording.entries if e.kind in REPUBLISHED]
        self._times = [x[0] for x in self._timeline]
        self.t = recording.t_start
        self._i = 0
        self.published = 0
        self._thread: threading.Thread | None = None
        self._decls: list[Any] = []

    # -- zenoh side: enqueue only ---------------------------------------------------------------------------

    def start(self) -> "Player":
        """Declare publishers, subscribers and queryables; start the player thread."""
        s = self.session
        self._pubs = {k: s.declare_publisher(rec.key(self.robot, k)) for k in REPUBLISHED + ("playback",)}
        inbox = self._inbox

        def on_cmd(sample: Any) -> None:
            inbox.put(("cmd", str(sample.key_expr), sample.payload.to_bytes()))

        def on_query(query: Any) -> None:
            inbox.put(("query", str(query.key_expr), query))

        self._decls = [s.declare_subscriber(rec.key(self.robot, "cmd/playback"), on_cmd),
                       s.declare_subscriber(rec.key(self.robot, "cmd/sim"), on_cmd),
                       s.declare_queryable(rec.key(self.robot, "q/model"), on_query),
                       s.declare_queryable(rec.key(self.robot, "q/status"), on_query)]
        self._thread = threading.Thread(target=self._run, name="player", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the player thread and undeclare everything."""
        self._stop.set()
        self._inbox.put(("stop", "", None))
        if self._thread is not None:
            self._thread.join(timeout=5)
        bus.undeclare_all(self._decls + list(getattr(self, "_pubs", {}).values()))
        self._decls = []
        self._pubs = {}

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the playback finished (not looping) or was stopped; True if it did."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    # -- player thread --------------------------------------------------------------------------------------

    def _status(self) -> PlaybackStatus:
        return PlaybackStatus(file=os.path.basename(self.rec.path), t=self.t, t_start=self.rec.t_start,
                              t_end=self.rec.t_end, speed=self.speed, paused=self.paused, source=self.source,
                              finished=self.finished)

    def _publish_status(self) -> None:
        self._pubs["playback"].put(bus.encode(self._status()))

    def _publish(self, kind: str, m: RecordedMessage) -> None:
        data = mark_playback(m.data) if kind == "state" else m.data
        self._pubs[kind].put(data)
        self.published += 1

    def seek(self, t: float) -> None:
        """Move the cursor to sim time ``t`` (clamped to the recording) and publish the plan active then and
        the state at ``t``, so that a viewer shows that moment at once."""
        import bisect

        t = min(max(t, self.rec.t_start), self.rec.t_end)
        self.t = t
        self._i = bisect.bisect_right(self._times, t + 1e-9)  # a state at 0.1000000000000001 is 'at 0.1'
        last_plan = last_state = None
        for j in range(self._i - 1, -1, -1):
            _, k, m = self._timeline[j]
            if k == "state" and last_state is None:
                last_state = m
            elif k == "plan" and last_plan is None:
                last_plan = m
            if last_state is not None and last_plan is not None:
                break
        if last_plan is not None:
            self._publish("plan", last_plan)
        if last_state is not None:
            self._publish("state", last_state)
        self.finished = False

    def _handle(self, kind: str, topic: str, payload: Any) -> None:
        if kind == "query":
            q = payload
            try:
                if topic.endswith("/q/model") and self.rec.model is not None:
                    q.reply(rec.key(self.robot, "q/model"), bus.encode(self.rec.model))
                elif topic.endswith("/q/status"):
                    q.reply(rec.key(self.robot, "q/status"), bus.encode(self._playback_node_status()))
            finally:
                q.drop()
            return
        try:
            if topic.endswith("/cmd/playback"):
                cmd = bus.decode(payload, PlaybackCmd)
            else:
                sc = bus.parse_command("sim", payload)
                mapping = {"pause": "pause", "resume": "resume", "speed": "speed", "reset": "seek", "step": "step"}
                cmd = PlaybackCmd(mapping[sc.action], t=self.rec.t_start if sc.action == "reset" else None,
                                  speed=sc.speed if sc.action == "speed" else None)
            self.command(cmd)
        except (ValueError, msgspec.DecodeError, msgspec.ValidationError) as e:
            ev = bus.Event(t=self.t, level="error", what="playback command refused", detail=str(e), source="playback")
            self._pubs["events"].put(bus.encode(ev))

    def _playback_node_status(self) -> bus.Status:
        st = self.rec.status
        base = dict(robot=self.robot, t=self.t, mode="playback", paused=self.paused, estop=False, speed=self.speed,
                    fast=False, physics_hz=st.physics_hz if st else 0.0, control_hz=st.control_hz if st else 0.0,
                    state_hz=st.state_hz if st else 100.0, source="playback")
        return bus.Status(**base)

    def command(self, cmd: PlaybackCmd) -> None:
        """Apply a playback command (from the player thread; raises ValueError naming a bad field)."""
        a = cmd.action
        if a == "pause":
            self.paused = True
        elif a == "resume":
            self.paused = False
            if self.finished:
                self.seek(self.rec.t_start)
        elif a == "seek":
            if cmd.t is None or not math.isfinite(cmd.t):
                raise ValueError("playback seek needs a finite 't' (sim seconds)")
            self.seek(cmd.t)
        elif a == "speed":
            if cmd.speed is None or not math.isfinite(cmd.speed) or not bus.SPEED_RANGE[0] <= cmd.speed <= bus.SPEED_RANGE[1]:
                raise ValueError(f"playback speed must be within {bus.SPEED_RANGE}, got {cmd.speed!r}")
            self.speed = float(cmd.speed)
        elif a == "step":
            if self._i < len(self._timeline):
                self.t = self._timeline[self._i][0]
                self._emit_due()
        elif a == "takeover":
            t = self.t if cmd.t is None else cmd.t
            if not math.isfinite(t):
                raise ValueError("playback takeover needs a finite 't'")
            self.paused = True
            if self.rec.initial is None:
                raise ValueError("this recording has no full MuJoCo state: it cannot be taken over")
            sim = branch(self.rec, min(max(t, self.rec.initial.t), self.rec.t_end),
                         simulation_factory=self.simulation_factory)
            self.taken_over = sim
            self.source = "live"
            self._publish_status()
            if self.on_takeover is not None:
                self.on_takeover(sim)
            self._stop.set()
        else:
            raise ValueError(f"unknown playback action {a!r}; expected pause, resume, seek, speed, step, takeover")
        self._publish_status()

    def _emit_due(self) -> None:
        """Publish the entries up to the cursor; at the end, the ones after the last state too (a command's
        applied record, its plan or event, can come after it)."""
        end = self.t >= self.rec.t_end
        while self._i < len(self._timeline) and (end or self._timeline[self._i][0] <= self.t):
            _, k, m = self._timeline[self._i]
            self._publish(k, m)
            self._i += 1

    def _run(self) -> None:
        wall0, t0 = time.monotonic(), self.t
        next_status = 0.0
        self._emit_due()
        while not self._stop.is_set():
            now = time.monotonic()
            if not self.paused and not self.finished:
                self.t = min(t0 + (now - wall0) * self.speed, self.rec.t_end)
                self._emit_due()
                if self._i >= len(self._timeline):
                    if self.loop:
                        self.seek(self.rec.t_start)
                        wall0, t0 = time.monotonic(), self.t
                    else:
                        self.finished = True
                        self._publish_status()
                        if self.once:
                            return
            if now >= next_status:
                self._publish_status()
                next_status = now + 0.1
            # wait for the next message, a command, or the next status
            wait = next_status - now
            if not self.paused and self._i < len(self._timeline):
                wait = min(wait, (self._timeline[self._i][0] - self.t) / self.speed)
            try:
                kind, topic, payload = self._inbox.get(timeout=max(0.0, wait))
            except queue.Empty:
                continue
            if kind == "stop":
                return
            was = (self.paused, self.speed)
            self._handle(kind, topic, payload)
            if kind == "cmd":  # re-anchor the wall clock at the cursor after any command
                wall0, t0 = time.monotonic(), self.t
                del was


# ----------------------------------------------------------------------------------------------------------------
# .viser export
# ----------------------------------------------------------------------------------------------------------------


def _cylinder_mesh(radius: float, half: float, n: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a closed cylinder of ``radius`` along z from -half to +half (n sides)."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    v = np.vstack([np.hstack([ring, np.full((n, 1), -half)]), np.hstack([ring, np.full((n, 1), half)]),
                   [[0.0, 0.0, -half], [0.0, 0.0, half]]])
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return v, np.asarray(f, dtype=np.uint32)


def export_viser(path: str | os.PathLike | Recording, out: str | os.PathLike, fps: float = 30.0) -> int:
    """Write a ``.viser`` 3D replay of a recording (viser's scene serializer): one frame per body posed from
    the recorded ``State.body_poses`` at ``fps``, carrying the body's geoms (boxes, spheres, cylinders and
    capsules; planes as a thin box). Opens in viser's static viewer without Python. Returns the frame count."""
    import viser

    r = path if isinstance(path, Recording) else Recording.load(path)
    if r.model is None:
        raise ValueError(f"{r.path}: no q/model message: the scene's geometry is unknown")
    if not (math.isfinite(fps) and 1.0 <= fps <= 240.0):
        raise ValueError(f"fps must be within 1..240, got {fps}")
    server = viser.ViserServer(host="127.0.0.1", port=bus.free_port(), verbose=False)
    try:
        ser = server.get_scene_serializer()
        frames: dict[str, Any] = {}
        for name in r.model.bodies:
            if name != "world":
                frames[name] = server.scene.add_frame(f"/{name}", show_axes=False)
        for k, g in enumerate(r.model.geoms):
            parent = "" if g.body == "world" else f"/{g.body}"
            node = f"{parent}/g{k}_{g.name or g.type}"
            color = tuple(int(255 * c) for c in (list(g.rgba) + [1, 1, 1])[:3])
            s = list(g.size) + [0.0, 0.0, 0.0]
            pose = dict(position=tuple(g.pos[:3]), wxyz=tuple(g.quat) if len(g.quat) == 4 else (1.0, 0, 0, 0))
            if g.type == "box":
                server.scene.add_box(node, color=color, dimensions=(2 * s[0], 2 * s[1], 2 * s[2]), **pose)
            elif g.type in ("sphere", "ellipsoid"):
                server.scene.add_icosphere(node, radius=s[0], color=color, **pose)
            elif g.type in ("cylinder", "capsule"):
                v, f = _cylinder_mesh(s[0], s[1])
                server.scene.add_mesh_simple(node, vertices=v, faces=f, color=color, **pose)
                if g.type == "capsule":
                    X = bus.matrix_from_pose(list(g.pos), list(pose["wxyz"]))
                    for sign, tag in ((1.0, "top"), (-1.0, "bottom")):
                        end = X[:3, 3] + sign * s[1] * X[:3, 2]
                        server.scene.add_icosphere(f"{node}_{tag}", radius=s[0], color=color, position=tuple(end))
            elif g.type == "plane":
                hx, hy = (s[0] or 10.0), (s[1] or 10.0)
                server.scene.add_box(node, color=color, dimensions=(2 * hx, 2 * hy, 0.002), **pose)
        states = r.of("state")
        n = 0
        if states:
            dt = 1.0 / fps
            next_tau = states[0].tau
            for e in states:
                if e.tau + 1e-9 < next_tau:
                    continue
                bp = e.obj.body_poses
                with server.atomic():
                    for i, name in enumerate(r.model.bodies):
                        h = frames.get(name)
                        if h is not None and len(bp) >= 7 * (i + 1):
                            h.position = tuple(bp[7 * i:7 * i + 3])
                            h.wxyz = tuple(bp[7 * i + 3:7 * i + 7])
                ser.insert_sleep(dt)
                next_tau += dt
                n += 1
        data = ser.serialize()
        with open(out, "wb") as fh:
            fh.write(data)
        return n
    finally:
        server.stop()


# ----------------------------------------------------------------------------------------------------------------
# CLI: quadmanip play
# ----------------------------------------------------------------------------------------------------------------


def add_arguments(parser: Any) -> None:
    """``quadmanip play`` options (the bus options come from :func:`server.bus.add_bus_arguments`)."""
    parser.add_argument("file", metavar="FILE.mcap", help="a recording")
    parser.add_argument("--speed", type=bus.speed_argument, default=1.0,
                        help="playback speed (x real time, default 1)")
    parser.add_argument("--verify", action="store_true",
                        help="re-simulate from the recorded initial state and commands and compare (no bus)")
    parser.add_argument("--tolerance", type=float, default=None,
                        help="largest accepted |q, v| divergence for --verify (default 0: bit-exact)")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--paused", action="store_true", help="start paused at the first state")
    parser.add_argument("--export-viser", metavar="OUT.viser", default=None,
                        help="write a .viser 3D replay of the recording (viser's static viewer) and exit")
    parser.add_argument("--once", action="store_true",
                        help="exit at the end (default: wait there for a seek, resume or takeover until Ctrl-C)")


def main(args: Any = None) -> int:
    """``quadmanip play FILE [--speed S] [--verify]``. With ``--verify``: print a JSON report, exit 0 when the
    re-simulation matches within the tolerance, 1 otherwise. Without: play on the bus until Ctrl-C/SIGTERM
    (``--once``: until the end); on ``takeover`` a live sim node continues from that state."""
    if args is None or isinstance(args, list):
        import argparse

        p = argparse.ArgumentParser(prog="quadmanip play", description="Play back or verify a quadmanip recording")
        bus.add_bus_arguments(p)
        add_arguments(p)
        args = p.parse_args(args)
    tolerance = getattr(args, "tolerance", None)
    if tolerance is not None and not args.verify:
        print("quadmanip play: --tolerance is the accepted divergence of --verify; give --verify too", file=sys.stderr)
        return 2
    if args.verify and getattr(args, "export_viser", None):
        print("quadmanip play: --verify and --export-viser are two runs: give one of them", file=sys.stderr)
        return 2
    args.tolerance = 0.0 if tolerance is None else tolerance
    if not os.path.exists(args.file):
        print(f"quadmanip play: no such file: {args.file}", file=sys.stderr)
        return 2
    if os.path.isdir(args.file):
        print(f"quadmanip play: {args.file} is a folder, not a recording", file=sys.stderr)
        return 2
    try:
        with open(args.file, "rb") as fh:
            magic = fh.read(8)
    except OSError as e:
        print(f"quadmanip play: cannot read {args.file}: {e.strerror or e}", file=sys.stderr)
        return 2
    if magic != b"\x89MCAP0\r\n":
        print(f"quadmanip play: {args.file} is not an MCAP file (no MCAP magic at its start)", file=sys.stderr)
        return 2
    try:
        recording = Recording.load(args.file)
    except (ValueError, TypeError, KeyError, msgspec.MsgspecError) as e:  # messages of another schema or version
        print(f"quadmanip play: {args.file} is not a quadmanip recording this version can read: "
              f"{type(e).__name__}: {e}", file=sys.stderr)
        return 2
    if recording.damaged:
        print(f"quadmanip play: warning: {args.file} is damaged; skipped: {'; '.join(recording.damaged)}",
              file=sys.stderr)
    elif not recording.complete and recording.of("state"):
        print(f"quadmanip play: warning: {args.file} ends early ({recording.stopped_by}); "
              f"it is read up to t = {recording.t_end:.2f} s", file=sys.stderr)
    if not recording.of("state"):
        why = f" ({recording.stopped_by})" if recording.stopped_by and not recording.complete else ""
        print(f"quadmanip play: {args.file} has no recorded states of robot {recording.robot!r}{why}", file=sys.stderr)
        return 2
    if getattr(args, "export_viser", None):
        from server.mission import check_distinct_paths, prepare_output

        try:
            check_distinct_paths({"the recording": args.file, "--export-viser": args.export_viser})
            prepare_output(args.export_viser, "--export-viser")
            n = export_viser(recording, args.export_viser)
        except (ValueError, OSError) as e:
            print(f"quadmanip play: {e}", file=sys.stderr)
            return 2
        print(json.dumps({"output": args.export_viser, "frames": n}), flush=True)
        return 0
    if args.verify:
        if not (math.isfinite(args.tolerance) and args.tolerance >= 0):
            print(f"quadmanip play: --tolerance must be >= 0, got {args.tolerance}", file=sys.stderr)
            return 2
        try:
            report = verify(recording, tolerance=args.tolerance)
        except (ValueError, TypeError, AttributeError, ImportError) as e:  # e.g. a simulation it cannot rebuild
            print(json.dumps({"ok": False, "problems": [f"{type(e).__name__}: {e}"]}))
            return 1
        print(report.to_json(), flush=True)
        return 0 if report.ok else 1
    robot = getattr(args, "robot", None)
    if robot == bus.DEFAULT_ROBOT and recording.robot != bus.DEFAULT_ROBOT:
        robot = recording.robot
    rec.install_sigterm_as_interrupt()
    takeover: list[Any] = []
    try:
        session = bus.session_from_args(args)
    except Exception as e:  # e.g. a malformed --listen endpoint
        print(f"quadmanip play: cannot open the Zenoh session: {e}", file=sys.stderr)
        return 2
    with session:
        player = Player(session, recording, robot=robot, speed=args.speed, loop=args.loop,
                        on_takeover=takeover.append, once=bool(getattr(args, "once", False)))
        player.paused = bool(getattr(args, "paused", False))
        player.start()
        print(f"playing {args.file} ({recording.t_start:.2f} .. {recording.t_end:.2f} s sim) on "
              f"quadmanip/{player.robot}/** at {args.speed}x; control on quadmanip/{player.robot}/cmd/playback",
              flush=True)
        try:
            while not player.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            player.close()
        if takeover:
            return _run_live(session, takeover[0], player.robot, args)
    return 0


def _run_live(session: Any, sim: Any, robot: str, args: Any) -> int:
    """Continue live from a branched Simulation: a sim node on the same session, until Ctrl-C/SIGTERM."""
    import asyncio

    from server.sim_node import SimNode

    print(f"taken over: live from t = {rec.sim_time(sim):.3f} s", flush=True)
    node = SimNode(sim, session, robot)
    try:
        asyncio.run(node.run())
    except KeyboardInterrupt:
        pass
    return 0
