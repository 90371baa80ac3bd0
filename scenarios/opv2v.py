"""Facts of the OPV2V recording that every layer relies on, in a module that imports nothing heavy."""

from __future__ import annotations

CAMERA_NAMES = ("camera0", "camera1", "camera2", "camera3")  # front, right-rear, left-rear, back
FRAME_PERIOD_NS = 100_000_000  # OPV2V records at 10 Hz
COMM_RANGE_M = 70.0  # OpenCOOD's communication range between CAVs (2-D distance of the LiDAR poses)
GT_MODES = ("surface", "observed")  # ground-truth spaces (scenarios.gt)
