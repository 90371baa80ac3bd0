"""The receiver's view (``visibility``) and the ``lacks`` and ``lacks-rare`` policies: hand-computed
frusta, occlusion, distance and class rarity, the kernel against the brute-force oracle, and the order
the policies send in."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from protocol_strategies import random_gaussians

from vogs_cp.protocol import VIEW_POLICIES, rank
from vogs_cp.protocol import visibility as vis
from vogs_cp.scenarios.dataset import lidar_to_image_matrix
from vogs_cp_core import Gaussians

K = torch.tensor([[100.0, 0.0, 100.0], [0.0, 100.0, 75.0], [0.0, 0.0, 1.0]], dtype=torch.float64)  # 90 deg wide


@dataclass(frozen=True)
class Cam:
    lidar_to_image: torch.Tensor
    image_size: tuple[int, int]


def camera(yaw_deg: float, x: float = 0.0) -> Cam:
    """A 200 x 150 camera at (x, 0, 0) looking along yaw (UE4 camera axes: x forward, y right, z up)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    to_lidar = torch.tensor([[c, -s, 0, x], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]], dtype=torch.float64)
    return Cam(lidar_to_image_matrix(K, to_lidar), (200, 150))


FRONT = vis.camera_view([camera(0.0)], occlusion=True)


def gaussians(means, opacities=None, scale=0.1, confidence=None) -> Gaussians:
    means = torch.tensor(means, dtype=torch.float32)
    n = len(means)
    sem = torch.zeros(n, 13)
    sem[:, 4] = 1.0 if confidence is None else torch.tensor(confidence, dtype=torch.float32)
    rot = torch.zeros(n, 4)
    rot[:, 0] = 1.0
    a = torch.ones(n) * 0.5 if opacities is None else torch.tensor(opacities, dtype=torch.float32)
    return Gaussians(means, torch.full((n, 3), scale), rot, a, sem)


def test_frustum_depth_and_image_bounds():
    g = gaussians([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [5.0, 6.0, 0.0], [5.0, 4.9, 0.0], [0.5, 0.0, 0.0],
                   [5.0, 0.0, 3.6]])  # fmt: skip
    p = vis.project(g, FRONT)
    # ahead; behind; 50 deg right (the image ends at 45); 44 deg right; nearer than near_m; 36 deg up (of 36.9)
    assert p.camera.tolist() == [0, -1, -1, 0, -1, 0]
    assert p.depth_m[0] == pytest.approx(5.0) and p.bin_xy[0] == pytest.approx([32.0, 24.0])
    assert p.footprint_bins[0] == pytest.approx(100 * 0.1 / 5.0 / 200 * vis.BINS_X)  # f s / d in bins


def test_focal_length_is_read_back_from_the_matrix():
    cams = [camera(yaw, x) for yaw, x in ((0, 2.5), (100, 0.0), (-100, 0.0), (180, -2.0))]
    assert torch.allclose(vis.focal_px(vis.camera_view(cams).lidar_to_image), torch.full((4,), 100.0, dtype=torch.float64))


def test_a_nearer_gaussian_hides_what_lies_behind_it_on_its_ray():
    g = gaussians([[5.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 3.0, 0.0], [5.3, 0.0, 0.0], [12.0, 0.0, 0.0]],
                  opacities=[0.6, 0.5, 0.5, 0.5, 0.5])  # fmt: skip
    t = vis.transmittance(g, FRONT)
    # 10 m: behind the 5 m (1 - 0.6) and the 5.3 m one (1 - 0.5); off the ray: seen; 5.3 m: within the
    # 0.5 m gap of the 5 m one, not hidden; 12 m: behind those three; the 5 m one: nothing in front
    assert t.tolist() == pytest.approx([1.0, 0.4 * 0.5, 1.0, 1.0, 0.4 * 0.5 * 0.5])
    unblocked = vis.transmittance(g, vis.camera_view([camera(0.0)]))  # occlusion is off by default
    assert unblocked.tolist() == [1.0] * 5


def test_seen_falls_with_distance_and_is_zero_outside_every_frustum():
    g = gaussians([[5.0, 2.0, 0.0], [20.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])  # on different rays
    seen = vis.seen(g, FRONT)
    assert seen.tolist() == pytest.approx([1 / (1 + 29 / 400), 0.5, 0.0])


@pytest.mark.parametrize("seed", range(6))
def test_the_kernel_agrees_with_the_brute_force_oracle(seed):
    cams = [camera(yaw, x) for yaw, x in ((0, 2.5), (100, 0.0), (-100, 0.0), (180, -2.0))]
    view = vis.camera_view(cams, occluder_gap_m=[0.0, 0.5, 2.0][seed % 3], occlusion=True)
    g = random_gaussians(400, seed=seed, scale_range=(0.05, 1.5))
    fast, slow = vis.transmittance(g, view), vis.transmittance_reference(g, view)
    assert np.allclose(fast, slow, rtol=1e-12, atol=0)
    assert (fast < 1).mean() > 0.2  # the case exercises occlusion


def test_lacks_sends_what_the_receiver_cannot_see_first_then_by_confidence():
    g = gaussians([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [-6.0, 0.0, 0.0], [30.0, 0.0, 0.0], [10.0, 0.0, 0.0]],
                  opacities=[0.5] * 5, confidence=[1.0, 0.5, 0.9, 1.0, 1.0])  # fmt: skip
    order = rank(g, "lacks", receiver_view=FRONT).tolist()
    # (1 - seen) x confidence: 30 m, behind two (T 0.25, resolution 1 / 3.25): 0.923 x 0.5 = 0.46;
    # behind the camera, unseen: 1 x 0.45 and 1 x 0.25; 10 m behind one (T 0.5, resolution 0.8):
    # 0.6 x 0.5 = 0.3; 5 m in plain view: 0.059 x 0.5 = 0.03
    assert order == [3, 2, 4, 1, 0]
    twins = gaussians([[-5.0, 1.0, 0.0], [-5.0, 0.0, 0.0], [5.0, 0.0, 0.0]], confidence=[1.0, 1.0, 1.0])
    assert rank(twins, "lacks", receiver_view=FRONT).tolist() == [0, 1, 2]  # equal scores: by index
    # without occlusion (the default) only distance counts: 30 m 0.692 x 0.5 = 0.35, 10 m 0.2 x 0.5 = 0.1
    assert rank(g, "lacks", receiver_view=vis.camera_view([camera(0.0)])).tolist() == [2, 3, 1, 4, 0]
    assert torch.equal(rank(g, "lacks", receiver_view=FRONT), rank(g, "lacks", receiver_view=FRONT))


def one_hot_gaussians(means, classes, confidence=1.0) -> Gaussians:
    g = gaussians(means, opacities=[0.5] * len(means))
    g.semantics[:] = torch.nn.functional.one_hot(torch.tensor(classes), 13).float() * confidence
    return g


def test_class_rarity_is_the_inverse_share_of_the_classes_a_gaussian_scores():
    g = one_hot_gaussians([[1.0, 0.0, 0.0]] * 10, [5] * 8 + [8] * 2)  # 8 road, 2 vehicles
    assert vis.class_rarity(g).tolist() == pytest.approx([1 / 0.8] * 8 + [1 / 0.2] * 2)
    g.semantics[0] = 0.0
    g.semantics[0, 5] = g.semantics[0, 8] = 3.0  # half road, half vehicle (scores are normalised first)
    # shares: road (7 + 0.5) / 10, vehicle (2 + 0.5) / 10
    assert vis.class_rarity(g)[0].item() == pytest.approx(0.5 / 0.75 + 0.5 / 0.25)
    assert vis.class_rarity(g)[1].item() == pytest.approx(1 / 0.75)
    assert len(vis.class_rarity(Gaussians.empty())) == 0


def test_lacks_rare_weighs_what_the_receiver_lacks_by_class_rarity_at_its_own_range():
    # three road Gaussians behind the only camera (unseen), one vehicle in plain view ahead
    behind = [[-5.0, 0.0, 0.0], [-6.0, 0.0, 0.0], [-7.0, 0.0, 0.0]]
    view = vis.camera_view([camera(0.0)])
    near = one_hot_gaussians([*behind, [5.0, 0.0, 0.0]], [5, 5, 5, 8])
    # lacks-rare, seen at 10 m: road 1 x 0.5 x 4/3 = 0.67 each; the vehicle at 5 m (seen 0.8):
    # 0.2 x 0.5 x 4 = 0.4, after the road
    assert rank(near, "lacks-rare", receiver_view=view).tolist() == [0, 1, 2, 3]
    far = one_hot_gaussians([*behind, [10.0, 0.0, 0.0]], [5, 5, 5, 8])
    # at 10 m the vehicle is seen half (RARE_RANGE_M): 0.5 x 0.5 x 4 = 1.0, first; lacks (seen 0.8 at
    # its 20 m range, no rarity: 0.1 against 0.5) sends it last
    assert vis.RARE_RANGE_M == 10.0
    assert rank(far, "lacks-rare", receiver_view=view).tolist() == [3, 0, 1, 2]
    assert rank(far, "lacks", receiver_view=view).tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="policy 'lacks-rare' needs receiver_view"):
        rank(far, "lacks-rare")


def test_lacks_rare_size_weighs_lacks_rare_by_the_sixth_root_of_the_volume():
    view = vis.camera_view([camera(0.0)])
    # four unseen road Gaussians behind the camera, the same score under lacks-rare: by index there
    g = one_hot_gaussians([[-5.0, 0.0, 0.0], [-6.0, 0.0, 0.0], [-7.0, 0.0, 0.0], [-8.0, 0.0, 0.0]], [5] * 4)
    g.scales[:] = torch.tensor([[0.1] * 3, [0.4] * 3, [0.2] * 3, [0.1, 0.1, 6.4]])  # volumes 1, 64, 8, 64 x 1e-3
    assert rank(g, "lacks-rare", receiver_view=view).tolist() == [0, 1, 2, 3]
    assert vis.SIZE_POWER == pytest.approx(1 / 6)
    assert rank(g, "lacks-rare-size", receiver_view=view).tolist() == [1, 3, 2, 0]  # equal volumes: by index
    # the term multiplies lacks-rare's score (for a ball of radius s, volume^(1/6) is s^(1/2) up to a
    # constant): an unseen road Gaussian (lacks 1, confidence 0.5, rarity 2: 1.0) goes ahead of a
    # vehicle seen half at 10 m (0.5 x 0.5 x 2 = 0.5) under lacks-rare, and after it once the vehicle
    # is 5 times as wide (0.5 x 0.5^(1/2) = 0.35 against 0.1^(1/2) = 0.32)
    two = one_hot_gaussians([[-5.0, 0.0, 0.0], [10.0, 0.0, 0.0]], [5, 8])
    two.scales[1] = 0.5
    assert rank(two, "lacks-rare", receiver_view=view).tolist() == [0, 1]
    assert rank(two, "lacks-rare-size", receiver_view=view).tolist() == [1, 0]
    with pytest.raises(ValueError, match="policy 'lacks-rare-size' needs receiver_view"):
        rank(g, "lacks-rare-size")
    with pytest.raises(ValueError, match="size is a term of the lacks-rare ranking"):
        vis.lacks_order(g, view, size=True)


def test_lacks_is_equivariant_to_the_input_order():
    view = vis.camera_view([camera(yaw) for yaw in (0, 90, 180, 270)], occlusion=True)
    g = random_gaussians(300, seed=4)
    perm = torch.randperm(300, generator=torch.Generator().manual_seed(1))
    assert set(VIEW_POLICIES) == {"lacks", "lacks-rare", "lacks-rare-size"}  # each ranks by its own terms
    for policy in VIEW_POLICIES:
        assert torch.equal(perm[rank(g[perm], policy, receiver_view=view)], rank(g, policy, receiver_view=view))


def test_bad_views_are_named():
    with pytest.raises(ValueError, match="policy 'lacks' needs receiver_view"):
        rank(gaussians([[1.0, 0.0, 0.0]]), "lacks")
    with pytest.raises(ValueError, match=r"lidar_to_image \[C, 4, 4\] and image_size \[C, 2\]"):
        vis.ReceiverView(torch.eye(4, dtype=torch.float64), torch.ones(1, 2))
    with pytest.raises(ValueError, match="range_m must be > 0"):
        vis.camera_view([camera(0.0)], range_m=0.0)
    with pytest.raises(ValueError, match="at least one camera"):
        vis.camera_view([])
    assert len(rank(Gaussians.empty(), "lacks", receiver_view=FRONT)) == 0


def test_the_dataset_mounting_sees_all_around_at_street_range(tmp_path):
    """camera_view of a generated frame's cameras: four cameras (front, right-rear, left-rear, back)
    that see every direction at 10 m and the LiDAR's height but two wedges at the front corners
    (the front camera sits 2.5 m ahead of the LiDAR, 100 degrees wide: about 39-51 degrees off the
    heading at 10 m, narrower farther out)."""
    from vogs_cp.scenarios import generate_town, load_frame, open_dataset

    generate_town(tmp_path, seed=2, n_cavs=2, n_frames=1, splits={"test": 1}, image_size=(64, 48), progress=False,
                  workers=1)  # fmt: skip
    scenario = open_dataset(tmp_path).scenarios[0]
    cameras = load_frame(scenario, scenario.ego_id, scenario.timestamps[0], images=False).cameras
    view = vis.camera_view(cameras)
    assert view.lidar_to_image.shape == (4, 4, 4)
    fx = torch.tensor([float(cam.intrinsic[0, 0]) for cam in cameras], dtype=torch.float64)
    assert torch.allclose(vis.focal_px(view.lidar_to_image), fx)
    yaw = torch.deg2rad(torch.arange(0.0, 360.0, 5.0))
    ring = torch.stack([10 * torch.cos(yaw), 10 * torch.sin(yaw), torch.zeros_like(yaw)], dim=1)
    p = vis.project(gaussians(ring.tolist()), view)
    off_heading = torch.rad2deg(torch.atan2(torch.sin(yaw), torch.cos(yaw))).abs()
    corner = (off_heading > 36) & (off_heading < 54)
    assert (p.camera[~corner.numpy()] >= 0).all()
    assert (p.camera[(off_heading == 45).numpy()] == -1).all()
    assert p.camera[0] == 0 and p.camera[36] == 3  # straight ahead: front; straight behind: back
