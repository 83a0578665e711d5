"""Recording the quadmanip bus to MCAP, reading recordings back, and recovering a crashed recording.

File layout (what :class:`McapSink` writes; ``{r}`` is the robot name):

- one channel per key expression (``quadmanip/{r}/state``, ``.../plan``, ``.../cmd/keypoints``, ...), JSON
  message encoding, each with a ``jsonschema`` schema generated from the message's msgspec Struct
  (``msgspec.json.schema``; the schema's name is the Struct's name);
- ``quadmanip/{r}/applied``: every command exactly as the simulation applied it, with the sim time of
  application (:class:`AppliedCmd`), and ``quadmanip/{r}/fullstate``: the full MuJoCo state
  (``mjSTATE_INTEGRATION``) every 0.1 s of sim time (:class:`FullState`). These two make a recording
  re-simulable (``quadmanip play FILE --verify``) and branchable;
- ``quadmanip/{r}/tf`` (schema ``foxglove.FrameTransforms``): one transform ``world -> body`` per body of the
  model (trunk, leg links, arm links, fingers, door leaf, handle) and ``world -> gripper`` (the gripper site),
  derived from every second :class:`server.bus.State` (50 Hz); ``quadmanip/{r}/scene`` (schema ``foxglove.SceneUpdate``): the
  geometry of every body from :class:`server.bus.ModelDescription`, locked to the body frames, so that
  Foxglove's (or Lichtblick's) 3D panel shows the robot and the door moving;
- metadata records: ``quadmanip`` (format, software versions, robot, model and door parameters, seeds, the
  simulation configuration; every value a JSON string) and ``initial_state`` (sim time ``t`` and the full
  MuJoCo state ``state``, a JSON list of float64 numbers whose decimal form round-trips exactly);
- log time = wall-clock time in ns when the message was recorded; publish time = the sim time of the message
  in ns (its own ``t`` where it has one, else the sim time of the latest state); every state and event also
  carries its sim time ``t`` inside the message;
- chunked (at most :data:`CHUNK_SIZE` bytes of records per chunk) and zstd-compressed; the writer also closes
  a chunk every :data:`FLUSH_INTERVAL` seconds and flushes it to the OS.

Recovering a recording after a crash (this text is for the README):

    A recording stopped with Ctrl-C or SIGTERM is a finished MCAP file. A recorder process that was killed
    (SIGKILL, a crash) leaves a file without its summary and footer; every chunk written before the kill can
    still be read, and the writer closes and flushes a chunk at least every 0.5 s. ``quadmanip play`` and
    ``quadmanip play --verify`` read such a file directly. To turn it into a finished, indexed MCAP file that
    any MCAP tool (Foxglove, Lichtblick, ``mcap info``) opens, run
        python -c "from server.recorder import recover; print(recover('crashed.mcap', 'fixed.mcap'))"
    (or ``mcap recover crashed.mcap -o fixed.mcap`` with the MCAP CLI). Only what was not yet in a flushed
    chunk is lost: at most the last 0.5 s. (The file is not fsync'ed: a machine that loses power may lose
    what the operating system had not yet written.)

Nothing on the bus waits for the recorder, and the recorder runs no Python per sample on zenoh's threads:
:class:`Recorder`'s subscriber is a zenoh ring buffer that the writer thread empties every 50 ms
(``WAKE_INTERVAL``); that thread does the encoding, the compression and the file I/O. A state is logged at its
publication time (its ``wall_time``) when that is less than 1 s before it was taken from the buffer, other
messages when they were taken.
"""

from __future__ import annotations

import atexit
import datetime
import importlib.metadata
import json
import math
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import msgspec
import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
import mcap.writer
import zstandard
from mcap.writer import CompressionType, Writer

from server import bus

CHUNK_SIZE = 256 * 1024  # bytes of uncompressed records per chunk
FLUSH_INTERVAL = 0.5  # s of wall time: the longest a message waits before its chunk reaches the file
WAKE_INTERVAL = 0.05  # s of wall time between two batches of the writer thread
RECEIVE_CAPACITY = 4096  # bus samples a Recorder holds for the writer between two batches (beyond: oldest dropped)
STATE_LOG_WINDOW_NS = 1_000_000_000  # a state's wall_time this recent is its log time (else: when it was taken)
FULLSTATE_PERIOD = 0.1  # s of sim time between two full states
ZSTD_LEVEL = 1  # the chunks' zstd level (zstandard's default is 3)


class _ZstdAtLevel:
    """What mcap's Writer calls for a chunk (``zstandard.compress(data)``, at zstandard's default level 3),
    at :data:`ZSTD_LEVEL`. On a recorded session's messages level 1 compressed 2.8x faster than level 3, and
    smaller (8.6 against 3.1 ns a byte; ratio 3.6 against 4.1). Compression was about 29 % of the writer
    thread's time; with level 1 a sim node's recorder took 46 against 50 ms of CPU a sim second (medians of
    4 alternating runs each), and its files were 7 % smaller. mcap 1.6's Writer has no level argument, so its
    module's name for zstandard is pointed here. Readers do not care: a chunk's level is not in the format."""

    @staticmethod
    def compress(data: bytes) -> bytes:
        return zstandard.compress(data, ZSTD_LEVEL)


mcap.writer.zstandard = _ZstdAtLevel
FORMAT = "quadmanip-mcap/1"
STATE_SPEC = bus.STATE_SPEC
WORLD_FRAME = "world"

# ----------------------------------------------------------------------------------------------------------------
# Messages defined in server.bus (names kept here for older imports)
# ----------------------------------------------------------------------------------------------------------------


FullState = bus.FullState  # ``quadmanip/{r}/fullstate``
AppliedCmd = bus.AppliedCmd  # ``quadmanip/{r}/applied``
PlaybackCmd = bus.PlaybackCmd  # ``quadmanip/{r}/cmd/playback``
PlaybackStatus = bus.PlaybackStatus  # ``quadmanip/{r}/playback``


# ----------------------------------------------------------------------------------------------------------------
# Foxglove message types (field names as in Foxglove's own schemas)
# ----------------------------------------------------------------------------------------------------------------


class FgTime(msgspec.Struct):
    """``time``: seconds and nanoseconds."""

    sec: int
    nsec: int


class FgVector3(msgspec.Struct):
    """``foxglove.Vector3``."""

    x: float
    y: float
    z: float


class FgQuaternion(msgspec.Struct):
    """``foxglove.Quaternion`` (x, y, z, w)."""

    x: float
    y: float
    z: float
    w: float


class FgFrameTransform(msgspec.Struct):
    """``foxglove.FrameTransform``: the pose of ``child_frame_id`` in ``parent_frame_id``."""

    timestamp: FgTime
    parent_frame_id: str
    child_frame_id: str
    translation: FgVector3
    rotation: FgQuaternion


class FgFrameTransforms(msgspec.Struct):
    """``foxglove.FrameTransforms``."""

    transforms: list[FgFrameTransform]


class FgPose(msgspec.Struct):
    """``foxglove.Pose``."""

    position: FgVector3
    orientation: FgQuaternion


class FgColor(msgspec.Struct):
    """``foxglove.Color`` (0..1)."""

    r: float
    g: float
    b: float
    a: float


class FgCube(msgspec.Struct):
    """``foxglove.CubePrimitive``: ``size`` = full edge lengths."""

    pose: FgPose
    size: FgVector3
    color: FgColor


class FgSphere(msgspec.Struct):
    """``foxglove.SpherePrimitive``: ``size`` = diameters along each axis."""

    pose: FgPose
    size: FgVector3
    color: FgColor


class FgCylinder(msgspec.Struct):
    """``foxglove.CylinderPrimitive``: axis z, ``size`` = (diameter x, diameter y, length)."""

    pose: FgPose
    size: FgVector3
    bottom_scale: float
    top_scale: float
    color: FgColor


class FgSceneEntity(msgspec.Struct):
    """``foxglove.SceneEntity``: primitives in frame ``frame_id``; ``frame_locked`` makes them follow it."""

    timestamp: FgTime
    frame_id: str
    id: str
    lifetime: FgTime
    frame_locked: bool
    metadata: list[dict[str, str]] = []
    arrows: list[dict[str, Any]] = []
    cubes: list[FgCube] = []
    spheres: list[FgSphere] = []
    cylinders: list[FgCylinder] = []
    lines: list[dict[str, Any]] = []
    triangles: list[dict[str, Any]] = []
    texts: list[dict[str, Any]] = []
    models: list[dict[str, Any]] = []


class FgSceneUpdate(msgspec.Struct):
    """``foxglove.SceneUpdate``."""

    deletions: list[dict[str, Any]]
    entities: list[FgSceneEntity]


FOXGLOVE_SCHEMAS: dict[str, type] = {"foxglove.FrameTransforms": FgFrameTransforms, "foxglove.SceneUpdate": FgSceneUpdate}


def _fg_schema(name: str, typ: type) -> bytes:
    """JSON Schema of a Foxglove message, inlined (no ``$ref``) and titled with Foxglove's name."""
    raw = msgspec.json.schema(typ)
    defs = raw.get("$defs", {})

    def inline(node: Any) -> Any:
        if isinstance(node, dict):
            if "$ref" in node:
                return inline(defs[node["$ref"].rsplit("/", 1)[1]])
            return {k: inline(v) for k, v in node.items()}
        if isinstance(node, list):
            return [inline(v) for v in node]
        return node

    top = inline(raw)
    top["title"] = name
    return json.dumps(top).encode()


def fg_time(t: float) -> FgTime:
    """Seconds (>= 0) -> Foxglove time (sec, nsec)."""
    ns = max(0, int(round(t * 1e9)))
    return FgTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


TF_DECIMALS = 6  # tf positions and quaternions are rounded to 1e-6 (a micrometre): they are for viewing only


def frame_transforms_json(state: Any, bodies: list[str] | None, _cache: dict = {}) -> bytes:
    """JSON of the ``foxglove.FrameTransforms`` of a state (see :class:`FgFrameTransforms`): ``world -> body``
    for every body whose pose the state carries (``State.body_poses``, 7 numbers per body ``x y z qw qx qy qz``
    in the order of ``bodies``; ``world -> trunk`` from ``State.base`` when ``bodies`` is unknown) and
    ``world -> gripper`` from ``State.gripper``. Quaternions go from [w, x, y, z] to Foxglove's (x, y, z, w);
    numbers are rounded to :data:`TF_DECIMALS` decimals (the exact values are in the state). It runs for every
    recorded state on the writer thread, so it fills a cached message template in place and encodes it."""
    bp = state.body_poses
    if bodies and len(bp) == 7 * len(bodies):
        names = tuple(bodies)
        rows = np.round(np.asarray(bp, dtype=float).reshape(-1, 7), TF_DECIMALS).tolist()
    else:
        names = ("trunk",)
        rows = [np.round(state.base.position + state.base.quaternion, TF_DECIMALS).tolist()]
    rows.append(np.round(state.gripper.position + state.gripper.quaternion, TF_DECIMALS).tolist())
    names = names + ("gripper",)
    tmpl = _cache.get(names)
    if tmpl is None:
        stamp = {"sec": 0, "nsec": 0}
        items = [(i, {"timestamp": stamp, "parent_frame_id": WORLD_FRAME, "child_frame_id": n,
                      "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
                 for i, n in enumerate(names) if n != WORLD_FRAME]
        tmpl = _cache[names] = (stamp, items, {"transforms": [d for _, d in items]})
    stamp, items, msg = tmpl
    t = fg_time(state.t)
    stamp["sec"], stamp["nsec"] = t.sec, t.nsec
    for i, d in items:
        x, y, z, qw, qx, qy, qz = rows[i]
        tr, ro = d["translation"], d["rotation"]
        tr["x"], tr["y"], tr["z"] = x, y, z
        ro["x"], ro["y"], ro["z"], ro["w"] = qx, qy, qz, qw
    return msgspec.json.encode(msg)


def frame_transforms(state: bus.State, bodies: list[str] | None) -> FgFrameTransforms:
    """:func:`frame_transforms_json` decoded into :class:`FgFrameTransforms`."""
    return msgspec.json.decode(frame_transforms_json(state, bodies), type=FgFrameTransforms)


def scene_update(model: bus.ModelDescription, t: float = 0.0) -> FgSceneUpdate:
    """``foxglove.SceneUpdate`` with one entity per body holding its geoms, in the body's frame, frame-locked.

    MuJoCo sizes are half-sizes: box (hx, hy, hz) -> cube 2h; sphere r -> sphere 2r; ellipsoid radii -> sphere
    2r; cylinder (r, h) -> cylinder (2r, 2r, 2h); capsule (r, h) -> a cylinder (2r, 2r, 2h) and a sphere 2r at
    each end (z = +-h); plane (hx, hy) -> a 1 mm thick cube (a zero size means infinite in MuJoCo: 20 m).
    Meshes are not drawn."""
    stamp = fg_time(t)
    entities: dict[str, FgSceneEntity] = {}

    def pose(pos: list[float], quat: list[float]) -> FgPose:
        w, x, y, z = quat if len(quat) == 4 else (1.0, 0.0, 0.0, 0.0)
        return FgPose(FgVector3(*pos[:3]), FgQuaternion(x, y, z, w))

    for g in model.geoms:
        ent = entities.get(g.body)
        if ent is None:
            ent = entities[g.body] = FgSceneEntity(stamp, g.body if g.body != "world" else WORLD_FRAME,
                                                  f"body/{g.body}", FgTime(0, 0), True)
        c = FgColor(*(list(g.rgba) + [1.0, 1.0, 1.0, 1.0])[:4])
        s = list(g.size) + [0.0, 0.0, 0.0]
        P = pose(list(g.pos), list(g.quat))
        if g.type == "box":
            ent.cubes.append(FgCube(P, FgVector3(2 * s[0], 2 * s[1], 2 * s[2]), c))
        elif g.type == "sphere":
            ent.spheres.append(FgSphere(P, FgVector3(2 * s[0], 2 * s[0], 2 * s[0]), c))
        elif g.type == "ellipsoid":
            ent.spheres.append(FgSphere(P, FgVector3(2 * s[0], 2 * s[1], 2 * s[2]), c))
        elif g.type == "cylinder":
            ent.cylinders.append(FgCylinder(P, FgVector3(2 * s[0], 2 * s[0], 2 * s[1]), 1.0, 1.0, c))
        elif g.type == "capsule":
            ent.cylinders.append(FgCylinder(P, FgVector3(2 * s[0], 2 * s[0], 2 * s[1]), 1.0, 1.0, c))
            X = bus.matrix_from_pose(list(g.pos), list(g.quat) if len(g.quat) == 4 else [1.0, 0, 0, 0])
            for sign in (1.0, -1.0):
                end = X[:3, 3] + sign * s[1] * X[:3, 2]
                ent.spheres.append(FgSphere(pose([float(v) for v in end], list(g.quat)),
                                            FgVector3(2 * s[0], 2 * s[0], 2 * s[0]), c))
        elif g.type == "plane":
            hx = s[0] if s[0] > 0 else 10.0
            hy = s[1] if s[1] > 0 else 10.0
            ent.cubes.append(FgCube(P, FgVector3(2 * hx, 2 * hy, 0.001), c))
    return FgSceneUpdate(deletions=[], entities=list(entities.values()))


# ----------------------------------------------------------------------------------------------------------------
# Topics and schemas
# ----------------------------------------------------------------------------------------------------------------


def key(robot: str, suffix: str) -> str:
    """``quadmanip/{robot}/{suffix}``."""
    bus._check_robot(robot)
    return f"{bus.PREFIX}/{robot}/{suffix}"


def message_types() -> dict[str, type]:
    """Key-expression suffix -> the msgspec Struct of the messages on it."""
    return {
        "state": bus.State, "plan": bus.Plan, "events": bus.Event,
        **{f"cmd/{kind}": typ for kind, typ in bus.COMMAND_TYPES.items()},  # every command the sim takes
        "q/status": bus.Status, "q/model": bus.ModelDescription,
        "fullstate": bus.FullState, "applied": bus.AppliedCmd, "cmd/playback": bus.PlaybackCmd,
        "playback": bus.PlaybackStatus,
    }


def split_key(topic: str) -> tuple[str, str] | None:
    """``quadmanip/{r}/{suffix}`` -> (r, suffix), or None for a key outside the quadmanip tree."""
    parts = topic.split("/", 2)
    if len(parts) != 3 or parts[0] != bus.PREFIX:
        return None
    return parts[1], parts[2]


def _package_version() -> str:
    try:
        return importlib.metadata.version("quadmanip")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - running from a plain checkout
        return "0+unknown"


SIMULATION_SOURCES = ("models", "planner", "control", "server/sim_node.py", "server/bus.py")


def source_digest() -> str:
    """SHA-256 (first 16 hex digits) of the Python sources that decide a simulation's numbers (models,
    planner, control, the sim node, the bus schemas): two recordings with the same digest ran the same code."""
    import hashlib

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    h = hashlib.sha256()
    for rel in SIMULATION_SOURCES:
        p = os.path.join(root, rel)
        files = [p] if p.endswith(".py") else sorted(
            os.path.join(d, f) for d, _, fs in os.walk(p) for f in fs if f.endswith(".py"))
        for f in files:
            try:
                with open(f, "rb") as fh:
                    h.update(os.path.relpath(f, root).encode() + b"\0" + fh.read() + b"\0")
            except OSError:
                pass
    return h.hexdigest()[:16]


def software_versions() -> dict[str, str]:
    """Versions of quadmanip and of the libraries that decide the simulation's numbers, and the
    :func:`source_digest` of the simulation's own code."""
    out = {"quadmanip": _package_version(), "python": sys.version.split()[0], "source_digest": source_digest()}
    for dist in ("mujoco", "pin", "piqp", "numpy", "msgspec", "mcap", "eclipse-zenoh"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


# ----------------------------------------------------------------------------------------------------------------
# The writer
# ----------------------------------------------------------------------------------------------------------------

class _StateView(msgspec.Struct):
    """The fields of :class:`server.bus.State` the writer needs (msgspec skips the others unparsed)."""

    t: float
    base: bus.Pose
    gripper: bus.Pose
    body_poses: list[float] = []
    wall_time: float = 0.0


_STATE_VIEW = msgspec.json.Decoder(_StateView)
_STOP = object()
_FLUSH = object()
_SCHEMAS: dict[type, tuple[str, bytes]] = {}


def _schema_of(typ: type) -> tuple[str, bytes]:
    """(name, JSON Schema bytes) of a message Struct, computed once."""
    out = _SCHEMAS.get(typ)
    if out is None:
        out = _SCHEMAS[typ] = (typ.__name__, json.dumps(bus.schema(typ)).encode())
    return out


@dataclass
class _Item:
    topic: str
    data: bytes
    log_ns: int
    sim_t: float | None


class McapSink:
    """A thread-safe MCAP writer: :meth:`put` only enqueues; a writer thread encodes, derives the Foxglove
    channels, compresses and writes. Use :meth:`start` then :meth:`close` (or ``with``).

    ``metadata`` becomes the ``quadmanip`` metadata record (values that are not strings are JSON-encoded);
    ``initial_state`` (a :class:`FullState`), if given, the ``initial_state`` record; otherwise the first
    ``fullstate`` message of the recording is written as ``initial_state`` when it arrives.
    ``tf_every``: write ``tf`` for every n-th state (default 2: 50 Hz with 100 Hz states; a third of the
    file's size otherwise).
    """

    def __init__(self, path: str | os.PathLike, robot: str = bus.DEFAULT_ROBOT, metadata: dict[str, Any] | None = None,
                 *, initial_state: FullState | None = None, model: bus.ModelDescription | None = None,
                 chunk_size: int = CHUNK_SIZE, flush_interval: float = FLUSH_INTERVAL, tf_every: int = 2) -> None:
        bus._check_robot(robot)
        if chunk_size <= 0 or not math.isfinite(flush_interval) or flush_interval <= 0:
            raise ValueError(f"chunk_size ({chunk_size}) and flush_interval ({flush_interval}) must be positive")
        if tf_every < 1:
            raise ValueError(f"tf_every must be >= 1, got {tf_every}")
        self.path = os.fspath(path)
        self.robot = robot
        self.metadata = dict(metadata or {})
        self._initial_state = initial_state
        self._model = model
        self._chunk_size = chunk_size
        self._flush_interval = flush_interval
        self._tf_every = tf_every
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._wake = threading.Event()  # set by flush() and close(); put() does not wake the writer
        self._sources: list[Callable[[], list[tuple[str, bytes]]]] = []
        self._thread: threading.Thread | None = None
        self._closed = False
        self._lock = threading.Lock()
        self._types = message_types()
        self.counts: dict[str, int] = {}
        self.error: BaseException | None = None
        self._io_error: OSError | None = None  # the first error writing the file (see failed)
        self._dead = False  # the writer thread has ended (closed, or stopped by an I/O error)
        self._started = False
        self.writer_cpu_s = 0.0  # CPU time the writer thread used (set when closed)
        self.batches = 0  # how many times the writer thread woke and found messages to write

    # -- public API (any thread) --------------------------------------------------------------------------------

    def start(self) -> "McapSink":
        """Open the file, write the header and metadata, start the writer thread."""
        with self._lock:
            if self._started:
                return self
            self._started = True
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=self._chunk_size, compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._writer.start(profile="", library=f"quadmanip/{_package_version()}")
        meta = {"format": FORMAT, "robot": self.robot, "created": datetime.datetime.now(datetime.timezone.utc).isoformat(),
                "software": software_versions()}
        meta.update(self.metadata)
        self._writer.add_metadata("quadmanip", {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._sim_t = 0.0
        self._n_state = 0
        self._initial_written = False
        self._last_scene_ns = 0
        if self._initial_state is not None:
            self._write_initial(self._initial_state)
        self._thread = threading.Thread(target=self._run, name=f"mcap-writer:{os.path.basename(self.path)}", daemon=True)
        self._thread.start()
        if self._model is not None:
            self.put_message("q/model", self._model)
        return self

    def put(self, topic: str, data: bytes, log_ns: int | None = None, sim_t: float | None = None) -> None:
        """Queue one message (``topic`` a full key expression, ``data`` its JSON bytes). Never blocks."""
        if self._closed or self._dead:  # nothing would write it: a dead writer's queue must not grow
            return
        self._queue.put(_Item(topic, bytes(data), time.time_ns() if log_ns is None else log_ns, sim_t))

    def add_source(self, pull: Callable[[], list[tuple[str, bytes]]]) -> None:
        """Have the writer thread call ``pull()`` at every batch (and once more on close) and record the
        ``(topic, JSON bytes)`` it returns: a bus subscription's buffered samples, taken without a callback per
        sample (each would take the GIL from the control loop). Call before :meth:`start`."""
        self._sources.append(pull)

    def _pull_sources(self) -> None:
        now = time.time_ns()
        for pull in self._sources:
            for topic, data in pull():
                self._queue.put(_Item(topic, data, now, None))

    @property
    def io_error(self) -> OSError | None:
        """The first error writing the file (a full disk, a removed folder), None while writing works."""
        return self._io_error

    @property
    def failed(self) -> bool:
        """Whether writing the file failed (an OSError such as a full disk): the recording stopped there."""
        return self._io_error is not None

    def put_message(self, suffix: str, msg: Any, sim_t: float | None = None) -> None:
        """Queue a msgspec message on ``quadmanip/{robot}/{suffix}`` (encoded with :func:`server.bus.encode`)."""
        self.put(key(self.robot, suffix), bus.encode(msg), sim_t=sim_t)

    def flush(self) -> None:
        """Ask the writer thread to close the current chunk and flush it to the OS."""
        if not self._closed:
            self._queue.put(_FLUSH)
            self._wake.set()

    def close(self) -> None:
        """Write everything queued, the summary and the footer; close the file. Idempotent."""
        with self._lock:
            if self._closed or not self._started:
                self._closed = True
                return
            self._closed = True
        self._queue.put(_STOP)
        self._wake.set()
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> "McapSink":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- writer thread ------------------------------------------------------------------------------------------

    def _run(self) -> None:
        """The writer loop: wake every ``WAKE_INTERVAL`` s (or at once on flush/close) and write what was queued.

        Waking per batch, not per message, matters with one GIL: a thread woken by every ``put`` takes the GIL
        from the control loop hundreds of times a second, and each hand-over costs that loop more than the
        message's own encoding (measured: the control thread lost 11 % to a per-message writer, see the
        recorder benchmark). A batch ends when the queue is empty, at a ``flush()`` (after the messages ahead
        of it) or when the flush interval is up, so a writer behind its producers still flushes on time."""
        cpu0 = time.thread_time()
        next_flush = time.monotonic() + self._flush_interval
        dirty = False
        stop = False
        behind = False  # the last batch ended with messages still queued: no waiting before the next
        try:
            while not (stop and not behind):
                if not behind:
                    self._wake.wait(max(0.0, min(WAKE_INTERVAL, next_flush - time.monotonic())))
                    self._wake.clear()
                self._pull_sources()
                wrote = behind = False
                while True:
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    if item is _STOP:  # put() stops taking messages at close(): what follows are the sources'
                        stop = True
                        continue
                    if item is _FLUSH:
                        next_flush = 0.0
                        behind = True
                        break
                    try:
                        self._write(item)
                        dirty = wrote = True
                    except OSError:  # the file cannot be written: the recording stops (see failed)
                        raise
                    except Exception as e:  # a bad message must not stop the recording
                        self._note_error(e)
                    if time.monotonic() >= next_flush:
                        behind = True
                        break
                self.batches += wrote
                if time.monotonic() >= next_flush:
                    if dirty:
                        self._writer.flush()
                        dirty = False
                    next_flush = time.monotonic() + self._flush_interval
        except BaseException as e:  # pragma: no cover - I/O failure
            self._note_error(e)
        finally:
            self._dead = True  # put() stops queueing: nothing would write it
            try:
                self._writer.finish()
            except OSError as e:
                self._note_error(e)
            finally:
                try:
                    self._file.close()
                except OSError as e:
                    self._note_error(e)
                self.writer_cpu_s = time.thread_time() - cpu0

    def _note_error(self, e: BaseException) -> None:
        """Keep the first error (``error``) and the first I/O error (``failed``), and say each on stderr."""
        if isinstance(e, OSError) and self._io_error is None:
            self._io_error = e
            if self.error is not None:
                print(f"recorder: {type(e).__name__}: {e}", file=sys.stderr)
        if self.error is None:
            self.error = e
            print(f"recorder: {type(e).__name__}: {e}", file=sys.stderr)

    def _channel(self, topic: str, schema_name: str, schema_data: bytes) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._schemas[schema_name] = self._writer.register_schema(schema_name, "jsonschema", schema_data)
            cid = self._channels[topic] = self._writer.register_channel(topic, "json", sid)
        return cid

    def _add(self, topic: str, cid: int, data: bytes, log_ns: int, sim_t: float) -> None:
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._writer.add_message(cid, log_time=log_ns, data=data, publish_time=max(0, int(round(sim_t * 1e9))),
                                 sequence=seq)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _write_initial(self, fs: FullState) -> None:
        self._writer.add_metadata("initial_state", {"t": repr(float(fs.t)), "spec": fs.spec,
                                                    "state": msgspec.json.encode(fs.state).decode()})
        self._initial_written = True

    def _write(self, item: _Item) -> None:
        split = split_key(item.topic)
        suffix = split[1] if split else ""
        typ = self._types.get(suffix)
        decoded: Any = None
        if typ is not None:
            name, sdata = _schema_of(typ)
            if suffix == "state":
                decoded = _STATE_VIEW.decode(item.data)  # only what tf needs: faster than the whole State
                published = int(decoded.wall_time * 1e9)
                if 0 <= item.log_ns - published < STATE_LOG_WINDOW_NS:  # log a state at its publication
                    item.log_ns = published
            elif suffix in ("q/model", "applied", "events") or (suffix == "fullstate" and not self._initial_written):
                decoded = bus.decode(item.data, typ)
        else:  # an unknown key under quadmanip/{r}/**: recorded with a permissive schema
            name, sdata = "quadmanip.Any", b'{"title": "quadmanip.Any"}'
        sim_t = item.sim_t
        if sim_t is None:
            t = getattr(decoded, "t", None)
            sim_t = float(t) if isinstance(t, (int, float)) and math.isfinite(t) else self._sim_t
        if suffix == "state":
            self._sim_t = sim_t
        cid = self._channel(item.topic, name, sdata)
        self._add(item.topic, cid, item.data, item.log_ns, sim_t)
        if suffix == "state":
            if self._n_state % self._tf_every == 0:
                tf = frame_transforms_json(decoded, self._model.bodies if self._model else None)
                topic = key(split[0], "tf")
                tcid = self._channel(topic, "foxglove.FrameTransforms", _FG_TF_SCHEMA)
                self._add(topic, tcid, tf, item.log_ns, sim_t)
            self._n_state += 1
        elif suffix == "q/model":
            self._model = decoded
            self._write_scene(split[0], item.log_ns, sim_t)
        elif suffix == "fullstate" and not self._initial_written:
            self._write_initial(decoded)

    def _write_scene(self, robot: str, log_ns: int, sim_t: float) -> None:
        """The scene, once per model description (entities without lifetime stay; a viewer that seeks takes
        the last message of each topic before the seek time, so one is enough)."""
        topic = key(robot, "scene")
        cid = self._channel(topic, "foxglove.SceneUpdate", _FG_SCENE_SCHEMA)
        self._add(topic, cid, msgspec.json.encode(scene_update(self._model, sim_t)), log_ns, sim_t)
        self._last_scene_ns = log_ns


_FG_TF_SCHEMA = _fg_schema("foxglove.FrameTransforms", FgFrameTransforms)
_FG_SCENE_SCHEMA = _fg_schema("foxglove.SceneUpdate", FgSceneUpdate)


# ----------------------------------------------------------------------------------------------------------------
# Recording from the bus
# ----------------------------------------------------------------------------------------------------------------


class Recorder:
    """Records every sample under ``quadmanip/{robot}/**`` of a Zenoh ``session`` to ``path``.

    Usable inside any node (``--record FILE`` of ``run``, ``sim``, ``mission``): ``start()`` declares the
    subscriber (a ring buffer the sink's writer thread empties at every batch) and, in a helper thread, asks ``q/model`` and ``q/status`` once so
    that the file carries the scene and the node's configuration; ``close()`` undeclares it and finishes the
    file. ``metadata`` goes into the ``quadmanip`` metadata record (door and robot parameters, seeds, ...).
    A sim node that records itself can pass ``initial_state`` (a :class:`FullState`) and ``model``.
    """

    def __init__(self, session: Any, robot: str, path: str | os.PathLike, metadata: dict[str, Any] | None = None,
                 *, initial_state: FullState | None = None, model: bus.ModelDescription | None = None,
                 query_model: bool = True, **sink_options: Any) -> None:
        self.session = session
        self.robot = robot
        self.sink = McapSink(path, robot, metadata, initial_state=initial_state, model=model, **sink_options)
        self._sub: Any = None
        self._query_model = query_model and model is None
        self._closed = False

    @property
    def path(self) -> str:
        return self.sink.path

    def start(self, handle_sigterm: bool = True) -> "Recorder":
        """Start recording. With ``handle_sigterm`` (and in the main thread, with SIGTERM at its default action)
        SIGTERM raises ``KeyboardInterrupt`` so the node's Ctrl-C path runs; an ``atexit`` hook closes the file
        in any case."""
        import zenoh

        # Samples wait in zenoh's ring buffer (no GIL) until the writer thread takes them at its next batch; a
        # Python callback per sample took the GIL from the node's control loop every time (measured: a fast sim
        # node recording itself spent 15 % more CPU with callbacks, 4 % with the buffer)
        sub = self._sub = self.session.declare_subscriber(key(self.robot, "**"),
                                                          zenoh.handlers.RingChannel(RECEIVE_CAPACITY))

        def pull() -> list[tuple[str, bytes]]:
            out = []
            try:
                while (sample := sub.try_recv()) is not None:
                    out.append((str(sample.key_expr), sample.payload.to_bytes()))
            except Exception:  # the subscriber or its session was closed: nothing more will come
                pass
            return out

        self.sink.add_source(pull)
        self.sink.start()
        if self._query_model:
            self._asker = threading.Thread(target=self._ask, name="recorder-query", daemon=True)
            self._asker.start()
        atexit.register(self.close)
        if handle_sigterm:
            install_sigterm_as_interrupt()
        return self

    def _ask(self) -> None:
        for suffix, typ in (("q/model", bus.ModelDescription), ("q/status", bus.Status)):
            deadline = time.monotonic() + 10.0
            while not self._closed and time.monotonic() < deadline:
                try:
                    msg = bus.query_one(self.session, key(self.robot, suffix), typ, timeout=0.5)
                except TimeoutError:
                    continue
                except Exception:  # session closed or a bad reply
                    return
                self.sink.put_message(suffix, msg)
                break

    def close(self) -> None:
        """Stop recording and finish the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        asker = getattr(self, "_asker", None)
        if asker is not None and asker is not threading.current_thread():
            asker.join(timeout=5.0)  # it may be inside session.get(): the session must outlive it
        self.sink.close()  # the writer takes the subscriber's last samples first
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass

    def __enter__(self) -> "Recorder":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()


def install_sigterm_as_interrupt() -> None:
    """Make SIGTERM raise ``KeyboardInterrupt`` in the main thread (if SIGTERM still has its default action),
    so that a terminated node finishes its recording like one stopped with Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)


# ----------------------------------------------------------------------------------------------------------------
# Recording a Simulation in-process (embedded missions, no Zenoh)
# ----------------------------------------------------------------------------------------------------------------


def sim_time(sim: Any) -> float:
    """A Simulation's sim time (``sim.t``, else ``sim.data.time``)."""
    v = getattr(sim, "t", None)
    if isinstance(v, (int, float)):
        return float(v)
    return float(sim.data.time)


def simulation_metadata(sim: Any) -> dict[str, Any]:
    """What it takes to rebuild a ``server.sim_node.Simulation`` like ``sim`` (the ``simulation`` entry of the
    ``quadmanip`` metadata record): the simulation's class (``class``: a subclass such as
    ``server.door_mission:DoorSimulation`` builds its own scene and controller), its ``start`` (x, y, yaw) when
    it has one, door and robot parameters, rates, robot name, safety settings and the controller's class."""
    import dataclasses

    def params(p: Any) -> dict[str, Any]:
        return {f.name: getattr(p, f.name) for f in dataclasses.fields(p)} if dataclasses.is_dataclass(p) else {}

    ctrl = type(getattr(sim, "controller", None))
    out: dict[str, Any] = {"class": f"{type(sim).__module__}:{type(sim).__qualname__}"}
    start = getattr(sim, "start", None)
    if isinstance(start, (tuple, list)):
        out["start"] = [float(v) for v in start]
    return out | {
        "door": params(getattr(sim, "door", None)),
        "robot": params(getattr(sim, "robot", None)),
        "robot_name": getattr(sim, "robot_name", bus.DEFAULT_ROBOT),
        "physics_hz": float(getattr(sim, "physics_hz", 1000.0)),
        "control_every": int(getattr(sim, "control_every", 2)),
        "max_failed_ticks": int(getattr(sim, "max_failed_ticks", 3)),
        "hold_on_operator_loss": bool(getattr(sim, "hold_on_operator_loss", True)),
        "controller": f"{ctrl.__module__}:{ctrl.__qualname__}",
        "state_size": int(len(sim.get_full_state())),
    }


def start_embedded(session: Any, robot: str, path: str | os.PathLike, sim: Any = None,
                   metadata: dict[str, Any] | None = None) -> Recorder:
    """A started :class:`Recorder` for a node's ``--record FILE`` (``run``, ``sim``, ``mission``). With the
    node's ``sim``, the file carries the simulation's parameters, its model and its current full state
    (as ``initial_state``), so that ``quadmanip play FILE --verify`` can rebuild and re-run it."""
    meta = dict(metadata or {})
    initial = model = None
    if sim is not None:
        meta.setdefault("simulation", simulation_metadata(sim))
        model = sim.describe() if hasattr(sim, "describe") else None
    return Recorder(session, robot, path, meta, initial_state=initial, model=model).start()


class SimulationRecorder:
    """Record a ``Simulation`` directly, without a bus: wrap it, then drive the wrapper instead of the sim.

    ``rec = SimulationRecorder(sim, "run.mcap", metadata={"seeds": [...]}).start()``, then ``rec.apply(cmd)``
    and ``rec.step(n)`` (every other attribute is the simulation's), ``rec.close()`` at the end. It writes what
    a sim node publishes, in the order in which it happens: the model description, the initial full state,
    every applied command (``applied``, with its sim time, and its ``cmd/{kind}``), the state at ``state_hz``
    of sim time, the full state every ``fullstate_period`` and after a reset, the plan when it changes and
    the events. The file is the same as a bus recording's.
    """

    def __init__(self, sim: Any, path: str | os.PathLike, robot: str | None = None,
                 metadata: dict[str, Any] | None = None, *, state_hz: float = 100.0,
                 fullstate_period: float = FULLSTATE_PERIOD, **sink_options: Any) -> None:
        if not (state_hz > 0 and fullstate_period > 0):
            raise ValueError(f"state_hz ({state_hz}) and fullstate_period ({fullstate_period}) must be positive")
        self.sim = sim
        self.robot = robot or getattr(sim, "robot_name", bus.DEFAULT_ROBOT)
        self._state_every = max(1, int(round(getattr(sim, "physics_hz", 1000.0) / state_hz)))
        self._fs_every = max(1, int(round(getattr(sim, "physics_hz", 1000.0) * fullstate_period)))
        meta = dict(metadata or {})
        meta.setdefault("simulation", simulation_metadata(sim))
        meta.setdefault("recorded_by", "SimulationRecorder")
        model = sim.describe() if hasattr(sim, "describe") else None
        fs = self._full_state("initial")
        self.sink = McapSink(path, self.robot, meta, model=model, initial_state=fs, **sink_options)
        self._initial = fs
        self._hooked = False
        self._unhook: Any = None

    def _full_state(self, reason: str) -> FullState:
        return FullState(t=sim_time(self.sim), state=[float(x) for x in self.sim.get_full_state()], reason=reason)

    def start(self) -> "SimulationRecorder":
        """Open the file; write the initial full state and state; listen to the simulation
        (``Simulation.add_listener``) so that events and applied commands are recorded as they happen, without
        taking them from whoever else reads them (``pop_events``)."""
        self.sink.start()
        self.sink.put_message("fullstate", self._initial, sim_t=self._initial.t)
        self._since_state = 0
        self._since_fs = 0
        self._hook()
        self._write_state()
        self._drain()
        return self

    def _hook(self) -> None:
        """Record the simulation's events and applied commands the moment they happen (its listener hook); a
        simulation without ``add_listener`` is drained after every step instead (:meth:`_drain`)."""
        sim, sink = self.sim, self.sink
        if self._hooked or not hasattr(sim, "add_listener"):
            return
        self._unhook = sim.add_listener(on_event=lambda ev: sink.put_message("events", ev, sim_t=ev.t),
                                        on_applied=lambda a: sink.put_message("applied", a, sim_t=a.t))
        self._hooked = True

    def _write_state(self) -> None:
        st = self.sim.state()
        self.sink.put_message("state", st, sim_t=float(st.t))

    def _drain(self) -> None:
        """Record a changed plan (and, for a simulation that could not be hooked, its queued applied commands
        and events)."""
        sim = self.sim
        if not self._hooked:
            if hasattr(sim, "pop_applied"):
                for a in sim.pop_applied():
                    self.sink.put_message("applied", a, sim_t=a.t)
            if hasattr(sim, "pop_events"):
                for ev in sim.pop_events():
                    self.sink.put_message("events", ev, sim_t=ev.t)
        elif hasattr(sim, "pop_applied"):
            sim.pop_applied()  # recorded by the hook; keep the simulation's queue short
        if getattr(sim, "plan_changed", False):
            sim.plan_changed = False
            plan = getattr(sim, "plan", None)
            if plan is not None:
                self.sink.put_message("plan", plan, sim_t=sim_time(sim))

    def apply(self, cmd: Any) -> Any:
        """``sim.apply(cmd)`` at the current sim time, recorded (``cmd/{kind}`` and ``applied``); a refusal is
        recorded as not accepted and re-raised. A reset is followed by a ``reset`` full state and state."""
        t = sim_time(self.sim)
        kind = bus.command_kind(cmd)
        self.sink.put(key(self.robot, f"cmd/{kind}"), bus.encode(cmd), sim_t=t)
        try:
            return self.sim.apply(cmd)
        finally:
            self._drain()
            if kind == "sim" and getattr(cmd, "action", "") == "reset":
                fs = self._full_state("reset")
                self.sink.put_message("fullstate", fs, sim_t=fs.t)
                self._since_state = self._since_fs = 0
                self._write_state()

    def submit(self, kind: str, payload: bytes | str) -> bool:
        """``sim.submit(kind, payload)`` (raw bytes, as from the bus), recorded like :meth:`apply`."""
        self.sink.put(key(self.robot, f"cmd/{kind}"), payload.encode() if isinstance(payload, str) else payload,
                      sim_t=sim_time(self.sim))
        reset = False
        try:
            reset = kind == "sim" and bus.parse_command("sim", payload).action == "reset"
        except ValueError:
            pass
        ok = self.sim.submit(kind, payload)
        self._drain()
        if ok and reset:
            fs = self._full_state("reset")
            self.sink.put_message("fullstate", fs, sim_t=fs.t)
            self._since_state = self._since_fs = 0
            self._write_state()
        return ok

    def step(self, n: int = 1) -> None:
        """``n`` physics steps, one at a time, recording the state every ``1/state_hz`` and the full state
        every ``fullstate_period`` of sim time (counted in physics steps, so exactly on the step)."""
        for _ in range(n):
            self.sim.step(1)
            self._since_state += 1
            self._since_fs += 1
            if self._since_state >= self._state_every:
                self._since_state = 0
                self._write_state()
            if self._since_fs >= self._fs_every:
                self._since_fs = 0
                fs = self._full_state("periodic")
                self.sink.put_message("fullstate", fs, sim_t=fs.t)
            self._drain()

    def run_until(self, t: float) -> None:
        """Step until the sim time reaches ``t``."""
        while sim_time(self.sim) < t:
            self.step(1)

    def publish(self, suffix: str, msg: Any) -> None:
        """Record any other message (e.g. mission ``events``) at the current sim time."""
        self.sink.put_message(suffix, msg, sim_t=sim_time(self.sim))

    def close(self) -> None:
        """Finish the file and remove the listener from the simulation."""
        if self._hooked:
            self._unhook()
            self._unhook = None
            self._hooked = False
        self.sink.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sim, name)

    def __enter__(self) -> "SimulationRecorder":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------------------------
# Reading back, tolerant of a missing footer
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class RecordedMessage:
    """One message of a recording: its key expression, log time (wall ns), sim time (s) and JSON bytes."""

    topic: str
    log_ns: int
    sim_t: float
    data: bytes
    schema: str = ""
    sequence: int = 0


@dataclass
class ReadResult:
    """Everything read from a recording: messages in file order, metadata records, the schemas by name,
    whether the file ended with a valid footer, the error that stopped reading, if any, and the damaged parts
    that were skipped."""

    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    complete: bool = False
    stopped_by: str = ""
    damaged: list[str] = field(default_factory=list)  # what was skipped: damaged chunks, messages lost with them
    _raw: list[Any] = field(default_factory=list, repr=False)

    def topic(self, suffix: str) -> list[RecordedMessage]:
        """The messages whose key expression ends with ``/{suffix}``, in file order."""
        end = "/" + suffix
        return [m for m in self.messages if m.topic.endswith(end)]


def _summary_records(path: str | os.PathLike) -> tuple[dict[int, Schema], dict[int, Channel], int | None]:
    """The schemas, channels and message count of a finished file's summary section ({}, {}, None without
    one)."""
    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # no footer, a damaged summary: the data section's own records must do
        return {}, {}, None
    if summary is None:
        return {}, {}, None
    stats = summary.statistics
    return dict(summary.schemas), dict(summary.channels), None if stats is None else int(stats.message_count)


def read_recording(path: str | os.PathLike, keep_records: bool = False) -> ReadResult:
    """Read a recording (finished or cut short by a crash): every complete chunk's messages, the metadata
    and the schemas. A damaged chunk (a CRC or decompression error inside it; its framing, the record's length,
    is outside the compressed data) is skipped and named in ``damaged``, and reading goes on with the next one;
    channels and schemas also come from the file's summary, when it has one, so that messages whose channel
    record was in a skipped chunk are still read. A file that ends early or is damaged elsewhere is read up to
    that point and ``stopped_by`` names what stopped the reading; ``complete`` is True only with a valid footer
    and nothing skipped."""
    out = ReadResult()
    schemas, channels, n_summary = _summary_records(path)
    orphans = 0  # messages on a channel whose record was lost with a skipped chunk
    chunk_no = 0

    raw_ids: set[tuple[str, int]] = set()  # the schemas and channels already in out._raw

    def keep(rec: Any) -> None:
        """Keep ``rec`` for :func:`recover`, after the schema and channel records it needs (taken from the
        summary when their own records were in a skipped chunk)."""
        if isinstance(rec, Message) and ("c", rec.channel_id) not in raw_ids:
            keep(channels[rec.channel_id])
        if isinstance(rec, Channel) and ("s", rec.schema_id) not in raw_ids and rec.schema_id in schemas:
            keep(schemas[rec.schema_id])
        out._raw.append(rec)
        if isinstance(rec, (Schema, Channel)):
            raw_ids.add(("s" if isinstance(rec, Schema) else "c", rec.id))

    def index(rec: Schema | Channel) -> None:
        """Note a schema or channel record: the names its messages are read with."""
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
            out.schemas[rec.name] = (rec.encoding, rec.data)
        else:
            channels[rec.id] = rec
            out.channels[rec.topic] = schemas[rec.schema_id].name if rec.schema_id in schemas else ""

    def take(rec: Any) -> None:
        nonlocal orphans
        if isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                if out.damaged:
                    orphans += 1
                    return
                raise ValueError(f"message on unknown channel {rec.channel_id}")
            if keep_records:
                keep(rec)
            sname = schemas[ch.schema_id].name if ch.schema_id in schemas else ""
            out.messages.append(RecordedMessage(ch.topic, rec.log_time, rec.publish_time / 1e9, rec.data, sname,
                                                rec.sequence))
        elif keep_records:
            keep(rec)
        if isinstance(rec, (Schema, Channel)):
            index(rec)
        elif isinstance(rec, Metadata):
            out.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Footer):
            out.complete = not out.damaged

    for rec in (*schemas.values(), *channels.values()):  # the summary's, before the data section's own
        index(rec)
    try:
        with open(path, "rb") as fh:
            for rec in StreamReader(fh, emit_chunks=True, validate_crcs=True).records:
                if not isinstance(rec, Chunk):
                    take(rec)
                    continue
                chunk_no += 1
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as e:  # CRC, zstd or record errors inside this chunk only
                    why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                    out.damaged.append(f"chunk {chunk_no} ({rec.uncompressed_size} bytes of records): {why}")
                    continue
                for r in inner:
                    take(r)
    except CRCValidationError as e:
        # The data section's CRC covers the damaged chunks too: expected when some were skipped (the summary
        # and footer after it are then not read); otherwise damage outside any chunk.
        if not (out.damaged and isinstance(e.record, DataEnd)):
            out.stopped_by = f"{type(e).__name__}: {e}"
    except Exception as e:  # EndOfFile, struct.error, errors outside chunks: the file was cut or damaged here
        out.stopped_by = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
    if orphans:
        out.damaged.append(f"{orphans} later messages on channels defined in a skipped chunk")
    if n_summary is not None and not out.damaged and not out.stopped_by and len(out.messages) < n_summary:
        # e.g. a chunk whose opcode was hit reads as another record: its messages are gone without an error
        out.damaged.append(f"{n_summary - len(out.messages)} of the summary's {n_summary} messages not found")
        out.complete = False
    if out.damaged and not out.stopped_by:
        out.stopped_by = f"damaged: {len(out.damaged)} part(s) skipped"
    if not out.complete and not out.stopped_by:
        out.stopped_by = "no footer"
    return out


@dataclass
class RecoveryReport:
    """What :func:`recover` kept: messages per topic, metadata records, and what stopped the reading."""

    messages: int
    per_topic: dict[str, int]
    metadata: list[str]
    complete: bool
    stopped_by: str
    damaged: list[str] = field(default_factory=list)  # what was skipped (see ReadResult.damaged)


def recover(path: str | os.PathLike, out: str | os.PathLike) -> RecoveryReport:
    """Rewrite a recording cut short by a crash (no summary, no footer, maybe half a chunk at its end) or with
    damaged chunks as a finished, indexed MCAP file ``out``: every schema, channel, metadata record and message
    of every complete, undamaged chunk, in the original order with the original times (``damaged`` of the
    report names what was left out). Works on finished files too (a copy).
    ``out`` must differ from ``path``."""
    if os.path.abspath(os.fspath(path)) == os.path.abspath(os.fspath(out)):
        raise ValueError("recover: the output file must differ from the input file")
    res = read_recording(path, keep_records=True)
    per_topic: dict[str, int] = {}
    with open(out, "wb") as fh:
        w = Writer(fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile="", library=f"quadmanip/{_package_version()} recover")
        sids: dict[int, int] = {}
        cids: dict[int, int] = {}
        topics: dict[int, str] = {}
        n = 0
        for rec in res._raw:
            if isinstance(rec, Schema) and rec.id not in sids:
                sids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in cids:
                cids[rec.id] = w.register_channel(rec.topic, rec.message_encoding, sids.get(rec.schema_id, 0),
                                                  dict(rec.metadata))
                topics[rec.id] = rec.topic
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Message) and rec.channel_id in cids:
                w.add_message(cids[rec.channel_id], log_time=rec.log_time, data=rec.data,
                              publish_time=rec.publish_time, sequence=rec.sequence)
                per_topic[topics[rec.channel_id]] = per_topic.get(topics[rec.channel_id], 0) + 1
                n += 1
        w.finish()
    return RecoveryReport(n, per_topic, sorted(res.metadata), res.complete, res.stopped_by, list(res.damaged))


def recording_metadata(res: ReadResult) -> dict[str, Any]:
    """The ``quadmanip`` metadata record with its JSON values decoded."""
    out: dict[str, Any] = {}
    for k, v in res.metadata.get("quadmanip", {}).items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def initial_full_state(res: ReadResult) -> FullState | None:
    """The recording's initial full state (the ``initial_state`` metadata record), or None."""
    rec = res.metadata.get("initial_state")
    if not rec:
        return None
    return FullState(t=float(rec["t"]), state=json.loads(rec["state"]), spec=rec.get("spec", STATE_SPEC),
                     reason="initial")


# ----------------------------------------------------------------------------------------------------------------
# CLI: quadmanip record
# ----------------------------------------------------------------------------------------------------------------


def add_arguments(parser: Any) -> None:
    """``quadmanip record`` options (the bus options come from :func:`server.bus.add_bus_arguments`)."""
    parser.add_argument("--output", "-o", required=True, metavar="FILE.mcap", help="the MCAP file to write")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds of wall time (default: until Ctrl-C or SIGTERM)")


def main(args: Any = None) -> int:
    """``quadmanip record --connect EP --output FILE.mcap``: record the bus until Ctrl-C/SIGTERM (or
    ``--duration``); the file is finished in both cases."""
    if args is None or isinstance(args, list):
        import argparse

        p = argparse.ArgumentParser(prog="quadmanip record", description="Record the quadmanip bus to MCAP")
        bus.add_bus_arguments(p)
        add_arguments(p)
        args = p.parse_args(args)
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    old_term = signal.signal(signal.SIGTERM, on_signal)
    old_int = signal.signal(signal.SIGINT, on_signal)
    robot = getattr(args, "robot", bus.DEFAULT_ROBOT)
    duration = getattr(args, "duration", None)
    from server.mission import check_duration, prepare_output

    try:
        check_duration(duration)
        prepare_output(args.output, "--output")
    except ValueError as e:
        print(f"quadmanip record: {e}", file=sys.stderr)
        return 2
    try:
        try:
            opened = bus.session_from_args(args)
        except Exception as e:  # a bad endpoint, a port in use, a bad config file
            print(f"quadmanip record: cannot open the Zenoh session: {e}", file=sys.stderr)
            return 2
        with opened as session:
            rec = Recorder(session, robot, args.output, {"recorded_by": "quadmanip record"})
            rec.start(handle_sigterm=False)
            print(f"recording quadmanip/{robot}/** to {args.output} (Ctrl-C to stop)", flush=True)
            t_end = None if duration is None else time.monotonic() + duration
            while not stop.wait(0.1):
                if t_end is not None and time.monotonic() >= t_end:
                    break
            rec.close()
            counts = rec.sink.counts
        if rec.sink.failed:
            print(f"quadmanip record: writing {args.output} failed ({rec.sink.io_error}): the recording is cut short "
                  f"after {sum(counts.values())} messages", file=sys.stderr)
            return 1
        print(json.dumps({"output": args.output, "messages": sum(counts.values()), "per_topic": counts}), flush=True)
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
    return 0
