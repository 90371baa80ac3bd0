"""The broker process: a Zenoh router opened from Python that applies the channel model between the
``tx`` and ``rx`` keys of one run (docs/RUNTIME.md).

Zenoh's callbacks only stamp the arrival time and hand the sample to one queue; a single worker
thread decodes, feeds the ``FrameScheduler`` and performs its actions (publishing deliveries when
due, then flushes), so events are handled in arrival order and no callback ever blocks.

The queue is bounded (``protocol.inbound``: per kind and sender, the bytes a frame can need; too long a message
is refused on its length before it is copied), and what costs little comes before any signature: the callback
reads a message's header unverified (``peek_header``) and refuses a frame past the window (``out_of_window``),
and the worker does both again before it verifies. So a flood of far-future or oversized packets is refused as
fast as it comes and never waits in the queue for a signature check. Refusals are counted among the broker's
drops.

A departure (a liveliness token gone) takes effect ``LEAVE_GRACE_S`` after it is seen: Zenoh orders
data messages among themselves but not against declarations, so what a sender put just before its
token went can arrive after the undeclaration; acting at once would close the frame without it.

The broker watches the launcher (``launcher``, a ``lifeline.LauncherWatch``): once the launcher's token has gone
or its signed end of the run (a Stats of role ``END_ROLE``) has come, ``vogs-cp broker`` shuts down, so a broker
started on another host (``--host-prefix broker='ssh host-b'``), which the launcher's stop by pid cannot reach,
never outlives its run.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import zenoh

from vogs_cp import protocol
from vogs_cp.broker.channel import PRESETS, ChannelConfig, ChannelModel
from vogs_cp.broker.link_stats import LINKS_FILE, LinkStats
from vogs_cp.broker.schedule import (
    CLOCKS,
    REALTIME,
    VIRTUAL,
    Delivery,
    FrameFlush,
    FrameScheduler,
    OutOfWindow,
    TxPacket,
)
from vogs_cp.broker.zenoh_config import make_config
from vogs_cp.errors import VogsCpError
from vogs_cp.final_counts import write_final_counts
from vogs_cp.lifeline import END_ROLE, LauncherWatch
from vogs_cp.protocol import keys
from vogs_cp.protocol.envelope import seal_delivery
from vogs_cp.protocol.inbound import InboundQueue, Refused, inbound_limits, sender_of

log = logging.getLogger(__name__)

BROKER_ROLE = "broker"
REALTIME_WINDOW = 50  # frames past the newest closed one the broker holds under the real-time clock
LEAVE_GRACE_S = 1.0  # how long a departure waits for the leaver's messages still on the way
_STOP = object()
REFUSED_LOGINS_LOGGED = 10  # refused logins logged one by one; after these, every 100th
REFUSED_LOGIN_WHY = {"password": "a wrong password for a user of the run", "user": "a user not of the run",
                     "no_login": "the client presented no login", "other": "a malformed login"}


class BrokerError(VogsCpError):
    """The broker cannot start or go on."""


@dataclass(frozen=True)
class BrokerConfig:
    run_id: str
    clock: str = VIRTUAL
    channel: ChannelConfig = PRESETS["ideal"]
    seed: int = 0
    out: Path | None = None  # where links.jsonl goes; None: nowhere
    speed: float = 1.0  # real-time clock: simulated seconds per wall second
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    shm: bool = False
    registry: Path | None = None  # the run's public keys: with it, every message is verified by role
    credentials: protocol.Credentials | None = None  # the broker's key and the run's Zenoh login
    zenoh_users: Path | None = None  # the "user:password" lines the router admits (Zenoh usrpwd)

    def __post_init__(self) -> None:
        try:
            keys.check_id("run", self.run_id)
        except ValueError as exc:
            raise BrokerError(f"--run: {exc}") from None
        if self.clock not in CLOCKS:
            raise BrokerError(f"--clock {self.clock!r} is not one of {', '.join(CLOCKS)}")
        if not self.speed > 0:
            raise BrokerError(f"--speed must be positive, got {self.speed}")


@dataclass(frozen=True)
class _Departure:
    """A liveliness token gone, acted on after the grace (``LEAVE_GRACE_S``) unless the agent came back."""

    agent: str
    t_wall_ns: int  # when the token went
    token: int  # which departure of the agent this is; a later join or departure supersedes it


@dataclass(frozen=True)
class _Inbound:
    kind: str  # "tx", "beacon", "stats", "alive", or "login" (a refused login: key holds its reason)
    key: str
    payload: bytes
    t_wall_ns: int
    joined: bool = True


class Broker:
    """The broker, usable in-process (tests, benchmarks) or from ``vogs-cp broker``.

    ``start()`` opens the router session and the worker; ``close()`` stops both, writes the run's
    per-link totals and closes the session. Also a context manager.
    """

    def __init__(self, config: BrokerConfig, *, zenoh_config: zenoh.Config | None = None) -> None:
        self.config = config
        self._zenoh_config = zenoh_config
        window = REALTIME_WINDOW if config.clock == REALTIME else FrameScheduler.DEFAULT_WINDOW
        self.scheduler = FrameScheduler(ChannelModel(config.channel, seed=config.seed), clock=config.clock,
                                        window=window)
        self.counters: dict[str, int] = {"rejected": 0, "frames_flushed": 0, "packets_forwarded": 0,
                                         "logins_refused": 0}
        self.dropped: Counter = Counter()  # "<kind>/<reason>" -> messages refused
        self.verifier = protocol.Verifier(protocol.KeyRegistry.load(config.registry)) if config.registry else None
        # signs only in a signed run (a registry given); with --no-sign its credentials carry just the login
        self.signer = config.credentials.signer if config.credentials is not None and config.registry else None
        agents = None  # the run's, from its key registry; unsigned, the most a run has
        if self.verifier is not None:
            agents = len([a for a in self.verifier.registry.agents() if a not in protocol.RESERVED_IDS]) or None
        self._inbox = InboundQueue(inbound_limits() if agents is None else inbound_limits(agents=agents),
                                   name="the broker")
        self._timers: list[tuple[int, int, object]] = []  # (due wall ns, order, action)
        self._order = itertools.count()
        self._departing: dict[str, int] = {}  # agent -> token of its pending departure
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list = []
        self._session: zenoh.Session | None = None
        self._worker: threading.Thread | None = None
        self._links_file: IO[str] | None = None
        self._t_ref_ns = time.time_ns()
        self.error: BaseException | None = None
        self.launcher = LauncherWatch()  # told by the worker: the launcher's token and its end of the run

    # --- life cycle ---------------------------------------------------------------------------
    def start(self) -> Broker:
        config = self.config
        # The header decoders and signature checks load here, not inside the run's first frame; the payload
        # codecs (torch, numba) never load in the broker, which routes packets by their headers.
        protocol.decode, protocol.verify_header  # noqa: B018
        zconf = self._zenoh_config or make_config(
            mode="router",
            listen=list(config.listen) or None,
            connect=list(config.connect) or None,
            config_file=config.zenoh_config,
            shm=config.shm,
            auth=config.credentials.zenoh_auth if config.credentials is not None else None,
            users_file=config.zenoh_users,
            run=config.run_id,
        )
        if config.out is not None:
            Path(config.out).mkdir(parents=True, exist_ok=True)
            self._links_file = open(Path(config.out) / LINKS_FILE, "w", buffering=1)  # noqa: SIM115
            self._write(
                {
                    "kind": "config",
                    "run": config.run_id,
                    "clock": config.clock,
                    "seed": config.seed,
                    "speed": config.speed,
                    "channel": config.channel.to_dict(),
                }
            )
        try:
            self._session = zenoh.open(zconf)
        except zenoh.ZError as exc:
            raise BrokerError(
                f"cannot open the router session ({config.listen or 'default endpoint'}): {exc}"
            ) from exc
        run = config.run_id
        # One subscriber for the whole run, and callbacks on Zenoh's network thread: Zenoh-python
        # runs each subscriber's Python callback on its own thread, which would reorder one agent's
        # tx packets against its sender Stats. Own publications (rx, flush) are not echoed back.
        self._declared.append(
            self._session.declare_subscriber(
                keys.run_wildcard(run),
                zenoh.handlers.Callback(self._on_sample, indirect=False),
                allowed_origin=zenoh.Locality.REMOTE,
            )
        )
        self._declared.append(
            self._session.liveliness().declare_subscriber(
                keys.wildcard("alive", run=run),
                zenoh.handlers.Callback(self._on_token, indirect=False),
                history=True,
            )
        )
        self._worker = threading.Thread(target=self._work, name="broker-worker", daemon=True)
        self._worker.start()
        # Only now is it ready: the router listens from zenoh.open on, and a run whose clock started in between
        # lost what came before these subscribers (a lone ego's frame-0 beacon, so its flush went to nobody).
        # The launcher starts the clock once this token, and every agent's, is up.
        self._declared.append(self._session.liveliness().declare_token(keys.key("alive", run=run,
                                                                                agent=protocol.BROKER_ID)))
        log.info(
            "broker for run %s up: clock %s, channel %s, seed %d",
            run,
            config.clock,
            config.channel.name,
            config.seed,
        )
        return self

    def close(self) -> None:
        if self._worker is not None:
            self._inbox.put_unbounded(_STOP)
            self._worker.join()
            self._worker = None
        self._count_refused()
        for (sender, receiver), stats in sorted(self.scheduler.totals.items()):
            self._write({"kind": "total", "sender": sender, "receiver": receiver, **stats.to_record()})
        write_final_counts(self.config.out, protocol.BROKER_ID, dropped=self.dropped)
        if self._session is not None:
            for item in (*self._declared, *self._publishers.values()):
                try:
                    item.undeclare()
                except zenoh.ZError as exc:  # already gone with a closing session
                    log.debug("undeclare failed: %s", exc)
            self._declared.clear()
            self._publishers.clear()
            self._session.close()
            self._session = None
        if self._links_file is not None:
            self._links_file.close()
            self._links_file = None
        log.info("broker for run %s closed: %s", self.config.run_id, self.counters)

    def __enter__(self) -> Broker:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise BrokerError("the broker is not started")
        return self._session

    # --- Zenoh callbacks: stamp and hand over, never block --------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        t_wall_ns, key = time.time_ns(), str(sample.key_expr)
        kind, fields = _kind_of(key)
        if kind is None:
            return
        payload = sample.payload

        def admit() -> _Inbound:
            """Copied only once the bounded queue has room; a frame past the window is refused here already (the
            worker checks again), so a flood of far-future packets never waits in the queue."""
            data = payload.to_bytes()
            try:
                frame = protocol.peek_header(data).frame
            except protocol.ProtocolError:
                frame = None  # malformed: the worker refuses it, with its reason
            if frame is not None and self.scheduler.ahead_of_window(frame):
                raise Refused("out_of_window")
            return _Inbound(kind, key, data, t_wall_ns)

        self._inbox.offer(kind, sender_of(kind, fields), len(payload), admit)

    def _on_token(self, sample: zenoh.Sample) -> None:
        t_wall_ns, key, joined = time.time_ns(), str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
        try:
            agent = keys.parse("alive", key)["agent"]
        except ValueError:
            agent = ""
        self._inbox.offer("alive", agent, 0, lambda: _Inbound("alive", key, b"", t_wall_ns, joined))

    def refused_login(self, reason: str) -> None:
        """The router refused a client's login (``broker.zenoh_log``, from any thread): counted by the worker as
        ``login/<reason>`` among the broker's drops."""
        self._inbox.offer("login", reason, 0, lambda: _Inbound("login", reason, b"", time.time_ns()))

    def _count_refused(self) -> None:
        """What the bounded queue refused since the last call, into the broker's drops."""
        refused = self._inbox.take_refused()
        if refused:
            self.dropped.update(refused)
            self.counters["rejected"] += sum(refused.values())

    # --- the worker -----------------------------------------------------------------------------
    def _work(self) -> None:
        try:
            while True:
                timeout = None
                if self._timers:
                    timeout = max(0.0, (self._timers[0][0] - time.time_ns()) / 1e9)
                try:
                    item = self._inbox.get(timeout=timeout)
                except queue.Empty:
                    item = None
                self._count_refused()
                if item is _STOP:
                    return
                if item is not None:
                    self._handle(item)
                self._run_due_timers()
        except BaseException as exc:  # a dead worker must not look like a healthy broker
            self.error = exc
            log.exception("broker worker failed")

    def _run_due_timers(self) -> None:
        now = time.time_ns()
        while self._timers and self._timers[0][0] <= now:
            _, _, action = heapq.heappop(self._timers)
            self._perform(action)

    def _handle(self, item: _Inbound) -> None:
        if item.kind == "login":
            self._on_refused_login(item.key)
            return
        try:
            if item.kind == "tx":
                actions = self._on_tx(item)
            elif item.kind == "beacon":
                actions = self._on_beacon(item)
            elif item.kind == "stats":
                actions = self._on_stats(item)
            else:
                actions = self._on_alive(item)
        except (protocol.ProtocolError, ValueError) as exc:
            reason = getattr(exc, "reason", None) or ("out_of_window" if isinstance(exc, OutOfWindow) else "key")
            self.counters["rejected"] += 1
            self.dropped[f"{item.kind}/{reason}"] += 1
            log.warning("rejected %s message on %s: %s", item.kind, item.key, exc)
            return
        self._dispatch(actions)

    def _on_refused_login(self, reason: str) -> None:
        self.dropped[f"login/{reason}"] += 1
        n = self.counters["logins_refused"] = self.counters["logins_refused"] + 1
        if n <= REFUSED_LOGINS_LOGGED or n % 100 == 0:
            log.warning("the router refused a Zenoh login: %s (%d refused so far)",
                        REFUSED_LOGIN_WHY.get(reason, reason), n)

    def _dispatch(self, actions: list) -> None:
        for action in actions:
            if action.due_ns is None:
                self._perform(action)
            else:
                heapq.heappush(self._timers, (self._wall_ns(action.due_ns), next(self._order), action))

    def _on_alive(self, item: _Inbound) -> list:
        """Liveliness tokens cannot be signed: with a key registry, only the run's agents count."""
        agent = keys.parse("alive", item.key)["agent"]
        if agent == protocol.BROKER_ID:  # its own (see start), through its own watch: not an agent of the run
            return []
        if agent == protocol.LAUNCHER_ID:  # it sends no frames: its token says only whether the run goes on
            log.info("the launcher %s", "joined" if item.joined else "left")
            self.launcher.token(item.joined)
            return []
        if self.verifier is not None and (agent not in self.verifier.registry or agent in protocol.RESERVED_IDS):
            raise protocol.ProtocolError(f"liveliness token of {agent!r}, not an agent of the run",
                                         reason="unknown_agent")
        if item.joined:
            log.info("agent %s joined", agent)
            self._departing.pop(agent, None)  # back within the grace: its departure never happened
            self.scheduler.join(agent)
            return []
        log.info("agent %s left", agent)
        token = next(self._order)
        self._departing[agent] = token
        due = time.time_ns() + int(LEAVE_GRACE_S * 1e9)
        heapq.heappush(self._timers, (due, token, _Departure(agent, item.t_wall_ns, token)))
        return []

    def _peek(self, item: _Inbound) -> protocol.PacketHeader:
        """The cheap checks, before any signature: the header read unverified, and its frame against the window
        (a frame too far ahead is refused ``out_of_window``; one behind it is verified first, as a forgery is a
        forgery however late). Nothing here keeps anything, so an unverified header changes no state."""
        header = protocol.peek_header(item.payload)
        self.scheduler.check_window(header.frame)
        return header

    def _decode(self, item: _Inbound):
        self._peek(item)
        return protocol.decode(item.payload, verifier=self.verifier)

    def _on_tx(self, item: _Inbound) -> list:
        fields = keys.parse("tx", item.key)
        header = self._peek(item)
        if self.verifier is not None:  # verified before anything is scheduled: forgeries get no outcome
            header = protocol.verify_header(item.payload, verifier=self.verifier)
        if header.kind != "GaussianPacket" or (header.sender, header.receiver) != (
            fields["src"],
            fields["dst"],
        ):
            raise ValueError(
                f"a {header.kind} from {header.sender} to {header.receiver} does not belong on this tx key"
            )
        packet = TxPacket(
            header.sender, header.receiver, header.frame, header.seq, header.t_capture_ns, item.payload
        )
        return self.scheduler.packet(packet, now_ns=self._sim_ns(item.t_wall_ns))

    def _on_beacon(self, item: _Inbound) -> list:
        beacon = self._decode(item)
        if not isinstance(beacon, protocol.PoseBeacon):
            raise ValueError(f"expected a PoseBeacon, got {type(beacon).__name__}")
        xy = (float(beacon.pose[0, 3]), float(beacon.pose[1, 3]))
        self.scheduler.beacon(beacon.sender, frame=beacon.frame, xy=xy, t_capture_ns=beacon.t_capture_ns)
        return []

    def _on_stats(self, item: _Inbound) -> list:
        stats = self._decode(item)
        if not isinstance(stats, protocol.Stats):
            raise ValueError(f"expected a Stats, got {type(stats).__name__}")
        if stats.agent == protocol.LAUNCHER_ID and stats.role == END_ROLE:  # verified (with a registry)
            log.info("the launcher ended the run")
            self.launcher.ended()
            return []
        if stats.role == "rejoin":
            return self.scheduler.rejoin(stats.agent, frame=stats.frame, now_ns=self._sim_ns(item.t_wall_ns))
        if stats.agent == protocol.BROKER_ID or stats.role != "sender":
            return []
        return self.scheduler.sender_done(stats.agent, frame=stats.frame, now_ns=self._sim_ns(item.t_wall_ns))

    def _perform(self, action: object) -> None:
        if isinstance(action, _Departure):
            if self._departing.get(action.agent) == action.token:
                del self._departing[action.agent]
                self._dispatch(self.scheduler.leave(action.agent, now_ns=self._sim_ns(action.t_wall_ns)))
        elif isinstance(action, Delivery):
            self._deliver(action)
        elif isinstance(action, FrameFlush):
            self._flush(action)

    def _deliver(self, delivery: Delivery) -> None:
        packet = delivery.packet
        fields: dict[str, object] = {"t_delivery_ns": delivery.t_delivery_ns, "latency_ms": delivery.latency_ms}
        if self.signer is not None:  # the receiver takes only what the channel model delivered (envelope's seal)
            fields["seal"] = seal_delivery(packet.data, signer=self.signer).hex()
        attachment = json.dumps(fields)
        self._put(
            keys.key("rx", run=self.config.run_id, dst=packet.receiver, src=packet.sender),
            packet.data,
            attachment=attachment.encode(),
        )
        self.counters["packets_forwarded"] += 1

    def _flush(self, flush: FrameFlush) -> None:
        run = self.config.run_id
        for receiver, outcomes in flush.outcomes.items():
            message = protocol.Flush(
                receiver=receiver,
                frame=flush.frame,
                t_flush_ns=flush.t_flush_ns,
                outcomes=tuple(outcomes),
            )
            self._put(keys.key("flush", run=run, dst=receiver), protocol.encode(message, signer=self.signer))
        frame_total = LinkStats()
        for (sender, receiver), stats in sorted(flush.links.items()):
            frame_total.merge(stats)
            self._write(
                {
                    "kind": "frame",
                    "frame": flush.frame,
                    "sender": sender,
                    "receiver": receiver,
                    **stats.to_record(),
                }
            )
        counters = {**frame_total.to_record(), "links": len(flush.links), "receivers": len(flush.outcomes),
                    **{f"dropped/{k}": float(v) for k, v in self.dropped.items()}}
        stats_message = protocol.Stats(
            agent=protocol.BROKER_ID, frame=flush.frame, role=BROKER_ROLE, counters=counters
        )
        self._put(keys.key("stats", run=run, agent=protocol.BROKER_ID), protocol.encode(stats_message, signer=self.signer))
        self.counters["frames_flushed"] += 1

    def _put(self, key: str, data: bytes, *, attachment: bytes | None = None) -> None:
        publisher = self._publishers.get(key)
        if publisher is None:
            # BLOCK, not Zenoh's default DROP for puts: the channel model decides losses, not Zenoh
            publisher = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = publisher
        publisher.put(bytes(data), attachment=attachment)

    def _write(self, record: dict) -> None:
        if self._links_file is not None:
            self._links_file.write(json.dumps(record) + "\n")

    # --- real-time clock: simulated time runs ``speed`` times faster than the wall clock -------
    def _sim_ns(self, wall_ns: int) -> int:
        if self.config.speed == 1.0:
            return wall_ns
        return self._t_ref_ns + round((wall_ns - self._t_ref_ns) * self.config.speed)

    def _wall_ns(self, sim_ns: int) -> int:
        if self.config.speed == 1.0:
            return sim_ns
        return self._t_ref_ns + round((sim_ns - self._t_ref_ns) / self.config.speed)


def limit_malloc_arenas() -> None:
    """One glibc malloc arena for the whole process (``mallopt(M_ARENA_MAX, 1)``), set before Zenoh starts its
    threads: by default each thread that allocates while another does gets an arena of its own, which keeps the
    heaps (up to 64 MB each) its largest messages took. Under a flood of 32 MB packets the broker grew by two such
    heaps (a lone broker 54 -> 177 MB) and in one run of three a third (181 -> 248 MB within the flood); with one
    arena, 54 -> 133 MB each time. Elsewhere than glibc, nothing."""
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return
    m_arena_max = -8  # glibc's malloc.h
    if mallopt(m_arena_max, 1) != 1:
        log.debug("mallopt(M_ARENA_MAX, 1) failed: the broker keeps glibc's arenas")


_INBOUND_KINDS = ("tx", "beacon", "stats")


def _kind_of(key: str) -> tuple[str | None, dict[str, str]]:
    """Which of the keys the broker consumes ``key`` is, and its fields (None: clock, rx, flush, ...)."""
    for name in _INBOUND_KINDS:
        try:
            return name, keys.parse(name, key)
        except ValueError:
            continue
    return None, {}


__all__ = ["REALTIME", "VIRTUAL", "Broker", "BrokerConfig", "BrokerError"]
