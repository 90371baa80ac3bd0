"""Radius neighbourhoods (against brute force) and the cross-agent fusion module's stated properties."""

from __future__ import annotations

import pytest
import torch

from vogs_cp_core import Gaussians, random_quaternions
from vogs_cp_core.fusion import CrossAgentFusion, confidence, fuse_variant
from vogs_cp_core.neighbors import radius_neighbors


def _gaussians(n: int, *, seed: int, box: float = 2.0) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=gen) - 0.5) * box
    scales = torch.rand(n, 3, generator=gen) * 0.5 + 0.05
    rots = random_quaternions(n, generator=gen)
    opa = torch.rand(n, generator=gen)
    sem = torch.rand(n, 13, generator=gen)
    sem[:, 12] = 0.0
    return Gaussians(means, scales, rots, opa, sem)


def _trained_like(seed: int = 0, pooling: str = "attention") -> CrossAgentFusion:
    """A module whose output heads are not zero, so that a neighbour visibly changes its ego Gaussian."""
    torch.manual_seed(seed)
    module = CrossAgentFusion(pooling=pooling)
    with torch.no_grad():
        module.mlp[-1].weight.normal_(0.0, 0.3)
        module.mlp[-1].bias.normal_(0.0, 0.3)
    return module


def test_radius_neighbors_agree_with_brute_force() -> None:
    gen = torch.Generator().manual_seed(1)
    queries = torch.rand(300, 3, generator=gen) * 3
    points = torch.rand(900, 3, generator=gen) * 3
    hood = radius_neighbors(queries, points, radius=0.4, max_neighbors=8)
    dist = torch.cdist(queries.double(), points.double())  # [N, M]
    for q in range(queries.shape[0]):
        inside = (dist[q] <= 0.4).nonzero().squeeze(1)
        want = inside[torch.argsort(dist[q, inside])][:8]
        got = hood.index[q][hood.mask[q]]
        assert got.tolist() == want.tolist()
        assert hood.counts[q] == min(8, inside.numel())
    assert (hood.distance[hood.mask] <= 0.4 + 1e-6).all()
    assert (hood.index[~hood.mask] == -1).all()


def test_radius_neighbors_handle_negative_coordinates_and_empty_sets() -> None:
    queries = torch.tensor([[-0.05, -0.05, -0.05], [10.0, 10.0, 10.0]])
    points = torch.tensor([[0.05, 0.05, 0.05], [-3.0, 0.0, 0.0]])
    hood = radius_neighbors(queries, points, radius=0.4)
    assert hood.index[0, 0] == 0 and hood.counts.tolist() == [1, 0]
    assert radius_neighbors(queries, points[:0], radius=0.4).counts.tolist() == [0, 0]
    with pytest.raises(ValueError, match=r"queries \[N, 3\] and points \[M, 3\]"):
        radius_neighbors(queries[:, :2], points, radius=0.4)


def test_neighbour_exactly_on_an_ego_gaussian_is_found_and_changes_it() -> None:
    ego = _gaussians(5, seed=2, box=20.0)
    received = ego[[3]]  # a received Gaussian at exactly the mean of ego Gaussian 3
    out = _trained_like().fuse(ego, received)
    assert out.changed.tolist() == [False, False, False, True, False]
    assert out.neighbours[3, 0] == 0
    assert float(out.weights[3, 0].detach()) == pytest.approx(1.0)
    assert not torch.allclose(out.gaussians.means[3], ego.means[3])
    assert out.n_appended == 0  # it is absorbed into its ego partner, not appended


def test_ego_gaussian_without_neighbours_is_unchanged() -> None:
    ego = _gaussians(50, seed=3, box=20.0)
    received = _gaussians(40, seed=4, box=20.0)
    out = _trained_like().fuse(ego, received)
    assert out.changed.any() and not out.changed.all()
    keep = ~out.changed
    for mine, fused in zip(ego.as_tuple(), out.gaussians.as_tuple()):
        assert torch.equal(fused[: len(ego)][keep], mine[keep])


def test_unmatched_received_gaussians_are_appended_unchanged() -> None:
    ego = _gaussians(20, seed=5, box=2.0)
    far = _gaussians(7, seed=6, box=2.0)
    far = Gaussians(far.means + 100.0, *far.as_tuple()[1:])
    out = _trained_like().fuse(ego, far)
    assert out.n_appended == 7 and len(out.gaussians) == 27
    assert torch.equal(out.gaussians.means[20:], far.means)
    assert not out.changed.any()


@pytest.mark.parametrize("pooling", ["attention", "mean"])
def test_pooling_weights_sum_to_one_per_ego_gaussian_with_neighbours(pooling: str) -> None:
    ego = _gaussians(200, seed=7, box=3.0)
    received = _gaussians(600, seed=8, box=3.0)
    out = _trained_like(pooling=pooling).fuse(ego, received)
    sums = out.weights.sum(dim=1)
    assert out.changed.sum() > 100
    assert torch.allclose(sums[out.changed], torch.ones(int(out.changed.sum())), atol=1e-5)
    assert (sums[~out.changed] == 0).all()
    assert (out.weights[~out.neighbours.ge(0)] == 0).all()
    if pooling == "mean":
        counts = out.neighbours.ge(0).sum(1)[out.changed].float()
        assert torch.allclose(out.weights[out.changed].amax(1), 1.0 / counts)


def test_output_does_not_depend_on_the_order_of_received_gaussians() -> None:
    ego = _gaussians(150, seed=9, box=3.0)
    received = _gaussians(500, seed=10, box=3.5)
    module = _trained_like()
    perm = torch.randperm(len(received), generator=torch.Generator().manual_seed(0))
    a, b = module(ego, received), module(ego, received[perm])
    n = len(ego)
    for x, y in zip(a.as_tuple(), b.as_tuple()):
        assert torch.allclose(x[:n], y[:n], atol=1e-6)
    key = lambda g: torch.sort(g.means[n:, 0] * 1e6 + g.means[n:, 1]).indices  # noqa: E731
    assert torch.allclose(a.means[n:][key(a)], b.means[n:][key(b)])


def test_fused_attributes_stay_valid_and_an_untrained_module_keeps_geometry() -> None:
    ego = _gaussians(100, seed=11, box=2.0)
    received = _gaussians(300, seed=12, box=2.0)
    fused = _trained_like()(ego, received)
    assert ((fused.scales >= 0.01) & (fused.scales <= 1.8)).all()
    assert torch.allclose(fused.rotations.norm(dim=-1), torch.ones(len(fused)), atol=1e-5)
    assert (fused.rotations[:, 0] >= 0).all()
    assert ((fused.opacities >= 0) & (fused.opacities <= 1)).all() and (fused.semantics >= 0).all()
    fresh = CrossAgentFusion()(ego, received)  # zero-initialised heads
    n = len(ego)
    assert torch.allclose(fresh.means[:n], ego.means) and torch.allclose(fresh.opacities[:n], ego.opacities, atol=1e-4)


def test_confidence_blend_hand_computed() -> None:
    assert float(confidence(torch.tensor([3.0, 1.0, 0.0]), eps=0.0)) == pytest.approx(0.75)
    ego = Gaussians(
        torch.zeros(1, 3), torch.full((1, 3), 0.2), torch.tensor([[1.0, 0, 0, 0]]), torch.ones(1), torch.zeros(1, 13)
    )
    ego.semantics[0, 0] = 1.0  # conf 1
    fused = CrossAgentFusion(semantic_proposal="uniform")(ego, ego)  # untrained: c* = 10 softplus(0), conf 1/12
    alpha = 1.0 / (1.0 + 1.0 / 12.0)
    expected = alpha * ego.semantics[0] + (1 - alpha) * torch.cat((torch.full((12,), 6.931472), torch.zeros(1)))
    assert torch.allclose(fused.semantics[0], expected, atol=1e-5)


def test_variants() -> None:
    ego, other = _gaussians(10, seed=13), _gaussians(4, seed=14)
    assert fuse_variant("single", ego, [other]) is ego
    assert len(fuse_variant("zero-shot", ego, [other, other])) == 18
    assert len(fuse_variant("naive", ego, [])) == 10
    with pytest.raises(ValueError, match="needs a CrossAgentFusion"):
        fuse_variant("learned", ego, [other])
    with pytest.raises(ValueError, match="unknown fusion variant 'late'"):
        fuse_variant("late", ego, [other])


def test_untrained_neighbour_proposal_blends_ego_and_neighbour_semantics_by_confidence() -> None:
    ego = Gaussians(
        torch.zeros(1, 3), torch.full((1, 3), 0.2), torch.tensor([[1.0, 0, 0, 0]]), torch.ones(1), torch.zeros(1, 13)
    )
    ego.semantics[0, 0] = 4.0  # conf 1
    other = Gaussians(ego.means + 0.1, ego.scales, ego.rotations, ego.opacities, torch.zeros(1, 13))
    other.semantics[0, 3] = 6.0  # conf 1: alpha = 1/2
    fused = CrossAgentFusion()(ego, other)  # c* starts at the neighbour's semantics (floored at 1e-3)
    expected = 0.5 * ego.semantics[0] + 0.5 * other.semantics[0]
    assert len(fused) == 1
    assert torch.allclose(fused.semantics[0], expected, atol=2e-2)
    assert int(fused.semantics[0, :12].argmax()) == 3  # a tie broken towards the larger evidence


def test_a_cached_plan_gives_the_same_fusion() -> None:
    ego = _gaussians(150, seed=15, box=3.0)
    received = _gaussians(400, seed=16, box=3.5)
    module = _trained_like()
    plan = module.plan(ego, received)
    a, b = module.fuse(ego, received), module.fuse(ego, received, plan=plan)
    assert torch.equal(a.changed, plan.changed) and a.n_appended == int((~plan.matched).sum()) == b.n_appended
    for x, y in zip(a.gaussians.as_tuple(), b.gaussians.as_tuple()):
        assert torch.equal(x, y)


def test_unmatched_head_starts_as_stacking_and_never_moves_geometry() -> None:
    ego = _gaussians(20, seed=17, box=2.0)
    far = _gaussians(9, seed=18, box=2.0)
    far = Gaussians(far.means + 100.0, *far.as_tuple()[1:])
    fresh = CrossAgentFusion()(ego, far)[20:]
    assert torch.allclose(fresh.opacities, far.opacities, atol=1e-5)
    assert torch.allclose(fresh.semantics, far.semantics.clamp_min(1e-3) * (far.semantics > 0), atol=2e-3)
    module = CrossAgentFusion()
    with torch.no_grad():
        module.unmatched[-1].weight.normal_(0.0, 0.5)
        module.unmatched[-1].bias.normal_(0.0, 0.5)
    moved = module(ego, far)[20:]
    assert torch.equal(moved.means, far.means) and torch.equal(moved.scales, far.scales)
    assert torch.equal(moved.rotations, far.rotations)
    assert not torch.allclose(moved.opacities, far.opacities, atol=1e-2)
    assert ((moved.opacities > 0) & (moved.opacities < 1)).all() and (moved.semantics >= 0).all()
    assert torch.equal(moved.semantics[:, 12], far.semantics[:, 12])
    plain = CrossAgentFusion(refine_unmatched=False)
    assert not hasattr(plain, "unmatched") and torch.equal(plain(ego, far)[20:].opacities, far.opacities)
    with pytest.raises(ValueError, match="semantic_proposal must be one of"):
        CrossAgentFusion(semantic_proposal="prior")


def test_the_shipped_fusion_on_a_real_frame_is_the_same_with_the_compiled_search(town_fusion_inputs) -> None:
    """The plan decides everything the search feeds: with the same neighbours in the same order, the fused
    set is eager torch's to the bit."""
    from vogs_cp.agents.checkpoints import load_fusion

    ego, received = town_fusion_inputs
    module = load_fusion()
    module.warm_up()
    with torch.no_grad():
        eager = module.fuse(ego, received, backend="torch")
        fast = module.fuse(ego, received)
    assert eager.changed.sum() > 100 and eager.n_appended > 100
    assert torch.equal(fast.neighbours, eager.neighbours) and fast.n_appended == eager.n_appended
    for x, y in zip(fast.gaussians.as_tuple(), eager.gaussians.as_tuple()):
        assert torch.equal(x, y)


def test_kept_matched_received_gaussians_follow_the_refined_ego_set_in_their_order() -> None:
    """absorb_matched=False: every received Gaussian is in the fused set, after the ego's, in its order; the
    matched ones are corrected by their own head (opacity and semantics only), the unmatched by theirs."""
    ego = _gaussians(30, seed=21, box=2.0)
    near = _gaussians(12, seed=22, box=2.0)  # inside the ego's box: most have an ego Gaussian within rho
    far = _gaussians(5, seed=23, box=2.0)
    received = Gaussians.cat([near, Gaussians(far.means + 100.0, *far.as_tuple()[1:])])
    absorbing = _trained_like(seed=4)
    keeping = CrossAgentFusion(absorb_matched=False)
    keeping.load_state_dict(absorbing.state_dict(), strict=False)  # the matched head stays at zero
    plan = keeping.plan(ego, received)
    assert 0 < int(plan.matched.sum()) < len(received)
    kept, absorbed = keeping.fuse(ego, received), absorbing.fuse(ego, received)
    assert kept.n_appended == len(received) and absorbed.n_appended == int((~plan.matched).sum())
    # the ego part is the same module's update either way
    for a, b in zip(kept.gaussians[:30].as_tuple(), absorbed.gaussians[:30].as_tuple()):
        torch.testing.assert_close(a, b)
    appended = kept.gaussians[30:]
    torch.testing.assert_close(appended[~plan.matched].opacities, absorbed.gaussians[30:].opacities)
    # an untrained matched head keeps what was sent
    torch.testing.assert_close(appended[plan.matched].opacities, received[plan.matched].opacities, atol=1e-5, rtol=0)
    with torch.no_grad():
        keeping.matched[-1].bias.fill_(-2.0)  # the head lowers the opacity of every matched Gaussian
    moved = keeping(ego, received)[30:]
    assert torch.equal(moved.means, received.means) and torch.equal(moved.scales, received.scales)
    assert bool((moved.opacities[plan.matched] < received.opacities[plan.matched]).all())
    torch.testing.assert_close(moved[~plan.matched].opacities, appended[~plan.matched].opacities)
    assert keeping.config()["absorb_matched"] is False
    with pytest.raises(ValueError, match="absorb_matched=False"):
        CrossAgentFusion(absorb_matched=False, refine_unmatched=False)
