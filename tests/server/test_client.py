"""server.client without a sim: refusals before a session opens, and event numbering under concurrent arrival."""

from __future__ import annotations

import threading
import time

import pytest

from server import bus
from server.client import Client


class _Sample:
    def __init__(self, raw: bytes) -> None:
        self.payload = self

        def to_bytes() -> bytes:
            return raw

        self.to_bytes = to_bytes


def _event(what: str, level: str = "info") -> _Sample:
    return _Sample(bus.encode(bus.Event(t=0.0, level=level, what=what, detail="")))


def test_a_bad_name_is_refused_before_any_session_opens(monkeypatch):
    opened = []

    def no_session(*a, **k):
        opened.append(a)
        raise AssertionError("a session was opened for a client that is refused")

    monkeypatch.setattr(bus, "open_session", no_session)
    with pytest.raises(ValueError):
        Client(name="ui/1")
    assert opened == []


def test_wait_event_sees_every_event_even_when_more_arrive_while_it_reads():
    """Events are numbered on arrival (under a lock) and wait_event reads by number: events that arrive while
    it waits are all seen, in order, from ``since`` on; events() lists them all."""
    c = Client.__new__(Client)  # only the event buffer, no bus
    import collections

    c._events, c._events_n, c._events_lock, c._new = collections.deque(maxlen=100), 0, threading.Lock(), threading.Event()
    c._on_event(_event("sim started"))
    since = c.event_count
    late = threading.Timer(0.05, lambda: [c._on_event(_event("noise")), c._on_event(_event("refused", "error"))])
    late.start()
    ev = c.wait_event(lambda e: e.level == "error", timeout=5.0, since=since)
    assert ev.what == "refused" and c.event_count == 3
    assert [e.what for e in c.events()] == ["sim started", "noise", "refused"]
    with pytest.raises(TimeoutError):
        c.wait_event(lambda e: e.what == "never", timeout=0.1, since=0)
    assert [(k, e.what) for k, e in c.events_since(1)] == [(2, "noise"), (3, "refused")]
    assert c.events_since(c.event_count) == []
