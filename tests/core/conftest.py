"""Real inputs for the core tests of the compiled inference paths: a small synthetic town (the default
scenario's generator, seed and CAVs, one frame at the shipped encoder's image size) encoded by the shipped
checkpoint, and the ego's fusion inputs formed as agents/agent.py ``_send`` forms them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from vogs_cp_core import Gaussians, VoxelGrid, cull_to_roi, relative_transform, transform_gaussians


@dataclass(frozen=True)
class TownFrame:
    images: dict[str, torch.Tensor]  # per CAV [1, 4, 3, H, W] float32 in [0, 1]
    lidar_to_image: dict[str, torch.Tensor]  # per CAV [1, 4, 4, 4] float32
    lidar_to_world: dict[str, torch.Tensor]  # per CAV [4, 4] float64
    ego_id: str


@pytest.fixture(scope="session")
def town_frame(tmp_path_factory, shipped_checkpoint_path) -> TownFrame:
    from vogs_cp.agents.checkpoints import load_checkpoint
    from vogs_cp.scenarios import DEFAULT_SEED, generate_town, load_frame, open_dataset
    from vogs_cp.scenarios.synth.render import LidarSpec

    width, height = load_checkpoint()["encoder_config"]["image_size"]
    root = tmp_path_factory.mktemp("town")
    generate_town(root, seed=DEFAULT_SEED, n_cavs=3, n_frames=1, splits={"test": 1}, image_size=(width, height),
                  progress=False, lidar=LidarSpec(channels=16, n_azimuth=256), workers=1)
    (scenario,) = open_dataset(root).scenarios
    images, l2i, poses = {}, {}, {}
    for cav in scenario.cav_ids:
        frame = load_frame(scenario, cav, scenario.timestamps[0], image_size=(width, height))
        stacked = np.stack([cam.image for cam in frame.cameras])  # [4, H, W, 3] uint8
        images[cav] = torch.from_numpy(stacked).permute(0, 3, 1, 2).float().div(255.0)[None]
        l2i[cav] = torch.stack([torch.as_tensor(c.lidar_to_image, dtype=torch.float32) for c in frame.cameras])[None]
        poses[cav] = frame.lidar_to_world
    return TownFrame(images, l2i, poses, scenario.ego_id)


@pytest.fixture(scope="session")
def town_fusion_inputs(town_frame: TownFrame) -> tuple[Gaussians, Gaussians]:
    """(the ego's own Gaussians, its neighbours' moved into its frame, culled to its ROI and stacked)."""
    from vogs_cp.agents.checkpoints import load_encoder

    encoder, grid = load_encoder(), VoxelGrid()
    with torch.no_grad():
        sets = {cav: encoder(town_frame.images[cav], town_frame.lidar_to_image[cav], backend="torch")[0]
                for cav in town_frame.images}
    ego = town_frame.ego_id
    received = []
    for cav, g in sets.items():
        if cav != ego:
            moved = transform_gaussians(g, relative_transform(town_frame.lidar_to_world[cav], town_frame.lidar_to_world[ego]))
            received.append(cull_to_roi(moved, grid.range_min, grid.range_max)[0])
    return sets[ego], Gaussians.cat(received)
