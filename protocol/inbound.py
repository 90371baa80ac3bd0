"""Bounded inbound queues: what a process's Zenoh callbacks may hold for the one thread that checks messages.

A Zenoh callback only stamps a message and queues it; the thread that decodes and verifies (the broker's
worker, an agent's or the launcher's main thread) takes it later. Unbounded, that queue grows as fast as a
client can send while the thread verifies signatures: 150 far-future 32 MB packets on ``tx`` took the broker
from 65 to 2,340 MB (issue 33). So an ``InboundQueue`` refuses, and counts every refusal by
``<kind>/<reason>`` (the process reports them among its Stats' drops; never silently):

- ``too_large``: longer than any message of its kind can be (``max_message_bytes``: a packet's limit is the
  envelope's ``MAX_MESSAGE_BYTES``; the other kinds carry no payload, so prefix, header and signature), read
  from the length Zenoh reports, before the payload is copied;
- ``queue_full``: the message would take its class (kind, sender: the identity its key names) past the
  class's cap, or its kind (every sender together) past the kind's.

The caps are what one frame of the run can need (``inbound_limits``): per frame a sender puts one packet per
receiver (``agents - 1`` on ``tx``; one on an agent's ``rx``), one beacon and up to three Stats (sender, ego,
rejoin); the broker one flush per receiver, the launcher one tick. A class may queue the bytes of one frame's
messages at the largest size their kind allows (on ``tx``: one ``MAX_MESSAGE_BYTES`` packet per receiver;
a Stats: three 1 MiB headers), each message counted with ``MESSAGE_OVERHEAD_BYTES`` for the objects that hold
it, so it queues at most that many bytes over the overhead messages (``Limit.messages``); a kind, the caps of
``agents`` + 2 (the launcher, the broker) classes. Only liveliness tokens and refused logins, which carry no
bytes, have caps of their own (``EVENT_CAPS``). An honest run queues far less: a queue holds what came while
its thread did one piece of work.

Only the thread that takes from the queue checks what a message says (its frame, its signature): the queue
looks at the key and the length alone, never at the content, and keeps the order; nothing unverified in it
displaces, deduplicates or shadows a verified message. What it cannot stop is a client that fills one class of
a key it may put on: the router's access control lets a login put only on its own identity's keys, so there
such a client fills only its own class; without that access control it can fill another sender's class, and
that sender's messages are refused (``queue_full``) while the flood outpaces the checks, as a flood of the
router's bandwidth would drop them. Why the caps are bytes, not a window's worth of messages: forged control
messages on a key of the run (``test_attacks.py``'s forger, about 150 a second on each key, the access control
off) came faster than an agent busy with a frame took them, and a cap of 13 flushes refused the genuine flush.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from vogs_cp.protocol.envelope import MAX_HEADER_BYTES, MAX_MESSAGE_BYTES, PREFIX_BYTES
from vogs_cp.protocol.names import MAX_AGENTS, RESERVED_IDS
from vogs_cp.protocol.signing import SIGNATURE_BYTES

log = logging.getLogger(__name__)

PACKET_KINDS = ("tx", "rx")
# A message without payload (every kind but a packet): its prefix, a header of at most MAX_HEADER_BYTES padded to
# 8 bytes, and a signature.
MAX_CONTROL_BYTES = PREFIX_BYTES + MAX_HEADER_BYTES + 7 + SIGNATURE_BYTES
# How many messages of a kind one sender puts per frame ("tx": one per receiver, set by ``inbound_limits``).
PER_FRAME = {"rx": 1, "beacon": 1, "stats": 3, "flush": 1, "clock": 1}
# What a queued message costs besides its payload: the event object, its key string, the bytes object's header
# and the queue's entry (about 350 bytes in CPython 3.11).
MESSAGE_OVERHEAD_BYTES = 512
# Kinds that come not per frame and carry no bytes, in messages per class: liveliness tokens (a join and a leave
# per agent, again on a rejoin) and the router's refused logins (the broker's, by reason); as many as a control
# class holds of its smallest messages, for a flood of them is as cheap.
EVENT_CAPS = {"alive": 2048, "login": 2048}
QUEUE_FULL, TOO_LARGE = "queue_full", "too_large"


class Refused(Exception):
    """Raised by an ``offer``'s ``make`` that looked at the message and refuses it (e.g. a frame past the window):
    counted as ``<kind>/<reason>`` like the queue's own refusals."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def max_message_bytes(kind: str) -> int:
    """The most bytes a message on a key of ``kind`` can have: a packet's ``MAX_MESSAGE_BYTES``, a control
    message's ``MAX_CONTROL_BYTES``, a liveliness token or a refused login none."""
    if kind in EVENT_CAPS:
        return 0
    return MAX_MESSAGE_BYTES if kind in PACKET_KINDS else MAX_CONTROL_BYTES


@dataclass(frozen=True)
class Limit:
    """The caps of one kind: queued bytes (each message its length + ``MESSAGE_OVERHEAD_BYTES``) per class (kind,
    sender) and for the kind as a whole; ``max_bytes``: one message's length at most."""

    bytes: int
    kind_bytes: int
    max_bytes: int

    @property
    def messages(self) -> int:
        """The most messages a class holds (of no payload)."""
        return self.bytes // MESSAGE_OVERHEAD_BYTES


def inbound_limits(*, agents: int = MAX_AGENTS) -> dict[str, Limit]:
    """The caps of a process of a run of ``agents`` agents (see the module's doc)."""
    if agents < 1:
        raise ValueError(f"inbound_limits needs at least one agent, got {agents}")
    classes = agents + len(RESERVED_IDS)
    limits = {}
    for kind, per_frame in {**PER_FRAME, "tx": max(1, agents - 1)}.items():
        most = max_message_bytes(kind)
        n_bytes = per_frame * (most + MESSAGE_OVERHEAD_BYTES)
        limits[kind] = Limit(n_bytes, n_bytes * classes, most)
    for kind, cap in EVENT_CAPS.items():
        limits[kind] = Limit(cap * MESSAGE_OVERHEAD_BYTES, cap * MESSAGE_OVERHEAD_BYTES * classes, 0)
    return limits


class InboundQueue:
    """A thread-safe FIFO that holds at most what ``limits`` allow (see the module's doc). ``offer`` from any
    thread (a Zenoh callback): it builds the item with ``make()`` only once the message is admitted, so a refused
    one is never copied; ``get`` from the one thread that handles them."""

    def __init__(self, limits: Mapping[str, Limit], *, name: str) -> None:
        self.limits, self.name = dict(limits), name
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._classes: dict[tuple[str, str], list[int]] = {}  # (kind, sender) -> [messages, bytes] queued
        self._kinds: dict[str, list[int]] = {}  # kind -> [messages, bytes] queued
        self._new_refusals: Counter = Counter()  # "<kind>/<reason>" since the last take_refused
        self.refused: Counter = Counter()  # "<kind>/<reason>" -> all refused so far

    def offer(self, kind: str, sender: str, n_bytes: int, make: Callable[[], Any]) -> str | None:
        """Queue ``make()`` as a message of ``kind`` from ``sender`` of ``n_bytes`` -> None, or the reason it is
        refused (counted): the queue's own, or the ``Refused`` that ``make`` raised."""
        limit = self.limits.get(kind)
        cost = n_bytes + MESSAGE_OVERHEAD_BYTES
        with self._lock:
            cls, whole = self._classes.get((kind, sender), [0, 0]), self._kinds.get(kind, [0, 0])
            if limit is None or n_bytes > limit.max_bytes:
                reason = TOO_LARGE
            elif cls[1] + cost > limit.bytes or whole[1] + cost > limit.kind_bytes:
                reason = QUEUE_FULL
            else:
                reason = None
                self._classes[(kind, sender)] = [cls[0] + 1, cls[1] + cost]
                self._kinds[kind] = [whole[0] + 1, whole[1] + cost]
        if reason is None:
            try:
                item = make()
            except Refused as exc:
                self._release(kind, sender, cost)
                reason = exc.reason
            except BaseException:
                self._release(kind, sender, cost)
                raise
            else:
                self._queue.put((kind, sender, cost, item))
                return None
        self._count(kind, sender, n_bytes, reason)
        return reason

    def _count(self, kind: str, sender: str, n_bytes: int, reason: str) -> None:
        what = f"{kind}/{reason}"
        with self._lock:
            self._new_refusals[what] += 1
            self.refused[what] += 1
            n = self.refused[what]
        if n & (n - 1) == 0 and (n == 1 or n >= 64):  # the 1st, 64th, 128th, 256th, ...: a flood says so
            log.warning("%s refused a %s message of %s on arrival (%s: %d bytes; %d %s so far)",
                        self.name, kind, sender or "-", reason, n_bytes, n, what)

    def put_unbounded(self, item: Any) -> None:
        """Queue an item of the process itself (its stop sentinel, a marker of refusals), outside every cap."""
        self._queue.put((None, "", 0, item))

    def get(self, timeout: float | None = None) -> Any:
        """The oldest item; raises ``queue.Empty`` after ``timeout`` seconds (None: wait for one)."""
        kind, sender, cost, item = self._queue.get(timeout=timeout)
        if kind is not None:
            self._release(kind, sender, cost)
        return item

    def empty(self) -> bool:
        return self._queue.empty()

    def take_refused(self) -> Counter:
        """The refusals since the last call ("<kind>/<reason>" -> count), for the process's drops."""
        with self._lock:
            new, self._new_refusals = self._new_refusals, Counter()
        return new

    def queued(self) -> tuple[int, int]:
        """(messages, bytes) queued now, each message's bytes with ``MESSAGE_OVERHEAD_BYTES``."""
        with self._lock:
            return sum(m for m, _ in self._kinds.values()), sum(b for _, b in self._kinds.values())

    def _release(self, kind: str, sender: str, cost: int) -> None:
        with self._lock:
            for store, key in ((self._classes, (kind, sender)), (self._kinds, kind)):
                counts = store[key]
                counts[0] -= 1
                counts[1] -= cost
                if counts[0] == 0:
                    del store[key]


_SENDER_FIELD = {"tx": "src", "rx": "src", "beacon": "agent", "stats": "agent", "alive": "agent", "flush": "dst"}


def sender_of(kind: str, fields: Mapping[str, str]) -> str:
    """The identity a key of ``kind`` names (its ``keys.parse`` fields): the class its messages queue in. A flush's
    key names its receiver (one class per receiver), the clock's none."""
    name = _SENDER_FIELD.get(kind)
    return fields.get(name, "") if name else ""
