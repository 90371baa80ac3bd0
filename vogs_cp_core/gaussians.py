"""The semantic Gaussian set: the scene representation and the message that crosses the air."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

NUM_CLASSES = 13  # 12 semantic classes plus empty; channel k is label k + 1
EMPTY_LABEL = 13
NUM_LABELS = 14  # 0 unknown (masked out of loss and metrics), 1..12 classes, 13 empty
# Label k's name (docs/DESIGN.md, "Classes"); the semantic LiDAR's CARLA tags map onto these in scenarios.
CLASS_NAMES: tuple[str, ...] = (
    "unknown", "building", "fence", "terrain", "pole", "road", "sidewalk", "vegetation", "vehicles", "wall",
    "guard rail", "traffic sign", "bridge", "empty",
)  # fmt: skip
EMPTY_CHANNEL = EMPTY_LABEL - 1
FLOATS_PER_GAUSSIAN = 3 + 3 + 4 + 1 + NUM_CLASSES  # 24, the paper's accounting
SCALE_MIN, SCALE_MAX = 0.01, 1.8  # metres: the range a Gaussian's axis lengths take (docs/DESIGN.md, "Facts")
# The largest occupancy a Gaussian gives a voxel in probabilistic splatting (its opacity times its density
# there): keeps log(1 - a g) finite where a Gaussian of opacity 1 peaks. Every splatting backend clamps to it.
OCCUPANCY_CLAMP = 1.0 - 1e-6


@dataclass(frozen=True)
class Gaussians:
    """P semantic Gaussians in one agent's frame.

    means: [P, 3] metres; scales: [P, 3] metres (axis lengths, positive); rotations: [P, 4]
    unit quaternions (w, x, y, z); opacities: [P] in [0, 1]; semantics: [P, 13], channel k is
    label k + 1 (channel 12 is empty). All tensors share one floating dtype and device.
    """

    means: Tensor  # [P, 3]
    scales: Tensor  # [P, 3]
    rotations: Tensor  # [P, 4]
    opacities: Tensor  # [P]
    semantics: Tensor  # [P, 13]

    def __post_init__(self) -> None:
        fields = {
            "means": (self.means, (3,)),
            "scales": (self.scales, (3,)),
            "rotations": (self.rotations, (4,)),
            "opacities": (self.opacities, ()),
            "semantics": (self.semantics, (NUM_CLASSES,)),
        }
        p = self.means.shape[0] if isinstance(self.means, Tensor) and self.means.dim() >= 1 else None
        dtype, device = getattr(self.means, "dtype", None), getattr(self.means, "device", None)
        for name, (value, tail) in fields.items():
            if not isinstance(value, Tensor):
                raise TypeError(f"Gaussians.{name} must be a torch.Tensor, got {type(value).__name__}")
            expected = (p, *tail)
            if tuple(value.shape) != expected:
                raise ValueError(f"Gaussians.{name} must have shape {list(expected)}, got {list(value.shape)}")
            if not value.dtype.is_floating_point:
                raise TypeError(f"Gaussians.{name} must be a floating tensor, got {value.dtype}")
            if value.dtype != dtype or value.device != device:
                raise TypeError(
                    f"Gaussians.{name} is {value.dtype} on {value.device}, means is {dtype} on {device}: "
                    "all fields must share dtype and device"
                )

    @staticmethod
    def empty(*, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> Gaussians:
        z = lambda *s: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
        return Gaussians(z(0, 3), z(0, 3), z(0, 4), z(0), z(0, NUM_CLASSES))

    def __len__(self) -> int:
        return self.means.shape[0]

    def __getitem__(self, index: Tensor | slice | list[int]) -> Gaussians:
        """Select by boolean mask [P], integer index tensor, list or slice."""
        if isinstance(index, Tensor) and index.dim() == 1 and (
                index.dtype == torch.int64 or (index.dtype == torch.bool and len(index) == len(self))):
            # index_select: boolean indexing runs a nonzero for each field, and advanced indexing by
            # integers is 4-6x slower on the CPU. The same rows (an index out of range raises as there).
            rows = index.nonzero().squeeze(1) if index.dtype == torch.bool else index
            if index.dtype == torch.bool or not bool((rows < 0).any()):  # (negative ones count from the end)
                return Gaussians(*(t.index_select(0, rows) for t in self.as_tuple()))
        return Gaussians(
            self.means[index],
            self.scales[index],
            self.rotations[index],
            self.opacities[index],
            self.semantics[index],
        )

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def device(self) -> torch.device:
        return self.means.device

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Gaussians:
        return Gaussians(*(t.to(device=device, dtype=dtype) for t in self.as_tuple()))

    def detach(self) -> Gaussians:
        return Gaussians(*(t.detach() for t in self.as_tuple()))

    def as_tuple(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        return (self.means, self.scales, self.rotations, self.opacities, self.semantics)

    @staticmethod
    def cat(sets: list[Gaussians]) -> Gaussians:
        """Stack several sets (already in one frame) into one: the paper's zero-shot union."""
        if not sets:
            raise ValueError("Gaussians.cat needs at least one set")
        return Gaussians(*(torch.cat(parts, dim=0) for parts in zip(*(g.as_tuple() for g in sets))))
