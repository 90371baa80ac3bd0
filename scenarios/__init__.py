"""vogs_cp.scenarios: OPV2V / Semantic-OPV2V readers, ground-truth voxels and the synthetic town.

Names are imported on first use (``vogs_cp.lazy``): `import vogs_cp.scenarios` alone loads no torch.
"""

from vogs_cp.lazy import lazy_exports

_EXPORTS = {
    "CARLA_TO_CLASS": "vogs_cp.scenarios.classes",
    "CLASS_NAMES": "vogs_cp.scenarios.classes",
    "EMPTY_LABEL": "vogs_cp.scenarios.classes",
    "carla_tags_to_classes": "vogs_cp.scenarios.classes",
    "CAMERA_NAMES": "vogs_cp.scenarios.dataset",
    "FRAME_PERIOD_NS": "vogs_cp.scenarios.dataset",
    "CameraFrame": "vogs_cp.scenarios.dataset",
    "CavFrame": "vogs_cp.scenarios.dataset",
    "Dataset": "vogs_cp.scenarios.dataset",
    "Scenario": "vogs_cp.scenarios.dataset",
    "Vehicle": "vogs_cp.scenarios.dataset",
    "load_frame": "vogs_cp.scenarios.dataset",
    "load_lidar_pose": "vogs_cp.scenarios.dataset",
    "open_dataset": "vogs_cp.scenarios.dataset",
    "read_scenario": "vogs_cp.scenarios.dataset",
    "DEFAULT_SEED": "vogs_cp.scenarios.default",
    "cache_root": "vogs_cp.scenarios.cache",
    "default_scenario": "vogs_cp.scenarios.default",
    "ScenarioError": "vogs_cp.scenarios.errors",
    "DEFAULT_IMAGE_SIZE": "vogs_cp.scenarios.synth.spec",
    "GENERATOR_VERSION": "vogs_cp.scenarios.synth.spec",
    "generate_town": "vogs_cp.scenarios.synth.generate",
    "GT_MODES": "vogs_cp.scenarios.gt",
    "cavs_in_range": "vogs_cp.scenarios.gt",
    "clear_memory_cache": "vogs_cp.scenarios.gt",
    "collaborative_gt": "vogs_cp.scenarios.gt",
    "collaborative_points": "vogs_cp.scenarios.gt",
    "collaborative_rays": "vogs_cp.scenarios.gt",
    "ego_gt": "vogs_cp.scenarios.gt",
    "load_semantic_points": "vogs_cp.scenarios.gt",
    "observed_voxelize": "vogs_cp.scenarios.gt",
    "pairwise_distances": "vogs_cp.scenarios.gt",
    "voxelize": "vogs_cp.scenarios.gt",
    "LzfError": "vogs_cp.scenarios.lzf",
    "lzf_decompress": "vogs_cp.scenarios.lzf",
    "lzf_decompress_reference": "vogs_cp.scenarios.lzf",
    "PointCloud": "vogs_cp.scenarios.pcd",
    "pack_rgb_float": "vogs_cp.scenarios.pcd",
    "read_pcd": "vogs_cp.scenarios.pcd",
    "write_pcd": "vogs_cp.scenarios.pcd",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted(_EXPORTS)
