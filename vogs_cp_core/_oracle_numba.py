"""Compiled kernels of the oracle fit (numba, float64, CPU): per-group moments and 3x3 eigen solves.

The torch version in vogs_cp_core.oracle (torch.unique, index_add_ of outer products, batched eigh)
spends about 40 ms on a 65k-point LiDAR sweep, most of a live agent's frame; these kernels do the
same sums in one pass over the points sorted by group and solve each covariance with cyclic Jacobi
rotations, about 10x faster. Groups come out in ascending key order, as torch.unique gives them.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, boundscheck=False)
def group_moments(points, keys):
    """points [N, 3] float64 and keys [N] int64, both sorted by key -> (group keys [G], counts [G],
    means [G, 3], covariances [G, 3, 3]); covariances are the biased (1/n) ones."""
    n = keys.shape[0]
    g = 0
    for i in range(n):
        if i == 0 or keys[i] != keys[i - 1]:
            g += 1
    group_keys = np.empty(g, dtype=np.int64)
    counts = np.zeros(g, dtype=np.int64)
    means = np.zeros((g, 3), dtype=np.float64)
    cov = np.zeros((g, 3, 3), dtype=np.float64)
    j = -1
    start = 0
    for i in range(n + 1):
        if i == n or (i > 0 and keys[i] != keys[i - 1]) or i == 0:
            if j >= 0:
                # Two passes over the group (mean, then centred products): no cancellation.
                m = i - start
                mx = my = mz = 0.0
                for p in range(start, i):
                    mx += points[p, 0]
                    my += points[p, 1]
                    mz += points[p, 2]
                mx /= m
                my /= m
                mz /= m
                sxx = sxy = sxz = syy = syz = szz = 0.0
                for p in range(start, i):
                    dx, dy, dz = points[p, 0] - mx, points[p, 1] - my, points[p, 2] - mz
                    sxx += dx * dx
                    sxy += dx * dy
                    sxz += dx * dz
                    syy += dy * dy
                    syz += dy * dz
                    szz += dz * dz
                counts[j] = m
                means[j, 0], means[j, 1], means[j, 2] = mx, my, mz
                cov[j, 0, 0], cov[j, 1, 1], cov[j, 2, 2] = sxx / m, syy / m, szz / m
                cov[j, 0, 1] = cov[j, 1, 0] = sxy / m
                cov[j, 0, 2] = cov[j, 2, 0] = sxz / m
                cov[j, 1, 2] = cov[j, 2, 1] = syz / m
            if i == n:
                break
            j += 1
            group_keys[j] = keys[i]
            start = i
    return group_keys, counts, means, cov


@numba.njit(cache=True, nogil=True, boundscheck=False)
def sym3_eigh(cov):
    """Symmetric [G, 3, 3] -> (eigenvalues [G, 3] ascending, eigenvectors [G, 3, 3] as columns,
    right-handed so that they form a rotation matrix)."""
    g = cov.shape[0]
    values = np.empty((g, 3), dtype=np.float64)
    vectors = np.empty((g, 3, 3), dtype=np.float64)
    a = np.empty((3, 3), dtype=np.float64)
    v = np.empty((3, 3), dtype=np.float64)
    for k in range(g):
        for r in range(3):
            for c in range(3):
                a[r, c] = cov[k, r, c]
                v[r, c] = 1.0 if r == c else 0.0
        scale = abs(a[0, 0]) + abs(a[1, 1]) + abs(a[2, 2]) + 1e-300
        for _sweep in range(32):
            off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
            if off <= 1e-26 * scale * scale:
                break
            for p, q in ((0, 1), (0, 2), (1, 2)):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                # a <- J^T a J with the rotation J in the (p, q) plane; v <- v J.
                for r in range(3):
                    arp, arq = a[r, p], a[r, q]
                    a[r, p] = c * arp - s * arq
                    a[r, q] = s * arp + c * arq
                for r in range(3):
                    apr, aqr = a[p, r], a[q, r]
                    a[p, r] = c * apr - s * aqr
                    a[q, r] = s * apr + c * aqr
                for r in range(3):
                    vrp, vrq = v[r, p], v[r, q]
                    v[r, p] = c * vrp - s * vrq
                    v[r, q] = s * vrp + c * vrq
        # Sort ascending (three elements: a fixed network of swaps, on scalars: no allocation).
        i0, i1, i2 = 0, 1, 2
        if a[i1, i1] < a[i0, i0]:
            i0, i1 = i1, i0
        if a[i2, i2] < a[i1, i1]:
            i1, i2 = i2, i1
        if a[i1, i1] < a[i0, i0]:
            i0, i1 = i1, i0
        for c, src in enumerate((i0, i1, i2)):
            values[k, c] = a[src, src]
            for r in range(3):
                vectors[k, r, c] = v[r, src]
        det = (
            vectors[k, 0, 0] * (vectors[k, 1, 1] * vectors[k, 2, 2] - vectors[k, 1, 2] * vectors[k, 2, 1])
            - vectors[k, 0, 1] * (vectors[k, 1, 0] * vectors[k, 2, 2] - vectors[k, 1, 2] * vectors[k, 2, 0])
            + vectors[k, 0, 2] * (vectors[k, 1, 0] * vectors[k, 2, 1] - vectors[k, 1, 1] * vectors[k, 2, 0])
        )
        if det < 0.0:
            for r in range(3):
                vectors[k, r, 0] = -vectors[k, r, 0]
    return values, vectors


@numba.njit(cache=True, nogil=True, boundscheck=False)
def cell_keys(points, labels, lo, hi, cell, dims, num_classes):
    """points [N, 3], labels [N] -> (keys [M] int64, rows [M] int64) of the points inside [lo, hi)
    with a label in 1..num_classes-1: key = ((cx * dims1 + cy) * dims2 + cz) * num_classes + label."""
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    rows = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        lab = np.int64(labels[i])
        if lab < 1 or lab > num_classes - 1:
            continue
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        if not (lo[0] <= x < hi[0] and lo[1] <= y < hi[1] and lo[2] <= z < hi[2]):
            continue
        cx = np.int64(math.floor((x - lo[0]) / cell))
        cy = np.int64(math.floor((y - lo[1]) / cell))
        cz = np.int64(math.floor((z - lo[2]) / cell))
        keys[m] = ((cx * dims[1] + cy) * dims[2] + cz) * num_classes + lab
        rows[m] = i
        m += 1
    return keys[:m], rows[:m]


@numba.njit(cache=True, nogil=True, boundscheck=False)
def matrix_to_quaternion(m):
    """Rotation matrices [G, 3, 3] -> unit quaternions [G, 4] (w, x, y, z), w >= 0: Shepperd's method,
    the same branch choice as vogs_cp_core.rotations.r2q."""
    g = m.shape[0]
    out = np.empty((g, 4), dtype=np.float64)
    for k in range(g):
        m00, m11, m22 = m[k, 0, 0], m[k, 1, 1], m[k, 2, 2]
        d0, d1, d2, d3 = m00 + m11 + m22, m00 - m11 - m22, -m00 + m11 - m22, -m00 - m11 + m22
        branch, best = 0, d0
        if d1 > best:
            branch, best = 1, d1
        if d2 > best:
            branch, best = 2, d2
        if d3 > best:
            branch, best = 3, d3
        s = math.sqrt(max(1.0 + best, 1e-12)) * 2.0
        a21, a12 = m[k, 2, 1], m[k, 1, 2]
        a02, a20 = m[k, 0, 2], m[k, 2, 0]
        a10, a01 = m[k, 1, 0], m[k, 0, 1]
        if branch == 0:
            w, x, y, z = s / 4, (a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s
        elif branch == 1:
            w, x, y, z = (a21 - a12) / s, s / 4, (a01 + a10) / s, (a02 + a20) / s
        elif branch == 2:
            w, x, y, z = (a02 - a20) / s, (a01 + a10) / s, s / 4, (a12 + a21) / s
        else:
            w, x, y, z = (a10 - a01) / s, (a02 + a20) / s, (a12 + a21) / s, s / 4
        norm = max(math.sqrt(w * w + x * x + y * y + z * z), 1e-12)
        sign = -1.0 if w < 0 else 1.0
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = sign * w / norm, sign * x / norm, sign * y / norm, sign * z / norm
    return out
