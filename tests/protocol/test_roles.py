"""Who may publish what: the clock is the launcher's, flushes are the broker's, everything else speaks for
the agent that signs it; verify_header checks a packet without decoding its payload; credentials and key
files are private from their first byte."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
from protocol_strategies import packet, random_gaussians

from vogs_cp.protocol import (
    BROKER_ID,
    LAUNCHER_ID,
    Clock,
    Flush,
    KeyRegistry,
    LinkOutcome,
    ProtocolError,
    Signer,
    Stats,
    Verifier,
    decode,
    encode,
    generate_keypair,
    verify_header,
)
from vogs_cp.protocol.credentials import new_credentials, pipe_with, read_credentials, write_credentials


@pytest.fixture()
def run():
    signers = {i: Signer(i, generate_keypair()[0]) for i in ("641", "650", LAUNCHER_ID, BROKER_ID)}
    return signers, KeyRegistry({i: s.public_key for i, s in signers.items()})


def reason(data: bytes, registry: KeyRegistry) -> str:
    with pytest.raises(ProtocolError) as info:
        decode(data, verifier=Verifier(registry))
    return info.value.reason


def test_the_clock_is_the_launchers_and_flushes_the_brokers(run):
    signers, registry = run
    tick, flush = Clock(4, 400_000_000), Flush("650", 4, 9, (LinkOutcome("641", 1, 300, "lost", "loss", None),))
    assert decode(encode(tick, signer=signers[LAUNCHER_ID]), verifier=Verifier(registry)) == tick
    assert decode(encode(flush, signer=signers[BROKER_ID]), verifier=Verifier(registry)) == flush
    for agent in ("641", BROKER_ID):
        assert reason(encode(tick, signer=signers[agent]), registry) == "wrong_role"
    for agent in ("641", LAUNCHER_ID):
        assert reason(encode(flush, signer=signers[agent]), registry) == "wrong_role"


def test_stats_and_packets_speak_only_for_their_signer(run):
    signers, registry = run
    with pytest.raises(ProtocolError, match="signed by"):
        encode(Stats("650", 1, "sender", {"n": 1.0}), signer=signers["641"])  # refused at the source too
    own = Stats(BROKER_ID, 1, "broker", {})
    assert decode(encode(own, signer=signers[BROKER_ID]), verifier=Verifier(registry)) == own
    posing = encode(Stats("641", 1, "sender", {}), signer=signers["641"])
    assert decode(posing, verifier=Verifier(registry)).agent == "641"
    stranger = Signer("641", generate_keypair()[0])  # the right name, another key
    assert reason(encode(packet(random_gaussians(3)), signer=stranger), registry) == "signature"


def test_verify_header_checks_a_packet_without_decoding_it(run):
    signers, registry = run
    data = encode(packet(random_gaussians(50, seed=2), frame=8, seq=3), signer=signers["641"])
    header = verify_header(data, verifier=Verifier(registry))
    assert (header.sender, header.receiver, header.frame, header.seq, header.n_gaussians) == ("641", "650", 8, 3, 50)
    forged = encode(packet(random_gaussians(50, seed=2), frame=8, seq=3), signer=Signer("641", generate_keypair()[0]))
    verifier = Verifier(registry)
    with pytest.raises(ProtocolError) as info:
        verify_header(forged, verifier=verifier)
    assert info.value.reason == "signature"
    verify_header(data, verifier=verifier)  # the forgery did not take the genuine packet's place
    with pytest.raises(ProtocolError) as info:
        verify_header(data, verifier=verifier)
    assert info.value.reason == "replay"


def test_key_and_credentials_files_are_private_from_the_start(tmp_path):
    old_umask = os.umask(0)  # a file created with the default mode would be world-readable now
    try:
        Signer("641", generate_keypair()[0]).save(tmp_path / "641.key")
        creds = new_credentials("641", zenoh_user="u", zenoh_password="p")
        write_credentials(tmp_path / "641.json", creds)
    finally:
        os.umask(old_umask)
    for name in ("641.key", "641.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o600
    assert read_credentials(path=tmp_path / "641.json") == creds
    assert read_credentials(fd=pipe_with(creds.to_json())) == creds
    assert "p" not in repr(creds) and creds.private_key_hex not in repr(creds)
    (tmp_path / "bad.json").write_text('{"schema": 1, "identity": "641"}')
    with pytest.raises(ProtocolError, match="bad.json: not vogs-cp credentials"):
        read_credentials(path=tmp_path / "bad.json")
    assert np.frombuffer(bytes.fromhex(creds.private_key_hex), dtype=np.uint8).size == 32
