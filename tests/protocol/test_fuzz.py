"""Fuzzing decode and peek_header: for any input only ProtocolError escapes (and never as 'internal').

Cases: every truncation of valid messages, every single-bit flip of some, random bytes with and
without a valid prefix, and well-formed msgpack headers of the wrong shape: over 10,000 in all.
"""

from __future__ import annotations

import random
import struct
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from protocol_strategies import packet, random_gaussians

from vogs_cp.protocol import (
    SCHEMA_VERSION,
    Clock,
    Flush,
    KeyRegistry,
    LinkOutcome,
    PoseBeacon,
    ProtocolError,
    Signer,
    Stats,
    Verifier,
    decode,
    encode,
    generate_keypair,
    peek_header,
)

SIGNER = Signer("641", generate_keypair()[0])
REGISTRY = KeyRegistry({"641": SIGNER.public_key})
G = random_gaussians(4, seed=21)
VALID = {
    "compact_coded_signed": encode(packet(G), codec="compact", signer=SIGNER),
    "compact_coded": encode(packet(random_gaussians(40, seed=22)), codec="compact"),
    "compact_raw": encode(packet(G[:3]), codec="compact", entropy=False, top_k=3),
    "f32_signed": encode(packet(G[:2]), codec="f32", signer=SIGNER),
    "f16": encode(packet(G[:2]), codec="f16"),
    "beacon_signed": encode(
        PoseBeacon("641", 2, 5, np.eye(4), (-1, -1, -1), (1, 1, 1), {"650": 1000}), signer=SIGNER
    ),
    "flush": encode(Flush("650", 2, 9, (LinkOutcome("641", 1, 300, "lost", "loss", None),))),
    "stats": encode(Stats("641", 2, "sender", {"n": 3.0})),
    "clock": encode(Clock(2, 200)),
}


def only_protocol_errors(data: bytes, *, verify: bool = False) -> bool:
    """Peek and decode; True if decode accepted. Any exception but ProtocolError fails the test."""
    try:
        peek_header(data)
    except ProtocolError as exc:
        assert exc.reason != "internal", f"peek_header defect: {exc} ({exc.__cause__!r})"
    try:
        decode(data, verifier=Verifier(REGISTRY) if verify else None)
    except ProtocolError as exc:
        assert exc.reason != "internal", f"decode defect: {exc} ({exc.__cause__!r})"
        return False
    return True


# What each deterministic fuzzer checks, as generators: the fuzzers iterate over them, and
# test_the_fuzzing_tests_check_at_least_ten_thousand_cases counts them without running the fuzzers.
TRUNCATED = sorted(VALID)
SIGNED = ["compact_coded_signed", "beacon_signed", "f32_signed"]
UNSIGNED = ["compact_raw", "compact_coded", "f16", "flush", "stats"]
RANDOM_INPUTS = 2500  # random byte strings, and as many random bodies behind a valid prefix
FUZZ_SETTINGS = settings(max_examples=700, deadline=None, suppress_health_check=list(HealthCheck))


def truncations(name: str) -> Iterator[bytes]:
    data = VALID[name]
    return (data[:end] for end in range(len(data)))


def _flips(data: bytes, bits) -> Iterator[bytes]:
    for bit in bits:
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        yield bytes(flipped)


def every_bit_flip(name: str) -> Iterator[bytes]:
    return _flips(VALID[name], range(len(VALID[name]) * 8))


def some_bit_flips(name: str) -> Iterator[bytes]:
    n_bits = len(VALID[name]) * 8
    return _flips(VALID[name], random.Random(name).sample(range(n_bits), min(600, n_bits)))


def random_inputs() -> Iterator[bytes]:
    rng = np.random.default_rng(5)
    for i in range(RANDOM_INPUTS):
        yield rng.integers(0, 256, rng.integers(0, 400), dtype=np.uint8).tobytes()
        body = rng.integers(0, 256, rng.integers(0, 400), dtype=np.uint8).tobytes()
        kind, n = int(rng.integers(0, 7)), int(rng.integers(0, 5)) if i % 2 else 0
        prefix = struct.pack(
            "<4sBBBBIII", b"VGCP", SCHEMA_VERSION, kind, i % 2, 0, len(body) // 2, len(body) - len(body) // 2, n
        )
        yield prefix + body


@pytest.mark.parametrize("name", TRUNCATED)
def test_every_truncation_is_rejected(name):
    assert only_protocol_errors(VALID[name])
    for data in truncations(name):
        assert not only_protocol_errors(data)


@pytest.mark.parametrize("name", SIGNED)
def test_every_bit_flip_of_signed_messages_is_rejected_when_verifying(name):
    for data in every_bit_flip(name):
        assert not only_protocol_errors(data, verify=True)


@pytest.mark.parametrize("name", UNSIGNED)
def test_bit_flips_of_unsigned_messages_raise_only_protocol_errors(name):
    for data in some_bit_flips(name):
        only_protocol_errors(data)


def test_random_bytes_and_random_bodies_behind_a_valid_prefix():
    for data in random_inputs():
        only_protocol_errors(data)


def frame(kind: int, header: object, payload: bytes = b"", n: int = 0, flags: int = 0) -> bytes:
    packed = msgpack.packb(header, use_bin_type=True)
    pad = (-(20 + len(packed))) % 8
    return (
        struct.pack("<4sBBBBIII", b"VGCP", SCHEMA_VERSION, kind, flags, 0, len(packed), len(payload), n)
        + packed
        + b"\0" * pad
        + payload
    )


values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=140),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)  # fmt: skip


@FUZZ_SETTINGS
@given(st.integers(1, 5), values)
def test_wrong_shape_msgpack_headers(kind, header):
    only_protocol_errors(frame(kind, header))


def _header_of(data: bytes) -> dict:
    h_len = struct.unpack_from("<I", data, 8)[0]
    return msgpack.unpackb(data[20 : 20 + h_len], raw=False)


@FUZZ_SETTINGS
@given(st.sampled_from(["compact_raw", "compact_coded", "f16", "flush", "stats", "clock"]), st.data(), values)
def test_valid_headers_with_one_field_replaced(name, data, value):
    message = VALID[name]
    header = _header_of(message)
    field = data.draw(st.sampled_from(sorted(header)))
    inner = header[field]
    if isinstance(inner, dict) and inner and data.draw(st.booleans()):
        inner[data.draw(st.sampled_from(sorted(inner)))] = value  # one level down: codec params, counters
    else:
        header[field] = value
    kind, _, _, n = message[5], None, None, struct.unpack_from("<I", message, 16)[0]
    h_len, p_len = struct.unpack_from("<II", message, 8)
    start = 20 + h_len + (-(20 + h_len)) % 8
    only_protocol_errors(frame(kind, header, message[start : start + p_len], n=n))


def test_the_coded_sample_is_range_coded():
    assert _header_of(VALID["compact_coded"])["codec_params"]["entropy"] is True
    assert _header_of(VALID["compact_raw"])["codec_params"]["entropy"] is False


@pytest.mark.parametrize("name", ["compact_raw", "compact_coded"])
def test_payload_counts_are_bounded_before_allocation(name):
    header = _header_of(VALID[name])
    for n in (2**21 + 1, 2**31, 2**32 - 1):
        with pytest.raises(ProtocolError) as info:
            decode(frame(3, header, b"", n=n))
        assert info.value.reason == "too_large"
    with pytest.raises(ProtocolError) as info:
        decode(frame(3, header, b"\0" * 10, n=2**20))
    assert info.value.reason == "length"


def test_the_fuzzing_tests_check_at_least_ten_thousand_cases():
    """Counts the inputs the fuzzing tests above check: those of the generators they iterate over, and the
    examples FUZZ_SETTINGS asks of each of its two hypothesis tests. The same count whether they ran
    before this test, after it or not at all (it counted what they had run, and skipped when run alone)."""
    deterministic = (
        sum(1 + sum(1 for _ in truncations(name)) for name in TRUNCATED)
        + sum(sum(1 for _ in every_bit_flip(name)) for name in SIGNED)
        + sum(sum(1 for _ in some_bit_flips(name)) for name in UNSIGNED)
        + sum(1 for _ in random_inputs())
    )
    generated = 2 * FUZZ_SETTINGS.max_examples  # wrong-shape headers, valid headers with one field replaced
    assert deterministic + generated >= 10_000, (deterministic, generated)
