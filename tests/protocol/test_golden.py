"""The committed golden packets: encoding the same messages gives the same bytes, and they decode."""

from __future__ import annotations

import pytest
import torch
from make_golden import GOLDEN, PRIVATE_KEY, gaussians, messages

from vogs_cp.protocol import SCHEMA_VERSION, GaussianPacket, KeyRegistry, Signer, Verifier, decode, encode

MESSAGES = messages()


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_encoding_matches_the_golden_bytes(name):
    message, options = MESSAGES[name]
    assert encode(message, **options) == (GOLDEN / f"{name}.bin").read_bytes(), (
        f"the wire format of {name} changed: bump SCHEMA_VERSION and rerun make_golden.py"
    )


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_golden_bytes_decode_to_the_message(name):
    message, options = MESSAGES[name]
    registry = KeyRegistry({"641": Signer("641", PRIVATE_KEY).public_key})
    verifier = Verifier(registry) if "signer" in options else None
    out = decode((GOLDEN / f"{name}.bin").read_bytes(), verifier=verifier)
    if not isinstance(message, GaussianPacket):
        assert out == message
        return
    assert out.header_fields() == message.header_fields()
    if options["codec"] in ("f32", "f16"):  # the golden values are exact in float16
        for a, b in zip(out.gaussians.as_tuple(), gaussians().as_tuple()):
            assert torch.equal(a, b)
    else:  # range-coded packets arrive in Morton order
        by_opacity = torch.argsort(out.gaussians.opacities, descending=True)
        assert torch.equal(out.gaussians.semantics.argmax(1)[by_opacity], torch.tensor([4, 7, 11]))
        assert torch.allclose(out.gaussians.opacities[by_opacity], torch.tensor([1.0, 128 / 255, 64 / 255]))


def test_golden_prefix_is_the_documented_layout():
    data = (GOLDEN / "packet_f32.bin").read_bytes()
    assert data[:4] == b"VGCP" and data[4] == SCHEMA_VERSION == 2 and data[5] == 3 and data[6] == 1 and data[7] == 0
    assert int.from_bytes(data[16:20], "little") == 3
    h_len = int.from_bytes(data[8:12], "little")
    payload_at = (20 + h_len + 7) // 8 * 8
    assert int.from_bytes(data[12:16], "little") == 3 * 96
    assert len(data) == payload_at + 3 * 96 + 64
