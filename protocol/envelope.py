"""The one versioned envelope of every message, and encode / decode / peek_header.

Layout (little-endian)::

    offset  bytes  field
    0       4      magic b"VGCP"
    4       1      schema version (SCHEMA_VERSION)
    5       1      kind: 1 Clock, 2 PoseBeacon, 3 GaussianPacket, 4 Flush, 5 Stats
    6       1      flags: bit 0 = signed; other bits 0
    7       1      reserved, 0
    8       4      header_bytes H: length of the msgpack header map
    12      4      payload_bytes L
    16      4      n_gaussians (GaussianPacket; 0 for other kinds)
    20      H      header: msgpack map, units in the field names (t_capture_ns, roi_min_m, ...)
    ...     0-7    zero padding so the payload starts at a multiple of 8
    A       L      payload: codec planes (see ``codecs``); empty for other kinds
    A+L     64     Ed25519 signature over bytes [0, A+L) when signed

Fields are never renumbered or reused; a change of layout bumps SCHEMA_VERSION. The count sits
in the fixed prefix so that a packet's size is an exact affine function of it.
"""

from __future__ import annotations

import functools
import math
import struct
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np
from cryptography.exceptions import InvalidSignature

from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.messages import (
    KIND_CODES,
    KIND_NAMES,
    Clock,
    Flush,
    GaussianPacket,
    LinkOutcome,
    Message,
    PacketHeader,
    PoseBeacon,
    Stats,
    check_agent_id,
    check_count,
)
from vogs_cp.protocol.names import BROKER_ID, CODECS, LAUNCHER_ID, MAX_GAUSSIANS, MAX_MESSAGE_BYTES
from vogs_cp.protocol.signing import SIGNATURE_BYTES, Signer, Verifier

if TYPE_CHECKING:
    from vogs_cp.protocol.codecs import CodecSpec
    from vogs_cp_core import Gaussians

# The payload codecs (protocol.codecs) and the Gaussians they make need torch; they load with the first
# packet encoded or decoded, so the broker, which routes packets by their headers, runs without torch.

MAGIC = b"VGCP"
SCHEMA_VERSION = 2
PREFIX = struct.Struct("<4sBBBBIII")
PREFIX_BYTES = PREFIX.size  # 20
FLAG_SIGNED = 0x01
MAX_HEADER_BYTES = 1 << 20
MAX_SEMANTIC_SCALE = 1e6  # semantics above 1 travel divided by their packet maximum (see semantic_scale)

_HEADER_KEYS = {
    Clock: ("frame", "t_sim_ns"),
    PoseBeacon: ("sender", "frame", "t_capture_ns", "pose_world", "roi_min_m", "roi_max_m", "allowance_bytes"),
    GaussianPacket: (
        "sender", "receiver", "frame", "seq", "t_capture_ns", "sender_pose_world",
        "roi_min_m", "roi_max_m", "codec", "codec_params", "semantic_scale",
    ),
    Flush: ("receiver", "frame", "t_flush_ns", "outcomes"),
    Stats: ("agent", "frame", "role", "counters"),
}  # fmt: skip
_KIND_CLASSES = {code: cls for cls, code in KIND_CODES.items()}


# Kinds only one identity of a run may publish (the others speak for the agent that signs them).
ROLE_SIGNERS = {Clock: LAUNCHER_ID, Flush: BROKER_ID}


def _align8(n: int) -> int:
    return (n + 7) & ~7


def _pose_bytes(pose: np.ndarray) -> bytes:
    return np.ascontiguousarray(pose, dtype="<f8").tobytes()


def _header_of(message: Message) -> dict[str, Any]:
    """The header map of a message (a GaussianPacket's codec fields are added by the caller)."""
    if isinstance(message, Clock):
        return {"frame": message.frame, "t_sim_ns": message.t_sim_ns}
    if isinstance(message, PoseBeacon):
        return {
            "sender": message.sender,
            "frame": message.frame,
            "t_capture_ns": message.t_capture_ns,
            "pose_world": _pose_bytes(message.pose),
            "roi_min_m": list(message.roi_min),
            "roi_max_m": list(message.roi_max),
            "allowance_bytes": dict(message.allowance_bytes),
        }
    if isinstance(message, GaussianPacket):
        return {
            "sender": message.sender,
            "receiver": message.receiver,
            "frame": message.frame,
            "seq": message.seq,
            "t_capture_ns": message.t_capture_ns,
            "sender_pose_world": _pose_bytes(message.sender_pose),
            "roi_min_m": list(message.roi_min),
            "roi_max_m": list(message.roi_max),
        }
    if isinstance(message, Flush):
        outcomes = [[o.sender, o.seq, o.bytes, o.status, o.reason, o.latency_ms] for o in message.outcomes]
        return {
            "receiver": message.receiver,
            "frame": message.frame,
            "t_flush_ns": message.t_flush_ns,
            "outcomes": outcomes,
        }
    if isinstance(message, Stats):
        return {
            "agent": message.agent,
            "frame": message.frame,
            "role": message.role,
            "counters": dict(message.counters),
        }
    raise ProtocolError(
        reason="kind", message=f"cannot encode {type(message).__name__}: not a protocol message"
    )


def _identity(message: Message) -> str | None:
    """The agent a message speaks for, which must be its signer (None: any registered signer)."""
    if isinstance(message, PoseBeacon | GaussianPacket):
        return message.sender
    if isinstance(message, Stats):
        return message.agent
    return None


def assemble(kind_code: int, header: dict, payload: list, n_gaussians: int, *, signed: bool) -> bytes:
    """Prefix, header, padding and payload (a list of byte buffers): everything a signature covers."""
    packed = msgpack.packb(header, use_bin_type=True)
    p_len = sum(memoryview(part).nbytes for part in payload)
    flags = FLAG_SIGNED if signed else 0
    prefix = PREFIX.pack(MAGIC, SCHEMA_VERSION, kind_code, flags, 0, len(packed), p_len, n_gaussians)
    pad = _align8(PREFIX_BYTES + len(packed)) - PREFIX_BYTES - len(packed)
    return b"".join((prefix, packed, b"\0" * pad, *payload))


def encode(message: Message, *, codec: str | CodecSpec = "f32", signer: Signer | None = None, **codec_options) -> bytes:
    """Message -> bytes on the wire. ``codec`` (a name with its options, or a run's ``CodecSpec``) applies to
    GaussianPackets only.

    compact options: top_k (1-13, default 2), rotation_bits (4-10, default 8), entropy (the range
    coder, default True), mean_bits (8-16, default: chosen per packet from the scales), sort. With a signer, the message is signed
    and carries the signer's id; a message that speaks for an agent must be signed by it.
    """
    header = _header_of(message)
    payload, n = [], 0
    if isinstance(message, GaussianPacket):
        from vogs_cp.protocol import codecs

        payload_codec, opts = codecs.resolve(codec, codec_options)
        n = len(message.gaussians)
        if n > MAX_GAUSSIANS:
            raise ProtocolError(
                reason="too_large",
                message=f"{n} Gaussians exceed the limit of {MAX_GAUSSIANS} per packet",
            )
        gaussians, scale = _to_wire_semantics(message.gaussians)
        params, payload = payload_codec.encode(gaussians, opts, message.roi_min, message.roi_max)
        header["codec"] = payload_codec.name
        header["codec_params"] = params
        header["semantic_scale"] = scale
    if signer is not None:
        identity = _identity(message)
        if identity is not None and identity != signer.agent_id:
            raise ProtocolError(
                reason="signer_mismatch",
                message=f"{type(message).__name__} of {identity!r} signed by {signer.agent_id!r}",
            )
        header["signer"] = signer.agent_id
    body = assemble(KIND_CODES[type(message)], header, payload, n, signed=signer is not None)
    if len(body) + SIGNATURE_BYTES > MAX_MESSAGE_BYTES:
        raise ProtocolError(
            reason="too_large", message=f"message of {len(body)} bytes exceeds {MAX_MESSAGE_BYTES}"
        )
    return body + signer.sign(body) if signer is not None else body


# ---------------------------------------------------------------------------------------------
# decoding


class _Frame:
    """The parsed envelope of a message; the payload is not touched."""

    __slots__ = ("buf", "kind", "cls", "signed", "header", "n", "payload_offset", "payload_bytes", "size")

    def __init__(self, data: Any) -> None:
        if not isinstance(data, bytes | bytearray | memoryview):
            raise ProtocolError(reason="type", message=f"a message is bytes, got {type(data).__name__}")
        buf = memoryview(data)
        if buf.ndim != 1 or buf.itemsize != 1 or not buf.c_contiguous:
            raise ProtocolError(reason="type", message="a message must be a contiguous byte buffer")
        size = buf.nbytes
        if size > MAX_MESSAGE_BYTES:
            raise ProtocolError(
                reason="too_large", message=f"message of {size} bytes exceeds {MAX_MESSAGE_BYTES}"
            )
        if size < PREFIX_BYTES:
            raise ProtocolError(
                reason="truncated",
                message=f"message of {size} bytes is shorter than the {PREFIX_BYTES}-byte prefix",
            )
        magic, version, kind, flags, reserved, h_len, p_len, n = PREFIX.unpack_from(buf, 0)
        if magic != MAGIC:
            raise ProtocolError(
                reason="bad_magic", message=f"message starts with {bytes(magic)!r}, not {MAGIC!r}"
            )
        if version != SCHEMA_VERSION:
            raise ProtocolError(
                reason="version", message=f"schema version {version}, this build reads {SCHEMA_VERSION}"
            )
        if kind not in _KIND_CLASSES:
            raise ProtocolError(reason="kind", message=f"unknown message kind {kind}")
        if flags & ~FLAG_SIGNED or reserved:
            raise ProtocolError(
                reason="flags", message=f"unknown flags {flags:#04x} or reserved byte {reserved}"
            )
        if h_len > MAX_HEADER_BYTES:
            raise ProtocolError(
                reason="too_large", message=f"header of {h_len} bytes exceeds {MAX_HEADER_BYTES}"
            )
        cls = _KIND_CLASSES[kind]
        if cls is not GaussianPacket and (n or p_len):
            raise ProtocolError(
                reason="length",
                message=f"a {cls.__name__} has no payload, prefix says {p_len} bytes, {n} Gaussians",
            )
        if n > MAX_GAUSSIANS:
            raise ProtocolError(
                reason="too_large",
                message=f"{n} Gaussians exceed the limit of {MAX_GAUSSIANS} per packet",
            )
        signed = bool(flags & FLAG_SIGNED)
        payload_offset = _align8(PREFIX_BYTES + h_len)
        expected = payload_offset + p_len + (SIGNATURE_BYTES if signed else 0)
        if size < expected:
            raise ProtocolError(
                reason="truncated", message=f"message of {size} bytes, its prefix announces {expected}"
            )
        if size > expected:
            raise ProtocolError(
                reason="length", message=f"message of {size} bytes, its prefix announces {expected}"
            )
        if any(buf[PREFIX_BYTES + h_len : payload_offset]):
            raise ProtocolError(reason="padding", message="header padding is not zero")
        try:
            header = msgpack.unpackb(buf[PREFIX_BYTES : PREFIX_BYTES + h_len], raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises many types on garbage; all mean one thing here
            raise ProtocolError(
                reason="header", message=f"header is not valid msgpack: {type(exc).__name__}: {exc}"
            ) from exc
        if not isinstance(header, dict):
            raise ProtocolError(reason="header", message=f"header must be a map, got {type(header).__name__}")
        keys = set(_HEADER_KEYS[cls]) | ({"signer"} if signed else set())
        if set(header) != keys:
            raise ProtocolError(
                reason="header",
                message=f"{cls.__name__} header has fields {sorted(map(str, header))}, expected {sorted(keys)}",
            )
        self.buf, self.kind, self.cls, self.signed, self.header = buf, kind, cls, signed, header
        self.n, self.payload_offset, self.payload_bytes, self.size = n, payload_offset, p_len, size

    @property
    def signed_end(self) -> int:
        return self.payload_offset + self.payload_bytes


def _to_wire_semantics(g: Gaussians) -> tuple[Gaussians, float]:
    """Semantics travel in [0, 1]; larger ones (a learned encoder's scaled class scores) are divided
    by their packet-wide maximum, sent as ``semantic_scale`` and multiplied back on decode."""
    if len(g) == 0:
        return g, 1.0
    peak = float(g.semantics.max())
    if not (peak > 1.0 and math.isfinite(peak)):
        return g, 1.0  # the codec's own checks report non-finite values
    if not peak <= MAX_SEMANTIC_SCALE:
        raise ProtocolError(reason="semantics", message=f"Gaussian semantics reach {peak}, beyond {MAX_SEMANTIC_SCALE}")
    return type(g)(g.means, g.scales, g.rotations, g.opacities, g.semantics / peak), peak


@functools.cache
def _empty() -> Gaussians:
    """The Gaussians of a packet shell whose header is checked first (made once)."""
    from vogs_cp_core import Gaussians

    return Gaussians.empty()


def _get(header: dict, name: str, types: type, what: str) -> Any:
    value = header[name]
    if not isinstance(value, types):
        raise ProtocolError(
            reason="field", message=f"header field {name} must be {what}, got {type(value).__name__}"
        )
    return value


def _pose(header: dict, name: str) -> np.ndarray:
    raw = _get(header, name, bytes, "128 bytes")
    if len(raw) != 128:
        raise ProtocolError(
            reason="field", message=f"header field {name} must be 128 bytes (4 x 4 float64), got {len(raw)}"
        )
    return np.frombuffer(raw, dtype="<f8").reshape(4, 4)


def _build(frame: _Frame) -> Message:
    """The message of a parsed envelope; a GaussianPacket's gaussians are decoded too."""
    h, cls = frame.header, frame.cls
    if cls is Clock:
        return Clock(h["frame"], h["t_sim_ns"])
    if cls is PoseBeacon:
        allowance = _get(h, "allowance_bytes", dict, "a map")
        return PoseBeacon(
            h["sender"],
            h["frame"],
            h["t_capture_ns"],
            _pose(h, "pose_world"),
            h["roi_min_m"],
            h["roi_max_m"],
            allowance,
        )
    if cls is Flush:
        outcomes = _get(h, "outcomes", list, "a list")
        for item in outcomes:
            if not isinstance(item, list) or len(item) != 6:
                raise ProtocolError(
                    reason="field",
                    message="every Flush outcome must be [sender, seq, bytes, status, reason, latency_ms]",
                )
        return Flush(
            h["receiver"], h["frame"], h["t_flush_ns"], tuple(LinkOutcome(*item) for item in outcomes)
        )
    if cls is Stats:
        return Stats(h["agent"], h["frame"], h["role"], _get(h, "counters", dict, "a map"))
    codec = _get(h, "codec", str, "a codec name")
    if codec not in CODECS:
        raise ProtocolError(reason="codec", message=f"codec {codec!r} is not one of {CODECS}")
    params = _get(h, "codec_params", dict, "a map")
    from vogs_cp.protocol import codecs
    from vogs_cp_core import Gaussians

    shell = GaussianPacket(
        h["sender"], h["receiver"], h["frame"], h["seq"], h["t_capture_ns"], _pose(h, "sender_pose_world"),
        h["roi_min_m"], h["roi_max_m"], _empty(),
    )  # fmt: skip
    gaussians = codecs.decode_payload(
        frame.buf, offset=frame.payload_offset, length=frame.payload_bytes, n=frame.n, codec=codec,
        params=params, roi_min=shell.roi_min, roi_max=shell.roi_max,
    )  # fmt: skip
    scale = _get(h, "semantic_scale", float, "a float")
    if not 1.0 <= scale <= MAX_SEMANTIC_SCALE:
        raise ProtocolError(reason="semantics", message=f"semantic_scale {scale} is outside [1, {MAX_SEMANTIC_SCALE}]")
    if scale != 1.0:
        gaussians = Gaussians(gaussians.means, gaussians.scales, gaussians.rotations, gaussians.opacities,
                              gaussians.semantics * scale)
    return GaussianPacket(
        *shell.header_fields()[:5], shell.sender_pose, shell.roi_min, shell.roi_max, gaussians
    )


def _stream(frame: _Frame) -> tuple[tuple, int, int | None]:
    """(replay stream, counter, capture time) of a message, read from its header."""
    h, name = frame.header, frame.cls.__name__
    if frame.cls is GaussianPacket:
        return (name, h["sender"], h["receiver"]), h["seq"], h["t_capture_ns"]
    if frame.cls is PoseBeacon:
        return (name, h["sender"], ""), h["frame"], h["t_capture_ns"]
    if frame.cls is Flush:
        return (name, "", h["receiver"]), h["frame"], h["t_flush_ns"]
    if frame.cls is Stats:
        return (name, h["agent"], h["role"]), h["frame"], None
    return (name, "", ""), h["frame"], h["t_sim_ns"]


def _verify(frame: _Frame, verifier: Verifier, now_ns: int | None) -> None:
    if not frame.signed:
        raise ProtocolError(
            reason="unsigned", message=f"{frame.cls.__name__} is not signed and signatures are required"
        )
    signer = check_agent_id("signer", frame.header["signer"])
    identity = frame.header.get("agent" if frame.cls is Stats else "sender")
    if frame.cls in (PoseBeacon, GaussianPacket, Stats) and identity != signer:
        raise ProtocolError(
            reason="signer_mismatch", message=f"{frame.cls.__name__} of {identity!r} signed by {signer!r}"
        )
    role = ROLE_SIGNERS.get(frame.cls)
    if role is not None and signer != role:
        raise ProtocolError(reason="wrong_role", message=f"a {frame.cls.__name__} is the {role}'s, signed by {signer!r}")
    stream, counter, t_ns = _stream(frame)
    for name, value in (("counter", counter), ("time", t_ns)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise ProtocolError(
                reason="field", message=f"header {name} {value!r} must be a non-negative integer"
            )
    end = frame.signed_end
    verifier.verify(
        signer_id=signer, signed=frame.buf[:end], signature=frame.buf[end : end + SIGNATURE_BYTES],
        stream=stream, counter=counter, t_ns=t_ns, now_ns=now_ns,
    )  # fmt: skip


def _guard(fn):
    """Only ProtocolError may leave decoding; anything else is a defect, reported as reason 'internal'."""

    def wrapped(data, **kwargs):
        try:
            with np.errstate(all="ignore"):  # overflow of hostile values is caught by the checks
                return fn(data, **kwargs)
        except ProtocolError:
            raise
        except Exception as exc:
            raise ProtocolError(
                reason="internal", message=f"decoder failed on this input: {type(exc).__name__}: {exc}"
            ) from exc

    wrapped.__name__, wrapped.__doc__, wrapped.__wrapped__ = fn.__name__, fn.__doc__, fn
    return wrapped


@_guard
def decode(
    data: bytes | bytearray | memoryview, *, verifier: Verifier | None = None, now_ns: int | None = None
) -> Message:
    """Bytes -> message, validated; raises ProtocolError (with a ``reason``) for any bad input.

    With a verifier the message must be signed by a registered key, not replayed and, given
    now_ns and the verifier's max_age_ns, not stale. Without one, signatures are not checked.
    Decoded f32 Gaussians are float32 tensors sharing memory with ``data``: treat them as read-only.
    """
    frame = _Frame(data)
    if verifier is not None:
        _verify(frame, verifier, now_ns)
    elif frame.signed:
        check_agent_id("signer", frame.header["signer"])
    return _build(frame)


@_guard
def verify_header(data: bytes | bytearray | memoryview, *, verifier: Verifier, now_ns: int | None = None) -> PacketHeader:
    """The routing fields of a message whose signature (and role, replay, age) ``verifier`` accepts, without
    decoding its payload: what the broker needs of a packet it forwards unchanged."""
    frame = _Frame(data)
    _verify(frame, verifier, now_ns)
    return _routing(frame)


@_guard
def peek_header(data: bytes | bytearray | memoryview) -> PacketHeader:
    """The routing fields of a message, without decoding its payload or checking its signature."""
    return _routing(_Frame(data))


# What the broker signs of each packet it delivers on rx: the sender's signature, which covers the packet whole,
# under a context of its own (a delivery seal is no message). Only the broker delivers, so a packet on rx without
# the broker's seal came from somewhere else (a client copying tx onto rx ahead of the channel model).
_SEAL_CONTEXT = b"vogs-cp delivery seal v1\0"


def _sender_signature(packet: bytes | bytearray | memoryview) -> bytes:
    frame = _Frame(packet)
    if not frame.signed:
        raise ProtocolError(reason="unsigned", message="an unsigned packet cannot be sealed")
    return bytes(frame.buf[frame.signed_end : frame.signed_end + SIGNATURE_BYTES])


def seal_delivery(packet: bytes | bytearray | memoryview, *, signer: Signer) -> bytes:
    """The broker's seal (64 bytes) of a signed packet it delivers: what the receiver checks with
    ``check_delivery_seal`` before it takes the packet as delivered by the channel model."""
    return signer.sign(_SEAL_CONTEXT + _sender_signature(packet))


@_guard
def check_delivery_seal(packet: bytes | bytearray | memoryview, *, seal: bytes | None, verifier: Verifier) -> None:
    """ProtocolError unless ``seal`` is the broker's seal of ``packet`` (reason ``unsealed``: none came;
    ``seal``: it does not match). The packet's own signature is checked apart, by ``decode``."""
    if not seal:
        raise ProtocolError(reason="unsealed", message="a packet on rx without the broker's delivery seal")
    key = verifier.registry.get(BROKER_ID)
    if key is None:
        raise ProtocolError(reason="unknown_signer", message="no public key for the broker in the key registry")
    try:
        key.verify(bytes(seal), _SEAL_CONTEXT + _sender_signature(packet))
    except InvalidSignature:
        raise ProtocolError(reason="seal", message="the delivery seal is not the broker's of this packet") from None


def _routing(frame: _Frame) -> PacketHeader:
    h, cls = frame.header, frame.cls
    sender = {PoseBeacon: "sender", GaussianPacket: "sender", Stats: "agent"}.get(cls)
    receiver = {GaussianPacket: "receiver", Flush: "receiver"}.get(cls)
    t_name = {PoseBeacon: "t_capture_ns", GaussianPacket: "t_capture_ns"}.get(cls)
    codec = h.get("codec")
    if cls is GaussianPacket and codec not in CODECS:
        raise ProtocolError(reason="codec", message=f"codec {codec!r} is not one of {CODECS}")
    return PacketHeader(
        kind=KIND_NAMES[frame.kind],
        sender=check_agent_id("sender", h[sender]) if sender else None,
        receiver=check_agent_id("receiver", h[receiver]) if receiver else None,
        frame=check_count("frame", h["frame"]),
        seq=check_count("seq", h["seq"]) if cls is GaussianPacket else None,
        t_capture_ns=check_count("t_capture_ns", h[t_name]) if t_name else None,
        n_gaussians=frame.n,
        codec=codec,
        signed=frame.signed,
        size_bytes=frame.size,
    )
