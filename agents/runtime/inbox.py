"""What a vehicle has received, by frame: beacons, clock ticks, packets, flushes, skips and departures.

The vehicle's event loop hands every bus ``Event`` to ``Inbox.add`` and asks the inbox what it holds;
``forget_before(t)`` drops what frames before t left behind. Like openpilot's ``SubMaster``, the inbox is
the one place that knows what has arrived; it does no I/O of its own.

Every message is decoded and, with a verifier, checked (signature, role, replay) before it is kept, so
nothing unverified can displace, deduplicate or shadow a verified message: a packet that fails is only
remembered as rejected under the (sender, seq) its header claims, for as long as no verified copy has
come. Only frames inside a window around the frame in work are kept; every message that fails is dropped
and counted in ``dropped`` ("<kind>/<reason>"). What costs little comes first and keeps nothing: the header
is read unverified (``peek_header``) and a frame too far ahead is refused (``out_of_window``) before any
signature is checked; one behind the window is verified first (a forgery is a forgery, however late). The
bus's bounded queue hands on what it refused (``session.REFUSED`` events, added to ``dropped``). A verified
message of the run's own processes outside the window's start (a flush, beacon or Stats of a frame this vehicle has closed, common under the real-time clock)
is no forgery: it is counted apart in ``late_control`` ("<kind>"); one too far ahead is refused. A packet of the frame the ego closed last
is set aside in ``late`` for the ego to take; one of an older frame is dropped (counted in ``late_control``).
A packet on rx must carry the broker's delivery seal (``protocol.envelope.check_delivery_seal``, before its own
signature: ``rx/unsealed``, ``rx/seal``), so nothing reaches the ego ahead of the channel model. A flush must
name this vehicle as its receiver (``flush/wrong_receiver``: the broker's genuine flush of another
receiver, republished here), and the first flush kept of a frame stays (``flush/duplicate``).
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from vogs_cp import protocol
from vogs_cp.agents.runtime.session import REFUSED, Event
from vogs_cp.lifeline import TICKED_FRESH_S, TICKED_ROLE
from vogs_cp.protocol import keys
from vogs_cp.protocol.envelope import check_delivery_seal

log = logging.getLogger(__name__)


def _seal_of(attachment: bytes | None) -> bytes | None:
    """The broker's delivery seal in an rx sample's attachment (JSON, ``seal`` in hex), None when there is none."""
    try:
        seal = json.loads(attachment)["seal"] if attachment else None
        return bytes.fromhex(seal) if isinstance(seal, str) else None
    except (ValueError, KeyError, TypeError):
        return None


class _OutOfWindow(protocol.ProtocolError):
    """A verified message of a frame outside the window: late, not forged."""


@dataclass(frozen=True)
class ArrivedPacket:
    """A verified Gaussian packet addressed to this ego."""

    sender: str
    seq: int
    n_bytes: int  # on the wire
    message: protocol.GaussianPacket
    latency_ms: float | None = None  # measured on the wall clock (real-time clock only)


@dataclass
class Inbox:
    latency_ms: Callable[[int, int], float | None]  # (frame, wall ns of arrival) -> latency, real-time only
    me: str  # this vehicle's id: packets must be addressed to it
    verifier: protocol.Verifier | None = None  # None: signatures are not checked (--no-sign)
    behind: int = 2  # frames before the one in work still accepted
    ahead: int = 4  # frames after it
    current: int = -1  # the frame in work
    beacons: dict[tuple[str, int], protocol.PoseBeacon] = field(default_factory=dict)  # (sender, frame)
    ticks: set[int] = field(default_factory=set)
    arrived: dict[int, list[ArrivedPacket]] = field(default_factory=dict)
    rejected: dict[int, dict[tuple[str, int], str]] = field(default_factory=dict)  # frame -> (sender, seq) -> why
    flushes: dict[int, protocol.Flush] = field(default_factory=dict)
    departed: set[str] = field(default_factory=set)  # peers whose liveliness token vanished
    skipped: dict[int, set[str]] = field(default_factory=dict)  # frame -> senders whose Stats said they skipped it
    late: list[tuple[int, ArrivedPacket]] = field(default_factory=list)  # (frame, packet) of the closed frame
    dropped: Counter = field(default_factory=Counter)  # "<kind>/<reason>" -> messages refused
    late_control: Counter = field(default_factory=Counter)  # "<kind>" -> the run's own, verified, out of window
    start_wall_ns: int | None = None  # real-time clock: frame 0's wall time, from the launcher's start Stats
    ticked: int | None = None  # the newest frame the launcher said, freshly, it ticked (a rejoining agent's bound)
    closed_frame: int | None = None  # the ego's last closed frame

    def add(self, event: Event) -> None:
        if event.kind == "alive":
            agent = keys.parse("alive", event.key)["agent"]
            (self.departed.discard if event.joined else self.departed.add)(agent)
            return
        if event.kind == REFUSED:  # the bus's bounded queue refused these before anyone looked at them
            self.dropped.update(json.loads(event.payload or b"{}"))
            return
        try:
            if event.kind == "rx":
                self._add_packet(event)
            else:
                header = protocol.peek_header(event.payload)
                if not (header.kind == "Stats" and header.sender == protocol.LAUNCHER_ID):  # its start: any frame
                    self._check_ahead(header.frame)
                self._add_message(protocol.decode(event.payload, verifier=self.verifier))
        except _OutOfWindow as exc:
            log.debug("a %s message on %s came outside the window: %s", event.kind, event.key, exc)
            self.late_control[event.kind] += 1
        except protocol.ProtocolError as exc:
            log.warning("dropping a %s message on %s: %s", event.kind, event.key, exc)
            self.dropped[f"{event.kind}/{exc.reason}"] += 1

    def _check_ahead(self, frame: int) -> None:
        """A frame too far ahead is refused (``out_of_window``), verified or not."""
        if frame > self.current + self.ahead:
            raise protocol.ProtocolError(f"frame {frame} is more than {self.ahead} frames past frame "
                                         f"{self.current} in work", reason="out_of_window")

    def _check_window(self, frame: int) -> None:
        """A frame too far ahead is refused (``out_of_window``); one behind the window, called once the message
        is verified, is the run's own and late (``_OutOfWindow``, counted in ``late_control``)."""
        self._check_ahead(frame)
        if frame < self.current - self.behind:
            raise _OutOfWindow(f"frame {frame} is more than {self.behind} frames before frame {self.current} "
                               "in work", reason="late")

    def _add_packet(self, event: Event) -> None:
        header = protocol.peek_header(event.payload)
        if header.frame < self.current - self.behind and self.verifier is not None:
            protocol.verify_header(event.payload, verifier=self.verifier)  # a forgery is a forgery, however late
        self._check_window(header.frame)
        claim = (header.sender, header.seq)
        try:
            if self.verifier is not None:  # delivered by the channel model, not copied onto rx by a client
                check_delivery_seal(event.payload, seal=_seal_of(event.attachment), verifier=self.verifier)
            message = protocol.decode(event.payload, verifier=self.verifier)
            if not isinstance(message, protocol.GaussianPacket) or message.receiver != self.me:
                raise protocol.ProtocolError("not a Gaussian packet for this ego", reason="wrong_receiver")
        except protocol.ProtocolError as exc:
            if not any((p.sender, p.seq) == claim for p in self.arrived.get(header.frame, [])):
                self.rejected.setdefault(header.frame, {})[claim] = exc.reason
            raise
        packet = ArrivedPacket(message.sender, message.seq, len(event.payload), message,
                               self.latency_ms(message.frame, event.t_arrival_wall_ns))
        self.rejected.get(message.frame, {}).pop((message.sender, message.seq), None)
        if message.frame == self.closed_frame:
            self.late.append((message.frame, packet))
        else:
            self.arrived.setdefault(message.frame, []).append(packet)

    def _add_message(self, message) -> None:
        if isinstance(message, protocol.Stats) and message.agent == protocol.LAUNCHER_ID:
            if message.role == "start" and "t0_wall_ns" in message.counters:  # the launcher's: frame 0's wall time
                self.start_wall_ns = int(message.counters["t0_wall_ns"])
            elif (message.role == TICKED_ROLE and "t_wall_ns" in message.counters
                  and abs(time.time_ns() - message.counters["t_wall_ns"]) <= TICKED_FRESH_S * 1e9):
                self.ticked = max(message.frame, self.ticked if self.ticked is not None else -1)
            return
        if isinstance(message, protocol.Flush) and message.receiver != self.me:
            # the broker's genuine flush of another receiver, republished on this vehicle's key (an insider)
            raise protocol.ProtocolError(f"a flush for {message.receiver!r}, not {self.me!r}", reason="wrong_receiver")
        frame = getattr(message, "frame", None)
        if frame is not None:
            self._check_window(frame)
        if isinstance(message, protocol.PoseBeacon):
            self.beacons[(message.sender, message.frame)] = message
        elif isinstance(message, protocol.Clock):
            self.ticks.add(message.frame)
        elif isinstance(message, protocol.Flush):
            if message.frame in self.flushes:  # the first flush of a frame wins: a second never replaces it
                raise protocol.ProtocolError(f"a second flush of frame {message.frame}", reason="duplicate")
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
        for store in (self.arrived, self.flushes, self.skipped, self.rejected):
            for old in [f for f in store if f < frame]:
                del store[old]
        self.ticks = {t for t in self.ticks if t >= frame}
