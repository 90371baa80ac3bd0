"""Ed25519 signatures: forged, tampered, replayed, stale and unsigned messages are rejected with a reason."""

from __future__ import annotations

import numpy as np
import pytest
from protocol_strategies import packet, random_gaussians

from vogs_cp.protocol import (
    Clock,
    KeyRegistry,
    PoseBeacon,
    ProtocolError,
    Signer,
    Stats,
    Verifier,
    decode,
    encode,
    generate_keypair,
)


@pytest.fixture()
def keys():
    signers = {agent: Signer(agent, generate_keypair()[0]) for agent in ("641", "650", "launcher")}
    registry = KeyRegistry({agent: s.public_key for agent, s in signers.items()})
    return signers, registry


def reason_of(data, verifier, **kwargs) -> str:
    with pytest.raises(ProtocolError) as info:
        decode(data, verifier=verifier, **kwargs)
    return info.value.reason


@pytest.mark.parametrize("codec", ["f32", "f16", "compact"])
def test_signed_packet_verifies_and_tampering_anywhere_is_rejected(keys, codec):
    signers, registry = keys
    data = encode(packet(random_gaussians(20, seed=1)), codec=codec, signer=signers["641"])
    assert decode(data, verifier=Verifier(registry)).sender == "641"
    for position in (0, 9, 30, len(data) // 2, len(data) - 65, len(data) - 1):
        tampered = bytearray(data)
        tampered[position] ^= 0x10
        with pytest.raises(ProtocolError):
            decode(bytes(tampered), verifier=Verifier(registry))
    payload_flip = bytearray(data)
    payload_flip[len(data) - 70] ^= 0x01  # inside the payload: the envelope still parses
    assert reason_of(bytes(payload_flip), Verifier(registry)) == "signature"


def test_forged_signature_of_another_agent_is_rejected(keys):
    signers, registry = keys
    forger = Signer("641", generate_keypair()[0])  # claims to be 641 with its own key
    data = encode(packet(random_gaussians(5)), signer=forger)
    assert reason_of(data, Verifier(registry)) == "signature"
    impostor = encode(packet(random_gaussians(5)), signer=Signer("641", signers["650"].private_bytes()))
    assert reason_of(impostor, Verifier(registry)) == "signature"


def test_signer_must_be_the_sender_and_known(keys):
    signers, registry = keys
    with pytest.raises(ProtocolError) as info:
        encode(packet(random_gaussians(3), sender="641"), signer=signers["650"])
    assert info.value.reason == "signer_mismatch"
    stranger = Signer("999", generate_keypair()[0])
    data = encode(packet(random_gaussians(3), sender="999"), signer=stranger)
    assert reason_of(data, Verifier(registry)) == "unknown_signer"


def test_unsigned_message_rejected_only_when_verifying(keys):
    _, registry = keys
    data = encode(packet(random_gaussians(3)))
    assert reason_of(data, Verifier(registry)) == "unsigned"
    assert decode(data).seq == 7  # signatures off


def test_replayed_packet_and_old_sequence_are_rejected(keys):
    signers, registry = keys
    verifier = Verifier(registry, replay_window=4)
    g = random_gaussians(3)
    first = encode(packet(g, seq=10), signer=signers["641"])
    decode(first, verifier=verifier)
    assert reason_of(first, verifier) == "replay"
    decode(encode(packet(g, seq=9), signer=signers["641"]), verifier=verifier)  # late but new: accepted
    decode(encode(packet(g, seq=20), signer=signers["641"]), verifier=verifier)
    assert reason_of(encode(packet(g, seq=16), signer=signers["641"]), verifier) == "replay"  # 20 - 4
    decode(encode(packet(g, seq=17), signer=signers["641"]), verifier=verifier)
    # another receiver is another stream
    decode(encode(packet(g, seq=10, receiver="777"), signer=signers["641"]), verifier=verifier)


def test_stats_replay_is_per_role_and_beacons_per_frame(keys):
    signers, registry = keys
    verifier = Verifier(registry)
    decode(encode(Stats("641", 5, "sender", {}), signer=signers["641"]), verifier=verifier)
    decode(encode(Stats("641", 5, "ego", {}), signer=signers["641"]), verifier=verifier)
    assert reason_of(encode(Stats("641", 5, "ego", {"x": 1.0}), signer=signers["641"]), verifier) == "replay"
    beacon = PoseBeacon("650", 1, 100, np.eye(4), (-1, -1, -1), (1, 1, 1), {})
    decode(encode(beacon, signer=signers["650"]), verifier=verifier)
    assert reason_of(encode(beacon, signer=signers["650"]), verifier) == "replay"


def test_stale_and_future_capture_times_are_rejected(keys):
    signers, registry = keys
    verifier = Verifier(registry, max_age_ns=200_000_000)
    g = random_gaussians(2)
    data = encode(packet(g, seq=1, t_capture_ns=1_000_000_000), signer=signers["641"])
    assert reason_of(data, verifier, now_ns=1_300_000_000) == "stale"
    assert reason_of(data, verifier, now_ns=500_000_000) == "stale"
    assert decode(data, verifier=verifier, now_ns=1_150_000_000).seq == 1
    clock = encode(Clock(3, 1_000_000_000), signer=signers["launcher"])
    assert decode(clock, verifier=verifier, now_ns=1_000_000_000) == Clock(3, 1_000_000_000)


def test_key_registry_json_and_files_round_trip(tmp_path, keys):
    signers, registry = keys
    again = KeyRegistry.from_json(registry.to_json())
    assert again.agents() == ["641", "650", "launcher"]
    registry.save(tmp_path / "registry.json")
    loaded = KeyRegistry.load(tmp_path / "registry.json")
    signers["650"].save(tmp_path / "650.key")
    signer = Signer.load("650", tmp_path / "650.key")
    assert (tmp_path / "650.key").stat().st_mode & 0o077 == 0
    data = encode(Stats("650", 1, "sender", {"n": 2.0}), signer=signer)
    assert decode(data, verifier=Verifier(loaded)).counters == {"n": 2.0}
    with pytest.raises(ProtocolError) as info:
        KeyRegistry.from_json('{"schema": 1, "algorithm": "ed25519", "keys": {"a": "zz"}}')
    assert info.value.reason == "key_registry"
    with pytest.raises(ProtocolError) as info:
        KeyRegistry.load(tmp_path / "missing.json")
    assert info.value.reason == "key_registry"
