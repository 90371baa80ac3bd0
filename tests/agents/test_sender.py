"""The sender's packaging: cull to the receiver's ROI, select to its allowance, encode with the run's codec."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import torch

from vogs_cp import protocol
from vogs_cp.agents.runtime.sender import Sender
from vogs_cp_core import Gaussians, VoxelGrid


def _gaussians(n: int) -> Gaussians:
    gen = torch.Generator().manual_seed(0)
    rotations = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=1)
    return Gaussians(means=(torch.rand(n, 3, generator=gen) - 0.5) * torch.tensor([60.0, 60.0, 2.0]),
                     scales=0.05 + torch.rand(n, 3, generator=gen), rotations=rotations,
                     opacities=torch.rand(n, generator=gen), semantics=torch.rand(n, 13, generator=gen) * 5)


def _package(precision: str, allowance: int | None):
    grid = VoxelGrid()
    sender = Sender("941", grid, protocol.CodecSpec("compact", precision), "confidence", 0, 70.0, (0.0, 0.0))
    receiver = protocol.PoseBeacon("493", 3, 300_000_000, np.eye(4), grid.range_min, grid.range_max,
                                   {} if allowance is None else {"941": allowance})
    out = sender.package(3, torch.eye(4, dtype=torch.float64), _gaussians(3000), receiver)
    return out, protocol.decode(out.data)


def test_coarse_precision_spends_fewer_bytes_and_fits_more_gaussians_in_an_allowance():
    full, full_packet = _package("full", None)
    coarse, coarse_packet = _package("coarse", None)
    assert full.record.n_gaussians == coarse.record.n_gaussians == full.record.n_gaussians_in_roi
    assert coarse.record.bytes < 0.9 * full.record.bytes
    step = (max(np.subtract(VoxelGrid().range_max, VoxelGrid().range_min))) / (2**9 - 1)
    # both decode in the Morton order of their own codes: match each coarse mean to the nearest full one
    error = torch.cdist(coarse_packet.gaussians.means, full_packet.gaussians.means).min(dim=1).values.max()
    assert error <= step  # 9-bit means: within one step of the full decode
    budget = full.record.bytes // 4
    full_cut, _ = _package("full", budget)
    coarse_cut, _ = _package("coarse", budget)
    assert full_cut.record.bytes <= budget and coarse_cut.record.bytes <= budget
    assert coarse_cut.record.n_gaussians > 1.1 * full_cut.record.n_gaussians


def _header(data: bytes) -> dict:
    """The msgpack header of an encoded message (protocol/envelope.py's layout)."""
    (length,) = struct.unpack_from("<I", data, 8)
    return msgpack.unpackb(data[20 : 20 + length])


def test_the_warm_up_encodes_signs_and_decodes_with_every_codec_and_precision(monkeypatch):
    private, public = protocol.generate_keypair()
    signer = protocol.Signer("941", private)
    registry = protocol.KeyRegistry({"941": public})
    encode, decode = protocol.encode, protocol.decode
    wire, read = [], []  # what the warm-up put on the wire, and what it decoded from it
    monkeypatch.setattr(protocol, "encode", lambda *a, **kw: wire.append(encode(*a, **kw)) or wire[-1])
    monkeypatch.setattr(protocol, "decode", lambda *a, **kw: read.append(decode(*a, **kw)) or read[-1])
    for codec in protocol.CODECS:
        for precision in protocol.PRECISIONS if codec == "compact" else ("full",):
            for key in (signer, None):
                wire.clear()
                read.clear()
                Sender("941", VoxelGrid(), protocol.CodecSpec(codec, precision), "confidence", 0, 70.0, (0.0, 0.0),
                       key).warm_up()
                (data,), (packet,) = wire, read  # one packet encoded, and decoded
                header = protocol.peek_header(data)
                assert (header.kind, header.codec, header.signed) == ("GaussianPacket", codec, key is not None)
                assert isinstance(packet, protocol.GaussianPacket)
                assert len(packet.gaussians) == header.n_gaussians > 0
                params = _header(data).get("codec_params", {})
                preset = protocol.PRECISIONS[precision]
                assert {k: params[k] for k in preset} == preset  # encoded at the run's precision
                if key is not None:  # signed with the sender's key: the run's verifier accepts it
                    verified = decode(data, verifier=protocol.Verifier(registry))
                    assert torch.equal(verified.gaussians.means, packet.gaussians.means)
