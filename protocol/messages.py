"""The message kinds that cross the air and the bus, as frozen dataclasses.

Construction normalises fields (poses to float64 numpy [4, 4], ROI bounds to float 3-tuples) and
checks them, raising ``ProtocolError`` with reason ``field``: the decoder builds messages through
the same constructors, so a decoded message satisfies exactly the invariants of an encoded one.
"""

from __future__ import annotations

import math
import re
import sys
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.keys import ID_PATTERN, ID_RULE

if TYPE_CHECKING:
    from vogs_cp_core import Gaussians

_SLUG = re.compile(r"^[a-z0-9_]{0,32}$")
MAX_INT64 = (1 << 63) - 1


def _is_tensor(value: Any) -> bool:
    """Whether value is a torch tensor, without importing torch (a process that never loaded it, the
    broker, holds none): this module and the envelope serve the broker torch-free."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


def _fail(message: str) -> ProtocolError:
    return ProtocolError(reason="field", message=message)


def check_agent_id(name: str, value: Any) -> str:
    if not isinstance(value, str) or not ID_PATTERN.match(value):
        raise _fail(f"{name} {value!r} must be an agent id ({ID_RULE})")
    return value


def check_count(name: str, value: Any) -> int:
    """A non-negative int64 (frames, sequence numbers, times in ns, byte counts)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise _fail(f"{name} must be an integer, got {type(value).__name__}")
    value = int(value)
    if not 0 <= value <= MAX_INT64:
        raise _fail(f"{name} = {value} is outside [0, 2^63)")
    return value


def check_float(name: str, value: Any, *, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise _fail(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ProtocolError(reason="nonfinite", message=f"{name} = {value} is not finite")
    if minimum is not None and value < minimum:
        raise _fail(f"{name} = {value} is below {minimum}")
    return value


def check_slug(name: str, value: Any) -> str:
    if not isinstance(value, str) or not _SLUG.match(value):
        raise _fail(f"{name} {value!r} must be a slug of at most 32 lower-case letters, digits or '_'")
    return value


def check_roi(roi_min: Any, roi_max: Any) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    bounds = []
    for name, value in (("roi_min", roi_min), ("roi_max", roi_max)):
        if isinstance(value, np.ndarray) or _is_tensor(value):
            value = value.tolist()
        if not isinstance(value, list | tuple) or len(value) != 3:
            raise _fail(f"{name} must hold 3 numbers, got {value!r:.80}")
        bounds.append(tuple(check_float(f"{name}[{i}]", v) for i, v in enumerate(value)))
    lo, hi = bounds
    if any(h <= low for low, h in zip(lo, hi)):
        raise _fail(f"ROI {lo}..{hi} is empty: roi_max must exceed roi_min on every axis")
    return lo, hi  # type: ignore[return-value]


_LAST_ROW, _EYE3 = np.array([0.0, 0.0, 0.0, 1.0]), np.eye(3)


def _allclose(a: np.ndarray, b: np.ndarray, atol: float, rtol: float = 1e-5) -> bool:
    """np.allclose of finite arrays without its generic machinery (50 us a call: every message carries a pose)."""
    return bool((np.abs(a - b) <= atol + rtol * np.abs(b)).all())


def check_pose(name: str, value: Any) -> np.ndarray:
    """A rigid pose [4, 4] (numpy or torch) -> float64 numpy [4, 4], read-only."""
    if _is_tensor(value):
        value = value.detach().cpu().numpy()
    try:
        pose = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _fail(f"{name} must be a [4, 4] matrix: {exc}") from exc
    if pose.shape != (4, 4):
        raise _fail(f"{name} must have shape [4, 4], got {list(pose.shape)}")
    if not np.isfinite(pose).all():
        raise ProtocolError(reason="nonfinite", message=f"{name} has non-finite entries")
    rot = pose[:3, :3]
    if not _allclose(pose[3], _LAST_ROW, 1e-6) or not _allclose(rot @ rot.T, _EYE3, 1e-4):
        raise _fail(f"{name} is not a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    pose.setflags(write=False)
    return pose


@dataclass(frozen=True)
class Clock:
    """A virtual-clock tick from the launcher: start frame ``frame`` at simulated time ``t_sim_ns``."""

    frame: int
    t_sim_ns: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", check_count("Clock.frame", self.frame))
        object.__setattr__(self, "t_sim_ns", check_count("Clock.t_sim_ns", self.t_sim_ns))


@dataclass(frozen=True, eq=False)
class PoseBeacon:
    """An agent's world pose at capture, its ROI in its own frame and, for an ego, the allowances.

    pose: [4, 4] float64 (the agent's frame -> world); allowance_bytes: {sender id: bytes} this
    ego grants each neighbour per frame (sum within the paper's budget beta), empty for non-egos.
    """

    sender: str
    frame: int
    t_capture_ns: int
    pose: np.ndarray  # [4, 4]
    roi_min: tuple[float, float, float]
    roi_max: tuple[float, float, float]
    allowance_bytes: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "sender", check_agent_id("PoseBeacon.sender", self.sender))
        set_(self, "frame", check_count("PoseBeacon.frame", self.frame))
        set_(self, "t_capture_ns", check_count("PoseBeacon.t_capture_ns", self.t_capture_ns))
        set_(self, "pose", check_pose("PoseBeacon.pose", self.pose))
        lo, hi = check_roi(self.roi_min, self.roi_max)
        set_(self, "roi_min", lo)
        set_(self, "roi_max", hi)
        if not isinstance(self.allowance_bytes, dict):
            raise _fail("PoseBeacon.allowance_bytes must be a dict {sender id: bytes}")
        set_(
            self,
            "allowance_bytes",
            {
                check_agent_id("allowance sender", k): check_count(f"allowance_bytes[{k!r}]", v)
                for k, v in self.allowance_bytes.items()
            },
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PoseBeacon):
            return NotImplemented
        return (
            self.sender,
            self.frame,
            self.t_capture_ns,
            self.roi_min,
            self.roi_max,
            self.allowance_bytes,
        ) == (
            other.sender,
            other.frame,
            other.t_capture_ns,
            other.roi_min,
            other.roi_max,
            other.allowance_bytes,
        ) and np.array_equal(self.pose, other.pose)


@dataclass(frozen=True, eq=False)
class GaussianPacket:
    """The Gaussians that ``sender`` sends ``receiver`` for one frame.

    gaussians: in the receiver's frame, culled to the receiver's ROI [roi_min, roi_max];
    sender_pose: the sender's world pose [4, 4] at t_capture_ns, so that a late packet can be
    re-transformed. ``seq`` counts this sender's packets.
    """

    sender: str
    receiver: str
    frame: int
    seq: int
    t_capture_ns: int
    sender_pose: np.ndarray  # [4, 4]
    roi_min: tuple[float, float, float]
    roi_max: tuple[float, float, float]
    gaussians: Gaussians

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "sender", check_agent_id("GaussianPacket.sender", self.sender))
        set_(self, "receiver", check_agent_id("GaussianPacket.receiver", self.receiver))
        set_(self, "frame", check_count("GaussianPacket.frame", self.frame))
        set_(self, "seq", check_count("GaussianPacket.seq", self.seq))
        set_(self, "t_capture_ns", check_count("GaussianPacket.t_capture_ns", self.t_capture_ns))
        set_(self, "sender_pose", check_pose("GaussianPacket.sender_pose", self.sender_pose))
        lo, hi = check_roi(self.roi_min, self.roi_max)
        set_(self, "roi_min", lo)
        set_(self, "roi_max", hi)
        from vogs_cp_core import Gaussians

        if not isinstance(self.gaussians, Gaussians):
            raise _fail(f"GaussianPacket.gaussians must be Gaussians, got {type(self.gaussians).__name__}")

    def header_fields(self) -> tuple:
        return (
            self.sender,
            self.receiver,
            self.frame,
            self.seq,
            self.t_capture_ns,
            self.roi_min,
            self.roi_max,
        )


@dataclass(frozen=True)
class LinkOutcome:
    """What the channel did with one packet: status ``delivered`` or ``lost`` (reason ``loss``, ...)."""

    sender: str
    seq: int
    bytes: int
    status: str
    reason: str = ""
    latency_ms: float | None = None  # None when the packet never arrived

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "sender", check_agent_id("LinkOutcome.sender", self.sender))
        set_(self, "seq", check_count("LinkOutcome.seq", self.seq))
        set_(self, "bytes", check_count("LinkOutcome.bytes", self.bytes))
        set_(self, "status", check_slug("LinkOutcome.status", self.status))
        set_(self, "reason", check_slug("LinkOutcome.reason", self.reason))
        if self.latency_ms is not None:
            set_(self, "latency_ms", check_float("LinkOutcome.latency_ms", self.latency_ms, minimum=0.0))


@dataclass(frozen=True)
class Flush:
    """The broker's marker: every packet of ``frame`` to ``receiver`` was delivered or lost."""

    receiver: str
    frame: int
    t_flush_ns: int
    outcomes: tuple[LinkOutcome, ...] = ()

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "receiver", check_agent_id("Flush.receiver", self.receiver))
        set_(self, "frame", check_count("Flush.frame", self.frame))
        set_(self, "t_flush_ns", check_count("Flush.t_flush_ns", self.t_flush_ns))
        outcomes = tuple(self.outcomes)
        if not all(isinstance(o, LinkOutcome) for o in outcomes):
            raise _fail("Flush.outcomes must hold LinkOutcome records")
        set_(self, "outcomes", outcomes)


@dataclass(frozen=True)
class Stats:
    """Per-frame counters of an agent (or the broker); role ``sender`` or ``ego`` marks lockstep."""

    agent: str
    frame: int
    role: str
    counters: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "agent", check_agent_id("Stats.agent", self.agent))
        set_(self, "frame", check_count("Stats.frame", self.frame))
        set_(self, "role", check_slug("Stats.role", self.role))
        if not isinstance(self.counters, dict):
            raise _fail("Stats.counters must be a dict {name: number}")
        counters = {}
        for name, value in self.counters.items():
            if not isinstance(name, str) or not 0 < len(name) <= 64:
                raise _fail(f"Stats counter name {name!r:.80} must be a string of 1-64 characters")
            counters[name] = check_float(f"Stats.counters[{name!r}]", value)
        set_(self, "counters", counters)


@dataclass(frozen=True)
class PacketHeader:
    """What ``peek_header`` reads without decoding the payload or verifying the signature.

    Fields that a kind lacks are None (a Clock has no sender; only a GaussianPacket has seq).
    """

    kind: str
    sender: str | None
    receiver: str | None
    frame: int
    seq: int | None
    t_capture_ns: int | None
    n_gaussians: int
    codec: str | None = None
    signed: bool = False
    size_bytes: int = 0


Message = Clock | PoseBeacon | GaussianPacket | Flush | Stats
KIND_CODES: dict[type, int] = {Clock: 1, PoseBeacon: 2, GaussianPacket: 3, Flush: 4, Stats: 5}
KIND_NAMES: dict[int, str] = {code: cls.__name__ for cls, code in KIND_CODES.items()}
