"""The compiled update of OccupancyMetric (numba, CPU): one pass over the voxels, column by column.

The torch update makes about fifteen full-grid passes (casts, masks, bincount, BEV any-reductions):
about 6 ms for one 200 x 200 x 16 frame, three times per ego frame. This kernel reads each voxel once.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, boundscheck=False)
def confusion_update(pred, gt, ignore, num_classes, vehicle, road, confusion, bev):
    """pred, gt [C, Z] integer labels (C columns of Z voxels) -> adds into confusion [S, S] and bev [4, 4].

    Returns (0, 0, -1) on success; on the first bad voxel in flat order (1, value, index) for a GT
    label outside {ignore} and 1..num_classes, (2, value, index) for a prediction outside
    1..num_classes inside the mask, without touching the matrices.
    """
    n_cols, nz = gt.shape
    size = confusion.shape[0]
    local = np.zeros((size, size), dtype=np.int64)
    local_bev = np.zeros((4, 4), dtype=np.int64)
    for c in range(n_cols):
        counted = False
        g_vehicle = g_road = g_other = False
        p_vehicle = p_road = p_other = False
        for z in range(nz):
            g = np.int64(gt[c, z])
            if g == ignore:
                continue
            p = np.int64(pred[c, z])
            if g < 1 or g > num_classes:
                return 1, g, c * nz + z
            if p < 1 or p > num_classes:
                return 2, p, c * nz + z
            local[g, p] += 1
            counted = True
            if g < num_classes:
                g_other = True
                g_vehicle |= g == vehicle
                g_road |= g == road
            if p < num_classes:
                p_other = True
                p_vehicle |= p == vehicle
                p_road |= p == road
        if counted:
            gc = 1 if g_vehicle else (2 if g_road else (3 if g_other else 0))
            pc = 1 if p_vehicle else (2 if p_road else (3 if p_other else 0))
            local_bev[gc, pc] += 1
    confusion += local
    bev += local_bev
    return 0, 0, -1
