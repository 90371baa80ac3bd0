"""Round trips of every message kind and codec, and the documented error bound of each compact field."""

from __future__ import annotations

import math
from dataclasses import replace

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
    header_map,
    packet,
    packets,
    random_gaussians,
    rotation_angle_deg,
    stats,
)

from vogs_cp.protocol import (
    CODECS,
    GaussianPacket,
    ProtocolError,
    bytes_per_gaussian,
    compact,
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
@given(packets(), st.sampled_from(CODECS), st.booleans(), st.sampled_from([1, 2, 3, 13]))
def test_packets_round_trip_within_codec_bounds(pkt, codec, entropy, top_k):
    options = {"entropy": entropy, "top_k": top_k} if codec == "compact" else {}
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
        params = header_map(data)["codec_params"]
        assert params["sorted"] is entropy  # sort follows entropy by default
        check_compact_bounds(pkt, out, sorted_=entropy, top_k=top_k, mean_bits=params["mean_bits"])
    else:
        rel = 0.0 if codec == "f32" else 2.0**-11
        for a, b in zip(pkt.gaussians.as_tuple(), out.gaussians.as_tuple()):
            assert torch.all((a - b).abs() <= rel * a.abs() + (0 if codec == "f32" else 1e-7))


def check_compact_bounds(
    pkt: GaussianPacket, out: GaussianPacket, *, sorted_: bool, top_k: int = 2, bits: int = 8, mean_bits: int = 16
):
    """The error bounds stated in the compact module docstring."""
    g = pkt.gaussians
    if len(g) == 0:
        return
    if sorted_:
        g = g[torch.from_numpy(compact_order(g, pkt.roi_min, pkt.roi_max, mean_bits=mean_bits))]
    d = out.gaussians
    extent = torch.tensor(pkt.roi_max, dtype=torch.float64) - torch.tensor(pkt.roi_min, dtype=torch.float64)
    mean_err = (d.means.double() - g.means.double()).abs()
    step = extent.max() / (2**mean_bits - 1)
    assert torch.all(mean_err <= step / 2 + 1e-5 + 1e-6 * extent.max())  # one step on every axis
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
    check_semantic_bounds(g.semantics, d.semantics, top_k)


def check_semantic_bounds(sent: torch.Tensor, got: torch.Tensor, k: int) -> None:
    """sent, got [P, 13]: p1 within 1/510, each next top value within p_(t-1) / 30 plus the error
    before it, the other channels that are non-zero somewhere all at one floor value within the
    same bound of their mean, the channels zero everywhere at 0, and the values strictly descending."""
    sent, got = sent.double(), got.double()
    n_ch = sent.shape[1]
    vals, idx = torch.topk(sent, min(k + 1, n_ch), dim=1)
    clear = torch.ones(len(sent), dtype=torch.bool)
    if k < n_ch:  # torch.topk may order exact ties differently from the codec
        clear = vals[:, k - 1] > vals[:, k]
    vals, idx = vals[clear, :k], idx[clear, :k]
    sent, got = sent[clear], got[clear]
    dec = torch.gather(got, 1, idx)
    bound = torch.full((len(sent),), 1 / 510 + 1e-6, dtype=torch.float64)
    assert torch.all((dec[:, 0] - vals[:, 0]).abs() <= bound)
    for t in range(1, k):
        bound = bound + dec[:, t - 1] / 30 + 1e-6
        assert torch.all((dec[:, t] - vals[:, t]).abs() <= bound)
        assert torch.all((dec[:, t] < dec[:, t - 1]) | (dec[:, t - 1] == 0))
    active = sent.max(dim=0).values > 0  # over the whole packet
    dropped = active.expand_as(sent).clone()
    dropped.scatter_(1, idx, False)
    if dropped.any():
        count = dropped.sum(dim=1)
        has = count > 0
        floor = (sent * dropped).sum(dim=1)[has] / count[has]
        values = torch.where(dropped, got, torch.nan)[has]
        first = values.nanmean(dim=1)
        assert torch.all((values.nan_to_num(0) == first[:, None] * dropped[has]) | ~dropped[has])  # one value
        assert torch.all((first - floor).abs() <= bound[has] + dec[has, -1] / 30 + 1e-6)
        assert torch.all((first < dec[has, -1]) | (dec[has, -1] == 0))
    inactive = ~active
    assert torch.all(got[:, inactive] == 0)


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
    # 6 means + 3 scales + 4 rotation + 1 opacity + 1 classes + 2 values + 1 floor
    assert bytes_per_gaussian("compact") == 18
    assert bytes_per_gaussian("compact", top_k=3, rotation_bits=10) == 6 + 3 + 4 + 1 + 2 + 3 + 1


@pytest.mark.parametrize("bits", [7, 10])
def test_compact_rotation_bound_on_many_random_rotations(bits):
    g = random_gaussians(20000, seed=2)
    p = packet(g)
    out = decode(encode(p, codec="compact", entropy=False, rotation_bits=bits))
    angle = rotation_angle_deg(g.rotations, out.gaussians.rotations)
    stated = {7: 2.3, 10: 0.28}[bits]
    assert angle.max() <= stated
    assert angle.max() >= stated / 20  # the bound is not vacuous


@pytest.mark.parametrize("bits", range(4, 11))
def test_compact_decodes_every_rotation_it_encodes_at_every_width(bits):
    # the worst case of the three-smallest code: all four components near 1/2, rounded upwards
    g = random_gaussians(4000, seed=5)
    near_half = torch.full((2000, 4), 0.5) + 0.02 * torch.randn(2000, 4, generator=torch.Generator().manual_seed(6))
    g = replace(g, rotations=torch.cat([g.rotations[:2000], near_half / near_half.norm(dim=1, keepdim=True)]))
    for entropy in (False, True):
        out = decode(encode(packet(g), codec="compact", entropy=entropy, sort=False, rotation_bits=bits)).gaussians
        assert torch.allclose(out.rotations.norm(dim=1), torch.ones(len(g)), atol=1e-5)
        angle = rotation_angle_deg(g.rotations, out.rotations)
        d = math.sqrt(2) / ((1 << bits) - 1) / 2  # the module docstring's bound on the angle error
        stated = math.degrees(4 * math.asin(math.sqrt(3 * d * d + (2 * math.sqrt(0.75) * math.sqrt(3) * d) ** 2) / 2))
        assert angle.max() <= stated + 1e-3


def test_compact_scale_bound_is_one_percent_over_paper_range():
    g = random_gaussians(5000, seed=3, scale_range=(0.01, 1.8))
    out = decode(encode(packet(g), codec="compact", entropy=False))
    rel = (out.gaussians.scales / g.scales - 1).abs()
    assert rel.max() <= math.exp(math.log(180) / 255 / 2) - 1 + 1e-6  # 1.02 %
    assert rel.max() <= 0.0103


def test_compact_sort_puts_gaussians_in_morton_order_and_keeps_the_set():
    g = random_gaussians(300, seed=4)
    p = packet(g)
    out = decode(encode(p, codec="compact", entropy=True)).gaussians
    order = torch.from_numpy(compact_order(g, p.roi_min, p.roi_max))
    assert sorted(order.tolist()) == list(range(300))
    assert torch.all((out.opacities - g.opacities[order]).abs() <= 1 / 510 + 1e-6)
    unsorted = decode(encode(p, codec="compact", entropy=False)).gaussians
    assert torch.all((unsorted.opacities - g.opacities).abs() <= 1 / 510 + 1e-6)  # input order kept


def test_compact_keeps_each_gaussians_argmax_class():
    g = random_gaussians(2000, seed=5, peaked=1.0)
    out = decode(encode(packet(g), codec="compact", entropy=False, top_k=1)).gaussians
    top2 = torch.topk(g.semantics, 2, dim=1).values
    clear = (top2[:, 0] - top2[:, 1]) > 1 / 255
    assert torch.equal(out.semantics.argmax(1)[clear], g.semantics.argmax(1)[clear])


@pytest.mark.parametrize("top_k", [1, 2, 3])
def test_compact_top_k_ties_and_negative_zero(top_k):
    """Ties go to the lower channel and decode strictly descending, -0.0 counts as 0, the dropped
    channels share the floor, and channels zero in the whole packet stay 0."""
    g = random_gaussians(4, seed=2)
    sem = torch.zeros(4, 13)
    sem[0, 3] = 1.0  # one-hot, every other channel 0
    sem[1] = -0.0
    sem[1, 7] = 0.5  # one-hot among negative zeros
    sem[2, 9], sem[2, 4], sem[2, 11] = 0.25, 0.25, 0.25  # a three-way tie
    sem[3, 12], sem[3, 0], sem[3, 6] = 0.75, 0.5, 0.5
    g = type(g)(g.means, g.scales, g.rotations, g.opacities, sem)
    out = decode(encode(packet(g), codec="compact", entropy=False, sort=False, top_k=top_k)).gaussians.semantics
    never = [1, 2, 5, 8, 10]  # zero in every Gaussian of the packet
    assert torch.all(out[:, never] == 0)
    assert out[0].argmax() == 3 and out[0, 3] == 1.0 and torch.count_nonzero(out[0]) == 1  # its floor is 0
    assert out[1].argmax() == 7 and abs(out[1, 7] - 0.5) <= 1 / 510 + 1e-6 and torch.count_nonzero(out[1]) == 1
    expect_tie = [4, 9, 11][:top_k]  # the lowest channels of the tie, strictly descending
    assert torch.argsort(out[2], descending=True, stable=True)[:top_k].tolist() == expect_tie
    assert torch.all(out[2, expect_tie][1:] < out[2, expect_tie][:-1])
    dropped = [c for c in (0, 3, 4, 6, 7, 9, 11, 12) if c not in expect_tie]
    floor = sem[2, dropped].mean()
    assert torch.allclose(out[2, dropped], out[2, dropped[0]].expand(len(dropped)))
    assert abs(out[2, dropped[0]] - floor) <= 0.25 / 30 * top_k + 1 / 510
    assert out[3].argmax() == 12
    if top_k >= 2:
        assert out[3].argsort(descending=True)[1] == 0  # the tie between 0 and 6 goes to 0


def test_flat_class_scores_keep_their_mass():
    """The learned encoder's flat scores: top-2 alone drops about half of each Gaussian's class mass,
    the floor gives it back, and the empty channel (0 everywhere) stays 0."""
    gen = torch.Generator().manual_seed(6)
    g = random_gaussians(3000, seed=6)
    sem = torch.zeros(3000, 13)
    sem[:, :12] = torch.nn.functional.softplus(torch.randn(3000, 12, generator=gen)) / 4  # in [0, 1]
    g = type(g)(g.means, g.scales, g.rotations, g.opacities, sem.clamp(max=1.0))
    out = decode(encode(packet(g), codec="compact", entropy=False, sort=False)).gaussians.semantics
    top2 = torch.topk(sem, 2, dim=1).values.sum(dim=1)
    assert (top2 / sem.sum(dim=1)).mean() < 0.5  # what top-2 alone would keep
    mass_error = (out.sum(dim=1) - sem.sum(dim=1)).abs() / sem.sum(dim=1)
    assert mass_error.mean() < 0.05  # a tenth of what top-2 alone loses (4-bit floor, ten channels)
    assert torch.all(out[:, 12] == 0)
    check_semantic_bounds(g.semantics, out, 2)


def test_automatic_mean_bits_follow_the_scale_codes():
    roi = ((-20.0, -20.0, -2.3), (20.0, 20.0, 0.9))
    assert compact.auto_mean_bits(*roi, 0.0475, 1.613) == 13  # the learned encoder's scales
    assert compact.auto_mean_bits(*roi, 0.01, 1.8) == 15
    assert compact.auto_mean_bits(*roi, 0.2, 0.2) == 16  # equal scales: their codes carry no error
    for smin, smax in ((0.01, 0.02), (0.05, 1.0), (0.3, 5.0), (1e-4, 100.0)):
        bits = compact.auto_mean_bits(*roi, smin, smax)
        mean_error = 40.0 / (2**bits - 1) / 2
        scale_error = math.log(smax / smin) / 510
        assert mean_error <= 8 * scale_error * smin or bits == 16
        assert bits == 8 or 40.0 / (2 ** (bits - 1) - 1) / 2 > 8 * scale_error * smin  # the fewest bits


def test_compact_layouts_are_versioned():
    data = encode(packet(random_gaussians(5, seed=8)), codec="compact")
    params = header_map(data)["codec_params"]
    assert params["layout"] == compact.LAYOUT == 3
    for layout in (2, None, 4):
        header = dict(params)
        if layout is None:
            del header["layout"]  # layout 2 had no such field
        else:
            header["layout"] = layout
        with pytest.raises(ProtocolError, match=f"compact layout {layout or 2}.*reads layout 3") as info:
            compact.decode(b"", 0, header, (-1, -1, -1), (1, 1, 1))
        assert info.value.reason == "codec_params"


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
