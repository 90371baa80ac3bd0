"""The broker's frame logic, without Zenoh: which packet goes where, when, and when a frame is flushed.

Events (packets, beacons, sender Stats, liveliness joins and leaves) go in with the current time;
``Action``s come out: a ``Delivery`` (republish these bytes on ``rx/<receiver>/<sender>``) or a
``FrameFlush`` (publish one ``Flush`` per receiver). ``due_ns`` says when to perform an action:
under the virtual clock it is None (perform now, in list order); under the real-time clock it is the
wall-clock time (ns) to wait for, deliveries of a frame before its flush.

Virtual clock (docs/RUNTIME.md): a frame's packets are buffered until every alive agent has sent its
sender Stats for that frame, then the channel model sees them in canonical order (sender, receiver,
seq) with send time = ``t_capture_ns``, so fates never depend on arrival order or machine load.
Real-time clock: each packet meets the model on arrival, with the wall clock as its send time.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field

from vogs_cp.broker.channel import ChannelModel, Fate
from vogs_cp.broker.link_stats import LinkStats
from vogs_cp.protocol import LinkOutcome
from vogs_cp.protocol.names import CLOCKS, REALTIME, VIRTUAL  # noqa: F401 - re-exported to the broker

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class TxPacket:
    """A packet as the broker received it on ``tx/<sender>/<receiver>`` (bytes kept unchanged)."""

    sender: str
    receiver: str
    frame: int
    seq: int
    t_capture_ns: int
    data: bytes


@dataclass(frozen=True)
class Delivery:
    due_ns: int | None
    packet: TxPacket
    t_delivery_ns: int
    latency_ms: float


@dataclass(frozen=True)
class FrameFlush:
    due_ns: int | None
    frame: int
    t_flush_ns: int
    outcomes: dict[str, tuple[LinkOutcome, ...]]  # receiver -> its packets' outcomes, by (sender, seq)
    links: dict[tuple[str, str], LinkStats]  # (sender, receiver) -> this frame's counters


Action = Delivery | FrameFlush


@dataclass
class _Frame:
    packets: list[TxPacket] = field(default_factory=list)  # virtual: buffered until complete
    outcomes: list[tuple[str, LinkOutcome]] = field(default_factory=list)  # (receiver, outcome)
    links: dict[tuple[str, str], LinkStats] = field(default_factory=lambda: defaultdict(LinkStats))
    beacon_agents: set[str] = field(default_factory=set)
    senders_done: set[str] = field(default_factory=set)
    t_last_ns: int = 0  # the latest send or delivery time seen in this frame
    last_due_ns: int | None = None  # real-time: when the frame's last delivery is published


class OutOfWindow(ValueError):
    """A message of a frame too far ahead of the frames in work (or already closed)."""


class FrameScheduler:
    """Pure frame bookkeeping for one run. Not thread-safe: feed it from one thread.

    Only frames up to ``window`` past the newest closed one are held (the launcher's clock runs at most
    one frame ahead of the egos): anything of a frame further ahead is refused with ``OutOfWindow``, so
    no sender, honest or not, can make the broker buffer without bound.
    """

    DEFAULT_WINDOW = 8

    def __init__(self, model: ChannelModel, *, clock: str, window: int = DEFAULT_WINDOW) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock {clock!r} is not one of {', '.join(CLOCKS)}")
        if window < 1:
            raise ValueError(f"window must be at least 1 frame, got {window}")
        self.model = model
        self.clock = clock
        self.window = window
        self.last_closed = -1
        self.left: set[str] = set()  # agents whose token vanished
        self.required_from: dict[str, int] = {}  # a rejoined agent -> the first frame it holds up
        self.alive: set[str] = set()
        self.totals: dict[tuple[str, str], LinkStats] = defaultdict(LinkStats)
        self.packets_after_flush = 0
        self._frames: dict[int, _Frame] = {}
        self._closed: set[int] = set()

    # --- events -------------------------------------------------------------------------------
    def join(self, agent: str) -> None:
        """An agent's liveliness token appeared. One that comes back after it had left holds up no frame
        until it says from which frame on it takes the run up (``rejoin``)."""
        log.debug("join %s", agent)
        if agent in self.left:
            self.required_from[agent] = math.inf
        self.left.discard(agent)
        self.alive.add(agent)

    def leave(self, agent: str, *, now_ns: int) -> list[Action]:
        """An agent left (liveliness token gone): it no longer holds up any frame."""
        self.alive.discard(agent)
        self.left.add(agent)
        return self._complete_frames(now_ns)

    def rejoin(self, agent: str, *, frame: int, now_ns: int) -> list[Action]:
        """A returned agent takes the run up at ``frame``: it holds up that frame and the later ones."""
        self.check_window(frame)
        self.required_from[agent] = max(frame, self.last_closed + 1)
        return self._complete_frames(now_ns)

    def ahead_of_window(self, frame: int) -> bool:
        """Whether ``frame`` is past the frames the scheduler holds. Safe from another thread (it reads one int
        that only grows): there it may refuse what the scheduler's own thread would take a moment later, never
        the reverse; an honest run's frames stay well inside the window (under the virtual clock at most 2 past
        the newest closed frame)."""
        return frame > self.last_closed + self.window

    def check_window(self, frame: int) -> None:
        if self.ahead_of_window(frame):
            raise OutOfWindow(f"frame {frame} is more than {self.window} frames past the newest closed one "
                              f"({self.last_closed})")

    def beacon(self, agent: str, *, frame: int, xy: tuple[float, float], t_capture_ns: int) -> None:
        self.check_window(frame)
        self.model.set_position(agent, xy)
        if frame not in self._closed:
            state = self._frame(frame)
            state.beacon_agents.add(agent)
            state.t_last_ns = max(state.t_last_ns, t_capture_ns)

    def packet(self, packet: TxPacket, *, now_ns: int) -> list[Action]:
        if packet.frame in self._closed:
            self.packets_after_flush += 1
            log.warning(
                "packet %s->%s seq %d of frame %d arrived after its frame was flushed: dropped",
                packet.sender,
                packet.receiver,
                packet.seq,
                packet.frame,
            )
            return []
        self.check_window(packet.frame)
        log.debug("packet %s->%s frame %d seq %d", packet.sender, packet.receiver, packet.frame, packet.seq)
        state = self._frame(packet.frame)
        if self.clock == VIRTUAL:
            state.packets.append(packet)
            return []
        fate = self.model.submit(
            sender=packet.sender, receiver=packet.receiver, n_bytes=len(packet.data), t_send_ns=now_ns
        )
        delivery = self._record(state, packet, fate, t_send_ns=now_ns)
        if delivery is None:
            return []
        state.last_due_ns = max(state.last_due_ns or 0, delivery.due_ns)
        return [delivery]

    def sender_done(self, agent: str, *, frame: int, now_ns: int) -> list[Action]:
        """The agent's sender Stats for ``frame``: it has sent every packet of that frame."""
        log.debug("sender %s done with frame %d", agent, frame)
        if frame in self._closed:
            return []
        self.check_window(frame)
        self._frame(frame).senders_done.add(agent)
        return self._complete_frames(now_ns)

    # --- internals ----------------------------------------------------------------------------
    def _frame(self, frame: int) -> _Frame:
        if frame not in self._frames:
            self._frames[frame] = _Frame()
        return self._frames[frame]

    def _complete_frames(self, now_ns: int) -> list[Action]:
        actions: list[Action] = []
        for frame in sorted(self._frames):
            state = self._frames[frame]
            required = {a for a in self.alive if self.required_from.get(a, 0) <= frame}
            if state.senders_done and required <= state.senders_done:
                actions.extend(self._close(frame, state, now_ns))
        return actions

    def _close(self, frame: int, state: _Frame, now_ns: int) -> list[Action]:
        log.debug(
            "closing frame %d: alive %s, done %s", frame, sorted(self.alive), sorted(state.senders_done)
        )
        del self._frames[frame]
        self._closed.add(frame)
        self.last_closed = max(self.last_closed, frame)
        actions: list[Action] = []
        if self.clock == VIRTUAL:
            deliveries = []
            for packet in sorted(state.packets, key=lambda p: (p.sender, p.receiver, p.seq)):
                fate = self.model.submit(
                    sender=packet.sender,
                    receiver=packet.receiver,
                    n_bytes=len(packet.data),
                    t_send_ns=packet.t_capture_ns,
                )
                delivery = self._record(state, packet, fate, t_send_ns=packet.t_capture_ns)
                if delivery is not None:
                    deliveries.append(delivery)
            deliveries.sort(key=lambda d: (d.t_delivery_ns, d.packet.sender, d.packet.receiver, d.packet.seq))
            actions.extend(deliveries)
            due_ns = None
        else:
            due_ns = max(now_ns, state.last_due_ns or now_ns)
        receivers = set(state.beacon_agents) | {receiver for receiver, _ in state.outcomes}
        outcomes = {
            receiver: tuple(
                sorted((o for r, o in state.outcomes if r == receiver), key=lambda o: (o.sender, o.seq))
            )
            for receiver in sorted(receivers)
        }
        t_flush_ns = state.t_last_ns if self.clock == VIRTUAL else due_ns
        actions.append(FrameFlush(due_ns, frame, t_flush_ns, outcomes, dict(state.links)))
        return actions

    def _record(self, state: _Frame, packet: TxPacket, fate: Fate, *, t_send_ns: int) -> Delivery | None:
        link = (packet.sender, packet.receiver)
        n_bytes = len(packet.data)
        state.links[link].add(n_bytes, fate)
        self.totals[link].add(n_bytes, fate)
        state.outcomes.append(
            (
                packet.receiver,
                LinkOutcome(packet.sender, packet.seq, n_bytes, fate.status, fate.reason or "", fate.latency_ms),
            )
        )
        state.t_last_ns = max(state.t_last_ns, t_send_ns)
        if not fate.delivered:
            return None
        state.t_last_ns = max(state.t_last_ns, fate.t_delivery_ns)
        due_ns = None if self.clock == VIRTUAL else fate.t_delivery_ns
        return Delivery(due_ns, packet, fate.t_delivery_ns, fate.latency_ms)
