"""vogs_cp.protocol: the wire between vehicles. Bytes in, objects out; no Zenoh session here.

One versioned envelope (``envelope``), the message kinds (``messages``), payload codecs
(``codecs``, with ``compact`` and its ``rangecoder``), Ed25519 signatures and replay checks
(``signing``), exact sizes and budgeted selection (``budget``, with the receiver's view of the
``lacks`` policy in ``visibility``) and the registry of key expressions (``keys``).
"""

from vogs_cp.protocol.budget import POLICIES, packet_size, rank, select_for_budget
from vogs_cp.protocol.codecs import (
    CODECS,
    MAX_GAUSSIANS,
    bytes_per_gaussian,
    compact_field_bits,
    compact_order,
)
from vogs_cp.protocol.envelope import MAX_MESSAGE_BYTES, SCHEMA_VERSION, decode, encode, peek_header
from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.messages import (
    Clock,
    Flush,
    GaussianPacket,
    LinkOutcome,
    Message,
    PacketHeader,
    PoseBeacon,
    Stats,
)
from vogs_cp.protocol.signing import KeyRegistry, Signer, Verifier, generate_keypair
from vogs_cp.protocol.visibility import ReceiverView, camera_view

__all__ = [
    "CODECS",
    "MAX_GAUSSIANS",
    "MAX_MESSAGE_BYTES",
    "POLICIES",
    "SCHEMA_VERSION",
    "Clock",
    "Flush",
    "GaussianPacket",
    "KeyRegistry",
    "LinkOutcome",
    "Message",
    "PacketHeader",
    "PoseBeacon",
    "ProtocolError",
    "ReceiverView",
    "Signer",
    "Stats",
    "Verifier",
    "bytes_per_gaussian",
    "camera_view",
    "compact_field_bits",
    "compact_order",
    "decode",
    "encode",
    "generate_keypair",
    "packet_size",
    "peek_header",
    "rank",
    "select_for_budget",
]
