"""The oracle encoder's math: semantic Gaussians fitted to labelled 3D points.

An upper bound for the vision encoder (it reads the CAV's own semantic LiDAR, so it is not
vision-only): points are grouped by (voxel, label); each group becomes one Gaussian whose mean and
covariance are the group's, with scales floored so that a Gaussian covers its voxel.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from vogs_cp_core.gaussians import NUM_CLASSES, Gaussians
from vogs_cp_core.rotations import r2q


def fit_gaussians_to_points(
    points: Tensor,  # [N, 3]
    labels: Tensor,  # [N] project labels 1..12 (0 and 13 are skipped)
    *,
    range_min: tuple[float, float, float],
    range_max: tuple[float, float, float],
    cell_size: float = 0.4,
    min_scale: float = 0.2,
    max_scale: float = 1.8,
    max_gaussians: int = 25_600,
    confidence: float = 0.9,
    opacity: float = 1.0,
    backend: str = "numba",
) -> Gaussians:
    """One Gaussian per occupied (cell, label) pair of the points inside [range_min, range_max).

    ``backend``: "numba" (compiled, the default) or "torch" (the reference); they agree to float64
    rounding, up to the sign of eigenvectors (the same covariance).

    Semantics put ``confidence`` on the label's channel and spread the rest over the other 11
    classes (the empty channel stays 0). When more than ``max_gaussians`` groups exist, the ones
    with the most points are kept.
    """
    if backend not in ("numba", "torch"):
        raise ValueError(f"backend must be 'numba' or 'torch', got {backend!r}")
    if backend == "numba":
        fitted = _fit_numba(points, labels, range_min, range_max, cell_size)
    else:
        fitted = _fit_torch(points, labels, range_min, range_max, cell_size)
    if fitted is None:
        return Gaussians.empty()
    groups, counts, eigval, rotations, means = fitted
    g = groups.shape[0]
    scales = eigval.clamp_min(0).sqrt().clamp(min_scale, max_scale)
    group_label = groups % NUM_CLASSES  # [G]
    if g > max_gaussians:
        order = torch.argsort(counts, descending=True, stable=True)[:max_gaussians]
        order = torch.sort(order).values
        means, scales, rotations, group_label = means[order], scales[order], rotations[order], group_label[order]
        g = max_gaussians
    semantics = torch.full((g, NUM_CLASSES), (1.0 - confidence) / (NUM_CLASSES - 2), dtype=torch.float32)
    semantics[:, NUM_CLASSES - 1] = 0.0
    semantics[torch.arange(g), group_label - 1] = confidence
    return Gaussians(
        means.float(),
        scales.float(),
        rotations.float(),
        torch.full((g,), float(opacity), dtype=torch.float32),
        semantics,
    )


def _fit_torch(points: Tensor, labels: Tensor, range_min, range_max, cell_size: float):
    """The reference: groups of equal (cell, label) key -> (keys [G], counts [G], eigenvalues [G, 3]
    ascending, rotations [G, 4] of the eigenvectors, means [G, 3]), or None without points."""
    points = points.to(torch.float64)
    labels = labels.to(torch.long)
    lo = torch.tensor(range_min, dtype=torch.float64)
    hi = torch.tensor(range_max, dtype=torch.float64)
    keep = ((points >= lo) & (points < hi)).all(dim=1) & (labels >= 1) & (labels <= NUM_CLASSES - 1)
    points, labels = points[keep], labels[keep]
    if points.shape[0] == 0:
        return None
    cells = torch.floor((points - lo) / cell_size).long()  # [N, 3]
    dims = torch.ceil((hi - lo) / cell_size).long() + 1
    key = ((cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]) * NUM_CLASSES + labels
    groups, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)  # [G], [N], [G]
    g = groups.shape[0]
    sums = torch.zeros(g, 3, dtype=torch.float64).index_add_(0, inverse, points)
    outer = torch.zeros(g, 3, 3, dtype=torch.float64).index_add_(
        0, inverse, points.unsqueeze(2) * points.unsqueeze(1)
    )
    n = counts.to(torch.float64)
    means = sums / n[:, None]  # [G, 3]
    cov = outer / n[:, None, None] - means.unsqueeze(2) * means.unsqueeze(1)  # [G, 3, 3]
    eigval, eigvec = torch.linalg.eigh(cov)  # ascending, [G, 3], [G, 3, 3]
    # A right-handed frame, so the columns are a rotation matrix.
    flip = torch.linalg.det(eigvec) < 0
    eigvec[flip, :, 0] = -eigvec[flip, :, 0]
    return groups, counts, eigval, r2q(eigvec), means


def _fit_numba(points: Tensor, labels: Tensor, range_min, range_max, cell_size: float):
    """The compiled path of _fit_torch (same outputs up to float64 rounding and eigenvector signs)."""
    from vogs_cp_core._oracle_numba import cell_keys, group_moments, matrix_to_quaternion, sym3_eigh

    pts = np.ascontiguousarray(points.detach().cpu().numpy())
    lab = np.ascontiguousarray(labels.detach().cpu().numpy())
    lo = np.asarray(range_min, dtype=np.float64)
    hi = np.asarray(range_max, dtype=np.float64)
    dims = (np.ceil((hi - lo) / cell_size) + 1).astype(np.int64)
    key, rows = cell_keys(pts, lab, lo, hi, float(cell_size), dims, NUM_CLASSES)
    if key.shape[0] == 0:
        return None
    order = np.argsort(key, kind="stable")
    rows = rows[order]
    groups, counts, means, cov = group_moments(pts[rows].astype(np.float64), key[order])
    eigval, eigvec = sym3_eigh(cov)
    rotations = matrix_to_quaternion(eigvec)
    return (torch.from_numpy(groups), torch.from_numpy(counts), torch.from_numpy(eigval),
            torch.from_numpy(rotations), torch.from_numpy(means))


CELL_SIZES = (0.4, 0.3, 0.2, 0.15, 0.1)
# The empty Gaussian's weight that gives the oracle its best IoU at each cell size (measured on the
# synthetic town: finer cells overlap more, so their summed density is higher).
EMPTY_WEIGHT_BY_CELL = {0.4: 0.4, 0.3: 0.35, 0.2: 0.25, 0.15: 0.2, 0.1: 0.2}
_COUNT_EXPONENT = 1.35  # groups grow about as cell^-1.35 on LiDAR surfaces


def fit_gaussians_adaptive(
    points: Tensor,  # [N, 3]
    labels: Tensor,  # [N]
    *,
    range_min: tuple[float, float, float],
    range_max: tuple[float, float, float],
    max_gaussians: int,
    voxel_size: float = 0.4,
    min_scale: float = 0.2,
    start_cell: float | None = None,
    backend: str = "numba",
) -> tuple[Gaussians, float]:
    """Fit at the finest cell of CELL_SIZES whose group count stays within ``max_gaussians``.

    The Gaussian count then follows the asked-for size (never over it), as a learned encoder's P
    anchors do. Opacity is scaled by (cell / voxel)^2, since about (voxel / cell)^2 groups cover one
    voxel's face. Returns the Gaussians and the cell size used (see EMPTY_WEIGHT_BY_CELL). With
    ``start_cell`` (the previous frame's), that cell is used whenever its count stays within the limit.
    """

    def fit(cell: float) -> Gaussians:
        return fit_gaussians_to_points(
            points, labels, range_min=range_min, range_max=range_max, cell_size=cell, min_scale=min_scale,
            max_gaussians=max_gaussians, opacity=min(1.0, (cell / voxel_size) ** 2), backend=backend,
        )

    if start_cell is not None:
        # A stream of similar frames: the last frame's cell usually fits again, which saves a fit.
        g = fit(start_cell)
        if len(g) < max_gaussians:
            return g, start_cell
    coarsest = CELL_SIZES[0]
    g = fit(coarsest)
    n0 = max(len(g), 1)
    predicted = [c for c in CELL_SIZES if n0 * (coarsest / c) ** _COUNT_EXPONENT <= max_gaussians]
    index = CELL_SIZES.index(predicted[-1]) if predicted else 0
    while index > 0:
        finer = fit(CELL_SIZES[index])
        if len(finer) < max_gaussians:
            return finer, CELL_SIZES[index]
        index -= 1
    return g, coarsest
