"""vogs_cp.protocol: the wire between vehicles. Bytes in, objects out; no Zenoh session here.

One versioned envelope (``envelope``), the message kinds (``messages``), payload codecs
(``codecs``, with ``compact`` and its ``rangecoder``), Ed25519 signatures and replay checks
(``signing``), exact sizes and budgeted selection (``budget``, with the receiver's view of the
``lacks``, ``lacks-rare`` and ``lacks-rare-size`` policies in ``visibility``) and the registry of key expressions (``keys``).

Names are imported on first use (``vogs_cp.lazy``): `import vogs_cp.protocol` alone loads no torch.
"""

from vogs_cp.lazy import lazy_exports

_EXPORTS = {
    "POLICIES": "vogs_cp.protocol.names",
    "VIEW_POLICIES": "vogs_cp.protocol.names",
    "DEFAULT_POLICY": "vogs_cp.protocol.names",
    "PRECISIONS": "vogs_cp.protocol.names",
    "packet_size": "vogs_cp.protocol.budget",
    "rank": "vogs_cp.protocol.budget",
    "select_for_budget": "vogs_cp.protocol.budget",
    "Selection": "vogs_cp.protocol.budget",
    "CodecSpec": "vogs_cp.protocol.codec_spec",
    "CODECS": "vogs_cp.protocol.names",
    "MAX_GAUSSIANS": "vogs_cp.protocol.codecs",
    "bytes_per_gaussian": "vogs_cp.protocol.codecs",
    "compact_order": "vogs_cp.protocol.codecs",
    "compact_field_bits": "vogs_cp.protocol.codecs",
    "ReceiverView": "vogs_cp.protocol.visibility",
    "camera_view": "vogs_cp.protocol.visibility",
    "MAX_MESSAGE_BYTES": "vogs_cp.protocol.envelope",
    "SCHEMA_VERSION": "vogs_cp.protocol.envelope",
    "decode": "vogs_cp.protocol.envelope",
    "encode": "vogs_cp.protocol.envelope",
    "peek_header": "vogs_cp.protocol.envelope",
    "ProtocolError": "vogs_cp.protocol.errors",
    "Clock": "vogs_cp.protocol.messages",
    "Flush": "vogs_cp.protocol.messages",
    "GaussianPacket": "vogs_cp.protocol.messages",
    "LinkOutcome": "vogs_cp.protocol.messages",
    "Message": "vogs_cp.protocol.messages",
    "PacketHeader": "vogs_cp.protocol.messages",
    "PoseBeacon": "vogs_cp.protocol.messages",
    "Stats": "vogs_cp.protocol.messages",
    "KeyRegistry": "vogs_cp.protocol.signing",
    "Credentials": "vogs_cp.protocol.credentials",
    "BROKER_ID": "vogs_cp.protocol.names",
    "LAUNCHER_ID": "vogs_cp.protocol.names",
    "RESERVED_IDS": "vogs_cp.protocol.names",
    "read_credentials": "vogs_cp.protocol.credentials",
    "verify_header": "vogs_cp.protocol.envelope",
    "Signer": "vogs_cp.protocol.signing",
    "Verifier": "vogs_cp.protocol.signing",
    "generate_keypair": "vogs_cp.protocol.signing",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
