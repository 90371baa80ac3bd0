"""The compiled forward kernel of splatting (numba, float32, CPU, no autograd).

Same sums as the torch backend of vogs_cp_core.splat, computed by a loop that, for each Gaussian and
each (x, y) column of its cube, solves the quadratic q(z) <= radius_sigmas^2 for the z range inside the
ellipsoid and evaluates exp only there. The grid is split into x slabs, one task per slab, so threads
never write to the same voxel; inside a voxel the Gaussians always add up in one order, so the result
does not depend on the thread count. Channels are padded to 16 floats (one 64-byte line per voxel).
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
import torch
from torch import Tensor

from vogs_cp_core.gaussians import NUM_CLASSES, Gaussians
from vogs_cp_core.grid import VoxelGrid

# numba's default OpenMP layer loads a second OpenMP runtime beside torch's; once it has run, every
# later torch op in the process ran about 100x slower here (a metric update: 0.3 ms -> 40 ms), and
# the kernel itself 10x slower. The workqueue layer has no OpenMP. It must not be entered from two
# threads at once, which this project never does. A user's NUMBA_THREADING_LAYER still wins.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

LANES = 16  # padded channel count of the accumulator
f32 = np.float32
half, two, four = f32(0.5), f32(2.0), f32(4.0)


@numba.njit(cache=True, parallel=True, nogil=True, boundscheck=False)
def kernel(means, prec, coef, opac, lo, hi, vmin, vsize, q_max, truncate, log_channel, clamp, slabs, out):
    # means [P, 3], prec [P, 6] (xx xy xz yy yz zz), coef [P, 16], opac [P] float32;
    # lo, hi [P, 3] int32 inclusive cube bounds; slabs [S + 1] int64 x boundaries; out [X, Y, Z, 16].
    n = means.shape[0]
    for s in numba.prange(slabs.shape[0] - 1):
        x0, x1 = slabs[s], slabs[s + 1] - 1
        for i in range(n):
            xa, xb = max(lo[i, 0], x0), min(hi[i, 0], x1)
            if xa > xb:
                continue
            mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
            pxx, pxy, pxz = prec[i, 0], prec[i, 1], prec[i, 2]
            pyy, pyz, pzz = prec[i, 3], prec[i, 4], prec[i, 5]
            inv_2a = half / pzz
            for x in range(xa, xb + 1):
                dx = vmin[0] + (f32(x) + half) * vsize[0] - mx
                for y in range(lo[i, 1], hi[i, 1] + 1):
                    dy = vmin[1] + (f32(y) + half) * vsize[1] - my
                    b = two * (pxz * dx + pyz * dy)
                    c = pxx * dx * dx + two * pxy * dx * dy + pyy * dy * dy
                    za, zb = lo[i, 2], hi[i, 2]
                    if truncate:
                        disc = b * b - four * pzz * (c - q_max)
                        if disc < 0:
                            continue
                        root = math.sqrt(disc)
                        # dz = vmin + (z + 1/2) size - mz inside [(-b - root), (-b + root)] / (2 pzz)
                        z_lo = ((-b - root) * inv_2a + mz - vmin[2]) / vsize[2] - half
                        z_hi = ((-b + root) * inv_2a + mz - vmin[2]) / vsize[2] - half
                        za = max(za, int(math.floor(z_lo)))
                        zb = min(zb, int(math.ceil(z_hi)))
                    for z in range(za, zb + 1):
                        dz = vmin[2] + (f32(z) + half) * vsize[2] - mz
                        q = c + dz * (b + pzz * dz)
                        if truncate and q > q_max:
                            continue
                        w = f32(math.exp(-half * q))
                        for k in range(16):
                            out[x, y, z, k] += w * coef[i, k]
                        if log_channel >= 0:
                            out[x, y, z, log_channel] += f32(math.log1p(-min(opac[i] * w, clamp)))
    return out


def warm_up() -> None:
    """Compile (or load from the cache) the kernel, so that timings leave the JIT out."""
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
    """The backend sums [X, Y, Z, K] of vogs_cp_core.splat.finish, computed by the compiled kernel."""
    from vogs_cp_core.splat import OCCUPANCY_CLAMP, cube_bounds, pair_coefficients, precision6

    channels = NUM_CLASSES + (1 if mode == "probabilistic" else 0)
    nx, ny, nz = grid.shape
    out = np.zeros((nx, ny, nz, LANES), dtype=np.float32)
    if len(g):
        with torch.no_grad():
            g = g.detach().to(dtype=torch.float32)
            lo, hi = cube_bounds(g, grid, radius_sigmas)  # [P, 3] each
            # Gaussians that are neighbours in the grid run one after the other (cache locality)
            order = torch.argsort((lo[:, 0] * ny + lo[:, 1]) * nz + lo[:, 2])
            prec = precision6(g.to(dtype=torch.float64))  # [P, 6]
            coef = torch.zeros(len(g), LANES, dtype=torch.float32)
            coef[:, :NUM_CLASSES] = pair_coefficients(g.to(dtype=torch.float64), mode).float()
        threads = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
        numba.set_num_threads(threads)
        n_slabs = 1 if threads == 1 else min(nx, 4 * threads)
        slabs = np.linspace(0, nx, n_slabs + 1).round().astype(np.int64)
        kernel(
            _np(g.means[order]),
            _np(prec[order].float()),
            _np(coef[order]),
            _np(g.opacities[order]),
            _np(lo[order].int()),
            _np(hi[order].int()),
            np.asarray(grid.range_min, dtype=np.float32),
            np.asarray(grid.voxel_size, dtype=np.float32),
            np.float32(radius_sigmas**2),
            support == "ellipsoid",
            NUM_CLASSES if mode == "probabilistic" else -1,
            np.float32(OCCUPANCY_CLAMP),
            slabs,
            out,
        )
    return torch.from_numpy(out[..., :channels].copy())


def _np(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy())
