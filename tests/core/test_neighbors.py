"""The compiled radius-neighbour search against the torch reference: the same result to the bit (same
neighbours, same nearest-first order, same tie-breaking, same distances) on random, tied, duplicated and
real sets; and the backend choice."""

from __future__ import annotations

import pytest
import torch

from vogs_cp_core import _neighbors_numba
from vogs_cp_core.neighbors import has_neighbor, radius_neighbors, radius_neighbors_and_hits


def _assert_same(queries: torch.Tensor, points: torch.Tensor, *, radius: float, k: int) -> None:
    ref = radius_neighbors(queries, points, radius=radius, max_neighbors=k, backend="torch")
    fast = radius_neighbors(queries, points, radius=radius, max_neighbors=k, backend="numba")
    assert torch.equal(fast.index, ref.index)
    assert torch.equal(fast.distance, ref.distance)
    assert torch.equal(fast.mask, ref.mask)
    assert torch.equal(fast.mask.any(dim=1), fast.mask[:, 0])  # rows fill from slot 0 (FusionPlan.changed)
    reverse = has_neighbor(points, queries, radius=radius, backend="torch")
    assert torch.equal(has_neighbor(points, queries, radius=radius, backend="numba"), reverse)
    # One pass gives both: the hits of the forward search are the reverse has_neighbor, whatever the cut k.
    for backend in ("numba", "torch"):
        hood, hits = radius_neighbors_and_hits(queries, points, radius=radius, max_neighbors=k, backend=backend)
        assert torch.equal(hood.index, ref.index)
        assert torch.equal(hits, reverse)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("k", [1, 5, 32])
def test_compiled_search_equals_torch_on_random_sets(seed: int, k: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    queries = (torch.rand(400, 3, generator=gen) - 0.5) * 3
    points = (torch.rand(1500, 3, generator=gen) - 0.5) * 2.5
    hood = radius_neighbors(queries, points, radius=0.4, max_neighbors=k, backend="numba")
    assert hood.counts.max() == k  # dense enough that the nearest-k cut matters
    _assert_same(queries, points, radius=0.4, k=k)


@pytest.mark.parametrize("seed", range(4))
def test_compiled_search_equals_torch_on_ties_duplicates_and_cell_borders(seed: int) -> None:
    gen = torch.Generator().manual_seed(100 + seed)
    # Coordinates on a 0.1 m lattice: many equal distances, many points exactly on cell borders (0.4 m).
    queries = torch.round((torch.rand(300, 3, generator=gen) - 0.5) * 40) / 10
    points = torch.round((torch.rand(900, 3, generator=gen) - 0.5) * 40) / 10
    points = torch.cat((points, points[:100], queries[:50], -0.0 * points[:20], points[:20] * 0.0))
    hood = radius_neighbors(queries, points, radius=0.4, max_neighbors=8, backend="numba")
    d = hood.distance[hood.mask]
    assert d.numel() > d.unique().numel()  # ties exist, so the tie-breaking is exercised
    assert (torch.floor(points / 0.4) == points / 0.4).any()  # points on cell borders
    _assert_same(queries, points, radius=0.4, k=8)
    _assert_same(queries, points, radius=0.25, k=3)


def test_compiled_search_equals_torch_on_the_fusion_inputs_of_a_real_frame(town_fusion_inputs) -> None:
    ego, received = town_fusion_inputs
    hood = radius_neighbors(ego.means, received.means, radius=0.4, max_neighbors=32, backend="numba")
    assert hood.mask.any(dim=1).sum() > 100
    _assert_same(ego.means, received.means, radius=0.4, k=32)
    _assert_same(received.means, ego.means, radius=0.4, k=32)


def test_sets_beyond_the_hash_box_fall_back_to_torch(monkeypatch) -> None:
    gen = torch.Generator().manual_seed(7)
    points = (torch.rand(200, 3, generator=gen) - 0.5) * 4
    points[0] = torch.tensor([5e4, -5e4, 3e3])  # a cell box of ~1e14 cells
    queries = torch.cat((points[:50] + 0.05, points[:1] + 0.1))
    assert _neighbors_numba.radius_search(queries.numpy(), points.numpy(), radius=0.4, max_neighbors=4) is None
    _assert_same(queries, points, radius=0.4, k=4)
    monkeypatch.setattr(_neighbors_numba, "MAX_CELLS", 8)
    assert _neighbors_numba.has_point_within(queries.numpy(), points.numpy(), radius=0.4) is None


def test_backend_choice_and_bad_backends() -> None:
    queries, points = torch.zeros(2, 3), torch.tensor([[0.1, 0.0, 0.0], [3.0, 0.0, 0.0]])
    for backend in ("auto", "torch", "numba"):
        hood = radius_neighbors(queries, points, radius=0.4, backend=backend)
        assert hood.index[:, 0].tolist() == [0, 0] and hood.counts.tolist() == [1, 1]
    double = radius_neighbors(queries.double(), points.double(), radius=0.4)  # auto: torch for float64
    assert double.distance.dtype == torch.float64 and double.index[0, 0] == 0
    with pytest.raises(ValueError, match="backend 'numba' needs float32 queries"):
        radius_neighbors(queries.double(), points, radius=0.4, backend="numba")
    with pytest.raises(ValueError, match="backend must be one of"):
        has_neighbor(queries, points, radius=0.4, backend="cuda")
    empty = radius_neighbors(queries, points[:0], radius=0.4, backend="numba")
    assert empty.counts.tolist() == [0, 0] and (empty.index == -1).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: the torch search on CUDA is not tested here")
def test_torch_search_on_cuda_equals_the_compiled_one() -> None:
    gen = torch.Generator().manual_seed(3)
    queries, points = (torch.rand(300, 3, generator=gen) - 0.5) * 4, (torch.rand(900, 3, generator=gen) - 0.5) * 4
    fast = radius_neighbors(queries, points, radius=0.4, max_neighbors=8, backend="numba")
    gpu = radius_neighbors(queries.cuda(), points.cuda(), radius=0.4, max_neighbors=8)
    assert torch.equal(gpu.index.cpu(), fast.index)
    assert torch.allclose(gpu.distance.cpu(), fast.distance, atol=1e-6)
