"""VoxelGrid: the OPV2V default, voxel centres and the point-to-voxel index."""

from __future__ import annotations

import pytest
import torch

from vogs_cp_core import VoxelGrid


def test_default_is_the_opv2v_grid():
    grid = VoxelGrid()
    assert grid.shape == (100, 100, 8)
    assert grid.num_voxels == 80_000
    assert grid.voxel_size == pytest.approx((0.4, 0.4, 0.4))


def test_centres_hand_computed():
    centres = VoxelGrid().centres(dtype=torch.float64)
    assert centres.shape == (100, 100, 8, 3)
    assert centres[0, 0, 0].tolist() == pytest.approx([-19.8, -19.8, -2.1])
    assert centres[-1, -1, -1].tolist() == pytest.approx([19.8, 19.8, 0.7])
    assert centres[50, 49, 5].tolist() == pytest.approx([0.2, -0.2, -0.1])


def test_point_to_index_of_every_centre_returns_its_own_index():
    grid = VoxelGrid()
    centres = grid.centres(dtype=torch.float64).reshape(-1, 3)
    idx, inside = grid.point_to_index(centres)
    expected = torch.stack(torch.meshgrid(*(torch.arange(n) for n in grid.shape), indexing="ij"), -1).reshape(
        -1, 3
    )
    assert inside.all()
    assert torch.equal(idx, expected)


def test_point_to_index_half_open_bounds():
    grid = VoxelGrid(range_min=(0.0, 0.0, 0.0), range_max=(2.0, 1.0, 1.0), shape=(4, 2, 2))
    points = torch.tensor(
        [
            [0.0, 0.0, 0.0],  # range_min: inside, voxel 0
            [1.99, 0.99, 0.99],  # last voxel
            [2.0, 0.5, 0.5],  # on range_max in x: outside
            [-0.01, 0.5, 0.5],  # below range_min: outside
            [0.5, 0.5, 0.5],  # on an inner face: the upper voxel
        ],
        dtype=torch.float64,
    )
    idx, inside = grid.point_to_index(points)
    assert inside.tolist() == [True, True, False, False, True]
    assert idx[0].tolist() == [0, 0, 0]
    assert idx[1].tolist() == [3, 1, 1]
    assert idx[3, 0].item() == -1
    assert idx[4].tolist() == [1, 1, 1]


def test_rejects_empty_or_malformed_grids():
    with pytest.raises(ValueError, match="is empty"):
        VoxelGrid(range_min=(0, 0, 0), range_max=(1, 0, 1), shape=(1, 1, 1))
    with pytest.raises(ValueError, match="is empty"):
        VoxelGrid(shape=(100, 0, 8))
    with pytest.raises(ValueError, match="needs 3 values each"):
        VoxelGrid(shape=(100, 100))
