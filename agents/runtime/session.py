"""The Zenoh session of one vogs-cp process (a context manager): cached publishers, subscriptions
delivered to one thread-safe queue of events, liveliness.

By default zenoh-python runs each subscriber's callbacks on a thread of its own, so samples of two
subscriptions can overtake each other (a flush before the packets the broker sent ahead of it).
The callbacks here are direct (``indirect=False``): they run on the thread that reads the one
link to the router, in arrival order, and only append to the event queue; all work happens on the
process's own thread.

The event queue is bounded (``protocol.inbound``: per kind and sender, the bytes a frame can need; a message
longer than its kind allows is refused on its length, before it is copied). What it refuses is counted by
``<kind>/<reason>`` in ``Bus.dropped`` and handed on as one ``refused`` event (``REFUSED``, its payload the new
counts as JSON) that the agent's inbox adds to its drops; the queue holds at most one such event at a time,
however many it refuses.

Two watches read straight from Zenoh's callbacks, not through the queue (each only notes a time or keeps the
raw bytes, so a process still loading its models notices too): ``watch_link`` notes when the session lost its
router (``link_lost_at``: the router closed, or nothing came over the link for longer than Zenoh's lease, as
after a pause of this process), ``watch_launcher`` feeds a ``lifeline.LauncherWatch`` the launcher's token and
its Stats.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

import zenoh

from vogs_cp.errors import VogsCpError
from vogs_cp.lifeline import LauncherWatch
from vogs_cp.protocol import keys
from vogs_cp.protocol.inbound import MAX_CONTROL_BYTES, InboundQueue, Limit, inbound_limits, sender_of
from vogs_cp.protocol.names import LAUNCHER_ID

log = logging.getLogger(__name__)


REFUSED = "refused"  # the kind of the event that hands on what the bounded queue refused
SESSION_LOST_EXIT = 3  # an agent whose session lost its router exits with this (the launcher names it so)


class SessionError(VogsCpError):
    """The process cannot join the run's Zenoh network."""


class SessionLost(SessionError):
    """The session lost its router during the run (``Bus.link_lost_at``): what was put meanwhile is gone."""


@dataclass(frozen=True)
class Event:
    kind: str  # registry name of the key ("beacon", "rx", ...), "alive", or REFUSED (payload: JSON counts)
    key: str
    payload: bytes
    t_arrival_wall_ns: int
    joined: bool = True  # for "alive": token appeared (True) or vanished (False)
    attachment: bytes | None = None  # what the sample carried beside its payload (rx: the broker's delivery)


class Bus:
    def __init__(self, config: zenoh.Config, *, run: str, limits: Mapping[str, Limit] | None = None) -> None:
        """``limits``: the caps of the event queue (default: ``inbound_limits`` of the most agents a run has)."""
        self.run = run
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as exc:
            endpoints = config.get_json("connect/endpoints")
            raise SessionError(f"cannot reach the run's Zenoh router at {endpoints} (is the run still going, and "
                               f"are this process's credentials the run's?): {str(exc).split(' at ')[0]}") from None
        self._events = InboundQueue(limits or inbound_limits(), name="this process's bus")
        self._refusal_queued = False  # a REFUSED event waits in the queue
        self.dropped: Counter = Counter()  # "<kind>/<reason>" -> what the queue refused, handed on so far
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list = []
        self._tokens: list = []
        self._lock = threading.Lock()
        self._closed = False
        self.link_lost_at: float | None = None  # time.monotonic() when the session first lost its router
        self.launcher: LauncherWatch | None = None  # watch_launcher's

    def watch_link(self) -> None:
        """From now on, note when this session loses its router (Zenoh's transport events): ``link_lost_at``.
        Zenoh's client then connects again at once, but what was put meanwhile is lost and the run has counted
        this process gone (its token went), so a process that sees this cannot go on."""

        def on_transport(event: zenoh.TransportEvent) -> None:
            if (event.kind == zenoh.SampleKind.DELETE and event.transport.whatami == zenoh.WhatAmI.ROUTER
                    and self.link_lost_at is None and not self._closed):
                self.link_lost_at = time.monotonic()

        handler = zenoh.handlers.Callback(on_transport, indirect=False)
        self._subscribers.append(self.session.info.declare_transport_events_listener(handler, history=False))

    def watch_launcher(self, watch: LauncherWatch) -> LauncherWatch:
        """From now on, the launcher's token (``alive/launcher``) and its Stats (``stats/launcher``: its end of the
        run, checked by ``watch``'s ``is_end`` on the thread that reads ``watch.left``) into ``watch``."""
        self.launcher = watch
        token = keys.key("alive", run=self.run, agent=LAUNCHER_ID)
        stats = keys.key("stats", run=self.run, agent=LAUNCHER_ID)

        def on_token(sample: zenoh.Sample) -> None:
            watch.token(sample.kind == zenoh.SampleKind.PUT)

        def on_stats(sample: zenoh.Sample) -> None:
            if len(sample.payload) <= MAX_CONTROL_BYTES:
                watch.stats(sample.payload.to_bytes())

        liveliness = self.session.liveliness()
        self._subscribers.append(liveliness.declare_subscriber(
            token, zenoh.handlers.Callback(on_token, indirect=False), history=True))
        self._subscribers.append(self.session.declare_subscriber(
            stats, zenoh.handlers.Callback(on_stats, indirect=False)))
        return watch

    def has_router(self) -> bool:
        """Whether the session is connected to a router now."""
        return bool(list(self.session.info.routers_zid()))

    def subscribe(self, name: str, **fixed: str) -> None:
        expr = keys.wildcard(name, run=self.run, **fixed)

        def on_sample(sample: zenoh.Sample) -> None:
            t_wall_ns, key, payload, attachment = time.time_ns(), str(sample.key_expr), sample.payload, sample.attachment
            try:
                sender = sender_of(name, keys.parse(name, key))
            except ValueError:
                sender = ""
            self._offer(name, sender, len(payload), lambda: Event(
                name, key, payload.to_bytes(), t_wall_ns,
                attachment=attachment.to_bytes() if attachment is not None else None))

        handler = zenoh.handlers.Callback(on_sample, indirect=False)
        self._subscribers.append(self.session.declare_subscriber(expr, handler))

    def watch_alive(self) -> None:
        expr = keys.wildcard("alive", run=self.run)

        def on_token(sample: zenoh.Sample) -> None:
            t_wall_ns, key, joined = time.time_ns(), str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
            try:
                agent = keys.parse("alive", key)["agent"]
            except ValueError:
                agent = ""
            self._offer("alive", agent, 0, lambda: Event("alive", key, b"", t_wall_ns, joined))

        handler = zenoh.handlers.Callback(on_token, indirect=False)
        self._subscribers.append(self.session.liveliness().declare_subscriber(expr, handler, history=True))

    def declare_alive(self, agent: str) -> None:
        self._tokens.append(self.session.liveliness().declare_token(keys.key("alive", run=self.run, agent=agent)))

    def put(self, name: str, data: bytes, **fields: str) -> None:
        key = keys.key(name, run=self.run, **fields)
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                self._publishers[key] = pub
        pub.put(bytes(data))

    def _offer(self, kind: str, sender: str, n_bytes: int, make) -> None:
        if self._events.offer(kind, sender, n_bytes, make) is None:
            return
        with self._lock:
            if self._refusal_queued:
                return
            self._refusal_queued = True
        self._events.put_unbounded(Event(REFUSED, "", b"", time.time_ns()))

    def has_events(self) -> bool:
        """Whether events are waiting (received, not yet taken by next_event)."""
        return not self._events.empty()

    def next_event(self, timeout_s: float | None) -> Event | None:
        try:
            event = self._events.get(timeout=timeout_s)
        except queue.Empty:
            return None
        if event.kind == REFUSED:  # what the queue refused until now, counted once
            with self._lock:
                self._refusal_queued = False
                refused = self._events.take_refused()
            self.dropped.update(refused)
            event = Event(REFUSED, "", json.dumps(dict(refused)).encode(), event.t_arrival_wall_ns)
        return event

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for item in (*self._tokens, *self._subscribers, *self._publishers.values()):
            try:
                item.undeclare()
            except Exception:  # noqa: BLE001 - best effort while the session goes down
                log.debug("undeclare failed", exc_info=True)
        try:
            self.session.close()
        except zenoh.ZError as exc:  # a session that lost its router may time out closing: nothing is left to do
            log.debug("closing the Zenoh session: %s", exc)
