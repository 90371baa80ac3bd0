"""Semantic classes: CARLA semantic tags -> the project's labels (docs/DESIGN.md, "Classes")."""

from __future__ import annotations

import numpy as np

from vogs_cp_core.gaussians import CLASS_NAMES, EMPTY_LABEL, NUM_LABELS  # noqa: F401 - the label set, re-exported

# CARLA tag -> project class; every tag not listed is 0 (unknown).
CARLA_TO_CLASS: dict[int, int] = {
    1: 1,
    2: 2,
    5: 4,
    6: 5,
    7: 5,
    8: 6,
    9: 7,
    10: 8,
    11: 9,
    12: 11,
    14: 3,
    15: 12,
    17: 10,
    18: 4,
    20: 8,
    22: 3,
}

# The CARLA tags the synthetic town writes, by name (CARLA 0.9.x numbering).
TAG_BUILDING = 1
TAG_FENCE = 2
TAG_POLE = 5
TAG_ROADLINE = 6
TAG_ROAD = 7
TAG_SIDEWALK = 8
TAG_VEGETATION = 9
TAG_VEHICLE = 10
TAG_WALL = 11
TAG_TRAFFIC_SIGN = 12
TAG_BRIDGE = 15
TAG_GUARD_RAIL = 17
TAG_TRAFFIC_LIGHT = 18
TAG_TERRAIN = 22

_LUT = np.zeros(256, dtype=np.uint8)
for _tag, _cls in CARLA_TO_CLASS.items():
    _LUT[_tag] = _cls


def carla_tags_to_classes(tags: np.ndarray) -> np.ndarray:
    """CARLA tags (any integer dtype, [N]) -> project classes uint8 [N]; tags outside 0..255 map to 0."""
    tags = np.asarray(tags)
    if tags.dtype == np.uint8:  # colour channels: every value is a LUT index
        return _LUT[tags]
    inside = (tags >= 0) & (tags < 256)
    out = np.zeros(tags.shape, dtype=np.uint8)
    out[inside] = _LUT[tags[inside].astype(np.int64)]
    return out
