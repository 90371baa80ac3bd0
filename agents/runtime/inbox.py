"""What a vehicle has received, by frame: beacons, clock ticks, packets, flushes and departures.

The vehicle's event loop hands every bus ``Event`` to ``Inbox.add`` and asks the inbox what it holds;
``forget_before(t)`` drops what frames before t left behind. Packets (``rx``) are kept as raw bytes
(only their header is read here): the ego decodes and verifies them when it closes their frame. A
packet of the frame the ego closed last is set aside in ``late`` for the ego to take; one of an
older frame is dropped. Like openpilot's ``SubMaster``, the inbox is the one place that knows what
has arrived; it does no I/O of its own.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from vogs_cp import protocol
from vogs_cp.agents.runtime.session import Event
from vogs_cp.protocol import keys

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ArrivedPacket:
    sender: str
    seq: int
    data: bytes
    latency_ms: float | None = None  # measured on the wall clock (real-time clock only)


@dataclass
class Inbox:
    latency_ms: Callable[[int, int], float | None]  # (frame, wall ns of arrival) -> latency, real-time only
    beacons: dict[tuple[str, int], protocol.PoseBeacon] = field(default_factory=dict)  # (sender, frame)
    ticks: set[int] = field(default_factory=set)
    arrived: dict[int, list[ArrivedPacket]] = field(default_factory=dict)
    flushes: dict[int, protocol.Flush] = field(default_factory=dict)
    departed: set[str] = field(default_factory=set)  # peers whose liveliness token vanished
    late: list[tuple[int, ArrivedPacket]] = field(default_factory=list)  # (frame, packet) of the closed frame
    skipped: dict[int, set[str]] = field(default_factory=dict)  # frame -> senders whose Stats said they skipped it
    malformed: Counter = field(default_factory=Counter)  # rx messages whose header failed, by reason
    closed_frame: int | None = None  # the ego's last closed frame

    def add(self, event: Event) -> None:
        if event.kind == "alive":
            if not event.joined:
                self.departed.add(keys.parse("alive", event.key)["agent"])
            return
        try:
            if event.kind == "rx":
                self._add_packet(event)
            else:
                self._add_message(protocol.decode(event.payload))
        except protocol.ProtocolError as exc:
            log.warning("dropping a malformed %s message on %s: %s", event.kind, event.key, exc)
            if event.kind == "rx":
                self.malformed[exc.reason] += 1

    def _add_packet(self, event: Event) -> None:
        sender = keys.parse("rx", event.key)["src"]
        header = protocol.peek_header(event.payload)
        packet = ArrivedPacket(sender, header.seq, event.payload, self.latency_ms(header.frame, event.t_arrival_wall_ns))
        if header.frame == self.closed_frame:
            self.late.append((header.frame, packet))
        else:
            self.arrived.setdefault(header.frame, []).append(packet)

    def _add_message(self, message) -> None:
        if isinstance(message, protocol.PoseBeacon):
            self.beacons[(message.sender, message.frame)] = message
        elif isinstance(message, protocol.Clock):
            self.ticks.add(message.frame)
        elif isinstance(message, protocol.Flush):
            self.flushes[message.frame] = message
        elif isinstance(message, protocol.Stats) and message.role == "sender" and message.counters.get("skipped"):
            self.skipped.setdefault(message.frame, set()).add(message.agent)

    def take_late(self) -> list[tuple[int, ArrivedPacket]]:
        late, self.late = self.late, []
        return late

    def packets(self, frame: int) -> list[ArrivedPacket]:
        return self.arrived.get(frame, [])

    def has_beacons(self, senders, frame: int) -> bool:
        """Whether every sender's frame beacon is here (or the sender has left the run)."""
        return all((s, frame) in self.beacons or s in self.departed for s in senders)

    def beacons_of(self, frame: int) -> dict[str, protocol.PoseBeacon]:
        return {sender: b for (sender, f), b in self.beacons.items() if f == frame}

    def forget_before(self, frame: int) -> None:
        for key in [k for k in self.beacons if k[1] < frame]:
            del self.beacons[key]
        for store in (self.arrived, self.flushes, self.skipped):
            for old in [f for f in store if f < frame]:
                del store[old]
