"""Gaussian-to-voxel splatting: semantic Gaussians -> per-voxel logits [X, Y, Z, 13].

Support of one Gaussian i (GaussianFormer's local aggregation). Its mean voxel is
floor((m_i - range_min) / voxel); it touches the voxels of the cube whose index differs from the mean
voxel by at most r_ik = ceil(radius_sigmas * max(s_i) / voxel_k) along each axis k, clipped to the
grid. With ``support="ellipsoid"`` (the default) a voxel of the cube contributes only if its centre x
lies inside the radius_sigmas ellipsoid, q_i(x) = d^T Sigma_i^-1 d <= radius_sigmas^2 with
d = x - m_i (the Gaussian is truncated at radius_sigmas standard deviations, as 3DGS does; at 3 sigma
the dropped tail is below exp(-4.5) = 1.1 % of the peak). With ``support="cube"`` every voxel of the
cube contributes, which is GaussianFormer's untruncated local aggregation. The cube always contains
the ellipsoid, so the two differ only by that tail. g_i(x) = exp(-q_i(x) / 2), 0 outside the support.

``mode="additive"`` (the paper's eq. additive):
    logit_c(x) = sum_i a_i g_i(x) c_i,c                      for every channel c of 0..12.
With an ``EmptyGaussian`` e, the normal Gaussians contribute 0 on the empty channel 12 (their
c_i,12 is ignored) and
    logit_12(x) = weight * a_e * exp(-1/2 (x - m_e)^T diag(s_e)^-2 (x - m_e)),
evaluated at every voxel (the empty Gaussian is never truncated).

``mode="probabilistic"`` (GaussianFormer-2's probabilistic superposition):
    occupancy o(x) = 1 - prod_i (1 - min(a_i g_i(x), 1 - 1e-6))
    mixture weight p_i(x) = a_i rho_i(x) / sum_j a_j rho_j(x), rho_i(x) = g_i(x) / (s_i,0 s_i,1 s_i,2)
        (the normalised Gaussian density up to the common factor (2 pi)^-3/2)
    out_c(x) = o(x) * sum_i p_i(x) c_i,c   for c in 0..11 (0 where no Gaussian reaches x)
    out_12(x) = 1 - o(x).
The semantics are used as given: pass probabilities over the 12 classes (for example a softmax) to get
a distribution over the 13 channels; c_i,12 is ignored. This mode models empty space itself and takes
no empty Gaussian.

Backends: ``reference`` (brute force over every Gaussian-voxel pair, the oracle; small inputs only),
``torch`` (vectorised local aggregation, differentiable in every attribute and the empty weight, any
device), ``numba`` (compiled float32 CPU loop, forward only), ``auto`` (numba on CPU when nothing
requires grad and the dtype is float32, else torch).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Literal

import numpy as np
import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from vogs_cp_core.gaussians import EMPTY_CHANNEL, NUM_CLASSES, OCCUPANCY_CLAMP, Gaussians
from vogs_cp_core.geometry import covariances
from vogs_cp_core.grid import VoxelGrid
from vogs_cp_core.rotations import q2r

Mode = Literal["additive", "probabilistic"]
Backend = Literal["auto", "torch", "reference", "numba"]
PairFinder = Literal["auto", "compiled", "dense"]
Support = Literal["ellipsoid", "cube"]

MODES = ("additive", "probabilistic")
BACKENDS = ("auto", "torch", "reference", "numba")
SUPPORTS = ("ellipsoid", "cube")
PAIRS_PER_CHUNK = 1 << 21  # bounds the torch backend's per-chunk temporaries (about 100 B per pair)
PAIR_FINDERS = ("auto", "compiled", "dense")  # how the torch backend finds its Gaussian-voxel pairs


@dataclass(frozen=True)
class EmptyGaussian:
    """The one large, fixed Gaussian of the reference code that models empty space (additive mode).

    weight: a float, or a scalar tensor (learnable: ``EmptyGaussian.learnable()``) that scales its
    density on the empty channel.
    """

    mean: tuple[float, float, float] = (0.0, 0.0, -0.7)
    scale: tuple[float, float, float] = (50.0, 50.0, 4.0)
    opacity: float = 1.0
    weight: float | Tensor = 10.0

    def __post_init__(self) -> None:
        if len(self.mean) != 3 or len(self.scale) != 3 or min(self.scale) <= 0:
            raise ValueError(
                f"EmptyGaussian needs 3 mean values and 3 positive scales, got {self.mean}, {self.scale}"
            )
        if isinstance(self.weight, Tensor) and self.weight.numel() != 1:
            raise ValueError(f"EmptyGaussian.weight must be a scalar, got shape {list(self.weight.shape)}")

    @staticmethod
    def learnable(init: float = 10.0) -> EmptyGaussian:
        """An empty Gaussian whose weight is a scalar parameter initialised at ``init``."""
        return EmptyGaussian(weight=torch.nn.Parameter(torch.tensor(float(init))))


def splat(
    g: Gaussians,
    grid: VoxelGrid,
    *,
    radius_sigmas: float = 3.0,
    empty: EmptyGaussian | None = None,
    mode: Mode = "additive",
    backend: Backend = "auto",
    support: Support = "ellipsoid",
    pair_finder: PairFinder = "auto",
) -> Tensor:
    """Splat Gaussians into the grid -> logits [X, Y, Z, 13] in g's dtype and device (module docstring).

    ``pair_finder`` (torch backend only): "compiled" finds the Gaussian-voxel pairs with the numba
    kernel's pair finder (float32 CPU), "dense" with torch over whole cubes (any device), "auto" the
    compiled one where it can run.
    """
    _check_args(
        g, grid, radius_sigmas=radius_sigmas, empty=empty, mode=mode, backend=backend, support=support,
        pair_finder=pair_finder,
    )
    chosen = _choose_backend(g, empty, backend)
    if chosen == "numba":
        from vogs_cp_core._splat_numba import accumulate_numba

        acc = accumulate_numba(g, grid, radius_sigmas=radius_sigmas, mode=mode, support=support)
    elif chosen == "reference":
        acc = _accumulate_reference(g, grid, radius_sigmas=radius_sigmas, mode=mode, support=support)
    else:
        acc = _accumulate_torch(g, grid, radius_sigmas=radius_sigmas, mode=mode, support=support,
                                pair_finder=pair_finder)
    return finish(acc, grid, mode=mode, empty=empty)


def splat_labels(
    g: Gaussians,
    grid: VoxelGrid,
    *,
    radius_sigmas: float = 3.0,
    empty: EmptyGaussian | None = None,
    stacked_with: Gaussians | None = None,
    support: Support = "ellipsoid",
) -> tuple[Tensor, Tensor | None]:
    """Labels uint8 [X, Y, Z] of the additive splat of g, and (with ``stacked_with``) of g stacked
    with those Gaussians, splatted with the same empty Gaussian: (labels of g, labels of the stack or None).

    The same labels as ``logits_to_labels(splat(...))`` of g and of ``Gaussians.cat([g, stacked_with])``
    up to float summation order: each set is accumulated once (``splat`` without an empty Gaussian
    gives those sums) and ``labels_of_sums`` takes both argmaxes (the ego's zero-shot fusion needs the
    single-agent and the stacked labels each frame).
    """
    kw = dict(radius_sigmas=radius_sigmas, support=support)
    with torch.no_grad():
        sums = splat(g.detach(), grid, **kw)
        extra = None if stacked_with is None else splat(stacked_with.detach().to(g.device, g.dtype), grid, **kw)
    return labels_of_sums(sums, grid, empty=empty, extra=extra)


def labels_of_sums(
    sums: Tensor, grid: VoxelGrid, *, empty: EmptyGaussian | None = None, extra: Tensor | None = None,
    less: Tensor | None = None,
) -> tuple[Tensor, Tensor | None]:
    """Additive splat sums [X, Y, Z, 13] (``splat`` without an empty Gaussian) -> (labels of sums, labels
    of sums + extra or None), uint8 [X, Y, Z]; with ``empty``, its density replaces channel 12 in both.
    ``less`` (with extra): the second labels are those of sums + (extra - less), the same to the bit as
    passing ``extra - less`` as extra, without that tensor.

    Float32 CPU sums take one compiled pass (first maximum wins, as torch.argmax); others the torch ops.
    """
    if less is not None and extra is None:
        raise ValueError("labels_of_sums: less needs extra")
    others = [t for t in (extra, less) if t is not None]
    if sums.shape != (*grid.shape, NUM_CLASSES) or any(t.shape != sums.shape for t in others):
        raise ValueError(f"sums must be [{', '.join(map(str, grid.shape))}, {NUM_CLASSES}] (and extra, less the "
                         f"same), got {list(sums.shape)} and {[list(t.shape) for t in others]}")
    compiled = sums.device.type == "cpu" and sums.dtype == torch.float32 and all(
        t.device.type == "cpu" and t.dtype == torch.float32 for t in others
    )
    if not compiled:
        if less is not None:
            extra = extra - less
        stacked = None if extra is None else logits_to_labels(finish(sums + extra, grid, mode="additive", empty=empty))
        return logits_to_labels(finish(sums, grid, mode="additive", empty=empty)), stacked
    from vogs_cp_core._splat_numba import labels_from_sums

    out_a = np.empty(grid.shape, dtype=np.uint8)
    out_b = np.empty(grid.shape, dtype=np.uint8)
    if empty is not None:  # the channel finish() would write
        weight = torch.as_tensor(empty.weight, dtype=torch.float32).detach().reshape(())
        vals = (weight * empty_density(empty, grid, dtype=torch.float32, device="cpu")).numpy()
    else:
        vals = np.zeros(grid.shape, dtype=np.float32)
    a = sums.detach().numpy()
    b = a if extra is None else extra.detach().numpy()
    labels_from_sums(a, b, extra is not None, b if less is None else less.detach().numpy(), less is not None, vals,
                     empty is not None, EMPTY_CHANNEL, NUM_CLASSES, out_a, out_b)
    return torch.from_numpy(out_a), (torch.from_numpy(out_b) if extra is not None else None)


@dataclass(frozen=True)
class SplatPairs:
    """The support pairs of a set whose geometry is fixed: Gaussian gi [N] (int32), flat voxel vox [N]
    (int32), g_i(x) w [N]. The additive sums of such a set are linear in each Gaussian's coefficients
    a_i c_i, so they can be recomputed for new opacities and semantics without the geometry."""

    gi: Tensor  # [N]
    vox: Tensor  # [N]
    w: Tensor  # [N]
    num_gaussians: int

    def sums(self, coefficients: Tensor, grid: VoxelGrid) -> Tensor:
        """coefficients [P, 13] (a_i c_i, differentiable) -> additive sums [X, Y, Z, 13]."""
        if coefficients.shape != (self.num_gaussians, NUM_CLASSES):
            raise ValueError(f"coefficients must be [{self.num_gaussians}, {NUM_CLASSES}], got {list(coefficients.shape)}")
        contrib = self.w.to(coefficients.dtype).unsqueeze(-1) * coefficients.index_select(0, self.gi)  # [N, 13]
        acc = coefficients.new_zeros(grid.num_voxels, NUM_CLASSES).index_add(0, self.vox, contrib)
        return acc.reshape(*grid.shape, NUM_CLASSES)


@torch.no_grad()
def support_pairs(
    g: Gaussians, grid: VoxelGrid, *, radius_sigmas: float = 3.0, support: Support = "ellipsoid",
    pair_finder: PairFinder = "auto",
) -> SplatPairs:
    """The pairs and weights of g's additive splat: ``support_pairs(g, ...).sums(pair_coefficients(g,
    "additive"), grid)`` equals ``splat(g, grid)`` up to summation order."""
    _check_args(g, grid, radius_sigmas=radius_sigmas, empty=None, mode="additive", backend="torch", support=support,
                pair_finder=pair_finder)
    q_max = radius_sigmas**2 if support == "ellipsoid" else math.inf
    g = g.detach()
    prec = precision6(g)
    parts = [(gi.int(), vox.int(), _pair_weights(g.means, prec, grid, gi, vox))
             for gi, vox in _support_pairs(g, grid, radius_sigmas, q_max, pair_finder)]
    if not parts:
        empty_i = torch.zeros(0, dtype=torch.int32, device=g.device)
        return SplatPairs(empty_i, empty_i, g.means.new_zeros(0), len(g))
    gi, vox, w = (torch.cat(t) for t in zip(*parts))
    return SplatPairs(gi, vox, w, len(g))


@torch.no_grad()
def label_flips(
    g: Gaussians, grid: VoxelGrid, *, empty: EmptyGaussian, gt: Tensor, radius_sigmas: float = 3.0
) -> Tensor:
    """How many voxels' labels each Gaussian decides -> float64 [P]: the voxels of its support, with a
    known label in gt (uint8 [X, Y, Z], 0 unknown), whose additive label (against ``empty``) would
    change were it left out alone. What ``vogs-cp train --num-gaussians`` ranks anchors by."""
    if gt.shape != grid.shape:
        raise ValueError(f"gt must be [{', '.join(map(str, grid.shape))}], got {list(gt.shape)}")
    g = g.detach().to(dtype=torch.float32)
    pairs = support_pairs(g, grid, radius_sigmas=radius_sigmas)
    coef = pair_coefficients(g, "additive")
    sums = pairs.sums(coef, grid).reshape(-1, NUM_CLASSES)
    weight = torch.as_tensor(empty.weight, dtype=torch.float32).detach().reshape(())
    sums[:, EMPTY_CHANNEL] = weight * empty_density(empty, grid, dtype=torch.float32, device=sums.device).reshape(-1)
    gi, vox = pairs.gi.long(), pairs.vox.long()
    contrib = pairs.w.float().unsqueeze(-1) * coef.index_select(0, gi)  # [N, 13]
    contrib[:, EMPTY_CHANNEL] = 0.0  # the empty channel is the empty Gaussian's alone
    before = sums.argmax(dim=-1).index_select(0, vox)
    after = (sums.index_select(0, vox) - contrib).argmax(dim=-1)
    known = gt.reshape(-1).to(sums.device).index_select(0, vox) > 0
    flips = ((before != after) & known).double()
    return torch.zeros(len(g), dtype=torch.float64, device=sums.device).index_add_(0, gi, flips)


def logits_to_labels(logits: Tensor) -> Tensor:
    """logits [X, Y, Z, 13] -> labels uint8 [X, Y, Z] in 1..13 (argmax channel + 1)."""
    if logits.dim() != 4 or logits.shape[-1] != NUM_CLASSES:
        raise ValueError(f"logits must be [X, Y, Z, {NUM_CLASSES}], got {list(logits.shape)}")
    return (logits.argmax(dim=-1) + 1).to(torch.uint8)


def count_pairs(
    g: Gaussians, grid: VoxelGrid, radius_sigmas: float = 3.0, *, support: Support = "cube"
) -> int:
    """Gaussian-voxel pairs inside the grid: the cube voxels (``support="cube"``, the work the local
    aggregation visits) or only those inside the radius_sigmas ellipsoid (``support="ellipsoid"``)."""
    if support == "cube":
        lo, hi = cube_bounds(g, grid, radius_sigmas)
        return int((hi - lo + 1).clamp_min(0).prod(dim=-1).sum())
    return sum(len(gi) for gi, _ in _support_pairs(g, grid, radius_sigmas, radius_sigmas**2))


def cube_bounds(g: Gaussians, grid: VoxelGrid, radius_sigmas: float) -> tuple[Tensor, Tensor]:
    """Per Gaussian, the inclusive voxel index range of its cube clipped to the grid -> (lo, hi), [P, 3] long.

    Computed in float64 from the detached attributes so that every backend visits the same voxels.
    """
    centre_idx, radius = _mean_voxel_and_radius(g, grid, radius_sigmas)
    shape = torch.tensor(grid.shape, device=g.device)
    lo = (centre_idx - radius).clamp_min(0)
    hi = torch.minimum(centre_idx + radius, shape - 1)
    return lo, hi  # [P, 3] each; empty where hi < lo on some axis


def precisions(g: Gaussians) -> Tensor:
    """Sigma^-1 = R S^-2 R^T for every Gaussian -> [P, 3, 3] (differentiable)."""
    rot = q2r(g.rotations)  # [P, 3, 3]
    rs = rot / g.scales.unsqueeze(-2)  # [P, 3, 3], R S^-1
    return rs @ rs.transpose(-1, -2)


def finish(acc: Tensor, grid: VoxelGrid, *, mode: Mode, empty: EmptyGaussian | None) -> Tensor:
    """Turn a backend's accumulated sums [X, Y, Z, K] into the output logits [X, Y, Z, 13].

    additive: K = 13, the sums are the logits (channel 12 replaced by the empty Gaussian if given).
    probabilistic: K = 14, channels 0..11 sum a rho c, 12 sums a rho, 13 sums log(1 - a g).
    """
    if mode == "additive":
        if empty is None:
            return acc
        dens = empty_density(empty, grid, dtype=acc.dtype, device=acc.device)  # [X, Y, Z]
        weight = torch.as_tensor(empty.weight, dtype=acc.dtype, device=acc.device).reshape(())
        return torch.cat((acc[..., :EMPTY_CHANNEL], (weight * dens).unsqueeze(-1)), dim=-1)
    occupancy = 1.0 - torch.exp(acc[..., 13])  # [X, Y, Z]
    denom = acc[..., 12:13]
    reached = denom > 0
    mixture = torch.where(reached, acc[..., :12] / torch.where(reached, denom, torch.ones_like(denom)), 0.0)
    return torch.cat((occupancy.unsqueeze(-1) * mixture, (1.0 - occupancy).unsqueeze(-1)), dim=-1)


def empty_density(
    empty: EmptyGaussian, grid: VoxelGrid, *, dtype: torch.dtype, device: torch.device | str
) -> Tensor:
    """a_e exp(-1/2 (x - m_e)^T diag(s_e)^-2 (x - m_e)) at every voxel centre -> [X, Y, Z].

    Computed once per (empty Gaussian, grid, dtype, device) and shared: do not modify the result in place.
    """
    return _empty_density(tuple(empty.mean), tuple(empty.scale), float(empty.opacity), grid, dtype, str(device))


@lru_cache(maxsize=8)
def _empty_density(mean, scale, opacity, grid: VoxelGrid, dtype: torch.dtype, device: str) -> Tensor:
    d = grid.centres(dtype=dtype, device=device) - torch.tensor(mean, dtype=dtype, device=device)
    z = d / torch.tensor(scale, dtype=dtype, device=device)  # [X, Y, Z, 3]
    return opacity * torch.exp(-0.5 * (z * z).sum(dim=-1))


def pair_coefficients(g: Gaussians, mode: Mode) -> Tensor:
    """What each Gaussian adds per unit of g_i(x) -> [P, 13]: additive a_i c_i; probabilistic
    a_i / (s_i,0 s_i,1 s_i,2) times c_i on channels 0..11 and alone on channel 12 (the mixture's denominator)."""
    if mode == "additive":
        return g.opacities.unsqueeze(-1) * g.semantics
    prior = g.opacities / g.scales.prod(dim=-1)  # [P], a_i / sqrt(det Sigma_i)
    return torch.cat((prior.unsqueeze(-1) * g.semantics[:, :12], prior.unsqueeze(-1)), dim=-1)


def _check_args(
    g: Gaussians,
    grid: VoxelGrid,
    *,
    radius_sigmas: float,
    empty: EmptyGaussian | None,
    mode: str,
    backend: str,
    support: str,
    pair_finder: str = "auto",
) -> None:
    if not isinstance(g, Gaussians):
        raise TypeError(f"splat needs Gaussians, got {type(g).__name__}")
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"splat needs a VoxelGrid, got {type(grid).__name__}")
    if mode not in MODES:
        raise ValueError(f"splat mode must be one of {MODES}, got {mode!r}")
    if backend not in BACKENDS:
        raise ValueError(f"splat backend must be one of {BACKENDS}, got {backend!r}")
    if support not in SUPPORTS:
        raise ValueError(f"splat support must be one of {SUPPORTS}, got {support!r}")
    if pair_finder not in PAIR_FINDERS:
        raise ValueError(f"splat pair_finder must be one of {PAIR_FINDERS}, got {pair_finder!r}")
    if pair_finder == "compiled" and not (g.device.type == "cpu" and g.dtype == torch.float32):
        raise ValueError(f"splat pair_finder 'compiled' needs float32 CPU Gaussians, got {g.dtype} on {g.device}")
    if not (radius_sigmas > 0 and math.isfinite(radius_sigmas)):
        raise ValueError(f"splat radius_sigmas must be positive and finite, got {radius_sigmas}")
    if empty is not None and mode == "probabilistic":
        raise ValueError("splat: the probabilistic mode models empty space as 1 - occupancy; pass empty=None")
    if len(g) and bool((g.scales <= 0).any()):
        raise ValueError("splat: Gaussians.scales must be positive")


def _requires_grad(g: Gaussians, empty: EmptyGaussian | None) -> bool:
    if not torch.is_grad_enabled():
        return False
    tensors = list(g.as_tuple())
    if empty is not None and isinstance(empty.weight, Tensor):
        tensors.append(empty.weight)
    return any(t.requires_grad for t in tensors)


def _choose_backend(g: Gaussians, empty: EmptyGaussian | None, backend: str) -> str:
    grad = _requires_grad(g, empty)
    if backend == "numba":
        if grad:
            raise ValueError(
                "splat backend 'numba' is forward only: inputs require grad, use backend 'torch'"
            )
        if g.device.type != "cpu":
            raise ValueError(f"splat backend 'numba' runs on the CPU, Gaussians are on {g.device}")
        return backend
    if backend != "auto":
        return backend
    if not grad and g.device.type == "cpu" and g.dtype == torch.float32:
        return "numba"
    return "torch"


def _mean_voxel_and_radius(g: Gaussians, grid: VoxelGrid, radius_sigmas: float) -> tuple[Tensor, Tensor]:
    """Mean voxel index [P, 3] and per-axis cube radius in voxels [P, 3] (long)."""
    lo = torch.tensor(grid.range_min, dtype=torch.float64, device=g.device)
    size = torch.tensor(grid.voxel_size, dtype=torch.float64, device=g.device)
    means = g.means.detach().double()
    centre_idx = torch.floor((means - lo) / size).long()
    reach = radius_sigmas * g.scales.detach().double().amax(dim=-1, keepdim=True)  # [P, 1] metres
    radius = torch.ceil(reach / size).long()  # [P, 3]
    return centre_idx, radius


def _support_pairs(
    g: Gaussians, grid: VoxelGrid, radius_sigmas: float, q_max: float, pair_finder: PairFinder = "auto"
) -> Iterator[tuple[Tensor, Tensor]]:
    """Yield (gaussian index [N], flat voxel index [N]) of the pairs in the support, chunk by chunk.

    Float32 on the CPU with numba: the compiled pair finder of the numba kernel (its pairs exactly; it
    solves each column's z range instead of testing whole cubes; forward + backward 3.3-4.2x faster in bench/splat.py). Otherwise:

    Gaussians with one cube radius share one offset table [M, 3], so a chunk is a dense [p, M] block
    (out-of-grid cells masked) evaluated by broadcasting, without per-pair gathers. (No yield inside
    torch.no_grad: it would switch grad off in the caller too.)
    """
    g = g.detach()
    compiled = pair_finder == "compiled" or (
        pair_finder == "auto" and g.device.type == "cpu" and g.dtype == torch.float32
    )
    if compiled:
        from vogs_cp_core._splat_numba import support_pairs as numba_pairs

        gi, vox = numba_pairs(g, grid, radius_sigmas=radius_sigmas, support="cube" if q_max == math.inf else "ellipsoid")
        for first in range(0, gi.numel(), PAIRS_PER_CHUNK):
            yield gi[first:first + PAIRS_PER_CHUNK], vox[first:first + PAIRS_PER_CHUNK]
        return
    centre_idx, radius = _mean_voxel_and_radius(g, grid, radius_sigmas)  # [P, 3] each
    with torch.no_grad():
        prec = precision6(g)  # [P, 6]
    radii, group = torch.unique(radius, dim=0, return_inverse=True)
    for u, r in enumerate(radii.tolist()):
        axes = [torch.arange(-k, k + 1, device=g.device) for k in r]
        offsets = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)  # [M, 3]
        members = torch.nonzero(group == u).flatten()
        for chunk in members.split(max(1, PAIRS_PER_CHUNK // len(offsets))):
            yield _block_pairs(
                g, grid, q_max=q_max, chunk=chunk, centre_idx=centre_idx, offsets=offsets, prec=prec
            )


@torch.no_grad()
def _block_pairs(
    g: Gaussians,
    grid: VoxelGrid,
    *,
    q_max: float,
    chunk: Tensor,
    centre_idx: Tensor,
    offsets: Tensor,
    prec: Tensor,
) -> tuple[Tensor, Tensor]:
    """The support pairs of the Gaussians chunk [p] over the cube offsets [M, 3] -> (gaussian [N], voxel [N])."""
    shape = torch.tensor(grid.shape, device=g.device)
    idx = centre_idx[chunk].unsqueeze(1) + offsets  # [p, M, 3]
    inside = ((idx >= 0) & (idx < shape)).all(dim=-1)  # [p, M]
    if q_max < math.inf:
        vmin = torch.tensor(grid.range_min, dtype=g.dtype, device=g.device)
        vsize = torch.tensor(grid.voxel_size, dtype=g.dtype, device=g.device)
        d = vmin + (idx.to(g.dtype) + 0.5) * vsize - g.means[chunk].unsqueeze(1)  # [p, M, 3]
        inside &= _quadratic(d, prec[chunk].unsqueeze(1)) <= q_max
    ci, mi = torch.nonzero(inside, as_tuple=True)
    cell = idx[ci, mi]  # [N, 3]
    _, ny, nz = grid.shape
    return chunk[ci], (cell[:, 0] * ny + cell[:, 1]) * nz + cell[:, 2]


def precision6(g: Gaussians) -> Tensor:
    """The 6 distinct entries (xx, xy, xz, yy, yz, zz) of Sigma^-1 -> [P, 6] (differentiable)."""
    p = precisions(g)
    return torch.stack((p[:, 0, 0], p[:, 0, 1], p[:, 0, 2], p[:, 1, 1], p[:, 1, 2], p[:, 2, 2]), dim=-1)


def _quadratic(d: Tensor, p6: Tensor) -> Tensor:
    """d^T P d for d [..., 3] and P given by its 6 entries [..., 6] (broadcast) -> [...]."""
    x, y, z = d.unbind(-1)
    xx, xy, xz, yy, yz, zz = p6.unbind(-1)
    return xx * x * x + yy * y * y + zz * z * z + 2 * (xy * x * y + xz * x * z + yz * y * z)


def _accumulate_torch(
    g: Gaussians, grid: VoxelGrid, *, radius_sigmas: float, mode: Mode, support: Support,
    pair_finder: PairFinder = "auto",
) -> Tensor:
    """Vectorised local aggregation, chunked; under autograd each chunk's sums are recomputed in
    backward from the saved pair indices, so memory stays bounded by one chunk plus 16 B per pair."""
    channels = NUM_CLASSES + (1 if mode == "probabilistic" else 0)
    acc = g.means.new_zeros(grid.num_voxels, channels)  # [V, K]
    q_max = radius_sigmas**2 if support == "ellipsoid" else math.inf
    grad = _requires_grad(g, None)
    for gi, vox in _support_pairs(g, grid, radius_sigmas, q_max, pair_finder):
        run = partial(_pair_sums, grid=grid, mode=mode, gi=gi, vox=vox)
        acc = acc + (checkpoint(run, *g.as_tuple(), use_reentrant=False) if grad else run(*g.as_tuple()))
    return acc.reshape(*grid.shape, channels)


def _pair_sums(*fields: Tensor, grid: VoxelGrid, mode: Mode, gi: Tensor, vox: Tensor) -> Tensor:
    """Sums over the pairs (gaussian gi [N], voxel vox [N]) of the Gaussians given by their fields -> [V, K]."""
    g = Gaussians(*fields)
    w = _pair_weights(g.means, precision6(g), grid, gi, vox)  # [N]
    contrib = w.unsqueeze(-1) * pair_coefficients(g, mode).index_select(0, gi)  # [N, 13]
    if mode == "probabilistic":
        t = (g.opacities.index_select(0, gi) * w).clamp(max=OCCUPANCY_CLAMP)  # [N]
        contrib = torch.cat((contrib, torch.log1p(-t).unsqueeze(-1)), dim=-1)  # [N, 14]
    return g.means.new_zeros(grid.num_voxels, contrib.shape[-1]).index_add(0, vox, contrib)


def _pair_weights(means: Tensor, prec6: Tensor, grid: VoxelGrid, gi: Tensor, vox: Tensor) -> Tensor:
    """g_i(x) = exp(-q_i(x) / 2) of the pairs (gaussian gi [N], flat voxel vox [N]) -> [N] (differentiable)."""
    vmin = torch.tensor(grid.range_min, dtype=means.dtype, device=means.device)
    vsize = torch.tensor(grid.voxel_size, dtype=means.dtype, device=means.device)
    _, ny, nz = grid.shape
    idx = torch.stack((vox // (ny * nz), (vox // nz) % ny, vox % nz), dim=-1)  # [N, 3]
    d = vmin + (idx.to(means.dtype) + 0.5) * vsize - means.index_select(0, gi)  # [N, 3]
    return torch.exp(-0.5 * _quadratic(d, prec6.index_select(0, gi)))


def _accumulate_reference(
    g: Gaussians, grid: VoxelGrid, *, radius_sigmas: float, mode: Mode, support: Support
) -> Tensor:
    """Brute force: every Gaussian against every voxel, with the support tested voxel by voxel."""
    centres = grid.centres(dtype=g.dtype, device=g.device).reshape(-1, 3)  # [V, 3]
    nx, ny, nz = grid.shape
    vidx = torch.stack(
        torch.meshgrid(*(torch.arange(n, device=g.device) for n in grid.shape), indexing="ij"), dim=-1
    ).reshape(-1, 3)  # [V, 3]
    centre_idx, radius = _mean_voxel_and_radius(g, grid, radius_sigmas)
    inv_cov = torch.linalg.inv(covariances(g))  # [P, 3, 3]
    v = grid.num_voxels
    logits = g.means.new_zeros(v, NUM_CLASSES)  # additive sums
    numer = g.means.new_zeros(v, 12)
    denom = g.means.new_zeros(v)
    empty_prob = g.means.new_ones(v)  # prod_i (1 - a_i g_i)
    for i in range(len(g)):
        d = centres - g.means[i]  # [V, 3]
        q = ((d @ inv_cov[i]) * d).sum(dim=-1)  # [V]
        inside = ((vidx - centre_idx[i]).abs() <= radius[i]).all(dim=-1)
        if support == "ellipsoid":
            inside = inside & (q <= radius_sigmas**2)
        dens = torch.where(inside, torch.exp(-0.5 * q), torch.zeros_like(q))  # [V]
        a, c = g.opacities[i], g.semantics[i]
        if mode == "additive":
            logits = logits + a * dens.unsqueeze(-1) * c
        else:
            rho = dens / (g.scales[i, 0] * g.scales[i, 1] * g.scales[i, 2])
            numer = numer + a * rho.unsqueeze(-1) * c[:12]
            denom = denom + a * rho
            empty_prob = empty_prob * (1.0 - (a * dens).clamp(max=OCCUPANCY_CLAMP))
    if mode == "additive":
        return logits.reshape(nx, ny, nz, NUM_CLASSES)
    acc = torch.cat((numer, denom.unsqueeze(-1), torch.log(empty_prob).unsqueeze(-1)), dim=-1)
    return acc.reshape(nx, ny, nz, NUM_CLASSES + 1)
