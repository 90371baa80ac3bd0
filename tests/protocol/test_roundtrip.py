"""Round trips of every message kind and codec, and the documented error bound of each compact field."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from protocol_strategies import (
    assert_same_header,
    beacons,
    clocks,
    flushes,
    packet,
    packets,
    random_gaussians,
    rotation_angle_deg,
    stats,
)

from vogs_cp.protocol import (
    CODECS,
    GaussianPacket,
    bytes_per_gaussian,
    compact_order,
    decode,
    encode,
    peek_header,
)

SETTINGS = settings(max_examples=60, deadline=None)


@SETTINGS
@given(st.one_of(clocks, beacons, flushes, stats))
def test_non_packet_kinds_round_trip_exactly(message):
    data = encode(message)
    assert decode(data) == message
    header = peek_header(data)
    assert header.kind == type(message).__name__
    assert header.n_gaussians == 0 and header.size_bytes == len(data)


@SETTINGS
@given(packets(), st.sampled_from(CODECS), st.booleans())
def test_packets_round_trip_within_codec_bounds(pkt, codec, zstd):
    options = {"zstd": zstd} if codec == "compact" else {}
    data = encode(pkt, codec=codec, **options)
    out = decode(data)
    assert isinstance(out, GaussianPacket)
    assert_same_header(out, pkt)
    assert len(out.gaussians) == len(pkt.gaussians)
    assert out.gaussians.dtype == torch.float32
    header = peek_header(data)
    assert (
        header.sender,
        header.receiver,
        header.frame,
        header.seq,
        header.t_capture_ns,
    ) == pkt.header_fields()[:5]
    assert header.n_gaussians == len(pkt.gaussians) and header.codec == codec
    if codec == "compact":
        check_compact_bounds(pkt, out, sorted_=zstd)
    else:
        rel = 0.0 if codec == "f32" else 2.0**-11
        for a, b in zip(pkt.gaussians.as_tuple(), out.gaussians.as_tuple()):
            assert torch.all((a - b).abs() <= rel * a.abs() + (0 if codec == "f32" else 1e-7))


def check_compact_bounds(
    pkt: GaussianPacket, out: GaussianPacket, *, sorted_: bool, top_k: int = 2, bits: int = 8
):
    """The error bounds stated in the codecs module docstring."""
    g = pkt.gaussians
    if len(g) == 0:
        return
    if sorted_:
        g = g[torch.from_numpy(compact_order(g.means, pkt.roi_min, pkt.roi_max))]
    d = out.gaussians
    extent = torch.tensor(pkt.roi_max, dtype=torch.float64) - torch.tensor(pkt.roi_min, dtype=torch.float64)
    mean_err = (d.means.double() - g.means.double()).abs()
    assert torch.all(mean_err <= extent.max() / 65535 / 2 + 1e-5 + 1e-6 * extent.max())  # one step on every axis
    log_s = g.scales.double().log()
    step = (log_s.max() - log_s.min()) / 255
    assert torch.all((d.scales.double().log() - log_s).abs() <= step / 2 + 1e-6)
    comp = math.sqrt(2) / (2**bits - 1) / 2
    bound = math.degrees(
        4 * math.asin(math.sqrt(3 * comp**2 + (2 * math.sqrt(0.75) * math.sqrt(3) * comp) ** 2) / 2)
    )
    assert torch.all(rotation_angle_deg(g.rotations, d.rotations) <= bound + 1e-3)
    assert torch.all(d.rotations[:, 0] >= 0)
    assert torch.all((d.opacities - g.opacities).abs() <= 1 / 510 + 1e-6)
    top = torch.topk(g.semantics, top_k, dim=1)
    kept = torch.gather(d.semantics, 1, top.indices)
    near_tie = (
        top.values[:, top_k - 1] - torch.topk(g.semantics, min(top_k + 1, 13), dim=1).values[:, -1]
    ) < 1 / 255
    ok = ((kept - top.values).abs() <= 1 / 510 + 1e-6).all(dim=1) | near_tie
    assert torch.all(ok)
    assert torch.all((d.semantics > 0).sum(dim=1) <= top_k)


def test_f32_payload_is_96_bytes_per_gaussian_and_decodes_zero_copy():
    g = random_gaussians(100, seed=1)
    small, large = encode(packet(g[:10])), encode(packet(g))
    assert len(large) - len(small) == 90 * 96 == 90 * bytes_per_gaussian("f32")
    out = decode(large)
    buf = np.frombuffer(large, dtype=np.uint8)
    start, end = buf.ctypes.data, buf.ctypes.data + len(large)
    for decoded, sent in zip(out.gaussians.as_tuple(), g.as_tuple(), strict=True):
        assert start <= decoded.data_ptr() < end  # shares the message buffer
        assert torch.equal(decoded, sent.float())  # f32 carries the float32 values exactly


def test_byte_sizes_of_codecs():
    assert bytes_per_gaussian("f32") == 96
    assert bytes_per_gaussian("f16") == 48
    assert (
        bytes_per_gaussian("compact") == 17
    )  # 6 means + 3 scales + 4 rotation + 1 opacity + 1 classes + 2 probs
    assert bytes_per_gaussian("compact", top_k=3, rotation_bits=10) == 6 + 3 + 4 + 1 + 2 + 3


@pytest.mark.parametrize("bits", [7, 10])
def test_compact_rotation_bound_on_many_random_rotations(bits):
    g = random_gaussians(20000, seed=2)
    p = packet(g)
    out = decode(encode(p, codec="compact", zstd=False, rotation_bits=bits))
    angle = rotation_angle_deg(g.rotations, out.gaussians.rotations)
    stated = {7: 2.3, 10: 0.28}[bits]
    assert angle.max() <= stated
    assert angle.max() >= stated / 20  # the bound is not vacuous


def test_compact_scale_bound_is_one_percent_over_paper_range():
    g = random_gaussians(5000, seed=3, scale_range=(0.01, 1.8))
    out = decode(encode(packet(g), codec="compact", zstd=False))
    rel = (out.gaussians.scales / g.scales - 1).abs()
    assert rel.max() <= math.exp(math.log(180) / 255 / 2) - 1 + 1e-6  # 1.02 %
    assert rel.max() <= 0.0103


def test_compact_sort_puts_gaussians_in_morton_order_and_keeps_the_set():
    g = random_gaussians(300, seed=4)
    p = packet(g)
    out = decode(encode(p, codec="compact", zstd=True)).gaussians
    order = torch.from_numpy(compact_order(g.means, p.roi_min, p.roi_max))
    assert sorted(order.tolist()) == list(range(300))
    assert torch.all((out.opacities - g.opacities[order]).abs() <= 1 / 510 + 1e-6)
    unsorted = decode(encode(p, codec="compact", zstd=False)).gaussians
    assert torch.all((unsorted.opacities - g.opacities).abs() <= 1 / 510 + 1e-6)  # input order kept


def test_compact_keeps_each_gaussians_argmax_class():
    g = random_gaussians(2000, seed=5, peaked=1.0)
    out = decode(encode(packet(g), codec="compact", zstd=False, top_k=1)).gaussians
    top2 = torch.topk(g.semantics, 2, dim=1).values
    clear = (top2[:, 0] - top2[:, 1]) > 1 / 255
    assert torch.equal(out.semantics.argmax(1)[clear], g.semantics.argmax(1)[clear])


@pytest.mark.parametrize("top_k", [1, 2, 3])
def test_compact_top_k_ties_and_negative_zero(top_k):
    """Ties go to the lower channel, -0.0 counts as 0, and a one-hot row keeps distinct classes."""
    g = random_gaussians(4, seed=2)
    sem = torch.zeros(4, 13)
    sem[0, 3] = 1.0  # one-hot, every other channel 0
    sem[1] = -0.0
    sem[1, 7] = 0.5  # one-hot among negative zeros
    sem[2, 9], sem[2, 4], sem[2, 11] = 0.25, 0.25, 0.25  # a three-way tie
    sem[3, 12], sem[3, 0], sem[3, 6] = 0.75, 0.5, 0.5
    g = type(g)(g.means, g.scales, g.rotations, g.opacities, sem)
    out = decode(encode(packet(g), codec="compact", zstd=False, sort=False, top_k=top_k)).gaussians.semantics
    assert out[0].argmax() == 3 and out[0, 3] == 1.0
    assert out[1].argmax() == 7 and abs(out[1, 7] - 0.5) <= 1 / 510 + 1e-6
    expect_tie = [4, 9, 11][:top_k]  # the lowest channels of the tie
    assert torch.nonzero(out[2]).flatten().tolist() == expect_tie
    assert out[3].argmax() == 12 and bool(out[3, 0] > 0) == (top_k >= 2) and bool(out[3, 6] > 0) == (top_k >= 3)
    assert torch.all((out > 0).sum(dim=1)[2:] == top_k)


def test_beacon_pose_is_float64_numpy_from_torch():
    from vogs_cp.protocol import PoseBeacon
    from vogs_cp_core import pose_to_matrix

    pose = pose_to_matrix([1.0, 2.0, 0.0, 0.0, 90.0, 0.0])
    beacon = PoseBeacon("1", 0, 0, pose, (-1, -1, -1), (1, 1, 1), {})
    assert isinstance(beacon.pose, np.ndarray) and beacon.pose.dtype == np.float64
    assert np.array_equal(decode(encode(beacon)).pose, pose.numpy())


def test_semantics_above_one_travel_scaled_and_come_back():
    import numpy as np
    import torch

    from vogs_cp import protocol
    from vogs_cp_core import Gaussians

    n = 50
    gen = torch.Generator().manual_seed(3)
    sem = torch.rand(n, 13, generator=gen) * 5.0  # a learned encoder's scaled class scores
    sem[torch.arange(n), torch.randint(0, 12, (n,), generator=gen)] += 20.0  # with a clear winner
    sem[:, 12] = 0
    g = Gaussians(torch.rand(n, 3, generator=gen) * 2 - 1, torch.full((n, 3), 0.3),
                  torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.rand(n, generator=gen), sem)
    packet = protocol.GaussianPacket("1", "2", 0, 0, 0, np.eye(4), (-20, -20, -3), (20, 20, 1), g)
    for codec, tol in (("f32", 1e-5), ("f16", 25.0 * 2**-10), ("compact", 25.0 / 255)):
        options = {"sort": False} if codec == "compact" else {}  # keep the input order
        data = protocol.encode(packet, codec=codec, **options)
        if codec != "compact":
            assert len(data) == protocol.packet_size(n, codec=codec, template=packet, signed=False)
        back = protocol.decode(data).gaussians.semantics
        top = sem.argmax(1)
        assert (back.argmax(1) == top).all()
        torch.testing.assert_close(back.gather(1, top[:, None]), sem.gather(1, top[:, None]), atol=tol, rtol=1e-5)
