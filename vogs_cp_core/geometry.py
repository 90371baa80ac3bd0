"""Covariances, rigid transforms of Gaussians and region-of-interest culling (paper, Gaussian Packaging)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from vogs_cp_core.gaussians import Gaussians
from vogs_cp_core.rotations import q2r, quat_canonical, quat_multiply, r2q


def covariances(g: Gaussians) -> Tensor:
    """Sigma = R S S^T R^T for every Gaussian -> [P, 3, 3]."""
    rot = q2r(g.rotations)  # [P, 3, 3]
    rs = rot * g.scales.unsqueeze(-2)  # [P, 3, 3], R S
    return rs @ rs.transpose(-1, -2)


def transform_gaussians(g: Gaussians, transform: Tensor) -> Gaussians:
    """Move Gaussians by the rigid transform [4, 4] (sender's frame -> receiver's frame).

    m' = U m + t, s' = s, r' = q_U (x) r with w >= 0, a' = a, c' = c, so that Sigma' = U Sigma U^T.
    """
    if tuple(transform.shape) != (4, 4):
        raise ValueError(f"transform must be [4, 4], got {list(transform.shape)}")
    t = transform.to(device=g.device, dtype=torch.float64)
    u = t[:3, :3]
    q_u = r2q(u).to(g.dtype)  # [4]
    means = (g.means.double() @ u.T + t[:3, 3]).to(g.dtype)
    rotations = quat_canonical(quat_multiply(q_u.expand_as(g.rotations), g.rotations))
    return Gaussians(means, g.scales, rotations, g.opacities, g.semantics)


def cull_to_roi(
    g: Gaussians,
    roi_min: Sequence[float] | Tensor,
    roi_max: Sequence[float] | Tensor,
    *,
    min_opacity: float = 0.01,
) -> tuple[Gaussians, Tensor]:
    """Keep Gaussians whose mean lies in the box [roi_min, roi_max] and whose opacity >= min_opacity.

    Returns the kept set and the boolean mask [P] over the input.
    """
    lo = torch.as_tensor(roi_min, dtype=g.dtype, device=g.device)
    hi = torch.as_tensor(roi_max, dtype=g.dtype, device=g.device)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError("roi_min and roi_max must each hold 3 values")
    mask = ((g.means >= lo) & (g.means <= hi)).all(dim=-1) & (g.opacities >= min_opacity)
    return g[mask], mask


def reaching_roi(
    anchors: Tensor,
    reach_m: float,
    transform: Tensor,
    roi_min: Sequence[float] | Tensor,
    roi_max: Sequence[float] | Tensor,
    *,
    margin_m: float = 0.01,
) -> Tensor:
    """Which anchors [P, 3] (sender's frame) can end up with a mean inside the receiver's ROI box -> bool [P].

    A Gaussian refined from an anchor a lies in the cube a +- reach_m (per axis, sender's frame); moved
    by the transform [4, 4] (m' = U m + t) it lies in the box U a + t +- reach_m * |U| 1. An anchor is
    kept when that box meets [roi_min - margin, roi_max + margin]: every Gaussian ``cull_to_roi`` would
    keep after ``transform_gaussians`` comes from a kept anchor (the margin covers the float32 rounding
    of the moved means), some kept ones end up outside.
    """
    if anchors.dim() != 2 or anchors.shape[-1] != 3:
        raise ValueError(f"anchors must be [P, 3], got {list(anchors.shape)}")
    if tuple(transform.shape) != (4, 4):
        raise ValueError(f"transform must be [4, 4], got {list(transform.shape)}")
    if reach_m < 0 or margin_m < 0:
        raise ValueError(f"reach_m and margin_m must be >= 0, got {reach_m} and {margin_m}")
    t = transform.detach().to(device="cpu", dtype=torch.float64)
    u = t[:3, :3]
    lo = torch.as_tensor(roi_min, dtype=torch.float64).reshape(-1) - margin_m
    hi = torch.as_tensor(roi_max, dtype=torch.float64).reshape(-1) + margin_m
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError("roi_min and roi_max must each hold 3 values")
    centre = anchors.detach().to("cpu", torch.float64) @ u.T + t[:3, 3]  # [P, 3]
    half = reach_m * u.abs().sum(dim=1)  # [3]
    return ((centre + half >= lo) & (centre - half <= hi)).all(dim=-1)
