"""Validation of Gaussians and envelopes: each violation raises ProtocolError with its reason."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import torch
from protocol_strategies import packet, random_gaussians

from vogs_cp.protocol import GaussianPacket, PoseBeacon, ProtocolError, Stats, decode, encode, peek_header
from vogs_cp_core import Gaussians


def broken(field: str, index: tuple, value: float) -> Gaussians:
    g = random_gaussians(8, seed=31)
    tensors = {
        name: t.clone()
        for name, t in zip(("means", "scales", "rotations", "opacities", "semantics"), g.as_tuple())
    }
    tensors[field][index] = value
    return Gaussians(**tensors)


CASES = [
    ("means", (2, 0), float("nan"), "nonfinite"),
    ("means", (3, 1), 20.5, "roi"),
    ("scales", (1, 2), 0.0, "scale"),
    ("scales", (1, 2), 150.0, "scale"),
    ("rotations", (4, 0), 3.0, "rotation"),
    ("opacities", (5,), 1.5, "opacity"),
    ("semantics", (6, 3), -0.2, "semantics"),
    ("semantics", (6, 3), float("inf"), "nonfinite"),
]


@pytest.mark.parametrize(("field", "index", "value", "reason"), CASES)
@pytest.mark.parametrize("codec", ["f32", "f16", "compact"])
def test_encoder_refuses_what_receivers_would_reject(field, index, value, reason, codec):
    with pytest.raises(ProtocolError) as info:
        encode(packet(broken(field, index, value)), codec=codec)
    assert info.value.reason == reason


@pytest.mark.parametrize(("field", "index", "value", "reason"), CASES)
def test_decoder_rejects_bad_values_in_an_f32_payload(field, index, value, reason):
    good = random_gaussians(8, seed=31)
    data = bytearray(encode(packet(good)))
    bad = broken(field, index, value)
    planes = {"means": 0, "scales": 3, "rotations": 6, "opacities": 10, "semantics": 11}
    width = {"means": 3, "scales": 3, "rotations": 4, "opacities": 1, "semantics": 13}[field]
    flat = index[0] * width + (index[1] if len(index) > 1 else 0)
    payload_at = len(data) - 8 * 96
    offset = payload_at + 8 * planes[field] * 4 + flat * 4
    data[offset : offset + 4] = struct.pack("<f", getattr(bad, field).reshape(-1)[flat].item())
    with pytest.raises(ProtocolError) as info:
        decode(bytes(data))
    assert info.value.reason == reason
    assert peek_header(bytes(data)).n_gaussians == 8  # the header does not look at the payload


def test_envelope_errors_name_their_reason():
    data = encode(packet(random_gaussians(2)))
    cases = {
        "bad_magic": b"XXXX" + data[4:],
        "version": data[:4] + bytes([9]) + data[5:],
        "kind": data[:5] + bytes([77]) + data[6:],
        "flags": data[:6] + bytes([0x80]) + data[7:],
        "truncated": data[:-1],
        "length": data + b"\0",
    }
    for reason, bad in cases.items():
        with pytest.raises(ProtocolError) as info:
            decode(bad)
        assert info.value.reason == reason, bad[:8]
    with pytest.raises(ProtocolError) as info:
        decode("not bytes")
    assert info.value.reason == "type"
    with pytest.raises(ProtocolError, match="shorter than the 20-byte prefix"):
        peek_header(b"VGCP")


def test_message_fields_are_checked_at_construction():
    with pytest.raises(ProtocolError, match="PoseBeacon.pose must have shape"):
        PoseBeacon("1", 0, 0, np.eye(3), (0, 0, 0), (1, 1, 1), {})
    with pytest.raises(ProtocolError, match="not a rigid transform"):
        PoseBeacon("1", 0, 0, 2 * np.eye(4), (0, 0, 0), (1, 1, 1), {})
    with pytest.raises(ProtocolError, match="ROI .* is empty"):
        GaussianPacket("1", "2", 0, 0, 0, np.eye(4), (0, 0, 0), (1, 0, 1), random_gaussians(0))
    with pytest.raises(ProtocolError, match="must be an agent id"):
        Stats("a/b", 0, "ego", {})
    with pytest.raises(ProtocolError) as info:
        Stats("a", 0, "ego", {"iou": float("nan")})
    assert info.value.reason == "nonfinite"
    with pytest.raises(ProtocolError, match="unknown compact codec options"):
        encode(packet(random_gaussians(1)), codec="compact", k=3)
    with pytest.raises(ProtocolError) as info:
        encode(packet(random_gaussians(1)), codec="f8")
    assert info.value.reason == "codec"


def test_torch_and_numpy_poses_are_stored_as_float64():
    g = random_gaussians(1)
    p = GaussianPacket(
        "1", "2", 0, 0, 0, torch.eye(4, dtype=torch.float32), (-20, -20, -2.3), (20, 20, 0.9), g
    )
    assert p.sender_pose.dtype == np.float64 and not p.sender_pose.flags.writeable
