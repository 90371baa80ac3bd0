"""Typed view of vogs_cp.scenarios's lazy exports (``_EXPORTS`` in its __init__.py): what IDEs and static
readers see. tests/test_facades.py holds it equal to ``_EXPORTS``."""

from vogs_cp.scenarios.cache import cache_root as cache_root
from vogs_cp.scenarios.classes import CARLA_TO_CLASS as CARLA_TO_CLASS
from vogs_cp.scenarios.classes import CLASS_NAMES as CLASS_NAMES
from vogs_cp.scenarios.classes import EMPTY_LABEL as EMPTY_LABEL
from vogs_cp.scenarios.classes import carla_tags_to_classes as carla_tags_to_classes
from vogs_cp.scenarios.dataset import CAMERA_NAMES as CAMERA_NAMES
from vogs_cp.scenarios.dataset import FRAME_PERIOD_NS as FRAME_PERIOD_NS
from vogs_cp.scenarios.dataset import CameraFrame as CameraFrame
from vogs_cp.scenarios.dataset import CavFrame as CavFrame
from vogs_cp.scenarios.dataset import Dataset as Dataset
from vogs_cp.scenarios.dataset import Scenario as Scenario
from vogs_cp.scenarios.dataset import Vehicle as Vehicle
from vogs_cp.scenarios.dataset import load_frame as load_frame
from vogs_cp.scenarios.dataset import load_lidar_pose as load_lidar_pose
from vogs_cp.scenarios.dataset import open_dataset as open_dataset
from vogs_cp.scenarios.dataset import read_scenario as read_scenario
from vogs_cp.scenarios.default import DEFAULT_SEED as DEFAULT_SEED
from vogs_cp.scenarios.default import default_scenario as default_scenario
from vogs_cp.scenarios.errors import ScenarioError as ScenarioError
from vogs_cp.scenarios.gt import GT_MODES as GT_MODES
from vogs_cp.scenarios.gt import cavs_in_range as cavs_in_range
from vogs_cp.scenarios.gt import clear_memory_cache as clear_memory_cache
from vogs_cp.scenarios.gt import collaborative_gt as collaborative_gt
from vogs_cp.scenarios.gt import collaborative_points as collaborative_points
from vogs_cp.scenarios.gt import collaborative_rays as collaborative_rays
from vogs_cp.scenarios.gt import ego_gt as ego_gt
from vogs_cp.scenarios.gt import load_semantic_points as load_semantic_points
from vogs_cp.scenarios.gt import observed_voxelize as observed_voxelize
from vogs_cp.scenarios.gt import pairwise_distances as pairwise_distances
from vogs_cp.scenarios.gt import voxelize as voxelize
from vogs_cp.scenarios.lzf import LzfError as LzfError
from vogs_cp.scenarios.lzf import lzf_decompress as lzf_decompress
from vogs_cp.scenarios.lzf import lzf_decompress_reference as lzf_decompress_reference
from vogs_cp.scenarios.pcd import PointCloud as PointCloud
from vogs_cp.scenarios.pcd import pack_rgb_float as pack_rgb_float
from vogs_cp.scenarios.pcd import read_pcd as read_pcd
from vogs_cp.scenarios.pcd import write_pcd as write_pcd
from vogs_cp.scenarios.synth.generate import generate_town as generate_town
from vogs_cp.scenarios.synth.spec import DEFAULT_IMAGE_SIZE as DEFAULT_IMAGE_SIZE
from vogs_cp.scenarios.synth.spec import GENERATOR_VERSION as GENERATOR_VERSION

__all__ = [
    "CAMERA_NAMES", "CARLA_TO_CLASS", "CLASS_NAMES", "CameraFrame", "CavFrame", "DEFAULT_IMAGE_SIZE",
    "DEFAULT_SEED", "Dataset", "EMPTY_LABEL", "FRAME_PERIOD_NS", "GENERATOR_VERSION", "GT_MODES", "LzfError",
    "PointCloud", "Scenario", "ScenarioError", "Vehicle", "cache_root", "carla_tags_to_classes",
    "cavs_in_range", "clear_memory_cache", "collaborative_gt", "collaborative_points", "collaborative_rays",
    "default_scenario", "ego_gt", "generate_town", "load_frame", "load_lidar_pose", "load_semantic_points",
    "lzf_decompress", "lzf_decompress_reference", "observed_voxelize", "open_dataset", "pack_rgb_float",
    "pairwise_distances", "read_pcd", "read_scenario", "voxelize", "write_pcd",
]
