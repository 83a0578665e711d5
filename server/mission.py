"""Headless scripted missions: ``quadmanip mission NAME|FILE.toml``.

A mission file (TOML) is a name, an optional description and overall ``timeout`` (sim seconds), and a list of
``[[step]]`` tables, each with exactly one action key:

```toml
name = "squat"
timeout = 20.0            # sim seconds for the whole mission

[[step]]
name = "lower the trunk"
keypoints = { base = [ { t = 1.0, position = [0.0, 0.0, -0.04] } ], mode = "decoupled" }
relative = true           # positions are offsets (world axes) from the current pose; a missing quaternion
                          # keeps the current orientation
wait = true               # wait until the plan has finished (default true)
timeout = 5.0

[[step]]
gripper = "close"         # or "open", or { action = "width", width = 0.03 }

[[step]]
wait_until = "abs(base.position[2] - 0.34) < 0.01"
timeout = 3.0             # sim seconds; the step fails when it runs out

[[step]]
expect = "not estop and controller.ok"    # checked once, now

[[step]]
wait = 0.5                # sim seconds

[[step]]
estop = "engage"          # or "clear";  sim = { action = "reset" } also works
```

``keypoints`` takes the fields of :class:`server.bus.KeypointsCmd` (``base``, ``gripper``, ``mode``, ``start``,
``scaling``); conditions are :class:`server.client.Condition` expressions over :class:`server.bus.State`,
with ``elapsed`` (sim seconds since the step started) and ``t0`` (sim time at the mission's start) as extra names.

A mission runs against an embedded :class:`server.sim_node.Simulation` (the default: stepped directly, as fast
as it can) or, with ``--connect``, as its own Zenoh node against a running sim (it holds the liveliness token
``alive/mission/<id>``). It shows a progress bar on stderr, writes a JSON report with ``--report`` and exits 0
only on success (1: a step failed; 2: the mission could not be loaded).

Named missions live in :data:`MISSIONS` (``name -> callable(args) -> exit code``); other modules add to it with
:func:`register` (the door mission registers ``door``); ``quadmanip mission`` imports :data:`PLUGIN_MODULES` and
every ``server/*mission*.py`` first. Files under the repository's ``missions/`` folder can be
named without their path or ``.toml``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import os
import sys
import tempfile
import time
import tomllib
import uuid
from pathlib import Path
from typing import Any, Callable

import numpy as np

from models.arrays import finite_number
from server import bus
from server.client import Condition

MISSIONS: dict[str, Callable[[argparse.Namespace], int]] = {}
PLUGIN_MODULES: tuple[str, ...] = ("server.door_mission", "server.mission_door")
MISSION_DIR = Path(__file__).resolve().parent.parent / "missions"
ACTIONS = ("keypoints", "gripper", "wait_until", "expect", "wait", "estop", "sim")
STEP_KEYS = {"name", "timeout", "relative", "wait", "fatal"} | set(ACTIONS)


def register(name: str) -> Callable[[Callable[[argparse.Namespace], int]], Callable[[argparse.Namespace], int]]:
    """Decorator: ``@register("door") def run(args) -> int`` adds a named mission to :data:`MISSIONS`."""

    def deco(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        MISSIONS[name] = fn
        return fn

    return deco


def _load_plugins() -> None:
    """Import the modules that register named missions: :data:`PLUGIN_MODULES` and every other
    ``server/*mission*.py`` (e.g. ``server/door_mission.py`` registering ``door``)."""
    names = list(PLUGIN_MODULES)
    names += [f"server.{p.stem}" for p in sorted(Path(__file__).resolve().parent.glob("*mission*.py"))
              if p.stem != "mission"]
    for mod in dict.fromkeys(names):
        try:
            importlib.import_module(mod)
        except ImportError:
            pass


class MissionError(Exception):
    """A mission step failed (the message says which and why)."""


# ==============================================================================================================
# The mission file
# ==============================================================================================================


@dataclasses.dataclass
class Step:
    """One step: ``action`` in :data:`ACTIONS`, its ``value``, and the options of the step table."""

    action: str
    value: Any
    name: str
    timeout: float = 10.0
    relative: bool = False
    wait: bool = True
    fatal: bool = True
    condition: Condition | None = None


@dataclasses.dataclass
class Mission:
    """A parsed mission file."""

    name: str
    steps: list[Step]
    description: str = ""
    timeout: float = 120.0
    source: str = ""

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> "Mission":
        """Read and check a mission file; ``ValueError`` naming the problem."""
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: not valid TOML: {e}") from None
        m = cls.from_dict(data, default_name=Path(path).stem)
        m.source = str(path)
        return m

    @classmethod
    def from_dict(cls, data: dict[str, Any], default_name: str = "mission") -> "Mission":
        """Check a mission given as a dict (the TOML's content)."""
        unknown = sorted(set(data) - {"name", "description", "timeout", "step", "robot"})
        if unknown:
            raise ValueError(f"unknown mission field(s): {', '.join(unknown)} (expected name, description, timeout, step)")
        raw_steps = data.get("step", [])
        if not isinstance(raw_steps, list) or not raw_steps:
            raise ValueError("a mission needs at least one [[step]]")
        timeout = _positive(data.get("timeout", 120.0), "timeout")
        steps = [_parse_step(s, i) for i, s in enumerate(raw_steps)]
        return cls(name=str(data.get("name", default_name)), steps=steps, description=str(data.get("description", "")),
                   timeout=timeout)


def _check_numbers(x: Any, where: str) -> None:
    """Refuse a NaN, an infinity or an integer beyond float range anywhere in a step's table (TOML allows all
    three; a NaN would reach the bus as JSON null), naming the field."""
    if isinstance(x, bool):
        return
    if isinstance(x, (int, float)):
        if not finite_number(x):
            raise ValueError(f"{where}: {x!r:.40} is not a finite number")
    elif isinstance(x, dict):
        for k, v in x.items():
            _check_numbers(v, f"{where}.{k}")
    elif isinstance(x, list):
        for j, v in enumerate(x):
            _check_numbers(v, f"{where}[{j}]")


def _positive(x: Any, what: str) -> float:
    if not finite_number(x) or x <= 0:
        raise ValueError(f"{what} must be a positive number of seconds, got {x!r:.40}")
    return float(x)


def _flag(s: dict, key: str, default: bool, where: str) -> bool:
    """A true/false option of a step (TOML booleans only: ``relative = "no"`` would otherwise read as true)."""
    value = s.get(key, default)
    if not isinstance(value, bool):
        raise ValueError(f"{where}: {key} must be true or false, got {value!r}")
    return value


def _parse_step(s: Any, i: int) -> Step:
    where = f"step {i + 1}"
    if not isinstance(s, dict):
        raise ValueError(f"{where}: a step must be a table")
    _check_numbers(s, where)
    unknown = sorted(set(s) - STEP_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; a step has one of {', '.join(ACTIONS)}")
    actions = [a for a in ACTIONS if a in s and not (a == "wait" and isinstance(s[a], bool))]
    if len(actions) != 1:
        raise ValueError(f"{where}: needs exactly one action of {', '.join(ACTIONS)}, got {actions or 'none'}")
    action = actions[0]
    value = s[action]
    name = str(s.get("name", f"{action} {value}" if action not in ("keypoints",) else "keypoints"))
    step = Step(action=action, value=value, name=name, timeout=_positive(s.get("timeout", 10.0), f"{where}: timeout"),
                relative=_flag(s, "relative", False, where), fatal=_flag(s, "fatal", True, where))
    if action == "keypoints":
        step.wait = _flag(s, "wait", True, where)
        if not isinstance(value, dict):
            raise ValueError(f"{where}: keypoints must be a table like the cmd/keypoints message")
        bad = sorted(set(value) - {"base", "gripper", "mode", "start", "scaling"})
        if bad:
            raise ValueError(f"{where}: unknown keypoints field(s) {', '.join(bad)}")
        for lst in ("base", "gripper"):
            if not isinstance(value.get(lst, []), list):
                raise ValueError(f"{where}: keypoints.{lst} must be a list of keypoint tables")
            for j, k in enumerate(value.get(lst, [])):
                if not isinstance(k, dict) or "t" not in k or "position" not in k:
                    raise ValueError(f"{where}: {lst}[{j}] needs t and position")
        # Field types, times, coordinates and quaternions now, against a stand-in pose (a missing quaternion is
        # the current one); reach and the floor depend on where the robot is and are checked at the step.
        try:
            bus.validate_keypoint_structure(_keypoints_cmd(step, _STAND_IN_STATE))
        except (MissionError, bus.CommandError) as e:
            raise ValueError(f"{where}: bad keypoints: {str(e).split('bad keypoints: ')[-1]}") from None
    elif action in ("wait_until", "expect"):
        if not isinstance(value, str):
            raise ValueError(f"{where}: {action} must be a condition string")
        try:
            step.condition = Condition(value)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        step.name = str(s.get("name", f"{action} {value}"))
    elif action == "wait":
        step.value = _positive(value, f"{where}: wait")
        step.timeout = step.value + 1.0
    elif action == "gripper":
        if isinstance(value, str):
            value = {"action": value}
        step.value = _typed(bus.GripperCmd, value, where)
    elif action == "estop":
        step.value = _typed(bus.EstopCmd, {"action": value} if isinstance(value, str) else value, where)
    elif action == "sim":
        step.value = _typed(bus.SimCmd, {"action": value} if isinstance(value, str) else value, where)
    return step


def _typed(typ: type, value: Any, where: str) -> Any:
    try:
        return bus.decode(bus.encode(value), typ)
    except Exception as e:
        raise ValueError(f"{where}: {e}") from None


def find_mission(name: str) -> Mission:
    """A mission file by path, or by name under ``missions/``; ``ValueError`` if none."""
    cand = [Path(name)]
    if not name.endswith(".toml"):
        cand.append(MISSION_DIR / f"{name}.toml")
    for p in cand:
        if p.is_file():
            return Mission.from_toml(p)
    known = sorted(set(MISSIONS) | {p.stem for p in MISSION_DIR.glob("*.toml")})
    raise ValueError(f"no mission {name!r}: not a file, not a named mission (known: {', '.join(known) or 'none'})")


# ==============================================================================================================
# Metrics
# ==============================================================================================================


FALL_HEIGHT = 0.2  # m: a trunk below this has fallen (DESIGN's "no fall")
CLOSED_DEG = 5.0  # deg: the door counts as closed below this angle
CLOSE_WINDOW = 10.0  # s after the release within which the door must close


def closing_time(release_t: float | None, s: bus.State) -> float | None:
    """Seconds from the release (``release_t``, None before one) to state ``s`` when ``s`` shows the door
    closed (below ``CLOSED_DEG``) within ``CLOSE_WINDOW`` s of it; else None."""
    if release_t is None or not (release_t <= s.t <= release_t + CLOSE_WINDOW
                                 and math.degrees(s.door_angle) < CLOSED_DEG):
        return None
    return s.t - release_t


def touching_body(e: bus.Event) -> str | None:
    """The robot body a contact event names (its detail reads "BODY touches GEOM ..."), else None."""
    return e.detail.split(" touches ")[0] if " touches " in e.detail else None


def note_first_contact(seen: dict[str, dict[str, float]], e: bus.Event) -> str | None:
    """A contact event into ``seen`` (event kind, e.g. "fall contact", -> {body: first time}): the body it
    names, the first time per body; returns that body, or None when ``e`` is none of ``seen``'s kinds."""
    body = touching_body(e)
    if e.what not in seen or body is None:
        return None
    seen[e.what].setdefault(body, float(e.t))
    return body


def peak_gripper_force(s: bus.State) -> float:
    """The largest hand force a state reports: its own and the largest over every physics step since the
    previous state (``gripper_force_peak``), so that a spike between two states counts."""
    return max(s.gripper_force, s.gripper_force_peak)


def peak_arm_torque_ratio(s: bus.State, arm_limits: np.ndarray) -> float | None:
    """max |tau_arm| / limit of a state: the torques the controller asked for (before its clip to the limits) at
    every control tick since the previous state (``controller.tau_demand_peak``), else at this tick
    (``tau_demand``), else the applied ones (``tau``); None when the state has none. A saturated arm reads above
    1 instead of exactly 1, and a saturation between two states counts."""
    c = s.controller
    tau = c.tau_demand_peak if len(c.tau_demand_peak) >= 17 else c.tau_demand if len(c.tau_demand) >= 17 else s.tau
    if len(tau) < 17:
        return None
    return float(np.max(np.abs(np.asarray(tau[12:17])) / arm_limits))


class Metrics:
    """DESIGN's mission metrics, accumulated from the states of a run (:meth:`add`) and the sim's events
    (:meth:`add_event`: the door world's "fall contact" and "grasp released" warnings). ``fell``: the trunk
    below ``FALL_HEIGHT`` or a body other than a foot or the gripper on the floor; ``base_past_door_m``: where
    the base centre ends, beyond the door plane; ``door_closed_after_release``: the door below ``CLOSED_DEG``
    within ``CLOSE_WINDOW`` s of the (last) release, False when nothing was released."""

    def __init__(self, door_plane_x: float = 1.0, arm_limits: np.ndarray | None = None) -> None:
        self.door_plane_x = door_plane_x
        if arm_limits is None:
            import models

            arm_limits = models.effort_limits()[12:17]
        self.arm_limits = np.asarray(arm_limits, dtype=float)
        self.n = 0
        self.door_max = 0.0
        self.handle_max = 0.0
        self.base_x_max = -math.inf
        self.min_height = math.inf
        self.peak_grip = 0.0
        self.peak_arm = 0.0
        self.base_se = 0.0
        self.grip_se = 0.0
        self.solve_ms: list[float] = []
        self.t_first: float | None = None
        self.t_last = 0.0
        self.missed = 0
        self.t_fell: float | None = None  # the first state with the trunk below FALL_HEIGHT, or body on the floor
        self.fell_why = ""
        self.fall_contacts: dict[str, float] = {}  # body -> first time it touched the floor
        self.base_x_last = math.nan
        self.release_t: float | None = None
        self.closed_at: float | None = None  # s after the release
        self.t_damping: float | None = None  # the first state in damping (the controller failed)

    def add(self, s: bus.State) -> None:
        """Fold one state in."""
        self.n += 1
        if self.t_first is None:
            self.t_first = s.t
        self.t_last = s.t
        self.door_max = max(self.door_max, s.door_angle)
        self.handle_max = max(self.handle_max, s.handle_angle)
        self.base_x_max = max(self.base_x_max, s.base.position[0])
        self.base_x_last = s.base.position[0]
        self.min_height = min(self.min_height, s.base.position[2])
        if self.t_fell is None and s.base.position[2] < FALL_HEIGHT:
            self.t_fell = s.t
            self.fell_why = f"its trunk was below {FALL_HEIGHT:g} m"
        if self.closed_at is None:
            self.closed_at = closing_time(self.release_t, s)
        if self.t_damping is None and s.mode == "damping":
            self.t_damping = s.t
        self.peak_grip = max(self.peak_grip, peak_gripper_force(s))
        ratio = peak_arm_torque_ratio(s, self.arm_limits)
        if ratio is not None:
            self.peak_arm = max(self.peak_arm, ratio)
        self.base_se += s.base_error ** 2
        self.grip_se += s.gripper_error ** 2
        if s.controller.solve_ms > 0:
            self.solve_ms.append(s.controller.solve_ms)
        self.missed = s.missed_deadlines

    def add_event(self, e: bus.Event) -> None:
        """Fold one sim event in: a body on the floor (``fall contact``, "BODY touches GEOM ..."), or the
        grasp's release (``grasp released``), from which the door's closing is timed."""
        body = note_first_contact({"fall contact": self.fall_contacts}, e)
        if body is not None and self.t_fell is None:
            self.t_fell, self.fell_why = float(e.t), f"its {body} touched the floor"
        elif e.what == "grasp released":
            self.release_t, self.closed_at = float(e.t), None

    def report(self, wall_s: float) -> dict[str, Any]:
        """The metrics as a JSON-ready dict."""
        dur = (self.t_last - self.t_first) if self.t_first is not None else 0.0
        n = max(self.n, 1)
        ms = np.asarray(self.solve_ms) if self.solve_ms else np.zeros(1)
        return {
            "door_max_angle_deg": math.degrees(self.door_max),
            "handle_max_angle_deg": math.degrees(self.handle_max),
            "base_past_door_m": (self.base_x_last - self.door_plane_x) if self.n else 0.0,
            "door_closed_after_release": self.closed_at is not None,
            "door_closed_s_after_release": self.closed_at,
            "fell": self.t_fell is not None,
            "fall_contacts": dict(self.fall_contacts),
            "min_base_height_m": self.min_height if self.n else 0.0,
            "peak_gripper_force_n": self.peak_grip,
            "peak_arm_torque_ratio": self.peak_arm,
            "gripper_rmse_m": math.sqrt(self.grip_se / n),
            "base_rmse_m": math.sqrt(self.base_se / n),
            "duration_s": dur,
            "wall_s": wall_s,
            "realtime_factor": dur / wall_s if wall_s > 0 else 0.0,
            "hqp_ms_median": float(np.median(ms)),
            "hqp_ms_p99": float(np.percentile(ms, 99)),
            "missed_deadlines": self.missed,
            "states": self.n,
        }


# ==============================================================================================================
# Backends: an embedded Simulation, or a sim on the bus
# ==============================================================================================================


class EmbeddedBackend:
    """Drives a :class:`server.sim_node.Simulation` (or a recorder wrapping one) directly, as fast as it can;
    a state every ``1/state_hz`` s of sim time goes to the metrics."""

    def __init__(self, sim: Any, state_hz: float = 100.0) -> None:
        self.sim = sim
        core = getattr(sim, "sim", sim)
        self.core = core
        self.every = max(1, int(round(core.physics_hz / state_hz)))
        self.metrics: Metrics | None = None
        self._state = core.state()
        self.events: list[bus.Event] = []

    def state(self) -> bus.State:
        """The latest state."""
        return self._state

    def send(self, kind: str, cmd: Any) -> None:
        """Validate like the bus does and apply; a refusal raises :class:`MissionError`. Pausing, stepping and
        the pacing speed are refused: the mission itself steps an embedded sim, as fast as it can."""
        core = self.core
        if kind == "sim" and getattr(cmd, "action", None) in ("pause", "resume", "step", "speed"):
            raise MissionError(f"sim {cmd.action} has no meaning in an embedded mission (it steps the sim itself, as "
                               "fast as it can); run it against a sim node with --connect")
        try:
            typed = core.parse_command(kind, bus.encode(cmd))
        except bus.CommandError as e:
            core.refuse(kind, str(e))
            self._drain()
            raise MissionError(f"{kind} command refused: {e}") from None
        try:
            self.sim.apply(typed)
        except bus.CommandError as e:
            self._drain()
            raise MissionError(f"{kind} command refused: {e}") from None
        self._drain()
        self._state = core.state()

    def _drain(self) -> None:
        events = self.core.pop_events()
        self.events.extend(events)
        if self.metrics is not None:
            for e in events:
                self.metrics.add_event(e)

    def advance(self, until: Callable[[bus.State], bool], sim_timeout: float) -> bus.State:
        """Step until ``until(state)`` (checked every state period) or ``sim_timeout`` s; ``TimeoutError``."""
        t_end = self.core.t + sim_timeout
        while True:
            if until(self._state):
                return self._state
            if self.core.t >= t_end - 1e-9:
                raise TimeoutError(f"not met within {sim_timeout:g} s of sim time")
            self.sim.step(self.every)
            self._state = self.core.state()
            if self.metrics is not None:
                self.metrics.add(self._state)
            self._drain()

    def plan_end(self) -> float:
        """Sim time at which the active plan ends."""
        return float(self.core.plan_end)

    def close(self) -> None:
        """Finish a wrapped recorder, if any."""
        if self.sim is not self.core and hasattr(self.sim, "close"):
            self.sim.close()


class BusBackend:
    """Drives a sim on the bus through a :class:`server.client.Client` (role ``mission``)."""

    def __init__(self, client: Any, wall_factor: float = 30.0) -> None:
        self.client = client
        self.metrics: Metrics | None = None
        self.wall_factor = wall_factor
        self._plan_end = 0.0
        self._n_seen = 0
        self._state = client.wait_state(timeout=20.0)
        self._events_seen = client.event_count  # events before the mission are not its own

    def _fold_events(self) -> None:
        """The sim's events since the last call, to the metrics."""
        for k, e in self.client.events_since(self._events_seen):
            self._events_seen = k
            if self.metrics is not None:
                self.metrics.add_event(e)

    def state(self) -> bus.State:
        st = self.client.state
        return st if st is not None else self._state

    def send(self, kind: str, cmd: Any) -> None:
        """Publish; keypoints wait for the sim's ``plan accepted`` (or refusal) event naming the command's id."""
        c = self.client
        since = c.event_count
        if isinstance(cmd, bus.KeypointsCmd):
            if not cmd.id:
                cmd.id = uuid.uuid4().hex[:12]
            c.publish(cmd)
            tag = f"[id {cmd.id}]"
            try:
                ev = c.wait_event(lambda e: tag in e.detail or (e.level == "error" and e.what.startswith("refused keypoints")),
                                  timeout=10.0, since=since)
            except TimeoutError:
                raise MissionError("the sim did not answer the keypoints command within 10 s") from None
            if ev.level == "error":
                raise MissionError(f"keypoints command refused: {ev.detail}")
            plan = c.plan
            deadline = time.monotonic() + 5.0
            while (plan is None or plan.source_id != cmd.id) and time.monotonic() < deadline:
                time.sleep(0.005)
                plan = c.plan
            self._plan_end = plan.times[-1] if plan is not None and plan.times else 0.0
            return
        c.publish(cmd)
        try:  # a refusal shows up as an error event right away
            ev = c.wait_event(lambda e: e.level == "error" and e.what.startswith(f"refused {kind}"), timeout=0.3, since=since)
            raise MissionError(f"{kind} command refused: {ev.detail}")
        except TimeoutError:
            pass

    def advance(self, until: Callable[[bus.State], bool], sim_timeout: float) -> bus.State:
        metrics = self.metrics

        def check(st: bus.State) -> bool:
            return until(st)

        c = self.client
        t_start = self.state().t
        wall_deadline = time.monotonic() + max(10.0, self.wall_factor * sim_timeout)
        last = -1
        while True:
            n = c.states_received
            if n != last:
                last = n
                st = c.state
                if st is not None:
                    self._state = st
                    self._fold_events()
                    if metrics is not None:
                        metrics.add(st)
                    if check(st):
                        return st
                    if st.t - t_start > sim_timeout:
                        raise TimeoutError(f"not met within {sim_timeout:g} s of sim time")
            if time.monotonic() > wall_deadline:
                raise TimeoutError(f"not met within {wall_deadline:g} s of wall time (is the sim running?)")
            time.sleep(0.002)

    def plan_end(self) -> float:
        return self._plan_end

    def close(self) -> None:
        pass


# ==============================================================================================================
# Running a mission
# ==============================================================================================================


class Progress:
    """A progress bar on stderr (one line per step when stderr is not a terminal)."""

    def __init__(self, total: int, enabled: bool = True, stream: Any = None) -> None:
        self.total = total
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = 0.0

    def update(self, i: int, name: str, t: float, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if self.tty:
            if not force and now - self._last < 0.1:
                return
            self._last = now
            width = 24
            done = int(width * i / max(self.total, 1))
            self.stream.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{self.total} t={t:7.2f}s {name[:50]:<50}")
            self.stream.flush()
        elif force:
            self.stream.write(f"[{i}/{self.total}] t={t:.2f}s {name}\n")
            self.stream.flush()

    def done(self, ok: bool, msg: str) -> None:
        """The outcome line; without the bar (``enabled`` False) only a failure's, so that none is silent."""
        if not self.enabled:
            if not ok:
                self.stream.write(f"mission FAILED: {msg}\n")
                self.stream.flush()
            return
        if self.tty:
            self.stream.write("\n")
        self.stream.write(f"{'mission succeeded' if ok else 'mission FAILED'}: {msg}\n")
        self.stream.flush()


_STAND_IN_STATE = bus.State(t=0.0, base=bus.Pose([0.0, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0]),
                            gripper=bus.Pose([0.5, 0.0, 0.6], [1.0, 0.0, 0.0, 0.0]), door_angle=0.0, handle_angle=0.0,
                            q=[], v=[], mode="stand")


def _keypoints_cmd(step: Step, state: bus.State) -> bus.KeypointsCmd:
    v = step.value
    cur = {"base": state.base, "gripper": state.gripper}
    out: dict[str, Any] = {k: v[k] for k in ("mode", "start", "scaling") if k in v}
    for lst in ("base", "gripper"):
        kps = []
        for j, k in enumerate(v.get(lst, [])):
            k = dict(k)
            if step.relative:
                p = k["position"]
                if not (isinstance(p, list) and len(p) == 3
                        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p)):
                    raise MissionError(f"step {step.name!r}: bad keypoints: {lst}[{j}].position must be 3 numbers "
                                       f"(an offset, with relative = true), got {p!r}")
                k["position"] = [a + b for a, b in zip(cur[lst].position, p)]
            k.setdefault("quaternion", list(cur[lst].quaternion))
            kps.append(k)
        out[lst] = kps
    try:
        return bus.decode(bus.encode(out), bus.KeypointsCmd)
    except Exception as e:
        raise MissionError(f"step {step.name!r}: bad keypoints: {e}") from None


def run_mission(mission: Mission, backend: Any, progress: Progress | None = None,
                metrics: Metrics | None = None) -> dict[str, Any]:
    """Run every step against ``backend`` and return the report (``success``, ``steps``, ``failure``, metrics)."""
    progress = progress or Progress(len(mission.steps), enabled=False)
    metrics = metrics or Metrics()
    backend.metrics = metrics
    wall0 = time.perf_counter()
    t0 = backend.state().t
    results: list[dict[str, Any]] = []
    failure: str | None = None
    for i, step in enumerate(mission.steps):
        st = backend.state()
        ts = st.t
        progress.update(i, step.name, ts, force=True)
        res = {"name": step.name, "action": step.action, "t_start": ts, "ok": True, "detail": ""}
        extra = lambda s, ts=ts: {"elapsed": s.t - ts, "t0": t0}
        try:
            left = mission.timeout - (ts - t0)
            if left <= 0:
                raise MissionError(f"the mission's timeout of {mission.timeout:g} s ran out")
            timeout = min(step.timeout, left)

            def until(cond: Callable[[bus.State], bool]) -> Callable[[bus.State], bool]:
                def f(s: bus.State) -> bool:
                    progress.update(i, step.name, s.t)
                    return cond(s)
                return f

            if step.action == "keypoints":
                cmd = _keypoints_cmd(step, st)
                backend.send("keypoints", cmd)
                if step.wait:
                    end = backend.plan_end()
                    if end - ts > left:
                        raise MissionError(f"the plan ends at t = {end:.3f} s, after the mission's timeout of "
                                           f"{mission.timeout:g} s (at t = {t0 + mission.timeout:.3f} s)")
                    backend.advance(until(lambda s: s.t >= end - 1e-9), min(max(timeout, end - ts + 0.5), left))
            elif step.action in ("gripper", "estop", "sim"):
                backend.send(step.action, step.value)
            elif step.action == "wait":
                backend.advance(until(lambda s: s.t - ts >= step.value - 1e-9), timeout)
            elif step.action == "wait_until":
                cond = step.condition
                backend.advance(until(lambda s: cond(s, extra(s))), timeout)
            elif step.action == "expect":
                s = backend.state()
                if not step.condition(s, extra(s)):
                    raise MissionError(f"expected {step.value!r}, but it is false at t={s.t:.3f} s")
        except (MissionError, TimeoutError, ValueError) as e:
            res["ok"] = False
            res["detail"] = str(e)
            if step.fatal:
                failure = f"step {i + 1} ({step.name}): {e}"
        res["t_end"] = backend.state().t
        results.append(res)
        if failure:
            break
    wall = time.perf_counter() - wall0
    if failure is None and metrics.t_fell is not None:  # whatever the steps said, a fallen robot fails the run
        failure = f"the robot fell: {metrics.fell_why} at t = {metrics.t_fell:.3f} s"
    if failure is None and metrics.t_damping is not None:
        failure = f"the controller failed at t = {metrics.t_damping:.3f} s: the sim went into damping"
    report = {"mission": mission.name, "success": failure is None and all(r["ok"] or not s.fatal for r, s in
                                                                            zip(results, mission.steps)),
              "failure": failure, "steps": results}
    report.update(metrics.report(wall))
    progress.done(report["success"], failure or f"{len(results)} steps in {report['duration_s']:.2f} s sim, {wall:.2f} s wall")
    return report


# ==============================================================================================================
# quadmanip mission
# ==============================================================================================================


def prepare_output(path: str | os.PathLike, flag: str, folder: bool = False) -> Path:
    """Make sure ``path`` can be written before any long run starts: create its folder (``folder``: the path
    itself is a folder), refuse a path whose folder cannot be made or written, or that names the wrong kind
    of thing. Raises ValueError naming ``flag`` and the path."""
    out = Path(path)
    where = out if folder else out.parent
    if not folder and out.is_dir():
        raise ValueError(f"{flag} {path}: is a folder, not a file")
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{flag} {path}: cannot create the folder {where}: {e.strerror or e}") from None
    if not os.access(where, os.W_OK):
        raise ValueError(f"{flag} {path}: the folder {where} is not writable")
    if not folder and out.exists() and not os.access(out, os.W_OK):
        raise ValueError(f"{flag} {path}: the file exists and is not writable")
    # os.access answers yes to root for anything, /proc included: open the file (or one in the folder) to know
    try:
        if folder:
            fd, probe = tempfile.mkstemp(dir=where, prefix=".quadmanip-probe-")
            os.close(fd)
            os.unlink(probe)
        elif out.exists():
            with open(out, "ab"):  # appending nothing: its contents stay as they are
                pass
        else:
            with open(out, "xb"):
                pass
            out.unlink()
    except OSError as e:
        raise ValueError(f"{flag} {path}: cannot be written: {e.strerror or e}") from None
    return out


def check_distinct_paths(paths: dict[str, str | os.PathLike | None]) -> None:
    """Refuse two options that name the same file (``paths``: option -> path, None for one not given), such as a
    report written over the mission file or the recording it reads: ValueError naming both."""
    seen: dict[Path, str] = {}
    for flag, path in paths.items():
        if not path:
            continue
        key = Path(path).resolve()
        if key in seen:
            raise ValueError(f"{flag} {path} is the same file as {seen[key]}: it would be overwritten")
        seen[key] = f"{flag} {path}"


def check_duration(duration: float | None, flag: str = "--duration") -> None:
    """A ``--duration`` option is None (no limit) or a positive, finite number of seconds; else ValueError."""
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"{flag} must be a positive number of seconds, got {duration}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``quadmanip mission`` (bus options come from :func:`server.bus.add_bus_arguments`)."""
    p.add_argument("name", help="a named mission (e.g. door), a mission FILE.toml, or a file under missions/")
    p.add_argument("--report", metavar="FILE.json", help="write the JSON report here")
    p.add_argument("--record", metavar="FILE.mcap", help="record the run to MCAP")
    p.add_argument("--door", metavar="FILE.toml", help="door parameters of the embedded sim (models.DoorParams fields)")
    p.add_argument("--plot", metavar="FILE.png", help="(door mission) plot the planned and tracked trajectories")
    p.add_argument("--snapshots", metavar="DIR", help="(door mission) PNG snapshots at each phase")
    p.add_argument("--sweep", type=int, metavar="N", help="(door mission) run N random doors")
    p.add_argument("--seed", type=int, default=None, metavar="S", help="(door mission) random seed of the sweep (default 0)")
    p.add_argument("--jobs", type=int, default=None, metavar="J",
                   help="(door mission) parallel processes of the sweep (default 2)")
    p.add_argument("--follow", action="store_true",
                   help="(door mission on the bus) follow the sim node's clock as it runs instead of stepping it "
                        "in lock step (its pacing; not the embedded run's ticks)")
    p.add_argument("--no-reset", action="store_true",
                   help="(door mission on the bus) start from where the robot is, without resetting the sim node")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _run_embedded(mission: Mission, args: argparse.Namespace) -> dict[str, Any]:
    import models
    from server.door_mission import DoorSimulation

    door = models.DoorParams.from_toml(args.door) if getattr(args, "door", None) else models.DoorParams()
    sim: Any = DoorSimulation(door, robot_name=args.robot)  # the world `quadmanip sim` runs (build_simulation)
    if getattr(args, "record", None):
        try:
            from server.recorder import SimulationRecorder
        except ImportError:
            print("quadmanip mission: --record needs server.recorder, which is not available", file=sys.stderr)
            raise SystemExit(2)
        sim = SimulationRecorder(sim, args.record, robot=args.robot, metadata={"mission": mission.name}).start()
    backend = EmbeddedBackend(sim)
    try:
        report = run_mission(mission, backend, Progress(len(mission.steps), not args.no_progress),
                             Metrics(door_plane_x=door.distance))
    finally:
        backend.close()
    return fail_if_recording_failed(report, getattr(sim, "sink", None))


def fail_if_recording_failed(report: dict[str, Any], sink: Any) -> dict[str, Any]:
    """A run whose recording could not be written (``sink``, an :class:`server.recorder.McapSink`, or None)
    fails: ``success`` False, the write error as its ``failure`` unless it already has one."""
    if sink is not None and sink.failed:
        report["success"] = False
        report["failure"] = report["failure"] or f"the recording failed: {sink.io_error}"
    return report


class BusUnavailable(Exception):
    """The mission's Zenoh session could not be opened."""


def _uses_bus(args: argparse.Namespace) -> bool:
    """A mission runs against a sim on the bus when any bus option is given (else on an embedded sim)."""
    return bool(args.connect or getattr(args, "listen", None) or getattr(args, "zenoh_config", None))


def mission_client(args: argparse.Namespace, name: str) -> Any:
    """A mission's :class:`server.client.Client` from the bus options (role ``mission``, named ``name-<random>``);
    :class:`BusUnavailable` when its session cannot open (a bad endpoint, a port in use, a bad config file)."""
    from server.client import Client

    try:
        return Client(args.robot, connect=args.connect, listen=args.listen,
                      config_file=getattr(args, "zenoh_config", None), role="mission",
                      name=f"{name}-{uuid.uuid4().hex[:6]}")
    except Exception as e:
        raise BusUnavailable(f"cannot open the Zenoh session: {e}") from e


def start_bus_recorder(client: Any, args: argparse.Namespace, metadata: dict[str, Any]) -> Any:
    """``--record FILE``: a started :class:`server.recorder.Recorder` of the robot's bus on the mission's session;
    None without ``--record``."""
    if not getattr(args, "record", None):
        return None
    from server.recorder import Recorder

    return Recorder(client.session, args.robot, args.record, metadata).start(handle_sigterm=False)


def _run_bus(mission: Mission, args: argparse.Namespace) -> dict[str, Any]:
    with mission_client(args, mission.name) as c:
        c.wait_for_sim(timeout=20.0)
        rec = start_bus_recorder(c, args, {"mission": mission.name})
        try:
            model = c.model()
            door_x = float(model.door.get("distance", 1.0))
            backend = BusBackend(c)
            report = run_mission(mission, backend, Progress(len(mission.steps), not args.no_progress),
                                 Metrics(door_plane_x=door_x))
        finally:
            if rec is not None:
                rec.close()
        return fail_if_recording_failed(report, None if rec is None else rec.sink)


def main(args: argparse.Namespace) -> int:
    """``quadmanip mission NAME|FILE.toml``: 0 on success, 1 on a failed step, 2 when it cannot start."""
    from server.recorder import install_sigterm_as_interrupt

    install_sigterm_as_interrupt()  # a terminated mission finishes its recording as on Ctrl-C
    _load_plugins()
    if args.name in MISSIONS:
        return int(MISSIONS[args.name](args))
    if args.name == "door":
        print("quadmanip mission door: the door mission is not available yet (the door-mission work registers it "
              "in server.mission.MISSIONS)", file=sys.stderr)
        return 2
    for opt in ("plot", "snapshots", "sweep", "seed", "jobs", "no_reset", "follow"):
        value = getattr(args, opt, None)
        if (value is not None) if opt in ("sweep", "seed", "jobs") else value:
            print(f"quadmanip mission: --{opt.replace('_', '-')} belongs to the door mission; ignored for {args.name}", file=sys.stderr)
    if _uses_bus(args) and getattr(args, "door", None):
        print("quadmanip mission: --door sets the door of an embedded sim; ignored on the bus (the running sim "
              "has its own door)", file=sys.stderr)
    try:
        mission = find_mission(args.name)
        if getattr(args, "door", None):
            import models

            models.DoorParams.from_toml(args.door)  # refused now, not after the sim is built
        check_distinct_paths({"the mission file": args.name if os.path.isfile(args.name) else None,
                              "--door": getattr(args, "door", None), "--report": args.report,
                              "--record": getattr(args, "record", None)})
        for flag in ("report", "record"):
            if getattr(args, flag, None):
                prepare_output(getattr(args, flag), f"--{flag}")
    except (ValueError, OSError) as e:
        print(f"quadmanip mission: {e}", file=sys.stderr)
        return 2
    try:
        report = _run_bus(mission, args) if _uses_bus(args) else _run_embedded(mission, args)
    except (TimeoutError, BusUnavailable) as e:  # no sim answered, or no session
        print(f"quadmanip mission: {e}", file=sys.stderr)
        return 2
    if args.report and not write_report(report, args.report):
        return 1
    return 0 if report["success"] else 1


def write_report(report: dict[str, Any], path: str) -> bool:
    """Write the JSON report; on failure say so on stderr (with the report on stdout, so nothing is lost)."""
    try:
        prepare_output(path, "--report")
        Path(path).write_text(json.dumps(report, indent=2, default=str))
        return True
    except (ValueError, OSError) as e:
        print(f"quadmanip mission: cannot write the report ({e}); here it is:", file=sys.stderr)
        print(json.dumps(report, default=str))
        return False
