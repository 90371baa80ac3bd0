"""Exact packet sizes and budgeted selection: never over the budget, short of it by less than a Gaussian."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from protocol_strategies import packet, random_gaussians
from test_visibility import camera

from vogs_cp.protocol import (
    POLICIES,
    GaussianPacket,
    Signer,
    bytes_per_gaussian,
    encode,
    generate_keypair,
    packet_size,
    rank,
    select_for_budget,
)
from vogs_cp.protocol.visibility import camera_view

SIGNER = Signer("641", generate_keypair()[0])
POOL = random_gaussians(600, seed=11)
VIEW = camera_view([camera(yaw) for yaw in (0, 100, -100, 180)])
CASES = st.sampled_from(
    [
        ("f32", {}),
        ("f16", {}),
        ("compact", {"entropy": False}),
        ("compact", {"entropy": True}),
        ("compact", {"top_k": 3, "entropy": False}),
        ("compact", {"top_k": 3, "entropy": True, "mean_bits": 12}),
    ]
)


def with_gaussians(template: GaussianPacket, g) -> GaussianPacket:
    return GaussianPacket(
        *template.header_fields()[:5], template.sender_pose, template.roi_min, template.roi_max, g
    )


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 50), st.integers(0, 10**6), st.integers(0, 1 << 40), st.sampled_from(["f32", "f16", "compact"]),
       st.booleans())  # fmt: skip
def test_packet_size_is_exact_with_a_template(n, frame, seq, codec, signed):
    template = packet(POOL[:0], frame=frame, seq=seq)
    options = {"entropy": False} if codec == "compact" else {}
    data = encode(
        with_gaussians(template, POOL[:n]), codec=codec, signer=SIGNER if signed else None, **options
    )
    assert packet_size(n, codec=codec, template=template, signed=signed, **options) == len(data)
    assert packet_size(n, codec=codec, signed=signed, **options) >= len(data)  # no template: an upper bound


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 600), st.integers(0, 70_000), CASES, st.sampled_from(POLICIES), st.integers(0, 3))
def test_selection_fits_and_leaves_less_than_one_gaussian(n, budget, case, policy, seed):
    codec, options = case
    g = POOL[:n]
    template = packet(POOL[:0], seq=seed)
    chosen = select_for_budget(
        g, budget, template, policy=policy, codec=codec, signer=SIGNER, seed=seed, receiver_view=VIEW, **options
    )
    subset, index = chosen.gaussians, chosen.index
    assert torch.equal(index, torch.sort(index).values) and len(set(index.tolist())) == len(index)
    assert torch.equal(subset.means, g.means[index])
    data = encode(with_gaussians(template, subset), codec=codec, signer=SIGNER, **options)
    assert chosen.data == data  # the bytes it returns are the subset's packet, as a sender would encode it
    size = len(data)
    empty = packet_size(0, codec=codec, template=template, **options)
    if budget < empty:
        assert len(subset) == 0  # even the empty packet does not fit: send nothing
        return
    assert size <= budget
    if len(subset) == n:
        return
    if codec == "compact" and options["entropy"]:  # the next Gaussian of the ranking would not fit
        order = rank(g, policy, seed=seed, receiver_view=VIEW)
        grown = torch.sort(order[: len(subset) + 1]).values
        assert len(encode(with_gaussians(template, g[grown]), codec=codec, signer=SIGNER, **options)) > budget
    else:
        assert budget - size < bytes_per_gaussian(codec, **options)


def test_confidence_policy_keeps_the_most_confident():
    g = random_gaussians(200, seed=12)
    score = g.opacities * g.semantics.max(dim=1).values
    template = packet(g[:0])
    per = bytes_per_gaussian("f32")
    budget = packet_size(0, codec="f32", template=template) + 50 * per
    chosen = select_for_budget(g, budget, template, policy="confidence", signer=SIGNER)
    subset, index = chosen.gaussians, chosen.index
    assert len(subset) == 50
    assert set(index.tolist()) == set(torch.topk(score, 50).indices.tolist())


def test_random_policy_is_seeded_and_stratified_spreads_over_space():
    g = random_gaussians(400, seed=13)
    # half of the set is bunched in one corner cell, with the highest confidence
    g.means[:200] = torch.tensor([-19.5, -19.5, -2.0]) + 0.1 * torch.rand(200, 3)
    g.opacities[:200] = 1.0
    g.semantics[:200] = torch.nn.functional.one_hot(torch.zeros(200, dtype=torch.long), 13).float()
    template = packet(g[:0])
    budget = packet_size(0, codec="f32", template=template) + 100 * bytes_per_gaussian("f32")
    a = select_for_budget(g, budget, template, policy="random", seed=1).index
    b = select_for_budget(g, budget, template, policy="random", seed=1).index
    c = select_for_budget(g, budget, template, policy="random", seed=2).index
    assert torch.equal(a, b) and not torch.equal(a, c)
    conf = select_for_budget(g, budget, template, policy="confidence").index
    strat = select_for_budget(g, budget, template, policy="stratified").index
    assert (conf < 200).all()  # confidence takes only the bunch
    assert (strat < 200).sum() <= 5  # stratified: one per cell first, the bunch is one cell


def test_select_accepts_packet_fields_as_a_dict():
    g = random_gaussians(100, seed=14)
    fields = dict(sender="641", receiver="650", frame=1, seq=2, t_capture_ns=3, sender_pose=torch.eye(4).numpy(),
                  roi_min=(-20, -20, -2.3), roi_max=(20, 20, 0.9))  # fmt: skip
    subset = select_for_budget(g, 3000, fields, policy="confidence", codec="f16", signer=SIGNER).gaussians
    assert len(encode(GaussianPacket(gaussians=subset, **fields), codec="f16", signer=SIGNER)) <= 3000


def test_a_given_order_replaces_the_policy_ranking():
    """``order``: the prefix of that ranking is kept, the same count as the policy's for a fixed-size codec."""
    g = random_gaussians(100, seed=16)
    template = packet(g[:0])
    budget = packet_size(0, codec="f32", template=template) + 30 * bytes_per_gaussian("f32")
    backwards = torch.arange(99, -1, -1)
    index = select_for_budget(g, budget, template, policy="confidence", order=backwards).index
    assert index.tolist() == list(range(70, 100))
    with pytest.raises(ValueError, match="order must rank all 100 Gaussians"):
        select_for_budget(g, budget, template, policy="confidence", order=backwards[:10])


def test_unknown_policy_is_rejected():
    with pytest.raises(ValueError, match="policy"):
        select_for_budget(POOL, 10_000, packet(POOL[:0]), policy="loudest")


def test_lacks_keeps_what_the_receiver_cannot_see():
    """At the same budget, lacks sends the Gaussians behind the receiver's only camera; confidence
    sends the most confident, which sit in plain view."""
    g = random_gaussians(400, seed=15)
    g.means[:, 0] = (g.means[:, 0].abs() + 2.0) * torch.where(torch.arange(400) < 200, 1.0, -1.0)  # ahead, behind
    g.means[:200, 1:] *= 0.05  # the ones ahead inside the camera's image
    g.opacities[:200] = 1.0  # the ones ahead are the most confident
    g.semantics[:200] = torch.nn.functional.one_hot(torch.full((200,), 4), 13).float()
    view = camera_view([camera(0.0)], occlusion=False, range_m=1e3)
    template = packet(g[:0], roi_min=(-30.0, -30.0, -3.0), roi_max=(30.0, 30.0, 3.0))  # |x| reaches 22 m
    budget = packet_size(0, codec="f32", template=template) + 100 * bytes_per_gaussian("f32")
    lacks = select_for_budget(g, budget, template, policy="lacks", receiver_view=view).index
    conf = select_for_budget(g, budget, template, policy="confidence").index
    assert len(lacks) == len(conf) == 100
    assert (lacks >= 200).all() and (conf < 200).all()
