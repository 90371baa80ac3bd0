"""Ed25519 signatures per agent, the run's key registry, and replay / age checks.

A signed message carries its signer's id in the envelope header and 64 signature bytes over
everything before them (envelope prefix, header and payload), so no field can be changed
without the signature failing.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.messages import check_agent_id

SIGNATURE_BYTES = 64
_RAW = serialization.Encoding.Raw


def generate_keypair() -> tuple[Ed25519PrivateKey, Ed25519PublicKey]:
    private = Ed25519PrivateKey.generate()
    return private, private.public_key()


def _public_raw(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(_RAW, serialization.PublicFormat.Raw)


class Signer:
    """Signs messages as ``agent_id``; private_key: an Ed25519PrivateKey or its 32 raw bytes."""

    def __init__(self, agent_id: str, private_key: Ed25519PrivateKey | bytes) -> None:
        self.agent_id = check_agent_id("signer id", agent_id)
        if isinstance(private_key, bytes | bytearray):
            if len(private_key) != 32:
                raise ValueError(f"an Ed25519 private key has 32 bytes, got {len(private_key)}")
            private_key = Ed25519PrivateKey.from_private_bytes(bytes(private_key))
        if not isinstance(private_key, Ed25519PrivateKey):
            raise TypeError(
                f"private_key must be an Ed25519PrivateKey or 32 bytes, got {type(private_key).__name__}"
            )
        self._key = private_key

    @property
    def public_key(self) -> Ed25519PublicKey:
        return self._key.public_key()

    def private_bytes(self) -> bytes:
        """The 32 raw private-key bytes (to hand a key to an agent process)."""
        return self._key.private_bytes(_RAW, serialization.PrivateFormat.Raw, serialization.NoEncryption())

    def sign(self, data: bytes) -> bytes:
        return self._key.sign(data)

    def save(self, path: str | Path) -> None:
        """Write the private key as hex, readable by the owner only from its first byte (never world-readable)."""
        write_private(Path(path), self.private_bytes().hex() + "\n")

    @staticmethod
    def load(agent_id: str, path: str | Path) -> Signer:
        try:
            raw = bytes.fromhex(Path(path).read_text().strip())
            return Signer(agent_id, raw)
        except (OSError, ValueError) as exc:
            raise ProtocolError(
                reason="key_file", message=f"cannot load the private key of {agent_id!r} from {path}: {exc}"
            ) from exc


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to a file created 0600 (an existing one is made 0600 before anything is written)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode())
    finally:
        os.close(fd)


class KeyRegistry:
    """The public key of every agent of a run: agent id -> Ed25519PublicKey."""

    def __init__(self, keys: dict[str, Ed25519PublicKey | bytes] | None = None) -> None:
        self._keys: dict[str, Ed25519PublicKey] = {}
        for agent, key in (keys or {}).items():
            self.add(agent, key)

    def add(self, agent_id: str, public_key: Ed25519PublicKey | bytes) -> None:
        check_agent_id("agent id", agent_id)
        if isinstance(public_key, bytes | bytearray):
            public_key = Ed25519PublicKey.from_public_bytes(bytes(public_key))
        if not isinstance(public_key, Ed25519PublicKey):
            raise TypeError(f"public key of {agent_id!r} must be an Ed25519PublicKey or 32 bytes")
        self._keys[agent_id] = public_key

    def get(self, agent_id: str) -> Ed25519PublicKey | None:
        return self._keys.get(agent_id)

    def __contains__(self, agent_id: object) -> bool:
        return agent_id in self._keys

    def __len__(self) -> int:
        return len(self._keys)

    def agents(self) -> list[str]:
        return sorted(self._keys)

    def to_json(self) -> str:
        keys = {agent: _public_raw(key).hex() for agent, key in sorted(self._keys.items())}
        return json.dumps({"schema": 1, "algorithm": "ed25519", "keys": keys}, indent=1)

    @staticmethod
    def from_json(text: str) -> KeyRegistry:
        try:
            doc = json.loads(text)
            if (
                doc.get("schema") != 1
                or doc.get("algorithm") != "ed25519"
                or not isinstance(doc.get("keys"), dict)
            ):
                raise ValueError("expected {'schema': 1, 'algorithm': 'ed25519', 'keys': {agent: hex}}")
            return KeyRegistry({agent: bytes.fromhex(value) for agent, value in doc["keys"].items()})
        except (ValueError, TypeError, AttributeError) as exc:
            raise ProtocolError(
                reason="key_registry", message=f"key registry JSON is not valid: {exc}"
            ) from exc

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")

    @staticmethod
    def load(path: str | Path) -> KeyRegistry:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ProtocolError(
                reason="key_registry", message=f"cannot read key registry {path}: {exc}"
            ) from exc
        return KeyRegistry.from_json(text)


class Verifier:
    """Checks signatures against a KeyRegistry, and rejects replays and stale messages.

    Replay state is kept per stream (kind, signer, discriminator: the receiver of a packet or a
    flush, the role of a stats message) over a counter (seq for packets, frame otherwise): a
    counter seen before, or older than the newest by ``replay_window`` or more, is a replay.
    With ``max_age_ns`` and a ``now_ns`` at verification, a message captured more than
    max_age_ns before or after now is stale. Thread-safe.
    """

    def __init__(
        self, registry: KeyRegistry, *, replay_window: int = 1024, max_age_ns: int | None = None
    ) -> None:
        if replay_window < 1:
            raise ValueError(f"replay_window must be >= 1, got {replay_window}")
        self.registry = registry
        self.replay_window = replay_window
        self.max_age_ns = max_age_ns
        self._newest: dict[tuple, int] = {}
        self._seen: dict[tuple, set[int]] = {}
        self._lock = threading.Lock()

    def verify(
        self,
        *,
        signer_id: str,
        signed: bytes | memoryview,
        signature: bytes | memoryview,
        stream: tuple,
        counter: int,
        t_ns: int | None,
        now_ns: int | None,
    ) -> None:
        key = self.registry.get(signer_id)
        if key is None:
            raise ProtocolError(
                reason="unknown_signer", message=f"no public key for signer {signer_id!r} in the key registry"
            )
        try:
            key.verify(bytes(signature), bytes(signed))
        except InvalidSignature as exc:
            raise ProtocolError(
                reason="signature", message=f"signature of {signer_id!r} does not match the message"
            ) from exc
        if (
            self.max_age_ns is not None
            and now_ns is not None
            and t_ns is not None
            and abs(now_ns - t_ns) > self.max_age_ns
        ):
            raise ProtocolError(
                reason="stale",
                message=f"message of {signer_id!r} at t={t_ns} ns is {now_ns - t_ns} ns from now",
            )
        with self._lock:
            newest = self._newest.get(stream)
            seen = self._seen.setdefault(stream, set())
            if newest is not None and (counter <= newest - self.replay_window or counter in seen):
                raise ProtocolError(
                    reason="replay",
                    message=f"{stream[0]} {counter} of {signer_id!r} was seen before or is too old",
                )
            seen.add(counter)
            if newest is None or counter > newest:
                self._newest[stream] = counter
                floor = counter - self.replay_window
                if len(seen) > 2 * self.replay_window:
                    self._seen[stream] = {c for c in seen if c > floor}
