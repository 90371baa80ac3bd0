"""vogs_cp.scenarios: OPV2V / Semantic-OPV2V readers, ground-truth voxels and the synthetic town."""

from vogs_cp.scenarios.classes import CARLA_TO_CLASS, CLASS_NAMES, EMPTY_LABEL, carla_tags_to_classes
from vogs_cp.scenarios.dataset import (
    CAMERA_NAMES,
    COMM_RANGE_M,
    FRAME_PERIOD_NS,
    CameraFrame,
    CavFrame,
    Dataset,
    Scenario,
    Vehicle,
    load_frame,
    load_lidar_pose,
    open_dataset,
    read_scenario,
)
from vogs_cp.scenarios.default import DEFAULT_SEED, cache_root, default_scenario
from vogs_cp.scenarios.errors import ScenarioError
from vogs_cp.scenarios.generate import DEFAULT_IMAGE_SIZE, GENERATOR_VERSION, generate_town
from vogs_cp.scenarios.gt import (
    GT_MODES,
    cavs_in_range,
    clear_memory_cache,
    collaborative_gt,
    collaborative_points,
    collaborative_rays,
    ego_gt,
    load_semantic_points,
    observed_voxelize,
    pairwise_distances,
    voxelize,
)
from vogs_cp.scenarios.lzf import LzfError, lzf_decompress, lzf_decompress_reference
from vogs_cp.scenarios.pcd import PointCloud, pack_rgb_float, read_pcd, write_pcd

__all__ = [
    "CAMERA_NAMES",
    "CARLA_TO_CLASS",
    "CLASS_NAMES",
    "COMM_RANGE_M",
    "DEFAULT_IMAGE_SIZE",
    "DEFAULT_SEED",
    "EMPTY_LABEL",
    "FRAME_PERIOD_NS",
    "LzfError",
    "GENERATOR_VERSION",
    "GT_MODES",
    "CameraFrame",
    "CavFrame",
    "Dataset",
    "PointCloud",
    "Scenario",
    "ScenarioError",
    "Vehicle",
    "cache_root",
    "carla_tags_to_classes",
    "cavs_in_range",
    "clear_memory_cache",
    "collaborative_gt",
    "collaborative_points",
    "collaborative_rays",
    "default_scenario",
    "ego_gt",
    "generate_town",
    "load_frame",
    "load_lidar_pose",
    "load_semantic_points",
    "observed_voxelize",
    "lzf_decompress",
    "lzf_decompress_reference",
    "open_dataset",
    "pack_rgb_float",
    "pairwise_distances",
    "read_pcd",
    "read_scenario",
    "voxelize",
    "write_pcd",
]
