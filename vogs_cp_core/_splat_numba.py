"""The compiled forward kernel of splatting (numba, float32, CPU, no autograd).

Same sums as the torch backend of vogs_cp_core.splatting, computed by a loop that, for each Gaussian and
each (x, y) column of its cube, solves the quadratic q(z) <= radius_sigmas^2 for the z range inside the
ellipsoid and evaluates exp only there. The grid is split into x slabs, one task per slab, so threads
never write to the same voxel; inside a voxel the Gaussians always add up in one order, so the result
does not depend on the thread count. Channels are padded to 16 floats (one 64-byte line per voxel).
The splat loops are compiled with numba's numpy error model: no zero-division test per division (every
divisor is a voxel size or an entry of a positive-definite precision or covariance; splat refuses
scales <= 0), the same values.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading

import numba
import numpy as np
import torch
from torch import Tensor

from vogs_cp_core.gaussians import NUM_CLASSES, OCCUPANCY_CLAMP, Gaussians
from vogs_cp_core.grid import VoxelGrid


def use_workqueue_threading() -> None:
    """Select numba's workqueue threading layer; called before the first parallel kernel runs.

    numba's default OpenMP layer loads a second OpenMP runtime beside torch's; once it has run, every
    later torch op in the process ran about 100x slower here (a metric update: 0.3 ms -> 40 ms), and
    the kernel itself 10x slower. The workqueue layer has no OpenMP. It must not be entered from two
    threads at once: with one thread (torch.get_num_threads() == 1, as in every agent process) the
    serial kernel runs, which any number of Python threads may call. A user's NUMBA_THREADING_LAYER wins.
    """
    if "NUMBA_THREADING_LAYER" not in os.environ:
        numba.config.THREADING_LAYER = "workqueue"


# Chosen at import, before any parallel kernel of the package is compiled or loaded from the cache:
# numba starts its threading layer then, not at the first launch (a layer chosen later came too late,
# the OpenMP pool was up and torch.get_num_threads() had gone from 1 to 2 in every agent).
use_workqueue_threading()

LANES = 16  # padded channel count of the accumulator
_Q_RECURRENCE = np.float32(50.0)  # the largest q at which a column's weights start their recurrence (_column)


def slp_enabled() -> bool:
    """Whether the splat kernels are compiled with LLVM's SLP vectorizer (numba leaves it off since its
    0.57 for miscompilations seen elsewhere): VOGS_CP_NUMBA_SLP=0 turns it off. The tests hold the
    kernels so compiled to the torch and reference backends."""
    return os.environ.get("VOGS_CP_NUMBA_SLP", "1") != "0"


class _SlpKernel:
    """A numba dispatcher whose first call, which compiles the kernel or loads it from numba's cache,
    runs with SLP vectorization on (slp_enabled) and no other compilation beside it: numba reads the
    flag while it optimises a library, and its compiler lock is re-entrant. Later calls go straight
    through. numba's cache does not record the flag: code cached by a process run with
    VOGS_CP_NUMBA_SLP=0 is what later processes load, so give such a run its own NUMBA_CACHE_DIR."""

    def __init__(self, dispatcher) -> None:
        self.dispatcher = dispatcher
        self._ready = False

    def __call__(self, *args):
        if self._ready or not slp_enabled():
            return self.dispatcher(*args)
        from numba.core.compiler_lock import global_compiler_lock

        with global_compiler_lock:
            before = numba.config.SLP_VECTORIZE
            numba.config.SLP_VECTORIZE = 1
            try:
                out = self.dispatcher(*args)
            finally:
                numba.config.SLP_VECTORIZE = before
        self._ready = True
        return out
# A column of the ellipsoid support of at most this many voxels is scanned voxel by voxel (the centre
# test decides); a taller one first solves for its z range. On the default grid (8 voxels high) every
# column is scanned: solving cost more than the voxels it spared (bench/splat.py, `z_scan` 0 against 8).
Z_SCAN = 8
_PARALLEL_LOCK = threading.Lock()  # the workqueue layer runs one parallel kernel at a time
f32 = np.float32
f64 = np.float64
_ZERO, _ONE, half, two, four = f32(0.0), f32(1.0), f32(0.5), f32(2.0), f32(4.0)


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always", error_model="numpy")
def _z_range(b, c, pzz, inv_2a, mz, za, zb, vmin_z, vsize_z, q_max, truncate):
    # The z range of a column's cube [za, zb] that can lie inside the ellipsoid q(z) = c + dz (b + pzz dz)
    # <= q_max (empty, za > zb, when none does): dz = vmin + (z + 1/2) size - mz inside
    # [(-b - root), (-b + root)] / (2 pzz).
    if not truncate:
        return za, zb
    disc = b * b - four * pzz * (c - q_max)
    if disc < 0:
        return 1, 0
    root = math.sqrt(disc)
    z_lo = ((-b - root) * inv_2a + mz - vmin_z) / vsize_z - half
    z_hi = ((-b + root) * inv_2a + mz - vmin_z) / vsize_z - half
    return max(za, int(math.floor(z_lo))), min(zb, int(math.ceil(z_hi)))


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always", error_model="numpy")
def _axis_range(centre, half_width, vmin_a, vsize_a, a_lo, a_hi):
    # The voxels a of [a_lo, a_hi] whose centre vmin + (a + 1/2) size may lie within half_width of
    # centre (floor and ceil keep a voxel of slack on each side, so rounding never drops one).
    lo = (centre - half_width - vmin_a) / vsize_a - 0.5
    hi = (centre + half_width - vmin_a) / vsize_a - 0.5
    return max(a_lo, int(math.floor(lo))), min(a_hi, int(math.ceil(hi)))


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always", error_model="numpy")
def _y_range(dx, my, sxx, sxy, syy, q_max, vmin_y, vsize_y, ya, yb):
    # The ellipsoid's shadow on the xy plane is the ellipse of the marginal covariance [[sxx, sxy],
    # [sxy, syy]]: at offset dx its dy lie within sqrt(det (q_max sxx - dx^2)) / sxx of sxy dx / sxx.
    # Computed from the covariance in float64, so a thin Gaussian (an ill-conditioned precision)
    # loses nothing; where the row misses the ellipse only the slack voxels are left to the test.
    det = max(sxx * syy - sxy * sxy, 0.0)
    rad = max(det * (q_max * sxx - dx * dx), 0.0)
    return _axis_range(my + sxy / sxx * dx, math.sqrt(rad) / sxx, vmin_y, vsize_y, ya, yb)


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always", error_model="numpy")
def _lanes(row):
    # A Gaussian's 16 pair coefficients as values, not an array: see _add_lanes.
    return (row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7],
            row[8], row[9], row[10], row[11], row[12], row[13], row[14], row[15])


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always", error_model="numpy")
def _add_lanes(voxel, w, cf):
    # voxel[0:16] += w * cf, written out over values: as a loop over an array of coefficients its loads
    # may alias the voxel's stores, and every lane stayed scalar; written out, the SLP vectorizer
    # (_SlpKernel) makes it two 8-wide multiply-adds.
    c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12, c13, c14, c15 = cf
    voxel[0] += w * c0
    voxel[1] += w * c1
    voxel[2] += w * c2
    voxel[3] += w * c3
    voxel[4] += w * c4
    voxel[5] += w * c5
    voxel[6] += w * c6
    voxel[7] += w * c7
    voxel[8] += w * c8
    voxel[9] += w * c9
    voxel[10] += w * c10
    voxel[11] += w * c11
    voxel[12] += w * c12
    voxel[13] += w * c13
    voxel[14] += w * c14
    voxel[15] += w * c15


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always", error_model="numpy")
def _column(column, za, zb, c, b, pzz, step_ratio, mz, vmin_z, vsize_z, q_limit, cf, op, log_channel, clamp):
    # One (x, y) column's voxels za..zb: q(z) = c + dz (b + pzz dz) against q_limit, then the 16 lanes and,
    # with log_channel >= 0, the probabilistic channel. Inlined, so a literal -1 removes that test from
    # the loop (the kernel was 1.14x slower with it there).
    # A column's weights exp(-q / 2) take two exps, not one per voxel: q is quadratic in z, so from the
    # first voxel inside the support with q <= _Q_RECURRENCE on, w(z + 1) = w(z) r(z) and r(z + 1) =
    # r(z) step_ratio, with step_ratio = exp(-pzz vsize_z^2) (the Gaussian's). There w >= exp(-25) and r
    # below its inverse, so nothing overflows, and w only shrinks past the Gaussian's centre; the k-th
    # step's weight has rounded about k^2 / 2 times (2e-6 relative on the default grid's 8 voxels).
    # Past that first voxel every voxel of the column adds w, or 0 where it fails the test (x + 0 w is x,
    # so the sums are those of a loop that skips it): no branch to mispredict where the ellipsoid's
    # boundary crosses the column (1.05-1.1x on the learned encoder's Gaussians).
    # The voxel index goes along as a float too (zf, exact: an integer below 2^24), so the loops convert
    # no integer per voxel (the same dz to the bit as f32(z)).
    z, zf = za, f32(za)
    q, dz = _ZERO, _ZERO
    while z <= zb:  # the first voxel inside
        dz = vmin_z + (zf + half) * vsize_z - mz
        q = c + dz * (b + pzz * dz)
        if q <= q_limit:
            break
        z += 1
        zf += _ONE
    if z > zb:
        return
    w = f32(math.exp(-half * q))
    if q > _Q_RECURRENCE:  # (the cube support's far corners, where w could underflow: one exp a voxel)
        _column_exp(column, z, zb, c, b, pzz, step_ratio, mz, vmin_z, vsize_z, q_limit, cf, op, log_channel, clamp)
        return
    r = f32(math.exp(-half * vsize_z * (b + pzz * (two * dz + vsize_z))))  # exp(-(q(z + 1) - q(z)) / 2)
    _add_lanes(column[z], w, cf)
    if log_channel >= 0:
        column[z, log_channel] += f32(math.log1p(-min(op * w, clamp)))
    for zz in range(z + 1, zb + 1):
        zf += _ONE
        dz = vmin_z + (zf + half) * vsize_z - mz
        q = c + dz * (b + pzz * dz)
        w *= r
        r *= step_ratio
        inside = q <= q_limit
        _add_lanes(column[zz], w if inside else _ZERO, cf)
        if log_channel >= 0 and inside:
            column[zz, log_channel] += f32(math.log1p(-min(op * w, clamp)))


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always", error_model="numpy")
def _column_exp(column, za, zb, c, b, pzz, step_ratio, mz, vmin_z, vsize_z, q_limit, cf, op, log_channel, clamp):
    # A column that enters its support at q > _Q_RECURRENCE (the cube support only): one exp a voxel
    # until a voxel with q <= _Q_RECURRENCE starts the recurrence, as _column's.
    started = False
    w, r = _ZERO, _ZERO
    for z in range(za, zb + 1):
        dz = vmin_z + (f32(z) + half) * vsize_z - mz
        q = c + dz * (b + pzz * dz)
        if started:
            w *= r
            r *= step_ratio
        if q > q_limit:
            continue
        if not started:
            w = f32(math.exp(-half * q))
            if q <= _Q_RECURRENCE:
                started = True
                r = f32(math.exp(-half * vsize_z * (b + pzz * (two * dz + vsize_z))))
        _add_lanes(column[z], w, cf)
        if log_channel >= 0:
            column[z, log_channel] += f32(math.log1p(-min(op * w, clamp)))


@numba.njit(cache=True, nogil=True, boundscheck=False, error_model="numpy")
def _slab(x0, x1, means, prec, cov, coef, opac, lo, hi, vmin, vsize, q_max, truncate, z_scan, log_channel, clamp,
          out):
    # The sums of every Gaussian over the voxels with x in [x0, x1]. With truncate the x and z loops
    # cover the ellipsoid's bounding box (its extent along an axis is sqrt(q_max Sigma_aa)) and, per x,
    # the y loop its shadow's y range; a column whose z range is taller than z_scan solves for its own. Same pairs, in the same order, whichever range is looped.
    # The voxel loop has one test (q against q_limit, infinite for the cube support); the probabilistic
    # channel's test is folded out of the additive columns (_column).
    n = means.shape[0]
    q_limit = q_max if truncate else f32(np.inf)
    for i in range(n):
        xa, xb = max(lo[i, 0], x0), min(hi[i, 0], x1)
        mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
        sxx, sxy, syy = cov[i, 0], cov[i, 1], cov[i, 2]
        z_lo, z_hi = lo[i, 2], hi[i, 2]
        if truncate:
            xa, xb = _axis_range(f64(mx), math.sqrt(q_max * sxx), f64(vmin[0]), f64(vsize[0]), xa, xb)
            z_lo, z_hi = _axis_range(f64(mz), math.sqrt(q_max * cov[i, 3]), f64(vmin[2]), f64(vsize[2]), z_lo, z_hi)
        if xa > xb or z_lo > z_hi:
            continue
        pxx, pxy, pxz = prec[i, 0], prec[i, 1], prec[i, 2]
        pyy, pyz, pzz = prec[i, 3], prec[i, 4], prec[i, 5]
        inv_2a = half / pzz
        step_ratio = f32(math.exp(-pzz * vsize[2] * vsize[2]))
        solve_z = truncate and z_hi - z_lo + 1 > z_scan
        cf, op = _lanes(coef[i]), opac[i]
        for x in range(xa, xb + 1):
            dx = vmin[0] + (f32(x) + half) * vsize[0] - mx
            ya, yb = lo[i, 1], hi[i, 1]
            if truncate:
                ya, yb = _y_range(f64(dx), f64(my), sxx, sxy, syy, f64(q_max), f64(vmin[1]), f64(vsize[1]), ya, yb)
            for y in range(ya, yb + 1):
                dy = vmin[1] + (f32(y) + half) * vsize[1] - my
                b = two * (pxz * dx + pyz * dy)
                c = pxx * dx * dx + two * pxy * dx * dy + pyy * dy * dy
                za, zb = z_lo, z_hi
                if solve_z:
                    za, zb = _z_range(b, c, pzz, inv_2a, mz, za, zb, vmin[2], vsize[2], q_max, truncate)
                if log_channel < 0:  # the same column with the channel test folded away
                    _column(out[x, y], za, zb, c, b, pzz, step_ratio, mz, vmin[2], vsize[2], q_limit, cf, op, -1, clamp)
                else:
                    _column(out[x, y], za, zb, c, b, pzz, step_ratio, mz, vmin[2], vsize[2], q_limit, cf, op, log_channel, clamp)


@numba.njit(cache=True, parallel=True, nogil=True, boundscheck=False, error_model="numpy")
def kernel(means, prec, cov, coef, opac, lo, hi, vmin, vsize, q_max, truncate, z_scan, log_channel, clamp, slabs,
           out):
    # means [P, 3], prec [P, 6] (xx xy xz yy yz zz), coef [P, 16], opac [P] float32; cov [P, 4] (xx xy yy zz)
    # float64; lo, hi [P, 3] int32 inclusive cube bounds; slabs [S + 1] int64 x boundaries; out [X, Y, Z, 16].
    for s in numba.prange(slabs.shape[0] - 1):
        _slab(slabs[s], slabs[s + 1] - 1, means, prec, cov, coef, opac, lo, hi, vmin, vsize, q_max, truncate,
              z_scan, log_channel, clamp, out)
    return out


@numba.njit(cache=True, nogil=True, boundscheck=False, error_model="numpy")
def kernel_serial(means, prec, cov, coef, opac, lo, hi, vmin, vsize, q_max, truncate, z_scan, log_channel, clamp,
                  slabs, out):
    # The one-thread kernel: no threading layer, so two Python threads may run it at once.
    _slab(slabs[0], slabs[-1] - 1, means, prec, cov, coef, opac, lo, hi, vmin, vsize, q_max, truncate, z_scan,
          log_channel, clamp, out)
    return out


_SLP_KERNEL, _SLP_KERNEL_SERIAL = _SlpKernel(kernel), _SlpKernel(kernel_serial)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def prepare(means, scales, rots, opac, sem, vmin, vsize, shape, radius_sigmas, probabilistic, lo, hi, prec, cov,
            coef):
    """Per Gaussian, computed in float64: the clipped cube bounds lo, hi [P, 3] (as splat.cube_bounds), the
    precision entries prec [P, 6] (as splat.precision6), the covariance entries xx, xy, yy, zz cov [P, 4]
    (the ellipsoid's extent in x, y and z) and the pair coefficients coef [P, 16] (as
    splat.pair_coefficients), each stored in its array's dtype (the kernel's: prec and coef float32, cov
    float64); the torch versions of these took longer than the kernel itself."""
    n = means.shape[0]
    for i in range(n):
        w, x, y, z = f64(rots[i, 0]), f64(rots[i, 1]), f64(rots[i, 2]), f64(rots[i, 3])
        norm = max(math.sqrt(w * w + x * x + y * y + z * z), 1e-12)
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        sx, sy, sz = f64(scales[i, 0]), f64(scales[i, 1]), f64(scales[i, 2])
        ix, iy, iz = 1.0 / (sx * sx), 1.0 / (sy * sy), 1.0 / (sz * sz)
        # Sigma^-1 = R diag(s^-2) R^T
        prec[i, 0] = r00 * r00 * ix + r01 * r01 * iy + r02 * r02 * iz
        prec[i, 1] = r00 * r10 * ix + r01 * r11 * iy + r02 * r12 * iz
        prec[i, 2] = r00 * r20 * ix + r01 * r21 * iy + r02 * r22 * iz
        prec[i, 3] = r10 * r10 * ix + r11 * r11 * iy + r12 * r12 * iz
        prec[i, 4] = r10 * r20 * ix + r11 * r21 * iy + r12 * r22 * iz
        prec[i, 5] = r20 * r20 * ix + r21 * r21 * iy + r22 * r22 * iz
        # Sigma = R diag(s^2) R^T, its xy block
        cov[i, 0] = r00 * r00 * sx * sx + r01 * r01 * sy * sy + r02 * r02 * sz * sz
        cov[i, 1] = r00 * r10 * sx * sx + r01 * r11 * sy * sy + r02 * r12 * sz * sz
        cov[i, 2] = r10 * r10 * sx * sx + r11 * r11 * sy * sy + r12 * r12 * sz * sz
        cov[i, 3] = r20 * r20 * sx * sx + r21 * r21 * sy * sy + r22 * r22 * sz * sz
        reach = radius_sigmas * max(sx, max(sy, sz))
        for a in range(3):
            centre = int(math.floor((f64(means[i, a]) - vmin[a]) / vsize[a]))
            radius = int(math.ceil(reach / vsize[a]))
            lo[i, a] = max(centre - radius, 0)
            hi[i, a] = min(centre + radius, shape[a] - 1)
        a_i = f64(opac[i])
        if probabilistic:
            prior = a_i / (sx * sy * sz)
            for k in range(12):
                coef[i, k] = prior * f64(sem[i, k])
            coef[i, 12] = prior
        else:
            for k in range(sem.shape[1]):
                coef[i, k] = a_i * f64(sem[i, k])


@numba.njit(cache=True, nogil=True, boundscheck=False)
def in_order(means, prec, cov, coef, opac, lo, hi, ny, nz):
    """The kernel's arrays with the Gaussians sorted by their cube's first voxel (x, then y, then z; ties
    in index order, np.argsort's stable order), so that neighbours in the grid add up one after the other
    (cache locality): one compiled call (numpy's key, sort and seven gathers took a fifth of a learned
    frame's splat)."""
    n = lo.shape[0]
    key = np.empty(n, dtype=np.int64)
    for i in range(n):
        key[i] = (np.int64(lo[i, 0]) * ny + lo[i, 1]) * nz + lo[i, 2]
    order = np.argsort(key, kind="mergesort")
    s_means, s_prec, s_cov = np.empty_like(means), np.empty_like(prec), np.empty_like(cov)
    s_coef, s_opac = np.empty_like(coef), np.empty_like(opac)
    s_lo, s_hi = np.empty_like(lo), np.empty_like(hi)
    for k in range(n):
        i = order[k]
        s_means[k], s_prec[k], s_cov[k], s_coef[k] = means[i], prec[i], cov[i], coef[i]
        s_opac[k], s_lo[k], s_hi[k] = opac[i], lo[i], hi[i]
    return s_means, s_prec, s_cov, s_coef, s_opac, s_lo, s_hi


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _pairs(means, prec, cov, lo, hi, vmin, vsize, q_max, truncate, z_scan, shape, fill, start, gi_out, vox_out):
    # Pass 1 (fill False): start[i + 1] = the pair count of Gaussian i. Pass 2: write gi_out, vox_out
    # from start[i]. The voxels and the test are those of _slab, so the pairs are the kernel's.
    ny, nz = shape[1], shape[2]
    for i in range(means.shape[0]):
        mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
        sxx, sxy, syy = cov[i, 0], cov[i, 1], cov[i, 2]
        pxx, pxy, pxz = prec[i, 0], prec[i, 1], prec[i, 2]
        pyy, pyz, pzz = prec[i, 3], prec[i, 4], prec[i, 5]
        inv_2a = half / pzz
        k = start[i] if fill else 0
        xa, xb = lo[i, 0], hi[i, 0]
        z_lo, z_hi = lo[i, 2], hi[i, 2]
        if truncate:
            xa, xb = _axis_range(f64(mx), math.sqrt(q_max * sxx), f64(vmin[0]), f64(vsize[0]), xa, xb)
            z_lo, z_hi = _axis_range(f64(mz), math.sqrt(q_max * cov[i, 3]), f64(vmin[2]), f64(vsize[2]), z_lo, z_hi)
        solve_z = truncate and z_hi - z_lo + 1 > z_scan
        if z_lo > z_hi:
            xb = xa - 1
        for x in range(xa, xb + 1):
            dx = vmin[0] + (f32(x) + half) * vsize[0] - mx
            ya, yb = lo[i, 1], hi[i, 1]
            if truncate:
                ya, yb = _y_range(f64(dx), f64(my), sxx, sxy, syy, f64(q_max), f64(vmin[1]), f64(vsize[1]), ya, yb)
            for y in range(ya, yb + 1):
                dy = vmin[1] + (f32(y) + half) * vsize[1] - my
                b = two * (pxz * dx + pyz * dy)
                c = pxx * dx * dx + two * pxy * dx * dy + pyy * dy * dy
                za, zb = z_lo, z_hi
                if solve_z:
                    za, zb = _z_range(b, c, pzz, inv_2a, mz, za, zb, vmin[2], vsize[2], q_max, truncate)
                for z in range(za, zb + 1):
                    dz = vmin[2] + (f32(z) + half) * vsize[2] - mz
                    if truncate and c + dz * (b + pzz * dz) > q_max:
                        continue
                    if fill:
                        gi_out[k] = i
                        vox_out[k] = (x * ny + y) * nz + z
                    k += 1
        if not fill:
            start[i + 1] = k


def support_pairs(g: Gaussians, grid: VoxelGrid, *, radius_sigmas: float, support: str) -> tuple[Tensor, Tensor]:
    """(gaussian index [N], flat voxel index [N]) int64 of every support pair, the numba kernel's pairs,
    grouped by Gaussian: what the torch backend differentiates through, found without dense cubes."""
    n = len(g)
    with torch.no_grad():
        g = g.detach().to(dtype=torch.float32)
        means, scales, rots = _np(g.means), _np(g.scales), _np(g.rotations)
        opac, sem = _np(g.opacities), _np(g.semantics)
    lo, hi = np.empty((n, 3), dtype=np.int32), np.empty((n, 3), dtype=np.int32)
    prec, coef = np.empty((n, 6), dtype=np.float32), np.zeros((n, LANES), dtype=np.float32)
    cov = np.empty((n, 4), dtype=np.float64)
    vmin = np.asarray(grid.range_min, dtype=np.float64)
    vsize = np.asarray(grid.voxel_size, dtype=np.float64)
    shape = np.asarray(grid.shape, dtype=np.int64)
    prepare(means, scales, rots, opac, sem, vmin, vsize, shape, float(radius_sigmas), False, lo, hi, prec, cov, coef)
    args = (means, prec, cov, lo, hi, vmin.astype(np.float32), vsize.astype(np.float32),
            np.float32(radius_sigmas**2), support == "ellipsoid", Z_SCAN, shape)
    start = np.zeros(n + 1, dtype=np.int64)
    none = np.zeros(0, dtype=np.int64)
    _pairs(*args, False, start, none, none)
    np.cumsum(start, out=start)
    gi, vox = np.empty(start[-1], dtype=np.int64), np.empty(start[-1], dtype=np.int64)
    _pairs(*args, True, start, gi, vox)
    return torch.from_numpy(gi), torch.from_numpy(vox)


def warm_up() -> None:
    """Compile (or load from the cache) the kernels, so that timings leave the JIT out."""
    g = Gaussians(
        torch.zeros(1, 3),
        torch.full((1, 3), 0.5),
        torch.tensor([[1.0, 0, 0, 0]]),
        torch.ones(1),
        torch.ones(1, 13),
    )
    accumulate_numba(
        g, VoxelGrid((-1, -1, -1), (1, 1, 1), (2, 2, 2)), radius_sigmas=3.0, mode="additive", support="cube"
    )


def accumulate_numba(
    g: Gaussians, grid: VoxelGrid, *, radius_sigmas: float, mode: str, support: str
) -> Tensor:
    """The backend sums [X, Y, Z, K] of vogs_cp_core.splatting.finish, computed by the compiled kernel
    (a strided view of the 16-lane accumulator)."""
    channels = NUM_CLASSES + (1 if mode == "probabilistic" else 0)
    return torch.from_numpy(accumulate_lanes(g, grid, radius_sigmas=radius_sigmas, mode=mode, support=support))[
        ..., :channels
    ]


def accumulate_lanes(
    g: Gaussians, grid: VoxelGrid, *, radius_sigmas: float, mode: str, support: str, z_scan: int = Z_SCAN
) -> np.ndarray:
    """The kernel's accumulator [X, Y, Z, 16] float32 (channels past K stay 0). ``z_scan``: the tallest
    support column scanned voxel by voxel (0: every column solves for its z range); the sums are the
    same whatever it is."""
    nx, ny, nz = grid.shape
    out = np.zeros((nx, ny, nz, LANES), dtype=np.float32)
    if not len(g):
        return out
    with torch.no_grad():
        g = g.detach().to(dtype=torch.float32)
        means, scales, rots = _np(g.means), _np(g.scales), _np(g.rotations)
        opac, sem = _np(g.opacities), _np(g.semantics)
    n = means.shape[0]
    lo, hi = np.empty((n, 3), dtype=np.int32), np.empty((n, 3), dtype=np.int32)
    prec, coef = np.empty((n, 6), dtype=np.float32), np.zeros((n, LANES), dtype=np.float32)
    cov = np.empty((n, 4), dtype=np.float64)
    vmin = np.asarray(grid.range_min, dtype=np.float64)
    vsize = np.asarray(grid.voxel_size, dtype=np.float64)
    prepare(means, scales, rots, opac, sem, vmin, vsize, np.asarray(grid.shape, dtype=np.int64),
            float(radius_sigmas), mode == "probabilistic", lo, hi, prec, cov, coef)
    ordered = in_order(means, prec, cov, coef, opac, lo, hi, ny, nz)
    threads = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(threads)
    n_slabs = 1 if threads == 1 else min(nx, 4 * threads)
    slabs = np.linspace(0, nx, n_slabs + 1).round().astype(np.int64)
    run = _SLP_KERNEL_SERIAL if threads == 1 else _SLP_KERNEL
    if threads > 1:
        use_workqueue_threading()
    with contextlib.nullcontext() if threads == 1 else _PARALLEL_LOCK:
        run(
            *ordered,
            vmin.astype(np.float32),
            vsize.astype(np.float32),
            np.float32(radius_sigmas**2),
            support == "ellipsoid",
            int(z_scan),
            NUM_CLASSES if mode == "probabilistic" else -1,
            np.float32(OCCUPANCY_CLAMP),
            slabs,
            out,
        )
    return out


@numba.njit(cache=True, nogil=True, boundscheck=False)
def labels_from_sums(a, b, has_b, c, has_c, empty_vals, use_empty, empty_channel, n_channels, out_a, out_b):
    """Argmax labels (channel + 1, first maximum wins, as torch.argmax) of the additive logits a
    [X, Y, Z, 16] and, with has_b, of a + b, or with has_c too of a + (b - c) (the difference rounded
    first, as a tensor b - c would be); with use_empty, channel empty_channel is empty_vals [X, Y, Z] in
    both, else the sums."""
    nx, ny, nz = out_a.shape
    for x in range(nx):
        for y in range(ny):
            for z in range(nz):
                best_a, best_b = -np.inf, -np.inf
                arg_a, arg_b = 0, 0
                for k in range(n_channels):
                    va = a[x, y, z, k]
                    if has_c:
                        vb = va + (b[x, y, z, k] - c[x, y, z, k])
                    else:
                        vb = va + b[x, y, z, k] if has_b else va
                    if use_empty and k == empty_channel:
                        va = vb = empty_vals[x, y, z]
                    if va > best_a:
                        best_a, arg_a = va, k
                    if vb > best_b:
                        best_b, arg_b = vb, k
                out_a[x, y, z] = arg_a + 1
                out_b[x, y, z] = arg_b + 1


def _np(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy())
