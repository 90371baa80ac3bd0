"""The synthetic town: determinism, round trip through the reader, occlusion, sensor consistency."""

from __future__ import annotations

import filecmp

import numpy as np
import pytest
import torch

from vogs_cp.cli import main as cli_main
from vogs_cp.scenarios import (
    DEFAULT_SEED,
    ScenarioError,
    collaborative_gt,
    ego_gt,
    generate_town,
    load_frame,
    load_semantic_points,
    open_dataset,
)
from vogs_cp.scenarios.synth.render import LidarSpec

SMALL_LIDAR = LidarSpec(channels=16, n_azimuth=256)


def _tree(root):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("town")
    generate_town(root, seed=5, n_cavs=2, n_frames=2, splits={"train": 1, "test": 1}, image_size=(48, 36),
                  progress=False, lidar=SMALL_LIDAR, workers=1)
    return root


def test_deterministic_by_seed_whatever_the_workers(small, tmp_path):
    again = tmp_path / "again"
    generate_town(again, seed=5, n_cavs=2, n_frames=2, splits={"train": 1, "test": 1}, image_size=(48, 36),
                  progress=False, lidar=SMALL_LIDAR, workers=2)
    files = _tree(small)
    assert files == _tree(again) and len(files) == 2 * (1 + 2 * 2 * 7)
    mismatch = [f for f in files if not filecmp.cmp(small / f, again / f, shallow=False)]
    assert mismatch == []
    other = tmp_path / "other"
    generate_town(other, seed=6, n_cavs=2, n_frames=1, splits={"train": 1}, image_size=(48, 36), progress=False,
                  lidar=SMALL_LIDAR, workers=1)
    s5, s6 = open_dataset(small).scenario("train/town_s5_train_00"), open_dataset(other).scenarios[0]
    a, _ = load_semantic_points(s5, s5.ego_id, s5.timestamps[0])
    b, _ = load_semantic_points(s6, s6.ego_id, s6.timestamps[0])
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_round_trip_through_the_reader(small):
    ds = open_dataset(small)
    assert [(s.split, s.name) for s in ds.scenarios] == [("test", "town_s5_test_00"), ("train", "town_s5_train_00")]
    for s in ds.scenarios:
        assert len(s.cav_ids) == 2 and s.ego_id == min(s.cav_ids, key=int)
        assert s.timestamps == ("000068", "000070")
        f0 = load_frame(s, s.ego_id, s.timestamps[0])
        f1 = load_frame(s, s.ego_id, s.timestamps[1])
        assert f0.cameras[0].image.shape == (36, 48, 3)
        assert f0.cameras[0].intrinsic[0, 2].item() == pytest.approx(24.0)
        # 10 Hz: the LiDAR moved by speed * 0.1 s between the two frames
        moved = torch.linalg.norm(f1.lidar_to_world[:2, 3] - f0.lidar_to_world[:2, 3]).item()
        assert moved == pytest.approx(f0.ego_speed_kmh / 3.6 * 0.1, abs=0.05)
        assert f0.lidar_pose[2] == pytest.approx(1.9)
        assert any(v.vehicle_id in s.cav_ids for v in f0.vehicles)  # other CAVs are listed


def test_lidar_sits_in_the_grid_height_and_matches_the_front_camera(small):
    s = open_dataset(small).scenarios[0]
    frame = load_frame(s, s.ego_id, s.timestamps[0])
    xyz, labels = load_semantic_points(s, s.ego_id, s.timestamps[0])
    near_road = (labels == 5) & (np.linalg.norm(xyz[:, :2], axis=1) < 15)
    assert near_road.sum() > 50
    assert np.median(xyz[near_road, 2]) == pytest.approx(-1.9, abs=0.05)  # road 1.9 m below the LiDAR
    cam = frame.cameras[0]
    pts = torch.from_numpy(np.c_[xyz, np.ones(len(xyz))].astype(np.float64))
    uvw = pts @ cam.lidar_to_image.T
    ahead = uvw[:, 2] > 1.0
    u, v = (uvw[ahead, 0] / uvw[ahead, 2]).numpy(), (uvw[ahead, 1] / uvw[ahead, 2]).numpy()
    road = near_road[ahead.numpy()]
    cy, cx = cam.image_size[1] / 2, cam.image_size[0] / 2
    assert (v[road] > cy).mean() > 0.95  # the road is below the horizon
    right = xyz[ahead.numpy(), 1] > 1.0
    assert (u[right] > cx).mean() > 0.95  # LiDAR +y (CARLA: right) is the right of the image


def test_cameras_are_written_as_opencda_writes_them(small):
    """extrinsic = LiDAR to camera = inv(camera to LiDAR from cords and lidar_pose), OpenCDA's rig offsets."""
    from vogs_cp.scenarios.cameras import PUBLISHED, camera_placement
    from vogs_cp.scenarios.dataset import read_yaml
    from vogs_cp.scenarios.synth.render import CAMERA_MOUNTS, LIDAR_HEIGHT_M

    s = open_dataset(small).scenarios[0]
    data = read_yaml(s.cav_path(s.ego_id) / f"{s.timestamps[0]}.yaml")
    lidar_to_world = load_frame(s, s.ego_id, s.timestamps[0], images=False).lidar_to_world.numpy()
    for k, mount in enumerate(CAMERA_MOUNTS):
        cam = data[f"camera{k}"]
        extrinsic = np.array(cam["extrinsic"])
        placement = camera_placement(cords=cam["cords"], extrinsic=extrinsic, lidar_to_world=lidar_to_world, where="")
        assert placement.variant == "published" == PUBLISHED
        # the camera's position in the LiDAR frame is the mount less the LiDAR's height
        expected = [mount[0], mount[1], mount[2] - LIDAR_HEIGHT_M]
        np.testing.assert_allclose(np.linalg.inv(extrinsic)[:3, 3], expected, atol=1e-6)


def test_images_carry_class_information(small):
    s = open_dataset(small).scenarios[0]
    img = load_frame(s, s.ego_id, s.timestamps[0]).cameras[0].image.astype(float)
    sky, road = img[:6].mean(axis=(0, 1)), img[-6:].mean(axis=(0, 1))
    assert sky[2] > sky[0] + 20  # bluish sky above
    assert abs(road[0] - road[2]) < 20 and road.mean() < sky.mean()  # grey, darker road below
    assert img[-6:].std() > 2.0  # textured and noisy, not flat


def test_collaboration_matters_in_the_default_town(tmp_path):
    # frame 0 of the default scenario does not depend on the number of frames or the image size
    generate_town(tmp_path, seed=DEFAULT_SEED, n_cavs=3, n_frames=1, splits={"test": 1}, image_size=(32, 24),
                  progress=False, workers=1)
    s = open_dataset(tmp_path).scenarios[0]
    ts = s.timestamps[0]
    e, c = ego_gt(s, s.ego_id, ts), collaborative_gt(s, s.ego_id, ts)
    assert ((e != 13) <= (c != 13)).all()  # every occupied ego voxel stays occupied
    assert int((c != 13).sum()) >= 1.25 * int((e != 13).sum())
    labels = np.concatenate([load_semantic_points(s, cav, ts)[1] for cav in s.cav_ids])
    assert set(range(1, 13)) <= set(np.unique(labels).tolist())  # all 12 classes are in the town


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"n_cavs": 8}, "--cavs must be 1..7"), ({"n_frames": 0}, "--frames must be at least 1"),
     ({"splits": {"train": 0}}, "not all zero"), ({"image_size": (15, 12)}, "image size 15x12"),
     ({"frame_step": 0}, "--frame-step must be 1..50")],
)
def test_bad_generator_arguments(tmp_path, kwargs, match):
    args = {"seed": 1, "n_cavs": 2, "n_frames": 1, "splits": {"train": 1}, "progress": False, **kwargs}
    with pytest.raises(ScenarioError, match=match):
        generate_town(tmp_path, **args)


def test_generate_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["generate", "--out", str(out), "--seed", "2", "--cavs", "2", "--frames", "1",
            "--scenarios-per-split", "validate=1", "--image-size", "32x24", "--no-progress"]
    assert cli_main(argv) == 0
    assert capsys.readouterr().out.strip().endswith("validate/town_s2_validate_00")
    assert [s.split for s in open_dataset(out).scenarios] == ["validate"]
    assert cli_main(["generate", "--out", str(out), "--image-size", "big"]) == 2
    assert "--image-size 'big': expected WxH" in capsys.readouterr().err


def test_a_range_of_cavs_gives_scenario_i_low_plus_i_mod_the_range(tmp_path, capsys):
    """--cavs 2-3: the split's scenarios hold 2, 3, 2 CAVs; the count of one scenario is its own whatever the
    range (scenario 1 of 2-3 is the town of --cavs 3's scenario 1)."""
    mixed = tmp_path / "mixed"
    argv = ["generate", "--out", str(mixed), "--seed", "5", "--cavs", "2-3", "--frames", "1",
            "--scenarios-per-split", "train=0,validate=0,test=3", "--image-size", "32x24", "--no-progress"]
    assert cli_main(argv) == 0
    scenarios = open_dataset(mixed).scenarios
    assert [len(s.cav_ids) for s in scenarios] == [2, 3, 2]
    fixed = tmp_path / "fixed"
    generate_town(fixed, seed=5, n_cavs=3, n_frames=1, splits={"test": 2}, image_size=(32, 24), progress=False)
    one = "test/town_s5_test_01"
    assert _tree(mixed / one) == _tree(fixed / one)
    assert all(filecmp.cmp(mixed / one / f, fixed / one / f, shallow=False) for f in _tree(mixed / one))
    for text, message in (("3-2", "must run from low to high"), ("2-8", "--cavs must be 1..7"),
                          ("two", "expected N or LOW-HIGH")):
        assert cli_main(["generate", "--out", str(tmp_path / "bad"), "--cavs", text, "--no-progress"]) == 2
        assert message in capsys.readouterr().err, text


def test_frame_step_writes_every_nth_frame_of_the_same_drive(small, tmp_path):
    sparse = tmp_path / "sparse"
    generate_town(sparse, seed=5, n_cavs=2, n_frames=2, frame_step=3, splits={"train": 1}, image_size=(48, 36),
                  progress=False, lidar=SMALL_LIDAR, workers=1)
    dense = tmp_path / "dense"
    generate_town(dense, seed=5, n_cavs=2, n_frames=4, splits={"train": 1}, image_size=(48, 36),
                  progress=False, lidar=SMALL_LIDAR, workers=1)
    a, b = open_dataset(sparse).scenarios[0], open_dataset(dense).scenarios[0]
    assert list(a.timestamps) == [b.timestamps[0], b.timestamps[3]]  # 0.3 s apart on the 10 Hz clock
    for cav in a.cav_ids:
        for ts in a.timestamps:
            pa, pb = (load_frame(s, cav, ts, images=False).lidar_to_world for s in (a, b))
            assert np.allclose(np.asarray(pa), np.asarray(pb))
    for ts in a.timestamps:  # the frames themselves are the same
        name = f"{ts}_semantic.pcd"
        assert filecmp.cmp(a.path / a.cav_ids[0] / name, b.path / b.cav_ids[0] / name, shallow=False)
