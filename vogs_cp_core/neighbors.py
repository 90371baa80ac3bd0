"""Radius neighbourhoods between two point sets in plain torch (no torch_cluster): a sorted voxel hash.

Points are hashed into cubic cells of edge ``radius``; every query looks at the 3 x 3 x 3 cells around
its own, keeps candidates within ``radius`` and, where more than ``max_neighbors`` remain, the nearest
ones. Ties are broken by a canonical order of the points (cell, then coordinates), so the result does
not depend on the order in which the points were given.

Backends: ``torch`` (the reference, any device), ``numba`` (the compiled search of
``_neighbors_numba``: float32 on the CPU, the same result to the bit, about 15x faster at the fusion's
sizes) and ``auto`` (numba where it applies, else torch). Nothing here is differentiable, so ``auto``
serves training and inference alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

Backend = Literal["auto", "torch", "numba"]
BACKENDS = ("auto", "torch", "numba")

_CELL_BITS = 20  # cells per axis up to 2^20 after the offset below: +-5e4 km at rho = 0.4 m
_CELL_OFFSET = 1 << (_CELL_BITS - 1)


@dataclass(frozen=True)
class Neighbourhood:
    """Up to K neighbours per query, nearest first, padded with -1.

    index: [N, K] long, position in the point set or -1; distance: [N, K] (inf where padded);
    mask: [N, K] bool, True where index is a real neighbour.
    """

    index: Tensor  # [N, K]
    distance: Tensor  # [N, K]
    mask: Tensor  # [N, K]

    @property
    def counts(self) -> Tensor:
        """Number of neighbours per query [N]."""
        return self.mask.sum(dim=1)


def _cell_keys(cells: Tensor) -> Tensor:
    """Integer cells [..., 3] -> one int64 key [...] per cell."""
    c = cells + _CELL_OFFSET
    return (c[..., 0] << (2 * _CELL_BITS)) | (c[..., 1] << _CELL_BITS) | c[..., 2]


def _canonical_order(points: Tensor, keys: Tensor) -> Tensor:
    """Permutation sorting points by cell key, then x, y, z: independent of the input order."""
    order = torch.arange(points.shape[0], device=points.device)
    for column in (points[:, 2], points[:, 1], points[:, 0], keys):
        order = order[torch.sort(column[order], stable=True).indices]
    return order


def radius_neighbors(
    queries: Tensor,
    points: Tensor,
    *,
    radius: float,
    max_neighbors: int = 32,
    backend: Backend = "auto",
) -> Neighbourhood:
    """For every query [N, 3], the points [M, 3] with ||p - q|| <= radius, at most max_neighbors, nearest first."""
    return radius_neighbors_and_hits(queries, points, radius=radius, max_neighbors=max_neighbors, backend=backend,
                                     hits=False)[0]


def radius_neighbors_and_hits(
    queries: Tensor,
    points: Tensor,
    *,
    radius: float,
    max_neighbors: int = 32,
    backend: Backend = "auto",
    hits: bool = True,
) -> tuple[Neighbourhood, Tensor | None]:
    """(radius_neighbors(queries, points), has_neighbor(points, queries) [M] bool or None without ``hits``):
    the compiled search finds both in one pass over the pairs (the fusion's plan needs both)."""
    _check_args(queries, points, radius, max_neighbors)
    if _use_numba(queries, points, backend):
        from vogs_cp_core._neighbors_numba import radius_search

        found = radius_search(_np(queries), _np(points), radius=radius, max_neighbors=max_neighbors)
        if found is not None:
            index, distance, hit = (torch.from_numpy(a) for a in found)
            return Neighbourhood(index, distance, index >= 0), hit if hits else None
    hood = _radius_neighbors_torch(queries, points, radius=radius, max_neighbors=max_neighbors)
    return hood, has_neighbor(points, queries, radius=radius, backend=backend) if hits else None


def _radius_neighbors_torch(queries: Tensor, points: Tensor, *, radius: float, max_neighbors: int) -> Neighbourhood:
    """The reference: every candidate of the 27 cells, sorted by (query, distance, canonical position)."""
    n, device = queries.shape[0], queries.device
    k = max_neighbors
    index = torch.full((n, k), -1, dtype=torch.long, device=device)
    distance = torch.full((n, k), float("inf"), dtype=queries.dtype, device=device)
    if n == 0 or points.shape[0] == 0:
        return Neighbourhood(index, distance, index >= 0)

    queries, points = queries.detach(), points.detach().to(queries.dtype)
    point_keys = _cell_keys(torch.floor(points / radius).long())  # [M]
    order = _canonical_order(points, point_keys)  # [M]
    sorted_keys = point_keys[order]

    offsets = torch.stack(
        torch.meshgrid(*(torch.arange(-1, 2, device=device),) * 3, indexing="ij"), dim=-1
    ).reshape(27, 3)
    query_cells = torch.floor(queries / radius).long()  # [N, 3]
    query_keys = _cell_keys(query_cells[:, None, :] + offsets[None])  # [N, 27]
    start = torch.searchsorted(sorted_keys, query_keys.reshape(-1), right=False)  # [N * 27]
    end = torch.searchsorted(sorted_keys, query_keys.reshape(-1), right=True)
    counts = end - start  # [N * 27]
    total = int(counts.sum())
    if total == 0:
        return Neighbourhood(index, distance, index >= 0)

    # One row per (query, candidate): expand each cell's run [start, end) of sorted points.
    run_first = torch.cumsum(counts, 0) - counts  # [N * 27]
    cell_of = torch.repeat_interleave(torch.arange(counts.shape[0], device=device), counts)  # [C]
    sorted_pos = start[cell_of] + (torch.arange(total, device=device) - run_first[cell_of])  # [C]
    cand_query = cell_of // 27  # [C]
    cand_point = order[sorted_pos]  # [C]
    cand_dist = (points[cand_point] - queries[cand_query]).norm(dim=-1)  # [C]
    keep = cand_dist <= radius
    cand_query, cand_point, cand_dist = cand_query[keep], cand_point[keep], cand_dist[keep]
    sorted_pos = sorted_pos[keep]
    if cand_query.numel() == 0:
        return Neighbourhood(index, distance, index >= 0)

    # Nearest first within each query; equal distances fall back to the canonical point order.
    by = torch.sort(sorted_pos, stable=True).indices
    by = by[torch.sort(cand_dist[by], stable=True).indices]
    by = by[torch.sort(cand_query[by], stable=True).indices]
    cand_query, cand_point, cand_dist = cand_query[by], cand_point[by], cand_dist[by]
    per_query = torch.bincount(cand_query, minlength=n)  # [N]
    first = torch.cumsum(per_query, 0) - per_query
    rank = torch.arange(cand_query.numel(), device=device) - first[cand_query]
    take = rank < k
    index[cand_query[take], rank[take]] = cand_point[take]
    distance[cand_query[take], rank[take]] = cand_dist[take]
    return Neighbourhood(index, distance, index >= 0)


def has_neighbor(queries: Tensor, points: Tensor, *, radius: float, backend: Backend = "auto") -> Tensor:
    """Bool [N]: does query n have at least one point within radius?"""
    _check_args(queries, points, radius, 1)
    if _use_numba(queries, points, backend):
        from vogs_cp_core._neighbors_numba import has_point_within

        found = has_point_within(_np(queries), _np(points), radius=radius)
        if found is not None:
            return torch.from_numpy(found)
    return _radius_neighbors_torch(queries, points, radius=radius, max_neighbors=1).mask[:, 0]


def _check_args(queries: Tensor, points: Tensor, radius: float, max_neighbors: int) -> None:
    if queries.dim() != 2 or queries.shape[-1] != 3 or points.dim() != 2 or points.shape[-1] != 3:
        raise ValueError(
            f"radius_neighbors needs queries [N, 3] and points [M, 3], got {list(queries.shape)} and "
            f"{list(points.shape)}"
        )
    if radius <= 0 or max_neighbors < 1:
        raise ValueError(f"radius must be > 0 and max_neighbors >= 1, got {radius} and {max_neighbors}")


def _use_numba(queries: Tensor, points: Tensor, backend: str) -> bool:
    """Whether the compiled search runs: backend numba (where it cannot, a ValueError), or auto where it can."""
    if backend not in BACKENDS:
        raise ValueError(f"radius_neighbors backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return False
    why_not = None
    if queries.device.type != "cpu" or points.device.type != "cpu":
        why_not = f"runs on the CPU, got {queries.device} and {points.device}"
    elif queries.dtype != torch.float32:
        why_not = f"needs float32 queries, got {queries.dtype}"
    if why_not is not None:
        if backend == "numba":
            raise ValueError(f"radius_neighbors backend 'numba' {why_not}")
        return False
    # Empty sets and non-finite coordinates (whose cells and order the torch version defines) go there.
    return queries.shape[0] > 0 and points.shape[0] > 0 and bool(torch.isfinite(queries).all()) and bool(
        torch.isfinite(points).all())


def _np(t: Tensor):
    return t.detach().to(torch.float32).contiguous().numpy()
