"""Typed view of vogs_cp.protocol's lazy exports (``_EXPORTS`` in its __init__.py): what IDEs and static
readers see. tests/test_facades.py holds it equal to ``_EXPORTS``."""

from vogs_cp.protocol.budget import Selection as Selection
from vogs_cp.protocol.budget import packet_size as packet_size
from vogs_cp.protocol.budget import rank as rank
from vogs_cp.protocol.budget import select_for_budget as select_for_budget
from vogs_cp.protocol.codec_spec import CodecSpec as CodecSpec
from vogs_cp.protocol.codecs import MAX_GAUSSIANS as MAX_GAUSSIANS
from vogs_cp.protocol.codecs import bytes_per_gaussian as bytes_per_gaussian
from vogs_cp.protocol.codecs import compact_field_bits as compact_field_bits
from vogs_cp.protocol.codecs import compact_order as compact_order
from vogs_cp.protocol.credentials import Credentials as Credentials
from vogs_cp.protocol.credentials import read_credentials as read_credentials
from vogs_cp.protocol.envelope import MAX_MESSAGE_BYTES as MAX_MESSAGE_BYTES
from vogs_cp.protocol.envelope import SCHEMA_VERSION as SCHEMA_VERSION
from vogs_cp.protocol.envelope import decode as decode
from vogs_cp.protocol.envelope import encode as encode
from vogs_cp.protocol.envelope import peek_header as peek_header
from vogs_cp.protocol.envelope import verify_header as verify_header
from vogs_cp.protocol.errors import ProtocolError as ProtocolError
from vogs_cp.protocol.messages import Clock as Clock
from vogs_cp.protocol.messages import Flush as Flush
from vogs_cp.protocol.messages import GaussianPacket as GaussianPacket
from vogs_cp.protocol.messages import LinkOutcome as LinkOutcome
from vogs_cp.protocol.messages import Message as Message
from vogs_cp.protocol.messages import PacketHeader as PacketHeader
from vogs_cp.protocol.messages import PoseBeacon as PoseBeacon
from vogs_cp.protocol.messages import Stats as Stats
from vogs_cp.protocol.names import BROKER_ID as BROKER_ID
from vogs_cp.protocol.names import CODECS as CODECS
from vogs_cp.protocol.names import DEFAULT_POLICY as DEFAULT_POLICY
from vogs_cp.protocol.names import LAUNCHER_ID as LAUNCHER_ID
from vogs_cp.protocol.names import POLICIES as POLICIES
from vogs_cp.protocol.names import PRECISIONS as PRECISIONS
from vogs_cp.protocol.names import RESERVED_IDS as RESERVED_IDS
from vogs_cp.protocol.names import VIEW_POLICIES as VIEW_POLICIES
from vogs_cp.protocol.signing import KeyRegistry as KeyRegistry
from vogs_cp.protocol.signing import Signer as Signer
from vogs_cp.protocol.signing import Verifier as Verifier
from vogs_cp.protocol.signing import generate_keypair as generate_keypair
from vogs_cp.protocol.visibility import ReceiverView as ReceiverView
from vogs_cp.protocol.visibility import camera_view as camera_view

__all__ = [
    "BROKER_ID", "CODECS", "Clock", "CodecSpec", "Credentials", "DEFAULT_POLICY", "Flush", "GaussianPacket",
    "KeyRegistry", "LAUNCHER_ID", "LinkOutcome", "MAX_GAUSSIANS", "MAX_MESSAGE_BYTES", "Message", "POLICIES",
    "PRECISIONS", "PacketHeader", "PoseBeacon", "ProtocolError", "RESERVED_IDS", "ReceiverView", "SCHEMA_VERSION",
    "Selection", "Signer", "Stats", "VIEW_POLICIES", "Verifier", "bytes_per_gaussian", "camera_view",
    "compact_field_bits", "compact_order", "decode", "encode", "generate_keypair", "packet_size", "peek_header",
    "rank", "read_credentials", "select_for_budget", "verify_header",
]
