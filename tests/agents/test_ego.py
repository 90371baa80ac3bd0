"""The ego's frame logic without Zenoh: statuses, byte accounting, late packets, compensation."""

import torch

from vogs_cp import protocol
from vogs_cp.agents.runtime.ego import Arrivals, EgoFrameCloser, OwnFrame
from vogs_cp.agents.runtime.inbox import ArrivedPacket
from vogs_cp.agents.runtime.models import Fusion
from vogs_cp_core import Gaussians, VoxelGrid

GRID = VoxelGrid(range_min=(-4.0, -4.0, -0.8), range_max=(4.0, 4.0, 0.8), shape=(20, 20, 4))


def blob(x: float, label: int, n: int = 4) -> Gaussians:
    sem = torch.zeros(n, 13)
    sem[:, label - 1] = 1.0
    means = torch.tensor([[x, 0.0, 0.0]]).repeat(n, 1) + torch.linspace(0, 0.1, n)[:, None]
    return Gaussians(means, torch.full((n, 3), 0.3), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                     torch.ones(n), sem)


def packet(sender: str, seq: int, g: Gaussians, *, frame: int = 0, signer=None) -> bytes:
    msg = protocol.GaussianPacket(sender, "0", frame, seq, frame * 100_000_000, torch.eye(4, dtype=torch.float64).numpy(),
                                  GRID.range_min, GRID.range_max, g)
    return protocol.encode(msg, codec="f32", signer=signer)


def arrived(sender: str, seq: int, data: bytes, latency_ms: float | None = None) -> ArrivedPacket:
    """What the inbox hands over: a decoded (and, in a run, verified) packet."""
    return ArrivedPacket(sender, seq, len(data), protocol.decode(data), latency_ms)


def closer(**kw) -> EgoFrameCloser:
    return EgoFrameCloser(ego="0", grid=GRID, fusion=Fusion("zero-shot"), **kw)


def close(c, *, frame=0, own=None, packets=(), outcomes=(), peers=None, pose=None, gt=None, rejected=None,
          fallback=False, between=None):
    gt = torch.full(GRID.shape, 13, dtype=torch.uint8) if gt is None else gt
    own = OwnFrame(blob(-2.0, 1) if own is None else own, empty_weight=0.4, radius_sigmas=3.0, fallback=fallback)
    return c.close(frame=frame, timestamp=f"{frame:06d}", t_capture_ns=frame * 100_000_000,
                   ego_pose=torch.eye(4, dtype=torch.float64) if pose is None else pose, own=own,
                   arrivals=Arrivals(list(packets), list(outcomes), peers or {}, rejected=rejected or {}),
                   gt_collab=gt, gt_ego=gt, between=between)


def test_statuses_and_bytes_follow_the_outcomes():
    good, late, broken = packet("1", 0, blob(1.0, 8)), packet("2", 0, blob(2.0, 5, n=3)), b"garbage, not a packet"
    far = torch.eye(4, dtype=torch.float64)
    far[0, 3] = 500.0
    row = close(
        closer(deadline_ms=100.0),
        packets=[arrived("1", 0, good), arrived("2", 0, late)],
        rejected={("3", 0): "bad_magic"},  # the inbox could not verify what came as 3's seq 0
        outcomes=[protocol.LinkOutcome("1", 0, len(good), "delivered", "", 12.5),
                  protocol.LinkOutcome("2", 0, len(late), "delivered", "", 140.0),
                  protocol.LinkOutcome("3", 0, len(broken), "delivered", "", 1.0),
                  protocol.LinkOutcome("4", 0, 999, "lost", "queue_age", None)],
        peers={"5": far},
    )
    by = {e.sender: e for e in row.rx}
    assert by["1"].status == "fused" and by["1"].bytes == len(good) and by["1"].n_gaussians == 4
    assert by["2"].status == "late" and by["2"].latency_ms == 140.0
    assert by["3"].status == "rejected" and by["3"].reason == "bad_magic"
    assert by["4"].status == "lost" and by["4"].reason == "queue_age"
    assert by["5"].status == "out_of_range" and by["5"].bytes == 0 and by["5"].distance_m == 500.0
    assert row.rx_bytes == len(good)
    assert row.n_gaussians_fused == row.n_gaussians_ego + 4


def test_fused_scene_scores_at_least_as_well_when_the_neighbour_adds_what_the_ego_misses():
    c = closer()
    gt = torch.full(GRID.shape, 13, dtype=torch.uint8)
    gt[5, 10, 2] = 1  # the ego's own blob at x=-2
    gt[15, 10, 2] = 8  # the neighbour's car at x=2
    data = packet("1", 0, blob(2.0, 8))
    row = close(c, packets=[arrived("1", 0, data)],
                outcomes=[protocol.LinkOutcome("1", 0, len(data), "delivered", "", 0.0)], gt=gt)
    assert row.iou > row.iou_single
    part = c.part()
    assert part.packets_by_status["fused"] == 1 and part.mean_bytes_per_message == len(data)


def test_a_late_packet_is_compensated_into_the_next_frame():
    c = closer(latency_compensation=True)
    data = packet("1", 0, blob(1.0, 8))
    close(c, frame=0, packets=[arrived("1", 0, data)],
          outcomes=[protocol.LinkOutcome("1", 0, len(data), "delivered", "", 250.0)])
    moved = torch.eye(4, dtype=torch.float64)
    moved[0, 3] = 1.0  # the ego drove 1 m forward: old points are 1 m further back in its new frame
    row = close(c, frame=1, pose=moved)
    held = [e for e in row.rx if e.from_frame == 0]
    assert held and held[0].status == "fused" and held[0].n_gaussians == 4
    assert row.fused_entries() == []  # a held packet is not a message of this frame
    torch.testing.assert_close(c.last_fused.means[-4:, 0], blob(1.0, 8).means[:, 0] - 1.0)


def test_a_delivered_packet_whose_copies_all_failed_is_rejected_with_their_reason():
    good = packet("1", 0, blob(1.0, 8))
    row = close(closer(), packets=[arrived("1", 0, good)], rejected={("1", 1): "signature"},
                outcomes=[protocol.LinkOutcome("1", 0, len(good), "delivered", "", 1.0),
                          protocol.LinkOutcome("1", 1, 500, "delivered", "", 1.0),
                          protocol.LinkOutcome("1", 2, 500, "delivered", "", 1.0)])
    assert [(e.status, e.reason) for e in row.rx] == [("fused", None), ("rejected", "signature"), ("lost", "missing")]


def test_stacked_logits_shortcut_equals_splatting_the_stacked_set():
    from vogs_cp_core.splatting import EmptyGaussian, logits_to_labels, splat

    gen = torch.Generator().manual_seed(5)

    def random_set(n):
        sem = torch.softmax(torch.randn(n, 13, generator=gen) * 3, 1)
        sem[:, 12] = 0
        lo, hi = torch.tensor(GRID.range_min), torch.tensor(GRID.range_max)
        return Gaussians(lo + torch.rand(n, 3, generator=gen) * (hi - lo), torch.rand(n, 3, generator=gen) * 0.4 + 0.1,
                         torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=1),
                         torch.rand(n, generator=gen), sem)

    own, other = random_set(300), random_set(200)
    c = closer()
    data = packet("1", 0, other)
    close(c, own=own, packets=[arrived("1", 0, data)],
          outcomes=[protocol.LinkOutcome("1", 0, len(data), "delivered", "", 0.0)])
    expected = logits_to_labels(splat(Gaussians.cat([own, other]), GRID, empty=EmptyGaussian(weight=0.4)))
    assert (c.last_labels != expected).float().mean() < 1e-3  # float32 sums in another order: rare ties


def _scene(seed: int, n: int, x0: float) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    sem = 0.1 * torch.rand(n, 13, generator=g)
    sem[torch.arange(n), torch.randint(0, 12, (n,), generator=g)] += 1.0  # one class each, mostly
    means = torch.rand(n, 3, generator=g) * torch.tensor([3.0, 6.0, 1.2]) + torch.tensor([x0, -3.0, -0.6])
    return Gaussians(means, 0.2 + 0.3 * torch.rand(n, 3, generator=g), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                     0.5 + 0.5 * torch.rand(n, generator=g), sem / sem.sum(-1, keepdim=True))


def test_fused_labels_from_the_own_sums_match_a_splat_of_the_whole_fused_set():
    """The ego labels its fused scene as own sums + splat(added) - splat(replaced); a learned fusion that
    changes some own Gaussians and appends others must give the labels of splatting the fused set."""
    from vogs_cp_core.fusion import CrossAgentFusion
    from vogs_cp_core.splatting import EmptyGaussian, splat_labels

    torch.manual_seed(0)
    module = CrossAgentFusion(radius=0.4).eval()
    for p in module.parameters():  # a module whose proposals are not zero: geometry and semantics move
        torch.nn.init.normal_(p, std=0.05)
    c = EgoFrameCloser(ego="0", grid=GRID, fusion=Fusion("learned", module))
    own_set, theirs = _scene(1, 120, -3.5), _scene(2, 120, -1.0)  # half the received overlap the ego's
    fusion = c.fusion(own_set, [theirs])
    n_changed = int(fusion.changed.sum())
    assert 0 < 2 * n_changed < len(own_set) and len(fusion.gaussians) > len(own_set)  # the split path runs
    own = OwnFrame(own_set, empty_weight=0.4, radius_sigmas=3.0)
    labels_single, labels_fused = c._labels(own, fusion)
    empty = EmptyGaussian(weight=0.4)
    expected, _ = splat_labels(fusion.gaussians, GRID, empty=empty, radius_sigmas=3.0)
    alone, _ = splat_labels(own_set, GRID, empty=empty, radius_sigmas=3.0)
    assert torch.equal(labels_fused, expected) and torch.equal(labels_single, alone)
    assert not torch.equal(labels_fused, labels_single)


def test_the_warm_up_sets_meet_within_the_fusion_radius_and_stay_in_the_grid():
    from vogs_cp.agents.runtime.ego import warm_up_sets
    from vogs_cp_core.neighbors import radius_neighbors_and_hits

    grid = VoxelGrid()
    own, received = warm_up_sets(grid)
    hood, hits = radius_neighbors_and_hits(own.means, received.means, radius=0.4, max_neighbors=8)
    assert int(hood.mask[:, 0].sum()) > 100 and 0 < int(hits.sum()) < len(received)  # matched and unmatched
    lo, hi = torch.tensor(grid.range_min), torch.tensor(grid.range_max)
    for g in (own, received):
        assert bool(((g.means >= lo) & (g.means <= hi)).all())


def test_own_gaussians_of_the_fallback_are_fused_by_the_fallbacks_fusion_and_the_row_says_so():
    """The run's fusion stacks, the fallback's (here `single`) keeps the own set alone: which one fused a
    frame follows its own Gaussians' ``fallback``; the close lets its caller work after fusing and splatting."""
    data = packet("1", 0, blob(2.0, 8))
    kw = dict(packets=[arrived("1", 0, data)], outcomes=[protocol.LinkOutcome("1", 0, len(data), "delivered", "", 0.0)])
    c, calls = closer(fallback_fusion=Fusion("single")), []
    run = close(c, **kw, between=lambda: calls.append(1))
    assert run.n_gaussians_fused == run.n_gaussians_ego + 4 and run.fallback is None and len(calls) == 2
    fell_back = close(c, frame=1, **kw, fallback=True)
    assert fell_back.n_gaussians_fused == fell_back.n_gaussians_ego and fell_back.fallback is True
