"""The voxel grid of semantic occupancy (OPV2V: ego LiDAR frame, 100 x 100 x 8 voxels of 0.4 m)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

# OPV2V's occupancy grid in the ego's LiDAR frame (docs/DESIGN.md, "Facts"): 100 x 100 x 8 voxels of 0.4 m.
GRID_RANGE_MIN: tuple[float, float, float] = (-20.0, -20.0, -2.3)
GRID_RANGE_MAX: tuple[float, float, float] = (20.0, 20.0, 0.9)
GRID_SHAPE: tuple[int, int, int] = (100, 100, 8)


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned grid; voxel (i, j, k) has centre range_min + (index + 0.5) * voxel_size."""

    range_min: tuple[float, float, float] = GRID_RANGE_MIN
    range_max: tuple[float, float, float] = GRID_RANGE_MAX
    shape: tuple[int, int, int] = GRID_SHAPE

    def __post_init__(self) -> None:
        object.__setattr__(self, "range_min", tuple(float(v) for v in self.range_min))
        object.__setattr__(self, "range_max", tuple(float(v) for v in self.range_max))
        object.__setattr__(self, "shape", tuple(int(v) for v in self.shape))
        if len(self.range_min) != 3 or len(self.range_max) != 3 or len(self.shape) != 3:
            raise ValueError("VoxelGrid needs 3 values each for range_min, range_max and shape")
        if any(hi <= lo for lo, hi in zip(self.range_min, self.range_max)) or min(self.shape) < 1:
            raise ValueError(f"VoxelGrid range {self.range_min}..{self.range_max} or shape {self.shape} is empty")

    @property
    def voxel_size(self) -> tuple[float, float, float]:
        return tuple((hi - lo) / n for lo, hi, n in zip(self.range_min, self.range_max, self.shape))

    @property
    def num_voxels(self) -> int:
        x, y, z = self.shape
        return x * y * z

    def point_to_index(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """points [N, 3] -> (integer voxel index [N, 3], inside mask [N]).

        A point on range_max is outside (half-open voxels [min, max)).
        """
        lo = torch.tensor(self.range_min, dtype=points.dtype, device=points.device)
        size = torch.tensor(self.voxel_size, dtype=points.dtype, device=points.device)
        idx = torch.floor((points - lo) / size).long()
        shape = torch.tensor(self.shape, device=points.device)
        inside = ((idx >= 0) & (idx < shape)).all(dim=-1)
        return idx, inside

    def centres(self, *, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> Tensor:
        """Voxel centres [X, Y, Z, 3]."""
        axes = [
            lo + (torch.arange(n, dtype=dtype, device=device) + 0.5) * s
            for lo, n, s in zip(self.range_min, self.shape, self.voxel_size)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
