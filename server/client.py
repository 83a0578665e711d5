"""A small Python client for the quadmanip bus, and the condition language of missions.

Example (a running ``quadmanip sim --listen tcp/127.0.0.1:7447``)::

    import numpy as np
    from server.client import Client

    with Client(connect=["tcp/127.0.0.1:7447"]) as c:
        s = c.wait_state()                       # the latest server.bus.State
        x, y, z = s.base.position
        # lower the trunk by 3 cm over 1 s and raise it back by t = 2 s (world poses, quaternion [w, x, y, z])
        c.send_keypoints(base=[(1.0, [x, y, z - 0.03], [1, 0, 0, 0]),
                               (2.0, [x, y, z], [1, 0, 0, 0])], mode="decoupled")
        c.gripper("close")
        s = c.wait_until("mode == 'stand' and t > 2.5", timeout=10.0)
        print(s.t, s.base.position, s.door_angle)
        c.estop()                                # damp everything; motion commands are refused ...
        c.estop(clear=True)                      # ... until cleared

Every call publishes one message on ``quadmanip/{robot}/cmd/...`` (see :mod:`server.bus`); refusals come
back as ``events`` at level ``error`` (:meth:`Client.events`, :meth:`Client.wait_event`). The client holds a
liveliness token ``quadmanip/{robot}/alive/{role}/{name}`` (role ``operator`` by default: a sim holds the
pose if it disappears during execution).

Conditions (:class:`Condition`) are a tiny expression language over the fields of :class:`server.bus.State`,
parsed here and evaluated without ``eval``: numbers, strings in quotes, names (``t``, ``door_angle``,
``handle_angle``, ``mode``, ``gripper_force``, ...), field access and indexing (``base.position[2]``,
``foot_forces[0]``, ``q[7]``), ``+ - * /``, comparisons ``< <= > >= == !=``, ``and or not``, parentheses and
the functions ``abs min max sqrt deg rad norm`` (``norm(base.position)``).
"""

from __future__ import annotations

import collections
import math
import re
import threading
import time
import uuid
from typing import Any, Callable, Iterable, Sequence

import msgspec
import numpy as np

from server import bus

# ==============================================================================================================
# Conditions
# ==============================================================================================================

_TOKEN = re.compile(r"""\s*(?:
    (?P<num>(?:\d+\.\d*|\.\d+|\d+)(?:[eE][+-]?\d+)?) |
    (?P<str>'[^']*'|"[^"]*") |
    (?P<name>[A-Za-z_][A-Za-z_0-9]*) |
    (?P<op><=|>=|==|!=|[<>()+\-*/\[\].,])
)""", re.VERBOSE)

_FUNCS: dict[str, Callable[..., float]] = {
    "abs": abs, "min": min, "max": max, "sqrt": math.sqrt, "deg": math.degrees, "rad": math.radians,
    "norm": lambda v: float(np.linalg.norm(np.asarray(v, dtype=float))),
}
_CMP = {"<": lambda a, b: a < b, "<=": lambda a, b: a <= b, ">": lambda a, b: a > b, ">=": lambda a, b: a >= b,
        "==": lambda a, b: a == b, "!=": lambda a, b: a != b}
MAX_CONDITION_LENGTH = 500


class Condition:
    """A parsed condition such as ``door_angle > 1.2 and abs(base.position[1]) < 0.05``.

    Grammar (``or`` lowest)::

        expr := and ('or' and)* ;  and := not ('and' not)* ;  not := 'not' not | cmp
        cmp  := sum (('<'|'<='|'>'|'>='|'=='|'!=') sum)?
        sum  := term (('+'|'-') term)* ;  term := unary (('*'|'/') unary)* ;  unary := '-' unary | post
        post := atom ('.' NAME | '[' INT ']')* ;  atom := NUMBER | STRING | NAME | NAME '(' args ')' | '(' expr ')'

    Names are looked up in ``extra`` (given to :meth:`evaluate`), then as fields of the state. A bad
    expression raises ``ValueError`` at parse time; an unknown field raises ``ValueError`` when evaluated.
    """

    def __init__(self, text: str) -> None:
        if not isinstance(text, str) or not text.strip():
            raise ValueError("a condition must be a non-empty string")
        if len(text) > MAX_CONDITION_LENGTH:
            raise ValueError(f"condition longer than {MAX_CONDITION_LENGTH} characters")
        self.text = text
        self._toks = self._tokenize(text)
        self._i = 0
        try:
            self.ast = self._expr()
        except RecursionError:
            raise ValueError(f"condition {text[:40]!r}... is nested too deeply") from None
        if self._i != len(self._toks):
            raise ValueError(f"unexpected {self._toks[self._i][1]!r} in condition {text!r}")

    def __repr__(self) -> str:
        return f"Condition({self.text!r})"

    @staticmethod
    def _tokenize(text: str) -> list[tuple[str, str]]:
        out, pos = [], 0
        while pos < len(text):
            if text[pos:].strip() == "":
                break
            m = _TOKEN.match(text, pos)
            if not m or m.end() == pos:
                raise ValueError(f"cannot read condition {text!r} at {text[pos:].strip()[:10]!r}")
            kind = m.lastgroup
            out.append((kind, m.group(kind)))
            pos = m.end()
        return out

    def _peek(self) -> tuple[str, str] | None:
        return self._toks[self._i] if self._i < len(self._toks) else None

    def _accept(self, value: str) -> bool:
        t = self._peek()
        if t is not None and t[1] == value and t[0] in ("op", "name"):
            self._i += 1
            return True
        return False

    def _expect(self, value: str) -> None:
        if not self._accept(value):
            got = self._peek()
            raise ValueError(f"expected {value!r} in condition {self.text!r}, got {got[1] if got else 'the end'!r}")

    def _expr(self) -> Any:
        node = self._and()
        while self._accept("or"):
            node = ("or", node, self._and())
        return node

    def _and(self) -> Any:
        node = self._not()
        while self._accept("and"):
            node = ("and", node, self._not())
        return node

    def _not(self) -> Any:
        if self._accept("not"):
            return ("not", self._not())
        return self._cmp()

    def _cmp(self) -> Any:
        node = self._sum()
        t = self._peek()
        if t is not None and t[0] == "op" and t[1] in _CMP:
            self._i += 1
            node = ("cmp", t[1], node, self._sum())
        return node

    def _sum(self) -> Any:
        node = self._term()
        while True:
            t = self._peek()
            if t is not None and t[0] == "op" and t[1] in "+-" and len(t[1]) == 1:
                self._i += 1
                node = ("bin", t[1], node, self._term())
            else:
                return node

    def _term(self) -> Any:
        node = self._unary()
        while True:
            t = self._peek()
            if t is not None and t[0] == "op" and t[1] in ("*", "/"):
                self._i += 1
                node = ("bin", t[1], node, self._unary())
            else:
                return node

    def _unary(self) -> Any:
        if self._accept("-"):
            return ("neg", self._unary())
        return self._post()

    def _post(self) -> Any:
        node = self._atom()
        while True:
            if self._accept("."):
                t = self._peek()
                if t is None or t[0] != "name":
                    raise ValueError(f"expected a field name after '.' in condition {self.text!r}")
                self._i += 1
                node = ("attr", node, t[1])
            elif self._accept("["):
                t = self._peek()
                neg = self._accept("-")
                t = self._peek()
                if t is None or t[0] != "num" or not t[1].isdigit():
                    raise ValueError(f"expected an integer index in condition {self.text!r}")
                self._i += 1
                self._expect("]")
                node = ("index", node, -int(t[1]) if neg else int(t[1]))
            else:
                return node

    def _atom(self) -> Any:
        t = self._peek()
        if t is None:
            raise ValueError(f"condition {self.text!r} ends too early")
        kind, val = t
        self._i += 1
        if kind == "num":
            return ("const", float(val))
        if kind == "str":
            return ("const", val[1:-1])
        if kind == "name":
            if val in ("and", "or", "not"):
                raise ValueError(f"unexpected {val!r} in condition {self.text!r}")
            if val in ("true", "True"):
                return ("const", True)
            if val in ("false", "False"):
                return ("const", False)
            if self._accept("("):
                if val not in _FUNCS:
                    raise ValueError(f"unknown function {val!r} in condition {self.text!r}; known: {sorted(_FUNCS)}")
                args = []
                if not self._accept(")"):
                    args.append(self._expr())
                    while self._accept(","):
                        args.append(self._expr())
                    self._expect(")")
                return ("call", val, args)
            return ("name", val)
        if val == "(":
            node = self._expr()
            self._expect(")")
            return node
        raise ValueError(f"unexpected {val!r} in condition {self.text!r}")

    def evaluate(self, state: Any, extra: dict[str, Any] | None = None) -> Any:
        """The value of the expression for ``state`` (a :class:`server.bus.State` or any object/dict)."""
        return self._eval(self.ast, state, extra or {})

    def __call__(self, state: Any, extra: dict[str, Any] | None = None) -> bool:
        """Whether the condition holds (its value converted to bool)."""
        return bool(self.evaluate(state, extra))

    def _eval(self, n: Any, state: Any, extra: dict[str, Any]) -> Any:
        op = n[0]
        if op == "const":
            return n[1]
        if op == "name":
            name = n[1]
            if name in extra:
                return extra[name]
            return _field(state, name, self.text)
        if op == "attr":
            return _field(self._eval(n[1], state, extra), n[2], self.text)
        if op == "index":
            seq = self._eval(n[1], state, extra)
            try:
                return seq[n[2]]
            except (IndexError, TypeError, KeyError):
                raise ValueError(f"index [{n[2]}] out of range in condition {self.text!r}") from None
        if op == "call":
            args = [self._eval(a, state, extra) for a in n[2]]
            try:
                return _FUNCS[n[1]](*args)
            except (TypeError, ValueError) as e:
                raise ValueError(f"{n[1]}() failed in condition {self.text!r}: {e}") from None
        if op == "neg":
            a = self._eval(n[1], state, extra)
            try:
                return -a
            except TypeError:
                raise ValueError(f"cannot negate a {type(a).__name__} in condition {self.text!r}") from None
        if op == "not":
            return not self._eval(n[1], state, extra)
        if op == "and":
            return bool(self._eval(n[1], state, extra)) and bool(self._eval(n[2], state, extra))
        if op == "or":
            return bool(self._eval(n[1], state, extra)) or bool(self._eval(n[2], state, extra))
        a, b = self._eval(n[2], state, extra), self._eval(n[3], state, extra)
        try:
            if op == "cmp":
                return _CMP[n[1]](a, b)
            if n[1] == "+":
                return a + b
            if n[1] == "-":
                return a - b
            if n[1] == "*":
                return a * b
            return a / b if b != 0 else math.copysign(math.inf, a) if a else math.nan
        except TypeError:
            raise ValueError(f"cannot apply {n[1]!r} to {type(a).__name__} and {type(b).__name__} "
                             f"in condition {self.text!r}") from None


def _field(obj: Any, name: str, text: str) -> Any:
    if name.startswith("_"):
        raise ValueError(f"no field {name!r} in condition {text!r}")
    if isinstance(obj, dict):
        if name in obj:
            return obj[name]
    elif hasattr(obj, "__struct_fields__"):
        if name in obj.__struct_fields__:
            return getattr(obj, name)
    raise ValueError(f"unknown field {name!r} in condition {text!r}")


# ==============================================================================================================
# Keypoint helpers
# ==============================================================================================================

KeypointLike = Any  # bus.Keypoint | dict | (t, 4x4) | (t, position, quaternion)


def keypoint(t: float, pose: Any, quaternion: Sequence[float] | None = None, mode: str | None = None) -> bus.Keypoint:
    """A :class:`server.bus.Keypoint` from ``(t, 4x4 matrix)`` or ``(t, position, quaternion [w, x, y, z])``."""
    if quaternion is None:
        p = bus.pose_from_matrix(np.asarray(pose, dtype=float))
        return bus.Keypoint(t=float(t), position=p.position, quaternion=p.quaternion, mode=mode)
    return bus.Keypoint(t=float(t), position=[float(x) for x in pose], quaternion=[float(x) for x in quaternion],
                        mode=mode)


def _as_keypoint(k: KeypointLike) -> bus.Keypoint:
    if isinstance(k, bus.Keypoint):
        return k
    if isinstance(k, dict):
        return bus.decode(bus.encode(k), bus.Keypoint)
    return keypoint(*k)


def keypoints_cmd(base: Iterable[KeypointLike] = (), gripper: Iterable[KeypointLike] = (), mode: str = "decoupled",
                  start: str | float = "now", scaling: str = "cubic", id: str = "") -> bus.KeypointsCmd:
    """A :class:`server.bus.KeypointsCmd` from keypoint-likes (see :func:`keypoint`)."""
    return bus.KeypointsCmd(base=[_as_keypoint(k) for k in base], gripper=[_as_keypoint(k) for k in gripper],
                            mode=mode, start=start if start == "now" else float(start), scaling=scaling, id=id)


# ==============================================================================================================
# Client
# ==============================================================================================================


class Client:
    """A bus client: latest state, plan and events; commands; conditions; queries.

    ``session`` reuses an open Zenoh session (not closed by :meth:`close`); otherwise one is opened with
    ``connect``/``listen``/``config_file`` (see :func:`server.bus.make_config`). ``role`` ``"operator"``
    (default), ``"mission"`` or ``None`` (no liveliness token).
    """

    def __init__(self, robot: str = bus.DEFAULT_ROBOT, connect: list[str] | str | None = None,
                 listen: list[str] | str | None = None, config_file: str | None = None, *, session: Any = None,
                 role: str | None = "operator", name: str | None = None, max_events: int = 10000) -> None:
        self.robot = bus._check_robot(robot)
        self.name = name or f"client-{uuid.uuid4().hex[:8]}"
        self.role = role
        if role is not None:
            bus.key_alive(self.robot, role, self.name)  # a bad role or name is refused before a session opens
        self._own = session is None
        self.session = session if session is not None else bus.open_session(listen, connect, config_file)
        self._state_raw: bytes | None = None
        self._state_n = 0
        self._state_cache: tuple[int, bus.State | None] = (0, None)
        self._plan_raw: bytes | None = None
        self._events: collections.deque[tuple[int, bytes]] = collections.deque(maxlen=max_events)  # (number, raw)
        self._events_n = 0
        self._events_lock = threading.Lock()
        self._new = threading.Event()
        self._handles: list[Any] = []
        import zenoh

        self._closed = False
        try:
            # commands are never dropped on congestion: the put waits instead
            self._pubs = {k: self.session.declare_publisher(bus.key_cmd(self.robot, k),
                                                            congestion_control=zenoh.CongestionControl.BLOCK,
                                                            express=True)
                          for k in bus.COMMAND_TYPES}
            self._handles += list(self._pubs.values())
            self._handles.append(self.session.declare_subscriber(bus.key_state(self.robot), self._on_state))
            self._handles.append(self.session.declare_subscriber(bus.key_plan(self.robot), self._on_plan))
            self._handles.append(self.session.declare_subscriber(bus.key_events(self.robot), self._on_event))
            if role is not None:
                self._handles.append(self.session.liveliness().declare_token(bus.key_alive(self.robot, role,
                                                                                           self.name)))
        except BaseException:
            self.close()  # nothing half-open is left behind
            raise

    # zenoh callbacks: copy bytes, set a flag, nothing else
    def _on_state(self, sample: Any) -> None:
        self._state_raw = sample.payload.to_bytes()
        self._state_n += 1
        self._new.set()

    def _on_plan(self, sample: Any) -> None:
        self._plan_raw = sample.payload.to_bytes()

    def _on_event(self, sample: Any) -> None:
        raw = sample.payload.to_bytes()
        with self._events_lock:
            self._events_n += 1
            self._events.append((self._events_n, raw))  # event number n (1-based) with its bytes
        self._new.set()

    # ------------------------------------------------------------------------------------------------ reading

    @property
    def state(self) -> bus.State | None:
        """The latest state received (None before the first)."""
        n, st = self._state_cache
        now = self._state_n  # before the bytes: the callback stores the bytes, then counts them, so these bytes
        raw = self._state_raw  # are state number ``now`` or newer (never older)
        if raw is None:
            return None
        if n != now:
            st = bus.decode(raw, bus.State)
            self._state_cache = (now, st)
        return st

    @property
    def plan(self) -> bus.Plan | None:
        """The latest plan received."""
        raw = self._plan_raw
        return None if raw is None else bus.decode(raw, bus.Plan)

    @property
    def states_received(self) -> int:
        """How many states arrived."""
        return self._state_n

    def events(self, level: str | None = None) -> list[bus.Event]:
        """All events kept so far (optionally one level)."""
        with self._events_lock:
            raws = [raw for _, raw in self._events]
        evs = [bus.decode(e, bus.Event) for e in raws]
        return [e for e in evs if level is None or e.level == level]

    def wait_state(self, timeout: float = 10.0) -> bus.State:
        """The next state (the first one after the call); ``TimeoutError`` after ``timeout`` wall seconds."""
        n0 = self._state_n
        deadline = time.monotonic() + timeout
        while self._state_n == n0:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no state on {bus.key_state(self.robot)} within {timeout} s")
            self._new.clear()
            if self._state_n != n0:
                break
            self._new.wait(min(left, 0.05))
        st = self.state
        assert st is not None
        return st

    def wait_until(self, condition: str | Condition | Callable[[bus.State], bool], timeout: float = 30.0,
                   sim_timeout: float | None = None) -> bus.State:
        """Wait until ``condition`` holds for a received state and return that state.

        ``timeout`` is in wall seconds; ``sim_timeout`` (sim seconds from the first state seen) also ends the
        wait. Both raise ``TimeoutError`` naming the condition and the last state's values.
        """
        cond = Condition(condition) if isinstance(condition, str) else condition
        deadline = time.monotonic() + timeout
        t_start = None
        last_n = -1
        st = None
        while True:
            if self._state_n != last_n:
                last_n = self._state_n
                st = self.state
                if st is not None:
                    if t_start is None or st.t < t_start:  # the first state, or the sim was reset
                        t_start = st.t
                    if cond(st):
                        return st
                    if sim_timeout is not None and st.t - t_start > sim_timeout:
                        break
            if time.monotonic() > deadline:
                break
            self._new.clear()
            if self._state_n == last_n:
                self._new.wait(0.02)
        where = f" (last state t={st.t:.3f}, mode {st.mode}, door {st.door_angle:.3f})" if st is not None else " (no state)"
        raise TimeoutError(f"condition {getattr(cond, 'text', cond)!r} not met{where}")

    def wait_event(self, predicate: Callable[[bus.Event], bool], timeout: float = 10.0,
                   since: int | None = None) -> bus.Event:
        """The first event (counting from event number ``since``, default: from now) satisfying
        ``predicate``; ``TimeoutError`` otherwise."""
        start = self._events_n if since is None else since
        deadline = time.monotonic() + timeout
        seen = start
        while True:
            with self._events_lock:
                evs = [(k, raw) for k, raw in self._events if k > seen]
            for k, raw in evs:
                seen = k
                ev = bus.decode(raw, bus.Event)
                if predicate(ev):
                    return ev
            if time.monotonic() > deadline:
                raise TimeoutError("no matching event")
            self._new.clear()
            if self._events_n == seen:
                self._new.wait(0.02)

    def events_since(self, n: int) -> list[tuple[int, bus.Event]]:
        """The events kept whose number is above ``n`` (an :attr:`event_count`), with their numbers."""
        with self._events_lock:
            raws = [(k, raw) for k, raw in self._events if k > n]
        return [(k, bus.decode(raw, bus.Event)) for k, raw in raws]

    @property
    def event_count(self) -> int:
        """Events received so far (pass as ``since`` to :meth:`wait_event`)."""
        return self._events_n

    def status(self, timeout: float = 5.0) -> bus.Status:
        """Ask ``q/status``."""
        return bus.query_one(self.session, bus.key_q_status(self.robot), bus.Status, timeout)

    def model(self, timeout: float = 5.0) -> bus.ModelDescription:
        """Ask ``q/model``."""
        return bus.query_one(self.session, bus.key_q_model(self.robot), bus.ModelDescription, timeout)

    def wait_for_sim(self, timeout: float = 20.0) -> bus.Status:
        """Wait until a sim answers ``q/status`` (the connection takes a moment) and return its status."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.status(timeout=1.0)
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no sim answered {bus.key_q_status(self.robot)} within {timeout} s") from None
                time.sleep(0.1)  # with no queryable at all the query returns at once: do not spin

    # ------------------------------------------------------------------------------------------------ commands

    def publish(self, cmd: bus.Command) -> bus.Command:
        """Publish a typed command on its ``cmd/{kind}`` key and return it. Keypoints without a ``source`` are
        signed with this client's liveliness name (``role/name``): the sim holds the plan if this client goes."""
        if isinstance(cmd, bus.KeypointsCmd) and not cmd.source and self.role is not None:
            cmd = msgspec.structs.replace(cmd, source=bus.alive_name(self.role, self.name))
        self._pubs[bus.command_kind(cmd)].put(bus.encode(cmd))
        return cmd

    def publish_raw(self, kind: str, payload: bytes) -> None:
        """Publish raw bytes on ``cmd/{kind}`` (for tests of refusals)."""
        self._pubs[kind].put(payload)

    def send_keypoints(self, base: Iterable[KeypointLike] = (), gripper: Iterable[KeypointLike] = (),
                       mode: str = "decoupled", start: str | float = "now", scaling: str = "cubic",
                       id: str = "") -> bus.KeypointsCmd:
        """Send base/gripper keypoints (see :func:`keypoint` for the accepted forms) and return the command."""
        return self.publish(keypoints_cmd(base, gripper, mode, start, scaling, id))

    def gripper(self, action: str = "close", width: float | None = None) -> None:
        """``open``, ``close`` or ``width`` (metres between the fingers)."""
        self.publish(bus.GripperCmd(action=action, width=width))

    def estop(self, clear: bool = False) -> None:
        """Engage the e-stop (or clear it)."""
        self.publish(bus.EstopCmd(action="clear" if clear else "engage", source=self.name))

    def sim(self, action: str, n: int = 1, speed: float | None = None) -> None:
        """``pause``, ``resume``, ``step`` (n physics steps), ``reset``, ``speed`` (which needs ``speed``)."""
        self.publish(bus.SimCmd(action=action, n=n, speed=speed))

    # ------------------------------------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Undeclare everything (the liveliness token too) and close the session if this client opened it."""
        if self._closed:
            return
        self._closed = True
        bus.undeclare_all(self._handles)
        if self._own:
            self.session.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
