"""Compiled ray casting of the synthetic town (numba, CPU): the hits of scenarios.raycast, bit for bit.

scenarios.raycast (numpy, the reference and test oracle) bounds every box in the sensor's ray
parameterisation, expands the rectangles into (ray, box) pair arrays and slab-tests the pairs in
float32 chunks. These kernels walk the same rectangles box by box and keep the nearest hit as they go,
with no pair arrays. Every float operation is the reference's, in its order and precision (float32
slabs, float64 elsewhere, comparisons with float32 thresholds where numpy's scalar rules put them),
so the rectangles, distances, box indices and normals are equal, not close, and so is every byte the
generator writes (tests/scenarios/test_scenarios_fast_generator.py).

numpy hands ``[N, 3] @ [3, 3]`` products to OpenBLAS, whose kernels sum the three terms with fused
multiply-adds; `rotate` repeats that order with llvm.fma (vogs_cp_core._numba_fma) so that the products here equal numpy's.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from vogs_cp_core._numba_fma import fma64

f32 = np.float32

# Corner m of a box is (sx, sy, sz) * half with sx = -1 for m < 4 (the order of raycast._SIGNS); the 12
# edges join corners as raycast._EDGES does.
_EDGE_A = np.array([0, 2, 4, 6, 0, 1, 4, 5, 0, 1, 2, 3], dtype=np.int64)
_EDGE_B = np.array([1, 3, 5, 7, 2, 3, 6, 7, 4, 5, 6, 7], dtype=np.int64)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def rotate(x, y, z, m, k):
    # Component k of (x, y, z) @ m.T as OpenBLAS's dgemm computes it (checked bit for bit in the tests).
    return fma64(z, m[k, 2], fma64(y, m[k, 1], x * m[k, 0]))


@numba.njit(cache=True, nogil=True, boundscheck=False)
def dot_blas(x, y, z, v):
    # (x, y, z) @ v for a vector v, as OpenBLAS's dgemv sums it: fma(z, v2, fma(x, v0, y * v1)).
    return fma64(z, v[2], fma64(x, v[0], y * v[1]))


@numba.njit(cache=True, nogil=True, boundscheck=False)
def rotate_rows(v, m):
    """v [N, 3] float64, m [3, 3] -> v @ m.T [N, 3] with numpy's (OpenBLAS's) rounding."""
    out = np.empty_like(v)
    for i in range(v.shape[0]):
        for k in range(3):
            out[i, k] = rotate(v[i, 0], v[i, 1], v[i, 2], m, k)
    return out


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _corner(centre, half, c, s, i, m, w, k):
    # Coordinate k in the sensor frame (w [4, 4]) of corner m of box i, as raycast.box_corners and the
    # reference's `corners @ w[:3, :3].T + w[:3, 3]` round it.
    lx = (-1.0 if m < 4 else 1.0) * half[i, 0]
    ly = (-1.0 if (m // 2) % 2 == 0 else 1.0) * half[i, 1]
    lz = (-1.0 if m % 2 == 0 else 1.0) * half[i, 2]
    x = c * lx - s * ly + centre[i, 0]
    y = s * lx + c * ly + centre[i, 1]
    z = lz + centre[i, 2]
    return rotate(x, y, z, w, k) + w[k, 3]


@numba.njit(cache=True, nogil=True, boundscheck=False)
def pinhole_rects(centre, half, yaw, world_to_cam, fx, fy, cx, cy, width, height, near):
    """Per box, the pixel rectangle of raycast.pinhole_pairs: (first row [B], rows [B], first column [B],
    columns [B]), int64; ray = row * width + column."""
    n = centre.shape[0]
    a0, na = np.zeros(n, np.int64), np.zeros(n, np.int64)
    b0, nb = np.zeros(n, np.int64), np.zeros(n, np.int64)
    pts = np.empty((8, 3))
    for i in range(n):
        c, s = math.cos(yaw[i]), math.sin(yaw[i])
        for m in range(8):
            for k in range(3):
                pts[m, k] = _corner(centre, half, c, s, i, m, world_to_cam, k)
        umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
        seen = False
        for e in range(20):
            if e < 8:
                x, y, z = pts[e, 0], pts[e, 1], pts[e, 2]
                if not z >= near:
                    continue
            else:
                pa, pb = _EDGE_A[e - 8], _EDGE_B[e - 8]
                za, zb = pts[pa, 2], pts[pb, 2]
                if not (za - near) * (zb - near) < 0:
                    continue
                f = (near - za) / (zb - za)
                x = pts[pa, 0] + f * (pts[pb, 0] - pts[pa, 0])
                y = pts[pa, 1] + f * (pts[pb, 1] - pts[pa, 1])
                z = za + f * (zb - za)
            seen = True
            u = fx * x / z + cx
            v = fy * y / z + cy
            umin, umax = min(umin, u), max(umax, u)
            vmin, vmax = min(vmin, v), max(vmax, v)
        if not seen:
            continue
        u0 = min(max(math.ceil(umin - 0.5) - 1.0, 0.0), width - 1.0)
        u1 = min(max(math.floor(umax - 0.5) + 1.0, -1.0), width - 1.0)
        v0 = min(max(math.ceil(vmin - 0.5) - 1.0, 0.0), height - 1.0)
        v1 = min(max(math.floor(vmax - 0.5) + 1.0, -1.0), height - 1.0)
        a0[i], na[i] = np.int64(v0), np.int64(max(v1 - v0 + 1.0, 0.0))
        b0[i], nb[i] = np.int64(u0), np.int64(max(u1 - u0 + 1.0, 0.0))
    return a0, na, b0, nb


@numba.njit(cache=True, nogil=True, boundscheck=False)
def spherical_rects(centre, half, yaw, world_to_sensor, elevations, n_azimuth, max_range):
    """Per box, the (elevation row, azimuth column) rectangle of raycast.spherical_pairs: (first row,
    rows, first column, columns) [B] int64; columns wrap (ray = row * n_azimuth + column mod n_azimuth)."""
    n = centre.shape[0]
    a0, na = np.zeros(n, np.int64), np.zeros(n, np.int64)
    b0, nb = np.zeros(n, np.int64), np.zeros(n, np.int64)
    w = world_to_sensor
    turn = math.atan2(w[1, 0], w[0, 0])
    step = 2 * np.pi / n_azimuth
    az, cs = np.empty(8), np.empty(3)
    for i in range(n):
        for k in range(3):
            cs[k] = rotate(centre[i, 0], centre[i, 1], centre[i, 2], w, k) + w[k, 3]
        c, s = math.cos(yaw[i] + turn), math.sin(yaw[i] + turn)
        ox, oy = -cs[0], -cs[1]
        q0 = abs(c * ox + s * oy) - half[i, 0]
        q1 = abs(-s * ox + c * oy) - half[i, 1]
        inside = q0 < 0 and q1 < 0
        m0, m1 = max(q0, 0.0), max(q1, 0.0)
        dmin = math.sqrt(m0 * m0 + m1 * m1)
        if not dmin <= max_range:
            continue
        cw, sw = math.cos(yaw[i]), math.sin(yaw[i])
        dmax = -np.inf
        for m in range(8):
            x = _corner(centre, half, cw, sw, i, m, w, 0)
            y = _corner(centre, half, cw, sw, i, m, w, 1)
            dmax = max(dmax, math.sqrt(x * x + y * y))
            az[m] = math.atan2(y, x)
        zlo, zhi = cs[2] - half[i, 2], cs[2] + half[i, 2]
        el_hi = (math.atan2(zhi, dmin) if zhi >= 0 else math.atan2(zhi, dmax)) + 2e-3
        el_lo = (math.atan2(zlo, dmin) if zlo <= 0 else math.atan2(zlo, dmax)) - 2e-3
        r0, r1 = 0, 0  # np.searchsorted left of el_lo and right of el_hi, in the ascending elevations
        while r0 < elevations.shape[0] and elevations[r0] < el_lo:
            r0 += 1
        while r1 < elevations.shape[0] and elevations[r1] <= el_hi:
            r1 += 1
        ac = math.atan2(cs[1], cs[0])
        lo, hi = np.inf, -np.inf
        for m in range(8):
            d = (az[m] - ac + np.pi) % (2 * np.pi) - np.pi
            lo, hi = min(lo, d), max(hi, d)
        j0 = np.int64(math.floor((ac + lo + np.pi) / step - 0.5)) - 1
        nc = np.int64(math.floor((ac + hi + np.pi) / step - 0.5)) + 2 - j0
        if inside:
            j0, nc = 0, n_azimuth
        a0[i], na[i] = r0, max(r1 - r0, 0)
        b0[i], nb[i] = j0, min(nc, n_azimuth)
    return a0, na, b0, nb


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _slab(d, o, h, t_near, t_far):
    # One slab of the float32 box test; numpy's `abs(d) < 1e-9` compares in float32 (NEP 50).
    if abs(d) < f32(1e-9):
        d = f32(1e-9)
    inv = f32(1.0) / d
    t1 = (-h - o) * inv
    t2 = (h - o) * inv
    return max(t_near, min(t1, t2)), min(t_far, max(t1, t2))


@numba.njit(cache=True, nogil=True, boundscheck=False)
def cast_rects(centre, half, yaw, origin, dirs, a0, na, b0, nb, width, max_range):
    """Nearest hit of rays (origin [3], unit dirs [R, 3]) among each box's rectangle of rays and the
    ground plane z = 0, as raycast.cast: -> (t [R] float64, inf for none; box [R] int64, -1 for ground
    or none). Ties go to the higher box index, as the reference's last-write-wins assignment does."""
    n_rays = dirs.shape[0]
    best, box = np.empty(n_rays, f32), np.empty(n_rays, np.int64)
    lo, hi = f32(1e-3), f32(max_range)
    dx, dy, dz = np.empty(n_rays, f32), np.empty(n_rays, f32), np.empty(n_rays, f32)
    for r in range(n_rays):
        best[r], box[r] = np.inf, -1
        dx[r], dy[r], dz[r] = f32(dirs[r, 0]), f32(dirs[r, 1]), f32(dirs[r, 2])
    for i in range(centre.shape[0]):
        if na[i] == 0 or nb[i] == 0:
            continue
        c, s = f32(math.cos(yaw[i])), f32(math.sin(yaw[i]))
        rx, ry, rz = f32(origin[0] - centre[i, 0]), f32(origin[1] - centre[i, 1]), f32(origin[2] - centre[i, 2])
        o0, o1, o2 = c * rx + s * ry, -s * rx + c * ry, rz
        h0, h1, h2 = f32(half[i, 0]), f32(half[i, 1]), f32(half[i, 2])
        for a in range(a0[i], a0[i] + na[i]):
            for b in range(b0[i], b0[i] + nb[i]):
                ray = a * width + b % width
                ux, uy, uz = dx[ray], dy[ray], dz[ray]
                t_near, t_far = f32(-np.inf), f32(np.inf)
                t_near, t_far = _slab(c * ux + s * uy, o0, h0, t_near, t_far)
                t_near, t_far = _slab(-s * ux + c * uy, o1, h1, t_near, t_far)
                t_near, t_far = _slab(uz, o2, h2, t_near, t_far)
                if t_near <= t_far and t_near > lo and t_near < hi and t_near <= best[ray]:
                    best[ray] = t_near
                    box[ray] = i
    t = np.empty(n_rays)
    for r in range(n_rays):
        t_ground = -origin[2] / dirs[r, 2] if dirs[r, 2] < -1e-6 else np.inf
        if t_ground < best[r] and t_ground < max_range:
            t[r] = t_ground
            box[r] = -1
        else:
            t[r] = best[r]
    return t, box


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _sign(x):
    # np.sign: +0.0 for either zero
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def cos_sin(yaw):
    """yaw [B] -> (cos [B], sin [B]), for `hit_frame`."""
    c, s = np.empty_like(yaw), np.empty_like(yaw)
    for i in range(yaw.shape[0]):
        c[i], s[i] = math.cos(yaw[i]), math.sin(yaw[i])
    return c, s


@numba.njit(cache=True, nogil=True, boundscheck=False)
def hit_frame(centre, half, cos_yaw, sin_yaw, b, px, py, pz):
    # World normal and box-local point of hit (px, py, pz) on box b, as raycast.hit_normals:
    # -> (n0, n1, n2, l0, l1, l2, axis of the face normal in the box frame).
    qx, qy, qz = px - centre[b, 0], py - centre[b, 1], pz - centre[b, 2]
    c, s = cos_yaw[b], sin_yaw[b]
    l0, l1, l2 = c * qx + s * qy, -s * qx + c * qy, qz
    r0 = abs(l0) / max(half[b, 0], 1e-6)
    r1 = abs(l1) / max(half[b, 1], 1e-6)
    r2 = abs(l2) / max(half[b, 2], 1e-6)
    axis = 0
    if r1 > r0:
        axis = 1
    if r2 > max(r0, r1):
        axis = 2
    m0 = _sign(l0) if axis == 0 else 0.0
    m1 = _sign(l1) if axis == 1 else 0.0
    m2 = _sign(l2) if axis == 2 else 0.0
    return c * m0 - s * m1, s * m0 + c * m1, m2, l0, l1, l2, axis
