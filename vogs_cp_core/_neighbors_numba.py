"""The compiled radius-neighbour search (numba, float32, CPU): the result of the torch version in
vogs_cp_core.neighbors to the bit, without its sorts of every candidate.

The same voxel hash: points in cells of edge ``radius``, put in the same canonical order (cell, then
x, y, z, then input position), with one run-start per cell of the points' cell box instead of a sorted
key array (three cells along z are one run, so a query looks up 9 runs, no binary search). Every query
scans the points of the 3 x 3 x 3 cells around its own, keeps those within ``radius`` and inserts them
into a nearest-first list of at most ``max_neighbors``, equal distances in canonical order. The
arithmetic is the torch version's: cells are floor(p / radius) in float32, and a distance is
sqrt(fma(dz, dz, fma(dy, dy, dx * dx))) in float32, as torch's vectorised CPU norm kernel computes
``Tensor.norm(dim=-1)`` over 3 values (its AVX2 and AVX-512 builds; checked bit for bit on 2M random
differences), so distances, ties and the ``<= radius`` test agree exactly.
One task per call: the search is about a millisecond at the fusion's sizes.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from vogs_cp_core._numba_fma import fma32

_CELL_BITS = 20  # as vogs_cp_core.neighbors
_CELL_OFFSET = 1 << (_CELL_BITS - 1)


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _key(cx, cy, cz):
    return ((cx + _CELL_OFFSET) << (2 * _CELL_BITS)) | ((cy + _CELL_OFFSET) << _CELL_BITS) | (cz + _CELL_OFFSET)


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _cell(x, radius):
    return np.int64(math.floor(x / radius))


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _before(points, i, j):
    # Does point i come before point j of the same cell: x, then y, then z, then input position.
    for a in range(3):
        if points[i, a] != points[j, a]:
            return points[i, a] < points[j, a]
    return i < j


@numba.njit(cache=True, nogil=True, boundscheck=False)
def build(points, radius, max_cells):
    """The hash of points [M, 3] float32 (radius float32): (order [M] int64, the canonical order: cell
    key, then x, y, z, then input position; lo [3] int64, the smallest cell; dims [3] int64, the cell
    box's size; start [X * Y * Z + 1] int64, where each cell's run begins in order). Returns dims 0 when
    the box has more than max_cells cells or a cell lies outside the keys' range (the caller then uses
    the torch version)."""
    m = points.shape[0]
    cells = np.empty((m, 3), dtype=np.int64)
    lo = np.full(3, np.iinfo(np.int64).max, dtype=np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, dtype=np.int64)
    for i in range(m):
        for a in range(3):
            c = _cell(points[i, a], radius)
            cells[i, a] = c
            lo[a] = min(lo[a], c)
            hi[a] = max(hi[a], c)
    dims = np.zeros(3, dtype=np.int64)
    order = np.empty(0, dtype=np.int64)
    start = np.empty(0, dtype=np.int64)
    n_cells = 1
    for a in range(3):
        if lo[a] < -_CELL_OFFSET + 1 or hi[a] >= _CELL_OFFSET - 1:
            return order, lo, dims, start
        n_cells *= hi[a] - lo[a] + 1
        if n_cells > max_cells:
            return order, lo, dims, start
    for a in range(3):
        dims[a] = hi[a] - lo[a] + 1
    # Within the box, the dense cell index orders cells as their keys do.
    dense = np.empty(m, dtype=np.int64)
    for i in range(m):
        dense[i] = ((cells[i, 0] - lo[0]) * dims[1] + cells[i, 1] - lo[1]) * dims[2] + cells[i, 2] - lo[2]
    order = np.argsort(dense, kind="mergesort")
    # Runs of one cell: a few points each, put in canonical order by insertion.
    run = 0
    for i in range(1, m + 1):
        if i == m or dense[order[i]] != dense[order[run]]:
            for t in range(run + 1, i):
                j = order[t]
                u = t
                while u > run and _before(points, j, order[u - 1]):
                    order[u] = order[u - 1]
                    u -= 1
                order[u] = j
            run = i
    start = np.zeros(n_cells + 1, dtype=np.int64)
    for i in range(m):
        start[dense[i] + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    return order, lo, dims, start


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _column(lo, dims, start, cx, cy, cz):
    # The sorted positions [first, last) of the cells (cx, cy, cz - 1 .. cz + 1); empty outside the box.
    x, y = cx - lo[0], cy - lo[1]
    z0, z1 = max(cz - 1 - lo[2], 0), min(cz + 1 - lo[2], dims[2] - 1)
    if x < 0 or x >= dims[0] or y < 0 or y >= dims[1] or z0 > z1:
        return 0, 0
    base = (x * dims[1] + y) * dims[2]
    return start[base + z0], start[base + z1 + 1]


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _distance(points, j, qx, qy, qz):
    dx = points[j, 0] - qx
    dy = points[j, 1] - qy
    dz = points[j, 2] - qz
    return np.float32(math.sqrt(fma32(dz, dz, fma32(dy, dy, dx * dx))))


@numba.njit(cache=True, nogil=True, boundscheck=False)
def search(queries, points, radius, order, lo, dims, start, index, distance, hit):
    """For every query [N, 3]: its points [M, 3] within radius, nearest first (ties in canonical order),
    written into index [N, K] int64 and distance [N, K] float32 (prefilled with -1 and inf); order, lo,
    dims, start: build's hash of the points. hit [M] bool (prefilled False) <- has point m a query within
    radius, found or not among that query's K nearest: any_within's answer with the roles swapped (the
    same cells are scanned either way, and fl(a - b) = -fl(b - a) gives the same distance), so the
    fusion's two searches are one."""
    k_max = index.shape[1]
    best_pos = np.empty(k_max, dtype=np.int64)
    for q in range(queries.shape[0]):
        qx, qy, qz = queries[q, 0], queries[q, 1], queries[q, 2]
        cx, cy, cz = _cell(qx, radius), _cell(qy, radius), _cell(qz, radius)
        count = 0
        for ox in range(-1, 2):
            for oy in range(-1, 2):
                first, last = _column(lo, dims, start, cx + ox, cy + oy, cz)
                for pos in range(first, last):
                    d = _distance(points, order[pos], qx, qy, qz)
                    if d <= radius:
                        hit[order[pos]] = True
                    if d <= radius and (count < k_max or d < distance[q, k_max - 1] or (
                            d == distance[q, k_max - 1] and pos < best_pos[k_max - 1])):
                        # Insert (d, pos) into the sorted list, dropping its last entry when full.
                        at = min(count, k_max - 1)
                        while at > 0 and (distance[q, at - 1] > d or (
                                distance[q, at - 1] == d and best_pos[at - 1] > pos)):
                            distance[q, at] = distance[q, at - 1]
                            best_pos[at] = best_pos[at - 1]
                            at -= 1
                        distance[q, at] = d
                        best_pos[at] = pos
                        count = min(count + 1, k_max)
        for i in range(count):
            index[q, i] = order[best_pos[i]]


@numba.njit(cache=True, nogil=True, boundscheck=False)
def any_within(queries, points, radius, order, lo, dims, start, out):
    """out [N] bool <- has query n a point within radius (search's test, stopping at the first)."""
    for q in range(queries.shape[0]):
        qx, qy, qz = queries[q, 0], queries[q, 1], queries[q, 2]
        cx, cy, cz = _cell(qx, radius), _cell(qy, radius), _cell(qz, radius)
        found = False
        for ox in range(-1, 2):
            for oy in range(-1, 2):
                first, last = _column(lo, dims, start, cx + ox, cy + oy, cz)
                for pos in range(first, last):
                    if _distance(points, order[pos], qx, qy, qz) <= radius:
                        found = True
                        break
                if found:
                    break
            if found:
                break
        out[q] = found


MAX_CELLS = 1 << 22  # the cell box of the hash (32 MiB of run starts); larger boxes go to the torch version


def radius_search(queries: np.ndarray, points: np.ndarray, *, radius: float, max_neighbors: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """neighbors.radius_neighbors by the compiled kernel: (index [N, K] int64, distance [N, K] float32,
    hit [M] bool: has_point_within(points, queries)) for finite float32 queries [N, 3] and points [M, 3]
    (M >= 1), or None where the points' cell box is too large for the hash."""
    r = np.float32(radius)
    order, lo, dims, start = build(points, r, MAX_CELLS)
    if dims[0] == 0:
        return None
    index = np.full((queries.shape[0], max_neighbors), -1, dtype=np.int64)
    distance = np.full((queries.shape[0], max_neighbors), np.inf, dtype=np.float32)
    hit = np.zeros(points.shape[0], dtype=np.bool_)
    search(queries, points, r, order, lo, dims, start, index, distance, hit)
    return index, distance, hit


def has_point_within(queries: np.ndarray, points: np.ndarray, *, radius: float) -> np.ndarray | None:
    """neighbors.has_neighbor by the compiled kernel: bool [N] for finite float32 queries [N, 3] and
    points [M, 3] (M >= 1), or None where the points' cell box is too large for the hash."""
    r = np.float32(radius)
    order, lo, dims, start = build(points, r, MAX_CELLS)
    if dims[0] == 0:
        return None
    out = np.zeros(queries.shape[0], dtype=np.bool_)
    any_within(queries, points, r, order, lo, dims, start, out)
    return out


def warm_up() -> None:
    """Compile (or load from the cache) the kernels, with the argument types of neighbors' calls."""
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], dtype=np.float32)
    radius_search(points, points, radius=0.4, max_neighbors=2)
    has_point_within(points, points, radius=0.4)
