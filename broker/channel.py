"""The V2X channel model: (sender, receiver, bytes, send time, distance) -> delivery time or loss.

Pure: no I/O, no clock of its own (every time is passed in, in nanoseconds), no global randomness.
The random draws of a packet (loss, jitter) are hashed from the seed, the directed link and the
packet's index on that link, so in virtual time a packet's fate is a pure function of the
configuration, the seed and the sequence of packets submitted.

One directed link (sender -> receiver) is a FIFO transmitter queue:

    start    = max(t_send, link free)             (shared medium: also every sender in range is silent)
    delivery = start + 8 * bytes / rate + latency + jitter,    jitter ~ U[0, jitter_ms)

A packet still waiting after ``queue_age_ms`` is stale: it is dropped when it reaches the head of
the queue (the oldest go first) and reported lost with reason "queue_age", without taking airtime.
A receiver beyond ``range_m`` gets nothing (reason "range", no airtime). Otherwise the packet is
sent and then lost with probability 1 - PDR(d) (reason "loss"), where the packet delivery ratio is
a logistic curve in the 2-D distance d:

    PDR(d) = (1 - loss) / (1 + exp(pdr_slope_per_m * (d - pdr_midpoint_m)))

With ``shared_medium`` all senders within range of each other share one radio channel: a sender
starts only once every sender it can hear has finished, so two active senders each get half the rate.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, replace

from vogs_cp.errors import VogsCpError

DELIVERED = "delivered"
LOST = "lost"
REASON_LOSS = "loss"
REASON_RANGE = "range"
REASON_QUEUE_AGE = "queue_age"
LOSS_REASONS = (REASON_LOSS, REASON_RANGE, REASON_QUEUE_AGE)

NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000


class ChannelConfigError(VogsCpError):
    """A channel preset or parameter that cannot be used."""


def _positive_or_none(name: str, value: float | None) -> None:
    if value is not None and not (isinstance(value, int | float) and value > 0 and math.isfinite(value)):
        raise ChannelConfigError(
            f"channel {name} {value!r} must be a positive number (or unset for no limit)"
        )


def _non_negative_or_none(name: str, value: float | None) -> None:
    if value is not None and not (isinstance(value, int | float) and value >= 0 and math.isfinite(value)):
        raise ChannelConfigError(f"channel {name} {value!r} must be a non-negative number")


@dataclass(frozen=True)
class LinkParams:
    """The parameters of one directed link. None means "no limit" for rate, range and queue age."""

    rate_bps: float | None = None  # bit/s; None: infinitely fast
    latency_ms: float = 0.0  # base propagation + processing latency
    jitter_ms: float = 0.0  # extra latency drawn uniformly from [0, jitter_ms)
    loss: float = 0.0  # loss probability at any distance (PDR ceiling is 1 - loss)
    pdr_midpoint_m: float | None = None  # distance where the logistic PDR is half its ceiling; None: flat
    pdr_slope_per_m: float = 0.05  # steepness of the logistic PDR, 1/m
    range_m: float | None = None  # nothing beyond this distance is delivered
    queue_age_ms: float | None = None  # a packet queued longer than this is dropped

    def __post_init__(self) -> None:
        _positive_or_none("rate_bps", self.rate_bps)
        _positive_or_none("range_m", self.range_m)
        _non_negative_or_none("queue_age_ms", self.queue_age_ms)
        _non_negative_or_none("pdr_midpoint_m", self.pdr_midpoint_m)
        for name in ("latency_ms", "jitter_ms", "pdr_slope_per_m"):
            _non_negative_or_none(name, getattr(self, name))
        if not 0.0 <= self.loss <= 1.0:
            raise ChannelConfigError(f"channel loss {self.loss!r} is not a probability in [0, 1]")

    def delivery_ratio(self, distance_m: float) -> float:
        """PDR(d): the probability that a packet sent over ``distance_m`` is received."""
        if self.range_m is not None and distance_m > self.range_m:
            return 0.0
        ceiling = 1.0 - self.loss
        if self.pdr_midpoint_m is None:
            return ceiling
        z = self.pdr_slope_per_m * (distance_m - self.pdr_midpoint_m)
        if z > 700.0:  # exp overflows; the ratio is 0 to double precision
            return 0.0
        return ceiling / (1.0 + math.exp(z))

    def transmit_ns(self, n_bytes: int) -> int:
        """Serialisation time of ``n_bytes`` on this link: 8 * bytes / rate."""
        if self.rate_bps is None:
            return 0
        return round(8 * n_bytes * NS_PER_S / self.rate_bps)


@dataclass(frozen=True)
class ChannelConfig:
    """A named channel: default link parameters, optional per-link overrides, shared medium."""

    name: str
    link: LinkParams
    shared_medium: bool = False
    link_overrides: tuple[tuple[str, str, LinkParams], ...] = ()  # (sender, receiver, params)

    def params(self, sender: str, receiver: str) -> LinkParams:
        for src, dst, params in self.link_overrides:
            if src == sender and dst == receiver:
                return params
        return self.link

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "shared_medium": self.shared_medium,
            "link": dataclasses.asdict(self.link),
            "link_overrides": [
                {"sender": src, "receiver": dst, **dataclasses.asdict(params)}
                for src, dst, params in self.link_overrides
            ],
        }


# Ranges and PDR curves: DSRC reaches some 300 m in urban line of sight; C-V2X mode 4 somewhat further.
# The simulator's senders only address receivers within 70 m (as OpenCOOD), so at the presets'
# settings loss is rare unless the user moves the midpoint in. Queue age: one frame period.
_DSRC = LinkParams(rate_bps=6e6, latency_ms=2.0, jitter_ms=1.0, pdr_midpoint_m=300.0, pdr_slope_per_m=0.03,
                   range_m=500.0, queue_age_ms=100.0)
_CV2X = LinkParams(rate_bps=20e6, latency_ms=20.0, jitter_ms=5.0, pdr_midpoint_m=400.0, pdr_slope_per_m=0.025,
                   range_m=600.0, queue_age_ms=100.0)
PRESETS: dict[str, ChannelConfig] = {
    "ideal": ChannelConfig("ideal", LinkParams()),
    "dsrc": ChannelConfig("dsrc", _DSRC),
    "dsrc-27": ChannelConfig("dsrc-27", replace(_DSRC, rate_bps=27e6)),  # OpenCOOD's V2X-ViT setting
    "cv2x": ChannelConfig("cv2x", _CV2X),
}


def preset(name: str, *, shared_medium: bool | None = None, **link_overrides: object) -> ChannelConfig:
    """A preset with some ``LinkParams`` fields overridden, e.g. ``preset("dsrc", latency_ms=5.0)``."""
    if name not in PRESETS:
        raise ChannelConfigError(f"channel preset {name!r} is not one of {', '.join(PRESETS)}")
    base = PRESETS[name]
    fields = {f.name for f in dataclasses.fields(LinkParams)}
    unknown = sorted(set(link_overrides) - fields)
    if unknown:
        raise ChannelConfigError(
            f"channel parameter(s) {', '.join(unknown)} unknown; known: {sorted(fields)}"
        )
    link = dataclasses.replace(base.link, **link_overrides) if link_overrides else base.link
    medium = base.shared_medium if shared_medium is None else bool(shared_medium)
    return dataclasses.replace(base, link=link, shared_medium=medium)


@dataclass(frozen=True)
class Fate:
    """What the channel does with one packet."""

    status: str  # DELIVERED or LOST
    reason: str | None  # None when delivered, else one of LOSS_REASONS
    t_delivery_ns: int | None  # None when lost
    latency_ms: float | None  # delivery - send; None when lost
    queue_delay_ms: float  # time spent waiting for the link (up to the drop, for "queue_age")

    @property
    def delivered(self) -> bool:
        return self.status == DELIVERED


class ChannelModel:
    """Applies a ``ChannelConfig`` to a sequence of packets. Not thread-safe: one caller at a time."""

    def __init__(self, config: ChannelConfig, *, seed: int = 0) -> None:
        self.config = config
        self.seed = int(seed)
        self._link_free_ns: dict[tuple[str, str], int] = {}  # per directed link
        self._sender_busy_ns: dict[str, int] = {}  # shared medium: when each sender's radio is silent
        self._link_count: dict[tuple[str, str], int] = {}  # packets submitted per link (keys the draws)
        self._positions: dict[str, tuple[float, float]] = {}

    def set_position(self, agent: str, xy: tuple[float, float]) -> None:
        """The 2-D world position of ``agent`` (from its beacon), for distances and the shared medium."""
        self._positions[agent] = (float(xy[0]), float(xy[1]))

    def distance_m(self, a: str, b: str) -> float | None:
        """2-D distance between two agents, None while either position is unknown."""
        if a not in self._positions or b not in self._positions:
            return None
        (ax, ay), (bx, by) = self._positions[a], self._positions[b]
        return math.hypot(ax - bx, ay - by)

    def submit(
        self,
        *,
        sender: str,
        receiver: str,
        n_bytes: int,
        t_send_ns: int,
        distance_m: float | None = None,
    ) -> Fate:
        """The fate of one packet handed to the link at ``t_send_ns``.

        distance_m: sender-receiver distance; None takes it from ``set_position`` (0 if unknown).
        """
        if n_bytes < 0:
            raise ValueError(f"packet size {n_bytes} bytes is negative")
        link = (sender, receiver)
        params = self.config.params(sender, receiver)
        index = self._link_count.get(link, 0)
        self._link_count[link] = index + 1
        if distance_m is None:
            distance_m = self.distance_m(sender, receiver) or 0.0
        if params.range_m is not None and distance_m > params.range_m:
            return Fate(LOST, REASON_RANGE, None, None, 0.0)

        start_ns = max(t_send_ns, self._link_free_ns.get(link, t_send_ns))
        if self.config.shared_medium:
            start_ns = max(start_ns, self._medium_free_ns(sender, params.range_m, t_send_ns))
        queue_delay_ms = (start_ns - t_send_ns) / NS_PER_MS
        if params.queue_age_ms is not None and queue_delay_ms > params.queue_age_ms:
            return Fate(LOST, REASON_QUEUE_AGE, None, None, queue_delay_ms)

        end_ns = start_ns + params.transmit_ns(n_bytes)
        self._link_free_ns[link] = end_ns
        if self.config.shared_medium:
            self._sender_busy_ns[sender] = max(self._sender_busy_ns.get(sender, end_ns), end_ns)
        u_loss, u_jitter = self._draws(sender, receiver, index)
        if u_loss >= params.delivery_ratio(distance_m):
            return Fate(LOST, REASON_LOSS, None, None, queue_delay_ms)
        t_delivery_ns = (
            end_ns + round(params.latency_ms * NS_PER_MS) + round(u_jitter * params.jitter_ms * NS_PER_MS)
        )
        return Fate(DELIVERED, None, t_delivery_ns, (t_delivery_ns - t_send_ns) / NS_PER_MS, queue_delay_ms)

    def _medium_free_ns(self, sender: str, range_m: float | None, t_send_ns: int) -> int:
        """When every sender that ``sender`` can hear (itself included) has stopped transmitting."""
        free = t_send_ns
        for other, busy_ns in self._sender_busy_ns.items():
            if other != sender and range_m is not None:
                distance = self.distance_m(sender, other)
                if distance is not None and distance > range_m:
                    continue  # cannot hear it: may transmit at the same time
            free = max(free, busy_ns)
        return free

    def _draws(self, sender: str, receiver: str, index: int) -> tuple[float, float]:
        """Two uniforms in [0, 1) for packet ``index`` of link sender -> receiver."""
        digest = hashlib.blake2b(
            f"{self.seed}\x00{sender}\x00{receiver}\x00{index}".encode(), digest_size=16
        ).digest()
        scale = float(1 << 64)
        return int.from_bytes(digest[:8], "little") / scale, int.from_bytes(digest[8:], "little") / scale
