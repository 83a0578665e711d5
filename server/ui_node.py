"""The browser UI: a viser app that teleoperates the robot by keypoints, talking only to the bus.

The UI node subscribes to ``state``, ``plan`` and ``events``, asks ``q/model`` for the scene and ``q/status``
for the node's status, and publishes ``cmd/keypoints``, ``cmd/sim``, ``cmd/estop`` and ``cmd/gripper``
(see :mod:`server.bus`). It never touches the simulation directly, so it can watch a live session, a remote
one or a playback.

Scene: per MuJoCo body one frame node holding the body's visual geoms batched into one mesh per colour (one
mesh for almost every body; ``add_mesh_simple``, since viser's GLB path renders vertex colours washed out),
posed from ``State.body_poses`` inside ``server.atomic()`` at :data:`SCENE_HZ` (only poses that changed are
sent); foot normal-force arrows; base and gripper frames; an optional camera that follows the base; the
active plan from the bus in grey.

Controls: play / pause / step / reset / speed (``cmd/sim``), gripper open/close, a red E-STOP in its own
floating panel (and the Esc hotkey), readouts of the mode, real-time factor, controller status and missed
deadlines (the count, and the share of the last 10 s of ticks: :class:`LateTicks`), recent events, uPlot plots,
and a timeline slider while a playback publishes ``quadmanip/{r}/playback`` (seeking with ``cmd/playback``).

Keypoints: an editor (:class:`KeypointEditor`) holds the base and gripper keypoints; every keypoint is a
shared transform gizmo. Keypoint ``i`` ends segment ``i`` whose duration, interpolation mode and time scaling
are editable; keypoint times are the running sums of the durations, counted from the plan's start, where
the robot's current pose is the implicit keypoint at t = 0 (the ``cmd/keypoints`` contract). On every drag
message (at most every 50 ms) the planner (:func:`planner.Trajectory.from_keypoints`) runs locally and the
preview (paths as polylines, frame triads along them, a ghost of the gripper at its goal) is redrawn.

Operators: every browser tab is an operator with its own control panel and its own liveliness token
``quadmanip/{r}/alive/operator/<id>``; a keypoint being dragged by one operator is locked for the others.

A tiny asyncio HTTP server (:class:`StaticFileServer`) serves ``web_static/`` (the help page) on another
port of the same host, linked from the control panel.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import math
import mimetypes
import secrets
import threading
import sys
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import msgspec
import numpy as np

from server import bus

BODIES = ("base", "gripper")
MODES = ("decoupled", "screw", "smooth")
SCALINGS = ("cubic", "quintic")
SCENE_HZ = 30.0  # scene pose updates per second
READOUT_HZ = 5.0  # status text and plots per second
PLOT_WINDOW_S = 10.0  # seconds of history in the plots
PLOT_HZ = 20.0  # samples per second kept for the plots
PREVIEW_DT = 0.05  # s between samples of the preview paths
PREVIEW_MAX_SAMPLES = 4000  # per body: a long plan is previewed coarser
TRIAD_EVERY_S = 0.5  # s between frame triads along the preview paths
FORCE_SCALE = 0.004  # m of arrow per newton
POSE_EPS = 2e-4  # m / quaternion units: smaller pose changes are not sent to the browsers
STATIC_DIR = Path(__file__).resolve().parent.parent / "web_static"
GHOST_BODY_WORDS = ("gripper", "finger")
log = logging.getLogger("quadmanip.ui")
FOOT_ORDER = ("FL", "FR", "RL", "RR")


# --------------------------------------------------------------------------------------------------------------
# Small pose helpers
# --------------------------------------------------------------------------------------------------------------


def pose_matrix(p: bus.Pose) -> np.ndarray:
    """:class:`bus.Pose` -> 4x4 homogeneous matrix."""
    return bus.matrix_from_pose(p.position, p.quaternion)


def matrix_wxyz_xyz(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4x4 matrix -> (quaternion [w, x, y, z], position), as viser wants them."""
    p = bus.pose_from_matrix(X)
    return np.asarray(p.quaternion), np.asarray(p.position)


def wxyz_xyz_matrix(wxyz: Any, xyz: Any) -> np.ndarray:
    """(quaternion [w, x, y, z], position) -> 4x4 matrix."""
    return bus.matrix_from_pose(list(map(float, xyz)), list(map(float, wxyz)))


def _check_pose(X: Any, what: str) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)):
        raise ValueError(f"{what} must be a finite 4x4 homogeneous matrix, got shape {X.shape}")
    R = X[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(X[3], [0, 0, 0, 1]):
        raise ValueError(f"{what} is not a rigid transform (rotation part not orthonormal or last row not 0 0 0 1)")
    return X


# --------------------------------------------------------------------------------------------------------------
# Scene geometry from q/model
# --------------------------------------------------------------------------------------------------------------


def geom_mesh(g: bus.Geom, plane_half: float = 3.0):
    """One MuJoCo geom as a ``trimesh.Trimesh`` in its body's frame, or None for geoms that cannot be drawn
    (meshes without data, height fields, fully transparent ones).

    MuJoCo sizes: sphere [r]; capsule and cylinder [r, half-length] along z; box and ellipsoid half-extents;
    plane [half-x, half-y, spacing], drawn at most ``plane_half`` each way (0 means infinite), 1 cm thick below
    z = 0 (a floor of tens of metres washes out viser's lighting).
    """
    import trimesh

    s = list(g.size) + [0.0] * 3
    if len(g.rgba) == 4 and g.rgba[3] <= 0.0:
        return None
    t = g.type
    if t == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=s[0])
    elif t == "capsule":
        m = trimesh.creation.capsule(height=2 * s[1], radius=s[0], count=[12, 12])
    elif t == "cylinder":
        m = trimesh.creation.cylinder(radius=s[0], height=2 * s[1], sections=16)
    elif t == "box":
        m = trimesh.creation.box(extents=[2 * s[0], 2 * s[1], 2 * s[2]])
    elif t == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.apply_scale([s[0], s[1], s[2]])
    elif t == "plane":
        hx = min(s[0], plane_half) if s[0] > 0 else plane_half
        hy = min(s[1], plane_half) if s[1] > 0 else plane_half
        m = trimesh.creation.box(extents=[2 * hx, 2 * hy, 0.01])
        m.apply_translation([0, 0, -0.005])
    else:
        return None
    m.apply_transform(wxyz_xyz_matrix(g.quat, g.pos))
    return m


def _rgb(rgba: list[float]) -> tuple[int, int, int]:
    c = np.clip(np.asarray(list(rgba[:3]) + [0.7] * (3 - len(rgba[:3]))), 0, 1)
    return tuple(int(round(255 * x)) for x in c)  # type: ignore[return-value]


def body_meshes(model: bus.ModelDescription) -> dict[str, list[tuple[tuple[int, int, int], float, Any]]]:
    """Per body, its drawable geoms batched into one mesh per colour (most bodies have one colour, so one
    mesh): ``{body: [(rgb, opacity, trimesh), ...]}``."""
    import trimesh

    parts: dict[str, dict[tuple, list]] = collections.defaultdict(lambda: collections.defaultdict(list))
    for g in model.geoms:
        m = geom_mesh(g)
        if m is not None:
            alpha = float(g.rgba[3]) if len(g.rgba) == 4 else 1.0
            parts[g.body][(_rgb(g.rgba), round(alpha, 3))].append(m)
    return {b: [(c, a, ms[0] if len(ms) == 1 else trimesh.util.concatenate(ms)) for (c, a), ms in groups.items()]
            for b, groups in parts.items()}


# --------------------------------------------------------------------------------------------------------------
# The keypoint editor (no viser, no zenoh: testable alone)
# --------------------------------------------------------------------------------------------------------------


STALE_AFTER = 1.5  # s of wall time without a state before the readout says the sim is not connected
LATE_SPAN = 10.0  # s of sim time over which the readout gives the share of control ticks that ended late
SPEED_HOLD = 2.5  # s after an operator moves the speed slider before it follows the sim's status again
SEEK_JUMP = 0.5  # s: a playback state this far ahead of the last one is a seek (the metrics start afresh)


class LateTicks:
    """The share of control ticks that ended late (the states' cumulative ``missed_deadlines``) over the last
    ``span`` s of sim time. A paced node catches a late tick up, so a high share with an RTF of 1 is a machine
    at its limit, not a fault; the count alone only ever grows."""

    def __init__(self, span: float = LATE_SPAN) -> None:
        self.span = float(span)
        self._samples: collections.deque[tuple[float, int]] = collections.deque()

    def add(self, t: float, missed: int) -> None:
        """One state's sim time and count; a reset or a seek back (time or count going down) starts afresh."""
        s = self._samples
        if s and (t < s[-1][0] or missed < s[-1][1]):
            s.clear()
        if s and t == s[-1][0]:
            s[-1] = (t, missed)
        else:
            s.append((t, missed))
        while len(s) > 2 and t - s[1][0] >= self.span:
            s.popleft()

    def share(self, control_hz: float) -> float | None:
        """Late ticks over ticks since the oldest sample kept (within [0, 1]); None before a tick has passed."""
        if len(self._samples) < 2 or not control_hz > 0:
            return None
        (t0, m0), (t1, m1) = self._samples[0], self._samples[-1]
        ticks = (t1 - t0) * control_hz
        return None if ticks < 1.0 else min(1.0, max(0.0, (m1 - m0) / ticks))


@dataclass
class EditorKeypoint:
    """A keypoint being edited: ``pose`` (4x4, world), and the segment that ends at it: ``duration`` (s from the
    previous keypoint, or from the plan's start for the first), interpolation ``mode`` and time ``scaling``."""

    kid: int
    pose: np.ndarray
    duration: float = 2.0
    mode: str = "decoupled"
    scaling: str = "cubic"


@dataclass
class Preview:
    """A locally planned preview: per body, sample times (s from the start) and poses (4x4)."""

    times: dict[str, np.ndarray] = field(default_factory=dict)
    poses: dict[str, list[np.ndarray]] = field(default_factory=dict)
    duration: float = 0.0
    error: str = ""


class KeypointEditor:
    """Base and gripper keypoint lists with add / insert / delete, segment parameters, drag locks, JSON files
    and the local plan preview. Thread-safe (one lock); every mutation bumps :attr:`version`."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self.points: dict[str, list[EditorKeypoint]] = {b: [] for b in BODIES}
        self.locks: dict[int, Any] = {}  # kid -> operator holding the drag
        self.version = 0
        self._next_kid = 1

    # --- access ---
    def _body(self, body: str) -> list[EditorKeypoint]:
        if body not in self.points:
            raise ValueError(f"unknown body {body!r}; expected one of {BODIES}")
        return self.points[body]

    def find(self, kid: int) -> tuple[str, int, EditorKeypoint]:
        """(body, index, keypoint) of keypoint ``kid``; ValueError when there is none."""
        with self._lock:
            for b in BODIES:
                for i, k in enumerate(self.points[b]):
                    if k.kid == kid:
                        return b, i, k
        raise ValueError(f"no keypoint with id {kid}")

    def times(self, body: str) -> list[float]:
        """Keypoint times: running sums of the segment durations (s from the plan's start)."""
        with self._lock:
            return [float(t) for t in np.cumsum([k.duration for k in self._body(body)])]

    def snapshot(self) -> dict[str, list[EditorKeypoint]]:
        """A copy of both lists (poses copied) for drawing outside the lock."""
        with self._lock:
            return {b: [EditorKeypoint(k.kid, k.pose.copy(), k.duration, k.mode, k.scaling) for k in ks]
                    for b, ks in self.points.items()}

    # --- mutation ---
    def _new(self, pose: np.ndarray, duration: float, mode: str, scaling: str) -> EditorKeypoint:
        _check_segment(duration, mode, scaling)
        k = EditorKeypoint(self._next_kid, _check_pose(pose, "keypoint pose").copy(), float(duration), mode, scaling)
        self._next_kid += 1
        return k

    def add(self, body: str, pose: np.ndarray, duration: float = 2.0, mode: str = "decoupled",
            scaling: str = "cubic") -> int:
        """Append a keypoint; returns its id."""
        with self._lock:
            k = self._new(pose, duration, mode, scaling)
            self._body(body).append(k)
            self.version += 1
            return k.kid

    def insert(self, body: str, index: int, pose: np.ndarray, duration: float | None = None) -> int:
        """Insert a keypoint before ``index``. With ``duration`` None the segment it splits keeps its total
        time: the new keypoint and the old one each get half of the old duration."""
        with self._lock:
            ks = self._body(body)
            if not 0 <= index < len(ks):
                raise ValueError(f"insert index {index} out of range for {len(ks)} {body} keypoints")
            old = ks[index]
            split = duration is None
            k = self._new(pose, old.duration / 2.0 if split else duration, old.mode, old.scaling)  # validates
            if split:
                old.duration = old.duration - k.duration
            ks.insert(index, k)
            self.version += 1
            return k.kid

    def delete(self, kid: int, operator: Any = None) -> None:
        """Delete keypoint ``kid`` (refused while another operator drags it). The next keypoint of its list takes
        over its segment's time, so the later keypoints keep their times (and their timing against the other
        body's list), as :meth:`insert` keeps them when it splits a segment."""
        with self._lock:
            self._check_lock(kid, operator)
            b, i, k = self.find(kid)
            ks = self.points[b]
            if i + 1 < len(ks):
                ks[i + 1].duration += k.duration
            del ks[i]
            self.locks.pop(kid, None)
            self.version += 1

    def clear(self, body: str | None = None, operator: Any = None) -> None:
        """Remove every keypoint (of one body, or of both); refused while another operator drags one of them."""
        with self._lock:
            self._check_no_locks(BODIES if body is None else (body,), operator)
            for b in (BODIES if body is None else (body,)):
                for k in self._body(b):
                    self.locks.pop(k.kid, None)
                self.points[b] = []
            self.version += 1

    def set_pose(self, kid: int, pose: np.ndarray, operator: Any = None) -> None:
        """Move keypoint ``kid`` (refused while another operator drags it)."""
        with self._lock:
            self._check_lock(kid, operator)
            _, _, k = self.find(kid)
            k.pose = _check_pose(pose, "keypoint pose").copy()
            self.version += 1

    def set_segment(self, kid: int, duration: float | None = None, mode: str | None = None,
                    scaling: str | None = None, operator: Any = None) -> None:
        """Set the duration, mode or scaling of the segment that ends at keypoint ``kid``."""
        with self._lock:
            self._check_lock(kid, operator)
            _, _, k = self.find(kid)
            d = k.duration if duration is None else float(duration)
            m = k.mode if mode is None else mode
            s = k.scaling if scaling is None else scaling
            _check_segment(d, m, s)
            k.duration, k.mode, k.scaling = d, m, s
            self.version += 1

    # --- locks ---
    def _check_lock(self, kid: int, operator: Any) -> None:
        holder = self.locks.get(kid)
        if holder is not None and operator is not None and holder != operator:
            raise ValueError(f"keypoint {kid} is being dragged by operator {holder}")

    def _check_no_locks(self, bodies: Sequence[str], operator: Any) -> None:
        """Refuse replacing the lists of ``bodies`` while another operator drags one of their keypoints."""
        for b in bodies:
            for k in self._body(b):
                self._check_lock(k.kid, operator)

    def lock(self, kid: int, operator: Any) -> bool:
        """Take the drag lock of ``kid`` for ``operator``; False when another operator holds it."""
        with self._lock:
            self.find(kid)
            holder = self.locks.get(kid)
            if holder is not None and holder != operator:
                return False
            self.locks[kid] = operator
            return True

    def unlock(self, kid: int, operator: Any) -> None:
        """Release ``operator``'s lock on ``kid`` (no-op when someone else or nobody holds it)."""
        with self._lock:
            if self.locks.get(kid) == operator:
                del self.locks[kid]

    def release_all(self, operator: Any) -> list[int]:
        """Release every lock ``operator`` holds (on disconnect); returns the keypoint ids."""
        with self._lock:
            kids = [k for k, o in self.locks.items() if o == operator]
            for k in kids:
                del self.locks[k]
            return kids

    # --- bus form ---
    def to_command(self, start: str | float = "now", ident: str = "") -> bus.KeypointsCmd:
        """The :class:`bus.KeypointsCmd` of the current lists (times = running sums of durations)."""
        with self._lock:
            out: dict[str, list[bus.Keypoint]] = {}
            for b in BODIES:
                out[b] = []
                for t, k in zip(self.times(b), self.points[b]):
                    p = bus.pose_from_matrix(k.pose)
                    out[b].append(bus.Keypoint(t=t, position=p.position, quaternion=p.quaternion,
                                               mode=k.mode, scaling=k.scaling))
            return bus.KeypointsCmd(base=out["base"], gripper=out["gripper"], mode="decoupled", start=start,
                                    scaling="cubic", id=ident)

    def load_command(self, cmd: bus.KeypointsCmd, operator: Any = None) -> None:
        """Replace both lists by the keypoints of ``cmd`` (durations = differences of the times)."""
        bus.validate_keypoints(cmd)
        with self._lock:
            self._check_no_locks(BODIES, operator)
            new: dict[str, list[EditorKeypoint]] = {}
            for b in BODIES:
                prev = 0.0
                new[b] = []
                for k in getattr(cmd, b):
                    new[b].append(self._new(bus.matrix_from_pose(k.position, k.quaternion), k.t - prev,
                                            k.mode or cmd.mode, k.scaling or cmd.scaling))
                    prev = k.t
            self.points = new
            self.locks.clear()
            self.version += 1

    def to_json(self) -> bytes:
        """The keypoint set as a JSON file: exactly a ``cmd/keypoints`` message."""
        return bus.encode(self.to_command())

    def load_json(self, data: bytes | str, operator: Any = None) -> None:
        """Load a file written by :meth:`to_json` (or any valid ``cmd/keypoints`` JSON); ValueError naming the
        problem otherwise."""
        cmd = bus.parse_command("keypoints", data)
        assert isinstance(cmd, bus.KeypointsCmd)
        self.load_command(cmd, operator)

    # --- preview ---
    def preview(self, start: dict[str, np.ndarray], dt: float = PREVIEW_DT) -> Preview:
        """Plan every body locally from its ``start`` pose (the implicit keypoint at t = 0), exactly as the
        sim will: ``Trajectory.from_keypoints([0, t1, ...], [start, X1, ...], mode=[per segment],
        scaling=[per segment])``, sampled every ``dt`` seconds and at the end. A body without keypoints has no
        preview (the gripper then holds its pose relative to the base; :meth:`UiNode.replan` draws that).
        """
        from planner import Trajectory

        snap = self.snapshot()
        out = Preview()
        for b in BODIES:
            ks = snap[b]
            if not ks or b not in start:
                continue
            times = [0.0] + [float(x) for x in np.cumsum([k.duration for k in ks])]
            traj = Trajectory.from_keypoints(times, [start[b]] + [k.pose for k in ks],
                                             mode=[k.mode for k in ks], scaling=[k.scaling for k in ks])
            step = max(dt, times[-1] / PREVIEW_MAX_SAMPLES)  # long plans: coarser, never unbounded
            ts = np.append(np.arange(0.0, times[-1], step), times[-1])
            X, _, _ = traj.sample(ts)
            out.times[b] = ts
            out.poses[b] = [np.asarray(x) for x in X]
            out.duration = max(out.duration, times[-1])
        return out

    def load_door_preset(self, door: Any = None, start: dict[str, np.ndarray] | None = None,
                         operator: Any = None) -> None:
        """Replace the lists by the door mission's key poses (``planner.door.door_plan``), planned from the
        robot's current base and gripper poses when ``start`` has them (else from the default start). Like the
        headless mission, it plans from the door's geometry only (``models.door_geometry``), never from its
        springs or its latch's unlatch angle."""
        import models
        from planner import door as door_planner
        from server.door_mission import MISSION_PLAN

        if isinstance(door, models.DoorParams):
            door = models.door_geometry(door)
        kw: dict[str, Any] = dict(MISSION_PLAN)  # the headless mission's options: the same keypoints
        if start and "base" in start and "gripper" in start:
            kw.update(start_pose=start["base"], gripper_start=start["gripper"])
        try:
            plan = door_planner.door_plan(door, **kw)
        except ValueError:
            plan = door_planner.door_plan(door, **MISSION_PLAN)
        self.load_command(_door_plan_to_command(plan), operator)


def _check_segment(duration: float, mode: str, scaling: str) -> None:
    if not (isinstance(duration, (int, float)) and np.isfinite(duration) and 0 < duration <= bus.MAX_DURATION):
        raise ValueError(f"segment duration must be a positive number of seconds up to {bus.MAX_DURATION:g}, "
                         f"got {duration!r}")
    if mode not in MODES:
        raise ValueError(f"unknown interpolation mode {mode!r}; expected one of {MODES}")
    if scaling not in SCALINGS:
        raise ValueError(f"unknown time scaling {scaling!r}; expected one of {SCALINGS}")


def _door_plan_to_command(plan: Any) -> bus.KeypointsCmd:
    """A ``planner.door.DoorPlan`` -> :class:`bus.KeypointsCmd` (keypoints at t <= 0 dropped: the current pose
    is the implicit first keypoint; each keypoint carries the mode and scaling of the segment ending at it)."""
    out: dict[str, list[bus.Keypoint]] = {}
    for b in BODIES:
        path = getattr(plan, b)
        kps = []
        for i, (t, X) in enumerate(zip(path.times, path.poses)):
            if i == 0 or t <= 0:
                continue
            p = bus.pose_from_matrix(np.asarray(X))
            kps.append(bus.Keypoint(t=float(t), position=p.position, quaternion=p.quaternion,
                                    mode=path.modes[i - 1], scaling=path.scalings[i - 1]))
        out[b] = kps
    return bus.KeypointsCmd(base=out["base"], gripper=out["gripper"])


# --------------------------------------------------------------------------------------------------------------
# Static files (the help page)
# --------------------------------------------------------------------------------------------------------------


class StaticFileServer:
    """A tiny HTTP/1.0 file server for one folder (GET and HEAD only), on its own asyncio loop thread.

    Paths are resolved inside ``root``; anything outside it, or missing, is a 404.
    """

    def __init__(self, root: Path = STATIC_DIR, host: str = "127.0.0.1", port: int = 0) -> None:
        self.root = Path(root).resolve()
        self.host = host
        self.port = port
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None
        self._qthread: threading.Thread | None = None
        self._logged: set[str] = set()

    def start(self) -> int:
        """Start serving; returns the port (a free one when ``port`` was 0)."""
        ready = threading.Event()
        err: list[BaseException] = []

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                self._server = loop.run_until_complete(asyncio.start_server(self._handle, self.host, self.port))
                self.port = self._server.sockets[0].getsockname()[1]
            except BaseException as e:  # noqa: BLE001 - reported to the caller
                err.append(e)
                ready.set()
                return
            ready.set()
            loop.run_forever()
            self._server.close()
            loop.run_until_complete(self._server.wait_closed())
            loop.close()

        self._thread = threading.Thread(target=run, name="ui-static", daemon=True)
        self._thread.start()
        ready.wait(10)
        if err:
            raise err[0]
        return self.port

    def stop(self) -> None:
        """Stop serving and join the thread."""
        if self._loop is not None and self._thread is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5)
        self._loop = None

    def _resolve(self, target: str) -> Path | None:
        path = urllib.parse.unquote(urllib.parse.urlsplit(target).path)
        rel = path.lstrip("/") or "help.html"
        p = (self.root / rel).resolve()
        if not p.is_relative_to(self.root) or not p.is_file():
            return None
        return p

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            line = await asyncio.wait_for(reader.readline(), 5)
            while True:  # skip the headers
                h = await asyncio.wait_for(reader.readline(), 5)
                if h in (b"\r\n", b"\n", b""):
                    break
            parts = line.decode("latin-1").split()
            if len(parts) < 2 or parts[0] not in ("GET", "HEAD"):
                status, body, ctype = "405 Method Not Allowed", b"only GET and HEAD\n", "text/plain"
            else:
                p = self._resolve(parts[1])
                if p is None:
                    status, body, ctype = "404 Not Found", b"not found\n", "text/plain"
                else:
                    status, body = "200 OK", p.read_bytes()
                    ctype = mimetypes.guess_type(p.name)[0] or "application/octet-stream"
            head = (f"HTTP/1.0 {status}\r\nContent-Type: {ctype}; charset=utf-8\r\nContent-Length: {len(body)}\r\n"
                    "Cache-Control: no-cache\r\nConnection: close\r\n\r\n").encode("latin-1")
            writer.write(head + (b"" if parts and parts[0] == "HEAD" else body))
            await writer.drain()
        except (asyncio.TimeoutError, ConnectionError):
            pass
        finally:
            writer.close()


# --------------------------------------------------------------------------------------------------------------
# The UI node
# --------------------------------------------------------------------------------------------------------------


class _Operator:
    """One browser tab: its control panel handles, selection and liveliness token."""

    def __init__(self, client: Any, ident: str) -> None:
        self.client = client
        self.ident = ident
        self.token: Any = None
        self.selected: dict[str, int | None] = {b: None for b in BODIES}
        self.h: dict[str, Any] = {}
        # The panel's refresh writes its widgets; viser calls their on_update callbacks synchronously in the
        # writing thread, so an echo of the refresh's own writes is a callback in the refreshing thread. An
        # operator's edit arrives in viser's thread pool and is never muted, even during a refresh.
        self.refresh_lock = threading.RLock()
        self.refresh_thread: int | None = None
        self.speed_set_at = -math.inf  # monotonic time of this operator's last move of the speed slider

    @property
    def refreshing(self) -> bool:
        """Whether the calling thread is the one refreshing this panel (a widget callback is then an echo)."""
        return self.refresh_thread == threading.get_ident()


class UiNode:
    """The browser UI on ``http://host:port`` talking to the bus of ``session_or_config``.

    ``session_or_config``: an open ``zenoh.Session`` (not closed by :meth:`stop`), a ``zenoh.Config``, or None
    (a default loopback peer, :func:`bus.open_session`). ``help_port`` (0: a free one) serves ``web_static/``.
    ``shadows=False`` makes rendering cheaper for software WebGL.
    """

    def __init__(self, session_or_config: Any = None, robot: str = bus.DEFAULT_ROBOT, host: str = "127.0.0.1",
                 port: int = 8080, help_port: int | None = None, verbose: bool = False, shadows: bool = True) -> None:
        bus.key_state(robot)  # validates the name
        self.robot = robot
        self.host = host
        self.port = port
        self.help_port = port + 1 if help_port is None else help_port
        self.verbose = verbose
        self.shadows = shadows
        self._session_arg = session_or_config
        self.session: Any = None
        self._own_session = False
        self.node_id = secrets.token_hex(3)
        self.editor = KeypointEditor()
        self.server: Any = None
        self.static: StaticFileServer | None = None
        self.model: bus.ModelDescription | None = None
        self._late = LateTicks()
        self.status: bus.Status | None = None
        self._state: bus.State | None = None
        self._state_seq = 0
        self._state_stamp = time.monotonic()  # wall time of the last state received
        self._sim_lost = False  # q/status went unanswered: ask q/model again when it answers
        self._plan: bus.Plan | None = None
        self._plan_seq = 0
        self._events: collections.deque[bus.Event] = collections.deque(maxlen=6)
        self._events_seq = 0
        # the door mission's figures over the states seen since the last reset: a server.door_mission.LiveMetrics
        # made when the model (the door's place) arrives, so that start-up imports no simulation code
        self.metrics: Any = None
        self._metrics_lock = threading.Lock()  # the UI's own threads only (the loop, viser's handlers, queries)
        # states and events for the metrics, in arrival order: zenoh's callbacks append (deque.append takes no
        # lock of ours), the UI loop folds them in (DESIGN: callbacks never block)
        self._metrics_inbox: collections.deque[tuple[str, Any, bool]] = collections.deque(maxlen=100_000)
        # the door mission's phase logic run from the browser (run_door_mission): its thread, mission and outcome
        self._mission_thread: threading.Thread | None = None
        self._mission_lock = threading.Lock()  # two clicks start one run
        self._mission_stop_event = threading.Event()  # Stop, before the mission object exists too
        self._mission: Any = None
        self.mission_report: dict[str, Any] | None = None
        self.mission_status = ""
        self._plot: collections.deque[tuple] = collections.deque(maxlen=int(PLOT_WINDOW_S * PLOT_HZ))
        self._last_plot_t = -1e9
        self._ops: dict[int, _Operator] = {}
        self._ops_lock = threading.RLock()
        self._scene_lock = threading.RLock()
        # one replan at a time, computed and drawn under it: the readout thread's refresh and the viser loop's
        # drags both replan, and a slower one finishing last would otherwise draw the older keypoints
        self._replan_lock = threading.Lock()
        self._body_handles: dict[str, Any] = {}
        self._sent: dict[str, np.ndarray] = {}  # last pose sent per scene node
        self._feet: list[tuple[int, np.ndarray]] | None = None
        self._body_index: dict[str, int] = {}
        self._ghost_handles: dict[str, Any] = {}
        self._gizmos: dict[int, Any] = {}
        self._drag_pending: dict[int, tuple[int, Any]] = {}  # keypoint -> (operator, handle) of its newest move
        self._lock_labels: dict[int, Any] = {}
        self._kp_labels: dict[int, Any] = {}
        self._gizmo_version = -1
        self._preview_start: dict[str, np.ndarray] = {}
        self._preview_stamp = 0.0
        self.preview: Preview = Preview()
        self.preview_version = 0  # bumps on every redraw of the preview (tests read it)
        self.active_plan_version = 0  # bumps on every redraw of the bus plan
        self.follow = False
        self._stop = threading.Event()
        self.scene_ready = threading.Event()  # set once the q/model scene is drawn
        self._thread: threading.Thread | None = None
        self._qthread: threading.Thread | None = None
        self._logged: set[str] = set()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._playback: Any = None
        self._playback_stamp = 0.0
        self._timeline_set = float("nan")
        self.timings: collections.deque[float] = collections.deque(maxlen=1000)  # ms per preview redraw

    # ---------------------------------------------------------------------------------------------- lifecycle
    def start(self) -> "UiNode":
        """Open the bus, start the viser server, the help server and the update thread."""
        import viser
        import zenoh

        if self._session_arg is None:
            self.session, self._own_session = bus.open_session(), True
        elif isinstance(self._session_arg, zenoh.Config):
            self.session, self._own_session = zenoh.open(self._session_arg), True
        else:
            self.session = self._session_arg
        r = self.robot
        for kind in ("keypoints", "sim", "estop", "gripper"):
            self._pubs[kind] = self.session.declare_publisher(bus.key_cmd(r, kind))
        self._subs.append(self.session.declare_subscriber(bus.key_state(r), self._on_state_sample))
        self._subs.append(self.session.declare_subscriber(bus.key_plan(r), self._on_plan_sample))
        self._subs.append(self.session.declare_subscriber(bus.key_events(r), self._on_event_sample))
        self._subs.append(self.session.declare_subscriber(f"{bus.PREFIX}/{r}/playback", self._on_playback_sample))
        self._pub_playback = self.session.declare_publisher(f"{bus.PREFIX}/{r}/cmd/playback")

        self.static = StaticFileServer(STATIC_DIR, self.host, self.help_port)
        self.help_port = self.static.start()
        self.server = viser.ViserServer(host=self.host, port=self.port, label="quadmanip", verbose=self.verbose)
        self.port = self.server.get_port()
        self._build_static_scene()
        self._build_shared_gui()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._thread = threading.Thread(target=self._loop, name="ui-loop", daemon=True)
        self._thread.start()
        self._qthread = threading.Thread(target=self._query_loop, name="ui-query", daemon=True)
        self._qthread.start()
        return self

    def stop(self) -> None:
        """Stop a door mission run from here, the update thread, the servers, the operators' tokens and (if
        owned) the session."""
        self.stop_door_mission()
        if self._mission_thread is not None:  # it ends at its next state and resumes the sim if it ran
            self._mission_thread.join(60)
        self._stop.set()
        for th in (self._thread, self._qthread):
            if th is not None:
                th.join(5)
        with self._ops_lock:
            for op in self._ops.values():
                if op.token is not None:
                    try:
                        op.token.undeclare()
                    except Exception:  # noqa: BLE001 - session may be closing
                        pass
            self._ops.clear()
        bus.undeclare_all(self._subs)
        self._subs.clear()
        bus.undeclare_all(list(self._pubs.values()) + [getattr(self, "_pub_playback", None)])
        self._pubs.clear()
        if self.server is not None:
            self.server.stop()
        if self.static is not None:
            self.static.stop()
        if self._own_session and self.session is not None:
            self.session.close()
        self.session = None

    def __enter__(self) -> "UiNode":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def url(self) -> str:
        """The UI's address."""
        return f"http://{self._public_host()}:{self.port}"

    @property
    def help_url(self) -> str:
        """The help page's address."""
        return f"http://{self._public_host()}:{self.help_port}/help.html"

    def _public_host(self) -> str:
        return "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host

    # ---------------------------------------------------------------------------------------------- bus in
    def _on_state_sample(self, sample: Any) -> None:
        """Zenoh thread: decode and keep the latest state; append a plot sample (never blocks, never calls zenoh)."""
        try:
            st = bus.decode(sample.payload.to_bytes(), bus.State)
        except (msgspec.ValidationError, msgspec.DecodeError):
            return
        jump = self._state is not None and st.source == "playback" and st.t > self._state.t + SEEK_JUMP
        self._state = st
        self._state_seq += 1
        self._state_stamp = time.monotonic()
        self._metrics_inbox.append(("state", st, jump))
        if st.t < self._last_plot_t:  # reset or playback seek: restart the plots
            self._plot.clear()
        if st.t - self._last_plot_t >= 1.0 / PLOT_HZ or st.t < self._last_plot_t:
            self._last_plot_t = st.t
            ff = (list(st.foot_forces) + [0.0] * 4)[:4]
            self._plot.append((st.t, st.base_error, st.gripper_error, st.door_angle, st.handle_angle,
                               st.gripper_force, *ff))

    def _on_plan_sample(self, sample: Any) -> None:
        try:
            self._plan = bus.decode(sample.payload.to_bytes(), bus.Plan)
            self._plan_seq += 1
        except (msgspec.ValidationError, msgspec.DecodeError):
            pass

    def _on_playback_sample(self, sample: Any) -> None:
        try:
            self._playback = bus.decode(sample.payload.to_bytes(), bus.PlaybackStatus)
            self._playback_stamp = time.monotonic()
        except (msgspec.ValidationError, msgspec.DecodeError):
            pass

    def _on_event_sample(self, sample: Any) -> None:
        try:
            ev = bus.decode(sample.payload.to_bytes(), bus.Event)
        except (msgspec.ValidationError, msgspec.DecodeError):
            return
        self._events.append(ev)
        self._events_seq += 1
        self._metrics_inbox.append(("event", ev, False))

    def fold_metrics(self) -> None:
        """UI loop: the states and events received since the last call into the live metrics, in arrival
        order; a state earlier than the metrics' last (a reset) or a playback seek forward starts them afresh."""
        inbox = self._metrics_inbox
        with self._metrics_lock:
            while inbox:
                kind, msg, jump = inbox.popleft()
                m = self.metrics
                if m is None:
                    continue
                if kind == "event":
                    m.add_event(msg)
                    continue
                if msg.t < m.t_last or jump:
                    m.reset()
                m.add_state(msg)

    # ---------------------------------------------------------------------------------------------- bus out
    def publish(self, cmd: Any) -> None:
        """Publish a typed command on its ``cmd/<kind>`` key."""
        self._pubs[bus.command_kind(cmd)].put(bus.encode(cmd))

    def estop(self, source: str = "ui") -> None:
        """Engage the emergency stop."""
        self.publish(bus.EstopCmd(action="engage", source=source))

    def execute(self, source: str = "ui", operator: str = "") -> bus.KeypointsCmd:
        """Send the edited keypoints (start now); ``operator``: the sending operator's ident, whose leaving then
        holds the plan (empty: any operator's leaving does)."""
        cmd = self.editor.to_command("now", ident=f"{self.node_id}-{source}")
        if operator:
            cmd.source = bus.alive_name("operator", operator)
        self.publish(cmd)
        return cmd

    def stop_motion(self, source: str = "ui") -> None:
        """Send empty keypoint lists: the base holds its pose in the world, the gripper its pose on the base."""
        self.publish(bus.KeypointsCmd(id=f"{self.node_id}-{source}-stop"))

    # ---------------------------------------------------------------------------------------------- scene
    def _build_static_scene(self) -> None:
        s = self.server
        s.scene.set_up_direction("+z")
        s.scene.configure_default_lights(enabled=True, cast_shadow=self.shadows)
        s.initial_camera.position = (-1.1, -1.7, 1.2)
        s.initial_camera.look_at = (0.5, 0.0, 0.45)
        s.scene.add_grid("/grid", width=8.0, height=8.0, cell_size=0.5, position=(0.0, 0.0, 0.001))
        self._base_frame = s.scene.add_frame("/frames/base", axes_length=0.25, axes_radius=0.008, visible=False)
        self._gripper_frame = s.scene.add_frame("/frames/gripper", axes_length=0.12, axes_radius=0.005,
                                                visible=False)
        unit = np.zeros((4, 2, 3))
        unit[:, 1, 2] = 0.01  # never a zero-length arrow (its direction would be NaN in the browser)
        self._forces = s.scene.add_arrows("/forces/feet", points=unit, colors=(230, 120, 20),
                                          shaft_radius=0.008, head_radius=0.02, head_length=0.04, visible=False)
        empty = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.01]]])
        self._edit_paths = {
            "base": s.scene.add_line_segments("/plan/edit/base_path", empty, (20, 110, 255), thickness=0.012,
                                              visible=False),
            "gripper": s.scene.add_line_segments("/plan/edit/gripper_path", empty, (230, 30, 160),
                                                 thickness=0.008, visible=False),
        }
        self._edit_triads = {
            b: s.scene.add_batched_axes(f"/plan/edit/{b}_triads", np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)),
                                        axes_length=0.06, axes_radius=0.004, visible=False) for b in BODIES}
        self._active_paths = {
            "base": s.scene.add_line_segments("/plan/active/base_path", empty, (120, 120, 120), thickness=0.006,
                                              visible=False),
            "gripper": s.scene.add_line_segments("/plan/active/gripper_path", empty, (120, 120, 120),
                                                 thickness=0.005, visible=False),
        }
        self._status_label = s.scene.add_label("/labels/waiting", "waiting for the sim node (q/model)...",
                                               position=(0.0, 0.0, 0.8))

    def _build_model_scene(self, model: bus.ModelDescription) -> None:
        """Draw the bodies (one batched mesh each) and prepare the gripper ghost."""
        s = self.server
        meshes = body_meshes(model)
        self._body_index = {b: i for i, b in enumerate(model.bodies)}
        with self._scene_lock, s.atomic():
            for name, parts in meshes.items():
                # one pose per body: a frame node, with the body's batched mesh(es) as children
                self._body_handles[name] = s.scene.add_frame(f"/world/{name}", show_axes=False)
                for j, (rgb, alpha, mesh) in enumerate(parts):
                    s.scene.add_mesh_simple(f"/world/{name}/m{j}", np.asarray(mesh.vertices, np.float32),
                                            np.asarray(mesh.faces, np.uint32), color=rgb,
                                            opacity=None if alpha >= 1.0 else alpha)
                if any(w in name for w in GHOST_BODY_WORDS) and name in self._body_index:
                    self._ghost_handles[name] = s.scene.add_frame(f"/plan/ghost/{name}", show_axes=False,
                                                                  visible=False)
                    for j, (_, _, mesh) in enumerate(parts):
                        s.scene.add_mesh_simple(f"/plan/ghost/{name}/m{j}", np.asarray(mesh.vertices, np.float32),
                                                np.asarray(mesh.faces, np.uint32), color=(230, 30, 160),
                                                opacity=0.35, cast_shadow=False, receive_shadow=False)
            if not self.scene_ready.is_set():
                self._status_label.remove()
            self.scene_ready.set()
            self._base_frame.visible = True
            self._gripper_frame.visible = True
            self._forces.visible = True

    def _update_scene(self, st: bus.State) -> None:
        """Pose every body from ``st.body_poses`` (7 numbers per body: x y z qw qx qy qz) in one atomic batch.

        Only what moved more than :data:`POSE_EPS` (m, or quaternion components) since it was last sent goes out,
        so a still robot and the static world cost nothing."""
        s = self.server
        bp = np.asarray(st.body_poses, dtype=float).reshape(-1, 7) if st.body_poses else np.zeros((0, 7))
        frames = np.array([st.base.position + st.base.quaternion, st.gripper.position + st.gripper.quaternion])
        feet = self._feet_positions(bp)
        pts = None
        if feet is not None and len(st.foot_forces) >= len(feet):
            pts = np.zeros((len(feet), 2, 3))
            pts[:, 0] = feet
            pts[:, 1] = feet
            pts[:, 1, 2] += FORCE_SCALE * np.maximum(np.asarray(st.foot_forces[:len(feet)]), 0.0) + 1e-3
        with self._scene_lock, s.atomic():
            for name, h in self._body_handles.items():
                i = self._body_index.get(name)
                if i is None or i >= len(bp):
                    continue
                last = self._sent.get(name)
                if last is None or np.max(np.abs(last - bp[i])) > POSE_EPS:
                    h.position = bp[i, :3]
                    h.wxyz = bp[i, 3:]
                    self._sent[name] = bp[i].copy()
            for key, h, row in (("/frames/base", self._base_frame, frames[0]),
                                ("/frames/gripper", self._gripper_frame, frames[1])):
                last = self._sent.get(key)
                if last is None or np.max(np.abs(last - row)) > POSE_EPS:
                    h.position, h.wxyz = row[:3], row[3:]
                    self._sent[key] = row
            last = self._sent.get("/forces")
            if pts is not None and (last is None or np.max(np.abs(last - pts)) > 2e-3):
                self._forces.points = pts
                self._sent["/forces"] = pts
        if self.follow:
            self._follow_camera(np.asarray(st.base.position))

    def _feet_positions(self, bp: np.ndarray) -> np.ndarray | None:
        """World positions of the foot geoms (``ModelDescription.feet``, FL FR RL RR): p = R_body p_local + t."""
        if self.model is None:
            return None
        if self._feet is None:
            feet = self.model.feet or [f"{f}_foot" for f in FOOT_ORDER]
            found = []
            for f in feet:
                g = next((g for g in self.model.geoms if g.name == f), None)
                if g is None or g.body not in self._body_index:
                    self._feet = []
                    return None
                found.append((self._body_index[g.body], np.asarray(g.pos, dtype=float)))
            self._feet = found
        if not self._feet or max(i for i, _ in self._feet) >= len(bp):
            return None
        return np.asarray([wxyz_xyz_matrix(bp[i, 3:], bp[i, :3])[:3, :3] @ p + bp[i, :3] for i, p in self._feet])

    def _follow_camera(self, base: np.ndarray) -> None:
        """Translate each client's camera with the base (keeps the operator's viewing direction)."""
        for client in self.server.get_clients().values():
            cam = client.camera
            offset = np.asarray(cam.position) - np.asarray(cam.look_at)
            target = np.array([base[0], base[1], 0.4])
            if np.linalg.norm(target - np.asarray(cam.look_at)) > 0.01:
                with client.atomic():
                    cam.look_at = target
                    cam.position = target + offset

    # ---------------------------------------------------------------------------------------------- preview
    def _current_start(self) -> dict[str, np.ndarray]:
        st = self._state
        if st is None:
            return {}
        return {"base": pose_matrix(st.base), "gripper": pose_matrix(st.gripper)}

    def replan(self) -> Preview:
        """Run the planner on the edited keypoints from the robot's current poses and redraw the preview (one
        replan at a time: the last one to start is the last one drawn)."""
        with self._replan_lock:
            return self._replan()

    def _replan(self) -> Preview:
        t0 = time.perf_counter()
        start = self._current_start()
        if not start:
            start = {"base": np.eye(4), "gripper": np.eye(4)}
            start["base"][2, 3] = 0.38
        try:
            pv = self.editor.preview(start)
        except Exception as e:  # noqa: BLE001 - shown to the operators, never kills a callback
            pv = Preview(error=f"{type(e).__name__}: {e}")
        self._preview_start = start
        self._preview_stamp = time.monotonic()
        # gripper without keypoints rides on the base: T_g(t) = T_b(t) T_b(0)^-1 T_g(0)
        if "gripper" not in pv.poses and "base" in pv.poses and "gripper" in start:
            rel = np.linalg.inv(start["base"]) @ start["gripper"]
            pv.times["gripper"] = pv.times["base"]
            pv.poses["gripper"] = [X @ rel for X in pv.poses["base"]]
        self.preview = pv
        self._draw_preview(pv)
        self.timings.append((time.perf_counter() - t0) * 1e3)
        return pv

    def _draw_preview(self, pv: Preview) -> None:
        s = self.server
        with self._scene_lock, s.atomic():
            for b in BODIES:
                poses = pv.poses.get(b)
                if not poses or len(poses) < 2:
                    self._edit_paths[b].visible = False
                    self._edit_triads[b].visible = False
                    continue
                P = np.asarray([X[:3, 3] for X in poses])
                self._edit_paths[b].points = np.stack([P[:-1], P[1:]], axis=1).astype(np.float32)
                self._edit_paths[b].visible = True
                step = max(1, int(round(TRIAD_EVERY_S / PREVIEW_DT)))
                idx = list(range(0, len(poses), step))
                if idx[-1] != len(poses) - 1:
                    idx.append(len(poses) - 1)
                q = np.asarray([matrix_wxyz_xyz(poses[i])[0] for i in idx], np.float32)
                self._edit_triads[b].batched_wxyzs = q
                self._edit_triads[b].batched_positions = P[idx].astype(np.float32)
                self._edit_triads[b].visible = True
            self._draw_ghost(pv)
            self.preview_version += 1

    def _draw_ghost(self, pv: Preview) -> None:
        """Ghost of the gripper bodies at the gripper's goal: T_body_goal = T_goal T_site^-1 T_body (now)."""
        st = self._state
        poses = pv.poses.get("gripper")
        if not self._ghost_handles or st is None or not poses or not st.body_poses:
            for h in self._ghost_handles.values():
                h.visible = False
            return
        bp = np.asarray(st.body_poses, dtype=float).reshape(-1, 7)
        site_inv = np.linalg.inv(pose_matrix(st.gripper))
        goal = poses[-1]
        for name, h in self._ghost_handles.items():
            row = bp[self._body_index[name]]
            X = goal @ site_inv @ wxyz_xyz_matrix(row[3:], row[:3])
            q, p = matrix_wxyz_xyz(X)
            h.wxyz, h.position, h.visible = q, p, True

    def _draw_active_plan(self, plan: bus.Plan) -> None:
        """The plan the sim is executing (from the bus), in grey."""
        with self._scene_lock, self.server.atomic():
            for b, path in (("base", plan.base_path), ("gripper", plan.gripper_path)):
                if len(path) < 2:
                    self._active_paths[b].visible = False
                    continue
                P = np.asarray([p.position for p in path], np.float32)
                self._active_paths[b].points = np.stack([P[:-1], P[1:]], axis=1)
                self._active_paths[b].visible = True
            self.active_plan_version += 1

    # ---------------------------------------------------------------------------------------------- gizmos
    def _sync_gizmos(self) -> None:
        """Create / remove / re-pose the keypoint gizmos after a list change (not during drags)."""
        s = self.server
        live: set[int] = set()
        with self._scene_lock, s.atomic():
            snap = self.editor.snapshot()  # inside the lock: a later edit's sync cannot finish before this one
            for b, ks in snap.items():
                for i, k in enumerate(ks):
                    live.add(k.kid)
                    q, p = matrix_wxyz_xyz(k.pose)
                    h = self._gizmos.get(k.kid)
                    if h is None:
                        h = s.scene.add_transform_controls(f"/keypoints/{b}/k{k.kid}",
                                                           scale=0.25 if b == "base" else 0.15,
                                                           line_width=2.0, depth_test=False, wxyz=q, position=p)
                        h.on_update(self._make_drag_cb(k.kid))
                        self._gizmos[k.kid] = h
                    elif self.editor.locks.get(k.kid) is None:
                        h.wxyz, h.position = q, p
                    text = f"{'B' if b == 'base' else 'G'}{i + 1}"
                    lab = self._kp_labels.get(k.kid)
                    if lab is None:
                        self._kp_labels[k.kid] = s.scene.add_label(f"/keypoints/{b}/k{k.kid}/label", text,
                                                                   position=(0.0, 0.0, 0.05))
                    elif lab.text != text:
                        lab.text = text
            for kid in list(self._gizmos):
                if kid not in live:
                    self._gizmos.pop(kid).remove()
                    self._kp_labels.pop(kid, None)
                    lab = self._lock_labels.pop(kid, None)
                    if lab is not None:
                        lab.remove()

    def _make_drag_cb(self, kid: int) -> Callable[[Any], Any]:
        # async: viser awaits it on its loop, so start / update / end are handled in order (a plain def would
        # run in the thread pool, possibly out of order). A move only records the newest pose and schedules one
        # replan: moves that arrive meanwhile coalesce into it, so a client's next message (an E-STOP click) waits
        # for one replan at most, not for one per queued move (0.18 s each with 500 keypoints)
        async def cb(event: Any) -> None:
            if event.phase == "update":
                fresh = kid not in self._drag_pending
                self._drag_pending[kid] = (event.client_id, event.target)
                if fresh:
                    asyncio.get_running_loop().call_soon(self._run_pending_drag, kid)
                return
            self._run_pending_drag(kid)  # a start or an end comes after the moves before it
            self.on_drag(kid, event.client_id, event.phase, event.target)
        return cb

    def _run_pending_drag(self, kid: int) -> None:
        """Apply the newest recorded move of ``kid`` (if any is pending)."""
        pending = self._drag_pending.pop(kid, None)
        if pending is not None:
            self.on_drag(kid, pending[0], "update", pending[1])

    def on_drag(self, kid: int, client_id: int, phase: str, handle: Any) -> None:
        """A gizmo message from ``client_id`` (phase start / update / end). The first operator to start a drag
        holds the keypoint's lock; moves by anyone else are undone. Every accepted move replans."""
        try:
            if phase == "start":
                if self.editor.lock(kid, client_id):
                    self._show_lock(kid, client_id)
                    self._select(client_id, kid)  # grabbing a gizmo selects its keypoint in that operator's panel
                else:
                    self._notify(client_id, "Keypoint locked",
                                 f"operator {self.editor.locks.get(kid)} is dragging this keypoint")
                return
            pose = wxyz_xyz_matrix(handle.wxyz, handle.position)
            try:
                self.editor.set_pose(kid, pose, operator=client_id)
            except ValueError:
                if phase == "end":
                    self._notify(client_id, "Keypoint locked", "another operator is dragging this keypoint")
                _, _, k = self.editor.find(kid)  # undo the refused move for everyone
                q, p = matrix_wxyz_xyz(k.pose)
                handle.wxyz, handle.position = q, p
                return
            self.replan()
            if self._live_edit(client_id):
                op = self._ops.get(client_id)
                self.execute(source=f"drag{client_id}", operator=op.ident if op is not None else "")
            self._refresh_operators(pose_only=True)
            if phase == "end":
                self.editor.unlock(kid, client_id)
                self._hide_lock(kid)
        except ValueError:  # keypoint deleted meanwhile
            pass

    def gizmo_name(self, kid: int, timeout: float = 0.0) -> str:
        """The scene name of keypoint ``kid``'s transform gizmo, waiting up to ``timeout`` s for it to be drawn
        (a keypoint is in the editor's list a moment before its gizmo is in the scene)."""
        deadline = time.monotonic() + timeout
        while True:
            h = self._gizmos.get(kid)
            if h is not None:
                return h.name
            self.editor.find(kid)  # ValueError "no keypoint with id ..." when there is none
            if time.monotonic() >= deadline:
                raise ValueError(f"keypoint {kid}'s gizmo was not drawn within {timeout:.1f} s")
            time.sleep(0.005)

    def inject_gizmo(self, kid: int, client_id: int, phase: str, pose: np.ndarray | None = None,
                     timeout: float = 5.0) -> None:
        """Feed viser the message a browser sends when operator ``client_id`` drags keypoint ``kid``'s gizmo
        (``phase`` "start", "update" with ``pose``, or "end"), through viser's own message dispatch, and wait
        until it has been dispatched. For scripted demos, tests and benchmarks."""
        from viser import _messages

        name = self.gizmo_name(kid, timeout)
        if phase == "start":
            msg: Any = _messages.TransformControlsDragStartMessage(name=name)
        elif phase == "end":
            msg = _messages.TransformControlsDragEndMessage(name=name)
        elif phase == "update":
            if pose is None:
                raise ValueError("a gizmo update needs a pose")
            q, p = matrix_wxyz_xyz(_check_pose(pose, "gizmo pose"))
            msg = _messages.TransformControlsUpdateMessage(name=name, wxyz=tuple(map(float, q)),
                                                           position=tuple(map(float, p)))
        else:
            raise ValueError(f"unknown gizmo phase {phase!r}; expected start, update or end")
        ws = self.server._websock_server
        fut = asyncio.run_coroutine_threadsafe(ws._handle_incoming_message(client_id, msg),
                                               self.server.get_event_loop())
        fut.result(timeout)

    def _select(self, client_id: int, kid: int) -> None:
        with self._ops_lock:
            op = self._ops.get(client_id)
        if op is None:
            return
        body, _, _ = self.editor.find(kid)
        if op.selected[body] != kid:
            op.selected[body] = kid
            self._refresh_operator(op)

    def _show_lock(self, kid: int, client_id: int) -> None:
        h = self._gizmos.get(kid)
        if h is None:
            return
        name = f"{h.name}/lock"
        self._lock_labels[kid] = self.server.scene.add_label(name, f"locked by operator {client_id}",
                                                             position=(0.0, 0.0, 0.12))

    def _hide_lock(self, kid: int) -> None:
        lab = self._lock_labels.pop(kid, None)
        if lab is not None:
            lab.remove()

    def _live_edit(self, client_id: int) -> bool:
        """Whether operator ``client_id`` ticked "Live edit" (drags are sent at once)."""
        with self._ops_lock:
            op = self._ops.get(client_id)
        return op is not None and "live" in op.h and bool(op.h["live"].value)

    # ---------------------------------------------------------------------------------------------- GUI
    def _build_shared_gui(self) -> None:
        """Panels every operator shares: safety (e-stop, readouts, events) and plots."""
        import viser.uplot as uplot

        g = self.server.gui
        g.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        safety = g.add_panel()
        with safety.add_tab("Safety"):
            self._estop_btn = g.add_button("E-STOP", color="red", icon=None, order=0)
            self._estop_btn.on_click(self._ordered(lambda e: self.estop(source=f"operator{e.client_id}")))
            self._clear_btn = g.add_button("Clear e-stop", color="gray", order=1)
            self._clear_btn.on_click(self._ordered(
                lambda e: self.publish(bus.EstopCmd(action="clear", source=f"operator{e.client_id}"))))
            self._readout = g.add_markdown("waiting for the sim node...", order=2)
            self._events_md = g.add_markdown("", order=3)
        with safety.add_tab("Mission"):
            # the door mission's metrics (DESIGN's report) over the states since the last reset, live
            self._metrics_md = g.add_markdown("no states yet", order=0)
            self._metrics_reset = g.add_button("Reset metrics", color="gray", order=1)
            self._metrics_reset.on_click(lambda e: self.reset_metrics())
            # the headless mission's phase logic against this sim node, in lock step (server/door_bus.py)
            self._mission_run = g.add_button("Run door mission", color="green", order=2,
                                             hint="reset the sim and run `quadmanip mission door`'s phases: "
                                                  "conditions, retries, release; Stop, E-STOP or play ends it")
            self._mission_run.on_click(lambda e: self.run_door_mission())
            self._mission_stop = g.add_button("Stop mission", color="gray", order=3)
            self._mission_stop.on_click(lambda e: self.stop_door_mission())
        safety.float(x=15, y=-15, width=320)
        # hotkeys (also in the command palette); the help page lists them

        for label, key, desc, fn in (
            ("Emergency stop", "escape", "cmd/estop engage", lambda: self.estop(source="hotkey")),
            ("Play / pause", "space", "cmd/sim pause or resume", self.toggle_pause),
            ("Step", "N", "cmd/sim step 10 physics steps (while paused)",
             lambda: self.publish(bus.SimCmd(action="step", n=10))),
            ("Execute keypoints", "X", "cmd/keypoints with the edited keypoints", lambda: self.execute("hotkey")),
            ("Camera follows", "F", "toggle: the camera follows the base",
             lambda: self._set_follow(not self.follow)),
        ):
            cmd = g.add_command(label, hotkey=key, description=desc)  # type: ignore[arg-type]
            cmd.on_trigger(lambda e, fn=fn: fn())

        self._plots: dict[str, Any] = {}
        t = np.zeros(2)
        axes = (uplot.Axis(), uplot.Axis(size=60))  # room for labels like -0.0015
        scales = {"x": uplot.Scale(time=False, auto=True)}

        def series(*labels: str) -> tuple:
            colors = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e")
            return (uplot.Series(label="t (s)"),) + tuple(
                uplot.Series(label=lb, stroke=colors[i % 4], width=1.5) for i, lb in enumerate(labels))

        # uPlot charts inside a separate panel (add_panel) wash out the 3D canvas in viser 1.1.1 (seen here in
        # headless Chromium): they live in a folder at the bottom of the control panel instead.
        with g.add_folder("Plots", order=1000):
            specs = {
                "error": ("Tracking error (mm)", ("gripper", "base")),  # mm: standing, metres read 0
                "door": ("Door / handle (deg)", ("door", "handle")),  # as the readouts and the metrics
                "gripper_force": ("Gripper force (N)", ("force",)),
                "feet": ("Foot normal forces (N)", FOOT_ORDER),
            }
            for key, (title, labels) in specs.items():
                self._plots[key] = g.add_uplot(tuple([t] * (len(labels) + 1)), series(*labels), title=title,
                                               axes=axes, scales=scales, aspect=1.8)

        # timeline (playback only), shared
        self._timeline = g.add_slider("Timeline (s)", min=0.0, max=1.0, step=0.01, initial_value=0.0,
                                      visible=False, order=900)
        self._timeline.on_update(self._on_timeline)

    def _on_connect(self, client: Any) -> None:
        """A new operator: own control panel and a liveliness token ``alive/operator/<node>-<client>``."""
        op = _Operator(client, f"{self.node_id}-{client.client_id}")
        try:
            op.token = self.session.liveliness().declare_token(bus.key_alive_operator(self.robot, op.ident))
        except Exception as e:  # noqa: BLE001 - the UI still works without the token
            print(f"[ui] could not declare the operator token: {e}")
        with self._ops_lock:
            self._ops[client.client_id] = op
        self._build_operator_gui(op)
        self._refresh_operator(op)

    def _on_disconnect(self, client: Any) -> None:
        with self._ops_lock:
            op = self._ops.pop(client.client_id, None)
        for kid in self.editor.release_all(client.client_id):
            self._hide_lock(kid)
        if op is not None and op.token is not None:
            try:
                op.token.undeclare()
            except Exception:  # noqa: BLE001
                pass

    def operators(self) -> list[str]:
        """Liveliness idents of the connected operators."""
        with self._ops_lock:
            return [op.ident for op in self._ops.values()]

    def _notify(self, client_id: int, title: str, body: str) -> None:
        with self._ops_lock:
            op = self._ops.get(client_id)
        if op is not None:
            op.client.add_notification(title, body, auto_close_seconds=4.0, color="yellow")

    @staticmethod
    def _ordered(cb: Callable[[Any], Any]) -> Callable[[Any], Any]:
        """``cb`` as an async callback: viser awaits those on its loop in the order the browser's messages
        arrived, while plain functions run in its thread pool in any order (measured under load: an Execute
        clicked before Stop ran after it, and the robot moved again after the Stop). For buttons only: the
        value widgets' callbacks stay plain, because the panel's refresh mutes the echoes of its own writes
        while it writes them (``_Operator.refreshing``), which a callback deferred to the loop would miss."""
        async def run(event: Any) -> None:
            cb(event)
        return run

    def _build_operator_gui(self, op: _Operator) -> None:
        g = op.client.gui
        h = op.h
        cid = op.client.client_id
        g.add_markdown(f"Operator **{op.ident}** · [Help]({self.help_url})")
        with g.add_folder("Simulation"):
            h["play"] = g.add_button_group("Sim", ("Play", "Pause", "Step", "Reset"))
            h["play"].on_click(self._ordered(lambda e: self._sim_button(e.target.value)))
            h["speed"] = g.add_slider("Speed", min=0.1, max=4.0, step=0.1, initial_value=1.0)
            h["speed"].on_update(lambda e: self._speed_changed(op, float(e.target.value)))
            h["follow"] = g.add_checkbox("Camera follows", initial_value=self.follow)
            h["follow"].on_update(lambda e: self._set_follow(bool(e.target.value)))
            h["grip"] = g.add_button_group("Gripper", ("Open", "Close"))
            h["grip"].on_click(self._ordered(
                lambda e: self.publish(bus.GripperCmd(action=e.target.value.lower()))))
        for b in BODIES:
            with g.add_folder(f"{b.capitalize()} keypoints"):
                h[f"{b}_sel"] = g.add_dropdown(f"{b.capitalize()} keypoint", ("(none)",), initial_value="(none)")
                h[f"{b}_sel"].on_update(lambda e, b=b: self._on_select(op, b, e.target.value))
                h[f"{b}_add"] = g.add_button(f"Add {b}")
                h[f"{b}_add"].on_click(self._ordered(lambda e, b=b: self._gui_add(op, b)))
                h[f"{b}_ins"] = g.add_button(f"Insert {b}")
                h[f"{b}_ins"].on_click(self._ordered(lambda e, b=b: self._gui_insert(op, b)))
                h[f"{b}_del"] = g.add_button(f"Delete {b}", color="gray")
                h[f"{b}_del"].on_click(self._ordered(lambda e, b=b: self._gui_delete(op, b)))
                h[f"{b}_dur"] = g.add_number(f"{b.capitalize()} duration (s)", initial_value=2.0,
                                             min=bus.MIN_KEYPOINT_GAP, max=bus.MAX_DURATION, step=0.05)
                h[f"{b}_dur"].on_update(lambda e, b=b: self._gui_segment(op, b, duration=float(e.target.value)))
                h[f"{b}_mode"] = g.add_dropdown(f"{b.capitalize()} mode", MODES, initial_value="decoupled")
                h[f"{b}_mode"].on_update(lambda e, b=b: self._gui_segment(op, b, mode=e.target.value))
                h[f"{b}_scl"] = g.add_dropdown(f"{b.capitalize()} scaling", SCALINGS, initial_value="cubic")
                h[f"{b}_scl"].on_update(lambda e, b=b: self._gui_segment(op, b, scaling=e.target.value))
                h[f"{b}_pos"] = g.add_vector3(f"{b.capitalize()} position", (0.0, 0.0, 0.0), step=0.01)
                h[f"{b}_pos"].on_update(lambda e, b=b: self._gui_position(op, b, e.target.value))
        with g.add_folder("Plan"):
            h["execute"] = g.add_button("Execute", color="green")
            h["execute"].on_click(self._ordered(lambda e: self._gui_execute(op)))
            h["live"] = g.add_checkbox("Live edit", initial_value=False,
                                       hint="send every drag at once: the running plan is replanned")
            h["stop"] = g.add_button("Stop", color="orange")
            h["stop"].on_click(self._ordered(lambda e: self.stop_motion(source=f"operator{cid}")))
            h["preset"] = g.add_button("Door preset")
            h["preset"].on_click(self._ordered(lambda e: self._gui_preset(op)))
            h["clear"] = g.add_button("Clear keypoints", color="gray")
            h["clear"].on_click(self._ordered(lambda e: self._gui_clear(op)))
            h["save"] = g.add_button("Save keypoints")
            h["save"].on_click(lambda e: op.client.send_file_download("keypoints.json", self.editor.to_json(),
                                                                      save_immediately=True))
            h["load"] = g.add_upload_button("Load keypoints", mime_type="application/json")
            h["load"].on_upload(lambda e: self._gui_load(op, e.target.value.content))
            h["plan_info"] = g.add_markdown("")

    # --- GUI actions (buttons on viser's loop in click order, see _ordered; value widgets in its thread pool) ---
    def _set_follow(self, on: bool) -> None:
        """Camera follow on/off for everyone (the checkbox of every operator shows it)."""
        self.follow = on
        with self._ops_lock:
            ops = list(self._ops.values())
        for op in ops:
            if "follow" in op.h and op.h["follow"].value != on:
                op.h["follow"].value = on

    def _sim_button(self, which: str) -> None:
        action = {"Play": "resume", "Pause": "pause", "Step": "step", "Reset": "reset"}[which]
        self.publish(bus.SimCmd(action=action, n=10))

    def _gui_execute(self, op: _Operator) -> None:
        st = self._state  # checked as the sim will check it: reach and speed from where the base is now
        try:
            bus.validate_keypoints(self.editor.to_command(), None if st is None else np.asarray(st.base.position))
        except ValueError as e:
            op.client.add_notification("Not sent", str(e), color="red", auto_close_seconds=6.0)
            return
        self.execute(source=f"operator{op.client.client_id}", operator=op.ident)

    def _after_edit(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        """Run an editor mutation, then redraw the gizmos, the preview and every operator's panel."""
        out = fn(*args, **kw)
        self._sync_gizmos()
        self.replan()
        self._refresh_operators()
        return out

    def _default_new_pose(self, body: str) -> np.ndarray:
        """Where a new keypoint appears: 10 cm beyond the last one along world x, or at the robot's current pose
        (10 cm ahead) when the list is empty."""
        ks = self.editor.snapshot()[body]
        if ks:
            X = ks[-1].pose.copy()
        else:
            start = self._current_start()
            X = start.get(body, np.eye(4)).copy()
            if body not in start:
                X[2, 3] = 0.38 if body == "base" else 0.6
        X[0, 3] += 0.1
        return X

    def _gui_add(self, op: _Operator, body: str) -> None:
        kid = self._after_edit(self.editor.add, body, self._default_new_pose(body))
        op.selected[body] = kid
        self._refresh_operator(op)

    def _gui_insert(self, op: _Operator, body: str) -> None:
        kid = op.selected[body]
        if kid is None:
            return self._gui_add(op, body)
        try:
            _, i, k = self.editor.find(kid)
        except ValueError:
            return None
        ks = self.editor.snapshot()[body]
        prev = ks[i - 1].pose if i > 0 else self._current_start().get(body, k.pose)
        mid = k.pose.copy()
        mid[:3, 3] = 0.5 * (prev[:3, 3] + k.pose[:3, 3])  # orientation of the later keypoint
        new = self._after_edit(self.editor.insert, body, i, mid)
        op.selected[body] = new
        self._refresh_operator(op)
        return None

    def _gui_delete(self, op: _Operator, body: str) -> None:
        kid = op.selected[body]
        if kid is None:
            return
        try:
            self._after_edit(self.editor.delete, kid, op.client.client_id)
        except ValueError as e:
            op.client.add_notification("Not deleted", str(e), color="yellow", auto_close_seconds=4.0)
            return
        op.selected[body] = None
        self._refresh_operator(op)

    def _gui_segment(self, op: _Operator, body: str, **kw: Any) -> None:
        kid = op.selected[body]
        if kid is None or op.refreshing:
            return
        try:
            _, _, k = self.editor.find(kid)
            if all(getattr(k, n) == v for n, v in kw.items()):
                return
            self._after_edit(self.editor.set_segment, kid, operator=op.client.client_id, **kw)
        except ValueError as e:
            op.client.add_notification("Refused", str(e), color="yellow", auto_close_seconds=4.0)

    def _gui_position(self, op: _Operator, body: str, value: tuple) -> None:
        kid = op.selected[body]
        if kid is None or op.refreshing:
            return
        try:
            _, _, k = self.editor.find(kid)
            if np.allclose(k.pose[:3, 3], value, atol=1e-6):
                return
            X = k.pose.copy()
            X[:3, 3] = value
            self._after_edit(self.editor.set_pose, kid, X, operator=op.client.client_id)
        except ValueError as e:
            op.client.add_notification("Refused", str(e), color="yellow", auto_close_seconds=4.0)

    def _on_select(self, op: _Operator, body: str, value: str) -> None:
        if op.refreshing:
            return
        kid = None
        if value != "(none)":
            try:
                idx = int(value.split(" ")[0][1:]) - 1
                kid = self.editor.snapshot()[body][idx].kid
            except (ValueError, IndexError):
                kid = None
        op.selected[body] = kid
        self._refresh_operator(op)

    def _gui_preset(self, op: _Operator) -> None:
        try:
            door = None
            if self.model is not None and self.model.door:
                import models

                fields = {f for f in models.DoorParams.__dataclass_fields__}
                door = models.DoorParams(**{k: v for k, v in self.model.door.items() if k in fields})
            self._after_edit(self.editor.load_door_preset, door, self._current_start(), operator=op.client.client_id)
        except Exception as e:  # noqa: BLE001 - reported to the operator
            op.client.add_notification("Door preset failed", f"{type(e).__name__}: {e}", color="red",
                                       auto_close_seconds=8.0)

    def _gui_load(self, op: _Operator, content: bytes) -> None:
        try:
            self._after_edit(self.editor.load_json, content, operator=op.client.client_id)
        except ValueError as e:
            op.client.add_notification("Not loaded", str(e), color="red", auto_close_seconds=8.0)

    def _gui_clear(self, op: _Operator) -> None:
        try:
            self._after_edit(self.editor.clear, operator=op.client.client_id)
        except ValueError as e:  # another operator is dragging one of them
            op.client.add_notification("Not cleared", str(e), color="red", auto_close_seconds=8.0)

    def _on_timeline(self, event: Any) -> None:
        """An operator moved the timeline slider: seek the playback (``cmd/playback`` seek)."""
        v = float(event.target.value)
        if event.client_id is None or abs(v - self._timeline_set) < 1e-9:
            return  # our own update echoing back
        self._pub_playback.put(bus.encode(bus.PlaybackCmd(action="seek", t=v)))

    # --- panel refresh ---
    def _refresh_operators(self, pose_only: bool = False) -> None:
        with self._ops_lock:
            ops = list(self._ops.values())
        for op in ops:
            self._refresh_operator(op, pose_only)

    def _refresh_operator(self, op: _Operator, pose_only: bool = False) -> None:
        """Show ``op``'s selection: list entries, the selected segment's parameters and position."""
        h = op.h
        if not h:
            return
        with op.refresh_lock:
            snap = self.editor.snapshot()  # inside the lock, as in _sync_gizmos
            outer, op.refresh_thread = op.refresh_thread, threading.get_ident()
            try:
                self._write_operator_panel(op, snap, pose_only)
            finally:
                op.refresh_thread = outer

    def _write_operator_panel(self, op: _Operator, snap: dict[str, list[EditorKeypoint]], pose_only: bool) -> None:
        """The writes of :meth:`_refresh_operator` (its callbacks' echoes muted by the caller)."""
        h = op.h
        for b in BODIES:
            ks = snap[b]
            times = np.cumsum([k.duration for k in ks])
            sel = op.selected[b]
            if sel is not None and all(k.kid != sel for k in ks):
                sel = op.selected[b] = None
            if not pose_only:
                labels = tuple(f"{'B' if b == 'base' else 'G'}{i + 1} t={t:.2f}s" for i, t in enumerate(times))
                opts = ("(none)",) + labels
                if tuple(h[f"{b}_sel"].options) != opts:
                    h[f"{b}_sel"].options = opts
                idx = next((i for i, k in enumerate(ks) if k.kid == sel), None)
                value = "(none)" if idx is None else labels[idx]
                if h[f"{b}_sel"].value != value:
                    h[f"{b}_sel"].value = value
            k = next((k for k in ks if k.kid == sel), None)
            for n in ("dur", "mode", "scl", "pos", "ins", "del"):
                if h[f"{b}_{n}"].disabled != (k is None):
                    h[f"{b}_{n}"].disabled = k is None
            if k is not None:
                if not pose_only:
                    if h[f"{b}_dur"].value != k.duration:
                        h[f"{b}_dur"].value = k.duration
                    if h[f"{b}_mode"].value != k.mode:
                        h[f"{b}_mode"].value = k.mode
                    if h[f"{b}_scl"].value != k.scaling:
                        h[f"{b}_scl"].value = k.scaling
                pos = tuple(round(float(x), 4) for x in k.pose[:3, 3])
                if tuple(h[f"{b}_pos"].value) != pos:
                    h[f"{b}_pos"].value = pos
        pv = self.preview
        info = f"plan: {pv.duration:.2f} s" if not pv.error else f"**planner:** {pv.error}"
        if h["plan_info"].content != info:
            h["plan_info"].content = info

    # ---------------------------------------------------------------------------------------------- loop
    def _query_loop(self) -> None:
        """Blocking bus queries, off the drawing loop: ``q/model`` until it answers (then the scene is built),
        ``q/status`` every second."""
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                if self.model is None:
                    try:
                        self._adopt_model(bus.query_one(self.session, bus.key_q_model(self.robot),
                                                        bus.ModelDescription, timeout=1.0))
                    except TimeoutError:
                        pass
                try:
                    status = bus.query_one(self.session, bus.key_q_status(self.robot), bus.Status, timeout=1.0)
                except TimeoutError:
                    status = None
                    self._sim_lost = True
                restarted = status is not None and self.status is not None and status.steps < self.status.steps
                if status is not None and self.model is not None and (self._sim_lost or restarted):
                    self._sim_lost = False
                    self._refetch_model()  # the sim came back, perhaps another one: its door may differ
                self.status = status
                if status is not None and status.source == "live" and not status.fast:
                    self._show_speed(status)
            except Exception as e:  # noqa: BLE001 - keep asking
                self._log_once(e)
            self._stop.wait(max(0.0, 1.0 - (time.monotonic() - t0)))

    def _speed_changed(self, op: _Operator, speed: float) -> None:
        """The operator moved the speed slider: ask the sim for that pacing (not an echo of :meth:`_show_speed`)."""
        if op.refreshing:
            return
        with op.refresh_lock:
            op.speed_set_at = time.monotonic()
        self.publish(bus.SimCmd(action="speed", speed=speed))

    def _show_speed(self, status: bus.Status) -> None:
        """Every operator's speed slider shows the sim's pacing (another operator's, a script's or ``--speed``'s),
        within the slider's range; not for ``SPEED_HOLD`` s after that operator moved it, since a status asked
        before the command arrived still carries the old speed."""
        now = time.monotonic()
        with self._ops_lock:
            ops = list(self._ops.values())
        for op in ops:
            w = op.h.get("speed")
            if w is None:
                continue
            shown = round(min(max(status.speed, w.min), w.max) / w.step) * w.step
            with op.refresh_lock:  # _speed_changed stamps a move under the same lock: checked here, not before
                if now - op.speed_set_at < SPEED_HOLD or abs(w.value - shown) <= 1e-9:
                    continue
                outer, op.refresh_thread = op.refresh_thread, threading.get_ident()
                try:
                    w.value = shown
                finally:
                    op.refresh_thread = outer

    def _refetch_model(self) -> None:
        """Ask ``q/model`` again; if the scene differs (another door, another robot), redraw it and start the
        metrics afresh with the new door's distance (the door preset plans from :attr:`model`)."""
        try:
            model = bus.query_one(self.session, bus.key_q_model(self.robot), bus.ModelDescription, timeout=1.0)
        except TimeoutError:
            self._sim_lost = True  # ask again next time
            return
        old = self.model
        if old is None or (model.door, model.bodies, model.geoms) != (old.door, old.bodies, old.geoms):
            self._adopt_model(model)

    def _adopt_model(self, model: bus.ModelDescription) -> None:
        """Take ``model`` as the sim's: live metrics for its door's distance, and the scene drawn from it."""
        from server.door_mission import LiveMetrics

        self.model = model
        d = model.door.get("distance")
        with self._metrics_lock:
            self.metrics = LiveMetrics() if d is None else LiveMetrics(float(d))
        self._build_model_scene(model)

    def _log_once(self, e: Exception) -> None:
        key = f"{type(e).__name__}: {e}"
        if key not in self._logged:
            self._logged.add(key)
            log.exception("ui update: %s", key)

    def _loop(self) -> None:
        """Scene at SCENE_HZ (when a new state came), readouts, plots and the timeline at READOUT_HZ."""
        period = 1.0 / SCENE_HZ
        next_readout = 0.0
        seen_state = seen_plan = seen_events = 0
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self.fold_metrics()
                st = self._state
                if st is not None and self._state_seq != seen_state and self.scene_ready.is_set():
                    seen_state = self._state_seq
                    self._update_scene(st)
                if self._plan_seq != seen_plan and self._plan is not None:
                    seen_plan = self._plan_seq
                    self._draw_active_plan(self._plan)
                if t0 >= next_readout:
                    next_readout = t0 + 1.0 / READOUT_HZ
                    self._update_readouts()
                    self._update_metrics()
                    self._update_timeline()
                    self._update_plots()
                    if self._events_seq != seen_events:
                        seen_events = self._events_seq
                        self._update_events()
                    self._maybe_refresh_preview()
            except Exception as e:  # noqa: BLE001 - the loop must survive a bad message
                self._log_once(e)
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def _maybe_refresh_preview(self) -> None:
        """Re-plan from the robot's new current pose when it moved (2 Hz at most, not while dragging)."""
        if self.editor.locks or time.monotonic() - self._preview_stamp < 0.5:
            return
        if not any(self.editor.points.values()):
            if self.preview.poses:
                self.replan()
            return
        start = self._current_start()
        old = self._preview_start
        if start and old and all(np.allclose(start[b], old.get(b, np.eye(4)), atol=2e-3) for b in start):
            return
        self.replan()

    def _update_readouts(self) -> None:
        st, stat = self._state, self.status
        silent = time.monotonic() - self._state_stamp
        if st is None:
            text = "**no state yet** (is the sim node running?)"
        elif silent > STALE_AFTER:
            text = (f"**sim not connected:** no state for {silent:.0f} s (the last at t = {st.t:.2f} s); commands, "
                    "E-STOP included, reach no sim until it is back")
        else:
            c = st.controller
            ctrl = "ok" if c.ok else f"FAILED: {c.message}"
            relaxed = f", relaxed: {', '.join(c.relaxed)}" if c.relaxed else ""
            pb = self._playback
            source = pb.source if pb is not None and time.monotonic() - self._playback_stamp < 2.0 else "live"
            self._late.add(st.t, st.missed_deadlines)
            share = self._late.share(self.model.control_hz if self.model is not None else 500.0)
            late = "" if share is None else f", {100.0 * share:.0f} % of the ticks of the last {self._late.span:.0f} s"
            text = (f"**mode:** {st.mode}{' (paused)' if st.paused else ''}{' · **E-STOP**' if st.estop else ''}  \n"
                    f"**t:** {st.t:.2f} s · **RTF:** {st.rtf:.2f} · **source:** {source}  \n"
                    f"**controller:** {ctrl} ({c.solve_ms:.2f} ms{relaxed})  \n"
                    f"**missed deadlines:** {st.missed_deadlines}{late}  \n"
                    f"**door / handle:** {np.degrees(st.door_angle):.1f}° / {np.degrees(st.handle_angle):.1f}°  \n"
                    f"**operators:** {len(self._ops)} here"
                    + (f", {len(stat.operators)} on the bus" if stat is not None else ""))
        if self._readout.content != text:
            self._readout.content = text

    def _running_playback(self) -> bus.PlaybackStatus | None:
        """The status of a ``quadmanip play`` that is publishing (heard from in the last 2 s), else None."""
        pb = self._playback
        if pb is not None and pb.source == "playback" and time.monotonic() - self._playback_stamp < 2.0:
            return pb
        return None

    def toggle_pause(self) -> None:
        """Play / pause (the Space hotkey): a running playback by its own pause flag (the states it replays carry
        the recorded one), else the sim by its state's."""
        pb = self._running_playback()
        if pb is not None:
            self._pub_playback.put(bus.encode(bus.PlaybackCmd(action="resume" if pb.paused else "pause")))
            return
        st = self._state
        self.publish(bus.SimCmd(action="resume" if st is not None and st.paused else "pause"))

    def run_door_mission(self, stop_after: str | None = None) -> threading.Thread | None:
        """Run the door mission's phase logic (:class:`server.door_mission.DoorMission`, as ``quadmanip mission
        door --connect`` does) against the sim node in lock step, in a thread of this node: it resets the sim,
        every operator watches, and the Mission tab shows its phase and outcome (:attr:`mission_report`). Stop
        (:meth:`stop_door_mission`), the e-stop, or resuming the sim ends it. ``stop_after``: a phase name to
        stop after. Returns the thread, or None (with the reason in :attr:`mission_status`) while one runs."""

        def job(stop: threading.Event) -> None:
            from server.client import Client
            from server.door_bus import BusDoorWorld
            from server.door_mission import DoorMission

            try:
                with Client(self.robot, session=self.session, role="mission", name=f"ui-{self.node_id}") as c:
                    world = BusDoorWorld(c)
                    try:  # a Stop that came during the pause and reset ends the run at its first state
                        self._mission = DoorMission(remote=world, stop_after=stop_after, stop=stop)
                        report = self._mission.run()
                    finally:
                        world.close()
                self.mission_report = report
                if report["success"]:
                    self.mission_status = "door mission succeeded"
                elif report["failure"]:
                    self.mission_status = f"door mission failed: {report['failure']}"
                elif stop_after is not None:
                    self.mission_status = f"door mission ran to the end of {stop_after}: every phase held"
                else:
                    missed = [k for k, ok in report["success_criteria"].items() if not ok]
                    self.mission_status = f"door mission failed: {', '.join(missed)}"
            except Exception as e:  # no sim node, not the door world, no plan: say so in the tab
                self.mission_status = f"the door mission could not run: {e}"
            finally:
                self._mission = None

        with self._mission_lock:
            if self._mission_thread is not None and self._mission_thread.is_alive():
                self.mission_status = "a door mission is running already (Stop ends it)"
                return None
            self.mission_status = "door mission: starting (resetting the sim)"
            self.mission_report = None
            stop = self._mission_stop_event = threading.Event()
            self._mission_thread = threading.Thread(target=lambda: job(stop), name="door-mission", daemon=True)
            self._mission_thread.start()
            return self._mission_thread

    def stop_door_mission(self) -> None:
        """End a door mission run from the browser at its next state (the robot holds where it is)."""
        self._mission_stop_event.set()

    def _mission_line(self) -> str:
        m = self._mission
        if m is not None and m.phases:
            ph = m.phases[-1]
            return f"door mission: phase **{ph.name}** (attempt {ph.attempts}) since t = {ph.t_start:.1f} s"
        return self.mission_status

    def reset_metrics(self) -> None:
        """Start the live mission metrics afresh (e.g. before running the door preset)."""
        with self._metrics_lock:
            if self.metrics is not None:
                self.metrics.reset()

    def _update_metrics(self) -> None:
        with self._metrics_lock:
            text = self.metrics.markdown() if self.metrics is not None else "waiting for the sim node..."
        line = self._mission_line()
        if line:
            text = f"{line}  \n{text}"
        if self._metrics_md.content != text:
            self._metrics_md.content = text

    def _update_events(self) -> None:
        lines = [f"- `{e.t:.2f}` **{e.level}** {e.what}: {e.detail}"[:160] for e in list(self._events)[-4:]]
        self._events_md.content = "\n".join(lines)

    def _update_plots(self) -> None:
        data = list(self._plot)
        if len(data) < 2:
            return
        a = np.asarray(data, dtype=float)
        # columns of a plot sample (see _on_state_sample): t, base error, gripper error (m), door, handle (rad),
        # gripper force, four foot forces (N); the error plot's series are (gripper, base), in mm, the door's in deg
        cols = {"error": (2, 1), "door": (3, 4), "gripper_force": (5,), "feet": (6, 7, 8, 9)}
        scale = {"error": 1e3, "door": math.degrees(1.0)}
        for key, idx in cols.items():
            k = scale.get(key, 1.0)
            self._plots[key].data = tuple([a[:, 0]] + [k * a[:, i] for i in idx])

    def _update_timeline(self) -> None:
        """Show the timeline while a playback publishes its status (``quadmanip/{r}/playback``), at its time."""
        pb = self._running_playback()
        playback = pb is not None
        if self._timeline.visible != playback:
            self._timeline.visible = playback
        if not playback:
            return
        lo, hi = float(pb.t_start), max(float(pb.t_end), float(pb.t_start) + 0.01)
        with self.server.atomic():
            if self._timeline.min != lo:
                self._timeline.min = lo
            if self._timeline.max != hi:
                self._timeline.max = hi
            v = round(min(max(float(pb.t), lo), hi), 2)
            if abs(self._timeline.value - v) >= 0.01:
                self._timeline_set = v
                self._timeline.value = v


# --------------------------------------------------------------------------------------------------------------
# CLI entry
# --------------------------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--host``, ``--port``, ``--help-port`` (the bus arguments come from :func:`bus.add_bus_arguments`)."""
    parser.add_argument("--host", default="127.0.0.1", help="address to serve the UI on (default 127.0.0.1)")
    parser.add_argument("--port", type=bus.port_argument, default=8080, help="UI port (default 8080)")
    parser.add_argument("--help-port", type=bus.port_argument, default=None,
                        help="help page port (default: UI port + 1)")
    parser.add_argument("--no-shadows", action="store_true", help="no shadows (cheaper for software WebGL)")


def main(args: argparse.Namespace | None = None) -> int:
    """``quadmanip ui``: serve the browser UI until interrupted."""
    if args is None:
        p = argparse.ArgumentParser(prog="quadmanip ui", description="Browser UI for quadmanip (viser).")
        bus.add_bus_arguments(p)
        add_arguments(p)
        args = p.parse_args()
    try:
        session = bus.session_from_args(args)
    except Exception as e:
        print(f"quadmanip ui: cannot open the Zenoh session: {e}", file=sys.stderr)
        return 2
    node = UiNode(session, robot=getattr(args, "robot", bus.DEFAULT_ROBOT), host=getattr(args, "host", "127.0.0.1"),
                  port=getattr(args, "port", 8080), help_port=getattr(args, "help_port", None), verbose=False,
                  shadows=not getattr(args, "no_shadows", False))
    try:
        try:
            node.start()
        except (OSError, OverflowError, ValueError) as e:  # e.g. the port is taken
            print(f"quadmanip ui: cannot serve on {getattr(args, 'host', '127.0.0.1')}:{getattr(args, 'port', 8080)}: "
                  f"{e}", file=sys.stderr)
            return 2
        print(f"quadmanip UI on {node.url} (help: {node.help_url})", flush=True)
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        try:
            node.stop()
        finally:
            session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
